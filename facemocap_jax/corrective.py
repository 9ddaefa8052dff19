"""A per-performer corrective of the databank, learned from a calibration take.

A databank's shapes move the skin the way the bank's subject moves it; a performer's skin moves
differently at some markers (AnimFace on ICT: the mouth, the chin, the brows), and what a solve
of the bank leaves there is systematic, the same direction take after take. On a calibration
take every marker is seen, so that residual is known there. :func:`learn_corrective`:

1. normalizes the take as :func:`~facemocap_jax.calibrate` does
   (:func:`~facemocap_jax.targets.align_take`) and solves it with the bank (default
   ``fm.Hybrid(mix=1.0)``: the regularised blend and the head pose's correction, no
   feature-point field, whose interpolant would explain the residual away);
2. takes each frame's residual at the markers, ``pose^-1(targets) - (neutral + w @
   deltas)`` (in the face's frame: the solve's head-pose correction taken out), and its
   ``rank`` leading principal directions (an uncentred SVD over the frames: a correction is 0
   at the neutral);
3. with ``iterations > 1``, solves the take again with the bank augmented by those directions
   and takes the directions of what the *bank's own shapes* leave in that joint solve
   (alternating least squares of a rank-``r`` addition to the bank: with box-bounded weights
   the first residual is the missing motion minus what the bank's shapes absorb of it);
4. extends each direction from the markers to the whole face by the thin-plate interpolant over
   the databank neutral (the cardinal functions of the Hybrid's fields,
   ``solvers.hybrid.cardinals``), solved so that the dense shape read at the markers' feature
   points is the direction exactly;
5. adds every direction as a ``+`` / ``-`` pair of shapes (the solvers bound weights to
   [0, 1]), each scaled so that the calibration take's coefficients along it span [0, 1]:
   ``performer:pc<i>+`` and ``performer:pc<i>-``.

``kind="shapes"`` instead corrects the bank's own K shapes: a rank-``r`` addition to their
deltas, ``delta_k + sum_i mix_ki direction_i``, by reduced-rank ridge regression of the residual
on the solve's weights (the correction moves with the shapes it belongs to; names unchanged).

The result is an ordinary :class:`~facemocap_jax.Databank` with ``K + 2 rank`` shapes: every
solver, :func:`~facemocap_jax.evaluate` and :func:`~facemocap_jax.calibrate` take it as is. The
new names are not ARKit curves (``fm.arkit`` maps by name and ignores them) and do not start with
``corrective:`` (they are shapes of the bank, kept by ``Animation.shapes_only``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from . import mpeg4
from ._memory import finite_points
from ._validate import check_instance, check_option, check_positive
from .features import MarkerMap, feature_points
from .markers import MAX_GAP_SECONDS
from .solvers import Hybrid, Solver, check_solver, fit_markers
from .solvers._base import pose_remove
from .solvers.hybrid import cardinals
from .targets import align_take
from .types import Databank, MarkerTake

__all__ = ["Corrective", "learn_corrective", "PERFORMER_PREFIX"]

#: Prefix of the shapes :func:`learn_corrective` adds (``performer:pc0+``, ``performer:pc0-``).
PERFORMER_PREFIX = "performer:"

#: Ridge of :func:`learn_corrective`'s ``kind="shapes"`` regression, times the mean squared
#: weight (the mean diagonal of ``W^T W``).
_SHAPES_RIDGE = 0.01

#: The smaller side of a direction is scaled to at least this fraction of the larger (a side
#: the calibration take never uses would otherwise be a zero shape).
_MIN_SIDE = 0.1


class Corrective(NamedTuple):
    """Result of :func:`learn_corrective`.

    Attributes
    ----------
    databank : Databank
        The bank with ``2 rank`` shapes appended (``performer:pc<i>+``, ``performer:pc<i>-``),
        or (``kind="shapes"``) its K shapes corrected.
    directions : (rank, M, 3) float64
        The unit principal directions of the residual at the markers (databank units), in the
        marker map's order (``names``).
    singular_values : (rank,) float64
        Their singular values over the calibration take's frames.
    explained : (rank,) float
        Fraction of the residual's energy (sum of squares over frames and markers) each
        direction carries.
    residual_rms : (float, float)
        RMS of the solve's residual at the markers over the calibration take (databank units),
        with the plain bank and with the augmented bank (the same solver).
    names : tuple of str, length M
        The markers (feature points) the directions are given at.
    mix : (K, rank) float64 or None
        ``kind="shapes"``: shape k's delta gains ``sum_i mix[k, i] directions[i]`` at the
        markers (None for ``"pairs"``).
    """

    databank: Databank
    directions: np.ndarray
    singular_values: np.ndarray
    explained: np.ndarray
    residual_rms: tuple
    names: tuple
    mix: np.ndarray | None = None


def check_corrective(take, databank, marker_map, rank, iterations=1, solver=None, *,
                     name="rank", kind="pairs"):
    """The arguments of :func:`learn_corrective` checked (``(rank, iterations, solver)``),
    before any work (:func:`~facemocap_jax.calibrate` checks them before refining)."""
    check_instance(take, "take", MarkerTake)
    check_instance(databank, "databank", Databank)
    check_instance(marker_map, "marker_map", MarkerMap, optional=True)
    have = [n for n in databank.example_names if n.startswith(PERFORMER_PREFIX)]
    if have:
        raise ValueError(f"databank already holds a performer corrective ({have[:4]}): learn "
                         "the corrective from the plain bank")
    rank = check_positive(rank, name, integer=True)
    iterations = check_positive(iterations, "iterations", integer=True)
    m = databank.n_features if marker_map is None else marker_map.n_markers
    top = min(m, take.n_frames - 1)
    if rank > top:
        raise ValueError(f"{name} must be <= min(markers = {m}, frames - 1 = {take.n_frames - 1}) "
                         f"= {top}, got {rank}")
    check_option(kind, "kind", ("pairs", "shapes"))
    if kind == "shapes" and rank > databank.n_examples:
        raise ValueError(f"{name} must be <= the bank's K = {databank.n_examples} shapes with "
                         f"kind='shapes', got {rank}")
    solver = Hybrid(mix=1.0) if solver is None else check_solver(solver)
    solver.check()
    return rank, iterations, solver


def _shape_residual(fit, targets, neutral, deltas):
    """(T, M, 3) what the fit's first K weights (the bank's shapes) leave at the markers, in
    the face's frame: the targets with the fit's pose taken out (the posed surface is the pose
    applied to the face, so a correction of the face is measured there; NaN where a target is
    missing)."""
    k = deltas.shape[0]
    w = np.asarray(fit.weights, np.float64)[:, :k]
    t = np.asarray(targets, np.float64)
    if fit.solution.pose is not None:
        t = pose_remove(np.asarray(fit.solution.pose, np.float64), t)
    return t - (neutral[None] + np.einsum("tk,kmj->tmj", w, deltas))


def _directions(res, rank):
    """Uncentred principal directions of the residuals (T, M, 3), missing entries as 0:
    ``(directions (r, M, 3), singular values (r,), explained (r,), coefficients (T, r))``."""
    r = _flat(res)
    _, s, vt = np.linalg.svd(r, full_matrices=False)
    vt, s = vt[:rank], s[:rank]
    c = r @ vt.T
    flip = np.where(c.max(0) >= -c.min(0), 1.0, -1.0)  # the larger side is "+"
    vt, c = vt * flip[:, None], c * flip[None]
    return vt.reshape(rank, *res.shape[1:]), s, _explained(s, r), c


def _flat(res):
    """(T, 3 M) the residuals (T, M, 3), missing entries as 0."""
    return np.where(np.isfinite(res), res, 0.0).reshape(res.shape[0], -1)


def _explained(s, r):
    """Fraction of the energy of ``r`` that each singular value ``s`` carries."""
    total = float(np.sum(r * r))
    return s ** 2 / total if total > 0 else np.zeros_like(s)


def _dense(directions, fp_neutral, used, neutral, readout):
    """(r, V, 3): thin-plate extension of the directions (r, M, 3) at the used markers over the
    neutral (V, 3), read back exactly at the markers (``readout(values (V, n)) -> (M, n)``)."""
    card = cardinals(fp_neutral, used, neutral).astype(np.float64)[:, used]  # (V, L)
    g = readout(card)[used]  # (L, L): the cardinals read at the feature points, ~ identity
    a = np.linalg.solve(g, directions[:, used].transpose(1, 0, 2).reshape(used.sum(), -1))
    return (card @ a).reshape(neutral.shape[0], -1, 3).transpose(1, 0, 2)


def learn_corrective(take: MarkerTake, databank: Databank, *, rank: int = 2,
                     marker_map: MarkerMap | None = None,
                     rigid: Sequence[str] = mpeg4.HEAD_MARKERS, nose: str | None = None,
                     reference_frame: int | str = "auto", scale_pairs=None,
                     scale: float | None = None, align: bool = True,
                     max_gap: float = MAX_GAP_SECONDS, solver: Solver | None = None,
                     iterations: int = 1, kind: str = "pairs") -> Corrective:
    """Learn a rank-``rank`` correction of the bank from a calibration take (module docstring).

    Parameters
    ----------
    take : MarkerTake
        The calibration take (every marker seen; a range of motion is best).
    databank : Databank
        The plain bank (no ``performer:`` shapes yet).
    rank : int
        Number of principal directions, ``1 <= rank <= min(M, T - 1)``; the bank gains
        ``2 rank`` shapes.
    marker_map : MarkerMap, optional
        As in :func:`~facemocap_jax.calibrate` (default the databank's ``feature_idx``).
    rigid, nose, reference_frame, scale_pairs, scale, align, max_gap
        As in :func:`~facemocap_jax.calibrate`: how the take is normalized.
    solver : Solver, optional
        The solve whose shapes' residual is learned (default ``fm.Hybrid(mix=1.0)``: ridge and
        symmetry cross-validated on the take, the head pose's correction taken out; a
        corrective layer of the solver is not counted as explaining the markers).
    iterations : int
        1: the directions of the plain bank's residual; more: alternate, re-solving with the
        augmented bank and re-learning from the bank shapes' residual in that solve.
    kind : {"pairs", "shapes"}
        ``"pairs"``: the directions are new shapes, a ``+`` / ``-`` pair each (``K + 2 rank``
        shapes). ``"shapes"``: a rank-``rank`` correction of the K shapes' own deltas, ``delta_k
        + sum_i mix_ki direction_i``, fitted by reduced-rank ridge regression of the residual on
        the weights (the corrections move with the shapes' weights; no new shape, names
        unchanged; ``1 <= rank <= K``).

    Returns
    -------
    Corrective
        ``.databank`` is the augmented bank (``K + 2 rank`` shapes, or the K corrected
        shapes with ``kind="shapes"``; float as the bank's).

    Raises
    ------
    ValueError
        A bad argument (before any work), a take without the markers, or fewer markers with
        data than ``rank``.
    """
    rank, iterations, solver = check_corrective(take, databank, marker_map, rank, iterations,
                                                solver, kind=kind)
    fp = feature_points(databank, marker_map)
    fp = fp._replace(neutral=np.asarray(fp.neutral), deltas=np.asarray(fp.deltas))
    al, tg = align_take(take, fp, rigid=rigid, nose=nose, reference_frame=reference_frame,
                        scale=scale, scale_pairs=scale_pairs, align=align, max_gap=max_gap)
    dt = fp.neutral.dtype
    targets = np.asarray(tg.targets, dt)
    present = finite_points(targets)
    used = present.any(0)
    if used.sum() < max(rank, 4):
        raise ValueError(f"take must hold data at >= max(rank, 4) = {max(rank, 4)} markers of "
                         f"the marker set, got {int(used.sum())}")
    targets = targets[present.sum(1) >= 3]  # frames a solve can use
    pos = al.positions.astype(dt)
    n64 = np.asarray(fp.neutral, np.float64)
    d64 = np.asarray(fp.deltas, np.float64)
    k = d64.shape[0]

    def solve(deltas, names, own=False):
        """The bank shapes' residual (or, ``own``, all of ``deltas``') and their weights."""
        f = fit_markers(fp._replace(deltas=deltas.astype(dt), example_names=names), targets,
                        solver=solver, positions=pos)
        return (_shape_residual(f, targets, n64, deltas if own else d64),
                np.asarray(f.weights, np.float64)[:, :k])

    res, w = solve(d64, fp.example_names)
    rms = [_rms(res)]
    names = tuple(fp.example_names) + (_names(rank) if kind == "pairs" else ())
    for it in range(iterations):
        if kind == "pairs":
            dirs, s, explained, c = _directions(res, rank)
            dirs[:, ~used] = 0.0
            plus = c.max(0)
            minus = np.maximum(-c.min(0), _MIN_SIDE * plus)
            plus = np.maximum(plus, _MIN_SIDE * minus)
            steps = np.stack([plus, -minus], 1).reshape(-1)  # (2 r,): +, - per direction
            at = np.concatenate([d64, np.repeat(dirs, 2, axis=0) * steps[:, None, None]])
        else:
            dirs, s, explained, mix = _shape_directions(res, w, rank)
            dirs[:, ~used] = 0.0
            at = d64 + np.einsum("kr,rmj->kmj", mix, dirs)
        if it + 1 < iterations:  # solve with the corrected bank; keep the shapes' residual
            res, w = solve(at, names)
    neutral = np.asarray(databank.neutral, np.float64)
    if marker_map is None:
        idx = np.asarray(databank.feature_idx)
        readout = lambda v: v[idx]  # noqa: E731
    else:
        readout = lambda v: np.einsum(  # noqa: E731
            "mkn,mk->mn", v[marker_map.vertices], marker_map.weights)
    unit = _dense(dirs, n64, used, neutral, readout)  # (r, V, 3)
    ex = np.asarray(databank.examples)
    if kind == "pairs":
        dense = np.repeat(unit, 2, axis=0) * steps[:, None, None]
        examples = np.concatenate([ex, (neutral[None] + dense).astype(ex.dtype)])
    else:
        examples = (ex + np.einsum("kr,rvj->kvj", mix, unit)).astype(ex.dtype)
    bank = Databank(databank.neutral, examples, databank.faces, databank.feature_idx,
                    databank.feature_names, names)
    aug = feature_points(bank, marker_map)
    rms.append(_rms(solve(np.asarray(aug.deltas, np.float64), names, own=True)[0]))
    return Corrective(bank, dirs, s, explained, (rms[0], rms[1]), tuple(fp.names),
                      mix if kind == "shapes" else None)


def _shape_directions(res, w, rank, ridge=_SHAPES_RIDGE):
    """Reduced-rank ridge regression of the residuals (T, M, 3) on the bank's weights (T, K):
    ``res ~ w @ B`` with ``B = mix @ directions`` of rank ``rank``: ``(directions (r, M, 3),
    singular values (r,), explained (r,), mix (K, r))``."""
    r = _flat(res)
    g = w.T @ w
    k = g.shape[0]
    lam = ridge * max(float(np.trace(g)) / k, 1e-12)
    b = np.linalg.solve(g + lam * np.eye(k), w.T @ r)  # (K, 3M)
    _, s, vt = np.linalg.svd(w @ b, full_matrices=False)
    vt, s = vt[:rank], s[:rank]
    return vt.reshape(rank, *res.shape[1:]), s, _explained(s, r), b @ vt.T


def _rms(res) -> float:
    return float(np.sqrt(np.nanmean(np.sum(res ** 2, -1))))


def _names(rank: int) -> tuple:
    return tuple(f"{PERFORMER_PREFIX}pc{i}{sign}" for i in range(rank) for sign in "+-")
