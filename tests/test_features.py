"""Marker maps: vertex maps, calibrated surface points, the shipped AnimFace -> ICT map."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import facemocap_jax as fm
from facemocap_jax import mpeg4


@pytest.fixture(scope="module")
def bank():
    face = fm.datasets.synthetic_face(identity=0)
    return fm.databank_from_synthetic(face, feature_names=mpeg4.DEFAULT_MARKERS)


def test_vertex_map_equals_the_databank_features(bank):
    mm = fm.MarkerMap.from_vertex_ids(bank.feature_names, np.asarray(bank.feature_idx))
    a, b = fm.feature_points(bank, mm), fm.feature_points(bank)
    assert a.names == b.names == bank.feature_names
    np.testing.assert_allclose(np.asarray(a.neutral), np.asarray(b.neutral), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.deltas), np.asarray(b.deltas), atol=1e-6)
    again = fm.MarkerMap.from_dict(mm.to_dict())
    np.testing.assert_array_equal(again.vertices, mm.vertices)
    sub = mm.select(["9.3", "2.1"])
    assert sub.names == ("9.3", "2.1")
    np.testing.assert_allclose(np.asarray(sub.positions(bank.neutral)),
                               np.asarray(bank.neutral)[[bank.feature_idx[bank.feature_names.index(n)]
                                                         for n in ("9.3", "2.1")]], atol=1e-6)
    # batches of meshes keep their leading axes
    assert mm.positions(bank.examples).shape == (bank.n_examples, len(mm.names), 3)


def _surface_points(bank, n, seed=0):
    rng = np.random.default_rng(seed)
    faces = np.asarray(bank.faces)
    v = np.asarray(bank.neutral, np.float64)
    tri = faces[rng.choice(len(faces), n, replace=False)]
    w = rng.dirichlet(np.ones(3), n)
    return tri, w, np.einsum("mk,mkj->mj", w, v[tri])


def test_marker_map_recovers_surface_points_under_a_similarity(bank):
    """Markers on the surface, seen in another frame and scale: the map finds them again."""
    tri, w, pts = _surface_points(bank, 12)
    anchors = {n: int(i) for n, i in zip(bank.feature_names[:10], np.asarray(bank.feature_idx))}
    v = np.asarray(bank.neutral, np.float64)
    names = tuple(anchors) + tuple(f"p{i}" for i in range(len(pts)))
    neutral = np.concatenate([v[list(anchors.values())], pts])
    rot = Rotation.from_rotvec([0.2, -0.5, 0.1]).as_matrix()
    seen = 1.3 * neutral @ rot.T + np.array([3.0, -1.0, 20.0])
    mm = fm.marker_map(seen.astype(np.float32), bank, anchors=anchors, names=names)
    got = np.asarray(mm.positions(bank.neutral))
    np.testing.assert_allclose(got, neutral, atol=2e-4)
    assert mm.distance.max() < 1e-3  # in the take's units
    np.testing.assert_allclose(mm.weights.sum(1), 1.0, atol=1e-9)
    # vertex mode: one vertex id per marker, a corner of the surface point's triangle
    vm = fm.marker_map(seen.astype(np.float32), bank, anchors=anchors, names=names,
                       surface=False)
    assert (vm.vertices == vm.vertices[:, :1]).all()
    assert all(vm.vertices[i, 0] in mm.vertices[i] for i in range(len(names)))


def test_excluded_vertices_are_never_used(bank):
    tri, w, pts = _surface_points(bank, 6, seed=1)
    anchors = {n: int(i) for n, i in zip(bank.feature_names[:10], np.asarray(bank.feature_idx))}
    v = np.asarray(bank.neutral, np.float64)
    names = tuple(anchors) + tuple(f"p{i}" for i in range(len(pts)))
    neutral = np.concatenate([v[list(anchors.values())], pts]).astype(np.float32)
    exclude = np.unique(tri)
    mm = fm.marker_map(neutral, bank, anchors=anchors, names=names, exclude=exclude)
    moved = mm.select([f"p{i}" for i in range(len(pts))])
    assert not np.isin(moved.vertices, exclude).any()
    assert (moved.distance > 0).all()


def test_eyelid_vertices_and_bad_input(bank):
    assert fm.eyelid_vertices(bank).size == 0  # no eyeBlink example in the synthetic bank
    neutral = np.asarray(bank.neutral)[np.asarray(bank.feature_idx)]
    anchors = {n: int(i) for n, i in zip(bank.feature_names[:6], np.asarray(bank.feature_idx))}
    with pytest.raises(ValueError, match="names is required"):
        fm.marker_map(neutral, bank, anchors=anchors)
    with pytest.raises(ValueError, match="anchors must name markers"):
        fm.marker_map(neutral, bank, anchors={"nope": 0} | anchors, names=bank.feature_names)
    with pytest.raises(ValueError, match="at least 4"):
        fm.marker_map(neutral, bank, anchors=dict(list(anchors.items())[:3]),
                      names=bank.feature_names)
    bad = neutral.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fm.marker_map(bad, bank, anchors=anchors, names=bank.feature_names)
    with pytest.raises(ValueError, match="weights"):
        fm.MarkerMap.from_dict({"a": ((0, 1, 2), (0.5, 0.6, 0.1))})
    with pytest.raises(ValueError, match="marker_map must be"):
        fm.feature_points(bank, {"a": 0})


@pytest.mark.real_data
def test_animface_ict_map_is_the_rule_on_the_jaw_take(data_dir):
    """Re-derive the shipped AnimFace -> ICT map with the documented rule."""
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    take = fm.datasets.load_animface(data_dir, take="Jaw")
    ex = fm.eyelid_vertices(bank)
    assert 300 < ex.size < 700  # the lids of both eyes
    mm = fm.marker_map(take, bank, anchors=fm.ANIMFACE_ICT_ANCHORS, exclude=ex,
                       rigid=mpeg4.ANIMFACE_RIGID)
    shipped = fm.animface_ict_map()
    assert mm.names == shipped.names == take.names
    # the same surface points (a point on an edge may be stored in either triangle)
    np.testing.assert_allclose(np.asarray(mm.positions(bank.neutral)),
                               np.asarray(shipped.positions(bank.neutral)), atol=2e-3)  # cm
    assert not np.isin(shipped.vertices, ex).any()
    # anchors land on their vertices; markers sit 0-15 mm off the warped surface
    for n, v in fm.ANIMFACE_ICT_ANCHORS.items():
        i = shipped.names.index(n)
        assert shipped.vertices[i, np.argmax(shipped.weights[i])] == v
    assert np.median(mm.distance) * 10 < 2.0 and mm.distance.max() * 10 < 15.0
