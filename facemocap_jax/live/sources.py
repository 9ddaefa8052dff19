"""Where live frames come from: one small interface, one file per protocol.

A source is opened on a URL (``replay:PATH``, ``osc://HOST:PORT``) for a calibration's markers
and handed to :func:`~facemocap_jax.live.session.run`, which calls :meth:`Source.recv` in a
loop. A new protocol (Qualisys, Vicon, NatNet) is one more file: a :class:`Source` subclass
with ``from_url`` and a line in ``registry.SOURCES``.
"""

from __future__ import annotations

import socket
import time
from typing import NamedTuple
from urllib.parse import parse_qs, urlsplit

import numpy as np

__all__ = ["Packet", "Reject", "Source", "parse_host_port", "resolve", "netloc", "query",
           "now"]


class Packet(NamedTuple):
    """One frame of markers as received.

    Attributes
    ----------
    frame : int
        The sender's frame number.
    markers : (M, 3) float32
        The calibration's markers in order (NaN where missing).
    received : float
        ``time.perf_counter()`` when it arrived.
    """

    frame: int
    markers: np.ndarray
    received: float


class Reject(NamedTuple):
    """Something received that is not a frame: ``kind`` is ``"malformed"`` (unreadable),
    ``"short"`` (the right address with the wrong arguments) or ``"unknown_address"``."""

    kind: str
    detail: str = ""


class Source:
    """A stream of :class:`Packet` (base class).

    Subclasses implement :meth:`from_url`, :meth:`recv` and optionally :meth:`close`; they
    set ``rate`` (frames per second, or None when the stream does not say) and ``finished``
    (True once a finite source has sent everything).
    """

    rate: float | None = None
    finished: bool = False
    #: What the ``listening`` line says (e.g. ``udp 127.0.0.1:9000``).
    address: str = ""
    #: The latency budget (seconds) the loop runs under (:func:`~facemocap_jax.live.session.run`
    #: sets it): a source may skip, as ``Reject("stale")``, what it could not read in time.
    max_age: float | None = None

    @classmethod
    def from_url(cls, url: str, markers: tuple[str, ...]) -> Source:
        """Open the source named by ``url`` for these markers (in this order)."""
        raise NotImplementedError

    def recv(self, timeout: float) -> list:
        """What arrived within ``timeout`` seconds: a list of :class:`Packet` and
        :class:`Reject` (empty when nothing did)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the socket / file."""


def parse_host_port(netloc: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ValueError naming ``what`` otherwise."""
    host, sep, port = netloc.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"{what} must be HOST:PORT (e.g. 127.0.0.1:9000), got {netloc!r}")
    return host.strip("[]"), int(port)


def resolve(host: str, port: int, what: str) -> tuple[int, tuple]:
    """The address a UDP sink sends to, looked up once (``socket.getaddrinfo``, the first
    answer): ``(family, sockaddr)``.

    A sink that sent to a host *name* would look it up again on every frame (``sendto`` with a
    name), and a slow DNS server would then stall the loop; resolved here, a name that later
    points elsewhere keeps the address it had when the sink was opened (until a restart).

    Raises
    ------
    ValueError
        The name does not resolve (the message names ``what`` and the host).
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except (OSError, UnicodeError) as err:
        raise ValueError(f"{what}: cannot resolve host {host!r}: {err}") from None
    if not infos:
        raise ValueError(f"{what}: host {host!r} resolves to no address")
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


def netloc(host: str, port: int) -> str:
    """``HOST:PORT`` for a URL (an IPv6 address in brackets: ``[::1]:8765``)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def query(url: str) -> dict[str, str]:
    """The last value of each ``?key=value`` of a URL."""
    return {k: v[-1] for k, v in parse_qs(urlsplit(url).query, keep_blank_values=True).items()}


def now() -> float:
    """The clock of :attr:`Packet.received`."""
    return time.perf_counter()
