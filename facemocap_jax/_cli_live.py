"""``facemocap live``: solve a live marker stream with a calibration and stream the result.

::

    facemocap live --calibration cal.npz --source osc://127.0.0.1:9000|replay:take.c3d[?speed=N]
        --send livelink://127.0.0.1:11111 [--send osc://HOST:PORT] [--view [HOST:PORT]]
        [--filter one-euro] [--rate HZ] [--max-latency MS]

Prints one line containing ``listening`` once it accepts frames, and on SIGINT or SIGTERM (or
the end of a replay) one ``stats:`` line (frames, dropped, late, malformed, short,
unknown_address, all_nan, out_of_order, repeated, errors, stale, restarts, latency p50/p99)
within a second. Skipped packets are counted, never logged one by one: stderr gets at most one
``skipped in the last 10 s: ...`` line per 10 s, written by a thread of its own (a stderr pipe
nobody reads cannot block the loop). Bad input (a missing calibration, an unknown URL scheme) is
one line on stderr, exit status 2.
Run it as ``python -m facemocap_jax._cli_live`` too.
"""

from __future__ import annotations

import argparse
import os
import queue
import signal
import sys
import threading

__all__ = ["add_parser", "main"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``live`` subcommand to ``facemocap``'s subparsers (sets ``func=main``)."""
    p = subparsers.add_parser("live", help="solve a live marker stream (OSC, replay) and send "
                              "curves to Live Link, OSC and a browser view")
    _options(p)
    p.set_defaults(func=main)
    return p


def _options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", required=True, help="a calibration (.npz, facemocap "
                   "calibrate)")
    p.add_argument("--source", required=True, help="osc://HOST:PORT (/facemocap/markers: int "
                   "frame, 3M floats) or replay:PATH[?speed=N][&loop=1]")
    p.add_argument("--send", action="append", default=[], metavar="URL",
                   help="livelink://HOST:PORT[?subject=NAME] or osc://HOST:PORT "
                   "(/facemocap/curves); repeatable")
    p.add_argument("--view", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                   help="serve the live viewer page (default 127.0.0.1:8765)")
    p.add_argument("--filter", choices=["one-euro"], help="smooth the output (One Euro filter)")
    p.add_argument("--mapping", metavar="JSON", help="ARKit curve -> bank shapes, a JSON object "
                   "{\"jawOpen\": [\"jaw_open\"], ...} (default: the bank's own names, e.g. ICT "
                   "shapes53)")
    p.add_argument("--rate", type=float, help="the stream's frames per second (default: the "
                   "replay's rate, else 60)")
    p.add_argument("--max-frames", type=int, help="stop after this many frames")
    p.add_argument("--max-latency", type=float, default=100.0, metavar="MS",
                   help="a frame that waited longer than this while a newer one is queued is "
                   "skipped (counted stale; the newest frame is always solved; default 100)")


def main(args) -> int:
    """Run ``facemocap live`` with parsed arguments; returns the exit status."""
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    source = solver = None
    sinks = []
    try:
        try:
            from .calibration import load_calibration
            from .live import LiveSolver
            from .live.registry import open_sink, open_source
            from .live.sources import parse_host_port

            if args.rate is not None and not args.rate > 0:
                raise ValueError(f"--rate must be > 0, got {args.rate}")
            if not args.max_latency > 0:
                raise ValueError(f"--max-latency must be > 0 ms, got {args.max_latency}")
            if args.max_frames is not None and args.max_frames < 1:
                raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
            if args.view is not None:
                parse_host_port(args.view, "--view")
            cal = load_calibration(args.calibration)
            source = open_source(args.source, tuple(cal.alignment.markers))
            rate = args.rate or source.rate or 60.0
            solver = LiveSolver(cal, rate=rate, filter=args.filter,
                                mapping=None if args.mapping is None else _mapping(args.mapping))
            urls = list(args.send) + ([f"view://{args.view}"] if args.view is not None else [])
            for url in urls:
                sinks.append(open_sink(url, solver))
        except (ValueError, OSError) as err:
            print(f"facemocap live: error: {err}", file=sys.stderr, flush=True)
            return 2
        from .live.session import Stats, run

        print(f"listening: {source.address} at {rate:g} Hz -> "
              + (", ".join(s.address for s in sinks) or "no sinks"), flush=True)
        stats = Stats(rate=rate)
        run(solver, source, sinks, stop=stop, stats=stats, max_frames=args.max_frames,
            max_age=args.max_latency / 1e3, log=_stderr_lines())
        print(stats.line(), flush=True)
        return 0
    finally:
        for s in sinks:
            _close(s)
        if source is not None:
            _close(source)
        for s, h in old.items():
            signal.signal(s, h)


def _mapping(path: str) -> dict:
    import json

    from ._files import _read_path

    p = _read_path(path, "--mapping")
    try:
        m = json.loads(p.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"--mapping {path!r} is not JSON: {err}") from None
    if not isinstance(m, dict):
        raise ValueError(f"--mapping must hold a JSON object, got {type(m).__name__}")
    return m


def _stderr_lines():
    """``log(line)``: queue a line for a daemon thread that writes it to stderr (a full queue
    drops it), so a stderr pipe nobody reads blocks that thread only, never the loop."""
    q: queue.Queue = queue.Queue(maxsize=16)

    def write():
        while True:
            line = q.get()
            try:
                print(f"facemocap live: {line}", file=sys.stderr, flush=True)
            except (OSError, ValueError):
                return

    threading.Thread(target=write, daemon=True, name="facemocap-live-log").start()

    def log(line: str) -> None:
        try:
            q.put_nowait(line)
        except queue.Full:
            pass

    return log


def _close(thing) -> None:
    """Close a source or sink, giving up after half a second (the stats line is out)."""
    t = threading.Thread(target=thing.close, daemon=True)
    t.start()
    t.join(timeout=0.5)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="facemocap live", description=__doc__.split("\n\n")[0])
    _options(p)
    return p


if __name__ == "__main__":
    _rc = main(_parser().parse_args())
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_rc)  # no interpreter teardown (JAX's takes ~0.5 s): the signal ends it at once
