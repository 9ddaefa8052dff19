"""Meshes: OBJ, OFF, PLY, STL and GLB/glTF (own readers; glTF through the animation reader's
checked accessors, :mod:`._gltf_mesh`); own OBJ/OFF/PLY writers, GLB/STL written by trimesh."""

from __future__ import annotations

import io as _pyio
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .._files import _atomic_write_bytes, _read_path, _write_path
from .._validate import default_float
from ..types import Mesh
from ._common import MeshFormatError, _fmt_for, _short, _suffix
from ._gltf_mesh import read_gltf_mesh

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


def _check_poly(poly: Sequence[int], path: Path, where: str, base: int = 0) -> None:
    """A face of at least 3 distinct vertices (a repeated vertex makes degenerate triangles);
    ``base`` is the file's first index (OBJ: 1), for the message."""
    if len(poly) < 3:
        raise MeshFormatError(f"{str(path)!r} {where}: a face needs at least 3 vertices, got "
                              f"{len(poly)}")
    if len(set(poly)) != len(poly):
        raise MeshFormatError(f"{str(path)!r} {where}: the face "
                              f"{_short([k + base for k in poly])} repeats a vertex (a "
                              "degenerate triangle)")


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
                                      f"got {_short(raw.strip())}") from None
        elif key == "f":
            poly = []
            for t in tok[1:]:
                try:
                    k = int(t.split("/", 1)[0])
                except ValueError:
                    raise MeshFormatError(f"{str(path)!r} line {lineno}: bad face index {_short(t)}") \
                        from None
                if k == 0 or k > len(verts) or k < -len(verts):
                    raise MeshFormatError(
                        f"{str(path)!r} line {lineno}: face index {k} is out of range for the "
                        f"{len(verts)} vertices defined so far")
                poly.append(k - 1 if k > 0 else len(verts) + k)
            _check_poly(poly, path, f"line {lineno}", base=1)
            tris.extend(_fan(poly))
    return (np.asarray(verts, dtype=np.float64).reshape(-1, 3),
            np.asarray(tris, dtype=np.int64).reshape(-1, 3))


def _is_float(t: str) -> bool:
    try:
        float(t)
    except ValueError:
        return False
    return True


def _read_off(path: Path) -> tuple[np.ndarray, np.ndarray]:
    text = path.read_text(encoding="utf-8", errors="replace")
    toks: list[str] = []
    where: list[int] = []  # the line of each token
    for i, raw in enumerate(text.splitlines(), 1):
        t = raw.split("#", 1)[0].split()
        toks.extend(t)
        where.extend([i] * len(t))
    if not toks or not toks[0].upper().endswith("OFF"):
        raise MeshFormatError(f"{str(path)!r} is not an OFF file (it must start with 'OFF')")
    head = toks[0].upper()
    if head not in ("OFF", "COFF", "NOFF", "CNOFF"):
        raise MeshFormatError(f"{str(path)!r}: unsupported OFF variant {_short(toks[0])}")
    ncol = 3 + (3 if "N" in head[:-3] else 0) + (4 if "C" in head[:-3] else 0)
    pos = 1
    try:
        nv, nf = int(toks[1]), int(toks[2])
        if nv < 0 or nf < 0 or 4 + nv * ncol + nf * 4 > len(toks):
            raise ValueError(f"the counts say {nv} vertices and {nf} faces, more than the file "
                             "holds")
        pos = 4
        try:
            vals = np.asarray(toks[pos:pos + nv * ncol], dtype=np.float64)
        except ValueError:
            pos += next(i for i, t in enumerate(toks[pos:pos + nv * ncol]) if not _is_float(t))
            raise ValueError(f"{_short(toks[pos])} is not a number") from None
        verts = vals.reshape(nv, ncol)[:, :3]
        pos += nv * ncol
        tris = []
        for j in range(nf):
            n = int(toks[pos])
            poly = [int(t) for t in toks[pos + 1:pos + 1 + n]]
            if len(poly) != n:
                raise ValueError(f"face {j} is incomplete")
            bad = [k for k in poly if not 0 <= k < nv]
            if bad:
                raise ValueError(f"face {j}: index {bad[0]} is out of range for {nv} vertices")
            _check_poly(poly, path, f"line {where[pos]} (face {j})")
            pos += 1 + n
            # optional per-face colour values until the next face
            while pos < len(toks) and j + 1 < nf and "." in toks[pos]:
                pos += 1
            tris.extend(_fan(poly))
    except MeshFormatError:
        raise
    except (IndexError, ValueError) as err:
        line = where[min(pos, len(where) - 1)]
        raise MeshFormatError(f"{str(path)!r} line {line}: malformed OFF data ({err})") from None
    return verts, np.asarray(tris, dtype=np.int64).reshape(-1, 3)


# ----------------------------------------------------------------------------------------------
# PLY (ASCII and binary, either byte order) and STL (binary and ASCII): own readers, so that an
# error names the element, the row and (ASCII) the line


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


class _PlyElement(NamedTuple):
    name: str
    count: int
    props: list  # (name, type) or (name, (count_type, item_type)) for a list


def _ply_header(raw: bytes, path: Path) -> tuple[str | None, list[_PlyElement], int, int]:
    """Format, elements, the body's byte offset and the number of header lines."""
    if not raw.startswith(b"ply"):
        raise MeshFormatError(f"{str(path)!r} is not a PLY file (it must start with 'ply')")
    end = raw.find(b"end_header")
    if end < 0:
        raise MeshFormatError(f"{str(path)!r}: the PLY header has no 'end_header' line")
    nl = raw.find(b"\n", end)
    body = len(raw) if nl < 0 else nl + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, elems = "", []
    for i, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0] in ("ply", "comment", "obj_info"):
            continue
        bad = MeshFormatError(f"{str(path)!r} header line {i}: cannot read "
                              f"{_short(line.strip())}")
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in _PLY_FORMATS:
                raise MeshFormatError(f"{str(path)!r} header line {i}: unknown PLY format "
                                      f"{_short(line.strip())}; expected one of {tuple(_PLY_FORMATS)}")
            fmt = tok[1]
        elif tok[0] == "element":
            # ASCII digits only (int() takes other scripts' digits), at most 18 of them (int()
            # refuses over 4300 with a ValueError that names no file)
            if len(tok) != 3 or not (tok[2].isascii() and tok[2].isdigit()) or len(tok[2]) > 18:
                raise bad
            elems.append(_PlyElement(tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if not elems:
                raise MeshFormatError(f"{str(path)!r} header line {i}: a property before any "
                                      "element")
            if len(tok) == 5 and tok[1] == "list" and tok[2] in _PLY_TYPES and \
                    tok[3] in _PLY_TYPES and _PLY_TYPES[tok[2]][0] in "iu":
                elems[-1].props.append((tok[4], (_PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]])))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elems[-1].props.append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise bad
        else:
            raise bad
    if not fmt:
        raise MeshFormatError(f"{str(path)!r}: the PLY header has no 'format' line")
    return fmt, elems, body, len(lines) + 1


def _ply_ascii(text: str, elems, path: Path, first_line: int) -> dict:
    """Element name -> (columns, lines): ``columns`` maps each property to an (N,) float64
    array, or a list to an (N, n) int64 array when every row's list has the same length (else
    to a list of N int arrays); ``lines`` are the rows' line numbers."""
    lines = [(i, ln) for i, ln in enumerate(text.splitlines(), first_line + 1) if ln.strip()]
    out, at = {}, 0
    for el in elems:
        block = lines[at:at + el.count]
        if len(block) < el.count:
            raise MeshFormatError(f"{str(path)!r}: the file ends in {el.name} {len(block)} of "
                                  f"{el.count} (truncated?)")
        at += el.count
        toks = [ln.split() for _, ln in block]
        cols = _ply_uniform_ascii(toks, el) if toks else None
        if cols is None:
            cols = {n: [] for n, _ in el.props}
            for j, tok in enumerate(toks):
                for n, val in zip(cols, _ply_ascii_row(tok, el, path, block[j], j)):
                    cols[n].append(val)
            cols = {n: (np.asarray(c, np.float64) if isinstance(t, str) else c)
                    for (n, t), c in zip(el.props, cols.values())}
        out[el.name] = (cols, [i for i, _ in block])
    return out


def _ply_uniform_ascii(toks: list, el: _PlyElement) -> dict | None:
    """The columns of rows that all have the same length and list lengths (one numpy parse)."""
    width = len(toks[0])
    if any(len(t) != width for t in toks):
        return None
    try:
        arr = np.asarray(toks, np.float64)
    except ValueError:
        return None
    cols, k = {}, 0
    for n, t in el.props:
        if k >= width:
            return None
        if isinstance(t, str):
            cols[n] = arr[:, k]
            k += 1
        else:
            m = arr[0, k]
            if not np.isfinite(m) or m < 0 or m != int(m) or np.any(arr[:, k] != m) \
                    or k + 1 + int(m) > width:
                return None  # a NaN / inf list length: the row-by-row path names the line
            vals = arr[:, k + 1:k + 1 + int(m)]
            if not (np.abs(vals) < 2**62).all() or np.any(vals != np.round(vals)):
                return None  # NaN, inf, past int64 (the row-by-row path names the line)
            cols[n] = vals.astype(np.int64)
            k += 1 + int(m)
    return cols if k == width else None


def _ply_ascii_row(tok: list, el: _PlyElement, path: Path, where, j: int) -> list:
    """One ASCII row, value by value, so that an error says what is wrong where."""
    line, text = where
    try:
        vals, k = [], 0
        for _, t in el.props:
            if isinstance(t, str):
                vals.append(float(tok[k]))
                k += 1
            else:
                n = int(tok[k])
                if n < 0:
                    raise ValueError(f"a list of length {n}")
                vals.append(np.asarray([int(x) for x in tok[k + 1:k + 1 + n]], np.int64))
                if len(vals[-1]) != n:
                    raise IndexError
                k += 1 + n
        if k != len(tok):
            raise ValueError(f"{len(tok)} values, expected {k}")
    except (IndexError, ValueError, OverflowError) as err:  # Overflow: an index past int64
        why = "too few values" if isinstance(err, IndexError) else str(err)
        raise MeshFormatError(f"{str(path)!r} line {line}: {el.name} {j} of {el.count}: "
                              f"cannot read {text.strip()[:80]!r} ({why})") from None
    return vals


def _ply_binary(raw: bytes, at: int, elems, order: str, path: Path) -> dict:
    """Element name -> (columns, None), as :func:`_ply_ascii` (scalars keep their dtype)."""
    out = {}
    for el in elems:
        if all(isinstance(t, str) for _, t in el.props):
            dt = np.dtype([(f"p{i}", order + t) for i, (_, t) in enumerate(el.props)])
            need = el.count * dt.itemsize
            if at + need > len(raw):
                got = (len(raw) - at) // max(dt.itemsize, 1)
                raise MeshFormatError(f"{str(path)!r}: the file ends in {el.name} {got} of "
                                      f"{el.count} (truncated?)")
            rec = np.frombuffer(raw, dt, el.count, at) if dt.itemsize else None
            out[el.name] = ({n: rec[f"p{i}"] for i, (n, _) in enumerate(el.props)}, None)
            at += need
            continue
        if at + el.count > len(raw):  # every row takes at least one byte: no huge allocations
            raise MeshFormatError(f"{str(path)!r}: the header declares {el.count} {el.name} "
                                  f"rows, more than the {len(raw) - at} bytes left")
        fast = _ply_uniform_binary(raw, at, el, order)
        if fast is not None:
            out[el.name], at = (fast[0], None), fast[1]
            continue
        cols = {n: [] for n, _ in el.props}
        for j in range(el.count):
            try:
                for n, t in el.props:
                    if isinstance(t, str):
                        cols[n].append(np.frombuffer(raw, order + t, 1, at)[0])
                        at += np.dtype(t).itemsize
                    else:
                        m = int(np.frombuffer(raw, order + t[0], 1, at)[0])
                        at += np.dtype(t[0]).itemsize
                        if m < 0 or at + m * np.dtype(t[1]).itemsize > len(raw):
                            raise MeshFormatError(
                                f"{str(path)!r}: the file ends in {el.name} {j} of {el.count} "
                                f"(truncated?): it declares a list of {m} values, more than "
                                f"the {len(raw) - at} bytes left")
                        cols[n].append(np.frombuffer(raw, order + t[1], m, at).astype(np.int64))
                        at += m * np.dtype(t[1]).itemsize
            except MeshFormatError:
                raise
            except ValueError:
                raise MeshFormatError(f"{str(path)!r}: the file ends in {el.name} {j} of "
                                      f"{el.count} (truncated?)") from None
        out[el.name] = ({n: (np.asarray(c, np.float64) if isinstance(t, str) else c)
                         for (n, t), c in zip(el.props, cols.values())}, None)
    return out


def _ply_uniform_binary(raw: bytes, at: int, el: _PlyElement, order: str):
    """Columns of an element whose lists all have the first row's lengths (triangles only,
    say), read with one structured dtype; None when they do not."""
    fields, k = [], at
    for i, (_, t) in enumerate(el.props):
        if isinstance(t, str):
            fields.append((f"p{i}", order + t))
            k += np.dtype(t).itemsize
        else:
            if k + np.dtype(t[0]).itemsize > len(raw):
                return None
            n = int(np.frombuffer(raw, order + t[0], 1, k)[0])
            if n < 0 or k + np.dtype(t[0]).itemsize + n * np.dtype(t[1]).itemsize > len(raw):
                return None  # a list longer than the file: the slow path names the row
            fields += [(f"n{i}", order + t[0]), (f"p{i}", order + t[1], (n,))]
            k += np.dtype(t[0]).itemsize + n * np.dtype(t[1]).itemsize
    dt = np.dtype(fields)
    if el.count == 0 or at + el.count * dt.itemsize > len(raw):
        return None
    rec = np.frombuffer(raw, dt, el.count, at)
    cols = {}
    for i, (n, t) in enumerate(el.props):
        if isinstance(t, str):
            cols[n] = rec[f"p{i}"]
        else:
            if np.any(rec[f"n{i}"] != rec[f"n{i}"][0]):
                return None
            cols[n] = rec[f"p{i}"].astype(np.int64).reshape(el.count, -1)
    return cols, at + el.count * dt.itemsize


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    raw = path.read_bytes()
    fmt, elems, body, n_head = _ply_header(raw, path)
    names = [e.name for e in elems]
    if "vertex" not in names:
        raise MeshFormatError(f"{str(path)!r}: the PLY file has no 'vertex' element "
                              f"(elements: {names})")
    if fmt == "ascii":
        data = _ply_ascii(raw[body:].decode("ascii", errors="replace"), elems, path, n_head)
    else:
        data = _ply_binary(raw, body, elems, _PLY_FORMATS[fmt], path)
    vel = elems[names.index("vertex")]
    if any(not isinstance(t, str) for n, t in vel.props if n in "xyz") or \
            not {"x", "y", "z"} <= {n for n, _ in vel.props}:
        raise MeshFormatError(f"{str(path)!r}: the vertex element needs scalar x, y, z "
                              f"properties, has {[n for n, _ in vel.props]}")
    vc = data["vertex"][0]
    v = np.stack([np.asarray(vc[c], np.float64).reshape(-1) for c in "xyz"], axis=1) \
        if vel.count else np.zeros((0, 3))
    if "face" not in names:
        return v, np.zeros((0, 3), np.int64)
    fel = elems[names.index("face")]
    key = next((n for n in ("vertex_indices", "vertex_index")
                if n in {m for m, t in fel.props if not isinstance(t, str)}), None)
    if key is None:
        raise MeshFormatError(f"{str(path)!r}: the face element has no vertex_indices list "
                              f"(properties {[n for n, _ in fel.props]})")
    polys, lines = data["face"][0][key], data["face"][1]
    nv = v.shape[0]
    if isinstance(polys, np.ndarray) and polys.shape[1] >= 3:  # every face the same length
        n = polys.shape[1]
        ok = ((polys >= 0) & (polys < nv)).all(axis=1)
        for a in range(n):
            for b in range(a):
                ok &= polys[:, a] != polys[:, b]
        if ok.all():
            fan = [polys[:, [0, i, i + 1]] for i in range(1, n - 1)]
            return v, np.stack(fan, axis=1).reshape(-1, 3)
    tris: list[tuple[int, int, int]] = []
    for j, r in enumerate(polys):  # the slow path names the first bad face
        poly = [int(x) for x in r]
        where = f"line {lines[j]} (face {j})" if lines else f"face {j}"
        bad = [x for x in poly if not 0 <= x < nv]
        if bad:
            raise MeshFormatError(f"{str(path)!r} {where}: vertex index {bad[0]} is out of "
                                  f"range for {nv} vertices")
        _check_poly(poly, path, where)
        tris.extend(_fan(poly))
    return v, np.asarray(tris, np.int64).reshape(-1, 3)


def _read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Binary or ASCII STL; bit-identical corners merged in order of first use; triangles that
    come out degenerate (two corners at the same point) are dropped with a warning."""
    raw = path.read_bytes()
    n = int(np.frombuffer(raw, "<u4", 1, 80)[0]) if len(raw) >= 84 else -1
    if n >= 0 and len(raw) == 84 + 50 * n:
        rec = np.frombuffer(raw, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                           ("a", "<u2")]), n, 84)
        corners = rec["v"].reshape(-1, 3)
    elif raw.lstrip()[:5].lower() == b"solid":
        corners = _stl_ascii(raw.decode("ascii", errors="replace"), path)
    elif n >= 0:
        raise MeshFormatError(f"{str(path)!r} is not an STL file: as binary STL its header "
                              f"declares {n} triangles ({84 + 50 * n} bytes) but the file has "
                              f"{len(raw)} bytes, and it does not start with 'solid' (ASCII)")
    else:
        raise MeshFormatError(f"{str(path)!r} is not an STL file ({len(raw)} bytes)")
    if corners.size == 0:
        return corners.reshape(0, 3), np.zeros((0, 3), np.int64)
    c = np.ascontiguousarray(corners + corners.dtype.type(0))  # -0.0 -> 0.0, as == merges
    keys = c.view(np.dtype((np.void, 3 * c.dtype.itemsize))).reshape(-1)
    _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    v = c[first[order]]
    f = rank[inv.reshape(-1)].reshape(-1, 3)
    deg = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if deg.any():
        warnings.warn(f"{str(path)!r}: dropped {int(deg.sum())} of {len(f)} triangles with two "
                      "corners at the same point (degenerate)", UserWarning, stacklevel=3)
        f = f[~deg]
        used = np.unique(f)
        if used.size < v.shape[0]:  # keep first-use order, drop corners only they used
            remap = np.full(v.shape[0], -1, np.int64)
            remap[used] = np.arange(used.size)
            v, f = v[used], remap[f]
    return v.astype(np.float64), f


def _stl_ascii(text: str, path: Path) -> np.ndarray:
    corners: list[list[float]] = []
    in_facet = 0
    for i, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        key = tok[0].lower()
        if key == "vertex":
            try:
                corners.append([float(x) for x in tok[1:4]])
                if len(tok) != 4:
                    raise ValueError
            except ValueError:
                raise MeshFormatError(f"{str(path)!r} line {i}: a 'vertex' line needs 3 "
                                      f"numbers, got {line.strip()[:80]!r}") from None
            in_facet += 1
        elif key == "facet":
            in_facet = 0
        elif key == "endfacet":
            if in_facet != 3:
                raise MeshFormatError(f"{str(path)!r} line {i}: a facet needs 3 vertices, got "
                                      f"{in_facet}")
        elif key not in ("solid", "endsolid", "outer", "endloop"):
            raise MeshFormatError(f"{str(path)!r} line {i}: not an ASCII STL line: "
                                  f"{line.strip()[:80]!r}")
    if len(corners) % 3:
        raise MeshFormatError(f"{str(path)!r}: the last facet is incomplete (truncated?)")
    return np.asarray(corners, np.float64).reshape(-1, 3)


def load_mesh(path) -> Mesh:
    """Read a triangle mesh, keeping the file's vertex count and order.

    Parameters
    ----------
    path : str or os.PathLike
        ``.obj``, ``.off``, ``.ply``, ``.glb``, ``.gltf`` or ``.stl``. OBJ/OFF/PLY/STL are read
        by small readers of our own (OBJ ``v``/``f`` lines: texture/normal indices are ignored,
        negative indices allowed; PLY ASCII or binary of either byte order; polygons
        fan-triangulated), GLB/glTF by the reader :func:`~facemocap_jax.load_animation` uses
        (the same checks of the buffer, a ``.bin`` only beside its ``.gltf``, and of every
        accessor against the bytes present): a scene with several meshes is concatenated in the
        order of its meshes and primitives, node transforms applied (as trimesh reads it). STL
        has no shared vertices: bit-identical corner
        positions are merged in order of first use, and triangles that come out degenerate (two
        corners at one point) are dropped with a ``UserWarning``.

    Returns
    -------
    mesh : Mesh
        ``vertices`` (V, 3) float32 (float64 with x64 enabled), ``faces`` (F, 3) int32.

    Raises
    ------
    FileNotFoundError
        No such file.
    MeshFormatError
        Unreadable file, bad indices, a face that repeats a vertex, a coordinate that is not
        finite in float32, or no triangles; the message names the file (and the line or the
        face).
    """
    p = _read_path(path, "mesh file")
    ext = _suffix(p, _MESH_FORMATS, "mesh")
    readers = {"obj": _read_obj, "off": _read_off, "ply": _read_ply, "stl": _read_stl}
    if ext in readers:
        v, f = readers[ext](p)
    else:
        v, f = read_gltf_mesh(p, MeshFormatError)
    if v.shape[0] == 0:
        raise MeshFormatError(f"{str(p)!r} holds no vertices")
    if f.shape[0] == 0:
        raise MeshFormatError(f"{str(p)!r} holds {v.shape[0]} vertices but no faces")
    with np.errstate(over="ignore", invalid="ignore"):
        vf = v.astype(default_float())
    bad = ~np.isfinite(vf).all(axis=1)
    if bad.any():
        raise MeshFormatError(f"{str(p)!r} has {int(bad.sum())} vertices with NaN or inf "
                              f"coordinates or beyond the {vf.dtype} range (first: vertex "
                              f"{int(np.argmax(bad))}, {v[np.argmax(bad)].tolist()})")
    out = (f < 0) | (f >= v.shape[0])
    if out.any():
        j = int(np.argmax(out.any(axis=1)))
        raise MeshFormatError(f"{str(p)!r}: face {j} {f[j].tolist()} has an index out of "
                              f"range for {v.shape[0]} vertices")
    deg = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if deg.any():
        j = int(np.argmax(deg))
        raise MeshFormatError(f"{str(p)!r}: face {j} {f[j].tolist()} repeats a vertex (a "
                              f"degenerate triangle; {int(deg.sum())} such faces)")
    return Mesh(vf, f.astype(np.int32))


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


