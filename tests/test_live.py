"""Live solving: LiveSolver against the offline reconstruct, the One Euro filter against its
reference package, Live Link packets read by pylivelinkface, and ``facemocap live`` in a
subprocess (OSC in, Live Link out, bad packets, signals), the viewer in headless Chromium.

The small calibrations are made once per module on the embedded synthetic face (the
persistent compilation cache keeps the per-frame programs between runs); the real-take test
calibrates ICT shapes53 on an AnimFace take.
"""

from __future__ import annotations

import io
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from _compile import compile_log, compiled
from conftest import need_tool
from hypothesis import given, settings
from hypothesis import strategies as st

import facemocap_jax as fm
from facemocap_jax import arkit, mpeg4
from facemocap_jax.live import LiveSolver, OneEuro, _frame
from facemocap_jax.live.livelink import livelink_packet
from facemocap_jax.live.osc import OSCSource, markers_message
from facemocap_jax.live.sources import Packet, Reject

REPO = Path(__file__).resolve().parents[1]
#: ARKit curves for the synthetic bank's shapes (it has no ARKit names of its own).
SYNTH_MAP = {"jawOpen": ["jaw_open"], "mouthSmile_L": ["smile_L"], "mouthSmile_R": ["smile_R"],
             "browInnerUp": ["brow_raise"], "browDown_L": ["brow_frown"],
             "mouthPucker": ["lip_pucker"], "cheekPuff": ["cheek_puff"],
             "mouthStretch_L": ["mouth_stretch"], "mouthFrown_L": ["lip_corners_down"],
             "noseSneer_L": ["nose_wrinkle"]}


@pytest.fixture(scope="module")
def synth(face, bank):
    st = fm.datasets.synthetic_take(n_frames=160, seed=3, face=face, noise=0.01)
    return st.take


@pytest.fixture(scope="module")
def cal_lsq(synth, bank):
    return fm.calibrate(synth, bank, solver=fm.LSQ(constraint="box"))


@pytest.fixture(scope="module")
def cal_hybrid(synth, bank):
    """The default solver with its corrective field on (mix < 1): every layer of the hybrid."""
    return fm.calibrate(synth, bank, solver=fm.Hybrid(mix=0.6, ridge=0.01, symmetry=0.1))


@pytest.fixture(scope="module")
def live_hybrid(cal_hybrid):
    return LiveSolver(cal_hybrid, mapping=SYNTH_MAP)


@pytest.fixture(scope="module")
def live_lsq(cal_lsq):
    return LiveSolver(cal_lsq, mapping=SYNTH_MAP)


def _in_order(take, cal):
    idx = [take.names.index(n) for n in cal.alignment.markers]
    return np.asarray(take.positions)[:, idx]


def _with_gaps(take, rigid, frames):
    """The take with its rigid markers missing in ``frames``."""
    pos = np.array(take.positions)
    for n in rigid:
        pos[frames, take.names.index(n)] = np.nan
    return fm.MarkerTake(pos, take.names, take.rate)


# ----------------------------------------------------------------------------------------------
# the solver: the offline numbers, frame by frame


@pytest.mark.slow
@pytest.mark.parametrize("which", ["hybrid", "lsq"])
def test_push_equals_reconstruct(which, synth, cal_hybrid, cal_lsq, live_hybrid, live_lsq):
    cal, live = (cal_hybrid, live_hybrid) if which == "hybrid" else (cal_lsq, live_lsq)
    # missing face markers in some frames (the masked solve) and a few all-missing markers
    pos = np.array(synth.positions)
    rng = np.random.default_rng(0)
    face_cols = [synth.names.index(n) for n in cal.alignment.markers
                 if n not in cal.alignment.rigid]
    for t in range(5, 150, 7):
        pos[t, rng.choice(face_cols, 3, replace=False)] = np.nan
    take = fm.MarkerTake(pos, synth.names, synth.rate)
    rec = fm.reconstruct(take, cal)
    anim = rec.animation
    live.reset()
    x = _in_order(take, cal)
    out = [live.push(x[t], t)[0] for t in range(take.n_frames)]
    coef = np.stack([f.coefficients for f in out])
    assert coef.shape == tuple(anim.coefficients.shape)
    np.testing.assert_allclose(coef, np.asarray(anim.coefficients), atol=2e-5)
    np.testing.assert_array_equal([f.valid for f in out], np.asarray(anim.valid))
    np.testing.assert_array_equal([int(f.status) for f in out], np.asarray(anim.status))
    np.testing.assert_array_equal([int(f.normalize_status) for f in out],
                                  np.asarray(rec.normalize_status))
    np.testing.assert_allclose(np.stack([f.head_rotation for f in out]),
                               np.asarray(anim.head_rotation), atol=1e-5)
    np.testing.assert_allclose([f.fitness for f in out], np.asarray(anim.fitness), atol=1e-5)
    curves = arkit.to_arkit(anim, mapping=SYNTH_MAP).values
    # the curves are a linear map of the coefficients: the coefficients' float32 tolerance
    np.testing.assert_allclose(np.stack([f.curves for f in out]), curves, atol=2e-5)
    assert curves[:, arkit.NAMES.index("jawOpen")].max() > 0.1  # the curves move
    if which == "hybrid":
        assert cal.state.mix < 1 and len(out[0].corrective) > 6  # the field layer is there


@pytest.mark.slow
def test_push_many_equals_push(synth, cal_hybrid, live_hybrid):
    x = _in_order(_with_gaps(synth, cal_hybrid.alignment.rigid, [40, 41, 42]), cal_hybrid)
    live_hybrid.reset()
    one = [live_hybrid.push(x[t], 10 + t)[0] for t in range(len(x))]
    live_hybrid.reset()
    many = live_hybrid.push_many(x, np.arange(len(x)) + 10)
    np.testing.assert_allclose(many.weights, np.stack([f.weights for f in one]), atol=1e-6)
    np.testing.assert_allclose(many.curves, np.stack([f.curves for f in one]), atol=1e-6)
    np.testing.assert_array_equal(many.status, [int(f.status) for f in one])
    np.testing.assert_array_equal(many.normalize_status, [int(f.normalize_status) for f in one])
    assert (many.normalize_status[40:43] == fm.Status.interpolated).all()


@pytest.mark.slow
def test_short_gaps_hold_the_last_pose_long_ones_do_not(synth, cal_lsq, live_lsq):
    rigid = cal_lsq.alignment.rigid
    longest = int(np.floor(cal_lsq.alignment.max_gap * 60))  # 15 frames at 60 Hz
    short = list(range(50, 55))
    long_ = list(range(80, 80 + longest + 3))
    take = _with_gaps(synth, rigid, short + long_)
    x = _in_order(take, cal_lsq)
    live_lsq.reset()
    out = [live_lsq.push(x[t], t)[0] for t in range(take.n_frames)]
    st = np.array([int(f.normalize_status) for f in out])
    assert (st[short] == fm.Status.interpolated).all()
    for t in short:  # the pose of frame 49, the last fitted one
        np.testing.assert_allclose(out[t].head_rotation, out[49].head_rotation, atol=1e-6)
        assert out[t].valid
    assert (st[80:80 + longest] == fm.Status.interpolated).all()
    assert (st[80 + longest:80 + longest + 3] == fm.Status.too_few_rigid).all()
    assert not any(out[t].valid for t in range(80 + longest, 80 + longest + 3))
    assert np.all(out[80 + longest].weights == 0) and np.all(out[80 + longest].curves == 0)
    # offline interpolates across the short gap from both sides: equal away from the gaps
    rec = fm.reconstruct(take, cal_lsq)
    keep = np.setdiff1d(np.arange(take.n_frames), short + long_)
    np.testing.assert_allclose(np.stack([out[t].weights for t in keep]),
                               np.asarray(rec.animation.coefficients)[keep], atol=2e-5)


@pytest.mark.slow
def test_the_default_solver_compiles_nothing_after_the_first_frame(synth, bank):
    cal = fm.calibrate(synth.frames(0, 60), bank)  # fm.Hybrid(), all settings by CV
    assert type(cal.solver) is fm.Hybrid
    live = LiveSolver(cal)
    x = _in_order(synth, cal)
    live.push(x[0], 0)
    bad = x[5].copy()
    bad[:4] = np.nan  # a gap frame
    with compile_log() as log:
        for t in range(1, 40):
            live.push(bad if t % 9 == 0 else x[t], t)
        live.push(np.full_like(x[0], np.nan), 40)  # nothing present
        far, _ = live.push(np.full_like(x[0], 1e30), 41)  # implausible samples: missing
        live.reset()
        live.push(x[3], 3)
    assert compiled(log) == [], compiled(log)
    assert not far.valid and far.status == fm.Status.too_few_markers  # the pose held, no face


@pytest.mark.slow
def test_bad_input_raises_before_any_work(live_lsq, synth, cal_lsq):
    live_lsq.reset()
    x = _in_order(synth, cal_lsq)
    n = len(cal_lsq.alignment.markers)
    with pytest.raises(ValueError, match=rf"markers must have shape \({n}, 3\)"):
        live_lsq.push(x[0, :5], 0)
    with pytest.raises(ValueError, match="frame must be an int"):
        live_lsq.push(x[0], 1.5)
    live_lsq.push(x[0], 7)
    with pytest.raises(ValueError, match="frame must increase: got 7 after 7"):
        live_lsq.push(x[1], 7)
    with pytest.raises(ValueError, match="calibration must be a facemocap_jax.Calibration"):
        LiveSolver("cal.npz")
    with pytest.raises(ValueError, match="filter must be None, 'one-euro'"):
        LiveSolver(cal_lsq, filter="kalman")
    with pytest.raises(ValueError, match="rate must be"):
        LiveSolver(cal_lsq, rate=0)


class _Zero(fm.Solver):
    """A solver that solves nothing (zero weights): the memory test's cheap solver."""

    name = "zero-test"

    def solve(self, state, features, targets, *, mesh=None, progress=None):
        n = len(targets)
        k = np.asarray(features.deltas).shape[0]
        return fm.Solution(np.zeros((n, k), np.float32), None, np.ones(n, bool),
                           np.zeros(n, np.int32))


@pytest.mark.slow
def test_memory_stays_flat_over_100k_frames(cal_lsq, synth, monkeypatch):
    import tracemalloc

    monkeypatch.setitem(_frame.FRAME_SOLVERS, _Zero, (
        lambda s, st, fp: (np.asarray(fp.deltas).shape[0], ()),
        lambda k, arrays, t: (jax.numpy.zeros(k, t.dtype), jax.numpy.int32(0),
                              jax.numpy.ones((), bool), None)))
    live = LiveSolver(cal_lsq._replace(solver=_Zero()), mapping=SYNTH_MAP)
    x = _in_order(synth, cal_lsq)
    block = np.tile(x, (-(-10_000 // len(x)), 1, 1))[:10_000]
    live.push_many(block, np.arange(10_000))  # compile, warm up
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    peaks = []
    for i in range(1, 11):  # 100,000 more frames
        b = live.push_many(block, np.arange(10_000) + 10_000 * i)
        del b
        peaks.append(tracemalloc.get_traced_memory()[0] - base)
    tracemalloc.stop()
    assert live.last_frame == 109_999
    assert max(peaks) < 2e6 and peaks[-1] - peaks[1] < 2e5, peaks


@pytest.mark.slow
def test_push_memory_is_flat(live_lsq, synth, cal_lsq):
    import tracemalloc

    x = _in_order(synth, cal_lsq)
    live_lsq.reset()
    for t in range(200):
        live_lsq.push(x[t % len(x)], t)
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for t in range(200, 2200):
        f, _ = live_lsq.push(x[t % len(x)], t)
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    assert grown < 1e5, grown


# ----------------------------------------------------------------------------------------------
# the One Euro filter


def test_one_euro_matches_the_reference_package():
    ref_mod = pytest.importorskip("OneEuroFilter")
    rng = np.random.default_rng(1)
    t = np.arange(300)
    sig = np.stack([np.sin(t / 20.0), np.cos(t / 7.0) * 0.3, (t > 150).astype(float)], 1)
    sig = sig + 0.05 * rng.standard_normal(sig.shape)
    for kw in (dict(), dict(min_cutoff=0.5, beta=0.3, d_cutoff=2.0)):
        ours = OneEuro(60.0, **kw)
        refs = [ref_mod.OneEuroFilter(60.0, kw.get("min_cutoff", 1.0), kw.get("beta", 0.0),
                                      kw.get("d_cutoff", 1.0)) for _ in range(3)]
        got = np.stack([ours(sig[i], i) for i in t])
        want = np.array([[refs[c](sig[i, c], i / 60.0) for c in range(3)] for i in t])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        assert np.std(np.diff(got[:, 0])) < np.std(np.diff(sig[:, 0]))


@pytest.mark.slow
def test_the_filter_smooths_the_stream(synth, cal_lsq):
    x = _in_order(synth, cal_lsq)
    x = x + np.random.default_rng(2).normal(0, 0.05, x.shape).astype(x.dtype)
    raw = LiveSolver(cal_lsq, mapping=SYNTH_MAP)
    smooth = LiveSolver(cal_lsq, mapping=SYNTH_MAP, filter="one-euro")
    a = np.stack([raw.push(x[t], t)[0].curves for t in range(len(x))])
    b = np.stack([smooth.push(x[t], t)[0].curves for t in range(len(x))])
    assert np.abs(np.diff(b, axis=0)).mean() < 0.7 * np.abs(np.diff(a, axis=0)).mean()
    assert np.abs(a.mean(0) - b.mean(0)).max() < 0.05  # the same motion, less jitter


# ----------------------------------------------------------------------------------------------
# wire formats: Live Link read by its Python client, OSC read back by python-osc


def test_livelink_packet_is_what_pylivelinkface_decodes():
    from pylivelinkface import FaceBlendShape, PyLiveLinkFace

    vals = np.linspace(0, 1, 61).astype(np.float32)
    dev = "$" + "12345678-1234-1234-1234-123456789abc"
    pkt = livelink_packet(1234, vals, subject="Anna", device_id=dev, rate=60)
    ok, face = PyLiveLinkFace.decode(pkt)
    assert ok
    assert face.name == "Anna" and face.uuid == dev and face._version == 6
    assert face._frames == 1234 and face._sub_frame == 0.0
    assert face.fps == 60 and face._denominator == 1
    np.testing.assert_array_equal(np.asarray(face._blend_shapes, np.float32), vals)
    # the client's order is Apple's: our curves in arkit.NAMES order land on its names
    for i, name in enumerate(arkit.LIVELINK_UDP_ORDER):
        assert FaceBlendShape[name].value == i
    assert [FaceBlendShape(52 + i).name for i in range(9)] == list(arkit.LIVELINK_POSE)
    ok, face = PyLiveLinkFace.decode(livelink_packet(7, vals, rate=60000 / 1001))
    assert (face.fps, face._denominator) == (60000, 1001)


@pytest.mark.slow
@settings(max_examples=40)
@given(frame=st.integers(-2**31, 2**31 - 1), subject=st.text(max_size=24),
       vals=st.lists(st.floats(-1e6, 1e6, width=32), min_size=61, max_size=61),
       rate=st.sampled_from([24, 25, 30, 50, 60, 120, 60000 / 1001]))
def test_any_livelink_packet_decodes_to_what_was_sent(frame, subject, vals, rate):
    from pylivelinkface import PyLiveLinkFace

    ok, face = PyLiveLinkFace.decode(livelink_packet(frame, vals, subject=subject, rate=rate))
    assert ok and face._frames == frame and face.name == subject
    assert face.fps / face._denominator == pytest.approx(rate, rel=1e-9)
    np.testing.assert_array_equal(np.asarray(face._blend_shapes, np.float32),
                                  np.asarray(vals, np.float32))


def test_osc_source_counts_what_is_not_a_frame():
    src = OSCSource("127.0.0.1", 0, ("a", "b"))
    try:
        good = src._parse(markers_message(3, np.arange(6.0).reshape(2, 3)), 0.0)
        assert isinstance(good[0], Packet) and good[0].frame == 3
        np.testing.assert_array_equal(good[0].markers, np.arange(6.0).reshape(2, 3))
        nan = src._parse(markers_message(4, np.full((2, 3), np.nan)), 0.0)[0]
        assert np.isnan(nan.markers).all()
        assert src._parse(b"\x00garbage", 0.0)[0].kind == "malformed"
        # every datagram is counted once at least: a bundle python-osc reads as empty too
        assert src._parse(b"#bundle\x00" + bytes(8), 0.0)[0].kind == "malformed"
        assert src._parse(markers_message(3, np.arange(6.0)).replace(b",iffffff", b",ifffffs"),
                          0.0)[0].kind == "short"  # a string tag: refused without python-osc
        assert src._parse(markers_message(3, np.arange(3.0)), 0.0)[0].kind == "short"
        from facemocap_jax.live.osc import curves_message

        assert src._parse(curves_message(1, np.zeros(6)), 0.0)[0] == Reject(
            "unknown_address", "/facemocap/curves")
    finally:
        src.close()


# ----------------------------------------------------------------------------------------------
# facemocap live in a subprocess


def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class _Live:
    """``facemocap live`` with an OSC source and a Live Link receiver."""

    def __init__(self, cal_path, *extra, timeout=180.0):
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.rx.bind(("127.0.0.1", 0))
        self.in_port = _free_port()
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "facemocap_jax.cli", "live", "--calibration", str(cal_path),
             "--source", f"osc://127.0.0.1:{self.in_port}", "--send",
             f"livelink://127.0.0.1:{self.rx.getsockname()[1]}?subject=test", *extra],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.first = self._line(timeout)
        assert "listening" in self.first, self.first + self.proc.stderr.read()

    def _line(self, timeout):
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            self.proc.kill()
            raise AssertionError("no output from facemocap live: " + self.proc.stderr.read())
        return self.proc.stdout.readline()

    def send(self, data: bytes):
        self.tx.sendto(data, ("127.0.0.1", self.in_port))

    def received(self, n, timeout=20.0):
        from pylivelinkface import PyLiveLinkFace

        out = []
        self.rx.settimeout(0.2)
        deadline = time.monotonic() + timeout
        while len(out) < n and time.monotonic() < deadline:
            try:
                data = self.rx.recv(65536)
            except TimeoutError:
                continue
            ok, face = PyLiveLinkFace.decode(data)
            assert ok
            out.append(face)
        return out

    def stop(self, sig=signal.SIGINT):
        t0 = time.monotonic()
        self.proc.send_signal(sig)
        line = self._line(5.0)
        rc = self.proc.wait(5.0)
        took = time.monotonic() - t0
        self.rx.close()
        self.tx.close()
        return line, rc, took


def _stat(line: str, name: str) -> int:
    part = line.split(f"{name} ", 1)[1]
    return int(part.split(",", 1)[0].split(" ", 1)[0])


@pytest.fixture(scope="module")
def cal_file(cal_lsq, tmp_path_factory):
    p = tmp_path_factory.mktemp("live") / "cal.npz"
    fm.save_calibration(cal_lsq, p)
    return p


@pytest.fixture(scope="module")
def mapping_file(tmp_path_factory):
    """The synthetic bank's ARKit curves (``--mapping``: the Live Link sink needs curves)."""
    import json

    p = tmp_path_factory.mktemp("live") / "mapping.json"
    p.write_text(json.dumps(SYNTH_MAP))
    return p


@pytest.mark.slow
def test_cli_counts_and_skips_bad_packets(cal_file, mapping_file, cal_lsq, live_lsq, synth):
    x = _in_order(synth, cal_lsq)
    # every frame counted, none skipped as stale however slow this machine is right now
    live = _Live(cal_file, "--mapping", str(mapping_file), "--max-latency", "60000")
    from facemocap_jax.live.osc import curves_message

    for t in range(5):
        live.send(markers_message(t, x[t]))
    live.send(b"\x01\x02not osc")                      # malformed
    live.send(markers_message(5, x[5][:4]))            # short
    live.send(curves_message(5, np.zeros(52)))         # unknown address
    live.send(markers_message(5, np.full_like(x[5], np.nan)))  # all NaN
    live.send(markers_message(4, x[4]))                # repeated
    live.send(markers_message(2, x[2]))                # out of order
    for t in range(6, 12):                             # frame 5 never sent: dropped
        live.send(markers_message(t, x[t]))
    got = live.received(11)
    line, rc, took = live.stop(signal.SIGINT)
    assert rc == 0, (line, took)
    assert [f._frames for f in got] == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11]
    assert {f.name for f in got} == {"test"}
    assert line.startswith("stats:"), line
    want = dict(frames=11, dropped=1, malformed=1, short=1, unknown_address=1, all_nan=1,
                repeated=1, out_of_order=1)
    assert {k: _stat(line, k) for k in want} == want, line
    assert "latency p50" in line


@pytest.mark.slow
def test_cli_replays_a_take_file_to_livelink_and_osc(cal_file, mapping_file, cal_lsq, synth,
                                                      tmp_path):
    """``replay:PATH?speed=N`` through the command: every frame reaches both sinks (the Live
    Link packets and python-osc's reading of the ``/facemocap/curves`` messages agree with the
    in-process solver), and the end of the take ends the command with its stats line."""
    from pythonosc.osc_message import OscMessage

    take = synth.frames(0, 40)
    path = tmp_path / "take.trc"
    fm.save_markers(take, path)
    back = fm.load_markers(path)
    want = LiveSolver(cal_lsq, mapping=SYNTH_MAP, rate=take.rate)
    x = _in_order(back, cal_lsq)
    curves = np.stack([want.push(x[t], t)[0].curves for t in range(back.n_frames)])
    osc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    osc.bind(("127.0.0.1", 0))
    osc.settimeout(20)
    ll = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ll.bind(("127.0.0.1", 0))
    ll.settimeout(20)
    r = subprocess.run(
        [sys.executable, "-m", "facemocap_jax._cli_live", "--calibration", str(cal_file),
         "--source", f"replay:{path}?speed=4", "--mapping", str(mapping_file),
         "--send", f"osc://127.0.0.1:{osc.getsockname()[1]}",
         "--send", f"livelink://127.0.0.1:{ll.getsockname()[1]}"],
        cwd=REPO, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert "listening" in out[0] and "replay" in out[0] and out[-1].startswith("stats:"), out
    assert _stat(out[-1], "frames") == back.n_frames, out[-1]
    from pylivelinkface import PyLiveLinkFace

    msgs = [OscMessage(osc.recv(65536)) for _ in range(back.n_frames)]
    faces = [PyLiveLinkFace.decode(ll.recv(65536))[1] for _ in range(back.n_frames)]
    osc.close()
    ll.close()
    assert {m.address for m in msgs} == {"/facemocap/curves"}
    assert [m.params[0] for m in msgs] == list(range(back.n_frames))
    np.testing.assert_allclose([m.params[1:] for m in msgs], curves, atol=1e-6)
    np.testing.assert_allclose([f._blend_shapes[:52] for f in faces], curves, atol=1e-6)
    assert [f.fps for f in faces] == [60] * back.n_frames


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cli_ends_on_a_signal(cal_file, mapping_file, live_lsq, sig):
    # The blocking receive is interrupted: the summary line and exit 0 come within stop()'s
    # 5 s limits (a receive left waiting on its socket would never end; no timing asserted).
    live = _Live(cal_file, "--mapping", str(mapping_file))
    time.sleep(0.2)
    line, rc, took = live.stop(sig)
    assert rc == 0, (line, took)
    assert "frames 0" in line


@pytest.mark.slow
def test_cli_bad_arguments_are_one_line_exit_2(cal_file, tmp_path):
    def run(*args):
        r = subprocess.run([sys.executable, "-m", "facemocap_jax._cli_live", *args], cwd=REPO,
                           capture_output=True, text=True, timeout=120)
        return r.returncode, r.stderr.strip().splitlines()

    rc, err = run("--calibration", str(tmp_path / "none.npz"), "--source", "osc://127.0.0.1:0")
    assert rc == 2 and len(err) == 1 and "none.npz" in err[0], err
    rc, err = run("--calibration", str(cal_file), "--source", "tcp://127.0.0.1:1")
    assert rc == 2 and len(err) == 1 and "replay:" in err[0], err
    rc, err = run("--calibration", str(cal_file), "--source", "osc://127.0.0.1:0", "--send",
                  "livelink://127.0.0.1:9")  # the synthetic bank's names are not ARKit's
    assert rc == 2 and len(err) == 1 and "ARKit" in err[0], err
    rc, err = run("--calibration", str(cal_file), "--source", "osc://127.0.0.1:0",
                  "--max-latency", "0")
    assert rc == 2 and len(err) == 1 and "--max-latency must be > 0 ms, got 0.0" in err[0], err


@pytest.mark.slow
@pytest.mark.real_data
def test_real_take_through_osc_and_livelink_equals_reconstruct(data_dir, tmp_path):
    """The issue's test: an AnimFace take streamed over OSC through ``facemocap live`` reaches
    pylivelinkface frame by frame with the curves of ``fm.reconstruct`` (filter off)."""
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    take = fm.datasets.load_animface(data_dir, take="Jaw").frames(0, 300)
    cal = fm.calibrate(take, bank, marker_map=fm.animface_ict_map(), rigid=mpeg4.ANIMFACE_RIGID,
                       scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    path = tmp_path / "jaw.npz"
    fm.save_calibration(cal, path)
    want = fm.reconstruct(take, cal).animation.to_arkit()
    x = _in_order(take, cal)
    live = _Live(path, "--max-latency", "60000", timeout=300)  # every frame, however loaded
    for t in range(take.n_frames):
        live.send(markers_message(t, x[t]))
        time.sleep(1 / 240)
    got = live.received(take.n_frames, timeout=60)
    line, rc, _ = live.stop()
    assert rc == 0 and _stat(line, "frames") == take.n_frames, line
    assert [f._frames for f in got] == list(range(take.n_frames))
    curves = np.asarray([f._blend_shapes[:52] for f in got])
    assert want.names == arkit.NAMES
    np.testing.assert_allclose(curves, want.values, atol=1e-3)
    assert want.values[:, arkit.NAMES.index("jawOpen")].max() > 0.1  # the jaw opens
    head = np.asarray([f._blend_shapes[52:55] for f in got])
    assert np.isfinite(head).all() and np.abs(head).max() > 1e-3  # the head moves


# ----------------------------------------------------------------------------------------------
# the live viewer in headless Chromium


@pytest.mark.slow
def test_view_page_streams_the_face_and_the_mouth_moves(synth, cal_lsq, live_lsq):
    from facemocap_jax._chromium import Chromium
    from facemocap_jax.live._view import ViewSink
    from facemocap_jax.live.replay import ReplaySource
    from facemocap_jax.live.session import run

    need_tool("chromium")
    from PIL import Image

    live_lsq.reset()
    sink = ViewSink(live_lsq, "127.0.0.1", 0)
    stop = threading.Event()
    src = ReplaySource(synth, tuple(cal_lsq.alignment.markers), speed=0.5, loop=True)
    try:
        with Chromium(timeout=60) as browser:
            tab = browser.open_url(sink.url, size=(480, 480))
            deadline = time.monotonic() + 30
            ready = "(window.facemocapLive || {}).ready === true"
            while not tab.evaluate(ready) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert tab.evaluate(ready), tab.console_errors()
            th = threading.Thread(target=run, args=(live_lsq, src, [sink]),
                                  kwargs=dict(stop=stop), daemon=True)
            th.start()
            shots = []
            for _ in range(2):
                n0 = tab.evaluate("window.facemocapLive.frames")
                while tab.evaluate("window.facemocapLive.frames") < n0 + 20:
                    time.sleep(0.02)
                shots.append(np.asarray(Image.open(io.BytesIO(tab.screenshot())).convert("L"),
                                        np.int16))
                time.sleep(0.4)
            box = tab.evaluate("window.facemocapLive.mouthBox()")
            assert tab.console_errors() == [] and tab.evaluate("window.facemocapLive.errors") \
                == []
    finally:
        stop.set()
        sink.close()
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    assert 0 <= x0 < x1 <= 480 and 0 <= y0 < y1 <= 480, box
    diff = np.abs(shots[0] - shots[1]) > 8
    pad = 12
    mouth = diff[max(y0 - pad, 0):y1 + pad, max(x0 - pad, 0):x1 + pad]
    assert mouth.sum() > 30, (mouth.sum(), diff.sum())
    assert (shots[0] > 40).mean() > 0.05  # the face is drawn (the background is 0x20)


# ----------------------------------------------------------------------------------------------
# under abuse (issue 30): floods, restarts, junk, slow DNS, the viewer's clients and origins


def _fast_messages(x, frames):
    """Marker datagrams for these frame numbers, built by patching one message's frame field
    (python-osc's builder is too slow to make 20,000 of them)."""
    import struct

    base = markers_message(0, x)
    at = len(base) - 4 - 4 * x.size
    return [base[:at] + struct.pack(">i", int(f)) + base[at + 4:] for f in frames]


@pytest.mark.slow
def test_cli_osc_flood_is_dropped_and_later_frames_are_answered(cal_file, mapping_file, cal_lsq,
                                                                 synth):
    """20,000 datagrams as fast as loopback takes them, then 10 good frames: the backlog is
    skipped (``stale``, newest frame wins) instead of replayed, the frames after it are
    answered and SIGINT still ends the command (within stop()'s limits)."""
    x = _in_order(synth, cal_lsq)
    live = _Live(cal_file, "--mapping", str(mapping_file))
    for m in _fast_messages(x[0], range(20_000)):
        live.send(m)
    for m in _fast_messages(x[1], range(100_000, 100_010)):
        time.sleep(0.02)
        live.send(m)
    got = live.received(20_000, timeout=3.0)
    after = [f._frames for f in got if f._frames >= 100_000]
    line, rc, took = live.stop(signal.SIGINT)
    assert rc == 0, (line, took)
    assert _stat(line, "stale") > 0, line  # the backlog was skipped, not solved
    assert _stat(line, "frames") < 20_000, line
    assert len(after) >= 8, (after, line)  # the frames after the flood came out


@pytest.mark.slow
def test_cli_python_osc_warnings_never_reach_an_unread_stderr_pipe(cal_file, mapping_file,
                                                                   cal_lsq, synth):
    """Junk that makes python-osc log a warning per argument (``Unhandled parameter type``):
    300 KB of warnings would fill a stderr pipe nobody reads (64 KB) and block the loop. They
    are counted (``short``), the later good frames answered, and stderr holds no such line."""
    from pythonosc.osc_message_builder import OscMessageBuilder

    x = _in_order(synth, cal_lsq)
    junk = OscMessageBuilder("/facemocap/markers")
    junk.add_arg(1, "i")
    junk = junk.build().dgram.replace(b",i\x00\x00", b",i" + b"x" * 250 + b"\x00" * 4)
    live = _Live(cal_file, "--mapping", str(mapping_file))
    for _ in range(30):
        live.send(junk)
    for m in _fast_messages(x[2], range(20)):
        time.sleep(0.01)
        live.send(m)
    got = live.received(20)
    line, rc, took = live.stop(signal.SIGINT)
    assert rc == 0, (line, took)
    assert _stat(line, "short") == 30, line
    assert len(got) >= 15, (len(got), line)
    assert "Unhandled parameter type" not in live.proc.stderr.read()


class _ListSource:
    """A source handing out one prepared packet per receive (then finished)."""

    rate = None
    address = "list"

    def __init__(self, packets):
        self.items = list(packets)
        self.finished = False

    def recv(self, timeout):
        if not self.items:
            self.finished = True
            return []
        return [self.items.pop(0)]

    def close(self):
        pass


class _Collect:
    address = "collect"

    def __init__(self):
        self.frames = []

    def send(self, frame):
        self.frames.append(frame.frame)


def test_a_large_backward_jump_starts_a_new_stream(live_lsq, cal_lsq, synth):
    """One frame number 2^31 - 1, then a sender that restarts at 0: both are new streams
    (``restarts`` 2, the solver reset), nothing after them is lost; small backward steps are
    still out of order / repeated."""
    from facemocap_jax.live.session import run
    from facemocap_jax.live.sources import now

    x = _in_order(synth, cal_lsq)
    frames = list(range(10)) + [2**31 - 1] + list(range(15)) + [12, 14, 15]
    live_lsq.reset()
    sink = _Collect()
    stats = run(live_lsq, _ListSource([Packet(f, x[f % 40], now()) for f in frames]), [sink])
    assert sink.frames == list(range(10)) + [2**31 - 1] + list(range(16))
    assert (stats.restarts, stats.out_of_order, stats.repeated, stats.dropped) == (2, 1, 1, 0)
    assert stats.stale == 0 and stats.frames == 27
    live_lsq.reset()


def test_held_pose_gap_check_does_not_wrap_in_int32(live_lsq, cal_lsq, synth):
    """The gap since the last fitted frame, from a negative frame number to a large positive
    one, is 2^32 - 110 frames (not -110): the pose is not held."""
    x = _in_order(_with_gaps(synth, cal_lsq.alignment.rigid, [1]), cal_lsq)
    live_lsq.reset()
    fitted, _ = live_lsq.push(x[0], -2**31 + 10)
    near, _ = live_lsq.push(x[1], -2**31 + 12)  # a short gap: held
    far, _ = live_lsq.push(x[1], 2**31 - 100)
    live_lsq.reset()
    assert fitted.normalize_status == fm.Status.ok
    assert near.normalize_status == fm.Status.interpolated and near.valid
    assert far.normalize_status == fm.Status.too_few_rigid and not far.valid


def test_sinks_resolve_a_host_name_once(live_lsq, cal_lsq, synth, monkeypatch):
    """A name only the resolver knows (a stub for DNS): looked up once when the sink opens,
    every frame sent to that address; a name that does not resolve is a ValueError naming the
    sink and the host."""
    from facemocap_jax.live.livelink import LiveLinkSink
    from facemocap_jax.live.osc import OSCSink

    real = socket.getaddrinfo
    calls = []

    def stub(host, port, *args, **kw):
        calls.append(host)
        if host == "facemocap-test.invalid":
            return real("127.0.0.1", port, *args, **kw)
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")

    monkeypatch.setattr(socket, "getaddrinfo", stub)
    x = _in_order(synth, cal_lsq)
    live_lsq.reset()
    out = [live_lsq.push(x[t], t)[0] for t in range(5)]
    live_lsq.reset()
    for cls in (LiveLinkSink, OSCSink):
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(5)
        calls.clear()
        sink = cls("facemocap-test.invalid", rx.getsockname()[1])
        for f in out:
            sink.send(f)
        got = [rx.recv(65536) for _ in out]
        sink.close()
        rx.close()
        assert calls == ["facemocap-test.invalid"], (cls, calls)
        assert len(got) == 5
        with pytest.raises(ValueError, match="sink: cannot resolve host 'nowhere.invalid'"):
            cls("nowhere.invalid", 9)


def _http_status(port, path, host, headers=(), family=socket.AF_INET, addr="127.0.0.1"):
    """The status code of one raw HTTP/1.1 request (its Host header as given)."""
    s = socket.socket(family, socket.SOCK_STREAM)
    s.settimeout(10)
    s.connect((addr, port))
    req = [f"GET {path} HTTP/1.1", f"Host: {host}", *headers, "", ""]
    s.sendall("\r\n".join(req).encode())
    data = b""
    while b"\r\n" not in data:
        chunk = s.recv(4096)
        if not chunk:
            break
        data += chunk
    s.close()
    return int(data.split(b" ", 2)[1])


_UPGRADE = ("Upgrade: websocket", "Connection: Upgrade", "Sec-WebSocket-Version: 13",
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==")


def test_view_accepts_its_own_page_only(live_lsq):
    """The websocket needs the session's token and, from a browser, the page's origin; any
    request needs a Host naming this server (DNS rebinding)."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from facemocap_jax.live._view import ViewSink

    sink = ViewSink(live_lsq, "127.0.0.1", 0)
    p, tok = sink.port, sink.token
    try:
        assert sink.url == f"http://127.0.0.1:{p}/?token={tok}" and len(tok) >= 32
        with connect(f"ws://127.0.0.1:{p}/ws?token={tok}", origin=f"http://localhost:{p}") as c:
            assert '"n_shapes"' in c.recv(timeout=10)
        for url, origin in [(f"ws://127.0.0.1:{p}/ws?token={tok}", "http://evil.example.com"),
                            (f"ws://127.0.0.1:{p}/ws?token={tok}", f"http://evil.example.com:{p}"),
                            (f"ws://127.0.0.1:{p}/ws", None),
                            (f"ws://127.0.0.1:{p}/ws?token=x{tok}", None)]:
            with pytest.raises(InvalidStatus) as err:
                connect(url, origin=origin)
            assert err.value.response.status_code == 403, (url, origin)
        ok = f"/?token={tok}"
        assert _http_status(p, ok, f"127.0.0.1:{p}") == 200
        assert _http_status(p, ok, f"localhost:{p}") == 200
        assert _http_status(p, "/", f"127.0.0.1:{p}") == 403  # no token
        assert _http_status(p, ok, f"evil.example.com:{p}") == 403  # a rebound name
        assert _http_status(p, ok, "127.0.0.1:1") == 403  # another port
        assert _http_status(p, f"/ws?token={tok}", f"evil.example.com:{p}", _UPGRADE) == 403
        assert _http_status(p, f"/ws?token={tok}", f"127.0.0.1:{p}", _UPGRADE) == 101
    finally:
        sink.close()


def test_view_bounds_its_clients_and_closes_idle_ones(live_lsq):
    """At most 8 pages (the 9th gets 503 until one leaves), a connection that sends no
    request is closed after the open timeout, and a page stuck in a send is disconnected."""
    from contextlib import ExitStack

    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from facemocap_jax.live._view import ViewSink

    sink = ViewSink(live_lsq, "127.0.0.1", 0, open_timeout=0.5)
    url = f"ws://127.0.0.1:{sink.port}/ws?token={sink.token}"
    pages = []
    stack = ExitStack()
    try:
        idle = socket.create_connection(("127.0.0.1", sink.port), timeout=20)
        for _ in range(8):
            pages.append(stack.enter_context(connect(url)))
            pages[-1].recv(timeout=10)
        with pytest.raises(InvalidStatus) as err:
            connect(url)
        assert err.value.response.status_code == 503
        assert b"too many viewers" in err.value.response.body
        pages.pop().close()
        deadline = time.monotonic() + 10
        while sink.clients > 7 and time.monotonic() < deadline:
            time.sleep(0.02)
        pages.append(stack.enter_context(connect(url)))  # a slot is free again
        assert idle.recv(1) == b""  # closed by the server (else: a timeout error)
        idle.close()
        # a page whose send has been under way too long (it stopped reading) is cut off
        with sink._lock:
            victim = next(iter(sink._clients.values()))
            victim.busy = time.monotonic() - 1e3
        sink._cut_stuck()
        deadline = time.monotonic() + 10
        while sink.clients > 7 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sink.clients == 7
    finally:
        stack.close()
        sink.close()


def test_view_bound_to_all_interfaces_accepts_ip_hosts_only(live_lsq):
    """Bound to 0.0.0.0 the machine's own addresses are Hosts too: any IP literal with the port
    (a rebound DNS name is still refused)."""
    from facemocap_jax.live._view import ViewSink

    sink = ViewSink(live_lsq, "0.0.0.0", 0)
    try:
        p = sink.port
        assert sink._host_ok(f"10.1.2.3:{p}") and sink._host_ok(f"localhost:{p}")
        assert not sink._host_ok(f"evil.example.com:{p}") and not sink._host_ok("10.1.2.3:1")
        assert not sink._host_ok(None) and not sink._host_ok("10.1.2.3:x")
    finally:
        sink.close()


def test_view_ipv6_url_has_brackets(live_lsq):
    from facemocap_jax.live._view import ViewSink
    from facemocap_jax.live.sources import netloc, parse_host_port

    assert netloc(*parse_host_port("[::1]:8765", "--view")) == "[::1]:8765"
    assert netloc("127.0.0.1", 8765) == "127.0.0.1:8765"
    try:
        sink = ViewSink(live_lsq, "::1", 0)
    except OSError:
        pytest.skip("no IPv6 loopback here")
    try:
        p = sink.port
        assert sink.url == f"http://[::1]:{p}/?token={sink.token}"
        assert f"ws://[::1]:{p}/ws?token={sink.token}" in sink._page
        assert _http_status(p, f"/?token={sink.token}", f"[::1]:{p}", family=socket.AF_INET6,
                            addr="::1") == 200
    finally:
        sink.close()
