"""The whole method in one call: markers -> targets -> solve -> dense, linear animation.

``reconstruct(take, calibration)`` solves a take with a :class:`~facemocap_jax.Calibration`
(:func:`~facemocap_jax.calibrate`), compiling nothing new; ``reconstruct(take, databank, ...)``
is the one call: it calibrates on the take itself, then solves it, with the same numbers.

1. the targets stage (:mod:`~facemocap_jax.targets`): head motion removed against the
   calibration's reference pose, scale ``S`` (eq. 1) and rotation onto the databank;
2. the calibration's solver (:class:`~facemocap_jax.Hybrid` by default, ``fm.GA`` the paper,
   ``fm.LSQ`` exact least squares) solves the frames into the databank shapes' weights and its
   corrective layer; the dense surface is a linear :class:`~facemocap_jax.Animation`;
3. with a performer, the same coefficients drive the calibration's cloned basis
   (:func:`~facemocap_jax.clone_motion`, Noh & Neumann).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence

import jax
import numpy as np

from . import mpeg4
from ._batching import frame_mesh
from ._memory import device_array, finite_points, host_blocks, release_memory
from ._validate import check_instance
from .calibration import Calibration, _calibrate, _subject, extent_note
from .features import MarkerMap
from .markers import MAX_GAP_SECONDS
from .plausibility import (
    check_extent,
    check_residual,
    marker_extent,
    marker_fitness,
    median_residual,
    sample_frames,
)
from .solvers import Solver, coefficients, pose_remove, pose_rotation
from .subjects import resolve_subject
from .targets import Targets, take_targets
from .types import Animation, Databank, MarkerTake, Mesh, Reconstruction, Status

__all__ = ["reconstruct", "solve_targets"]

#: Frames with fewer present markers are not solved (``Status.too_few_markers``).
MIN_MARKERS = 3


def solve_targets(calibration: Calibration, targets: Targets, rate: float, *, mesh=None,
                  progress=None) -> tuple[Animation, Animation | None]:
    """Solve a take's :class:`~facemocap_jax.targets.Targets` with a calibration (the solve
    stage of :func:`reconstruct`, for targets computed elsewhere, e.g. frame by frame).

    Parameters
    ----------
    calibration : Calibration
    targets : Targets
        From :func:`~facemocap_jax.take_targets` (or ``align_take``).
    rate : float
        Frames per second of the result.
    mesh : jax.sharding.Mesh, optional
        Shard the solve's frames over a 1-D device mesh.
    progress : object with ``update(n)``, optional

    Returns
    -------
    (animation, performer)
        The motion on the databank face, and on the performer's (None without one).
    """
    return _solve(calibration, [targets], rate, mesh=mesh, progress=progress, owned=False)


def _solve(cal: Calibration, box: list, rate: float, *, mesh=None, progress=None,
           owned: bool = True):
    """:func:`solve_targets` on the Targets in ``box`` (taken out of it: with no other
    reference, each host array is freed once its device copy exists, so a long take holds one
    copy of its (T, M, 3) and (T, J) arrays at a time). ``owned``: the targets array may be
    changed in place (the caller's Targets are not the user's)."""
    targets = box.pop()
    fp = cal.features
    t = targets.targets
    tvalid, tstatus = targets.valid, targets.status
    head = targets.head_rotation
    del targets
    n = t.shape[0]
    model = np.asarray(fp.neutral)
    dt = model.dtype
    sol = cal.solver.solve(cal.state, fp, t, mesh=mesh, progress=progress)
    present = finite_points(t).sum(1)
    enough = present >= MIN_MARKERS
    valid = tvalid & enough & np.asarray(sol.valid)
    solver_status = np.asarray(sol.status)
    pose = None if sol.pose is None else np.asarray(sol.pose)
    fb = np.asarray(cal.feature_basis)
    j = fb.shape[0]
    coef = coefficients(sol)  # one (T, J) host array (the solver's own when it gives one)
    del sol
    if coef.shape != (n, j):
        raise ValueError(f"{type(cal.solver).__name__}.solve gave coefficients of shape "
                         f"{coef.shape}; the calibration's basis needs ({n}, {j})")
    if coef.dtype != dt:
        coef = coef.astype(dt)
    coef[~valid] = 0
    if pose is not None:  # the stabilization's error: out of the markers, into the head pose
        pose = np.where(valid[:, None], pose, 0).astype(dt)
        if not owned:
            t = np.array(t)
        for b in host_blocks(n):  # the exact inverse of the solver's rigid motion
            t[b] = pose_remove(pose[b], t[b]).astype(dt)
        if head is not None:
            head = (np.asarray(head, np.float64) @ pose_rotation(pose.astype(np.float64))
                    ).astype(np.asarray(head).dtype)
    # one host array at a time: each is freed once its device copy exists (the device copy of
    # the coefficients is read back as a view for the solved markers)
    coef_d = jax.device_put(coef)
    del coef
    release_memory(n)  # the solve's chunk buffers back to the OS before the next stage
    cv = np.asarray(coef_d)
    solved = np.empty((n,) + model.shape, dt)
    fitness = np.empty(n, dt)
    flat = fb.reshape(j, -1)
    for b in host_blocks(n):  # neutral + coefficients @ basis at the markers, and its RMS
        solved[b] = model[None] + (cv[b] @ flat).reshape(-1, *model.shape)
        fitness[b] = marker_fitness(solved[b], t[b])
    del cv
    fitness[~valid] = np.nan
    status = np.where(tvalid, np.where(enough, solver_status, int(Status.too_few_markers)),
                      tstatus).astype(np.int32)
    t_d = jax.device_put(t)
    del t
    solved_d = jax.device_put(solved)
    del solved
    anim = Animation(cal.neutral, cal.faces, cal.basis, coef_d, rate,
                     basis_names=cal.basis_names, valid=jax.device_put(valid),
                     markers=t_d, solved_markers=solved_d,
                     marker_names=fp.names, fitness=jax.device_put(fitness),
                     status=device_array(status),
                     head_rotation=None if head is None else device_array(head))
    performer = None
    if cal.performer is not None:
        performer = anim.with_basis(cal.performer.vertices, cal.performer_basis,
                                    faces=cal.performer.faces)
    return anim, performer


def reconstruct(take: MarkerTake, source: Databank | Calibration, *, solver: Solver | None = None,
                rigid: Sequence[str] | None = None, marker_map: MarkerMap | None = None,
                nose: str | None = None, reference_frame: int | str = "auto",
                scale_pairs=None, performer_neutral: Mesh | None = None,
                max_gap: float | None = None, progress: bool = False,
                devices=None) -> Reconstruction:
    """Reconstruct dense facial animation from a marker take.

    Parameters
    ----------
    take : MarkerTake
        The capture.
    source : Calibration or Databank
        A :class:`~facemocap_jax.Calibration` (:func:`~facemocap_jax.calibrate` or
        :func:`~facemocap_jax.load_calibration`): the take is solved with it, compiling nothing
        new; the options below belong to the calibration and must be left out. Or a
        :class:`~facemocap_jax.Databank`: the take calibrates itself first
        (``reconstruct(take, calibrate(take, databank, **options))``, the same numbers).
    solver, rigid, marker_map, nose, reference_frame, scale_pairs, performer_neutral, max_gap
        With a databank: as in :func:`~facemocap_jax.calibrate` (default solver
        :class:`~facemocap_jax.Hybrid`; the paper: ``solver=fm.GA(key=...)``,
        ``nose=fm.mpeg4.NOSE_TIP``). ``scale``, ``align`` and the other calibration options
        are reached through ``calibrate``.
    progress : bool, default False
        Show a tqdm progress bar over the frames of each stage.
    devices : int, sequence of jax.Device or jax.sharding.Mesh, optional
        Shard the frame axis of the solve over these devices (a count of local devices, the
        devices, or a 1-D mesh, e.g. over every host's devices after
        ``jax.distributed.initialize()``); results equal the single-device ones (the GA bit
        for bit). See docs/scaling.md.

    Returns
    -------
    Reconstruction

    Notes
    -----
    Every per-frame stage runs in fixed-size chunks of frames (4096 for the normalization, 1024
    for the solvers), the last one padded with missing frames: any take length reuses the
    programs compiled for the first take, and at most one chunk of solver intermediates is
    alive at a time. What is kept is linear in ``T`` (a 1-hour take at 120 Hz with 41 markers
    stays under 2 GB; docs/scaling.md).
    """
    check_instance(take, "take", MarkerTake)
    given = {"solver": solver, "rigid": rigid, "marker_map": marker_map, "nose": nose,
             "reference_frame": None if reference_frame == "auto" else reference_frame,
             "scale_pairs": scale_pairs, "performer_neutral": performer_neutral,
             "max_gap": max_gap}
    if isinstance(source, Calibration):
        fixed = [k for k, v in given.items() if v is not None]
        if fixed:
            raise ValueError(f"{', '.join(fixed)}: fixed by the calibration; pass them to "
                             "fm.calibrate (reconstruct(take, calibration) takes only progress "
                             "and devices)")
    elif not isinstance(source, Databank):
        raise ValueError(f"source must be a facemocap_jax.Calibration or Databank, got "
                         f"{type(source).__name__}")
    mesh = frame_mesh(devices)
    notes = []
    if isinstance(source, Calibration):  # a take read in another unit: refused before any work
        take = resolve_subject(take, source.alignment.markers)
        expected = source.marker_extent
        if expected is None:
            expected = marker_extent(np.asarray(source.alignment.reference, np.float64))
        if set(source.alignment.markers) <= set(take.names):  # else take_targets names them
            note = check_extent(marker_extent(take, source.alignment.markers), expected)
            if note is not None:
                notes.append(note)
    else:
        rigid = mpeg4.HEAD_MARKERS if rigid is None else rigid
        take = _subject(take, source, marker_map, rigid, nose)  # Vicon's Subject:Marker
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=take.n_frames, unit="frame", desc="targets")
    try:
        t0 = time.perf_counter()
        if isinstance(source, Calibration):
            cal = source
            tg = take_targets(take, cal.alignment, cal.features, progress=bar)
        else:
            cal, tg = _calibrate(take, source, solver=solver,
                                 rigid=rigid, marker_map=marker_map, nose=nose,
                                 reference_frame=reference_frame, scale=None,
                                 scale_pairs=scale_pairs, align=True,
                                 performer_neutral=performer_neutral,
                                 max_gap=MAX_GAP_SECONDS if max_gap is None else max_gap,
                                 progress=bar, checks=False)
            note = extent_note(take, cal)
            if note is not None:
                notes.append(note)
        t1 = time.perf_counter()
        if bar is not None:
            bar.reset(total=take.n_frames)
            bar.set_description("solve")
        residual, nstatus, n_far = tg.rigid_residual, tg.status, tg.implausible_samples
        box = [tg]
        del tg  # _solve holds the only reference: each host array goes once copied
        anim, performer = _solve(cal, box, take.rate, mesh=mesh, progress=bar)
        release_memory(take.n_frames)
        t2 = time.perf_counter()
    finally:
        if bar is not None:
            bar.close()
    al = cal.alignment
    fit, valid = np.asarray(anim.fitness), np.asarray(anim.valid, bool)
    if isinstance(source, Calibration):
        median = median_residual(fit, valid)
        if median is not None:
            note = check_residual(median, cal.fit_residual, mm_per_unit=10.0 / al.scale)
            if note is not None:
                notes.append(note)
    else:  # the calibration's residual from this solve (calibrate's frames, not a second one)
        idx = sample_frames(fit.shape[0])
        cal = cal._replace(fit_residual=median_residual(fit[idx], valid[idx]))
    for note in notes:
        warnings.warn(note, UserWarning, stacklevel=2)
    return Reconstruction(animation=anim, performer=performer, fitness=anim.fitness,
                          valid=anim.valid, targets=anim.markers, scale=al.scale,
                          rotation=device_array(np.asarray(al.rotation, anim.neutral.dtype)),
                          reference_frame=al.reference_frame,
                          rigid_residual=device_array(residual),
                          normalize_status=device_array(nstatus),
                          timings={"targets": t1 - t0, "solve": t2 - t1},
                          implausible_samples=n_far, calibration=cal, warnings=tuple(notes))
