"""A take in the wrong unit, caught before it is solved: its marker extent against the
calibration's (or the databank's), and its residual against the calibration take's.

A C3D file whose ``POINT:UNITS`` says mm while its numbers are metres reads 1000 times too
small; solved with a calibration (whose scale ``S`` was measured on a take read right) it gives
frozen curves and a residual of centimetres, with every frame "valid". The calibration keeps the
performer's marker extent (:func:`marker_extent` of its take); :func:`check_extent` compares a
take's with it:

* within a factor :data:`EXTENT_OK` (1.5): fine. The three AnimFace takes of one performer
  (Cheeks, Eyebrows, Jaw; 41 markers) have median extents 6.59, 6.60 and 6.63 cm (0.6% apart;
  single frames 6.33-7.18 cm);
* within a factor :data:`EXTENT_NEAR` (2) of a power of ten ``10**k``, ``k != 0``: a unit read
  wrong: :class:`TakeUnitsError`, naming the unit the numbers look like and how to load them;
* otherwise: a warning (another performer or marker set?).

Against a databank's feature points (:func:`~facemocap_jax.reconstruct` with a databank,
:func:`~facemocap_jax.calibrate`) only a warning: the databank's unit is its own (a mesh bank in
metres is valid) and the scale ``S`` measured on the take absorbs the factor. After the solve,
a take whose median residual exceeds :data:`RESIDUAL_FACTOR` (10) times the calibration take's
gets a warning (``Reconstruction.warnings``, the report's ``warnings``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ._memory import finite_points

__all__ = ["TakeUnitsError", "marker_extent"]

#: A take's extent within this factor of the expected one needs no note.
EXTENT_OK = 1.5
#: Within this factor of ``10**k`` (``k != 0``) the take is taken to be in another unit.
EXTENT_NEAR = 2.0
#: A median residual above this many times the calibration take's gets a warning.
RESIDUAL_FACTOR = 10.0
#: Frames measured (evenly spaced) for an extent or a calibration's residual.
SAMPLE_FRAMES = 1024

#: unit -> centimetres (the loaders' conversion)
_TO_CM = {"mm": 0.1, "cm": 1.0, "m": 100.0}
_WORDS = {"mm": "millimetres", "cm": "centimetres", "m": "metres"}


class TakeUnitsError(ValueError):
    """A take whose marker extent is a power of ten away from the calibration's: its numbers
    were read in the wrong unit (the message names the one they look like)."""


def sample_frames(n: int, limit: int = SAMPLE_FRAMES) -> np.ndarray:
    """Up to ``limit`` evenly spaced frame indices of ``n`` (all of them when ``n <= limit``)."""
    return np.unique(np.linspace(0, n - 1, min(n, limit)).round().astype(np.int64))


def _radius(x: np.ndarray) -> np.ndarray:
    """(T, M, 3) -> (T,) RMS distance of the present markers to their centroid (NaN with fewer
    than 3 present)."""
    ok = np.isfinite(x).all(-1)
    n = ok.sum(-1)
    z = np.where(ok[..., None], x, 0.0)
    c = z.sum(1) / np.maximum(n, 1)[:, None]
    d = np.where(ok, ((z - c[:, None]) ** 2).sum(-1), 0.0).sum(-1)
    return np.where(n >= 3, np.sqrt(d / np.maximum(n, 1)), np.nan)


def marker_extent(take, names: Sequence[str] | None = None) -> float:
    """A take's marker extent: the RMS distance of its markers to their centroid, median over
    the frames with at least 3 markers present.

    Parameters
    ----------
    take : MarkerTake or (T, M, 3) / (M, 3) float array
        Positions; NaN where missing.
    names : sequence of str, optional
        Only these markers (of a MarkerTake; names it lacks are skipped).

    Returns
    -------
    float
        Take units (cm as the loaders return them); NaN when no frame has 3 markers. Measured
        on up to 1024 evenly spaced frames.
    """
    if hasattr(take, "positions"):
        pos = take.positions
        cols = (list(range(take.n_markers)) if names is None else
                [take.names.index(n) for n in dict.fromkeys(names) if n in take.names])
        idx = sample_frames(take.n_frames)
        x = np.asarray(pos)[idx][:, cols]
    else:
        x = np.asarray(take, np.float64)
        x = x[None] if x.ndim == 2 else x
    r = _radius(np.asarray(x, np.float64))
    r = r[np.isfinite(r)]
    return float(np.median(r)) if r.size else math.nan


def marker_fitness(solved, targets, xp=np):
    """(T,) RMS distance of the solved surface to the targets over the markers present in both
    (``xp``: numpy, or jax.numpy inside a trace: the live solver's per-frame program). The
    pipeline's per-frame fitness, and the calibration take's residual of :func:`check_residual`."""
    d = solved - targets
    ok = finite_points(d) if xp is np else xp.isfinite(d).all(-1)
    sq = xp.sum(xp.where(ok[..., None], d, xp.zeros((), d.dtype)) ** 2, -1)
    n = xp.maximum(ok.sum(-1), 1)
    return xp.sqrt(sq.sum(-1) / (n if xp is np else n.astype(d.dtype)))


def median_residual(fitness, valid) -> float | None:
    """The median of the (T,) ``fitness`` over the ``valid`` frames where it is finite (None
    when there are none): a take's residual for :func:`check_residual`, and the calibration
    take's."""
    fit = np.asarray(fitness)[np.asarray(valid, bool)]
    fit = fit[np.isfinite(fit)]
    return float(np.median(fit)) if fit.size else None


def _misread(k: int) -> tuple[str, str] | None:
    """(the unit the numbers are in, the unit they were read as) of a take ``10**k`` times its
    expected size, or None."""
    for true, ft in _TO_CM.items():
        for read, fr in _TO_CM.items():
            if true != read and round(math.log10(fr / ft)) == k:
                return true, read
    return None


def check_extent(measured: float, expected: float, *, name: str = "take",
                 against: str = "calibration") -> str | None:
    """Compare a take's :func:`marker_extent` with the expected one.

    Parameters
    ----------
    measured, expected : float
        The take's extent (take units) and the calibration take's (``against="calibration"``)
        or the databank's feature points' (``"databank"``, databank units).
    name : str
        The take, in messages.
    against : {"calibration", "databank"}

    Returns
    -------
    str or None
        A warning's text, or None when the extents agree (or one is undefined).

    Raises
    ------
    TakeUnitsError
        Against a calibration, a ratio within a factor :data:`EXTENT_NEAR` of ``10**k``,
        ``k != 0``: the message names the take, both extents and the likely unit.
    """
    if not (math.isfinite(measured) and math.isfinite(expected) and measured > 0
            and expected > 0):
        return None
    ratio = measured / expected
    lg = math.log10(ratio)
    if abs(lg) <= math.log10(EXTENT_OK):
        return None
    k = round(lg)
    near = k != 0 and abs(lg - k) <= math.log10(EXTENT_NEAR)
    times = f"{ratio:.4g} times" if ratio >= 1 else f"1/{1 / ratio:.4g} of"
    if against == "calibration":
        head = (f"{name}: its markers span {measured:.3g} (RMS radius about their centroid, "
                f"median over frames; take units, cm by default), {times} the calibration "
                f"take's {expected:.3g}")
    else:
        head = (f"{name}: its markers span {measured:.3g} (RMS radius about their centroid, "
                f"median over frames; take units, cm by default), {times} the databank's "
                f"feature points' {expected:.3g} (databank units)")
    if not near:  # another face than the databank's is no news; another performer's is
        return None if against == "databank" else (
            head + "; another performer or marker set? The calibration's scale S is used as "
            "it is")
    unit = _misread(k)
    if unit is None:
        story = f"the take is about 10^{k} times off"
    else:
        true, read = unit
        story = (f"the take looks like {_WORDS[true]} read as {_WORDS[read]}: load it with "
                 f"file_units={true!r} (fm.load_markers / fm.load_c3d, facemocap --file-units "
                 f"{true}) or fix the file's unit (POINT:UNITS in a C3D)")
    if against == "calibration":
        raise TakeUnitsError(f"{head}: {story} (if the calibration take was the one read "
                             "wrong, calibrate again)")
    return (f"{head}: if the databank is in centimetres (as ICT-FaceKit), {story}; the scale S "
            "measured on the take absorbs the factor, but residuals in mm and thresholds in "
            "take units are off by it")


def check_residual(median: float, expected: float | None, *, name: str = "take",
                   mm_per_unit: float = 1.0) -> str | None:
    """A warning's text when a take's median residual exceeds :data:`RESIDUAL_FACTOR` times the
    calibration take's (both databank units; ``mm_per_unit`` turns them into the performer's
    mm), else None."""
    if expected is None or not (math.isfinite(median) and math.isfinite(expected)
                                and expected > 0):
        return None
    if median <= RESIDUAL_FACTOR * expected:
        return None
    return (f"{name}: median marker residual {median * mm_per_unit:.3g} mm is "
            f"{median / expected:.3g} times the calibration take's "
            f"{expected * mm_per_unit:.3g} mm: a take in another unit, of another performer, "
            "or with mislabelled markers?")
