"""Loop subdivision x2: our jitted operator vs igl.loop, trimesh.subdivide_loop and scipy S @ V.

Cases: the generic face (ICT face region decimated to ~1,485 triangles) and the ICT face region
(9,409 vertices), one mesh and a batch of 25 meshes sharing the topology. igl/trimesh are looped
over the batch; scipy uses the composed CSR operator (its time for the batch includes the
(25, V, 3) <-> (V, 75) layout change our API also pays). Operator build time is reported apart.

    python benchmarks/bench_subdivision.py [--quick]   (quick: the generic face, one mesh)
"""

from __future__ import annotations

import time

import igl  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np
import trimesh  # noqa: E402
from _harness import data_dir, note, print_table, row, time_jax, time_ref

import facemocap_jax as fm  # noqa: E402
from facemocap_jax.subdivision import loop_reference_permutation  # noqa: E402


def rows(quick: bool = False) -> list[dict]:
    """Loop x2 rows against igl.loop, trimesh and scipy S @ V (needs the data folder)."""
    root = data_dir()
    if root is None:
        note("loop_subdiv_x2 skipped: real data folder not found (set FACEMOCAP_DATA)")
        return []
    z = np.load(root / "ict" / "ict_facekit_face.npz")
    dense = fm.Mesh(z["neutral"][:9409], z["face_tris"])
    generic, _ = fm.decimate_face(dense)
    rng = np.random.default_rng(0)
    out = []
    meshes = (("generic", generic),) if quick else (("generic", generic), ("ict_face", dense))
    for name, mesh in meshes:
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
        t0 = time.perf_counter()
        op = fm.loop_subdivision_operator(f, len(v), iterations=2)
        build_s = time.perf_counter() - t0
        S = op.matrix().astype(np.float32)
        note(f"loop {name}: V={len(v)} F={len(f)} -> V'={op.n_out} F'={op.faces.shape[0]}; "
             f"operator build {build_s * 1e3:.1f} ms (numpy), S nnz={S.nnz}")
        for K in ((1,) if quick else (1, 25)):
            batch = (v[None] + 0.01 * rng.normal(size=(K, len(v), 3))).astype(np.float32)
            x = jnp.asarray(batch if K > 1 else batch[0])
            comp, ms, res = time_jax(op, x)
            res = np.asarray(res).reshape(K, op.n_out, 3)
            shape = f"{name} K={K} V={len(v)}"

            def igl_loop(b=batch):
                return [igl.loop(bi.astype(np.float64), f, 2) for bi in b]

            def tri_loop(b=batch):
                return [trimesh.remesh.subdivide_loop(bi.astype(np.float64), f, iterations=2)
                        for bi in b]

            def scipy_sv(b=batch):
                if K == 1:
                    return S @ b[0]
                xc = np.ascontiguousarray(b.transpose(1, 0, 2).reshape(len(v), -1))
                return np.ascontiguousarray((S @ xc).reshape(-1, K, 3).transpose(1, 0, 2))

            ref_ms, refs = time_ref(igl_loop, repeat=3 if K > 1 else 5)
            perm = loop_reference_permutation(f, len(v), refs[0][1], iterations=2)
            err = max(np.abs(res[k][perm] - refs[k][0]).max() for k in range(K))
            out.append(row("loop_subdiv_x2", shape, comp, ms, "igl.loop", ref_ms, err))
            opl = fm.loop_subdivision_operator(f, len(v), iterations=2, beta="loop")
            compl, msl, outl = time_jax(opl, x)
            outl = np.asarray(outl).reshape(K, op.n_out, 3)
            ref_ms, refs = time_ref(tri_loop, repeat=2 if K > 1 else 5)
            perm = loop_reference_permutation(f, len(v), refs[0][1], iterations=2)
            err = max(np.abs(outl[k][perm] - refs[k][0]).max() for k in range(K))
            out.append(row("loop_subdiv_x2[loop]", shape, compl, msl, "trimesh", ref_ms, err))
            ref_ms, ref = time_ref(scipy_sv)
            err = np.abs(res - np.asarray(ref).reshape(K, op.n_out, 3)).max()
            out.append(row("loop_subdiv_x2", shape, comp, ms, "scipy S@V", ref_ms, float(err)))
    return out


def main():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    print_table(rows(ap.parse_args().quick), modules=("jax", "numpy", "scipy", "igl", "trimesh"))


if __name__ == "__main__":
    main()
