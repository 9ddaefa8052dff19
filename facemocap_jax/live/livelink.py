"""``livelink://HOST:PORT``: Live Link Face UDP packets, as Epic's iPhone app sends them.

Layout (../shared/ANCHORS.md; read back in tests by ``pylivelinkface``'s
``PyLiveLinkFace.decode``, the Python client)::

    uint32 LE    version = 6
    37 bytes     device id: "$" + 36-character UUID (UTF-8)
    int32 BE     subject name length, then the name (UTF-8)
    int32 BE     frame number (the input frame number)     \\  Unreal's FQualifiedFrameTime
    float32 BE   subframe (0)                               /
    int32 BE     frame rate numerator, int32 BE denominator
    uint8        value count = 61
    61 x float32 BE   the 52 curves in LIVELINK_UDP_ORDER, then HeadYaw, HeadPitch, HeadRoll
                      and the six eye angles (0 here: markers do not see the eyes' rotation)

``pylivelinkface`` 0.1 reads this layout; its own ``encode`` differs from the app in two
places (it packs the subframe as a uint32 constant and the frame number as uint32, where the
app writes a float32 and an int32): this sink follows the app.
"""

from __future__ import annotations

import socket
import struct
import uuid
from fractions import Fraction
from urllib.parse import urlsplit

import numpy as np

from .. import arkit
from .sinks import Sink
from .sources import netloc, parse_host_port, query, resolve

__all__ = ["LiveLinkSink", "livelink_packet", "VERSION", "N_VALUES"]

#: The packet version the app writes.
VERSION = 6
#: 52 curves + 9 pose angles.
N_VALUES = len(arkit.LIVELINK_UDP_ORDER) + len(arkit.LIVELINK_POSE)
_VALUES = struct.Struct(f">B{N_VALUES}f")


def _rate(rate: float) -> tuple[int, int]:
    f = Fraction(float(rate)).limit_denominator(1001)
    return f.numerator, f.denominator


def livelink_packet(frame: int, values, *, subject: str = "facemocap",
                    device_id: str | None = None, rate: float = 60.0) -> bytes:
    """One Live Link Face UDP packet.

    Parameters
    ----------
    frame : int
        Frame number (int32).
    values : (61,) float
        The 52 curves in :data:`facemocap_jax.arkit.LIVELINK_UDP_ORDER`, then the nine
        :data:`facemocap_jax.arkit.LIVELINK_POSE` angles (radians).
    subject : str
        The Live Link subject name.
    device_id : str, optional
        "$" + a 36-character UUID (default: a new one).
    rate : float
        Frames per second (sent as a fraction, e.g. 60/1 or 60000/1001).

    Returns
    -------
    bytes
    """
    v = np.asarray(values, np.float32).reshape(-1)
    if v.shape != (N_VALUES,):
        raise ValueError(f"values must have {N_VALUES} entries, got {v.shape[0]}")
    dev = device_id or "$" + str(uuid.uuid4())
    if len(dev) != 37 or not dev.startswith("$"):
        raise ValueError(f"device_id must be '$' + a 36-character UUID, got {dev!r}")
    name = subject.encode("utf-8")
    num, den = _rate(rate)
    return (struct.pack("<I", VERSION) + dev.encode("ascii") + struct.pack(">i", len(name))
            + name + struct.pack(">ifii", int(frame), 0.0, num, den) + _VALUES.pack(N_VALUES, *v))


class LiveLinkSink(Sink):
    """Send each frame's curves and head angles to a Live Link Face receiver (Unreal's Live
    Link, port 11111 by default) over UDP.

    Parameters
    ----------
    host, port : str, int
        Where to send; a host name is looked up once, here
        (:func:`~facemocap_jax.live.sources.resolve`).
    rate : float
        The stream's frames per second.
    subject : str
        The Live Link subject name.
    """

    def __init__(self, host: str, port: int, *, rate: float = 60.0, subject: str = "facemocap"):
        family, self.target = resolve(host, port, "livelink sink")  # once: not per frame
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.device_id = "$" + str(uuid.uuid4())
        name = subject.encode("utf-8")
        num, den = _rate(rate)
        self._head = (struct.pack("<I", VERSION) + self.device_id.encode("ascii")
                      + struct.pack(">i", len(name)) + name)
        self._rate = (num, den)
        self._values = np.zeros(N_VALUES, np.float32)
        self.address = f"livelink {netloc(host, port)} subject {subject!r}"

    @classmethod
    def from_url(cls, url: str, solver) -> LiveLinkSink:
        if solver.arkit_map is None:
            raise ValueError("livelink sink: the calibration's bank does not map onto ARKit "
                             "curves (facemocap_jax.arkit.find_arkit_map found no map)")
        host, port = parse_host_port(urlsplit(url).netloc, "livelink sink")
        return cls(host, port, rate=solver.rate, subject=query(url).get("subject", "facemocap"))

    def packet(self, frame) -> bytes:
        """The packet of a :class:`~facemocap_jax.live.LiveFrame`."""
        v = self._values
        v[:52] = frame.curves  # arkit.NAMES order = LIVELINK_UDP_ORDER
        v[52:55] = frame.head_angles if frame.valid else (0.0, 0.0, 0.0)
        return (self._head + struct.pack(">ifii", frame.frame, 0.0, *self._rate)
                + _VALUES.pack(N_VALUES, *v.tolist()))

    def send(self, frame) -> None:
        try:
            self.sock.sendto(self.packet(frame), self.target)
        except OSError:
            pass

    def close(self) -> None:
        self.sock.close()
