"""An embedded synthetic face and take, and loaders for the public test data (by path).

Two kinds of data:

* **Procedural** (nothing read from disk, so ``facemocap demo`` runs on a fresh machine):
  :func:`synthetic_face` builds a small head/face mesh with MPEG-4 feature vertices, head-jig
  vertices and a few expression shapes; :func:`synthetic_take` animates it with known weights and
  known rigid head motion and samples the markers.
* **Real public data**, read from a folder laid out as ``../shared/data`` (see its READMEs):
  :func:`load_ict`, :func:`load_animface`, :func:`load_facecap`, :func:`load_lee_perry_smith`.
  The library ships none of it; every loader takes a path (to the file or to the data folder) and
  :func:`data_dir` finds the folder.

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

from . import mpeg4
from ._checks import check_option, check_positive, default_float, float_array
from ._topology import vertex_normals
from .types import MarkerTake, Mesh

__all__ = [
    "data_dir", "ICTModel", "load_ict", "ict_identity", "load_animface", "ANIMFACE_TAKES",
    "FaceCap", "load_facecap", "facecap_to_ict_weights", "load_lee_perry_smith",
    "SyntheticFace", "synthetic_face", "SyntheticTake", "synthetic_take",
    "SYNTHETIC_EXPRESSIONS",
]

# --------------------------------------------------------------------------------------------
# data folder
# --------------------------------------------------------------------------------------------

_REPO = Path(__file__).resolve().parents[1]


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
    try:
        z = np.load(file, allow_pickle=False)
    except Exception as err:  # not a zip / not npz / truncated
        raise ValueError(f"{what}: cannot read {str(file)!r} as an .npz archive ({err})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{what}: cannot read {str(file)!r} as an .npz archive (it holds a "
                         "single array)")
    with z:
        have = set(z.files)
        missing = [k for k in keys if k not in have]
        if missing:
            raise ValueError(f"{what}: {str(file)!r} is not the expected file; it lacks the "
                             f"arrays {missing} (it has {sorted(have)})")
        try:
            return {k: z[k] for k in z.files}
        except Exception as err:
            raise ValueError(f"{what}: cannot read {str(file)!r} ({err})") from None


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
    try:
        spec = json.loads(Path(json_path).read_text())
        mapping = spec["mapping"]
    except FileNotFoundError:
        raise FileNotFoundError(f"arkit_json_path {str(json_path)!r} does not exist; expected "
                                "ict/arkit_to_ict.json of the data folder") from None
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"arkit_json_path {str(json_path)!r} is not an ARKit -> ICT map "
                         f"(a JSON object with a 'mapping' list): {err}") from None
    lookup = {}
    for m in mapping:
        for key in ("arkit", "arkit_api_name"):
            if key in m:
                lookup[m[key]] = list(m.get("ict", []))
    mat = np.zeros((len(arkit_names), len(ict_names)), dtype=np.float32)
    for a, name in enumerate(arkit_names):
        if name not in lookup:
            raise ValueError(f"facecap.names must be ARKit names listed in {str(json_path)!r}; "
                             f"{name!r} is not")
        for t in lookup[name]:
            if t not in ict_names:
                raise ValueError(f"ICT expression {t!r} (for ARKit {name!r} in "
                                 f"{str(json_path)!r}) is not in the model's expression_names")
            mat[a, list(ict_names).index(t)] = 1.0
    return mat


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


# --------------------------------------------------------------------------------------------
# synthetic face
# --------------------------------------------------------------------------------------------

#: Names of the procedural expressions of :func:`synthetic_face`, in order.
SYNTHETIC_EXPRESSIONS: tuple[str, ...] = (
    "jaw_open", "smile_L", "smile_R", "brow_raise", "brow_frown", "lip_pucker", "cheek_puff",
    "mouth_stretch", "lip_corners_down", "nose_wrinkle",
)


class SyntheticFace(NamedTuple):
    """A procedural face (see :func:`synthetic_face`).

    Attributes
    ----------
    neutral : Mesh
        Neutral face, (V, 3) cm and (F, 3) triangles, outward winding, open boundary.
    expressions : (K, V, 3) float
        Full expression shapes (same topology), K = len(expression_names).
    expression_names : tuple of str
    feature_vertices : dict str -> int
        Vertex id of every name in ``mpeg4.DEFAULT_MARKERS`` and ``mpeg4.HEAD_MARKERS`` (same ids
        for every identity).
    rigid_vertices : (R,) int32 numpy
        Vertices that no expression moves above the eyes (forehead top and temples): the skull.
    identity : int
    """

    neutral: Mesh
    expressions: jax.Array
    expression_names: tuple
    feature_vertices: dict
    rigid_vertices: np.ndarray
    identity: int

    @property
    def deltas(self) -> jax.Array:
        """(K, V, 3) expression minus neutral."""
        return self.expressions - self.neutral.vertices[None]

    def shape(self, weights) -> jax.Array:
        """``neutral + sum_k w_k (expression_k - neutral)`` for weights (..., K) -> (..., V, 3)."""
        w = float_array(weights, "weights")
        if w.ndim < 1 or w.shape[-1] != len(self.expression_names):
            raise ValueError(f"weights must have shape (..., {len(self.expression_names)}), got "
                             f"{tuple(w.shape)}")
        d = self.deltas
        dt = np.promote_types(w.dtype, d.dtype)
        return _identity_kernel(self.neutral.vertices.astype(dt), d.astype(dt), w.astype(dt))


# Anatomical layout in normalized front-view coordinates (X, Y) = (x / a_x, y / a_y) of the base
# ellipsoid (a_x = half width, a_y = half height; the nose tip sits at Y = 0). Left = +X.
_LAYOUT = {
    "4.1": (0.16, 0.56), "4.3": (0.40, 0.60), "4.5": (0.66, 0.52),
    "3.11": (0.21, 0.34), "3.7": (0.56, 0.33),
    "9.3": (0.0, 0.0), "9.15": (0.0, -0.14), "9.1": (0.16, -0.10),
    "5.1": (0.46, -0.16), "5.3": (0.66, 0.13),
    "8.1": (0.0, -0.29), "8.2": (0.0, -0.45), "8.3": (0.33, -0.37),
    "8.5": (0.17, -0.31), "8.7": (0.17, -0.43),
    "2.1": (0.0, -0.80), "2.10": (0.0, -0.67), "2.11": (0.20, -0.76), "2.13": (0.72, -0.50),
    "jig_top": (0.0, 0.92), "jig_left": (0.84, 0.58),
}


def _full_layout() -> dict:
    out = dict(_LAYOUT)
    for name, (x, y) in _LAYOUT.items():
        m = mpeg4.mirror_of(name)
        if m != name:
            out[m] = (-x, y)
    return out


def _wendland(r):
    """C2 Wendland function: 1 at r = 0, 0 for r >= 1, smooth."""
    r = np.clip(r, 0.0, 1.0)
    return (1.0 - r) ** 4 * (4.0 * r + 1.0)


def _smoothstep(a, b, x):
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _identity_params(identity: int) -> dict:
    p = dict(ax=7.6, ay=10.0, az=9.0, nose=1.0, chin=1.0, brow=1.0, cheek=1.0, lips=1.0)
    if identity:
        rng = np.random.default_rng(1000 + int(identity))
        p["ax"] *= rng.uniform(0.88, 1.12)
        p["ay"] *= rng.uniform(0.88, 1.12)
        p["az"] *= rng.uniform(0.9, 1.1)
        for k in ("nose", "chin", "brow", "cheek", "lips"):
            p[k] = rng.uniform(0.75, 1.3)
    return p


def _grid(n_rings: int, n_segments: int):
    """(u, v) parameters of a (n_rings + 1) x (n_segments + 1) vertex grid and its triangles."""
    u = np.linspace(-np.deg2rad(100.0), np.deg2rad(100.0), n_segments + 1)
    # elevation: asin of a uniform height, so rows are evenly spaced in height on the face
    v = np.arcsin(np.linspace(-0.86, 0.97, n_rings + 1))
    uu, vv = np.meshgrid(u, v)  # rows = rings (bottom to top), columns = segments (right to left)
    idx = np.arange(uu.size).reshape(uu.shape)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, 1:], idx[1:, :-1]
    # split each quad along alternating diagonals, mirror-symmetric about the midline
    half = n_segments // 2
    left = (np.arange(n_segments) >= half)[None, :].repeat(n_rings, 0)
    t1 = np.where(left[..., None], np.stack([a, b, c], -1), np.stack([a, b, d], -1))
    t2 = np.where(left[..., None], np.stack([a, c, d], -1), np.stack([b, c, d], -1))
    faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)], 0).astype(np.int32)
    return uu.ravel(), vv.ravel(), faces


_LAT_EXPONENT = 0.5  # superquadric exponent over latitude: a flatter profile than a sphere


def _unit_surface(u, v):
    """Unit superquadric front: (X, Y, Z), X = x / a_x etc."""
    c = np.cos(v) ** _LAT_EXPONENT
    return c * np.sin(u), np.sin(v), c * np.cos(u)


def _base_surface(u, v, p):
    """Ellipsoid front with features, in cm; returns (points (V,3), outward unit normals)."""
    X, Y, Z = _unit_surface(u, v)
    front = np.clip(np.cos(u), 0.0, 1.0)  # features fade out to the sides
    g = lambda x0, y0, sx, sy: np.exp(-0.5 * (((X - x0) / sx) ** 2 + ((Y - y0) / sy) ** 2))  # noqa
    bump = np.zeros_like(X)
    # nose: tip and bridge ridge
    bump += 1.5 * p["nose"] * g(0.0, -0.01, 0.10, 0.075)
    bump += 0.9 * p["nose"] * g(0.0, 0.16, 0.07, 0.13)
    bump += 0.5 * p["nose"] * (g(0.14, -0.08, 0.06, 0.05) + g(-0.14, -0.08, 0.06, 0.05))
    # brow ridge and eye sockets
    bump += 0.55 * p["brow"] * (g(0.36, 0.55, 0.22, 0.06) + g(-0.36, 0.55, 0.22, 0.06))
    bump -= 0.75 * (g(0.38, 0.34, 0.14, 0.07) + g(-0.38, 0.34, 0.14, 0.07))
    # cheeks (zygoma)
    bump += 0.5 * p["cheek"] * (g(0.55, 0.05, 0.16, 0.12) + g(-0.55, 0.05, 0.16, 0.12))
    # lips and a shallow mouth line, chin
    bump += 0.55 * p["lips"] * g(0.0, -0.30, 0.25, 0.045)
    bump += 0.45 * p["lips"] * g(0.0, -0.44, 0.21, 0.045)
    bump -= 0.25 * g(0.0, -0.37, 0.30, 0.018)
    bump -= 0.3 * g(0.0, -0.55, 0.17, 0.04)  # labiomental fold
    bump += 0.7 * p["chin"] * g(0.0, -0.68, 0.17, 0.08)
    # narrower jaw: pull the lower sides in
    jaw = _smoothstep(-0.2, -0.9, Y) * np.abs(X)
    pts = np.stack([p["ax"] * X * (1.0 - 0.25 * jaw), p["ay"] * Y,
                    p["az"] * Z + bump * front ** 2], axis=-1)
    return pts


def _feature_ids(u, v) -> dict:
    """Grid vertex nearest to each layout point, in normalized (X, Y) of the base ellipsoid."""
    X, Y, Z = _unit_surface(u, v)
    front = Z > 0.2
    out = {}
    for name, (x0, y0) in _full_layout().items():
        d = np.where(front, (X - x0) ** 2 + (Y - y0) ** 2, np.inf)
        out[name] = int(np.argmin(d))
    return out


def _expression_fields(pts, nrm, fv, p):
    """Displacements (K, V, 3) in cm, one per SYNTHETIC_EXPRESSIONS entry."""
    P = lambda n: pts[fv[n]]  # noqa: E731
    ax, ay = p["ax"], p["ay"]
    dist = lambda c: np.linalg.norm(pts - c[None], axis=1)  # noqa: E731
    w = lambda c, r: _wendland(dist(c) / r)[:, None]  # noqa: E731
    V = pts.shape[0]
    out = []
    # jaw open: rotate the lower face 14 degrees about a horizontal axis behind the mouth,
    # weight rising from the upper lip to the lower lip, fading towards the ears
    y_up, y_lo = P("8.1")[1], P("8.2")[1]
    wj = _smoothstep(y_up + 0.3, y_lo - 0.1 * ay, pts[:, 1]) * _smoothstep(0.95 * ax, 0.55 * ax, np.abs(pts[:, 0]))
    ang = np.deg2rad(14.0)
    piv = np.array([0.0, P("9.15")[1], 0.0])
    q = pts - piv[None]
    # chin down and back: (y, z) rotated by +ang about the x axis through the pivot
    rot = np.stack([q[:, 0], np.cos(ang) * q[:, 1] - np.sin(ang) * q[:, 2],
                    np.sin(ang) * q[:, 1] + np.cos(ang) * q[:, 2]], -1)
    out.append(wj[:, None] * (rot - q))
    # smiles: mouth corner up, out and back
    for side, s in (("8.3", 1.0), ("8.4", -1.0)):
        out.append(w(P(side), 0.33 * ax) * np.array([0.45 * s, 0.55, -0.25])[None])
    # brow raise: both brows up, fading out before the forehead top and temples
    br = 0.5 * (P("4.3") + P("4.4"))
    wb = (_smoothstep(0.8 * ax, 0.45 * ax, np.abs(pts[:, 0]))
          * _wendland(np.abs(pts[:, 1] - br[1]) / (0.22 * ay)))
    out.append(wb[:, None] * np.array([0.0, 0.75, 0.1])[None])
    # frown: inner brows down and together
    d = np.zeros((V, 3))
    for side, s in (("4.1", 1.0), ("4.2", -1.0)):
        d += w(P(side), 0.2 * ax) * np.array([-0.3 * s, -0.45, 0.1])[None]
    out.append(d)
    # pucker: lips forward and towards the midline
    mc = 0.5 * (P("8.1") + P("8.2"))
    wm = w(mc, 0.42 * ax)
    out.append(wm * np.stack([-0.35 * (pts[:, 0] - mc[0]), np.zeros(V), np.full(V, 0.8)], -1))
    # cheek puff: cheeks out along the normal
    d = np.zeros((V, 3))
    for side in ("5.1", "5.2"):
        d += w(P(side) + np.array([0.0, -0.05 * ay, 0.0]), 0.3 * ax) * 0.7 * nrm
    out.append(d)
    # mouth stretch: corners sideways
    d = np.zeros((V, 3))
    for side, s in (("8.3", 1.0), ("8.4", -1.0)):
        d += w(P(side), 0.3 * ax) * np.array([0.55 * s, -0.1, -0.15])[None]
    out.append(d)
    # lip corners down
    d = np.zeros((V, 3))
    for side in ("8.3", "8.4"):
        d += w(P(side), 0.3 * ax) * np.array([0.0, -0.5, 0.0])[None]
    out.append(d)
    # nose wrinkle: nostril wings up
    d = np.zeros((V, 3))
    for side in ("9.1", "9.2"):
        d += w(P(side), 0.2 * ax) * np.array([0.0, 0.35, 0.12])[None]
    out.append(d)
    return np.stack(out, 0)


def synthetic_face(*, identity: int = 0, n_rings: int = 44, n_segments: int = 50
                   ) -> SyntheticFace:
    """A procedural face mesh with feature vertices and expressions (nothing read from disk).

    The front of an ellipsoid (about 15.2 cm wide, 18 cm from chin to forehead top, in cm;
    +y up, +z out of the face, +x the subject's left) with a nose (bridge and tip), brow ridge,
    eye sockets, cheek bones, lips with a mouth line, a labiomental fold and a chin. A regular
    (u, v) grid, triangulated mirror-symmetrically: a manifold disc with one open boundary,
    outward winding, no degenerate triangles.

    Parameters
    ----------
    identity : int, >= 0
        0 = the reference person; other values change the proportions (width, height, depth,
        nose, chin, brow, cheeks, lips) deterministically: another person, same topology and
        the same feature vertex ids.
    n_rings, n_segments : int
        Grid rows and columns of quads (vertices: ``(n_rings + 1) * (n_segments + 1)``; the
        default gives 2295). ``n_segments`` must be even (a midline column).

    Returns
    -------
    face : SyntheticFace
        ``expressions`` (K = 10, V, 3) full shapes in the order of
        :data:`SYNTHETIC_EXPRESSIONS`: jaw open, smile left/right, brow raise, brow frown, lip
        pucker, cheek puff, mouth stretch, lip corners down, nose wrinkle. Each is a smooth,
        compactly supported displacement field (Wendland C2 / smoothstep weights), at most
        about 1-2 cm, that leaves the forehead top and temples (the head-jig vertices) and the
        nose tip (9.3) fixed, so both the jig and the nose-tip rule are exact on this face.
        Arrays are float32 (float64 when x64 is enabled).
    """
    identity = check_positive(identity, "identity", integer=True, allow_zero=True)
    n_rings = check_positive(n_rings, "n_rings", integer=True)
    n_segments = check_positive(n_segments, "n_segments", integer=True)
    if n_rings < 16 or n_segments < 16 or n_segments % 2:
        raise ValueError(f"n_rings and n_segments must be >= 16 and n_segments even, got "
                         f"n_rings={n_rings}, n_segments={n_segments}")
    p = _identity_params(identity)
    u, v, faces = _grid(n_rings, n_segments)
    pts = _base_surface(u, v, p)
    fn = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
    if np.mean(np.sum(fn * pts[faces].mean(1), axis=1)) < 0:  # make the winding outward
        faces = faces[:, ::-1].copy()
    nrm = vertex_normals(pts, faces)
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    fv = _feature_ids(u, v)
    disp = _expression_fields(pts, nrm, fv, p)
    moving = np.abs(disp).max(axis=(0, 2)) > 0
    rigid = np.flatnonzero(~moving & (pts[:, 1] > pts[fv["3.7"], 1])).astype(np.int32)
    dt = default_float()
    neutral = Mesh(jnp.asarray(pts, dtype=dt), faces)
    expr = jnp.asarray(pts[None] + disp, dtype=dt)
    order = list(mpeg4.DEFAULT_MARKERS) + list(mpeg4.HEAD_MARKERS)
    return SyntheticFace(neutral=neutral, expressions=expr,
                         expression_names=SYNTHETIC_EXPRESSIONS,
                         feature_vertices={n: fv[n] for n in order}, rigid_vertices=rigid,
                         identity=identity)


# --------------------------------------------------------------------------------------------
# synthetic take
# --------------------------------------------------------------------------------------------

class SyntheticTake(NamedTuple):
    """A synthetic marker take with its ground truth (see :func:`synthetic_take`).

    Attributes
    ----------
    take : MarkerTake
        positions (T, 35, 3) cm: ``mpeg4.DEFAULT_MARKERS + mpeg4.HEAD_MARKERS``, with head motion,
        noise and NaN for missing markers.
    weights : (T, K) float
        Ground-truth expression weights (frame 0 all zero).
    dense : (T, V, 3) float
        Ground-truth face vertices in the head frame (no head motion, no noise).
    rotations : (T, 3, 3) float
        Head rotation applied to each frame: ``markers = R @ p + t``.
    translations : (T, 3) float
    reference_frame : int
        The neutral frame (0): zero weights, identity rotation, zero translation.
    face : SyntheticFace
        The face that was animated.
    """

    take: MarkerTake
    weights: jax.Array
    dense: jax.Array
    rotations: jax.Array
    translations: jax.Array
    reference_frame: int
    face: SyntheticFace


def _rodrigues(w):
    """(T, 3) axis-angle -> (T, 3, 3) rotation matrices (numpy)."""
    th = np.linalg.norm(w, axis=1)
    k = w / np.where(th > 0, th, 1.0)[:, None]
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


def synthetic_take(*, n_frames: int = 120, rate: float = 60.0, noise: float = 0.0,
                   head_motion: bool = True, missing: float = 0.0, key=None, seed: int = 0,
                   identity: int = 0, weights: str = "box", face: SyntheticFace | None = None
                   ) -> SyntheticTake:
    """Markers sampled from the synthetic face animated by known weights and head motion.

    Parameters
    ----------
    n_frames : int, >= 2
    rate : float
        Frames per second.
    noise : float, >= 0
        Standard deviation (cm) of gaussian noise added to every marker coordinate (also at the
        reference frame; not in ``dense``).
    head_motion : bool
        Apply a smooth random rigid motion (rotation up to about 15 degrees, translation up to
        about 3 cm), identity at frame 0.
    missing : float in [0, 1)
        Probability that a marker is missing (NaN) in a frame; frame 0 is always complete.
    key : jax PRNG key, optional
        Seeds the take (a numpy generator is drawn from it); else ``seed`` does.
    seed : int
        Used when ``key`` is None. Same key/seed, same take.
    identity : int
        The performer (see :func:`synthetic_face`); ignored when ``face`` is given.
    weights : {"box", "convex"}
        "box": each weight smooth in time in [0, 1), independent; "convex": scaled so that the
        weights sum to at most 1 (a convex combination of neutral and expressions).
    face : SyntheticFace, optional
        The face to animate (default ``synthetic_face(identity=identity)``).

    Returns
    -------
    take : SyntheticTake
        Ground truth: ``take.positions[t] == rotations[t] @ dense[t, feature] + translations[t]``
        (before noise and NaN), with ``dense = neutral + weights @ deltas``.
    """
    n_frames = check_positive(n_frames, "n_frames", integer=True)
    if n_frames < 2:
        raise ValueError(f"n_frames must be >= 2, got {n_frames}")
    rate = check_positive(rate, "rate")
    noise = check_positive(noise, "noise", allow_zero=True)
    missing = check_positive(missing, "missing", allow_zero=True)
    if missing >= 1.0:
        raise ValueError(f"missing must be in [0, 1), got {missing}")
    check_option(weights, "weights", ("box", "convex"))
    if face is None:
        face = synthetic_face(identity=identity)
    elif not isinstance(face, SyntheticFace):
        raise ValueError(f"face must be a SyntheticFace, got {type(face).__name__}")
    if key is not None:
        if not (hasattr(key, "dtype") and (jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
                                           or (key.dtype == np.uint32 and key.shape == (2,)))):
            raise ValueError(f"key must be a JAX PRNG key (jax.random.key(0)), got "
                             f"{type(key).__name__} {getattr(key, 'dtype', '')}".rstrip())
        seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    else:
        seed = check_positive(seed, "seed", integer=True, allow_zero=True)
    rng = np.random.default_rng(seed)
    T, K = n_frames, len(face.expression_names)
    t = np.arange(T, dtype=np.float64)
    ramp = _smoothstep(0.0, max(0.1 * T, 2.0), t)  # exactly 0 at frame 0
    # weights: a few gaussian pulses per expression, squashed into [0, 1)
    acc = np.zeros((T, K))
    for k in range(K):
        for _ in range(rng.integers(1, 4)):
            c = rng.uniform(0.1, 1.0) * T
            s = rng.uniform(0.05, 0.2) * T
            acc[:, k] += rng.uniform(0.3, 2.0) * np.exp(-0.5 * ((t - c) / s) ** 2)
    w = (1.0 - np.exp(-acc)) * ramp[:, None]
    if weights == "convex":
        w = w / np.maximum(1.0, w.sum(1, keepdims=True))
    neutral = np.asarray(face.neutral.vertices, dtype=np.float64)
    deltas = np.asarray(face.expressions, dtype=np.float64) - neutral[None]
    dense = neutral[None] + np.einsum("tk,kvc->tvc", w, deltas)
    # head motion: smooth sums of sines, identity at frame 0
    if head_motion:
        tt = t / max(T - 1, 1)
        aa = np.zeros((T, 3))
        tr = np.zeros((T, 3))
        for j in range(3):
            for f in (1, 2):
                aa[:, j] += rng.uniform(-1, 1) * np.sin(2 * np.pi * f * tt + rng.uniform(0, 6.3))
                tr[:, j] += rng.uniform(-1, 1) * np.sin(2 * np.pi * f * tt + rng.uniform(0, 6.3))
        aa = aa - aa[:1]
        tr = tr - tr[:1]
        ang = np.linalg.norm(aa, axis=1).max()
        aa *= np.deg2rad(15.0) / max(ang, 1e-12) * ramp[:, None]
        tr *= 3.0 / max(np.linalg.norm(tr, axis=1).max(), 1e-12) * ramp[:, None]
    else:
        aa = np.zeros((T, 3))
        tr = np.zeros((T, 3))
    R = _rodrigues(aa)
    names = tuple(mpeg4.DEFAULT_MARKERS) + tuple(mpeg4.HEAD_MARKERS)
    idx = np.asarray([face.feature_vertices[n] for n in names])
    pos = np.einsum("tij,tmj->tmi", R, dense[:, idx]) + tr[:, None, :]
    if noise:
        pos = pos + rng.normal(0.0, noise, pos.shape)
    if missing:
        drop = rng.random(pos.shape[:2]) < missing
        drop[0] = False
        pos[drop] = np.nan
    dt = default_float()
    return SyntheticTake(take=MarkerTake(jnp.asarray(pos, dt), names, rate),
                         weights=jnp.asarray(w, dt), dense=jnp.asarray(dense, dt),
                         rotations=jnp.asarray(R, dt), translations=jnp.asarray(tr, dt),
                         reference_frame=0, face=face)
