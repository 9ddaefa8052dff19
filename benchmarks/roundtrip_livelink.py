"""A real-driven round trip: Live Link Face curves -> ICT face -> AnimFace markers -> C3D ->
``facemocap reconstruct --format livelink`` -> curves again.

1. The shared Live Link Face ROM take (``performance/livelink_alex_rom_3.csv``, a real iPhone
   recording, 4,030 rows at 30 fps) drives the ICT face (shapes53) through the built-in ARKit map
   (``fm.animation_from_curves``), with the take's own head yaw/pitch/roll as head motion.
2. AnimFace's 41 markers are read off the driven surface. ``--placement real`` (default): each
   marker sits where this performer's marker really is: the AnimFace Cheeks take's neutral markers
   after the calibration's similarity onto ICT (``Alignment.positions``), moved to their closest
   point of the ICT neutral surface -- not at the shipped map's points (which come from the Jaw
   take through a thin-plate warp). ``--placement map``: exactly at the shipped map's points.
3. Head motion (smooth, up to about 12 degrees and 3 cm: the ROM's own head columns are all 0),
   0.3 mm of Gaussian noise per coordinate; 1 s of neutral (zero curves, the first frame's head
   pose) first; written as a C3D in mm.
4. ``facemocap reconstruct take.c3d ict:...#shapes53 --marker-map animface --out x.csv
   --format livelink`` (the default solver, and ``--solver lsq`` = box least squares); the CSV is
   read back with ``fm.load_livelink``.

Reported: the curve RMS over the curves skin markers can see (all but the 8 eye-look curves and
``tongueOut``; ICT has no tongue shape) and the dense RMS in mm against the driven surface (in
the databank's frame, head motion removed), both after the neutral second; the dense RMS of the
full reconstruction (shapes + corrective layer) and of the shape weights alone.

    python benchmarks/roundtrip_livelink.py [--placement real|map] [--noise-mm 0.3] [--frames N]
        [--split [--corrective R]]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import facemocap_jax as fm  # noqa: E402
from facemocap_jax import arkit, mpeg4  # noqa: E402
from facemocap_jax._topology import barycentric, closest_points  # noqa: E402

#: Curves no skin marker sees: the eye-look curves (the eyeball) and the tongue.
HIDDEN = tuple(n for n in arkit.NAMES if n.startswith("eyeLook")) + ("tongueOut",)


def _data() -> Path:
    return Path(os.environ.get("FACEMOCAP_DATA", Path(__file__).resolve().parents[2]
                               / "shared" / "data"))


def placement(bank, data: Path, kind: str) -> fm.MarkerMap:
    """Where the 41 markers sit on the ICT face (triangle + barycentric weights)."""
    shipped = fm.animface_ict_map()
    if kind == "map":
        return shipped
    take = fm.datasets.load_animface(data, take="Cheeks")
    cal = fm.calibrate(take, bank, rigid=mpeg4.ANIMFACE_RIGID, marker_map=shipped,
                       scale_pairs=fm.ANIMFACE_SCALE_PAIRS, solver=fm.LSQ())
    pos = np.asarray(cal.alignment.positions, np.float64)
    names = cal.features.names
    v, f = np.asarray(bank.neutral, np.float64), np.asarray(bank.faces)
    cp, tri, dist = closest_points(pos, v, f)
    ids = f[tri]
    w = barycentric(cp, v[ids[:, 0]], v[ids[:, 1]], v[ids[:, 2]])
    return fm.MarkerMap(tuple(names), ids.astype(np.int32), w, dist)


def head_motion(n: int, rate: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3, 3) rotations and (T, 3) translations (cm): smooth sums of sines, up to about
    12 degrees of yaw, 8 of pitch and 5 of roll and 3 cm of translation (the shared ROM's
    own HeadYaw/Pitch/Roll columns are all 0: its head pose was not recorded)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    def wave(amp):
        f = rng.uniform(0.05, 0.4, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        return amp * np.sin(2 * np.pi * f[None] * t[:, None] + ph[None]).mean(1) * 1.7
    ypr = np.stack([wave(np.radians(12)), wave(np.radians(8)), wave(np.radians(5))], 1)
    move = np.stack([wave(3.0), wave(1.5), wave(2.0)], 1)
    return arkit.head_matrix(ypr), move


def make_take(bank, curves: fm.Curves, where: fm.MarkerMap, *, noise_mm: float, seed: int = 0):
    """The driven truth (weights, stabilized dense) and the marker take in mm."""
    amap = arkit.arkit_map([bank.example_names[k] for k in range(bank.n_examples)])
    ark = np.stack([curves.values[:, curves.names.index(arkit.livelink_name(n))]
                    for n in arkit.NAMES], 1).astype(np.float64)
    n0 = int(round(curves.rate))  # 1 s of neutral first
    ark = np.concatenate([np.zeros((n0, 52)), ark])
    rot, move = head_motion(len(ark) - n0, curves.rate)
    rot = np.concatenate([np.repeat(rot[:1], n0, 0), rot])
    move = np.concatenate([np.repeat(move[:1], n0, 0), move])
    weights = ark @ amap.from_arkit.T  # (T, K)
    neutral = np.asarray(bank.neutral, np.float64)
    deltas = np.asarray(bank.examples, np.float64) - neutral[None]
    ids, bw = np.asarray(where.vertices), np.asarray(where.weights)
    # markers on the driven surface (neutral + weights @ deltas) at their barycentric points
    base = np.einsum("mjc,mj->mc", neutral[ids], bw)
    dm = np.einsum("kmjc,mj->kmc", deltas[:, ids], bw)  # (K, M, 3)
    stab = base[None] + np.einsum("tk,kmc->tmc", weights, dm)
    centre = base.mean(0)  # the head turns about the markers' centre
    moved = np.einsum("tij,tmj->tmi", rot, stab - centre) + centre + move[:, None]
    rng = np.random.default_rng(seed)
    moved = moved + rng.normal(0.0, noise_mm / 10.0, moved.shape)
    take = fm.MarkerTake(moved.astype(np.float32), where.names, curves.rate)  # cm
    return ark, weights, take, rot


def _cli(*args) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "facemocap_jax.cli", *map(str, args)], check=True)
    return time.perf_counter() - t0


def _score(csv: Path, npz: Path, ark, weights, bank, skip: int) -> dict:
    """Curve RMS (the curves markers see) and dense RMS (mm) after the first ``skip`` frames."""
    seen = [i for i, n in enumerate(arkit.NAMES) if n not in HIDDEN]
    got = fm.load_livelink(csv)
    rec = np.stack([got.values[:, got.names.index(arkit.livelink_name(n))]
                    for n in arkit.NAMES], 1).astype(np.float64)
    d = (rec - ark)[skip:, seen]
    anim = fm.load_animation(npz)
    neutral = np.asarray(bank.neutral, np.float64)
    deltas = np.asarray(bank.examples, np.float64) - neutral[None]
    truth = neutral[None] + np.einsum("tk,kvc->tvc", weights[skip:], deltas)

    def dense(a) -> float:
        x = np.asarray(a.frames(), np.float64)[skip:]
        return float(np.sqrt(np.mean(np.sum((x - truth) ** 2, -1))) * 10)

    return {"curve_rms": float(np.sqrt(np.mean(d ** 2))),
            "curve_rms_per_curve": {arkit.NAMES[i]: float(np.sqrt(np.mean(d[:, j] ** 2)))
                                    for j, i in enumerate(seen)},
            "dense_rms_mm": dense(anim), "dense_rms_mm_shapes_only": dense(anim.shapes_only())}


def _head_error(npz: Path, cal: Path, rot, first: int) -> dict:
    """The head rotation's error (degrees) against the true head motion: ``Animation.head_rotation``
    (databank axes, relative to the calibration's reference frame) against ``rot[t] @
    rot[ref].T`` seen in the databank's axes (``Alignment.rotation``); ``first``: the take's
    first frame in ``rot``."""
    al = fm.load_calibration(cal).alignment
    a = np.asarray(al.rotation, np.float64)
    anim = fm.load_animation(npz)
    est = np.asarray(anim.head_rotation, np.float64)
    rel = rot[first:first + len(est)] @ rot[al.reference_frame].T
    true = np.einsum("ij,tjk,lk->til", a, rel, a)
    cos = (np.einsum("tij,tij->t", est, true) - 1) / 2
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))[np.asarray(anim.valid)]
    return {"head_rms_deg": float(np.sqrt(np.mean(ang ** 2))),
            "head_p99_deg": float(np.percentile(ang, 99))}


def _with_pose(cal: Path, pose: str) -> Path:
    """A copy of a Hybrid calibration whose solver has ``pose`` (the fitted state is the same:
    ``Hybrid.fit`` does not depend on it)."""
    c = fm.load_calibration(cal)
    out = cal.with_name(cal.stem.replace(".cal", "") + f".{pose}.cal.npz")
    fm.save_calibration(c._replace(solver=fm.Hybrid(**(c.solver.settings() | {"pose": pose}))),
                        out)
    return out


def run(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--placement", choices=("real", "map"), default="real")
    ap.add_argument("--noise-mm", type=float, default=0.3)
    ap.add_argument("--frames", type=int, default=None, help="first N rows of the ROM only")
    ap.add_argument("--solvers", default="hybrid,lsq")
    ap.add_argument("--split", action="store_true",
                    help="calibrate on the first half (facemocap calibrate, with and without "
                    "--refine markers), reconstruct the second half with the calibration")
    ap.add_argument("--corrective", type=int, default=None, metavar="R",
                    help="with --split: also calibrate with --corrective R (a rank-R "
                    "per-performer corrective of the bank), without and with --refine markers")
    ap.add_argument("--solver-pose", choices=("fields", "lm"), default=None,
                    help="also run the hybrid with Hybrid(pose=...) through a calibration file "
                    "(facemocap calibrate, the solver's pose option set, reconstruct "
                    "--calibration), with the head rotation's error against the true head "
                    "motion; the fields run goes through the same path")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    data = _data()
    ict = data / "ict" / "ict_facekit_face.npz"
    spec = f"ict:{ict}#shapes53"
    bank = fm.databank_from_ict(ict, bank="shapes53")
    curves = fm.load_livelink(data / "performance" / "livelink_alex_rom_3.csv")
    if args.frames:
        curves = curves._replace(values=curves.values[:args.frames],
                                 timecodes=None if curves.timecodes is None
                                 else curves.timecodes[:args.frames])
    where = placement(bank, data, args.placement)
    ark, weights, take, rot = make_take(bank, curves, where, noise_mm=args.noise_mm)
    n0 = int(round(curves.rate))
    out = {"placement": args.placement, "noise_mm": args.noise_mm, "frames": take.n_frames,
           "rate": take.rate, "split": args.split, "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        half = n0 + (take.n_frames - n0) // 2
        whole = tmp / "roundtrip.c3d"
        fm.save_c3d(take, whole, units="mm")
        first, second = tmp / "first.c3d", tmp / "second.c3d"
        fm.save_c3d(take.frames(0, half), first, units="mm")
        fm.save_c3d(take.frames(half), second, units="mm")
        for solver in args.solvers.split(","):
            flags = ["--solver", "lsq", "--constraint", "box"] if solver == "lsq" else [
                "--solver", solver]
            runs = [("", None, None)] if not args.split else [("", None, None),
                                                              (" refined", "markers", None)]
            if args.solver_pose and solver == "hybrid":
                runs += [(" pose fields", None, None), (f" pose {args.solver_pose}", None, None)]
            if args.split and args.corrective:
                r = args.corrective
                runs += [(f" corrective {r}", None, r), (f" refined, corrective {r}", "markers", r)]
            for label, refine, corr in runs:
                name = solver + label
                csv, npz = tmp / f"{name}.csv", tmp / f"{name}.npz"
                pose = label.split("pose ")[1] if "pose " in label else None
                if pose and not args.split:  # through a calibration on the whole take
                    cal = tmp / f"{name}.cal.npz"
                    _cli("calibrate", whole, "--databank", spec, "--marker-map", "animface",
                         *flags, "-o", cal)
                    cal = _with_pose(cal, pose)
                    src, skip, a, w, c3d, start = ["--calibration", cal], n0, ark, weights, whole, 0
                elif args.split:
                    cal = tmp / f"{name}.cal.npz"
                    _cli("calibrate", first, "--databank", spec, "--marker-map", "animface",
                         *flags, *(["--refine", refine] if refine else []),
                         *(["--corrective", corr] if corr else []), "-o", cal)
                    if pose:
                        cal = _with_pose(cal, pose)
                    src, skip, a, w = ["--calibration", cal], 0, ark[half:], weights[half:]
                    c3d, start = second, half
                else:
                    src = ["--databank", spec, "--marker-map", "animface", *flags]
                    skip, a, w, c3d = n0, ark, weights, whole
                wall = _cli("reconstruct", c3d, *src, "--out", csv, "--format", "livelink")
                _cli("reconstruct", c3d, *src, "--out", npz)
                r = out["runs"][name] = _score(csv, npz, a, w, bank, skip) | {"cli_seconds": wall}
                if pose:
                    r |= _head_error(npz, cal, rot, start)
                    print(f"{name}: head rotation error RMS {r['head_rms_deg']:.3f} deg, p99 "
                          f"{r['head_p99_deg']:.3f} deg", flush=True)
                print(f"{name}: curve RMS {r['curve_rms']:.3f}, dense {r['dense_rms_mm']:.2f} mm "
                      f"(shapes only {r['dense_rms_mm_shapes_only']:.2f} mm), reconstruct CLI "
                      f"{wall:.1f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    run()
