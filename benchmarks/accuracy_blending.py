"""Accuracy of the blending solvers on real-driven ground truth (writes docs/blending_accuracy.png).

Ground truth: the ICT-FaceKit face region of one identity (identity coefficients
``IDENTITY``) driven by the real Face Cap ARKit weights (235 frames, 30 fps) through
``arkit_to_ict.json``. The 32 MPEG-4 markers are sampled from it (databank space, no noise) and
reconstructed by each solver on the 25-example bank and on the 53-shape bank. Errors in mm.

    python benchmarks/accuracy_blending.py [--frames N] [--plot PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

import facemocap_jax as fm  # noqa: E402

IDENTITY = (1.0, -0.8, 0.6, -0.4, 0.3, 0.0, 0.0, 0.0)


def facecap_ict_weights(data: Path) -> np.ndarray:
    """(T, 53) ICT expression weights from the Face Cap take, in the ICT npz's order."""
    fc = fm.datasets.load_facecap(data)
    names = [str(n) for n in np.load(data / "ict" / "ict_facekit_face.npz")["expression_names"]]
    return np.asarray(fm.datasets.facecap_to_ict_weights(fc, names,
                                                         data / "ict" / "arkit_to_ict.json"),
                      np.float64)


def ground_truth(data: Path, frames: int | None = None, dtype=np.float32):
    """(bank25, bank53, dense ground truth (T, V, 3), markers (T, M, 3))."""
    ict = data / "ict" / "ict_facekit_face.npz"
    b25 = fm.databank_from_ict(ict, bank="paper25", identity_coeffs=IDENTITY, dtype=dtype)
    b53 = fm.databank_from_ict(ict, bank="shapes53", identity_coeffs=IDENTITY, dtype=dtype)
    w = facecap_ict_weights(data)
    if frames is not None:
        w = w[:frames]
    dense = np.asarray(fm.blend(b53, w.astype(dtype)))
    markers = dense[:, np.asarray(b53.feature_idx)]
    return b25, b53, dense, markers


SOLVERS = {
    "GA paper": lambda db, t, c: fm.ga_blend(db, t, key=jax.random.key(0), constraint=c),
    "GA parallel x8": lambda db, t, c: fm.ga_blend(db, t, key=jax.random.key(0), constraint=c,
                                                   offspring_per_generation=8),
    "lsq none": lambda db, t, c: fm.lsq_blend(db, t, constraint="none"),
    "lsq convex": lambda db, t, c: fm.lsq_blend(db, t, constraint="convex"),
    "lsq box": lambda db, t, c: fm.lsq_blend(db, t, constraint="box"),
    "hybrid (default)": None,
}


def hybrid_dense(db, t):
    """The library default (fm.fit_markers, solver fm.Hybrid()) on the feature points: dense
    frames (the shapes' weights and the corrective layer, on the whole face) and the per-frame
    marker RMS."""
    fp = fm.feature_points(db)
    fit = fm.fit_markers(fp, t)
    dense = fit.surface(db.examples - db.neutral[None], db.neutral)
    at = fit.surface(fp.deltas, fp.neutral)
    d2 = np.sum((np.asarray(at, np.float64) - np.asarray(t, np.float64)) ** 2, axis=-1)
    return dense, np.sqrt(np.nanmean(d2, axis=1))


def evaluate(data: Path, frames: int | None = None):
    """rows of (bank, solver, dense_rms_mm, dense_max_mm, marker_rms_mm) and per-frame errors."""
    b25, b53, dense, markers = ground_truth(data, frames)
    rows, curves = [], {}
    for bank_name, db, c in (("paper25", b25, "convex"), ("shapes53", b53, "box")):
        for sname, solve in SOLVERS.items():
            if solve is None:
                rec, fit = hybrid_dense(db, markers)
                mk = fit * 10.0
            else:
                res = solve(db, markers, c)
                rec = np.asarray(fm.blend(db, res.weights))
                mk = np.asarray(res.fitness) * 10.0
            err = np.linalg.norm(rec - dense, axis=-1) * 10.0  # cm -> mm
            rows.append((bank_name, sname, float(np.sqrt((err ** 2).mean())), float(err.max()),
                         float(np.sqrt((mk ** 2).mean()))))
            curves[(bank_name, sname)] = np.sqrt((err ** 2).mean(axis=1))
    return rows, curves


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--plot", default=str(Path(__file__).resolve().parents[1] / "docs"
                                          / "blending_accuracy.png"))
    args = ap.parse_args()
    root = Path(os.environ.get("FACEMOCAP_DATA", Path(__file__).resolve().parents[2] / "shared"
                               / "data"))
    rows, curves = evaluate(root, args.frames)
    print("| bank | solver | dense RMS (mm) | dense max (mm) | marker RMS (mm) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.3f} | {r[3]:.2f} | {r[4]:.3f} |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for ax, bank in zip(axes, ("paper25", "shapes53")):
        for (b, s), c in curves.items():
            if b == bank:
                ax.plot(np.arange(c.shape[0]) / 30.0, c, label=s)
        ax.set_title(f"{bank} bank: dense vertex RMS error per frame")
        ax.set_xlabel("time (s), Face Cap take, 30 fps")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("RMS error over 9,409 face vertices (mm)")
    axes[1].legend()
    fig.tight_layout()
    out = Path(args.plot)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=out.parent)
    os.close(fd)
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
