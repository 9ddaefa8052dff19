"""The neutral (reference) frame of a take: what head motion and expression are measured from.

* :func:`select_reference_frame`: the frame nearest the take's rest pose (the per-marker median
  over its first seconds), or with a databank's neutral the databank-aware rule below;
* :func:`select_neutral_frame`: the frame whose markers best fit the databank's neutral feature
  points after a similarity alignment (what ``reference_frame="auto"`` of
  :func:`~facemocap_jax.calibrate` uses).

Both run on the host (numpy) over a bounded set of frames: no program per take length.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from ._validate import check_positive
from .markers import HEAD_MARKERS, _frames_ok, _resolve_names, normalize_markers
from .types import MarkerTake

__all__ = ["select_reference_frame", "select_neutral_frame"]


def _rest_distance(stabilized, valid):
    """RMS distance of each frame's markers to the per-marker median over the valid frames
    (numpy, on the host: the window's length must not compile a program)."""
    stabilized, valid = np.asarray(stabilized), np.asarray(valid)
    masked = np.where(valid[:, None, None], stabilized, np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: no median
        med = np.nanmedian(masked, axis=0)
    d = stabilized - med[None]
    sq = np.sum(d * d, axis=-1)
    present = ~np.isnan(sq)
    n = present.sum(axis=-1)
    tot = np.where(present, sq, 0).sum(axis=-1)
    rms = np.sqrt(tot / np.maximum(n, 1))
    return np.where(valid & (n > 0), rms, np.inf)


def select_reference_frame(take: MarkerTake, *, rigid: Sequence[str] = HEAD_MARKERS,
                           window: float = 1.5, collinear_tol: float = 1e-6,
                           neutral=None, names: Sequence[str] | None = None) -> int:
    """Pick the frame closest to the take's rest (neutral) pose.

    With a databank neutral (``neutral`` and ``names``), the rule of
    :func:`select_neutral_frame` (the frame of the whole take that best fits the databank's
    neutral face); without one, the rest-pose rule below.

    Criterion without ``neutral``: over the first ``window`` seconds, stabilize the markers with the rigid
    (Kabsch) rule against the first valid frame there, take the per-marker median position
    over the valid frames of the window (the "rest face": the performer is mostly at rest at
    the start of a take), and return the valid frame whose markers (all of them, not only the
    rigid ones) are nearest that median in RMS distance. The result does not depend on the
    provisional reference (up to rounding), because stabilizations differ by one rigid motion.

    Parameters
    ----------
    take : MarkerTake
        Positions ``(T, M, 3)``.
    rigid : sequence of str
        Rigid markers, as in :func:`normalize_markers`.
    window : float
        Length of the search window in seconds (at least one frame), > 0.
    collinear_tol : float
        As in :func:`normalize_markers`.
    neutral : (N, 3) float, optional
        The databank's neutral feature points (``FeaturePoints.neutral``): use
        :func:`select_neutral_frame` (``window`` is then its ``window``).
    names : sequence of str, length N
        Marker names of the rows of ``neutral`` (required with it).

    Returns
    -------
    int
        Frame index in ``[0, min(T, round(window * rate)))`` (without ``neutral``), in
        ``[0, T)`` with it.
    """
    if not isinstance(take, MarkerTake):
        raise ValueError(f"take must be a MarkerTake, got {type(take).__name__}")
    if neutral is not None or names is not None:
        if neutral is None or names is None:
            raise ValueError("neutral and names go together: give both or neither")
        return select_neutral_frame(take, neutral, names, rigid=rigid, window=window,
                                    collinear_tol=collinear_tol)
    window = check_positive(window, "window")
    tol = check_positive(collinear_tol, "collinear_tol", allow_zero=True)
    _, rigid_idx, _ = _resolve_names(take, rigid, None, "rigid")
    n = int(min(take.n_frames, max(1, round(window * take.rate))))
    sub = np.asarray(take.positions)[:n]  # on the host: no slice program per take length
    ok = _frames_ok(sub[:, rigid_idx], tol)
    first = int(np.argmax(ok)) if ok.any() else None
    if first is None:
        raise ValueError(f"no valid frame (3 non-collinear rigid markers {list(rigid)}) in the "
                         f"first {window} s ({n} frames) of the take")
    norm = normalize_markers(MarkerTake(sub, take.names, take.rate), rigid=rigid,
                             reference_frame=first,
                             translation="rigid", collinear_tol=tol)
    dist = _rest_distance(norm.stabilized, norm.valid)
    return int(np.argmin(dist))


def similarity_fit(x, y):
    """The best similarity (rotation, scale, translation; Umeyama, reflection-safe) from each
    ``x[f]`` (F, n, 3) onto ``y`` (n, 3) (numpy, float64): ``(rotation (F, 3, 3), scale (F,),
    rms (F,))`` with ``y - mean(y) ~ s R (x - mean(x))`` and the RMS residual in ``y``'s units.
    The rotation is also the rigid (Kabsch) one: a uniform scale does not change it."""
    xc = x - x.mean(1, keepdims=True)
    yc = y - y.mean(0)
    n = x.shape[1]
    cov = np.einsum("ni,fnj->fij", yc, xc) / n  # (F, 3, 3): y <- x
    u, sig, vt = np.linalg.svd(cov)
    d = np.ones_like(sig)
    d[:, -1] = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    d[d == 0] = 1.0
    var_x = np.sum(xc * xc, axis=(1, 2)) / n
    s = np.sum(sig * d, axis=1) / np.maximum(var_x, 1e-300)
    rot = np.einsum("fij,fj,fjk->fik", u, d, vt)
    r = yc[None] - s[:, None, None] * np.einsum("fij,fnj->fni", rot, xc)
    return rot, s, np.sqrt(np.sum(r * r, axis=(1, 2)) / n)


def select_neutral_frame(take: MarkerTake, neutral, names: Sequence[str], *,
                         rigid: Sequence[str] = HEAD_MARKERS, window: float = 1.5,
                         max_frames: int = 4000, margin: float = 0.05,
                         collinear_tol: float = 1e-6) -> int:
    """Pick the frame of a take that best fits a databank's neutral face.

    Rule: the candidate frames are every frame of the take when it has at most
    ``max_frames``, else the first ``window`` seconds (at most ``max_frames // 2`` frames)
    plus evenly spaced frames over the whole take, ``max_frames`` in all. A candidate is
    valid when 3 non-collinear rigid markers are present (as in :func:`normalize_markers`).
    The scored markers are the rows of ``neutral`` whose marker is in the take and present
    in at least half of the valid candidates (the threshold rises to 75, 90 and 100 % until
    some frame has all of them). Each valid frame holding all of them is scored by the RMS
    residual of the best similarity (rotation, uniform scale, translation; Umeyama) of its
    markers onto the neutral's points. The similarity removes head motion and the
    performer's size, so no stabilization is needed; what is left is the performer's
    identity (about the same in every frame) plus the expression, smallest at the neutral.
    The best-scoring frame is returned when its score is at most ``1 - margin`` times the
    score of the rest-pose frame of :func:`select_reference_frame` (the frame nearest the
    median pose of the first ``window`` seconds); otherwise that rest-pose frame is. The
    margin is there because on a real performer the identity term dominates (an expression
    that happens to move the face toward the databank's neutral lowers the score by a few
    percent), while a take whose neutral is a short moment (frame 0, then the performance)
    scores far better at that moment than at the median of its start.

    Runs in numpy on the host: no program is compiled, whatever the take's length.

    Parameters
    ----------
    take : MarkerTake
        Positions ``(T, M, 3)``.
    neutral : (N, 3) float
        Neutral feature points of the databank (``FeaturePoints.neutral``), any units.
    names : sequence of str, length N
        The marker name of each row of ``neutral`` (names not in the take are left out).
    rigid : sequence of str
        Rigid markers, as in :func:`normalize_markers` (only for the validity of a frame).
    window : float
        Seconds at the start of a long take that are all candidates, > 0.
    max_frames : int
        Most candidate frames scored, >= 2.
    margin : float in [0, 1)
        Relative improvement over the rest-pose frame needed to pick another frame (0: always
        the best score).
    collinear_tol : float
        As in :func:`normalize_markers`.

    Returns
    -------
    int
        Frame index in ``[0, T)``.

    Raises
    ------
    ValueError
        No candidate frame is valid, or fewer than 4 of the neutral's markers are in the take.
    """
    if not isinstance(take, MarkerTake):
        raise ValueError(f"take must be a MarkerTake, got {type(take).__name__}")
    window = check_positive(window, "window")
    max_frames = check_positive(max_frames, "max_frames", integer=True)
    if max_frames < 2:
        raise ValueError(f"max_frames must be >= 2, got {max_frames}")
    margin = check_positive(margin, "margin", allow_zero=True)
    if margin >= 1:
        raise ValueError(f"margin must be in [0, 1), got {margin}")
    tol = check_positive(collinear_tol, "collinear_tol", allow_zero=True)
    _, rigid_idx, _ = _resolve_names(take, rigid, None, "rigid")
    if isinstance(names, str):
        raise ValueError(f"names must be a sequence of marker names, got {names!r}")
    names = tuple(names)
    neutral = np.asarray(neutral, dtype=np.float64)
    if neutral.ndim != 2 or neutral.shape != (len(names), 3):
        raise ValueError(f"neutral must have shape ({len(names)}, 3) (one row per name), got "
                         f"{neutral.shape}")
    rows = [i for i, n in enumerate(names) if n in take.names and np.isfinite(neutral[i]).all()]
    if len(rows) < 4:
        raise ValueError(f"need at least 4 markers of the neutral in the take, got {len(rows)}: "
                         f"{[names[i] for i in rows]}")
    cols = np.asarray([take.index(names[i]) for i in rows], np.int64)
    T = take.n_frames
    if T <= max_frames:
        cand = np.arange(T)
    else:
        head = int(min(max(1, round(window * take.rate)), max_frames // 2))
        spread = np.linspace(0, T - 1, max_frames - head).round().astype(np.int64)
        cand = np.unique(np.concatenate([np.arange(head), spread]))
    try:
        rest = select_reference_frame(take, rigid=rigid, window=window, collinear_tol=tol)
    except ValueError:  # no valid frame at the start: the databank alone decides
        rest = None
    if rest is not None:
        cand = np.union1d(cand, [rest])
    positions = take.positions
    if isinstance(positions, np.ndarray):
        sub = positions[cand]
    else:  # host copy: a device gather would compile one program per number of candidates
        sub = np.asarray(positions)[cand]
    sub = sub.astype(np.float64)
    valid = _frames_ok(sub[:, rigid_idx], tol)
    if not valid.any():
        raise ValueError(f"no valid frame (3 non-collinear rigid markers {list(rigid)}) among "
                         f"the {len(cand)} candidate frames of the take")
    x = sub[:, cols]
    present = np.isfinite(x).all(-1) & valid[:, None]
    rate = present[valid].mean(0)
    for thr in (0.5, 0.75, 0.9, 1.0):
        keep = rate >= thr
        ok = valid & present[:, keep].all(1)
        if keep.sum() >= 4 and ok.any():
            break
    else:
        raise ValueError("no valid frame holds 4 or more of the neutral's markers")
    score = np.full(len(cand), np.inf)
    score[ok] = similarity_fit(x[ok][:, keep], neutral[rows][keep])[2]
    best = int(np.argmin(score))
    if rest is not None:
        r = int(np.searchsorted(cand, rest))
        if not score[best] <= (1.0 - margin) * score[r]:
            return int(rest)
    return int(cand[best])


