"""Synthetic face/take and the real-data loaders (facemocap_jax.datasets)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

import facemocap_jax as fm
from facemocap_jax import datasets as ds
from facemocap_jax import mpeg4
from tests.conftest import tol

MARKERS = tuple(mpeg4.DEFAULT_MARKERS) + tuple(mpeg4.HEAD_MARKERS)


@pytest.fixture(scope="module")
def face():
    return ds.synthetic_face()


# ------------------------------------------------------------------------------------------
# synthetic face
# ------------------------------------------------------------------------------------------

def _edges(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


@pytest.mark.parametrize("identity", [0, 1, 3])
def test_synthetic_face_is_a_valid_mesh(identity):
    f = ds.synthetic_face(identity=identity)
    v = np.asarray(f.neutral.vertices, np.float64)
    F = np.asarray(f.neutral.faces)
    assert 1000 <= v.shape[0] <= 4000
    m = trimesh.Trimesh(v, F, process=False)
    assert m.is_winding_consistent
    e, counts = _edges(F)
    assert counts.max() == 2  # manifold edges
    boundary = e[counts == 1]
    # one boundary loop: every boundary vertex has two boundary edges, and it is connected
    deg = np.bincount(boundary.ravel(), minlength=v.shape[0])
    assert set(np.unique(deg[deg > 0])) == {2}
    g = trimesh.graph.connected_components(boundary, min_len=1)
    assert len(g) == 1
    assert m.euler_number == 1  # a disc
    assert len(np.unique(F, axis=0)) == len(F)
    assert m.area_faces.min() > 1e-2  # cm^2: no degenerate triangles
    # outward winding: face normals point away from the head centre (and +z in front)
    assert (np.sum(m.face_normals * m.triangles_center, axis=1) > 0).all()
    # every expression is a valid embedding of the same topology (no flipped triangles)
    for k in range(len(f.expression_names)):
        mk = trimesh.Trimesh(np.asarray(f.expressions[k], np.float64), F, process=False)
        assert mk.area_faces.min() > 1e-3
        assert (np.sum(mk.face_normals * m.face_normals, axis=1) > 0.3).all(), k
    # size: a face, 15-18 cm from chin to forehead top, 14-17 cm wide, in cm
    fv = f.feature_vertices
    assert 15.0 <= v[:, 1].max() - v[fv["2.1"], 1] <= 18.5
    assert 14.0 <= np.ptp(v[:, 0]) <= 17.0


def test_synthetic_face_features(face):
    v = np.asarray(face.neutral.vertices, np.float64)
    fv = face.feature_vertices
    assert tuple(fv) == MARKERS
    assert len(set(fv.values())) == len(fv)
    p = {k: v[i] for k, i in fv.items()}
    for a, b in mpeg4.MIRROR_PAIRS:
        if a in p:
            assert p[a][0] > 0.5 and p[b][0] < -0.5
            np.testing.assert_allclose(p[a] * np.array([-1, 1, 1]), p[b], atol=1e-5)
    for n in fv:
        if mpeg4.mirror_of(n) == n:
            assert abs(p[n][0]) < 1e-5, n
    y = {k: q[1] for k, q in p.items()}
    assert y["jig_top"] > min(y["4.1"], y["4.3"], y["4.5"])
    assert min(y["4.1"], y["4.3"], y["4.5"]) > max(y["3.7"], y["3.11"])
    assert min(y["3.7"], y["3.11"]) > y["9.3"] > y["9.15"] > y["8.1"] > y["8.2"] > y["2.10"] \
        > y["2.1"]
    assert y["5.3"] > y["5.1"] and y["8.3"] > y["2.13"] > y["2.1"]
    assert p["9.3"][2] == v[:, 2].max()  # nose tip is the frontmost vertex
    assert p["3.7"][0] > p["3.11"][0] > 0  # outer corner outside the inner one
    assert p["8.3"][0] > p["8.5"][0] > 0
    # in the same place (anatomically) on another identity: same ids
    other = ds.synthetic_face(identity=2)
    assert other.feature_vertices == fv
    np.testing.assert_array_equal(np.asarray(other.neutral.faces), np.asarray(face.neutral.faces))
    assert np.abs(np.asarray(other.neutral.vertices) - v).max() > 0.3  # another person


def test_synthetic_face_is_deterministic():
    a, b = ds.synthetic_face(identity=1), ds.synthetic_face(identity=1)
    np.testing.assert_array_equal(np.asarray(a.expressions), np.asarray(b.expressions))
    assert a.expression_names == ds.SYNTHETIC_EXPRESSIONS and len(a.expression_names) >= 8


def test_synthetic_face_expressions_smooth_local(face):
    v = np.asarray(face.neutral.vertices, np.float64)
    d = np.asarray(face.deltas, np.float64)
    F = np.asarray(face.neutral.faces)
    e, _ = _edges(F)
    elen = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    head = [face.feature_vertices[h] for h in mpeg4.HEAD_MARKERS]
    fv = face.feature_vertices
    for k, name in enumerate(face.expression_names):
        mag = np.linalg.norm(d[k], axis=1)
        assert 0.3 < mag.max() < 3.0, name
        # local: most of the face does not move, the head-jig points not at all
        assert (mag > 1e-6).mean() < 0.6, name
        assert mag[head].max() == 0.0, name
        assert mag[face.feature_vertices[mpeg4.NOSE_TIP]] == 0.0, name  # nose-tip rule exact
        assert np.isin(head, face.rigid_vertices).all()
        # smooth: neighbouring vertices move alike (change per cm of edge bounded; the jaw
        # stretches the closed lips most, about 1.2)
        jump = np.linalg.norm(d[k][e[:, 0]] - d[k][e[:, 1]], axis=1) / elen
        assert jump.max() < (1.5 if name == "jaw_open" else 0.8), (name, jump.max())
    D = dict(zip(face.expression_names, d))
    assert D["jaw_open"][fv["2.1"], 1] < -1.0 and abs(D["jaw_open"][fv["9.3"]]).max() == 0
    assert D["smile_L"][fv["8.3"], 1] > 0.3 and D["smile_L"][fv["8.3"], 0] > 0.2
    assert np.abs(D["smile_L"][fv["8.4"]]).max() < 1e-6
    assert D["brow_raise"][fv["4.3"], 1] > 0.5 and D["brow_raise"][fv["4.4"], 1] > 0.5
    assert D["lip_pucker"][fv["8.1"], 2] > 0.3 and D["lip_pucker"][fv["8.3"], 0] < 0
    # smile_R is the mirror image of smile_L
    mirror = np.array([fv[mpeg4.mirror_of(n)] for n in MARKERS])
    own = np.array([fv[n] for n in MARKERS])
    np.testing.assert_allclose(D["smile_R"][mirror] * np.array([-1, 1, 1]), D["smile_L"][own],
                               atol=1e-5)


@pytest.mark.slow
def test_synthetic_face_dtype(dtype):
    f = ds.synthetic_face(n_rings=20, n_segments=20)
    assert f.neutral.vertices.dtype == dtype and f.expressions.dtype == dtype
    w = np.full(len(f.expression_names), 0.5, dtype)
    s = f.shape(w)
    assert s.dtype == dtype
    np.testing.assert_allclose(np.asarray(s), np.asarray(f.neutral.vertices)
                               + 0.5 * np.asarray(f.deltas).sum(0), atol=tol(dtype, 1e-5, 1e-12))
    wb = np.random.default_rng(0).uniform(size=(3, len(f.expression_names))).astype(dtype)
    sb = np.asarray(f.shape(wb))
    loop = np.stack([np.asarray(f.shape(x)) for x in wb])
    np.testing.assert_allclose(sb, loop, atol=tol(dtype, 1e-5, 1e-12))


@pytest.mark.parametrize("kw", [dict(identity=-1), dict(n_rings=8), dict(n_segments=31),
                                dict(identity=1.5)])
def test_synthetic_face_rejects(kw):
    with pytest.raises(ValueError):
        ds.synthetic_face(**kw)


# ------------------------------------------------------------------------------------------
# synthetic take
# ------------------------------------------------------------------------------------------

def _ground_truth_markers(s):
    idx = np.array([s.face.feature_vertices[n] for n in s.take.names])
    R, t = np.asarray(s.rotations, np.float64), np.asarray(s.translations, np.float64)
    return np.einsum("tij,tmj->tmi", R, np.asarray(s.dense, np.float64)[:, idx]) + t[:, None]


@pytest.mark.slow
def test_synthetic_take_ground_truth(face):
    s = ds.synthetic_take(n_frames=90, face=face, seed=3)
    T, K = 90, len(face.expression_names)
    assert s.take.names == MARKERS and s.take.rate == 60.0
    assert s.take.positions.shape == (T, 35, 3) and s.weights.shape == (T, K)
    assert s.dense.shape == (T, face.neutral.n_vertices, 3)
    assert s.rotations.shape == (T, 3, 3) and s.translations.shape == (T, 3)
    pos = np.asarray(s.take.positions, np.float64)
    np.testing.assert_allclose(pos, _ground_truth_markers(s), atol=2e-5)
    # dense = neutral + w @ deltas
    dense = np.asarray(face.neutral.vertices, np.float64)[None] + np.einsum(
        "tk,kvc->tvc", np.asarray(s.weights, np.float64), np.asarray(face.deltas, np.float64))
    np.testing.assert_allclose(np.asarray(s.dense), dense, atol=2e-5)
    # reference frame: neutral pose, no head motion
    r = s.reference_frame
    assert r == 0 and np.all(np.asarray(s.weights[r]) == 0)
    np.testing.assert_allclose(np.asarray(s.rotations[r]), np.eye(3), atol=1e-7)
    np.testing.assert_allclose(pos[r], np.asarray(face.neutral.vertices)[
        [face.feature_vertices[n] for n in MARKERS]], atol=1e-6)
    # rotations are rotations, up to 15 degrees; translations up to 3 cm
    R = np.asarray(s.rotations, np.float64)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert 10.0 < ang.max() <= 15.0 + 1e-3
    assert 1.0 < np.linalg.norm(np.asarray(s.translations), axis=1).max() <= 3.0 + 1e-5
    # weights in [0, 1], every expression used, smooth in time
    w = np.asarray(s.weights)
    assert w.min() >= 0 and w.max() < 1 and (w.max(0) > 0.1).all()
    assert np.abs(np.diff(w, axis=0)).max() < 0.2
    assert np.abs(np.diff(pos, axis=0)).max() < 1.0  # cm per frame
    # the head markers move rigidly: pairwise distances constant
    h = pos[:, [s.take.index(n) for n in mpeg4.HEAD_MARKERS]]
    dist = np.linalg.norm(h[:, :, None] - h[:, None], axis=-1)
    np.testing.assert_allclose(dist, np.broadcast_to(dist[0], dist.shape), atol=1e-4)


@pytest.mark.slow
def test_synthetic_take_options():
    a = ds.synthetic_take(n_frames=40, seed=1)
    b = ds.synthetic_take(n_frames=40, seed=1)
    c = ds.synthetic_take(n_frames=40, seed=2)
    np.testing.assert_array_equal(np.asarray(a.take.positions), np.asarray(b.take.positions))
    assert np.abs(np.asarray(a.weights) - np.asarray(c.weights)).max() > 0.05
    k1 = ds.synthetic_take(n_frames=40, key=jax.random.key(0))
    k2 = ds.synthetic_take(n_frames=40, key=jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(k1.weights), np.asarray(k2.weights))
    still = ds.synthetic_take(n_frames=40, head_motion=False, seed=1)
    np.testing.assert_array_equal(np.asarray(still.rotations),
                                  np.broadcast_to(np.eye(3), (40, 3, 3)))
    assert np.all(np.asarray(still.translations) == 0)
    conv = ds.synthetic_take(n_frames=40, weights="convex", seed=1)
    assert np.asarray(conv.weights).sum(1).max() <= 1 + 1e-6
    # noise: residual std matches; missing: fraction matches, frame 0 complete, NaN only there
    noisy = ds.synthetic_take(n_frames=200, noise=0.05, missing=0.1, seed=4)
    pos = np.asarray(noisy.take.positions, np.float64)
    miss = np.isnan(pos).any(-1)
    assert np.isnan(pos).any(-1).sum() == np.isnan(pos).all(-1).sum()
    assert not miss[0].any() and 0.07 < miss[1:].mean() < 0.13
    res = (pos - _ground_truth_markers(noisy))[~miss]
    assert 0.045 < res.std() < 0.055
    other = ds.synthetic_take(n_frames=30, identity=2, seed=0)
    assert other.face.identity == 2


@pytest.mark.slow
@settings(max_examples=8)
@given(st.integers(2, 30), st.integers(0, 10_000))
def test_synthetic_take_property(n_frames, seed):
    s = ds.synthetic_take(n_frames=n_frames, seed=seed)
    assert s.take.n_frames == n_frames
    np.testing.assert_allclose(np.asarray(s.take.positions, np.float64), _ground_truth_markers(s),
                               atol=2e-5)


def test_synthetic_take_dtype(dtype):
    s = ds.synthetic_take(n_frames=5, face=ds.synthetic_face(n_rings=20, n_segments=20))
    for a in (s.take.positions, s.weights, s.dense, s.rotations, s.translations):
        assert a.dtype == dtype


@pytest.mark.parametrize("kw", [dict(n_frames=1), dict(noise=-1.0), dict(missing=1.0),
                                dict(rate=0.0), dict(weights="simplex"), dict(face="x")])
def test_synthetic_take_rejects(kw):
    with pytest.raises(ValueError):
        ds.synthetic_take(**kw)


def test_marker_positions_on_synthetic_face(face):
    out = mpeg4.marker_positions(face.expressions, MARKERS, face.feature_vertices)
    assert out.shape == (len(face.expression_names), 35, 3)
    ids = [face.feature_vertices[n] for n in MARKERS]
    np.testing.assert_array_equal(np.asarray(out), np.asarray(face.expressions)[:, ids])


# ------------------------------------------------------------------------------------------
# data_dir and loaders
# ------------------------------------------------------------------------------------------

def test_data_dir(tmp_path, monkeypatch):
    assert ds.data_dir(tmp_path) == tmp_path.resolve()
    monkeypatch.setenv("FACEMOCAP_DATA", str(tmp_path))
    assert ds.data_dir() == tmp_path.resolve()
    with pytest.raises(FileNotFoundError, match="not found"):
        ds.data_dir(tmp_path / "nope")


def test_loaders_missing_and_wrong_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ds.load_ict(tmp_path / "missing.npz")
    with pytest.raises(FileNotFoundError, match="ict_facekit_face.npz"):
        ds.load_ict(tmp_path)  # a folder without the file
    bad = tmp_path / "ict_facekit_face.npz"
    np.savez(bad, neutral=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="lacks the arrays"):
        ds.load_ict(bad)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read"):
        ds.load_facecap(junk)
    with pytest.raises(FileNotFoundError):
        ds.load_animface(tmp_path)
    with pytest.raises(FileNotFoundError):
        ds.load_lee_perry_smith(tmp_path)
    with pytest.raises(ValueError, match="take"):
        ds.load_animface(tmp_path, take="Lips")


@pytest.mark.slow
def test_load_ict(data_dir):
    m = ds.load_ict(data_dir)
    assert m == m  # NamedTuple
    V = 11248
    assert m.neutral.shape == (V, 3) and m.neutral.dtype == np.float32
    assert m.faces.shape == (18460, 3) and int(m.faces.max()) < 9409
    assert m.head_faces.shape == (18460 + 3828, 3)
    assert len(m.expression_names) == 53 and m.expression_deltas.shape == (53, V, 3)
    assert len(m.identity_names) == 8 and m.identity_deltas.shape == (8, V, 3)
    assert m.landmarks68.shape == (68,) and m.rigid_vertices.shape == (910,)
    assert m.face_vertex_range == (0, 9409) and m.headneck_vertex_range == (9409, 11248)
    assert m.mesh().n_faces == 18460 and m.mesh(head=True).n_faces == 22288
    # same arrays as numpy reads them; the three path forms agree
    z = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    np.testing.assert_array_equal(np.asarray(m.neutral), z["neutral"])
    np.testing.assert_array_equal(np.asarray(m.expression_deltas[5]), z["expression_deltas"][5])
    for p in (data_dir / "ict", data_dir / "ict" / "ict_facekit_face.npz"):
        np.testing.assert_array_equal(np.asarray(ds.load_ict(p).landmarks68), z["landmarks68"])
    jaw = m.expression("jawOpen")
    np.testing.assert_array_equal(np.asarray(jaw), z["neutral"] + z["expression_deltas"][
        list(z["expression_names"]).index("jawOpen")])
    with pytest.raises(ValueError, match="expression names"):
        m.expression("tongueOut")


@pytest.mark.slow
def test_ict_identity(data_dir, dtype):
    m = ds.load_ict(data_dir)
    z = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    c = np.random.default_rng(0).normal(size=(2, 8)).astype(dtype)
    out = ds.ict_identity(m, c)
    assert out.shape == (2, 11248, 3) and out.dtype == dtype
    ref = z["neutral"].astype(np.float64)[None] + np.einsum(
        "tk,kvc->tvc", c.astype(np.float64), z["identity_deltas"].astype(np.float64))
    np.testing.assert_allclose(np.asarray(out), ref, atol=tol(dtype, 2e-4, 1e-9))
    np.testing.assert_allclose(np.asarray(m.ict_identity(c[0, :3])),
                               z["neutral"] + np.einsum("k,kvc->vc", c[0, :3].astype(np.float32),
                                                        z["identity_deltas"][:3]), atol=2e-4)
    with pytest.raises(ValueError, match="coeffs"):
        ds.ict_identity(m, np.zeros(9, dtype))
    with pytest.raises(ValueError, match="ICTModel"):
        ds.ict_identity("ict", np.zeros(8, dtype))


@pytest.mark.parametrize("take,frames", [("Cheeks", 1499), ("Eyebrows", 902), ("Jaw", 1590)])
def test_load_animface(data_dir, take, frames):
    t = ds.load_animface(data_dir, take=take)
    assert isinstance(t, fm.MarkerTake)
    assert t.positions.shape == (frames, 41, 3) and abs(t.rate - 60.0) < 1e-9
    assert t.names[0] == "ForeHead_M" and "NoseHead" in t.names
    f = data_dir / "mocap" / f"animface_{take}MoCap.npz"
    np.testing.assert_array_equal(np.asarray(ds.load_animface(f).positions),
                                  np.load(f)["markers"])
    assert not np.isnan(np.asarray(t.positions)).any()


def test_load_facecap_and_ict_weights(data_dir):
    fc = ds.load_facecap(data_dir)
    assert len(fc.names) == 52 and fc.weights.shape == (235, 52) and abs(fc.rate - 30.0) < 1e-3
    assert fc.rotations.shape == (235, 4) and fc.translations.shape == (235, 3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(fc.rotations), axis=1), 1.0, atol=1e-3)
    m = ds.load_ict(data_dir)
    w = np.asarray(ds.facecap_to_ict_weights(fc, m))
    assert w.shape == (235, 53) and w.dtype == np.float32
    fw = np.asarray(fc.weights)
    e = m.expression_names
    spec = json.loads((data_dir / "ict" / "arkit_to_ict.json").read_text())["mapping"]
    for entry in spec:
        a = fc.names.index(entry["arkit"])
        for name, idx in zip(entry["ict"], entry["ict_index"]):
            assert e.index(name) == idx
            np.testing.assert_array_equal(w[:, idx], fw[:, a])
    for side in ("_L", "_R"):
        np.testing.assert_array_equal(w[:, e.index("browInnerUp" + side)],
                                      fw[:, fc.names.index("browInnerUp")])
    np.testing.assert_array_equal(w[:, e.index("jawOpen")], fw[:, fc.names.index("jawOpen")])
    # names instead of a model, explicit json path: same result
    w2 = ds.facecap_to_ict_weights(fc, e, data_dir / "ict" / "arkit_to_ict.json")
    np.testing.assert_array_equal(np.asarray(w2), w)
    with pytest.raises(FileNotFoundError, match="arkit_json_path"):
        ds.facecap_to_ict_weights(fc, m, data_dir / "nope.json")
    bad = fc._replace(names=("notAShape",) + fc.names[1:])
    with pytest.raises(ValueError, match="notAShape"):
        ds.facecap_to_ict_weights(bad, m)


def test_load_lee_perry_smith(data_dir):
    m = ds.load_lee_perry_smith(data_dir)
    assert m.n_vertices == 8838 and m.n_faces == 17672
    z = np.load(data_dir / "scans" / "lee_perry_smith_head.npz")
    np.testing.assert_array_equal(np.asarray(m.vertices), z["vertices"])
    ply = ds.load_lee_perry_smith(data_dir / "scans" / "lee_perry_smith_head.ply")
    np.testing.assert_allclose(np.asarray(ply.vertices), z["vertices"], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(ply.faces), z["triangles"])
    assert trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces),
                           process=False).euler_number == 2
