"""The whole method in one call: markers -> normalized motion -> databank space -> blend -> retarget.

``reconstruct`` chains the stages of Zhu & Lee:

1. :func:`~facemocap_jax.normalize_markers` removes head motion (rigid markers, nose tip rule),
2. the take's neutral markers are aligned to the databank's neutral feature points (a rotation, and the
   scale ``S`` of eq. 1 from :func:`~facemocap_jax.scale_factor`), so ``targets = neutral_features +
   S * R motion`` are in databank space,
3. :func:`~facemocap_jax.fit_markers` solves the frames: the hybrid blend (default: a regularised
   blend mixed with the feature-point field, cross-validated on the take's markers),
   :func:`~facemocap_jax.ga_blend` (the paper) or :func:`~facemocap_jax.lsq_blend` (exact least
   squares); the dense surface is a linear :class:`~facemocap_jax.Animation`,
4. optionally :func:`~facemocap_jax.clone_motion` puts the motion on the performer's own neutral face.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import mpeg4
from ._checks import check_option, check_positive, float_array
from .features import MarkerMap, feature_points
from .markers import normalize_markers, scale_factor, select_reference_frame
from .retarget import clone_motion
from .solve import SOLVERS, _performer_positions, fit_markers, marker_basis
from .types import Animation, Databank, MarkerTake, Mesh

__all__ = ["Reconstruction", "reconstruct", "align_to_databank"]


class Reconstruction(NamedTuple):
    """Result of :func:`reconstruct`: the animation(s) in linear form plus the solve's record.

    Attributes
    ----------
    animation : Animation
        The motion on the databank face: ``neutral``, ``basis = examples - neutral`` (then, for
        ``solver="hybrid"``, the rigid and feature-point fields of
        :func:`~facemocap_jax.marker_basis`), ``coefficients`` = the blending weights (hybrid:
        times the mixing weight, then the fields' coefficients), ``markers`` = the targets and
        ``solved_markers`` = the blend at the feature points (databank space), ``fitness``,
        ``status`` and ``valid`` per frame.
    performer : Animation or None
        The same coefficients on the performer's cloned basis (``clone(ex_k - neutral)``),
        when ``performer_neutral`` was given.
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
    normalize_status : (T,) int32
        :func:`~facemocap_jax.normalize_markers`' per-frame status.
    timings : dict
        Seconds spent per stage (``normalize``, ``solve``, ``retarget``).

    ``frames``, ``performer_frames`` (dense, materialised on access: prefer
    ``animation.iter_frames`` for long takes) and ``weights`` are kept as properties.
    """

    animation: Animation
    performer: Animation | None
    fitness: jax.Array
    valid: jax.Array
    targets: jax.Array
    scale: float
    rotation: jax.Array
    reference_frame: int
    rigid_residual: jax.Array
    normalize_status: jax.Array
    timings: dict

    @property
    def weights(self) -> jax.Array:
        """(T, J) coefficients of ``animation.basis``: the K example weights first."""
        return self.animation.coefficients

    @property
    def frames(self) -> np.ndarray:
        """(T, V, 3) dense blended faces in databank space (computed in chunks)."""
        return self.animation.frames()

    @property
    def performer_frames(self) -> np.ndarray | None:
        """(T, V', 3) dense performer faces, or None."""
        return None if self.performer is None else self.performer.frames()

    def report(self) -> dict:
        """Per-take diagnostics as a JSON-ready dict (see :func:`take_report`)."""
        from .report import take_report

        return take_report(self)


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
                nose: str | None = mpeg4.NOSE_TIP, reference_frame: int | str = "auto",
                translation: str = "rigid", solver: str = "hybrid", constraint: str | None = None,
                key=None, generations: int = 70, offspring_per_generation: int = 1,
                scale: float | None = None, align: bool = True, scale_pairs=None,
                performer_neutral: Mesh | None = None, marker_map: MarkerMap | None = None,
                mix=None, ridge=None, symmetry=None) -> Reconstruction:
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
        The neutral frame; ``"auto"`` (default) picks it from the data with
        :func:`~facemocap_jax.select_reference_frame`.
    translation : {"rigid", "nose"}
        See :func:`~facemocap_jax.normalize_markers`; ``"nose"`` is the paper's rule.
    solver : {"hybrid", "lsq", "ga"}
        ``"hybrid"`` (default): the regularised blend mixed with the feature-point field, its
        parameters picked by leave-markers-out cross-validation (:func:`~facemocap_jax.fit_markers`,
        measured in docs/evaluation.md); ``"ga"``: the paper's genetic algorithm (the paper's
        pipeline is ``solver="ga", translation="nose"``); ``"lsq"``: exact least squares.
    constraint : str, optional
        Weight constraint: ``"lsq"`` ``"convex"`` (default), ``"box"``, ``"nonneg"``, ``"none"``;
        ``"ga"`` ``"convex"`` (default) or ``"box"``; ``"hybrid"`` ``"box"`` (default) or
        ``"nonneg"``.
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
    marker_map : MarkerMap, optional
        Where each marker sits on the databank face (:func:`~facemocap_jax.marker_map`), for a
        marker set of any size; default the databank's ``feature_idx`` / ``feature_names``.
    mix, ridge, symmetry : float, optional
        ``solver="hybrid"`` settings (default: cross-validated); see
        :func:`~facemocap_jax.fit_markers`.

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
    check_option(solver, "solver", SOLVERS)
    if constraint is not None:
        check_option(constraint, "constraint", ("none", "convex", "box", "nonneg"))
    if marker_map is not None and not isinstance(marker_map, MarkerMap):
        raise ValueError(f"marker_map must be a facemocap_jax.MarkerMap or None, got "
                         f"{type(marker_map).__name__}")
    if solver != "hybrid" and (mix, ridge, symmetry) != (None, None, None):
        raise ValueError(f"mix, ridge and symmetry are options of solver='hybrid', got "
                         f"solver={solver!r}")
    if not isinstance(align, (bool, np.bool_)):
        raise ValueError(f"align must be a bool, got {type(align).__name__}: {align!r}")
    if scale is not None:
        scale = check_positive(scale, "scale")
    if solver == "ga" and key is None:
        raise ValueError("key must be a jax PRNG key when solver='ga', got None")
    fp = feature_points(databank, marker_map)
    feature_names = fp.names
    present = [n for n in feature_names if n in take.names]
    if len(present) < 3:
        missing = [n for n in feature_names if n not in take.names]
        raise ValueError(f"take must hold at least 3 of the databank's feature markers; missing "
                         f"{missing} (take has {list(take.names)})")
    if reference_frame == "auto":
        reference_frame = select_reference_frame(take, rigid=rigid)
    t0 = time.perf_counter()
    norm = normalize_markers(take, rigid=rigid, nose=nose, reference_frame=reference_frame,
                             translation=translation)
    jax.block_until_ready(norm.motion)
    t_norm = time.perf_counter()
    # Databank feature points the take has no marker for are NaN targets: the solvers leave them
    # out of every frame's fitness (a marker set smaller than the databank's, e.g. AnimFace).
    have = np.asarray([n in take.names for n in feature_names])
    cols = np.asarray([take.index(n) if n in take.names else 0 for n in feature_names],
                      dtype=np.int64)
    stab = np.where(have[None, :, None], np.asarray(norm.stabilized)[:, cols], np.nan)
    motion = np.where(have[None, :, None], np.asarray(norm.motion)[:, cols], np.nan)
    model = np.asarray(fp.neutral)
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
        scale = float(scale_factor(mocap_neutral, model, pairs, names=feature_names))
    rot = align_to_databank(mocap_neutral, model) if align else np.eye(3)
    dt = np.asarray(databank.neutral).dtype
    targets = (model[None] + scale * np.einsum("ij,tmj->tmi", rot, motion)).astype(dt)
    targets = jnp.asarray(targets)

    # The solvers drop the feature points the take has no marker for; the result's targets keep
    # NaN for them.
    positions = None
    if solver == "hybrid":
        positions = jnp.asarray(_performer_positions(mocap_neutral, model, scale, rot), dt)
    fit = fit_markers(fp, targets, solver=solver, constraint=constraint, key=key,
                      generations=generations, offspring_per_generation=offspring_per_generation,
                      positions=positions, mix=mix, ridge=ridge, symmetry=symmetry)
    valid = jnp.asarray(norm.valid) & jnp.asarray(fit.valid)
    k = databank.n_examples
    basis, coef, names = marker_basis(fit, databank.examples - databank.neutral[None],
                                      databank.neutral)
    weights = jnp.where(valid[:, None], coef, jnp.zeros((), coef.dtype))
    jax.block_until_ready(weights)
    t_solve = time.perf_counter()
    fb, fc, _ = marker_basis(fit, fp.deltas, fp.neutral, positions)
    solved = fp.neutral[None] + jnp.einsum("tj,jmk->tmk", jnp.where(valid[:, None], fc, 0.0), fb)
    anim = Animation(databank.neutral, databank.faces, basis, weights, take.rate,
                     basis_names=databank.example_names + names[k:], valid=valid,
                     markers=targets, solved_markers=solved, marker_names=feature_names,
                     fitness=jnp.where(valid, fit.fitness, jnp.nan), status=fit.status)
    performer = None
    if performer_neutral is not None:
        # cloning is linear in the displacement at every vertex: clone the K example deltas
        # once, not the T frames
        source = Mesh(databank.neutral, databank.faces)
        shapes = databank.examples
        if basis.shape[0] > k:  # hybrid: the rigid and field elements are cloned as well
            shapes = jnp.concatenate([shapes, databank.neutral[None] + basis[k:]])
        cloned = jnp.asarray(clone_motion(source, shapes, performer_neutral))
        performer = anim.with_basis(performer_neutral.vertices,
                                    cloned - performer_neutral.vertices[None],
                                    faces=performer_neutral.faces)
    t_end = time.perf_counter()
    timings = {"normalize": t_norm - t0, "solve": t_solve - t_norm,
               "retarget": t_end - t_solve}
    return Reconstruction(animation=anim, performer=performer, fitness=anim.fitness,
                          valid=valid, targets=targets, scale=scale,
                          rotation=jnp.asarray(rot.astype(dt)),
                          reference_frame=int(reference_frame), rigid_residual=norm.residual,
                          normalize_status=jnp.asarray(norm.status), timings=timings)
