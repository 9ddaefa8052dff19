"""The bounded least-squares solvers behind ``lsq_blend`` (private).

Per frame: ``min 0.5 w'Hw - g'w`` subject to ``lo <= w <= hi`` (and ``a'w = 1``), with the
Hessian ``H`` (K, K) shared by every frame or one per frame (T, K, K):

* :func:`bounded_lsq`: Jacobi scaling, a warm start and :func:`bounded_qp` for the ``"convex"``,
  ``"box"`` and ``"nonneg"`` constraints;
* :func:`bounded_qp`: ADMM screening of all frames at once, one exact solve per frame on the
  guessed free set checked against the KKT conditions, a few primal-dual active-set guesses
  for the frames that fail, and the primal active-set method (:func:`active_set_fast` then
  :func:`active_set`) for the frames that still fail;
* :func:`smooth_admm`: the same constraints with a temporal second-difference penalty, by ADMM
  on the joint system of the take (:func:`temporal_system`).

One of each shared piece: :func:`kkt_step` (the Newton step on a free set, with or without the
sum constraint), :func:`free_solve` (the free block's solve, compacted to the free variables), :func:`kkt_violation` (the optimality test of a point), :func:`project`
(simplex / box / non-negative orthant), :func:`second_difference`.

No LAPACK on the per-frame path: the small (K <= ~100) factorisations are :func:`cholesky` and
:func:`cho_solve`, written in plain XLA ops. Batched over frames, ``jax.scipy.linalg``'s
Cholesky lowers to jaxlib's LAPACK kernel, which splits the batch over XLA's intra-op thread
pool from inside a pool thread (``ParallelBatchMap``); in jaxlib 0.10.2 two such calls can
deadlock the pool (the process hangs at 0% CPU). Only the joint smoothness system, one large
unbatched matrix, is factorised by LAPACK (an unbatched call runs inline).

Banks are often rank-deficient (the neutral column of a whole-face bank is zero; recipes that
share shapes are linearly dependent), so the free blocks are regularised by ``30 eps`` and every
optimality claim is tested at the point itself (:func:`kkt_violation`), never inferred from a
Newton system solved on a nearly singular block.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

__all__: list[str] = []

#: Multiplier tolerance (in eps) of the screening acceptance and of the fast phase; the exact
#: phase confirms at 100 eps. A tighter target than the confirmation makes the fast phase
#: release bounds whose multipliers are small but above the rounding level.
_TIGHT = 10
#: Frames per batch of the exact active-set fallback in ``bounded_qp`` (compacted).
FALLBACK_CHUNK = 64
#: Frames per chunk of the batched free-set solves (:func:`free_solve`): the chunk's factors
#: stay in cache and its loops stop at the chunk's largest free set.
FREE_CHUNK = 64
#: ADMM penalty of the screening phase, relative to the unit diagonal of the scaled Hessian.
_SCREEN_RHO = {False: 0.1, True: 3.0}
#: Rounds of primal-dual active-set guesses (:func:`_pdas_sets`) after the screened guess, for
#: the frames whose exact free-set solution is not optimal, before the active-set fallback; by
#: sum constraint (False: box / nonneg, True: convex). Measured side by side: the rounds take
#: convex K=53 from ~200 to ~97 CPU ms per 1,000 frames (20-50% of its frames fail the screened
#: guess), box K=25 not at all (3% fail), box K=53 from ~78 to ~56 ms, and add ~1 s to a cold
#: ``facemocap reconstruct`` (the compile of the box program the default solver runs: 10.6 against
#: 9.6 s), so the box solves go straight to the fallback.
_PDAS_ROUNDS = {False: 0, True: 3}
#: Ridge (in eps) on the unit diagonal of the Jacobi-scaled Hessian: the free blocks of a
#: rank-deficient bank stay positive definite in floating point.
_RIDGE_EPS = 30


# ----------------------------------------------------------------------------------------------
# linear algebra in plain XLA ops


def _cholesky1(a, n=None):
    """Upper Cholesky factor ``u`` (``u' u = a``) of one SPD (K, K) matrix by a left-looking
    (Crout) column loop over its leading ``n`` columns (all K by default).

    Plain XLA ops (a ``lax.fori_loop`` over the columns), never jaxlib's LAPACK kernel:
    batched over frames, ``jax.scipy.linalg.cho_factor`` splits the batch over XLA's intra-op
    thread pool from inside a pool thread (module docstring). Column ``j`` of ``L = u'`` is
    ``a[:, j] - L L[j, :]'`` from the finished columns, kept as row ``j`` of ``u`` so each step
    reads the factor once and writes one row; the right-looking form rewrote the whole (K, K)
    trailing matrix twice per column (measured batched over 1,000 frames: K=53 211 -> 52 ms,
    K=25 19.5 -> 7.0 ms, with a smaller error against LAPACK). With ``n < K`` (traced is fine)
    the trailing block of ``a`` must be the identity, uncoupled from the leading one (a free
    block compacted to the front, :func:`free_solve`): its rows of ``u`` are the identity and
    the loop stops at ``n``. Where the matrix is not positive definite in floating point the
    factor is NaN from the failing column on (callers test it).
    """
    k = a.shape[-1]
    idx = jnp.arange(k)
    zero = jnp.zeros((), a.dtype)
    n = k if n is None else n

    def column(j, u):  # row i of u holds column i of L (zero for the columns not done)
        v = a[j] - u[:, j] @ u  # a[:, j] - L @ L[j, :] (a symmetric)
        d = jnp.sqrt(v[j])
        row = jnp.where(idx > j, v / d, jnp.where(idx == j, d, zero))
        return jax.lax.dynamic_update_index_in_dim(u, row, j, 0)

    u = jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))
    return u + jnp.where((idx >= n)[:, None] & (idx[:, None] == idx[None, :]),
                         jnp.ones((), a.dtype), zero)


def _cho_solve1(u, b, n=None):
    """Solve ``u' u x = b`` (b (K, m)) by forward and back substitution in plain ops; with
    ``n`` (the factor of :func:`_cholesky1` with ``n``) only the leading ``n`` rows, ``b`` zero
    beyond them."""
    n = u.shape[-1] if n is None else n

    def forward(i, y):
        return y.at[i].set((b[i] - u[:, i] @ y) / u[i, i])

    y = jax.lax.fori_loop(0, n, forward, jnp.zeros_like(b))

    def backward(r, x):
        i = n - 1 - r
        return x.at[i].set((y[i] - u[i] @ x) / u[i, i])

    return jax.lax.fori_loop(0, n, backward, jnp.zeros_like(b))


#: (..., K, K) -> (..., K, K) and ((..., K, K), (..., K, m)) -> (..., K, m), any batch axes.
cholesky = jnp.vectorize(_cholesky1, signature="(k,k)->(k,k)")
cho_solve = jnp.vectorize(_cho_solve1, signature="(k,k),(k,m)->(k,m)")


def _free_solve1(h, free, rhs, n):
    """``x_F = H_FF^-1 rhs_F`` and ``x = 0`` off the free set F, for one frame (rhs (K, m)).

    The free variables are moved to the front (a stable permutation), the rest of the matrix
    set to the identity, so the factorisation and both substitutions stop after ``n >= |F|``
    columns (a bound shared by a batch of frames, or this frame's ``|F|``): the free sets of
    bounded blends are small (convex K=53: 5 of 53 variables on average, 20 at most, on the
    benchmark's noisy ICT frames). A free block that is not positive definite in floating
    point gives NaN (callers test it).
    """
    k = h.shape[-1]
    zero = jnp.zeros((), h.dtype)
    perm = jnp.argsort(~free, stable=True)  # free variables first, in their order
    fp = free[perm]
    hp = jnp.where(fp[:, None] & fp[None, :], h[perm][:, perm], jnp.eye(k, dtype=h.dtype))
    u = _cholesky1(hp, n)
    xp = _cho_solve1(u, jnp.where(fp[:, None], rhs[perm], zero), n)
    return jnp.zeros_like(xp).at[perm].set(xp)


def free_solve(h, free, rhs, chunk: int = FREE_CHUNK):
    """:func:`_free_solve1` for every frame: h (K, K) shared or (T, K, K), free (T, K),
    rhs (T, K, m) -> (T, K, m).

    The frames run in a ``lax.map`` over chunks of ``chunk`` frames (padded with frames that
    have no free variable), each chunk's loops as long as its largest free set: a chunk's
    factors stay in cache (measured on the benchmark's 1,000 screened frames, CPU time: box
    K=53 70 -> 34 ms, convex K=53 69 -> 16 ms, K=25 10 -> 5 ms, against one batched
    factorisation of the full (K, K) free blocks).
    """
    tt, k = free.shape
    c = min(chunk, tt)
    nc = -(-tt // c)
    pad = nc * c - tt
    shared = h.ndim == 2

    def padded(x, fill):
        x = jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)]) if pad else x
        return x.reshape((nc, c) + x.shape[1:])

    def one_chunk(hh, ff, rr):  # hh (K, K) shared or (c, K, K)
        n = ff.sum(axis=1).max()
        return jax.vmap(_free_solve1, in_axes=(None if shared else 0, 0, 0, None))(hh, ff, rr,
                                                                                   n)

    ff, rr = padded(free, False), padded(rhs, 0)
    if shared:  # the Hessian a constant of the loop
        out = jax.lax.map(lambda x: one_chunk(h, *x), (ff, rr))
    else:
        out = jax.lax.map(lambda x: one_chunk(*x), (padded(h, 0), ff, rr))
    return out.reshape((nc * c,) + rhs.shape[1:])[:tt]


def mv(m, x):
    """Rows of x (T, K) times the symmetric m: (K, K) shared (one GEMM) or (T, K, K) per frame;
    one frame's x (K,) times m (K, K)."""
    if m.ndim == 2:
        return x @ m
    return jnp.einsum("tkl,tl->tk", m, x)


def kkt_step(solve, free, rhs, a, r0, use_eq):
    """The Newton step ``p`` on the free set (zero elsewhere) and its multiplier, for one frame
    (rhs (K,)) or a batch (rhs (..., K), r0 (...)).

    Solves ``H_FF p_F = rhs_F`` and, with ``use_eq``, also ``a_F' p_F = r0`` (``nu`` the
    multiplier of the sum constraint: ``p = H^-1 (rhs - nu a)``). ``solve(x)`` applies the free
    block's inverse to the columns of ``x`` (..., K, m): a Cholesky solve, :func:`free_solve`
    or an updated inverse.
    """
    zero, one = jnp.zeros((), rhs.dtype), jnp.ones((), rhs.dtype)
    rhs = jnp.where(free, rhs, zero)
    if use_eq:
        af = jnp.where(free, a, zero)
        x = solve(jnp.stack([rhs, af], axis=-1))
        den = (af * x[..., 1]).sum(-1)
        ok = den > zero
        nu = jnp.where(ok, ((af * x[..., 0]).sum(-1) - r0) / jnp.where(ok, den, one), zero)
        p = x[..., 0] - nu[..., None] * x[..., 1]
    else:
        p = solve(rhs[..., None])[..., 0]
        nu = jnp.zeros(rhs.shape[:-1], rhs.dtype)
    return jnp.where(free, p, zero), nu


# ----------------------------------------------------------------------------------------------
# constraint sets and the temporal operator


def project_simplex(v, iterations: int = 40):
    """Euclidean projection of rows of v (..., K) onto the probability simplex.

    ``max(v - theta, 0)`` with ``theta`` found by bisection on ``sum = 1`` (no sort op), then
    made exact on the support found: ``theta = (sum_{v > theta} v - 1) / |support|``.
    """
    one = jnp.ones((), v.dtype)
    lo = jnp.min(v, axis=-1, keepdims=True) - one
    hi = jnp.max(v, axis=-1, keepdims=True)

    def body(_, lh):
        lo, hi = lh
        mid = 0.5 * (lo + hi)
        s = jnp.maximum(v - mid, jnp.zeros((), v.dtype)).sum(-1, keepdims=True)
        big = s > one
        return jnp.where(big, mid, lo), jnp.where(big, hi, mid)

    lo, hi = jax.lax.fori_loop(0, iterations, body, (lo, hi))
    sup = v > lo
    cnt = jnp.maximum(sup.sum(-1, keepdims=True), 1).astype(v.dtype)
    theta = (jnp.where(sup, v, jnp.zeros((), v.dtype)).sum(-1, keepdims=True) - one) / cnt
    return jnp.maximum(v - theta, jnp.zeros((), v.dtype))


def project(w, constraint: str):
    """Projection of rows of w onto ``"convex"`` (simplex), ``"box"`` ([0, 1]^K) or
    ``"nonneg"`` (w >= 0)."""
    zero = jnp.zeros((), w.dtype)
    if constraint == "convex":
        return project_simplex(w)
    if constraint == "box":
        return jnp.clip(w, zero, jnp.ones((), w.dtype))
    return jnp.maximum(w, zero)


def second_difference(t: int, dtype):
    """(T-2, T) second-difference matrix."""
    d = np.zeros((max(t - 2, 0), t))
    for i in range(t - 2):
        d[i, i:i + 3] = (1.0, -2.0, 1.0)
    return jnp.asarray(d, dtype)


def temporal_system(h, smoothness, shift=0.0):
    """The (T K, T K) matrix of the whole take's weights with a temporal penalty:
    ``blockdiag(H_t) + smoothness D'D (x) I_K + shift I`` (D: :func:`second_difference`)."""
    tt, k = h.shape[0], h.shape[-1]
    dtype = h.dtype
    dd = second_difference(tt, dtype)
    eye_t, eye_k = jnp.eye(tt, dtype=dtype), jnp.eye(k, dtype=dtype)
    big = (jnp.einsum("tkl,ts->tksl", h, eye_t)
           + jnp.einsum("ts,kl->tksl", smoothness * (dd.T @ dd) + shift * eye_t, eye_k))
    return big.reshape(tt * k, tt * k)


# ----------------------------------------------------------------------------------------------
# the KKT test and one active-set move


def _multiplier(grad, free, a, use_eq):
    """Least-squares multiplier of ``a'v = 1`` from the free gradient: ``grad_F + nu a_F ~ 0``.

    Computed from the gradient at the point itself (not from the Newton system), so the KKT
    test below does not trust a step solved on a nearly singular free block.
    """
    zero = jnp.zeros((), grad.dtype)
    if not use_eq:
        return jnp.zeros(grad.shape[:-1], grad.dtype)
    af = jnp.where(free, a, zero)
    den = (af * af).sum(-1)
    num = -(af * grad).sum(-1)
    return jnp.where(den > zero, num / jnp.where(den > zero, den, 1), zero)


def kkt_violation(h, habs, v, g, a, free, atlo, athi, use_eq, factor):
    """KKT test of a feasible point: (largest bound-multiplier violation per frame, index, free
    block stationary). Multipliers and the stationarity residual are computed from
    ``H v - g`` at ``v`` (to ``factor`` eps of the terms summed), with the equality multiplier
    from :func:`_multiplier`; with ``use_eq`` "stationary" also needs ``a'v = 1`` to the same
    tolerance. ``h`` (K, K) or (T, K, K), v (..., K)."""
    inf = jnp.full((), jnp.inf, v.dtype)
    gr = mv(h, v) - g
    nu = _multiplier(gr, free, a, use_eq)
    nua = nu[..., None] * a
    grn = gr + nua
    tol = _kkt_tol(habs, v, g, nua, factor)
    viol = jnp.where(atlo, -grn - tol, jnp.where(athi, grn - tol, -inf))
    stationary = jnp.all(jnp.where(free, jnp.abs(grn) <= tol, True), axis=-1)
    if use_eq:  # primal feasibility of a'v = 1 (the bounds hold by construction)
        av = (a * v).sum(-1)
        eps = jnp.finfo(v.dtype).eps
        stationary = stationary & (jnp.abs(av - 1) <= factor * eps * ((jnp.abs(a * v)).sum(-1)
                                                                      + 1))
    r = jnp.argmax(viol, axis=-1)
    return jnp.max(viol, axis=-1), r, stationary


def _step_and_release(w, p, free, lo, hi, atlo, athi, h, habs, g, a, use_eq, factor):
    """One primal active-set move shared by both phases.

    Takes the largest feasible step along ``p`` (the free block's Newton direction); if a bound
    blocks it, that variable j goes onto the bound. Otherwise the new point is tested against
    the KKT conditions (:func:`kkt_violation` at ``factor`` eps): if the free block is not yet
    stationary (the step was solved on a nearly singular block) the next iteration refines it
    by another Newton step; if it is, the active bound whose multiplier most violates the sign
    condition is released (variable r). Returns ``(w_new, atlo_new, athi_new, j, r, blocked,
    optimal, release)``.
    """
    dtype = w.dtype
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    inf = jnp.full((), jnp.inf, dtype)
    idx = jnp.arange(w.shape[0])
    neg = free & (p < zero)
    pos = free & (p > zero)
    alo = jnp.where(neg, (lo - w) / jnp.where(neg, p, -one), inf)
    ahi = jnp.where(pos, (hi - w) / jnp.where(pos, p, one), inf)
    amin = jnp.minimum(alo, ahi)
    j = jnp.argmin(amin)
    alpha = jnp.clip(amin[j], zero, one)
    blocked = amin[j] < one
    w_new = w + alpha * p
    # blocked: put variable j on its bound
    to_lo = blocked & (alo[j] <= ahi[j])
    to_hi = blocked & ~(alo[j] <= ahi[j])
    onej = idx == j
    w_new = jnp.where(onej & to_lo, lo, jnp.where(onej & to_hi, hi, w_new))
    w_new = jnp.clip(w_new, lo, hi)
    atlo_n = atlo | (onej & to_lo)
    athi_n = athi | (onej & to_hi)
    # at the new point: multipliers of the active bounds (> 0 violation means release) and the
    # stationarity of the free block
    viol, r, stationary = kkt_violation(h, habs, w_new, g, a, ~(atlo_n | athi_n), atlo_n,
                                         athi_n, use_eq, factor)
    opt = (viol <= zero) & stationary
    release = (~blocked) & stationary & ~opt
    onr = idx == r
    atlo_n = jnp.where(release & onr, False, atlo_n)
    athi_n = jnp.where(release & onr, False, athi_n)
    return w_new, atlo_n, athi_n, j, r, blocked, opt, release


def _kkt_tol(habs, w, g, nua, factor=100):
    """Per-variable tolerance of a bound multiplier: ``factor`` eps times the smaller of the frame's
    scale and the magnitude of the terms summed into the gradient ``H w - g + nu a`` (its
    rounding error scale)."""
    eps = jnp.finfo(w.dtype).eps
    one = jnp.ones((), w.dtype)
    # the frame's scale: max |g| + max diag(H) + 1 (the test of the first implementation)
    scale = (jnp.max(jnp.abs(g), axis=-1)
             + jnp.max(jnp.diagonal(habs, axis1=-2, axis2=-1), axis=-1) + one)[..., None]
    terms = mv(habs, jnp.abs(w)) + jnp.abs(g) + jnp.abs(nua)
    return factor * eps * jnp.minimum(terms, scale) + jnp.finfo(w.dtype).tiny


# ----------------------------------------------------------------------------------------------
# the active-set method (one frame; vmapped)


def active_set(h, g, lo, hi, a, use_eq, w0, atlo0, athi0, max_iter):
    """Primal active-set QP for one frame: min 0.5 w'Hw - g'w, lo <= w <= hi, (a'w = 1).

    Starts from a feasible ``w0`` with the bounds in ``atlo0`` / ``athi0`` active; each
    iteration factorises the free block (:func:`_free_solve1`), takes the
    :func:`kkt_step` or the step to the first blocking bound (which becomes active), refines a
    free block that is not yet stationary, and at a stationary point releases the bound with the
    most negative multiplier (Lawson-Hanson style). Returns w, iterations, converged, atlo,
    athi; a factorisation that breaks down (not positive definite in floating point) stops the
    frame unconverged.
    """
    habs = jnp.abs(h)
    zero, one = jnp.zeros((), h.dtype), jnp.ones((), h.dtype)

    def cond(state):
        _, _, _, it, done = state
        return (~done) & (it < max_iter)

    def body(state):
        w, atlo, athi, it, _ = state
        free = ~(atlo | athi)
        r0 = one - a @ w  # the step also restores a'(w + p) = 1 where rounding moved w off it
        p, _ = kkt_step(lambda x: _free_solve1(h, free, x, free.sum()), free, g - h @ w, a, r0,
                        use_eq)
        bad = ~jnp.isfinite(p).all()  # the free block's Cholesky broke down
        p = jnp.where(bad, zero, p)
        w_new, atlo_n, athi_n, _, _, blocked, opt, _ = _step_and_release(
            w, p, free, lo, hi, atlo, athi, h, habs, g, a, use_eq, 100)
        done = (~blocked) & opt & ~bad
        return w_new, atlo_n, athi_n, jnp.where(bad, max_iter, it + 1), done

    state = (w0, atlo0, athi0, jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    w, atlo, athi, it, done = jax.lax.while_loop(cond, body, state)
    return w, it, done, atlo, athi


def active_set_fast(h, g, lo, hi, a, use_eq, w0, atlo0, athi0, max_iter):
    """The same active-set iteration with O(K^2) updates of the free-set inverse.

    ``minv`` is ``inv(H_FF)`` embedded in a K x K zero matrix. Fixing variable j on a bound is a
    rank-one downdate, freeing variable r a bordering update through its Schur complement, so
    one iteration costs a few matrix-vector products instead of a Cholesky factorisation. The
    inverse can drift in float32 on badly conditioned banks, so the result only seeds the exact
    (re-factorising) :func:`active_set`, which then usually confirms it in one or two
    iterations; a free block that is not stationary after a full step is handed over as it is
    (refining it with a drifted inverse could diverge).
    """
    k = h.shape[0]
    dtype = h.dtype
    habs = jnp.abs(h)
    eps = jnp.finfo(dtype).eps
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    ar = jnp.arange(k)
    free0 = ~(atlo0 | athi0)
    minv0 = _free_solve1(h, free0, jnp.eye(k, dtype=dtype), free0.sum())  # zero off F x F

    def cond(state):
        return (~state[4]) & (state[3] < max_iter)

    def body(state):
        w, atlo, athi, it, _, minv = state
        free = ~(atlo | athi)
        p, nu = kkt_step(lambda x: minv @ x, free, g - h @ w, a, one - a @ w, use_eq)
        bad = ~(jnp.isfinite(p).all() & jnp.isfinite(nu))  # drifted inverse: stop here
        p = jnp.where(bad, zero, p)
        w_new, atlo_n, athi_n, j, r, blocked, opt, release = _step_and_release(
            w, p, free, lo, hi, atlo, athi, h, habs, g, a, use_eq, _TIGHT)
        onr = ar == r
        # downdate (j fixed): minv - minv[:, j] minv[j, :] / minv[j, j]
        mj = minv[:, j]
        mjj = jnp.where(mj[j] != zero, mj[j], one)
        # update (r freed): minv + v v' / schur, v = minv h[:, r] - e_r
        u = minv @ h[:, r]
        schur = h[r, r] - h[r] @ u
        schur = jnp.where(schur > eps * h[r, r], schur, eps * h[r, r] + eps)
        v = u - onr.astype(dtype)
        # one rank-one change per iteration (or none)
        x = jnp.where(blocked, mj, v)
        c = jnp.where(blocked, -one / mjj, jnp.where(release, one / schur, zero))
        minv = minv + c * jnp.outer(x, x)
        done = ((~blocked) & ~release) | bad
        keep = lambda old, new: jnp.where(bad, old, new)  # noqa: E731
        return (keep(w, w_new), keep(atlo, atlo_n), keep(athi, athi_n), it + 1, done,
                minv)

    state = (w0, atlo0, athi0, jnp.zeros((), jnp.int32), jnp.zeros((), bool), minv0)
    w, atlo, athi, it, _, _ = jax.lax.while_loop(cond, body, state)
    return w, atlo, athi, it


# ----------------------------------------------------------------------------------------------
# all frames


def _screen(h, g, lo, hi, a, v0, *, use_eq, iterations):
    """ADMM on all frames at once, the linear step with the one factorised ``(H + rho I)^-1``
    (a GEMM per iteration when H is shared), the projection a clip. Returns the last iterate."""
    tt, k = g.shape
    dtype = g.dtype
    one = jnp.ones((), dtype)
    rho = jnp.asarray(_SCREEN_RHO[use_eq], dtype)
    eye = jnp.eye(k, dtype=dtype)
    eye = jnp.broadcast_to(eye, h.shape)
    minv = cho_solve(cholesky(h + rho * eye), eye)  # (K, K) shared or (T, K, K)
    if use_eq:
        mia = mv(minv, a)  # (T, K)
        den = (a * mia).sum(1, keepdims=True)
    relax = jnp.asarray(1.6, dtype)  # over-relaxation

    def admm(_, zu):
        z, u = zu
        x = mv(minv, g + rho * (z - u))
        if use_eq:
            x = x - (((a * x).sum(1, keepdims=True) - one) / den) * mia
        xr = relax * x + (one - relax) * z
        zn = jnp.clip(xr + u, lo, hi)
        return zn, u + xr - zn

    z, _ = jax.lax.fori_loop(0, iterations, admm, (v0, jnp.zeros_like(v0)), unroll=4)
    return z


def _free_set_solve(h, habs, g, lo, hi, a, w, atlo, athi, active, *, use_eq):
    """The exact step of every frame from ``w`` (on its bounds ``atlo`` / ``athi``) on the free
    set, and :func:`kkt_violation` at the result: (v, feasible, optimal), all (T, ...).
    Frames outside ``active`` (None: all frames) get no step (their free set is empty: no
    work in :func:`free_solve`)."""
    zero, one = jnp.zeros((), g.dtype), jnp.ones((), g.dtype)
    free = ~(atlo | athi)
    fa = free if active is None else free & active[:, None]
    v = w + kkt_step(lambda x: free_solve(h, fa, x), fa, g - mv(h, w), a,
                     one - (a * w).sum(1), use_eq)[0]
    feas = ((v >= lo) & (v <= hi)).all(1) & jnp.isfinite(v).all(1)
    viol, _, stationary = kkt_violation(h, habs, v, g, a, free, atlo, athi, use_eq, _TIGHT)
    return v, feas, feas & (viol <= zero) & stationary


def _pdas_sets(h, habs, v, g, lo, hi, a, atlo, athi, use_eq):
    """The next guess of the active bounds from an exact free-set solution ``v`` (a primal-dual
    active-set step): a bound stays active while its multiplier has the right sign (to the
    tolerance of :func:`kkt_violation`), a free variable outside its bounds becomes active."""
    free = ~(atlo | athi)
    gr = mv(h, v) - g
    nua = _multiplier(gr, free, a, use_eq)[:, None] * a
    grn = gr + nua
    tol = _kkt_tol(habs, v, g, nua, _TIGHT)
    return (atlo & (grn >= -tol)) | (free & (v < lo)), (athi & (grn <= tol)) | (free & (v > hi))


def bounded_qp(h, g, lo, hi, a, v0, atlo0, athi0, *, use_eq, max_iter, screen):
    """Exact bounded QPs for all frames: min 0.5 v'Hv - g'v, lo <= v <= hi (, a'v = 1).

    ``h`` is (K, K) when shared by all frames (no marker missing), else (T, K, K).

    1. Screening (``screen`` > 0 iterations, :func:`_screen`): its bounds at the end are a guess
       of each frame's active set.
    2. One exact solve per frame on the guessed free set (a :func:`kkt_step` from the screened
       point, :func:`free_solve`) and :func:`kkt_violation` at the result: frames that pass
       are exact optima.
    3. The other frames (all of them when ``screen == 0``), compacted into batches of
       ``FALLBACK_CHUNK`` frames: for the convex solves, up to ``_PDAS_ROUNDS`` primal-dual
       active-set guesses (:func:`_pdas_sets`, each solved and tested as in 2; on the
       benchmark's noisy ICT frames two rounds leave no frame of convex K=53 to the next step,
       where the screened guess failed for 516 of 1,000), then, from the last feasible point,
       the exact primal active-set method (:func:`active_set_fast` then :func:`active_set`),
       which runs only as long as the slowest frame of its batch.

    Returns v (T, K), iterations (T,) int32 (exact factorising solves, guesses included, +
    active-set iterations; the screening iterations are the same for every frame and not counted) and
    converged (T,) bool.
    """
    tt, k = g.shape
    dtype = g.dtype
    zero = jnp.zeros((), dtype)
    shared = h.ndim == 2
    habs = jnp.abs(h)
    c = min(tt, FALLBACK_CHUNK)
    if screen > 0:
        z = _screen(h, g, lo, hi, a, v0, use_eq=use_eq, iterations=screen)
        atlo = z <= lo
        athi = z >= hi
        v, feas, ok = _free_set_solve(h, habs, g, lo, hi, a, z, atlo, athi, None,
                                      use_eq=use_eq)
        # fallback start: the exact free-set solution where feasible, else the screened point
        # (for a'v = 1 projected onto the simplex of the unscaled weights w = a * v)
        st_lo, st_hi = atlo, athi
        if use_eq:
            zp = project_simplex(z * a) / a
            zp = jnp.where(zp > zero, zp, zero)
            st_lo = jnp.where(feas[:, None], atlo, zp <= zero)
            z = zp
        start = jnp.where(feas[:, None], v, z)
        v_out = jnp.where(ok[:, None], v, start)
        iters = jnp.ones((tt,), jnp.int32)
        remaining = ~ok
    else:
        v = start = v_out = v0
        atlo = st_lo = atlo0
        athi = st_hi = athi0
        iters = jnp.zeros((tt,), jnp.int32)
        remaining = jnp.ones((tt,), bool)
    conv = ~remaining
    fast = jax.vmap(partial(active_set_fast, use_eq=use_eq, max_iter=max_iter))
    exact = jax.vmap(partial(active_set, use_eq=use_eq, max_iter=max_iter))

    def pdas(hh, hha, gc, loc, hic, ac, state):  # one guess update and exact solve
        r, vc, al, ah, okc, st, sl, sh, itc = state
        upd = ~okc
        nlo, nhi = _pdas_sets(hh, hha, vc, gc, loc, hic, ac, al, ah, use_eq)
        w = jnp.where(nlo, loc, jnp.where(nhi, hic, vc))
        vn, fn, okn = _free_set_solve(hh, hha, gc, loc, hic, ac, w, nlo, nhi, upd,
                                      use_eq=use_eq)
        keep = lambda old, new, m=upd: jnp.where(m[:, None], new, old)  # noqa: E731
        newst = upd & fn
        return (r + 1, keep(vc, vn), keep(al, nlo), keep(ah, nhi), okc | (upd & okn),
                keep(st, vn, newst), keep(sl, nlo, newst), keep(sh, nhi, newst),
                itc + upd.astype(jnp.int32))

    def chunk(state):
        rem, vv, it, cv = state
        idx = jnp.nonzero(rem, size=c, fill_value=tt)[0]
        gi = jnp.minimum(idx, tt - 1)
        hc = jnp.broadcast_to(h, (c, k, k)) if shared else h[gi]
        args = (hc, g[gi], lo[gi], hi[gi], a[gi])
        okc = jnp.zeros((c,), bool)
        vc, w0, lo0, hi0, itc = v[gi], start[gi], st_lo[gi], st_hi[gi], it[gi]
        if screen > 0 and _PDAS_ROUNDS[use_eq]:  # primal-dual active-set rounds first
            hh, hha = (h, habs) if shared else (hc, habs[gi])
            body = partial(pdas, hh, hha, *args[1:])
            st = (jnp.zeros((), jnp.int32), vc, atlo[gi], athi[gi], okc, w0, lo0, hi0, itc)
            _, vc, _, _, okc, w0, lo0, hi0, itc = jax.lax.while_loop(
                lambda st: (st[0] < _PDAS_ROUNDS[use_eq]) & ~st[4].all(), body, st)

        def fallback(_):  # the exact active-set method for the frames still not optimal
            v1, lo1, hi1, it1 = fast(*args, w0=w0, atlo0=lo0, athi0=hi0)
            v2, it2, cv2, _, _ = exact(*args, w0=v1, atlo0=lo1, athi0=hi1)
            return v2, it1 + it2, cv2

        v2, it2, cv2 = jax.lax.cond(
            (~okc).any(), fallback,
            lambda _: (vc, jnp.zeros((c,), jnp.int32), jnp.ones((c,), bool)), None)
        vv = vv.at[idx].set(jnp.where(okc[:, None], vc, v2), mode="drop")
        it = it.at[idx].set(itc + jnp.where(okc, 0, it2), mode="drop")
        cv = cv.at[idx].set(okc | cv2, mode="drop")
        return rem.at[idx].set(False, mode="drop"), vv, it, cv

    _, v_out, iters, conv = jax.lax.while_loop(lambda st: st[0].any(), chunk,
                                               (remaining, v_out, iters, conv))
    return v_out, iters, conv


def bounded_lsq(h, g, constraint: str, *, max_iter: int, screen: int):
    """``min 0.5 w'Hw - g'w`` per frame on ``"convex"``, ``"box"`` or ``"nonneg"`` weights.

    ``h`` (K, K) shared by the T frames of ``g`` (T, K), or (T, K, K). Jacobi scaling
    ``w = s * v`` for conditioning (a zero column keeps ``s = 1``) with the ``_RIDGE_EPS``
    ridge; for ``"convex"`` also the augmented term ``(a'v - 1)^2 / 2`` (``a = s``), which is
    zero on the feasible set (same optimum, gradients and multipliers there) but makes the
    Hessian positive definite along a zero column (the neutral of a whole-face bank). Warm
    start: the unconstrained (box, nonneg) or affine (convex) solution projected onto the
    feasible set. Returns w (T, K), iterations (T,), converged (T,).
    """
    tt, k = g.shape
    dtype = g.dtype
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    shared = h.ndim == 2
    eye = jnp.eye(k, dtype=dtype)
    diag = jnp.diagonal(h, axis1=-2, axis2=-1)
    tiny = jnp.finfo(dtype).eps * jnp.max(diag, axis=-1, keepdims=True)
    s = jnp.where(diag > tiny, 1.0 / jnp.sqrt(jnp.where(diag > tiny, diag, one)), one)
    hs = s[..., :, None] * h * s[..., None, :] + (_RIDGE_EPS * jnp.finfo(dtype).eps) * \
        jnp.broadcast_to(eye, h.shape)
    if constraint == "convex":
        hs = hs + s[..., :, None] * s[..., None, :]
    s = jnp.broadcast_to(s, (tt, k))
    gs = s * g + (s if constraint == "convex" else jnp.zeros((), dtype))
    lo = jnp.zeros((tt, k), dtype)
    use_eq = constraint == "convex"
    free = jnp.ones((k,), bool)

    def unconstrained(chol, gg, aa):  # one frame: the affine (a'v = 1) / unconstrained optimum
        return kkt_step(lambda x: cho_solve(chol, x), free, gg, aa, one, use_eq)[0]

    if shared:  # one factorisation for every frame
        chol = cholesky(hs)
        vu = jax.vmap(partial(unconstrained, chol))(gs, s)
    else:
        vu = jax.vmap(unconstrained)(cholesky(hs), gs, s)
    if use_eq:
        hi = jnp.full((tt, k), jnp.inf, dtype)
        wst = project_simplex(vu * s)
        atlo0 = wst <= zero
        athi0 = jnp.zeros((tt, k), bool)
        v0 = jnp.where(atlo0, zero, wst / s)
        a = s
    else:
        box = constraint == "box"
        hi = 1.0 / s if box else jnp.full((tt, k), jnp.inf, dtype)
        wst = project(vu * s, constraint)
        atlo0 = wst <= zero
        athi0 = (wst >= one) if box else jnp.zeros((tt, k), bool)
        v0 = jnp.where(atlo0, zero, jnp.where(athi0, hi, wst / s))
        a = jnp.zeros((tt, k), dtype)
    v, iters, conv = bounded_qp(hs, gs, lo, hi, a, v0, atlo0, athi0, use_eq=use_eq,
                                max_iter=max_iter, screen=screen)
    w = project(v * s, "nonneg")
    if use_eq:
        w = w / w.sum(axis=1, keepdims=True)
    elif constraint == "box":
        w = project(w, "box")
    return w, iters, conv


def smooth_admm(h, g, smoothness, constraint: str, iterations: int):
    """Constrained least squares with temporal smoothness over the whole take, by ADMM.

    W-step: one dense joint system (:func:`temporal_system` with shift ``rho``), factorised
    once; Z-step: per-frame :func:`project` on the constraint set; ``iterations`` fixed. Returns
    the feasible iterate Z, the iteration count and a per-frame convergence flag (primal and
    dual residuals small relative to the weights).
    """
    tt, k = g.shape
    dtype = g.dtype
    rho = jnp.maximum(jnp.mean(jnp.diagonal(h, axis1=1, axis2=2)), jnp.finfo(dtype).tiny)
    n = tt * k
    chol = jax.scipy.linalg.cho_factor(temporal_system(h, smoothness, rho), lower=True)

    def body(_, state):
        z, u, _, _ = state
        w = jax.scipy.linalg.cho_solve(chol, (g + rho * (z - u)).reshape(n)).reshape(tt, k)
        z_new = project(w + u, constraint)
        return z_new, u + w - z_new, w, z

    z0 = project(jnp.full((tt, k), 1.0 / k, dtype), constraint)
    z, u, w, z_prev = jax.lax.fori_loop(0, iterations, body,
                                        (z0, jnp.zeros_like(z0), z0, z0))
    tol = jnp.sqrt(jnp.finfo(dtype).eps)
    scale = jnp.maximum(jnp.max(jnp.abs(z), axis=1), jnp.ones((), dtype))
    conv = (jnp.max(jnp.abs(w - z), axis=1) <= tol * scale) & \
        (jnp.max(jnp.abs(z - z_prev), axis=1) <= tol * scale)
    return z, jnp.full((tt,), iterations, jnp.int32), conv
