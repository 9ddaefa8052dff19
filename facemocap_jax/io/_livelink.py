"""Live Link Face CSV files (Epic Games' iPhone app): ARKit curves and head/eye angles per frame.

Layout, as the app writes it (checked on a real take, ``livelink_alex_rom_3.csv`` of the shared
data): a header ``Timecode,BlendShapeCount,`` + the 52 ARKit curves in
:data:`~facemocap_jax.arkit.LIVELINK_CSV_ORDER` + the 9 pose columns
(:data:`~facemocap_jax.arkit.LIVELINK_POSE`, radians); then one row per sample: the timecode
``HH:MM:SS:FF.fff`` (the frame field with a fractional part), ``61``, and 61 numbers written
with 10 decimals. LF line ends, no BOM, no quoting.

Timecodes and rate
------------------
The frame field counts at the timecode rate, which is not the row rate: in the app's 30 fps
takes it counts at 60 (0-59.999) and consecutive rows step by 2 (by 4 where the app dropped a
sample). The reader finds the timecode rate from the rows where the seconds roll over (the last
frame before plus the usual step, minus the first frame after; the median over the take,
rounded to a whole number), or 60 when the take never rolls over (the app's rate, unless the
frame field goes beyond it: then the next common rate, 100 or 120). The row rate is the
timecode rate divided by the median step between rows (in timecode frames) when that step is a
whole number to within 0.0015 frames (the frame field's three decimals; or 1 / a whole number:
several rows per timecode frame); otherwise the inverse of the median step, rounded to 6
digits (29.97 for an NTSC take). Rows are taken as evenly spaced at that rate: a dropped sample
shifts the rows after it by one frame (the timecodes are kept, :attr:`Curves.timecodes`, to
place them exactly). A take shorter than a second with its frame field at another rate than 60
needs ``rate=``.

Timecodes are times of day: a take that runs past midnight goes from ``23:59:59:..`` to
``00:00:00:..``. A step back is read as that day wrap only when going on across midnight takes
at most an hour (``_WRAP``: from 23:30:00 to 00:20:00, say); any other step back (a jump of
more than 12 hours included) is an error naming the line.

The writer writes the curves' own timecodes when they have them (read -> write gives the
original file back line for line), else timecodes from ``start_timecode`` at the row rate with
the frame field counting at 60, as the app's (a 30 fps take steps by 2 frames, a 120 fps take by
0.5; ``timecode_rate=`` chooses another).
"""

from __future__ import annotations

import csv
import math
import re
from array import array
from pathlib import Path

import numpy as np

from .. import arkit
from .._files import _atomic_write_bytes, _read_path, _write_path
from .._validate import check_positive
from ..types import Animation
from ._common import TextLines, _ascii_number, _short

__all__ = ["load_livelink", "save_livelink"]


class LiveLinkFormatError(ValueError):
    """A Live Link Face CSV file whose content does not match the format."""


_TIMECODE = re.compile(r"([0-9]{2}):([0-9]{2}):([0-9]{2})[:;]([0-9]{2,3})(\.[0-9]+)?")
_COUNT = len(arkit.LIVELINK_CSV_COLUMNS)  # 61, the BlendShapeCount the app writes
_POSE = frozenset(arkit.LIVELINK_POSE)
_MAX_COLUMNS = 4096  # a header longer than this is not a Live Link file
_COMMON_RATES = (60, 100, 120)  # timecode rates tried when the take never rolls over a second
_SNAP = 0.0015  # timecode frames: the frame field's 3 decimals round each step by up to 0.001
_MAX_LINE = 1 << 20  # bytes: a row of _MAX_COLUMNS numbers of 10 decimals fits 16 times over
_WRAP = 3600  # seconds: a backward step is a day wrap when it crosses midnight in at most this
_F32_MAX = float(np.finfo(np.float32).max)


def _column_key(name: str) -> str | None:
    """The curve a column holds (NAMES spelling, or a pose name), or None (not a curve)."""
    if name in _POSE:
        return name
    try:
        return arkit.arkit_name(name)
    except ValueError:
        return None


def _parse_timecode(text: str) -> tuple[int, float] | None:
    """(whole seconds since midnight, frame field) or None when it is not a timecode."""
    m = _TIMECODE.fullmatch(text)
    if m is None:
        return None
    h, mi, s = int(m.group(1)), int(m.group(2)), int(m.group(3))
    if h > 23 or mi > 59 or s > 59:
        return None
    return h * 3600 + mi * 60 + s, float(m.group(4) + (m.group(5) or ""))


def _timecode_base(secs: np.ndarray, frames: np.ndarray) -> int:
    """The timecode rate (frames per second of the frame field); see the module notes."""
    ds, df = np.diff(secs), np.diff(frames)
    within = df[ds == 0]
    roll = np.flatnonzero(ds == 1)
    if within.size and roll.size:
        step = float(np.median(within))
        base = int(round(float(np.median(frames[roll] + step - frames[roll + 1]))))
        if base >= 1:
            return base
    top = float(frames.max())
    return next((r for r in _COMMON_RATES if r > top), int(math.floor(top)) + 1)


def _seconds(secs, frames, where: str, at) -> tuple[np.ndarray, int]:
    """Seconds of each row from its timecode (whole seconds since midnight, frame field; a take
    past midnight keeps increasing), and the timecode rate; a timecode that does not increase is
    an error naming ``where`` and ``at(row)``.

    A step back is a day wrap only when going on across midnight takes at most ``_WRAP`` (one
    hour: from 23:xx to 00:xx, say 23:59:59 -> 00:00:00); any other step back is an error."""
    secs = np.array(secs, np.int64)
    frames = np.asarray(frames, np.float64)
    step = np.diff(secs)
    wrap = (step < 0) & (step + 86400 <= _WRAP)
    secs[1:] += 86400 * np.cumsum(wrap)
    base = _timecode_base(secs, frames)
    bad = np.flatnonzero(frames >= base)
    if bad.size:
        i = int(bad[0])
        raise LiveLinkFormatError(f"{where} {at(i)}: the frame field {frames[i]:g} is not below "
                                  f"the timecode rate {base}")
    t = secs + frames / base
    stop = np.flatnonzero(np.diff(t) <= 0)
    if stop.size:
        i = int(stop[0]) + 1
        hint = (f"; it goes back {-int(step[i - 1])} s, and a timecode goes back only at "
                f"midnight, when going on across it takes at most {_WRAP // 60} minutes: "
                "23:59:59 -> 00:00:00") if step[i - 1] < 0 else ""
        raise LiveLinkFormatError(f"{where} {at(i)}: the timecode does not increase (the row "
                                  f"before, {at(i - 1)}, is at the same time or later{hint})")
    return t, base


def timecode_seconds(timecodes) -> np.ndarray:
    """Seconds since midnight of Live Link timecodes (the frame field's rate found as in the
    module notes; a take past midnight keeps increasing).

    Parameters
    ----------
    timecodes : sequence of str
        ``"HH:MM:SS:FF.fff"``, increasing (``Curves.timecodes``).

    Returns
    -------
    (T,) float64
    """
    parsed = []
    for i, tc in enumerate(timecodes):
        got = _parse_timecode(tc) if isinstance(tc, str) else None
        if got is None:
            raise ValueError(f"timecodes[{i}] must be 'HH:MM:SS:FF.fff', got {_short(tc)}")
        parsed.append(got)
    if not parsed:
        raise ValueError("timecodes must hold at least one timecode")
    return _seconds([s for s, _ in parsed], [f for _, f in parsed], "timecodes",
                    lambda i: f"[{i}]")[0]


def _row_rate(t: np.ndarray, base: int) -> float:
    """The row rate from the timecodes' seconds (see the module notes)."""
    step = float(np.median(np.diff(t)))
    frames = step * base
    n = round(frames)
    if n >= 1 and abs(frames - n) <= _SNAP:
        return base / n
    if frames < 1:
        m = round(1.0 / frames)
        if abs(frames - 1.0 / m) <= _SNAP:
            return float(base * m)
    return float(f"{1.0 / step:.6g}")


def load_livelink(path, *, rate: float | None = None) -> arkit.Curves:
    """Read a Live Link Face CSV file (ARKit curves and head/eye angles per frame).

    Columns are found by name, in any order; columns that are neither ARKit curves (any
    spelling) nor Live Link pose columns are ignored. A UTF-8 BOM and CRLF line ends are
    accepted; blank lines are skipped.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.csv`` file.
    rate : float, optional
        Frames per second. By default from the timecodes (module notes: the median step, 30
        for the app's 30 fps takes whose frame field counts at 60); the timecodes are checked
        either way.

    Returns
    -------
    Curves
        ``names``: the file's curve columns in file order (the 52 ARKit curves as spelled in the
        file, and those of the 9 pose columns it has: all 61 in the app's files);
        ``values`` (T, N) float32, each exactly ``float32(text)``; ``rate``; ``timecodes`` as
        written.

    Raises
    ------
    LiveLinkFormatError (a ValueError)
        An empty file or one with no data rows; no ``Timecode`` column, missing ARKit curves
        (named), a column named twice; and, naming the line: a row with another number of
        columns than the header, a bad or non-increasing timecode, a BlendShapeCount other than
        61 or the file's number of value columns, an empty, non-numeric (ASCII digits only),
        NaN or infinite value or one beyond the float32 range, a line longer than 1 MiB, bytes
        that are not UTF-8 (naming the byte offset).
    """
    p = _read_path(path, "Live Link CSV file")
    if rate is not None:
        rate = check_positive(rate, "rate")
    text = TextLines(p, LiveLinkFormatError, max_line=_MAX_LINE, what="Live Link CSV row")
    reader = csv.reader(text)
    try:
        header = None
        for row in reader:
            if any(c.strip() for c in row):
                header = [c.strip() for c in row]
                break
        if header is None:
            raise LiveLinkFormatError(f"{str(p)!r} is empty; expected a Live Link Face "
                                      "header 'Timecode,BlendShapeCount,EyeBlinkLeft,...'")
        while header and not header[-1]:
            header.pop()
        cols = _header_columns(header, p)
        secs, frames, lines, stamps, flat = _read_rows(reader, text, header, cols, p)
    except csv.Error as err:
        raise LiveLinkFormatError(f"{str(p)!r} line {text.line}: not valid CSV ({err})") \
            from None
    if not stamps:
        raise LiveLinkFormatError(f"{str(p)!r} has a header but no data rows")
    t, base = _seconds(secs, frames, repr(str(p)), lambda i: f"line {lines[i]}")
    if rate is None:
        if len(stamps) < 2:
            raise LiveLinkFormatError(f"{str(p)!r}: one row cannot give a rate; pass rate=")
        rate = _row_rate(t, base)
    names = tuple(header[j] for j in cols["values"])
    values = np.frombuffer(flat, np.float32).reshape(len(stamps), len(names))  # no copy
    return arkit.Curves(names, values, float(rate), tuple(stamps))


def _header_columns(header: list[str], p) -> dict:
    """Where the timecode, the count and the curves are (column indices)."""
    if len(header) > _MAX_COLUMNS:
        raise LiveLinkFormatError(f"{str(p)!r}: the header has {len(header)} columns; a Live "
                                  f"Link Face file has {_COUNT + 2}")
    fixed = ("Timecode", "BlendShapeCount")
    seen = arkit.unique_keys(
        header, lambda name: name if name in fixed else _column_key(name),
        lambda key, a, b: LiveLinkFormatError(f"{str(p)!r}: the header names {key!r} twice "
                                              f"(columns {a + 1} and {b + 1})"))
    keys = [key for key in seen if key not in fixed]
    values = [seen[key] for key in keys]
    if "Timecode" not in seen:
        raise LiveLinkFormatError(f"{str(p)!r} is not a Live Link Face CSV: the header has no "
                                  f"'Timecode' column (it starts {_short(header[:4])})")
    missing = [arkit.livelink_name(n) for n in arkit.NAMES if n not in keys]
    if missing:
        raise LiveLinkFormatError(f"{str(p)!r}: the header lacks the ARKit curves {missing}")
    # BlendShapeCount: 61 in the app's files; a file with other columns may count them all
    counts = {_COUNT, len(header) - 2, len(values)}
    return {"timecode": seen["Timecode"], "count": seen.get("BlendShapeCount"),
            "values": values, "counts": counts}


def _read_rows(reader, text, header, cols, p):
    """The rows, parsed one at a time into compact arrays (memory a small multiple of the
    file's size: no count in the file is trusted): whole seconds, frame fields, line numbers,
    the timecodes' text and the values (float32, row after row)."""
    n, tcol, ccol, vcols = len(header), cols["timecode"], cols["count"], cols["values"]
    secs, frames, lines, flat = array("q"), array("d"), array("q"), array("f")
    stamps: list[str] = []
    for row in reader:
        if not any(c.strip() for c in row):
            continue
        line = text.line
        while len(row) > n and not row[-1].strip():
            row.pop()
        if len(row) != n:
            raise LiveLinkFormatError(f"{str(p)!r} line {line}: {len(row)} columns, the header "
                                      f"has {n}")
        stamp = row[tcol].strip()
        tc = _parse_timecode(stamp)
        if tc is None:
            raise LiveLinkFormatError(f"{str(p)!r} line {line}: the timecode {_short(stamp)} is "
                                      "not HH:MM:SS:FF or HH:MM:SS:FF.fff")
        if ccol is not None:
            cell = row[ccol].strip()
            if not (cell.isascii() and cell.isdigit()) or int(cell) not in cols["counts"]:
                other = sorted(cols["counts"] - {_COUNT})
                also = f" (or {' or '.join(map(str, other))}, the file's value columns)" \
                    if other else ""
                raise LiveLinkFormatError(
                    f"{str(p)!r} line {line} (data row {len(stamps) + 1}): BlendShapeCount is "
                    f"{_short(cell)}, expected {_COUNT}{also}")
        cells = [row[j] for j in vcols]
        vals = None
        if _ascii_number("".join(cells)):  # one test for the whole row
            try:
                with np.errstate(over="ignore"):
                    vals = np.array(cells, dtype=np.float64).astype(np.float32)
            except ValueError:
                pass
        if vals is None or not np.isfinite(vals).all():
            _bad_cell(cells, vcols, header, p, line)
        flat.frombytes(vals.tobytes())
        secs.append(tc[0])
        frames.append(tc[1])
        lines.append(line)
        stamps.append(stamp)
    return secs, frames, lines, stamps, flat


def _bad_cell(cells, vcols, header, p, line) -> None:
    for cell, j in zip(cells, vcols):
        where = f"{str(p)!r} line {line}, column {j + 1} ({header[j]})"
        try:
            if not _ascii_number(cell):
                raise ValueError
            x = float(cell)
        except ValueError:
            raise LiveLinkFormatError(f"{where}: {_short(cell.strip())} is not a number (ASCII "
                                      "digits, '.', 'e', a sign)") from None
        if not math.isfinite(x):
            raise LiveLinkFormatError(f"{where}: {_short(cell.strip())} is not finite")
        with np.errstate(over="ignore"):
            big = bool(np.isinf(np.float32(x)))
        if big:
            raise LiveLinkFormatError(f"{where}: {_short(cell.strip())} is beyond the float32 "
                                      f"range (|x| <= {_F32_MAX:.7g}) the curves are read in")
    raise AssertionError("unreachable: a row failed to parse but every cell is a number")


# ----------------------------------------------------------------------------------------------
# writing


def _format_timecode(thousandths: int, base: int) -> str:
    """``HH:MM:SS:FF.fff`` of a count of thousandths of timecode frames."""
    per_s = base * 1000
    sec, fr = divmod(thousandths, per_s)
    return (f"{(sec // 3600) % 24:02d}:{(sec // 60) % 60:02d}:{sec % 60:02d}:"
            f"{fr // 1000:02d}.{fr % 1000:03d}")


def _timecodes(n: int, rate: float, start: str, base) -> tuple[str, ...]:
    """``n`` timecodes from ``start`` at ``rate`` rows per second, the frame field at ``base``."""
    b = check_positive(60 if base is None else base, "timecode_rate")
    if b != round(b):
        raise ValueError(f"timecode_rate must be a whole number of frames per second, got "
                         f"{base!r}")
    b = int(round(b))
    tc = _parse_timecode(start) if isinstance(start, str) else None
    if tc is None or tc[1] >= b:
        raise ValueError(f"start_timecode must be 'HH:MM:SS:FF' or 'HH:MM:SS:FF.fff' with the "
                         f"frame field below the timecode rate {b}, got {start!r}")
    first = tc[0] * b + tc[1]
    return tuple(_format_timecode(int(round((first + t * b / rate) * 1000)), b)
                 for t in range(n))


def _table(data) -> tuple[np.ndarray, float, tuple[str, ...] | None]:
    """The (T, 61) values in CSV column order, the rate and the timecodes of the input."""
    if isinstance(data, Animation):
        curves = arkit.to_arkit(data)
        t = curves.values.shape[0]
        out = np.zeros((t, _COUNT))
        order = [arkit.NAMES.index(arkit.arkit_name(n)) for n in arkit.LIVELINK_CSV_ORDER]
        out[:, :52] = curves.values[:, order]
        rot = getattr(data, "head_rotation", None)
        if rot is not None:
            ok = np.asarray(data.valid, bool)
            out[:, 52:55] = np.where(ok[:, None], arkit.head_angles(np.asarray(rot)), 0.0)
        return out, float(data.rate), None
    if not isinstance(data, arkit.Curves):
        raise ValueError(f"data must be a facemocap_jax.Curves or Animation, got "
                         f"{type(data).__name__}")
    names, v, _ = arkit.check_curves(data, "data")
    where: dict[str, int] = {}
    for j, n in enumerate(names):
        key = _column_key(n) if isinstance(n, str) else None
        if key is None:
            raise ValueError(f"data.names must be ARKit curves (any spelling) or Live Link pose "
                             f"columns {list(arkit.LIVELINK_POSE)}, got {n!r}")
        if key in where:
            raise ValueError(f"data.names holds {key!r} twice ({names[where[key]]!r} and {n!r})")
        where[key] = j
    missing = [arkit.livelink_name(n) for n in arkit.NAMES if n not in where]
    if missing:
        raise ValueError(f"data lacks the ARKit curves {missing} (a Live Link file holds all 52)")
    out = np.zeros((v.shape[0], _COUNT))
    for i, col in enumerate(arkit.LIVELINK_CSV_COLUMNS):
        key = col if col in _POSE else arkit.arkit_name(col)
        if key in where:
            out[:, i] = v[:, where[key]]
    stamps = None if data.timecodes is None else tuple(data.timecodes)
    if stamps is not None and len(stamps) != v.shape[0]:
        raise ValueError(f"data.timecodes must have one entry per row ({v.shape[0]}), got "
                         f"{len(stamps)}")
    return out, check_positive(data.rate, "data.rate"), stamps


def save_livelink(data, path, *, rate: float | None = None, start_timecode: str | None = None,
                  timecode_rate: float | None = None) -> None:
    """Write a Live Link Face CSV file, in the app's exact layout, atomically.

    Header ``Timecode,BlendShapeCount,`` + the 52 curves in
    :data:`~facemocap_jax.arkit.LIVELINK_CSV_ORDER` + the 9 pose columns; each row its
    timecode, ``61`` and the 61 values with 10 decimals (as the app writes them: a float32 value
    read from the app's file is written back to the same text).

    Parameters
    ----------
    data : Curves or Animation
        ``Curves``: the columns by name (ARKit curves in any spelling, all 52 required; the
        pose columns it lacks are written 0; values written as they are, not clipped).
        ``Animation``: the curves of :func:`~facemocap_jax.to_arkit` (its shape weights, clipped
        to [0, 1]; the corrective layer is ignored; ``tongueOut`` 0 on ICT), ``HeadYaw``,
        ``HeadPitch``, ``HeadRoll`` from ``head_rotation`` when it has one
        (:func:`facemocap_jax.arkit.head_angles`: ``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)`` in the
        databank's axes, radians; 0 on invalid frames), else 0; the eye angles 0.
    path : str or os.PathLike
        Destination (``.csv``); its folder must exist.
    rate : float, optional
        Rows per second of the timecodes; by default the data's rate.
    start_timecode : str, optional
        ``"HH:MM:SS:FF.fff"`` of the first row (the frame field at ``timecode_rate``). By
        default ``Curves`` with timecodes keep theirs (when ``rate`` and ``timecode_rate`` are
        not given either), or start at their first one; otherwise ``"00:00:00:00.000"``.
    timecode_rate : int, default 60
        Frames per second of the timecodes' frame field (the app's: its 30 fps takes count at
        60 and step by 2 frames; a 120 fps take steps by 0.5).
    """
    table, data_rate, stamps = _table(data)
    p = _write_path(path)
    r = data_rate if rate is None else check_positive(rate, "rate")
    t = table.shape[0]
    if stamps is not None and rate is None and start_timecode is None and timecode_rate is None:
        bad = [s for s in stamps if not isinstance(s, str) or _parse_timecode(s) is None]
        if bad:
            raise ValueError(f"data.timecodes must be 'HH:MM:SS:FF.fff' strings, got "
                             f"{_short(bad[0])}")
    else:
        start = start_timecode if start_timecode is not None else (
            stamps[0] if stamps is not None else "00:00:00:00.000")
        stamps = _timecodes(t, r, start, timecode_rate)
    head = "Timecode,BlendShapeCount," + ",".join(arkit.LIVELINK_CSV_COLUMNS) + "\n"
    row = "%s," + str(_COUNT) + "," + ",".join(["%.10f"] * _COUNT) + "\n"
    vals = table.tolist()
    text = "".join(row % (s, *v) for s, v in zip(stamps, vals))
    _atomic_write_bytes(p, (head + text).encode("utf-8"))


def _save_livelink_animation(anim: Animation, p: Path, **_) -> list[Path]:
    """The registry's writer of ``save_animation(..., format="livelink")``."""
    save_livelink(anim, p)
    return [p]


def is_livelink_csv(path) -> bool:
    """Whether a file's first line is a Live Link Face header (starts with ``Timecode,``).

    Parameters
    ----------
    path : str or os.PathLike
        Any file (an unreadable one gives False).

    Returns
    -------
    bool
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError:
        return False
    return head.lstrip(b"\xef\xbb\xbf").lstrip().startswith(b"Timecode,")
