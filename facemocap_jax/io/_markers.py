"""The AnimFace-style ``.npz`` marker take (``markers`` (T, M, 3), ``marker_names`` (M,),
``frame_rate`` ()); :func:`~facemocap_jax.load_markers` reads it through :mod:`._registry`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._validate import check_option
from ..types import MarkerTake
from ._common import _UNITS_TO_CM, MarkerFormatError, _finish, _unit_factor, read_npz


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
    return _finish(pos, names, rate, factor, p, units)


def _load_npz_markers(p: Path, **kwargs) -> MarkerTake:
    """The ``.npz`` reader of :func:`~facemocap_jax.load_markers`: ``units`` and ``file_units``
    (default ``"cm"``) only."""
    bad = set(kwargs) - {"units", "file_units"}
    if bad:
        raise ValueError(f"unexpected arguments for an .npz take: {sorted(bad)}")
    return _load_npz_take(p, kwargs.get("units", "cm"), kwargs.get("file_units", "cm"))
