"""The targets stage: a take -> stabilized, scaled, rotated marker targets in databank space.

Shared by :func:`~facemocap_jax.calibrate`, :func:`~facemocap_jax.reconstruct` and
:func:`~facemocap_jax.evaluate` (paper sections 3 and 4.1):

1. :func:`~facemocap_jax.normalize_markers` removes head motion (rigid markers; the nose tip
   rule when a ``nose`` marker is named) against a reference pose: a frame of the calibration
   take, kept in the :class:`Alignment` for every later take;
2. the reference markers are aligned to the databank's neutral feature points (a rotation, and
   the scale ``S`` of eq. 1 from :func:`~facemocap_jax.scale_factor`), so ``targets =
   neutral_features + S * R * motion`` are in databank space.

:func:`align_take` measures the :class:`Alignment` on a calibration take and returns its
targets; :func:`take_targets` computes the targets of any take with a stored alignment.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from . import mpeg4
from ._memory import host_blocks, release_memory
from ._names import names_hint
from ._validate import check_instance, check_positive, float_array
from .features import FeaturePoints
from .markers import (
    MAX_GAP_SECONDS,
    normalize_markers,
    scale_factor,
)
from .neutral import select_neutral_frame, similarity_fit
from .subjects import resolve_subject
from .types import MarkerTake

__all__ = ["Alignment", "Targets", "align_take", "take_targets", "align_to_databank"]


class Alignment(NamedTuple):
    """How a performer's takes map into databank space (part of a calibration).

    Attributes
    ----------
    markers : tuple of str
        The take markers used, in order (rigid, nose and feature markers).
    rigid : tuple of str
        The rigid head markers.
    nose : str or None
        The nose-tip marker of the paper's translation rule (None: the rigid markers'
        least-squares translation).
    reference : (N, 3) float
        The reference (neutral) frame's stabilized ``markers``: every take's head pose and
        motion are measured against it.
    reference_frame : int
        The calibration take's frame it came from.
    scale : float
        ``S``, databank units per take unit.
    rotation : (3, 3) float
        Rotation of the stabilized take onto the databank's frame.
    feature_columns : (M,) int
        Column of ``markers`` of each feature point (-1: no marker in the take).
    positions : (M, 3) float
        The reference markers in the databank frame, ``mean(model) + S R (x - mean(x))``: the
        performer's neutral markers (NaN where missing).
    max_gap : float
        Seconds of missing rigid markers bridged by interpolating the head pose.
    """

    markers: tuple
    rigid: tuple
    nose: str | None
    reference: np.ndarray
    reference_frame: int
    scale: float
    rotation: np.ndarray
    feature_columns: np.ndarray
    positions: np.ndarray
    max_gap: float


class Targets(NamedTuple):
    """A take's feature-point targets in databank space (host arrays).

    Attributes
    ----------
    targets : (T, M, 3) float
        NaN where a marker is missing (or the frame could not be stabilized).
    valid : (T,) bool
        Frames that could be stabilized.
    status : (T,) int32
        :func:`~facemocap_jax.normalize_markers`' per-frame :class:`~facemocap_jax.Status`.
    rigid_residual : (T,) float
        RMS of the rigid markers after stabilization (take units).
    implausible_samples : int
        Samples treated as missing (implausibly far from the take).
    head_rotation : (T, 3, 3) float or None
        The head's rotation at each frame relative to the reference pose, in the databank's
        axes (:func:`head_rotation`; the identity for frames that could not be stabilized).
    """

    targets: np.ndarray
    valid: np.ndarray
    status: np.ndarray
    rigid_residual: np.ndarray
    implausible_samples: int
    head_rotation: np.ndarray | None = None


def align_to_databank(mocap_neutral, model_neutral):
    """Rotation ``R`` that best maps the mocap neutral markers onto the model's (no scale).

    The least-squares proper rotation about the centroids (Kabsch, reflection-safe; on the host:
    one 3 x 3 fit is not worth a compiled program) on the markers present in both (rows with NaN
    are ignored).

    Parameters
    ----------
    mocap_neutral : (M, 3) float
        Stabilized neutral-frame markers of the take.
    model_neutral : (M, 3) float
        The databank's neutral feature points, same marker order.

    Returns
    -------
    rotation : (3, 3) float64 numpy array
        ``model - mean(model) ~ S * R @ (mocap - mean(mocap))``.
    """
    a_chk = float_array(mocap_neutral, "mocap_neutral", (None, 3), what="(M, 3)")
    float_array(model_neutral, "model_neutral", (a_chk.shape[0], 3),
                what=f"({a_chk.shape[0]}, 3) (like mocap_neutral)")
    a = np.asarray(mocap_neutral, dtype=np.float64)
    b = np.asarray(model_neutral, dtype=np.float64)
    ok = np.isfinite(a).all(1) & np.isfinite(b).all(1)
    if ok.sum() < 3:
        raise ValueError(f"need at least 3 markers present in the neutral frame to align the take to "
                         f"the databank, got {int(ok.sum())}")
    a, b = a[ok], b[ok]
    for p in (a, b):  # fit_rigid's test: second to first principal extent above 1e-3
        sv = np.linalg.svd(p - p.mean(0), compute_uv=False)
        if not sv[1] > 1e-3 * sv[0]:
            raise ValueError("the neutral-frame markers present in both are collinear: cannot "
                             "align the take to the databank (pass align=False)")
    return similarity_fit(a[None], b)[0][0]


def performer_positions(mocap_neutral, model, scale, rotation) -> np.ndarray:
    """The take's neutral markers in the databank frame: ``mean(model) + S R (x - mean(x))``
    (means over the markers present in both; NaN rows stay NaN)."""
    x = np.asarray(mocap_neutral, np.float64)
    b = np.asarray(model, np.float64)
    ok = np.isfinite(x).all(1) & np.isfinite(b).all(1)
    return b[ok].mean(0) + float(scale) * (x - x[ok].mean(0)) @ np.asarray(rotation,
                                                                            np.float64).T


def _scale_pairs(scale_pairs, names, neutral_ok) -> list:
    pairs = mpeg4.SCALE_PAIRS if scale_pairs is None else scale_pairs
    if isinstance(pairs, str) or not isinstance(pairs, Sequence) or any(
            isinstance(p, str) or not isinstance(p, Sequence) or len(p) != 2 for p in pairs):
        raise ValueError(f"scale_pairs must be a sequence of (name, name) pairs, got "
                         f"{scale_pairs!r}")
    seen = {n for n, ok in zip(names, neutral_ok) if ok}  # in the take and on its reference
    pairs = [tuple(p) for p in pairs if p[0] in seen and p[1] in seen]
    if not pairs:
        raise ValueError("no scale pair has both markers in the databank's feature_names and on "
                         "the take's reference frame; pass scale= or scale_pairs=")
    return pairs


def _check_names(take: MarkerTake, rigid, nose, features: FeaturePoints):
    if isinstance(rigid, str) or not isinstance(rigid, Sequence) or not all(
            isinstance(n, str) for n in rigid):
        raise ValueError(f"rigid must be a sequence of marker names, got {rigid!r}")
    if nose is not None and not isinstance(nose, str):
        raise ValueError(f"nose must be a marker name or None, got {nose!r}")
    present = [n for n in features.names if n in take.names]
    if len(present) < 3:
        missing = [n for n in features.names if n not in take.names]
        raise ValueError(f"take must hold at least 3 of the databank's feature markers, it "
                         f"holds {len(present)} of {len(features.names)}: "
                         f"{names_hint(missing, take.names)}")
    wanted = set(rigid) | ({nose} if nose else set()) | set(features.names)
    return tuple(n for n in take.names if n in wanted)


def _subject_take(take: MarkerTake, rigid, nose, names) -> MarkerTake:
    """``take`` with its labels matched to the marker names looked up (Vicon's
    ``Subject:Marker``: :func:`~facemocap_jax.resolve_subject`); bad ``rigid`` / ``nose`` are
    left to the checks that name them."""
    wanted = list(names)
    if not isinstance(rigid, str) and isinstance(rigid, Sequence):
        wanted += [n for n in rigid if isinstance(n, str)]
    if isinstance(nose, str):
        wanted.append(nose)
    return resolve_subject(take, wanted)


def _to_databank(norm, al: Alignment, model, n_frames: int, cols) -> Targets:
    """``targets = model + S R motion`` per feature point (``cols``: its column in the
    normalized take, -1 for none), on the host in blocks (float64 temporaries of one block
    only). The caller drops the normalization and trims the heap afterwards (it holds it)."""
    cols = np.asarray(cols)
    have = cols >= 0
    c = np.where(have, cols, 0)
    model = np.asarray(model)
    motion = np.asarray(norm.motion)
    rot = np.asarray(al.rotation, np.float64)
    targets = np.empty((n_frames, len(cols), 3), model.dtype)
    for b in host_blocks(n_frames):
        targets[b] = in_databank(motion[b], c, have, model, al.scale, rot).astype(model.dtype)
    return Targets(targets, np.asarray(norm.valid), np.asarray(norm.status, np.int32),
                   np.asarray(norm.residual), int(norm.implausible_samples),
                   head_rotation(norm.rotation, rot))


def in_databank(motion, cols, have, model, scale, rotation, xp=np):
    """``model + S R motion[:, cols]`` (T, M, 3): the feature points' targets in databank space
    from the stabilized take's motion (T, N, 3); NaN where ``have`` is False (``xp``: numpy, or
    jax.numpy inside a trace: the live solver's per-frame program)."""
    mo = xp.where(have[None, :, None], motion[:, cols], xp.full((), xp.nan, motion.dtype))
    return model[None] + scale * xp.einsum("ij,tmj->tmi", rotation, mo.astype(model.dtype))


def head_rotation(stabilizing, rotation, xp=np) -> np.ndarray:
    """The head's rotation relative to the reference pose, in the databank's axes.

    ``normalize_markers`` stabilizes a frame by ``R[t] @ x + t[t]``, so a rigid head point at
    the reference pose ``p`` sits at ``R[t].T @ (p - t[t])``: the head turned by ``R[t].T``.
    Seen in the databank's axes (``rotation``: the stabilized take onto the databank), that is
    ``rotation @ R[t].T @ rotation.T``.

    Parameters
    ----------
    stabilizing : (T, 3, 3) float
        ``NormalizedTake.rotation``.
    rotation : (3, 3) float
        ``Alignment.rotation``.

    xp : module
        numpy (float64 arithmetic, float32 result) or jax.numpy inside a trace (the inputs'
        dtype).

    Returns
    -------
    (T, 3, 3) float32
    """
    if xp is np:
        r, a = np.asarray(stabilizing, np.float64), np.asarray(rotation, np.float64)
        return np.einsum("ij,tkj,lk->til", a, r, a).astype(np.float32)
    a = rotation.astype(stabilizing.dtype)
    return xp.einsum("ij,tkj,lk->til", a, stabilizing, a)


def _take_columns(take: MarkerTake, al: Alignment) -> np.ndarray:
    """Column of ``take`` of each feature point of the alignment (-1: none)."""
    cols = np.asarray(al.feature_columns)
    return np.asarray([take.index(al.markers[c]) if c >= 0 else -1 for c in cols], np.int64)


def _normalize(take: MarkerTake, al: Alignment, progress, reference_frame=None):
    """The whole ``take`` stabilized (no copy of its columns) against a frame of its own or the
    alignment's reference pose (its markers found by name; the take's other markers get NaN
    there and are left out)."""
    reference = None
    if reference_frame is None:
        reference = np.full((take.n_markers, 3), np.nan)
        for j, n in enumerate(take.names):
            if n in al.markers:
                reference[j] = al.reference[al.markers.index(n)]
    return normalize_markers(take, rigid=al.rigid, nose=al.nose,
                             translation="rigid" if al.nose is None else "nose",
                             reference_frame=0 if reference_frame is None else reference_frame,
                             reference=reference, max_gap=al.max_gap, fixed_chunks=True,
                             progress=progress)


def align_take(take: MarkerTake, features: FeaturePoints, *,
               rigid: Sequence[str] = mpeg4.HEAD_MARKERS, nose: str | None = None,
               reference_frame: int | str = "auto", scale: float | None = None, scale_pairs=None,
               align: bool = True, max_gap: float = MAX_GAP_SECONDS,
               progress=None) -> tuple[Alignment, Targets]:
    """Measure a calibration take's :class:`Alignment` and compute its :class:`Targets`.

    Parameters
    ----------
    take : MarkerTake
    features : FeaturePoints
        The databank at the markers (:func:`~facemocap_jax.feature_points`).
    rigid, nose, reference_frame, scale, scale_pairs, align, max_gap
        As in :func:`~facemocap_jax.calibrate`. ``reference_frame="auto"``: the frame that best
        fits the databank's neutral (``features.neutral``) after a similarity, unless it does
        not beat the rest-pose frame by the margin (:func:`~facemocap_jax.select_neutral_frame`).
    progress : object with ``update(n)``, optional
        Advanced over the normalized frames.

    Returns
    -------
    (Alignment, Targets)
    """
    check_instance(take, "take", MarkerTake)
    take = _subject_take(take, rigid, nose, features.names)
    names = _check_names(take, rigid, nose, features)
    if not isinstance(align, (bool, np.bool_)):
        raise ValueError(f"align must be a bool, got {type(align).__name__}: {align!r}")
    if scale is not None:
        scale = float(check_positive(scale, "scale"))
    max_gap = float(check_positive(max_gap, "max_gap", allow_zero=True))
    if isinstance(reference_frame, str) and reference_frame == "auto":
        # the databank's neutral decides (the frame that best fits it after a similarity)
        reference_frame = select_neutral_frame(take, features.neutral, features.names,
                                               rigid=rigid)
    elif isinstance(reference_frame, bool) or not isinstance(reference_frame, (int, np.integer)):
        raise ValueError(f"reference_frame must be an int or 'auto', got {reference_frame!r}")
    cols = np.asarray([names.index(n) if n in names else -1 for n in features.names], np.int64)
    al = Alignment(names, tuple(rigid), nose, np.zeros((len(names), 3)), int(reference_frame),
                   1.0, np.eye(3), cols, np.zeros((len(cols), 3)), max_gap)
    norm = _normalize(take, al, progress, int(reference_frame))
    ref = np.asarray(norm.stabilized)[int(reference_frame)][list(take.index(list(names)))]
    model = np.asarray(features.neutral)
    have = cols >= 0
    mocap_neutral = np.where(have[:, None], ref[np.where(have, cols, 0)], np.nan)
    if scale is None:
        pairs = _scale_pairs(scale_pairs, features.names, np.isfinite(mocap_neutral).all(1))
        scale = float(scale_factor(mocap_neutral, model, pairs, names=features.names))
    rot = align_to_databank(mocap_neutral, model) if align else np.eye(3)
    al = al._replace(reference=ref.astype(np.float64), scale=scale, rotation=rot,
                     positions=performer_positions(mocap_neutral, model, scale, rot))
    tg = _to_databank(norm, al, model, take.n_frames, _take_columns(take, al))
    del norm  # the stabilized take and its motion: free the stage's heap pages to the OS
    release_memory(take.n_frames)
    return al, tg


def take_targets(take: MarkerTake, alignment: Alignment, features: FeaturePoints, *,
                 progress=None) -> Targets:
    """The :class:`Targets` of a take with a stored :class:`Alignment` (a calibration's).

    Parameters
    ----------
    take : MarkerTake
        Must hold every marker of ``alignment.markers`` by name (others are ignored).
    alignment : Alignment
    features : FeaturePoints
        The databank at the markers (the calibration's).
    progress : object with ``update(n)``, optional

    Raises
    ------
    ValueError
        The take lacks markers of the calibration (named in the message).
    """
    check_instance(take, "take", MarkerTake)
    take = resolve_subject(take, alignment.markers)
    missing = [n for n in alignment.markers if n not in take.names]
    if missing:
        raise ValueError(f"take lacks markers of the calibration ({len(missing)} of its "
                         f"{len(alignment.markers)}): {names_hint(missing, take.names)}")
    norm = _normalize(take, alignment, progress)
    tg = _to_databank(norm, alignment, features.neutral, take.n_frames,
                      _take_columns(take, alignment))
    del norm  # as in align_take
    release_memory(take.n_frames)
    return tg
