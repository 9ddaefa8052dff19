"""glTF 2.0 export and import of :class:`~facemocap_jax.Animation` (through pygltflib).

Layout written (one binary buffer):

* one mesh, one primitive: ``POSITION`` and ``NORMAL`` of the neutral (metres, float32),
  ``indices`` (uint32), one morph target per basis element (``POSITION`` deltas), named in
  ``mesh.extras.targetNames`` (what Blender turns into shape-key names and three.js into
  ``morphTargetDictionary``);
* one animation ``"facemocap"``: the ``weights`` of the mesh node sampled at every frame of the
  take (``LINEAR``; times ``t / rate`` seconds);
* optionally, the take's markers as animated empty nodes under a ``"markers"`` node: captured
  markers ``marker:<name>`` and solved surface points ``solved:<name>`` (``translation``
  ``LINEAR``; a missing sample holds the last position and the node's ``scale`` drops to 0 over
  the gap, ``STEP``);
* ``scenes[0].extras.facemocap``: ``rate``, ``n_frames``, the source ``units``, the ranges of
  invalid frames, the basis and marker names and the library version, so :func:`read_gltf`
  restores the animation.

Weights in client range: clients clamp morph-target weights (Blender's importer gives every
shape key the slider range [0, 1] and evaluates the clamped value), so the targets written are
those of :func:`._client_range.client_range`: an element whose coefficients leave [0, 1] (the
hybrid's signed ``corrective:*`` fields) is written as ``<name>_pos`` / ``<name>_neg``
targets with power-of-two-scaled deltas and weights in [0, 1], the others as they are; every
client shows the solved face. ``extras.facemocap.client_range`` (``source``: the element of
each target, ``scale``: its signed factor) records that mapping, and :func:`read_gltf` merges
the targets back into the animation's own elements (bit for bit); another reader sees the
targets, the same face.

glTF's unit is the metre: positions are scaled from the animation's ``units``.

A ``.gltf`` records the SHA-256 of its ``.bin`` (``buffers[0].extras.facemocap_bin_sha256``,
computed while the .bin is written) and the reader checks it and ``byteLength``: a .bin from
another write beside the .gltf (a pair half replaced) is an error naming both files, never an
animation read silently wrong. The reader checks every accessor and buffer view against the
bytes present before it allocates anything (memory bounded by the file's size).
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from functools import partial
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pygltflib

from .._files import LazyPart, _part_data, _part_size
from .._memory import finite_points, release_memory
from .._topology import vertex_normals
from ..types import Animation, _check_animation
from ._client_range import client_range, merge_client_range

__all__: list[str] = []

_TO_METRES = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def _unit_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals (float64); a vertex on no face gets +z."""
    n = vertex_normals(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    out = n / np.where(length > 0, length, 1.0)
    out[length[:, 0] == 0] = (0.0, 0.0, 1.0)
    return out


def _runs(mask: np.ndarray) -> list[list[int]]:
    """[start, stop) ranges where ``mask`` is True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(m[1:] != m[:-1])
    return [[int(a), int(b)] for a, b in zip(d[::2], d[1::2])]


def _hold(x: np.ndarray) -> np.ndarray:
    """Fill NaN rows of a (T, 3) track with the last present row (the first present before it);
    all-missing tracks become zeros."""
    ok = finite_points(x)
    if not ok.any():
        return np.zeros_like(x)
    idx = np.where(ok, np.arange(len(x)), 0)
    np.maximum.accumulate(idx, out=idx)
    idx[: int(np.argmax(ok))] = int(np.argmax(ok))
    return x[idx]


class _Blob:
    """The binary buffer under construction: 4-byte aligned views."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data, target: int | None = None) -> int:
        """A buffer view of an array (no copy), or of a :class:`LazyPart` made at write time."""
        if not isinstance(data, LazyPart):
            data = np.ascontiguousarray(data).reshape(-1).view(np.uint8)
        pad = (-self.size) % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        n = _part_size(data)
        v = {"buffer": 0, "byteOffset": self.size, "byteLength": n}
        if target is not None:
            v["target"] = target
        self.parts.append(data)
        self.size += n
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, view: int, count: int, kind: str, component: int = _FLOAT, *,
                 offset: int = 0, minmax: np.ndarray | None = None) -> int:
        a = {"bufferView": view, "componentType": component, "count": int(count), "type": kind}
        if offset:
            a["byteOffset"] = int(offset)
        if minmax is not None:
            mm = np.asarray(minmax, np.float32).reshape(count, -1)
            a["min"] = [float(x) for x in mm.min(axis=0)]
            a["max"] = [float(x) for x in mm.max(axis=0)]
        self.accessors.append(a)
        return len(self.accessors) - 1

    def chunks(self) -> list:
        """The buffer as a list of parts (bytes and uint8 views of the arrays), 4-byte padded."""
        return self.parts + [b"\0" * ((-self.size) % 4)]

    @property
    def nbytes(self) -> int:
        return self.size + (-self.size) % 4


def gltf_document(anim: Animation, *, markers: bool = True, name: str = "face"
                  ) -> tuple[dict, list]:
    """The glTF JSON (as a dict) and binary buffer of ``anim`` (a list of parts, see
    ``_Blob.chunks``: the arrays are not copied into one bytes object)."""
    from .. import __version__

    if anim.n_basis == 0:
        raise ValueError("anim must be a linear animation (J >= 1 basis elements) for glTF "
                         "morph targets; a dense animation (J = 0) can be saved as .npz or "
                         "an OBJ folder")
    s = _TO_METRES[anim.units]
    source = anim
    cr = client_range(anim)  # every weight a client sees in [0, 1] (clients clamp to it)
    anim = cr.animation
    t, j = anim.n_frames, anim.n_basis
    blob = _Blob()
    neutral = (np.asarray(anim.neutral, np.float64) * s).astype(np.float32)
    faces = np.asarray(anim.faces, np.uint32)
    v = neutral.shape[0]
    idx = blob.accessor(blob.view(faces.reshape(-1), _ELEMENT_ARRAY_BUFFER), faces.size,
                        "SCALAR", _UINT)
    idx_acc = blob.accessors[idx]
    idx_acc["min"], idx_acc["max"] = [int(faces.min())], [int(faces.max())]
    pos = blob.accessor(blob.view(neutral, _ARRAY_BUFFER), v, "VEC3", minmax=neutral)
    nrm = _unit_normals(neutral, faces).astype(np.float32)
    nor = blob.accessor(blob.view(nrm, _ARRAY_BUFFER), v, "VEC3")
    basis = (np.asarray(anim.basis, np.float64) * s).astype(np.float32)
    targets = [{"POSITION": blob.accessor(blob.view(basis[k], _ARRAY_BUFFER), v, "VEC3",
                                          minmax=basis[k])} for k in range(j)]
    times = (np.arange(t, dtype=np.float64) / anim.rate).astype(np.float32)
    tacc = blob.accessor(blob.view(times), t, "SCALAR", minmax=times)
    coeff = np.asarray(anim.coefficients, np.float32)
    wacc = blob.accessor(blob.view(coeff), t * j, "SCALAR")
    nodes = [{"name": name, "mesh": 0}]
    samplers = [{"input": tacc, "output": wacc, "interpolation": "LINEAR"}]
    channels = [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]
    if markers:
        tracks = [("marker", anim.markers), ("solved", anim.solved_markers)]
        children = []
        for prefix, arr in tracks:
            if arr is None:
                continue
            a = np.asarray(arr)  # a view on the CPU

            def track(m, a=a):  # one marker's held positions in metres (made when written)
                return _hold(a[:, m].astype(np.float64) * s).astype(np.float32)

            for m, mname in enumerate(anim.marker_names):
                ok = finite_points(a[:, m])
                first = (a[int(np.argmax(ok)), m].astype(np.float64) * s if ok.any()
                         else np.zeros(3))
                node = {"name": f"{prefix}:{mname}",
                        "translation": [float(np.float32(c)) for c in first]}
                nodes.append(node)
                ni = len(nodes) - 1
                children.append(ni)
                out = blob.accessor(blob.view(LazyPart(t * 12, partial(track, m))), t, "VEC3")
                samplers.append({"input": tacc, "output": out, "interpolation": "LINEAR"})
                channels.append({"sampler": len(samplers) - 1,
                                 "target": {"node": ni, "path": "translation"}})
                if not ok.all():  # visibility by scale, keyed only where it changes
                    change = np.flatnonzero(np.concatenate([[True], ok[1:] != ok[:-1]]))
                    kt = times[change]
                    ks = np.repeat(ok[change].astype(np.float32)[:, None], 3, axis=1)
                    kin = blob.accessor(blob.view(kt), len(kt), "SCALAR", minmax=kt)
                    kout = blob.accessor(blob.view(ks), len(kt), "VEC3")
                    samplers.append({"input": kin, "output": kout, "interpolation": "STEP"})
                    channels.append({"sampler": len(samplers) - 1,
                                     "target": {"node": ni, "path": "scale"}})
        if children:
            nodes.append({"name": "markers", "children": children})
    roots = [0] + ([len(nodes) - 1] if len(nodes) > 1 else [])
    info = {"rate": float(anim.rate), "n_frames": t, "units": anim.units,
            "invalid": _runs(~np.asarray(anim.valid)), "basis_names": list(source.basis_names),
            "marker_names": list(anim.marker_names), "generator": f"facemocap_jax {__version__}"}
    if cr.changed:  # how the morph targets map back onto the animation's basis
        info["client_range"] = {"source": cr.source.tolist(), "scale": cr.scale.tolist()}
    doc = {
        "asset": {"version": "2.0", "generator": f"facemocap_jax {__version__}"},
        "scene": 0,
        "scenes": [{"nodes": roots, "extras": {"facemocap": info}}],
        "nodes": nodes,
        "meshes": [{"name": name, "primitives": [{
            "attributes": {"POSITION": pos, "NORMAL": nor}, "indices": idx, "mode": 4,
            "targets": targets}], "weights": [0.0] * j,
            "extras": {"targetNames": list(anim.basis_names)}}],
        "animations": [{"name": "facemocap", "samplers": samplers, "channels": channels}],
        "accessors": blob.accessors,
        "bufferViews": blob.views,
        "buffers": [{"byteLength": 0}],
    }
    doc["buffers"][0]["byteLength"] = blob.nbytes
    return doc, blob.chunks()


def glb_parts(doc: dict, data: list) -> list:
    """The GLB container (glTF 2.0 binary: 12-byte header, JSON chunk padded with spaces, BIN
    chunk) of a glTF JSON dict and its buffer parts, as a list of parts to write in order.
    The dict is plain JSON (``json.dumps``: pygltflib's dataclass round trip took 0.36 s of a
    0.47 s save of a 1,000-frame take)."""
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    n_bin = sum(_part_size(p) for p in data)
    total = 12 + 8 + len(js) + 8 + n_bin
    if total >= 2**32:
        raise ValueError(f"a GLB file holds at most 4 GiB (its lengths are 32-bit), this "
                         f"animation needs {total / 2**30:.1f} GiB: save it as .gltf (+ .bin) "
                         f"or .npz")
    head = struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(js), b"JSON")
    return [head, js, struct.pack("<I4s", n_bin, b"BIN\0"), *data]


def glb_bytes(doc: dict, data: list) -> bytes:
    """GLB container bytes of a glTF JSON dict and its buffer parts (in memory)."""
    return b"".join(bytes(_part_data(p)) for p in glb_parts(doc, data))


def to_glb_bytes(anim: Animation, *, markers: bool = True) -> bytes:
    """An animation as GLB bytes, in memory: what :func:`~facemocap_jax.save_animation` writes
    to ``.glb`` (the viewer and ``fm.show`` take an Animation and call it).

    Parameters
    ----------
    anim : Animation
    markers : bool, default True
        Include the captured / solved markers as animated empty nodes.

    Returns
    -------
    bytes
        The GLB file.
    """
    anim = _check_animation(anim)
    return glb_bytes(*gltf_document(anim, markers=markers))


def write_gltf(anim: Animation, path: Path, write_files, *, markers: bool = True) -> None:
    """Write ``.glb`` (one file) or ``.gltf`` (JSON + ``<stem>.bin``) with
    ``write_files([(path, parts), ...])`` (atomic: the pair is replaced together; the parts are
    written one after the other, never joined in memory)."""
    release_memory(anim.n_frames)
    doc, data = gltf_document(anim, markers=markers)
    if path.suffix.lower() == ".glb":
        write_files([(path, glb_parts(doc, data))])
        return
    bin_path = path.with_suffix(".bin")
    doc["buffers"][0]["uri"] = bin_path.name
    bin_parts, gltf_part = _hashed_pair(doc, data)
    write_files([(bin_path, bin_parts), (path, [gltf_part])])


_HASH_KEY = "facemocap_bin_sha256"
_PLACEHOLDER = "facemocap-bin-sha256-placeholder".ljust(64, "_")


def _hashed_pair(doc: dict, data: list) -> tuple[list, LazyPart]:
    """The .bin's parts, wrapped to feed a SHA-256 as they are written, and the .gltf as a
    :class:`LazyPart` made after them (its JSON holds that hash: same length as the
    placeholder it was sized with)."""
    h = hashlib.sha256()
    made = [0]

    def make(part):
        d = _part_data(part)
        h.update(memoryview(np.ascontiguousarray(d) if isinstance(d, np.ndarray) else d)
                 .cast("B"))
        made[0] += 1
        return d

    parts = [LazyPart(_part_size(p), partial(make, p)) for p in data]
    doc["buffers"][0]["extras"] = {_HASH_KEY: _PLACEHOLDER}
    js = json.dumps(doc, indent=1).encode("utf-8")
    if js.count(_PLACEHOLDER.encode()) != 1:
        raise RuntimeError("the glTF JSON holds the .bin hash placeholder more than once")

    def gltf():
        if made[0] != len(parts):
            raise RuntimeError("the .bin must be written before its .gltf (its hash is in it)")
        return js.replace(_PLACEHOLDER.encode(), h.hexdigest().encode())

    return parts, LazyPart(len(js), gltf)


# ----------------------------------------------------------------------------------------------
# reading back


def _parse(path: Path, error) -> tuple[dict, bytes]:
    """JSON dict and binary buffer of a .glb or .gltf file (pygltflib parses the container)."""
    raw = path.read_bytes()
    try:
        if raw[:4] == b"glTF":
            version, total = struct.unpack_from("<II", raw, 4) if len(raw) >= 12 else (0, 0)
            if version != 2 or total != len(raw):
                raise error(f"{str(path)!r} is not a GLB 2.0 file (header says version "
                            f"{version}, {total} bytes; the file has {len(raw)})")
            g = pygltflib.GLTF2.load_from_bytes(raw)
            data = g.binary_blob() or b""
        else:
            g = pygltflib.GLTF2.from_json(raw.decode("utf-8"))
            data = b""
    except error:
        raise
    except Exception as err:
        raise error(f"{str(path)!r} is not a glTF/GLB file: {type(err).__name__}: {err}") \
            from None
    doc = json.loads(g.to_json())
    uri = (doc.get("buffers") or [{}])[0].get("uri")
    if not data and uri:
        if uri.startswith("data:"):
            data = g.decode_data_uri(uri)
        else:
            name = unquote(uri)  # a URI: "my%20face.bin" names "my face.bin"
            bin_path = path.parent / name
            if "/" in name or "\\" in name or not bin_path.is_file():
                raise error(f"{str(path)!r}: its buffer {uri!r} is not a file next to it")
            data = _read_bin(path, bin_path, doc["buffers"][0], error)
    return doc, data


def _read_bin(path: Path, bin_path: Path, buf: dict, error) -> bytes:
    """The external buffer of ``path``, checked against the length (and, for the files this
    library writes, the SHA-256) the .gltf records, before and after reading it."""
    n = buf.get("byteLength")
    if not _is_int(n) or n < 1:
        raise error(f"{str(path)!r}: buffers[0].byteLength is {n!r}, expected a positive "
                    f"integer")
    size = os.path.getsize(bin_path)
    if not n <= size <= n + 3:
        raise error(f"{str(path)!r} and {str(bin_path)!r} do not belong together: the .gltf "
                    f"says its buffer holds {n} bytes, {bin_path.name!r} has {size} (a pair "
                    f"half replaced? save the animation again)")
    data = bin_path.read_bytes()
    extras = buf.get("extras")
    want = extras.get(_HASH_KEY) if isinstance(extras, dict) else None
    if want is not None:
        got = hashlib.sha256(data).hexdigest()
        if got != want:
            raise error(f"{str(path)!r} and {str(bin_path)!r} do not belong together: the "
                        f".gltf was written with a .bin of SHA-256 {str(want)[:16]}..., "
                        f"{bin_path.name!r} has {got[:16]}... (a pair half replaced? save "
                        f"the animation again)")
    return data


_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_DTYPE = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


class _Bad(Exception):
    """An accessor or buffer view that does not fit the bytes present (becomes ``error``)."""


def _int(obj: dict, key: str, what: str, default=None, *, low: int = 0) -> int:
    x = obj.get(key, default)
    if not _is_int(x) or x < low:
        raise _Bad(f"{what}.{key} is {x!r}, expected an integer >= {low}")
    return x


def _check_buffer(doc: dict, data: bytes) -> None:
    """buffers[0].byteLength against the bytes present (a GLB's BIN chunk may be padded by up
    to 3 bytes)."""
    bufs = doc.get("buffers")
    if not isinstance(bufs, list) or not bufs or not isinstance(bufs[0], dict):
        raise _Bad("the file has no buffers")
    n = _int(bufs[0], "byteLength", "buffers[0]", low=1)
    if not n <= len(data) <= n + 3:
        raise _Bad(f"buffers[0].byteLength is {n}, but {len(data)} bytes of buffer data are "
                   f"present")


def _accessor(doc: dict, data: bytes, i: int) -> np.ndarray:
    """Accessor ``i`` as an array, after checking its count, type, component type and buffer
    view (offset, length, stride) against the bytes present (``_Bad`` otherwise): no
    allocation larger than the data it is read from."""
    accs, views = doc.get("accessors"), doc.get("bufferViews")
    if not _is_int(i) or not isinstance(accs, list) or not 0 <= i < len(accs) \
            or not isinstance(accs[i], dict):
        raise _Bad(f"accessor {i!r} does not exist")
    a, what = accs[i], f"accessor {i}"
    if a.get("sparse") is not None or a.get("bufferView") is None:
        raise _Bad(f"{what} is sparse or has no bufferView (not supported)")
    k = a["bufferView"]
    if not _is_int(k) or not isinstance(views, list) or not 0 <= k < len(views) \
            or not isinstance(views[k], dict):
        raise _Bad(f"{what}: its bufferView {k!r} does not exist")
    bv, vwhat = views[k], f"bufferView {k} (of accessor {i})"
    if bv.get("buffer", 0) != 0:
        raise _Bad(f"{vwhat}: buffer {bv.get('buffer')!r}, only buffer 0 is supported")
    ctype, kind = a.get("componentType"), a.get("type")
    if not _is_int(ctype) or ctype not in _DTYPE:
        raise _Bad(f"{what}.componentType is {ctype!r}, expected one of {sorted(_DTYPE)}")
    if not isinstance(kind, str) or kind not in _NCOMP:
        raise _Bad(f"{what}.type is {kind!r}, expected one of {sorted(_NCOMP)}")
    dt = np.dtype(_DTYPE[ctype])
    n = _NCOMP[kind]
    elem = n * dt.itemsize
    count = _int(a, "count", what, low=1)
    v_off = _int(bv, "byteOffset", vwhat, 0)
    v_len = _int(bv, "byteLength", vwhat, low=1)
    a_off = _int(a, "byteOffset", what, 0)
    if v_off + v_len > len(data):
        raise _Bad(f"{vwhat}: byteOffset {v_off} + byteLength {v_len} = {v_off + v_len} > "
                   f"the {len(data)} bytes of the buffer")
    stride = bv.get("byteStride", elem)
    if not _is_int(stride) or not elem <= stride <= max(252, elem):
        raise _Bad(f"{vwhat}.byteStride is {stride!r}, expected an integer from {elem} (the "
                   f"{kind} of {dt.name} of {what}) to 252")
    span = (count - 1) * stride + elem
    if a_off + span > v_len:
        raise _Bad(f"{what}: {count} x {kind} {dt.name} (stride {stride}) from byteOffset "
                   f"{a_off} need {a_off + span} bytes, its {vwhat} has {v_len}")
    start = v_off + a_off
    if stride == elem:
        out = np.frombuffer(data, dt, count * n, start)
    else:
        rows = np.frombuffer(data, np.uint8, (count - 1) * stride + n * dt.itemsize, start)
        out = np.lib.stride_tricks.as_strided(rows, (count, n * dt.itemsize), (stride, 1))
        out = np.ascontiguousarray(out).view(dt)
    return out.reshape(count, n) if n > 1 else out.reshape(count)


def _merged(info: dict, coeff: np.ndarray, basis: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """Coefficients, basis and names of the animation a file's client-range morph targets were
    made from (``extras.facemocap.client_range``, see ``_client_range``), or None when the file
    has no such record or one that does not fit its targets (the targets alone are the same
    face)."""
    rec, names = info.get("client_range"), info.get("basis_names")
    if not (isinstance(rec, dict) and isinstance(names, list)
            and all(isinstance(n, str) for n in names) and len(set(names)) == len(names)):
        return None
    src, scale = rec.get("source"), rec.get("scale")
    if not (isinstance(src, list) and all(_is_int(x) for x in src) and isinstance(scale, list)
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in scale)):
        return None
    try:
        c, b = merge_client_range(coeff, basis, np.asarray(src, np.int64).reshape(-1),
                                  np.asarray(scale, np.float64).reshape(-1), len(names))
    except (ValueError, OverflowError):
        return None
    return c, b, names


def read_gltf(path: Path, error) -> Animation:
    """An :class:`Animation` from a glTF/GLB written by :func:`write_gltf` (or any glTF whose
    first mesh has morph targets and whose first animation drives their weights)."""
    try:
        doc, data = _parse(path, error)
        _check_buffer(doc, data)
        mesh = doc["meshes"][0]
        prim = mesh["primitives"][0]
        info = doc.get("scenes", [{}])[doc.get("scene", 0)].get("extras", {}).get("facemocap", {})
        units = info.get("units", "m")
        s = 1.0 / _TO_METRES.get(units, 1.0)
        neutral = _accessor(doc, data, prim["attributes"]["POSITION"]).astype(np.float64) * s
        if "indices" in prim:
            faces = _accessor(doc, data, prim["indices"]).astype(np.int64).reshape(-1, 3)
        else:
            faces = np.arange(neutral.shape[0]).reshape(-1, 3)
        basis = np.stack([_accessor(doc, data, tg["POSITION"]) for tg in prim.get("targets", [])]
                         ).astype(np.float64) * s
        j = basis.shape[0]
        node = next(i for i, n in enumerate(doc["nodes"]) if n.get("mesh") == 0)
        anims = doc.get("animations", [])
        ch = next(c for a in anims for c in a["channels"]
                  if c["target"].get("node") == node and c["target"]["path"] == "weights")
        owner = next(a for a in anims if ch in a["channels"])
        sampler = owner["samplers"][ch["sampler"]]
        times = _accessor(doc, data, sampler["input"]).astype(np.float64)
        coeff = _accessor(doc, data, sampler["output"]).reshape(len(times), j)
        rate = float(info.get("rate") or (1.0 / np.median(np.diff(times)) if len(times) > 1
                                          else 30.0))
        valid = np.ones(len(times), bool)
        for a, b in info.get("invalid", []):
            valid[a:b] = False
        names = mesh.get("extras", {}).get("targetNames")
        merged = _merged(info, coeff, basis)
        if merged is not None:  # the morph targets are client-range parts of these elements
            coeff, basis, names = merged
        markers = solved = None
        mnames = info.get("marker_names") or None
        if mnames:
            tracks = {"marker": {}, "solved": {}}
            for c in (c for a in anims for c in a["channels"]):
                nm = doc["nodes"][c["target"].get("node", 0)].get("name", "")
                pre, _, mk = nm.partition(":")
                if pre in tracks and c["target"]["path"] in ("translation", "scale"):
                    smp = next(a for a in anims if c in a["channels"])["samplers"][c["sampler"]]
                    tracks[pre].setdefault(mk, {})[c["target"]["path"]] = (
                        _accessor(doc, data, smp["input"]), _accessor(doc, data, smp["output"]))
            arrays = {}
            for pre, tr in tracks.items():
                if not tr:
                    continue
                need = len(times) * len(mnames) * 24  # float64; each track is float32 data
                if need > 2 * len(data) + 2**20:
                    raise _Bad(f"{len(mnames)} marker names x {len(times)} frames need "
                               f"{need} bytes, more than the {len(data)} bytes of tracks")
                arr = np.full((len(times), len(mnames), 3), np.nan)
                for m, mk in enumerate(mnames):
                    if "translation" not in tr.get(mk, {}):
                        continue
                    arr[:, m] = tr[mk]["translation"][1] * s
                    if "scale" in tr[mk]:
                        kt, ks = tr[mk]["scale"]
                        key = np.searchsorted(kt, times.astype(np.float32), side="right") - 1
                        hidden = ks[np.maximum(key, 0), 0] == 0
                        arr[hidden, m] = np.nan
                arrays[pre] = arr
            markers, solved = arrays.get("marker"), arrays.get("solved")
        f32 = []  # each array cast once, and checked on the cast
        for what, arr in (("the neutral", neutral), ("the morph targets", basis),
                          ("the weights", coeff), ("the marker tracks", markers),
                          ("the solved-marker tracks", solved)):
            with np.errstate(over="ignore", invalid="ignore"):
                a32 = None if arr is None else np.asarray(arr).astype(np.float32)
            big = None if a32 is None else np.isinf(a32)
            if big is not None and big.any():
                raise _Bad(f"{what} hold {int(big.sum())} values beyond the float32 range once "
                           f"in {units if units in _TO_METRES else 'm'} (first: "
                           f"{np.asarray(arr)[big].flat[0]:.6g})")
            f32.append(a32)
        neutral, basis, coeff, markers, solved = f32
        return Animation(neutral, faces, basis, coeff, rate, basis_names=names, valid=valid,
                         markers=markers, solved_markers=solved,
                         marker_names=mnames if (markers is not None or solved is not None)
                         else None, units=units if units in _TO_METRES else "m")
    except error:
        raise
    except _Bad as err:
        raise error(f"{str(path)!r} is not a valid glTF file: {err}") from None
    except (KeyError, IndexError, StopIteration, ValueError, TypeError, json.JSONDecodeError,
            struct.error, AttributeError, MemoryError) as err:
        raise error(f"{str(path)!r} is not a glTF animation this library can read "
                    f"(a mesh with morph targets and a weights animation): "
                    f"{type(err).__name__}: {err}") from None
