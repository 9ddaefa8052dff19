"""``replay:PATH``: a take file pushed frame by frame at its rate (``?speed=N``, ``?loop=1``)."""

from __future__ import annotations

import time
from urllib.parse import unquote, urlsplit

import numpy as np

from .._names import names_hint
from ..subjects import resolve_subject
from .sources import Packet, Source, now, query

__all__ = ["ReplaySource"]


class ReplaySource(Source):
    """Replay a take (:func:`~facemocap_jax.load_markers`) as a live stream.

    Parameters
    ----------
    take : MarkerTake
        Must hold the calibration's markers (by name).
    markers : tuple of str
        The calibration's markers, in order.
    speed : float > 0
        Playback speed (2 = twice the take's rate).
    loop : bool
        Start again at the end (frame numbers keep increasing).
    """

    def __init__(self, take, markers: tuple[str, ...], *, speed: float = 1.0, loop: bool = False,
                 name: str = "take"):
        take = resolve_subject(take, markers, name=name)  # Vicon's Subject:Marker labels
        missing = [n for n in markers if n not in take.names]
        if missing:
            raise ValueError(f"replay: the take lacks markers of the calibration: "
                             f"{names_hint(missing, take.names)}")
        if not (np.isfinite(speed) and speed > 0):
            raise ValueError(f"replay: speed must be > 0, got {speed!r}")
        self._x = np.ascontiguousarray(np.asarray(take.positions)[:, list(take.index(list(markers)))],
                                       np.float32)
        self.rate = float(take.rate)
        self.speed = float(speed)
        self.loop = bool(loop)
        self.address = f"replay {name} ({take.n_frames} frames at {self.rate:g} Hz x {speed:g})"
        self._i = 0
        self._t0 = None

    @classmethod
    def from_url(cls, url: str, markers: tuple[str, ...]) -> ReplaySource:
        from ..io import load_markers

        path = unquote(urlsplit(url).path if url.startswith("replay://") else
                       url.split(":", 1)[1].split("?", 1)[0])
        q = query(url)
        try:
            speed = float(q.get("speed", "1"))
        except ValueError:
            raise ValueError(f"replay: speed must be a number, got {q.get('speed')!r}") from None
        if q.get("loop", "0") not in ("0", "1"):
            raise ValueError(f"replay: loop must be 0 or 1, got {q.get('loop')!r}")
        return cls(load_markers(path), markers, speed=speed, loop=q.get("loop") == "1",
                   name=path)

    def recv(self, timeout: float) -> list:
        n = len(self._x)
        if self._i >= n and not self.loop:
            self.finished = True
            return []
        if self._t0 is None:
            self._t0 = now()
        due = self._t0 + self._i / (self.rate * self.speed)
        wait = due - now()
        if wait > timeout:
            time.sleep(max(timeout, 0.0))
            return []
        if wait > 0:
            time.sleep(wait)
        i = self._i
        self._i += 1
        return [Packet(i, self._x[i % n], now())]
