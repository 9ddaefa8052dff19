"""fm.Hybrid(pose="lm"): the exact head pose refined jointly with the blend weights."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import facemocap_jax as fm
from facemocap_jax.live import LiveSolver
from facemocap_jax.solvers import _posefit
from facemocap_jax.solvers._base import pose_apply, pose_remove, pose_rotation
from facemocap_jax.solvers.hybrid import _ROT, _pseudo_rows, mirror_pairs

EXACT = dict(mix=1.0, ridge=0.0, symmetry=0.0)


def _as(bank, dtype):
    return jax.tree_util.tree_map(
        lambda x: np.asarray(x, dtype) if hasattr(x, "dtype")
        and np.issubdtype(np.asarray(x).dtype, np.floating) else x, bank)


def _posed(fp, n_frames, degrees, seed):
    """(weights, poses, targets): random box weights on the shapes that move a marker (the
    bank's 'neutral' example moves none), rotations of ``degrees`` about random axes,
    translations of ~3 mm; float64."""
    rng = np.random.default_rng(seed)
    d = np.asarray(fp.deltas, np.float64)
    k = d.shape[0]
    moves = np.abs(d).reshape(k, -1).max(1) > 0
    w = rng.uniform(0, 1, (n_frames, k)) * (rng.uniform(size=(n_frames, k)) < 0.4) * moves
    axis = rng.normal(size=(n_frames, 3))
    omega = np.deg2rad(degrees) * axis / np.linalg.norm(axis, axis=1, keepdims=True)
    pose = np.concatenate([omega, rng.normal(scale=0.3, size=(n_frames, 3))], axis=1)
    faces = np.asarray(fp.neutral, np.float64)[None] + np.einsum("tk,kmj->tmj", w, d)
    return w, pose, pose_apply(pose, faces), moves


@pytest.fixture(scope="module")
def fp(bank):
    return fm.feature_points(bank)


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_lm_recovers_a_head_rotation_of_degrees_the_fields_cannot(bank, precision):
    with jax.enable_x64(precision == "float64"):
        f = fm.feature_points(_as(bank, precision))
        w, pose, targets, moves = _posed(f, 24, 4.0, 0)
        t = targets.astype(precision)
        lm = fm.fit_markers(f, t, solver=fm.Hybrid(**EXACT, pose="lm"))
        fields = fm.fit_markers(f, t, solver=fm.Hybrid(**EXACT))
    assert lm.solution.pose.dtype == np.dtype(precision)
    tol = 2e-5 if precision == "float32" else 1e-10
    e_lm = np.abs(lm.solution.pose - pose).max()
    e_fields = np.abs(fields.solution.pose - pose).max()
    assert e_lm < tol * 10, e_lm
    assert e_fields > 1e-2 and e_fields > 1000 * e_lm  # the linearisation at 4 degrees
    np.testing.assert_allclose(lm.weights[:, moves], w[:, moves], atol=tol * 10)
    # posed by the exact motion, the surface is the targets
    np.testing.assert_allclose(lm.surface(f.deltas, f.neutral), targets, atol=tol * 100)
    assert np.abs(fields.surface(f.deltas, f.neutral) - targets).max() > 0.05  # cm


def _coef(state, pose):
    """The rigid fields' coefficients (c_t, c_r) of exact poses (rigid_pose's inverse)."""
    c = np.asarray(state.rigid_center, np.float64)
    r = pose_rotation(np.asarray(pose, np.float64))
    c_t = (pose[:, 3:] - c + np.einsum("tij,j->ti", r, c)) / state.rigid_scale
    return np.concatenate([c_t, pose[:, :3] / _ROT], axis=1)


def _objective(fit, fp, targets, state):
    k = fp.deltas.shape[0]
    y = np.concatenate([_coef(state, fit.solution.pose.astype(np.float64)),
                        fit.weights.astype(np.float64)], axis=1)
    return _posefit.pose_objective(
        targets, y, neutral=np.asarray(fp.neutral), deltas=np.asarray(fp.deltas),
        used=np.asarray(state.used), center=np.asarray(state.rigid_center), scale=state.rigid_scale,
        rot=_ROT, ridge=state.ridge * state.md,
        sym_rows=_pseudo_rows(k, mirror_pairs(fp.example_names), state.symmetry * state.md,
                              np.float64), constraint="box")


def _numpy_residual(y, t, fp, state):
    """The objective's residual written again in numpy, for scipy's bounded solver."""
    k = fp.deltas.shape[0]
    c = np.asarray(state.rigid_center, np.float64)
    r = pose_rotation(_ROT * y[None, 3:6])[0]
    back = (t - c - state.rigid_scale * y[:3]) @ r + c
    w = y[6:]
    fit = back - np.asarray(fp.neutral, np.float64) - np.einsum(
        "k,kmj->mj", w, np.asarray(fp.deltas, np.float64))
    sym = _pseudo_rows(k, mirror_pairs(fp.example_names), state.symmetry * state.md,
                       np.float64).reshape(k, -1)
    s = np.sqrt(state.ridge * state.md)
    return np.concatenate([fit.ravel(), s * y[:6], s * w, w @ sym])


@pytest.mark.slow
def test_lm_objective_is_below_the_fields_and_matches_scipy(bank, x64):
    """Noisy data, the hybrid's ridge and symmetry: the lm solution's objective (the exact pose
    in the hybrid's own objective) is <= the fields' one in every frame, and equals the optimum
    of scipy.optimize.least_squares (bounded trust region) on the same residual."""
    f = fm.feature_points(_as(bank, np.float64))
    _, _, targets, _ = _posed(f, 16, 3.0, 1)
    rng = np.random.default_rng(2)
    t = targets + rng.normal(scale=0.05, size=targets.shape)
    settings = dict(mix=1.0, ridge=0.01, symmetry=0.25)
    lm = fm.fit_markers(f, t, solver=fm.Hybrid(**settings, pose="lm"))
    fields = fm.fit_markers(f, t, solver=fm.Hybrid(**settings))
    assert lm.state.ridge == 0.01 and lm.state.symmetry == 0.25
    o_lm = _objective(lm, f, t, lm.state)
    o_fields = _objective(fields, f, t, fields.state)
    assert (o_lm <= o_fields * (1 + 1e-9)).all()
    assert o_lm.mean() < 0.9 * o_fields.mean()
    k = f.deltas.shape[0]
    lo = np.r_[np.full(6, -np.inf), np.zeros(k)]
    hi = np.r_[np.full(6, np.inf), np.ones(k)]
    for i in (0, 5, 11):
        y0 = np.r_[_coef(fields.state, fields.solution.pose[i:i + 1])[0], fields.weights[i]]
        ref = least_squares(_numpy_residual, np.clip(y0, lo, hi), bounds=(lo, hi),
                            args=(t[i], f, lm.state), xtol=1e-15, ftol=1e-15, gtol=1e-15)
        assert o_lm[i] <= 2 * ref.cost * (1 + 1e-7), (o_lm[i], 2 * ref.cost)
        np.testing.assert_allclose(lm.solution.pose[i, :3], _ROT * ref.x[3:6], atol=1e-6)
        np.testing.assert_allclose(lm.weights[i], ref.x[6:], atol=1e-5)
    # the objective written in numpy is the library's (the same function, once)
    y = np.r_[_coef(lm.state, lm.solution.pose[:1])[0], lm.weights[0]]
    np.testing.assert_allclose(np.sum(_numpy_residual(y, t[0], f, lm.state) ** 2), o_lm[0],
                               rtol=1e-10)


def test_rotation_jacobian_at_zero_is_the_skew_generators(x64):
    """Rodrigues' formula is differentiable at omega = 0 (the start of an unmoved frame):
    dR/domega_i there is [e_i]x, finite."""
    jac = jax.jacfwd(lambda w: pose_rotation(jnp.concatenate([w, jnp.zeros(3)])[None],
                                             jnp)[0])(jnp.zeros(3))
    def skew(e):
        return np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])

    gens = np.stack([skew(np.eye(3)[i]) for i in range(3)], axis=-1)  # [..., i]: d/domega_i
    np.testing.assert_allclose(np.asarray(jac), gens, atol=1e-15)
    # float32 at a tiny angle: the rotation is still orthonormal to rounding
    r = pose_rotation(np.array([[1e-4, -2e-4, 3e-5, 0, 0, 0]], np.float32))[0]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=3e-7)
    p = np.array([[0.03, -0.02, 0.05, 0.1, 0.2, -0.3]])
    x = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(pose_remove(p, pose_apply(p, x)), x[None], atol=1e-14)


@pytest.mark.slow
def test_missing_markers_are_masked_and_weights_stay_in_the_box(fp):
    w, pose, targets, moves = _posed(fp, 20, 5.0, 3)
    t = targets.astype(np.float32)
    t[:, 4] = np.nan        # never seen
    t[2, 7] = np.nan        # one gap
    t[5, :] = np.nan        # a frame with nothing
    lm = fm.fit_markers(fp, t, solver=fm.Hybrid(**EXACT, pose="lm"))
    assert not bool(lm.state.used[4])
    assert np.isfinite(lm.solution.pose).all() and np.isfinite(lm.weights).all()
    good = np.ones(20, bool)
    good[5] = False
    np.testing.assert_allclose(lm.solution.pose[good], pose[good], atol=2e-4)
    np.testing.assert_allclose(lm.weights[good][:, moves], w[good][:, moves], atol=2e-4)
    # heavy noise: the box holds (the weights are the bounded solve's for the refined pose)
    noisy = targets + np.random.default_rng(4).normal(scale=0.5, size=targets.shape)
    fit = fm.fit_markers(fp, noisy.astype(np.float32), solver=fm.Hybrid(**EXACT, pose="lm"))
    assert fit.weights.min() >= 0 and fit.weights.max() <= 1
    assert (fit.weights == 0).any() and (fit.weights == 1).any()  # both bounds active


def test_one_program_per_chunk_whatever_the_take_length(fp):
    _, _, targets, _ = _posed(fp, 150, 2.0, 5)
    t = targets.astype(np.float32)
    solver = fm.Hybrid(**EXACT, pose="lm")
    fm.fit_markers(fp, t[:20], solver=solver)
    before = _posefit._refine_chunk._cache_size()
    for n in (7, 150):  # one chunk, two chunks
        fm.fit_markers(fp, t[:n], solver=solver)
    assert _posefit._refine_chunk._cache_size() == before


def test_options_settings_and_live(face, bank, tmp_path):
    with pytest.raises(ValueError, match="pose must be one of"):
        fm.Hybrid(pose="exact")
    with pytest.raises(ValueError, match="rigid_fields=True"):
        fm.Hybrid(pose="lm", rigid_fields=False)
    assert fm.Hybrid().pose == "fields"
    take = fm.datasets.synthetic_take(n_frames=40, seed=1, face=face).take
    cal = fm.calibrate(take, bank, solver=fm.Hybrid(**EXACT, pose="lm"))
    path = tmp_path / "lm.npz"
    fm.save_calibration(cal, path)
    back = fm.load_calibration(path)
    assert back.solver == cal.solver and back.solver.pose == "lm"
    assert cal.solver.settings()["pose"] == "lm"
    rec = fm.reconstruct(take, back)
    one = fm.reconstruct(take, cal)
    np.testing.assert_array_equal(np.asarray(rec.weights), np.asarray(one.weights))
    # the pipeline takes out exactly the pose the solver fitted: on exact synthetic markers the
    # solved markers are the markers in the face's pose
    anim = rec.animation
    ok = np.asarray(anim.valid)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(np.asarray(anim.solved_markers)[ok], np.asarray(anim.markers)[ok],
                               atol=2e-3)
    with pytest.raises(ValueError, match=r"pose='fields'\) only"):
        LiveSolver(cal)
