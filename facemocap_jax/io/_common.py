"""Shared pieces of the readers and writers: errors, suffix checks, units, npz, take checks.

Paths and atomic writes are in :mod:`facemocap_jax._files`.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from .._validate import check_option, default_float
from ..types import MarkerTake

_UNITS_TO_CM = {"mm": 0.1, "cm": 1.0, "m": 100.0}


class MeshFormatError(ValueError):
    """A mesh or animation file that cannot be read (bad syntax, bad indices, no triangles)."""


class MarkerFormatError(ValueError):
    """A marker file (TRC, CSV, npz) whose content does not match its format."""


class C3DFormatError(MarkerFormatError):
    """A C3D file that is not a C3D file, is corrupt, or is truncated."""


# ----------------------------------------------------------------------------------------------
# suffixes and number formats


def _suffix(path: Path, allowed: Sequence[str], what: str) -> str:
    ext = path.suffix.lower().lstrip(".")
    if ext not in allowed:
        raise ValueError(f"{what} format is chosen by the file suffix, one of "
                         f"{tuple('.' + a for a in allowed)}; got {path.suffix!r} in {str(path)!r}")
    return ext


def _short(value, limit: int = 200) -> str:
    """``repr(value)`` cut to about ``limit`` characters (``...`` and the full length appended),
    so that a message quoting a file's content stays one readable line."""
    return _cut(repr(value), limit)


def _cut(text: str, limit: int = 200) -> str:
    """``text`` cut to about ``limit`` characters, as :func:`_short`."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} characters)"


def _ascii_number(text: str) -> bool:
    """Whether ``text`` may go to ``float()`` / ``int()`` as a file's number: ASCII, no ``_``
    (both take other scripts' digits and Python's ``1_000``, which no file format means)."""
    return text.isascii() and "_" not in text


def _fmt_for(dtype) -> str:
    return "%.17g" if np.dtype(dtype) == np.float64 else "%.9g"



# ----------------------------------------------------------------------------------------------
# text files: strict UTF-8, bounded lines, blank lines skipped at C speed

_NONBLANK = re.compile(rb"[^ \t\r\n\f\v]")
_CHUNK = 1 << 16


def _decode(raw: bytes, p: Path, error, offset: int = 0, line: int | None = None) -> str:
    """``raw`` as UTF-8; bytes that are not UTF-8 are an ``error`` naming the file, the byte
    offset in it (``offset`` is that of ``raw[0]``) and the line when known."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        at = f" line {line}," if line is not None else ""
        raise error(f"{str(p)!r}{at} byte {offset + err.start}: {raw[err.start:err.end]!r} is "
                    f"not UTF-8 text ({err.reason}); save the file as UTF-8") from None


def read_text(p: Path, error) -> str:
    """The whole text of a UTF-8 file (a leading BOM dropped), strictly decoded (:func:`_decode`)."""
    raw = p.read_bytes()
    bom = raw.startswith(b"\xef\xbb\xbf")
    return _decode(raw[3:] if bom else raw, p, error, 3 if bom else 0)


class TextLines:
    """The non-blank lines of a UTF-8 text file, read in pieces of bounded size.

    Iterating yields each line that holds something other than whitespace, from its first
    character that is not (leading whitespace dropped) to its ``\n`` (what :func:`csv.reader`
    takes); :attr:`line` is the 1-based number of the last line
    yielded. A UTF-8 BOM is dropped. Runs of blank lines are skipped without a Python step per
    line (a file of blank lines costs about what reading it costs); a line longer than
    ``max_line`` bytes is an ``error`` before it is held whole (memory stays within
    ``max_line`` plus one piece), and so are bytes that are not UTF-8 (naming the byte offset).
    Only ``\n`` ends a line (LF or CRLF files; a CR-only file reads as one long line).
    """

    def __init__(self, p: Path, error, *, max_line: int, what: str = "line"):
        self.p, self.error, self.max_line, self.what = p, error, int(max_line), what
        self.line = 0

    def __iter__(self) -> Iterator[str]:
        buf, base, lineno, eof, first = bytearray(), 0, 0, False, True
        seek = 0  # where to look on for the end of a partial line (bytes already searched)
        with open(self.p, "rb") as fh:
            while not eof:
                piece = fh.read(_CHUNK)
                eof = not piece
                buf += piece
                if first and (len(buf) >= 3 or eof):
                    first = False
                    if buf.startswith(b"\xef\xbb\xbf"):
                        del buf[:3]
                        base = 3
                pos = 0
                while True:
                    m = _NONBLANK.search(buf, pos)
                    if m is None:  # blank to the end: count its lines, drop it
                        lineno += buf.count(b"\n", pos)
                        pos = len(buf)
                        break
                    start = m.start()  # a line's leading whitespace is dropped
                    lineno += buf.count(b"\n", pos, start)
                    end = buf.find(b"\n", max(start, seek))
                    if end < 0 and not eof:  # a partial line: read on, searched up to here
                        pos, seek = start, len(buf) - start
                        break
                    seek = 0
                    stop = len(buf) if end < 0 else end + 1  # the last line may have no end
                    if stop - start > self.max_line:
                        self._too_long(lineno + 1, base + start)
                    self.line = lineno = lineno + 1
                    yield _decode(bytes(buf[start:stop]), self.p, self.error, base + start,
                                  lineno)
                    pos = stop
                del buf[:pos]
                base += pos
                if len(buf) > self.max_line:
                    self._too_long(lineno + 1, base)

    def _too_long(self, line: int, at: int):
        raise self.error(f"{str(self.p)!r} line {line} (from byte {at}) is longer than "
                         f"{self.max_line} bytes, the longest {self.what} this reader takes (not "
                         "a file of this format, or no LF line ends?)")


# ----------------------------------------------------------------------------------------------
# npz


def read_npz(p: Path, keys: Sequence[str], error=ValueError, *, optional: Sequence[str] = (),
             what: str = "") -> dict:
    """The named arrays of an ``.npz`` file (no pickles), read once.

    Parameters
    ----------
    p : pathlib.Path
        The file.
    keys : sequence of str
        Arrays that must be present.
    error : type, default ValueError
        The exception raised (with the file name and what is wrong).
    optional : sequence of str
        Arrays returned when present. With neither ``keys`` nor ``optional`` naming an array it
        is not returned, unless ``optional`` is ``"*"`` (every array).
    what : str
        A prefix for the messages (the calling function's name).
    """
    pre = f"{what}: " if what else ""
    try:
        z = np.load(str(p), allow_pickle=False)
    except Exception as err:  # not a zip / not npz / truncated
        raise error(f"{pre}{str(p)!r} is not an npz file (cannot read it as an .npz archive: "
                    f"{err})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise error(f"{pre}{str(p)!r} is not an npz file (cannot read it as an .npz archive: "
                    "it holds a single array)")
    with z:
        missing = [k for k in keys if k not in z.files]
        if missing:
            raise error(f"{pre}{str(p)!r} is not the expected file; it lacks the arrays "
                        f"{missing} (it has {sorted(z.files)})")
        names = z.files if optional == "*" else [k for k in (*keys, *optional) if k in z.files]
        try:
            for k in names:
                _check_npy_size(z.zip, k)
            out = {k: z[k] for k in names}
            for k, a in out.items():
                _check_code_points(a, k)
            return out
        except Exception as err:
            raise error(f"{pre}cannot read {str(p)!r} ({err})") from None


def _check_code_points(a: np.ndarray, key: str) -> None:
    """A unicode array holds Unicode characters only: numpy stores any 32-bit number, and one
    past U+10FFFF makes ``str()`` raise ``SystemError``; a surrogate cannot be written as UTF-8."""
    if a.dtype.kind != "U" or a.dtype.itemsize == 0 or a.size == 0:
        return
    codes = np.ascontiguousarray(a).reshape(-1).view(np.dtype("u4").newbyteorder(
        a.dtype.byteorder))
    bad = (codes > 0x10FFFF) | ((codes >= 0xD800) & (codes <= 0xDFFF))
    if bad.any():
        raise ValueError(f"the array {key!r} holds {int(bad.sum())} values that are not Unicode "
                         f"characters (first: code point {int(codes[bad][0]):#x})")


def _check_npy_size(zf, key: str) -> tuple[tuple, np.dtype]:
    """The array ``key`` of an npz archive declares no more bytes than its entry holds (so a
    corrupt header cannot make numpy allocate terabytes before the read fails). Returns the
    header's shape and dtype."""
    info = zf.getinfo(key + ".npy")
    archive = getattr(zf.fp, "seek", None) and _archive_size(zf)
    if archive is not None and info.header_offset + info.compress_size > archive:
        raise ValueError(f"the entry {key!r} declares {info.compress_size} stored bytes at "
                         f"byte {info.header_offset} but the archive holds {archive} bytes")
    # deflate cannot expand more than ~1032:1; a stored entry is not expanded at all
    most = info.compress_size if info.compress_type == 0 else 1100 * info.compress_size + 1024
    if info.file_size > most:
        raise ValueError(f"the entry {key!r} declares {info.file_size} bytes but holds "
                         f"{info.compress_size} compressed bytes (at most {most} once expanded)")
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)  # 2.0 and 3.0: the same layout
        shape, _, dtype = read(fh)
        head = fh.tell() if fh.seekable() else 0
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if dtype.hasobject or need > info.file_size - head:
        raise ValueError(f"the array {key!r} declares shape {shape} of {dtype} ({need} bytes) "
                         f"but its entry holds {info.file_size - head} bytes")
    return shape, dtype


def _archive_size(zf) -> int | None:
    try:
        here = zf.fp.tell()
        end = zf.fp.seek(0, 2)
        zf.fp.seek(here)
        return end
    except (OSError, AttributeError, ValueError):
        return None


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


_UNIT_WORDS = {"millimeters": "mm", "millimetres": "mm", "millimeter": "mm", "millimetre": "mm",
               "centimeters": "cm", "centimetres": "cm", "centimeter": "cm", "centimetre": "cm",
               "meters": "m", "metres": "m", "meter": "m", "metre": "m"}


def _unit_factor(file_units: str, units: str, path: Path, err=MarkerFormatError) -> float:
    """Factor from ``file_units`` to ``units``. Unit words may be cut short (C3D writers store
    ``'mete'`` or ``'mill'``): three or more letters that start exactly one unit's name read as
    that unit."""
    check_option(units, "units", tuple(_UNITS_TO_CM))
    fu = str(file_units).strip(" \x00").lower()  # C3D strings may be padded with NULs
    if fu not in _UNITS_TO_CM:
        hits = {u for w, u in _UNIT_WORDS.items() if len(fu) >= 3 and w.startswith(fu)}
        if len(hits) != 1:
            raise err(f"{str(path)!r}: unknown units {file_units!r}; expected one of "
                      f"{tuple(_UNITS_TO_CM)} (pass file_units= to override)")
        fu = hits.pop()
    return _UNITS_TO_CM[fu] / _UNITS_TO_CM[units]


_PRECISION_MM = 0.01  # the rounding error (mm) past which a far-off take is reported


def _check_precision(pos: np.ndarray, units: str, path: Path) -> None:
    """Warn (naming the file) when ``pos`` (in ``units``) lies so far from the origin that its
    dtype rounds a coordinate by more than 0.01 mm.

    The coordinates are not changed: re-centring them silently would move the take away from
    the frame of the calibration, reference pose or other takes. float32 has a 24-bit
    significand, so this starts at about 164 m (1.6e4 cm) from the origin; a take offset by
    1e6 cm rounds by up to 0.3 mm. The fix is the user's: subtract a reference point before
    saving the file, or enable x64 (float64 positions)."""
    if pos.size == 0 or not np.issubdtype(pos.dtype, np.floating):
        return
    with np.errstate(invalid="ignore"):
        hi, lo = np.fmax.reduce(pos, axis=None), np.fmin.reduce(pos, axis=None)
    far = max(abs(float(hi)), abs(float(lo))) if np.isfinite(hi) else 0.0
    if not far:
        return
    mm = 10.0 * _UNITS_TO_CM.get(units, 1.0)
    err_mm = float(np.spacing(pos.dtype.type(far))) / 2 * mm
    if err_mm > _PRECISION_MM:
        warnings.warn(
            f"{str(path)!r}: the take's coordinates reach {far:.6g} {units} from the origin, "
            f"where {pos.dtype} rounds them by up to {err_mm:.3g} mm (more than "
            f"{_PRECISION_MM} mm); re-centre the take (subtract a reference point) before "
            "saving it, or enable x64 for float64 positions", UserWarning, stacklevel=4)


def _finish(pos64: np.ndarray, names, rate, factor: float, path: Path,
            units: str = "cm") -> MarkerTake:
    """The take of a marker file: scaled, a sample with a NaN coordinate all NaN, in the
    default float; values beyond its range and a bad take (duplicate names, ...) are errors
    naming the file.

    The float64 file values are cast to the default float (float32 unless x64) as they are:
    a take so far from the origin that float32 rounds it by more than 0.01 mm gives a
    ``UserWarning`` naming the file and suggesting to re-centre (:func:`_check_precision`); the
    coordinates are never shifted silently."""
    with np.errstate(over="ignore", invalid="ignore"):
        pos = (pos64 * factor).astype(default_float())
    pos[np.isnan(pos).any(axis=-1)] = np.nan
    inf = np.isinf(pos).any(axis=-1)
    if inf.any():
        t, m = (int(i) for i in np.argwhere(inf)[0])
        raise MarkerFormatError(
            f"{str(path)!r}: {int(inf.sum())} samples are infinite or beyond the {pos.dtype} "
            f"range once scaled (first: frame {t + 1}, marker {_short(names[m])}, file value "
            f"{pos64[t, m].tolist()})")
    _check_precision(pos, units, path)
    try:
        return MarkerTake(pos, tuple(names), rate)
    except ValueError as err:
        raise MarkerFormatError(f"{str(path)!r}: {_cut(str(err), 400)}") from None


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
    scaled = pos.astype(np.float64) / _UNITS_TO_CM[units]
    big = np.abs(scaled) > np.finfo(pos.dtype).max
    if big.any():
        t, m = (int(i) for i in np.argwhere(big.any(axis=-1))[0])
        raise ValueError(f"take positions exceed the {pos.dtype} range once converted to "
                         f"{units} ({int(big.any(axis=-1).sum())} samples; first: frame {t}, "
                         f"marker {m}, {pos[t, m].tolist()} cm)")
    return scaled.astype(pos.dtype)


