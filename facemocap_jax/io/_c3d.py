"""C3D marker files: a structural check of header and parameters, then ezc3d."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .._checks import check_option
from ..types import MarkerTake
from ._common import (
    _UNITS_TO_CM,
    C3DFormatError,
    _atomic_target,
    _check_take,
    _finish,
    _read_path,
    _scaled_for_write,
    _unique_names,
    _unit_factor,
    _write_path,
)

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


