"""The live loop: source -> :class:`~facemocap_jax.live.LiveSolver` -> sinks, with counters.

What ``facemocap live`` runs. Every packet is checked before it reaches the solver: malformed
or short packets, unknown addresses, all-NaN frames, out-of-order and repeated frame numbers are
counted (:class:`Stats`) and skipped; nothing a sender does can stop the loop.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from .sources import Packet, Reject, Source, now

__all__ = ["Stats", "run"]

#: Latencies kept for the percentiles (the latest ones; memory stays flat).
LATENCY_WINDOW = 100_000


@dataclass
class Stats:
    """Counters of a live run.

    Attributes
    ----------
    frames : int
        Frames solved and sent.
    dropped : int
        Frame numbers skipped by the sender (holes in the increasing sequence).
    late : int
        Frames whose latency exceeded one frame period (``1 / rate``).
    malformed, short, unknown_address, all_nan, out_of_order, repeated : int
        Packets skipped, by reason.
    """

    rate: float = 60.0
    frames: int = 0
    dropped: int = 0
    late: int = 0
    malformed: int = 0
    short: int = 0
    unknown_address: int = 0
    all_nan: int = 0
    out_of_order: int = 0
    repeated: int = 0
    errors: int = 0
    _lat: np.ndarray = field(default_factory=lambda: np.zeros(LATENCY_WINDOW))
    _n: int = 0

    def latency(self, seconds: float) -> None:
        self._lat[self._n % LATENCY_WINDOW] = seconds
        self._n += 1
        if seconds > 1.0 / self.rate:
            self.late += 1

    def percentiles(self) -> tuple[float, float]:
        """(p50, p99) latency in ms (NaN before the first frame)."""
        m = min(self._n, LATENCY_WINDOW)
        if not m:
            return float("nan"), float("nan")
        p = np.percentile(self._lat[:m], [50, 99]) * 1e3
        return float(p[0]), float(p[1])

    def line(self) -> str:
        """The stats line."""
        p50, p99 = self.percentiles()
        return (f"stats: frames {self.frames}, dropped {self.dropped}, late {self.late}, "
                f"malformed {self.malformed}, short {self.short}, "
                f"unknown_address {self.unknown_address}, all_nan {self.all_nan}, "
                f"out_of_order {self.out_of_order}, repeated {self.repeated}, "
                f"errors {self.errors}, latency p50 {p50:.3f} ms p99 {p99:.3f} ms")


def run(solver, source: Source, sinks, *, stop: threading.Event | None = None,
        stats: Stats | None = None, poll: float = 0.05, max_frames: int | None = None) -> Stats:
    """Solve a source's frames and send them to the sinks until ``stop`` is set (or a finite
    source has finished, or ``max_frames`` were sent).

    Parameters
    ----------
    solver : LiveSolver
    source : Source
    sinks : sequence of Sink
    stop : threading.Event, optional
        Set it (e.g. from a signal handler) to end the loop within ``poll`` seconds.
    stats : Stats, optional
        Counters to update (default new ones).
    poll : float
        Seconds a receive waits before the loop checks ``stop``.
    max_frames : int, optional

    Returns
    -------
    Stats
    """
    stop = stop or threading.Event()
    stats = stats or Stats(rate=solver.rate)
    last = solver.last_frame
    while not stop.is_set() and not source.finished:
        for item in source.recv(poll):
            if isinstance(item, Reject):
                setattr(stats, item.kind, getattr(stats, item.kind) + 1)
                continue
            if not isinstance(item, Packet):
                stats.malformed += 1
                continue
            if last is not None and item.frame <= last:
                if item.frame == last:
                    stats.repeated += 1
                else:
                    stats.out_of_order += 1
                continue
            if not np.isfinite(item.markers).any():
                stats.all_nan += 1
                continue
            try:
                frame, _ = solver.push(item.markers, item.frame)
            except ValueError:  # e.g. a frame number beyond int32
                stats.malformed += 1
                continue
            except Exception:  # never let one frame end the stream
                stats.errors += 1
                continue
            if last is not None:
                stats.dropped += item.frame - last - 1
            last = item.frame
            for s in sinks:
                s.send(frame)
            stats.frames += 1
            stats.latency(now() - item.received)
            if max_frames is not None and stats.frames >= max_frames:
                return stats
            if stop.is_set():
                break
    return stats

