"""``Hybrid``: the regularised blend plus a corrective feature-point layer (the default solver).

Per frame, the surface is::

    face(t) = neutral + sum_k w_k(t) delta_k                  the databank shapes (unscaled)
                      + (1 - a) u_t(x)                        corrective: the residual field
                      + (1 - a) sum_k w_k(t) s_k(x)           corrective: shape smoothing
    markers(t) ~ pose(t)(face(t))                             the head pose's correction

``w`` are box-constrained blend weights with a ridge and a mirror-symmetry penalty (``sum over
_L/_R example pairs of (w_L - w_R)^2``), fitted together with the coefficients of six rigid
fields: the residual head motion that stabilisation leaves (the forehead and nose-bridge markers
slide with the brows). That motion is not the face's: :meth:`Hybrid.solve` returns it as the
:class:`~facemocap_jax.Solution`'s ``pose`` (the pipeline adds it to the head's rotation and
takes it out of the markers), and the face is left without it. ``u_t`` is the thin-plate
interpolant (``fm.rbf_deform``'s kernel) of the markers' residuals (what the blend leaves
unexplained at each marker) and ``s_k`` = the thin-plate interpolant of shape ``k``'s delta at
the markers minus the shape's delta, both evaluated on the face warped onto the performer's
neutral markers. Summed, this is ``a * (blend + rigid) + (1 - a) * field(captured
displacements)`` with the rigid part moved into the pose: the blend mixed with the
feature-point animation of the captured markers, with weight ``a`` (``mix``); at a marker the
posed surface is ``a * blend + (1 - a) * captured``. Written this way the shapes keep their own
weights (an animator's ``jawOpen`` is the jaw's opening) and everything the mix adds is a
separate corrective layer (``corrective:field_<marker>_<axis>``, ``corrective:smooth_<shape>``).

``ridge``, ``symmetry`` and ``a`` are picked in :meth:`Hybrid.fit` by leave-markers-out
cross-validation over the calibration take's own markers: folds of markers dealt round-robin
from top to bottom, each predicted from the others over a subset of frames; ``a`` is the
least-squares weight of the pooled predictions, clipped to [0, 1]. On markers that the bank
reproduces exactly (synthetic or real-driven ground truth) the CV picks ``a = 1`` and no ridge:
the plain blend, with no corrective layer (the rigid fields go to the pose).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._memory import finite_points, host_blocks
from .._status import Status
from .._validate import check_option, check_positive
from ..blending import lsq_blend
from ..features import FeaturePoints
from ..rbf import _solve as _rbf_solve
from ..rbf import _solve_cond as _rbf_solve_cond
from ..rbf import check_conditioning, rbf_apply, rbf_deform
from ._base import Solution, Solver, feature_bank, masked_targets, pose_remove
from ._posefit import ROT as _ROT  # the rigid rotation fields' unit
from ._posefit import refine_pose, rigid_pose

__all__ = ["Hybrid", "HybridState", "RIDGE_GRID", "SYMMETRY_GRID", "deal_folds"]

#: Ridge factors of the cross-validation, times the mean squared norm of the bank's example
#: deltas at the markers. Tried from the largest down; the path stops after the first one that
#: gains less than 2% over the previous (on exact data it reaches 0, the plain blend).
RIDGE_GRID: tuple[float, ...] = (0.2, 0.05, 0.01, 0.003, 0.0)

#: Mirror-symmetry factors tried by the cross-validation (same unit as the ridge).
SYMMETRY_GRID: tuple[float, ...] = (0.0, 0.25)

#: Frames per chunk of the blend solves, in the cross-validation (its 96 frames padded to one
#: chunk) and in the solve of a take: one compiled program for both (issue 22).
_CHUNK = 128

#: Rounds of ``pose="lm"`` at most: Levenberg-Marquardt over the pose and the weights (a weight
#: clipped at its bound holds still), then the exact bounded weights for that pose (the next
#: round starts from their active set); the rounds stop once a round leaves the pose where it
#: was (to 100 eps).
POSE_ROUNDS = 3



class HybridState(NamedTuple):
    """What :meth:`Hybrid.fit` keeps (saved with a :class:`~facemocap_jax.Calibration`).

    Attributes
    ----------
    used : (M,) bool
        Markers with data in the calibration take (the others are left out of every solve).
    positions : (M, 3) float
        The markers' neutral positions in the performer's geometry (databank frame): where the
        feature-point field interpolates.
    rigid_center : (3,) float
    rigid_scale : float
        Centre of the rotation fields and length of the translation fields (databank units).
    mix : float
        ``a``: 1 = blend only (no corrective field), 0 = the surface is the markers'
        thin-plate interpolant.
    ridge, symmetry : float
        Regularisation factors used (relative to ``md``).
    md : float
        Mean squared norm of the bank's example deltas at the used markers.
    cv : tuple of (ridge, symmetry, mix, rms) tuples
        The cross-validation's path (empty when every setting was given).
    """

    used: np.ndarray
    positions: np.ndarray
    rigid_center: np.ndarray
    rigid_scale: float
    mix: float
    ridge: float
    symmetry: float
    md: float
    cv: tuple = ()


# ----------------------------------------------------------------------------------------------
# building blocks (numpy bookkeeping; the solves and the thin-plate fields are jitted)


def rigid_fields(points: np.ndarray, center, scale) -> np.ndarray:
    """(6, Q, 3): translations of length ``scale`` along x, y, z, then rotations of 0.1 rad
    about ``center`` (numpy, the points' dtype)."""
    dt = points.dtype
    eye = np.eye(3, dtype=dt)
    trans = np.broadcast_to(scale * eye[:, None, :], (3,) + points.shape)
    rot = np.cross(_ROT * eye[:, None, :], (points - center[None])[None])
    return np.concatenate([trans.astype(dt), rot.astype(dt)], axis=0)


def residual(targets, wx, neutral, ext, use, xp=np):
    """(T, M, 3) what the blend ``wx`` (T, K [+ 12]) of the extended bank ``ext`` leaves
    unexplained at each marker (0 where missing or not in ``use``; ``xp``: numpy, or
    jax.numpy inside a trace)."""
    r = targets - neutral[None] - xp.einsum("tk,kmj->tmj", wx, ext)
    return xp.where(use[None, :, None] & xp.isfinite(r), r, xp.zeros((), r.dtype))


def layer(targets, wx, neutral, ext, use, ids, one_minus_mix, k, xp=np):
    """(T, 3 L + K) the corrective layer's coefficients of :meth:`Hybrid.solve`: ``(1 - a)``
    times the residual at the L used markers ``ids``, then ``(1 - a)`` times the K weights (the
    smoothing fields); the live solver's per-frame program computes the same."""
    r = residual(targets, wx, neutral, ext, use, xp)[:, ids]
    return xp.concatenate([one_minus_mix * r.reshape(r.shape[0], -1),
                           one_minus_mix * wx[:, :k]], axis=1)


def mirror_pairs(names: Sequence[str]) -> list[tuple[int, int]]:
    """Example pairs that are mirror images by name (``x_L``/``x_R``, ``xLeft``/``xRight``)."""
    names = list(names)
    out = []
    for i, n in enumerate(names):
        for a, b in (("_L", "_R"), ("Left", "Right")):
            if n.endswith(a) and n[: -len(a)] + b in names:
                out.append((i, names.index(n[: -len(a)] + b)))
    return out


def deal_folds(heights, k: int, groups=None) -> list[np.ndarray]:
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


@jax.jit
def _field_fit(centers, use):
    """Thin-plate cardinal fields of ``centers``: warp l moves center l by (1, 0, 0). Centers
    with ``use = False`` get a huge smoothing, which takes them out of the interpolant (their
    coefficient vanishes), so one compiled program serves every subset of the markers. Returns
    the batched warps and the condition estimate of their one system
    (:func:`facemocap_jax.rbf._solve_cond`: it does not depend on the targets)."""
    dt = centers.dtype
    n = centers.shape[0]
    half = jnp.max(jnp.max(centers, axis=0) - jnp.min(centers, axis=0)) / 2
    smooth = jnp.where(use, jnp.zeros((), dt), jnp.asarray(1e7, dt) * half * half)
    unit = jnp.zeros((n, 3), dt).at[:, 0].set(1.0)
    targets = centers[None] + jnp.eye(n, dtype=dt)[:, :, None] * unit[None]
    # unchecked: never singular (huge smoothing off the used markers), and a program without
    # the check's host callback can go into the persistent compilation cache
    one = jnp.ones((), dt)
    warps = jax.vmap(lambda tg: _rbf_solve(centers, tg, smooth, one, "thin_plate_spline"))(
        targets)
    return warps, _rbf_solve_cond(centers, centers, smooth, one, "thin_plate_spline")[1]


@jax.jit
def _field_eval(warps, queries):
    """(Q, L) values of the cardinal fields at ``queries``."""
    moved = jax.vmap(lambda w: rbf_apply(w, queries))(warps)
    return (moved[..., 0] - queries[None, :, 0]).T


def cardinals(centers, use, queries) -> np.ndarray:
    """(Q, M) thin-plate cardinal functions of the used centers at the queries (unused columns
    are zero)."""
    c = jnp.asarray(centers)
    warps, cond = _field_fit(c, jnp.asarray(use))
    check_conditioning(cond, np.asarray(c), what="feature points", use=use)
    out = np.asarray(_field_eval(warps, jnp.asarray(queries, c.dtype)))
    return np.where(np.asarray(use)[None], out, 0.0)


def _pseudo_rows(n_examples: int, pairs, strength, dtype):
    """The symmetry penalty as zero-target feature points: (K, ceil(P/3), 3) deltas."""
    q = max(1, -(-len(pairs) // 3))
    rows = np.zeros((n_examples, q * 3))
    for p, (a, b) in enumerate(pairs):
        rows[a, p] = 1.0
        rows[b, p] = -1.0
    return (np.sqrt(strength) * rows).reshape(n_examples, q, 3).astype(dtype)


class _Problem(NamedTuple):
    ext: np.ndarray        # (K + 12, M, 3) bank deltas, then +rigid, -rigid fields
    neutral: np.ndarray    # (M, 3)
    md: float
    pairs: list
    constraint: str


# ----------------------------------------------------------------------------------------------
# the solver


class Hybrid(Solver):
    """The regularised blend with a corrective feature-point field (module docstring).

    Parameters
    ----------
    constraint : {"box", "nonneg"}
        Blend-weight constraint (delta banks: each weight in [0, 1]).
    mix : float in [0, 1], optional
        The blend's weight ``a`` at the markers; default chosen by cross-validation.
    ridge, symmetry : float >= 0, optional
        Regularisation factors (times the mean squared example delta at the markers); default
        chosen by cross-validation over :data:`RIDGE_GRID` (a path from the largest down) x
        :data:`SYMMETRY_GRID`.
    rigid_fields : bool
        Fit the six rigid fields with the blend (the solution's ``pose``: the head pose's
        correction, not part of the face).
    pose : {"fields", "lm"}
        How the pose is fitted: ``"fields"``, the linear solve's rigid fields (linearised
        rotations about ``rigid_center``), taken as the rigid motion they linearise;
        ``"lm"``, then each frame's exact rigid motion refined jointly with the weights by
        Levenberg-Marquardt on the same objective (ridge and symmetry rows included), and the
        weights solved exactly (bounded) for the refined pose (``solvers/_posefit.py``). Needs
        ``rigid_fields=True``. The cross-validation of :meth:`fit` uses the fields either way.
    cv_folds : int
        Marker folds of the cross-validation.
    cv_frames : int
        At most this many frames (evenly spaced valid ones) enter the cross-validation.
    """

    name = "hybrid"
    state_type = HybridState
    constraint: str = "box"
    mix: float | None = None
    ridge: float | None = None
    symmetry: float | None = None
    rigid_fields: bool = True
    pose: str = "fields"
    cv_folds: int = 4
    cv_frames: int = 96

    def __check_init__(self):
        check_option(self.constraint, "constraint", ("box", "nonneg"))
        for name in ("mix", "ridge", "symmetry"):
            v = getattr(self, name)
            if v is not None:
                check_positive(v, name, allow_zero=True)
        if self.mix is not None and float(self.mix) > 1:
            raise ValueError(f"mix must be in [0, 1], got {self.mix}")
        if not isinstance(self.rigid_fields, (bool, np.bool_)):
            raise ValueError(f"rigid_fields must be a bool, got {self.rigid_fields!r}")
        check_option(self.pose, "pose", ("fields", "lm"))
        if self.pose == "lm" and not self.rigid_fields:
            raise ValueError("pose='lm' refines the rigid fields' pose: it needs "
                             "rigid_fields=True, got rigid_fields=False")
        check_positive(self.cv_folds, "cv_folds", integer=True)
        check_positive(self.cv_frames, "cv_frames", integer=True)

    # -- pieces ---------------------------------------------------------------------------

    def _problem(self, state: HybridState, features: FeaturePoints) -> _Problem:
        neutral = np.asarray(features.neutral)
        deltas = np.asarray(features.deltas, neutral.dtype)
        ext = deltas
        if self.rigid_fields:
            rf = rigid_fields(neutral, np.asarray(state.rigid_center, neutral.dtype),
                              np.asarray(state.rigid_scale, neutral.dtype))
            ext = np.concatenate([deltas, rf, -rf])
        return _Problem(ext, neutral, state.md, mirror_pairs(features.example_names),
                        self.constraint)

    @staticmethod
    def _blend_bank(p: _Problem, use, symmetry):
        """``(bank, rows)``: the extended bank that :meth:`_blend` solves (markers outside
        ``use`` zeroed, then ``rows`` zero-target rows of the symmetry penalty); the live
        solver's per-frame program solves the same bank."""
        dt = p.neutral.dtype
        pseudo = _pseudo_rows(p.ext.shape[0], p.pairs, symmetry * p.md, dt)
        d = np.concatenate([np.where(use[None, :, None], p.ext, 0).astype(dt), pseudo], axis=1)
        nb = np.concatenate([p.neutral, np.zeros((pseudo.shape[1], 3), dt)])
        return feature_bank(nb, d), pseudo.shape[1]

    @staticmethod
    def _blend(p: _Problem, targets, use, ridge, symmetry, *, fixed, mesh=None, progress=None):
        """(T, K [+ 12]) weights of the extended bank (markers outside ``use`` left out)."""
        dt = p.neutral.dtype
        bank, rows = Hybrid._blend_bank(p, use, symmetry)
        res = lsq_blend(bank, masked_targets(targets, p.neutral, use, rows),
                        constraint=p.constraint, ridge=np.asarray(ridge * p.md, dt),
                        min_markers=0, fixed_chunks=fixed,
                        devices=mesh, progress=progress)
        return np.asarray(res.weights), np.asarray(res.status, np.int32)

    # -- the protocol ---------------------------------------------------------------------

    def fit(self, features: FeaturePoints, targets, positions) -> HybridState:
        neutral = np.asarray(features.neutral)
        dt = neutral.dtype
        deltas = np.asarray(features.deltas, dt)
        t = np.asarray(targets, dt)
        present = finite_points(t)
        used = present.any(0)
        if used.sum() < 4:
            raise ValueError(f"the Hybrid solver needs at least 4 markers with data (thin-plate "
                             f"field), got {int(used.sum())}")
        pos = neutral if positions is None else np.asarray(positions, dt)
        if not np.isfinite(pos[used]).all():
            raise ValueError("positions must be finite for every marker that has data")
        pos = np.where(np.isfinite(pos), pos, neutral)
        center = neutral[used].mean(0)
        scale = float(0.1 * np.sqrt(np.mean(np.sum((neutral[used] - center) ** 2, -1))))
        md = float(np.mean(np.sum(deltas[:, used].astype(np.float64) ** 2, axis=(1, 2))))
        state = HybridState(used, pos, center, scale, 1.0 if self.mix is None else float(self.mix),
                            0.0 if self.ridge is None else float(self.ridge),
                            0.0 if self.symmetry is None else float(self.symmetry),
                            max(md, 1e-30))
        if self.ridge is not None and self.symmetry is not None and self.mix is not None:
            return state
        p = self._problem(state, features)
        good = np.flatnonzero(present.sum(1) >= 3)
        frames = good[np.unique(np.linspace(0, len(good) - 1, min(self.cv_frames, len(good)))
                                .round().astype(int))] if len(good) else np.arange(1)
        ridges = RIDGE_GRID if self.ridge is None else (float(self.ridge),)
        syms = (SYMMETRY_GRID if p.pairs else (0.0,)) if self.symmetry is None \
            else (float(self.symmetry),)
        cv = self._cross_validate(p, t[frames], used, pos, ridges, syms)
        ridge, sym, mix, _ = min(cv, key=lambda row: row[3])
        if mix > 0.99:  # the blend alone explains the markers: no field in the result
            mix = 1.0
        return state._replace(mix=mix, ridge=ridge, symmetry=sym, cv=tuple(cv))

    def _cross_validate(self, p: _Problem, targets, used, positions, ridges, syms):
        ok = np.isfinite(targets).all(-1)
        avail = np.flatnonzero(used)
        folds = []
        for f in deal_folds(positions[avail, 1], min(self.cv_folds, len(avail))):
            held = avail[f]
            use = used.copy()
            use[held] = False
            if use.sum() >= 4:
                folds.append((held, use, cardinals(positions, use, positions)[held]))
        rows = []
        for s in syms:
            last = np.inf
            for r in sorted(ridges, reverse=True):
                bs, rs, ss, ys = [], [], [], []
                for held, use, card in folds:
                    wx, _ = self._blend(p, targets, use, r, s, fixed=_CHUNK)
                    sel = ok[:, held]
                    pred = np.einsum("tk,kmj->tmj", wx, p.ext)
                    bs.append(pred[:, held][sel])
                    left = residual(targets, wx, p.neutral, p.ext, use).astype(p.neutral.dtype)
                    rs.append(np.einsum("qm,tmj->tqj", card, left)[sel])
                    seen = np.where(use[None, :, None], pred, 0.0)  # the blend's interpolant
                    ss.append(np.einsum("qm,tmj->tqj", card, seen)[sel] - pred[:, held][sel])
                    ys.append((targets[:, held] - p.neutral[None, held])[sel])
                b, rb, sb, y = (np.concatenate(x).astype(np.float64).ravel()
                                for x in (bs, rs, ss, ys))
                f = rb + sb  # the field of the captured displacements minus the blend there
                if self.mix is None:  # least-squares weight of the field: y ~ b + (1 - a) f
                    c = float(np.clip((y - b) @ f / max(float(f @ f), 1e-300), 0.0, 1.0))
                else:
                    c = 1.0 - float(self.mix)
                e = float(np.sqrt(np.mean((b + c * f - y) ** 2) * 3))
                rows.append((float(r), float(s), 1.0 - c, e))
                if e > 0.98 * last:  # the regularisation path has levelled off or turned
                    break
                last = e
        return rows

    def solve(self, state: HybridState, features: FeaturePoints, targets, *, mesh=None,
              progress=None) -> Solution:
        p = self._problem(state, features)
        t = np.asarray(targets, p.neutral.dtype)
        used = np.asarray(state.used)
        k = np.asarray(features.deltas).shape[0]
        wx, status = self._blend(p, t, used, state.ridge, state.symmetry, fixed=_CHUNK, mesh=mesh,
                                 progress=progress)
        ids = np.flatnonzero(used) if state.mix < 1 else np.zeros(0, np.int64)
        # one (T, K + E) array: the weights and the corrective coefficients are views of it
        n_layer = 3 * len(ids) + k if len(ids) else 0  # field per marker and axis, smoothing
        coef = np.empty((t.shape[0], k + n_layer), p.neutral.dtype)
        coef[:, :k] = wx[:, :k]
        pose = None
        back = t  # the targets in the face's pose (the pose taken out): what the layer reads
        if self.rigid_fields:  # the rigid fields' coefficients are the head pose's correction
            c = np.asarray(wx[:, k:k + 6] - wx[:, k + 6:], np.float64)
            del wx
            for _ in range(POSE_ROUNDS if self.pose == "lm" else 0):
                last = c
                c, back, status = self._refine(p, state, t, c, coef[:, :k], status, mesh)
                if np.abs(c - last).max(initial=0) <= 100 * np.finfo(t.dtype).eps * (
                        1 + np.abs(last).max(initial=0)):
                    break  # the pose no longer moves: the weights are the last round's
            pose = self._pose(state, c, p.neutral.dtype)
            if self.pose == "fields":
                back = self._back(pose, t)
        else:
            del wx
        if len(ids):
            for b in host_blocks(t.shape[0]):  # the (T, M, 3) residuals of a block at a time
                coef[b, k:] = layer(back[b], coef[b, :k], p.neutral, p.ext[:k], used, ids,
                                    1 - state.mix, k)
        valid = np.ones(t.shape[0], bool)
        return Solution(coef[:, :k], coef[:, k:], valid, status, pose)

    @staticmethod
    def _pose(state: HybridState, c, dtype):
        return rigid_pose(c, np.asarray(state.rigid_center, np.float64),
                          float(state.rigid_scale)).astype(dtype)

    @staticmethod
    def _back(pose, targets):
        back = np.empty_like(targets)
        for b in host_blocks(targets.shape[0]):
            back[b] = pose_remove(pose[b], targets[b])
        return back

    def _refine(self, p: _Problem, state: HybridState, targets, c, w, status, mesh):
        """One round of ``pose="lm"`` on the frames the linear solve solved (``status`` ok;
        the others keep theirs): the rigid fields' coefficients ``c`` (T, 6) refined jointly
        with the weights ``w`` (T, K) (the exact motion, ``solvers/_posefit.py``), then the
        weights solved exactly for that pose (written into ``w``). Returns ``(c, the targets
        with the pose taken out, status)``."""
        k = w.shape[1]
        dt = p.neutral.dtype
        used = np.asarray(state.used)
        y, _ = refine_pose(targets, np.concatenate([c, w], axis=1).astype(dt),
                           neutral=p.neutral, deltas=p.ext[:k], used=used,
                           center=np.asarray(state.rigid_center, dt), scale=state.rigid_scale,
                           rot=_ROT, ridge=state.ridge * p.md,
                           sym_rows=_pseudo_rows(k, p.pairs, state.symmetry * p.md, dt),
                           constraint=p.constraint, chunk=_CHUNK, mesh=mesh)
        ok = status == int(Status.ok)
        c = np.where(ok[:, None], y[:, :6].astype(np.float64), c)
        back = self._back(self._pose(state, c, dt), targets)
        # the weights exactly optimal (bounded) for the refined pose
        wb, st = self._blend(p._replace(ext=p.ext[:k]), back, used, state.ridge,
                             state.symmetry, fixed=_CHUNK, mesh=mesh)
        w[...] = np.where(ok[:, None], wb, w)
        return c, back, np.where(ok, st, status).astype(np.int32)

    def corrective(self, state: HybridState, features: FeaturePoints, points, deltas):
        """Per used marker and axis the thin-plate cardinal field, then per shape its
        smoothing field (the thin-plate interpolant of the
        shape's delta at the markers minus the shape's delta), at ``points`` (the databank
        neutral at the query points; ``deltas`` the shapes' deltas there), carried onto the
        performer's geometry by the thin-plate warp of the markers' feature points onto
        ``positions``."""
        nq = np.asarray(points)
        dt = nq.dtype
        basis, names = [], []
        if state.mix < 1:
            use = np.asarray(state.used)
            ids = np.flatnonzero(use)
            src = np.asarray(features.neutral, dt)[ids]
            dst = np.asarray(state.positions, dt)[ids]
            pq = nq if np.allclose(src, dst, atol=1e-6 * (1 + np.abs(src).max())) else \
                np.asarray(rbf_deform(jnp.asarray(nq), jnp.asarray(src), jnp.asarray(dst)))
            card = cardinals(np.asarray(state.positions, dt), use, pq)[:, ids]  # (Q, L)
            eye = np.eye(3, dtype=dt)
            basis.append((card.T[:, None, :, None] * eye[None, :, None, :])
                         .reshape(3 * len(ids), -1, 3).astype(dt))
            names += [f"corrective:field_{features.names[i]}_{ax}" for i in ids for ax in "xyz"]
            fd = np.asarray(features.deltas, dt)[:, ids]  # (K, L, 3)
            basis.append((np.einsum("ql,klj->kqj", card, fd) - np.asarray(deltas, dt)).astype(dt))
            names += [f"corrective:smooth_{n}" for n in features.example_names]
        if not basis:
            return np.zeros((0,) + nq.shape, dt), ()
        return np.concatenate(basis), tuple(names)
