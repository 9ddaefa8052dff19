"""``Hybrid(pose="lm")``: each frame's exact rigid head motion refined jointly with the weights.

The hybrid's linear solve fits the residual head motion that stabilisation leaves with six
linearised rigid fields (translations, rotations of 0.1 rad about ``rigid_center``): at a few
degrees the linearisation is off by ``|omega|^2 |x - c| / 2`` and the blend takes up the rest.
Here the same objective is minimised with the exact motion in place of the fields. Per frame,
over ``y = (c_t, c_r, w)`` (the fields' coefficients and the K weights)::

    R = exp([0.1 c_r]x),   back(t) = R^T (t - c - s c_t) + c        (s = rigid_scale)
    r(y) = [ mask * (back(t) - neutral - clip(w) @ deltas),        the markers (NaN: masked)
             sqrt(ridge md) (c_t, c_r, clip(w)),                    the linear solve's ridge
             clip(w) @ S ]                                          its mirror-symmetry rows

``|back(t) - x| = |t - (R (x - c) + c + s c_t)|`` (``R`` is orthogonal): the residual of the
targets against the rotated face, so this is the linear solve's objective with the exact motion
(the fields' ``[0, 1]`` box on each of ``+field`` and ``-field`` is not carried over: it bounds
the linearisation, not the head). ``optimistix.LevenbergMarquardt`` minimises ``|r|^2`` from the
linear solve's coefficients, ``vmap``-ped over a fixed chunk of frames (one compiled program for
any take length). The weights are clipped to their box inside ``r``: a clipped weight has no
gradient and holds still. :meth:`Hybrid.solve` then solves the weights exactly (the bounded
``lsq_blend`` of the linear solve, on ``back(t)`` with the refined pose fixed), so the returned
weights are the exact box-constrained optimum for the returned pose and the objective can only
go down from the linear solve's (the LM steps are accepted only when they lower it); the next
round (``hybrid.POSE_ROUNDS``) starts LM from those weights' active set, which lets a weight
leave a bound it was clipped at.

Measured (docs/evaluation.md): on the real AnimFace takes the residual head motion is a fraction
of a degree and the held-out error moves by 0.001-0.003 mm; on the Live Link round trip the
exact pose absorbs some of the bank's misfit and the head rotation's error grows (0.255 -> 0.288
degrees RMS); a 1,000-frame solve costs ~50x the linear one. Hence an option, not the default.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .._batching import map_frames
from ._base import pose_remove, pose_rotation

__all__ = ["refine_pose", "pose_objective", "rigid_pose", "ROT"]

#: Levenberg-Marquardt iterations per frame at most (the refinement starts at the linear
#: solve's optimum, a few steps from the exact one).
MAX_STEPS = 64


#: Radians per unit coefficient of the hybrid's rigid rotation fields (their translation unit
#: is the state's ``rigid_scale``).
ROT = 0.1


def rigid_pose(coefficients, center, scale, xp=np, rot=ROT):
    """(T, 6) :class:`~facemocap_jax.Solution` poses ``(omega, tau)`` (the exact rigid motion
    ``x -> R(omega) x + tau``) of the rigid fields' coefficients (T, 6): the rotation by
    ``omega = rot c_r`` about ``center`` and the translation ``scale c_t``, ``x -> R (x -
    center) + center + scale c_t``, so ``tau = center - R center + scale c_t``; the fields are
    its linearisation, ``cross(omega, x - center) + scale c_t`` (``xp``: numpy, or jax.numpy
    inside a trace)."""
    c = coefficients
    omega = rot * c[:, 3:]
    r = pose_rotation(xp.concatenate([omega, 0 * omega], axis=1), xp)
    tau = center[None] - xp.einsum("tij,j->ti", r, center) + scale * c[:, :3]
    return xp.concatenate([omega, tau], axis=1)


def _back(y, t, center, scale, rot):
    """The targets ``t`` (M, 3) with the pose of ``y``'s first six entries (the fields'
    coefficients) taken out: ``R^T (t - c - s c_t) + c``."""
    return pose_remove(rigid_pose(y[None, :6], center, scale, jnp, rot), t[None], jnp)[0]


@functools.cache
def _linear_solver():
    """The LM step's linear solver: the damped normal equations ``(J'J + lambda I) d = J'r``
    (``lineax.Normal``) factorised by ``_qp``'s plain-XLA Cholesky. Not optimistix's default
    (``lineax.QR`` of the stacked ``[J; sqrt(lambda) I]``) nor ``lineax.Cholesky``: batched over
    a chunk of frames both lower to jaxlib's LAPACK kernels, which split the batch over XLA's
    thread pool from inside it (``_qp``'s module docstring: two such calls can deadlock), and
    QR was 14x slower (128 frames, 41 markers, K = 53 on the 2-core CPU under load: 22 s
    against 1.6 s for the normal equations with LAPACK's Cholesky; compiled in 62 against 14 s)."""
    import lineax as lx

    from .._qp import cho_solve, cholesky

    class PlainCholesky(lx.Cholesky):
        def init(self, operator, options):
            del options
            return cholesky(operator.as_matrix()), None

        def compute(self, state, vector, options):
            del options
            flat, unflatten = ravel_pytree(vector)
            x = cho_solve(state[0], flat[:, None])[:, 0]
            return unflatten(x), lx.RESULTS.successful, {}

        def transpose(self, state, options):
            return state, options  # self-adjoint, real

        def conj(self, state, options):
            return state, options

    return lx.Normal(PlainCholesky())


def _residual(y, args):
    """r(y) of the module docstring for one frame (what optimistix calls)."""
    t, mask, neutral, deltas, center, scale, rot, sqrt_ridge, sym, lo, hi = args
    w = jnp.clip(y[6:], lo, hi)
    fit = _back(y, t, center, scale, rot) - neutral - jnp.einsum("k,kmj->mj", w, deltas)
    fit = jnp.where(mask[:, None], fit, jnp.zeros((), fit.dtype))
    return jnp.concatenate([fit.ravel(), sqrt_ridge * y[:6], sqrt_ridge * w, w @ sym])


@jax.jit
def _refine_chunk(offset, shared, targets, start):
    """LM over one chunk of frames: ``(value (n, 6 + K), steps (n,))``."""
    import optimistix as optx  # deferred: its import takes most of a second

    del offset
    neutral, used = shared[0], shared[-1]
    dt = neutral.dtype
    tol = 1e-6 if dt == jnp.float32 else 1e-11
    solver = optx.LevenbergMarquardt(rtol=tol, atol=tol, linear_solver=_linear_solver())

    def one(t, y0):
        mask = used & jnp.isfinite(t).all(-1)
        t = jnp.where(mask[:, None], t, neutral)
        sol = optx.least_squares(_residual, solver, y0, args=(t, mask) + tuple(shared[:-1]),
                                 max_steps=MAX_STEPS, throw=False)
        y = jnp.where(jnp.isfinite(sol.value).all(), sol.value, y0)
        return y, sol.stats["num_steps"]

    return jax.vmap(one)(targets, start)


def _shared(neutral, deltas, used, center, scale, rot, ridge, sym_rows, constraint):
    dt = neutral.dtype
    k = deltas.shape[0]
    d = np.where(used[None, :, None], deltas, 0).astype(dt)
    hi = np.inf if constraint == "nonneg" else 1.0
    return (jnp.asarray(neutral), jnp.asarray(d), jnp.asarray(center, dt),
            jnp.asarray(scale, dt), jnp.asarray(rot, dt), jnp.asarray(np.sqrt(ridge), dt),
            jnp.asarray(np.asarray(sym_rows, dt).reshape(k, -1)), jnp.asarray(0.0, dt),
            jnp.asarray(hi, dt), jnp.asarray(used))


def refine_pose(targets, start, *, neutral, deltas, used, center, scale, rot, ridge, sym_rows,
                constraint, chunk, mesh=None, progress=None):
    """(T, 6 + K) the coefficients ``(c_t, c_r, w)`` refined by Levenberg-Marquardt from
    ``start`` (T, 6 + K), and (T,) the LM steps taken.

    Parameters
    ----------
    targets : (T, M, 3) float
        Databank-space targets (NaN = missing).
    start : (T, 6 + K) float
        The linear solve's rigid-field coefficients and weights.
    neutral, deltas : (M, 3), (K, M, 3) float
        The feature points' neutral and the bank's deltas there.
    used : (M,) bool
        Markers in the solve.
    center, scale, rot
        The rigid fields' centre (3,), translation length and rotation unit (radians).
    ridge : float
        Absolute ridge weight (``ridge * md``).
    sym_rows : (K, P, 3) float
        The symmetry penalty's zero-target rows (``hybrid._pseudo_rows``).
    constraint : {"box", "nonneg"}
    chunk : int
        Frames per compiled chunk.
    """
    shared = _shared(neutral, deltas, used, center, scale, rot, ridge, sym_rows, constraint)
    out = map_frames(_refine_chunk, (shared,), (targets, start), fill=(np.nan, 0.0),
                     chunk=chunk, fixed=True, mesh=mesh, host=True, progress=progress)
    return out[0], out[1]


@jax.jit
def _objective_chunk(shared, targets, coef):
    neutral, used = shared[0], shared[-1]

    def one(t, y):
        mask = used & jnp.isfinite(t).all(-1)
        t = jnp.where(mask[:, None], t, neutral)
        r = _residual(y, (t, mask) + tuple(shared[:-1]))
        return jnp.sum(r * r)

    return jax.vmap(one)(targets, coef)


def pose_objective(targets, coef, *, neutral, deltas, used, center, scale, rot, ridge,
                   sym_rows, constraint):
    """(T,) ``|r(y)|^2`` of the module docstring at the coefficients ``coef`` (T, 6 + K): the
    hybrid's objective with the exact pose (weights outside their box count clipped)."""
    shared = _shared(neutral, deltas, used, center, scale, rot, ridge, sym_rows, constraint)
    dt = np.asarray(neutral).dtype
    return np.asarray(_objective_chunk(shared, jnp.asarray(targets, dt), jnp.asarray(coef, dt)))
