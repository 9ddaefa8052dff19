"""USD export and import of :class:`~facemocap_jax.Animation` as UsdSkel blend shapes (usd-core).

Layout written (see docs/usd.md)::

    /Face                 SkelRoot (the stage's defaultPrim)
      /Face/Skeleton      Skeleton, one joint "root" (identity bind / rest), SkelBindingAPI:
                          skel:animationSource -> /Face/Animation
      /Face/Animation     SkelAnimation: blendShapes (tokens), blendShapeWeights (T samples at
                          the integer time codes 0 .. T-1; invalid frames hold 0 weights)
      /Face/Mesh          Mesh: points = neutral, faceVertexCounts all 3, faceVertexIndices,
                          subdivisionScheme "none", extent; SkelBindingAPI: skel:skeleton,
                          skel:blendShapes (tokens), skel:blendShapeTargets (one per shape)
        /Face/Mesh/<tok>  BlendShape: offsets (+ pointIndices when the shape is sparse)

Stage metadata: ``upAxis`` Y, ``metersPerUnit`` from ``anim.units`` (cm -> 0.01),
``timeCodesPerSecond`` = ``framesPerSecond`` = the take's rate, start / end time codes 0 and
T - 1. The mesh also holds two custom attributes, ``facemocap:basisNames`` (the basis names as
given) and ``facemocap:valid`` (the solved frames), so that :func:`load_usd` restores both.

Weights in client range: UsdSkel weights are unbounded, but clients clamp them (Blender's
importer gives every shape key the slider range [0, 1] and evaluates the clamped value), so the
blend shapes written are those of :func:`._client_range.client_range`: an element whose
coefficients leave [0, 1] (the hybrid's signed ``corrective:*`` fields) becomes
``<name>_pos`` / ``<name>_neg`` shapes with power-of-two-scaled offsets and weights in [0, 1],
the others are written as they are; the face is the same. ``facemocap:basisNames`` holds the
names written; when any element was split, three more custom attributes record how the shapes
map back onto the animation's own basis: ``facemocap:clientRange:sourceNames`` (string[]),
``facemocap:clientRange:source`` (int[], the source element of each shape) and
``facemocap:clientRange:scale`` (double[], its signed factor: ``offsets = scale * delta`` and
``coefficient = sum of scale * weight`` over the shapes of one element).

A dense animation (``anim.offsets`` set), or ``dense=True``, cannot be blend shapes: the mesh
then holds time-sampled ``points`` (and ``extent``), one sample per frame, under an ``Xform``
``/Face`` (no skeleton).

Names: a USD identifier holds only ``[A-Za-z0-9_]`` and does not start with a digit; every basis
name becomes one (:func:`usd_name`): ``:`` -> ``__`` (``corrective:rigid_tx`` ->
``corrective__rigid_tx``), any other character outside that set -> ``_``, a leading digit (or an
empty name) gets a ``_`` prefix. Two names that map to the same token are an error. The token is
both the ``blendShapes`` entry and the BlendShape prim's name.

Sparse shapes: a vertex is left out of a shape (``pointIndices`` lists the others) when its
delta is at most :data:`SPARSE_TOLERANCE` times the face size (the neutral's bounding-box
diagonal); ``pointIndices`` is written only when that leaves out at least a quarter of the
vertices (else every offset is written, exactly).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from .._files import _atomic_target, _read_path, _write_path
from .._validate import check_positive, default_float
from ..types import CORRECTIVE, DEFAULT_CHUNK, Animation, _check_animation
from ._client_range import client_range
from ._common import MeshFormatError
from ._usd_scan import _error, check_used_layers, scan_layers, tf_message

__all__ = ["save_usd", "load_usd", "usd_name", "SPARSE_TOLERANCE", "USD_SUFFIXES"]

#: A vertex whose delta is at most this times the face size is left out of a sparse shape.
SPARSE_TOLERANCE = 1e-6
#: The suffixes :func:`save_usd` writes: ``.usda`` text, ``.usdc`` and ``.usd`` crate (binary).
USD_SUFFIXES = (".usd", ".usda", ".usdc")

_METERS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
_ROOT, _MESH, _SKEL, _ANIM = "/Face", "/Face/Mesh", "/Face/Skeleton", "/Face/Animation"
_NAMES_ATTR, _VALID_ATTR = "facemocap:basisNames", "facemocap:valid"
_CR_NAMES, _CR_SOURCE, _CR_SCALE = ("facemocap:clientRange:sourceNames",
                                    "facemocap:clientRange:source", "facemocap:clientRange:scale")
_SPARSE_KEEP = 0.75  # pointIndices only when it leaves out at least 1 - this of the vertices
_BAD = re.compile(r"[^A-Za-z0-9_]")


def _pxr():
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt
    except ImportError:  # pragma: no cover - usd-core is in the test extra
        raise ImportError("USD files need usd-core: pip install usd-core (or the "
                          "facemocap_jax[usd] extra)") from None
    return Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt


# ----------------------------------------------------------------------------------------------
# names


def usd_name(name: str) -> str:
    """The USD identifier (BlendShape prim name and ``blendShapes`` token) of a basis name.

    Parameters
    ----------
    name : str
        A basis name, e.g. ``"corrective:rigid_tx"``, ``"3 mouth"`` or ``"bouche_fermée"``.

    Returns
    -------
    str
        ``:`` -> ``__``, every other character outside ``[A-Za-z0-9_]`` -> ``_``, and a ``_``
        prefix when the result would start with a digit or be empty:
        ``"corrective__rigid_tx"``, ``"_3_mouth"``, ``"bouche_ferm_e"``.

    Examples
    --------
    >>> from facemocap_jax.io._usd import usd_name
    >>> usd_name("corrective:rigid_tx")
    'corrective__rigid_tx'
    """
    if not isinstance(name, str):
        raise ValueError(f"name must be a str, got {type(name).__name__}")
    out = _BAD.sub("_", name.replace(":", "__"))
    return "_" + out if not out or out[0].isdigit() else out


def _tokens(names) -> list[str]:
    toks = [usd_name(n) for n in names]
    seen: dict[str, str] = {}
    for n, t in zip(names, toks):
        if t in seen:
            raise ValueError(f"basis_names {seen[t]!r} and {n!r} map to the same USD name {t!r} "
                             "(':' -> '__', other characters outside [A-Za-z0-9_] -> '_'); "
                             "rename one of them")
        seen[t] = n
    return toks


def _unsanitize(token: str) -> str:
    """A token of a file without ``facemocap:basisNames``: only the corrective prefix maps back."""
    pre = usd_name(CORRECTIVE)
    return CORRECTIVE + token[len(pre):] if token.startswith(pre) else token


# ----------------------------------------------------------------------------------------------
# writing


def _tick(progress):
    if progress is None:
        return lambda n: None
    return progress.update if hasattr(progress, "update") else progress


def _sparse(delta: np.ndarray, tol: float) -> tuple[np.ndarray | None, np.ndarray]:
    """``(pointIndices or None, offsets)`` of one (V, 3) shape (module notes)."""
    v = delta.shape[0]
    keep = np.flatnonzero(np.linalg.norm(delta, axis=1) > tol)
    if keep.size > _SPARSE_KEEP * v:
        return None, delta
    if keep.size == 0:  # an unused shape: one zero offset (importers dislike empty arrays)
        keep = np.zeros(1, np.int64)
    return keep.astype(np.int32), delta[keep]


def _stage_metadata(stage, anim: Animation, n_frames: int, UsdGeom) -> None:
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, _METERS[anim.units])
    stage.SetTimeCodesPerSecond(float(anim.rate))
    stage.SetFramesPerSecond(float(anim.rate))
    stage.SetStartTimeCode(0.0)
    stage.SetEndTimeCode(float(n_frames - 1))


def _define_mesh(stage, anim: Animation, neutral: np.ndarray, UsdGeom, Vt, Sdf):
    mesh = UsdGeom.Mesh.Define(stage, _MESH)
    faces = np.asarray(anim.faces, np.int32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(neutral))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr(UsdGeom.Mesh.ComputeExtent(Vt.Vec3fArray.FromNumpy(neutral)))
    prim = mesh.GetPrim()
    valid = prim.CreateAttribute(_VALID_ATTR, Sdf.ValueTypeNames.BoolArray, custom=True,
                                 variability=Sdf.VariabilityUniform)
    valid.Set(Vt.BoolArray.FromNumpy(np.asarray(anim.valid, bool)))
    return mesh


def _build_blend_shapes(stage, anim: Animation, tokens: list[str], chunk: int, tick) -> None:
    Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt = _pxr()
    root = UsdSkel.Root.Define(stage, _ROOT)
    stage.SetDefaultPrim(root.GetPrim())
    neutral = np.ascontiguousarray(anim.neutral, np.float32)
    mesh = _define_mesh(stage, anim, neutral, UsdGeom, Vt, Sdf)
    names = mesh.GetPrim().CreateAttribute(_NAMES_ATTR, Sdf.ValueTypeNames.StringArray,
                                           custom=True, variability=Sdf.VariabilityUniform)
    names.Set(list(anim.basis_names))

    size = float(np.linalg.norm(neutral.max(0) - neutral.min(0)))
    basis = np.asarray(anim.basis, np.float32)
    targets = []
    for k, tok in enumerate(tokens):
        shape = UsdSkel.BlendShape.Define(stage, f"{_MESH}/{tok}")
        idx, off = _sparse(basis[k], SPARSE_TOLERANCE * size)
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(off)))
        if idx is not None:
            shape.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(idx))
        targets.append(shape.GetPath())

    skel = UsdSkel.Skeleton.Define(stage, _SKEL)
    skel.CreateJointsAttr(["root"])
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    anim_prim = UsdSkel.Animation.Define(stage, _ANIM)
    anim_prim.CreateBlendShapesAttr(tokens)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets(
        [anim_prim.GetPath()])
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateBlendShapesAttr(tokens)
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)

    weights = anim_prim.CreateBlendShapeWeightsAttr()
    coeff = np.asarray(anim.coefficients, np.float32)
    valid = np.asarray(anim.valid, bool)
    for a in range(0, anim.n_frames, chunk):
        block = np.where(valid[a:a + chunk, None], coeff[a:a + chunk], np.float32(0))
        for i, row in enumerate(np.ascontiguousarray(block, np.float32)):
            weights.Set(Vt.FloatArray.FromNumpy(row), Usd.TimeCode(a + i))
        tick(block.shape[0])


def _client_range_record(prim, source_names, cr, Sdf, Vt) -> None:
    """How the blend shapes map onto the animation's own basis (``_client_range``): the source
    names, and per blend shape its source element and signed power-of-two scale."""
    for name, kind, value in (
            (_CR_NAMES, Sdf.ValueTypeNames.StringArray, list(source_names)),
            (_CR_SOURCE, Sdf.ValueTypeNames.IntArray, Vt.IntArray.FromNumpy(
                cr.source.astype(np.int32))),
            (_CR_SCALE, Sdf.ValueTypeNames.DoubleArray, Vt.DoubleArray.FromNumpy(cr.scale))):
        prim.CreateAttribute(name, kind, custom=True, variability=Sdf.VariabilityUniform
                             ).Set(value)


def _build_points(stage, anim: Animation, chunk: int, tick) -> None:
    Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt = _pxr()
    root = UsdGeom.Xform.Define(stage, _ROOT)
    stage.SetDefaultPrim(root.GetPrim())
    neutral = np.ascontiguousarray(anim.neutral, np.float32)
    mesh = _define_mesh(stage, anim, neutral, UsdGeom, Vt, Sdf)
    points, extent = mesh.GetPointsAttr(), mesh.GetExtentAttr()
    for a, block in anim.iter_frames(chunk_size=chunk):
        for i, frame in enumerate(np.asarray(block, np.float32)):
            t = Usd.TimeCode(a + i)
            pts = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frame))
            points.Set(pts, t)
            extent.Set(UsdGeom.Mesh.ComputeExtent(pts), t)
        tick(block.shape[0])


def _head_rotation(root_prim, rotations, UsdGeom, Usd, Gf) -> None:
    """``xformOp:orient`` of the root, one sample per frame (identity as the default value):
    ``head_rotation[t] @ p`` (column vectors) is ``p @ R.T`` in USD's row-vector convention."""
    op = UsdGeom.Xformable(root_prim).AddOrientOp()
    op.Set(Gf.Quatf(1.0))
    for t, r in enumerate(np.asarray(rotations, np.float64)):
        q = Gf.Matrix3d(*r.T.reshape(-1).tolist()).ExtractRotation().GetQuat()
        op.Set(Gf.Quatf(q), Usd.TimeCode(t))


def _read_head_rotation(prim, times, Usd, UsdGeom, Gf) -> np.ndarray | None:
    """The (T, 3, 3) head rotation of a file written by :func:`save_usd` (its root's
    ``xformOp:orient`` samples), else None (another tool's transforms are not a head rotation)."""
    if not prim.HasAttribute(_VALID_ATTR):
        return None
    attr = prim.GetParent().GetAttribute("xformOp:orient")
    if not attr or attr.GetNumTimeSamples() == 0 or times == [None]:
        return None
    out = np.empty((len(times), 3, 3))
    for i, t in enumerate(times):
        m = Gf.Matrix3d().SetRotate(Gf.Quatd(attr.Get(Usd.TimeCode(t))))
        out[i] = np.asarray(m).T
    return out


def _verify(tmp: str, path: Path) -> None:
    """The temp file opens as a USD layer with the /Face default prim (checked before the
    rename)."""
    _, Sdf, _, _, _, _ = _pxr()
    try:
        layer = Sdf.Layer.OpenAsAnonymous(tmp)
    except Exception as err:  # noqa: BLE001 - Tf errors of a broken file
        layer, why = None, str(err).strip().splitlines()[-1:]
    else:
        why = []
    if layer is None or layer.defaultPrim != _ROOT.strip("/"):
        raise OSError(f"writing {str(path)!r} failed: the temporary file does not read back as "
                      f"a USD layer with the default prim {_ROOT!r} {why}; the destination is "
                      "unchanged")


def _save_usd(anim: Animation, path: Path, *, markers: bool = True, dense: bool = False,
              chunk_size: int = DEFAULT_CHUNK, progress=None, shapes_only: bool = False,
              correctives: bool = True, **_) -> list[Path]:
    """The registry's writer (``.usd``, ``.usda``, ``.usdc``); see :func:`save_usd`.

    ``markers`` is accepted and unused (the markers are not written to USD). ``dense=True``
    writes time-sampled points instead of blend shapes.
    """
    del markers
    Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt = _pxr()
    ext = path.suffix.lower()
    if ext not in USD_SUFFIXES:
        raise ValueError(f"path must end in one of {', '.join(USD_SUFFIXES)}, got {str(path)!r}")
    for flag, name in ((shapes_only, "shapes_only"), (correctives, "correctives"),
                       (dense, "dense")):
        if not isinstance(flag, (bool, np.bool_)):
            raise ValueError(f"{name} must be a bool, got {type(flag).__name__}")
    chunk = check_positive(chunk_size, "chunk_size", integer=True)
    if shapes_only or not correctives:
        anim = anim.shapes_only()
    points = bool(dense) or anim.offsets is not None
    source_names = anim.basis_names
    cr = None if points else client_range(anim)  # weights in [0, 1]: clients clamp to it
    if cr is not None:
        anim = cr.animation
    tokens = [] if points else _tokens(anim.basis_names)  # name errors before any work
    tick = _tick(progress)

    stage = Usd.Stage.CreateInMemory()
    _stage_metadata(stage, anim, anim.n_frames, UsdGeom)
    if points:
        _build_points(stage, anim, chunk, tick)
    else:
        _build_blend_shapes(stage, anim, tokens, chunk, tick)
        if cr.changed:
            _client_range_record(stage.GetPrimAtPath(_MESH), source_names, cr, Sdf, Vt)
    if getattr(anim, "head_rotation", None) is not None:
        _head_rotation(stage.GetPrimAtPath(_ROOT), anim.head_rotation, UsdGeom, Usd, Gf)
    args = {"format": "usdc"} if ext == ".usd" else {}
    with _atomic_target(path, lambda tmp: _verify(tmp, path)) as tmp:
        if not stage.GetRootLayer().Export(tmp, comment="facemocap_jax", args=args):
            raise OSError(f"writing {str(path)!r} failed: USD could not export the stage; the "
                          "destination is unchanged")
    return [path]


def save_usd(anim: Animation, path, *, shapes_only: bool = False, correctives: bool = True,
             dense: bool = False, chunk_size: int = DEFAULT_CHUNK, progress=None) -> list[Path]:
    """Write an animation as a USD stage of UsdSkel blend shapes (layout in docs/usd.md).

    Parameters
    ----------
    anim : Animation
        ``neutral`` (V, 3), ``faces`` (F, 3), ``basis`` (J, V, 3) -> one BlendShape each,
        ``coefficients`` (T, J) -> T time samples of ``blendShapeWeights`` (0 on invalid
        frames), ``rate`` -> time codes per second, ``units`` -> ``metersPerUnit``. An element
        whose coefficients leave [0, 1] is written as ``<name>_pos`` / ``<name>_neg`` shapes
        with weights in [0, 1] (what clients clamp to; module notes): the same face.
    path : str or os.PathLike
        ``.usda`` (text), ``.usdc`` or ``.usd`` (crate); the folder must exist. Written
        atomically (a temporary file in the folder replaces ``path`` once complete).
    shapes_only : bool, default False
        Leave out the solver's corrective layer (``corrective:...``): a pure rig animation
        (:meth:`Animation.shapes_only`).
    correctives : bool, default True
        ``False`` is the same as ``shapes_only=True``.
    dense : bool, default False
        Write time-sampled mesh ``points`` (one sample per frame) instead of blend shapes, for
        tools that read point caches only. Always so for a dense animation (``anim.offsets``
        set), which has no blend-shape form.
    chunk_size : int
        Frames per chunk (dense frames are made chunk by chunk).
    progress : callable or object with ``update(n)``, optional
        Told the number of frames written after each chunk (e.g. a ``tqdm`` bar).

    Returns
    -------
    list of pathlib.Path
        ``[path]``.

    Raises
    ------
    ValueError
        A bad argument, or two basis names that map to the same USD name (:func:`usd_name`).
    """
    anim = _check_animation(anim)
    p = _write_path(path)
    return _save_usd(anim, p, dense=dense, chunk_size=chunk_size, progress=progress,
                     shapes_only=shapes_only, correctives=correctives)


# ----------------------------------------------------------------------------------------------
# reading


_FREE_BYTES = 512 << 20  # float64 arrays a stage may declare whatever its size
_BYTES_RATIO = 64  # beyond it, bytes of float64 arrays per byte of the stage's layers at most
_MAX_FRAMES = 10_000_000
_FREE_FRAMES, _HELD = 100_000, 4  # beyond 100,000 frames, at most 4 frames per time sample


def _open_stage(p: Path, allow_external: bool = False):
    """The composed stage, after :func:`._usd_scan.scan_layers` checked its layers (replaced
    files reloaded), and the bytes its arrays may take (:func:`_declared`)."""
    Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt = _pxr()
    layer, size = scan_layers(p, allow_external, Sdf)
    try:
        stage = Usd.Stage.Open(layer)
    except Exception as err:  # noqa: BLE001 - Tf errors of a broken file
        raise _error(p, f"not a readable USD file ({tf_message(err)})") from None
    if stage is None:
        raise _error(p, "not a readable USD file")
    check_used_layers(stage, p, allow_external)
    return stage, max(_FREE_BYTES, _BYTES_RATIO * size)


def _declared(p: Path, what: str, n: int, budget: int) -> None:
    """``n`` float64 values (``what``) fit the budget of the stage's size, else an error before
    they are allocated (a few bytes of USD can declare any time range or shape count)."""
    if n * 8 > budget:
        raise _error(p, f"it declares {what}: {n} values ({n * 8} bytes as float64), more than "
                     f"the {budget} bytes a stage of its size may (is the file right?)")


def _numbers(p: Path, attr, value, width: int = 1, dtype=np.float64) -> np.ndarray:
    """``value`` of ``attr`` as an (N, width) array (N for width 1), else an error naming the
    attribute (an attribute of an unknown type holds an ``UnregisteredValue``; a scalar where
    an array belongs)."""
    if value is None:
        return np.zeros((0, width) if width > 1 else 0, dtype)
    try:
        if isinstance(value, (bool, int, float, str)) or not hasattr(value, "__len__"):
            raise TypeError
        out = np.asarray(value, dtype)
    except (TypeError, ValueError):
        raise _error(p, f"{attr.GetPath()} holds {type(value).__name__} {str(value)[:80]!r} "
                     f"where an array of numbers belongs (type {attr.GetTypeName()})") from None
    if width > 1:
        if out.size % width:
            raise _error(p, f"{attr.GetPath()} holds {out.size} numbers, not a multiple of "
                         f"{width}")
        return out.reshape(-1, width)
    return out.reshape(-1)


def _faces(p: Path, mesh, time) -> np.ndarray:
    """Triangles of a UsdGeom.Mesh: polygons fan-triangulated, left-handed winding flipped."""
    counts, idx = (_numbers(p, a, a.Get(time), dtype=np.int64) for a in (
        mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()))
    if counts.size == 0 or (counts < 3).any() or counts.sum() != idx.size:
        raise _error(p, f"mesh {mesh.GetPath()} has faceVertexCounts {counts[:8].tolist()}... "
                     f"(sum {int(counts.sum())}) and {idx.size} faceVertexIndices: need faces "
                     "of at least 3 vertices whose counts add up to the indices")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n_tri = counts - 2
    first = np.repeat(starts, n_tri)
    k = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    tri = np.stack([idx[first], idx[first + k + 1], idx[first + k + 2]], axis=1)
    if mesh.GetOrientationAttr().Get() == "leftHanded":
        tri = tri[:, ::-1]
    return tri


def _frame_times(p: Path, stage, samples, width: int, budget: int
                 ) -> tuple[list[float], float]:
    """The frames' time codes and the rate (frames per second); ``width`` float64 values are
    read per frame, within ``budget`` bytes (:func:`_declared`)."""
    tcps = stage.GetTimeCodesPerSecond()
    fps = stage.GetFramesPerSecond() if stage.HasAuthoredMetadata("framesPerSecond") else tcps
    if not (np.isfinite(tcps) and np.isfinite(fps) and tcps > 0 and fps > 0):
        raise _error(p, f"timeCodesPerSecond {tcps!r} and framesPerSecond {fps!r} must be "
                     "finite and > 0")
    step = tcps / fps
    if stage.HasAuthoredTimeCodeRange():
        a, b = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    elif len(samples):
        a, b = samples[0], samples[-1]
    else:
        return [None], fps
    if not (np.isfinite(a) and np.isfinite(b)):
        raise _error(p, f"the time codes {a!r} to {b!r} must be finite")
    n = max(int(min(np.floor((b - a) / step + 1e-9), 2 * _MAX_FRAMES)) + 1, 1)
    if n > _MAX_FRAMES or (n > _FREE_FRAMES and n > _HELD * len(samples)):
        raise _error(p, f"its time codes {a:g} to {b:g} (step {step:g}) declare {n} frames or "
                     f"more, for {len(samples)} time samples: more than {_MAX_FRAMES}, or "
                     f"than {_FREE_FRAMES} and {_HELD} frames a sample")
    _declared(p, f"{n} frames of {width} values", n * max(width, 1), budget)
    return [a + i * step for i in range(n)], fps


def _rest_time(prim, Usd, UsdGeom):
    """The default time, unless a transform op above the mesh has time samples and no default
    value (an animated transform of another tool): then its first sample's time."""
    first = None
    while prim and not prim.IsPseudoRoot():
        if prim.IsA(UsdGeom.Xformable):
            for op in UsdGeom.Xformable(prim).GetOrderedXformOps():
                attr = op.GetAttr()
                if attr.Get(Usd.TimeCode.Default()) is None and attr.GetNumTimeSamples():
                    t = attr.GetTimeSamples()[0]
                    first = t if first is None else min(first, t)
        prim = prim.GetParent()
    return Usd.TimeCode.Default() if first is None else Usd.TimeCode(first)


def _space(stage, prim, Usd, UsdGeom):
    """(3, 3) linear part and (3,) translation that take the prim's points to the file's Y-up
    world in the file's units (row vectors, as USD), at :func:`_rest_time`."""
    m = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(
        _rest_time(prim, Usd, UsdGeom)), np.float64)
    lin, move = m[:3, :3], m[3, :3]
    if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z:  # (x, y, z) -> (x, z, -y)
        up = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
        lin, move = lin @ up, move @ up
    return lin, move


def _units(stage, UsdGeom) -> tuple[str, float]:
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    for name, m in _METERS.items():
        if np.isclose(mpu, m, rtol=1e-6):
            return name, 1.0
    return "cm", mpu / _METERS["cm"]  # inches, feet, ...: scaled to centimetres


def _pick_mesh(p: Path, stage, Usd, UsdGeom, UsdSkel):
    """(mesh prim, skinning query or None, skeleton query or None): the first mesh with blend
    shapes under a SkelRoot, else the first mesh."""
    cache = UsdSkel.Cache()
    found = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdSkel.Root):
            continue
        root = UsdSkel.Root(prim)
        cache.Populate(root, Usd.PrimDefaultPredicate)
        for binding in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
            for sq in binding.GetSkinningTargets():
                if sq.HasBlendShapes() and sq.GetPrim().IsA(UsdGeom.Mesh):
                    found.append((sq.GetPrim(), sq, cache.GetSkelQuery(binding.GetSkeleton())))
    if found:
        if len(found) > 1:
            warnings.warn(f"{str(p)!r}: {len(found)} meshes have blend shapes; reading the first, "
                          f"{found[0][0].GetPath()}", stacklevel=3)
        return found[0]
    mesh = next((q for q in stage.Traverse() if q.IsA(UsdGeom.Mesh)), None)
    if mesh is None:
        raise _error(p, "the stage holds no Mesh prim")
    return mesh, None, None


def _read_shapes(p: Path, prim, sq, v: int, UsdSkel, budget: int
                 ) -> tuple[list[str], np.ndarray]:
    """Blend-shape tokens (binding order) and the (J, V, 3) scattered offsets."""
    query = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(prim))
    tokens = [str(t) for t in (sq.GetBlendShapeOrder() or [])]
    j = query.GetNumBlendShapes()
    if j != len(tokens):
        raise _error(p, f"mesh {prim.GetPath()} lists {len(tokens)} skel:blendShapes but "
                     f"{j} skel:blendShapeTargets")
    _declared(p, f"{j} blend shapes x {v} points x 3", j * v * 3, budget)
    indices = query.ComputeBlendShapePointIndices()
    basis = np.zeros((j, v, 3), np.float64)
    dropped = []
    for k in range(j):
        shape = query.GetBlendShape(k)
        if not shape.GetPrim().IsValid():
            raise _error(p, f"mesh {prim.GetPath()}: skel:blendShapeTargets[{k}] is not a prim "
                         "of the stage")
        off = _numbers(p, shape.GetOffsetsAttr(), shape.GetOffsetsAttr().Get(), 3)
        idx = np.asarray(indices[k], np.int64)
        if idx.size == 0:
            idx = np.arange(off.shape[0])
            if off.shape[0] != v:
                raise _error(p, f"blend shape {shape.GetPath()} has {off.shape[0]} offsets and "
                             f"no pointIndices; the mesh has {v} points")
        if idx.size != off.shape[0] or (idx.size and (idx.min() < 0 or idx.max() >= v)):
            raise _error(p, f"blend shape {shape.GetPath()} has {off.shape[0]} offsets for "
                         f"{idx.size} pointIndices (each in [0, {v}) needed)")
        basis[k, idx] = off
        if shape.GetInbetweens():
            dropped.append(tokens[k])
    if dropped:
        warnings.warn(f"{str(p)!r}: the inbetween shapes of {dropped} are not read (an "
                      "Animation is linear in its blend shapes)", stacklevel=3)
    return tokens, basis


def _read_weights(p: Path, stage, sq, skel_query, j: int, Usd, budget: int):
    anim_query = skel_query.GetAnimQuery() if skel_query is not None else None
    samples = anim_query.GetBlendShapeWeightTimeSamples() if anim_query else []
    times, rate = _frame_times(p, stage, samples, j, budget)
    coeff = np.zeros((len(times), j), np.float64)
    if anim_query:
        mapper = sq.GetBlendShapeMapper()
        for i, t in enumerate(times):
            w = anim_query.ComputeBlendShapeWeights(Usd.TimeCode.Default() if t is None
                                                    else Usd.TimeCode(t))
            if w is not None and len(w):
                coeff[i] = np.asarray(mapper.Remap(w) if mapper else w, np.float64)[:j]
    return coeff, times, rate


def _load_usd(p: Path, *, allow_external: bool = False) -> Animation:
    """The registry's reader (``.usd``, ``.usda``, ``.usdc``); see :func:`load_usd`. A Tf error
    while the composed stage is read (a damaged crate's value), or any other failure of a
    value the checks did not foresee, is a ``MeshFormatError`` naming the file."""
    from pxr import Tf

    try:
        return _read_usd(p, allow_external)
    except MeshFormatError:
        raise
    except Tf.ErrorException as err:
        raise _error(p, f"not a readable USD file ({tf_message(err)})") from None
    except (TypeError, ValueError, RuntimeError, IndexError, AttributeError,
            OverflowError) as err:  # what the checks above did not foresee: still one line
        raise _error(p, f"not a USD face this library can read ({type(err).__name__}: "
                     f"{str(err)[:300]})") from None


def _sample(p: Path, attr, time, v: int) -> np.ndarray:
    """The (V, 3) points of ``attr`` at ``time``: as many as the rest points."""
    x = _numbers(p, attr, attr.Get(time), 3)
    if x.shape[0] != v:
        raise _error(p, f"{attr.GetPath()} has {x.shape[0]} points at time {time.GetValue():g}, "
                     f"the mesh {v}")
    return x


def _read_usd(p: Path, allow_external: bool) -> Animation:
    Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt = _pxr()
    stage, budget = _open_stage(p, allow_external)
    prim, sq, skel_query = _pick_mesh(p, stage, Usd, UsdGeom, UsdSkel)
    mesh = UsdGeom.Mesh(prim)
    pts_attr = mesh.GetPointsAttr()
    rest = pts_attr.Get(Usd.TimeCode.Default())
    if rest is None:
        samples = pts_attr.GetTimeSamples()
        rest = pts_attr.Get(samples[0]) if samples else None
    neutral = _numbers(p, pts_attr, rest, 3)
    if len(neutral) == 0:
        raise _error(p, f"mesh {prim.GetPath()} has no points")
    v = neutral.shape[0]
    faces = _faces(p, mesh, Usd.TimeCode.Default())
    if faces.max() >= v:
        raise _error(p, f"mesh {prim.GetPath()} has face indices up to {int(faces.max())} for "
                     f"{v} points")
    lin, move = _space(stage, prim, Usd, UsdGeom)
    units, scale = _units(stage, UsdGeom)
    offsets = None
    if sq is not None:
        tokens, basis = _read_shapes(p, prim, sq, v, UsdSkel, budget)
        coeff, times, rate = _read_weights(p, stage, sq, skel_query, len(tokens), Usd, budget)
    else:
        tokens, basis = [], np.zeros((0, v, 3))
        times, rate = _frame_times(p, stage, pts_attr.GetTimeSamples(),
                                   3 * v if pts_attr.GetNumTimeSamples() else 0, budget)
        coeff = np.zeros((len(times), 0))
        if pts_attr.GetNumTimeSamples():
            offsets = np.stack([_sample(p, pts_attr, Usd.TimeCode(t), v) - neutral
                                for t in times]) @ lin * scale
    stored = prim.GetAttribute(_NAMES_ATTR).Get() if prim.HasAttribute(_NAMES_ATTR) else None
    if isinstance(stored, str) or not hasattr(stored, "__len__"):  # not a string array
        stored = None
    names = ([str(n) for n in stored] if stored is not None and len(stored) == len(tokens)
             and [usd_name(str(n)) for n in stored] == tokens else
             [_unsanitize(t) for t in tokens])
    valid = prim.GetAttribute(_VALID_ATTR).Get() if prim.HasAttribute(_VALID_ATTR) else None
    valid = None if valid is None else _numbers(p, prim.GetAttribute(_VALID_ATTR), valid,
                                                dtype=bool)
    valid = valid if valid is not None and len(valid) == len(times) else None
    head = _read_head_rotation(prim, times, Usd, UsdGeom, Gf)
    dt = default_float()
    try:
        return Animation(((neutral @ lin + move) * scale).astype(dt), faces.astype(np.int32),
                         (basis @ lin * scale).astype(dt), coeff.astype(dt), rate,
                         basis_names=names, valid=valid, units=units,
                         offsets=None if offsets is None else offsets.astype(dt),
                         head_rotation=None if head is None else head.astype(dt))
    except ValueError as err:
        raise _error(p, str(err)) from None


def load_usd(path, *, allow_external: bool = False) -> Animation:
    """Read a USD face animation: UsdSkel blend shapes, or a mesh with time-sampled points.

    Files of other tools read when they are valid UsdSkel: the first mesh with blend shapes
    under a SkelRoot (else the first mesh), its ``skel:blendShapes`` order, the bound
    SkelAnimation's weights mapped to that order by name, BlendShapes with or without
    ``pointIndices``; polygons are fan-triangulated; ``upAxis`` Z is turned to Y and the
    mesh's transform (at the default time) applied.

    Before the stage is composed every layer is opened on its own and checked
    (:mod:`facemocap_jax.io._usd_scan`): sublayers, references, payloads and value clips must
    lie in the file's folder (or below it), at most 256 layers, arcs nested at most 200 deep,
    at most 250,000 prims once composed; and what the stage declares must fit its size (time
    codes: at most 10,000,000 frames, and beyond 100,000 frames at most 4 per time sample;
    frames x weights, blend shapes x points: at most 512 MiB of float64, or 64 bytes per byte
    of the layers) before anything is allocated.

    Parameters
    ----------
    path : str or os.PathLike
        ``.usd``, ``.usda`` or ``.usdc``.
    allow_external : bool, default False
        Compose sublayers, references, payloads and value clips from other folders (or URIs)
        too; by default they are an error naming the layer and the asset, as a ``.gltf``'s
        buffer outside its folder is.

    Returns
    -------
    Animation
        ``neutral`` = the mesh's points, ``basis`` = the blend shapes' offsets (inbetweens are
        not read), ``coefficients`` (T, J) = the weights at the frames from the stage's start
        to end time code (else the weights' first to last sample), ``rate`` =
        ``framesPerSecond`` (else ``timeCodesPerSecond``), ``units`` from ``metersPerUnit``
        (other units are scaled to cm), ``basis_names`` as written by :func:`save_usd`
        (another file's tokens as they are, ``corrective__`` -> ``corrective:``). A mesh with
        time-sampled points and no blend shapes gives a dense animation (``offsets``).

    Raises
    ------
    MeshFormatError
        Not a USD file (the parser's message: file, line, column), an asset outside the folder,
        a stage that declares more than the bounds above, no mesh, or inconsistent mesh /
        blend-shape data.
    """
    p = _read_path(path, "USD file")
    if not isinstance(allow_external, (bool, np.bool_)):
        raise ValueError(f"allow_external must be a bool, got {type(allow_external).__name__}")
    return _load_usd(p, allow_external=bool(allow_external))
