"""Mutation fuzz of every reader: seed files, mutators, and the worker processes that read them.

Used by ``tests/test_fuzz.py``. Every seed is a small valid file written by the library itself
(the embedded synthetic face and take); a mutant is read in a long-lived worker process (one
``python tests/_fuzz.py`` per lane) under ``RLIMIT_DATA`` and a per-mutant wall timeout, so a
crash, a hang or a memory bomb is seen as such and does not take the test run down.

The worker protocol is one JSON object a line: the parent writes ``{"id", "reader", "path"}``,
the worker answers ``{"id", "outcome", "type", "message", "seconds", "grew_mb", "peak_mb"}``
(``grew_mb``: how far this file's read raised the resident size, the peak reset before it) where
``outcome`` is ``"loaded"``, ``"error"`` (a library error naming the file), or a failure:
``"foreign-error"`` (a ValueError of another module, e.g. ``UnicodeDecodeError``),
``"unnamed-error"`` (the message does not name the file), ``"exception"`` (any other type,
``MemoryError`` and ``RecursionError`` included) or ``"bad-result"`` (loaded, but with inf or
NaN geometry, faces out of range, ...). The parent adds ``"hang"`` (no answer within the
timeout: the worker is killed; its stack, dumped by ``faulthandler``, is in the report),
``"crash"`` (the worker died: a signal, an abort, the kernel's OOM killer) and ``"memory"``
(one small file raised the resident size by more than ``FACEMOCAP_FUZZ_GROWTH_MB``, 512 MB).
"""

from __future__ import annotations

import io
import json
import os
import re
import select
import shutil
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: reader name -> the public function a worker calls with the mutant's path
READERS = ("load_c3d", "load_trc", "load_marker_csv", "load_markers", "load_mesh",
           "load_animation", "load_calibration", "load_usd", "load_livelink")


class Seed(NamedTuple):
    """One valid file to mutate: ``target`` (the file mutated) lies in a folder with
    ``companions`` (copied unchanged beside each mutant, e.g. a ``.gltf``'s ``.bin``);
    ``read`` is the file the reader is given (``target`` or a companion)."""

    label: str   # format, as reported
    reader: str  # one of READERS
    target: str  # file name mutated
    kind: str    # mutator: "binary", "text", "mixed", "npz", "glb", "json"
    read: str    # file name read
    companions: tuple[str, ...] = ()


# ----------------------------------------------------------------------------------------------
# seeds


def write_seeds(d: Path, *, calibration: bool = True) -> list[Seed]:
    """Write the seed files into ``d`` with the library's own writers; return their specs
    (``calibration=False``: all but the calibration, which takes a calibrate call)."""
    import trimesh

    import facemocap_jax as fm

    face = fm.datasets.synthetic_face(n_rings=16, n_segments=16)
    st = fm.datasets.synthetic_take(n_frames=8, face=face, missing=0.05, seed=1)
    take = st.take
    small = fm.MarkerTake(np.asarray(take.positions)[:4, :5], take.names[:5], 30.0)
    fm.save_c3d(take, d / "take.c3d")
    fm.save_c3d(small, d / "small_mm.c3d", units="mm")
    fm.save_trc(small, d / "take.trc")
    fm.save_marker_csv(small, d / "take.csv")
    np.savez(d / "take.npz", markers=np.asarray(small.positions),
             marker_names=np.array(small.names), frame_rate=np.array(30.0))
    tri = trimesh.creation.icosahedron()
    mesh = fm.Mesh(np.asarray(tri.vertices, np.float32), np.asarray(tri.faces, np.int32))
    for ext in ("obj", "off", "ply", "stl", "glb"):
        fm.save_mesh(mesh, d / f"m.{ext}")
    tm = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces),
                         process=False)
    (d / "a.ply").write_bytes(trimesh.exchange.ply.export_ply(tm, encoding="ascii"))
    (d / "a.stl").write_text(trimesh.exchange.stl.export_stl_ascii(tm))

    if calibration:
        bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
        cal = fm.calibrate(take, bank, reference_frame=st.reference_frame, solver=fm.LSQ())
        fm.save_calibration(cal, d / "cal.npz")
    rng = np.random.default_rng(0)
    nv = mesh.n_vertices
    pos = np.asarray(small.positions)[:3, :4]
    anim = fm.Animation(mesh.vertices, mesh.faces,
                        (rng.normal(size=(2, nv, 3)) * 0.1).astype(np.float32),
                        rng.uniform(size=(3, 2)).astype(np.float32), 30.0, markers=pos,
                        solved_markers=pos + np.float32(0.01), marker_names=small.names[:4])
    fm.save_animation(anim, d / "an.glb")
    fm.save_animation(anim, d / "an.gltf")
    fm.save_animation(anim, d / "an.npz")
    fm.save_animation(anim, d / "dn.npz", dense=True)
    fm.save_animation(anim, d / "an.csv")
    fm.save_animation(anim, d / "an.c3d")
    try:
        import pxr  # noqa: F401 - usd-core is in the test extra; without it, no USD seeds
        has_usd = True
    except ImportError:
        has_usd = False
    if has_usd:
        fm.save_usd(anim, d / "an.usda")
        fm.save_usd(anim, d / "an.usdc")
        fm.save_usd(anim, d / "dn.usda", dense=True)
    vals = rng.uniform(0, 1, size=(4, 61)).astype(np.float32)
    vals[:, 52:] -= np.float32(0.5)
    fm.save_livelink(fm.Curves(fm.arkit.LIVELINK_CSV_COLUMNS, vals, 30.0), d / "ll.csv")
    seeds = [
        Seed("C3D (float, cm)", "load_c3d", "take.c3d", "binary", "take.c3d"),
        Seed("C3D (float, mm)", "load_c3d", "small_mm.c3d", "binary", "small_mm.c3d"),
        Seed("C3D (virtual markers)", "load_markers", "an.c3d", "binary", "an.c3d"),
        Seed("TRC take", "load_trc", "take.trc", "text", "take.trc"),
        Seed("CSV take", "load_marker_csv", "take.csv", "text", "take.csv"),
        Seed("npz take", "load_markers", "take.npz", "npz", "take.npz"),
        Seed("OBJ mesh", "load_mesh", "m.obj", "text", "m.obj"),
        Seed("OFF mesh", "load_mesh", "m.off", "text", "m.off"),
        Seed("PLY mesh (binary)", "load_mesh", "m.ply", "mixed", "m.ply"),
        Seed("PLY mesh (ASCII)", "load_mesh", "a.ply", "text", "a.ply"),
        Seed("STL mesh", "load_mesh", "m.stl", "binary", "m.stl"),
        Seed("STL mesh (ASCII, trimesh)", "load_mesh", "a.stl", "text", "a.stl"),
        Seed("GLB mesh", "load_mesh", "m.glb", "glb", "m.glb"),
        Seed("glTF mesh", "load_mesh", "an.gltf", "json", "an.gltf", ("an.bin",)),
        Seed("GLB animation", "load_animation", "an.glb", "glb", "an.glb"),
        Seed("glTF animation", "load_animation", "an.gltf", "json", "an.gltf", ("an.bin",)),
        Seed("glTF animation (.bin)", "load_animation", "an.bin", "binary", "an.gltf",
             ("an.gltf",)),
        Seed("npz animation (linear)", "load_animation", "an.npz", "npz", "an.npz"),
        Seed("npz animation (dense)", "load_animation", "dn.npz", "npz", "dn.npz"),
        Seed("CSV animation", "load_animation", "an.csv", "text", "an.csv"),
        Seed("calibration", "load_calibration", "cal.npz", "npz", "cal.npz"),
        Seed("USD (usda)", "load_usd", "an.usda", "text", "an.usda"),
        Seed("USD (usda, dense)", "load_usd", "dn.usda", "text", "dn.usda"),
        Seed("USD (usdc)", "load_usd", "an.usdc", "binary", "an.usdc"),
        Seed("Live Link CSV", "load_livelink", "ll.csv", "text", "ll.csv"),
        Seed("Live Link CSV (load_animation)", "load_animation", "ll.csv", "text", "ll.csv"),
    ]
    return [s for s in seeds if (has_usd or s.reader != "load_usd")
            and (calibration or s.reader != "load_calibration")]


# ----------------------------------------------------------------------------------------------
# mutators: each takes (bytes, numpy Generator) and returns (bytes, what it did)

_INTS = (0, -1, 1, 2**15 - 1, 2**16 - 1, 2**31 - 1, 2**32 - 1, -2**31, 2**63 - 1)
_PACK = ("<h", "<H", "<i", "<I", "<q", ">h", ">H", ">i", ">I", "<f", "<d", ">f")
_FLOATS = (0.0, -0.0, 1e38, -1e38, 3.4e38, float("inf"), float("-inf"), float("nan"), 1e-45)
_NUMBER_TEXT = ("1e300", "-1e300", "1e39", "3.4e38", "nan", "NaN", "inf", "-inf", "-0", "0", "-1",
                "2147483647", "4294967295", "-2147483649", "99999999999999999999999999",
                "1e-320", "0x10", "1_000", "\u0663", "\uff11\uff12", "\U0001d7d1", "", "1e",
                "--1", "1.5.5", "9" * 400)
_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_BAD_BYTES = (b"\xff", b"\xc3\x28", b"\xed\xa0\x80", b"\xf0\x9f", b"\x00", b"\xef\xbb\xbf",
              b"\r", b"\x1a", "\u00e9".encode(), "\u2028".encode())


def _binary(b: bytes, rng) -> tuple[bytes, str]:
    b = bytearray(b)
    n = len(b)
    if n == 0:
        return bytes(rng.integers(256, size=16).astype(np.uint8)), "random bytes"
    # half the mutations land in the first 2 KB (headers, parameter sections, chunk tables)
    pos = lambda: int(rng.integers(min(n, 2048))) if rng.random() < 0.5 else int(  # noqa: E731
        rng.integers(n))
    k = int(rng.integers(8))
    if k == 0:
        offs = [pos() for _ in range(int(rng.integers(1, 9)))]
        for o in offs:
            b[o] ^= 1 << int(rng.integers(8))
        return bytes(b), f"bit flips at {offs}"
    if k == 1:
        offs = [pos() for _ in range(int(rng.integers(1, 9)))]
        for o in offs:
            b[o] = int(rng.integers(256))
        return bytes(b), f"random bytes at {offs}"
    if k == 2:
        o, m = pos(), int(rng.integers(1, 64))
        b[o:o] = rng.integers(256, size=m).astype(np.uint8).tobytes()
        return bytes(b), f"{m} bytes inserted at {o}"
    if k == 3:
        o, m = pos(), int(rng.integers(1, 64))
        del b[o:o + m]
        return bytes(b), f"{m} bytes deleted at {o}"
    if k == 4:
        o = int(rng.integers(n))
        return bytes(b[:o]), f"truncated to {o} bytes"
    if k == 5:
        a = int(rng.integers(n))
        m = int(rng.integers(1, min(4096, n - a) + 1))
        o = int(rng.integers(n + 1))
        reps = int(rng.choice([1, 2, 16]))
        b[o:o] = b[a:a + m] * reps
        return bytes(b), f"bytes {a}:{a + m} copied {reps}x at {o}"
    fmt = str(rng.choice(_PACK))
    size = struct.calcsize(fmt)
    o = pos() if k == 6 else 2 * int(rng.integers(max(1, min(n, 1024) // 2)))  # word-aligned
    o = min(o, max(0, n - size))
    if fmt[-1] in "fd":
        v = float(rng.choice(_FLOATS))
    else:
        lo, hi = {"h": (-2**15, 2**15 - 1), "H": (0, 2**16 - 1), "i": (-2**31, 2**31 - 1),
                  "I": (0, 2**32 - 1), "q": (-2**63, 2**63 - 1)}[fmt[-1]]
        v = min(max(int(rng.choice(_INTS)), lo), hi)
    b[o:o + size] = struct.pack(fmt, v)
    return bytes(b), f"{fmt} {v!r} written at {o}"


def _text(b: bytes, rng) -> tuple[bytes, str]:
    lines = b.split(b"\n")
    k = int(rng.integers(12))
    nums = list(_NUMBER.finditer(b))
    if k <= 2 and nums:  # a number token replaced (several times as likely as the others)
        m = nums[int(rng.integers(len(nums)))]
        new = str(rng.choice(_NUMBER_TEXT)).encode()
        return b[:m.start()] + new + b[m.end():], f"number {m.group()!r} at {m.start()} -> {new!r}"
    if k == 3:
        i = int(rng.integers(len(lines)))
        reps = int(rng.choice([1, 2, 100]))
        lines[i + 1:i + 1] = [lines[i]] * reps
        return b"\n".join(lines), f"line {i + 1} duplicated {reps}x"
    if k == 4 and len(lines) > 1:
        i = int(rng.integers(len(lines)))
        del lines[i]
        return b"\n".join(lines), f"line {i + 1} deleted"
    if k == 5 and len(lines) > 2:
        i, j = (int(x) for x in rng.choice(len(lines), size=2, replace=False))
        lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines), f"lines {i + 1} and {j + 1} swapped"
    if k == 6:
        o = int(rng.integers(len(b) + 1))
        new = _BAD_BYTES[int(rng.integers(len(_BAD_BYTES)))]
        return b[:o] + new + b[o:], f"{new!r} inserted at {o}"
    if k == 7:
        digits = [m.start() for m in re.finditer(rb"\d", b)]
        if digits:
            o = digits[int(rng.integers(len(digits)))]
            new = chr(0x0660 + b[o] - 48).encode()  # the Arabic-Indic digit of the same value
            return b[:o] + new + b[o + 1:], f"digit at {o} -> non-ASCII {new.decode()!r}"
    if k == 8:
        seps = [m.start() for m in re.finditer(rb"[,\t ]", b)]
        if seps:
            o = seps[int(rng.integers(len(seps)))]
            new = bytes([int(rng.choice(list(b",\t ;\n")))])
            return b[:o] + new + b[o + 1:], f"separator at {o} -> {new!r}"
    if k == 9:
        new = str(rng.choice(["\r\n", "\r"])).encode()
        return b.replace(b"\n", new), f"line ends -> {new!r}"
    if k == 10:
        i = int(rng.integers(len(lines)))
        lines[i] = lines[i] + b"1" * 100_000
        return b"\n".join(lines), f"line {i + 1} extended by 100,000 digits"
    return _binary(b, rng)


def _json_value(rng):
    vals = [None, True, -1, 0, 2**31 - 1, 2**32 - 1, 2**63, 10**30, 10**400, 1e300, -1e300,
            3.4e38, float("nan"),
            "", "x", "../../../etc/passwd", "data:application/octet-stream;base64,AAAA", [],
            {}, [0] * 5, {"a": 1}]
    return vals[int(rng.integers(len(vals)))]


def _json_nodes(doc, path=()):
    yield path, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _json_nodes(v, path + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:50]):
            yield from _json_nodes(v, path + (i,))


def _json_text(b: bytes, rng) -> tuple[bytes, str]:
    """Structure-aware JSON mutation (one node replaced, removed or repeated; a nesting bomb),
    else a text mutation."""
    try:
        doc = json.loads(b)
    except (ValueError, RecursionError):
        return _text(b, rng)
    k = int(rng.integers(4))
    nodes = list(_json_nodes(doc))[1:]
    if k == 3 or not nodes:
        if rng.random() < 0.5:
            return _text(b, rng)
        depth = int(rng.choice([1000, 100_000]))
        o = b.rfind(b"}")
        bomb = b',"zz":' + b"[" * depth + b"]" * depth
        return b[:o] + bomb + b[o:], f"a nesting {depth} deep added"
    path, _ = nodes[int(rng.integers(len(nodes)))]
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    last = path[-1]
    if k == 0:
        new = _json_value(rng)
        parent[last] = new
        what = f"{list(path)} -> {new!r}"
    elif k == 1:
        del parent[last]
        what = f"{list(path)} removed"
    else:
        if isinstance(parent, list):
            parent.insert(last, parent[last])
        else:
            parent[last] = [parent[last]] * 2
        what = f"{list(path)} repeated"
    return json.dumps(doc).encode(), what


def _glb(b: bytes, rng) -> tuple[bytes, str]:
    """GLB: its JSON chunk mutated (chunk lengths kept consistent), its BIN chunk, or raw."""
    try:
        magic, _, total = struct.unpack_from("<4sII", b)
        jlen, jtype = struct.unpack_from("<II", b, 12)
        if magic != b"glTF" or jtype != 0x4E4F534A:
            raise ValueError
    except (struct.error, ValueError):
        return _binary(b, rng)
    js, rest = b[20:20 + jlen], b[20 + jlen:]
    k = int(rng.integers(3))
    if k == 0:
        return _binary(b, rng)
    if k == 1 and len(rest) > 8:
        body, what = _binary(rest[8:], rng)
        rest = rest[:8] + body  # the BIN chunk's declared length left as it was
        what = "BIN chunk: " + what
    else:
        js, what = _json_text(js.rstrip(b" "), rng)
        js = js + b" " * (-len(js) % 4)
        what = "JSON chunk: " + what
    out = struct.pack("<II", len(js), 0x4E4F534A) + js + rest
    return struct.pack("<4sII", b"glTF", 2, 12 + len(out)) + out, what


def _npy(header: str, body: bytes) -> bytes:
    h = header.encode("latin1")
    pad = -(10 + len(h) + 1) % 64
    h = h + b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h + body


def _npy_member(raw: bytes, name: str, rng) -> tuple[bytes, str]:
    try:
        hlen = struct.unpack_from("<H", raw, 8)[0]
        header, body = raw[10:10 + hlen].decode("latin1").strip(), raw[10 + hlen:]
        info = eval(header, {"__builtins__": {}}, {"True": True, "False": False})  # noqa: S307
        info = dict(info)
    except Exception:  # noqa: BLE001 - not an npy member: mutate its bytes
        return _binary(raw, rng)
    if name == "meta.json.npy":  # a JSON document stored as uint8
        text, what = _json_text(body, rng)
        info["shape"] = (len(text),)
        return _npy(repr(info), text), "meta.json: " + what
    k = int(rng.integers(5))
    if k == 0:
        shape = list(info.get("shape", ()))
        choices = [-1, 0, 1, 2**31 - 1, 2**32 - 1, 2**40, 10**30]
        if shape and rng.random() < 0.7:
            shape[int(rng.integers(len(shape)))] = int(rng.choice(choices))
        else:
            shape = shape + [int(rng.choice([1, 2, 7]))] if rng.random() < 0.5 else shape[:-1]
        info["shape"] = tuple(shape)
        return _npy(repr(info), body), f"{name}: shape -> {tuple(shape)}"
    if k == 1:
        d = str(rng.choice(["<f4", "<f8", ">f8", "<f2", "<i8", "|u1", "|b1", "<U8", "|S3", "|O",
                            "|V8", "<c16", "<M8[s]", "[('a', '<f4')]", "<f16"]))
        info["descr"] = d
        return _npy(repr(info), body), f"{name}: descr -> {d!r}"
    if k == 2:
        info["fortran_order"] = not info.get("fortran_order", False)
        return _npy(repr(info), body), f"{name}: fortran_order flipped"
    if k == 3:
        new, what = _binary(body, rng)
        return raw[:10 + hlen] + new, f"{name} data: {what}"
    new, what = _text(raw[:10 + hlen], rng)
    return new + body, f"{name} header: {what}"


def _npz(b: bytes, rng) -> tuple[bytes, str]:
    """npz: one member's npy header (shape, dtype, order) or data, or meta.json, mutated; a
    member removed or repeated; the archive re-written (stored or deflated); or raw bytes."""
    try:
        with zipfile.ZipFile(io.BytesIO(b)) as zf:
            members = [(i.filename, zf.read(i)) for i in zf.infolist()]
    except (zipfile.BadZipFile, OSError, ValueError):
        return _binary(b, rng)
    k = int(rng.integers(6))
    if k == 0 or not members:
        return _binary(b, rng)
    j = int(rng.integers(len(members)))
    name, raw = members[j]
    if k == 1:
        del members[j]
        what = f"member {name!r} removed"
    elif k == 2:
        members.insert(j, (name, raw))
        what = f"member {name!r} twice"
    else:
        new, what = _npy_member(raw, name, rng)
        members[j] = (name, new)
    comp = zipfile.ZIP_DEFLATED if rng.random() < 0.3 else zipfile.ZIP_STORED
    out = io.BytesIO()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Duplicate name"
        with zipfile.ZipFile(out, "w", comp) as zf:
            for n, data in members:
                zf.writestr(n, data)
    return out.getvalue(), what


MUTATORS = {"binary": _binary, "text": _text, "json": _json_text, "glb": _glb, "npz": _npz,
            "mixed": lambda b, rng: (_text if rng.random() < 0.5 else _binary)(b, rng)}


# ----------------------------------------------------------------------------------------------
# the worker (this file run as a script)


def _check_result(obj) -> str | None:
    """What a reader returned is usable: no inf anywhere, finite geometry, faces in range."""
    if isinstance(obj, np.ndarray):  # the self-test's reader (no need to import JAX)
        return f"inf in an array of shape {obj.shape}" if np.isinf(obj).any() else None
    import jax

    import facemocap_jax as fm

    if isinstance(obj, (fm.Mesh, fm.Animation)):
        v = np.asarray(obj.vertices if isinstance(obj, fm.Mesh) else obj.neutral)
        f = np.asarray(obj.faces)
        if not np.isfinite(v).all():
            return "non-finite vertices"
        if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
            return f"faces out of range [{f.min()}, {f.max()}] for {v.shape[0]} vertices"
    if isinstance(obj, fm.MarkerTake) and not (obj.n_frames >= 1 and obj.n_markers >= 1
                                               and np.isfinite(obj.rate) and obj.rate > 0):
        return f"empty take or bad rate {obj.rate!r}"
    if isinstance(obj, fm.Curves) and not (np.isfinite(obj.rate) and obj.rate > 0):
        return f"bad rate {obj.rate!r}"
    for leaf in jax.tree_util.tree_leaves(obj):
        a = np.asarray(leaf) if isinstance(leaf, (np.ndarray, jax.Array)) else None
        if a is not None and a.dtype.kind == "f" and np.isinf(a).any():
            return f"inf in an array of shape {a.shape}"
    return None


def _selftest(path: Path):
    """A reader that does what its file says, to check that the harness sees each failure."""
    what = path.read_text().strip()
    if what == "hang":
        time.sleep(3600)
    elif what == "abort":
        os.abort()
    elif what == "memory":
        return bytearray(3 << 30)  # over the default 2 GB cap
    elif what == "grow":  # under the cap, but more than the harness test's growth limit
        return np.ones(1 << 24)[:3] * 0  # 128 MiB touched, then freed
    elif what == "keyerror":
        raise KeyError("x")
    elif what == "foreign":
        b"\xff".decode()
    elif what == "unnamed":
        raise ValueError("a message without the file's name")
    elif what == "inf":
        return np.array([np.inf])
    elif what == "prints":  # on stdout, at the C level too: the answers must not be garbled
        print("noise")
        os.write(1, b"{not json}\n")
    elif what == "named":
        raise ValueError(f"{str(path)!r} is bad")
    return np.zeros(3)


def _pxr_open(path: Path):
    """USD's own parser on the file (no facemocap_jax code): what a file costs pxr itself."""
    from pxr import Sdf

    try:
        Sdf.Layer.FindOrOpen(str(path))
    except Exception as err:  # noqa: BLE001 - pxr's error, as the library's would be
        raise ValueError(f"{str(path)!r}: {err}") from None
    return np.zeros(3)


def _status_kb(key: str) -> int:
    """A ``/proc/self/status`` size in kB (0 where there is no /proc: no growth check)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _reset_peak() -> int:
    """Reset the peak resident size (``VmHWM``, Linux >= 4.0) and return the current one (kB)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass
    return _status_kb("VmRSS")


def _cap_memory() -> None:
    """``RLIMIT_DATA`` = ``FACEMOCAP_FUZZ_MEM_MB`` (2048; never above the hard limit)."""
    import resource

    mem = int(os.environ.get("FACEMOCAP_FUZZ_MEM_MB", "2048")) << 20
    hard = resource.getrlimit(resource.RLIMIT_DATA)[1]
    if hard != resource.RLIM_INFINITY:
        mem = min(mem, hard)
    resource.setrlimit(resource.RLIMIT_DATA, (mem, hard))


def _worker() -> None:
    import faulthandler
    import resource
    import warnings

    _cap_memory()
    faulthandler.enable()
    timeout = float(os.environ.get("FACEMOCAP_FUZZ_TIMEOUT", "20"))
    readers = {"selftest": _selftest, "pxr_open": _pxr_open}
    warnings.simplefilter("ignore")
    if os.environ.get("FACEMOCAP_FUZZ_PRELOAD") == "1":  # before "ready": not in a mutant's time
        import facemocap_jax as fm

        readers.update({name: getattr(fm, name) for name in READERS})
        try:
            from pxr import Usd  # noqa: F401
        except ImportError:
            pass
    # the answers go to a copy of stdout; what a reader prints (Python or C) goes to stderr
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    print(json.dumps({"ready": True}), file=out, flush=True)
    for line in sys.stdin:
        job = json.loads(line)
        path = Path(job["path"])
        faulthandler.dump_traceback_later(max(1.0, timeout - 2), exit=False)
        rss0 = _reset_peak()
        t0 = time.perf_counter()
        res = {"id": job["id"], "type": None, "message": None}
        try:
            if job["reader"] not in readers:  # facemocap_jax imported on first use
                import facemocap_jax as fm

                readers.update({name: getattr(fm, name) for name in READERS})
            obj = readers[job["reader"]](path)
            problem = _check_result(obj)
            res["outcome"] = "loaded" if problem is None else "bad-result"
            res["message"] = problem
        except ValueError as err:
            own = type(err) is ValueError or type(err).__module__.startswith("facemocap_jax")
            res["outcome"] = ("error" if path.name in str(err) else "unnamed-error") if own \
                else "foreign-error"
            res["type"], res["message"] = type(err).__name__, str(err)[:600]
        except BaseException as err:  # noqa: BLE001 - the point: report what else came out
            import traceback

            res["outcome"], res["type"] = "exception", type(err).__name__
            tb = traceback.extract_tb(err.__traceback__)[-3:]
            res["message"] = (str(err)[:400] + " | at " + " <- ".join(
                f"{Path(f.filename).name}:{f.lineno}" for f in reversed(tb)))
        faulthandler.cancel_dump_traceback_later()
        res["seconds"] = time.perf_counter() - t0
        res["grew_mb"] = max(0, _status_kb("VmHWM") - rss0) / 1024  # this file's peak
        res["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(res), file=out, flush=True)


# ----------------------------------------------------------------------------------------------
# the parent: lanes of workers


class _Lane:
    def __init__(self, log: Path):
        self.log = log
        self.proc = None
        self.job = None
        self.started = 0.0
        self.buf = b""

    def start(self, env) -> None:
        self.err = open(self.log, "ab")
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.err, env=env, cwd=str(ROOT))
        self.buf = b""
        self.ready = False

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait()
            for s in (self.proc.stdin, self.proc.stdout):
                s.close()
        self.err.close()
        self.proc = None

    def send(self, job: dict) -> None:
        self.job, self.started = job, time.monotonic()
        self.proc.stdin.write((json.dumps({k: job[k] for k in ("id", "reader", "path")})
                               + "\n").encode())
        self.proc.stdin.flush()

    def lines(self):
        chunk = os.read(self.proc.stdout.fileno(), 1 << 16)
        if not chunk:
            return None
        self.buf += chunk
        *done, self.buf = self.buf.split(b"\n")
        return [json.loads(x) for x in done if x.strip()]

    def stderr_tail(self) -> str:
        self.err.flush()
        return self.log.read_bytes()[-3000:].decode(errors="replace")


def run_cases(jobs: list[dict], workdir: Path, *, lanes: int = 2, timeout: float = 20.0,
              startup: float = 120.0, preload: bool = True,
              growth: float | None = None) -> tuple[list[dict], dict]:
    """Read every job (``{"id", "reader", "path", ...}``) in worker processes; return one
    result per job (the job's fields plus the worker's answer, or ``outcome`` "hang" /
    "crash") and totals (``workers_started``, ``peak_mb``, ``grew_mb``, ``slowest_s``).
    ``preload``: the workers import facemocap_jax (and pxr) before they take a job. A file
    whose reading raises the worker's resident size by more than ``growth`` MB (default
    ``FACEMOCAP_FUZZ_GROWTH_MB``, 512) is a failure, ``"memory"``, whatever it gave."""
    if growth is None:
        growth = float(os.environ.get("FACEMOCAP_FUZZ_GROWTH_MB", "512"))
    env = dict(os.environ, JAX_PLATFORMS="cpu", FACEMOCAP_FUZZ_TIMEOUT=str(timeout),
               FACEMOCAP_FUZZ_PRELOAD="1" if preload else "0",
               PYTHONPATH=os.pathsep.join([str(ROOT)] + [
                   p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    env.pop("XLA_FLAGS", None)
    todo = list(reversed(jobs))
    results: list[dict] = []
    stats = {"workers_started": 0, "peak_mb": 0.0, "grew_mb": 0.0, "slowest_s": 0.0,
             "slowest": None}
    pool = [_Lane(workdir / f"worker{i}.log") for i in range(lanes)]

    def fresh(lane):
        lane.start(env)
        stats["workers_started"] += 1
        lane.started = time.monotonic()

    try:
        for lane in pool:
            fresh(lane)
        while todo or any(lane.job is not None for lane in pool):
            for lane in pool:
                if lane.ready and lane.job is None and todo:
                    lane.send(todo.pop())
            busy = [lane for lane in pool if lane.job is not None or not lane.ready]
            if not busy:
                break
            ready, _, _ = select.select([lane.proc.stdout for lane in busy], [], [], 0.5)
            now = time.monotonic()
            for lane in busy:
                if lane.proc.stdout in ready:
                    got = lane.lines()
                    if got is None:  # the worker died
                        code = lane.proc.wait()
                        tail = lane.stderr_tail()
                        if lane.job is None:
                            raise RuntimeError(f"a fuzz worker died at start (exit {code}):\n"
                                               + tail)
                        results.append(dict(lane.job, outcome="crash", type=f"exit {code}",
                                            message=tail[-1500:]))
                        lane.job = None
                        lane.kill()
                        fresh(lane)
                        continue
                    for r in got:
                        if r.get("ready"):
                            lane.ready = True
                            continue
                        assert r["id"] == lane.job["id"], (r, lane.job)
                        if r["grew_mb"] > growth:
                            r = dict(r, outcome="memory", type=f"{r['grew_mb']:.0f} MB",
                                     message=f"reading it raised the worker's resident size by "
                                     f"{r['grew_mb']:.0f} MB (> {growth:g} MB); it gave "
                                     f"{r['outcome']} {r['type']}: {r['message']}")
                        stats["grew_mb"] = max(stats["grew_mb"], r["grew_mb"])
                        results.append(dict(lane.job, **r))
                        stats["peak_mb"] = max(stats["peak_mb"], r["peak_mb"])
                        if r["seconds"] > stats["slowest_s"]:
                            stats["slowest_s"] = r["seconds"]
                            stats["slowest"] = lane.job["label"]
                        lane.job = None
                elif lane.job is not None and now - lane.started > timeout:
                    job = lane.job
                    lane.proc.kill()
                    lane.proc.wait()
                    time.sleep(0.05)
                    results.append(dict(job, outcome="hang", type=f"> {timeout:g} s",
                                        message=lane.stderr_tail()[-1500:]))
                    lane.job = None
                    lane.kill()
                    fresh(lane)
                elif not lane.ready and now - lane.started > startup:
                    raise RuntimeError("a fuzz worker did not start in time:\n"
                                       + lane.stderr_tail())
    finally:
        for lane in pool:
            if lane.proc is not None:
                lane.proc.stdin.close()
                lane.kill()
    return results, stats


def make_cases(seed_dir: Path, seeds: list[Seed], case_dir: Path, n: int, rng) -> list[dict]:
    """``n`` mutants of every seed, each in a folder of its own with the seed's companions."""
    jobs = []
    for s in seeds:
        src = (seed_dir / s.target).read_bytes()
        for _ in range(n):
            data, what = MUTATORS[s.kind](src, rng)
            d = case_dir / f"{len(jobs):05d}"
            d.mkdir()
            for c in s.companions:
                shutil.copyfile(seed_dir / c, d / c)
            suffix = Path(s.target).suffix
            name = f"fz{len(jobs):05d}{suffix}" if s.target == s.read else s.target
            (d / name).write_bytes(data)
            read = name if s.target == s.read else s.read
            jobs.append({"id": len(jobs), "reader": s.reader, "path": str(d / read),
                         "label": s.label, "mutation": what, "mutant": str(d / name)})
    return jobs


def _read_once(reader: str, path: str) -> None:
    """``python tests/_fuzz.py --read READER PATH``: read one mutant as a worker does (same
    memory cap; no timeout) and show the full traceback."""
    _cap_memory()
    import facemocap_jax as fm

    obj = getattr(fm, reader)(path)
    print(f"loaded {type(obj).__name__}; check: {_check_result(obj) or 'ok'}")


if __name__ == "__main__" and sys.argv[1:] == ["--worker"]:
    _worker()
elif __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "--read":
    sys.path.insert(0, str(ROOT))
    _read_once(sys.argv[2], sys.argv[3])
