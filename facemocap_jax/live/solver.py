"""``LiveSolver``: a calibration solving one frame at a time, as the frames arrive.

``LiveSolver(calibration)`` compiles one program for one frame (stabilize against the
calibration's reference pose, map into databank space, solve, the pipeline's bookkeeping and the
ARKit curves: ``live/_frame.py``) and ``push(markers, frame)`` runs it: the same numbers as
:func:`~facemocap_jax.reconstruct` on the same frames (docs/live.md says where a live stream
must differ: short gaps of the rigid markers hold the last pose instead of interpolating across
the gap). Nothing compiles after construction; the per-frame state (the last fitted head pose)
stays on the device and one float vector comes back per frame.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import arkit
from .._validate import check_positive
from ..calibration import Calibration
from ..markers import _gate, _numpy_frame_ok
from ..solvers import Solver
from ..types import Status
from . import _frame
from .filter import OneEuro

__all__ = ["LiveSolver", "LiveFrame", "LiveBatch"]

#: Frames per block of :meth:`LiveSolver.push_many` (one compiled block size).
BLOCK = 256


class LiveFrame(NamedTuple):
    """One solved frame (:meth:`LiveSolver.push`).

    Attributes
    ----------
    frame : int
        The input frame number.
    weights : (K,) float32
        The databank shapes' weights.
    corrective : (E,) float32
        The solver's corrective coefficients (``calibration.basis_names[K:]``).
    curves : (52,) float32 or None
        The ARKit curves (:data:`facemocap_jax.arkit.NAMES` order, in [0, 1]) when the bank's
        shapes map onto them (:func:`facemocap_jax.arkit.find_arkit_map`), else None.
    head_rotation : (3, 3) float32
        The head's rotation relative to the reference pose, in the databank's axes (as
        ``Animation.head_rotation``).
    status : Status
        As ``Animation.status``: the solver's status of a stabilized frame, else why the frame
        could not be stabilized or solved.
    valid : bool
    fitness : float
        RMS distance of the solved surface to the targets at the markers (databank units);
        NaN for an invalid frame.
    rigid_residual : float
        RMS of the rigid markers after stabilization (take units).
    normalize_status : Status
        As ``Reconstruction.normalize_status``: ``Status.interpolated`` where the rigid markers
        were missing and the last fitted head pose was held (a gap of at most ``max_gap``).
    """

    frame: int
    weights: np.ndarray
    corrective: np.ndarray
    curves: np.ndarray | None
    head_rotation: np.ndarray
    status: Status
    valid: bool
    fitness: float
    rigid_residual: float
    normalize_status: Status

    @property
    def coefficients(self) -> np.ndarray:
        """(K + E,) the weights, then the corrective coefficients (``Animation`` order)."""
        return np.concatenate([self.weights, self.corrective])

    @property
    def head_angles(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll) radians of :attr:`head_rotation`
        (:func:`facemocap_jax.arkit.head_angles`: Live Link's ``HeadYaw``, ``HeadPitch``,
        ``HeadRoll``)."""
        y, p, r = arkit.head_angles(np.asarray(self.head_rotation, np.float64))
        return float(y), float(p), float(r)


class LiveBatch(NamedTuple):
    """Frames solved together (:meth:`LiveSolver.push_many`): :class:`LiveFrame`'s fields with a
    leading frame axis (``curves`` None without an ARKit map, ``status`` int32)."""

    frames: np.ndarray
    weights: np.ndarray
    corrective: np.ndarray
    curves: np.ndarray | None
    head_rotation: np.ndarray
    status: np.ndarray
    valid: np.ndarray
    fitness: np.ndarray
    rigid_residual: np.ndarray
    normalize_status: np.ndarray


class LiveSolver:
    """Solve a calibration's frames one at a time (live capture).

    Parameters
    ----------
    calibration : Calibration
        From :func:`~facemocap_jax.calibrate` or :func:`~facemocap_jax.load_calibration`.
    rate : float, default 60
        The stream's frames per second: the longest gap of the rigid markers bridged by holding
        the last head pose is ``floor(calibration.alignment.max_gap * rate)`` frames (the
        offline rule), and the filter's sample interval is ``1 / rate``.
    filter : None, "one-euro" or OneEuro
        Smooth the weights, corrective coefficients, curves and head angles with a One Euro
        filter (:class:`~facemocap_jax.live.OneEuro`; ``"one-euro"``: its default settings).
        Off by default (the output then equals the offline solve).
    mapping : dict, optional
        ``{ARKit curve: [bank shape names]}`` for the curves, as in
        :func:`facemocap_jax.arkit.arkit_map` (default: the bank's names, e.g. ICT shapes53).

    Notes
    -----
    The per-frame program is compiled here (seconds); :meth:`push` then compiles nothing.
    :class:`~facemocap_jax.Hybrid` and :class:`~facemocap_jax.LSQ` solve inside that program;
    other solvers (``fm.GA``) run their own ``solve`` on a batch of one frame on the host,
    between two programs (slower, same code).
    """

    def __init__(self, calibration: Calibration, *, rate: float = 60.0, filter=None,
                 mapping=None):
        if not isinstance(calibration, Calibration):
            raise ValueError(f"calibration must be a facemocap_jax.Calibration, got "
                             f"{type(calibration).__name__}")
        cal = calibration
        self.calibration = cal
        self.rate = float(check_positive(rate, "rate"))
        self.filter = _check_filter(filter, self.rate)
        al = cal.alignment
        fp = cal.features
        dt = np.asarray(fp.neutral).dtype
        self.markers = tuple(al.markers)
        self.n_shapes = cal.n_shapes
        ref = np.asarray(al.reference, np.float64)
        rigid_idx = np.asarray([al.markers.index(n) for n in al.rigid], np.int32)
        ok, why = _numpy_frame_ok(ref[rigid_idx], 1e-6)
        if not ok:
            raise ValueError(f"calibration.alignment.reference is not a valid pose: {why}")
        nose_idx = al.markers.index(al.nose) if al.nose is not None else 0
        cols = np.asarray(al.feature_columns)
        fb = np.asarray(cal.feature_basis, dt)
        amap = (arkit.find_arkit_map(cal.basis_names) if mapping is None
                else arkit.arkit_map(cal.basis_names, mapping))
        self.arkit_map = amap
        a = np.zeros((0, fb.shape[0])) if amap is None else amap.to_arkit
        solver = cal.solver
        if not isinstance(solver, Solver):
            raise ValueError(f"calibration.solver must be a facemocap_jax solver, got "
                             f"{type(solver).__name__}")
        entry = _frame.FRAME_SOLVERS.get(type(solver))
        if entry is not None:
            spec, sarrays = entry[0](solver, cal.state, fp)
            self._solve = entry[1]
        else:
            spec, sarrays, self._solve = None, (), None
        self._spec = spec
        # the implausible-sample rule of normalize_markers, with the reference pose's statistics
        center, limit = _gate(ref[None])
        self.params = _frame.Params(
            jnp.asarray(ref.astype(dt)), jnp.asarray(rigid_idx), jnp.asarray(nose_idx, jnp.int32),
            jnp.asarray(1e-6, dt), jnp.asarray(al.nose is not None),
            jnp.asarray(np.asarray(center, dt)), jnp.asarray(limit, dt),
            jnp.asarray(np.asarray(fp.neutral, dt)),
            jnp.asarray(np.where(cols >= 0, cols, 0).astype(np.int32)), jnp.asarray(cols >= 0),
            jnp.asarray(al.scale, dt), jnp.asarray(np.asarray(al.rotation, dt)), jnp.asarray(fb),
            jnp.asarray(np.asarray(a, dt)),
            jnp.asarray(_gap_frames(al.max_gap, self.rate), jnp.int32), sarrays)
        self._dtype = dt
        self._n_corr = fb.shape[0] - self.n_shapes
        self._n_curves = a.shape[0]
        self.reset()
        self._program = self._compile()
        self._scan = None

    # -- state ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the stream (the last pose, the last frame number, the filter's state)."""
        dt = self._dtype
        self._carry = _frame.Carry(jnp.eye(3, dtype=dt), jnp.zeros(3, dt), jnp.int32(0),
                                   jnp.asarray(False))
        self.last_frame: int | None = None
        if self.filter is not None:
            self.filter.reset()

    def _compile(self):
        x = jax.ShapeDtypeStruct((len(self.markers), 3), self._dtype)
        f = jax.ShapeDtypeStruct((), jnp.int32)
        if self._solve is not None:
            return _frame.step.lower(self.params, x, f, self._carry, solve=self._solve,
                                     spec=self._spec).compile()
        return _frame.targets_step.lower(self.params, x, f, self._carry).compile()

    # -- input ------------------------------------------------------------------------------

    def _markers(self, markers, batch: bool = False) -> np.ndarray:
        """A float copy of one frame (M, 3) (or ``batch``: (T, M, 3)) with non-finite samples
        set to NaN (the program treats implausible ones as missing)."""
        n = len(self.markers)
        want = f"(T, {n}, 3)" if batch else f"({n}, 3)"
        try:
            x = np.array(markers, dtype=self._dtype, copy=True)
        except (TypeError, ValueError) as err:
            raise ValueError(f"markers must be a {want} float array, got "
                             f"{type(markers).__name__}: {err}") from None
        if x.shape[-2:] != (n, 3) or x.ndim != (3 if batch else 2):
            raise ValueError(f"markers must have shape {want} (the calibration's markers in "
                             f"order: calibration.alignment.markers), got {x.shape}")
        bad = ~np.isfinite(x)
        if bad.any():
            x[bad.any(-1)] = np.nan
        return x

    def _frame_number(self, frame) -> int:
        if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)):
            raise ValueError(f"frame must be an int, got {type(frame).__name__}: {frame!r}")
        f = int(frame)
        if not -2**31 <= f < 2**31:
            raise ValueError(f"frame must fit in int32, got {f}")
        if self.last_frame is not None and f <= self.last_frame:
            raise ValueError(f"frame must increase: got {f} after {self.last_frame}")
        return f

    # -- solving ----------------------------------------------------------------------------

    def push(self, markers, frame: int) -> tuple[LiveFrame, Status]:
        """Solve one frame.

        Parameters
        ----------
        markers : (M, 3) float
            The calibration's markers (``calibration.alignment.markers``) in that order, in
            the take's units; NaN (or inf) where missing.
        frame : int
            The frame number, larger than the last one pushed.

        Returns
        -------
        (LiveFrame, Status)
            The frame and its status (``LiveFrame.status``; ``LiveFrame.normalize_status``
            says whether the head pose was held across a gap).

        Raises
        ------
        ValueError
            Markers of another shape; a frame number that does not increase.
        """
        x = self._markers(markers)
        f = self._frame_number(frame)
        fr = np.int32(f)
        if self._solve is not None:
            packed, self._carry = self._program(self.params, x, fr, self._carry)
        else:
            packed, self._carry = self._host_solve(x, fr)
        self.last_frame = f
        out = self._unpack(np.asarray(packed), f)
        return out, out.status

    def _host_solve(self, x, fr):
        cal = self.calibration
        tg, head, valid, status, res, carry = self._program(self.params, x, fr, self._carry)
        sol = cal.solver.solve(cal.state, cal.features, np.asarray(tg)[None])
        from ..solvers import coefficients

        coef = coefficients(sol)[0]
        if sol.pose is not None and bool(valid):
            tg, head = _frame.posed(self.params, tg, head, jnp.asarray(sol.pose[0]))
        packed = _frame.finish_step(self.params, tg, head, valid, status, res,
                                    jnp.asarray(coef.astype(self._dtype)),
                                    jnp.int32(int(sol.status[0])), jnp.asarray(bool(sol.valid[0])))
        return packed, carry

    def _split(self, p: np.ndarray):
        k, e, c = self.n_shapes, self._n_corr, self._n_curves
        j = k + e
        return (p[..., :k], p[..., k:j], p[..., j:j + c] if c else None,
                p[..., j + c:j + c + 9].reshape(p.shape[:-1] + (3, 3)), p[..., -5], p[..., -4],
                p[..., -3], p[..., -2], p[..., -1])

    def _unpack(self, p: np.ndarray, frame: int) -> LiveFrame:
        w, corr, curves, head, res, fit, status, valid, nstatus = self._split(p)
        ok = bool(valid > 0.5)
        lf = LiveFrame(frame, w, corr, curves, head, Status(int(status)), ok, float(fit),
                       float(res), Status(int(nstatus)))
        if self.filter is not None and ok:
            lf = self._filtered(lf)
        return lf

    def _filtered(self, lf: LiveFrame) -> LiveFrame:
        ang = np.asarray(lf.head_angles)
        parts = [lf.weights, lf.corrective] + ([] if lf.curves is None else [lf.curves])
        v = self.filter(np.concatenate(parts + [ang]), lf.frame)
        k, e = len(lf.weights), len(lf.corrective)
        c = 0 if lf.curves is None else len(lf.curves)
        dt = self._dtype
        curves = None if lf.curves is None else np.clip(v[k + e:k + e + c], 0, 1).astype(dt)
        rot = arkit.head_matrix(v[-3:]).astype(np.float32)
        return lf._replace(weights=v[:k].astype(dt), corrective=v[k:k + e].astype(dt),
                           curves=curves, head_rotation=rot)

    def push_many(self, markers, frames) -> LiveBatch:
        """Solve frames in order as one stream (what :meth:`push` gives frame by frame).

        Runs the per-frame step over blocks of frames in one program (``lax.scan``), so a long
        replay costs one dispatch per block. Compiles that program on its first call.

        Parameters
        ----------
        markers : (T, M, 3) float
        frames : (T,) int
            Increasing frame numbers, larger than the last one pushed.

        Returns
        -------
        LiveBatch
        """
        n = len(self.markers)
        xs = self._markers(markers, batch=True)
        fr = np.asarray(frames)
        if fr.shape != (xs.shape[0],) or fr.dtype.kind not in "iu":
            raise ValueError(f"frames must be {xs.shape[0]} ints, got {fr.dtype} {fr.shape}")
        if len(fr) and (np.any(np.diff(fr) <= 0) or (self.last_frame is not None
                                                     and fr[0] <= self.last_frame)):
            raise ValueError("frames must increase (and follow the last frame pushed)")
        if self._solve is None:  # host solvers: frame by frame
            outs = [self.push(xs[i], int(fr[i]))[0] for i in range(len(fr))]
            return _stack(outs, self._n_curves > 0)
        if self._scan is None:
            xsd = jax.ShapeDtypeStruct((BLOCK, n, 3), self._dtype)
            fd = jax.ShapeDtypeStruct((BLOCK,), jnp.int32)
            self._scan = _frame.scan.lower(self.params, xsd, fd, self._carry, solve=self._solve,
                                           spec=self._spec).compile()
        t = len(fr)
        out = np.empty((t, self._packed_size()), self._dtype)
        for a in range(0, t, BLOCK):
            b = min(a + BLOCK, t)
            x = np.full((BLOCK, n, 3), np.nan, self._dtype)
            x[:b - a] = xs[a:b]
            f = np.full(BLOCK, fr[b - 1], np.int32)  # padding frames: NaN, after the last
            f[:b - a] = fr[a:b]
            f[b - a:] += np.arange(1, BLOCK - (b - a) + 1, dtype=np.int32)
            packed, carry = self._scan(self.params, x, f, self._carry)
            out[a:b] = np.asarray(packed)[:b - a]
            self._carry = carry  # padding frames fit no pose: the last real frame's carry
        if t:
            self.last_frame = int(fr[-1])
        w, corr, curves, head, res, fit, status, valid, nstatus = self._split(out)
        batch = LiveBatch(fr.astype(np.int64), w, corr, curves, head, status.astype(np.int32),
                          valid > 0.5, fit, res, nstatus.astype(np.int32))
        if self.filter is not None:
            batch = self._filter_batch(batch)
        return batch

    def _filter_batch(self, b: LiveBatch) -> LiveBatch:
        rows = [self._filtered(LiveFrame(int(b.frames[i]), b.weights[i], b.corrective[i],
                                         None if b.curves is None else b.curves[i],
                                         b.head_rotation[i], Status(int(b.status[i])),
                                         bool(b.valid[i]), float(b.fitness[i]),
                                         float(b.rigid_residual[i]),
                                         Status(int(b.normalize_status[i]))))
                if b.valid[i] else None for i in range(len(b.frames))]
        w, corr, head = b.weights.copy(), b.corrective.copy(), b.head_rotation.copy()
        curves = None if b.curves is None else b.curves.copy()
        for i, r in enumerate(rows):
            if r is not None:
                w[i], corr[i], head[i] = r.weights, r.corrective, r.head_rotation
                if curves is not None:
                    curves[i] = r.curves
        return b._replace(weights=w, corrective=corr, curves=curves, head_rotation=head)

    def _packed_size(self) -> int:
        return self.n_shapes + self._n_corr + self._n_curves + 9 + 5


def _stack(frames: list[LiveFrame], has_curves: bool) -> LiveBatch:
    def col(name, dtype=None):
        return np.asarray([getattr(f, name) for f in frames], dtype)

    return LiveBatch(col("frame", np.int64), col("weights"), col("corrective"),
                     col("curves") if has_curves else None, col("head_rotation"),
                     col("status", np.int32), col("valid", bool), col("fitness"),
                     col("rigid_residual"), col("normalize_status", np.int32))


def _gap_frames(max_gap: float, rate: float) -> int:
    """``floor(max_gap * rate)`` frames, clamped to int32 (a gap longer than 2**31 - 1 frames,
    or an infinite one, is bridged whatever its length; NaN or negative: none)."""
    n = float(max_gap) * float(rate)
    if not n > 0:
        return 0
    return int(min(np.floor(n + 1e-9), 2**31 - 1))


def _check_filter(filter, rate: float):
    if filter is None:
        return None
    if isinstance(filter, OneEuro):
        return filter
    if isinstance(filter, str) and filter == "one-euro":
        return OneEuro(rate)
    raise ValueError(f"filter must be None, 'one-euro' or a facemocap_jax.live.OneEuro, got "
                     f"{filter!r}")
