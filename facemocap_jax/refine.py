"""Marker positions calibrated from motion: move each marker's surface point so that the
databank explains the calibration take's marker motion best.

A :class:`~facemocap_jax.MarkerMap` says where each marker sits on the databank face (a triangle
and barycentric weights). A map made from one neutral frame (the shipped AnimFace map, or
:func:`~facemocap_jax.marker_map`) puts a marker where the face's shape says it is; the motion
says more: a marker on the lip line and one 4 mm below it move differently under ``jawOpen``.
:func:`refine_marker_map` moves the points to minimise, over the frames of a range-of-motion
take,

    L(q) = mean_t,m |D(q) w_t(q) - m_t|^2 + stiffness * mean_m |q_m - q0_m|^2

where ``m_t`` is the take's stabilized marker motion in databank space (the calibration's
targets minus the neutral), ``D(q)`` the databank's deltas read at the points ``q`` (linear in
each point's barycentric coordinates) and ``w_t(q)`` the ridge least-squares weights of frame
``t``: the solve is inside the objective. Its gradient is taken by ``jax.grad`` through the
solve, which is implicit differentiation of the normal equations (``lineax.linear_solve``
differentiates its solution by the implicit function theorem: no unrolled iterations). The
points move in their triangle's plane (two coordinates each) and are put back on the face
(closest point, the excluded vertices' triangles never used) after each round of
``optimistix.BFGS``; ``stiffness`` keeps them near the starting map.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import mpeg4
from ._memory import finite_points
from ._topology import barycentric, closest_points
from ._validate import check_instance, check_positive
from .features import MarkerMap, feature_points
from .markers import MAX_GAP_SECONDS
from .targets import align_take
from .types import Databank, MarkerTake

__all__ = ["RefinedMap", "refine_marker_map", "refine_loss"]


class RefinedMap(NamedTuple):
    """Result of :func:`refine_marker_map`.

    Attributes
    ----------
    marker_map : MarkerMap
        The refined map (same names and order as the starting map).
    moved : (M,) float
        How far each marker's point moved on the databank face (databank units).
    residual : (rounds + 1,) float
        RMS of the ridge solve's residual over the chosen frames (databank units), before and
        after each round.
    frames : (N,) int
        The calibration take's frames used.
    """

    marker_map: MarkerMap
    moved: np.ndarray
    residual: np.ndarray
    frames: np.ndarray


_N_RIGID = 6  # the design's last columns: the rigid motion (not penalised)


def _penalty(design, ridge):
    """The ridge's diagonal (K + 6,): ``ridge * md`` on the shapes, ``1e-6 * md`` on the
    rigid columns."""
    k = design.shape[-1]
    md = jnp.mean(jnp.sum(design[..., :k - _N_RIGID] ** 2, axis=(0, 1))) + 1e-30
    return jnp.concatenate([jnp.full(k - _N_RIGID, ridge, design.dtype),
                            jnp.full(_N_RIGID, 1e-6, design.dtype)]) * md


def _ridge_weights(design, motion, mask, ridge):
    """Per frame ``argmin |mask (D w - m)|^2 + ridge * md |w_shapes|^2`` (``md`` the mean
    diagonal of the shapes' ``D^T D``; the rigid columns get 1e-6 of it, for conditioning
    only), by lineax (implicit derivative). ``design (M, 3, K + 6)``, ``motion (T, M, 3)``,
    ``mask (T, M)``."""
    pen = _penalty(design, ridge)

    import lineax as lx  # deferred: its import is slow and only refining needs it

    def one(m, ok):
        dm = jnp.where(ok[:, None, None], design, 0.0)
        a = jnp.einsum("mck,mcl->kl", dm, design) + jnp.diag(pen)
        b = jnp.einsum("mck,mc->k", dm, jnp.where(ok[:, None], m, 0.0))
        op = lx.MatrixLinearOperator(a, lx.positive_semidefinite_tag)
        return lx.linear_solve(op, b, lx.Cholesky()).value

    return jax.vmap(one)(motion, mask)


def _design(params, origin, e1, e2, corners, corner_deltas):
    """The databank's deltas ``(M, 3, K)`` at the points ``origin + e1 a + e2 b`` (barycentric
    coordinates of the point's projection on its triangle, not clipped: linear in ``a, b``),
    then six rigid-motion columns. A round's step is bounded (``a, b = r tanh(params / r)``,
    ``r`` half the triangle's longest edge): the triangle's linear extrapolation is only
    trusted near it; the next round continues from the point put back on the face."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    edge = jnp.sqrt(jnp.max(jnp.stack([jnp.sum((b - a) ** 2, -1), jnp.sum((c - b) ** 2, -1),
                                       jnp.sum((a - c) ** 2, -1)], -1), -1, keepdims=True))
    r = 0.5 * edge
    step = r * jnp.tanh(params / r)
    q = origin + e1 * step[:, :1] + e2 * step[:, 1:]
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = (jnp.sum(v0 * v0, -1), jnp.sum(v0 * v1, -1), jnp.sum(v1 * v1, -1))
    d20, d21 = jnp.sum(v2 * v0, -1), jnp.sum(v2 * v1, -1)
    den = d00 * d11 - d01 * d01
    bv = (d11 * d20 - d01 * d21) / den
    bw = (d00 * d21 - d01 * d20) / den
    bary = jnp.stack([1.0 - bv - bw, bv, bw], axis=-1)  # (M, 3)
    shapes = jnp.einsum("kmjc,mj->mck", corner_deltas, bary)
    # and a small rigid motion (the stabilization's error: forehead markers slide with the
    # brows): 3 translations and 3 rotations about the points' centre, as the Hybrid's
    # rigid fields model it (at the round's starting points: the same columns all round)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=q.dtype), (q.shape[0], 3, 3))
    arm = origin - jnp.mean(origin, axis=0, keepdims=True)
    rot = jnp.stack([jnp.cross(eye[:, :, i], arm) for i in range(3)], axis=-1)  # (M, 3, 3)
    return jnp.concatenate([shapes, eye, rot], axis=-1), q


def refine_loss(params, origin, e1, e2, corners, corner_deltas, motion, mask, start, ridge,
                stiffness):
    """The objective of :func:`refine_marker_map` for one round (fixed triangles).

    Parameters
    ----------
    params : (M, 2) float
        Each point's offset along its triangle's tangents ``e1``, ``e2`` from ``origin``.
    origin, e1, e2 : (M, 3) float
    corners : (M, 3, 3) float
        The neutral's corners of each point's triangle.
    corner_deltas : (K, M, 3, 3) float
        The examples' deltas at those corners.
    motion : (T, M, 3) float
        Stabilized marker motion in databank space (0 where ``mask`` is False).
    mask : (T, M) bool
    start : (M, 3) float
        The starting map's points (the prior's centre).
    ridge, stiffness : float

    Returns
    -------
    scalar
        ``mean |D w - m|^2`` over present samples ``+ stiffness * mean |q - start|^2``.
    """
    design, q = _design(params, origin, e1, e2, corners, corner_deltas)
    return (_mean_square(design, motion, mask, ridge)
            + stiffness * jnp.mean(jnp.sum((q - start) ** 2, -1)))


def _mean_square(design, motion, mask, ridge):
    """The data term: mean squared residual of the ridge solve over the present samples."""
    w = _ridge_weights(design, motion, mask, ridge)
    r = jnp.einsum("mck,tk->tmc", design, w) - motion
    n = jnp.maximum(jnp.sum(mask).astype(r.dtype), 1.0)
    return jnp.sum(jnp.where(mask[..., None], r, jnp.zeros((), r.dtype)) ** 2) / n


def _objective(params, args):
    """:func:`refine_loss` as optimistix calls it (one function: its compiled program is reused
    by every round and every call)."""
    return refine_loss(params, *args)


def _frame(corners):
    """Unit tangents ``e1, e2`` of each triangle (M, 3, 3) -> two (M, 3)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    e1 = b - a
    e1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    return e1, np.cross(n, e1)


def _snap(points, vertices, faces, allowed):
    """Closest points on the allowed triangles: (triangle vertex ids (M, 3), barycentric (M, 3),
    the points (M, 3))."""
    sub = faces[allowed]
    cp, tri, _ = closest_points(points, vertices, sub)
    ids = sub[tri]
    w = barycentric(cp, vertices[ids[:, 0]], vertices[ids[:, 1]], vertices[ids[:, 2]])
    return ids, w, np.einsum("mjc,mj->mc", vertices[ids], w)


def _pick_frames(valid: np.ndarray, n: int) -> np.ndarray:
    good = np.flatnonzero(valid)
    if good.size <= n:
        return good
    return good[np.round(np.linspace(0, good.size - 1, n)).astype(np.int64)]


def refine_marker_map(take: MarkerTake, databank: Databank, marker_map: MarkerMap, *,
                      rigid: Sequence[str] = mpeg4.HEAD_MARKERS, nose: str | None = None,
                      reference_frame: int | str = "auto", scale_pairs=None,
                      max_gap: float = MAX_GAP_SECONDS, exclude=None, frames: int = 400,
                      ridge: float = 0.01, stiffness: float = 0.01, rounds: int = 4,
                      max_steps: int = 60) -> RefinedMap:
    """Move each marker's surface point so the databank explains the take's motion best.

    Parameters
    ----------
    take : MarkerTake
        A calibration take of the performer with a range of motion (expressions the databank
        spans): the more shapes it exercises, the better placed the points.
    databank : Databank
    marker_map : MarkerMap
        The starting map (e.g. ``fm.animface_ict_map()`` or :func:`~facemocap_jax.marker_map`).
    rigid, nose, reference_frame, scale_pairs, max_gap
        As in :func:`~facemocap_jax.calibrate` (how the take is stabilized and scaled).
    exclude : array of int, optional
        Databank vertices no point may move onto (e.g. :func:`~facemocap_jax.eyelid_vertices`):
        the triangles touching them are not used.
    frames : int
        How many of the take's valid frames (spread evenly) enter the objective.
    ridge : float >= 0
        The inner solve's ridge, relative to the mean diagonal of ``D^T D``.
    stiffness : float >= 0
        Weight of the pull toward the starting points (per databank unit squared, against the
        mean squared residual): larger keeps the map closer to where it started.
    rounds : int >= 1
        BFGS rounds; the points go back on the face (closest point) after each.
    max_steps : int >= 1
        BFGS steps per round.

    Returns
    -------
    RefinedMap
    """
    check_instance(databank, "databank", Databank)
    check_instance(marker_map, "marker_map", MarkerMap)
    for name, v in (("frames", frames), ("rounds", rounds), ("max_steps", max_steps)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    ridge = float(check_positive(ridge, "ridge", allow_zero=True))
    stiffness = float(check_positive(stiffness, "stiffness", allow_zero=True))
    fp = feature_points(databank, marker_map)
    _, tg = align_take(take, fp, rigid=rigid, nose=nose, reference_frame=reference_frame,
                       scale_pairs=scale_pairs, max_gap=max_gap)
    use = _pick_frames(np.asarray(tg.valid), int(frames))
    if use.size < 2:
        raise ValueError(f"take must have at least 2 frames that can be stabilized, got "
                         f"{use.size}")
    neutral = np.asarray(databank.neutral, np.float64)
    dt = np.asarray(databank.neutral).dtype
    deltas = np.asarray(databank.examples, np.float64) - neutral[None]
    faces = np.asarray(databank.faces, np.int64)
    allowed = np.ones(len(faces), bool)
    if exclude is not None:
        bad = np.zeros(len(neutral), bool)
        bad[np.asarray(exclude, np.int64)] = True
        allowed = ~bad[faces].any(1)
    motion = np.asarray(tg.targets, np.float64)[use] - np.asarray(fp.neutral, np.float64)[None]
    mask = finite_points(motion)
    motion = np.where(mask[..., None], motion, 0.0)
    ids = np.asarray(marker_map.vertices, np.int64)
    bw = np.asarray(marker_map.weights, np.float64)
    start = np.einsum("mjc,mj->mc", neutral[ids], bw)
    # a point on a real triangle (a vertex id's (v, v, v) has no plane to move in)
    ids, bw, points = _snap(start, neutral, faces, allowed)
    import optimistix as optx  # deferred: its import takes most of a second

    solver = optx.BFGS(rtol=1e-7, atol=1e-10)
    data = (jnp.asarray(motion, dt), jnp.asarray(mask), jnp.asarray(start, dt), ridge, stiffness)

    def round_args(points, ids):
        corners = neutral[ids]
        e1, e2 = _frame(corners)
        return tuple(jnp.asarray(x, dt) for x in (points, e1, e2, corners,
                                                  deltas[:, ids])) + data

    args = round_args(points, ids)
    history = [_residual(args)]
    for _ in range(int(rounds)):
        sol = optx.minimise(_objective, solver, jnp.zeros((len(ids), 2), dt), args=args,
                            max_steps=int(max_steps), throw=False)
        _, q = _design(sol.value, *args[:5])
        ids, bw, points = _snap(np.asarray(q, np.float64), neutral, faces, allowed)
        args = round_args(points, ids)
        history.append(_residual(args))
    refined = MarkerMap(marker_map.names, ids.astype(np.int32), bw,
                        np.asarray(marker_map.distance, np.float64))
    return RefinedMap(refined, np.linalg.norm(points - start, axis=1), np.asarray(history),
                      use)


@jax.jit
def _rms(args):
    points, e1, e2, corners, corner_deltas, motion, mask, _, ridge, _ = args
    design, _ = _design(jnp.zeros((points.shape[0], 2), points.dtype), points, e1, e2,
                        corners, corner_deltas)
    return jnp.sqrt(_mean_square(design, motion, mask, ridge))


def _residual(args) -> float:
    """RMS of the ridge solve's residual at the points (the data term, no prior)."""
    return float(_rms(args))
