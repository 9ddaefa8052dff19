"""Where solved frames go: one small interface, one file per protocol.

A sink is opened on a URL for a :class:`~facemocap_jax.live.LiveSolver` and receives every
solved :class:`~facemocap_jax.live.LiveFrame` (:meth:`Sink.send`). ``livelink://HOST:PORT``
(Unreal's Live Link Face UDP packets, ``livelink.py``), ``osc://HOST:PORT`` (``osc.py``), and
the live viewer (``_view.py``, ``--view``).
"""

from __future__ import annotations

__all__ = ["Sink", "SINKS", "open_sink"]


class Sink:
    """A consumer of solved frames (base class): ``from_url``, ``send``, ``close``."""

    #: What the ``listening`` line says.
    address: str = ""

    @classmethod
    def from_url(cls, url: str, solver) -> Sink:
        """Open the sink named by ``url`` for the frames of ``solver``."""
        raise NotImplementedError

    def send(self, frame) -> None:
        """Send one :class:`~facemocap_jax.live.LiveFrame` (never raises on network errors)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the socket / server."""


def _registry() -> dict:
    from ._view import ViewSink
    from .livelink import LiveLinkSink
    from .osc import OSCSink

    return {"livelink": LiveLinkSink, "osc": OSCSink, "view": ViewSink}


#: URL scheme -> Sink class; filled on first use.
SINKS: dict[str, type[Sink]] = {}


def open_sink(url: str, solver) -> Sink:
    """The sink of a URL (``livelink://HOST:PORT[?subject=NAME]``, ``osc://HOST:PORT``,
    ``view://HOST:PORT``).

    Raises
    ------
    ValueError
        An unknown scheme (the message lists the known ones), a bad URL, or curves asked of a
        bank that does not map onto ARKit.
    """
    if not SINKS:
        SINKS.update(_registry())
    if not isinstance(url, str):
        raise ValueError(f"sink must be a URL string, got {type(url).__name__}")
    scheme = url.split("://", 1)[0].lower() if "://" in url else ""
    if scheme not in SINKS:
        raise ValueError(f"sink must start with one of {sorted(f'{s}://' for s in SINKS)}, "
                         f"got {url!r}")
    return SINKS[scheme].from_url(url, solver)
