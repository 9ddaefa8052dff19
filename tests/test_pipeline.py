"""End-to-end: synthetic take with known head motion and weights -> reconstruct -> ground truth."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import facemocap_jax as fm
from facemocap_jax import datasets, mpeg4


@pytest.fixture(scope="module")
def face():
    return datasets.synthetic_face(identity=0)


@pytest.fixture(scope="module")
def bank(face):
    return fm.databank_from_synthetic(face, feature_names=mpeg4.DEFAULT_MARKERS)


def _take(face, **kw):
    kw.setdefault("weights", "convex")
    return datasets.synthetic_take(n_frames=40, seed=3, face=face, **kw)


@pytest.mark.parametrize("translation", ["nose", "rigid"])
def test_exact_take_is_reconstructed_exactly_by_lsq(face, bank, translation):
    st = _take(face, head_motion=True)
    rec = fm.reconstruct(st.take, bank, solver="lsq", constraint="convex",
                         reference_frame=st.reference_frame, translation=translation)
    assert np.asarray(rec.valid).all()
    assert rec.scale == pytest.approx(1.0, abs=1e-5)
    # The take's markers are the bank's feature points under head motion: exact targets.
    fv = np.asarray(bank.feature_idx)
    np.testing.assert_allclose(np.asarray(rec.targets), np.asarray(st.dense)[:, fv], atol=2e-4)
    err = np.linalg.norm(np.asarray(rec.frames) - np.asarray(st.dense), axis=-1)
    assert err.max() < 5e-3  # cm, float32
    # Weights: the bank's example 0 is the neutral, then the expressions in the take's order.
    np.testing.assert_allclose(np.asarray(rec.weights)[:, 1:], np.asarray(st.weights), atol=2e-3)


def test_ga_is_worse_than_lsq_but_bounded(face, bank):
    st = _take(face)
    key = jax.random.key(0)
    ga = fm.reconstruct(st.take, bank, solver="ga", key=key, reference_frame=0)
    lsq = fm.reconstruct(st.take, bank, solver="lsq", reference_frame=0)
    e_ga = np.sqrt(np.mean((np.asarray(ga.frames) - np.asarray(st.dense)) ** 2))
    e_lsq = np.sqrt(np.mean((np.asarray(lsq.frames) - np.asarray(st.dense)) ** 2))
    assert e_lsq < 1e-3 < e_ga
    # The paper's weak GA still lands within a few mm of the truth on this small bank.
    assert e_ga < 0.3
    # Same key, same answer.
    ga2 = fm.reconstruct(st.take, bank, solver="ga", key=key, reference_frame=0)
    np.testing.assert_array_equal(np.asarray(ga.weights), np.asarray(ga2.weights))


def test_scale_and_misaligned_axes_are_recovered(face, bank):
    st = _take(face, head_motion=False)
    # The same performance captured in millimetres in a turned capture volume.
    rot = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    pos = np.einsum("ij,tmj->tmi", rot, np.asarray(st.take.positions, dtype=np.float64)) * 10.0
    take = fm.MarkerTake(positions=pos.astype(np.float32), names=st.take.names, rate=60.0)
    rec = fm.reconstruct(take, bank, solver="lsq", reference_frame=0)
    assert rec.scale == pytest.approx(0.1, rel=1e-4)
    np.testing.assert_allclose(np.asarray(rec.rotation) @ rot, np.eye(3), atol=1e-4)
    err = np.linalg.norm(np.asarray(rec.frames) - np.asarray(st.dense), axis=-1)
    assert err.max() < 5e-3


def test_missing_markers_flag_frames_not_nan(face, bank):
    st = _take(face, missing=0.1, noise=0.01)
    rec = fm.reconstruct(st.take, bank, solver="lsq", reference_frame=0)
    valid = np.asarray(rec.valid)
    jig = np.asarray(st.take.positions)[:, [st.take.index(n) for n in mpeg4.HEAD_MARKERS]]
    lost_jig = np.isnan(jig).any(axis=(1, 2))
    assert lost_jig.any()
    # Frames that lost a jig marker cannot be stabilized: flagged.
    assert not valid[lost_jig].any()
    assert np.isfinite(np.asarray(rec.frames)[valid]).all()
    err = np.linalg.norm(np.asarray(rec.frames) - np.asarray(st.dense), axis=-1)[valid]
    assert np.sqrt(np.mean(err**2)) < 0.05  # cm: 0.1 mm noise, 10 % missing


def test_performer_cloning_shapes(face, bank):
    st = _take(face)
    performer = datasets.synthetic_face(identity=1)
    rec = fm.reconstruct(st.take, bank, solver="lsq", reference_frame=0,
                         performer_neutral=performer.neutral)
    out = np.asarray(rec.performer_frames)
    assert out.shape == (st.take.n_frames, performer.neutral.n_vertices, 3)
    truth = np.asarray(performer.shape(st.weights))
    assert np.sqrt(np.mean(np.sum((out - truth) ** 2, -1))) < 0.05  # cm


def test_bad_input(face, bank):
    st = _take(face)
    with pytest.raises(ValueError, match="key"):
        fm.reconstruct(st.take, bank, solver="ga")
    with pytest.raises(ValueError, match="solver"):
        fm.reconstruct(st.take, bank, solver="simplex")
    small = st.take.select(st.take.names[:10] + mpeg4.HEAD_MARKERS)
    with pytest.raises(ValueError, match="missing"):
        fm.reconstruct(small, bank, solver="lsq")
