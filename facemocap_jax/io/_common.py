"""Shared pieces of the readers and writers: errors, suffix checks, units, npz, take checks.

Paths and atomic writes are in :mod:`facemocap_jax._files`.
"""

from __future__ import annotations

from collections.abc import Sequence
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


def _fmt_for(dtype) -> str:
    return "%.17g" if np.dtype(dtype) == np.float64 else "%.9g"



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
            return {k: z[k] for k in names}
        except Exception as err:
            raise error(f"{pre}cannot read {str(p)!r} ({err})") from None


def _check_npy_size(zf, key: str) -> None:
    """The array ``key`` of an npz archive declares no more bytes than its entry holds (so a
    corrupt header cannot make numpy allocate terabytes before the read fails)."""
    info = zf.getinfo(key + ".npy")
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
    fu = str(file_units).strip().lower()
    if fu not in _UNITS_TO_CM:
        hits = {u for w, u in _UNIT_WORDS.items() if len(fu) >= 3 and w.startswith(fu)}
        if len(hits) != 1:
            raise err(f"{str(path)!r}: unknown units {file_units!r}; expected one of "
                      f"{tuple(_UNITS_TO_CM)} (pass file_units= to override)")
        fu = hits.pop()
    return _UNITS_TO_CM[fu] / _UNITS_TO_CM[units]


def _finish(pos64: np.ndarray, names, rate, factor: float, path: Path) -> MarkerTake:
    """The take of a marker file: scaled, a sample with a NaN coordinate all NaN, in the
    default float; values beyond its range and a bad take (duplicate names, ...) are errors
    naming the file."""
    with np.errstate(over="ignore", invalid="ignore"):
        pos = (pos64 * factor).astype(default_float())
    pos[np.isnan(pos).any(axis=-1)] = np.nan
    inf = np.isinf(pos).any(axis=-1)
    if inf.any():
        t, m = (int(i) for i in np.argwhere(inf)[0])
        raise MarkerFormatError(
            f"{str(path)!r}: {int(inf.sum())} samples are infinite or beyond the {pos.dtype} "
            f"range once scaled (first: frame {t + 1}, marker {names[m]!r}, file value "
            f"{pos64[t, m].tolist()})")
    try:
        return MarkerTake(pos, tuple(names), rate)
    except ValueError as err:
        raise MarkerFormatError(f"{str(path)!r}: {err}") from None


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


