"""Marker files by suffix, and the AnimFace-style ``.npz`` take."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._files import _read_path
from .._validate import check_option
from ..types import MarkerTake
from ._c3d import load_c3d, save_c3d
from ._common import _UNITS_TO_CM, MarkerFormatError, _finish, _suffix, _unit_factor, read_npz
from ._text import load_marker_csv, load_trc, save_marker_csv, save_trc


def _load_npz_take(p: Path, units: str, file_units: str) -> MarkerTake:
    check_option(units, "units", tuple(_UNITS_TO_CM))
    factor = _unit_factor(file_units, units, p)
    z = read_npz(p, ("markers", "marker_names", "frame_rate"), MarkerFormatError)
    raw, nm = z["markers"], z["marker_names"]
    if not (np.issubdtype(raw.dtype, np.floating) or np.issubdtype(raw.dtype, np.integer)):
        raise MarkerFormatError(f"{str(p)!r}: markers must be a float array, got dtype "
                                f"{raw.dtype}")
    if nm.ndim != 1 or not np.issubdtype(nm.dtype, np.str_):
        raise MarkerFormatError(f"{str(p)!r}: marker_names must be a 1-d array of strings, got "
                                f"{nm.dtype} of shape {nm.shape}")
    pos = np.array(raw, dtype=np.float64)
    names = [str(n) for n in nm]
    rate = np.ravel(z["frame_rate"])
    if rate.size == 0 or not np.issubdtype(rate.dtype, np.number):
        raise MarkerFormatError(f"{str(p)!r}: frame_rate must hold a number, got "
                                f"{rate.dtype} of shape {z['frame_rate'].shape}")
    rate = float(rate[0])
    if pos.ndim != 3 or pos.shape[-1] != 3 or pos.shape[1] != len(names):
        raise MarkerFormatError(f"{str(p)!r}: markers must be (T, M, 3) with M = "
                                f"{len(names)} names, got {pos.shape}")
    return _finish(pos, names, rate, factor, p)


def load_markers(path, **kwargs) -> MarkerTake:
    """Read a marker take, choosing the reader by suffix.

    Parameters
    ----------
    path : str or os.PathLike
        ``.c3d`` (:func:`load_c3d`), ``.trc`` (:func:`load_trc`), ``.csv``
        (:func:`load_marker_csv`) or ``.npz`` (AnimFace layout: ``markers`` (T, M, 3) cm,
        ``marker_names`` (M,), ``frame_rate`` ()).
    **kwargs
        Passed to the reader (``units``, ``file_units``, ``rate`` for CSV). For ``.npz``,
        ``units`` and ``file_units`` (default ``"cm"``).

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64), cm by default.
    """
    p = _read_path(path, "marker file")
    ext = _suffix(p, ("c3d", "trc", "csv", "npz"), "marker")
    if ext == "c3d":
        return load_c3d(p, **kwargs)
    if ext == "trc":
        return load_trc(p, **kwargs)
    if ext == "csv":
        return load_marker_csv(p, **kwargs)
    bad = set(kwargs) - {"units", "file_units"}
    if bad:
        raise ValueError(f"unexpected arguments for an .npz take: {sorted(bad)}")
    return _load_npz_take(p, kwargs.get("units", "cm"), kwargs.get("file_units", "cm"))


def save_markers(take: MarkerTake, path, **kwargs) -> None:
    """Write a take, choosing the writer by suffix (``.c3d``, ``.trc`` or ``.csv``).

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm.
    path : str or os.PathLike
        Destination; the folder must exist.
    **kwargs
        Passed to :func:`save_c3d`, :func:`save_trc` or :func:`save_marker_csv` (``units``).
    """
    ext = _suffix(Path(path), ("c3d", "trc", "csv"), "marker")
    {"c3d": save_c3d, "trc": save_trc, "csv": save_marker_csv}[ext](take, path, **kwargs)
