"""Cylindrical projection: 24k rays on a 700k-triangle scan against trimesh+embreex and igl.embree.

Run: ``python benchmarks/bench_projection.py [--quick]`` (quick: the head upsampled once,
89k triangles, and 2,400 points). The scan is the ICT head (face + head/neck)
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
from _harness import data_dir, note, print_table, row, time_jax, time_ref

import facemocap_jax as fm


def scan_700k(root, quick=False):
    d = np.load(root / "ict" / "ict_facekit_face.npz")
    v = d["neutral"].astype(np.float64)
    f = np.concatenate([d["face_tris"], d["headneck_tris"]]).astype(np.int64)
    if quick:
        return igl.upsample(v, f, 1)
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


def rows(quick: bool = False) -> list[dict]:
    """Index build and 24k-point queries against trimesh+embreex and igl.embree (data folder)."""
    root = data_dir()
    if root is None:
        note("project_cylindrical skipped: real data folder not found (set FACEMOCAP_DATA)")
        return []
    v, f = scan_700k(root, quick)
    out = []
    rng = np.random.default_rng(0)
    n = 2_400 if quick else 24_000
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
    note(f"projection build: cylindrical_index {build_ms:.1f} ms (bins "
         f"{index.n_theta}x{index.n_h}, {index.n_leaves} leaves, {index.leaf_tris.shape[0]} "
         f"pairs, k_cap {index.k_cap}, "
         f"k_max {index.k_max}); trimesh+embreex {1e3 * min(t_tm):.1f} ms; "
         f"igl.embree {1e3 * min(t_igl):.1f} ms")
    out.append(row("cyl_index build", shape, 0.0, build_ms, "trimesh+embreex", 1e3 * min(t_tm),
                   note="min of 3 builds"))
    out.append(row("cyl_index build", shape, 0.0, build_ms, "igl.embree init", 1e3 * min(t_igl),
                   note="min of 3 builds"))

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
    note(f"projection hits: ours {int(hit.sum())}, trimesh {int(ref_hit.sum())} "
         f"({int((hit != ref_hit).sum())} differ), igl {int(igl_hit.sum())}; "
         f"max |ours - trimesh| over common hits {err:.2e} cm")
    out.append(row("project_cylindrical", shape, c, ms, "trimesh+embreex", tm_ms, err))
    out.append(row("project_cylindrical", shape, c, ms, "igl.embree (loop)", igl_ms, err))
    if quick:
        return out
    with jax.enable_x64(True):
        index64 = fm.cylindrical_index(fm.Mesh(v, f))
        c, ms, (proj, hit) = time_jax(fm.project_cylindrical, pts, index64, repeat=5)
        hit = np.asarray(hit)
        both = hit & ref_hit
        err = float(np.abs(np.asarray(proj)[both] - ref_loc[both]).max())
        out.append(row("project_cylindrical", shape, c, ms, "trimesh+embreex", tm_ms, err,
                       dtype="float64"))
    return out


def main():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    print_table(rows(ap.parse_args().quick),
                modules=("jax", "numpy", "igl", "trimesh", "embreex"))


if __name__ == "__main__":
    main()
