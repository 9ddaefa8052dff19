"""Radial-basis-function warps: carry landmarks ``source`` onto ``target`` and move everything else.

Paper section 2 (consistent parameterization), step one: the generic mesh is deformed so that its
landmarks land on the scan's landmarks. The displacement field is

.. math::

    u(x) = \\sum_i c_i\\, \\phi(\\varepsilon \\lVert x - y_i \\rVert) + a_0 + A \\hat{x},
    \\qquad \\hat{x} = (x - \\text{shift}) / \\text{scale}

with a degree-1 polynomial, solved once from the ``(L + 4) x (L + 4)`` augmented system

.. math::

    \\begin{pmatrix} K + \\lambda I & P \\\\ P^T & 0 \\end{pmatrix}
    \\begin{pmatrix} c \\\\ a \\end{pmatrix} = \\begin{pmatrix} t - s \\\\ 0 \\end{pmatrix}.

Kernels, their signs, the ``epsilon`` scaling, the smoothing term and the shift/scale of the
polynomial domain follow :class:`scipy.interpolate.RBFInterpolator` exactly (``degree=1``), so
the two agree to rounding.

``rbf_fit`` returns an :class:`RBFWarp` pytree (vmappable over several landmark sets) and
``rbf_apply`` evaluates it at any number of points in chunks, so 1e6 points never build an
``N x L`` matrix at once. ``rbf_deform`` is both in one call.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._batching import chunked_map
from ._validate import check_option, check_positive, float_array, is_concrete

__all__ = ["RBFWarp", "rbf_fit", "rbf_apply", "rbf_deform", "RBF_KERNELS"]

#: Kernel names accepted by :func:`rbf_fit` (``phi(r)`` with ``r`` already scaled by epsilon).
RBF_KERNELS = ("thin_plate_spline", "linear", "cubic", "gaussian", "multiquadric",
               "inverse_multiquadric", "inverse_quadratic")

_DEFAULT_CHUNK = 8192
_SCALE_INVARIANT = {"thin_plate_spline": 2, "linear": 1, "cubic": 3}  # kernel: homogeneity


def _phi_from_sq(kernel: str, r2):
    """phi as a function of the squared (epsilon-scaled) distance; safe at r = 0."""
    one = jnp.ones((), r2.dtype)
    if kernel == "thin_plate_spline":
        # r^2 log r = 0.5 r^2 log r^2, with the limit 0 at r = 0 (safe where: no NaN in grads).
        pos = r2 > 0
        safe = jnp.where(pos, r2, one)
        return jnp.where(pos, 0.5 * safe * _log(safe), jnp.zeros((), r2.dtype))
    if kernel == "linear":
        return -_safe_sqrt(r2)
    if kernel == "cubic":
        return r2 * _safe_sqrt(r2)
    if kernel == "gaussian":
        return jnp.exp(-r2)
    if kernel == "multiquadric":
        return -jnp.sqrt(r2 + one)
    if kernel == "inverse_multiquadric":
        return jax.lax.rsqrt(r2 + one)
    if kernel == "inverse_quadratic":
        return one / (r2 + one)
    raise ValueError(f"kernel must be one of {RBF_KERNELS}, got {kernel!r}")  # pragma: no cover


_LOG_SERIES = tuple(1.0 / (2 * k + 1) for k in range(12))


def _log(x):
    """Natural log of x > 0. float64: frexp + atanh series (exact to ~4e-16, and unlike
    XLA CPU's float64 log it vectorizes: ~4x faster); float32: ``jnp.log``."""
    if x.dtype != jnp.float64:
        return jnp.log(x)
    m, e = jnp.frexp(x)  # x = m 2^e, m in [0.5, 1)
    small = m < np.sqrt(0.5)
    m = jnp.where(small, 2 * m, m)  # m in [sqrt(1/2), sqrt(2))
    e = (e - small.astype(e.dtype)).astype(x.dtype)
    s = (m - 1) / (m + 1)  # |s| <= 0.1716
    s2 = s * s
    p = jnp.asarray(_LOG_SERIES[-1], x.dtype)
    for c in _LOG_SERIES[-2::-1]:
        p = p * s2 + jnp.asarray(c, x.dtype)
    return 2 * s * p + e * jnp.asarray(np.log(2.0), x.dtype)


def _safe_sqrt(r2):
    pos = r2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, jnp.ones((), r2.dtype))),
                     jnp.zeros((), r2.dtype))


def _sq_dist(x, y):
    """(A, 3), (B, 3) -> (A, B) squared distances by explicit component arithmetic."""
    d0 = x[:, 0:1] - y[None, :, 0]
    d1 = x[:, 1:2] - y[None, :, 1]
    d2 = x[:, 2:3] - y[None, :, 2]
    return d0 * d0 + d1 * d1 + d2 * d2


class RBFWarp(eqx.Module):
    """A fitted RBF displacement field (a pytree; batch it with ``jax.vmap(rbf_fit)``).

    Attributes
    ----------
    centers : (L, 3) float
        The source landmarks.
    weights : (L, 3) float
        RBF coefficients ``c``, one column per output coordinate.
    poly : (4, 3) float
        Polynomial coefficients: row 0 constant, rows 1-3 the scaled x, y, z terms.
    shift, scale : (3,) float
        Polynomial domain normalization (as in scipy): ``x_hat = (x - shift) / scale``.
    epsilon : () float
        Shape parameter actually used; distances are multiplied by it before ``phi`` (for the
        scale-invariant kernels, 1 / half the largest landmark extent: same field).
    kernel : str (static)
        The kernel name.
    """

    centers: Float[Array, "L 3"]
    weights: Float[Array, "L 3"]
    poly: Float[Array, "4 3"]
    shift: Float[Array, " 3"]
    scale: Float[Array, " 3"]
    epsilon: Float[Array, ""]
    kernel: str = eqx.field(static=True)

    @property
    def n_centers(self) -> int:
        return int(self.centers.shape[-2])


def _system(source, smoothing, epsilon, kernel):
    """The augmented (L+4, L+4) matrix, shift, scale and the epsilon used (scipy's construction).

    For the scale-invariant kernels the interpolant does not depend on epsilon (the degree-1
    polynomial absorbs the change), so distances are scaled by 1 / (half the largest extent of
    the landmarks): the same field, better conditioned in float32.
    """
    n = source.shape[0]
    dt = source.dtype
    mins = jnp.min(source, axis=0)
    maxs = jnp.max(source, axis=0)
    shift = (maxs + mins) / 2
    scale = (maxs - mins) / 2
    scale = jnp.where(scale == 0, jnp.ones((), dt), scale)
    if kernel in _SCALE_INVARIANT:
        # phi(c r) = c^k phi(r) (+ a term the polynomial absorbs for the thin-plate spline), so
        # scaling the smoothing by c^k / epsilon^k keeps the field identical.
        new_eps = jnp.ones((), dt) / jnp.max(scale)
        smoothing = smoothing * (new_eps / epsilon) ** _SCALE_INVARIANT[kernel]
        epsilon = new_eps
    ys = source * epsilon
    k = _phi_from_sq(kernel, _sq_dist(ys, ys))
    k = k + jnp.diag(smoothing)
    yhat = (source - shift[None]) / scale[None]
    p = jnp.concatenate([jnp.ones((n, 1), dt), yhat], axis=1)
    top = jnp.concatenate([k, p], axis=1)
    bot = jnp.concatenate([p.T, jnp.zeros((4, 4), dt)], axis=1)
    return jnp.concatenate([top, bot], axis=0), shift, scale, epsilon


#: A system is singular when ``cond * eps(dtype)`` exceeds this: its weights would not be
#: resolved to 10 % (float32: a condition number above ~8.4e5; float64: above ~4.5e14). Real
#: marker sets on a face measure 6e2-1.1e3 (the three AnimFace takes, 41 markers, every 50th
#: frame), the own-databank notebook's scan landmarks (two 0.55 % of their extent apart)
#: 1.1e5; two of 20 landmarks 1e-3 of their extent apart, ~1e6-1e7; 1e-7 apart, ~2e15.
COND_LIMIT = 1e-1


def _probe(n: int, dt):
    """A fixed, generic (n,) vector: the probe of the condition estimate."""
    i = jnp.arange(n, dtype=dt)
    return jnp.sin(i * jnp.asarray(2.3999632, dt) + jnp.asarray(0.5, dt)) \
        + jnp.asarray(0.5, dt) * jnp.cos(i * i * jnp.asarray(0.6180340, dt)
                                         + jnp.asarray(0.2, dt))


def _solve_cond(source, target, smoothing, epsilon, kernel):
    """The warp of the landmarks and an estimate of the system's condition number (traceable).

    The kernel rows are equilibrated first (``D A D``, ``D_i = 1 / sqrt(max(1, |A_ii| / k))``
    with ``k`` the largest off-diagonal kernel entry), so a huge smoothing that takes a landmark
    out of the interpolant (the hybrid's fields) reads as a decoupled row, not as
    ill-conditioning; without smoothing ``D = I`` and the solve is the plain one. The estimate
    is ``||D A D||_F ||(D A D)^{-1} u||`` with ``u`` the normalized ``(D A D)^{-1} r`` of a
    fixed generic probe ``r`` (one power step on the inverse, two more triangular solves with
    the same LU factors, no other decomposition): the 2-norm condition number to within a
    factor of about ``sqrt(L)`` either way (exact duplicates give ~1e15-1e18; inf or NaN where
    the factorization breaks down).
    """
    dt = source.dtype
    n = source.shape[0]
    lhs, shift, scale, epsilon = _system(source, smoothing, epsilon, kernel)
    kk = lhs[:n, :n]
    off = jnp.max(jnp.abs(kk - jnp.diag(jnp.diag(kk))))
    off = jnp.where(off > 0, off, jnp.ones((), dt))
    d = jnp.concatenate([jax.lax.rsqrt(jnp.maximum(jnp.abs(jnp.diag(kk)) / off,
                                                   jnp.ones((), dt))), jnp.ones((4,), dt)])
    a = d[:, None] * lhs * d[None, :]
    r = _probe(n + 4, dt)
    rhs = jnp.concatenate([target - source, jnp.zeros((4, 3), dt)], axis=0)
    lu = jax.scipy.linalg.lu_factor(a)
    sol = jax.scipy.linalg.lu_solve(lu, jnp.concatenate([d[:, None] * rhs, r[:, None]], axis=1))
    coef = d[:, None] * sol[:, :3]
    z = sol[:, 3] / jnp.sqrt(jnp.sum(sol[:, 3] * sol[:, 3]))
    z = jax.scipy.linalg.lu_solve(lu, z)  # one power step on the inverse
    cond = jnp.sqrt(jnp.sum(a * a)) * jnp.sqrt(jnp.sum(z * z))
    warp = RBFWarp(centers=source, weights=coef[:n], poly=coef[n:], shift=shift, scale=scale,
                   epsilon=epsilon, kernel=kernel)
    return warp, cond


def _solve(source, target, smoothing, epsilon, kernel) -> RBFWarp:
    """The warp of the landmarks (traceable, no value check; see :func:`_solve_cond`)."""
    return _solve_cond(source, target, smoothing, epsilon, kernel)[0]


def _singular(cond, dt):
    """True where a condition estimate says the system is singular in ``dt`` (traceable)."""
    return ~jnp.isfinite(cond) | (cond * jnp.asarray(np.finfo(dt).eps, dt)
                                  > jnp.asarray(COND_LIMIT, dt))


_SINGULAR = ("rbf_fit: the RBF system is singular: its condition number exceeds "
             "COND_LIMIT / eps of the dtype (duplicate or nearly coincident landmarks with "
             "smoothing=0, or coplanar landmarks); use smoothing > 0, drop one of each close "
             "pair, or give non-coplanar landmarks")


def check_conditioning(cond, source, *, what: str = "source landmarks", names=None,
                       use=None, smoothed: bool = False) -> None:
    """Raise a ``ValueError`` naming the closest landmark pair if ``cond`` says singular.

    The host side of the conditioning test (concrete values), the same rule as under ``jit``.
    ``cond``: estimates of :func:`_solve_cond` (any shape: the largest counts); ``source``
    (L, 3) the landmarks, in the dtype that was solved; ``names`` their names (default: their
    indices); ``use`` (L,) bool, the landmarks in the interpolant (the others are smoothed out
    and never named); ``smoothed``: the system already had a smoothing > 0.
    """
    src = np.asarray(source)
    dt = src.dtype
    c = np.asarray(cond, np.float64)
    worst = float(np.max(c)) if np.all(np.isfinite(c)) else float("inf")
    limit = COND_LIMIT / float(np.finfo(dt).eps)
    if worst <= limit:
        return
    ids = np.arange(src.shape[0]) if use is None else np.flatnonzero(np.asarray(use))
    pts = src[ids].astype(np.float64)
    extent = float(np.max(np.ptp(pts, axis=0))) if len(pts) else 0.0

    def label(i):
        return f"{int(i)}" if names is None else f"{int(i)} ({names[int(i)]!r})"

    hint = ""
    if len(pts) >= 2:
        dist = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
        dist[np.diag_indices(len(pts))] = np.inf
        i, j = sorted(np.unravel_index(int(np.argmin(dist)), dist.shape))
        gap = float(dist[i, j])
        rel = gap / extent if extent > 0 else float("nan")
        hint = (f"; the closest pair is {what} {label(ids[i])} and {label(ids[j])}, "
                f"{gap:.3g} apart ({rel:.3g} of their extent)")
    raise ValueError(
        f"the RBF system of the {what} is singular in {np.dtype(dt).name}: its condition "
        f"number is about {worst:.3g}, above {limit:.3g} (COND_LIMIT {COND_LIMIT:g} / eps)"
        f"{hint}; drop one landmark of a close pair, use "
        f"{'a larger smoothing' if smoothed else 'smoothing > 0'}, or give non-coplanar "
        "landmarks")


@jax.jit(static_argnames=("kernel", "check"))
def _fit(source, target, smoothing, epsilon, kernel, check=True):
    """:func:`_solve_cond`, jitted; ``check``: an ``eqx.error_if`` when the condition estimate
    says singular (traced input). Concrete input runs unchecked and is tested on the host (a
    program with the error's host callback cannot go into the persistent compilation cache)."""
    warp, cond = _solve_cond(source, target, smoothing, epsilon, kernel)
    if check:
        bad = _singular(cond, source.dtype) | ~(jnp.all(jnp.isfinite(warp.weights))
                                                & jnp.all(jnp.isfinite(warp.poly)))
        weights = eqx.error_if(warp.weights, bad, _SINGULAR)
        warp = eqx.tree_at(lambda w: w.weights, warp, weights)
    return warp, cond


def _eval_chunk(warp: RBFWarp, x):
    """(C, 3) points -> (C, 3) displacements."""
    eps = warp.epsilon
    phi = _phi_from_sq(warp.kernel, _sq_dist(x * eps, warp.centers * eps))  # (C, L)
    xh = (x - warp.shift[None]) / warp.scale[None]
    w = warp.weights
    out = phi @ w
    out = out + warp.poly[0][None] + xh[:, 0:1] * warp.poly[1][None] \
        + xh[:, 1:2] * warp.poly[2][None] + xh[:, 2:3] * warp.poly[3][None]
    return out


@jax.jit(static_argnames=("chunk_size",))
def _apply(warp: RBFWarp, points, chunk_size: int):
    dt = points.dtype
    warp = jax.tree_util.tree_map(lambda a: a.astype(dt) if jnp.issubdtype(a.dtype, jnp.floating)
                                  else a, warp)
    return points + chunked_map(lambda c: _eval_chunk(warp, c), points, chunk_size,
                                batched=True)


def _check_landmarks_concrete(src: np.ndarray, smooth: np.ndarray) -> None:
    """Value checks on concrete landmarks: duplicates and coplanarity make the system singular."""
    n = src.shape[0]
    eps_dt = float(np.finfo(src.dtype).eps)
    src = src.astype(np.float64)
    extent = float(np.max(np.ptp(src, axis=0))) if n else 0.0
    # Polynomial block: [1, x, y, z] must have full column rank 4 (no coplanar landmark sets).
    centred = src - src.mean(axis=0, keepdims=True)
    sv = np.linalg.svd(centred, compute_uv=False)
    rank = int(np.sum(sv > sv[0] * 10 * n * eps_dt)) if sv[0] > 0 else 0
    if rank < 3:
        shape = {0: "all identical", 1: "collinear", 2: "coplanar"}[rank]
        # one landmark far off (a bad sample) makes the others look flat beside it: name it
        far = np.linalg.norm(src - np.median(src, axis=0), axis=1)
        i = int(np.argmax(far)) if n else 0
        rest = np.delete(src, i, axis=0)
        if n >= 5:
            rc = rest - rest.mean(axis=0, keepdims=True)
            sv_r = np.linalg.svd(rc, compute_uv=False)
            if sv_r[0] > 0 and int(np.sum(sv_r > sv_r[0] * 10 * n * eps_dt)) == 3:
                spread = float(np.max(np.ptp(rest, axis=0)))
                raise ValueError(
                    f"source landmark {i} at {src[i].tolist()} is {far[i] / spread:.3g} times "
                    f"the spread of the other {n - 1} away from them: beside it they are "
                    f"{shape} in floating point; drop or fix that landmark")
        raise ValueError(
            f"source landmarks are {shape} (affine rank {rank}/3): the degree-1 RBF system is "
            "singular whatever the smoothing; give at least 4 landmarks that do not lie in one "
            "plane")
    # Duplicates with zero smoothing: two equal rows of K.
    if np.any(smooth == 0):
        order = np.lexsort(src.T[::-1])
        s = src[order]
        gap = np.max(np.abs(np.diff(s, axis=0)), axis=1) if n > 1 else np.ones(0)
        dup = gap <= 4 * eps_dt * max(extent, 1e-300)
        both_zero = (smooth[order][1:] == 0) & (smooth[order][:-1] == 0)
        if np.any(dup & both_zero):
            i = int(np.flatnonzero(dup & both_zero)[0])
            raise ValueError(
                f"source landmarks {int(order[i])} and {int(order[i + 1])} coincide "
                f"({s[i].tolist()}): with smoothing=0 the RBF system is singular; remove the "
                "duplicate or use smoothing > 0")


def _prepare(source, target, smoothing, epsilon, kernel):
    check_option(kernel, "kernel", RBF_KERNELS)
    src = float_array(source, "source", (None, 3), what="(L, 3)", finite=True, allow_nan=False)
    tgt = float_array(target, "target", (None, 3), what="(L, 3)", finite=True, allow_nan=False)
    if src.shape[0] != tgt.shape[0]:
        raise ValueError(f"source and target must hold the same number of landmarks, got "
                         f"source {src.shape[0]} and target {tgt.shape[0]}")
    if src.shape[0] < 4:
        raise ValueError(f"source must hold at least 4 landmarks (degree-1 polynomial term), "
                         f"got {src.shape[0]}")
    dt = jnp.result_type(src.dtype, tgt.dtype)
    src, tgt = src.astype(dt), tgt.astype(dt)
    n = src.shape[0]
    if is_concrete(epsilon) and np.shape(epsilon) == ():
        check_positive(np.asarray(epsilon).item(), "epsilon")
    eps = jnp.asarray(epsilon, dtype=dt)
    if eps.shape != ():
        raise ValueError(f"epsilon must be a scalar, got shape {eps.shape}")
    sm = jnp.asarray(smoothing, dtype=dt)
    if sm.shape == ():
        sm = jnp.broadcast_to(sm, (n,))
    elif sm.shape != (n,):
        raise ValueError(f"smoothing must be a scalar or have shape (L,) = ({n},), got "
                         f"{sm.shape}")
    if is_concrete(sm):
        smn = np.asarray(sm)
        if not np.all(np.isfinite(smn)) or np.any(smn < 0):
            raise ValueError(f"smoothing must be finite and >= 0, got min {float(smn.min())}")
        if is_concrete(src):
            _check_landmarks_concrete(np.asarray(src), smn)
    return src, tgt, sm, eps


def rbf_fit(source, target, *, kernel: str = "thin_plate_spline", smoothing=0.0,
            epsilon=1.0) -> RBFWarp:
    """Fit the RBF displacement field that carries ``source`` landmarks onto ``target``.

    Parameters
    ----------
    source : (L, 3) float
        Landmarks on the mesh to deform, ``L >= 4``, not all in one plane.
    target : (L, 3) float
        Where each source landmark must go.
    kernel : str, optional
        One of :data:`RBF_KERNELS`, with scipy's sign conventions: ``thin_plate_spline``
        ``r^2 log r``, ``linear`` ``-r`` (the biharmonic kernel in 3D), ``cubic`` ``r^3``,
        ``gaussian`` ``exp(-r^2)``, ``multiquadric`` ``-sqrt(1 + r^2)``,
        ``inverse_multiquadric`` ``1 / sqrt(1 + r^2)``, ``inverse_quadratic`` ``1 / (1 + r^2)``,
        where ``r = epsilon * |x - y|``. Static (changing it recompiles).
    smoothing : float or (L,) float, optional
        Added to the diagonal of the kernel matrix (0: interpolate exactly). Traced.
    epsilon : float, optional
        Shape parameter, > 0 (no effect for the scale-invariant ``thin_plate_spline``,
        ``linear``, ``cubic``). Traced.

    Returns
    -------
    RBFWarp
        The coefficients, dtype of the inputs. ``jax.vmap(rbf_fit)`` on ``(B, L, 3)`` landmark
        sets gives a batched warp.

    Raises
    ------
    ValueError
        On bad shapes, ``L < 4``, mismatched lengths, negative smoothing, and, for concrete
        input, coplanar/collinear landmarks, duplicate landmarks with zero smoothing, and any
        system whose condition number exceeds ``facemocap_jax.rbf.COND_LIMIT / eps`` of the
        dtype (nearly coincident landmarks: the message names the closest pair). The system is
        judged by its conditioning, never by NaN in the solve. Under ``jit`` the value checks cannot run
        before tracing; a singular system then raises an ``EqxRuntimeError`` (same test).
    """
    check_option(kernel, "kernel", RBF_KERNELS)
    src, tgt, sm, eps = _prepare(source, target, smoothing, epsilon, kernel)
    if not all(is_concrete(x) for x in (src, tgt, sm, eps)):
        return _fit(src, tgt, sm, eps, kernel, check=True)[0]
    warp, cond = _fit(src, tgt, sm, eps, kernel, check=False)
    if not (np.isfinite(np.asarray(warp.weights)).all() and np.isfinite(np.asarray(warp.poly))
            .all()):
        cond = np.inf
    check_conditioning(cond, np.asarray(src), smoothed=bool(np.any(np.asarray(sm) > 0)))
    return warp


def rbf_apply(warp: RBFWarp, points, *, chunk_size: int = _DEFAULT_CHUNK):
    """Deform points with a fitted warp: ``points + u(points)``.

    Parameters
    ----------
    warp : RBFWarp
        From :func:`rbf_fit` (unbatched; use ``jax.vmap(rbf_apply)`` for a batched warp).
    points : (N, 3) float
        Points to move. The output dtype follows ``points``.
    chunk_size : int, optional
        Points evaluated per chunk (static); memory is ``chunk_size x L`` at a time.

    Returns
    -------
    (N, 3) float
        Deformed points.
    """
    if not isinstance(warp, RBFWarp):
        raise ValueError(f"warp must be an RBFWarp (from rbf_fit), got {type(warp).__name__}")
    chunk_size = check_positive(chunk_size, "chunk_size", integer=True)
    pts = float_array(points, "points", (None, 3), what="(N, 3)", finite=True)
    if warp.centers.ndim != 2:
        raise ValueError(f"warp must be unbatched (centers of shape (L, 3)), got centers of "
                         f"shape {warp.centers.shape}; use jax.vmap(rbf_apply)")
    out = _apply(warp, pts, chunk_size)
    if is_concrete(out) and is_concrete(pts) and pts.shape[0]:
        bad = np.isfinite(np.asarray(pts)).all(axis=1) & ~np.isfinite(np.asarray(out)).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"points {np.flatnonzero(bad)[:5].tolist()} ({int(bad.sum())} in "
                             f"all) are too far from the landmarks: the RBF field overflows "
                             f"{out.dtype} there (point {i} is {np.asarray(pts)[i].tolist()})")
    return out


def rbf_deform(points, source, target, *, kernel: str = "thin_plate_spline", smoothing=0.0,
               epsilon=1.0, chunk_size: int = _DEFAULT_CHUNK):
    """Move ``points`` by the RBF displacement field carrying ``source`` onto ``target``.

    Equivalent to ``rbf_apply(rbf_fit(source, target, ...), points)`` and to
    ``points + scipy.interpolate.RBFInterpolator(source, target - source, kernel=kernel,
    degree=1, smoothing=smoothing, epsilon=epsilon)(points)``.

    Parameters
    ----------
    points : (N, 3) float
        Points to deform (e.g. the generic mesh vertices).
    source : (L, 3) float
        Landmarks on the points' surface, ``L >= 4``.
    target : (L, 3) float
        Where the landmarks go.
    kernel, smoothing, epsilon
        See :func:`rbf_fit`.
    chunk_size : int, optional
        Points evaluated per chunk (static).

    Returns
    -------
    (N, 3) float
        Deformed points, dtype of ``points``.
    """
    warp = rbf_fit(source, target, kernel=kernel, smoothing=smoothing, epsilon=epsilon)
    return rbf_apply(warp, points, chunk_size=chunk_size)
