"""A calibration file read with every invariant the solve relies on checked (private; issue 30).

:func:`~facemocap_jax.load_calibration` reads through :func:`read_calibration`:

* only the members the layout names (``meta.json``, the ten arrays, the solver state's arrays,
  the performer's three) are opened; each one's sizes are checked before it is decompressed:
  its zip directory entry against deflate's limit, its npy header's shape and dtype against the
  layout, with the counts taken from ``meta.json`` (markers ``N``, feature points ``M``, shapes
  ``K``, basis elements ``K + E``) and the meshes' vertex counts from their headers (so a
  member is never larger than the other members imply; an unused member, however large, is
  never read);
* ``meta.json`` is bounded (:data:`MAX_META` bytes) and parsed with its nesting limited;
* every field is checked: names unique, the rigid markers (3 or more) and the nose among the
  markers, ``feature_columns`` equal to each feature point's column among the markers (-1 where
  it has none), a finite positive scale, a finite non-negative ``max_gap`` (at most
  :data:`MAX_GAP`), the rotation orthonormal with determinant +1, the arrays finite (NaN only
  where a marker may be missing: ``reference``, ``positions``), face indices in range,
  ``basis_names`` starting with the shapes' names, ``feature_basis`` starting with
  ``features.deltas``, the solver and its state rebuilt from their settings, the state's known
  fields in range.

Any failure is one :class:`CalibrationFormatError` (a ``ValueError``) naming the file and the
field, e.g. ``load_calibration: 'cal.npz': alignment.scale must be finite and > 0, got 0.0``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from .io._common import _check_npy_size

__all__ = ["CalibrationFormatError", "read_calibration"]

#: Largest ``meta.json`` read (bytes).
MAX_META = 16 << 20
#: Deepest JSON nesting accepted in ``meta.json`` (the layout needs 4).
MAX_DEPTH = 32
#: Largest ``max_gap`` (seconds) accepted: a day.
MAX_GAP = 86400.0
#: Bound on the members the layout names, together, before any is decompressed: at most
#: :data:`FREE_BYTES` plus :data:`MAX_RATIO` times what they occupy in the file (real float
#: arrays shrink a few times under deflate; a run of zeros 1000 times: a decompression bomb).
FREE_BYTES = 256 << 20
MAX_RATIO = 64
#: Tolerance of the rotation's orthonormality (``|R^T R - I|``, max) and of ``det R = 1``.
ROTATION_TOL = 1e-4

#: The arrays every calibration holds.
ARRAYS = ("alignment.reference", "alignment.rotation", "alignment.feature_columns",
          "alignment.positions", "features.neutral", "features.deltas", "neutral", "faces",
          "basis", "feature_basis")
PERFORMER = ("performer.vertices", "performer.faces", "performer.basis")


class CalibrationFormatError(ValueError):
    """A calibration file that cannot be used: the message names the file and the field."""


def read_calibration(p: Path, fmt: str, version: int) -> tuple[dict, dict]:
    """``(arrays, meta)`` of the calibration file ``p`` (format name ``fmt``, layout
    ``version``), every member and field checked (see the module); arrays include
    ``"meta.json"`` (the raw bytes) and only the members the layout names."""
    r = _Reader(p)
    try:
        zf = zipfile.ZipFile(p)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise r.error("", f"is not an npz file (cannot read it as an .npz archive: {err})") \
            from None
    with zf:
        r.zf = zf
        r.members = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
        if "meta.json" not in r.members:
            raise r.error("", f"is not a facemocap_jax calibration (it lacks meta.json; it has "
                              f"{sorted(r.members)[:8]})")
        raw = r.array("meta.json", (None,), "u", bound=MAX_META)
        meta = _meta(r, raw)
        if meta.get("format") != fmt:
            raise r.error("", f"is not a facemocap_jax calibration (format "
                              f"{meta.get('format')!r})")
        if meta.get("version") != version:
            raise r.error("", f"is calibration layout version {meta.get('version')!r}; this "
                              f"facemocap_jax reads version {version} (calibrate again with "
                              f"this version)")
        _check_total(r, meta)
        z = {"meta.json": raw}
        z.update(_check(r, meta))
    return z, meta


class _Reader:
    """One file's members, read one at a time after their sizes are checked."""

    def __init__(self, p: Path):
        self.p = p
        self.zf = None
        self.members: set = set()

    def error(self, field: str, what: str) -> CalibrationFormatError:
        where = f"{field} " if field else ""
        return CalibrationFormatError(f"load_calibration: {str(self.p)!r}: {where}{what}")

    def header(self, key: str):
        """(shape, dtype) of member ``key`` after the zip entry's sizes are checked."""
        if key not in self.members:
            raise self.error("", f"lacks the array {key!r} (a damaged or foreign calibration "
                                    f"file)")
        try:
            shape, dtype = _check_npy_size(self.zf, key)
        except Exception as err:  # zip, npy header
            raise self.error(key, f"cannot be read ({type(err).__name__}: {err})") from None
        return tuple(int(s) for s in shape), dtype

    def array(self, key: str, shape: tuple, kinds: str, *, bound: int | None = None):
        """Member ``key``: its header's shape must be ``shape`` (None: any length there) and
        its dtype of one of the numpy ``kinds``; only then is it decompressed."""
        got, dtype = self.header(key)
        if len(got) != len(shape) or any(w is not None and g != w for g, w in zip(got, shape)):
            want = "(" + ", ".join("any" if w is None else str(w) for w in shape) + ")"
            raise self.error(key, f"must have shape {want}, got {got}")
        if dtype.kind not in kinds or dtype.hasobject or dtype.itemsize > 8:
            raise self.error(key, f"must be of kind {kinds!r} (float: f, int: iu, bool: b), "
                                  f"got {dtype}")
        if bound is not None and int(np.prod(got, dtype=object)) * dtype.itemsize > bound:
            raise self.error(key, f"declares {got} of {dtype}, more than {bound} bytes")
        try:
            with self.zf.open(key + ".npy") as fh:
                return np.lib.format.read_array(fh, allow_pickle=False)
        except Exception as err:
            raise self.error(key, f"cannot be read ({type(err).__name__}: {err})") from None


def _check_total(r: _Reader, meta: dict) -> None:
    """The members the layout names, together, declare (zip directory) no more than
    :data:`FREE_BYTES` + :data:`MAX_RATIO` x their stored bytes."""
    named = [*ARRAYS, *PERFORMER]
    named += [k for k in r.members if k.startswith("state.")]
    infos = [r.zf.getinfo(k + ".npy") for k in named if k in r.members]
    full = sum(i.file_size for i in infos)
    stored = sum(i.compress_size for i in infos)
    if full > FREE_BYTES + MAX_RATIO * stored:
        big = max(infos, key=lambda i: i.file_size)
        raise r.error("", f"declares {full} bytes in its arrays once decompressed but stores "
                          f"{stored} (more than {MAX_RATIO}:1 beyond {FREE_BYTES} bytes: a "
                          f"decompression bomb?; largest {big.filename!r}: {big.file_size} "
                          f"bytes from {big.compress_size}); refused before decompressing them")


def _depth(s: str) -> int:
    """The deepest nesting of brackets in JSON text (outside strings)."""
    depth = most = 0
    in_str = esc = False
    for ch in s:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            most = max(most, depth)
        elif ch in "]}":
            depth -= 1
    return most


def _meta(r: _Reader, raw: np.ndarray) -> dict:
    try:
        text = bytes(np.asarray(raw, np.uint8)).decode()
        if _depth(text) > MAX_DEPTH:
            raise ValueError(f"nested deeper than {MAX_DEPTH} levels")
        meta = json.loads(text)
    except (ValueError, UnicodeDecodeError, RecursionError, OverflowError) as err:
        raise r.error("meta.json", f"is unreadable ({type(err).__name__}: {err})") from None
    if not isinstance(meta, dict):
        raise r.error("meta.json", f"must be a JSON object, got {type(meta).__name__}")
    return meta


# ----------------------------------------------------------------------------------------------
# fields


def _section(r, meta: dict, key: str) -> dict:
    v = meta.get(key)
    if not isinstance(v, dict):
        raise r.error(key, f"must be a JSON object, got {type(v).__name__}")
    return v


def _names(r, field: str, v, *, at_least: int = 0) -> tuple:
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
        raise r.error(field, f"must be a list of strings, got {_short(v)}")
    if len(v) < at_least:
        raise r.error(field, f"must hold at least {at_least} names, got {len(v)}")
    seen, dup = set(), []
    for s in v:
        if s in seen and s not in dup:
            dup.append(s)
        seen.add(s)
    if dup:
        raise r.error(field, f"must be unique, got duplicates {dup[:5]}")
    return tuple(v)


def _number(r, field: str, v, *, low: float | None = None, high: float | None = None,
            strict_low: bool = False, integer: bool = False) -> float:
    ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok_type:
        kind = "an int" if integer else "a number"
        raise r.error(field, f"must be {kind}, got {_short(v)}")
    rng = ""
    try:  # json reads any number of digits: an integer past float's range is out of range
        as_float = float(v)
    except OverflowError:
        as_float = float("inf")
    f = as_float if not integer else v
    if low is not None:
        rng = f"{'>' if strict_low else '>='} {low:g}"
    if high is not None:
        rng += f"{' and ' if rng else ''}<= {high:g}"
    bad = not np.isfinite(as_float) or (low is not None and (f <= low if strict_low else f < low)
                                        ) or (high is not None and f > high)
    if bad:
        got = repr(v) if len(repr(v)) <= 60 else _short(v)
        raise r.error(field, f"must be finite{' and ' + rng if rng else ''}, got {got}")
    return f


def _short(v) -> str:
    s = repr(v)
    return f"{type(v).__name__} {s[:60]}{'...' if len(s) > 60 else ''}"


def _finite(r, key: str, a: np.ndarray, *, nan_ok: bool = False) -> None:
    bad = np.isinf(a) if nan_ok else ~np.isfinite(a)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise r.error(key, f"must be finite{' (NaN where missing)' if nan_ok else ''}: "
                           f"{int(bad.sum())} values are not (first at {first}: {a[first]!r})")


def _check(r: _Reader, meta: dict) -> dict:
    a = _section(r, meta, "alignment")
    markers = _names(r, "alignment.markers", a.get("markers"), at_least=3)
    rigid = _names(r, "alignment.rigid", a.get("rigid"), at_least=3)
    out = [n for n in rigid if n not in markers]
    if out:
        raise r.error("alignment.rigid", f"must be among alignment.markers, got {out[:5]}")
    nose = a.get("nose")
    if nose is not None and (not isinstance(nose, str) or nose not in markers):
        raise r.error("alignment.nose", f"must be None or one of alignment.markers, got "
                                        f"{_short(nose)}")
    _number(r, "alignment.reference_frame", a.get("reference_frame"), low=0, integer=True)
    _number(r, "alignment.scale", a.get("scale"), low=0.0, strict_low=True)
    _number(r, "alignment.max_gap", a.get("max_gap"), low=0.0, high=MAX_GAP)
    f = _section(r, meta, "features")
    names = _names(r, "features.names", f.get("names"), at_least=3)
    shapes = _names(r, "features.example_names", f.get("example_names"), at_least=1)
    basis_names = _names(r, "basis_names", meta.get("basis_names"), at_least=len(shapes))
    if basis_names[:len(shapes)] != shapes:
        raise r.error("basis_names", "must start with features.example_names (the shapes, in "
                                     "order)")
    n, m, k, j = len(markers), len(names), len(shapes), len(basis_names)
    z = {}
    z["alignment.reference"] = ref = r.array("alignment.reference", (n, 3), "f")
    _finite(r, "alignment.reference", ref, nan_ok=True)
    rows = ref[[markers.index(x) for x in rigid]]
    if not np.isfinite(rows).all():
        raise r.error("alignment.reference", "must be finite at the rigid markers")
    z["alignment.rotation"] = rot = r.array("alignment.rotation", (3, 3), "f")
    _finite(r, "alignment.rotation", rot)
    r64 = rot.astype(np.float64)
    off = float(np.abs(r64.T @ r64 - np.eye(3)).max())
    det = float(np.linalg.det(r64))
    if off > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise r.error("alignment.rotation", f"must be a rotation (orthonormal, determinant +1), "
                                            f"got |R^T R - I| = {off:.3g}, det = {det:.6g}")
    z["alignment.feature_columns"] = cols = r.array("alignment.feature_columns", (m,), "iu")
    want = np.asarray([markers.index(x) if x in markers else -1 for x in names], np.int64)
    if not np.array_equal(cols.astype(np.int64), want):
        i = int(np.argmax(cols.astype(np.int64) != want))
        raise r.error("alignment.feature_columns", f"must give each feature point's column "
                                                   f"among alignment.markers (-1: none): "
                                                   f"feature {i} ({names[i]!r}) has "
                                                   f"{int(cols[i])}, expected {int(want[i])}")
    z["alignment.positions"] = pos = r.array("alignment.positions", (m, 3), "f")
    _finite(r, "alignment.positions", pos, nan_ok=True)
    z["features.neutral"] = fn = r.array("features.neutral", (m, 3), "f")
    _finite(r, "features.neutral", fn)
    z["features.deltas"] = fd = r.array("features.deltas", (k, m, 3), "f")
    _finite(r, "features.deltas", fd)
    z.update(_mesh(r, ("neutral", "faces", "basis"), j, "(V, 3) with V >= 3"))
    z["feature_basis"] = fb = r.array("feature_basis", (j, m, 3), "f")
    _finite(r, "feature_basis", fb)
    if not np.array_equal(fb[:k], fd):
        raise r.error("feature_basis", "must start with features.deltas (the shapes at the "
                                       "feature points)")
    if any(x in r.members for x in PERFORMER):
        z.update(_mesh(r, PERFORMER, j, "(V', 3)"))
    z.update(_state(r, meta, m))
    return z


def _mesh(r, keys: tuple, j: int, want: str) -> dict:
    """The members ``keys`` = (vertices, faces, basis) of a mesh and its ``j``-element basis:
    the vertex count ``V >= 3`` from the vertices' header (``want``: the shape, in messages),
    finite vertices and basis, faces in range."""
    vkey, fkey, bkey = keys
    v = r.header(vkey)[0]
    if len(v) != 2 or v[1] != 3 or v[0] < 3:
        raise r.error(vkey, f"must have shape {want}, got {v}")
    z = {vkey: r.array(vkey, v, "f")}
    _finite(r, vkey, z[vkey])
    z[fkey] = _faces(r, fkey, v[0])
    z[bkey] = r.array(bkey, (j, v[0], 3), "f")
    _finite(r, bkey, z[bkey])
    return z


def _faces(r, key: str, n_vertices: int) -> np.ndarray:
    faces = r.array(key, (None, 3), "iu")
    if faces.shape[0] == 0:
        raise r.error(key, "must hold at least one face")
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise r.error(key, f"indices must lie in [0, {n_vertices}), got [{int(faces.min())}, "
                           f"{int(faces.max())}]")
    return faces


#: Known solver-state fields: (shape with "M" for the feature points, kinds) of arrays, or the
#: range of numbers.
_STATE_ARRAYS = {"used": (("M",), "b"), "positions": (("M", 3), "f"), "rigid_center": ((3,), "f")}
_STATE_NUMBERS = {"rigid_scale": dict(low=0.0, strict_low=True), "mix": dict(low=0.0, high=1.0),
                  "ridge": dict(low=0.0), "symmetry": dict(low=0.0), "md": dict(low=0.0)}


def _state(r, meta: dict, m: int) -> dict:
    from .solvers import solver_from_settings
    from .solvers._base import state_from_npz

    s = _section(r, meta, "solver")
    if not isinstance(s.get("name"), str) or not isinstance(s.get("settings"), dict):
        raise r.error("solver", "must hold a name (str) and settings (object)")
    try:
        solver = solver_from_settings(s["name"], s["settings"])
        solver.check()
    except Exception as err:  # unknown name, a setting of another type or out of range
        raise r.error("solver", f"cannot be rebuilt from its settings "
                                f"({type(err).__name__}: {err})") from None
    st = meta.get("state")
    if not isinstance(st, dict):
        raise r.error("state", f"must be a JSON object, got {_short(st)}")
    z = {}
    for name in solver.state_type._fields:
        key = f"state.{name}"
        if key in r.members:
            shape, kinds = _STATE_ARRAYS.get(name, (None, "fiub"))
            if shape is None:
                shape = tuple(None for _ in r.header(key)[0])
            z[key] = arr = r.array(key, tuple(m if d == "M" else d for d in shape), kinds)
            if arr.dtype.kind == "f":
                _finite(r, key, arr, nan_ok=name == "positions")
        elif name in st:
            if name in _STATE_NUMBERS:
                _number(r, key, st[name], **_STATE_NUMBERS[name])
        elif name not in _defaults(solver.state_type):
            raise r.error(key, f"is missing ({solver.state_type.__name__})")
    if "state.used" in z and not z["state.used"].any():
        raise r.error("state.used", "must mark at least one feature point")
    try:
        state_from_npz(solver.state_type, z, st, "state.")
    except Exception as err:
        raise r.error("state", f"cannot be rebuilt ({type(err).__name__}: {err})") from None
    return z


def _defaults(state_type) -> dict:
    return getattr(state_type, "_field_defaults", {})
