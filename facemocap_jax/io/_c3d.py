"""C3D marker files: our own reader and writer, checked against ezc3d.

The header and the parameter section are walked here and every size they imply is checked
against the file before the point block is read (with numpy, in chunks), so a malformed file
gives a :class:`C3DFormatError` naming the file and the reason, never a crash, a hang or a
large allocation. ezc3d (the reference these files are tested against) reads at most 65,535
frames and no MIPS files; this reader reads both.

Layout (c3d.org): a 512-byte header (byte 0: first parameter block, byte 1: 0x50; 16-bit words:
2 points, 3 analog values a frame, 4/5 first/last frame, 7-8 scale (float), 9 data start block,
11-12 rate), the parameter section (4 bytes, byte 3 the processor: 84 Intel, 85 DEC, 86 MIPS,
then group and parameter records chained by offsets), then the data: per frame, per point
x, y, z and a residual word (int16 scaled by ``POINT:SCALE``, or float32 when the scale is
negative), then the analog values.
"""

from __future__ import annotations

import math
import struct
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .._files import _atomic_target, _read_path, _write_path
from .._validate import check_option, default_float
from ..types import MarkerTake
from ._common import (
    _UNITS_TO_CM,
    C3DFormatError,
    _check_precision,
    _check_take,
    _scaled_for_write,
    _short,
    _unique_names,
    _unit_factor,
)

# processor byte -> (name, byte order); DEC stores VAX F-floats (little-endian words)
_PROCESSORS = {84: ("Intel", "<"), 85: ("DEC", "<"), 86: ("MIPS", ">")}
_HEADER_FRAMES = 65535  # the header's last-frame word is 16 bits
_CHUNK_BYTES = 1 << 24  # point-block bytes read (or written) at a time
_PAD = " \x00"  # strings are padded with spaces, by some writers with NULs


def _c3d_error(p: Path, msg: str) -> C3DFormatError:
    return C3DFormatError(f"{str(p)!r} is not a valid C3D file: {msg}")


def _floats(raw, proc: int) -> np.ndarray:
    """float64 values of 4-byte floats stored by processor ``proc`` (``raw``: bytes or uint8)."""
    buf = np.frombuffer(raw, dtype=np.uint8) if isinstance(raw, (bytes, bytearray)) else raw
    if proc != 85:
        with np.errstate(invalid="ignore"):  # signalling NaNs from corrupt bytes
            return buf.view(_PROCESSORS[proc][1] + "f4").astype(np.float64)
    w = buf.view("<u2").reshape(-1, 2).astype(np.uint32)  # VAX F: word 0 = sign, exp, mantissa
    bits = (w[:, 0] << 16) | w[:, 1]
    exp = ((bits >> 23) & 0xFF).astype(np.int64)
    val = np.ldexp(1.0 + (bits & 0x7FFFFF) / 2.0**23, exp - 129)
    return np.where(exp == 0, 0.0, np.where(bits >> 31, -val, val))


# ----------------------------------------------------------------------------------------------
# parameters


def _decode(typ: int, dims: bytes, raw: bytes, proc: int):
    if typ == -1:
        text = raw.decode("latin-1")
        if len(dims) < 2:
            return [text]
        w = dims[0]
        return [text[i:i + w] for i in range(0, len(text), w)] if w else []
    if typ == 1:
        return np.frombuffer(raw, np.int8).astype(np.int64)
    if typ == 2:
        return np.frombuffer(raw, _PROCESSORS[proc][1] + "i2").astype(np.int64)
    return _floats(raw, proc)


def _walk_params(p: Path, buf: bytes, strict_end: int, proc: int) -> dict:
    """``{GROUP: {NAME: value}}`` from the parameter section ``buf`` (its first 4 bytes included).

    Records are followed to the end of the chain (offset 0 or an empty name), also past the
    declared block count (``strict_end``; writers understate it) up to the data start; a record
    that starts past ``strict_end`` and does not parse ends the walk instead of failing it.
    Parameters whose group has no group record go into a group named ``GROUP<id>``.
    """
    end = _PROCESSORS[proc][1]
    pos, n = 4, len(buf)
    groups: dict[int, str] = {}
    found: list[tuple[int, str, object]] = []
    for _ in range(100000):
        strict = pos < strict_end
        try:
            rec = _record(buf, pos, end, proc)
        except ValueError as err:
            if strict:
                raise _c3d_error(p, f"{err} (parameter section byte {pos})") from None
            break
        if rec is None:
            break
        gid, name, value, nxt = rec
        if gid < 0:
            groups.setdefault(-gid, name)
        else:
            found.append((gid, name, value))
        if nxt is None or nxt >= n:
            break
        pos = nxt
    params: dict[str, dict] = {}
    for gid, name, value in found:
        params.setdefault(groups.get(gid, f"GROUP{gid}"), {}).setdefault(name, value)
    return params


def _record(buf: bytes, pos: int, end: str, proc: int):
    """One record: ``(gid, NAME, value or None, next position or None)``, None at the end."""
    n = len(buf)
    if pos + 2 > n:
        raise ValueError("a parameter record runs past the end of the file / the data start")
    nlen, gid = struct.unpack_from("bb", buf, pos)
    nlen = abs(nlen)  # negative: locked
    if nlen == 0:
        return None
    q = pos + 2 + nlen
    if q + 2 > n:
        raise ValueError("a parameter record runs past the end of the file / the data start")
    raw_name = buf[pos + 2:q]
    if not all(32 <= c < 127 for c in raw_name):
        raise ValueError(f"parameter name is not ASCII: {bytes(raw_name)!r}")
    if gid == 0:
        raise ValueError(f"record {raw_name.decode()!r} has group id 0")
    name = raw_name.decode().upper()
    off = struct.unpack_from(end + "h", buf, q)[0]
    body = q + 2
    value = None
    if gid < 0:
        if body + 1 > n or body + 1 + buf[body] > n:
            raise ValueError(f"group record {name!r} is cut off")
    else:
        if body + 2 > n:
            raise ValueError(f"parameter {name!r} is cut off")
        typ, ndim = struct.unpack_from("b", buf, body)[0], buf[body + 1]
        if typ not in (-1, 1, 2, 4):
            raise ValueError(f"parameter {name!r} has data type {typ}")
        if ndim > 7:
            raise ValueError(f"parameter {name!r} has {ndim} dimensions")
        if body + 2 + ndim > n:
            raise ValueError(f"parameter {name!r} is cut off")
        dims = buf[body + 2:body + 2 + ndim]
        d0 = body + 2 + ndim
        dpos = d0 + abs(typ) * math.prod(dims)
        if dpos + 1 > n or dpos + 1 + buf[dpos] > n:
            raise ValueError(f"parameter {name!r} data run past the end of the file / the data "
                             "start")
        value = _decode(typ, bytes(dims), bytes(buf[d0:dpos]), proc)
    if off == 0:
        return gid, name, value, None
    if off < 0:
        raise ValueError(f"record {name!r} has a negative offset {off}")
    return gid, name, value, q + off


def _get(params: dict, group: str, name: str):
    return params.get(group, {}).get(name)


def _count(value) -> int | None:
    """A count stored as int16 (read as unsigned) or float; None when absent or not a count."""
    if value is None or isinstance(value, list) or not np.size(value):
        return None
    v = np.ravel(value)[0]
    if np.issubdtype(np.asarray(value).dtype, np.integer):
        return int(v) & 0xFFFF  # int16 counts beyond 32767 are stored as unsigned words
    v = float(v)
    return int(v) if np.isfinite(v) and 0 <= v < 2**31 and v == int(v) else None


def _count32(value) -> int | None:
    """A 32-bit count stored as two 16-bit words, low first (TRIAL:ACTUAL_*_FIELD), else as
    :func:`_count` reads it."""
    if value is None or isinstance(value, list) or np.size(value) < 2 or \
            not np.issubdtype(np.asarray(value).dtype, np.integer):
        return _count(value)
    lo, hi = (int(x) & 0xFFFF for x in np.ravel(value)[:2])
    return lo + 65536 * hi


# ----------------------------------------------------------------------------------------------
# layout


class _Layout(NamedTuple):
    proc: int
    float_data: bool
    scale: float          # multiplier of integer data
    n_points: int
    n_analog: int         # analog values a frame
    data_offset: int
    n_frames: int
    params: dict
    rate: float           # the header's
    notes: tuple          # what was read differently from what a field says (for warnings)

    @property
    def value_bytes(self) -> int:
        return 4 if self.float_data else 2

    @property
    def frame_bytes(self) -> int:
        return (4 * self.n_points + self.n_analog) * self.value_bytes


def _c3d_layout(p: Path) -> _Layout:
    """Walk header and parameters; check every size they imply against the file size."""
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
        if proc not in _PROCESSORS:
            raise _c3d_error(p, f"processor type byte is {proc}, expected 84 (Intel), 85 (DEC) "
                                "or 86 (MIPS)")
        h16 = struct.unpack(_PROCESSORS[proc][1] + "256H", head)
        data_start = h16[8]
        doff = (data_start - 1) * 512
        if data_start < 2 or doff < poff + 4:
            raise _c3d_error(p, f"data start block {data_start} points into the header or the "
                                "parameter section")
        strict_end = poff + 512 * nblocks
        fh.seek(poff)
        buf = fh.read(max(strict_end, doff) - poff)
    params = _walk_params(p, buf, strict_end - poff, proc)
    hscale, hrate = _floats(head[12:16] + head[20:24], proc)
    return _fit_layout(p, size, proc, h16, doff, params, float(hscale), float(hrate))


def _fit_layout(p, size, proc, h16, doff, params, hscale, hrate) -> _Layout:
    """Choose point count, data format and frame count consistent with the data size."""
    notes: list[str] = []
    n_analog = h16[2]
    used = _count(_get(params, "POINT", "USED"))
    if not (used or h16[1]):
        n_chan = _count(_get(params, "ANALOG", "USED"))
        if n_chan is None:
            n_chan = n_analog // max(h16[9], 1)
        # a valid file (EMG, force plates), just not one with markers
        if n_chan or n_analog:
            raise C3DFormatError(f"{str(p)!r} holds no 3D points, only {n_chan} analog "
                                 "channels (load_c3d reads 3D marker points)")
        raise C3DFormatError(f"{str(p)!r} holds no 3D points (POINT:USED and the header's "
                             "point count are 0)")
    pscale = _get(params, "POINT", "SCALE")
    pscale = float(np.ravel(pscale)[0]) if pscale is not None and not isinstance(
        pscale, list) and np.size(pscale) else None
    if pscale is not None and not np.isfinite(pscale):
        pscale = None
    scale = hscale if pscale is None or pscale == 0 else pscale
    first, last = h16[3], h16[4]
    header_frames = last - first + 1 if last >= first else 0
    long_frames = _count32(_get(params, "POINT", "LONG_FRAMES"))
    start = _count32(_get(params, "TRIAL", "ACTUAL_START_FIELD"))
    stop = _count32(_get(params, "TRIAL", "ACTUAL_END_FIELD"))
    trial = stop - start + 1 if start is not None and stop is not None and stop >= start else None
    big = long_frames or trial
    frames = [header_frames]
    if big and big > header_frames:
        # a header clamped at 65535 is no count of its own; any other may be right (and the
        # long count a leftover), so it is the fallback when the data do not hold ``big``
        frames = [big] if header_frames == _HEADER_FRAMES else [big, header_frames]
    # candidates, the parameters first (as ezc3d reads), then the header's disagreeing values
    counts = [c for c in dict.fromkeys([used, h16[1]]) if c]
    formats = list(dict.fromkeys([scale < 0] + ([hscale < 0] if np.isfinite(hscale) else [])))
    avail = max(size - doff, 0)

    def fits(n, is_float, T):
        left = avail - T * (4 * n + n_analog) * (4 if is_float else 2)
        return left >= 0, 0 <= left < 512

    choice = None
    for T in frames:
        options = [(n, f) for f in formats for n in counts]
        exact = [o for o in options if fits(*o, T)[1]]
        loose = [o for o in options if fits(*o, T)[0]]
        if exact or loose:
            choice = ((exact or loose)[0], T)
            break
    if choice is None:
        n, is_float = counts[0], formats[0]
        fb = (4 * n + n_analog) * (4 if is_float else 2)
        if len(counts) > 1:
            raise C3DFormatError(
                f"{str(p)!r} is inconsistent: the header says {h16[1]} points and POINT:USED "
                f"{used}; the data ({avail} bytes) hold fewer than the {frames[-1]} declared "
                "frames of either")
        what = "header" if frames[0] == header_frames else (
            "POINT:LONG_FRAMES" if long_frames else "TRIAL:ACTUAL_*_FIELD")
        raise C3DFormatError(
            f"{str(p)!r} is truncated: the {what} declares {frames[0]} frames but the file "
            f"({size} bytes) holds only {avail // fb} complete frames")
    (n, is_float), T = choice
    if T == 0:
        raise _c3d_error(p, f"the header declares no frames (first {first}, last {last})")
    if len(counts) > 1:
        notes.append(f"the header says {h16[1]} points and POINT:USED {used}; read {n} (the "
                     "count the data size fits)")
    if big and big > header_frames and T != big:
        notes.append(f"{'POINT:LONG_FRAMES' if long_frames else 'TRIAL:ACTUAL_*_FIELD'} says "
                     f"{big} frames but the data hold fewer; read the header's {T}")
    if is_float != (scale < 0):
        notes.append(f"POINT:SCALE ({scale:g}) and the header scale ({hscale:g}) disagree on "
                     f"integer vs float data; read {'float' if is_float else 'integer'} data "
                     "(the format the data size fits)")
        scale = hscale
    return _Layout(proc, is_float, abs(scale) if not is_float else 1.0, n, n_analog, doff, T,
                   params, hrate, tuple(notes))


# ----------------------------------------------------------------------------------------------
# reading


def _read_points(p: Path, lay: _Layout, factor: float) -> np.ndarray:
    """(T, M, 3) positions in the output units, NaN where missing, read in chunks."""
    T, M = lay.n_frames, lay.n_points
    out = np.empty((T, M, 3), dtype=default_float())
    fb, pb = lay.frame_bytes, 4 * M * lay.value_bytes
    step = max(1, _CHUNK_BYTES // fb)
    mult = factor * (1.0 if lay.float_data else float(np.float32(lay.scale)))
    end = _PROCESSORS[lay.proc][1]
    with open(p, "rb") as fh:
        fh.seek(lay.data_offset)
        for t0 in range(0, T, step):
            n = min(step, T - t0)
            chunk = fh.read(n * fb)
            if len(chunk) < n * fb:  # the file shrank since its size was checked
                raise C3DFormatError(f"{str(p)!r} is truncated: frame {t0 + len(chunk) // fb} "
                                     f"of the {T} declared is cut off")
            raw = np.frombuffer(chunk, np.uint8).reshape(n, fb)[:, :pb]
            raw = np.ascontiguousarray(raw)
            if lay.float_data:
                vals = _floats(raw.reshape(-1), lay.proc).reshape(n, M, 4)
            else:
                vals = raw.view(end + "i2").astype(np.float64).reshape(n, M, 4)
            with np.errstate(over="ignore", invalid="ignore"):
                xyz = (vals[..., :3] * mult).astype(out.dtype)
            gone = (vals[..., 3] < 0) | np.all(vals[..., :3] == 0, axis=-1) | \
                ~np.isfinite(xyz).all(axis=-1)
            xyz[gone] = np.nan
            out[t0:t0 + n] = xyz
    return out


def load_c3d(path, *, units: str = "cm", file_units: str | None = None) -> MarkerTake:
    """Read the 3D marker points of a C3D file (analog data are ignored).

    Parameters
    ----------
    path : str or os.PathLike
        A C3D file: Intel, DEC (VAX floats) or MIPS/SGI (big-endian) byte order, integer or
        float data, any length (``POINT:LONG_FRAMES`` or ``TRIAL:ACTUAL_START_FIELD`` /
        ``ACTUAL_END_FIELD`` past the header's 65,535 frames).
    units : {"cm", "mm", "m"}, default "cm"
        Units of the returned positions (the library works in cm).
    file_units : str, optional
        Units of the file's numbers; by default ``POINT:UNITS`` (read by prefix: ``'mete'`` is
        metres; ``"mm"`` when absent, the C3D default).

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64). NaN where a point is missing: a
        negative residual word (the C3D "invalid" flag), an exact (0, 0, 0) position (the gap
        of writers that keep the residual), or a value that is not finite. Names from
        ``POINT:LABELS`` (+ ``LABELS2``, ... beyond 255 markers), spaces trimmed; empty or
        duplicate labels are made unique (``M007``, ``name_2``). Rate from ``POINT:RATE``
        (header rate if absent), as the shortest decimal of its float32 value. Strings
        (labels, ``POINT:UNITS``) are stripped of padding spaces and NULs.

    Raises
    ------
    FileNotFoundError
        No such file.
    C3DFormatError
        Not a C3D file, corrupt, truncated (the declared frames are checked against the data
        present), or holding no 3D points (a valid analog-only file: the message says so and
        how many analog channels it holds).

    Warns
    -----
    UserWarning
        Naming the file: when more than half of the samples are missing, when ``POINT:UNITS``
        is absent and the positions span less than 10 mm (metres, probably), and when counts
        in the file disagree (header vs ``POINT:USED``, ``LONG_FRAMES`` vs the data): the
        message says which value was used; when labels repeat (naming them); and when the
        points lie so far from the origin that float32 rounds them by more than 0.01 mm (the
        coordinates are kept; re-centre the take).
    """
    check_option(units, "units", tuple(_UNITS_TO_CM))
    p = _read_path(path, "C3D file")
    lay = _c3d_layout(p)
    params = lay.params
    labels: list[str] = []
    for key in ["LABELS"] + [f"LABELS{k}" for k in range(2, 100)]:
        val = _get(params, "POINT", key)
        if not isinstance(val, list):
            break
        labels.extend(s.strip(_PAD) for s in val)
    M = lay.n_points
    labels = (labels + [""] * M)[:M]
    seen: dict[str, int] = {}
    for lab in labels:
        if lab:
            seen[lab] = seen.get(lab, 0) + 1
    dups = {lab: k for lab, k in seen.items() if k > 1}
    if dups:
        warnings.warn(f"{str(p)!r}: duplicate POINT:LABELS {_short(dups)} (label: count); the "
                      "repeats are renamed <label>_2, <label>_3, ... in file order",
                      UserWarning, stacklevel=2)
    rate = _get(params, "POINT", "RATE")
    rate = float(np.ravel(rate)[0]) if rate is not None and not isinstance(rate, list) and \
        np.size(rate) else 0.0
    if not rate > 0:
        rate = lay.rate
    if not (np.isfinite(rate) and 0 < rate < 1e9):
        raise _c3d_error(p, f"no positive point rate (POINT:RATE / header), got {rate}")
    rate = float(str(np.float32(rate)))  # C3D stores float32: 29.97 reads back as 29.97
    units_absent = False
    if file_units is None:
        u = _get(params, "POINT", "UNITS")
        u = u[0].strip(_PAD) if isinstance(u, list) and u and u[0].strip(_PAD) else ""
        units_absent, file_units = not u, u or "mm"
    factor = _unit_factor(file_units, units, p, C3DFormatError)
    pos = _read_points(p, lay, factor)
    notes = list(lay.notes)
    missing = float(np.isnan(pos[..., 0]).mean())
    if missing > 0.5:
        notes.append(f"{missing:.0%} of the marker samples are missing")
    if units_absent and missing < 1 and factor:
        span_mm = float(np.max(np.nanmax(pos, axis=(0, 1)) - np.nanmin(pos, axis=(0, 1)))) / factor
        if span_mm < 10:
            notes.append(f"POINT:UNITS is absent, so the values were read as mm, but the "
                         f"markers span only {span_mm:.3g} mm; if the file is in metres, pass "
                         "file_units='m'")
    for note in notes:
        warnings.warn(f"{str(p)!r}: {note}", UserWarning, stacklevel=2)
    _check_precision(pos, units, p)
    return MarkerTake(pos, tuple(_unique_names(labels)), rate)


# ----------------------------------------------------------------------------------------------
# writing


def _group(gid: int, name: str) -> bytes:
    nb = name.encode()
    return struct.pack("<bb", len(nb), -gid) + nb + struct.pack("<hB", 3, 0)


def _param(gid: int, name: str, typ: int, dims, data: bytes) -> bytes:
    nb = name.encode()
    body = struct.pack("<bB", typ, len(dims)) + bytes(dims) + data + b"\0"
    return struct.pack("<bb", len(nb), gid) + nb + struct.pack("<h", 2 + len(body)) + body


def _strings(gid: int, name: str, values) -> bytes:
    width = max([len(v) for v in values] + [1])
    dims = [width] if len(values) == 1 else [width, len(values)]
    return _param(gid, name, -1, dims, b"".join(v.ljust(width).encode() for v in values))


def _words(values) -> bytes:
    return struct.pack(f"<{len(values)}H", *(int(v) & 0xFFFF for v in values))


def _c3d_prologue(T: int, M: int, names, rate: float, units: str) -> bytes:
    """Header and parameter section of a float, Intel C3D with ``M`` points, ``T`` frames."""
    head_frames = min(T, _HEADER_FRAMES)

    def section(data_start: int) -> bytes:
        recs = [_group(1, "POINT"), _param(1, "USED", 2, [], _words([M])),
                _param(1, "SCALE", 4, [], struct.pack("<f", -1.0)),
                _param(1, "RATE", 4, [], struct.pack("<f", rate)),
                _param(1, "DATA_START", 2, [], _words([data_start])),
                _param(1, "FRAMES", 2, [], _words([head_frames])),
                _strings(1, "UNITS", [units])]
        for k in range(0, M, 255):
            recs.append(_strings(1, "LABELS" if k == 0 else f"LABELS{k // 255 + 1}",
                                 list(names[k:k + 255])))
        recs += [_group(2, "ANALOG"), _param(2, "USED", 2, [], _words([0])),
                 _param(2, "RATE", 4, [], struct.pack("<f", rate))]
        if T > _HEADER_FRAMES:
            recs += [_param(1, "LONG_FRAMES", 4, [], struct.pack("<f", T)), _group(3, "TRIAL"),
                     _param(3, "ACTUAL_START_FIELD", 2, [2], _words([1, 0])),
                     _param(3, "ACTUAL_END_FIELD", 2, [2], _words([T & 0xFFFF, T >> 16]))]
        last = bytearray(recs[-1])  # the chain ends with a zero offset
        last[2 + last[0]:4 + last[0]] = b"\0\0"
        body = b"\x01\x50\x00\x54" + b"".join(recs[:-1]) + bytes(last)
        nblocks = -(-len(body) // 512)
        return bytes([1, 0x50, nblocks, 84]) + body[4:].ljust(512 * nblocks - 4, b"\0")

    data_start = 2 + len(section(0)) // 512
    head = bytearray(512)
    head[0:2] = b"\x02\x50"
    struct.pack_into("<HHHHHfHHf", head, 2, M, 0, 1, head_frames, 10, -1.0, data_start, 0, rate)
    struct.pack_into("<H", head, 298, 0x3039)
    return bytes(head) + section(data_start)


def _write_c3d(fh, prologue: bytes, data: np.ndarray) -> None:
    """Prologue, then the point block in chunks (x, y, z, residual: 0, or -1 when missing)."""
    fh.write(prologue)
    T, M = data.shape[:2]
    step = max(1, _CHUNK_BYTES // (16 * M))
    for t0 in range(0, T, step):
        xyz = data[t0:t0 + step]
        miss = np.isnan(xyz).any(axis=-1)
        block = np.empty(xyz.shape[:2] + (4,), dtype="<f4")
        block[..., :3] = np.where(miss[..., None], 0.0, xyz)
        block[..., 3] = np.where(miss, -1.0, 0.0)
        fh.write(block.tobytes())
    fh.write(b"\0" * _padding(T, M))


def _padding(T: int, M: int) -> int:
    """Zeros to the next 512-byte block, as most writers add; none past the header's 65535
    frames, where ezc3d (without its ROTATION group) reads frames up to the end of the file."""
    return 0 if T > _HEADER_FRAMES else -(T * M * 16) % 512


def _c3d_size(prologue: bytes, T: int, M: int) -> int:
    return len(prologue) + T * M * 16 + _padding(T, M)


def _verify_c3d(tmp: str, path: Path, prologue: bytes, T: int, M: int) -> None:
    """The temp file has the size written and a header / parameters that read back."""
    want = _c3d_size(prologue, T, M)
    got = Path(tmp).stat().st_size
    try:
        lay = _c3d_layout(Path(tmp)) if got == want else None
    except C3DFormatError:
        lay = None
    if lay is None or (lay.n_frames, lay.n_points) != (T, M):
        raise OSError(f"writing {str(path)!r} failed: the temporary file ({got} bytes, expected "
                      f"{want}) does not read back as {T} frames x {M} points (disk full?); "
                      "the destination is unchanged")


def save_c3d(take: MarkerTake, path, *, units: str = "cm") -> None:
    """Write a take as a float C3D file (Intel byte order), atomically.

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm (the library unit), T, M >= 1, any T. Names must be
        printable ASCII without leading/trailing spaces (C3D pads labels with spaces).
    path : str or os.PathLike
        Destination ``.c3d``; the folder must exist.
    units : {"cm", "mm", "m"}, default "cm"
        ``POINT:UNITS`` written. With ``"cm"`` the values are stored unscaled, so
        :func:`load_c3d` returns the float32 values bit for bit.

    Notes
    -----
    Missing markers (NaN) are written as VICON does: position 0 and residual -1; other points
    get residual 0 (a point exactly at the origin therefore reads back as missing).
    ``POINT:RATE`` is the take's rate (float32); labels beyond 255 go to ``POINT:LABELS2``, ...
    Takes longer than the header's 65,535 frames are written whole, with ``POINT:LONG_FRAMES``
    and ``TRIAL:ACTUAL_START_FIELD`` / ``ACTUAL_END_FIELD`` giving the length and the header's
    frame count clamped at 65535 (ezc3d 1.7.2 then reads to the end of the file, so it gets the
    whole take too; there is no block padding after the last frame). The temp file's size and
    header are checked before it replaces ``path``.
    """
    pos, names, rate = _check_take(take)
    for n in names:
        if not n or n != n.strip() or not all(32 <= ord(ch) < 127 for ch in n) or len(n) > 255:
            raise ValueError("marker names for C3D must be 1-255 printable ASCII characters "
                             f"without leading or trailing spaces; got {n!r}")
    T, M = pos.shape[:2]
    p = _write_path(path)
    data = _scaled_for_write(pos, units)
    if np.any(np.abs(data[np.isfinite(data)]) > np.finfo(np.float32).max):
        raise ValueError("take positions exceed the float32 range of a C3D file")
    if not np.isfinite(np.float32(rate)):
        raise ValueError(f"rate {rate} exceeds the float32 range of a C3D file")
    prologue = _c3d_prologue(T, M, names, rate, units)
    with _atomic_target(p, lambda tmp: _verify_c3d(tmp, p, prologue, T, M)) as tmp:
        with open(tmp, "wb") as fh:
            _write_c3d(fh, prologue, data)
