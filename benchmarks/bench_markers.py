"""Benchmark normalize_markers: 10,000 frames x 41 markers (3 rigid), float32 and float64.

References: a per-frame scipy ``Rotation.align_vectors`` loop and a numpy batched SVD (Kabsch
with reflection correction), both followed by applying the transform to all markers (rigid
translation rule). ``max_abs_err`` is the largest difference of the stabilized positions (cm).

    python benchmarks/bench_markers.py [--quick]

Targets (issue 11): >= 100x the scipy loop in float32, >= 50x in float64.
"""

from __future__ import annotations

import jax
import numpy as np
from _harness import print_table, row, time_jax, time_ref

T, M, RIGID = 10_000, 41, (0, 1, 2)
TARGET = {"float32": 100, "float64": 50}


def make_take(dtype, seed=0, frames=T):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    face = rng.normal(scale=5.0, size=(M, 3))
    expr = 0.2 * rng.normal(size=(frames, M, 3))
    expr[:, list(RIGID)] *= 0.05
    rot = Rotation.from_rotvec(0.2 * rng.normal(size=(frames, 3))).as_matrix()
    trans = rng.normal(scale=2.0, size=(frames, 3))
    pos = np.einsum("tij,tmj->tmi", rot, face[None] + expr) + trans[:, None]
    return pos.astype(dtype)


def scipy_loop(pos, ref):
    from scipy.spatial.transform import Rotation

    b = pos[ref][list(RIGID)]
    cb = b.mean(0)
    out = np.empty_like(pos)
    for t in range(pos.shape[0]):
        a = pos[t][list(RIGID)]
        ca = a.mean(0)
        r, _ = Rotation.align_vectors(b - cb, a - ca)
        R = r.as_matrix()
        out[t] = (pos[t] - ca) @ R.T + cb
    return out


def numpy_svd(pos, ref):
    a = pos[:, list(RIGID)]
    b = pos[ref][list(RIGID)]
    ca = a.mean(1, keepdims=True)
    cb = b.mean(0)
    H = np.einsum("tki,kj->tij", a - ca, b - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("tij,tjk->tik", U, Vt)))
    U[:, :, 2] *= d[:, None]
    R = np.einsum("tji,tkj->tik", Vt, U)  # R = V U^T
    return np.einsum("tij,tmj->tmi", R, pos - ca) + cb


def gate_reference(x):
    """The gate's statistics as numpy's median and percentile give them (float64 points)."""
    from facemocap_jax._memory import finite_points, point_distances
    from facemocap_jax.markers import _ROBUST_FRAMES, IMPLAUSIBLE_EXTENT

    xs = x[:: max(1, -(-x.shape[0] // _ROBUST_FRAMES))]
    pts = xs[finite_points(xs)].astype(np.float64)
    c = np.median(pts, axis=0)
    return c, IMPLAUSIBLE_EXTENT * float(np.percentile(point_distances(pts[None], c)[0], 90)) + 1


def rows(quick: bool = False) -> list[dict]:
    """normalize_markers and fit_rigid rows, float32 and float64 (quick: float32, 1,000 frames)."""
    import facemocap_jax as fm
    from facemocap_jax.markers import _gate

    frames = 1_000 if quick else T
    out = []
    names = [f"m{i}" for i in range(M)]
    rigid = [names[i] for i in RIGID]
    for dt in ("float32",) if quick else ("float32", "float64"):
        with jax.enable_x64(dt == "float64"):
            pos = make_take(np.dtype(dt), frames=frames)
            take = fm.MarkerTake(pos, names, 60.0)

            def run(tk):
                return fm.normalize_markers(tk, rigid=rigid, translation="rigid").stabilized

            c, ms, res = time_jax(run, take)
            res = np.asarray(res, np.float64)
            case = f"T={frames} M={M} K=3"
            ref_s, ref_out = time_ref(scipy_loop, pos.astype(np.float64), 0,
                                      repeat=1 if quick else 3, warmup=0 if quick else 1)
            out.append(row("normalize_markers", case, c, ms, "scipy align_vectors", ref_s,
                           float(np.abs(res - ref_out).max()), dtype=dt, target=TARGET[dt],
                           note=f"{frames / ms * 1e3:,.0f} frames/s"))
            ref_n, ref_out2 = time_ref(numpy_svd, pos, 0, repeat=3 if quick else 5)
            out.append(row("normalize_markers", case, c, ms, "numpy batched SVD", ref_n,
                           float(np.abs(res - ref_out2).max()), dtype=dt))
            if dt == "float32":  # the implausible-sample gate's two statistics (host)
                g_ms, g = time_ref(_gate, pos, repeat=5 if quick else 11)
                r_ms, r = time_ref(gate_reference, pos, repeat=5 if quick else 11)
                out.append(row("normalize: gate statistics", f"T={frames} M={M}", 0.0, g_ms,
                               "np.median + np.percentile", r_ms,
                               float(np.abs(g[0] - r[0]).max() + abs(g[1] - r[1])), dtype=dt,
                               note="median position, 90th-percentile extent (same numbers)"))
            a = pos[:, list(RIGID)]
            b = np.broadcast_to(pos[0][list(RIGID)], a.shape)
            c2, ms2, _ = time_jax(lambda x, y: fm.fit_rigid(x, y).rotation, a, b)
            out.append(row("fit_rigid", f"B={frames} K=3", c2, ms2, dtype=dt))
    return out


def main():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    print_table(rows(ap.parse_args().quick))


if __name__ == "__main__":
    main()
