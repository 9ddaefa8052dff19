"""The solver objects (fm.Hybrid, fm.LSQ, fm.GA) on feature points, through fm.fit_markers."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import datasets
from facemocap_jax.solvers import pose_apply, pose_displacement, pose_rotation
from facemocap_jax.solvers.hybrid import deal_folds, mirror_pairs


@pytest.fixture(scope="module")
def exact(bank):
    """Targets in the span of the bank (convex weights, no noise), databank space."""
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.ones(bank.n_examples) * 0.3, 24).astype(np.float32)
    dense = np.asarray(fm.blend(bank, w))
    return w, dense, dense[:, np.asarray(bank.feature_idx)]


def _dense(fit, bank):
    return fit.surface(np.asarray(bank.examples - bank.neutral[None]), np.asarray(bank.neutral))


def test_hybrid_is_the_exact_blend_on_exact_data(bank, exact):
    w, dense, markers = exact
    fp = fm.feature_points(bank)
    fit = fm.fit_markers(fp, markers)
    assert fit.state.mix == 1.0 and fit.state.ridge == 0.0 and fit.state.symmetry == 0.0
    assert np.abs(_dense(fit, bank) - dense).max() < 2e-3  # cm, float32
    assert {(r[0], r[1]) for r in fit.state.cv} >= {(0.2, 0.0), (0.0, 0.0)}  # the whole path
    # mix = 1: no corrective layer; the rigid fields are the pose, near zero on exact data
    _, names = fit.basis(np.asarray(bank.examples - bank.neutral[None]), np.asarray(bank.neutral))
    assert names == ()
    assert fit.solution.pose.shape == (len(markers), 6)
    assert np.abs(fit.solution.pose).max() < 1e-3


def test_feature_point_field_alone_is_rbf_deform(bank, exact):
    """mix=0: the surface is the thin-plate field of the marker displacements (fm.rbf_deform),
    with the shapes' weights kept unscaled in the rig and the layer cancelling them."""
    _, dense, markers = exact
    fp = fm.feature_points(bank)
    fit = fm.fit_markers(fp, markers, solver=fm.Hybrid(mix=0.0, ridge=0.05, symmetry=0.0))
    got = _dense(fit, bank)
    fv = np.asarray(bank.feature_idx)
    for t in (0, 7):
        ref = np.asarray(fm.rbf_deform(bank.neutral, np.asarray(bank.neutral)[fv], markers[t]))
        np.testing.assert_allclose(got[t], ref, atol=5e-4)
    np.testing.assert_allclose(got[:, fv], markers, atol=5e-4)  # it interpolates the markers
    assert np.asarray(fit.weights).max() > 0.1  # the shapes still carry their own weights


def test_hybrid_is_linear_and_mixes(bank, exact):
    _, dense, markers = exact
    rng = np.random.default_rng(1)
    noisy = markers + rng.normal(scale=0.03, size=markers.shape).astype(np.float32)
    fp = fm.feature_points(bank)
    fit = fm.fit_markers(fp, noisy, solver=fm.Hybrid(mix=0.4, ridge=0.01, symmetry=0.0))
    basis, names = fit.basis(fp.deltas, fp.neutral)
    coef = fit.coefficients()
    face = np.asarray(fp.neutral)[None] + np.einsum("tj,jmk->tmk", coef, basis)
    k = bank.n_examples
    pose = fit.solution.pose  # the exact rigid motion x -> R x + tau
    blend = np.asarray(fp.neutral)[None] + np.einsum("tk,kmj->tmj", fit.weights,
                                                     np.asarray(fp.deltas))
    # posed, the surface at the markers is the published mix of the posed blend and the capture
    np.testing.assert_allclose(pose_apply(pose, face), 0.4 * pose_apply(pose, blend) + 0.6 * noisy,
                               atol=3e-4)
    np.testing.assert_allclose(fit.surface(fp.deltas, fp.neutral), pose_apply(pose, face),
                               atol=1e-6)
    np.testing.assert_allclose(fit.surface(fp.deltas, fp.neutral, posed=False), face, atol=1e-6)
    m = fp.neutral.shape[0]
    assert names[0].startswith("corrective:field_")
    assert names[-1] == f"corrective:smooth_{bank.example_names[-1]}"
    assert len(names) == 3 * m + k
    # the shape weights are the blend's own, not scaled by the mix
    box = fm.Hybrid(mix=1.0, ridge=0.01, symmetry=0.0)
    np.testing.assert_allclose(fit.weights, fm.fit_markers(fp, noisy, solver=box).weights,
                               atol=1e-5)


@pytest.mark.slow
def test_rigid_fields_absorb_a_residual_head_motion(bank, exact):
    _, _, markers = exact
    c = markers.mean(axis=(0, 1))
    ang = 0.02  # rad about y, as a stabilisation error would leave
    rot = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    moved = ((markers - c) @ rot.T + c + np.array([0.05, 0.0, 0.0])).astype(np.float32)
    fp = fm.feature_points(bank)

    def rms(fit):
        return np.median(np.sqrt(((fit.surface(fp.deltas, fp.neutral) - moved) ** 2)
                                 .sum(-1).mean(-1)))

    plain = fm.fit_markers(fp, moved, solver=fm.Hybrid(mix=1.0, ridge=0.0, symmetry=0.0,
                                                       rigid_fields=False))
    rigid = fm.fit_markers(fp, moved, solver=fm.Hybrid(mix=1.0, ridge=0.0, symmetry=0.0))
    assert rms(rigid) < 0.2 * rms(plain)
    # the pose is the head motion: its rotation vector about y, its translation at the centre
    pose = rigid.solution.pose
    np.testing.assert_allclose(np.median(pose[:, :3], axis=0), [0, ang, 0], atol=2e-3)
    at_c = pose_displacement(pose, c[None].astype(np.float64))[:, 0]
    np.testing.assert_allclose(np.median(at_c, axis=0), [0.05, 0, 0], atol=5e-3)
    np.testing.assert_allclose(pose_rotation(pose[:1] * 0 + [[0, ang, 0, 0, 0, 0]])[0], rot,
                               atol=1e-9)


@pytest.mark.slow
def test_missing_markers_and_held_out_columns(bank, exact):
    _, dense, markers = exact
    fp = fm.feature_points(bank)
    t = markers.copy()
    t[:, 5] = np.nan          # never seen: left out
    t[3, 9] = np.nan          # one gap
    fit = fm.fit_markers(fp, t, solver=fm.Hybrid(mix=0.5, ridge=0.01, symmetry=0.0))
    assert not bool(fit.state.used[5]) and bool(fit.state.used[9])
    assert np.isfinite(fit.coefficients()).all()
    # the gap gets the blend's prediction (zero residual), a good one on exact data
    surf = fit.surface(fp.deltas, fp.neutral)
    np.testing.assert_allclose(surf[3, 9], markers[3, 9], atol=0.02)
    few = np.full_like(markers, np.nan)
    few[:, :2] = markers[:, :2]
    with pytest.raises(ValueError, match="at least 4 markers"):
        fm.fit_markers(fp, few)


@pytest.mark.slow
def test_lsq_and_ga_match_the_blending_solvers(bank, exact):
    _, _, markers = exact
    fp = fm.feature_points(bank)
    a = fm.fit_markers(fp, markers, solver=fm.LSQ(constraint="box"))
    b = fm.lsq_blend(bank, markers, constraint="box")
    np.testing.assert_allclose(a.weights, np.asarray(b.weights), atol=1e-4)
    key = jax.random.key(0)
    g = fm.fit_markers(fp, markers, solver=fm.GA(key=key))
    h = fm.ga_blend(bank, markers, key=key)
    np.testing.assert_allclose(g.weights, np.asarray(h.weights), atol=1e-6)
    basis, names = a.basis(bank.examples - bank.neutral[None], bank.neutral)
    assert basis.shape[0] == bank.n_examples and names == ()


def test_bad_options(bank, exact):
    fp = fm.feature_points(bank)
    m = exact[2]
    with pytest.raises(ValueError, match="solver"):
        fm.fit_markers(fp, m, solver="simplex")
    with pytest.raises(ValueError, match="mix must be in"):
        fm.Hybrid(mix=1.5)
    with pytest.raises(ValueError, match="ridge"):
        fm.Hybrid(ridge=-1.0)
    with pytest.raises(ValueError, match="constraint"):
        fm.LSQ(constraint="simplex")
    with pytest.raises(ValueError, match="key"):
        fm.fit_markers(fp, m, solver=fm.GA())
    with pytest.raises(ValueError, match="constraint"):
        fm.Hybrid(constraint="convex")
    with pytest.raises(ValueError, match="solver instance"):
        fm.fit_markers(fp, m, solver=fm.Hybrid)
    with pytest.raises(TypeError):
        fm.Hybrid(mixx=0.5)


def test_settings_round_trip():
    for s in (fm.Hybrid(mix=0.3, ridge=0.01), fm.LSQ(constraint="box", ridge=0.5),
              fm.GA(key=jax.random.key(7), generations=20, constraint="box")):
        back = type(s).from_settings(s.settings())
        assert back.settings() == s.settings()
        assert fm.SOLVERS[s.name] is type(s)
    assert "key=<key>" in str(fm.GA(key=jax.random.key(0)))


def test_fold_dealing_and_mirror_pairs():
    h = np.array([5.0, 4.0, 3.0, 2.0, 1.0, 0.0])
    folds = deal_folds(h, 3)
    assert [f.tolist() for f in folds] == [[0, 3], [1, 4], [2, 5]]
    together = deal_folds(h, 2, groups=np.array([0, 0, 1, 1, 2, 2]))
    assert [f.tolist() for f in together] == [[0, 1, 4, 5], [2, 3]]
    names = ("browDown_L", "browDown_R", "jawOpen", "jawLeft", "jawRight", "eyeBlink_L")
    assert mirror_pairs(names) == [(0, 1), (3, 4)]


def test_reconstruct_default_is_the_hybrid(face, bank):
    st = datasets.synthetic_take(n_frames=30, seed=3, face=face, weights="convex")
    rec = fm.reconstruct(st.take, bank, reference_frame=st.reference_frame)
    err = np.abs(np.asarray(rec.frames) - np.asarray(st.dense)).max()
    assert err < 5e-3  # exact data: the cross-validation picks the plain blend
    assert rec.animation.basis_names[:bank.n_examples] == bank.example_names
    assert rec.animation.basis_names == bank.example_names  # exact data: no layer
    assert isinstance(rec.calibration.solver, fm.Hybrid)


@pytest.mark.real_data
@pytest.mark.slow
def test_hybrid_on_the_real_driven_dense_ground_truth(data_dir):
    """ICT identity driven by the Face Cap performance (docs/blending.md): the default solver
    does not lose to exact box least squares there (the ground truth is in the bank's span)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import accuracy_blending as ab

    _, b53, dense, markers = ab.ground_truth(data_dir, frames=None)
    sel = np.arange(0, dense.shape[0], 6)
    dense, markers = dense[sel], markers[sel]
    fp = fm.feature_points(b53)
    fit = fm.fit_markers(fp, markers)
    box = fm.lsq_blend(b53, markers, constraint="box")
    e_h = np.sqrt(((_dense(fit, b53) - dense) ** 2).sum(-1).mean()) * 10
    e_b = np.sqrt(((np.asarray(fm.blend(b53, box.weights)) - dense) ** 2).sum(-1).mean()) * 10
    print(f"dense RMS: hybrid {e_h:.4f} mm (mix {fit.state.mix}, ridge {fit.state.ridge}, "
          f"symmetry {fit.state.symmetry}), lsq box {e_b:.4f} mm")
    assert fit.state.mix == 1.0
    assert e_h <= e_b + 0.01  # mm; both ~0.001 mm
