"""OSC over UDP (python-osc): the ``osc://HOST:PORT`` source and sink.

Source: ``/facemocap/markers`` messages with an int frame number, then ``3 M`` floats: the
calibration's markers in order (x, y, z each), in the calibration take's units (cm for AnimFace),
NaN where missing. Sink: ``/facemocap/curves`` with the frame number and the 52 ARKit curves
(:data:`facemocap_jax.arkit.NAMES` order).
"""

from __future__ import annotations

import logging
import os
import socket
from urllib.parse import urlsplit

import numpy as np

from .sinks import Sink
from .sources import Packet, Reject, Source, netloc, now, parse_host_port, resolve

__all__ = ["OSCSource", "OSCSink", "MARKERS_ADDRESS", "CURVES_ADDRESS", "markers_message",
           "curves_message"]

#: The address of marker frames (int frame, then 3 M floats).
MARKERS_ADDRESS = "/facemocap/markers"
#: The address of curve frames (int frame, then 52 floats).
CURVES_ADDRESS = "/facemocap/curves"


def _message(address: str, frame: int, values) -> bytes:
    from pythonosc.osc_message_builder import OscMessageBuilder

    b = OscMessageBuilder(address)
    b.add_arg(int(frame), "i")
    for v in np.asarray(values, np.float32).reshape(-1).tolist():
        b.add_arg(v, "f")
    return b.build().dgram


def markers_message(frame: int, markers) -> bytes:
    """The OSC datagram of one marker frame (what a capture system sends).

    Parameters
    ----------
    frame : int
    markers : (M, 3) float
        The calibration's markers in order, NaN where missing.
    """
    return _message(MARKERS_ADDRESS, frame, markers)


def curves_message(frame: int, curves) -> bytes:
    """The OSC datagram of one frame of curves (what :class:`OSCSink` sends)."""
    return _message(CURVES_ADDRESS, frame, curves)


class _QuietPythonOSC(logging.Filter):
    """Drop python-osc's per-packet warnings (``Unhandled parameter type``, ``Could not identify
    content type``): they go to the root logger, i.e. one stderr line per bad packet, and a
    stderr pipe nobody reads then blocks the loop. The packets are counted instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        return f"{os.sep}pythonosc{os.sep}" not in record.pathname


_QUIET = _QuietPythonOSC()

#: Datagrams one :meth:`OSCSource.recv` reads at most (then the loop checks ``stop``).
MAX_BATCH = 4096
#: Seconds one :meth:`OSCSource.recv` keeps draining a busy socket at most.
DRAIN_SECONDS = 0.02


#: OSC type tags of numbers (what python-osc returns as int or float).
_NUMBERS = set(b"ifdh")


def _padded(b: bytes) -> bytes:
    """An OSC string: NUL-terminated, padded to a multiple of 4 bytes."""
    return b + b"\0" * (4 - len(b) % 4)


class OSCSource(Source):
    """Marker frames from OSC over UDP (``osc://HOST:PORT``: binds HOST:PORT).

    A receive reads what is queued, at most :data:`MAX_BATCH` datagrams or
    :data:`DRAIN_SECONDS` of a busy socket (a flood cannot keep it from returning: what it leaves
    stays queued or is dropped by the kernel when the socket's buffer is full). What was read is
    parsed newest first for at most half the loop's latency budget (:attr:`Source.max_age`);
    older datagrams left unparsed are ``stale``. A datagram laid out as :func:`markers_message`
    writes it is read with one ``numpy.frombuffer``, another address or type tags that are not
    numbers are rejected without parsing; the rest (bundles, doubles, int64) goes through
    python-osc, whose per-packet log warnings are dropped (the packets are counted instead).
    """

    def __init__(self, host: str, port: int, markers: tuple[str, ...]):
        self.n = len(markers)
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET,
                                  socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind((host, port))
        self.address = "udp {}:{}".format(*self.sock.getsockname()[:2])
        self.port = self.sock.getsockname()[1]
        addr = MARKERS_ADDRESS.encode("ascii")
        self._prefix = _padded(addr) + _padded(b",i" + b"f" * (3 * self.n))
        self._size = len(self._prefix) + 4 + 12 * self.n
        self._addr = addr
        logging.getLogger().addFilter(_QUIET)  # python-osc logs through the root logger

    @classmethod
    def from_url(cls, url: str, markers: tuple[str, ...]) -> OSCSource:
        host, port = parse_host_port(urlsplit(url).netloc, "osc source")
        return cls(host, port, markers)

    def recv(self, timeout: float) -> list:
        self.sock.settimeout(max(timeout, 1e-4))
        try:
            data = self.sock.recv(65536)
        except OSError:  # TimeoutError included
            return []
        t = now()
        raw = [(data, t)]
        end = t + DRAIN_SECONDS
        self.sock.settimeout(0.0)
        while len(raw) < MAX_BATCH and t < end:
            try:  # drain what is queued (bundles of frames, bursts) without waiting
                data = self.sock.recv(65536)
            except OSError:  # BlockingIOError: nothing more queued
                break
            t = now()
            raw.append((data, t))
        # parse newest first within a budget (python-osc's path can cost milliseconds a
        # datagram): what the budget leaves unread is older than what was read, so stale
        out = []
        end = now() + (DRAIN_SECONDS if self.max_age is None else self.max_age / 2)
        for k in range(len(raw) - 1, -1, -1):
            if now() > end and out:
                out.extend([Reject("stale", "not parsed in time")] * (k + 1))
                break
            out.extend(reversed(self._parse(*raw[k])))
        out.reverse()
        return out

    def _parse(self, data: bytes, t: float) -> list:
        if len(data) == self._size and data.startswith(self._prefix):  # the common case
            p = len(self._prefix)
            frame = int.from_bytes(data[p:p + 4], "big", signed=True)
            x = np.frombuffer(data, ">f4", 3 * self.n, p + 4).astype(np.float32)
            return [Packet(frame, x.reshape(self.n, 3), t)]
        if data[:1] == b"/":  # a message: its address and type tags decide without python-osc
            end = data.find(b"\0")
            addr = data[:end] if end >= 0 else data
            if addr != self._addr:
                return [Reject("unknown_address", addr[:80].decode("ascii", "replace"))]
            at = len(_padded(addr))
            stop = data.find(b"\0", at)
            tags = data[at:stop] if stop >= 0 else b""
            if not tags.startswith(b","):
                return [Reject("malformed", "no type tags")]
            if not set(tags[1:]) <= _NUMBERS:  # strings, blobs, unknown tags: not a frame
                return [Reject("short", f"type tags {tags[:40].decode('ascii', 'replace')!r}, "
                                        f"expected ',i' and {3 * self.n} 'f'")]
        elif not data.startswith(b"#bundle\0"):
            return [Reject("malformed", "neither an OSC message nor a bundle")]
        return self._parse_osc(data, t)

    def _parse_osc(self, data: bytes, t: float) -> list:
        from pythonosc.osc_packet import OscPacket

        try:
            msgs = [m.message for m in OscPacket(data).messages]
        except Exception as err:  # python-osc raises ParseError and others on garbage
            return [Reject("malformed", str(err)[:80])]
        if not msgs:  # a bundle of nothing (or of content python-osc skipped): count it
            return [Reject("malformed", "an OSC bundle without messages")]
        out = []
        for m in msgs:
            if m.address != MARKERS_ADDRESS:
                out.append(Reject("unknown_address", m.address[:80]))
                continue
            p = m.params
            if (len(p) != 1 + 3 * self.n or isinstance(p[0], bool) or not isinstance(p[0], int)
                    or not all(isinstance(v, float) for v in p[1:])):
                out.append(Reject("short", f"{len(p)} arguments, expected 1 int and "
                                           f"{3 * self.n} floats"))
                continue
            out.append(Packet(int(p[0]), np.asarray(p[1:], np.float32).reshape(self.n, 3), t))
        return out

    def close(self) -> None:
        self.sock.close()


class OSCSink(Sink):
    """Curves to OSC over UDP (``osc://HOST:PORT``: sends to HOST:PORT, the name looked up
    once when the sink opens: :func:`~facemocap_jax.live.sources.resolve`)."""

    def __init__(self, host: str, port: int):
        family, self.target = resolve(host, port, "osc sink")  # once: not per frame
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.address = f"osc {netloc(host, port)}"

    @classmethod
    def from_url(cls, url: str, solver) -> OSCSink:
        if solver.arkit_map is None:
            raise ValueError("osc sink: the calibration's bank does not map onto ARKit curves "
                             "(facemocap_jax.arkit.find_arkit_map found no map)")
        host, port = parse_host_port(urlsplit(url).netloc, "osc sink")
        return cls(host, port)

    def send(self, frame) -> None:
        try:
            self.sock.sendto(curves_message(frame.frame, frame.curves), self.target)
        except OSError:
            pass

    def close(self) -> None:
        self.sock.close()
