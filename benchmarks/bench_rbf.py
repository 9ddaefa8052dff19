"""RBF warp: 100 landmarks -> 100k points against scipy.interpolate.RBFInterpolator.

Run: ``python benchmarks/bench_rbf.py [--quick]`` (quick: 10k points). Fit + evaluate (rbf_deform) and evaluate only
(rbf_apply of a reused fit) in float32, plus float64 (x64) for the accuracy column.
"""

from __future__ import annotations

import jax
import numpy as np
from _harness import print_table, row, time_jax, time_ref
from scipy.interpolate import RBFInterpolator

import facemocap_jax as fm


def rows(quick: bool = False) -> list[dict]:
    """rbf_deform (fit + evaluate) and rbf_apply (reused fit), float32 and float64 (quick: 32)."""
    rng = np.random.default_rng(0)
    L, N = 100, 10_000 if quick else 100_000
    src = rng.uniform(-10, 10, (L, 3))
    tgt = src + rng.normal(0, 0.5, (L, 3))
    pts = rng.uniform(-10, 10, (N, 3))
    shape = f"L={L} N={N}"

    def ref():
        return pts + RBFInterpolator(src, tgt - src, kernel="thin_plate_spline", degree=1)(pts)

    ref_ms, ref_out = time_ref(ref, repeat=3 if quick else 5)
    out = []
    for dt in ("float32",) if quick else ("float32", "float64"):
        with jax.enable_x64(dt == "float64"):
            s, t, p = (jax.numpy.asarray(a, dtype=dt) for a in (src, tgt, pts))
            c, ms, res = time_jax(fm.rbf_deform, p, s, t)
            err = float(np.abs(np.asarray(res, np.float64) - ref_out).max())
            out.append(row("rbf_deform tps", shape, c, ms, "scipy RBFInterpolator", ref_ms, err,
                           dtype=dt))
            warp = fm.rbf_fit(s, t)
            c, ms, res = time_jax(fm.rbf_apply, warp, p)
            out.append(row("rbf_apply (reused fit)", shape, c, ms, "scipy RBFInterpolator",
                           ref_ms, float(np.abs(np.asarray(res, np.float64) - ref_out).max()),
                           dtype=dt))
    return out


def main():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    print_table(rows(ap.parse_args().quick))


if __name__ == "__main__":
    main()
