"""Benchmark normalize_markers: 10,000 frames x 41 markers (3 rigid), float32 and float64.

References: a per-frame scipy ``Rotation.align_vectors`` loop and a numpy batched SVD (Kabsch
with reflection correction), both followed by applying the transform to all markers (rigid
translation rule). ``max_abs_err`` is the largest difference of the stabilized positions (cm).

    python benchmarks/bench_markers.py
"""

from __future__ import annotations

import jax
import numpy as np
from _harness import header, row, time_jax, time_ref

T, M, RIGID = 10_000, 41, (0, 1, 2)


def make_take(dtype, seed=0):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    face = rng.normal(scale=5.0, size=(M, 3))
    expr = 0.2 * rng.normal(size=(T, M, 3))
    expr[:, list(RIGID)] *= 0.05
    rot = Rotation.from_rotvec(0.2 * rng.normal(size=(T, 3))).as_matrix()
    trans = rng.normal(scale=2.0, size=(T, 3))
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


def main():
    import facemocap_jax as fm

    header()
    names = [f"m{i}" for i in range(M)]
    rigid = [names[i] for i in RIGID]
    for dt in ("float32", "float64"):
        with jax.enable_x64(dt == "float64"):
            pos = make_take(np.dtype(dt))
            take = fm.MarkerTake(pos, names, 60.0)

            def run(tk):
                return fm.normalize_markers(tk, rigid=rigid, translation="rigid").stabilized

            c, ms, out = time_jax(run, take)
            out = np.asarray(out, np.float64)
            ref_s, ref_out = time_ref(scipy_loop, pos.astype(np.float64), 0, repeat=3)
            row("normalize_markers", f"T={T} M={M} K=3", c, ms, "scipy align_vectors", ref_s,
                float(np.abs(out - ref_out).max()), dtype=dt)
            ref_n, ref_out2 = time_ref(numpy_svd, pos, 0)
            row("normalize_markers", f"T={T} M={M} K=3", c, ms, "numpy batched SVD", ref_n,
                float(np.abs(out - ref_out2).max()), dtype=dt)
            a = pos[:, list(RIGID)]
            b = np.broadcast_to(pos[0][list(RIGID)], a.shape)
            c2, ms2, _ = time_jax(lambda x, y: fm.fit_rigid(x, y).rotation, a, b)
            row("fit_rigid", f"B={T} K=3", c2, ms2, dtype=dt)


if __name__ == "__main__":
    main()
