"""Live solving: per-frame latency of ``LiveSolver.push`` and OSC -> Live Link end to end.

    python benchmarks/bench_live.py [--quick]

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

``--quick`` (a smoke run): the synthetic bank, 200 push frames and 120 streamed frames at 120 Hz
only (else 1,200 push frames and 10 s of stream at 60 and at 120 Hz).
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


def e2e_rows(cal, take, what, quick: bool) -> list[dict]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    x = _frames(take, cal)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cal.npz"
        fm.save_calibration(cal, path)
        extra = []
        if fm.arkit.find_arkit_map(cal.basis_names) is None:  # the synthetic bank: any curves
            mp = Path(tmp) / "mapping.json"
            mp.write_text(json.dumps({c: [n] for c, n in zip(fm.arkit.NAMES,
                                                              cal.basis_names[:cal.n_shapes])}))
            extra = ["--mapping", str(mp)]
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


def rows(quick: bool = False) -> list[dict]:
    """The push latency row and the two end-to-end rows."""
    cal, take, what = _calibration(quick)
    out = push_rows(cal, take, what, quick)
    out += e2e_rows(cal, take, what, quick)
    note("live rows: measured on a machine shared with other sessions (see the load average "
         "in each note); p99 latencies there include other processes' time slices")
    return out


def main():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    print_table(rows(ap.parse_args().quick))


if __name__ == "__main__":
    main()
