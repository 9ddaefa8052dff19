"""Tests for facemocap_jax.blending: Databank, blend, ga_blend, lsq_blend, builders."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize as so
import trimesh
from conftest import tol
from hypothesis import given, settings
from hypothesis import strategies as st

import facemocap_jax as fm

# ----------------------------------------------------------------------------------------------
# helpers
#
# Most tests use one small bank shape (K=8 examples, M=12 markers, V=60 vertices, T=5 frames)
# so that the jit caches of lsq_blend / ga_blend are shared between tests: the file's run time
# is almost all XLA compilation.

K, M, T = 8, 12, 5


def make_bank(seed=0, k=8, v=60, m=10, dtype=np.float32, scale=0.3):
    rng = np.random.default_rng(seed)
    neutral = rng.normal(size=(v, 3))
    ex = neutral[None] + scale * rng.normal(size=(k, v, 3))
    faces = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]])
    idx = rng.choice(v, m, replace=False)
    return fm.Databank(jnp.asarray(neutral.astype(dtype)), jnp.asarray(ex.astype(dtype)), faces,
                       idx, [f"m{i}" for i in range(m)], [f"e{i}" for i in range(k)])


def feature_matrix(db):
    """(3M, K) float64 map from weights to feature displacement, and (3M,) neutral features."""
    idx = np.asarray(db.feature_idx)
    n0 = np.asarray(db.neutral, np.float64)[idx]
    b = np.asarray(db.examples, np.float64)[:, idx] - n0[None]
    return b.reshape(db.n_examples, -1).T, n0.reshape(-1)


def rms_fit(db, w, target):
    a, n0 = feature_matrix(db)
    r = a @ np.asarray(w, np.float64) + n0 - np.asarray(target, np.float64).reshape(-1)
    return np.sqrt((r ** 2).sum() / db.n_features)


def convex_ref(a, d):
    """Convex QP reference: scipy SLSQP (w >= 0, sum w = 1), tightly converged."""
    k = a.shape[1]
    res = so.minimize(lambda w: 0.5 * np.sum((a @ w - d) ** 2), np.full(k, 1.0 / k),
                      jac=lambda w: a.T @ (a @ w - d), method="SLSQP",
                      bounds=[(0.0, None)] * k,
                      constraints=[{"type": "eq", "fun": lambda w: w.sum() - 1.0,
                                    "jac": lambda w: np.ones_like(w)}],
                      options={"ftol": 1e-16, "maxiter": 2000})
    x = res.x
    # polish: exact equality-constrained solve on SLSQP's support (SLSQP stops ~1e-4 off)
    sup = np.flatnonzero(x > 1e-6)
    while sup.size:
        n = sup.size
        kkt = np.block([[a[:, sup].T @ a[:, sup], np.ones((n, 1))],
                        [np.ones((1, n)), np.zeros((1, 1))]])
        sol = np.linalg.solve(kkt, np.concatenate([a[:, sup].T @ d, [1.0]]))[:n]
        if sol.min() >= 0:
            x = np.zeros(k)  # feasible by construction (SLSQP's own x may not be)
            x[sup] = sol
            break
        sup = np.delete(sup, np.argmin(sol))
    return x


# ----------------------------------------------------------------------------------------------
# Databank and blend


def test_databank_validation():
    db = make_bank()
    assert (db.n_examples, db.n_vertices, db.n_features) == (8, 60, 10)
    n, e = np.asarray(db.neutral), np.asarray(db.examples)
    with pytest.raises(ValueError, match="examples"):
        fm.Databank(n, e[:, :50], db.faces, db.feature_idx, db.feature_names, db.example_names)
    with pytest.raises(ValueError, match="K >= 1"):
        fm.Databank(n, e[:0], db.faces, db.feature_idx, db.feature_names, ())
    with pytest.raises(ValueError, match="feature_idx"):
        fm.Databank(n, e, db.faces, np.array([0, 60]), ("a", "b"), db.example_names)
    with pytest.raises(ValueError, match="feature_names"):
        fm.Databank(n, e, db.faces, db.feature_idx, ("a",), db.example_names)
    with pytest.raises(ValueError, match="example_names"):
        fm.Databank(n, e, db.faces, db.feature_idx, db.feature_names, ("a",))
    # half precision is upcast to the default float (the kernels do not run in float16)
    half = fm.Databank(n, e.astype(np.float16), db.faces, db.feature_idx, db.feature_names,
                       db.example_names)
    assert half.examples.dtype == jnp.float32 == half.neutral.dtype
    with pytest.raises(ValueError, match="feature_names must be unique"):
        fm.Databank(n, e, db.faces, db.feature_idx[:2], ("a", "a"), db.example_names)
    with pytest.raises(ValueError, match="feature_idx must name distinct vertices"):
        fm.Databank(n, e, db.faces, np.array([3, 3]), ("a", "b"), db.example_names)


@pytest.mark.slow
def test_blend_formula_and_features(dtype):
    db = make_bank(dtype=dtype)
    rng = np.random.default_rng(1)
    w = rng.uniform(size=(4, 3, db.n_examples)).astype(dtype)
    out = fm.blend(db, w)
    assert out.shape == (4, 3, 60, 3) and out.dtype == dtype
    n, e = np.asarray(db.neutral, np.float64), np.asarray(db.examples, np.float64)
    ref = n + np.einsum("abk,kvc->abvc", w.astype(np.float64), e - n[None])
    np.testing.assert_allclose(out, ref, atol=tol(dtype, 1e-5, 1e-12))
    feats = fm.blend_features(db, w)
    np.testing.assert_allclose(feats, np.asarray(out)[..., np.asarray(db.feature_idx), :],
                               atol=tol(dtype, 1e-5, 1e-12))
    # with sum w = 1 the formula is the plain convex combination of the examples
    wc = w / w.sum(-1, keepdims=True)
    np.testing.assert_allclose(fm.blend(db, wc), np.einsum("abk,kvc->abvc", wc, e),
                               atol=tol(dtype, 1e-5, 1e-12))
    np.testing.assert_allclose(jax.jit(fm.blend)(db, w), out, atol=tol(dtype, 1e-6, 1e-14))
    with pytest.raises(ValueError, match="weights"):
        fm.blend(db, w[..., :3])


# ----------------------------------------------------------------------------------------------
# lsq_blend against scipy


# shapes are fixed (K=8, M=12, T=5) so that hypothesis varies values, not compilations
@pytest.mark.slow
@given(seed=st.integers(0, 10_000), noise=st.floats(0.0, 0.3), spread=st.floats(0.0, 1.0))
@settings(max_examples=15)
def test_lsq_box_matches_scipy_bvls(seed, noise, spread, x64):
    k = 8
    db = make_bank(seed, k=k, m=12, dtype=np.float64)
    a, n0 = feature_matrix(db)
    rng = np.random.default_rng(seed + 1)
    w_true = rng.uniform(-spread, 1 + spread, size=(5, k))
    d = w_true @ a.T + noise * rng.normal(size=(5, a.shape[0]))
    res = fm.lsq_blend(db, (d + n0).reshape(5, -1, 3), constraint="box")
    assert np.all(np.asarray(res.status) == fm.Status.ok)
    for i in range(5):
        ref = so.lsq_linear(a, d[i], bounds=(0.0, 1.0), method="bvls", tol=1e-14)
        f_ref = np.sqrt(2 * ref.cost / db.n_features)
        f = float(res.fitness[i])
        assert abs(f - f_ref) <= 1e-6 * max(f_ref, 1e-3)
        # a (3M=36) x (K<=12) random matrix has full column rank: the solution is unique
        np.testing.assert_allclose(res.weights[i], ref.x, atol=1e-6)
        assert np.all(np.asarray(res.weights[i]) >= 0) and np.all(np.asarray(res.weights[i]) <= 1)


@pytest.mark.slow
@given(seed=st.integers(0, 10_000), scale=st.floats(0.01, 2.0))
@settings(max_examples=15)
def test_lsq_nonneg_matches_scipy_nnls(seed, scale, x64):
    db = make_bank(seed, k=8, m=12, dtype=np.float64)
    a, n0 = feature_matrix(db)
    rng = np.random.default_rng(seed + 2)
    d = rng.normal(size=(5, a.shape[0])) * scale
    res = fm.lsq_blend(db, (d + n0).reshape(5, -1, 3), constraint="nonneg")
    for i in range(5):
        x, rnorm = so.nnls(a, d[i])
        f_ref = rnorm / np.sqrt(db.n_features)
        assert abs(float(res.fitness[i]) - f_ref) <= 1e-6 * max(f_ref, 1e-3)
        np.testing.assert_allclose(res.weights[i], x, atol=1e-6)


@pytest.mark.slow
@given(seed=st.integers(0, 10_000), noise=st.floats(0.0, 0.5))
@settings(max_examples=12)
def test_lsq_convex_matches_slsqp(seed, noise, x64):
    k = 8
    db = make_bank(seed, k=k, m=12, dtype=np.float64)
    a, n0 = feature_matrix(db)
    rng = np.random.default_rng(seed + 3)
    # affine weights (sum 1) in [-1, 2], off the simplex: normal weights divided by their sum
    # blew up when the sum came near 0 (seed 293), and the implausible-target gate then
    # rightly refused the frame
    w_true = 2 * rng.dirichlet(np.ones(k), 5) - rng.dirichlet(np.ones(k), 5)
    d = w_true @ a.T + noise * rng.normal(size=(5, a.shape[0]))
    res = fm.lsq_blend(db, (d + n0).reshape(5, -1, 3), constraint="convex")
    w = np.asarray(res.weights)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-12)
    assert w.min() >= 0
    for i in range(5):
        x = convex_ref(a, d[i])
        obj = np.sum((a @ w[i] - d[i]) ** 2)
        obj_ref = np.sum((a @ x - d[i]) ** 2)
        # ours is never worse than SLSQP's (to 1e-6 relative), and they agree
        assert obj <= obj_ref * (1 + 1e-6) + 1e-14
        assert abs(obj - obj_ref) <= 1e-5 * max(obj_ref, 1e-8)
        np.testing.assert_allclose(w[i], x, atol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("constraint", ["box", "convex"])
def test_lsq_screening_and_compacted_fallback_agree(constraint, x64):
    """Screened path (ADMM guess + one exact solve + KKT check) and the exact active-set
    fallback alone (screen_iterations=0), on 150 frames: more than two fallback batches of
    FALLBACK_CHUNK frames, so the compaction loop runs several rounds."""
    from facemocap_jax import _qp

    tt = 30 * T
    assert tt > 2 * _qp.FALLBACK_CHUNK
    db = make_bank(40, k=K, m=M, dtype=np.float64)
    a, n0 = feature_matrix(db)
    rng = np.random.default_rng(41)
    w_true = rng.uniform(-0.5, 1.5, size=(tt, K))
    if constraint == "convex":
        w_true /= w_true.sum(-1, keepdims=True)
    d = w_true @ a.T + 0.2 * rng.normal(size=(tt, a.shape[0]))
    t = (d + n0).reshape(tt, -1, 3)
    # the screened path in slices of T frames (reuses the compilation of the tests above)
    parts = [fm.lsq_blend(db, t[i:i + T], constraint=constraint) for i in range(0, tt, T)]
    screened = fm.LSQResult(*(np.concatenate(x) for x in zip(*parts)))
    exact = fm.lsq_blend(db, t, constraint=constraint, screen_iterations=0)
    for r in (screened, exact):
        assert np.all(np.asarray(r.status) == fm.Status.ok)
        w = np.asarray(r.weights)
        assert w.min() >= 0 and (constraint != "box" or w.max() <= 1)
    it_s, it_e = np.asarray(screened.iterations), np.asarray(exact.iterations)
    assert np.all(it_s >= 1) and np.mean(it_s) < np.mean(it_e)  # screening saves iterations
    np.testing.assert_allclose(screened.weights, exact.weights, atol=1e-8)
    np.testing.assert_allclose(screened.fitness, exact.fitness, rtol=1e-10)
    if constraint == "box":  # and both are the scipy optimum
        for i in range(0, tt, 7):
            ref = so.lsq_linear(a, d[i], bounds=(0.0, 1.0), method="bvls", tol=1e-14)
            np.testing.assert_allclose(screened.weights[i], ref.x, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("shared", [True, False])
def test_free_solve_matches_numpy_on_the_free_block(shared, x64):
    """_qp.free_solve (free variables compacted to the front, chunks of frames padded, loops
    stopped at each chunk's largest free set) equals numpy's solve of H_FF, zero off F; free
    sets from empty to full, 70 frames (two chunks of 64, the second padded)."""
    from facemocap_jax import _qp

    dtype = np.float64 if x64 else np.float32
    rng = np.random.default_rng(7)
    tt, k, m = 70, 9, 2
    x = rng.normal(size=(tt, k, 12))
    h = x @ x.transpose(0, 2, 1) + 0.1 * np.eye(k)
    if shared:
        h = h[0]
    free = rng.random((tt, k)) < rng.random((tt, 1))
    free[0], free[1] = False, True
    rhs = rng.normal(size=(tt, k, m))
    got = np.asarray(_qp.free_solve(jnp.asarray(h, dtype), jnp.asarray(free),
                                    jnp.asarray(rhs, dtype)))
    for i in range(tt):
        hi = h if shared else h[i]
        f = free[i]
        ref = np.zeros((k, m))
        ref[f] = np.linalg.solve(hi[np.ix_(f, f)], rhs[i][f])
        np.testing.assert_allclose(got[i], ref, rtol=0, atol=(1e-10 if x64 else 2e-4)
                                   * max(1.0, np.abs(ref).max()))
    assert np.all(got[0] == 0)


@pytest.mark.slow
@pytest.mark.parametrize("masked", [False, True])
def test_lsq_rank_deficient_real_bank_matches_scipy(data_dir, masked):
    """The paper25 ICT bank is rank-deficient (a zero neutral column and 4 near-null directions
    of the 24 expression columns: its recipes share ICT shapes), the float32 case that broke
    the active set before its KKT test checked stationarity and a'w = 1 at the point itself
    (10% of frames claimed optimal 5x off the optimum, some NaN). Every frame of a 200-frame
    take, with and without two empty marker columns, is as good as scipy's solvers."""
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="paper25")
    a, n0 = feature_matrix(bank)
    ev = np.linalg.eigvalsh(a.T @ a)
    assert ev[0] < 1e-9 * ev[-1] and (ev < 1e-9 * ev[-1]).sum() >= 4  # the premise
    rng = np.random.default_rng(1)
    n = 200
    wc = rng.dirichlet(np.ones(bank.n_examples), size=n)
    wb = rng.uniform(size=(n, bank.n_examples)) * (rng.uniform(size=(n, bank.n_examples)) < 0.3)
    for constraint, w_true in (("convex", wc), ("box", wb), ("nonneg", wb)):
        d = w_true @ a.T + rng.normal(scale=0.03, size=(n, a.shape[0]))
        t = (d + n0).reshape(n, -1, 3).astype(np.float32)
        if masked:
            t[:, :2] = np.nan
        res = fm.lsq_blend(bank, t, constraint=constraint)
        assert (np.asarray(res.status) == 0).all(), constraint
        w = np.asarray(res.weights, np.float64)
        assert np.isfinite(w).all() and w.min() >= 0
        worst = 0.0  # float32 normal equations of a float32 bank: ~1e-3 of the optimum
        for i in range(n):
            m = np.isfinite(t[i].reshape(-1))
            ai, di = a[m], t[i].reshape(-1)[m].astype(np.float64) - n0[m]
            if constraint == "convex":
                x = convex_ref(ai, di)
            elif constraint == "box":
                x = so.lsq_linear(ai, di, bounds=(0, 1), method="bvls").x
            else:
                x = so.nnls(ai, di)[0]
            obj, obj_ref = (float(np.sum((ai @ y - di) ** 2)) for y in (w[i], x))
            worst = max(worst, (obj - obj_ref) / obj_ref)
        assert worst <= 3e-3, (constraint, worst)


@pytest.mark.slow
def test_lsq_affine_matches_kkt(x64):
    db = make_bank(3, k=K, m=M, dtype=np.float64)
    a, n0 = feature_matrix(db)
    rng = np.random.default_rng(4)
    d = rng.normal(size=(T, a.shape[0]))
    res = fm.lsq_blend(db, (d + n0).reshape(T, -1, 3), constraint="none", ridge=0.01)
    k = db.n_examples
    kkt = np.block([[a.T @ a + 0.01 * np.eye(k), np.ones((k, 1))], [np.ones((1, k)), 0.0]])
    # ridge acts on the deviation from uniform weights: |w - 1/K|^2 (= |w|^2 - 1/K on sum w=1)
    for i in range(T):
        sol = np.linalg.solve(kkt, np.concatenate([a.T @ d[i], [1.0]]))
        np.testing.assert_allclose(res.weights[i], sol[:k], atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("constraint", ["none", "convex", "box", "nonneg"])
def test_lsq_recovers_in_span_weights(constraint, dtype):
    db = make_bank(5, k=K, m=M, dtype=dtype, scale=1.0)
    rng = np.random.default_rng(6)
    w = rng.dirichlet(np.full(K, 0.5), size=T)
    if constraint == "none":
        w = w * 2.0 - 0.1  # affine: sum 1, some negative
        w = w / w.sum(-1, keepdims=True)
    t = fm.blend_features(db, w.astype(dtype))
    res = fm.lsq_blend(db, t, constraint=constraint)
    assert res.weights.dtype == dtype and res.fitness.dtype == dtype
    np.testing.assert_allclose(res.weights, w, atol=tol(dtype, 2e-4, 1e-5 * 1e-3))
    assert float(jnp.max(res.fitness)) < tol(dtype, 1e-4, 1e-10)


@pytest.mark.slow
def test_lsq_ill_conditioned_float32_objective():
    """float32 on a badly conditioned bank: weights may differ, the objective stays optimal."""
    rng = np.random.default_rng(7)
    db = make_bank(7, k=K, m=M)
    n, e = np.asarray(db.neutral), np.asarray(db.examples).copy()
    e[1] = e[0] + 1e-3 * (e[1] - e[0])  # two nearly equal examples: cond ~ 1e3-1e4
    db = fm.Databank(n, e, db.faces, db.feature_idx, db.feature_names, db.example_names)
    a, n0 = feature_matrix(db)
    d = rng.normal(size=(T, a.shape[0])) * 0.2 + a @ rng.uniform(0, 1, K) * 0.5
    res = fm.lsq_blend(db, (d + n0).reshape(T, -1, 3).astype(np.float32), constraint="box")
    for i in range(T):
        ref = so.lsq_linear(a, d[i], bounds=(0.0, 1.0), method="bvls", tol=1e-14)
        f_ref = np.sqrt(2 * ref.cost / db.n_features)
        assert rms_fit(db, res.weights[i], d[i] + n0) <= f_ref * (1 + 1e-3) + 1e-5


@pytest.mark.slow
def test_lsq_smoothness_matches_dense_reference(x64):
    db = make_bank(8, k=6, m=8, dtype=np.float64)
    a, n0 = feature_matrix(db)
    rng = np.random.default_rng(9)
    tt, k, s = 12, db.n_examples, 0.7
    d = rng.normal(size=(tt, a.shape[0]))
    res = fm.lsq_blend(db, (d + n0).reshape(tt, -1, 3), constraint="none",
                       temporal_smoothness=s)
    # reference: dense KKT over the whole take, one sum-to-one constraint per frame
    d2 = np.zeros((tt - 2, tt))
    for i in range(tt - 2):
        d2[i, i:i + 3] = (1, -2, 1)
    h = np.kron(np.eye(tt), a.T @ a) + s * np.kron(d2.T @ d2, np.eye(k))
    c = np.kron(np.eye(tt), np.ones((1, k)))
    kkt = np.block([[h, c.T], [c, np.zeros((tt, tt))]])
    rhs = np.concatenate([(d @ a).reshape(-1), np.ones(tt)])
    ref = np.linalg.solve(kkt, rhs)[: tt * k].reshape(tt, k)
    np.testing.assert_allclose(res.weights, ref, atol=1e-8)
    plain = fm.lsq_blend(db, (d + n0).reshape(tt, -1, 3), constraint="none")
    rough = lambda w: np.sum(np.diff(np.asarray(w), 2, axis=0) ** 2)  # noqa: E731
    assert rough(res.weights) < 0.5 * rough(plain.weights)
    with pytest.raises(ValueError, match="temporal_smoothness"):
        fm.lsq_blend(db, (d + n0)[0].reshape(-1, 3), constraint="none", temporal_smoothness=1.0)


@pytest.mark.slow
@pytest.mark.parametrize("constraint", ["box", "convex"])
def test_lsq_smoothness_constrained_matches_slsqp(constraint, x64):
    db = make_bank(30, k=5, m=6, dtype=np.float64)
    a, n0 = feature_matrix(db)
    rng = np.random.default_rng(31)
    tt, k, s = 8, db.n_examples, 0.5
    d = a @ rng.uniform(-0.2, 1.0, size=(k, tt)) + 0.3 * rng.normal(size=(a.shape[0], tt))
    d = d.T
    res = fm.lsq_blend(db, (d + n0).reshape(tt, -1, 3), constraint=constraint,
                       temporal_smoothness=s)
    d2 = np.zeros((tt - 2, tt))
    for i in range(tt - 2):
        d2[i, i:i + 3] = (1, -2, 1)

    def obj(x):
        w = x.reshape(tt, k)
        return np.sum((w @ a.T - d) ** 2) + s * np.sum((d2 @ w) ** 2)

    def jac(x):
        w = x.reshape(tt, k)
        return (2 * (w @ a.T - d) @ a + 2 * s * d2.T @ (d2 @ w)).reshape(-1)

    cons = [] if constraint == "box" else [
        {"type": "eq", "fun": lambda x: x.reshape(tt, k).sum(1) - 1.0}]
    bounds = [(0.0, 1.0) if constraint == "box" else (0.0, None)] * (tt * k)
    ref = so.minimize(obj, np.full(tt * k, 1.0 / k), jac=jac, method="SLSQP", bounds=bounds,
                      constraints=cons, options={"ftol": 1e-15, "maxiter": 3000})
    w = np.asarray(res.weights)
    assert w.min() >= 0 and (constraint != "box" or w.max() <= 1)
    if constraint == "convex":
        np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-9)
    assert abs(obj(w.reshape(-1)) - ref.fun) <= 1e-6 * ref.fun
    np.testing.assert_allclose(w, ref.x.reshape(tt, k), atol=1e-4)
    assert np.all(np.asarray(res.status) == fm.Status.ok)


@pytest.mark.slow
def test_lsq_vmap_equals_loop_and_jit():
    # float32 only: float64 runs are covered by the scipy comparisons and in-span recovery
    dtype = np.float32
    db = make_bank(10, k=K, m=M, dtype=dtype)
    rng = np.random.default_rng(11)
    t = (np.asarray(db.neutral)[np.asarray(db.feature_idx)][None]
         + 0.3 * rng.normal(size=(T, M, 3))).astype(dtype)
    for c in ("none", "convex", "box"):
        full = fm.lsq_blend(db, t, constraint=c)
        for i in range(T):
            one = fm.lsq_blend(db, t[i], constraint=c)
            np.testing.assert_allclose(one.weights, full.weights[i], atol=tol(dtype, 1e-5, 1e-12))
        if c != "convex":
            continue  # one outer-jit check (each is another compilation)
        jitted = jax.jit(lambda d, x, c=c: fm.lsq_blend(d, x, constraint=c))(db, t)
        np.testing.assert_allclose(jitted.weights, full.weights, atol=tol(dtype, 1e-5, 1e-12))


# ----------------------------------------------------------------------------------------------
# NaN targets


@pytest.mark.slow
def test_nan_markers_are_left_out():
    def banks(k, m, seed=12):
        db = make_bank(seed, k=k, m=m)
        rng = np.random.default_rng(13)
        t = fm.blend_features(db, rng.dirichlet(np.ones(k), size=T).astype(np.float32))
        t = np.asarray(t) + 0.05 * rng.normal(size=t.shape).astype(np.float32)
        t_nan = t.copy()
        t_nan[:, 3] = np.nan
        keep = [i for i in range(m) if i != 3]
        sub = fm.Databank(db.neutral, db.examples, db.faces, np.asarray(db.feature_idx)[keep],
                          [db.feature_names[i] for i in keep], db.example_names)
        return db, sub, t[:, keep], t_nan

    db, sub, t_keep, t_nan = banks(K, M)  # the shared shape (the masked compile is reused)
    for c in ("none", "convex"):  # the closed form and the active-set path
        a = fm.lsq_blend(db, t_nan, constraint=c)
        b = fm.lsq_blend(sub, t_keep, constraint=c)
        np.testing.assert_allclose(a.weights, b.weights, atol=2e-5)
        np.testing.assert_allclose(a.fitness, b.fitness, rtol=1e-4)
    # GA: two feature layouts round differently, and a last-bit change of a fitness can flip
    # a tournament; this bank (the original test's) has no near-tie
    db, sub, t_keep, t_nan = banks(12, 10)
    key = jax.random.key(0)
    ga = fm.ga_blend(db, t_nan, key=key)
    gb = fm.ga_blend(sub, t_keep, key=key)
    np.testing.assert_allclose(ga.weights, gb.weights, atol=1e-5)
    np.testing.assert_allclose(ga.fitness, gb.fitness, rtol=1e-4)
    assert np.all(np.isfinite(np.asarray(ga.weights)))


@pytest.mark.slow
def test_too_few_markers_flagged():
    db = make_bank(14, k=K, m=M)
    t = np.array(fm.blend_features(db, np.full((T, K), 1 / K, np.float32)))
    t[1, :M - 2] = np.nan  # 2 markers left < 3
    t[2, :] = np.nan
    for c in ("none", "convex", "box"):
        r = fm.lsq_blend(db, t, constraint=c)
        np.testing.assert_array_equal(r.valid, [True, False, False, True, True])
        ok, few = fm.Status.ok, fm.Status.too_few_markers
        np.testing.assert_array_equal(r.status, [ok, few, few, ok, ok])
        assert np.all(np.asarray(r.weights[1:3]) == 0)
        assert np.isnan(np.asarray(r.fitness[1:3])).all()
        assert np.isfinite(np.asarray(r.fitness)[[0, 3, 4]]).all()
    g = fm.ga_blend(db, t, key=jax.random.key(0))
    np.testing.assert_array_equal(g.valid, [True, False, False, True, True])
    assert np.all(np.asarray(g.weights[1:3]) == 0) and np.isnan(np.asarray(g.fitness[1:3])).all()
    assert np.isnan(np.asarray(g.history[1:3])).all()
    assert np.isfinite(np.asarray(g.history[0])).all()
    r = fm.lsq_blend(db, t, min_markers=2)
    assert bool(r.valid[1])


# ----------------------------------------------------------------------------------------------
# ga_blend


@pytest.mark.slow
def test_ga_paper_mode_basic(dtype):
    db = make_bank(15, k=25, m=32, dtype=dtype)
    rng = np.random.default_rng(16)
    w = rng.dirichlet(np.ones(25), size=200).astype(dtype)
    t = fm.blend_features(db, w)
    key = jax.random.key(0)
    g = fm.ga_blend(db, t, key=key)
    assert g.weights.shape == (200, 25) and g.history.shape == (200, 70)
    assert g.weights.dtype == dtype
    wg = np.asarray(g.weights, np.float64)
    # individuals stay convex combinations
    np.testing.assert_allclose(wg.sum(-1), 1.0, atol=tol(dtype, 1e-5, 1e-12))
    assert wg.min() >= 0
    # history: best so far, non-increasing, ends at the returned fitness
    h = np.asarray(g.history)
    assert np.all(np.diff(h, axis=1) <= 1e-6)
    np.testing.assert_allclose(h[:, -1], g.fitness, rtol=1e-5)
    # returned fitness is the fitness of the returned weights
    np.testing.assert_allclose(fm.blend_fitness(db, g.weights, t), g.fitness, rtol=1e-4)
    # within a stated factor of the convex least-squares optimum, never better than it
    lsq = fm.lsq_blend(db, t, constraint="convex")
    ratio = np.asarray(g.fitness) / np.maximum(np.asarray(lsq.fitness), 1e-12)
    # targets are exact convex blends (LSQ fitness ~ 0), so compare with the neutral's error
    start = np.asarray(fm.blend_fitness(db, np.eye(25, dtype=dtype)[np.zeros(200, int)], t))
    assert np.all(np.asarray(g.fitness) <= start + 1e-6)
    assert np.all(ratio >= 1 - 1e-3) or float(jnp.max(lsq.fitness)) < 1e-3


@pytest.mark.slow
def test_ga_vs_lsq_factor():
    """Noisy convex targets: GA (paper / parallel) against the exact convex optimum."""
    db = make_bank(17, k=25, m=32)
    rng = np.random.default_rng(18)
    w = rng.dirichlet(np.ones(25), size=200).astype(np.float32)
    t = np.asarray(fm.blend_features(db, w)) + 0.05 * rng.normal(size=(200, 32, 3)).astype(
        np.float32)
    opt = np.asarray(fm.lsq_blend(db, t, constraint="convex").fitness)
    key = jax.random.key(0)
    paper = np.asarray(fm.ga_blend(db, t, key=key).fitness)
    par = np.asarray(fm.ga_blend(db, t, key=key, offspring_per_generation=8).fitness)
    strong = np.asarray(fm.ga_blend(db, t, key=key, offspring_per_generation=4, generations=500,
                                    mutation_scale=0.01).fitness)
    for f in (paper, par, strong):
        assert np.all(f >= opt * (1 - 1e-4))  # nothing beats the exact convex optimum
    r_paper, r_par, r_strong = (np.median(f / opt) for f in (paper, par, strong))
    # measured (median GA / optimum): paper 2.30, parallel x8 1.80, x4 + mutation 0.01 with
    # 500 generations 1.03; the best single example is 5.8 (random bank, K=25, M=32)
    assert r_paper < 2.6
    assert r_par < 2.0 and r_par < r_paper
    assert r_strong < 1.1


@pytest.mark.slow
def test_ga_reproduces_an_example_and_keys():
    db = make_bank(19, k=K, m=M)
    t = db.examples[5][db.feature_idx]
    g = fm.ga_blend(db, t, key=jax.random.key(0))
    assert float(g.fitness) < 1e-6
    np.testing.assert_allclose(g.weights, np.eye(K)[5], atol=1e-6)
    rng = np.random.default_rng(20)
    tt = fm.blend_features(db, rng.dirichlet(np.ones(K), size=T).astype(np.float32))
    a = fm.ga_blend(db, tt, key=jax.random.key(0))
    b = fm.ga_blend(db, tt, key=jax.random.key(0))
    c = fm.ga_blend(db, tt, key=jax.random.key(1))
    np.testing.assert_array_equal(a.weights, b.weights)
    assert not np.allclose(a.weights, c.weights)


BOX_MUTATION = {"constraint": "box", "mutation_scale": 0.05, "offspring_per_generation": 3,
                "generations": 300}


@pytest.mark.slow
def test_ga_vmap_equals_loop_and_jit():
    db = make_bank(21, k=K, m=M)
    rng = np.random.default_rng(22)
    t = fm.blend_features(db, rng.dirichlet(np.ones(K), size=T).astype(np.float32))
    key = jax.random.key(0)
    for kw in ({}, BOX_MUTATION):  # BOX_MUTATION also runs 3 parallel tournaments
        full = fm.ga_blend(db, t, key=key, **kw)
        for i in range(T):  # frame i of a take draws from fold_in(key, i)
            one = fm.ga_blend(db, t[i], key=jax.random.fold_in(key, i), **kw)
            np.testing.assert_allclose(one.weights, full.weights[i], atol=1e-6)
            np.testing.assert_allclose(one.history, full.history[i], rtol=1e-5)
        if kw:
            continue
        jitted = jax.jit(lambda d, x, k, kw=kw: fm.ga_blend(d, x, key=k, **kw))(db, t, key)
        # inlined into an outer jit XLA may fuse differently: a last-bit change of a fitness
        # can flip a tournament, so compare the outcome, not the trajectory
        np.testing.assert_allclose(jitted.fitness, full.fitness, rtol=1e-2, atol=1e-6)


@pytest.mark.slow
def test_ga_box_mutation_and_seeds():
    db = make_bank(23, k=K, m=M)
    rng = np.random.default_rng(24)
    w = rng.uniform(0, 1, size=(T, K)).astype(np.float32)
    t = fm.blend_features(db, w)
    key = jax.random.key(0)
    g = fm.ga_blend(db, t, key=key, **BOX_MUTATION)
    wg = np.asarray(g.weights)
    assert wg.min() >= 0 and wg.max() <= 1
    plain = fm.ga_blend(db, t, key=key, constraint="box")
    assert np.median(np.asarray(g.fitness)) < 0.7 * np.median(np.asarray(plain.fitness))
    # seeding the population with the least-squares solution: the GA cannot do worse than it
    lsq = fm.lsq_blend(db, t, constraint="box")
    s = fm.ga_blend(db, t, key=key, constraint="box", extra_individuals=lsq.weights[:, None])
    assert np.all(np.asarray(s.fitness) <= np.asarray(lsq.fitness) * (1 + 1e-5) + 1e-7)


@pytest.mark.slow
def test_ga_compiles_once():
    db = make_bank(25, k=K, m=M)
    rng = np.random.default_rng(26)
    t = fm.blend_features(db, rng.dirichlet(np.ones(8), size=4).astype(np.float32))
    from facemocap_jax import blending

    before = blending._ga_impl._cache_size()
    fm.ga_blend(db, t, key=jax.random.key(3), generations=17)
    fm.ga_blend(db, t + 0.01, key=jax.random.key(4), generations=17)
    assert blending._ga_impl._cache_size() == before + 1


# ----------------------------------------------------------------------------------------------
# bad input


@pytest.mark.slow
def test_bad_inputs():
    db = make_bank(27, k=K, m=M)
    t = np.zeros((M, 3), np.float32)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=f"M = {M}"):
        fm.lsq_blend(db, np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match=f"M = {M}"):
        fm.ga_blend(db, np.zeros((2, 6, 3), np.float32), key=key)
    with pytest.raises(ValueError, match="constraint"):
        fm.lsq_blend(db, t, constraint="simplex")
    with pytest.raises(ValueError, match="weights must not contain NaN"):  # never a silent NaN
        fm.blend_fitness(db, np.full((K,), np.nan, np.float32), t)
    empty = np.zeros((0, K), np.float32)  # a take of 0 frames blends to 0 faces
    assert fm.blend(db, empty).shape == (0, 60, 3)
    assert fm.blend_features(db, empty).shape == (0, M, 3)
    with pytest.raises(ValueError, match="constraint"):
        fm.ga_blend(db, t, key=key, constraint="none")
    with pytest.raises(ValueError, match="tournament_size"):
        fm.ga_blend(db, t, key=key, tournament_size=2)
    with pytest.raises(ValueError, match="offspring_per_generation"):
        fm.ga_blend(db, t, key=key, offspring_per_generation=3)
    with pytest.raises(ValueError, match="generations"):
        fm.ga_blend(db, t, key=key, generations=0)
    with pytest.raises(ValueError, match="ridge"):
        fm.lsq_blend(db, t, ridge=-1.0)
    with pytest.raises(ValueError, match="screen_iterations"):
        fm.lsq_blend(db, t, screen_iterations=-1)
    with pytest.raises(ValueError, match="databank"):
        fm.lsq_blend("bank", t)
    with pytest.raises(ValueError, match="targets"):
        fm.lsq_blend(db, np.full((M, 3), np.inf, np.float32))
    with pytest.raises(TypeError):
        fm.ga_blend(db, t)  # key is required and keyword-only
    t0 = np.asarray(t).copy()
    fm.lsq_blend(db, t0)
    np.testing.assert_array_equal(t0, t)  # inputs are not modified


# ----------------------------------------------------------------------------------------------
# builders


def test_databank_from_meshes(tmp_path):
    db = make_bank(28, k=3, v=20, m=4, dtype=np.float64)
    faces = np.array([[i, i + 1, i + 2] for i in range(18)])
    trimesh.Trimesh(np.asarray(db.neutral), faces, process=False).export(tmp_path / "neutral.obj")
    for i in range(3):
        trimesh.Trimesh(np.asarray(db.examples[i]), faces, process=False).export(
            tmp_path / f"expr{i}.obj")
    bank = fm.databank_from_meshes(tmp_path, feature_idx=[0, 5, 9])
    assert bank.example_names == ("neutral", "expr0", "expr1", "expr2")
    np.testing.assert_allclose(bank.examples[1], db.examples[0], atol=1e-6)
    np.testing.assert_allclose(bank.neutral, db.neutral, atol=1e-6)
    np.testing.assert_array_equal(bank.faces, faces)
    bank2 = fm.databank_from_meshes(sorted(tmp_path.glob("expr*.obj")),
                                    neutral=tmp_path / "neutral.obj", feature_idx=[1],
                                    include_neutral=False)
    assert bank2.n_examples == 3
    trimesh.Trimesh(np.asarray(db.examples[0])[:19], faces[:17], process=False).export(
        tmp_path / "zbad.obj")
    with pytest.raises(ValueError, match="zbad.obj"):
        fm.databank_from_meshes(tmp_path, feature_idx=[0])
    with pytest.raises(ValueError, match="neutral"):
        fm.databank_from_meshes(sorted(tmp_path.glob("expr*.obj")), feature_idx=[0])


@pytest.mark.slow
def test_databank_from_synthetic():
    from facemocap_jax import datasets

    face = datasets.synthetic_face()
    bank = fm.databank_from_synthetic(face)
    assert bank.n_examples == len(face.expression_names) + 1
    assert bank.example_names[0] == "neutral" and bank.feature_names == fm.mpeg4.DEFAULT_MARKERS
    np.testing.assert_allclose(bank.examples[3], face.expressions[2], atol=1e-6)
    np.testing.assert_array_equal(bank.feature_idx,
                                  [face.feature_vertices[n] for n in fm.mpeg4.DEFAULT_MARKERS])
    # a synthetic convex take is recovered by convex least squares on this bank
    rng = np.random.default_rng(29)
    w = rng.dirichlet(np.ones(bank.n_examples), size=5).astype(np.float32)
    res = fm.lsq_blend(bank, fm.blend_features(bank, w), constraint="convex")
    np.testing.assert_allclose(fm.blend(bank, res.weights), fm.blend(bank, w), atol=1e-3)


def test_databank_from_ict(data_dir):
    path = data_dir / "ict" / "ict_facekit_face.npz"
    z = np.load(path)
    b25 = fm.databank_from_ict(path, bank="paper25")
    b53 = fm.databank_from_ict(path, bank="shapes53", identity_coeffs=[1.0, -0.5])
    assert b25.n_examples == 25 and b53.n_examples == 53
    assert b25.n_vertices == 9409 and b25.faces.shape == (18460, 3)
    assert b25.feature_names == fm.mpeg4.DEFAULT_MARKERS
    names = list(z["expression_names"])
    smile = (z["neutral"][:9409] + 0.8 * z["expression_deltas"][names.index("mouthSmile_L"), :9409]
             + 0.8 * z["expression_deltas"][names.index("mouthSmile_R"), :9409]
             + 0.5 * z["expression_deltas"][names.index("cheekSquint_L"), :9409]
             + 0.5 * z["expression_deltas"][names.index("cheekSquint_R"), :9409])
    np.testing.assert_allclose(b25.examples[b25.example_names.index("smile")], smile, atol=1e-5)
    ident = z["neutral"][:9409] + z["identity_deltas"][0, :9409] - 0.5 * z["identity_deltas"][
        1, :9409]
    np.testing.assert_allclose(b53.neutral, ident, atol=1e-5)
    np.testing.assert_allclose(b53.examples[names.index("jawOpen")],
                               ident + z["expression_deltas"][names.index("jawOpen"), :9409],
                               atol=1e-5)
    full = fm.databank_from_ict(path, bank="shapes53", region="full")
    assert full.n_vertices == 11248
    model = fm.datasets.load_ict(path)
    again = fm.databank_from_ict(model, bank="paper25")
    np.testing.assert_allclose(fm.databank_from_ict(data_dir, bank="paper25").examples,
                               b25.examples, atol=1e-6)
    np.testing.assert_allclose(again.examples, b25.examples, atol=1e-6)
    np.testing.assert_array_equal(again.faces, b25.faces)
    assert fm.databank_from_ict(model, bank="shapes53", region="full").faces.shape[0] == \
        full.faces.shape[0]
    with pytest.raises(ValueError, match="bank"):
        fm.databank_from_ict(path, bank="paper11")


# ----------------------------------------------------------------------------------------------
# real-driven ground truth (small version of benchmarks/accuracy_blending.py)


@pytest.mark.slow
def test_accuracy_real_facecap(data_dir):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import accuracy_blending as ab

    b25, b53, dense, markers = ab.ground_truth(data_dir, frames=None)
    sel = np.arange(0, dense.shape[0], 6)  # 40 frames spread over the take
    dense, markers = dense[sel], markers[sel]

    def dense_rms_mm(db, w):
        return float(np.sqrt(((np.asarray(fm.blend(db, w)) - dense) ** 2).sum(-1).mean()) * 10)

    key = jax.random.key(0)
    got = {
        "ga25": dense_rms_mm(b25, fm.ga_blend(b25, markers, key=key).weights),
        "convex25": dense_rms_mm(b25, fm.lsq_blend(b25, markers, constraint="convex").weights),
        "none25": dense_rms_mm(b25, fm.lsq_blend(b25, markers, constraint="none").weights),
        "box53": dense_rms_mm(b53, fm.lsq_blend(b53, markers, constraint="box").weights),
    }
    # measured on all 235 frames: GA paper 3.29, lsq convex 3.15, lsq none 1.72, box-53 0.001 mm
    assert got["box53"] < 0.05  # ground truth is in the span of the 53 shapes
    assert got["none25"] < 2.5
    assert got["convex25"] < 4.0
    assert got["convex25"] <= got["ga25"] * 1.001 + 1e-3  # the exact convex optimum is better
    assert got["ga25"] < 4.5
