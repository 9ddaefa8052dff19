"""Generic face (decimate_face), snap_landmarks, parameterize: real data and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

import facemocap_jax as fm
from facemocap_jax._topology import unique_edges

LANDMARKS = Path(__file__).parent / "data" / "scan_landmarks_lps.json"


def _ict(data_dir):
    z = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    return z, fm.Mesh(z["neutral"][:9409], z["face_tris"])


def _scan(data_dir, y_cut=-1.0):
    s = np.load(data_dir / "scans" / "lee_perry_smith_head.npz")
    v, t = s["vertices"], s["triangles"]
    keep = (v[t][:, :, 1] > y_cut).all(axis=1)
    used, inv = np.unique(t[keep], return_inverse=True)
    return s, fm.Mesh(v[used], inv.reshape(-1, 3))


def test_landmark_file_format(data_dir):
    L = json.loads(LANDMARKS.read_text())
    assert set(L) == {"ict_vertex_ids", "scan_vertex_ids", "names", "notes"}
    n = len(L["names"])
    assert 15 <= n <= 25 and len(L["ict_vertex_ids"]) == n == len(L["scan_vertex_ids"])
    z, _ = _ict(data_dir)
    assert set(L["ict_vertex_ids"]) <= set(z["landmarks68"].tolist())
    s = np.load(data_dir / "scans" / "lee_perry_smith_head.npz")
    sv = s["vertices"][L["scan_vertex_ids"]]
    names = L["names"]
    # sanity of the picks: nose tip is the most forward scan vertex, left features at larger x,
    # brows above eyes above nose tip above mouth above chin
    assert L["scan_vertex_ids"][names.index("nose_tip")] == int(s["vertices"][:, 2].argmax())
    P = dict(zip(names, sv))
    assert P["left_eye_outer_corner"][0] > P["right_eye_outer_corner"][0]
    assert P["left_mouth_corner"][0] > P["right_mouth_corner"][0]
    assert (P["left_brow_middle"][1] > P["left_eye_outer_corner"][1] > P["nose_tip"][1]
            > P["upper_lip_top"][1] > P["lower_lip_bottom"][1] > P["chin"][1])


def test_decimate_face_ict(data_dir):
    z, dense = _ict(data_dir)
    feats = z["landmarks68"]
    coarse, kept = fm.decimate_face(dense, feature_idx=feats)
    assert abs(coarse.n_faces - 1485) <= 5 and 700 < coarse.n_vertices < 900
    kept = np.asarray(kept)
    assert np.unique(kept).size == feats.size
    np.testing.assert_allclose(np.asarray(coarse.vertices)[kept], z["neutral"][feats], atol=1e-6)
    # manifold with the same 4 boundary loops (outer rim, 2 eyes, mouth) as the dense face
    tm = coarse.to_trimesh()
    assert tm.euler_number == dense.to_trimesh().euler_number
    edges, _, counts = unique_edges(np.asarray(coarse.faces), coarse.n_vertices)
    assert counts.max() == 2
    # the coarse surface stays close to the dense one (cm)
    _, d, _ = trimesh.proximity.closest_point(dense.to_trimesh(), np.asarray(coarse.vertices))
    assert d.max() < 0.5
    # two Loop iterations: 1484 * 16 triangles
    assert fm.loop_subdivide(coarse, iterations=2).n_faces == coarse.n_faces * 16


def test_snap_landmarks(data_dir):
    _, scan = _scan(data_dir)
    L = json.loads(LANDMARKS.read_text())
    s = np.load(data_dir / "scans" / "lee_perry_smith_head.npz")
    on = s["vertices"][L["scan_vertex_ids"]]
    rng = np.random.default_rng(0)
    rough = on + rng.normal(size=on.shape).astype(np.float32) * 0.02
    rough[0] += np.array([0, 0, 1.0], np.float32)                   # one pick far in front
    snapped, far, dist = fm.snap_landmarks(scan, rough, max_move=0.2)
    snapped, far, dist = map(np.asarray, (snapped, far, dist))
    assert far.tolist() == [True] + [False] * (len(on) - 1)
    _, d_ref, _ = trimesh.proximity.closest_point(scan.to_trimesh(), rough.astype(np.float64))
    np.testing.assert_allclose(dist, d_ref, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(snapped - rough, axis=1), dist, atol=1e-4)


@pytest.mark.slow
def test_parameterize_lee_perry_smith(data_dir):
    """ICT generic (781 v / 1,484 t) onto the Lee Perry-Smith scan: distance bounds measured
    (docs/parameterization.md) with margin, in % of the fitted face width."""
    z, dense = _ict(data_dir)
    L = json.loads(LANDMARKS.read_text())
    generic, kept = fm.decimate_face(dense, feature_idx=L["ict_vertex_ids"])
    s, scan = _scan(data_dir)
    sl = s["vertices"][L["scan_vertex_ids"]]
    res = fm.parameterize(generic, kept, scan, sl)
    V = np.asarray(res.mesh.vertices)
    hit = np.asarray(res.hit)
    assert res.mesh.n_faces == generic.n_faces * 16 and V.shape == res.deformed.shape
    assert np.isfinite(V).all()
    width = V[:, 0].max() - V[:, 0].min()
    _, d, _ = trimesh.proximity.closest_point(scan.to_trimesh(), V.astype(np.float64))
    d = 100 * d / width
    inside = np.asarray(res.deformed)[:, 1] > -1.0          # the part of the face the scan covers
    assert hit.mean() > 0.90 and hit[inside].mean() > 0.99
    assert d[hit].max() < 0.01                               # hits lie on the scan
    assert d[inside].mean() < 0.3 and np.percentile(d[inside], 95) < 0.5
    assert d.mean() < 1.6 and np.percentile(d, 95) < 9.0    # incl. the neck below the cut
    le = 100 * np.asarray(res.landmark_error) / width
    assert np.median(le) < 1.6 and le.max() < 4.0
    # chord error: points on the fitted triangles (not only their vertices) lie near the scan
    F = np.asarray(res.mesh.faces)
    sub = trimesh.Trimesh(V.astype(np.float64), F[hit[F].all(1)], process=False)
    pts, _ = trimesh.sample.sample_surface(sub, 5000, seed=0)
    _, chord, _ = trimesh.proximity.closest_point(scan.to_trimesh(), pts)
    chord = 100 * chord / width
    assert chord.mean() < 0.35 and np.percentile(chord, 95) < 1.0   # measured 0.20% / 0.66%
    # only misses differ from the plain projection
    res2 = fm.parameterize(generic, kept, scan, sl, fill_iterations=0)
    V2 = np.asarray(res2.mesh.vertices)
    np.testing.assert_allclose(V2[hit], V[hit], atol=1e-5)
    np.testing.assert_allclose(V2[~hit], np.asarray(res2.deformed)[~hit], atol=1e-6)


def _small():
    s = trimesh.creation.icosphere(subdivisions=2)
    scan = fm.Mesh(np.asarray(s.vertices, np.float32), np.asarray(s.faces))
    g = trimesh.creation.icosphere(subdivisions=1)
    gv = np.asarray(g.vertices, np.float32) * 0.8
    generic = fm.Mesh(gv, np.asarray(g.faces))
    ids = np.array([0, 3, 7, 11, 20, 30])
    return generic, ids, scan, np.asarray(s.vertices, np.float32)[[0, 3, 7, 11, 20, 30]]


@pytest.mark.slow
def test_parameterize_sphere_onto_sphere():
    generic, ids, scan, target = _small()
    res = fm.parameterize(generic, ids, scan, target, iterations=1, axis_origin=(0.0, 0.0, 0.0))
    V = np.asarray(res.mesh.vertices)
    hit = np.asarray(res.hit)
    assert hit.mean() > 0.9
    _, d, _ = trimesh.proximity.closest_point(scan.to_trimesh(), V.astype(np.float64))
    assert d[hit].max() < 1e-4
    assert res.landmark_error.shape == (6,)


def test_bad_input():
    generic, ids, scan, target = _small()
    with pytest.raises(ValueError, match="one row per generic landmark"):
        fm.parameterize(generic, ids, scan, target[:-1])
    with pytest.raises(ValueError, match="generic_landmarks must hold indices"):
        fm.parameterize(generic, np.array([0, 1, 2, 1000]), scan, target[:4])
    with pytest.raises(ValueError, match="at least 4"):
        fm.parameterize(generic, ids[:3], scan, target[:3])
    with pytest.raises(ValueError, match="distinct"):
        fm.parameterize(generic, np.array([0, 0, 1, 2]), scan, target[:4])
    far = target.copy()
    far[2] += 5.0
    with pytest.raises(ValueError, match=r"scan_landmarks must lie on the scan.*\[2\]"):
        fm.parameterize(generic, ids, scan, far)
    with pytest.raises(ValueError, match="generic must be a facemocap_jax.Mesh"):
        fm.parameterize(np.zeros((3, 3)), ids, scan, target)
    with pytest.raises(ValueError, match="triangles only"):
        fm.Mesh(np.zeros((4, 3)), np.zeros((1, 4), np.int32))
    with pytest.raises(ValueError, match="rough must have shape"):
        fm.snap_landmarks(scan, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="target_faces must be in"):
        fm.decimate_face(scan, target_faces=10 ** 6)
    with pytest.raises(ValueError, match="feature_idx must hold indices"):
        fm.decimate_face(scan, target_faces=100, feature_idx=[10 ** 6])
