"""Mesh, animation and marker I/O.

Units
-----
The library's unit for marker positions is the **centimetre** (ICT-FaceKit and AnimFace are in
cm). Every marker loader converts the file's units (C3D ``POINT:UNITS``, TRC ``Units``) to cm,
unless ``units=`` asks for ``"mm"`` or ``"m"``. The writers store centimetres by default
(``units="cm"``), so that a float32 take reads back bit for bit; pass ``units="mm"`` for tools that
expect millimetres. Meshes are stored in whatever units their vertices are in (no scaling).

dtypes
------
Loaders return float32 positions unless the user enabled x64 (then float64; a C3D file only
holds float32 values, a text file as many digits as were written). Faces are int32.
Writers never modify their inputs, and every file write is atomic: the data go to a temporary
file in the destination folder, which then replaces the destination with ``os.replace``. On
error nothing is left behind and an existing file is unchanged. The destination folder must
exist.

Formats
-------
Meshes: OBJ and OFF (own readers/writers, so the vertex count and order are exactly the file's
``v`` lines; polygons are fan-triangulated ``(0, 1, 2), (0, 2, 3), ...``), PLY, GLB/glTF and STL
through trimesh with ``process=False`` (STL stores no shared vertices: bit-identical corner
positions are merged in order of first appearance).

Markers: C3D (ezc3d), TRC (OpenSim / Motion Analysis), CSV (layout in :func:`load_marker_csv`)
and AnimFace-style ``.npz`` (``markers``, ``marker_names``, ``frame_rate``, cm).

Dense animations: compressed ``.npz`` with ``vertices`` (T, V, 3) float32, ``faces`` (F, 3)
int32, ``rate`` float64 and ``valid`` (T,) bool (see :func:`save_animation`).
"""

from __future__ import annotations

import csv
import io as _pyio
import os
import struct
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._checks import check_option, check_positive, default_float
from .types import MarkerTake, Mesh

__all__ = [
    "MeshFormatError",
    "MarkerFormatError",
    "C3DFormatError",
    "Animation",
    "load_mesh",
    "save_mesh",
    "save_animation",
    "load_animation",
    "save_obj_sequence",
    "load_c3d",
    "save_c3d",
    "load_trc",
    "save_trc",
    "load_marker_csv",
    "save_marker_csv",
    "load_markers",
    "save_markers",
]

_UNITS_TO_CM = {"mm": 0.1, "cm": 1.0, "m": 100.0}
_MESH_FORMATS = ("obj", "off", "ply", "glb", "gltf", "stl")
_MESH_WRITE_FORMATS = ("obj", "off", "ply", "glb", "stl")


class MeshFormatError(ValueError):
    """A mesh or animation file that cannot be read (bad syntax, bad indices, no triangles)."""


class MarkerFormatError(ValueError):
    """A marker file (TRC, CSV, npz) whose content does not match its format."""


class C3DFormatError(MarkerFormatError):
    """A C3D file that is not a C3D file, is corrupt, or is truncated."""


class Animation(NamedTuple):
    """A dense animation read by :func:`load_animation`.

    Attributes
    ----------
    vertices : (T, V, 3) float32
        Vertex positions per frame.
    faces : (F, 3) int32
        Triangles shared by all frames.
    rate : float
        Frames per second.
    valid : (T,) bool
        False for frames that the writer marked as failed (their vertices may be NaN).
    """

    vertices: Float[Array, "T V 3"]
    faces: Int[Array, "F 3"]
    rate: float
    valid: Bool[Array, " T"]


# ----------------------------------------------------------------------------------------------
# paths and atomic writes


def _read_path(path, what: str = "file") -> Path:
    if isinstance(path, (bytes, bytearray)) or not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} not found: {str(p)!r}")
    if p.is_dir():
        raise IsADirectoryError(f"{what} path is a directory, expected a file: {str(p)!r}")
    return p


def _write_path(path) -> Path:
    if isinstance(path, (bytes, bytearray)) or not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"the folder of {str(p)!r} does not exist: {str(parent)!r}")
    if p.is_dir():
        raise IsADirectoryError(f"path is a directory, expected a file name: {str(p)!r}")
    return p


def _umask() -> int:
    try:  # Linux: read it without changing it (os.umask is process-wide, racy under threads)
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


@contextmanager
def _atomic_target(path: Path) -> Iterator[str]:
    """Yield a temporary file name next to ``path``; move it onto ``path`` on success."""
    fd, tmp = tempfile.mkstemp(dir=str(path.parent) if str(path.parent) else ".",
                               prefix=f".{path.name}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    with _atomic_target(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def _suffix(path: Path, allowed: Sequence[str], what: str) -> str:
    ext = path.suffix.lower().lstrip(".")
    if ext not in allowed:
        raise ValueError(f"{what} format is chosen by the file suffix, one of "
                         f"{tuple('.' + a for a in allowed)}; got {path.suffix!r} in {str(path)!r}")
    return ext


# ----------------------------------------------------------------------------------------------
# meshes


def _fan(poly: Sequence[int]) -> list[tuple[int, int, int]]:
    return [(poly[0], poly[i], poly[i + 1]) for i in range(1, len(poly) - 1)]


def _lines(text: str) -> Iterator[tuple[int, str]]:
    """Lines with their 1-based numbers, joining backslash continuations."""
    buf, start = "", 0
    for i, line in enumerate(text.splitlines(), 1):
        if not buf:
            start = i
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        yield start, buf + line
        buf = ""
    if buf:
        yield start, buf


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    text = path.read_text(encoding="utf-8", errors="replace")
    verts: list[tuple[float, float, float]] = []
    tris: list[tuple[int, int, int]] = []
    for lineno, raw in _lines(text):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        key = tok[0]
        if key == "v":
            try:
                verts.append((float(tok[1]), float(tok[2]), float(tok[3])))
            except (IndexError, ValueError):
                raise MeshFormatError(f"{str(path)!r} line {lineno}: a 'v' line needs 3 numbers, "
                                      f"got {raw.strip()!r}") from None
        elif key == "f":
            poly = []
            for t in tok[1:]:
                try:
                    k = int(t.split("/", 1)[0])
                except ValueError:
                    raise MeshFormatError(f"{str(path)!r} line {lineno}: bad face index {t!r}") \
                        from None
                if k == 0 or k > len(verts) or k < -len(verts):
                    raise MeshFormatError(
                        f"{str(path)!r} line {lineno}: face index {k} is out of range for the "
                        f"{len(verts)} vertices defined so far")
                poly.append(k - 1 if k > 0 else len(verts) + k)
            if len(poly) < 3:
                raise MeshFormatError(f"{str(path)!r} line {lineno}: a face needs at least 3 "
                                      f"vertices, got {len(poly)}")
            tris.extend(_fan(poly))
    return (np.asarray(verts, dtype=np.float64).reshape(-1, 3),
            np.asarray(tris, dtype=np.int64).reshape(-1, 3))


def _read_off(path: Path) -> tuple[np.ndarray, np.ndarray]:
    text = path.read_text(encoding="utf-8", errors="replace")
    toks: list[str] = []
    for raw in text.splitlines():
        toks.extend(raw.split("#", 1)[0].split())
    if not toks or not toks[0].upper().endswith("OFF"):
        raise MeshFormatError(f"{str(path)!r} is not an OFF file (it must start with 'OFF')")
    head = toks[0].upper()
    if head not in ("OFF", "COFF", "NOFF", "CNOFF"):
        raise MeshFormatError(f"{str(path)!r}: unsupported OFF variant {toks[0]!r}")
    ncol = 3 + (3 if "N" in head[:-3] else 0) + (4 if "C" in head[:-3] else 0)
    try:
        nv, nf = int(toks[1]), int(toks[2])
        pos = 4
        vals = np.asarray(toks[pos:pos + nv * ncol], dtype=np.float64)
        if vals.size != nv * ncol:
            raise ValueError("too few vertex values")
        verts = vals.reshape(nv, ncol)[:, :3]
        pos += nv * ncol
        tris = []
        for j in range(nf):
            n = int(toks[pos])
            poly = [int(t) for t in toks[pos + 1:pos + 1 + n]]
            if len(poly) != n or n < 3:
                raise ValueError(f"face {j} is incomplete or has fewer than 3 vertices")
            pos += 1 + n
            # optional per-face colour values until the next face
            while pos < len(toks) and j + 1 < nf and "." in toks[pos]:
                pos += 1
            tris.extend(_fan(poly))
    except (IndexError, ValueError) as err:
        raise MeshFormatError(f"{str(path)!r}: malformed OFF data ({err})") from None
    f = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= nv):
        raise MeshFormatError(f"{str(path)!r}: face indices must be in [0, {nv}), got "
                              f"[{f.min()}, {f.max()}]")
    return verts, f


def _from_trimesh(obj, path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    if isinstance(obj, trimesh.Scene):
        parts = []
        for name, geom in obj.geometry.items():
            if not isinstance(geom, trimesh.Trimesh):
                continue
            nodes = obj.graph.geometry_nodes.get(name, [])
            if len(nodes) > 1:
                raise MeshFormatError(
                    f"{str(path)!r}: geometry {name!r} is instanced {len(nodes)} times in the "
                    "scene; only scenes whose geometries are each placed once can be read")
            v = np.asarray(geom.vertices, dtype=np.float64)
            if len(nodes) == 1:
                mat, _ = obj.graph.get(nodes[0])
                if not np.allclose(mat, np.eye(4)):
                    v = trimesh.transform_points(v, mat)
            parts.append((v, np.asarray(geom.faces, dtype=np.int64)))
        if not parts:
            raise MeshFormatError(f"{str(path)!r} holds no triangle mesh")
        offs = np.cumsum([0] + [p[0].shape[0] for p in parts])
        return (np.concatenate([p[0] for p in parts]),
                np.concatenate([p[1] + o for p, o in zip(parts, offs)]))
    if not isinstance(obj, trimesh.Trimesh):
        raise MeshFormatError(f"{str(path)!r} holds a {type(obj).__name__}, not a triangle mesh")
    return np.asarray(obj.vertices, dtype=np.float64), np.asarray(obj.faces, dtype=np.int64)


def load_mesh(path) -> Mesh:
    """Read a triangle mesh, keeping the file's vertex count and order.

    Parameters
    ----------
    path : str or os.PathLike
        ``.obj``, ``.off``, ``.ply``, ``.glb``, ``.gltf`` or ``.stl``. OBJ/OFF are read by a
        small reader of our own (``v``/``f`` lines; texture/normal indices are ignored, negative
        indices allowed, polygons fan-triangulated); the others through
        ``trimesh.load(..., process=False, maintain_order=True)``. A scene with several meshes
        is concatenated in the order of its geometries, node transforms applied. STL has no
        shared vertices: bit-identical corner positions are merged in order of first use.

    Returns
    -------
    mesh : Mesh
        ``vertices`` (V, 3) float32 (float64 with x64 enabled), ``faces`` (F, 3) int32.

    Raises
    ------
    FileNotFoundError
        No such file.
    MeshFormatError
        Unreadable file, bad indices, or no triangles.
    """
    p = _read_path(path, "mesh file")
    ext = _suffix(p, _MESH_FORMATS, "mesh")
    if ext == "obj":
        v, f = _read_obj(p)
    elif ext == "off":
        v, f = _read_off(p)
    else:
        import trimesh

        try:
            obj = trimesh.load(str(p), process=False, maintain_order=True, file_type=ext)
        except Exception as err:  # trimesh raises many kinds
            raise MeshFormatError(f"{str(p)!r} could not be read as {ext.upper()}: "
                                  f"{type(err).__name__}: {err}") from None
        v, f = _from_trimesh(obj, p)
        if ext == "stl" and f.size:
            _, first, inv = np.unique(v, axis=0, return_index=True, return_inverse=True)
            order = np.argsort(first, kind="stable")
            rank = np.empty_like(order)
            rank[order] = np.arange(order.size)
            v = v[first[order]]
            f = rank[inv.reshape(-1)][f]
    if v.shape[0] == 0:
        raise MeshFormatError(f"{str(p)!r} holds no vertices")
    if f.shape[0] == 0:
        raise MeshFormatError(f"{str(p)!r} holds {v.shape[0]} vertices but no faces")
    if not np.all(np.isfinite(v)):
        raise MeshFormatError(f"{str(p)!r} has {int((~np.isfinite(v)).any(1).sum())} vertices "
                              "with NaN or inf coordinates")
    return Mesh(v.astype(default_float()), f.astype(np.int32))


def _fmt_for(dtype) -> str:
    return "%.17g" if np.dtype(dtype) == np.float64 else "%.9g"


def _obj_bytes(v: np.ndarray, f: np.ndarray) -> bytes:
    g = _fmt_for(v.dtype)
    out = _pyio.StringIO()
    out.write("# written by facemocap_jax\n")
    out.write((f"v {g} {g} {g}\n" * v.shape[0]) % tuple(v.ravel().tolist()))
    out.write(("f %d %d %d\n" * f.shape[0]) % tuple((f.astype(np.int64) + 1).ravel().tolist()))
    return out.getvalue().encode()


def _off_bytes(v: np.ndarray, f: np.ndarray) -> bytes:
    g = _fmt_for(v.dtype)
    out = _pyio.StringIO()
    out.write(f"OFF\n{v.shape[0]} {f.shape[0]} 0\n")
    out.write((f"{g} {g} {g}\n" * v.shape[0]) % tuple(v.ravel().tolist()))
    out.write(("3 %d %d %d\n" * f.shape[0]) % tuple(f.astype(np.int64).ravel().tolist()))
    return out.getvalue().encode()


def _ply_bytes(v: np.ndarray, f: np.ndarray) -> bytes:
    kind, vt = ("double", "<f8") if v.dtype == np.float64 else ("float", "<f4")
    head = ("ply\nformat binary_little_endian 1.0\ncomment written by facemocap_jax\n"
            f"element vertex {v.shape[0]}\n"
            f"property {kind} x\nproperty {kind} y\nproperty {kind} z\n"
            f"element face {f.shape[0]}\nproperty list uchar int vertex_indices\nend_header\n")
    faces = np.empty(f.shape[0], dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = f
    return head.encode("ascii") + np.ascontiguousarray(v, dtype=vt).tobytes() + faces.tobytes()


def _check_mesh(mesh) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a facemocap_jax.Mesh, got {type(mesh).__name__}")
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def save_mesh(mesh: Mesh, path) -> None:
    """Write a mesh atomically; the format follows the suffix.

    Parameters
    ----------
    mesh : Mesh
        ``vertices`` (V, 3) float, ``faces`` (F, 3) int.
    path : str or os.PathLike
        ``.obj`` / ``.off`` (text; 9 significant digits for float32, 17 for float64, so the
        values read back exactly), ``.ply`` (binary little-endian, float32 or
        float64 vertices as given), ``.glb`` (float32
        vertices) or ``.stl`` (binary; shared vertices are not stored). Vertex order is kept.
        The folder must exist.
    """
    v, f = _check_mesh(mesh)
    p = _write_path(path)
    ext = _suffix(p, _MESH_WRITE_FORMATS, "mesh")
    if ext == "obj":
        data = _obj_bytes(v, f)
    elif ext == "off":
        data = _off_bytes(v, f)
    elif ext == "ply":
        data = _ply_bytes(v, f)
    else:
        import trimesh

        tm = trimesh.Trimesh(v.astype(np.float64), f.astype(np.int64), process=False)
        data = tm.export(file_type=ext)
        if isinstance(data, str):
            data = data.encode()
    _atomic_write_bytes(p, data)


# ----------------------------------------------------------------------------------------------
# dense animations


def _frames_faces(frames, faces) -> tuple[np.ndarray, np.ndarray]:
    fr = np.asarray(frames)
    if fr.dtype == object or not np.issubdtype(fr.dtype, np.number):
        raise ValueError(f"frames must be a float array, got dtype {fr.dtype}")
    if fr.ndim != 3 or fr.shape[-1] != 3 or fr.shape[0] == 0 or fr.shape[1] == 0:
        raise ValueError(f"frames must have shape (T, V, 3) with T, V >= 1, got {fr.shape}")
    fa = np.asarray(faces)
    if fa.ndim != 2 or fa.shape[1] != 3 or fa.shape[0] == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {fa.shape}")
    if not np.issubdtype(fa.dtype, np.integer):
        raise ValueError(f"faces must be an integer array, got dtype {fa.dtype}")
    if fa.min() < 0 or fa.max() >= fr.shape[1]:
        raise ValueError(f"faces must hold indices in [0, {fr.shape[1]}), got values in "
                         f"[{fa.min()}, {fa.max()}]")
    return fr, fa


def _read_npz(p: Path, keys, error, *, optional=()) -> dict:
    """The named arrays of an ``.npz`` file (no pickles); ``error`` names what is wrong."""
    try:
        z = np.load(str(p), allow_pickle=False)
    except Exception as err:
        raise error(f"{str(p)!r} is not an npz file: {err}") from None
    with z:
        missing = [k for k in keys if k not in z.files]
        if missing:
            raise error(f"{str(p)!r} lacks the arrays {missing} (has {z.files})")
        return {k: z[k] for k in (*keys, *optional) if k in z.files}


def save_animation(path, frames, faces, *, rate: float = 30.0, valid=None,
                   compress: bool = True) -> None:
    """Write a dense animation as an ``.npz`` file (the command line's output format).

    Parameters
    ----------
    path : str or os.PathLike
        Destination; ``.npz`` is the expected suffix (not enforced). The folder must exist.
    frames : (T, V, 3) float
        Vertex positions per frame; stored as float32 ``vertices``.
    faces : (F, 3) int
        Triangles; stored as int32 ``faces``.
    rate : float, default 30.0
        Frames per second, > 0; stored as float64 ``rate``.
    valid : (T,) bool, optional
        Per-frame success flags (stored as ``valid``; all True when omitted). Frames whose
        flag is False may hold NaN; NaN or inf in a valid frame raises ``ValueError``.
    compress : bool, default True
        ``np.savez_compressed`` (True) or ``np.savez``.
    """
    fr, fa = _frames_faces(frames, faces)
    rate = check_positive(rate, "rate")
    T = fr.shape[0]
    if valid is None:
        ok = np.ones(T, dtype=bool)
    else:
        ok = np.asarray(valid)
        if ok.shape != (T,) or ok.dtype != bool:
            raise ValueError(f"valid must be a bool array of shape ({T},), got {ok.dtype} "
                             f"{ok.shape}")
    v32 = fr.astype(np.float32)
    bad = ~np.isfinite(v32).reshape(T, -1).all(axis=1) & ok
    if bad.any():
        raise ValueError(f"frames holds NaN/inf (or values beyond float32) in {int(bad.sum())} "
                         f"frames marked valid, first frame {int(np.argmax(bad))}; pass "
                         "valid=... to flag failed frames")
    p = _write_path(path)
    save = np.savez_compressed if compress else np.savez
    with _atomic_target(p) as tmp:
        with open(tmp, "wb") as fh:
            save(fh, vertices=v32, faces=fa.astype(np.int32), rate=np.float64(rate), valid=ok)


def load_animation(path) -> Animation:
    """Read an animation written by :func:`save_animation`.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.npz`` file with ``vertices`` (T, V, 3), ``faces`` (F, 3), ``rate`` and optionally
        ``valid`` (T,).

    Returns
    -------
    Animation
        ``vertices`` (T, V, 3) float32, ``faces`` (F, 3) int32, ``rate`` float, ``valid``
        (T,) bool.
    """
    p = _read_path(path, "animation file")
    z = _read_npz(p, ("vertices", "faces", "rate"), MeshFormatError, optional=("valid",))
    v, f, rate = z["vertices"], z["faces"], z["rate"]
    ok = z["valid"] if "valid" in z else np.ones(v.shape[:1], dtype=bool)
    try:
        v, f = _frames_faces(v, f)
        rate = check_positive(rate, "rate")
    except ValueError as err:
        raise MeshFormatError(f"{str(p)!r}: {err}") from None
    if ok.shape != v.shape[:1] or ok.dtype != bool:
        raise MeshFormatError(f"{str(p)!r}: valid must be bool ({v.shape[0]},), got "
                                f"{ok.dtype} {ok.shape}")
    return Animation(jnp.asarray(v.astype(np.float32)), jnp.asarray(f.astype(np.int32)),
                     float(rate), jnp.asarray(ok))


def save_obj_sequence(folder, frames, faces, *, prefix: str = "frame_") -> list[Path]:
    """Write one OBJ per frame, ``<folder>/<prefix><index>.obj`` (index zero-padded).

    Parameters
    ----------
    folder : str or os.PathLike
        An existing folder.
    frames : (T, V, 3) float
        Vertex positions per frame (written with 9 significant digits for float32, 17 for
        float64).
    faces : (F, 3) int
        Triangles shared by all frames.
    prefix : str, default "frame_"
        File name prefix.

    Returns
    -------
    paths : list of pathlib.Path, length T
        The files written, in frame order. Each is written atomically.
    """
    fr, fa = _frames_faces(frames, faces)
    if isinstance(folder, (bytes, bytearray)) or not isinstance(folder, (str, os.PathLike)):
        raise ValueError(f"folder must be a str or os.PathLike, got {type(folder).__name__}")
    d = Path(folder)
    if not d.is_dir():
        raise FileNotFoundError(f"folder does not exist: {str(d)!r}")
    if not np.all(np.isfinite(fr)):
        raise ValueError("frames must be finite for an OBJ sequence; found NaN/inf")
    if not isinstance(prefix, str):
        raise ValueError(f"prefix must be a str, got {type(prefix).__name__}")
    if os.sep in prefix or (os.altsep and os.altsep in prefix):
        raise ValueError(f"prefix must be a file name prefix without separators, got {prefix!r}")
    width = max(5, len(str(fr.shape[0] - 1)))
    paths = []
    for t in range(fr.shape[0]):
        p = d / f"{prefix}{t:0{width}d}.obj"
        _atomic_write_bytes(p, _obj_bytes(fr[t], fa))
        paths.append(p)
    return paths


# ----------------------------------------------------------------------------------------------
# markers: shared helpers


def _check_take(take) -> tuple[np.ndarray, tuple[str, ...], float]:
    if not isinstance(take, MarkerTake):
        raise ValueError(f"take must be a facemocap_jax.MarkerTake, got {type(take).__name__}")
    pos = np.asarray(take.positions)
    if pos.shape[0] == 0 or pos.shape[1] == 0:
        raise ValueError(f"take must hold at least one frame and one marker, got positions "
                         f"of shape {pos.shape}")
    return pos, take.names, float(take.rate)


def _unit_factor(file_units: str, units: str, path: Path, err=MarkerFormatError) -> float:
    check_option(units, "units", tuple(_UNITS_TO_CM))
    fu = str(file_units).strip().lower()
    aliases = {"millimeters": "mm", "millimetres": "mm", "centimeters": "cm",
               "centimetres": "cm", "meters": "m", "metres": "m"}
    fu = aliases.get(fu, fu)
    if fu not in _UNITS_TO_CM:
        raise err(f"{str(path)!r}: unknown units {file_units!r}; expected one of "
                  f"{tuple(_UNITS_TO_CM)} (pass file_units= to override)")
    return _UNITS_TO_CM[fu] / _UNITS_TO_CM[units]


def _finish(pos64: np.ndarray, names, rate, factor: float) -> MarkerTake:
    pos = pos64 * factor
    pos[np.isnan(pos).any(axis=-1)] = np.nan
    return MarkerTake(pos.astype(default_float()), tuple(names), rate)


def _unique_names(labels: Sequence[str]) -> list[str]:
    out: list[str] = []
    seen: set[str] = set()
    for i, lab in enumerate(labels):
        base = lab if lab else f"M{i + 1:03d}"
        name, k = base, 2
        while name in seen:
            name, k = f"{base}_{k}", k + 1
        seen.add(name)
        out.append(name)
    return out


def _scaled_for_write(pos: np.ndarray, units: str) -> np.ndarray:
    check_option(units, "units", tuple(_UNITS_TO_CM))
    if units == "cm":
        return pos
    return (pos.astype(np.float64) / _UNITS_TO_CM[units]).astype(pos.dtype)


def _number_rows(flat: np.ndarray, rate: float, g: str, sep: str, *, frame_column: bool) -> str:
    """Rows ``[frame,] time, values...`` with empty cells for NaN, formatted in one pass."""
    T, n = flat.shape
    times = [repr(t / rate) for t in range(T)]
    lead = "%d" + sep + "%s" if frame_column else "%s"
    row = lead + (sep + g) * n + "\n"
    cols: list = [times] if not frame_column else [list(range(1, T + 1)), times]
    vals = flat.tolist()
    args = [a for t in range(T) for a in ([c[t] for c in cols] + vals[t])]
    text = (row * T) % tuple(args)
    # %g prints NaN as "nan"; missing cells are empty
    return text.replace(sep + "nan", sep)


def _check_text_names(names, fmt: str, bad_chars: str) -> None:
    for n in names:
        if not n or any(c in n for c in bad_chars) or n != n.strip():
            raise ValueError(f"marker names for {fmt} must be non-empty, without leading or "
                             f"trailing whitespace and without {bad_chars!r}; got {n!r}")


# ----------------------------------------------------------------------------------------------
# C3D


_C3D_PROCESSORS = {84: "<", 85: "<", 86: ">"}  # Intel, DEC (VAX floats), MIPS (big-endian)


def _c3d_error(p: Path, msg: str) -> C3DFormatError:
    return C3DFormatError(f"{str(p)!r} is not a valid C3D file: {msg}")


def _c3d_validate(p: Path) -> int:
    """Check the header and parameter section bytes; return the declared frame count.

    ezc3d can crash the process or loop forever on a corrupt parameter section and silently
    reads fewer frames from a truncated file, so the structure is walked here first.
    """
    size = p.stat().st_size
    if size == 0:
        raise _c3d_error(p, "the file is empty")
    with open(p, "rb") as fh:
        head = fh.read(512)
        if len(head) < 512:
            raise _c3d_error(p, f"{size} bytes is shorter than the 512-byte header")
        if head[1] != 0x50:
            raise _c3d_error(p, f"byte 2 is 0x{head[1]:02x}, expected the C3D key 0x50")
        pblock = head[0]
        if pblock < 2:
            raise _c3d_error(p, f"parameter block pointer is {pblock}, expected >= 2")
        poff = (pblock - 1) * 512
        fh.seek(poff)
        phead = fh.read(4)
        if len(phead) < 4:
            raise _c3d_error(p, f"the file ({size} bytes) ends before the parameter section "
                                f"at byte {poff}")
        nblocks, proc = phead[2], phead[3]
        if proc not in _C3D_PROCESSORS:
            raise _c3d_error(p, f"processor type byte is {proc}, expected 84, 85 or 86")
        end = _C3D_PROCESSORS[proc]
        if nblocks < 1:
            raise _c3d_error(p, "the parameter section declares 0 blocks")
        pend = poff + 512 * nblocks
        if size < pend:
            raise _c3d_error(p, f"truncated: the parameter section needs {pend} bytes, the "
                                f"file has {size}")
        fh.seek(poff)
        params = fh.read(512 * nblocks)
    h16 = struct.unpack(end + "256H", head)
    n_points, n_analog, first, last, data_start = h16[1], h16[2], h16[3], h16[4], h16[8]
    # header words 7-8 (bytes 12-15): the point scale factor; negative = float data
    if proc == 85:
        scale_negative = bool(head[13] & 0x80)   # VAX F-float: sign in bit 15 of word 0
    elif end == "<":
        scale_negative = bool(head[15] & 0x80)
    else:
        scale_negative = bool(head[12] & 0x80)
    _c3d_walk_params(p, params, end)
    if data_start < 2 or (data_start - 1) * 512 < poff + 4:
        raise _c3d_error(p, f"data start block {data_start} points into the header or the "
                            "parameter section")
    if last < first:
        raise _c3d_error(p, f"header declares frames {first}..{last} (last before first)")
    declared = last - first + 1
    value_bytes = 4 if scale_negative else 2
    frame_bytes = (4 * n_points + n_analog) * value_bytes
    doff = (data_start - 1) * 512
    if frame_bytes:
        actual = max(size - doff, 0) // frame_bytes
        if actual < declared:
            raise C3DFormatError(
                f"{str(p)!r} is truncated: the header declares {declared} frames but the file "
                f"({size} bytes) holds only {actual} complete frames")
    return declared


def _c3d_walk_params(p: Path, buf: bytes, end: str) -> None:
    pos, n = 4, len(buf)
    groups: set[int] = set()
    pgroups: set[int] = set()
    for _ in range(100000):
        if pos + 2 > n:
            raise _c3d_error(p, f"parameter record at byte {pos} runs past the parameter section")
        nlen = abs(struct.unpack_from("b", buf, pos)[0])
        gid = struct.unpack_from("b", buf, pos + 1)[0]
        if nlen == 0:
            break
        q = pos + 2 + nlen
        if q + 2 > n:
            raise _c3d_error(p, f"parameter record at byte {pos} runs past the parameter section")
        name = buf[pos + 2:q]
        if not all(32 <= c < 127 for c in name):
            raise _c3d_error(p, f"parameter name at byte {pos} is not ASCII: {name!r}")
        off = struct.unpack_from(end + "h", buf, q)[0]
        nxt = q + off
        body = q + 2
        if gid < 0:
            groups.add(-gid)
            if body + 1 > n:
                raise _c3d_error(p, f"group record at byte {pos} is cut off")
            rec_end = body + 1 + buf[body]
        elif gid > 0:
            pgroups.add(gid)
            if body + 2 > n:
                raise _c3d_error(p, f"parameter record at byte {pos} is cut off")
            typ = struct.unpack_from("b", buf, body)[0]
            ndim = buf[body + 1]
            if typ not in (-1, 1, 2, 4):
                raise _c3d_error(p, f"parameter {name.decode()!r} has data type {typ}")
            if ndim > 7:
                raise _c3d_error(p, f"parameter {name.decode()!r} has {ndim} dimensions")
            if body + 2 + ndim > n:
                raise _c3d_error(p, f"parameter {name.decode()!r} is cut off")
            dims = buf[body + 2:body + 2 + ndim]
            count = int(np.prod([d for d in dims], dtype=np.int64)) if ndim else 1
            dpos = body + 2 + ndim + abs(typ) * count
            if dpos + 1 > n:
                raise _c3d_error(p, f"parameter {name.decode()!r} data run past the section")
            rec_end = dpos + 1 + buf[dpos]
        else:
            raise _c3d_error(p, f"parameter record at byte {pos} has group id 0")
        if rec_end > n:
            raise _c3d_error(p, f"record {name.decode()!r} runs past the parameter section")
        if off == 0:
            break
        if off < 0 or nxt < rec_end or nxt > n:
            raise _c3d_error(p, f"record {name.decode()!r} points to byte {nxt}, outside "
                                f"[{rec_end}, {n}]")
        pos = nxt
        if pos >= n:
            break
    orphans = pgroups - groups
    if orphans:
        raise _c3d_error(p, f"parameters refer to undefined groups {sorted(orphans)}")


def _param(params: dict, group: str, name: str):
    g = params.get(group, {})
    if name not in g:
        return None
    return g[name]["value"]


def load_c3d(path, *, units: str = "cm", file_units: str | None = None) -> MarkerTake:
    """Read the 3D marker points of a C3D file (analog data are ignored).

    Parameters
    ----------
    path : str or os.PathLike
        A C3D file (Intel, DEC or MIPS; integer or float data).
    units : {"cm", "mm", "m"}, default "cm"
        Units of the returned positions (the library works in cm).
    file_units : str, optional
        Units of the file's numbers; by default ``POINT:UNITS`` (``"mm"`` when absent, the C3D
        default).

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64), NaN where the point's residual is
        negative (the C3D "invalid" flag, as VICON writes gaps: zero position, residual -1).
        Names from ``POINT:LABELS`` (+ ``LABELS2``, ... beyond 255 markers), spaces trimmed;
        empty or duplicate labels are made unique (``M007``, ``name_2``). Rate from
        ``POINT:RATE`` (header rate if absent), as the shortest decimal of its float32 value.

    Raises
    ------
    FileNotFoundError
        No such file.
    C3DFormatError
        Not a C3D file, corrupt, or truncated (the header's frame count is checked against
        the data present).
    """
    check_option(units, "units", tuple(_UNITS_TO_CM))
    p = _read_path(path, "C3D file")
    declared = _c3d_validate(p)
    import ezc3d

    try:
        c = ezc3d.c3d(str(p))
    except Exception as err:
        raise _c3d_error(p, f"ezc3d: {type(err).__name__}: {err}") from None
    pts = np.array(c["data"]["points"], dtype=np.float64)  # (4, M, T)
    if pts.ndim != 3 or pts.shape[0] < 3:
        raise _c3d_error(p, f"unexpected point array shape {pts.shape}")
    T, M = pts.shape[2], pts.shape[1]
    if T < declared:
        raise C3DFormatError(f"{str(p)!r} is truncated: the header declares {declared} frames "
                             f"but only {T} could be read")
    if M == 0:
        raise _c3d_error(p, "it holds no 3D points")
    params = c["parameters"]
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{k}" for k in range(2, 100)]:
        val = _param(params, "POINT", key)
        if val is None:
            break
        labels.extend(str(s).strip() for s in val)
    labels = (labels + [""] * M)[:M]
    rate = _param(params, "POINT", "RATE")
    rate = float(np.ravel(rate)[0]) if rate is not None and np.size(rate) else 0.0
    if not rate > 0:
        rate = float(c["header"]["points"]["frame_rate"])
    if not (np.isfinite(rate) and rate > 0):
        raise _c3d_error(p, f"no positive point rate (POINT:RATE / header), got {rate}")
    rate = float(str(np.float32(rate)))  # C3D stores float32: 29.97 reads back as 29.97
    if file_units is None:
        u = _param(params, "POINT", "UNITS")
        file_units = str(u[0]).strip() if u is not None and len(u) and str(u[0]).strip() else "mm"
    factor = _unit_factor(file_units, units, p, C3DFormatError)
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()  # (T, M, 3)
    meta = c["data"].get("meta_points", {}) or {}
    res = meta.get("residuals")
    if res is not None and np.size(res):
        r = np.asarray(res, dtype=np.float64).reshape(-1, M, T)[0].T  # (T, M)
        xyz[r < 0] = np.nan
    return _finish(xyz, _unique_names(labels), rate, factor)


def save_c3d(take: MarkerTake, path, *, units: str = "cm") -> None:
    """Write a take as a float C3D file (Intel byte order, via ezc3d), atomically.

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm (the library unit), T, M >= 1. Names must be printable
        ASCII without leading/trailing spaces (C3D pads labels with spaces).
    path : str or os.PathLike
        Destination ``.c3d``; the folder must exist.
    units : {"cm", "mm", "m"}, default "cm"
        ``POINT:UNITS`` written. With ``"cm"`` the values are stored unscaled, so
        :func:`load_c3d` returns the float32 values bit for bit.

    Notes
    -----
    Missing markers (NaN) are written as VICON does: position 0 and residual -1. Other
    points get residual 0. ``POINT:RATE`` is the take's rate (stored as float32); labels
    beyond 255 go to ``POINT:LABELS2``. At most 65535 frames (the header's 16-bit frame
    number; ezc3d drops frames beyond it without a word).
    """
    pos, names, rate = _check_take(take)
    for n in names:
        if not n or n != n.strip() or not all(32 <= ord(ch) < 127 for ch in n) or len(n) > 255:
            raise ValueError("marker names for C3D must be 1-255 printable ASCII characters "
                             f"without leading or trailing spaces; got {n!r}")
    T, M = pos.shape[:2]
    if T > 65535:
        raise ValueError(f"take has {T} frames; a C3D header (and ezc3d) holds at most 65535. "
                         "Split the take (take.frames(...)) or use TRC/CSV")
    p = _write_path(path)
    data = _scaled_for_write(pos, units).astype(np.float64)
    miss = np.isnan(data).any(axis=-1)  # (T, M)
    if np.any(np.abs(data[~miss]) > np.finfo(np.float32).max):
        raise ValueError("take positions exceed the float32 range of a C3D file")
    import ezc3d

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(names)
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    pts = np.ones((4, M, T), dtype=np.float64)
    xyz = np.where(miss[..., None], 0.0, data)
    pts[:3] = np.transpose(xyz, (2, 1, 0))
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": np.where(miss.T, -1.0, 0.0)[None]}
    with _atomic_target(p) as tmp:
        c.write(tmp)


# ----------------------------------------------------------------------------------------------
# TRC


def _parse_float(s: str) -> float:
    s = s.strip()
    if not s:
        return np.nan
    return float(s)


def load_trc(path, *, units: str = "cm", file_units: str | None = None) -> MarkerTake:
    """Read a TRC file (OpenSim / Motion Analysis marker trajectories).

    Layout: line 1 ``PathFileType 4 (X/Y/Z) <name>``; line 2 keys and line 3 values
    (``DataRate CameraRate NumFrames NumMarkers Units ...``); line 4 ``Frame# Time`` and the
    marker names every third column; line 5 ``X1 Y1 Z1 ...``; then (after optional blank
    lines) one tab-separated row per frame. Empty cells (or ``NaN``) are missing; rows that stop
    early miss their trailing markers.

    Parameters
    ----------
    path : str or os.PathLike
        The TRC file.
    units : {"cm", "mm", "m"}, default "cm"
        Units of the returned positions.
    file_units : str, optional
        Overrides the header's ``Units``.

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64), rate = ``DataRate``.

    Raises
    ------
    MarkerFormatError
        Missing header fields, name/column count mismatch, a frame count different from
        ``NumFrames``, or a non-numeric cell.
    """
    check_option(units, "units", tuple(_UNITS_TO_CM))
    p = _read_path(path, "TRC file")
    lines = p.read_text(encoding="utf-8", errors="replace").splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise MarkerFormatError(f"{str(p)!r} is not a TRC file (expected 'PathFileType' on line 1 "
                                "and at least 5 header lines)")
    keys = [k.strip() for k in lines[1].split("\t")]
    vals = [v.strip() for v in lines[2].split("\t")]
    info = dict(zip(keys, vals))
    for k in ("DataRate", "NumFrames", "NumMarkers"):
        if k not in info or not info[k]:
            raise MarkerFormatError(f"{str(p)!r}: header line 2/3 lacks {k!r} (has {keys})")
    try:
        rate = float(info["DataRate"])
        nframes, nmarkers = int(info["NumFrames"]), int(info["NumMarkers"])
    except ValueError:
        raise MarkerFormatError(f"{str(p)!r}: bad DataRate/NumFrames/NumMarkers in header line 3: "
                                f"{lines[2]!r}") from None
    if not (np.isfinite(rate) and rate > 0):
        raise MarkerFormatError(f"{str(p)!r}: DataRate must be > 0, got {info['DataRate']!r}")
    if file_units is None:
        file_units = info.get("Units", "")
        if not file_units:
            raise MarkerFormatError(f"{str(p)!r}: the header has no Units; pass file_units=")
    factor = _unit_factor(file_units, units, p)
    cols = lines[3].split("\t")
    names = [cols[2 + 3 * i] if 2 + 3 * i < len(cols) else "" for i in range(nmarkers)]
    extra = [c for c in cols[2 + 3 * nmarkers:] if c.strip()]
    found = [c for c in cols[2:] if c.strip()]
    if (any(not n.strip() for n in names) or extra) and len(found) == nmarkers:
        names, extra = found, []  # names not aligned on every third column
    if any(not n.strip() for n in names) or extra:
        raise MarkerFormatError(f"{str(p)!r}: NumMarkers is {nmarkers} but line 4 names "
                                f"{len(found)} markers")
    ncol = 2 + 3 * nmarkers
    rows = [ln for ln in lines[5:] if ln.strip()]
    if len(rows) != nframes:
        raise MarkerFormatError(f"{str(p)!r}: NumFrames is {nframes} but the file has "
                                f"{len(rows)} data rows")
    pos = np.full((nframes, nmarkers * 3), np.nan)
    for t, row in enumerate(rows):
        cells = row.split("\t")
        while len(cells) > ncol and not cells[-1].strip():
            cells.pop()
        if len(cells) > ncol:
            raise MarkerFormatError(f"{str(p)!r} line {6 + t}: {len(cells)} columns, expected "
                                    f"at most {ncol}")
        try:
            vals_row = [_parse_float(c) for c in cells[2:]]
        except ValueError as err:
            raise MarkerFormatError(f"{str(p)!r} data row {t + 1}: {err}") from None
        pos[t, :len(vals_row)] = vals_row
    return _finish(pos.reshape(nframes, nmarkers, 3), _unique_names(names), rate, factor)


def save_trc(take: MarkerTake, path, *, units: str = "cm") -> None:
    """Write a take as a tab-separated TRC file, atomically.

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm. Names must not contain tabs or line breaks nor
        start/end with whitespace.
    path : str or os.PathLike
        Destination ``.trc``; the folder must exist.
    units : {"cm", "mm", "m"}, default "cm"
        ``Units`` written (values scaled from cm). Values are written with 9 significant
        digits (float32) or 17 (float64), so a cm file reads back exactly. Missing markers are
        empty cells. ``Frame#`` counts from 1, ``Time`` = (frame - 1) / rate.
    """
    pos, names, rate = _check_take(take)
    _check_text_names(names, "TRC", "\t\r\n")
    p = _write_path(path)
    data = _scaled_for_write(pos, units)
    T, M = pos.shape[:2]
    g = _fmt_for(data.dtype)
    out = _pyio.StringIO()
    out.write(f"PathFileType\t4\t(X/Y/Z)\t{p.name}\n")
    out.write("DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
              "OrigDataStartFrame\tOrigNumFrames\n")
    r = repr(float(rate))
    out.write(f"{r}\t{r}\t{T}\t{M}\t{units}\t{r}\t1\t{T}\n")
    out.write("Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in names) + "\n")
    out.write("\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, M + 1)) + "\n\n")
    out.write(_number_rows(data.reshape(T, M * 3), rate, g, "\t", frame_column=True))
    _atomic_write_bytes(p, out.getvalue().encode("utf-8"))


# ----------------------------------------------------------------------------------------------
# CSV


def load_marker_csv(path, *, rate: float | None = None, units: str = "cm",
                    file_units: str = "cm") -> MarkerTake:
    """Read markers from a plain CSV file.

    Layout: a header row ``time,<name>_x,<name>_y,<name>_z,...`` (the first column may also be
    called ``time_s`` or anything starting with ``time``; the suffixes may be upper case;
    spaces after the commas are ignored), then one row per frame: the time in seconds and the
    coordinates. Empty cells and ``NaN`` are missing; a marker with any missing coordinate is
    missing in that frame. Names may hold commas and quotes (CSV quoting), not line breaks or
    leading/trailing spaces.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file.
    rate : float, optional
        Frames per second. By default ``(T - 1) / (time[-1] - time[0])``, rounded to 10
        significant digits; the time steps must then be uniform (each within 0.1% of the
        mean step) and at least two frames are needed. The time offset is not kept.
    units : {"cm", "mm", "m"}, default "cm"
        Units of the returned positions.
    file_units : {"cm", "mm", "m"}, default "cm"
        Units of the file's numbers (the CSV has no unit field; :func:`save_marker_csv` writes
        cm).

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64).
    """
    check_option(units, "units", tuple(_UNITS_TO_CM))
    p = _read_path(path, "CSV file")
    factor = _unit_factor(file_units, units, p)
    with open(p, newline="", encoding="utf-8", errors="replace") as fh:
        rows = [[c.rstrip() for c in r] for r in csv.reader(fh, skipinitialspace=True)
                if r and any(c.strip() for c in r)]
    if not rows:
        raise MarkerFormatError(f"{str(p)!r} is empty; expected a header row "
                                "'time,<name>_x,<name>_y,<name>_z,...'")
    header = rows[0]
    if not header[0].strip().lower().startswith("time") or (len(header) - 1) % 3 or \
            len(header) < 4:
        raise MarkerFormatError(f"{str(p)!r}: the header must be 'time' followed by "
                                f"<name>_x,<name>_y,<name>_z triples; got {len(header)} columns "
                                f"starting {header[:4]}")
    names = []
    for i in range(1, len(header), 3):
        trip = header[i:i + 3]
        stems = {c[:-2] for c in trip}
        sfx = [c[-2:].lower() for c in trip]
        if len(stems) != 1 or sfx != ["_x", "_y", "_z"]:
            raise MarkerFormatError(f"{str(p)!r}: columns {i + 1}-{i + 3} must be "
                                    f"<name>_x,<name>_y,<name>_z; got {trip}")
        names.append(stems.pop())
    M = len(names)
    data = rows[1:]
    if not data:
        raise MarkerFormatError(f"{str(p)!r} has a header but no data rows")
    vals = np.full((len(data), 1 + 3 * M), np.nan)
    for t, row in enumerate(data):
        if len(row) != len(header):
            raise MarkerFormatError(f"{str(p)!r} data row {t + 1}: {len(row)} columns, the "
                                    f"header has {len(header)}")
        try:
            vals[t] = [_parse_float(c) for c in row]
        except ValueError as err:
            raise MarkerFormatError(f"{str(p)!r} data row {t + 1}: {err}") from None
    times = vals[:, 0]
    if rate is None:
        if len(data) < 2:
            raise MarkerFormatError(f"{str(p)!r}: one frame cannot give a rate; pass rate=")
        if not np.all(np.isfinite(times)):
            raise MarkerFormatError(f"{str(p)!r}: the time column has empty/NaN cells; "
                                    "pass rate=")
        dt = np.diff(times)
        step = (times[-1] - times[0]) / (len(times) - 1)
        if not step > 0 or np.max(np.abs(dt - step)) > 1e-3 * step:
            raise MarkerFormatError(f"{str(p)!r}: the time column is not uniform and increasing "
                                    f"(steps {dt.min():.6g}..{dt.max():.6g} s); pass rate=")
        rate = float(f"{1.0 / step:.10g}")
    else:
        rate = check_positive(rate, "rate")
    return _finish(vals[:, 1:].reshape(len(data), M, 3), names, rate, factor)


def save_marker_csv(take: MarkerTake, path, *, units: str = "cm") -> None:
    """Write a take as CSV (layout in :func:`load_marker_csv`), atomically.

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm. Names must not contain line breaks nor start or end
        with whitespace.
    path : str or os.PathLike
        Destination; the folder must exist.
    units : {"cm", "mm", "m"}, default "cm"
        Units of the numbers written (no unit field in the file; read back with the same
        ``file_units``). Values use 9 significant digits (float32) or 17 (float64); missing
        markers are empty cells; ``time`` = frame / rate.
    """
    pos, names, rate = _check_take(take)
    _check_text_names(names, "CSV", "\r\n")
    p = _write_path(path)
    data = _scaled_for_write(pos, units)
    T, M = pos.shape[:2]
    g = _fmt_for(data.dtype)
    out = _pyio.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["time"] + [f"{n}_{a}" for n in names for a in "xyz"])
    out.write(_number_rows(data.reshape(T, M * 3), rate, g, ",", frame_column=False))
    _atomic_write_bytes(p, out.getvalue().encode("utf-8"))


# ----------------------------------------------------------------------------------------------
# dispatch


def _load_npz_take(p: Path, units: str, file_units: str) -> MarkerTake:
    check_option(units, "units", tuple(_UNITS_TO_CM))
    factor = _unit_factor(file_units, units, p)
    z = _read_npz(p, ("markers", "marker_names", "frame_rate"), MarkerFormatError)
    pos = np.array(z["markers"], dtype=np.float64)
    names = [str(n) for n in z["marker_names"]]
    rate = float(np.ravel(z["frame_rate"])[0])
    if pos.ndim != 3 or pos.shape[-1] != 3 or pos.shape[1] != len(names):
        raise MarkerFormatError(f"{str(p)!r}: markers must be (T, M, 3) with M = "
                                f"{len(names)} names, got {pos.shape}")
    try:
        return _finish(pos, names, rate, factor)
    except ValueError as err:
        raise MarkerFormatError(f"{str(p)!r}: {err}") from None


def load_markers(path, **kwargs) -> MarkerTake:
    """Read a marker take, choosing the reader by suffix.

    Parameters
    ----------
    path : str or os.PathLike
        ``.c3d`` (:func:`load_c3d`), ``.trc`` (:func:`load_trc`), ``.csv``
        (:func:`load_marker_csv`) or ``.npz`` (AnimFace layout: ``markers`` (T, M, 3) cm,
        ``marker_names`` (M,), ``frame_rate`` ()).
    **kwargs
        Passed to the reader (``units``, ``file_units``, ``rate`` for CSV). For ``.npz``,
        ``units`` and ``file_units`` (default ``"cm"``).

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64), cm by default.
    """
    p = _read_path(path, "marker file")
    ext = _suffix(p, ("c3d", "trc", "csv", "npz"), "marker")
    if ext == "c3d":
        return load_c3d(p, **kwargs)
    if ext == "trc":
        return load_trc(p, **kwargs)
    if ext == "csv":
        return load_marker_csv(p, **kwargs)
    bad = set(kwargs) - {"units", "file_units"}
    if bad:
        raise ValueError(f"unexpected arguments for an .npz take: {sorted(bad)}")
    return _load_npz_take(p, kwargs.get("units", "cm"), kwargs.get("file_units", "cm"))


def save_markers(take: MarkerTake, path, **kwargs) -> None:
    """Write a take, choosing the writer by suffix (``.c3d``, ``.trc`` or ``.csv``).

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm.
    path : str or os.PathLike
        Destination; the folder must exist.
    **kwargs
        Passed to :func:`save_c3d`, :func:`save_trc` or :func:`save_marker_csv` (``units``).
    """
    ext = _suffix(Path(path), ("c3d", "trc", "csv"), "marker")
    {"c3d": save_c3d, "trc": save_trc, "csv": save_marker_csv}[ext](take, path, **kwargs)
