"""Meshes: OBJ and OFF (own readers/writers), PLY (own binary writer), GLB/glTF and STL (trimesh)."""

from __future__ import annotations

import io as _pyio
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from .._checks import default_float
from ..types import Mesh
from ._common import (
    MeshFormatError,
    _atomic_write_bytes,
    _fmt_for,
    _read_path,
    _suffix,
    _write_path,
)

_MESH_FORMATS = ("obj", "off", "ply", "glb", "gltf", "stl")
_MESH_WRITE_FORMATS = ("obj", "off", "ply", "glb", "stl")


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


