"""URL schemes -> the live sources and sinks (``open_source``, ``open_sink``).

A new protocol is one file (a :class:`~facemocap_jax.live.sources.Source` or
:class:`~facemocap_jax.live.sinks.Sink` subclass with ``from_url``) and one line here.
"""

from __future__ import annotations

from ._view import ViewSink
from .livelink import LiveLinkSink
from .osc import OSCSink, OSCSource
from .replay import ReplaySource
from .sinks import Sink
from .sources import Source

__all__ = ["SOURCES", "SINKS", "open_source", "open_sink"]

#: URL scheme -> Source class.
SOURCES: dict[str, type[Source]] = {"replay": ReplaySource, "osc": OSCSource}
#: URL scheme -> Sink class.
SINKS: dict[str, type[Sink]] = {"livelink": LiveLinkSink, "osc": OSCSink, "view": ViewSink}


def open_source(url: str, markers: tuple[str, ...]) -> Source:
    """The source of a URL.

    Parameters
    ----------
    url : str
        ``replay:PATH[?speed=N][&loop=1]`` (a take file, pushed at its rate) or
        ``osc://HOST:PORT`` (``/facemocap/markers`` messages).
    markers : tuple of str
        The calibration's markers, in order (``calibration.alignment.markers``).

    Raises
    ------
    ValueError
        An unknown scheme (the message lists the known ones) or a bad URL.
    """
    if not isinstance(url, str):
        raise ValueError(f"source must be a URL string, got {type(url).__name__}")
    scheme = url.split(":", 1)[0].lower() if ":" in url else ""
    if scheme not in SOURCES:
        raise ValueError(f"source must start with one of {sorted(f'{s}:' for s in SOURCES)}, "
                         f"got {url!r}")
    return SOURCES[scheme].from_url(url, tuple(markers))


def open_sink(url: str, solver) -> Sink:
    """The sink of a URL (``livelink://HOST:PORT[?subject=NAME]``, ``osc://HOST:PORT``,
    ``view://HOST:PORT``).

    Raises
    ------
    ValueError
        An unknown scheme (the message lists the known ones), a bad URL, or curves asked of a
        bank that does not map onto ARKit.
    """
    if not isinstance(url, str):
        raise ValueError(f"sink must be a URL string, got {type(url).__name__}")
    scheme = url.split("://", 1)[0].lower() if "://" in url else ""
    if scheme not in SINKS:
        raise ValueError(f"sink must start with one of {sorted(f'{s}://' for s in SINKS)}, "
                         f"got {url!r}")
    return SINKS[scheme].from_url(url, solver)
