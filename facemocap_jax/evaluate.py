"""Leave-markers-out evaluation of reconstruction methods on a real take.

Where a face is right far from the markers, users cannot check; held-out markers are the closest
real measure there is. :func:`evaluate`:

1. normalizes the take once, like :func:`~facemocap_jax.reconstruct` (rigid markers, reference
   frame, scale ``S`` of eq. 1, rotation onto the databank), keeping every ``step``-th frame
   (the reference frame among them);
2. deals the non-rigid markers into ``folds`` folds round-robin after sorting them from top to
   bottom, so every fold spans the face (``grouping="mirror"`` keeps mirror pairs together: a
   held-out marker's mirror partner is then never a training marker);
3. solves every method from the training markers only (held-out markers are missing in every
   frame, for the solver, the scale, everything) and reads the held-out markers' displacements
   off the reconstructed surface, at their feature points;
4. reports the error against the captured displacement in the performer's units (databank
   units / ``S``) and mm: RMS, median, p95 per method, per marker and per fold.

"zero" (no motion) and "rbf" (the feature-point animation of the paper's comparison: the
thin-plate interpolant of the training markers' displacements, ``fm.rbf_deform`` per frame, read
off the face at the held-out markers' feature points, the face being the databank neutral warped
onto the training markers like every method's surface) are always in the table; "rbf (marker
positions)" reads the same interpolant at the held-out markers' own captured neutral positions,
information a surface point without a marker does not have (an optimistic baseline).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import mpeg4
from ._files import _atomic_target, _write_path
from ._validate import check_instance, check_known, check_option, check_positive
from .features import MarkerMap, feature_points
from .neutral import select_neutral_frame
from .rbf import rbf_apply, rbf_deform, rbf_fit
from .solvers import GA, LSQ, Hybrid, Solver, check_solver, fit_markers
from .solvers.hybrid import HybridState, deal_folds
from .targets import _subject_take, align_take
from .types import Databank, MarkerTake

__all__ = ["Evaluation", "evaluate", "METHODS", "DEFAULT_METHODS"]

#: Methods :func:`evaluate` knows by name: name -> solver (``None`` for the baselines computed
#: directly). The GA's key is filled per fold from ``evaluate``'s ``key``.
METHODS: dict[str, Solver | None] = {
    "zero": None,
    "rbf": None,
    "rbf (marker positions)": None,
    "ga (paper)": GA(),
    "lsq convex": LSQ(constraint="convex"),
    "lsq box": LSQ(constraint="box"),
    "hybrid": Hybrid(),
}

#: The baselines computed directly (always evaluated).
_BASELINES = {name: None for name, opts in METHODS.items() if opts is None}

#: The methods of :func:`evaluate` by default (``"lsq convex"``, the slowest, on request).
DEFAULT_METHODS: tuple[str, ...] = ("zero", "rbf", "rbf (marker positions)", "ga (paper)",
                                    "lsq box", "hybrid")


class Evaluation(NamedTuple):
    """Result of :func:`evaluate`.

    Attributes
    ----------
    methods : tuple of str
        Method names (rows of the tables).
    markers : tuple of str, length M
        All markers of the feature set.
    folds : tuple of (n,) int arrays
        Marker indices held out in each fold.
    frames : (T,) int
        Frames of the take that were evaluated.
    errors : (n_methods, T, M) float
        Held-out error per frame and marker in mm (NaN where not held out or missing).
    scale : float
        ``S``, databank units per take unit.
    mm_per_unit : float
        Millimetres per take unit.
    positions : (M, 3) float
        The markers' feature points on the databank neutral (for plots).
    settings : dict
        Method name -> list per fold of the fitted settings (hybrid: mix, ridge, symmetry).
    seconds : dict
        Method name -> seconds spent (``"total"``: the whole evaluation).
    reference_frame : int
        The take's reference frame.
    """

    methods: tuple
    markers: tuple
    folds: tuple
    frames: np.ndarray
    errors: np.ndarray
    scale: float
    mm_per_unit: float
    positions: np.ndarray
    settings: dict
    seconds: dict
    reference_frame: int

    def summary(self) -> dict:
        """``{method: {"rms_mm", "median_mm", "p95_mm", "rms_units", "n"}}`` over all
        held-out (frame, marker) pairs."""
        out = {}
        for i, m in enumerate(self.methods):
            e = self.errors[i][np.isfinite(self.errors[i])]
            rms = float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")
            out[m] = {"rms_mm": rms,
                      "median_mm": float(np.median(e)) if e.size else float("nan"),
                      "p95_mm": float(np.percentile(e, 95)) if e.size else float("nan"),
                      "rms_units": rms / self.mm_per_unit, "n": int(e.size)}
        return out

    def per_marker(self) -> np.ndarray:
        """(n_methods, M) RMS error per marker in mm (NaN for markers never held out)."""
        sq = self.errors ** 2
        n = np.isfinite(sq).sum(1)
        tot = np.where(np.isfinite(sq), sq, 0.0).sum(1)
        return np.where(n > 0, np.sqrt(tot / np.maximum(n, 1)), np.nan)

    def per_fold(self) -> np.ndarray:
        """(n_methods, folds) RMS error per fold in mm."""
        out = []
        for f in self.folds:
            sq = self.errors[:, :, f] ** 2
            n = np.isfinite(sq).sum(axis=(1, 2))
            tot = np.where(np.isfinite(sq), sq, 0.0).sum(axis=(1, 2))
            out.append(np.where(n > 0, np.sqrt(tot / np.maximum(n, 1)), np.nan))
        return np.stack(out, axis=1)

    def table(self, *, per_marker: bool = False) -> str:
        """A markdown table: RMS, median, p95 (mm) per method, or RMS per marker.

        Parameters
        ----------
        per_marker : bool
            One row per held-out marker and one column per method instead.
        """
        if per_marker:
            pm = self.per_marker()
            rows = ["| marker | " + " | ".join(self.methods) + " |",
                    "|---|" + "---|" * len(self.methods)]
            for j, n in enumerate(self.markers):
                if np.isfinite(pm[:, j]).any():
                    rows.append(f"| {n} | " + " | ".join(f"{v:.2f}" for v in pm[:, j]) + " |")
            return "\n".join(rows)
        rows = ["| method | RMS (mm) | median (mm) | p95 (mm) | RMS (take units) |",
                "|---|---|---|---|---|"]
        for m, s in self.summary().items():
            rows.append(f"| {m} | {s['rms_mm']:.2f} | {s['median_mm']:.2f} | {s['p95_mm']:.2f} "
                        f"| {s['rms_units']:.4f} |")
        return "\n".join(rows)

    def to_dict(self) -> dict:
        """JSON-ready: summary, per-marker and per-fold RMS, folds, settings, seconds."""
        pm = self.per_marker()
        pf = self.per_fold()

        def num(x):
            return None if not np.isfinite(x) else round(float(x), 4)

        return {"summary": {m: {k: (num(v) if k != "n" else v) for k, v in s.items()}
                            for m, s in self.summary().items()},
                "per_marker_rms_mm": {m: {n: num(pm[i, j]) for j, n in enumerate(self.markers)
                                          if np.isfinite(pm[:, j]).any()}
                                      for i, m in enumerate(self.methods)},
                "per_fold_rms_mm": {m: [num(x) for x in pf[i]]
                                    for i, m in enumerate(self.methods)},
                "folds": [[self.markers[j] for j in f] for f in self.folds],
                "frames": len(self.frames), "reference_frame": self.reference_frame,
                "scale": self.scale, "settings": self.settings,
                "seconds": {k: round(v, 2) for k, v in self.seconds.items()}}

    def save_json(self, path) -> None:
        """Write :meth:`to_dict` as JSON.

        Parameters
        ----------
        path : str or os.PathLike
            Destination ``.json`` (written atomically).
        """
        p = _write_path(path)
        with _atomic_target(p) as tmp:
            with open(tmp, "w") as fh:
                json.dump(self.to_dict(), fh, indent=1, allow_nan=False)

    def plot(self, path, *, outline=None, methods: Sequence[str] | None = None) -> None:
        """Per-marker RMS bars on a face outline, one panel per method (PNG, needs matplotlib).

        Parameters
        ----------
        path : str or os.PathLike
            Destination ``.png``.
        outline : (N, 2, 2) float, optional
            Line segments (x, y) of a face outline in the databank frame, e.g. the boundary
            edges of the databank mesh (:func:`evaluate` passes none; the CLI and the docs
            pass the bank's boundary).
        methods : sequence of str, optional
            Panels to draw (default all).
        """
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.collections import LineCollection

        names = list(self.methods if methods is None else methods)
        pm = self.per_marker()
        xy = self.positions[:, :2]
        held = np.isfinite(pm).any(0)
        vmax = float(np.nanmax(pm[[self.methods.index(m) for m in names]][:, held]))
        span = float(np.ptp(xy[held, 1])) if held.any() else 1.0
        cols = min(4, len(names))
        rows = -(-len(names) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.6 * rows), squeeze=False)
        summ = self.summary()
        cmap = plt.get_cmap("viridis")
        for ax, m in zip(axes.ravel(), names):
            i = self.methods.index(m)
            if outline is not None:
                ax.add_collection(LineCollection(np.asarray(outline)[..., :2], colors="0.75",
                                                 linewidths=0.6))
            for j in np.flatnonzero(held):
                v = pm[i, j]
                h = 0.25 * span * v / vmax
                ax.plot([xy[j, 0], xy[j, 0]], [xy[j, 1], xy[j, 1] + h], lw=4,
                        color=cmap(v / vmax), solid_capstyle="butt")
            ax.scatter(xy[held, 0], xy[held, 1], s=6, c="k", zorder=3)
            ax.set_title(f"{m}: {summ[m]['rms_mm']:.2f} mm RMS", fontsize=10)
            ax.set_aspect("equal")
            ax.axis("off")
        for ax in axes.ravel()[len(names):]:
            ax.axis("off")
        fig.suptitle(f"held-out marker error (bar height and colour: RMS mm, max {vmax:.1f})",
                     fontsize=10)
        fig.tight_layout()
        p = _write_path(path)
        with _atomic_target(p) as tmp:
            fig.savefig(tmp, format="png", dpi=100)
        plt.close(fig)


def _outline(databank: Databank) -> np.ndarray:
    """(N, 2, 2) boundary edges of the databank mesh in x, y (a face outline for plots)."""
    f = np.asarray(databank.faces)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    v = np.asarray(databank.neutral, np.float64)[:, :2]
    return v[uniq[count == 1]]


def _mirror_groups(pos: np.ndarray, ids: np.ndarray, mid: float) -> np.ndarray:
    """Group ids: mutual nearest neighbours under x -> 2 mid - x share a group."""
    p = pos[ids]
    mir = p * np.array([-1.0, 1.0, 1.0]) + np.array([2 * mid, 0.0, 0.0])
    d = np.linalg.norm(mir[:, None] - p[None], axis=-1)
    nn = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.diag(np.full(len(p), np.inf))
    tol = float(np.median(nn.min(1)))
    partner = d.argmin(1)
    groups = np.arange(len(ids))
    for a, b in enumerate(partner):
        if b != a and partner[b] == a and d[a, b] < tol and abs(p[a, 0] - mid) > tol / 2:
            groups[max(a, b)] = min(a, b)
    return groups


@jax.jit
def _rbf_frames(src, tgt, use, points):
    """Thin-plate field of each frame's displacements (centers with ``use=False`` smoothed out,
    as in :func:`~facemocap_jax.fit_markers`) at ``points``: (T, Q, 3) displacements."""
    dt = src.dtype
    half = jnp.max(jnp.max(src, axis=0) - jnp.min(src, axis=0)) / 2
    smooth = jnp.where(use, jnp.zeros((), dt), jnp.asarray(1e7, dt) * half * half)
    warps = jax.vmap(lambda t: rbf_fit(src, t, smoothing=smooth))(tgt)
    return jax.vmap(lambda w: rbf_apply(w, points))(warps) - points[None]


def evaluate(take: MarkerTake, databank: Databank, *, methods=None, folds: int = 5,
             marker_map: MarkerMap | None = None, rigid: Sequence[str] = mpeg4.HEAD_MARKERS,
             nose: str | None = None, reference_frame: int | str = "auto",
             step: int = 5, grouping: str = "height",
             scale_pairs=None, key=None, mm_per_unit: float = 10.0,
             hold_out: Sequence[str] | None = None, shapes_only: bool = False) -> Evaluation:
    """K-fold leave-markers-out evaluation of reconstruction methods on one take.

    Parameters
    ----------
    take : MarkerTake
        The capture (positions in ``1 / mm_per_unit`` mm, cm by default).
    databank : Databank
        The examples.
    methods : sequence of str or mapping str -> Solver, optional
        Names of :data:`METHODS`, or name -> solver (e.g. ``{"hybrid, mix 0.5":
        fm.Hybrid(mix=0.5)}``). ``"zero"`` and the two ``"rbf"`` baselines are always added.
        Default: :data:`DEFAULT_METHODS`.
    folds : int
        Number of marker folds (>= 2).
    marker_map : MarkerMap, optional
        Feature points of the markers (default the databank's own ``feature_idx``).
    rigid, nose, reference_frame, scale_pairs
        As in :func:`~facemocap_jax.calibrate`; shared by all methods (the captured
        displacements, the reference of the errors, depend on them).
    step : int
        Evaluate every ``step``-th frame (the reference frame is one of them).
    grouping : {"height", "mirror"}
        ``"mirror"``: mirror pairs (by position) are held out together.
    key : jax PRNG key, optional
        For the GA methods: each fold uses ``fold_in(key, fold)`` (default: the solver's own
        key, folded in the same way; one of the two is required).
    mm_per_unit : float
        Millimetres per take unit (10: centimetres).
    hold_out : sequence of str, optional
        Markers to deal into folds (default: every marker of the feature set present in the
        take, except ``rigid``).
    shapes_only : bool
        Also score every solver's databank shapes alone (its weights without the corrective
        layer: what a rig driven by the curves shows), as ``"<method> (shapes only)"``.

    Returns
    -------
    Evaluation
        Tables (:meth:`~Evaluation.table`), JSON (:meth:`~Evaluation.save_json`), figure
        (:meth:`~Evaluation.plot`).
    """

    t_start = time.perf_counter()
    check_instance(take, "take", MarkerTake)
    check_instance(databank, "databank", Databank)
    folds = check_positive(folds, "folds", integer=True)
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    step = check_positive(step, "step", integer=True)
    check_option(grouping, "grouping", ("height", "mirror"))
    mm_per_unit = check_positive(mm_per_unit, "mm_per_unit")
    if methods is None:
        methods = {m: METHODS[m] for m in DEFAULT_METHODS}
    elif isinstance(methods, Mapping):
        methods = _BASELINES | dict(methods)
    else:
        if isinstance(methods, str):
            raise ValueError(f"methods must be a sequence of names or a mapping, got the string "
                             f"{methods!r}")
        check_known(methods, METHODS, "methods must be names of METHODS {known} (or a mapping "
                    "name -> solver), got {bad}")
        methods = _BASELINES | {m: METHODS[m] for m in methods}
    for name, solver in methods.items():
        if solver is None and name not in _BASELINES:
            raise ValueError(f"methods[{name!r}] must be a solver such as fm.Hybrid(), got None")
        if solver is not None:
            check_solver(solver, f"methods[{name!r}]")
            if isinstance(solver, GA) and key is None and solver.key is None:
                raise ValueError(f"key must be a jax PRNG key: method {name!r} is a GA without "
                                 "a key of its own")
    fp = feature_points(databank, marker_map)
    fp = fp._replace(neutral=np.asarray(fp.neutral), deltas=np.asarray(fp.deltas))
    take = _subject_take(take, rigid, nose, fp.names)  # Vicon's Subject:Marker labels
    if reference_frame == "auto":  # the rule of fm.calibrate, on the whole take
        reference_frame = select_neutral_frame(take, fp.neutral, fp.names, rigid=rigid)
    ref = int(reference_frame)
    frames = np.arange(ref % step, take.n_frames, step)
    sub = MarkerTake(take.positions[frames], take.names, take.rate / step)
    al, tg = align_take(sub, fp, rigid=rigid, nose=nose, reference_frame=ref // step,
                        scale_pairs=scale_pairs)
    names = fp.names
    targets = np.asarray(tg.targets, np.float64)
    neutral = np.asarray(fp.neutral, np.float64)
    scale = float(al.scale)
    pos = np.asarray(al.positions, np.float64)
    ok0 = np.isfinite(pos).all(1) & np.isfinite(targets).any(axis=(0, 2))
    pool = [i for i, n in enumerate(names) if ok0[i] and n not in rigid]
    if hold_out is not None:
        bad = [n for n in hold_out if n not in names]
        if bad:
            raise ValueError(f"hold_out must name markers of the feature set; {bad} are not in "
                             f"{list(names)}")
        pool = [i for i in pool if names[i] in hold_out]
    pool = np.asarray(pool, dtype=np.int64)
    if len(pool) < folds:
        raise ValueError(f"need at least folds={folds} markers to hold out, got {len(pool)}")
    groups = None
    if grouping == "mirror":
        groups = _mirror_groups(pos, pool, float(np.mean(neutral[ok0, 0])))
    fold_ids = tuple(pool[f] for f in deal_folds(pos[pool, 1], folds, groups))
    truth = targets - neutral[None]
    dt = np.asarray(fp.neutral).dtype
    settings = {m: [] for m in methods}
    to_mm = mm_per_unit / scale
    rows = list(methods)
    if not isinstance(shapes_only, (bool, np.bool_)):
        raise ValueError(f"shapes_only must be a bool, got {shapes_only!r}")
    if shapes_only:
        for name, solver in methods.items():
            if solver is not None:
                rows.append(f"{name} (shapes only)")
    errors = np.full((len(rows), len(frames), len(names)), np.nan)
    seconds = dict.fromkeys(rows, 0.0)
    for f, held in enumerate(fold_ids):
        t_in = targets.copy()
        t_in[:, held] = np.nan
        use = np.isfinite(t_in).all(-1).any(0)
        for i, (name, solver) in enumerate(methods.items()):
            t0 = time.perf_counter()
            if solver is None and name == "zero":
                pred = np.zeros((len(frames), len(held), 3))
            elif solver is None:
                d = np.nan_to_num(t_in - neutral[None])
                src = np.where(use[:, None], pos, neutral)
                if name == "rbf":  # the training warp of the databank face: the surface points
                    at = np.asarray(rbf_deform(jnp.asarray(neutral, dt), jnp.asarray(neutral[use], dt),
                                               jnp.asarray(pos[use], dt)), np.float64)
                else:
                    at = np.where(np.isfinite(pos), pos, neutral)
                full = np.isfinite(t_in[:, use]).all(axis=(1, 2))
                pred = np.full((len(frames), len(held), 3), np.nan)
                if full.any():
                    out = _rbf_frames(jnp.asarray(src, dt), jnp.asarray(src[None] + d[full], dt),
                                      jnp.asarray(use), jnp.asarray(at, dt))
                    pred[full] = np.asarray(out)[:, held]
            else:
                if isinstance(solver, GA):
                    solver = eqx.tree_at(lambda s: s.key, solver,
                                         jax.random.fold_in(solver.key if key is None else key, f),
                                         is_leaf=lambda x: x is None)
                fit = fit_markers(fp, t_in.astype(dt), solver=solver, positions=pos.astype(dt))
                pred = (fit.surface(fp.deltas, fp.neutral)[:, held].astype(np.float64)
                        - neutral[None, held])
                few = np.isfinite(t_in).all(-1).sum(1) < 3
                pred[few] = 0.0
                if shapes_only:
                    j = rows.index(f"{name} (shapes only)")
                    alone = np.einsum("tk,kmj->tmj", fit.weights.astype(np.float64),
                                      np.asarray(fp.deltas, np.float64)[:, held])
                    alone[few] = 0.0
                    errors[j][:, held] = np.linalg.norm(alone - truth[:, held], axis=-1) * to_mm
                if isinstance(fit.state, HybridState):
                    settings[name].append({"mix": round(fit.state.mix, 3),
                                           "ridge": fit.state.ridge,
                                           "symmetry": fit.state.symmetry})
            errors[i][:, held] = np.linalg.norm(pred - truth[:, held], axis=-1) * to_mm
            seconds[name] += time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start
    return Evaluation(tuple(rows), tuple(names), fold_ids, frames, errors, scale, mm_per_unit,
                      neutral, settings, seconds, ref)
