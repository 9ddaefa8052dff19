"""The whole method in one call: markers -> normalized motion -> databank space -> blend -> retarget.

``reconstruct`` chains the stages of Zhu & Lee:

1. :func:`~facemocap_jax.normalize_markers` removes head motion (rigid markers, nose tip rule),
2. the take's neutral markers are aligned to the databank's neutral feature points (a rotation, and the
   scale ``S`` of eq. 1 from :func:`~facemocap_jax.scale_factor`), so ``targets = neutral_features +
   S * R motion`` are in databank space,
3. the hybrid blend (default: a regularised blend mixed with the feature-point field,
   cross-validated on the take's markers, :func:`~facemocap_jax.fit_markers`),
   :func:`~facemocap_jax.ga_blend` (the paper) or :func:`~facemocap_jax.lsq_blend` (exact least
   squares) solves the frames; the dense surface is a linear :class:`~facemocap_jax.Animation`,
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
from ._batching import frame_mesh, frame_policy
from ._checks import (
    check_option,
    check_positive,
    check_surface,
    device_array,
    float_array,
    host_blocks,
    release_memory,
)
from .blending import blend_features, ga_blend, lsq_blend
from .features import MarkerMap, feature_points
from .markers import (
    MAX_GAP_SECONDS,
    fit_rigid,
    normalize_markers,
    scale_factor,
    select_reference_frame,
)
from .retarget import clone_motion
from .solve import SOLVERS, _basis, _coefficients, _performer_positions, fit_markers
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
        :func:`~facemocap_jax.normalize_markers`' per-frame :class:`~facemocap_jax.Status`
        (``interpolated`` frames are valid).
    timings : dict
        Seconds spent per stage (``normalize``, ``solve``, ``retarget``).
    implausible_samples : int
        Marker samples treated as missing because they were implausibly far from the take
        (:func:`~facemocap_jax.markers.implausible_samples`, e.g. 1e30 written for a gap).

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
    implausible_samples: int = 0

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
    """Rotation ``R`` that best maps the mocap neutral markers onto the model's (no scale).

    :func:`~facemocap_jax.fit_rigid` (least-squares proper rotation about the centroids) on the
    markers present in both (rows with NaN are ignored).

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
    dt = jnp.result_type(float)  # float64 under x64, else float32
    fit = fit_rigid(jnp.asarray(a[ok], dt), jnp.asarray(b[ok], dt))
    if not bool(fit.valid):
        raise ValueError("the neutral-frame markers present in both are collinear: cannot align "
                         "the take to the databank (pass align=False)")
    return np.asarray(fit.rotation, dtype=np.float64)


def reconstruct(take: MarkerTake, databank: Databank, *, rigid: Sequence[str] = mpeg4.HEAD_MARKERS,
                nose: str | None = mpeg4.NOSE_TIP, reference_frame: int | str = "auto",
                translation: str = "rigid", solver: str = "hybrid", constraint: str | None = None,
                key=None, generations: int = 70, offspring_per_generation: int = 1,
                scale: float | None = None, align: bool = True, scale_pairs=None,
                performer_neutral: Mesh | None = None, marker_map: MarkerMap | None = None,
                mix=None, ridge=None, symmetry=None, max_gap: float = MAX_GAP_SECONDS,
                progress: bool = False, devices=None, mesh=None) -> Reconstruction:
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

    max_gap : float
        Seconds of missing rigid markers bridged by interpolating the head pose (see
        :func:`~facemocap_jax.normalize_markers`; 0 turns it off).
    progress : bool, default False
        Show a tqdm progress bar over the frames of each stage (normalize, solve, features).
    devices : int or sequence of jax.Device, optional
        Shard the frame axis of every per-frame stage over these devices (a count of local
        devices, or the devices); the databank is replicated. Results equal the single-device
        ones (to float tolerance; the GA bit for bit). See docs/scaling.md.
    mesh : jax.sharding.Mesh, optional
        Instead of ``devices``: a 1-D mesh (e.g. over every host's devices after
        ``jax.distributed.initialize()``).

    Returns
    -------
    Reconstruction

    Notes
    -----
    Every per-frame stage (normalization, the solve, the solved markers) runs in fixed-size
    chunks of frames (4096; 1024 for the solvers), the last one padded with missing frames: any
    take length reuses the programs compiled for the first take (same databank and options), and
    at most one chunk of solver intermediates is alive at a time. What is kept is linear in
    ``T``: the targets and solved markers ``(T, M, 3)``, the coefficients ``(T, K)`` and the
    per-frame records (a 1-hour take at 120 Hz with 41 markers stays under 2 GB; see
    docs/scaling.md).
    """
    if not isinstance(take, MarkerTake):
        raise ValueError(f"take must be a facemocap_jax.MarkerTake, got {type(take).__name__}")
    if not isinstance(databank, Databank):
        raise ValueError(f"databank must be a facemocap_jax.Databank, got "
                         f"{type(databank).__name__}")
    if performer_neutral is not None and not isinstance(performer_neutral, Mesh):
        raise ValueError(f"performer_neutral must be a facemocap_jax.Mesh or None, got "
                         f"{type(performer_neutral).__name__}")
    if performer_neutral is not None:  # before any work (clone_map checks it again)
        check_surface(performer_neutral.vertices, performer_neutral.faces, "performer_neutral")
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
    present = [n for n in fp.names if n in take.names]
    if len(present) < 3:
        missing = [n for n in fp.names if n not in take.names]
        raise ValueError(f"take must hold at least 3 of the databank's feature markers; missing "
                         f"{missing} (take has {list(take.names)})")
    if reference_frame == "auto":
        reference_frame = select_reference_frame(take, rigid=rigid)
    mesh = frame_mesh(devices, mesh)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=take.n_frames, unit="frame", desc="normalize")
    # Every per-frame stage runs in full fixed-size chunks (_batching): any take length reuses
    # the same compiled programs, and one chunk of solver intermediates is alive at a time.
    with frame_policy(fixed=True, mesh=mesh, progress=bar):
        try:
            return _reconstruct(take, databank, bar, rigid=rigid, nose=nose,
                                reference_frame=reference_frame, translation=translation,
                                solver=solver, constraint=constraint, key=key,
                                generations=generations,
                                offspring_per_generation=offspring_per_generation, scale=scale,
                                align=align, scale_pairs=scale_pairs,
                                performer_neutral=performer_neutral, max_gap=max_gap,
                                present=present, fp=fp, marker_map=marker_map, mix=mix,
                                ridge=ridge, symmetry=symmetry)
        finally:
            if bar is not None:
                bar.close()


def _stage(bar, name: str, total: int) -> None:
    if bar is not None:
        bar.reset(total=total)
        bar.set_description(name)


def _reconstruct(take, databank, bar, *, rigid, nose, reference_frame, translation, solver,
                 constraint, key, generations, offspring_per_generation, scale, align,
                 scale_pairs, performer_neutral, max_gap, present, fp, marker_map, mix, ridge,
                 symmetry) -> Reconstruction:
    """The body of :func:`reconstruct` (arguments checked). T-sized work runs in the stages'
    fixed-size chunks or in numpy on the host, so no program depends on the take's length."""
    t0 = time.perf_counter()
    n_frames = take.n_frames
    norm = normalize_markers(take, rigid=rigid, nose=nose, reference_frame=reference_frame,
                             translation=translation, max_gap=max_gap)
    jax.block_until_ready(norm.motion)
    n_far = norm.implausible_samples  # counted by normalize_markers (treated as missing there)
    t_norm = time.perf_counter()
    # Databank feature points the take has no marker for are NaN targets: the solvers leave them
    # out of every frame's fitness (a marker set smaller than the databank's, e.g. AnimFace).
    feature_names = fp.names
    have = np.asarray([n in take.names for n in feature_names])
    cols = np.asarray([take.index(n) if n in take.names else 0 for n in feature_names],
                      dtype=np.int64)
    model = np.asarray(fp.neutral)
    mocap_neutral = np.where(have[:, None], np.asarray(norm.stabilized)[reference_frame][cols],
                             np.nan)

    if scale is None:
        pairs = mpeg4.SCALE_PAIRS if scale_pairs is None else scale_pairs
        if isinstance(pairs, str) or not isinstance(pairs, Sequence) or any(
                isinstance(p, str) or not isinstance(p, Sequence) or len(p) != 2
                for p in pairs):
            raise ValueError(f"scale_pairs must be a sequence of (name, name) pairs, got "
                             f"{scale_pairs!r}")
        # pairs with both markers in the take and seen on the reference frame
        seen = {n for n, ok in zip(feature_names, np.isfinite(mocap_neutral).all(1)) if ok}
        pairs = [p for p in pairs if p[0] in seen and p[1] in seen]
        if not pairs:
            raise ValueError("no scale pair has both markers in the databank's feature_names and "
                             "on the take's reference frame; pass scale= or scale_pairs=")
        scale = float(scale_factor(mocap_neutral, model, pairs, names=feature_names))
    rot = align_to_databank(mocap_neutral, model) if align else np.eye(3)
    dt = np.asarray(databank.neutral).dtype
    # targets = neutral features + S R motion, on the host in blocks (float64 temporaries of
    # one block only)
    motion = np.asarray(norm.motion)
    targets = np.empty((n_frames, len(have), 3), dt)
    for b in host_blocks(n_frames):
        mo = np.where(have[None, :, None], motion[b][:, cols], np.nan)
        targets[b] = (model[None] + scale * np.einsum("ij,tmj->tmi", rot, mo)).astype(dt)
    norm_valid = np.asarray(norm.valid)
    residual, norm_status = norm.residual, device_array(norm.status)
    del norm, motion  # the stabilized markers and the motion are not kept
    release_memory(n_frames)  # free heap pages of the stage back to the OS (a long take's peak)

    _stage(bar, "solve", n_frames)
    k = databank.n_examples
    if marker_map is None and solver != "hybrid":
        # The paper's GA or exact least squares on the databank's feature vertices that the take
        # has (the solvers' unmasked fast path); the result's targets keep NaN for the others.
        solve_bank = databank
        solve_targets = targets
        if not have.all():
            solve_bank = Databank(neutral=databank.neutral, examples=databank.examples,
                                  faces=databank.faces,
                                  feature_idx=np.asarray(databank.feature_idx)[have],
                                  feature_names=tuple(present),
                                  example_names=databank.example_names)
            solve_targets = targets[:, np.flatnonzero(have)]
        if solver == "ga":
            res = ga_blend(solve_bank, solve_targets, key=key, generations=generations,
                           offspring_per_generation=offspring_per_generation,
                           **({} if constraint is None else {"constraint": constraint}))
        else:
            res = lsq_blend(solve_bank, solve_targets,
                            constraint="convex" if constraint is None else constraint)
        del solve_targets
        ok, w = np.asarray(res.valid), np.asarray(res.weights)
        fit, solver_status = np.asarray(res.fitness), np.asarray(res.status, np.int32)
        basis = databank.examples - databank.neutral[None]
        basis_names, feature_basis = databank.example_names, None
        del res
    else:
        # fit_markers: the hybrid blend (or GA / LSQ on a marker map's surface points); the
        # result is linear in per-frame coefficients of a basis of J >= K elements
        positions = None
        if solver == "hybrid":
            positions = jnp.asarray(_performer_positions(mocap_neutral, model, scale, rot), dt)
        res = fit_markers(fp, targets, solver=solver, constraint=constraint, key=key,
                          generations=generations,
                          offspring_per_generation=offspring_per_generation,
                          positions=positions, mix=mix, ridge=ridge, symmetry=symmetry)
        ok, fit = np.asarray(res.valid), np.asarray(res.fitness)
        solver_status = np.asarray(res.status, np.int32)
        basis, names = _basis(res, databank.examples - databank.neutral[None],
                              databank.neutral)
        w = _coefficients(res, np.dtype(dt))  # (T, J) host array, written once
        basis_names = databank.example_names + names[k:]
        feature_basis = np.asarray(_basis(res, fp.deltas, fp.neutral, positions)[0])
        del res
    valid = norm_valid & ok
    if not w.flags.writeable:
        w = np.array(w)
    w[~valid] = 0  # in place: no second (T, J) array
    weights = jax.device_put(w)
    fitness = np.where(valid, fit, np.full((), np.nan, fit.dtype))
    # one status per frame: why normalization failed, else what the solver did
    status = device_array(np.where(norm_valid, solver_status, np.asarray(norm_status, np.int32)))
    del w
    release_memory(n_frames)
    jax.block_until_ready(weights)
    t_solve = time.perf_counter()
    _stage(bar, "features", n_frames)
    if feature_basis is None:
        solved = blend_features(databank, weights)
    else:  # on the host (no program per take length): neutral + coefficients @ basis
        j = feature_basis.shape[0]
        wv = np.asarray(weights)
        solved = np.empty((n_frames,) + feature_basis.shape[1:], dt)
        for b in host_blocks(n_frames):
            solved[b] = model[None] + (wv[b] @ feature_basis.reshape(j, -1)).reshape(
                -1, *feature_basis.shape[1:])
        solved = jax.device_put(solved)
    targets = jax.device_put(targets)
    valid = jax.device_put(valid)
    anim = Animation(databank.neutral, databank.faces, basis, weights, take.rate,
                     basis_names=basis_names, valid=valid, markers=targets,
                     solved_markers=solved, marker_names=feature_names,
                     fitness=jax.device_put(fitness), status=status)
    performer = None
    if performer_neutral is not None:
        # cloning is linear in the displacement at every vertex: clone the K example deltas
        # once, not the T frames
        source = Mesh(databank.neutral, databank.faces)
        shapes = databank.examples
        if basis.shape[0] > k:  # hybrid: the rigid and field elements are cloned as well
            shapes = jnp.concatenate([shapes, databank.neutral[None] + basis[k:]])
        with frame_policy(fixed=False):  # J shapes, not the take's frames: no full chunks
            cloned = jnp.asarray(clone_motion(source, shapes, performer_neutral).frames)
        performer = anim.with_basis(performer_neutral.vertices,
                                    cloned - performer_neutral.vertices[None],
                                    faces=performer_neutral.faces)
    release_memory(n_frames)
    t_end = time.perf_counter()
    timings = {"normalize": t_norm - t0, "solve": t_solve - t_norm,
               "retarget": t_end - t_solve}
    return Reconstruction(animation=anim, performer=performer, fitness=anim.fitness,
                          valid=valid, targets=targets, scale=scale,
                          rotation=device_array(rot.astype(dt)),
                          reference_frame=int(reference_frame), rigid_residual=residual,
                          normalize_status=norm_status, timings=timings,
                          implausible_samples=n_far)
