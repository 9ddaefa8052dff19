"""The implausible-sample gate of :func:`~facemocap_jax.normalize_markers` (private).

A marker sample far outside the take (``1e30`` written for a gap by a broken writer) is a
missing sample, never a position: its two statistics (the take's median position and its 90th
percentile extent) are taken on the host here; ``markers._far`` tests every sample in the
kernel, :func:`_host_far` on the host.
"""

from __future__ import annotations

import numpy as np

from ._memory import finite_points, point_distances

__all__ = ["IMPLAUSIBLE_EXTENT", "implausible_samples"]

#: A sample farther from the take's median position than this many times the take's extent
#: (90th percentile of the samples' distances from that median) is treated as missing.
IMPLAUSIBLE_EXTENT = 100.0


def implausible_samples(positions) -> np.ndarray:
    """(T, M) True where a marker sample is implausibly far from the rest of the take.

    A sample is implausible when its distance from the take's median position exceeds
    ``IMPLAUSIBLE_EXTENT`` times the 90th percentile of the samples' distances from it (plus
    one unit), e.g. ``1e30`` written for a gap. The median and the percentile are taken over
    at most ``_ROBUST_FRAMES`` evenly spaced frames of a long take (robust statistics of a
    100x gate: a subsample estimates them as well as the whole take, at a fraction of the
    cost); every sample is tested. :func:`normalize_markers` (and so
    :func:`~facemocap_jax.reconstruct`) treats such samples as missing; the take report counts
    them.

    Parameters
    ----------
    positions : (T, M, 3) float
        Marker positions, NaN where missing.

    Returns
    -------
    (T, M) bool numpy array
    """
    x = np.asarray(positions)
    gate = _gate(x)
    if gate is None:
        return np.zeros(x.shape[:2], bool)
    return _host_far(x, *gate)


def _gate(x: np.ndarray) -> tuple[np.ndarray, float] | None:
    """``(center, limit)`` of :func:`implausible_samples` (None: no finite sample): the median
    position and ``IMPLAUSIBLE_EXTENT`` times the 90th percentile distance from it, plus 1,
    over at most ``_ROBUST_FRAMES`` evenly spaced frames.

    The numbers of ``np.median`` / ``np.percentile`` over the sampled points in float64, got
    with less work: one coordinate at a time in the input's dtype (a selection commutes with
    the exact cast to float64), the middle values by one single-``kth`` partition each."""
    step = max(1, -(-x.shape[0] // _ROBUST_FRAMES))
    xs = x[::step]
    oks = finite_points(xs)
    if not oks.any():  # the frames with data fell between the samples (or there are none)
        xs, oks = x, finite_points(x)
        if not oks.any():
            return None
    every = bool(oks.all())
    cols = [xs[..., i].reshape(-1) if every else xs[..., i][oks] for i in range(3)]
    n = cols[0].size
    k = n // 2
    c = np.empty(3)
    for i, v in enumerate(cols):
        part = np.partition(v, k)  # one kth: ~10x faster than numpy's pair [k - 1, k]
        mid = part[k:k + 1].astype(np.float64)
        if n % 2 == 0:  # the lower middle value is the largest of those before k
            mid = np.concatenate([part[:k].max(keepdims=True).astype(np.float64), mid])
        c[i] = np.mean(mid)  # np.median's mean of the middle pair
    # point_distances' float64 arithmetic on the float64 points, one coordinate at a time
    sq = np.square(cols[0] - c[0])
    sq += np.square(cols[1] - c[1])
    sq += np.square(cols[2] - c[2])
    big = float(np.finfo(np.float32).max)
    with np.errstate(over="ignore"):
        d = np.minimum(np.sqrt(sq), big).astype(np.float32)
    extent = float(np.percentile(np.sort(d), 90))  # sorted first: 2.5x faster, same value
    return c, IMPLAUSIBLE_EXTENT * extent + 1.0


def _host_far(x: np.ndarray, center, limit: float) -> np.ndarray:
    """(..., M) the gate on the host (numpy)."""
    return finite_points(x) & (point_distances(x, center) > limit)


#: Frames of a take that :func:`implausible_samples` takes its median and percentile over.
_ROBUST_FRAMES = 2048
