"""Cylindrical projection: 24k rays on a 700k-triangle scan against trimesh+embreex and igl.embree.

Run: ``python benchmarks/bench_projection.py``. The scan is the ICT head (face + head/neck)
upsampled twice with ``igl.upsample`` and a third midpoint subdivision on the first faces, to
700,000 triangles; the points are 24,000 scan vertices jittered by 3 mm (N(0, 0.3 cm)). Build
(index / BVH) and query are timed apart. Every reference casts the same rays (from the axis,
perpendicular to it, through the point), keeps all hits and picks the one whose radius is
closest to the point's, like ``project_cylindrical``.
"""

from __future__ import annotations

import time

import igl
import igl.embree
import jax
import numpy as np
import trimesh
from _harness import data_dir, header, row, time_jax, time_ref

import facemocap_jax as fm


def scan_700k(root):
    d = np.load(root / "ict" / "ict_facekit_face.npz")
    v = d["neutral"].astype(np.float64)
    f = np.concatenate([d["face_tris"], d["headneck_tris"]]).astype(np.int64)
    v2, f2 = igl.upsample(v, f, 2)
    v3, f3 = trimesh.remesh.subdivide(v2, f2, face_index=np.arange((700_000 - len(f2)) // 3))
    return np.asarray(v3), np.asarray(f3)


def _pick(foot, dirs, r, loc, ray_id, n):
    t = np.einsum("ij,ij->i", loc - foot[ray_id], dirs[ray_id])
    keep = t > 0
    loc, ray_id, t = loc[keep], ray_id[keep], t[keep]
    score = np.abs(t - r[ray_id])
    best = np.full(n, np.inf)
    np.minimum.at(best, ray_id, score)
    out = np.full((n, 3), np.nan)
    sel = score == best[ray_id]
    out[ray_id[sel]] = loc[sel]
    return np.isfinite(best), out


def main():
    header(("jax", "numpy", "trimesh", "embreex"))
    from importlib.metadata import version

    print(f"# libigl {version('libigl')}")
    root = data_dir()
    if root is None:
        print("# data folder not found (set FACEMOCAP_DATA)")
        return
    v, f = scan_700k(root)
    rng = np.random.default_rng(0)
    n = 24_000
    pts = v[rng.integers(0, len(v), n)] + rng.normal(0.0, 0.3, (n, 3))
    mesh32 = fm.Mesh(v.astype(np.float32), f)
    pts32 = pts.astype(np.float32)
    shape = f"N={n} F={len(f)}"

    # --- build -------------------------------------------------------------------------------
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        index = jax.block_until_ready(fm.cylindrical_index(mesh32))
        times.append(time.perf_counter() - t0)
    build_ms = 1e3 * min(times)
    origin = np.asarray(index.origin, np.float64)
    axis = np.asarray(index.frame[2], np.float64)
    h = (pts - origin) @ axis
    foot = origin + h[:, None] * axis
    dirs = pts - foot
    r = np.linalg.norm(dirs, axis=1)
    dirs /= r[:, None]
    tm = trimesh.Trimesh(v, f, process=False)

    def tm_build():
        return trimesh.ray.ray_pyembree.RayMeshIntersector(tm)

    def tm_query(inter):
        # the BVH is built lazily on the first query: time build as construction + one ray
        return inter.intersects_location(foot, dirs, multiple_hits=True)

    t_tm = []
    for _ in range(3):
        t0 = time.perf_counter()
        inter = tm_build()
        inter.intersects_location(foot[:1], dirs[:1], multiple_hits=False)
        t_tm.append(time.perf_counter() - t0)
    v32f = np.asfortranarray(v.astype(np.float32))
    f32f = np.asfortranarray(f.astype(np.int32))
    t_igl = []
    for _ in range(3):
        t0 = time.perf_counter()
        emb = igl.embree.EmbreeIntersector()
        emb.init(v32f, f32f, True)
        t_igl.append(time.perf_counter() - t0)
    print(f"# build: cylindrical_index {build_ms:.1f} ms (bins {index.n_theta}x{index.n_h}, "
          f"{index.n_leaves} leaves, {index.leaf_tris.shape[0]} pairs, k_cap {index.k_cap}, "
          f"k_max {index.k_max}); trimesh+embreex {1e3 * min(t_tm):.1f} ms; "
          f"igl.embree {1e3 * min(t_igl):.1f} ms")
    row("cyl_index build", shape, 0.0, build_ms, "trimesh+embreex", 1e3 * min(t_tm))
    row("cyl_index build", shape, 0.0, build_ms, "igl.embree init", 1e3 * min(t_igl))

    # --- query -------------------------------------------------------------------------------
    tm_ms, (loc, ray_id, _) = time_ref(tm_query, inter, repeat=5)
    ref_hit, ref_loc = _pick(foot, dirs, r, loc, ray_id, n)
    foot32, dirs32 = foot.astype(np.float32), dirs.astype(np.float32)

    def igl_query():
        hits = []
        for i in range(n):
            found, _ = emb.intersectRay(foot32[i], dirs32[i])
            hits.append(found)
        return hits

    igl_ms, igl_hits = time_ref(igl_query, repeat=3)
    igl_hit = np.array([len(hh) > 0 for hh in igl_hits])
    c, ms, (proj, hit) = time_jax(fm.project_cylindrical, pts32, index, repeat=9)
    hit = np.asarray(hit)
    both = hit & ref_hit
    err = float(np.abs(np.asarray(proj, np.float64)[both] - ref_loc[both]).max())
    print(f"# hits: ours {int(hit.sum())}, trimesh {int(ref_hit.sum())} "
          f"({int((hit != ref_hit).sum())} differ), igl {int(igl_hit.sum())}; "
          f"max |ours - trimesh| over common hits {err:.2e} cm")
    row("project_cylindrical", shape, c, ms, "trimesh+embreex", tm_ms, err)
    row("project_cylindrical", shape, c, ms, "igl.embree (loop)", igl_ms, err)
    with jax.enable_x64(True):
        index64 = fm.cylindrical_index(fm.Mesh(v, f))
        c, ms, (proj, hit) = time_jax(fm.project_cylindrical, pts, index64, repeat=5)
        hit = np.asarray(hit)
        both = hit & ref_hit
        err = float(np.abs(np.asarray(proj)[both] - ref_loc[both]).max())
        row("project_cylindrical", shape, c, ms, "trimesh+embreex", tm_ms, err, dtype="float64")


if __name__ == "__main__":
    main()
