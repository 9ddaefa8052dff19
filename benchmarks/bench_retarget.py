"""Benchmark: expression cloning (fm.clone_map precompute + fm.apply_clone per-frame kernel).

    python benchmarks/bench_retarget.py [--quick] [--frames 1000] [--side 155]

A 155 x 155 grid face (24,025 vertices) and 1,000 frames, float32. Rows:
- clone_map (same topology): precompute of the per-vertex transfer matrices (first call =
  compile + run, then the median of warm runs);
- apply_clone (same topology): the jitted kernel, against a numpy einsum reference
  ``tn + einsum("vij,tvj->tvi", M, frames - sn)``; frames per second in the shape column;
- apply_clone (different topology): barycentric gather of three source vertices per target
  vertex, then the transfer; numpy reference = fancy-index gather + einsum.
With the real data folder present it also prints the ICT identity-transfer errors (mm).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _harness import data_dir, print_table, row, time_jax, time_ref

import facemocap_jax as fm


def grid(side, jitter=0.25, seed=0):
    u, v = np.meshgrid(np.linspace(-9, 9, side), np.linspace(-11, 11, side))
    rng = np.random.default_rng(seed)
    u = u + rng.uniform(-jitter, jitter, u.shape) * (18 / side)
    v = v + rng.uniform(-jitter, jitter, v.shape) * (22 / side)
    z = 4.0 * np.exp(-(u ** 2 + v ** 2) / 40.0) + 0.6 * np.sin(u / 2) * np.cos(v / 3)
    verts = np.stack([u.ravel(), v.ravel(), z.ravel()], 1)
    idx = np.arange(side * side).reshape(side, side)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return verts.astype(np.float32), faces.astype(np.int32)


def ict_accuracy(root):
    z = np.load(root / "ict" / "ict_facekit_face.npz")
    nf = 9409
    neu = z["neutral"][:nf].astype(np.float64)
    ex = z["expression_deltas"][:, :nf].astype(np.float64)
    idd = z["identity_deltas"][:, :nf].astype(np.float64)
    faces = z["face_tris"]
    w = np.asarray(fm.datasets.facecap_to_ict_weights(
        fm.datasets.load_facecap(root), [str(n) for n in z["expression_names"]],
        root / "ict" / "arkit_to_ict.json"), np.float64)
    motion = np.einsum("tk,kvc->tvc", w, ex)
    n_a = neu + np.einsum("k,kvc->vc", np.array([1.0, -0.5, 0.3, 0, 0, 0, 0, 0]), idd)
    n_b = neu + np.einsum("k,kvc->vc", np.array([-1.0, 1.0, 0.5, -0.5, 0.8, 0, 0, 0]), idd)
    from scipy.spatial.transform import Rotation

    r = Rotation.from_euler("xyz", [10, 25, -5], degrees=True).as_matrix()
    t = np.array([3.0, -2.0, 1.0])
    stretch = np.array([1.3, 1.0, 1.1])
    cases = {
        "B (ICT additive truth)": (n_b, n_b + motion),
        "A x1.2 + rotation": (1.2 * n_a @ r.T + t, 1.2 * (n_a + motion) @ r.T + t),
        "B x1.2 + rotation": (1.2 * n_b @ r.T + t, 1.2 * (n_b + motion) @ r.T + t),
        "A stretched (1.3,1,1.1)": (n_a * stretch, (n_a + motion) * stretch),
    }
    f32 = np.float32
    src = fm.Mesh(n_a.astype(f32), faces)
    fa = (n_a + motion).astype(f32)
    print(f"\n# ICT face region (9,409 v), Face Cap performance ({len(fa)} frames); identity A -> "
          "target; errors in mm against the target driven directly")
    print(f"# motion itself: RMS {np.sqrt((np.linalg.norm(motion, axis=-1) ** 2).mean()) * 10:.2f}"
          f" mm, p95 {np.percentile(np.linalg.norm(motion, axis=-1), 95) * 10:.2f} mm")
    print(f"{'target':<26} {'clone RMS':>10} {'clone p95':>10} {'naive RMS':>10} {'naive p95':>10}")
    for name, (tn, gt) in cases.items():
        out = np.asarray(fm.clone_motion(src, fa, fm.Mesh(tn.astype(f32), faces),
                                         warn=False).frames, np.float64)
        naive = tn + fa - n_a

        def err(p):
            e = np.linalg.norm(p - gt, axis=-1) * 10.0
            return np.sqrt((e ** 2).mean()), np.percentile(e, 95)

        (cr, cp), (nr, npp) = err(out), err(naive)
        print(f"{name:<26} {cr:>10.3f} {cp:>10.3f} {nr:>10.3f} {npp:>10.3f}")


def rows(quick: bool = False, *, frames=None, side=None) -> list[dict]:
    """clone_map / apply_clone rows on a grid face (quick: 100 frames, 60 x 60 grid)."""
    n = frames or (100 if quick else 1000)
    side = side or (60 if quick else 155)
    out = []
    verts, faces = grid(side)
    nv = len(verts)
    rng = np.random.default_rng(1)
    src = fm.Mesh(verts, faces)
    tv = (verts * np.array([1.15, 0.95, 1.05], np.float32)[None]).astype(np.float32)
    tv[:, 2] += (0.02 * tv[:, 0] ** 2).astype(np.float32)
    tgt = fm.Mesh(tv, faces)
    # smooth per-frame motion: a few random modes
    modes = (0.3 * rng.standard_normal((6, nv, 3))).astype(np.float32)
    w = rng.uniform(0, 1, (n, 6)).astype(np.float32)
    frames = (verts[None] + np.einsum("tk,kvc->tvc", w, modes)).astype(np.float32)
    frames_j = jnp.asarray(frames)
    shape = f"T={n} V={nv}"

    # precompute
    t0 = time.perf_counter()
    cmap = jax.block_until_ready(fm.clone_map(src, tgt, warn=False))
    first = time.perf_counter() - t0
    pre_ms, _ = time_ref(lambda: jax.block_until_ready(fm.clone_map(src, tgt, warn=False)),
                         repeat=3, warmup=0)
    out.append(row("clone_map same-topo", f"V={nv}", first, pre_ms))

    m = np.asarray(cmap.matrix)

    def ref_same(fr):
        return tv[None] + np.einsum("vij,tvj->tvi", m, fr - verts[None])

    # the memory floor: one elementwise pass over the frames into a fresh output
    comp, floor_ms, _ = time_jax(jax.jit(lambda x: x + 1.0), frames_j)
    out.append(row("floor: jnp x + 1", shape, comp, floor_ms))
    comp, run_ms, res = time_jax(fm.apply_clone, cmap, frames_j)
    ref_ms, ref = time_ref(ref_same, frames, repeat=3)
    err = float(np.abs(np.asarray(res.frames) - ref).max())
    out.append(row("apply_clone same-topo", shape, comp, run_ms, "numpy einsum", ref_ms, err,
                   note=f"{n / run_ms * 1e3:,.0f} frames/s"))

    # different topology: a second grid (same vertex count, other sampling) as the target
    v2, f2 = grid(side, jitter=0.35, seed=7)
    v2 = (v2 * np.float32(0.97)).astype(np.float32)
    tgt2 = fm.Mesh(v2, f2)
    lm = np.array([0, side - 1, nv - side, nv - 1, nv // 2, nv // 3, 2 * nv // 3])
    t0 = time.perf_counter()
    corr = fm.build_correspondence(src, tgt2, source_landmarks=v2[lm], target_landmarks=lm)
    corr_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cmap2 = jax.block_until_ready(fm.clone_map(src, tgt2, correspondence=corr, warn=False))
    out.append(row("build_correspondence", f"V={nv} -> V'={nv}", corr_s, float("nan"),
                   note="compile_s = one call"))
    out.append(row("clone_map diff-topo", f"V={nv} -> V'={nv}", time.perf_counter() - t0,
                   float("nan"), note="compile_s = one call"))
    ids, wts, m2 = np.asarray(cmap2.source_ids), np.asarray(cmap2.weights), np.asarray(cmap2.matrix)

    def ref_diff(fr):
        d = fr - verts[None]
        d = (d[:, ids[:, 0]] * wts[None, :, 0:1] + d[:, ids[:, 1]] * wts[None, :, 1:2]
             + d[:, ids[:, 2]] * wts[None, :, 2:3])
        return v2[None] + np.einsum("vij,tvj->tvi", m2, d)

    comp, run_ms, res = time_jax(fm.apply_clone, cmap2, frames_j)
    ref_ms, ref = time_ref(ref_diff, frames, repeat=3)
    err = float(np.abs(np.asarray(res.frames) - ref).max())
    out.append(row("apply_clone diff-topo", shape, comp, run_ms, "numpy gather+einsum", ref_ms,
                   err, note=f"{n / run_ms * 1e3:,.0f} frames/s"))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--side", type=int, default=None)
    ap.add_argument("--render", default=None, help="write the Lee Perry-Smith figure (PNG) only")
    args = ap.parse_args()
    if args.render:
        render(data_dir(), args.render)
        return
    print_table(rows(args.quick, frames=args.frames, side=args.side))
    root = data_dir()
    if root is not None and (root / "ict" / "ict_facekit_face.npz").is_file():
        ict_accuracy(root)


# ----------------------------------------------------------------------------------------------
# figure: ICT expressions cloned onto the Lee Perry-Smith head (different topology)
# ----------------------------------------------------------------------------------------------

def lps_clone(root, landmarks_json):
    """ICT generic face -> Lee Perry-Smith head (shoulders cut at y > -1): (cmap, frames...)."""
    z = np.load(root / "ict" / "ict_facekit_face.npz")
    nf = 9409
    neu = z["neutral"][:nf].astype(np.float32)
    names = list(z["expression_names"])
    ex = z["expression_deltas"][:, :nf]

    def expr(**w):
        return neu + sum(np.float32(v) * ex[names.index(k)] for k, v in w.items())

    poses = {
        "neutral": neu,
        "jawOpen": expr(jawOpen=0.8),
        "smile": expr(mouthSmile_L=1.0, mouthSmile_R=1.0, cheekSquint_L=0.5, cheekSquint_R=0.5),
        "pucker + brows up": expr(mouthPucker=1.0, browInnerUp_L=1.0, browInnerUp_R=1.0,
                                  browOuterUp_L=0.8, browOuterUp_R=0.8),
        "blink L, sneer": expr(eyeBlink_L=1.0, noseSneer_L=0.8, noseSneer_R=0.8,
                               mouthLeft=0.5),
    }
    s = np.load(root / "scans" / "lee_perry_smith_head.npz")
    v, f = s["vertices"].astype(np.float32), s["triangles"].astype(np.int64)
    keep = v[:, 1] > -1.0
    fk = f[keep[f].all(1)]
    used = np.unique(fk)
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    v, fk = v[used], remap[fk]
    lm = json.loads(landmarks_json.read_text())
    ict_ids, scan_ids = np.asarray(lm["ict_vertex_ids"]), np.asarray(lm["scan_vertex_ids"])
    ok = remap[scan_ids] >= 0
    src, tgt = fm.Mesh(neu, z["face_tris"]), fm.Mesh(v, fk)
    t0 = time.perf_counter()
    cmap = fm.clone_map(src, tgt, source_landmarks=ict_ids[ok],
                        target_landmarks=remap[scan_ids[ok]], warn=False)
    jax.block_until_ready(cmap)
    map_s = time.perf_counter() - t0
    src_frames = np.stack(list(poses.values()))
    out = np.asarray(fm.apply_clone(cmap, src_frames).frames)
    return src, tgt, cmap, list(poses), src_frames, out, map_s


def _draw(ax, verts, faces, disp, vmax, light=(0.3, 0.4, 1.0)):
    import matplotlib.cm as mcm
    from matplotlib.collections import PolyCollection

    p = verts[faces]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    front = n[:, 2] > 0
    lt = np.asarray(light) / np.linalg.norm(light)
    shade = np.clip(n @ lt, 0, 1)[front]
    order = np.argsort(p[front][:, :, 2].mean(1))
    tri = p[front][order]
    d = disp[faces][front][order].mean(1) / vmax
    col = mcm.magma_r(np.clip(d, 0, 1) * 0.75)[:, :3]
    base = 0.35 + 0.65 * shade[order][:, None]
    rgb = np.clip(base * (0.55 * col + 0.45), 0, 1)
    ax.add_collection(PolyCollection(tri[:, :, :2], facecolors=rgb, edgecolors="none"))
    ax.set_xlim(verts[:, 0].min(), verts[:, 0].max())
    ax.set_ylim(verts[:, 1].min(), verts[:, 1].max())
    ax.set_aspect("equal")
    ax.axis("off")


def render(root, path):
    import os
    import tempfile

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lm = Path(__file__).resolve().parents[1] / "tests" / "data" / "scan_landmarks_lps.json"
    src, tgt, cmap, names, sf, out, map_s = lps_clone(root, lm)
    print(f"# Lee Perry-Smith: clone_map {map_s:.2f} s, V={src.n_vertices} -> V'={tgt.n_vertices}, "
          f"median scale {float(np.median(np.asarray(cmap.scales)[:, 0])):.3f} scan units/cm, "
          f"{int((~np.asarray(cmap.valid)).sum())} fallback vertices")
    sv, tv = np.asarray(src.vertices), np.asarray(tgt.vertices)
    sfaces, tfaces = np.asarray(src.faces), np.asarray(tgt.faces)
    fig, axes = plt.subplots(2, len(names), figsize=(3.0 * len(names), 7.0))
    for i, name in enumerate(names):
        ds = np.linalg.norm(sf[i] - sv, axis=1)
        dt = np.linalg.norm(out[i] - tv, axis=1)
        g = float(np.median(np.asarray(cmap.scales)[:, 0]))
        _draw(axes[0, i], sf[i], sfaces, ds, 1.5)
        _draw(axes[1, i], out[i], tfaces, dt, 1.5 * g)
        axes[0, i].set_title(f"{name}\nICT source, max {ds.max() * 10:.1f} mm", fontsize=9)
        axes[1, i].set_title(f"cloned, max {dt.max() / g * 10:.1f} mm-equiv.", fontsize=9)
    fig.suptitle("Expression cloning: ICT-FaceKit generic face -> Lee Perry-Smith head "
                 "(different topology, 22 landmarks); colour = displacement", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=path.parent)
    os.close(fd)
    fig.savefig(tmp, dpi=90)
    os.replace(tmp, path)
    print(f"# wrote {path}")


if __name__ == "__main__":
    main()
