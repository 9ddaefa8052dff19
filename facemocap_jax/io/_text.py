"""Text marker files: TRC (OpenSim / Motion Analysis) and CSV."""

from __future__ import annotations

import csv
import io as _pyio

import numpy as np

from .._files import _atomic_write_bytes, _read_path, _write_path
from .._validate import check_option, check_positive
from ..types import MarkerTake
from ._common import (
    _UNITS_TO_CM,
    MarkerFormatError,
    TextLines,
    _ascii_number,
    _check_take,
    _finish,
    _fmt_for,
    _scaled_for_write,
    _short,
    _unique_names,
    _unit_factor,
    read_text,
)

_MAX_CSV_LINE = 64 << 20  # bytes: a row of about two million marker coordinates


def _number_rows(flat: np.ndarray, rate: float, g: str, sep: str, *, frame_column: bool) -> str:
    """Rows ``[frame,] time, values...`` with empty cells for NaN, formatted in one pass."""
    T, n = flat.shape
    times = [repr(t / rate) for t in range(T)]
    lead = "%d" + sep + "%s" if frame_column else "%s"
    row = lead + (sep + g) * n + "\n"
    cols: list = [times] if not frame_column else [list(range(1, T + 1)), times]
    vals = flat.tolist()
    args = [a for t in range(T) for a in ([c[t] for c in cols] + vals[t])]
    text = (row * T) % tuple(args)
    # %g prints NaN as "nan"; missing cells are empty
    return text.replace(sep + "nan", sep)


def _check_text_names(names, fmt: str, bad_chars: str) -> None:
    for n in names:
        if not n or any(c in n for c in bad_chars) or n != n.strip():
            raise ValueError(f"marker names for {fmt} must be non-empty, without leading or "
                             f"trailing whitespace and without {bad_chars!r}; got {n!r}")


def _write_text(take, path, units: str, fmt: str, bad_chars: str, header, sep: str, *,
                frame_column: bool) -> None:
    """The one text writer: check the take and names, scale, ``header(...)`` + rows, atomically."""
    pos, names, rate = _check_take(take)
    _check_text_names(names, fmt, bad_chars)
    p = _write_path(path)
    data = _scaled_for_write(pos, units)
    T, M = pos.shape[:2]
    text = header(p.name, names, rate, units, T) + _number_rows(
        data.reshape(T, M * 3), rate, _fmt_for(data.dtype), sep, frame_column=frame_column)
    _atomic_write_bytes(p, text.encode("utf-8"))


# ----------------------------------------------------------------------------------------------
# TRC


def _parse_float(s: str) -> float:
    s = s.strip()
    if not s:
        return np.nan
    if not _ascii_number(s):
        raise ValueError(s)
    return float(s)


def _parse_row(cells, p, row: int, line: int, first_col: int) -> list[float]:
    """The numbers of one data row; a bad or infinite cell is an error naming the file, the
    row, the line and the column (1-based)."""
    out = []
    for c, cell in enumerate(cells, first_col + 1):
        try:
            x = _parse_float(cell)
        except ValueError:
            raise MarkerFormatError(f"{str(p)!r} data row {row}, column {c} (line {line}): "
                                    f"{_short(cell.strip())} is not a number") from None
        if np.isinf(x):
            raise MarkerFormatError(f"{str(p)!r} data row {row}, column {c} (line {line}): "
                                    f"{_short(cell.strip())} is infinite (leave the cell empty for "
                                    "a missing sample)")
        out.append(x)
    return out


def load_trc(path, *, units: str = "cm", file_units: str | None = None) -> MarkerTake:
    """Read a TRC file (OpenSim / Motion Analysis marker trajectories).

    Layout: line 1 ``PathFileType 4 (X/Y/Z) <name>``; line 2 keys and line 3 values
    (``DataRate CameraRate NumFrames NumMarkers Units ...``); line 4 ``Frame# Time`` and the
    marker names every third column; line 5 ``X1 Y1 Z1 ...``; then (after optional blank
    lines) one tab-separated row per frame. Empty cells (or ``NaN``) are missing; rows that stop
    early miss their trailing markers.

    Parameters
    ----------
    path : str or os.PathLike
        The TRC file.
    units : {"cm", "mm", "m"}, default "cm"
        Units of the returned positions.
    file_units : str, optional
        Overrides the header's ``Units``.

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64), rate = ``DataRate``.

    Raises
    ------
    MarkerFormatError
        Missing header fields, name/column count mismatch, a frame count different from
        ``NumFrames``, a non-numeric cell, or bytes that are not UTF-8.
    """
    check_option(units, "units", tuple(_UNITS_TO_CM))
    p = _read_path(path, "TRC file")
    lines = read_text(p, MarkerFormatError).splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise MarkerFormatError(f"{str(p)!r} is not a TRC file (expected 'PathFileType' on line 1 "
                                "and at least 5 header lines)")
    keys = [k.strip() for k in lines[1].split("\t")]
    vals = [v.strip() for v in lines[2].split("\t")]
    info = dict(zip(keys, vals))
    for k in ("DataRate", "NumFrames", "NumMarkers"):
        if k not in info or not info[k]:
            raise MarkerFormatError(f"{str(p)!r}: header line 2/3 lacks {k!r} (has "
                                    f"{_short(keys)})")
    try:
        if not all(_ascii_number(info[k]) for k in ("DataRate", "NumFrames", "NumMarkers")):
            raise ValueError
        rate = float(info["DataRate"])
        nframes, nmarkers = int(info["NumFrames"]), int(info["NumMarkers"])
    except ValueError:
        raise MarkerFormatError(f"{str(p)!r}: bad DataRate/NumFrames/NumMarkers in header line 3: "
                                f"{_short(lines[2])}") from None
    if not (np.isfinite(rate) and rate > 0):
        raise MarkerFormatError(f"{str(p)!r}: DataRate must be > 0, got "
                                f"{_short(info['DataRate'])}")
    if file_units is None:
        file_units = info.get("Units", "")
        if not file_units:
            raise MarkerFormatError(f"{str(p)!r}: the header has no Units; pass file_units=")
    factor = _unit_factor(file_units, units, p)
    cols = lines[3].split("\t")
    # the counts are checked against what the file holds before anything is allocated
    if nmarkers < 1 or nmarkers > len(cols) - 2:
        held = sum(1 for c in cols[2:] if c.strip())
        raise MarkerFormatError(f"{str(p)!r}: NumMarkers is {nmarkers} but line 4 names "
                                f"{held} markers (it has {len(cols)} columns)")
    if nframes < 0:
        raise MarkerFormatError(f"{str(p)!r}: NumFrames is {nframes}, expected >= 0")
    names = [cols[2 + 3 * i] if 2 + 3 * i < len(cols) else "" for i in range(nmarkers)]
    extra = [c for c in cols[2 + 3 * nmarkers:] if c.strip()]
    found = [c for c in cols[2:] if c.strip()]
    if (any(not n.strip() for n in names) or extra) and len(found) == nmarkers:
        names, extra = found, []  # names not aligned on every third column
    if any(not n.strip() for n in names) or extra:
        raise MarkerFormatError(f"{str(p)!r}: NumMarkers is {nmarkers} but line 4 names "
                                f"{len(found)} markers")
    ncol = 2 + 3 * nmarkers
    if nframes > len(lines) - 5:
        raise MarkerFormatError(f"{str(p)!r}: NumFrames is {nframes} but the file has "
                                f"{len(lines) - 5} lines after the header (one data row a "
                                "line at most)")
    rows = [(i, ln) for i, ln in enumerate(lines[5:], 6) if ln.strip()]
    if len(rows) != nframes:
        raise MarkerFormatError(f"{str(p)!r}: NumFrames is {nframes} but the file has "
                                f"{len(rows)} data rows")
    _check_dense(p, nframes, nmarkers)
    pos = np.full((nframes, nmarkers * 3), np.nan)
    for t, (line, row) in enumerate(rows):
        cells = row.split("\t")
        while len(cells) > ncol and not cells[-1].strip():
            cells.pop()
        if len(cells) > ncol:
            raise MarkerFormatError(f"{str(p)!r} data row {t + 1}: {len(cells)} columns, "
                                    f"expected at most {ncol} (line {line})")
        vals_row = _parse_row(cells[2:], p, t + 1, line, 2)
        pos[t, :len(vals_row)] = vals_row
    return _finish(pos.reshape(nframes, nmarkers, 3), _unique_names(names), rate, factor, p,
                   units)


_DENSE_FREE = 64 << 20  # the samples a file may declare whatever its size (bytes of float64)
_DENSE_RATIO = 256       # beyond it, float64 bytes of samples per byte of file at most


def _check_dense(p, nframes: int, nmarkers: int) -> None:
    """Rows that stop early miss their trailing markers, so a few bytes of short rows could
    declare terabytes of samples: refuse more than ``_DENSE_RATIO`` bytes of float64 samples
    per byte of file (a written sample takes at least 3 bytes of text for 24 bytes), once past
    ``_DENSE_FREE``."""
    need = nframes * nmarkers * 3 * 8
    size = p.stat().st_size
    if need > _DENSE_FREE and need > _DENSE_RATIO * size:
        raise MarkerFormatError(
            f"{str(p)!r}: NumFrames {nframes} x NumMarkers {nmarkers} declares "
            f"{nframes * nmarkers} samples ({need} bytes as float64), more than a "
            f"{size}-byte file can hold (its rows are mostly empty); is the header right?")


def save_trc(take: MarkerTake, path, *, units: str = "cm") -> None:
    """Write a take as a tab-separated TRC file, atomically.

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm. Names must not contain tabs or line breaks nor
        start/end with whitespace.
    path : str or os.PathLike
        Destination ``.trc``; the folder must exist.
    units : {"cm", "mm", "m"}, default "cm"
        ``Units`` written (values scaled from cm). Values are written with 9 significant
        digits (float32) or 17 (float64), so a cm file reads back exactly. Missing markers are
        empty cells. ``Frame#`` counts from 1, ``Time`` = (frame - 1) / rate.
    """
    _write_text(take, path, units, "TRC", "\t\r\n", _trc_header, "\t", frame_column=True)


def _trc_header(name: str, names, rate: float, units: str, T: int) -> str:
    M, r = len(names), repr(float(rate))
    return (f"PathFileType\t4\t(X/Y/Z)\t{name}\n"
            "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
            "OrigDataStartFrame\tOrigNumFrames\n"
            f"{r}\t{r}\t{T}\t{M}\t{units}\t{r}\t1\t{T}\n"
            "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in names) + "\n"
            "\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, M + 1)) + "\n\n")


# ----------------------------------------------------------------------------------------------
# CSV


def load_marker_csv(path, *, rate: float | None = None, units: str = "cm",
                    file_units: str = "cm") -> MarkerTake:
    """Read markers from a plain CSV file.

    Layout: a header row ``time,<name>_x,<name>_y,<name>_z,...`` (the first column may also be
    called ``time_s`` or anything starting with ``time``; the suffixes may be upper case;
    spaces after the commas are ignored), then one row per frame: the time in seconds and the
    coordinates. Empty cells and ``NaN`` are missing; a marker with any missing coordinate is
    missing in that frame. Names may hold commas and quotes (CSV quoting), not line breaks or
    leading/trailing spaces.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file.
    rate : float, optional
        Frames per second. By default ``(T - 1) / (time[-1] - time[0])``, rounded to 10
        significant digits; the time steps must then be uniform (each within 0.1% of the
        mean step) and at least two frames are needed. The time offset is not kept.
    units : {"cm", "mm", "m"}, default "cm"
        Units of the returned positions.
    file_units : {"cm", "mm", "m"}, default "cm"
        Units of the file's numbers (the CSV has no unit field; :func:`save_marker_csv` writes
        cm).

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64).
    """
    check_option(units, "units", tuple(_UNITS_TO_CM))
    p = _read_path(path, "CSV file")
    factor = _unit_factor(file_units, units, p)
    rows, lines = [], []
    text = TextLines(p, MarkerFormatError, max_line=_MAX_CSV_LINE, what="marker CSV row")
    reader = csv.reader(text, skipinitialspace=True)
    try:
        for r in reader:
            if r and any(c.strip() for c in r):
                rows.append([c.rstrip() for c in r])
                lines.append(text.line)
    except csv.Error as err:
        raise MarkerFormatError(f"{str(p)!r} line {text.line}: not valid CSV ({err})") from None
    if not rows:
        raise MarkerFormatError(f"{str(p)!r} is empty; expected a header row "
                                "'time,<name>_x,<name>_y,<name>_z,...'")
    header = rows[0]
    if not header[0].strip().lower().startswith("time") or (len(header) - 1) % 3 or \
            len(header) < 4:
        raise MarkerFormatError(f"{str(p)!r}: the header must be 'time' followed by "
                                f"<name>_x,<name>_y,<name>_z triples; got {len(header)} columns "
                                f"starting {_short(header[:4])}")
    names = []
    for i in range(1, len(header), 3):
        trip = header[i:i + 3]
        stems = {c[:-2] for c in trip}
        sfx = [c[-2:].lower() for c in trip]
        if len(stems) != 1 or sfx != ["_x", "_y", "_z"]:
            raise MarkerFormatError(f"{str(p)!r}: columns {i + 1}-{i + 3} must be "
                                    f"<name>_x,<name>_y,<name>_z; got {_short(trip)}")
        names.append(stems.pop())
    M = len(names)
    data = rows[1:]
    if not data:
        raise MarkerFormatError(f"{str(p)!r} has a header but no data rows")
    vals = np.full((len(data), 1 + 3 * M), np.nan)
    for t, row in enumerate(data):
        if len(row) != len(header):
            raise MarkerFormatError(f"{str(p)!r} data row {t + 1}: {len(row)} columns, the "
                                    f"header has {len(header)} (line {lines[t + 1]})")
        vals[t] = _parse_row(row, p, t + 1, lines[t + 1], 0)
    times = vals[:, 0]
    if rate is None:
        if len(data) < 2:
            raise MarkerFormatError(f"{str(p)!r}: one frame cannot give a rate; pass rate=")
        if not np.all(np.isfinite(times)):
            raise MarkerFormatError(f"{str(p)!r}: the time column has empty/NaN cells; "
                                    "pass rate=")
        dt = np.diff(times)
        step = (times[-1] - times[0]) / (len(times) - 1)
        if not step > 0 or np.max(np.abs(dt - step)) > 1e-3 * step:
            raise MarkerFormatError(f"{str(p)!r}: the time column is not uniform and increasing "
                                    f"(steps {dt.min():.6g}..{dt.max():.6g} s); pass rate=")
        rate = float(f"{1.0 / step:.10g}")
    else:
        rate = check_positive(rate, "rate")
    return _finish(vals[:, 1:].reshape(len(data), M, 3), names, rate, factor, p, units)


def save_marker_csv(take: MarkerTake, path, *, units: str = "cm") -> None:
    """Write a take as CSV (layout in :func:`load_marker_csv`), atomically.

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm. Names must not contain line breaks nor start or end
        with whitespace.
    path : str or os.PathLike
        Destination; the folder must exist.
    units : {"cm", "mm", "m"}, default "cm"
        Units of the numbers written (no unit field in the file; read back with the same
        ``file_units``). Values use 9 significant digits (float32) or 17 (float64); missing
        markers are empty cells; ``time`` = frame / rate.
    """
    _write_text(take, path, units, "CSV", "\r\n", _csv_header, ",", frame_column=False)


def _csv_header(name: str, names, rate: float, units: str, T: int) -> str:
    out = _pyio.StringIO()
    csv.writer(out, lineterminator="\n").writerow(["time"] + [f"{n}_{a}" for n in names
                                                             for a in "xyz"])
    return out.getvalue()
