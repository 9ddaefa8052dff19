"""Marker-driven solves on feature points, and the hybrid blend (the library's default solver).

``fit_markers`` solves one take's feature-point targets (databank space, NaN = missing) with

* ``solver="ga"``: the paper's genetic algorithm (:func:`~facemocap_jax.ga_blend`),
* ``solver="lsq"``: exact least squares (:func:`~facemocap_jax.lsq_blend`),
* ``solver="hybrid"`` (default): a regularised blend mixed with the feature-point field::

      face(t) = neutral + a * (sum_k w_k(t) delta_k + rigid(t))  +  (1 - a) * u_t(x)

  ``w`` are box-constrained blend weights with a ridge and a mirror-symmetry penalty
  (``sum over _L/_R example pairs of (w_L - w_R)^2``), ``rigid(t)`` six small rigid fields (the
  residual head motion that stabilisation leaves), ``u_t`` the thin-plate interpolant of the
  marker displacements (feature-point animation, ``fm.rbf_deform``) evaluated on the face warped
  onto the performer's neutral markers, and ``a`` the mixing weight. ``ridge``, ``symmetry`` and
  ``a`` are picked by leave-markers-out cross-validation over the take's own markers: folds of
  markers dealt round-robin from top to bottom, each predicted from the others over a subset of
  frames; ``a`` is the least-squares mixing weight of the pooled predictions, clipped to [0, 1].
  On markers that the bank reproduces exactly (synthetic or real-driven ground truth) the CV
  picks ``a = 1`` and no ridge: the plain blend.

Everything stays linear in per-frame coefficients (:func:`marker_basis`): the bank deltas, the
six rigid fields and, per marker and axis, the thin-plate cardinal function. A solve is therefore
an ordinary :class:`~facemocap_jax.Animation` (``neutral + coefficients @ basis``).

The blend and rigid weights come from :func:`~facemocap_jax.lsq_blend` on a small databank of the
feature points (the symmetry penalty enters as extra zero-target feature rows), the thin-plate
part from :func:`~facemocap_jax.rbf_fit` / :func:`~facemocap_jax.rbf_apply`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._batching import frame_policy
from ._checks import check_option, check_positive, device_array, float_array, host_blocks
from .blending import ga_blend, lsq_blend
from .features import FeaturePoints
from .rbf import rbf_apply, rbf_deform, rbf_fit
from .types import Databank, Status

__all__ = ["MarkerFit", "fit_markers", "marker_basis", "SOLVERS", "RIDGE_GRID", "SYMMETRY_GRID"]

#: Solvers of :func:`fit_markers` (and ``fm.reconstruct(solver=...)``).
SOLVERS: tuple[str, ...] = ("hybrid", "lsq", "ga")

#: Ridge factors of the hybrid's cross-validation, times the mean squared norm of the bank's
#: example deltas at the markers. They are tried from the largest down and the path stops after
#: the first one that gains less than 2% over the previous (real takes stop around 0.01-0.003;
#: on exact data the error keeps falling with the ridge and the path reaches 0, the plain
#: least-squares blend).
RIDGE_GRID: tuple[float, ...] = (0.2, 0.05, 0.01, 0.003, 0.0)

#: Mirror-symmetry factors tried by the hybrid's cross-validation (same unit as the ridge).
SYMMETRY_GRID: tuple[float, ...] = (0.0, 0.25)

_ROT = 0.1  # rad: unit of the rigid rotation fields; the translation unit is 0.1 x RMS radius


class MarkerFit(NamedTuple):
    """Result of :func:`fit_markers`; turn it into a surface with :func:`marker_basis`.

    Attributes
    ----------
    solver : str
        ``"hybrid"``, ``"lsq"`` or ``"ga"``.
    weights : (T, K) float
        Blend weights of the databank's examples (before mixing).
    rigid : (T, 6) float or None
        Hybrid: coefficients of the rigid fields (3 translations of ``rigid_scale``, 3 rotations
        of 0.1 rad about ``rigid_center``), in [-1, 1].
    displacements : (T, M, 3) float or None
        Hybrid: the marker displacements the feature-point field interpolates (missing entries
        filled with the blend's prediction).
    centers : (M, 3) float or None
        Hybrid: the markers' neutral positions (databank frame) the field interpolates at.
    feature_neutral : (M, 3) float or None
        The markers' feature points on the databank neutral (the warp from the databank face to
        the performer's geometry maps these onto ``centers``).
    used : (M,) bool
        Markers with data in some frame (the others, e.g. held out, are left out).
    rigid_center : (3,) float or None
    rigid_scale : float
        Length of the translation fields (databank units).
    mix : float
        ``a``: weight of the blend (1 = blend only, 0 = feature-point field only).
    ridge, symmetry : float
        The regularisation factors used (relative to the mean squared example delta).
    fitness : (T,) float
        RMS distance of the solved surface to the present markers (databank units).
    valid : (T,) bool
        Frame solved (at least ``min_markers`` markers present).
    status : (T,) int32
        0 ok, 1 iteration cap of the least-squares solver, 2 invalid frame.
    cv : dict
        ``{(ridge, symmetry): (mix, rms)}`` of the cross-validation (empty without one).
    """

    solver: str
    weights: jax.Array
    rigid: jax.Array | None
    displacements: jax.Array | None
    centers: jax.Array | None
    feature_neutral: jax.Array | None
    used: jax.Array
    rigid_center: jax.Array | None
    rigid_scale: float
    mix: float
    ridge: float
    symmetry: float
    fitness: jax.Array
    valid: jax.Array
    status: jax.Array
    cv: dict


# ----------------------------------------------------------------------------------------------
# building blocks (numpy bookkeeping; the solves and the thin-plate fields are jitted)


def _tiny_bank(neutral, deltas, names) -> Databank:
    """A databank whose 'mesh' is the feature points themselves (the solvers use only those)."""
    m = neutral.shape[0]
    return Databank(jnp.asarray(neutral), jnp.asarray(neutral[None] + deltas),
                    np.array([[0, min(1, m - 1), min(2, m - 1)]]), np.arange(m),
                    tuple(f"f{i}" for i in range(m)), tuple(names))


def _rigid_fields(points, center, scale):
    """(6, Q, 3): translations of length ``scale`` along x, y, z, then rotations of 0.1 rad."""
    xp = jnp if isinstance(points, jax.Array) else np
    dt = points.dtype
    eye = xp.eye(3, dtype=dt)
    trans = xp.broadcast_to(scale * eye[:, None, :], (3,) + points.shape)
    rot = xp.cross(_ROT * eye[:, None, :], (points - center[None])[None])
    return xp.concatenate([trans, rot.astype(dt)], axis=0)


def _mirror_pairs(names: Sequence[str]) -> list[tuple[int, int]]:
    """Example pairs that are mirror images by name (``x_L``/``x_R``, ``xLeft``/``xRight``)."""
    names = list(names)
    out = []
    for i, n in enumerate(names):
        for a, b in (("_L", "_R"), ("Left", "Right")):
            if n.endswith(a) and n[: -len(a)] + b in names:
                out.append((i, names.index(n[: -len(a)] + b)))
    return out


def _deal_folds(heights, k: int, groups=None) -> list[np.ndarray]:
    """Deal items into ``k`` folds round-robin from the highest to the lowest (items sharing a
    ``groups`` id go together, at their mean height)."""
    h = np.asarray(heights, np.float64)
    g = np.arange(len(h)) if groups is None else np.asarray(groups)
    ids = list(dict.fromkeys(g.tolist()))
    gh = np.array([h[g == i].mean() for i in ids])
    order = [ids[i] for i in np.argsort(-gh, kind="stable")]
    out = [[] for _ in range(k)]
    for j, gid in enumerate(order):
        out[j % k].extend(np.flatnonzero(g == gid).tolist())
    return [np.asarray(sorted(f), dtype=np.int64) for f in out]


def _performer_positions(mocap_neutral, model, scale, rotation):
    """The take's neutral markers in the databank frame: ``mean(model) + S R (x - mean(x))``
    (means over the markers present in both; NaN rows stay NaN)."""
    x = np.asarray(mocap_neutral, np.float64)
    b = np.asarray(model, np.float64)
    ok = np.isfinite(x).all(1) & np.isfinite(b).all(1)
    return b[ok].mean(0) + float(scale) * (x - x[ok].mean(0)) @ np.asarray(rotation,
                                                                            np.float64).T


@jax.jit
def _field_fit(centers, use):
    """Thin-plate cardinal fields of ``centers``: warp l moves center l by (1, 0, 0). Centers
    with ``use = False`` get a huge smoothing, which takes them out of the interpolant (their
    coefficient vanishes), so one compiled program serves every subset of the markers."""
    dt = centers.dtype
    n = centers.shape[0]
    half = jnp.max(jnp.max(centers, axis=0) - jnp.min(centers, axis=0)) / 2
    smooth = jnp.where(use, jnp.zeros((), dt), jnp.asarray(1e7, dt) * half * half)
    unit = jnp.zeros((n, 3), dt).at[:, 0].set(1.0)
    targets = centers[None] + jnp.eye(n, dtype=dt)[:, :, None] * unit[None]
    return jax.vmap(lambda tg: rbf_fit(centers, tg, smoothing=smooth))(targets)


@jax.jit
def _field_eval(warps, queries):
    """(Q, L) values of the cardinal fields at ``queries``."""
    moved = jax.vmap(lambda w: rbf_apply(w, queries))(warps)
    return (moved[..., 0] - queries[None, :, 0]).T


def _cardinals(centers, use, queries) -> np.ndarray:
    """(Q, M) thin-plate cardinal functions of the used centers at the queries (unused columns
    are zero)."""
    c = jnp.asarray(centers)
    out = np.asarray(_field_eval(_field_fit(c, jnp.asarray(use)), jnp.asarray(queries, c.dtype)))
    return np.where(np.asarray(use)[None], out, 0.0)


def _weights_fitness(pred, targets, neutral):
    """Per-frame RMS distance of predicted displacements to the present targets."""
    d = targets - neutral[None]
    ok = np.isfinite(d).all(-1)
    sq = np.where(ok, np.sum((np.nan_to_num(pred) - np.nan_to_num(d)) ** 2, -1), 0.0)
    return np.sqrt(sq.sum(1) / np.maximum(ok.sum(1), 1))


def _linear_solve(deltas, neutral, targets, use, names, *, solver, constraint, key, generations,
                  offspring_per_generation, ridge=0.0, pseudo=None):
    """GA / least squares on the tiny bank; markers not in ``use`` become zero rows (same shapes
    for every subset, the solvers' unmasked path when no other value is missing)."""
    dt = neutral.dtype
    d = np.where(use[None, :, None], deltas, 0).astype(dt)
    nb = neutral
    q = 0 if pseudo is None else pseudo.shape[1]
    m = targets.shape[1]
    tg = np.zeros((targets.shape[0], m + q, 3), dt)  # one (T, M + q, 3) array, no temporaries
    for b in host_blocks(targets.shape[0]):
        tg[b, :m] = np.where(use[None, :, None], targets[b], neutral[None])
    if pseudo is not None:
        d = np.concatenate([d, pseudo.astype(dt)], axis=1)
        nb = np.concatenate([neutral, np.zeros((q, 3), dt)])
    bank = _tiny_bank(nb, d, names)
    if solver == "ga":
        res = ga_blend(bank, tg, key=key, generations=generations,
                       offspring_per_generation=offspring_per_generation, constraint=constraint,
                       min_markers=0)
        status = np.zeros(tg.shape[0], np.int32)
    else:
        res = lsq_blend(bank, tg, constraint=constraint, ridge=np.asarray(ridge, dt),
                        min_markers=0)
        status = np.asarray(res.status, np.int32)
    return np.asarray(res.weights), status


# ----------------------------------------------------------------------------------------------
# the hybrid


class _Hybrid(NamedTuple):
    ext: np.ndarray        # (K + 12, M, 3) bank deltas, then +rigid, -rigid fields
    neutral: np.ndarray    # (M, 3)
    positions: np.ndarray  # (M, 3)
    md: float              # mean squared norm of the bank deltas at the used markers
    pairs: list
    constraint: str


def _pseudo_rows(n_examples: int, pairs, strength, dtype):
    """The symmetry penalty as zero-target feature points: (K, ceil(P/3), 3) deltas."""
    q = max(1, -(-len(pairs) // 3))
    rows = np.zeros((n_examples, q * 3))
    for p, (a, b) in enumerate(pairs):
        rows[a, p] = 1.0
        rows[b, p] = -1.0
    return (np.sqrt(strength) * rows).reshape(n_examples, q, 3).astype(dtype)


def _blend_solve(h: _Hybrid, targets, use, ridge, symmetry):
    k = h.ext.shape[0]
    pseudo = _pseudo_rows(k, h.pairs, symmetry * h.md, h.neutral.dtype)
    return _linear_solve(h.ext, h.neutral, targets, use, tuple(f"e{i}" for i in range(k)),
                         solver="lsq", constraint=h.constraint, key=None, generations=0,
                         offspring_per_generation=0, ridge=ridge * h.md, pseudo=pseudo)


def _fill(h: _Hybrid, targets, w):
    """Marker displacements, missing entries replaced by the blend's prediction."""
    pred = np.einsum("tk,kmj->tmj", w, h.ext)
    d = targets - h.neutral[None]
    return np.where(np.isfinite(d), d, pred)


def _hybrid_cv(h: _Hybrid, targets, used, folds, ridges, syms, mix):
    ok = np.isfinite(targets).all(-1)
    avail = np.flatnonzero(used)
    inner = _deal_folds(h.positions[avail, 1], min(folds, len(avail)))
    preds = []
    for f in inner:
        held = avail[f]
        use = used.copy()
        use[held] = False
        if use.sum() < 4:
            continue
        preds.append((held, use, _cardinals(h.positions, use, h.positions)[held]))
    out = {}
    for s in syms:
        last = np.inf
        for r in sorted(ridges, reverse=True):
            bs, rs, ys = [], [], []
            for held, use, card in preds:
                w, _ = _blend_solve(h, targets, use, r, s)
                d = np.where(use[None, :, None], _fill(h, targets, w), 0.0)
                sel = ok[:, held]
                bs.append(np.einsum("tk,kmj->tmj", w, h.ext[:, held])[sel])
                rs.append(np.einsum("qm,tmj->tqj", card, d)[sel])
                ys.append((targets[:, held] - h.neutral[None, held])[sel])
            b, rb, y = (np.concatenate(x).astype(np.float64).ravel() for x in (bs, rs, ys))
            if mix is None:
                dd = b - rb
                a = float(np.clip((y - rb) @ dd / max(float(dd @ dd), 1e-300), 0.0, 1.0))
            else:
                a = float(mix)
            e = float(np.sqrt(np.mean((a * b + (1 - a) * rb - y) ** 2) * 3))
            out[(float(r), float(s))] = (a, e)
            if e > 0.98 * last:  # the regularisation path has levelled off or turned
                break
            last = e
    return out


def _check_factor(value, name):
    return None if value is None else float(check_positive(value, name, allow_zero=True))


def fit_markers(features: FeaturePoints, targets, *, solver: str = "hybrid",
                constraint: str | None = None, key=None, generations: int = 70,
                offspring_per_generation: int = 1, positions=None, mix=None, ridge=None,
                symmetry=None, rigid_fields: bool = True, cv_folds: int = 4,
                cv_frames: int = 96, min_markers: int = 3) -> MarkerFit:
    """Solve feature-point targets with the paper's GA, exact least squares or the hybrid blend.

    Parameters
    ----------
    features : FeaturePoints
        The databank at the markers (:func:`~facemocap_jax.feature_points`), M markers.
    targets : (T, M, 3) float
        Marker positions in databank space (``features.neutral`` + motion); NaN = missing. A
        marker missing in every frame (e.g. held out) is left out entirely.
    solver : {"hybrid", "lsq", "ga"}
        See the module docstring.
    constraint : str, optional
        ``"lsq"``: ``"convex"`` (default), ``"box"``, ``"nonneg"`` or ``"none"``; ``"ga"``:
        ``"convex"`` (default) or ``"box"``; ``"hybrid"``: ``"box"`` (default) or ``"nonneg"``.
    key : jax PRNG key
        Required for ``solver="ga"``.
    generations, offspring_per_generation : int
        GA settings (paper: 70 and 1).
    positions : (M, 3) float, optional
        Hybrid: the markers' neutral positions in databank space (the performer's geometry,
        scaled and rotated into the databank frame); default ``features.neutral``.
    mix : float in [0, 1], optional
        Hybrid: the blend's weight ``a``; default chosen by cross-validation.
    ridge, symmetry : float >= 0, optional
        Hybrid: regularisation factors (times the mean squared example delta at the markers);
        default chosen by cross-validation over :data:`RIDGE_GRID` (a path from the largest
        down) x :data:`SYMMETRY_GRID`.
    rigid_fields : bool
        Hybrid: add the six rigid fields to the bank.
    cv_folds : int
        Hybrid: marker folds of the cross-validation.
    cv_frames : int
        Hybrid: at most this many frames (evenly spaced valid ones) enter the cross-validation.
    min_markers : int
        Frames with fewer present markers are invalid (zero coefficients).

    Returns
    -------
    MarkerFit
    """
    if not isinstance(features, FeaturePoints):
        raise ValueError(f"features must be a facemocap_jax.FeaturePoints, got "
                         f"{type(features).__name__}")
    check_option(solver, "solver", SOLVERS)
    neutral = np.asarray(features.neutral)
    dt = neutral.dtype
    deltas = np.asarray(features.deltas, dt)
    m, k = neutral.shape[0], deltas.shape[0]
    t = np.asarray(float_array(targets, "targets", (None, m, 3), what=f"(T, {m}, 3)"), dt)
    min_markers = check_positive(min_markers, "min_markers", integer=True, allow_zero=True)
    present = np.isfinite(t).all(-1)
    valid = present.sum(1) >= max(min_markers, 1)
    used = present.any(0)
    opts = dict(key=key, generations=generations, offspring_per_generation=offspring_per_generation)
    if solver in ("lsq", "ga"):
        for name, val in (("mix", mix), ("ridge", ridge), ("symmetry", symmetry),
                          ("positions", positions)):
            if val is not None:
                raise ValueError(f"{name} is an option of solver='hybrid', got {name}={val!r} "
                                 f"with solver={solver!r}")
        if solver == "ga":
            if key is None:
                raise ValueError("key must be a jax PRNG key when solver='ga', got None")
            c = "convex" if constraint is None else check_option(constraint, "constraint",
                                                                 ("convex", "box"))
        else:
            c = "convex" if constraint is None else check_option(
                constraint, "constraint", ("none", "convex", "box", "nonneg"))
        w, status = _linear_solve(deltas, neutral, t, used, features.example_names, solver=solver,
                                  constraint=c, **opts)
        w = np.where(valid[:, None], w, 0).astype(dt)
        fit = _weights_fitness(np.einsum("tk,kmj->tmj", w, deltas), t, neutral)
        return MarkerFit(solver, device_array(w), None, None, None, None, device_array(used), None,
                         0.0, 1.0, 0.0, 0.0, device_array(np.where(valid, fit, np.nan), dt),
                         device_array(valid),
                         device_array(np.where(valid, status, int(Status.too_few_markers)),
                                     jnp.int32),
                         {})

    c = "box" if constraint is None else check_option(constraint, "constraint", ("box", "nonneg"))
    mix = _check_factor(mix, "mix")
    if mix is not None and mix > 1:
        raise ValueError(f"mix must be in [0, 1], got {mix}")
    ridge, symmetry = _check_factor(ridge, "ridge"), _check_factor(symmetry, "symmetry")
    cv_folds = check_positive(cv_folds, "cv_folds", integer=True)
    cv_frames = check_positive(cv_frames, "cv_frames", integer=True)
    if not isinstance(rigid_fields, (bool, np.bool_)):
        raise ValueError(f"rigid_fields must be a bool, got {rigid_fields!r}")
    pos = neutral if positions is None else np.asarray(
        float_array(positions, "positions", (m, 3), what=f"({m}, 3)"), dt)
    if not np.isfinite(pos[used]).all():
        raise ValueError("positions must be finite for every marker that has data")
    if used.sum() < 4:
        raise ValueError(f"solver='hybrid' needs at least 4 markers with data (thin-plate "
                         f"field), got {int(used.sum())}")
    pos = np.where(np.isfinite(pos), pos, neutral)
    center = neutral[used].mean(0)
    scale = np.asarray(0.1 * np.sqrt(np.mean(np.sum((neutral[used] - center) ** 2, -1))), dt)
    ext = deltas
    if rigid_fields:
        rf = _rigid_fields(neutral, center, scale)
        ext = np.concatenate([deltas, rf, -rf])
    md = float(np.mean(np.sum(deltas[:, used].astype(np.float64) ** 2, axis=(1, 2))))
    h = _Hybrid(ext, neutral, pos, max(md, 1e-30), _mirror_pairs(features.example_names), c)
    cv = {}
    if ridge is None or symmetry is None or mix is None:
        good = np.flatnonzero(valid)
        frames = good[np.unique(np.linspace(0, len(good) - 1, min(cv_frames, len(good)))
                                .round().astype(int))] if len(good) else np.arange(1)
        # at most cv_frames frames: one bucket (no full 1024-frame chunks from reconstruct's
        # fixed policy, which made every cross-validation solve 10x the work)
        with frame_policy(fixed=False):
            cv = _hybrid_cv(h, t[frames], used, cv_folds,
                            RIDGE_GRID if ridge is None else (ridge,),
                            (SYMMETRY_GRID if h.pairs else (0.0,)) if symmetry is None
                            else (symmetry,), mix)
        (ridge, symmetry), (mix, _) = min(cv.items(), key=lambda kv: kv[1][1])
        if mix > 0.99:  # the blend alone explains the markers: no field in the result
            mix = 1.0
    wx, status = _blend_solve(h, t, used, ridge, symmetry)
    wx = np.where(valid[:, None], wx, 0).astype(dt)
    # per block of frames (the (T, M, 3) temporaries of one block only)
    d = np.empty(t.shape, dt)
    fit = np.empty(t.shape[0], dt)
    for b in host_blocks(t.shape[0]):
        d[b] = np.where(used[None, :, None] & valid[b, None, None], _fill(h, t[b], wx[b]), 0)
        # the field interpolates d exactly: at a marker the surface is mix * blend + (1 - mix) d
        fit[b] = mix * _weights_fitness(np.einsum("tk,kmj->tmj", wx[b], ext), t[b], neutral)
    rigid = (wx[:, k:k + 6] - wx[:, k + 6:]) if rigid_fields else None
    return MarkerFit("hybrid", device_array(wx[:, :k]),
                     None if rigid is None else device_array(rigid), device_array(d),
                     device_array(pos), device_array(neutral), device_array(used),
                     device_array(center), float(scale), float(mix), float(ridge), float(symmetry),
                     device_array(np.where(valid, fit, np.nan), dt), device_array(valid),
                     device_array(np.where(valid, status, int(Status.too_few_markers)),
                                 jnp.int32), cv)


def marker_basis(fit: MarkerFit, deltas, neutral, positions=None):
    """A fit as a linear basis at query points: ``neutral + coefficients @ basis``.

    Parameters
    ----------
    fit : MarkerFit
        From :func:`fit_markers`.
    deltas : (K, Q, 3) float
        The databank's example deltas at the query points (all vertices for a dense face, or
        feature points).
    neutral : (Q, 3) float
        The databank neutral at the query points.
    positions : (Q, 3) float, optional
        Hybrid: the query points in the performer's geometry (the frame of ``fit.centers``);
        default: ``neutral`` warped by the thin-plate map from the used ``fit.feature_neutral``
        onto ``fit.centers`` (the databank face carried onto the performer's neutral markers).

    Returns
    -------
    basis : (J, Q, 3) float
        The example deltas, then (hybrid) the six rigid fields, then (hybrid with ``mix < 1``)
        per used marker and axis the thin-plate cardinal field.
    coefficients : (T, J) float
        ``mix * weights``, ``mix * rigid``, ``(1 - mix) * displacements`` (per marker, x y z);
        the plain weights for ``"lsq"`` / ``"ga"``.
    names : tuple of str, length J
        ``K`` empty example slots (for the caller's example names), ``rigid_tx`` ...
        ``rigid_rz``, ``field_<marker index>_<x|y|z>``.
    """
    basis, names = _basis(fit, deltas, neutral, positions)
    return basis, device_array(_coefficients(fit, basis.dtype)), names


def _coefficients(fit: MarkerFit, dt) -> np.ndarray:
    """The (T, J) coefficients of :func:`marker_basis` as one writable host array (numpy, so
    no program depends on the take length; written in place, no per-part temporaries)."""
    w = np.asarray(fit.weights)
    if fit.solver != "hybrid":
        return np.array(w, dt)
    t, k = w.shape
    ids = np.flatnonzero(np.asarray(fit.used)) if fit.mix < 1 else np.zeros(0, np.int64)
    j = k + (6 if fit.rigid is not None else 0) + 3 * len(ids)
    a = np.asarray(fit.mix, dt)
    out = np.empty((t, j), dt)
    np.multiply(a, w, out=out[:, :k], casting="unsafe")
    c = k
    if fit.rigid is not None:
        np.multiply(a, np.asarray(fit.rigid), out=out[:, c:c + 6], casting="unsafe")
        c += 6
    if len(ids):
        disp = np.asarray(fit.displacements)
        for i, m in enumerate(ids):
            np.multiply(1 - a, disp[:, m], out=out[:, c + 3 * i: c + 3 * i + 3],
                        casting="unsafe")
    return out


def _basis(fit: MarkerFit, deltas, neutral, positions=None):
    """``(basis (J, Q, 3), names)`` of :func:`marker_basis` (no coefficients)."""
    if not isinstance(fit, MarkerFit):
        raise ValueError(f"fit must be a facemocap_jax.MarkerFit, got {type(fit).__name__}")
    k = fit.weights.shape[1]
    nq = float_array(neutral, "neutral", (None, 3), what="(Q, 3)")
    dq = float_array(deltas, "deltas", (k, nq.shape[0], 3), what=f"({k}, {nq.shape[0]}, 3)")
    dt = nq.dtype
    dq = dq.astype(dt)
    if fit.solver != "hybrid":
        return dq, ("",) * k
    basis, names = [dq], [""] * k
    if fit.rigid is not None:
        basis.append(_rigid_fields(nq, fit.rigid_center.astype(dt),
                                   jnp.asarray(fit.rigid_scale, dt)))
        names += ["rigid_tx", "rigid_ty", "rigid_tz", "rigid_rx", "rigid_ry", "rigid_rz"]
    if fit.mix < 1:
        use = np.asarray(fit.used)
        ids = np.flatnonzero(use)
        if positions is None:
            src = np.asarray(fit.feature_neutral)[ids]
            dst = np.asarray(fit.centers)[ids]
            pq = nq if np.allclose(src, dst, atol=1e-6 * (1 + np.abs(src).max())) else \
                rbf_deform(nq, jnp.asarray(src, dt), jnp.asarray(dst, dt))
        else:
            pq = float_array(positions, "positions", tuple(nq.shape),
                             what=f"{tuple(nq.shape)}").astype(dt)
        card = _cardinals(np.asarray(fit.centers, dt), use, pq)[:, ids]  # (Q, L)
        l = len(ids)
        eye = np.eye(3, dtype=dt)
        basis.append(jnp.asarray((card.T[:, None, :, None] * eye[None, :, None, :])
                                 .reshape(3 * l, -1, 3).astype(dt)))
        names += [f"field_{i}_{ax}" for i in ids for ax in "xyz"]
    return jnp.concatenate(basis), tuple(names)
