"""The live solver's per-frame program: stabilize + targets + solve of one frame (private).

One jitted step does what the offline stages do to one frame, by calling their kernels:

1. ``markers._normalize_kernel`` (what :func:`~facemocap_jax.normalize_markers` runs over the
   frames) against the calibration's reference pose, with its implausible-sample gate
   (``markers._gate`` of the reference pose: a live stream has no take to take the median of); a frame lacking its rigid markers (or
   the nose tip) within ``max_gap`` seconds of the last fitted frame keeps the last fitted head
   pose (``Status.interpolated``: the offline stage interpolates between the fitted frames on
   both sides, which a live stream cannot see, so it holds the pose of the left side);
2. the targets stage's ``model + S R motion`` (:func:`~facemocap_jax.take_targets`) and the
   head rotation in the databank's axes (:func:`~facemocap_jax.targets.head_rotation`);
3. the solver's per-frame solve (:data:`FRAME_SOLVERS`: the :class:`~facemocap_jax.Hybrid`
   and :class:`~facemocap_jax.LSQ` call :func:`~facemocap_jax.lsq_blend` on their own banks,
   under the trace, on a batch of one frame); solvers without an entry are solved on the host
   by their own :meth:`~facemocap_jax.Solver.solve` on a batch of one (two programs and a host
   call per frame);
4. the pipeline's bookkeeping (``pipeline._solve``): too few markers, zeroed invalid frames,
   the fitness at the markers, and the ARKit curves (``arkit.to_arkit``'s ``clip(w @ A.T)``).

Everything comes back as one float vector (one device-to-host copy per frame); the carried
state (the last fitted pose and its frame number) stays on the device.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..blending import lsq_blend
from ..markers import _apply, _far, _normalize_kernel
from ..pipeline import MIN_MARKERS, marker_fitness
from ..solvers import LSQ, Hybrid
from ..solvers._base import feature_bank, pose_remove, pose_rotation
from ..solvers.hybrid import layer, rigid_pose
from ..targets import head_rotation, in_databank
from ..types import Status

__all__: list[str] = []


class Params(NamedTuple):
    """The arrays of one calibration's step (a jit argument: nothing is baked into the trace)."""

    reference: jax.Array       # (N, 3) the reference pose, calibration marker order
    rigid_idx: jax.Array       # (R,) int32
    nose_idx: jax.Array        # () int32
    tol: jax.Array             # () collinearity tolerance
    use_nose: jax.Array        # () bool
    center: jax.Array          # (3,) the implausible-sample gate (markers._gate of the
    limit: jax.Array           # ()   reference pose): farther samples are missing
    model: jax.Array           # (M, 3) the databank's neutral feature points
    columns: jax.Array         # (M,) int32 marker column of each feature point (0 where none)
    have: jax.Array            # (M,) bool
    scale: jax.Array           # ()
    rotation: jax.Array        # (3, 3) onto the databank
    feature_basis: jax.Array   # (J, M, 3)
    to_arkit: jax.Array        # (C, J), C = 52 or 0
    longest: jax.Array         # () int32 longest held gap in frames
    solver: tuple              # the solver's arrays (FRAME_SOLVERS)


class Carry(NamedTuple):
    """What a frame hands the next: the last fitted head pose and its frame number."""

    rotation: jax.Array   # (3, 3)
    translation: jax.Array  # (3,)
    frame: jax.Array      # () int32
    fitted: jax.Array     # () bool: a pose has been fitted


# ----------------------------------------------------------------------------------------------
# per-solver frame solves: (host arrays once, traced solve of one frame's targets)


class _HybridSpec(NamedTuple):  # static (hashable)
    k: int
    rigid: bool
    n_ids: int
    constraint: str


def _hybrid_arrays(solver: Hybrid, state, features):
    """The bank of ``Hybrid._blend`` (extended bank, pseudo rows of the symmetry penalty) and
    what ``Hybrid.solve`` assembles the coefficients from."""
    if solver.pose != "fields":
        raise ValueError(f"the live per-frame program solves Hybrid(pose='fields') only: the "
                         f"calibration's solver has pose={solver.pose!r} (the Levenberg-Marquardt "
                         f"pose refinement runs offline, in reconstruct)")
    p = solver._problem(state, features)
    dt = p.neutral.dtype
    used = np.asarray(state.used)
    bank, _ = Hybrid._blend_bank(p, used, state.symmetry)
    ids = np.flatnonzero(used) if state.mix < 1 else np.zeros(0, np.int64)
    k = np.asarray(features.deltas).shape[0]
    spec = _HybridSpec(k, bool(solver.rigid_fields), len(ids), p.constraint)
    arrays = (bank, jnp.asarray(state.ridge * p.md, dt), jnp.asarray(p.neutral),
              jnp.asarray(p.ext), jnp.asarray(used), jnp.asarray(1 - state.mix, dt),
              jnp.asarray(ids, jnp.int32), jnp.asarray(state.rigid_center, dt),
              jnp.asarray(state.rigid_scale, dt))
    return spec, arrays


def _hybrid_solve(spec: _HybridSpec, arrays, t):
    """``Hybrid.solve`` of one frame's targets ``t`` (M, 3): ``(coef (J,), status, valid,
    pose (6,) or None)``."""
    bank, ridge, neutral, ext, used, one_minus_mix, ids, center, scale = arrays
    m = neutral.shape[0]
    extra = bank.neutral.shape[0] - m
    # masked_targets: unused markers at the neutral, zero rows for the symmetry penalty
    tm = jnp.concatenate([jnp.where(used[:, None], t, neutral),
                          jnp.zeros((extra, 3), t.dtype)])
    res = lsq_blend(bank, tm[None], constraint=spec.constraint, ridge=ridge, min_markers=0)
    wx = res.weights[0]
    k = spec.k
    parts = [wx[:k]]
    pose = None
    back = t  # the targets with the pose taken out (what the layer reads)
    if spec.rigid:  # the head pose's correction (Hybrid.solve's Solution.pose)
        pose = rigid_pose((wx[k:k + 6] - wx[k + 6:])[None], center, scale, jnp)[0]
        back = pose_remove(pose[None], t, jnp)[0]
    if spec.n_ids:  # the corrective layer, as Hybrid.solve assembles it
        parts.append(layer(back[None], wx[None, :k], neutral, ext[:k], used, ids,
                           one_minus_mix, k, jnp)[0])
    return jnp.concatenate(parts), res.status[0], jnp.ones((), bool), pose


def _lsq_arrays(solver: LSQ, state, features):
    neutral = np.asarray(features.neutral)
    use = np.asarray(state.used)
    d = np.where(use[None, :, None], np.asarray(features.deltas, neutral.dtype), 0)
    return solver.constraint, (feature_bank(neutral, d.astype(neutral.dtype)),
                               jnp.asarray(solver.ridge, neutral.dtype), jnp.asarray(neutral),
                               jnp.asarray(use))


def _lsq_solve(constraint: str, arrays, t):
    """``LSQ.solve`` of one frame's targets."""
    bank, ridge, neutral, use = arrays
    res = lsq_blend(bank, jnp.where(use[:, None], t, neutral)[None], constraint=constraint,
                    ridge=ridge, min_markers=0)
    return res.weights[0], res.status[0], res.valid[0], None


#: Solver class -> (host arrays builder ``(solver, state, features) -> (static, arrays)``,
#: traced solve ``(static, arrays, targets (M, 3)) -> (coef (J,), status, valid, pose (6,) or
#: None)``).
FRAME_SOLVERS: dict[type, tuple] = {Hybrid: (_hybrid_arrays, _hybrid_solve),
                                    LSQ: (_lsq_arrays, _lsq_solve)}


# ----------------------------------------------------------------------------------------------
# the step


def _targets(params: Params, x, frame, carry: Carry):
    """Stabilize one frame ``x`` (N, 3) and map it into databank space."""
    # the kernel's implausible-sample gate, here too: a held pose moves the gated markers
    x = jnp.where(_far(x, params.center, params.limit)[:, None], jnp.full((), jnp.nan, x.dtype),
                  x)
    y, rot, tr, ok, res, status = (a[0] for a in _normalize_kernel(  # (gated above)
        jnp.int32(0), params.reference, params.rigid_idx, params.nose_idx, params.tol,
        params.use_nose, params.center, jnp.full((), jnp.inf, x.dtype), x[None])[:6])
    gap = (status == Status.too_few_rigid) | (status == Status.no_nose)
    # frames since the last fitted one: frames increase, so the difference is in [1, 2^32)
    # and fits uint32 (in int32 it wraps from a negative frame to a large positive one)
    u32 = jnp.uint32
    since = (jax.lax.bitcast_convert_type(jnp.asarray(frame, jnp.int32), u32)
             - jax.lax.bitcast_convert_type(carry.frame, u32))
    hold = gap & carry.fitted & (since <= params.longest.astype(u32))
    yh = _apply(carry.rotation, carry.translation, x)
    d = yh[params.rigid_idx] - params.reference[params.rigid_idx]
    d2 = jnp.sum(d * d, -1)
    fin = jnp.isfinite(d2)
    cnt = jnp.sum(fin.astype(jnp.int32))
    res_h = jnp.sqrt(jnp.sum(jnp.where(fin, d2, jnp.zeros((), d2.dtype)))
                     / jnp.maximum(cnt, 1).astype(d2.dtype))
    res_h = jnp.where(cnt > 0, res_h, jnp.full((), jnp.nan, d2.dtype))
    y = jnp.where(hold, yh, y)
    rot = jnp.where(hold, carry.rotation, rot)
    tr = jnp.where(hold, carry.translation, tr)
    res = jnp.where(hold, res_h, res)
    status = jnp.where(hold, jnp.int32(Status.interpolated), status).astype(jnp.int32)
    fitted = status == Status.ok
    new = Carry(jnp.where(fitted, rot, carry.rotation), jnp.where(fitted, tr, carry.translation),
                jnp.where(fitted, frame, carry.frame).astype(jnp.int32), carry.fitted | fitted)
    valid = fitted | hold
    dt = params.model.dtype
    targets = in_databank((y - params.reference)[None], params.columns, params.have,
                          params.model, params.scale, params.rotation, jnp)[0].astype(dt)
    head = head_rotation(rot[None].astype(dt), params.rotation, jnp)[0]
    return targets, head, valid, status, res.astype(dt), new


def posed(params: Params, targets, head, pose):
    """pipeline._solve's pose step for one frame: the stabilization's error out of the
    targets, into the head's rotation (``xp`` follows the inputs: traced or host)."""
    xp = jnp if isinstance(targets, jax.Array) else np
    p = pose[None].astype(targets.dtype)
    targets = pose_remove(p, targets, xp)[0]
    return targets, (head @ pose_rotation(p, xp)[0]).astype(head.dtype)


def _finish(params: Params, targets, head, valid_n, status_n, res, coef, s_status, s_valid):
    """pipeline._solve for one frame, packed: coef, curves, head (9), residual, fitness,
    status, valid, the normalization's status."""
    dt = params.model.dtype
    present = jnp.sum(jnp.isfinite(targets).all(-1).astype(jnp.int32))
    enough = present >= MIN_MARKERS
    finite = jnp.isfinite(coef).all()
    valid = valid_n & enough & s_valid & finite
    coef = jnp.where(valid, coef.astype(dt), jnp.zeros((), dt))
    status = jnp.where(valid_n, jnp.where(enough, s_status, jnp.int32(Status.too_few_markers)),
                       status_n)
    status = jnp.where(valid_n & enough & ~finite, jnp.int32(Status.non_finite), status)
    fb = params.feature_basis
    solved = params.model + (coef @ fb.reshape(fb.shape[0], -1)).reshape(params.model.shape)
    fit = marker_fitness(solved[None], targets[None], jnp)[0]
    fit = jnp.where(valid, fit, jnp.full((), jnp.nan, dt))
    curves = jnp.clip(coef @ params.to_arkit.T.astype(dt), 0.0, 1.0)
    curves = jnp.where(valid, curves, jnp.zeros((), dt))
    return jnp.concatenate([coef, curves, head.reshape(-1).astype(dt), res[None], fit[None],
                            status.astype(dt)[None], valid.astype(dt)[None],
                            status_n.astype(dt)[None]])


@partial(jax.jit, static_argnames=("solve", "spec"))
def step(params: Params, x, frame, carry: Carry, *, solve, spec):
    """One frame: ``(packed (P,), carry)``."""
    targets, head, valid, status, res, new = _targets(params, x, frame, carry)
    coef, s_status, s_valid, pose = solve(spec, params.solver, targets)
    if pose is not None:  # zero where the frame is not solved (pipeline._solve)
        pose = jnp.where(valid & jnp.isfinite(pose).all(), pose, jnp.zeros((), pose.dtype))
        targets, head = posed(params, targets, head, pose)
    return _finish(params, targets, head, valid, status, res, coef, s_status, s_valid), new


@partial(jax.jit, static_argnames=("solve", "spec"))
def scan(params: Params, xs, frames, carry: Carry, *, solve, spec):
    """:func:`step` over a block of frames in order (``lax.scan``): ``(packed (T, P), carry)``."""
    def body(c, xf):
        out, c = step(params, xf[0], xf[1], c, solve=solve, spec=spec)
        return c, out

    carry, out = jax.lax.scan(body, carry, (xs, frames))
    return out, carry


@jax.jit
def targets_step(params: Params, x, frame, carry: Carry):
    """The first half of :func:`step` (solvers solved on the host)."""
    return _targets(params, x, frame, carry)


@jax.jit
def finish_step(params: Params, targets, head, valid, status, res, coef, s_status, s_valid):
    """The second half of :func:`step`."""
    return _finish(params, targets, head, valid, status, res, coef, s_status, s_valid)
