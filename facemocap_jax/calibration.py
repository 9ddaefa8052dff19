"""Calibrate once, solve anywhere: :class:`Calibration`, :func:`calibrate`, save and load.

A calibration holds everything a performer's takes share: the markers and their order, the
marker map's feature points, the reference (neutral) pose, the scale ``S`` and the rotation onto
the databank (:class:`~facemocap_jax.targets.Alignment`), the solver with its fitted state
(cross-validated settings), the dense basis (the databank shapes, then the solver's corrective
layer) and, when a performer is given, that basis cloned onto the performer's face.
:func:`~facemocap_jax.reconstruct` solves any take with it and compiles nothing new.

Saved as ``.npz`` (no pickle): the arrays as members, the rest as one JSON member, with a
format name and version checked on load.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from . import mpeg4
from ._calfile import read_calibration
from ._files import _atomic_target, _write_path
from ._validate import check_instance, check_surface
from .corrective import PERFORMER_PREFIX, check_corrective, learn_corrective
from .features import FeaturePoints, MarkerMap, eyelid_vertices, feature_points
from .markers import MAX_GAP_SECONDS
from .plausibility import (
    check_extent,
    marker_extent,
    marker_fitness,
    median_residual,
    sample_frames,
)
from .refine import refine_marker_map
from .retarget import clone_motion
from .solvers import Hybrid, Solver, check_solver, coefficients, pose_remove, solver_from_settings
from .solvers._base import state_from_npz, state_to_npz
from .targets import Alignment, Targets, _subject_take, align_take
from .types import Databank, MarkerTake, Mesh

__all__ = ["Calibration", "calibrate", "save_calibration", "load_calibration"]

#: The ``format`` member of a calibration file and the layout version this library writes
#: (2: the Hybrid's rigid fields are the head pose's correction, no longer basis elements).
CALIBRATION_FORMAT = "facemocap_jax.calibration"
CALIBRATION_VERSION = 2


class Calibration(NamedTuple):
    """A performer's calibration (:func:`calibrate`): what every take of theirs shares.

    Attributes
    ----------
    alignment : Alignment
        Markers in order, rigid and nose markers, reference pose and frame, scale, rotation,
        the performer's neutral markers in the databank frame.
    features : FeaturePoints
        The databank at the markers (neutral, example deltas, marker and example names).
    solver : Solver
        The solver and its settings.
    state : NamedTuple
        The solver's fitted state (:meth:`Solver.fit`; e.g. :class:`HybridState`).
    neutral : (V, 3) float
        The databank's neutral face.
    faces : (F, 3) int
    basis : (K + E, V, 3) float
        The databank shapes' deltas, then the corrective layer (E elements).
    basis_names : tuple of str, length K + E
        The example names, then ``corrective:...``.
    feature_basis : (K + E, M, 3) float
        ``basis`` at the markers' feature points.
    performer : Mesh or None
        The performer's neutral face.
    performer_basis : (K + E, V', 3) float or None
        ``basis`` cloned onto the performer (expression cloning, Noh & Neumann).
    marker_extent : float or None
        The calibration take's :func:`~facemocap_jax.marker_extent` over ``alignment.markers``
        (take units): :func:`~facemocap_jax.reconstruct` refuses a take a power of ten away
        from it (:class:`~facemocap_jax.TakeUnitsError`). Files without it: the reference
        pose's.
    fit_residual : float or None
        The median feature-point residual of the solve of the calibration take (databank
        units, up to 1024 evenly spaced frames): a take more than 10 times above it gets a
        warning. None in files written without it.
    refine : str or None
        ``"markers"`` when :func:`calibrate` refined the marker map (``refine="markers"``),
        else None (also in files written without it).
    """

    alignment: Alignment
    features: FeaturePoints
    solver: Solver
    state: NamedTuple
    neutral: jax.Array
    faces: jax.Array
    basis: jax.Array
    basis_names: tuple
    feature_basis: np.ndarray
    performer: Mesh | None = None
    performer_basis: jax.Array | None = None
    marker_extent: float | None = None
    fit_residual: float | None = None
    refine: str | None = None

    @property
    def n_shapes(self) -> int:
        """K, the databank shapes (the first K basis elements)."""
        return len(self.features.example_names)

    @property
    def n_performer(self) -> int:
        """Shapes of a per-performer corrective (``calibrate(corrective=r)``: ``2 r``) among
        the K databank shapes."""
        return sum(n.startswith(PERFORMER_PREFIX) for n in self.features.example_names)

    def describe(self) -> str:
        """A few lines: markers in order, solver and settings, scale, reference, bank."""
        al = self.alignment
        st = {k: v for k, v in self.state._asdict().items()
              if isinstance(v, (int, float, str)) and not isinstance(v, bool)}
        lines = [
            f"calibration (format {CALIBRATION_FORMAT} v{CALIBRATION_VERSION})",
            f"  markers ({len(al.markers)}, in order): {', '.join(al.markers)}",
            f"  rigid: {', '.join(al.rigid)}; translation: "
            + ("rigid markers" if al.nose is None else f"nose tip {al.nose!r}"),
            f"  reference frame: {al.reference_frame}; scale S = {al.scale:.6g} databank units "
            f"per take unit; max gap {al.max_gap:g} s",
            f"  solver: {self.solver}",
            "  fitted: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                     for k, v in st.items()),
            f"  databank: {self.neutral.shape[0]} vertices, {self.faces.shape[0]} faces, "
            f"{self.n_shapes} shapes ({', '.join(self.features.example_names[:6])}"
            f"{', ...' if self.n_shapes > 6 else ''}), "
            f"{len(self.basis_names) - self.n_shapes} corrective elements"
            + (f"; {self.n_performer} of the shapes are a per-performer corrective "
               f"({PERFORMER_PREFIX}...)" if self.n_performer else ""),
            f"  feature points: {len(self.features.names)}",
            "  take: marker extent " + ("unknown" if self.marker_extent is None else
                                        f"{self.marker_extent:.4g} (take units)")
            + "; median residual " + ("unknown" if self.fit_residual is None else
                                      f"{self.fit_residual:.4g} (databank units)"),
            "  steps: refine " + (self.refine or "none") + "; corrective rank "
            + (f"{self.n_performer // 2} ({self.n_performer} shapes)" if self.n_performer
               else "none"),
            "  performer: " + ("none" if self.performer is None else
                               f"{self.performer.n_vertices} vertices (cloned basis)"),
        ]
        return "\n".join(lines)


def _check_inputs(take, databank, marker_map, performer_neutral):
    check_instance(take, "take", MarkerTake)
    check_instance(databank, "databank", Databank)
    check_instance(marker_map, "marker_map", MarkerMap, optional=True)
    if performer_neutral is not None:
        if not isinstance(performer_neutral, Mesh):
            raise ValueError(f"performer_neutral must be a facemocap_jax.Mesh or None, got "
                             f"{type(performer_neutral).__name__}")
        check_surface(performer_neutral.vertices, performer_neutral.faces, "performer_neutral")


def _subject(take, databank, marker_map, rigid, nose):
    """The take's labels matched to the names the calibration looks up (Vicon's
    ``Subject:Marker``, :func:`~facemocap_jax.resolve_subject`)."""
    names = (marker_map.names if isinstance(marker_map, MarkerMap) else
             databank.feature_names if isinstance(databank, Databank) else ())
    return _subject_take(take, rigid, nose, names) if isinstance(take, MarkerTake) else take


def extent_note(take: MarkerTake, cal: Calibration) -> str | None:
    """The calibration take's marker extent against the databank's feature points (the
    markers at feature points only): a warning's text when a power of ten apart
    (:func:`~facemocap_jax.plausibility.check_extent`), else None."""
    al = cal.alignment
    cols = np.asarray(al.feature_columns)
    have = [m for m, c in enumerate(cols) if c >= 0]
    return check_extent(marker_extent(take, [al.markers[cols[m]] for m in have]),
                        marker_extent(np.asarray(cal.features.neutral)[have]),
                        against="databank")


def _fit_residual(cal: Calibration, targets: np.ndarray) -> float | None:
    """The median feature-point RMS residual (databank units) of the calibration's solve of
    its own take's targets, on up to 1024 evenly spaced frames (one solver chunk)."""
    t = np.array(targets[sample_frames(targets.shape[0])])
    fp = cal.features
    sol = cal.solver.solve(cal.state, fp, t)
    coef = coefficients(sol)
    if sol.pose is not None:  # as reconstruct: the head pose's error out of the markers
        t = pose_remove(np.asarray(sol.pose), t)
    fb = np.asarray(cal.feature_basis)
    model = np.asarray(fp.neutral)
    solved = model[None] + (coef.astype(model.dtype) @ fb.reshape(fb.shape[0], -1)
                            ).reshape(-1, *model.shape)
    return median_residual(marker_fitness(solved, t), sol.valid)


def _calibrate(take, databank, *, rigid, marker_map, solver, nose, reference_frame, scale,
               scale_pairs, align, performer_neutral, max_gap, progress, checks=True
               ) -> tuple[Calibration, Targets]:
    """:func:`calibrate`, also returning the calibration take's targets (reconstruct's one
    call solves them without normalizing the take twice). ``checks=False``: no warning on the
    take's extent and no ``fit_residual`` (reconstruct's one call has both from its solve).
    ``take``: its labels already matched by the caller (:func:`_subject`)."""
    _check_inputs(take, databank, marker_map, performer_neutral)
    solver = check_solver(solver)
    solver.check()
    fp = feature_points(databank, marker_map)
    fp = fp._replace(neutral=np.asarray(fp.neutral), deltas=np.asarray(fp.deltas))
    al, tg = align_take(take, fp, rigid=rigid, nose=nose, reference_frame=reference_frame,
                        scale=scale, scale_pairs=scale_pairs, align=align, max_gap=max_gap,
                        progress=progress)
    dt = fp.neutral.dtype
    state = solver.fit(fp, tg.targets, al.positions.astype(dt))  # (no copy of the targets)
    neutral = np.asarray(databank.neutral)
    deltas = np.asarray(databank.examples) - neutral[None]  # on the host: no program per layer
    corr, names = solver.corrective(state, fp, neutral, deltas)
    fcorr, _ = solver.corrective(state, fp, fp.neutral, fp.deltas)
    fbasis = fp.deltas if fcorr.shape[0] == 0 else np.concatenate([fp.deltas, fcorr.astype(dt)])
    basis = jax.device_put(deltas if corr.shape[0] == 0 else
                           np.concatenate([deltas, corr.astype(deltas.dtype)]))
    del deltas, corr
    cal = Calibration(al, fp, solver, state, databank.neutral, databank.faces, basis,
                      tuple(databank.example_names) + tuple(names),
                      fbasis, marker_extent=marker_extent(take, al.markers))
    if checks:
        note = extent_note(take, cal)
        if note is not None:
            warnings.warn(note, UserWarning, stacklevel=3)
        cal = cal._replace(fit_residual=_fit_residual(cal, tg.targets))
    if performer_neutral is not None:
        cal = _with_performer(cal, performer_neutral)
    return cal, tg


def _with_performer(cal: Calibration, performer: Mesh) -> Calibration:
    """Clone the basis onto the performer: cloning is linear in the displacement at every
    vertex, so the K + E basis elements are cloned once, not the frames."""
    source = Mesh(cal.neutral, cal.faces)
    shapes = np.asarray(cal.neutral)[None] + np.asarray(cal.basis)  # host: no program per J
    cloned = np.asarray(clone_motion(source, shapes, performer).frames)
    return cal._replace(performer=performer, performer_basis=jax.device_put(
        cloned - np.asarray(performer.vertices, cloned.dtype)[None]))


#: The ridge of :func:`refine_marker_map`'s inner solve, kept by a refined calibration's hybrid.
REFINE_RIDGE = 0.01


def _refined_map(take, databank, marker_map, **kw) -> MarkerMap:
    """:func:`refine_marker_map` from ``marker_map`` (default: the feature vertices), the
    eyelids excluded when the databank has blink examples."""
    if marker_map is None:
        marker_map = MarkerMap.from_vertex_ids(databank.feature_names,
                                               np.asarray(databank.feature_idx))
    blinks = {"eyeBlink_L", "eyeBlink_R"} <= set(databank.example_names)
    exclude = eyelid_vertices(databank) if blinks else None
    return refine_marker_map(take, databank, marker_map, exclude=exclude, ridge=REFINE_RIDGE,
                             **kw).marker_map


def calibrate(take: MarkerTake, databank: Databank, *, rigid: Sequence[str] = mpeg4.HEAD_MARKERS,
              marker_map: MarkerMap | None = None, solver: Solver | None = None,
              nose: str | None = None, reference_frame: int | str = "auto",
              scale_pairs=None, scale: float | None = None, align: bool = True,
              performer_neutral: Mesh | None = None, max_gap: float = MAX_GAP_SECONDS,
              refine: str | None = None, corrective: int | None = None,
              progress=None) -> Calibration:
    """Calibrate a performer on one take (typically a range-of-motion take).

    Parameters
    ----------
    take : MarkerTake
        Must hold the rigid markers and at least 3 of the feature markers (by name). Feature
        points with no marker in the take are left out (a smaller marker set works).
    databank : Databank
        Consistent-topology examples.
    rigid : sequence of str
        Three or more rigid head markers (default the MPEG-4 head jig).
    marker_map : MarkerMap, optional
        Where each marker sits on the databank face (:func:`~facemocap_jax.marker_map`, e.g.
        :func:`~facemocap_jax.animface_ict_map`); default the databank's ``feature_idx``.
    solver : Solver, optional
        Default :class:`~facemocap_jax.Hybrid` (cross-validated on this take); the paper:
        ``fm.GA(key=...)`` with ``nose=fm.mpeg4.NOSE_TIP``.
    nose : str, optional
        The nose-tip marker of the paper's translation rule (the nose tip is put back on the
        reference's); default None: the rigid markers' least-squares translation (better for
        takes whose nose tip moves).
    reference_frame : int or "auto"
        The neutral frame; ``"auto"`` picks the frame that best fits the databank's neutral
        when it clearly beats the take's rest pose (:func:`~facemocap_jax.select_neutral_frame`).
    scale_pairs : sequence of (name, name), optional
        Marker pairs of eq. 1 (default :data:`mpeg4.SCALE_PAIRS`; AnimFace:
        ``fm.ANIMFACE_SCALE_PAIRS``).
    scale : float, optional
        Override ``S`` (databank units per take unit).
    align : bool
        Rotate the take onto the databank's neutral (Kabsch on the reference frame); False
        assumes the take's axes are the databank's (as in the paper).
    performer_neutral : Mesh, optional
        The performer's neutral face: the basis is cloned onto it once.
    max_gap : float
        Seconds of missing rigid markers bridged by interpolating the head pose.
    refine : {None, "markers"}
        ``"markers"``: first move each marker's point on the databank face so the databank
        explains this take's motion best (:func:`~facemocap_jax.refine_marker_map`, from
        ``marker_map`` or the databank's feature vertices; the eyelids, where no skin marker
        sits, are left out when the databank has ``eyeBlink_L``/``_R`` examples). A
        :class:`~facemocap_jax.Hybrid` with ``ridge=None`` then gets the refinement's ridge
        (0.01) instead of one cross-validated on the take the points were fitted to (which picks
        too small a one). Worth it on a range-of-motion take; docs/evaluation.md measures it
        on takes it was not refined on.
    corrective : int, optional
        ``r``: first learn a rank-``r`` per-performer correction of the bank from this take
        (:func:`~facemocap_jax.learn_corrective`, with the refined map when ``refine`` is
        given) and calibrate on the augmented bank (``K + 2 r`` shapes, named
        ``performer:pc<i>+`` / ``-``; not ARKit curves). Default None: the bank as given.
        docs/evaluation.md measures it on takes it was not learned on.
    progress : object with ``update(n)``, optional

    Returns
    -------
    Calibration
    """
    if refine is not None and refine != "markers":
        raise ValueError(f"refine must be None or 'markers', got {refine!r}")
    take = _subject(take, databank, marker_map, rigid, nose)
    if corrective is not None:
        if isinstance(corrective, bool) or not isinstance(corrective, (int, np.integer)) \
                or corrective < 1:
            raise ValueError(f"corrective must be None or an int >= 1 (the rank), got "
                             f"{corrective!r}")
        _check_inputs(take, databank, marker_map, performer_neutral)
        check_corrective(take, databank, marker_map, int(corrective), name="corrective")
    if refine is not None:
        _check_inputs(take, databank, marker_map, performer_neutral)
        marker_map = _refined_map(take, databank, marker_map, rigid=rigid, nose=nose,
                                  reference_frame=reference_frame, scale_pairs=scale_pairs,
                                  max_gap=max_gap)
        solver = check_solver(solver)
        if isinstance(solver, Hybrid) and solver.ridge is None:
            # points fitted to this take's motion make the cross-validation on the same take
            # choose too small a ridge (docs/evaluation.md): keep the refinement's own
            solver = eqx.tree_at(lambda h: h.ridge, solver, REFINE_RIDGE,
                                 is_leaf=lambda x: x is None)
    if corrective is not None:
        databank = learn_corrective(take, databank, rank=int(corrective), marker_map=marker_map,
                                    rigid=rigid, nose=nose, reference_frame=reference_frame,
                                    scale_pairs=scale_pairs, scale=scale, align=align,
                                    max_gap=max_gap).databank
    return _calibrate(take, databank, rigid=rigid, marker_map=marker_map, solver=solver,
                      nose=nose, reference_frame=reference_frame, scale=scale,
                      scale_pairs=scale_pairs, align=align, performer_neutral=performer_neutral,
                      max_gap=max_gap, progress=progress)[0]._replace(refine=refine)


# ----------------------------------------------------------------------------------------------
# files


def save_calibration(calibration: Calibration, path) -> None:
    """Write a calibration as ``.npz`` (atomically; no pickle).

    Parameters
    ----------
    calibration : Calibration
    path : str or os.PathLike
        Destination, ``.npz``.
    """
    check_instance(calibration, "calibration", Calibration)
    p = _write_path(path)
    if p.suffix.lower() != ".npz":
        raise ValueError(f"path must end in .npz, got {str(path)!r}")
    c = calibration
    al = c.alignment
    arrays, state_meta = state_to_npz(c.state, "state.")
    arrays.update({
        "alignment.reference": np.asarray(al.reference), "alignment.rotation": al.rotation,
        "alignment.feature_columns": al.feature_columns, "alignment.positions": al.positions,
        "features.neutral": np.asarray(c.features.neutral),
        "features.deltas": np.asarray(c.features.deltas),
        "neutral": np.asarray(c.neutral), "faces": np.asarray(c.faces),
        "basis": np.asarray(c.basis), "feature_basis": np.asarray(c.feature_basis)})
    if c.performer is not None:
        arrays.update({"performer.vertices": np.asarray(c.performer.vertices),
                       "performer.faces": np.asarray(c.performer.faces),
                       "performer.basis": np.asarray(c.performer_basis)})
    meta = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION,
            "alignment": {"markers": list(al.markers), "rigid": list(al.rigid), "nose": al.nose,
                          "reference_frame": al.reference_frame, "scale": al.scale,
                          "max_gap": al.max_gap},
            "features": {"names": list(c.features.names),
                         "example_names": list(c.features.example_names)},
            "solver": {"name": c.solver.name, "settings": c.solver.settings()},
            "state": state_meta, "basis_names": list(c.basis_names),
            # optional (files written before them read as v2 too): the take checks' references
            "take": {"marker_extent": _number(c.marker_extent),
                     "fit_residual": _number(c.fit_residual)},
            "steps": {"refine": c.refine}}  # optional too (v2 files without it: none)
    arrays["meta.json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    with _atomic_target(p) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def load_calibration(path) -> Calibration:
    """Read a calibration written by :func:`save_calibration`.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.npz`` calibration file (read without pickle).

    Returns
    -------
    Calibration

    Raises
    ------
    CalibrationFormatError
        (a ``ValueError``) Not a calibration file, one of another layout version, or a damaged
        or inconsistent one: one line naming the file and the field (every invariant the solve
        relies on is checked before anything is built; only the members the layout names are
        read, their sizes checked first: ``facemocap_jax/_calfile.py``).
    """
    from ._files import _read_path

    p = _read_path(path, "calibration file")
    z, meta = read_calibration(p, CALIBRATION_FORMAT, CALIBRATION_VERSION)
    a = meta["alignment"]
    al = Alignment(tuple(a["markers"]), tuple(a["rigid"]), a["nose"], z["alignment.reference"],
                   int(a["reference_frame"]), float(a["scale"]), z["alignment.rotation"],
                   z["alignment.feature_columns"], z["alignment.positions"],
                   float(a["max_gap"]))
    fp = FeaturePoints(tuple(meta["features"]["names"]), z["features.neutral"],
                       z["features.deltas"], tuple(meta["features"]["example_names"]))
    solver = solver_from_settings(meta["solver"]["name"], meta["solver"]["settings"])
    state = state_from_npz(solver.state_type, {k: v for k, v in z.items()
                                               if k.startswith("state.")}, meta["state"],
                           "state.")
    performer = pbasis = None
    if "performer.vertices" in z:
        performer = Mesh(z["performer.vertices"], z["performer.faces"])
        pbasis = jax.device_put(z["performer.basis"])
    take = meta.get("take") if isinstance(meta.get("take"), dict) else {}
    extent, resid = (_number(take.get(k)) for k in ("marker_extent", "fit_residual"))
    if extent is None:  # written before the extent was kept: the reference pose's
        extent = _number(marker_extent(np.asarray(al.reference, np.float64)))
    return Calibration(al, fp, solver, state, jax.device_put(z["neutral"]),
                       jax.device_put(z["faces"]), jax.device_put(z["basis"]),
                       tuple(meta["basis_names"]), z["feature_basis"], performer, pbasis,
                       marker_extent=extent, fit_residual=resid,
                       refine=_refine(meta.get("steps")))


def _refine(steps) -> str | None:
    """The meta's ``steps.refine`` (``"markers"``), else None (files written before it)."""
    r = steps.get("refine") if isinstance(steps, dict) else None
    return r if r == "markers" else None


def _number(v) -> float | None:
    """A positive finite float of the file's meta, else None (an integer past float's range
    too: json reads any number of digits)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if np.isfinite(f) and f > 0 else None
