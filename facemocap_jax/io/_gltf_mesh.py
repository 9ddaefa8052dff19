"""The triangle mesh of a glTF / GLB file (:func:`~facemocap_jax.load_mesh`, ``facemocap info``).

It reads through the animation reader's pieces (:mod:`._gltf`): the container and its buffer
(``_parse``: a ``.bin`` only beside its ``.gltf``, its length and, for this library's files,
its SHA-256 checked), ``buffers[0].byteLength`` against the bytes present, and every accessor
and buffer view checked against them before anything is allocated (``_accessor``: no stride
shorter than an element, no count beyond the view). So both paths refuse the same files, and a
mesh read costs memory bounded by the file's size.

What is read: the meshes in the order of ``meshes`` and of their primitives (trimesh's order),
each primitive's whole ``POSITION`` accessor (unreferenced vertices kept) and its triangles
(``mode`` 4, or strips and fans turned into triangles; points and lines are skipped), placed by
the world transform of the one node that uses the mesh (``matrix`` or TRS, through the node
tree of the default scene); a mesh no node uses is read untransformed, one that several nodes
use (instancing) is an error. Sparse accessors, buffers other than the first and the
compression extensions (Draco, meshopt, quantization) are refused by name.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ._gltf import _accessor, _Bad, _check_buffer, _is_int, _parse

__all__: list[str] = []

_MODES = {4: "triangles", 5: "triangle strip", 6: "triangle fan"}
_UNSUPPORTED = ("KHR_draco_mesh_compression", "EXT_meshopt_compression",
                "KHR_meshopt_compression", "KHR_mesh_quantization")
_BUDGET_RATIO, _BUDGET_FREE = 16, 64 << 20  # bytes read at most: ratio x buffer + free


def _node_matrix(node: dict, i: int) -> np.ndarray:
    """The (4, 4) local transform of node ``i`` (column vectors)."""
    if "matrix" in node:
        m = np.asarray(node["matrix"], np.float64)
        if m.shape != (16,) or not np.isfinite(m).all():
            raise _Bad(f"nodes[{i}].matrix must be 16 finite numbers, got {node['matrix']!r}"[:300])
        return m.reshape(4, 4).T  # column-major
    t = np.asarray(node.get("translation", [0, 0, 0]), np.float64)
    q = np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64)
    s = np.asarray(node.get("scale", [1, 1, 1]), np.float64)
    if t.shape != (3,) or q.shape != (4,) or s.shape != (3,) or not (
            np.isfinite(t).all() and np.isfinite(q).all() and np.isfinite(s).all()):
        raise _Bad(f"nodes[{i}]: translation / rotation / scale must be 3 / 4 / 3 finite numbers")
    x, y, z, w = q / (np.linalg.norm(q) or 1.0)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * s
    m[:3, 3] = t
    return m


def _placements(doc: dict) -> dict[int, list[np.ndarray]]:
    """Mesh index -> the world transforms of the nodes that use it (the default scene's tree;
    a node reached twice, a cycle included, is an error)."""
    nodes = doc.get("nodes") or []
    if not isinstance(nodes, list) or not all(isinstance(n, dict) for n in nodes):
        raise _Bad("nodes must be a list of objects")
    scenes = doc.get("scenes")
    if isinstance(scenes, list) and scenes:
        k = doc.get("scene", 0)
        if not _is_int(k) or not 0 <= k < len(scenes) or not isinstance(scenes[k], dict):
            raise _Bad(f"scene {k!r} does not exist ({len(scenes)} scenes)")
        roots = scenes[k].get("nodes", [])
    else:  # no scene: every node that is no node's child
        kids = {c for n in nodes for c in n.get("children", []) if _is_int(c)}
        roots = [i for i in range(len(nodes)) if i not in kids]
    out: dict[int, list[np.ndarray]] = {}
    seen: set[int] = set()
    stack = [(r, np.eye(4)) for r in reversed(list(roots))]
    while stack:
        i, parent = stack.pop()
        if not _is_int(i) or not 0 <= i < len(nodes):
            raise _Bad(f"node {i!r} does not exist ({len(nodes)} nodes)")
        if i in seen:
            raise _Bad(f"node {i} is reached twice in the scene (the nodes must form a tree)")
        seen.add(i)
        world = parent @ _node_matrix(nodes[i], i)
        if "mesh" in nodes[i]:
            out.setdefault(nodes[i]["mesh"], []).append(world)
        kids = nodes[i].get("children", [])
        if not isinstance(kids, list):
            raise _Bad(f"nodes[{i}].children must be a list")
        stack.extend((c, world) for c in reversed(kids))
    return out


def _triangles(idx: np.ndarray, mode: int, what: str) -> np.ndarray:
    if mode == 4:
        if idx.size % 3:
            raise _Bad(f"{what}: {idx.size} indices of triangles, not a multiple of 3")
        return idx.reshape(-1, 3)
    if idx.size < 3:
        return np.zeros((0, 3), np.int64)
    k = np.arange(idx.size - 2)
    if mode == 5:  # strip: the spec's winding, corners in trimesh's order (odd: i+2, i+1, i)
        odd = (k % 2).astype(bool)
        return np.stack([np.where(odd, idx[k + 2], idx[k]), idx[k + 1],
                         np.where(odd, idx[k], idx[k + 2])], axis=1)
    return np.stack([np.full(k.size, idx[0]), idx[k + 1], idx[k + 2]], axis=1)  # fan


def _read(doc: dict, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    used = set(doc.get("extensionsRequired") or []) | set(doc.get("extensionsUsed") or [])
    bad = [e for e in _UNSUPPORTED if e in used]
    if bad:
        raise _Bad(f"it uses {bad}, which this reader does not decode (decompress it first, "
                   "e.g. gltf-transform copy --decompress)")
    _check_buffer(doc, data)
    meshes = doc.get("meshes")
    if not isinstance(meshes, list) or not meshes:
        raise _Bad("it holds no meshes")
    where = _placements(doc)
    budget, spent = _BUDGET_RATIO * len(data) + _BUDGET_FREE, 0
    parts = []
    for mi, mesh in enumerate(meshes):
        places = where.get(mi, [])
        if len(places) > 1:
            raise _Bad(f"mesh {mi} ({mesh.get('name')!r}) is instanced {len(places)} times in "
                       "the scene; only scenes whose meshes are each placed once can be read")
        prims = mesh.get("primitives") if isinstance(mesh, dict) else None
        if not isinstance(prims, list):
            raise _Bad(f"meshes[{mi}].primitives must be a list")
        for pi, prim in enumerate(prims):
            what = f"meshes[{mi}].primitives[{pi}]"
            mode = prim.get("mode", 4) if isinstance(prim, dict) else None
            if not _is_int(mode) or not 0 <= mode <= 6:
                raise _Bad(f"{what}.mode is {mode!r}, expected 0-6")
            if mode not in _MODES:
                continue  # points and lines: no triangles
            attrs = prim.get("attributes")
            if not isinstance(attrs, dict) or "POSITION" not in attrs:
                raise _Bad(f"{what} has no POSITION attribute")
            pos = _accessor(doc, data, attrs["POSITION"])
            if pos.ndim != 2 or pos.shape[1] != 3 or pos.dtype != np.float32:
                raise _Bad(f"{what}: POSITION must be float32 VEC3, got {pos.dtype} of shape "
                           f"{pos.shape}")
            if "indices" in prim:
                idx = _accessor(doc, data, prim["indices"])
                if idx.ndim != 1 or idx.dtype.kind != "u":
                    raise _Bad(f"{what}: indices must be an unsigned SCALAR accessor")
                idx = idx.astype(np.int64)
            else:
                idx = np.arange(pos.shape[0])
            spent += pos.shape[0] * 24 + idx.size * 8
            if spent > budget:
                raise _Bad(f"its primitives read {spent} bytes or more, more than {budget} "
                           f"for {len(data)} bytes of buffer (accessors read many times over)")
            tri = _triangles(idx, mode, what)
            if tri.size and int(tri.max()) >= pos.shape[0]:
                raise _Bad(f"{what}: index {int(tri.max())} is out of range for its "
                           f"{pos.shape[0]} POSITION vertices")
            v = pos.astype(np.float64)
            if places:
                m = places[0]
                v = v @ m[:3, :3].T + m[:3, 3]
            parts.append((v, tri))
    if not parts:
        raise _Bad("it holds no triangle mesh")
    offs = np.cumsum([0] + [p[0].shape[0] for p in parts])
    return (np.concatenate([p[0] for p in parts]),
            np.concatenate([p[1] + o for p, o in zip(parts, offs)]))


def read_gltf_mesh(path: Path, error) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a ``.glb`` / ``.gltf`` (module notes);
    any file that does not fit is an ``error`` naming it."""
    try:
        doc, data = _parse(path, error)
        return _read(doc, data)
    except error:
        raise
    except _Bad as err:
        raise error(f"{str(path)!r} is not a glTF mesh this library can read: {err}") from None
    except (KeyError, IndexError, ValueError, TypeError, AttributeError, struct.error,
            json.JSONDecodeError, MemoryError) as err:
        raise error(f"{str(path)!r} is not a glTF mesh this library can read: "
                    f"{type(err).__name__}: {err}") from None
