"""rbf_fit / rbf_apply / rbf_deform against scipy.interpolate.RBFInterpolator and properties."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tol
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import RBFInterpolator
from scipy.spatial.transform import Rotation

import facemocap_jax as fm

KERNELS = fm.RBF_KERNELS


def _problem(seed, n_land=20, n_pts=200, spread=3.0, noise=0.3):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-spread, spread, (n_land, 3))
    tgt = src + rng.normal(0.0, noise, (n_land, 3))
    pts = rng.uniform(-1.2 * spread, 1.2 * spread, (n_pts, 3))
    return src, tgt, pts


def _scipy(pts, src, tgt, kernel, smoothing=0.0, epsilon=1.0):
    return pts + RBFInterpolator(src, tgt - src, kernel=kernel, degree=1, smoothing=smoothing,
                                 epsilon=epsilon)(pts)


@pytest.mark.slow
@pytest.mark.parametrize("kernel", KERNELS)
def test_reproduces_landmarks_exactly(x64, kernel):
    src, tgt, _ = _problem(1)
    out = np.asarray(fm.rbf_deform(src, src, tgt, kernel=kernel, epsilon=0.8))
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, tgt, atol=1e-9, rtol=0)


@pytest.mark.slow
@pytest.mark.parametrize("kernel", KERNELS)
def test_matches_scipy_each_kernel(x64, kernel):
    src, tgt, pts = _problem(2, n_land=40, n_pts=500)
    for smoothing in (0.0, 0.05):
        ref = _scipy(pts, src, tgt, kernel, smoothing, 0.7)
        out = np.asarray(fm.rbf_deform(pts, src, tgt, kernel=kernel, smoothing=smoothing,
                                       epsilon=0.7))
        scale = np.abs(ref - pts).max()
        assert np.abs(out - ref).max() <= 1e-6 * scale, kernel


@pytest.mark.slow
@settings(max_examples=15)
@given(seed=st.integers(0, 2**31 - 1), n_land=st.sampled_from([6, 30]),
       kernel=st.sampled_from(KERNELS), smooth=st.sampled_from([0.0, 1e-3, 0.3]),
       epsilon=st.floats(0.5, 2.0), per_point=st.booleans())
def test_matches_scipy_random(seed, n_land, kernel, smooth, epsilon, per_point):
    with jax.enable_x64(True):
        src, tgt, pts = _problem(seed, n_land=n_land, n_pts=64)
        sm = smooth
        if per_point:
            sm = np.random.default_rng(seed + 1).uniform(0, smooth, n_land)
        ref = _scipy(pts, src, tgt, kernel, sm, epsilon)
        out = np.asarray(fm.rbf_deform(pts, src, tgt, kernel=kernel, smoothing=sm,
                                       epsilon=epsilon))
        scale = max(np.abs(ref - pts).max(), 1e-12)
        assert np.abs(out - ref).max() <= 1e-6 * scale


@pytest.mark.slow
def test_float32_path_close_to_scipy(dtype):
    src, tgt, pts = _problem(3, n_land=60, n_pts=1000, spread=10.0, noise=0.5)
    ref = _scipy(pts, src, tgt, "thin_plate_spline")
    out = fm.rbf_deform(pts.astype(dtype), src.astype(dtype), tgt.astype(dtype))
    assert out.dtype == dtype
    err = np.abs(np.asarray(out, np.float64) - ref).max()
    assert err <= tol(dtype, 2e-3, 1e-9)
    # and the displacement error is small compared with the displacement itself
    assert err <= tol(dtype, 3e-3, 1e-9) * np.abs(ref - pts).max()


@pytest.mark.slow
@pytest.mark.parametrize("kernel", KERNELS)
def test_affine_maps_are_reproduced(dtype, kernel):
    rng = np.random.default_rng(4)
    src = rng.uniform(-2, 2, (15, 3))
    a = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    b = rng.normal(size=3)
    tgt = src @ a.T + b
    pts = rng.uniform(-3, 3, (300, 3))
    warp = fm.rbf_fit(src.astype(dtype), tgt.astype(dtype), kernel=kernel, epsilon=0.9)
    out = np.asarray(fm.rbf_apply(warp, pts.astype(dtype)), np.float64)
    np.testing.assert_allclose(out, pts @ a.T + b, atol=tol(dtype, 5e-4, 1e-9), rtol=0)
    assert np.abs(np.asarray(warp.weights)).max() <= tol(dtype, 1e-2, 1e-8)


@pytest.mark.slow
def test_rigid_motion_in_rigid_motion_out(x64):
    rng = np.random.default_rng(5)
    src = rng.normal(size=(12, 3))
    rot = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    tgt = src @ rot.T + np.array([1.0, 2.0, -3.0])
    pts = rng.normal(size=(100, 3))
    out = np.asarray(fm.rbf_deform(pts, src, tgt))
    d_in = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    d_out = np.linalg.norm(out[:, None] - out[None], axis=-1)
    np.testing.assert_allclose(d_out, d_in, atol=1e-9)


@pytest.mark.slow
def test_jit_equals_eager(dtype):
    src, tgt, pts = _problem(6)
    args = [a.astype(dtype) for a in (pts, src, tgt)]
    f = jax.jit(fm.rbf_deform, static_argnames=("kernel", "chunk_size"))
    for kernel in ("thin_plate_spline", "gaussian"):
        eager = np.asarray(fm.rbf_deform(*args, kernel=kernel, smoothing=0.01, epsilon=0.5))
        jitted = np.asarray(f(*args, kernel=kernel, smoothing=jnp.asarray(0.01, dtype),
                              epsilon=jnp.asarray(0.5, dtype)))
        np.testing.assert_allclose(jitted, eager, atol=tol(dtype, 1e-5, 1e-12), rtol=0)


@pytest.mark.slow
def test_numeric_hyperparameters_do_not_recompile():
    src, tgt, pts = _problem(7)
    src, tgt, pts = (a.astype(np.float32) for a in (src, tgt, pts))
    fit = eqx.debug.assert_max_traces(max_traces=1)(
        lambda s, t, sm, e: fm.rbf_fit(s, t, kernel="gaussian", smoothing=sm, epsilon=e))
    f = jax.jit(fit)
    w1 = f(src, tgt, np.float32(0.0), np.float32(0.5))
    w2 = f(src, tgt, np.float32(0.1), np.float32(0.9))
    assert not np.allclose(np.asarray(w1.weights), np.asarray(w2.weights))


@pytest.mark.slow
def test_vmap_over_landmark_sets_equals_loop(dtype):
    rng = np.random.default_rng(8)
    b, n_land = 4, 16
    src = rng.uniform(-2, 2, (b, n_land, 3)).astype(dtype)
    tgt = (src + rng.normal(0, 0.2, src.shape)).astype(dtype)
    pts = rng.uniform(-2, 2, (50, 3)).astype(dtype)
    warps = jax.vmap(lambda s, t: fm.rbf_fit(s, t, kernel="thin_plate_spline"))(src, tgt)
    assert warps.weights.shape == (b, n_land, 3)
    batched = np.asarray(jax.vmap(fm.rbf_apply, in_axes=(0, None))(warps, pts))
    for i in range(b):
        single = np.asarray(fm.rbf_deform(pts, src[i], tgt[i]))
        np.testing.assert_allclose(batched[i], single, atol=tol(dtype, 1e-4, 1e-12), rtol=0)


@pytest.mark.slow
def test_chunked_equals_unchunked(dtype):
    src, tgt, pts = _problem(9, n_pts=1001)
    args = [a.astype(dtype) for a in (pts, src, tgt)]
    whole = np.asarray(fm.rbf_deform(*args, chunk_size=4096))
    for cs in (1, 7, 250, 1000):
        np.testing.assert_allclose(np.asarray(fm.rbf_deform(*args, chunk_size=cs)), whole,
                                   atol=tol(dtype, 5e-5, 1e-13), rtol=0)


@pytest.mark.slow
def test_many_points_in_chunks():
    src, tgt, _ = _problem(10, n_land=50)
    pts = np.random.default_rng(11).uniform(-3, 3, (300_000, 3)).astype(np.float32)
    out = fm.rbf_deform(pts, src.astype(np.float32), tgt.astype(np.float32), chunk_size=16384)
    ref = _scipy(pts[:2000].astype(np.float64), src, tgt, "thin_plate_spline")
    assert out.shape == pts.shape and np.isfinite(np.asarray(out)).all()
    np.testing.assert_allclose(np.asarray(out[:2000]), ref, atol=2e-4)


@pytest.mark.slow
def test_gradient_at_landmarks_is_finite():
    src, tgt, _ = _problem(12)
    src, tgt = src.astype(np.float32), tgt.astype(np.float32)
    for kernel in ("thin_plate_spline", "linear", "cubic"):
        warp = fm.rbf_fit(src, tgt, kernel=kernel)
        g = jax.grad(lambda p: fm.rbf_apply(warp, p).sum())(jnp.asarray(src))
        assert np.isfinite(np.asarray(g)).all(), kernel


def test_inputs_not_modified():
    src, tgt, pts = _problem(13)
    copies = [a.copy() for a in (src, tgt, pts)]
    fm.rbf_deform(pts, src, tgt)
    for a, c in zip((src, tgt, pts), copies):
        np.testing.assert_array_equal(a, c)


# --- degenerate and bad input -------------------------------------------------------------------

def test_duplicate_landmarks_need_smoothing():
    src, tgt, pts = _problem(14)
    src[5] = src[2]
    with pytest.raises(ValueError, match=r"coincide.*smoothing"):
        fm.rbf_fit(src, tgt)
    # a smoothing too small to resolve the pair in float32 is refused by the conditioning test
    with pytest.raises(ValueError, match=r"condition number.*landmarks 2 and 5.*larger smoothing"):
        fm.rbf_fit(src, tgt, smoothing=1e-4)
    out = np.asarray(fm.rbf_deform(pts, src, tgt, smoothing=1e-2))
    assert np.isfinite(out).all()


@pytest.mark.parametrize("what", ["coplanar", "collinear", "identical"])
def test_flat_landmark_sets_raise(what):
    rng = np.random.default_rng(15)
    src = rng.normal(size=(10, 3))
    if what == "coplanar":
        src[:, 2] = 0.5 * src[:, 0] - src[:, 1]
    elif what == "collinear":
        src = np.outer(rng.normal(size=10), [1.0, 2.0, 3.0])
    else:
        src = np.ones((10, 3))
    with pytest.raises(ValueError, match=what):
        fm.rbf_fit(src, src + 0.1, smoothing=0.1)


def test_one_far_landmark_is_named_not_called_collinear():
    rng = np.random.default_rng(16)
    src = rng.normal(size=(10, 3)).astype(np.float32)
    src[6] = (1e30, -2e29, 5e29)  # a bad sample: the other nine look collinear beside it
    with pytest.raises(ValueError, match=r"source landmark 6 at .* times the spread of the other 9"):
        fm.rbf_fit(src, src + 0.1)


def _degenerate(case, dtype):
    """20 landmarks (spread 3) made singular: an exact duplicate, a near-duplicate 1e-7 apart
    (below float32's resolution at this scale, 1e-8 of the extent in float64), or all in one
    plane."""
    src, tgt, _ = _problem(16)
    if case == "duplicate":
        src[3] = src[0]
    elif case == "near-duplicate":
        src[3] = src[0] + np.array([1e-7, 0.0, 0.0])
    else:
        src[:, 2] = 0.5 * src[:, 0] - 0.25 * src[:, 1] + 1.0
    return src.astype(dtype), tgt.astype(dtype)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["duplicate", "near-duplicate", "coplanar"])
def test_singular_system_under_jit_raises_by_its_conditioning(case, dtype):
    """Under jit the test is the system's condition estimate, not NaN in the solve (today's LU
    returns finite weights of 2.4e15 on the duplicate)."""
    src, tgt = _degenerate(case, dtype)
    f = jax.jit(lambda s, t: fm.rbf_fit(s, t).weights)
    with pytest.raises(Exception, match="singular"):
        jax.block_until_ready(f(src, tgt))


@pytest.mark.parametrize("case", ["duplicate", "near-duplicate", "coplanar"])
def test_singular_system_on_the_host_names_the_landmarks(case, dtype):
    src, tgt = _degenerate(case, dtype)
    with pytest.raises(ValueError) as err:
        fm.rbf_fit(src, tgt)
    msg = str(err.value)
    if case == "coplanar":
        assert "coplanar" in msg
    else:
        # the pair is named: the duplicate check, or the conditioning test's closest pair
        assert ("landmarks 0 and 3" in msg) or ("landmarks 0 and 3" in msg.replace(
            "source landmarks ", "landmarks ")), msg


@pytest.mark.slow
def test_condition_estimate_tracks_the_true_condition_number(x64):
    """The estimate of rbf._solve_cond against numpy's 2-norm condition number of the same
    system (no smoothing: the equilibration is the identity): within sqrt(L + 4) either way,
    from well conditioned to nearly singular."""
    from facemocap_jax.rbf import _solve_cond, _system

    src0, tgt, _ = _problem(16)
    for gap in (1.0, 1e-2, 1e-4, 1e-6):
        src = src0.copy()
        src[3] = src[0] + np.array([gap, 0.0, 0.0])
        s = jnp.asarray(src)
        sm = jnp.zeros(len(src))
        _, cond = _solve_cond(s, jnp.asarray(tgt), sm, jnp.ones(()), "thin_plate_spline")
        true = np.linalg.cond(np.asarray(_system(s, sm, jnp.ones(()), "thin_plate_spline")[0]))
        ratio = float(cond) / true
        assert 1 / np.sqrt(24) <= ratio <= np.sqrt(24), (gap, float(cond), true)


def test_well_conditioned_and_smoothed_systems_pass(dtype):
    """What must not be refused: 20 random landmarks, a near-duplicate that smoothing
    regularizes, a landmark smoothed out of the interpolant (the hybrid's fields), and the
    real AnimFace-like spacing (markers 2 % of the extent apart)."""
    src, tgt, pts = _problem(16)
    fm.rbf_fit(src.astype(dtype), tgt.astype(dtype))
    near = src.copy()
    near[3] = near[0] + np.array([1e-7, 0.0, 0.0])
    fm.rbf_fit(near.astype(dtype), tgt.astype(dtype), smoothing=0.1)
    out = np.full(len(src), 0.0)
    out[3] = 1e7 * 9.0
    w = fm.rbf_fit(near.astype(dtype), tgt.astype(dtype), smoothing=out.astype(dtype))
    assert np.isfinite(np.asarray(w.weights)).all()
    close = src.copy()
    close[3] = close[0] + np.array([0.12, 0.0, 0.0])  # 2 % of the extent of 6
    fm.rbf_fit(close.astype(dtype), tgt.astype(dtype))


@pytest.mark.slow
def test_hybrid_fields_refuse_coincident_feature_points():
    """The hybrid's cardinal fields (solvers.hybrid.cardinals) run the same conditioning test
    on the feature points they use, and name the close pair."""
    from facemocap_jax.solvers.hybrid import cardinals

    src, _, pts = _problem(16)
    src = src.astype(np.float32)
    use = np.ones(len(src), bool)
    out = cardinals(src, use, pts.astype(np.float32))
    assert out.shape == (200, len(src)) and np.isfinite(out).all()
    bad = src.copy()
    bad[5] = bad[2] + np.float32(1e-6)
    with pytest.raises(ValueError, match=r"feature points 2 and 5"):
        cardinals(bad, use, pts.astype(np.float32))
    use[5] = False  # the duplicate smoothed out: fine again
    out = cardinals(bad, use, pts.astype(np.float32))
    assert np.isfinite(out).all() and np.all(out[:, 5] == 0)


def test_bad_inputs():
    src, tgt, pts = _problem(17)
    with pytest.raises(ValueError, match="at least 4"):
        fm.rbf_fit(src[:3], tgt[:3])
    with pytest.raises(ValueError, match=r"source 20 and target 19"):
        fm.rbf_fit(src, tgt[:19])
    with pytest.raises(ValueError, match="kernel"):
        fm.rbf_fit(src, tgt, kernel="quintic_spline")
    with pytest.raises(ValueError, match=r"source must have shape \(L, 3\)"):
        fm.rbf_fit(src[:, :2], tgt)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        fm.rbf_deform(pts[:, :2], src, tgt)
    with pytest.raises(ValueError, match="smoothing"):
        fm.rbf_fit(src, tgt, smoothing=-1.0)
    with pytest.raises(ValueError, match="smoothing"):
        fm.rbf_fit(src, tgt, smoothing=np.zeros(5))
    with pytest.raises(ValueError, match="epsilon"):
        fm.rbf_fit(src, tgt, epsilon=0.0)
    bad = src.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="source must not contain NaN"):
        fm.rbf_fit(bad, tgt)
    with pytest.raises(ValueError, match="chunk_size"):
        fm.rbf_deform(pts, src, tgt, chunk_size=0)
    with pytest.raises(ValueError, match="warp"):
        fm.rbf_apply(src, pts)


def test_float64_log_matches_numpy(x64):
    from facemocap_jax.rbf import _log

    x = np.exp(np.random.default_rng(18).uniform(-60, 60, 20_000))
    x = np.concatenate([x, [1.0, 2.0, 0.5, np.sqrt(0.5), 1e-300, 1e300]])
    got = np.asarray(jax.jit(_log)(jnp.asarray(x)))
    np.testing.assert_allclose(got, np.log(x), rtol=1e-15, atol=1e-15)
