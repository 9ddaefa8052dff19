"""Loaders for the public test data, read from a folder laid out as ``../shared/data``.

:func:`load_ict`, :func:`load_animface`, :func:`load_facecap`, :func:`load_lee_perry_smith`.
The library ships none of it; every loader takes a path (to the file or to the data folder) and
:func:`data_dir` finds the folder. Re-exported by :mod:`facemocap_jax.datasets`.

Units are centimetres throughout (the Lee Perry-Smith scan excepted: arbitrary units as stored).
Axes: +y up, +z out of the face, +x the subject's left.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import arkit
from .._validate import check_option, float_array
from ..io._common import read_npz  # the one npz reader
from ..types import MarkerTake, Mesh

__all__ = [
    "data_dir", "ICTModel", "load_ict", "ict_identity", "load_animface", "ANIMFACE_TAKES",
    "FaceCap", "load_facecap", "facecap_to_ict_weights", "load_lee_perry_smith",
]

# --------------------------------------------------------------------------------------------
# data folder
# --------------------------------------------------------------------------------------------

_REPO = Path(__file__).resolve().parents[2]


def data_dir(path: str | os.PathLike | None = None) -> Path:
    """Find the public data folder.

    Parameters
    ----------
    path : str or path-like, optional
        Used as given when not None (it must exist).

    Returns
    -------
    folder : pathlib.Path
        ``path``; else ``$FACEMOCAP_DATA``; else ``./../shared/data`` relative to the current
        directory; else ``shared/data`` next to the repository of this package. The first that
        exists is returned (resolved).

    Raises
    ------
    FileNotFoundError
        When none of these exists, listing what was tried.
    """
    tried: list[str] = []
    candidates: list[tuple[str, Path]] = []
    _check_path(path)
    if path is not None:
        candidates.append(("path", Path(path)))
    else:
        env = os.environ.get("FACEMOCAP_DATA")
        if env:
            candidates.append(("$FACEMOCAP_DATA", Path(env)))
        candidates.append(("./../shared/data", Path.cwd() / ".." / "shared" / "data"))
        candidates.append(("the repository's sibling shared/data",
                           _REPO.parent / "shared" / "data"))
    for label, c in candidates:
        if c.is_dir():
            return c.resolve()
        tried.append(f"{label} = {c}")
    raise FileNotFoundError(
        "the facemocap data folder was not found; tried " + "; ".join(tried)
        + ". Pass the folder (laid out as shared/data: ict/, mocap/, performance/, scans/) or "
          "set FACEMOCAP_DATA.")


def _check_path(path, what: str = "path") -> None:
    if path is not None and (isinstance(path, (bytes, bytearray))
                             or not isinstance(path, (str, os.PathLike))):
        raise ValueError(f"{what} must be None, a str or an os.PathLike, got "
                         f"{type(path).__name__}")


def _resolve(path, subdir: str, filenames: Sequence[str], what: str) -> Path:
    """The data file for a loader: ``path`` itself, or ``path/<file>``, or ``path/subdir/<file>``
    (``path=None``: the :func:`data_dir` folder)."""
    _check_path(path, f"{what}: path")
    base = data_dir() if path is None else Path(path)
    if base.is_file():
        return base
    if not base.exists():
        raise FileNotFoundError(f"{what}: path {str(base)!r} does not exist; expected the file "
                                f"({' or '.join(filenames)}) or a data folder holding "
                                f"{subdir}/{filenames[0]}")
    for folder in (base, base / subdir):
        for name in filenames:
            if (folder / name).is_file():
                return folder / name
    raise FileNotFoundError(f"{what}: no {' or '.join(filenames)} in {str(base)!r} nor in "
                            f"{str(base / subdir)!r}")


def _load_npz(file: Path, keys: Sequence[str], what: str) -> dict:
    return read_npz(file, keys, ValueError, optional="*", what=what)


# --------------------------------------------------------------------------------------------
# ICT-FaceKit
# --------------------------------------------------------------------------------------------

class ICTModel(NamedTuple):
    """The ICT-FaceKit face model as stored in ``ict/ict_facekit_face.npz`` (cm).

    Attributes
    ----------
    neutral : (V, 3) float32
        Generic neutral, V = 11248 (face [0, 9409) + head and neck [9409, 11248)).
    faces : (F, 3) int32
        Face-region triangles (``face_tris``, F = 18460, all ids < 9409), outward winding.
    head_faces : (F', 3) int32
        Face plus head-and-neck triangles (F' = 22288).
    expression_names : tuple of str, length 53
        ARKit-style names with ``_L``/``_R``.
    expression_deltas : (53, V, 3) float32
        Expression shape minus neutral; full shape = ``neutral + delta``.
    identity_names : tuple of str, length 8
    identity_deltas : (8, V, 3) float32
        PCA identity modes (identity OBJ minus neutral).
    landmarks68 : (68,) int32
        Multi-PIE 68 landmark vertex ids.
    rigid_vertices : (R,) int32
        Vertex ids that ICT marks as rigid (skull), R = 910.
    face_vertex_range, narrow_face_vertex_range, headneck_vertex_range : tuple of int
        Half-open ``[start, stop)`` vertex ranges.
    face_quads : (9230, 4) int32
        The face polygons (all quads).
    source : str
        The file it was read from.
    """

    neutral: jax.Array
    faces: jax.Array
    head_faces: jax.Array
    expression_names: tuple
    expression_deltas: jax.Array
    identity_names: tuple
    identity_deltas: jax.Array
    landmarks68: jax.Array
    rigid_vertices: jax.Array
    face_vertex_range: tuple
    narrow_face_vertex_range: tuple
    headneck_vertex_range: tuple
    face_quads: jax.Array
    source: str

    def mesh(self, *, head: bool = False) -> Mesh:
        """The neutral as a :class:`Mesh` (face triangles, or face + head with ``head=True``).
        All 11248 vertices are kept either way, so vertex ids stay ICT's."""
        return Mesh(self.neutral, self.head_faces if head else self.faces)

    def expression(self, name: str) -> jax.Array:
        """The full shape (V, 3) of one expression, ``neutral + delta``."""
        if name not in self.expression_names:
            raise ValueError(f"name must be one of the ICT expression names "
                             f"{list(self.expression_names)}, got {name!r}")
        return self.neutral + self.expression_deltas[self.expression_names.index(name)]

    def ict_identity(self, coeffs) -> jax.Array:
        """Same as :func:`ict_identity` ``(self, coeffs)``."""
        return ict_identity(self, coeffs)


_ICT_KEYS = ("neutral", "face_tris", "headneck_tris", "expression_names", "expression_deltas",
             "identity_names", "identity_deltas", "landmarks68", "rigid_vertices",
             "face_vertex_range", "narrow_face_vertex_range", "headneck_vertex_range",
             "face_quads")


def load_ict(path: str | os.PathLike | None = None) -> ICTModel:
    """Load the ICT-FaceKit face model (generic neutral, 53 expressions, 8 identity modes).

    Data: ICT-FaceKit (https://github.com/ICT-VGL/ICT-FaceKit), MIT licence, Copyright (c) 2020
    USC Institute for Creative Technologies; keep ``LICENSE-ICT-FaceKit.txt`` next to the data.
    Converted to npz (deltas against the generic neutral, float32, face + head range).

    Parameters
    ----------
    path : str or path-like, optional
        ``ict_facekit_face.npz`` itself, its ``ict/`` folder or the data folder
        (default: :func:`data_dir`).

    Returns
    -------
    model : ICTModel
        Arrays as JAX arrays (float32 positions in cm, int32 ids).

    Raises
    ------
    FileNotFoundError
        No such file or folder.
    ValueError
        The file is not the expected npz (unreadable, or arrays missing).
    """
    file = _resolve(path, "ict", ("ict_facekit_face.npz",), "load_ict")
    z = _load_npz(file, _ICT_KEYS, "load_ict")
    neutral = z["neutral"]
    if neutral.ndim != 2 or neutral.shape[1] != 3:
        raise ValueError(f"load_ict: neutral in {str(file)!r} must have shape (V, 3), got "
                         f"{neutral.shape}")
    i32 = lambda a: jnp.asarray(np.asarray(a, dtype=np.int32))  # noqa: E731
    f32 = lambda a: jnp.asarray(np.asarray(a, dtype=np.float32))  # noqa: E731
    face = np.asarray(z["face_tris"], dtype=np.int32)
    head = np.concatenate([face, np.asarray(z["headneck_tris"], dtype=np.int32)], axis=0)
    rng = lambda a: tuple(int(x) for x in a)  # noqa: E731
    return ICTModel(
        neutral=f32(neutral), faces=i32(face), head_faces=i32(head),
        expression_names=tuple(str(s) for s in z["expression_names"]),
        expression_deltas=f32(z["expression_deltas"]),
        identity_names=tuple(str(s) for s in z["identity_names"]),
        identity_deltas=f32(z["identity_deltas"]),
        landmarks68=i32(z["landmarks68"]), rigid_vertices=i32(z["rigid_vertices"]),
        face_vertex_range=rng(z["face_vertex_range"]),
        narrow_face_vertex_range=rng(z["narrow_face_vertex_range"]),
        headneck_vertex_range=rng(z["headneck_vertex_range"]),
        face_quads=i32(z["face_quads"]), source=str(file))


@jax.jit
def _identity_kernel(neutral, modes, coeffs):
    lead = (1,) * (coeffs.ndim - 1)
    return neutral.reshape(lead + neutral.shape) + jnp.einsum("...k,kvc->...vc", coeffs, modes)


def ict_identity(model: ICTModel, coeffs) -> jax.Array:
    """An ICT identity: ``neutral + sum_k coeffs[k] * identity_deltas[k]``.

    Parameters
    ----------
    model : ICTModel
    coeffs : (..., n) float, n <= 8
        PCA coefficients (ICT samples them as N(0, 1)); the first n modes are used.

    Returns
    -------
    vertices : (..., V, 3) float
        float32, or float64 when x64 is enabled and ``coeffs`` is float64.
    """
    if not isinstance(model, ICTModel):
        raise ValueError(f"model must be an ICTModel (from load_ict), got {type(model).__name__}")
    c = float_array(coeffs, "coeffs", finite=True, allow_nan=False)
    n_modes = model.identity_deltas.shape[0]
    if c.ndim < 1 or not 1 <= c.shape[-1] <= n_modes:
        raise ValueError(f"coeffs must have shape (..., n) with 1 <= n <= {n_modes}, got "
                         f"{tuple(c.shape)}")
    dt = np.promote_types(c.dtype, model.neutral.dtype)
    return _identity_kernel(model.neutral.astype(dt),
                            model.identity_deltas[: c.shape[-1]].astype(dt), c.astype(dt))


# --------------------------------------------------------------------------------------------
# AnimFace markers
# --------------------------------------------------------------------------------------------

#: The AnimFace takes in the data folder (``mocap/animface_<take>MoCap.npz``).
ANIMFACE_TAKES: tuple[str, ...] = ("Cheeks", "Eyebrows", "Jaw")


def load_animface(path: str | os.PathLike | None = None, *, take: str = "Jaw") -> MarkerTake:
    """Load an AnimFace marker take (41 real facial markers, 60 Hz, cm).

    Data: Miguel Ramos Carretero, AnimFace (github.com/bigoMay/AnimFace), CC BY-SA 4.0; converted
    from the Maya scenes ``MoCapData/*MoCap.ma`` to npz. Credit the source, say it was converted,
    and share changes to the data under the same licence.

    Parameters
    ----------
    path : str or path-like, optional
        An ``animface_*MoCap.npz`` file, the ``mocap/`` folder or the data folder
        (default: :func:`data_dir`).
    take : {"Cheeks", "Eyebrows", "Jaw"}
        Which take to read when ``path`` is a folder (ignored for a file).

    Returns
    -------
    take : MarkerTake
        positions (T, 41, 3) float32 cm (no NaNs in these takes), names from the file
        (``ForeHead_M``, ...), rate from the file (60 Hz). Map the names with
        :func:`facemocap_jax.mpeg4.animface_to_mpeg4`.
    """
    _check_path(path, "load_animface: path")
    if path is None or not Path(path).is_file():
        check_option(take, "take", ANIMFACE_TAKES)
    file = _resolve(path, "mocap", (f"animface_{take}MoCap.npz",), "load_animface")
    z = _load_npz(file, ("marker_names", "markers", "frame_rate"), "load_animface")
    pos = np.asarray(z["markers"], dtype=np.float32)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise ValueError(f"load_animface: markers in {str(file)!r} must have shape (T, M, 3), got "
                         f"{pos.shape}")
    names = tuple(str(s) for s in z["marker_names"])
    return MarkerTake(pos, names, float(z["frame_rate"]))


# --------------------------------------------------------------------------------------------
# Face Cap ARKit weights
# --------------------------------------------------------------------------------------------

class FaceCap(NamedTuple):
    """A Face Cap recording: ARKit blendshape weights and head pose.

    Attributes
    ----------
    names : tuple of str, length 52
        ARKit names in the file's order (``browInnerUp``, ``browDown_L``, ... ``tongueOut``).
    weights : (T, 52) float32
        Weights in [0, 1] (quantized to 1/255).
    rate : float
        Frames per second (30).
    time_s : (T,) float
        Time of each frame in seconds.
    rotations : (T, 4) float32
        Head rotation quaternions, x, y, z, w.
    translations : (T, 3) float32
        Head translation (glb scene units).
    """

    names: tuple
    weights: jax.Array
    rate: float
    time_s: np.ndarray
    rotations: jax.Array
    translations: jax.Array

    @property
    def n_frames(self) -> int:
        return int(self.weights.shape[0])


def load_facecap(path: str | os.PathLike | None = None) -> FaceCap:
    """Load the Face Cap sample performance (235 frames of ARKit 52 weights at 30 fps).

    Data: Face Cap by Bannaflak (Niels Jansson), sample from three.js examples
    (``examples/models/gltf/facecap.glb``). No formal licence; used with the author's permission
    given with credit. For tests and benchmarks only: it is not shipped with the library.

    Parameters
    ----------
    path : str or path-like, optional
        ``facecap_performance.npz``, the ``performance/`` folder or the data folder.

    Returns
    -------
    facecap : FaceCap
    """
    file = _resolve(path, "performance", ("facecap_performance.npz",), "load_facecap")
    z = _load_npz(file, ("blendshape_names", "weights", "frame_rate", "time_s",
                         "transform_rotation_xyzw", "transform_translation"), "load_facecap")
    w = np.asarray(z["weights"], dtype=np.float32)
    names = tuple(str(s) for s in z["blendshape_names"])
    if w.ndim != 2 or w.shape[1] != len(names):
        raise ValueError(f"load_facecap: weights in {str(file)!r} must have shape (T, "
                         f"{len(names)}), got {w.shape}")
    return FaceCap(names=names, weights=jnp.asarray(w), rate=float(z["frame_rate"]),
                   time_s=np.asarray(z["time_s"], dtype=np.float64),
                   rotations=jnp.asarray(np.asarray(z["transform_rotation_xyzw"], np.float32)),
                   translations=jnp.asarray(np.asarray(z["transform_translation"], np.float32)))


def _arkit_matrix(arkit_names: Sequence[str], ict_names: Sequence[str], json_path: Path):
    """(len(arkit_names), E) float32: :func:`facemocap_jax.arkit.arkit_map`'s ``from_arkit``
    with the JSON file's ARKit -> ICT lists as the ``mapping``, rows in ``arkit_names``'
    order."""
    try:
        spec = json.loads(Path(json_path).read_text())
        mapping = {m["arkit"]: list(m["ict"]) for m in spec["mapping"] if m.get("ict")}
    except FileNotFoundError:
        raise FileNotFoundError(f"arkit_json_path {str(json_path)!r} does not exist; expected "
                                "ict/arkit_to_ict.json of the data folder") from None
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"arkit_json_path {str(json_path)!r} is not an ARKit -> ICT map "
                         f"(a JSON object with a 'mapping' list): {err}") from None
    rows = []
    for name in arkit_names:
        try:
            rows.append(arkit.NAMES.index(arkit.arkit_name(name)))
        except ValueError:
            raise ValueError(f"facecap.names must be ARKit names; {name!r} is not") from None
    try:
        amap = arkit.arkit_map(tuple(ict_names), mapping=mapping)
    except ValueError as err:
        raise ValueError(f"{str(json_path)!r} does not fit the model's expression_names: "
                         f"{err}") from None
    return amap.from_arkit.T[rows].astype(np.float32)


@jax.jit
def _matmul(w, m):
    return w @ m


def facecap_to_ict_weights(facecap: FaceCap, ict: ICTModel | Sequence[str],
                           arkit_json_path: str | os.PathLike | None = None) -> jax.Array:
    """Drive the ICT expressions with ARKit weights.

    Each ARKit weight w drives every ICT shape it maps to in ``arkit_to_ict.json`` with weight w
    (``browInnerUp`` and ``cheekPuff`` drive both ``_L`` and ``_R``; ``tongueOut`` drives
    nothing). No ICT shape is driven by two ARKit names.

    Parameters
    ----------
    facecap : FaceCap
        From :func:`load_facecap` (or any FaceCap with ARKit names).
    ict : ICTModel or sequence of str
        The model (or its ``expression_names``) that fixes the output order.
    arkit_json_path : str or path-like, optional
        The mapping file. Default: ``arkit_to_ict.json`` next to the model's npz when ``ict`` is an
        ICTModel, else ``<data_dir()>/ict/arkit_to_ict.json``.

    Returns
    -------
    weights : (T, E) float32
        E = len(expression_names) = 53, in the model's order.
    """
    if not isinstance(facecap, FaceCap):
        raise ValueError(f"facecap must be a FaceCap (from load_facecap), got "
                         f"{type(facecap).__name__}")
    if isinstance(ict, ICTModel):
        names = ict.expression_names
        default = Path(ict.source).parent / "arkit_to_ict.json"
    elif isinstance(ict, Sequence) and not isinstance(ict, str):
        names = tuple(str(n) for n in ict)
        default = None
    else:
        raise ValueError(f"ict must be an ICTModel or a sequence of expression names, got "
                         f"{type(ict).__name__}")
    if arkit_json_path is None:
        if default is None or not default.is_file():
            default = data_dir() / "ict" / "arkit_to_ict.json"
        arkit_json_path = default
    mat = _arkit_matrix(facecap.names, names, Path(arkit_json_path))
    w = float_array(facecap.weights, "facecap.weights", (None, len(facecap.names)))
    return _matmul(w, jnp.asarray(mat, dtype=w.dtype))


# --------------------------------------------------------------------------------------------
# Lee Perry-Smith scan
# --------------------------------------------------------------------------------------------

def load_lee_perry_smith(path: str | os.PathLike | None = None) -> Mesh:
    """Load the Lee Perry-Smith head scan (retopologised real scan, closed manifold mesh).

    Data: "Infinite 3D Head Scan by Lee Perry-Smith (Infinite-Realities, ir-ltd.net), CC BY 3.0;
    converted to npz/PLY (triangulated)". https://creativecommons.org/licenses/by/3.0/

    Parameters
    ----------
    path : str or path-like, optional
        ``lee_perry_smith_head.npz`` or ``.ply``, the ``scans/`` folder or the data folder.

    Returns
    -------
    mesh : Mesh
        8838 vertices (float32, **arbitrary model units as stored**, about 4-5 cm per unit;
        +y up, +z out of the face), 17672 triangles (source winding).
    """
    file = _resolve(path, "scans", ("lee_perry_smith_head.npz", "lee_perry_smith_head.ply"),
                    "load_lee_perry_smith")
    if file.suffix.lower() == ".ply":
        import trimesh

        try:
            m = trimesh.load(file, process=False, force="mesh")
        except Exception as err:
            raise ValueError(f"load_lee_perry_smith: cannot read {str(file)!r} as PLY ({err})") \
                from None
        v, f = np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)
    else:
        z = _load_npz(file, ("vertices", "triangles"), "load_lee_perry_smith")
        v, f = np.asarray(z["vertices"], np.float32), np.asarray(z["triangles"], np.int32)
    return Mesh(v, f)
