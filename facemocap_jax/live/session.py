"""The live loop: source -> :class:`~facemocap_jax.live.LiveSolver` -> sinks, with counters.

What ``facemocap live`` runs. Every packet is checked before it reaches the solver: malformed
or short packets, unknown addresses, all-NaN frames, out-of-order and repeated frame numbers are
counted (:class:`Stats`) and skipped; nothing a sender does can stop the loop.

Under abuse (docs/live.md, "Under abuse"):

* **Newest frame wins.** Of the frames one receive returns, the newest is always solved; an
  older one is solved only if the newest would still be answered within ``max_age`` seconds of
  its arrival after solving it and the frames between (at the running mean cost of a frame),
  else it is counted ``stale`` and skipped. A flood therefore costs one solve per receive, not a
  backlog, and ``stop`` is checked between any two packets.
* **Restarts.** A frame number more than ``restart`` frames (default one second's worth) behind
  the last solved one, or more than an hour's worth ahead of it, starts a new stream: the solver
  is reset (:meth:`LiveSolver.reset`: held pose, filter), the frame is solved and ``restarts``
  counts it. Smaller backward steps are ``out_of_order`` (UDP reordering) or ``repeated``.
* **Logs** are rate-limited: ``log`` (if given) gets at most one line per ``log_every``
  seconds saying what was skipped since the last line; nothing is written per packet.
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
        Holes in the solved frame numbers: frames the sender skipped, or that were ``stale``
        here (a restart counts none).
    late : int
        Frames whose latency exceeded one frame period (``1 / rate``).
    malformed, short, unknown_address, all_nan, out_of_order, repeated : int
        Packets skipped, by reason.
    stale : int
        Frames skipped because a newer frame had arrived and they had waited longer than
        ``max_age`` (:func:`run`).
    restarts : int
        Frame-number jumps taken as a new stream (:func:`run`).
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
    stale: int = 0
    restarts: int = 0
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
        skipped = ", ".join(f"{k} {v}" for k, v in self.skipped().items())
        return (f"stats: frames {self.frames}, dropped {self.dropped}, late {self.late}, "
                f"{skipped}, restarts {self.restarts}, "
                f"latency p50 {p50:.3f} ms p99 {p99:.3f} ms")

    def skipped(self) -> dict[str, int]:
        """The skip counters by name (what the rate-limited log line reports)."""
        return {k: getattr(self, k) for k in SKIPPED}


#: The counters of packets skipped (Stats attributes).
SKIPPED = ("malformed", "short", "unknown_address", "all_nan", "out_of_order", "repeated",
           "errors", "stale")
#: A forward jump of more than this many seconds' worth of frames is a new stream too.
FORWARD_RESTART_SECONDS = 3600.0


def run(solver, source: Source, sinks, *, stop: threading.Event | None = None,
        stats: Stats | None = None, poll: float = 0.05, max_frames: int | None = None,
        max_age: float = 0.1, restart: int | None = None, log=None,
        log_every: float = 10.0) -> Stats:
    """Solve a source's frames and send them to the sinks until ``stop`` is set (or a finite
    source has finished, or ``max_frames`` were sent).

    Parameters
    ----------
    solver : LiveSolver
    source : Source
    sinks : sequence of Sink
    stop : threading.Event, optional
        Set it (e.g. from a signal handler) to end the loop within ``poll`` seconds (plus one
        frame's solve).
    stats : Stats, optional
        Counters to update (default new ones).
    poll : float
        Seconds a receive waits before the loop checks ``stop``.
    max_frames : int, optional
    max_age : float
        The latency budget (seconds) of the newest frame of a receive: older frames of the
        same receive whose solve would push it past that are skipped (``stale``). The newest
        frame is always solved.
    restart : int, optional
        A frame number more than this many frames behind the last solved one starts a new
        stream (default ``round(solver.rate)``: one second).
    log : callable, optional
        ``log(line)`` gets at most one line per ``log_every`` seconds, when packets were skipped
        in that time (it should not block: the CLI's queues the line for a writer thread).
    log_every : float

    Returns
    -------
    Stats
    """
    stop = stop or threading.Event()
    stats = stats or Stats(rate=solver.rate)
    back = max(int(round(solver.rate)), 1) if restart is None else int(restart)
    ahead = int(FORWARD_RESTART_SECONDS * solver.rate)
    last = solver.last_frame
    source.max_age = max_age  # what the source may skip unread
    logged, seen = now(), stats.skipped()
    cost = 0.0  # seconds a frame takes (solve + sinks): a running mean, the first frame's first
    while not stop.is_set() and not source.finished:
        items = source.recv(poll)
        behind = _behind(items)
        newest = next((it for it in reversed(items) if isinstance(it, Packet)), None)
        for i, item in enumerate(items):
            if stop.is_set():
                break
            if isinstance(item, Reject):
                setattr(stats, item.kind, getattr(stats, item.kind) + 1)
                continue
            if not isinstance(item, Packet):
                stats.malformed += 1
                continue
            if behind[i] and now() - newest.received + (behind[i] + 1) * cost > max_age:
                stats.stale += 1  # solving it would make the newest frame late: it wins
                continue
            new_stream = False
            if last is not None:
                step = item.frame - last
                if -back <= step <= 0:
                    if step == 0:
                        stats.repeated += 1
                    else:
                        stats.out_of_order += 1
                    continue
                new_stream = step < -back or step > ahead
            if not np.isfinite(item.markers).any():
                stats.all_nan += 1
                continue
            if new_stream:
                solver.reset()
                stats.restarts += 1
                last = None
            t0 = now()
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
            dt = now() - t0
            cost = dt if not stats.frames else 0.8 * cost + 0.2 * dt
            stats.frames += 1
            stats.latency(now() - item.received)
            if max_frames is not None and stats.frames >= max_frames:
                return stats
        if log is not None and now() - logged >= log_every:
            logged, seen = _log(log, stats, seen, now() - logged), stats.skipped()
    return stats


def _behind(items: list) -> list[int]:
    """For each item, how many packets follow it in ``items`` (0: the newest, or a reject)."""
    out, n = [0] * len(items), 0
    for i in range(len(items) - 1, -1, -1):
        if isinstance(items[i], Packet):
            out[i] = n
            n += 1
    return out


def _log(log, stats: Stats, seen: dict, seconds: float) -> float:
    """One line of what was skipped since ``seen`` (nothing when nothing was); the time."""
    diff = {k: v - seen[k] for k, v in stats.skipped().items() if v != seen[k]}
    if diff:
        log(f"skipped in the last {seconds:.0f} s: "
            + ", ".join(f"{k} {v}" for k, v in diff.items()))
    return now()
