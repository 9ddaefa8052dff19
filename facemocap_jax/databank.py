"""Databank builders: the examples of surface blending from ICT-FaceKit, meshes or the synthetic face.

A :class:`~facemocap_jax.Databank` holds K consistent-topology example faces (full shapes) and the
M feature vertices that the markers map to (see :mod:`facemocap_jax.blending` for the weight
convention). The builders here only assemble arrays; files are read by
:func:`facemocap_jax.datasets.load_ict` and :func:`facemocap_jax.load_mesh`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from . import datasets, mpeg4
from ._validate import check_option
from .io import load_mesh
from .types import Databank, Mesh

__all__ = [
    "PAPER25_RECIPES",
    "databank_from_ict",
    "databank_from_meshes",
    "databank_from_synthetic",
]

#: The 25-example whole-face bank of ``databank_from_ict(bank="paper25")``: neutral, 10
#: expressions and 14 visemes (the MPEG-4 viseme classes), each a combination of ICT shapes
#: (ICT name -> weight). The paper used 11 expressions and 14 visemes of one person; ICT has no
#: tongue shape, so tongue visemes (TH, T/D, N/L) differ only by jaw and lip shapes.
PAPER25_RECIPES: dict[str, dict[str, float]] = {
    "neutral": {},
    "smile": {"mouthSmile_L": 0.8, "mouthSmile_R": 0.8, "cheekSquint_L": 0.5,
              "cheekSquint_R": 0.5},
    "laugh": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "jawOpen": 0.4, "cheekSquint_L": 0.7,
              "cheekSquint_R": 0.7, "eyeSquint_L": 0.4, "eyeSquint_R": 0.4},
    "sad": {"mouthFrown_L": 0.8, "mouthFrown_R": 0.8, "browInnerUp_L": 0.7,
            "browInnerUp_R": 0.7, "mouthShrugLower": 0.3},
    "angry": {"browDown_L": 1.0, "browDown_R": 1.0, "noseSneer_L": 0.6, "noseSneer_R": 0.6,
              "mouthPress_L": 0.5, "mouthPress_R": 0.5, "eyeSquint_L": 0.4, "eyeSquint_R": 0.4},
    "surprise": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 1.0,
                 "browOuterUp_R": 1.0, "eyeWide_L": 1.0, "eyeWide_R": 1.0, "jawOpen": 0.5},
    "fear": {"browInnerUp_L": 0.8, "browInnerUp_R": 0.8, "eyeWide_L": 0.8, "eyeWide_R": 0.8,
             "mouthStretch_L": 0.7, "mouthStretch_R": 0.7, "jawOpen": 0.2},
    "disgust": {"noseSneer_L": 1.0, "noseSneer_R": 1.0, "mouthUpperUp_L": 0.7,
                "mouthUpperUp_R": 0.7, "browDown_L": 0.4, "browDown_R": 0.4,
                "cheekSquint_L": 0.4, "cheekSquint_R": 0.4},
    "smirk_left": {"mouthSmile_L": 0.7, "mouthDimple_L": 0.5, "eyeSquint_L": 0.2,
                   "mouthLeft": 0.2},
    "eyes_closed": {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0},
    "cheek_puff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0, "mouthPress_L": 0.3,
                   "mouthPress_R": 0.3},
    "viseme_PBM": {"mouthPress_L": 0.7, "mouthPress_R": 0.7, "mouthRollLower": 0.3,
                   "mouthRollUpper": 0.3},
    "viseme_FV": {"mouthRollLower": 0.6, "mouthUpperUp_L": 0.3, "mouthUpperUp_R": 0.3,
                  "jawOpen": 0.1},
    "viseme_TH": {"jawOpen": 0.2, "mouthLowerDown_L": 0.2, "mouthLowerDown_R": 0.2,
                  "mouthUpperUp_L": 0.2, "mouthUpperUp_R": 0.2},
    "viseme_TD": {"jawOpen": 0.15, "mouthStretch_L": 0.2, "mouthStretch_R": 0.2},
    "viseme_KG": {"jawOpen": 0.3, "mouthStretch_L": 0.2, "mouthStretch_R": 0.2},
    "viseme_CH": {"mouthFunnel": 0.6, "mouthShrugUpper": 0.3, "jawOpen": 0.15},
    "viseme_SZ": {"mouthStretch_L": 0.4, "mouthStretch_R": 0.4, "mouthSmile_L": 0.2,
                  "mouthSmile_R": 0.2, "jawOpen": 0.05},
    "viseme_NL": {"jawOpen": 0.2, "mouthLowerDown_L": 0.3, "mouthLowerDown_R": 0.3},
    "viseme_R": {"mouthPucker": 0.4, "mouthFunnel": 0.3, "jawOpen": 0.1},
    "viseme_AA": {"jawOpen": 0.7, "mouthLowerDown_L": 0.3, "mouthLowerDown_R": 0.3},
    "viseme_EH": {"jawOpen": 0.35, "mouthStretch_L": 0.4, "mouthStretch_R": 0.4,
                  "mouthSmile_L": 0.2, "mouthSmile_R": 0.2},
    "viseme_IH": {"jawOpen": 0.15, "mouthSmile_L": 0.5, "mouthSmile_R": 0.5,
                  "mouthStretch_L": 0.3, "mouthStretch_R": 0.3},
    "viseme_OH": {"jawOpen": 0.45, "mouthFunnel": 0.7},
    "viseme_UU": {"mouthPucker": 1.0, "mouthFunnel": 0.3, "jawOpen": 0.1},
}


def _ict_arrays(model) -> Mapping:
    """The ICT arrays of ``ict_model``: files are read by :func:`datasets.load_ict`."""
    if model is None or isinstance(model, (str, os.PathLike)):
        model = datasets.load_ict(model)  # the npz, its ict/ folder or the data folder
    if hasattr(model, "_asdict"):  # datasets.ICTModel
        z = dict(model._asdict())
        if "face_tris" not in z and "faces" in z:
            z["face_tris"] = z["faces"]
        return z
    if isinstance(model, Mapping):
        return model
    if hasattr(model, "__dict__"):
        return {k: getattr(model, k) for k in dir(model) if not k.startswith("_")}
    raise ValueError(f"ict_model must be a path to ict_facekit_face.npz or a mapping of its "
                     f"arrays, got {type(model).__name__}")


def _feature_lookup(feature_names, feature_idx):
    if feature_idx is not None:
        idx = np.asarray(feature_idx)
        names = (tuple(feature_names) if feature_names is not None
                 else tuple(f"v{int(i)}" for i in idx))
        return idx, names
    table = getattr(mpeg4, "ICT_FEATURE_VERTICES", None)
    if table is None:
        raise ValueError("feature_idx is required: facemocap_jax.mpeg4.ICT_FEATURE_VERTICES "
                         "is not available")
    if feature_names is None:
        feature_names = mpeg4.DEFAULT_MARKERS
    missing = [n for n in feature_names if n not in table]
    if missing:
        raise ValueError(f"feature_names {missing} have no ICT vertex in "
                         f"mpeg4.ICT_FEATURE_VERTICES")
    return np.asarray([int(table[n]) for n in feature_names]), tuple(feature_names)


def databank_from_ict(ict_model, *, bank: str = "paper25", identity_coeffs=None,
                      region: str = "face", feature_names: Sequence[str] | None = None,
                      feature_idx=None, dtype=None) -> Databank:
    """A databank from the ICT-FaceKit model (``ict_facekit_face.npz``, centimetres).

    Parameters
    ----------
    ict_model : path, ``datasets.ICTModel``, mapping or None
        Path to ``ict_facekit_face.npz`` (or a folder / None: resolved by
        ``datasets.load_ict``), the result of ``datasets.load_ict``, or a mapping with the npz
        arrays (``neutral``, ``expression_names``, ``expression_deltas``,
        ``identity_deltas``, ``face_tris``, ``headneck_tris``).
    bank : {"paper25", "shapes53"}
        ``"paper25"``: 25 whole-face examples (neutral, 10 expressions, 14 visemes) made from
        the ICT shapes by ``PAPER25_RECIPES`` (use ``constraint="convex"``/``"none"``).
        ``"shapes53"``: the 53 ICT expression shapes, each ``neutral + delta`` (delta bank, use
        ``constraint="box"``).
    identity_coeffs : (<= 8,) float, optional
        ICT identity coefficients: neutral = generic neutral + sum_i c_i identity_deltas[i].
        The expression deltas are added to that neutral (as ICT-FaceKit does).
    region : {"face", "full"}
        ``"face"``: vertices [0, 9409) and ``face_tris`` (dense errors are about the face);
        ``"full"``: all 11248 kept vertices, face and head/neck triangles.
    feature_names : sequence of str, optional
        Marker names (default ``mpeg4.DEFAULT_MARKERS``), looked up in
        ``mpeg4.ICT_FEATURE_VERTICES`` unless ``feature_idx`` is given.
    feature_idx : (M,) int, optional
        Explicit feature vertex ids (overrides the lookup).
    dtype : numpy dtype, optional
        float32 (default) or float64 (with x64 enabled).

    Returns
    -------
    Databank

    Notes
    -----
    The ``paper25`` recipes (ICT shape: weight):

    ============  ===============================================================
    example       recipe
    ============  ===============================================================
    neutral       (none)
    smile         mouthSmile_L/R .8, cheekSquint_L/R .5
    laugh         mouthSmile_L/R 1, jawOpen .4, cheekSquint_L/R .7, eyeSquint_L/R .4
    sad           mouthFrown_L/R .8, browInnerUp_L/R .7, mouthShrugLower .3
    angry         browDown_L/R 1, noseSneer_L/R .6, mouthPress_L/R .5, eyeSquint_L/R .4
    surprise      browInnerUp_L/R 1, browOuterUp_L/R 1, eyeWide_L/R 1, jawOpen .5
    fear          browInnerUp_L/R .8, eyeWide_L/R .8, mouthStretch_L/R .7, jawOpen .2
    disgust       noseSneer_L/R 1, mouthUpperUp_L/R .7, browDown_L/R .4, cheekSquint_L/R .4
    smirk_left    mouthSmile_L .7, mouthDimple_L .5, eyeSquint_L .2, mouthLeft .2
    eyes_closed   eyeBlink_L/R 1
    cheek_puff    cheekPuff_L/R 1, mouthPress_L/R .3
    viseme_PBM    mouthPress_L/R .7, mouthRollLower .3, mouthRollUpper .3
    viseme_FV     mouthRollLower .6, mouthUpperUp_L/R .3, jawOpen .1
    viseme_TH     jawOpen .2, mouthLowerDown_L/R .2, mouthUpperUp_L/R .2
    viseme_TD     jawOpen .15, mouthStretch_L/R .2
    viseme_KG     jawOpen .3, mouthStretch_L/R .2
    viseme_CH     mouthFunnel .6, mouthShrugUpper .3, jawOpen .15
    viseme_SZ     mouthStretch_L/R .4, mouthSmile_L/R .2, jawOpen .05
    viseme_NL     jawOpen .2, mouthLowerDown_L/R .3
    viseme_R      mouthPucker .4, mouthFunnel .3, jawOpen .1
    viseme_AA     jawOpen .7, mouthLowerDown_L/R .3
    viseme_EH     jawOpen .35, mouthStretch_L/R .4, mouthSmile_L/R .2
    viseme_IH     jawOpen .15, mouthSmile_L/R .5, mouthStretch_L/R .3
    viseme_OH     jawOpen .45, mouthFunnel .7
    viseme_UU     mouthPucker 1, mouthFunnel .3, jawOpen .1
    ============  ===============================================================
    """
    check_option(bank, "bank", ("paper25", "shapes53"))
    check_option(region, "region", ("face", "full"))
    z = _ict_arrays(ict_model)
    for key_ in ("neutral", "expression_names", "expression_deltas", "face_tris"):
        if key_ not in z:
            raise ValueError(f"ict_model is missing the array {key_!r}")
    neutral = np.asarray(z["neutral"], np.float64)
    deltas = np.asarray(z["expression_deltas"], np.float64)
    names = [str(n) for n in np.asarray(z["expression_names"])]
    if identity_coeffs is not None:
        c = np.asarray(identity_coeffs, np.float64)
        ids = np.asarray(z["identity_deltas"], np.float64)
        if c.ndim != 1 or c.shape[0] > ids.shape[0]:
            raise ValueError(f"identity_coeffs must have shape (n <= {ids.shape[0]},), "
                             f"got {c.shape}")
        neutral = neutral + np.tensordot(c, ids[: c.shape[0]], axes=1)
    if region == "face":
        nv = 9409
        if "face_vertex_range" in z:
            nv = int(np.asarray(z["face_vertex_range"])[1])
        faces = np.asarray(z["face_tris"])
    else:
        nv = neutral.shape[0]
        if "headneck_tris" in z:
            faces = np.concatenate([np.asarray(z["face_tris"]), np.asarray(z["headneck_tris"])])
        else:  # datasets.ICTModel: head_faces = face + head-and-neck triangles
            faces = np.asarray(z["head_faces"])
    neutral = neutral[:nv]
    deltas = deltas[:, :nv]
    if bank == "shapes53":
        ex = neutral[None] + deltas
        ex_names = tuple(names)
    else:
        ex, ex_names = [], []
        for ename, recipe in PAPER25_RECIPES.items():
            shape = neutral.copy()
            for sname, wgt in recipe.items():
                shape += wgt * deltas[names.index(sname)]
            ex.append(shape)
            ex_names.append(ename)
        ex = np.stack(ex)
        ex_names = tuple(ex_names)
    idx, fnames = _feature_lookup(feature_names, feature_idx)
    dt = np.dtype(dtype) if dtype is not None else np.dtype(np.float32)
    return Databank(jnp.asarray(neutral.astype(dt)), jnp.asarray(ex.astype(dt)), faces, idx,
                    fnames, ex_names)


def databank_from_meshes(folder_or_paths, *, neutral=None, feature_idx,
                         feature_names: Sequence[str] | None = None, include_neutral: bool = True,
                         dtype=None) -> Databank:
    """A databank from consistent meshes on disk (read by :func:`facemocap_jax.load_mesh`).

    Parameters
    ----------
    folder_or_paths : path or sequence of paths
        A folder (every ``.obj``/``.ply``/``.off``/``.stl`` file in it, sorted by name) or a list
        of mesh files. All must share one topology (vertex count and faces).
    neutral : path, str, int or Mesh, optional
        The neutral face: a path, a file stem among the files, an index into them or a
        :class:`Mesh` (named ``"neutral"``). Default: the file whose stem is ``"neutral"``.
    feature_idx : (M,) int
        Feature vertex ids.
    feature_names : sequence of str, optional
        Default ``("f0", "f1", ...)``.
    include_neutral : bool
        Also put the neutral face in the examples (first), so convex blends can reach it.
    dtype : numpy dtype, optional
        float32 (default) or float64.

    Returns
    -------
    Databank
        Example names are the file stems.
    """
    if isinstance(folder_or_paths, (str, os.PathLike)) and Path(folder_or_paths).is_dir():
        folder = Path(folder_or_paths)
        paths = sorted(p for p in folder.iterdir()
                       if p.suffix.lower() in (".obj", ".ply", ".off", ".stl"))
    elif isinstance(folder_or_paths, (str, os.PathLike)):
        raise ValueError(f"folder_or_paths {str(folder_or_paths)!r} is not a folder")
    else:
        paths = [Path(p) for p in folder_or_paths]
    if not paths:
        raise ValueError(f"folder_or_paths holds no mesh files, got {folder_or_paths!r}")
    stems = [p.stem for p in paths]
    if isinstance(neutral, Mesh):
        paths = [neutral] + paths
        stems = ["neutral"] + stems
        ni = 0
    elif neutral is None:
        if "neutral" not in stems:
            raise ValueError("neutral must name the neutral mesh: no file called 'neutral.*' "
                             f"among {stems}")
        ni = stems.index("neutral")
    elif isinstance(neutral, int):
        if not -len(paths) <= neutral < len(paths):
            raise ValueError(f"neutral index must be in [0, {len(paths)}), got {neutral}")
        ni = neutral % len(paths)
    elif str(neutral) in stems:
        ni = stems.index(str(neutral))
    else:
        np_ = Path(neutral)
        if not np_.is_file():
            raise ValueError(f"neutral {str(neutral)!r} is neither a file nor one of {stems}")
        paths = [np_] + paths
        stems = [np_.stem] + stems
        ni = 0

    def load(p):
        if isinstance(p, Mesh):
            m = p
        elif not p.is_file():
            raise ValueError(f"mesh file {str(p)!r} does not exist")
        else:
            m = load_mesh(p)
        return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)

    nv, nf = load(paths[ni])
    shapes, names = [], []
    for i, p in enumerate(paths):
        if i == ni:
            if include_neutral:
                shapes.insert(0, nv)
                names.insert(0, stems[i])
            continue
        v, f = load(p)
        if v.shape != nv.shape or f.shape != nf.shape or not np.array_equal(f, nf):
            raise ValueError(f"mesh {str(p)!r} has another topology than the neutral "
                             f"{str(paths[ni])!r}: {v.shape[0]} vertices / {f.shape[0]} faces, "
                             f"expected {nv.shape[0]} / {nf.shape[0]} with identical faces")
        shapes.append(v)
        names.append(stems[i])
    if not shapes:
        raise ValueError("the databank needs at least one example (got only the neutral mesh "
                         "with include_neutral=False)")
    idx = np.asarray(feature_idx)
    if feature_names is None:
        feature_names = tuple(f"f{i}" for i in range(idx.shape[0]))
    dt = np.dtype(dtype) if dtype is not None else np.dtype(np.float32)
    return Databank(jnp.asarray(nv.astype(dt)), jnp.asarray(np.stack(shapes).astype(dt)), nf,
                    idx, tuple(feature_names), tuple(names))


def databank_from_synthetic(face=None, *, feature_names: Sequence[str] | None = None,
                            include_neutral: bool = True) -> Databank:
    """A databank from ``facemocap_jax.datasets.synthetic_face()`` (or a compatible tuple).

    Parameters
    ----------
    face : object, optional
        The result of ``datasets.synthetic_face()`` (default: call it). It must provide the
        neutral ``Mesh``, the expression full shapes ``(K, V, 3)`` (or a name -> shape mapping)
        and a ``feature_vertices`` mapping name -> vertex id, either as attributes
        (``neutral``, ``expressions``, ``feature_vertices``, optional ``expression_names``) or
        as a 3-tuple in that order.
    feature_names : sequence of str, optional
        Subset/order of the feature points (default ``mpeg4.DEFAULT_MARKERS`` when the face has
        them all, else every feature vertex in mapping order).
    include_neutral : bool
        Put the neutral face first in the examples.

    Returns
    -------
    Databank
    """
    if face is None:
        face = datasets.synthetic_face()
    if isinstance(face, tuple) and not hasattr(face, "_fields"):
        mesh, expr, fv = face[:3]
        enames = None
    else:
        get = face.get if isinstance(face, Mapping) else (lambda k, d=None: getattr(face, k, d))
        mesh = get("neutral")
        expr = get("expressions")
        if expr is None:
            expr = get("expression_shapes")
        fv = get("feature_vertices")
        enames = get("expression_names")
    if mesh is None or expr is None or fv is None:
        raise ValueError("face must provide neutral, expressions and feature_vertices")
    if isinstance(expr, Mapping):
        enames = list(expr.keys())
        expr = np.stack([np.asarray(v) for v in expr.values()])
    expr = np.asarray(expr)
    if isinstance(mesh, Mesh):
        nverts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    else:
        nverts, faces = np.asarray(mesh[0]), np.asarray(mesh[1])
    if enames is None:
        enames = [f"expression{i}" for i in range(expr.shape[0])]
    enames = [str(e) for e in enames]
    if isinstance(feature_names, str):
        raise ValueError(f"feature_names must be a sequence of names, got the string "
                         f"{feature_names!r}")
    if feature_names is None:
        default = tuple(getattr(mpeg4, "DEFAULT_MARKERS", ()))
        feature_names = default if default and all(n in fv for n in default) else list(fv)
    missing = [n for n in feature_names if n not in fv]
    if missing:
        raise ValueError(f"feature_names {missing} are not feature vertices of the face")
    idx = [int(fv[n]) for n in feature_names]
    ex = expr.astype(nverts.dtype)
    if include_neutral:
        ex = np.concatenate([nverts[None], ex])
        enames = ["neutral"] + enames
    return Databank(jnp.asarray(nverts), jnp.asarray(ex), faces, np.asarray(idx),
                    tuple(feature_names), tuple(enames))
