"""Real-data check of the parameterization stage: ICT generic -> Lee Perry-Smith head scan.

Prints surface distances in % of the fitted face width (docs/parameterization.md):
chord error (samples on the fitted triangles -> scan) and coverage (the scan's outer face
surface -> fitted mesh). Data: ICT-FaceKit (MIT), Infinite 3D Head Scan by Lee Perry-Smith
(CC BY 3.0), read from $FACEMOCAP_DATA (default ../shared/data).
"""

from __future__ import annotations

import json

import numpy as np
import trimesh
from _harness import REPO, data_dir

import facemocap_jax as fm


def fit(data):
    z = np.load(data / "ict" / "ict_facekit_face.npz")
    dense = fm.Mesh(z["neutral"][:9409], z["face_tris"])
    lm = json.loads((REPO / "tests" / "data" / "scan_landmarks_lps.json").read_text())
    generic, kept = fm.decimate_face(dense, feature_idx=lm["ict_vertex_ids"])
    s = np.load(data / "scans" / "lee_perry_smith_head.npz")
    v, t = s["vertices"], s["triangles"]
    keep = (v[t][:, :, 1] > -1).all(axis=1)
    used, inv = np.unique(t[keep], return_inverse=True)
    scan = fm.Mesh(v[used], inv.reshape(-1, 3))
    return fm.parameterize(generic, kept, scan, v[lm["scan_vertex_ids"]]), scan


def surface_distances(res, scan, *, samples=50_000, seed=0):
    """(chord, coverage) distance arrays in % of the fitted face width."""
    V = np.asarray(res.mesh.vertices, np.float64)
    F = np.asarray(res.mesh.faces)
    hit = np.asarray(res.hit)
    width = np.ptp(V[:, 0])
    scan_tm = scan.to_trimesh()
    fit_tm = trimesh.Trimesh(V, F, process=False)
    # chord error: the fitted triangles whose three vertices hit, sampled -> scan
    sub = trimesh.Trimesh(V, F[hit[F].all(1)], process=False)
    pts, _ = trimesh.sample.sample_surface(sub, samples, seed=seed)
    _, chord, _ = trimesh.proximity.closest_point(scan_tm, pts)
    # coverage: scan vertices of the outer face surface -> fitted mesh
    S = np.asarray(scan.vertices, np.float64)
    ylo, yhi = V[hit, 1].min(), V[hit, 1].max()
    front = (S[:, 2] > 0) & (S[:, 1] > ylo) & (S[:, 1] < yhi) & (np.abs(S[:, 0]) < 0.4 * width)
    P = S[front]
    _, d, tid = trimesh.proximity.closest_point(fit_tm, P)
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    u, c = np.unique(edges, axis=0, return_counts=True)
    on_rim = np.zeros(len(V), bool)
    on_rim[u[c == 1].ravel()] = True
    inside_rim = ~on_rim[F].any(1)[tid]
    origin = 0.5 * (S.min(0) + S.max(0))
    proj, h = fm.project_cylindrical(P.astype(np.float32), fm.Mesh(V.astype(np.float32), F),
                                     axis_origin=origin)
    proj = np.asarray(proj, np.float64)

    def radius(X):
        return np.hypot(X[:, 0] - origin[0], X[:, 2] - origin[2])

    outer = inside_rim & np.asarray(h) & (radius(P) > radius(proj) - 0.01 * width)
    return 100 * chord / width, 100 * d[outer] / width


def main():
    data = data_dir()
    if data is None:
        raise SystemExit("the data folder is missing: set FACEMOCAP_DATA")
    res, scan = fit(data)
    chord, cover = surface_distances(res, scan)
    for name, d in (("chord: fitted surface -> scan", chord), ("coverage: scan outer face -> fit", cover)):
        print(f"{name:<36} n={d.size:>6}  mean {d.mean():.3f}%  p95 {np.percentile(d, 95):.3f}%  "
              f"max {d.max():.3f}% of face width")


if __name__ == "__main__":
    main()
