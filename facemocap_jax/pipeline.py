"""The whole method in one call: markers -> normalized motion -> databank space -> blend -> retarget.

``reconstruct`` chains the stages of Zhu & Lee:

1. :func:`~facemocap_jax.normalize_markers` removes head motion (rigid markers, nose tip rule),
2. the take's neutral markers are aligned to the databank's neutral feature points (a rotation, and the
   scale ``S`` of eq. 1 from :func:`~facemocap_jax.scale_factor`), so ``targets = neutral_features +
   S * R motion`` are in databank space,
3. :func:`~facemocap_jax.ga_blend` (the paper) or :func:`~facemocap_jax.lsq_blend` (the baseline)
   finds blending weights per frame, and :func:`~facemocap_jax.blend` gives the dense surface,
4. optionally :func:`~facemocap_jax.clone_motion` puts the motion on the performer's own neutral face.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import mpeg4
from ._checks import check_option, check_positive, float_array
from .blending import blend, ga_blend, lsq_blend
from .markers import normalize_markers, scale_factor, select_reference_frame
from .retarget import clone_motion
from .types import Databank, MarkerTake, Mesh

__all__ = ["Reconstruction", "reconstruct", "align_to_databank"]


class Reconstruction(NamedTuple):
    """Result of :func:`reconstruct`.

    Attributes
    ----------
    frames : (T, V, 3) float
        Dense blended faces in databank space.
    weights : (T, K) float
        Blending weights per frame.
    fitness : (T,) float
        Feature-point RMS distance of the blend to the targets (databank units).
    valid : (T,) bool
        Frame was normalized (>= 3 rigid markers) and solved (enough face markers).
    targets : (T, M, 3) float
        Feature-point targets in databank space (NaN where a marker is missing).
    scale : float
        The scale ``S`` (databank units per mocap unit).
    rotation : (3, 3) float
        Rotation of the take's stabilized frame onto the databank's frame.
    reference_frame : int
        The take frame used as the neutral.
    rigid_residual : (T,) float
        RMS of the rigid markers after stabilization (mocap units).
    performer_frames : (T, V', 3) float or None
        The motion cloned onto ``performer_neutral`` when one was given.
    """

    frames: jax.Array
    weights: jax.Array
    fitness: jax.Array
    valid: jax.Array
    targets: jax.Array
    scale: float
    rotation: jax.Array
    reference_frame: int
    rigid_residual: jax.Array
    performer_frames: jax.Array | None


def align_to_databank(mocap_neutral, model_neutral):
    """Rotation ``R`` and scale-free centroids that best map mocap neutral markers onto the model's.

    Kabsch on the markers present in both (rows with NaN are ignored).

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
    a, b = a[ok] - a[ok].mean(0), b[ok] - b[ok].mean(0)
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def reconstruct(take: MarkerTake, databank: Databank, *, rigid: Sequence[str] = mpeg4.HEAD_MARKERS,
                nose: str | None = mpeg4.NOSE_TIP, reference_frame: int | str = 0,
                translation: str = "nose", solver: str = "ga", constraint: str = "convex",
                key=None, generations: int = 70, offspring_per_generation: int = 1,
                scale: float | None = None, align: bool = True, scale_pairs=None,
                performer_neutral: Mesh | None = None) -> Reconstruction:
    """Reconstruct dense facial animation from a marker take.

    Parameters
    ----------
    take : MarkerTake
        The capture; must hold the rigid markers and at least 3 of the databank's feature
        markers (by name). Feature points with no marker in the take are left out of the fit
        (NaN targets), so a smaller marker set (e.g. AnimFace's 26 mapped markers) works.
    databank : Databank
        Consistent-topology examples; ``databank.feature_names`` are looked up in ``take.names``.
    rigid : sequence of str
        Three or more rigid head markers (default the MPEG-4 head jig of :mod:`facemocap_jax.mpeg4`).
    nose : str or None
        Nose-tip marker for the paper's translation rule (``translation="nose"``).
    reference_frame : int or "auto"
        The neutral frame; ``"auto"`` picks it from the data with
        :func:`~facemocap_jax.select_reference_frame`.
    translation : {"nose", "rigid"}
        See :func:`~facemocap_jax.normalize_markers`.
    solver : {"ga", "lsq"}
        The paper's genetic algorithm, or least squares (the baseline).
    constraint : {"convex", "box", "none"}
        Weight constraint for ``solver="lsq"``; the GA keeps convex combinations.
    key : jax PRNG key
        Required for ``solver="ga"``.
    generations, offspring_per_generation : int
        GA settings (paper: 70 and 1).
    scale : float, optional
        Override ``S``; default eq. 1 over ``scale_pairs`` (default :data:`mpeg4.SCALE_PAIRS`).
    align : bool
        Rotate the stabilized take onto the databank's neutral (Kabsch on the neutral frame). With
        ``False`` the take's axes are assumed to be the databank's (as in the paper).
    performer_neutral : Mesh, optional
        The performer's neutral face; when given, the motion is cloned onto it.

    Returns
    -------
    Reconstruction
    """
    if not isinstance(take, MarkerTake):
        raise ValueError(f"take must be a facemocap_jax.MarkerTake, got {type(take).__name__}")
    if not isinstance(databank, Databank):
        raise ValueError(f"databank must be a facemocap_jax.Databank, got "
                         f"{type(databank).__name__}")
    if performer_neutral is not None and not isinstance(performer_neutral, Mesh):
        raise ValueError(f"performer_neutral must be a facemocap_jax.Mesh or None, got "
                         f"{type(performer_neutral).__name__}")
    check_option(solver, "solver", ("ga", "lsq"))
    check_option(constraint, "constraint", ("none", "convex", "box", "nonneg"))
    if not isinstance(align, (bool, np.bool_)):
        raise ValueError(f"align must be a bool, got {type(align).__name__}: {align!r}")
    if scale is not None:
        scale = check_positive(scale, "scale")
    if solver == "ga" and key is None:
        raise ValueError("key must be a jax PRNG key when solver='ga', got None")
    present = [n for n in databank.feature_names if n in take.names]
    if len(present) < 3:
        missing = [n for n in databank.feature_names if n not in take.names]
        raise ValueError(f"take must hold at least 3 of the databank's feature markers; missing "
                         f"{missing} (take has {list(take.names)})")
    if reference_frame == "auto":
        reference_frame = select_reference_frame(take, rigid=rigid)
    norm = normalize_markers(take, rigid=rigid, nose=nose, reference_frame=reference_frame,
                             translation=translation)
    # Databank feature points the take has no marker for are NaN targets: the solvers leave them
    # out of every frame's fitness (a marker set smaller than the databank's, e.g. AnimFace).
    have = np.asarray([n in take.names for n in databank.feature_names])
    cols = np.asarray([take.index(n) if n in take.names else 0 for n in databank.feature_names],
                      dtype=np.int64)
    stab = np.where(have[None, :, None], np.asarray(norm.stabilized)[:, cols], np.nan)
    motion = np.where(have[None, :, None], np.asarray(norm.motion)[:, cols], np.nan)
    model = np.asarray(databank.neutral)[np.asarray(databank.feature_idx)]
    mocap_neutral = stab[reference_frame]

    if scale is None:
        pairs = mpeg4.SCALE_PAIRS if scale_pairs is None else scale_pairs
        if isinstance(pairs, str) or not isinstance(pairs, Sequence) or any(
                isinstance(p, str) or not isinstance(p, Sequence) or len(p) != 2
                for p in pairs):
            raise ValueError(f"scale_pairs must be a sequence of (name, name) pairs, got "
                             f"{scale_pairs!r}")
        pairs = [p for p in pairs if p[0] in present and p[1] in present]
        if not pairs:
            raise ValueError("no scale pair has both markers in the take and in the databank's "
                             "feature_names; pass scale= or scale_pairs=")
        scale = float(scale_factor(mocap_neutral, model, pairs, names=databank.feature_names))
    rot = align_to_databank(mocap_neutral, model) if align else np.eye(3)
    dt = np.asarray(databank.neutral).dtype
    targets = (model[None] + scale * np.einsum("ij,tmj->tmi", rot, motion)).astype(dt)
    targets = jnp.asarray(targets)

    # Solve on the feature points the take has (the solvers' unmasked fast path); the result's
    # targets keep NaN for the others.
    solve_bank = databank
    if not have.all():
        solve_bank = Databank(neutral=databank.neutral, examples=databank.examples,
                              faces=databank.faces,
                              feature_idx=np.asarray(databank.feature_idx)[have],
                              feature_names=tuple(present), example_names=databank.example_names)
    solve_targets = targets[:, np.flatnonzero(have)]
    if solver == "ga":
        res = ga_blend(solve_bank, solve_targets, key=key, generations=generations,
                       offspring_per_generation=offspring_per_generation)
    else:
        res = lsq_blend(solve_bank, solve_targets, constraint=constraint)
    valid = jnp.asarray(norm.valid) & jnp.asarray(res.valid)
    frames = blend(databank, res.weights)
    performer = None
    if performer_neutral is not None:
        source = Mesh(databank.neutral, databank.faces)
        performer = clone_motion(source, frames, performer_neutral)
    return Reconstruction(frames=frames, weights=res.weights, fitness=res.fitness, valid=valid,
                          targets=targets, scale=scale, rotation=jnp.asarray(rot.astype(dt)),
                          reference_frame=int(reference_frame), rigid_residual=norm.residual,
                          performer_frames=performer)
