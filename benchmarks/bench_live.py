"""Live solving: per-frame latency of ``LiveSolver.push`` and OSC -> Live Link end to end.

    python benchmarks/bench_live.py [--quick] [--abuse]

Rows (issue 19):

- ``live push``: the per-frame solve (stabilize + targets + solve + curves, one program) of the
  default solver (``fm.Hybrid``) with ICT-FaceKit shapes53 and the 41 AnimFace markers,
  calibrated on the AnimFace Jaw take (``fm.animface_ict_map()``, ``mpeg4.ANIMFACE_RIGID``,
  ``fm.ANIMFACE_SCALE_PAIRS``), pushed frame by frame: p50 (``ours_ms``) and p99 (note), target
  p99 <= 1 ms. Without the data folder: the synthetic bank (the row says so).
- ``live e2e``: ``facemocap live`` (``python -m facemocap_jax._cli_live``, a subprocess) with an
  OSC source and a Live Link sink on loopback, fed at 60 and 120 Hz by a Python client that
  times each frame from its OSC send to the Live Link packet of the same frame number; the
  reference is an echo server (a subprocess answering each OSC packet with an empty Live Link
  packet of that frame number) timed by the same client in the same run. Target: no drops and
  p99 within 1 ms of the echo's.

- ``live abuse`` (issue 30; :func:`abuse_rows`): what ``facemocap live`` still answers, and how
  fast SIGINT ends it, when a sender misbehaves: ``flood`` (datagrams as fast as loopback takes
  them, then 60 good frames at 60 Hz; and SIGINT sent in the middle of a second flood),
  ``restart`` (60 frames, one frame number 2^31 - 1, then a sender that starts again at 0),
  ``junk`` (3,000 bad datagrams, python-osc warnings among them, with a stderr pipe nobody
  reads, then 60 good frames), ``slow DNS`` (in process: a sink opened on a name whose lookup
  takes 0.5 s, a resolver stub, then 60 frames) and ``idle viewers`` (in process: 100 TCP
  connections that send nothing and 20 websocket handshakes that never read, against the
  viewer: pages accepted / refused, threads and RSS added, idle connections closed). ``ours_ms``
  is the p50 latency of the good frames answered (or the per-frame send time), the note says
  how many were answered and the stop time.

``--quick`` (a smoke run): the synthetic bank, 200 push frames and 120 streamed frames at 120 Hz
only (else 1,200 push frames and 10 s of stream at 60 and at 120 Hz); of the abuse rows the flood
(20,000 datagrams, else 300,000), slow DNS and idle viewers (a 1 s open timeout) only.
``--abuse``: the abuse rows only.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _harness import REPO, data_dir, note, print_table, row

import facemocap_jax as fm
from facemocap_jax import mpeg4

_ECHO = r"""
import socket, struct, sys
from pythonosc.osc_message import OscMessage
rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
rx.bind(("127.0.0.1", int(sys.argv[1])))
tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
to = ("127.0.0.1", int(sys.argv[2]))
head = struct.pack("<I", 6) + b"$" + b"0" * 36 + struct.pack(">i", 4) + b"echo"
print("listening", flush=True)
while True:
    data = rx.recv(65536)
    frame = OscMessage(data).params[0]
    tx.sendto(head + struct.pack(">ifiiB", frame, 0.0, 60, 1, 0), to)
"""


def _calibration(quick: bool):
    root = data_dir()
    ict = None if root is None else root / "ict" / "ict_facekit_face.npz"
    if not quick and ict is not None and ict.is_file() and (root / "mocap").is_dir():
        bank = fm.databank_from_ict(ict, bank="shapes53")
        take = fm.datasets.load_animface(root, take="Jaw")
        cal = fm.calibrate(take, bank, marker_map=fm.animface_ict_map(),
                           rigid=mpeg4.ANIMFACE_RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
        return cal, take, "ICT shapes53, 41 AnimFace markers"
    face = fm.datasets.synthetic_face()
    bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
    take = fm.datasets.synthetic_take(n_frames=600, face=face, noise=0.01).take
    return fm.calibrate(take, bank), take, "synthetic bank" + ("" if quick else
                                                              " (no data folder)")


def _frames(take, cal):
    idx = [take.names.index(n) for n in cal.alignment.markers]
    return np.asarray(take.positions)[:, idx]


def push_rows(cal, take, what, quick: bool) -> list[dict]:
    from facemocap_jax.live import LiveSolver

    t0 = time.perf_counter()
    live = LiveSolver(cal, rate=take.rate)
    compile_s = time.perf_counter() - t0
    x = _frames(take, cal)
    n = 200 if quick else 1_200
    lat = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        live.push(x[i % len(x)], i)
        lat[i] = time.perf_counter() - t0
    p50, p99 = np.percentile(lat[20:], [50, 99]) * 1e3
    k = cal.n_shapes
    return [row("live push", f"{what}, K={k} J={len(cal.basis_names)}", compile_s, p50,
                target_text="p99<=1ms", met=bool(p99 <= 1.0),
                note=f"p99 {p99:.3f} ms over {n - 20} frames, {type(cal.solver).__name__}; "
                     f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
                p99_ms=float(p99))]


def _stream(port_in: int, rx: socket.socket, x: np.ndarray, rate: float, n: int,
            start: int = 0):
    """Send ``n`` frames (numbers ``start``, ``start + 1``, ...) at ``rate`` Hz; the per-frame
    latencies (s) of what came back (NaN: never came back)."""
    from facemocap_jax.live.osc import markers_message

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    msgs = [markers_message(start + i, x[i % len(x)]) for i in range(n)]
    sent = np.full(n, np.nan)
    got = np.full(n, np.nan)
    rx.setblocking(False)
    t0 = time.perf_counter()
    name_at = None
    for i in range(n):
        due = t0 + i / rate
        while True:  # receive while waiting for the next send
            now = time.perf_counter()
            if now >= due:
                break
            try:
                data = rx.recv(65536)
            except BlockingIOError:
                time.sleep(min(2e-4, due - now))
                continue
            name_at = name_at or 45 + struct.unpack(">i", data[41:45])[0]
            f = struct.unpack(">i", data[name_at:name_at + 4])[0] - start
            if 0 <= f < n:
                got[f] = time.perf_counter()
        sent[i] = time.perf_counter()
        tx.sendto(msgs[i], ("127.0.0.1", port_in))
    end = time.perf_counter() + 1.0
    while time.perf_counter() < end and np.isnan(got).any():
        try:
            data = rx.recv(65536)
        except BlockingIOError:
            time.sleep(2e-4)
            continue
        name_at = name_at or 45 + struct.unpack(">i", data[41:45])[0]
        f = struct.unpack(">i", data[name_at:name_at + 4])[0] - start
        if 0 <= f < n:
            got[f] = time.perf_counter()
    tx.close()
    return got - sent


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _start(cmd, env) -> subprocess.Popen:
    p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    line = p.stdout.readline()
    if "listening" not in line:
        p.kill()
        raise RuntimeError(f"{cmd[:3]} did not start: {line}{p.stderr.read()}")
    return p


def _cli_env() -> dict:
    """The environment of a ``facemocap live`` subprocess: this checkout first on PYTHONPATH."""
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))


def _any_mapping(cal) -> dict | None:
    """None for a bank with ARKit names; else (the synthetic bank) any curve -> shape map."""
    if fm.arkit.find_arkit_map(cal.basis_names) is not None:
        return None
    return {c: [n] for c, n in zip(fm.arkit.NAMES, cal.basis_names[:cal.n_shapes])}


def _cli_inputs(cal, tmp) -> tuple[Path, list[str]]:
    """The calibration written in ``tmp`` and the ``--mapping`` arguments it needs (if any)."""
    path = Path(tmp) / "cal.npz"
    fm.save_calibration(cal, path)
    mapping = _any_mapping(cal)
    if mapping is None:
        return path, []
    mp = Path(tmp) / "mapping.json"
    mp.write_text(json.dumps(mapping))
    return path, ["--mapping", str(mp)]


def e2e_rows(cal, take, what, quick: bool) -> list[dict]:
    env = _cli_env()
    x = _frames(take, cal)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        path, extra = _cli_inputs(cal, tmp)
        for rate in (120.0,) if quick else (60.0, 120.0):  # the smoke run: one rate
            n = 120 if quick else int(10 * rate)
            res = {}
            for kind in ("echo", "live"):
                rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
                rx.bind(("127.0.0.1", 0))
                port = _free_port()
                if kind == "echo":
                    cmd = [sys.executable, "-c", _ECHO, str(port), str(rx.getsockname()[1])]
                else:
                    cmd = [sys.executable, "-m", "facemocap_jax._cli_live", "--calibration",
                           str(path), "--source", f"osc://127.0.0.1:{port}", "--send",
                           f"livelink://127.0.0.1:{rx.getsockname()[1]}", "--rate", str(rate),
                           *extra]
                t0 = time.perf_counter()
                proc = _start(cmd, env)
                start_s = time.perf_counter() - t0
                try:
                    _stream(port, rx, x, rate, 30)  # warm up (first frames, caches)
                    lat = _stream(port, rx, x, rate, n, start=30)
                finally:
                    proc.terminate()
                    proc.wait(5)
                    rx.close()
                res[kind] = (lat, start_s)
            live, echo = res["live"][0], res["echo"][0]
            drops = int(np.isnan(live).sum())
            lp50, lp99 = np.nanpercentile(live, [50, 99]) * 1e3
            ep50, ep99 = np.nanpercentile(echo, [50, 99]) * 1e3
            out.append(row("live e2e", f"OSC->LiveLink {rate:g} Hz, {what}", res["live"][1],
                           lp50, "echo server", ep50,
                           target_text="p99<=echo+1ms, 0 drops",
                           met=bool(drops == 0 and lp99 <= ep99 + 1.0),
                           note=f"p99 {lp99:.3f} ms vs echo {ep99:.3f} ms; {drops} of {n} "
                                f"frames dropped (echo {int(np.isnan(echo).sum())}); load "
                                f"average {os.getloadavg()[0]:.1f}",
                           p99_ms=float(lp99), ref_p99_ms=float(ep99), drops=drops))
    return out


# ----------------------------------------------------------------------------------------------
# under abuse (issue 30)


def _messages(x0: np.ndarray, frames):
    """Marker datagrams for these frame numbers (one message, its frame field patched)."""
    from facemocap_jax.live.osc import markers_message

    base = markers_message(0, x0)
    at = len(base) - 4 - 4 * x0.size
    head, tail = base[:at], base[at + 4:]
    for f in frames:
        yield head + struct.pack(">i", int(f)) + tail


def _stop(proc: subprocess.Popen) -> tuple[float, str]:
    """SIGINT, then seconds until the stats line and the exit (inf: not within 20 s)."""
    import select
    import signal

    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    line = ""
    if select.select([proc.stdout], [], [], 20)[0]:
        line = proc.stdout.readline()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        return float("inf"), line
    return time.perf_counter() - t0, line


def _stat(line: str, name: str) -> int:
    try:
        return int(line.split(f"{name} ", 1)[1].split(",", 1)[0].split(" ", 1)[0])
    except (IndexError, ValueError):
        return -1


class _Session:
    """``facemocap live`` (OSC in, Live Link out) for one abuse case; stderr is a pipe that is
    never read (as a supervisor that forgot it would leave it)."""

    def __init__(self, path, extra, env):
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.rx.bind(("127.0.0.1", 0))
        self.port = _free_port()
        self.proc = _start([sys.executable, "-m", "facemocap_jax._cli_live", "--calibration",
                            str(path), "--source", f"osc://127.0.0.1:{self.port}", "--send",
                            f"livelink://127.0.0.1:{self.rx.getsockname()[1]}", *extra], env)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, data: bytes) -> None:
        try:
            self.tx.sendto(data, ("127.0.0.1", self.port))
        except OSError:  # ENOBUFS under a flood
            pass

    def good(self, x, start: int, n: int = 60):
        return _stream(self.port, self.rx, x, 60.0, n, start=start)

    def stop(self):
        took, line = _stop(self.proc)
        self.rx.close()
        self.tx.close()
        return took, line


def _answered_row(case, lat, took, line, extra_note, **extra):
    n = len(lat)
    ok = int(np.isfinite(lat).sum())
    p50, p99 = (np.nanpercentile(lat, [50, 99]) * 1e3) if ok else (float("nan"),) * 2
    return row("live abuse", case, float("nan"), float(p50),
               target_text="answered, stop<=1s", met=bool(ok >= 0.9 * n and took <= 1.0),
               note=f"{ok} of {n} good frames answered after it (p99 {p99:.1f} ms); SIGINT -> "
                    f"exit {took:.2f} s; {extra_note}; stats: {line.strip()[7:]}; load average "
                    f"{os.getloadavg()[0]:.1f}",
               answered=ok, of=n, stop_s=float(took), p99_ms=float(p99), **extra)


def _flood(sess, x0, count: int, start: int, until=None) -> tuple[int, float]:
    """Send up to ``count`` datagrams as fast as possible: (sent, seconds)."""
    t0 = time.perf_counter()
    sent = 0
    for m in _messages(x0, range(start, start + count)):
        sess.send(m)
        sent += 1
        if until is not None and until.is_set():
            break
    return sent, time.perf_counter() - t0


def _junk(n: int) -> list[bytes]:
    from pythonosc.osc_message_builder import OscMessageBuilder

    from facemocap_jax.live.osc import curves_message

    b = OscMessageBuilder("/facemocap/markers")
    b.add_arg(1, "i")
    warn = b.build().dgram.replace(b",i\x00\x00", b",i" + b"x" * 250 + b"\x00" * 4)
    rng = np.random.default_rng(0)
    kinds = [warn, b"#bundle\x00" + bytes(rng.integers(0, 256, 40, np.uint8)),
             bytes(rng.integers(0, 256, 200, np.uint8)), curves_message(1, np.zeros(52))]
    return [kinds[i % len(kinds)] for i in range(n)]


def _slow_dns_row(cal, take) -> dict:
    """A sink opened on a name whose lookup takes 0.5 s (a getaddrinfo stub), then 60 frames
    through session.run: the lookup is paid once, at open."""
    import threading

    from facemocap_jax.live import LiveSolver
    from facemocap_jax.live.livelink import LiveLinkSink
    from facemocap_jax.live.session import run
    from facemocap_jax.live.sources import Packet, now

    real = socket.getaddrinfo
    calls = []

    def slow(host, port, *a, **kw):
        if host == "slow-dns.test":
            calls.append(host)
            time.sleep(0.5)
            return real("127.0.0.1", port, *a, **kw)
        return real(host, port, *a, **kw)

    class Frames:
        rate, address, finished = 60.0, "frames", False

        def __init__(self, x):
            self.x, self.i = x, 0

        def recv(self, timeout):
            if self.i >= len(self.x):
                self.finished = True
                return []
            self.i += 1
            return [Packet(self.i - 1, self.x[self.i - 1], now())]

    live = LiveSolver(cal, rate=60.0, mapping=_any_mapping(cal))
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2)
    socket.getaddrinfo = slow
    try:
        t0 = time.perf_counter()
        sink = LiveLinkSink("slow-dns.test", rx.getsockname()[1])
        open_s = time.perf_counter() - t0
        x = _frames(take, cal)[:60]
        t0 = time.perf_counter()
        stats = run(live, Frames(x), [sink], stop=threading.Event())
        run_s = time.perf_counter() - t0
    finally:
        socket.getaddrinfo = real
    got = 0
    try:
        while got < 60:
            rx.recv(65536)
            got += 1
    except TimeoutError:
        pass
    rx.close()
    sink.close()
    p50, _ = stats.percentiles()
    return row("live abuse", "slow DNS (0.5 s lookups), 60 frames", open_s, p50,
               target_text="60/60, 1 lookup", met=bool(got == 60 and len(calls) == 1),
               note=f"{got} of 60 frames received in {run_s:.2f} s after the sink opened in "
                    f"{open_s:.2f} s; {len(calls)} lookup(s); in process, a resolver stub",
               answered=got, of=60, lookups=len(calls))


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _idle_viewers_row(cal, open_timeout: float | None = None) -> dict:
    """100 TCP connections that send nothing and 20 websocket handshakes that never read."""
    import threading

    from facemocap_jax.live import LiveSolver
    from facemocap_jax.live._view import OPEN_TIMEOUT, ViewSink

    live = LiveSolver(cal, rate=60.0)
    open_timeout = OPEN_TIMEOUT if open_timeout is None else open_timeout
    sink = ViewSink(live, "127.0.0.1", 0, open_timeout=open_timeout)
    th0, rss0 = threading.active_count(), _rss_mb()
    codes = []
    pages = []
    for _ in range(20):
        s = socket.create_connection(("127.0.0.1", sink.port), timeout=10)
        s.sendall((f"GET /ws?token={sink.token} HTTP/1.1\r\nHost: 127.0.0.1:{sink.port}\r\n"
                   "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
                   "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n").encode())
        try:
            head = s.recv(64)
            codes.append(int(head.split(b" ", 2)[1]) if head else 0)
        except (OSError, IndexError, ValueError):
            codes.append(0)
        pages.append(s)  # kept open, never read again
    idle = [socket.create_connection(("127.0.0.1", sink.port)) for _ in range(100)]
    time.sleep(0.5)
    th1, rss1 = threading.active_count(), _rss_mb()
    msg_frame = live.push(np.asarray(cal.alignment.reference, np.float32), 0)[0]
    t0 = time.perf_counter()
    for _ in range(1000):
        sink.send(msg_frame)
    send_ms = (time.perf_counter() - t0)  # 1000 sends: seconds = ms per send
    time.sleep(open_timeout + 1.0)
    closed = 0
    for s in idle:
        s.settimeout(0.01)
        try:
            closed += s.recv(1) == b""
        except OSError:
            pass
    th2 = threading.active_count()
    t0 = time.perf_counter()
    sink.close()
    close_s = time.perf_counter() - t0
    for s in idle + pages:
        s.close()
    return row("live abuse", "idle viewers: 100 TCP + 20 websockets", float("nan"),
               send_ms, target_text="<=8 pages, bounded",
               met=bool(codes.count(101) <= 8 and closed == 100),
               note=f"handshakes: {codes.count(101)} accepted, {codes.count(503)} refused 503, "
                    f"{len(codes) - codes.count(101) - codes.count(503)} cut; +{th1 - th0} "
                    f"threads and +{rss1 - rss0:.0f} MB RSS with all open, +{th2 - th0} threads "
                    f"after the {open_timeout:g} s open timeout; {closed} of 100 idle "
                    f"connections closed by the server; send() {send_ms * 1e3:.1f} us a frame "
                    f"with 8 pages not reading; close {close_s:.2f} s",
               accepted=codes.count(101), refused=codes.count(503), idle_closed=closed)


def abuse_rows(cal, take, what, quick: bool) -> list[dict]:
    """The abuse cases of issue 30 (flood, restart, junk, slow DNS, idle viewers)."""
    import threading

    env = _cli_env()
    x = _frames(take, cal)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        path, extra = _cli_inputs(cal, tmp)
        count = 20_000 if quick else 300_000
        # flood, then good frames
        sess = _Session(path, extra, env)
        sess.good(x, 0, 30)  # warm up
        sent, secs = _flood(sess, x[0], count, 1_000)
        lat = sess.good(x, 1_000 + count + 10)
        took, line = sess.stop()
        out.append(_answered_row(f"flood {sent} datagrams, {what}", lat, took, line,
                                 f"flood {sent / secs:,.0f} datagrams/s for {secs:.1f} s",
                                 flood_rate=sent / secs))
        if quick:  # the smoke run: one session (each costs a startup)
            out += [_slow_dns_row(cal, take), _idle_viewers_row(cal, open_timeout=1.0)]
            return out
        # SIGINT in the middle of a flood
        sess = _Session(path, extra, env)
        done = threading.Event()
        th = threading.Thread(target=_flood, args=(sess, x[0], 10**7, 0, done), daemon=True)
        th.start()
        time.sleep(1.0)
        took, line = _stop(sess.proc)
        done.set()
        th.join(5)
        sess.rx.close()
        sess.tx.close()
        out.append(row("live abuse", f"SIGINT during a flood, {what}", float("nan"),
                       took * 1e3, target_text="stop<=1s", met=bool(took <= 1.0),
                       note=f"SIGINT -> stats line and exit {took:.2f} s (ours_ms: that, in "
                            f"ms); stats: {line.strip()[7:]}", stop_s=float(took)))
        # restart: 2^31 - 1, then a sender starting again at 0
        sess = _Session(path, extra, env)
        first = sess.good(x, 0)
        for m in _messages(x[0], [2**31 - 1]):
            sess.send(m)
        lat = sess.good(x, 0)
        took, line = sess.stop()
        out.append(_answered_row(f"restart (2^31-1, then 0), {what}", lat, took, line,
                                 f"{int(np.isfinite(first).sum())} of 60 before it"))
        # junk with an unread stderr pipe
        sess = _Session(path, extra, env)
        sess.good(x, 0, 30)
        for m in _junk(3_000):
            sess.send(m)
        lat = sess.good(x, 100)
        took, line = sess.stop()
        out.append(_answered_row(f"junk 3000 datagrams, {what}", lat, took, line,
                                 "python-osc warnings among them, stderr an unread pipe"))
    out.append(_slow_dns_row(cal, take))
    out.append(_idle_viewers_row(cal))
    return out


def rows(quick: bool = False) -> list[dict]:
    """The push latency row, the two end-to-end rows and the abuse rows."""
    cal, take, what = _calibration(quick)
    out = push_rows(cal, take, what, quick)
    out += e2e_rows(cal, take, what, quick)
    out += abuse_rows(cal, take, what, quick)
    note("live rows: measured on a machine shared with other sessions (see the load average "
         "in each note); p99 latencies there include other processes' time slices")
    return out


def main():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--abuse", action="store_true", help="the abuse rows only")
    a = ap.parse_args()
    if a.abuse:
        cal, take, what = _calibration(a.quick)
        print_table(abuse_rows(cal, take, what, a.quick))
    else:
        print_table(rows(a.quick))


if __name__ == "__main__":
    main()
