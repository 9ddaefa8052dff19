"""Marker normalization and scale (paper sections 3 and 4.1).

Rigid head motion is removed from a motion-capture take with a weighted least-squares rotation
(Horn's closed-form quaternion method, solved by a batched 4x4 Jacobi eigen-iteration written in
explicit component arithmetic: no per-frame SVD) and one of two translation rules:

* ``translation="nose"`` (the paper's rule): rotate about the rigid-marker centroid, then
  translate so that the nose tip coincides with the reference frame's nose tip. The result does
  not depend on the rotation centre: ``t = nose_ref - R @ nose``.
* ``translation="rigid"``: the least-squares (Kabsch) translation of the rigid markers,
  ``t = c_ref - R @ c`` with ``c`` and ``c_ref`` the centroids of the rigid markers present in
  both frames. Use this when the nose tip moves with expression (AnimFace takes, no head jig).

The motion of each marker relative to the reference (neutral) frame is then mapped into the
databank's space by one scale factor ``S`` (:func:`scale_factor`): ``S * motion``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import mpeg4 as _mpeg4
from ._batching import map_frames
from ._export import exported
from ._gate import _ROBUST_FRAMES as _ROBUST_FRAMES  # noqa: F401  (tests, benchmarks)
from ._gate import IMPLAUSIBLE_EXTENT as IMPLAUSIBLE_EXTENT
from ._gate import _gate, _host_far
from ._gate import implausible_samples as implausible_samples
from ._names import names_hint
from ._validate import check_option, check_positive, check_shape, float_array, is_concrete
from .subjects import resolve_subject
from .types import MarkerTake, Status

__all__ = ["NormalizedTake", "RigidFit", "normalize_markers", "fit_rigid", "scale_factor"]

HEAD_MARKERS: tuple[str, ...] = tuple(_mpeg4.HEAD_MARKERS)
NOSE_TIP: str = _mpeg4.NOSE_TIP
SCALE_PAIRS: tuple[tuple[str, str], ...] = tuple(tuple(p) for p in _mpeg4.SCALE_PAIRS)

#: Longest gap of the rigid markers (seconds) bridged by interpolating the head pose.
MAX_GAP_SECONDS = 0.25
#: Frames per chunk of :func:`normalize_markers` (measured on 10,000 x 41 frames, CPU time of
#: the call: 23.1 / 20.6 / 21.3 ms float32 and 53.7 / 38.2 / 43.0 ms float64 in chunks of
#: 4096 / 2048 / 1024, load ~6: 4096 pads 10,000 frames to 12,288, 2048 to 10,240).
_CHUNK = 2048

_SWEEPS = 5
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class NormalizedTake(NamedTuple):
    """Result of :func:`normalize_markers`.

    Attributes
    ----------
    stabilized : (T, M, 3) float
        Marker positions in the reference frame's head pose, ``R[t] @ x + translation[t]``.
        NaN where the marker is missing and in every marker of an invalid frame.
    motion : (T, M, 3) float
        ``stabilized - stabilized[reference_frame]``: the displacement of each marker from the
        reference (neutral) frame. NaN like ``stabilized`` (and where the marker is missing in
        the reference frame).
    rotation : (T, 3, 3) float
        Proper rotation (det +1) per frame; the identity for invalid frames.
    translation : (T, 3) float
        Translation per frame; zero for invalid frames.
    valid : (T,) bool
        ``status`` is ``Status.ok`` (fitted) or ``Status.interpolated`` (head pose
        interpolated across a short gap).
    residual : (T,) float
        RMS distance of the rigid markers (present in the frame and the reference) to their
        reference positions after stabilization, in the input's unit; NaN for invalid frames
        (and for interpolated frames where no rigid marker is present).
    status : (T,) int32
        :class:`~facemocap_jax.Status` code: ``ok``, ``too_few_rigid``, ``collinear_rigid``,
        ``no_nose`` (``translation="nose"``), ``bad_reference`` or ``interpolated`` (valid).
    names : tuple of str, length M
        Marker names (as in the take).
    rate : float
        Frame rate of the take.
    reference_frame : int
        Index of the reference frame (-1 when an external ``reference`` pose was given).
    implausible_samples : int
        Marker samples treated as missing because they were implausibly far from the take
        (:func:`implausible_samples`, e.g. 1e30 written for a gap); 0 under ``jit``.
    """

    stabilized: Float[Array, "T M 3"]
    motion: Float[Array, "T M 3"]
    rotation: Float[Array, "T 3 3"]
    translation: Float[Array, "T 3"]
    valid: Bool[Array, " T"]
    residual: Float[Array, " T"]
    status: Int[Array, " T"]
    names: tuple[str, ...]
    rate: float
    reference_frame: int
    implausible_samples: int = 0

    def motion_take(self) -> MarkerTake:
        """The motion as a :class:`MarkerTake` (same names and rate)."""
        return MarkerTake(self.motion, self.names, self.rate)

    def stabilized_take(self) -> MarkerTake:
        """The stabilized positions as a :class:`MarkerTake` (same names and rate)."""
        return MarkerTake(self.stabilized, self.names, self.rate)


class RigidFit(NamedTuple):
    """Result of :func:`fit_rigid`: ``target ~ rotation @ source + translation``.

    Attributes
    ----------
    rotation : (..., 3, 3) float
        Proper rotation; identity where ``valid`` is False.
    translation : (..., 3) float
        Least-squares translation (weighted centroids); zero where ``valid`` is False.
    rms : (..., ) float
        Weighted RMS distance ``sqrt(sum w |R a + t - b|^2 / sum w)``; NaN where invalid.
    valid : (...,) bool
        At least 3 points with positive weight, not collinear.
    """

    rotation: Float[Array, "*B 3 3"]
    translation: Float[Array, "*B 3"]
    rms: Float[Array, " *B"]
    valid: Bool[Array, " *B"]


# --------------------------------------------------------------------------------------------
# Per-frame kernels in explicit component arithmetic (vmapped over frames).


def _jacobi_sweep(A, V):
    """One cyclic Jacobi sweep on a symmetric 4x4 matrix held as nested tuples of scalars."""
    A = [list(r) for r in A]
    V = [list(r) for r in V]
    for p in range(3):
        for q in range(p + 1, 4):
            apq, app, aqq = A[p][q], A[p][p], A[q][q]
            nz = apq != 0
            theta = (aqq - app) / jnp.where(nz, apq + apq, jnp.ones_like(apq))
            sgn = jnp.where(theta >= 0, jnp.ones_like(theta), -jnp.ones_like(theta))
            t = sgn / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1))
            t = jnp.where(nz, t, jnp.zeros_like(t))
            c = 1 / jnp.sqrt(t * t + 1)
            s = t * c
            for r in range(4):
                if r == p or r == q:
                    continue
                arp, arq = A[r][p], A[r][q]
                A[r][p] = A[p][r] = c * arp - s * arq
                A[r][q] = A[q][r] = s * arp + c * arq
            A[p][p] = app - t * apq
            A[q][q] = aqq + t * apq
            A[p][q] = A[q][p] = jnp.zeros_like(apq)
            for r in range(4):
                vrp, vrq = V[r][p], V[r][q]
                V[r][p] = c * vrp - s * vrq
                V[r][q] = s * vrp + c * vrq
    return tuple(map(tuple, A)), tuple(map(tuple, V))


def _top_eigvec4(A):
    """Unit eigenvector of the largest eigenvalue of a symmetric 4x4 (nested tuples).

    A fixed number of cyclic Jacobi sweeps (quadratic convergence: 5 reach float64 precision
    on random symmetric 4x4 matrices; a fixed count avoids a batched while loop under vmap).
    Measured on 150,000 random rigid fits (K = 3, 8, 41): 5 sweeps give the rotations of 6
    bit for bit in float32 and within 3e-15 in float64; 4 differ by up to 9e-5 in float32.
    """
    one = jnp.ones_like(A[0][0])
    zero = jnp.zeros_like(one)
    V = tuple(tuple(one if i == j else zero for j in range(4)) for i in range(4))
    A, V = jax.lax.fori_loop(0, _SWEEPS, lambda i, c: _jacobi_sweep(*c), (A, V))
    d = [A[i][i] for i in range(4)]
    # argmax over the diagonal with explicit selects (first index wins ties)
    best = d[0]
    vec = [V[r][0] for r in range(4)]
    for j in range(1, 4):
        take = d[j] > best
        best = jnp.where(take, d[j], best)
        vec = [jnp.where(take, V[r][j], vec[r]) for r in range(4)]
    n = jnp.sqrt(sum(v * v for v in vec))
    return [v / n for v in vec]


def _fit_components(a, b, w, collinear_tol):
    """Weighted rigid fit of a batch of frames. a, b: (..., K, 3) with zeros where w == 0;
    w: (..., K) float. Written on the whole batch (no vmap): each op is traced once for all
    frames, which keeps the trace (paid by every process, cache or not) short.

    Returns (R as 3x3 nested list, ca, cb as 3-lists, wsum, planarity ratio, ok), each entry
    of shape (...).
    """
    # Two stacked reductions over K (one for the centroids, one for all second moments)
    # instead of ~30 separate ones: less to compile, same numbers as a two-pass sum.
    wc = w[..., None]
    m1 = jnp.sum(jnp.concatenate([wc, wc * a, wc * b], axis=-1), axis=-2)
    wsum = m1[..., 0]
    inv = 1 / jnp.where(wsum > 0, wsum, jnp.ones_like(wsum))
    ca = [m1[..., 1] * inv, m1[..., 2] * inv, m1[..., 3] * inv]
    cb = [m1[..., 4] * inv, m1[..., 5] * inv, m1[..., 6] * inv]
    pa = [a[..., i] - ca[i][..., None] for i in range(3)]
    pb = [b[..., i] - cb[i][..., None] for i in range(3)]
    prods = ([pa[i] * pb[j] for i in range(3) for j in range(3)]
             + [pa[i] * pa[j] for i, j in _UPPER] + [pb[i] * pb[j] for i, j in _UPPER])
    m2 = jnp.sum(wc * jnp.stack(prods, axis=-1), axis=-2)
    S = [[m2[..., 3 * i + j] for j in range(3)] for i in range(3)]
    caa = {ij: m2[..., 9 + k] for k, ij in enumerate(_UPPER)}
    cbb = {ij: m2[..., 15 + k] for k, ij in enumerate(_UPPER)}
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = S
    # Horn (1987): the unit quaternion maximizing sum w b.(R a) is the top eigenvector of N.
    N = ((sxx + syy + szz, syz - szy, szx - sxz, sxy - syx),
         (syz - szy, sxx - syy - szz, sxy + syx, szx + sxz),
         (szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy),
         (sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz))
    qw, qx, qy, qz = _top_eigvec4(N)
    R = [[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
         [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
         [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)]]

    def flatness(c):
        tr = c[0, 0] + c[1, 1] + c[2, 2]
        i2 = (c[0, 0] * c[1, 1] + c[0, 0] * c[2, 2] + c[1, 1] * c[2, 2]
              - c[0, 1] * c[0, 1] - c[0, 2] * c[0, 2] - c[1, 2] * c[1, 2])
        return i2 / jnp.where(tr > 0, tr * tr, jnp.ones_like(tr))

    ratio = jnp.minimum(flatness(caa), flatness(cbb))
    ok = (jnp.sum((w > 0).astype(jnp.int32), axis=-1) >= 3) & (ratio > collinear_tol)
    return R, ca, cb, wsum, ratio, ok


def _apply(R, t, x):
    """R @ x + t for points x (..., N, 3), R and t in components of shape (...)."""
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    return jnp.stack([R[i][0][..., None] * x0 + R[i][1][..., None] * x1
                      + R[i][2][..., None] * x2 + t[i][..., None] for i in range(3)], axis=-1)


def _stack_rt(R, t):
    """(..., 3, 3) and (..., 3) arrays of R and t in components."""
    return jnp.stack([jnp.stack(r, axis=-1) for r in R], axis=-2), jnp.stack(t, axis=-1)


def _identity_where(ok, R, t):
    one = jnp.ones_like(t[0])
    zero = jnp.zeros_like(one)
    R = [[jnp.where(ok, R[i][j], one if i == j else zero) for j in range(3)] for i in range(3)]
    t = [jnp.where(ok, t[i], zero) for i in range(3)]
    return R, t


def _fit_batch(a, b, w, collinear_tol):
    """fit_rigid of (N, K, 3) point sets."""
    present = (w > 0) & ~jnp.isnan(a).any(-1) & ~jnp.isnan(b).any(-1)
    w = jnp.where(present, w, jnp.zeros_like(w))
    a0 = jnp.where(present[..., None], a, jnp.zeros_like(a))
    b0 = jnp.where(present[..., None], b, jnp.zeros_like(b))
    R, ca, cb, wsum, _, ok = _fit_components(a0, b0, w, collinear_tol)
    t = [cb[i] - (R[i][0] * ca[0] + R[i][1] * ca[1] + R[i][2] * ca[2]) for i in range(3)]
    R, t = _identity_where(ok, R, t)
    d = _apply(R, t, a0) - b0
    sq = jnp.sum(w * (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]),
                 axis=-1)
    rms = jnp.sqrt(sq / jnp.where(wsum > 0, wsum, jnp.ones_like(wsum)))
    rms = jnp.where(ok, rms, jnp.full_like(rms, jnp.nan))
    return (*_stack_rt(R, t), rms, ok)


@exported  # its traced program kept in the cache directory (_export.py)
@jax.jit
def _fit_rigid_kernel(source, target, weights, collinear_tol):
    B = source.shape[:-2]
    K = source.shape[-2]
    s = source.reshape((-1, K, 3))
    g = target.reshape((-1, K, 3))
    w = weights.reshape((-1, K))
    R, t, rms, ok = _fit_batch(s, g, w, collinear_tol)
    return R.reshape(B + (3, 3)), t.reshape(B + (3,)), rms.reshape(B), ok.reshape(B)


def fit_rigid(source, target, weights=None, *, collinear_tol=1e-6) -> RigidFit:
    """Weighted least-squares rigid transform (rotation + translation, no scale).

    Finds the proper rotation ``R`` (det +1; a best-fit reflection is never returned) and
    translation ``t`` minimizing ``sum_k w_k |R @ source_k + t - target_k|^2``, by Horn's
    quaternion method (top eigenvector of a 4x4 symmetric matrix by Jacobi sweeps, in
    explicit component arithmetic). Points with weight 0 or NaN coordinates are ignored.

    Parameters
    ----------
    source : (..., K, 3) float
        Points to move.
    target : (..., K, 3) float
        Where they should go (same shape and dtype as ``source``).
    weights : (..., K) float, optional
        Non-negative weights; default 1.
    collinear_tol : float
        A fit is invalid when ``I2 / tr^2 <= collinear_tol`` for the centred weighted scatter
        matrix of either point set (``I2`` its second invariant; about the squared
        width-to-length ratio of the point cloud), or fewer than 3 points have weight > 0.

    Returns
    -------
    RigidFit
        ``rotation (..., 3, 3)``, ``translation (..., 3)``, ``rms (...)``, ``valid (...)``.
    """
    s = float_array(source, "source", None)
    if s.ndim < 2 or s.shape[-1] != 3:
        raise ValueError(f"source must have shape (..., K, 3), got {tuple(s.shape)}")
    if s.shape[-2] == 0:
        raise ValueError(f"source must hold at least one point (K >= 1), got shape "
                         f"{tuple(s.shape)}")
    g = float_array(target, "target", None)
    check_shape(g, "target", s.shape, what=f"{tuple(s.shape)} (like source)")
    if g.dtype != s.dtype:
        raise ValueError(f"target must have the dtype of source ({s.dtype}), got {g.dtype}")
    if weights is None:
        w = jnp.ones(s.shape[:-1], s.dtype)
    else:
        w = float_array(weights, "weights", None).astype(s.dtype)
        check_shape(w, "weights", s.shape[:-1], what=f"{tuple(s.shape[:-1])}")
        if is_concrete(w) and np.any(np.asarray(w) < 0):
            raise ValueError("weights must be >= 0, got negative values")
    tol = jnp.asarray(check_positive(collinear_tol, "collinear_tol", allow_zero=True), s.dtype)
    return RigidFit(*_fit_rigid_kernel(s, g, w, tol))


# --------------------------------------------------------------------------------------------
# normalize_markers


def _normalize_block(x, ref_rigid, ref_nose, ref_ok, rigid_idx, nose_idx, collinear_tol,
                     use_nose):
    """A block of frames x (B, M, 3) against the reference's rigid markers (R, 3) and nose
    (3,), written on the whole block (no vmap: each op is traced once)."""
    a = jnp.take(x, rigid_idx, axis=-2)
    present = ~jnp.isnan(a).any(-1) & ~jnp.isnan(ref_rigid).any(-1)[None]
    w = present.astype(x.dtype)
    a0 = jnp.where(present[..., None], a, jnp.zeros_like(a))
    b0 = jnp.where(present[..., None], ref_rigid[None], jnp.zeros_like(a))
    R, ca, cb, wsum, ratio, ok = _fit_components(a0, b0, w, collinear_tol)
    n_present = jnp.sum(present.astype(jnp.int32), axis=-1)
    status = jnp.where(n_present < 3, Status.too_few_rigid,
                       jnp.where(ratio <= collinear_tol, Status.collinear_rigid, Status.ok))
    # Both translation rules are computed (a few flops) and one is selected by a traced flag,
    # so switching rules does not recompile.
    nose = jnp.take(x, nose_idx, axis=-2)
    has_nose = ~jnp.isnan(nose).any(-1)
    nose0 = jnp.where(has_nose[..., None], nose, jnp.zeros_like(nose))
    n0, n1, n2 = nose0[..., 0], nose0[..., 1], nose0[..., 2]
    t_nose = [ref_nose[i] - (R[i][0] * n0 + R[i][1] * n1 + R[i][2] * n2) for i in range(3)]
    t_rigid = [cb[i] - (R[i][0] * ca[0] + R[i][1] * ca[1] + R[i][2] * ca[2]) for i in range(3)]
    t = [jnp.where(use_nose, t_nose[i], t_rigid[i]) for i in range(3)]
    status = jnp.where((status == Status.ok) & use_nose & ~has_nose, Status.no_nose, status)
    status = jnp.where(ref_ok, status, Status.bad_reference).astype(jnp.int32)
    ok = status == Status.ok
    R, t = _identity_where(ok, R, t)
    y = _apply(R, t, x)
    y = jnp.where(ok[..., None, None], y, jnp.full_like(y, jnp.nan))
    d = _apply(R, t, a0) - b0
    sq = jnp.sum(w * (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]),
                 axis=-1)
    res = jnp.sqrt(sq / jnp.where(wsum > 0, wsum, jnp.ones_like(wsum)))
    res = jnp.where(ok, res, jnp.full_like(res, jnp.nan))
    return (y, *_stack_rt(R, t), ok, res, status)


def _reference_ok(ref_rigid, collinear_tol):
    """>= 3 present rigid markers in the reference frame, not collinear (no rotation fit)."""
    present = ~jnp.isnan(ref_rigid).any(-1)
    w = present.astype(ref_rigid.dtype)
    b = jnp.where(present[:, None], ref_rigid, jnp.zeros_like(ref_rigid))
    n = jnp.sum(w)
    c = jnp.sum(w[:, None] * b, axis=0) / jnp.maximum(n, jnp.ones_like(n))
    p = (b - c[None]) * w[:, None]
    cov = p.T @ p
    tr = jnp.trace(cov)
    i2 = (tr * tr - jnp.sum(cov * cov)) / 2
    ratio = i2 / jnp.where(tr > 0, tr * tr, jnp.ones_like(tr))
    return (n >= 3) & (ratio > collinear_tol)


def _far(x, center, limit):
    """(..., M) finite samples farther than ``limit`` from ``center`` (the implausible-sample
    gate of :func:`implausible_samples`, applied to the samples; in components)."""
    f = jnp.isfinite(x)
    d0, d1, d2 = x[..., 0] - center[0], x[..., 1] - center[1], x[..., 2] - center[2]
    sq = d0 * d0 + d1 * d1 + d2 * d2
    return f[..., 0] & f[..., 1] & f[..., 2] & (jnp.sqrt(sq) > limit)  # sqrt(inf) = inf


@exported  # its traced program kept in the cache directory (_export.py)
@jax.jit
def _normalize_kernel(offset, ref, rigid_idx, nose_idx, collinear_tol, use_nose, center, limit,
                      positions):
    """One block of frames against the reference frame's markers ``ref`` (M, 3); samples
    farther than ``limit`` from ``center`` are missing (counted per frame, last output);
    ``offset`` (the block's first frame) is unused: frames are independent."""
    del offset
    far = _far(positions, center, limit)
    positions = jnp.where(far[..., None], jnp.full_like(positions, jnp.nan), positions)
    ref_rigid = ref[rigid_idx]
    ref_nose = ref[nose_idx]
    ref_ok = _reference_ok(ref_rigid, collinear_tol) & (~use_nose | ~jnp.isnan(ref_nose).any())
    return (*_normalize_block(positions, ref_rigid, ref_nose, ref_ok, rigid_idx, nose_idx,
                              collinear_tol, use_nose),
            jnp.sum(far.astype(jnp.int32), axis=-1))


def _frames_ok(pts: np.ndarray, collinear_tol: float) -> np.ndarray:
    """(T,) the reference-frame check of :func:`_numpy_frame_ok` for a block of frames' rigid
    markers ``pts`` (T, R, 3) at once (numpy, float64): 3 or more present and not collinear."""
    x = np.asarray(pts, np.float64)
    ok = ~np.isnan(x).any(-1)  # (T, R)
    cnt = ok.sum(1)
    x = np.where(ok[..., None], x, 0.0)
    mean = x.sum(1) / np.maximum(cnt, 1)[:, None]
    d = np.where(ok[..., None], x - mean[:, None], 0.0)
    c = np.einsum("tri,trj->tij", d, d)
    tr = np.trace(c, axis1=1, axis2=2)
    i2 = 0.5 * (tr * tr - np.sum(c * c, axis=(1, 2)))
    spread = i2 / np.where(tr > 0, tr * tr, 1.0)
    return (cnt >= 3) & (tr > 0) & (spread > collinear_tol)


def _numpy_frame_ok(pts: np.ndarray, collinear_tol: float) -> tuple[bool, str]:
    """Reference-frame check in numpy (before tracing), mirroring the kernel's test."""
    n = int((~np.isnan(np.asarray(pts)).any(-1)).sum())
    if n < 3:
        return False, f"only {n} of its {len(pts)} rigid markers are present (need 3)"
    if not _frames_ok(np.asarray(pts)[None], collinear_tol)[0]:
        return False, "its rigid markers are collinear"
    return True, ""


def _resolve_names(take: MarkerTake, rigid, nose, translation):
    if isinstance(rigid, str):
        raise ValueError(f"rigid must be a sequence of at least 3 marker names, got {rigid!r}")
    rigid = tuple(rigid)
    if len(rigid) < 3:
        raise ValueError(f"rigid must name at least 3 markers, got {len(rigid)}: {list(rigid)}")
    if len(set(rigid)) != len(rigid):
        raise ValueError(f"rigid must name distinct markers, got {list(rigid)}")
    missing = [n for n in rigid if n not in take.names]
    if missing:
        raise ValueError(f"rigid markers {missing} are not in the take: "
                         f"{names_hint(missing, take.names)}")
    rigid_idx = np.asarray([take.names.index(n) for n in rigid], dtype=np.int32)
    nose_idx = 0
    if translation == "nose":
        if nose is None:
            raise ValueError("nose must name the nose-tip marker when translation='nose', "
                             "got None (use translation='rigid' for takes without one)")
        if nose not in take.names:
            raise ValueError(f"nose marker {nose!r} is not in the take: "
                             f"{names_hint([nose], take.names)}")
        nose_idx = take.names.index(nose)
    return rigid, rigid_idx, nose_idx


def _bridge_gaps(y, R, t, ok, res, status, pos, rigid_idx, ref_rigid, rate: float,
                 max_gap: float, gate=None) -> None:
    """Interpolate the head pose across short runs of frames that lack rigid markers.

    A run of frames with status ``too_few_rigid`` or ``no_nose``, at most
    ``max_gap`` seconds long and with a fitted frame on both sides, gets the slerp of the two
    rotations and the linear blend of the two translations; its markers are stabilized with that
    pose and the frames get status ``interpolated`` (valid). Runs touching the take's ends are
    not extrapolated.
    Works in place on the host arrays of :func:`normalize_markers` (``pos``: the positions,
    ``gate``: the implausible-sample gate's ``(center, limit)`` applied to them, or None).
    """
    longest = int(np.floor(max_gap * rate + 1e-9))
    gap = np.isin(status, (Status.too_few_rigid, Status.no_nose))
    if longest < 1 or not gap.any():
        return
    # imported only for a take with gaps: scipy.spatial's import is ~0.2-0.6 s of a warm
    # `facemocap reconstruct` otherwise
    from scipy.spatial.transform import Rotation, Slerp

    m = np.concatenate([[False], gap, [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a > longest or a == 0 or b == len(status) or not (ok[a - 1] and ok[b]):
            continue
        key = Rotation.from_matrix(np.stack([R[a - 1], R[b]]).astype(np.float64))
        frac = (np.arange(a, b) - (a - 1)) / (b - (a - 1))
        rot = Slerp([0.0, 1.0], key)(frac).as_matrix()
        tr = (1 - frac)[:, None] * t[a - 1] + frac[:, None] * t[b]
        p = pos[a:b]
        if gate is not None:
            p = np.where(_host_far(p, *gate)[..., None], np.nan, p)
        yy = np.einsum("tij,tmj->tmi", rot, p.astype(np.float64)) + tr[:, None]
        y[a:b] = yy
        R[a:b], t[a:b], ok[a:b], status[a:b] = rot, tr, True, Status.interpolated
        d = np.linalg.norm(yy[:, rigid_idx] - ref_rigid[None], axis=-1)
        cnt = np.isfinite(d).sum(axis=1)
        sq = np.where(np.isfinite(d), d * d, 0.0).sum(axis=1)
        res[a:b] = np.where(cnt > 0, np.sqrt(sq / np.maximum(cnt, 1)), np.nan)


def normalize_markers(take: MarkerTake, *, rigid: Sequence[str] = HEAD_MARKERS,
                      nose: str | None = NOSE_TIP, reference_frame: int = 0,
                      translation: str = "nose", collinear_tol: float = 1e-6,
                      max_gap: float = MAX_GAP_SECONDS, reference=None,
                      fixed_chunks: bool = True, progress=None) -> NormalizedTake:
    """Remove rigid head motion from a take (paper section 3).

    Per frame ``t``, the rotation ``R[t]`` is the weighted least-squares proper rotation of
    the rigid markers present in both that frame and the reference frame onto their reference
    positions (Kabsch without scale, reflection-safe; computed by Horn's quaternion method).
    Then ``stabilized[t] = R[t] @ x + translation[t]`` for every marker, with

    * ``translation="nose"`` (paper): ``translation[t] = nose_ref - R[t] @ nose[t]``, i.e.
      rotate about the rigid centroid, then shift so the nose tip coincides with the reference
      nose tip. Only correct if the nose tip does not move with expression.
    * ``translation="rigid"``: ``translation[t] = c_ref - R[t] @ c[t]`` (least-squares
      translation; ``c`` the centroid of the rigid markers present in both frames). Better
      for takes without a head jig (e.g. AnimFace), where the nose tip moves.

    Frames with fewer than 3 present rigid markers, collinear ones, or (nose rule) a missing
    nose tip are invalid: ``valid=False``, ``status`` says why, ``rotation`` is the identity,
    ``translation`` zero, and ``stabilized``, ``motion`` and ``residual`` are NaN. Markers
    missing in a valid frame stay NaN. Jitted and vmapped over frames; ``reference_frame``
    and ``translation`` are traced (changing them does not recompile). Every take runs in
    chunks of 2048 frames (the last one padded with missing frames), so any take length runs
    the one compiled program (``fixed_chunks``).

    Parameters
    ----------
    take : MarkerTake
        Positions ``(T, M, 3)`` float, NaN where missing.
    rigid : sequence of str, at least 3
        Names of markers that move with the skull (head jig). Default ``mpeg4.HEAD_MARKERS``;
        for AnimFace use ``mpeg4.ANIMFACE_RIGID``.
    nose : str or None
        Nose-tip marker, used only with ``translation="nose"`` (ignored otherwise). Default
        ``mpeg4.NOSE_TIP``; for AnimFace ``mpeg4.ANIMFACE_NOSE``.
    reference_frame : int
        Frame defining the head pose (and the neutral face for ``motion``); must be valid.
        See :func:`select_reference_frame`.
    translation : {"nose", "rigid"}
        Translation rule (above).
    collinear_tol : float
        Collinearity threshold on ``I2 / tr^2`` of the rigid markers' scatter (see
        :func:`fit_rigid`).
    max_gap : float, default 0.25
        Longest run of frames (seconds) lacking rigid markers (or the nose tip) across which
        the head pose is interpolated (slerp of the rotation, linear translation between the
        fitted frames on both sides); those frames are valid with status
        ``Status.interpolated``. 0 turns it off.
        Done on concrete input only (after the jitted kernel).
    reference : (M, 3) float, optional
        A reference pose from outside the take (e.g. a calibration's stabilized neutral frame),
        the take's markers in order: the head pose and ``motion`` are measured against it
        instead of ``reference_frame`` (which is then ignored). Its rigid markers must be valid.
    fixed_chunks : bool, default True
        Run every take in full chunks of 2048 frames: one compiled program for any take
        length (a short take costs the compute of 2048 frames instead of a compilation of
        its own); False pads a short take to its frame-count bucket instead.
    progress : object with ``update(n)``, optional
        Advanced by the frames of each chunk (e.g. a tqdm bar).

    Returns
    -------
    NormalizedTake
        ``stabilized, motion (T, M, 3)``, ``rotation (T, 3, 3)``, ``translation (T, 3)``,
        ``valid (T,) bool``, ``residual (T,)``, ``status (T,) int32``, ``names``, ``rate``,
        ``reference_frame``. Float outputs have the dtype of ``take.positions``.

    Raises
    ------
    ValueError
        Unknown marker names (the message lists the take's names), fewer than 3 rigid
        markers, a bad option, a reference frame out of range or invalid.
    """
    if not isinstance(take, MarkerTake):
        raise ValueError(f"take must be a MarkerTake, got {type(take).__name__}")
    check_option(translation, "translation", ("nose", "rigid"))
    tol = check_positive(collinear_tol, "collinear_tol", allow_zero=True)
    if not isinstance(rigid, str) and isinstance(rigid, Sequence):  # Vicon's Subject:Marker
        take = resolve_subject(take, [n for n in (*rigid, nose) if isinstance(n, str)])
    rigid, rigid_idx, nose_idx = _resolve_names(take, rigid, nose, translation)
    T = take.n_frames
    if isinstance(reference_frame, bool) or not isinstance(reference_frame, (int, np.integer)):
        raise ValueError(f"reference_frame must be an int, got {reference_frame!r}")
    ref = int(reference_frame)
    if reference is None and not 0 <= ref < T:
        raise ValueError(f"reference_frame must be in [0, {T}), got {ref}")
    pos = take.positions
    n_far = 0
    if reference is not None:
        ext = np.asarray(float_array(reference, "reference", (take.n_markers, 3),
                                     what=f"({take.n_markers}, 3) (the take's markers)"))
        ext = ext.astype(np.asarray(pos).dtype if is_concrete(pos) else pos.dtype)
        ok, why = _numpy_frame_ok(ext[rigid_idx], tol)
        if not ok:
            raise ValueError(f"reference is not a valid pose: {why} (rigid={list(rigid)})")
        if translation == "nose" and np.isnan(ext[nose_idx]).any():
            raise ValueError(f"reference is not a valid pose: the nose tip {nose!r} is missing")
    # the implausible-sample gate (e.g. 1e30 from a broken writer: a missing sample, never a
    # position): its two statistics on the host, the test of every sample in the kernel
    gate = _gate(np.asarray(pos)) if is_concrete(pos) else None
    dt = np.asarray(pos).dtype if is_concrete(pos) else pos.dtype
    center = np.zeros(3) if gate is None else gate[0]
    limit = np.inf if gate is None else gate[1]
    if is_concrete(pos) and reference is None:
        ref_pts = np.asarray(pos)[ref]
        if gate is not None:
            ref_pts = np.where(_host_far(ref_pts[None], *gate)[0][:, None], np.nan,
                               ref_pts).astype(dt)
        ok, why = _numpy_frame_ok(ref_pts[rigid_idx], tol)
        if not ok:
            raise ValueError(f"reference_frame {ref} is not valid: {why} (rigid={list(rigid)}); "
                             "pick another frame")
        if translation == "nose" and np.isnan(ref_pts[nose_idx]).any():
            raise ValueError(f"reference_frame {ref} is not valid: the nose tip {nose!r} is "
                             "missing there; pick another frame")
    max_gap = check_positive(max_gap, "max_gap", allow_zero=True)
    if reference is not None:
        ref_pos = ext
    else:
        ref_pos = ref_pts if is_concrete(pos) else pos[ref]
    # frames padded to a bucket / run in fixed chunks (_batching): NaN frames are invalid
    y, R, t, ok, res, status, far = map_frames(
        _normalize_kernel, (jnp.asarray(ref_pos), jnp.asarray(rigid_idx),
                            jnp.asarray(nose_idx, jnp.int32), jnp.asarray(tol, dt),
                            jnp.asarray(translation == "nose"), jnp.asarray(center, dt),
                            jnp.asarray(limit, dt)),
        (pos,), fill=np.nan, chunk=_CHUNK, host=True, fixed=bool(fixed_chunks),
        progress=progress)
    if isinstance(y, np.ndarray):  # concrete input: bridge gaps and finish on the host
        n_far = int(far.sum())
        base = np.asarray(ref_pos) if reference is not None else y[ref]
        if max_gap > 0:
            _bridge_gaps(y, R, t, ok, res, status, np.asarray(pos), rigid_idx, base[rigid_idx],
                         take.rate, max_gap, gate)
        motion = y - base[None]
        out = [y, motion, R, t, ok, res, status]
        for i in range(len(out)):  # one array at a time: each host copy is freed after it
            out[i] = jax.device_put(out[i])
    else:
        out = (y, y - (jnp.asarray(ref_pos) if reference is not None else y[ref])[None], R, t,
               ok, res, status)
    return NormalizedTake(*out, names=take.names, rate=take.rate,
                          reference_frame=-1 if reference is not None else ref,
                          implausible_samples=n_far)


# --------------------------------------------------------------------------------------------
# scale_factor


@jax.jit
def _scale_kernel(mocap, model, pairs):
    da = mocap[pairs[:, 0]] - mocap[pairs[:, 1]]
    db = model[pairs[:, 0]] - model[pairs[:, 1]]
    la = jnp.sqrt(jnp.sum(da * da, axis=-1))
    lb = jnp.sqrt(jnp.sum(db * db, axis=-1))
    return jnp.mean(lb / la)


def scale_factor(mocap_neutral, model_neutral, pairs=None, *, names=None):
    """Scale mapping mocap distances into databank (model) space (paper section 4.1).

    ``S = mean_p |model[a_p] - model[b_p]| / |mocap[a_p] - mocap[b_p]|``. Apply it to the
    normalized motion as ``S * motion`` (a plain multiplication; no helper needed).

    Parameters
    ----------
    mocap_neutral : (M, 3) float
        Marker positions of the neutral (reference) mocap frame.
    model_neutral : (M, 3) float
        The corresponding points on the neutral model, same order (same dtype).
    pairs : (P, 2) int array, or sequence of (str, str) with ``names``, or None
        Marker pairs whose distances are compared. ``None`` means ``mpeg4.SCALE_PAIRS``
        (needs ``names``).
    names : sequence of str, length M, optional
        Row names, to give ``pairs`` by name.

    Returns
    -------
    () float
        The scale factor, dtype of the inputs.

    Raises
    ------
    ValueError
        Bad shapes, unknown names, indices out of range, NaN in a used row, zero distance.
    """
    a = float_array(mocap_neutral, "mocap_neutral", (None, 3), what="(M, 3)")
    b = float_array(model_neutral, "model_neutral", a.shape, what=f"{tuple(a.shape)} (M, 3)")
    if a.dtype != b.dtype:
        raise ValueError(f"model_neutral must have the dtype of mocap_neutral ({a.dtype}), "
                         f"got {b.dtype}")
    M = a.shape[0]
    if names is not None:
        if isinstance(names, str):
            raise ValueError(f"names must be a sequence of marker names, got {names!r}")
        names = tuple(str(n) for n in names)
        if len(names) != M:
            raise ValueError(f"names must have one entry per row (M={M}), got {len(names)}")
    if pairs is None:
        if names is None:
            raise ValueError("pairs=None uses mpeg4.SCALE_PAIRS (marker names), so names is "
                             "required; got names=None")
        pairs = SCALE_PAIRS
    if names is not None and len(pairs) and isinstance(np.asarray(pairs, dtype=object)
                                                       .reshape(-1)[0], str):
        unknown = sorted({n for p in pairs for n in p if n not in names})
        if unknown:
            raise ValueError(f"pair names {unknown} are not in names; names are {list(names)}")
        try:
            idx = np.asarray([[names.index(p[0]), names.index(p[1])] for p in pairs], np.int32)
        except (IndexError, TypeError):
            raise ValueError(f"pairs must be (name, name) pairs, got {pairs!r}") from None
    else:
        idx = np.asarray(pairs)
        if idx.dtype.kind not in "iu":
            raise ValueError(f"pairs must be an integer (P, 2) array (or name pairs with names), "
                             f"got dtype {idx.dtype}")
    check_shape(idx, "pairs", (None, 2), what="(P, 2)")
    if idx.shape[0] == 0:
        raise ValueError("pairs must hold at least one pair, got 0")
    if idx.min() < 0 or idx.max() >= M:
        raise ValueError(f"pairs must hold indices in [0, {M}), got values in "
                         f"[{idx.min()}, {idx.max()}]")
    idx = idx.astype(np.int32)
    if is_concrete(a) and is_concrete(b):
        na, nb = np.asarray(a, np.float64), np.asarray(b, np.float64)
        used = np.unique(idx)
        for arr, nm in ((na, "mocap_neutral"), (nb, "model_neutral")):
            bad = used[np.isnan(arr[used]).any(-1)]
            if bad.size:
                raise ValueError(f"{nm} has NaN in rows {bad.tolist()} used by pairs")
            dist = np.linalg.norm(arr[idx[:, 0]] - arr[idx[:, 1]], axis=-1)
            zero = np.nonzero(dist == 0)[0]
            if zero.size:
                raise ValueError(f"{nm} has zero distance for pairs {idx[zero].tolist()}")
    return _scale_kernel(a, b, jnp.asarray(idx))
