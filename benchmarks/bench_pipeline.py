"""End to end: fm.reconstruct to coefficients and to dense frames, save_animation, fm.evaluate.

    python benchmarks/bench_pipeline.py [--quick] [--devices 1,2,4]

Case: a 1,000-frame x 41-marker take (a synthetic take, 35 markers, with 6 markers the databank
does not use; noise 0.3 mm, head motion) reconstructed on the ICT-FaceKit "paper25" bank (25
examples) restricted to the narrow face region (vertices [0, 6706), the triangles inside it)
and subdivided once by ``fm.loop_subdivision_operator``: 26,534 vertices, so the dense output
is 1,000 x 26,534 x 3 float32 = 318 MB (the issue's "24k-vertex animation"). Without the data
folder: the synthetic bank subdivided once (9k vertices). ``--quick``: 200 frames, the narrow
face as is (6,706 vertices), ``solver=fm.LSQ()`` only.

Rows and targets (issue 11):
- ``reconstruct -> coefs``: targets (normalize + align, with the calibration) + solve + the
  Animation, ``fm.LSQ()`` (convex), ``fm.GA(key=...)`` (paper settings) and ``fm.Hybrid()``
  (the default, its cross-validation included): >= 20,000 frames/s end to end.
- ``reconstruct -> dense``: the same plus ``anim.frames()`` (float32 numpy), lsq (J = K basis
  elements) and hybrid (J = K + its corrective layer: 6 rigid fields, plus 3 x markers + K smoothing
  fields when the cross-validation mixes in the field): within 3x of writing the output at the
  machine's copy rate (``np.copyto`` of an array of the output's size into another, both
  already touched, measured in the same run), i.e. ratio >= 0.33; the note gives the ratio to
  a copy into a new array as well (first-touch page faults included, as for any new output).
- ``Animation.frames()``: the dense product alone against numpy's ``neutral + W @ B`` (max_err
  = largest vertex difference, cm).
- ``save_animation``: GLB, npz (linear) and npz dense (streamed), each against writing the
  same number of bytes to a file in the same folder (+ fsync, as save_animation does).
- ``evaluate``: ``fm.evaluate`` on the take, when the library has it.
- ``--devices 1,2,4``: the reconstruct rows again in one subprocess per N with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=N``, passing ``devices=jax.devices()`` to
  ``fm.reconstruct`` when it takes that option (else the rows say the devices were not used).
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from _harness import REPO, data_dir, note, print_table, row

import facemocap_jax as fm
from facemocap_jax import datasets

EXTRA_MARKERS = 6  # 35 synthetic markers + 6 the databank does not use = 41


def pipeline_bank(quick: bool = False):
    """(Databank, description): the ICT narrow face (x1 Loop unless quick) or the synthetic one."""
    root = data_dir()
    ict = None if root is None else root / "ict" / "ict_facekit_face.npz"
    if ict is not None and ict.is_file():
        b = fm.databank_from_ict(ict, bank="paper25")
        n = int(np.load(ict)["narrow_face_vertex_range"][1])
        faces = np.asarray(b.faces)
        faces = faces[(faces < n).all(1)]
        neu, ex = np.asarray(b.neutral)[:n], np.asarray(b.examples)[:, :n]
        what = f"ICT paper25 narrow face ({n} v)"
    else:
        face = datasets.synthetic_face()
        b = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
        neu, ex, faces = np.asarray(b.neutral), np.asarray(b.examples), np.asarray(b.faces)
        n = neu.shape[0]
        what = f"synthetic ({n} v)"
    if not quick:
        op = fm.loop_subdivision_operator(faces, n, iterations=1)
        neu, ex, faces = np.asarray(op(neu)), np.asarray(op(ex)), np.asarray(op.faces)
        what += f" Loop x1 -> {neu.shape[0]} v"
    bank = fm.Databank(neu, ex, faces, b.feature_idx, b.feature_names, b.example_names)
    return bank, what


def take41(frames: int, *, base: int = 1000, seed: int = 1) -> fm.MarkerTake:
    """A ``frames`` x 41-marker take: a short synthetic take tiled (never a long one built)."""
    st = datasets.synthetic_take(n_frames=min(base, frames), noise=0.03, weights="convex",
                                 seed=seed)
    pos = np.asarray(st.take.positions, np.float32)
    extra = pos[:, :EXTRA_MARKERS] + np.float32(0.7)
    pos = np.concatenate([pos, extra], axis=1)
    names = tuple(st.take.names) + tuple(f"extra_{i}" for i in range(EXTRA_MARKERS))
    reps = -(-frames // pos.shape[0])
    pos = np.tile(pos, (reps, 1, 1))[:frames]
    return fm.MarkerTake(pos, names, st.take.rate)


def _devices_kw() -> tuple[dict, str]:
    """``devices=`` for fm.reconstruct when it takes it (the sharding work), else nothing."""
    if "devices" in inspect.signature(fm.reconstruct).parameters:
        return {"devices": jax.devices()}, f"devices={jax.device_count()} passed"
    return {}, f"{jax.device_count()} host device(s) present; fm.reconstruct has no devices="


def _timed(fn, repeat):
    """(first call s, median ms of ``repeat`` warm calls, last result)."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return first, statistics.median(times), out


def fresh_copy_ms(shape, repeat=5) -> float:
    """Median ms of ``src.copy()`` (a new float32 array of ``shape``: its pages are touched for
    the first time, as any function returning a new array must)."""
    src = np.ones(shape, np.float32)
    times = []
    for _ in range(repeat + 1):
        t0 = time.perf_counter()
        dst = src.copy()
        times.append((time.perf_counter() - t0) * 1e3)
        del dst
    return statistics.median(times[1:])


def copy_ms(shape, repeat=5) -> float:
    """Median ms of ``np.copyto`` between two touched float32 arrays of ``shape``."""
    src = np.ones(shape, np.float32)
    dst = np.zeros(shape, np.float32)
    times = []
    for _ in range(repeat + 1):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times[1:])


def reconstruct_rows(bank, take, *, quick=False, devices_note=None, kw=None,
                     solvers=("lsq", "ga", "hybrid"), dense_solvers=("lsq", "hybrid")
                     ) -> list[dict]:
    """reconstruct -> coefficients and -> dense rows per solver, with the copy-rate row."""
    kw = kw or {}
    n, v = take.n_frames, bank.n_vertices
    case = f"T={n} M={take.n_markers} V={v} K={bank.n_examples}"
    rep = 2 if quick else 3
    dn = f"; {devices_note}" if devices_note else ""
    out = []
    key = jax.random.key(0)

    objects = {"lsq": fm.LSQ(), "ga": fm.GA(key=key), "hybrid": fm.Hybrid()}

    def rec(solver):
        r = fm.reconstruct(take, bank, solver=objects[solver], reference_frame=0, **kw)
        jax.block_until_ready(r.animation.coefficients)
        return r

    for solver in solvers:
        first, ms, r = _timed(lambda: rec(solver), rep)
        t = r.timings
        out.append(row(f"reconstruct {solver} -> coefs", case, first, ms, "target 20k frames/s",
                       n / 20_000 * 1e3, target=1,
                       note=f"{n / ms * 1e3:,.0f} frames/s; targets {t['targets'] * 1e3:.0f}"
                       f" ms, solve {t['solve'] * 1e3:.0f} ms{dn}"))
    # dense: reconstruct + frames(), float32 numpy
    size_mb = n * v * 3 * 4 / 1e6
    cp = copy_ms((n, v, 3))
    cp_new = fresh_copy_ms((n, v, 3))
    fkw = {"devices": kw["devices"]} if "devices" in kw else {}  # sharded dense product
    for solver in dense_solvers:
        first, ms, (r, _) = _timed(
            lambda s=solver: (lambda r: (r, r.animation.frames(**fkw)))(rec(s)), rep)
        j = r.animation.n_basis
        out.append(row(f"reconstruct {solver} -> dense", case, first, ms, "numpy copy of output",
                       cp, target=1 / 3, target_text="<=3x copy",
                       note=f"{size_mb:.0f} MB float32 output, J={j}; {ms / cp_new:.1f}x a copy "
                       f"into a new array ({cp_new:.0f} ms){dn}"))
    r = rec("lsq")
    anim = r.animation
    w = np.asarray(anim.coefficients, np.float32)
    basis = np.asarray(anim.basis, np.float32).reshape(anim.n_basis, -1)
    neutral = np.asarray(anim.neutral, np.float32)

    def gemm():
        return (w @ basis).reshape(n, v, 3) + neutral[None]

    c_fr, ms_fr, frames = _timed(lambda: anim.frames(**fkw), rep)
    ms_ref, ref = _timed(gemm, rep)[1:]
    out.append(row("Animation.frames()", case, c_fr, ms_fr, "numpy W@B + neutral", ms_ref,
                   float(np.abs(frames - ref).max()),
                   note="the dense product alone" + (" (XLA, sharded over the devices)" if fkw
                                                     else " (host BLAS into the output)")))
    out.append(row("machine copy rate", f"{n}x{v}x3 float32", 0.0, cp,
                   note=f"{2 * size_mb / cp:.1f} GB/s read+write ({size_mb:.0f} MB, both "
                   f"arrays touched); into a new array {cp_new:.0f} ms"))
    return out


def _raw_write_ms(path: Path, nbytes: int, repeat: int) -> float:
    buf = np.ones(nbytes, np.uint8)
    times = []
    for _ in range(repeat + 1):
        t0 = time.perf_counter()
        with open(path, "wb") as fh:
            fh.write(memoryview(buf))
            fh.flush()
            os.fsync(fh.fileno())
        times.append((time.perf_counter() - t0) * 1e3)
    path.unlink()
    return statistics.median(times[1:])


def save_rows(anim, *, quick=False) -> list[dict]:
    """save_animation GLB / npz / npz dense against a raw write of the same bytes."""
    out = []
    case = f"T={anim.n_frames} V={anim.n_vertices} K={anim.n_basis}"
    rep = 2 if quick else 3
    with tempfile.TemporaryDirectory(dir=REPO / "benchmarks") as d:
        for label, name, kw in (("GLB", "a.glb", {}), ("npz linear", "a.npz", {}),
                                ("npz dense", "d.npz", {"dense": True})):
            p = Path(d) / name
            first, ms, _ = _timed(lambda: fm.save_animation(anim, p, **kw), rep)
            nbytes = p.stat().st_size
            ref = _raw_write_ms(Path(d) / "raw.bin", nbytes, rep)
            out.append(row(f"save_animation {label}", case, first, ms, "raw write same bytes",
                           ref, note=f"{nbytes / 1e6:.1f} MB"))
    return out


def evaluate_rows(bank, take) -> list[dict]:
    """fm.evaluate on one take, when the library has it."""
    ev = getattr(fm, "evaluate", None)
    if ev is None:
        note("evaluate row skipped: fm.evaluate is not in this checkout")
        return []
    try:
        first, ms, res = _timed(lambda: ev(take, bank, key=jax.random.key(0)), 1)
    except Exception as err:  # the API is another helper's; report, do not fail the run
        note(f"evaluate row skipped: fm.evaluate(take, databank) raised {type(err).__name__}: "
             f"{err}")
        return []
    extra = "; held-out RMS mm: " + ", ".join(f"{m} {v['rms_mm']:.2f}"
                                               for m, v in res.summary().items())
    return [row("evaluate (one take)", f"T={take.n_frames} M={take.n_markers}", first, ms,
                note=f"every method, 5 marker folds (first call {first:.1f} s){extra}")]


def device_rows(devices, *, quick=False) -> list[dict]:
    """The reconstruct rows in one subprocess per device count N (host devices on the CPU)."""
    out = []
    for nd in devices:
        env = dict(os.environ)
        flags = env.get("XLA_FLAGS", "")
        env["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={nd}").strip()
        cmd = [sys.executable, str(Path(__file__)), "--worker-devices"] + (["--quick"] if quick
                                                                           else [])
        res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
        if res.returncode != 0:
            note(f"devices={nd} run failed: {res.stderr.strip().splitlines()[-1:]}")
            continue
        for r in json.loads(res.stdout.strip().splitlines()[-1]):
            r["stage"] = f"{r['stage']} [{nd} dev]"
            r["devices"] = nd
            out.append(r)
            print(f"  {r['stage']}: {r['ours_ms']:.1f} ms", file=sys.stderr, flush=True)
    return out


def rows(quick: bool = False, *, devices=None) -> list[dict]:
    """All pipeline rows (see the module docstring)."""
    bank, what = pipeline_bank(quick)
    n = 200 if quick else 1000
    take = take41(n)
    note(f"pipeline bank: {what}, K={bank.n_examples}; take {n} x {take.n_markers} markers "
         f"(synthetic, tiled)")
    out = reconstruct_rows(bank, take, quick=quick,
                           solvers=("lsq",) if quick else ("lsq", "ga", "hybrid"),
                           dense_solvers=("lsq",) if quick else ("lsq", "hybrid"))
    rec = fm.reconstruct(take, bank, solver=fm.LSQ(), reference_frame=0)
    out += save_rows(rec.animation, quick=quick)
    out += evaluate_rows(bank, take)
    if devices:
        t0 = time.perf_counter()
        out += device_rows(devices, quick=quick)
        note(f"device rows ({','.join(map(str, devices))} host devices, one subprocess each): "
             f"{time.perf_counter() - t0:.0f} s")
    return out


def _worker_devices(quick: bool) -> None:
    bank, _ = pipeline_bank(quick)
    take = take41(200 if quick else 1000)
    kw, dn = _devices_kw()
    rs = reconstruct_rows(bank, take, quick=quick, devices_note=dn, kw=kw, solvers=("lsq",),
                          dense_solvers=("lsq",))
    print(json.dumps(rs))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--devices", default=None, help="comma-separated device counts, e.g. 1,2,4")
    ap.add_argument("--worker-devices", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker_devices:
        _worker_devices(a.quick)
        return
    devices = [int(x) for x in a.devices.split(",")] if a.devices else None
    print_table(rows(a.quick, devices=devices))


if __name__ == "__main__":
    main()
