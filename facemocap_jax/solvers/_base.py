"""The solver protocol: settings on the object, a state fitted once, frames solved in chunks.

A solver turns feature-point targets (databank space, NaN = missing marker) into per-frame
coefficients of a linear surface::

    face(t) = neutral + weights[t] @ deltas  +  corrective[t] @ corrective_basis

``weights`` are the databank shapes' own weights (what their names say: ``jawOpen`` is the jaw's
opening); ``corrective`` is an optional layer of extra fields (the hybrid's feature-point
field), named ``corrective:...`` in every output; ``pose`` an optional small rigid motion of the
head that the stabilization left in the targets (the hybrid's rigid fields), which is not the
face's: the pipeline composes it into the head's rotation.

A solver is an immutable :class:`equinox.Module` whose fields are its settings, with three
methods:

``fit(features, targets, positions) -> state``
    Once per calibration: pick hyperparameters (e.g. by cross-validation) and build what the
    solves share. ``state`` is a NamedTuple of numpy arrays, numbers, strings and tuples (so a
    :class:`~facemocap_jax.Calibration` can save it without pickle).
``solve(state, features, targets, *, mesh=None, progress=None) -> Solution``
    Any number of takes or chunks of frames; must compile nothing that depends on their length
    (run the frames in fixed chunks: ``fixed_chunks=True`` of the blending solvers). The
    pipeline reads the fitness off the solved surface and flags frames with fewer than 3
    markers itself.
``corrective(state, features, points, deltas) -> (basis, names)``
    The corrective layer's basis at query points (the dense face or the feature points); the
    default is no layer. Names start with ``corrective:``.

Register a new solver with one line in ``solvers/__init__.py`` (``SOLVERS``); see
docs/extending.md.
"""

from __future__ import annotations

import dataclasses
import json
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._memory import finite_points, host_blocks
from ..features import FeaturePoints
from ..types import Databank

__all__ = ["Solver", "Solution", "NoState", "feature_bank", "masked_targets", "pose_apply",
           "pose_remove", "pose_displacement", "pose_rotation"]


class Solution(NamedTuple):
    """What :meth:`Solver.solve` returns for T frames (host numpy arrays).

    ``weights`` and ``corrective`` may be the two column blocks of one (T, K + E) array (what
    :class:`Hybrid` returns): the pipeline then keeps that array as the coefficients, with no
    copy (a long take's (T, J) coefficients exist once).

    Attributes
    ----------
    weights : (T, K) float
        The databank shapes' weights (never scaled by a mixing weight).
    corrective : (T, E) float or None
        Coefficients of the solver's corrective layer (None: no layer).
    valid : (T,) bool
        Frames the solver solved.
    status : (T,) int32
        Per-frame :class:`~facemocap_jax.Status` code.
    pose : (T, 6) float or None
        The small rigid head motion the stabilization left in the targets (forehead and
        nose-bridge markers slide with the brows), fitted with the weights: a rotation vector
        ``omega`` (radians) and a translation ``tau`` (databank units) in the databank's axes,
        the exact rigid motion ``x -> R(omega) x + tau`` (``R`` = Rodrigues' rotation,
        :func:`pose_apply`; the targets are ``pose(face)``). ``Hybrid(pose="fields")`` fits it
        linearised (its six rigid fields, rotations about ``rigid_center``: the pose is the
        rigid motion whose linearisation they are), ``Hybrid(pose="lm")`` exactly. Not part of
        the face: the pipeline takes it out of the markers (:func:`pose_remove`, the exact
        inverse) and composes its rotation into the head's (``Animation.head_rotation``). None:
        the solver fits none.
    """

    weights: np.ndarray
    corrective: np.ndarray | None
    valid: np.ndarray
    status: np.ndarray
    pose: np.ndarray | None = None


def pose_rotation(pose, xp=np):
    """(T, 3, 3) the rotations ``exp([omega]x)`` of ``pose`` (T, 6) (Rodrigues' formula, written
    with ``1 - cos = 2 sin^2(theta / 2)`` for float32 accuracy at small angles, and
    differentiable at ``omega = 0``: ``jax.jacfwd`` of it is finite there)."""
    w = pose[:, :3]
    theta2 = xp.sum(w * w, axis=-1)[:, None, None]
    zero = xp.zeros_like(w[:, 0])
    k = xp.stack([xp.stack([zero, -w[:, 2], w[:, 1]], -1),
                  xp.stack([w[:, 2], zero, -w[:, 0]], -1),
                  xp.stack([-w[:, 1], w[:, 0], zero], -1)], axis=-2)
    small = theta2 < 1e-12
    theta = xp.sqrt(xp.where(small, xp.ones_like(theta2), theta2))  # no sqrt'(0) in a gradient
    half = xp.sin(theta / 2) / theta
    a = xp.where(small, 1 - theta2 / 6, xp.sin(theta) / theta)
    b = xp.where(small, 0.5 - theta2 / 24, 2 * half * half)
    eye = xp.eye(3, dtype=w.dtype)[None]
    return eye + a * k + b * (k @ k)


def _frames(points, n, xp):
    """``points`` (Q, 3) or (T, Q, 3) as (T, Q, 3) (a broadcast view)."""
    return xp.broadcast_to(points, (n,) + tuple(points.shape[-2:]))


def pose_apply(pose, points, xp=np):
    """(T, Q, 3) ``R(omega) x + tau``: the rigid motion of :class:`Solution` ``pose`` (T, 6)
    applied to ``points`` (Q, 3) or (T, Q, 3) (``xp``: numpy, or jax.numpy inside a trace)."""
    r = pose_rotation(pose, xp)
    x = _frames(points, pose.shape[0], xp)
    return xp.einsum("tij,tqj->tqi", r, x) + pose[:, None, 3:]


def pose_remove(pose, points, xp=np):
    """(T, Q, 3) ``R(omega)^T (y - tau)``: the inverse of :func:`pose_apply` (the targets with
    the pose taken out; NaN points stay NaN, the others stay finite)."""
    r = pose_rotation(pose, xp)
    y = _frames(points, pose.shape[0], xp) - pose[:, None, 3:]
    return xp.einsum("tji,tqj->tqi", r, y)


def pose_displacement(pose, points, xp=np):
    """(T, Q, 3) ``R(omega) x + tau - x``: how far the pose moves ``points`` (Q, 3) or
    (T, Q, 3) (:func:`pose_apply` minus the points)."""
    return pose_apply(pose, points, xp) - _frames(points, pose.shape[0], xp)


class NoState(NamedTuple):
    """The state of a solver with nothing to fit (LSQ, GA): the markers with data."""

    used: np.ndarray  # (M,) bool


class Solver(eqx.Module):
    """Base class of the solvers (:class:`Hybrid`, :class:`LSQ`, :class:`GA`, ...).

    Subclasses set ``name`` (the registry key, saved in calibrations) and ``state_type`` (the
    NamedTuple :meth:`fit` returns) and implement :meth:`fit` and :meth:`solve`; see the module
    docstring of ``facemocap_jax.solvers._base``.
    """

    name: ClassVar[str] = ""
    state_type: ClassVar[type] = NoState

    def fit(self, features: FeaturePoints, targets: np.ndarray, positions: np.ndarray):
        """Fit on a calibration take (its frames that could not be stabilized are NaN);
        default: remember the markers with data."""
        del positions
        return NoState(finite_points(targets).any(0))

    def solve(self, state, features: FeaturePoints, targets: np.ndarray, *, mesh=None,
              progress=None) -> Solution:
        raise NotImplementedError

    def corrective(self, state, features: FeaturePoints, points, deltas):
        """``(basis (E, Q, 3), names)`` of the corrective layer at ``points`` (the databank
        neutral at Q query points: the dense face or the feature points; ``deltas`` (K, Q, 3)
        the shapes' deltas there); default none."""
        del state, features, deltas
        return np.zeros((0,) + tuple(np.shape(points)), np.asarray(points).dtype), ()

    def check(self) -> None:
        """Raise ``ValueError`` for settings that cannot run (before any work)."""

    # -- settings as JSON (calibration files) ---------------------------------------------

    def settings(self) -> dict:
        """The settings as a JSON-ready dict (PRNG keys as their key data)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, jax.Array) and jax.dtypes.issubdtype(v.dtype, jax.dtypes.prng_key):
                v = {"prng_key": str(jax.random.key_impl(v)),
                     "data": np.asarray(jax.random.key_data(v)).tolist()}
            elif isinstance(v, (np.generic, np.ndarray, jax.Array)):
                v = np.asarray(v).tolist()
            out[f.name] = v
        return out

    @classmethod
    def from_settings(cls, settings: dict) -> Solver:
        """The solver of :meth:`settings`."""
        kw = {}
        for k, v in settings.items():
            if isinstance(v, dict) and "prng_key" in v:
                v = jax.random.wrap_key_data(np.asarray(v["data"], np.uint32),
                                             impl=v["prng_key"])
            kw[k] = v
        return cls(**kw)

    def __str__(self) -> str:
        s = self.settings()
        parts = [f"{k}=<key>" if isinstance(v, dict) else f"{k}={v!r}" for k, v in s.items()]
        return f"{type(self).__name__}({', '.join(parts)})"


# ----------------------------------------------------------------------------------------------
# state <-> npz (no pickle): arrays as npz members, everything else as JSON


def state_to_npz(state, prefix: str) -> tuple[dict, dict]:
    """``(arrays, json_fields)`` of a solver state NamedTuple."""
    arrays, meta = {}, {}
    for k, v in state._asdict().items():
        if isinstance(v, (np.ndarray, jax.Array)):
            arrays[f"{prefix}{k}"] = np.asarray(v)
        else:
            meta[k] = v
    json.dumps(meta)  # fails loudly for a field that cannot be saved
    return arrays, meta


def state_from_npz(state_type: type, arrays: dict, meta: dict, prefix: str):
    kw = {}
    for k in state_type._fields:
        if f"{prefix}{k}" in arrays:
            kw[k] = np.asarray(arrays[f"{prefix}{k}"])
        elif k in meta:
            v = meta[k]
            kw[k] = tuple(v) if isinstance(v, list) else v
        else:
            raise ValueError(f"the calibration's solver state lacks {k!r} "
                             f"({state_type.__name__})")
    return state_type(**kw)


# ----------------------------------------------------------------------------------------------
# helpers the solvers share


def feature_bank(neutral: np.ndarray, deltas: np.ndarray) -> Databank:
    """The feature points as a databank (the blending solvers read a bank at its feature points
    only, so its 'mesh' is the points, with one triangle of them to satisfy ``Databank``)."""
    m = neutral.shape[0]
    return Databank(jnp.asarray(neutral), jnp.asarray(neutral[None] + deltas),
                    np.array([[0, min(1, m - 1), min(2, m - 1)]]), np.arange(m),
                    tuple(f"f{i}" for i in range(m)), tuple(f"e{i}" for i in range(len(deltas))))


def masked_targets(targets: np.ndarray, neutral: np.ndarray, use: np.ndarray,
                   extra_rows: int = 0) -> np.ndarray:
    """(T, M + extra_rows, 3) targets where markers outside ``use`` sit at the neutral (zero rows
    of a bank whose deltas are zeroed there: the same shapes for every subset of markers, the
    solvers' unmasked fast path when no other value is missing); extra rows are zero."""
    dt = neutral.dtype
    m = targets.shape[1]
    out = np.zeros((targets.shape[0], m + extra_rows, 3), dt)
    for b in host_blocks(targets.shape[0]):
        out[b, :m] = np.where(use[None, :, None], targets[b], neutral[None])
    return out


def coefficients(solution: Solution) -> np.ndarray:
    """The (T, K + E) coefficients of a solution as one writable array: the array that
    ``weights`` and ``corrective`` are views of when they are (no copy), else a new one."""
    w, c = solution.weights, solution.corrective
    if c is None or c.shape[1] == 0:
        return w if w.flags.writeable and w.base is None else np.array(w)
    base = w.base
    if (base is not None and c.base is base and base.ndim == 2 and base.flags.writeable
            and base.shape == (w.shape[0], w.shape[1] + c.shape[1])
            and w.__array_interface__["data"][0] == base.__array_interface__["data"][0]
            and c.__array_interface__["data"][0]
            == base.__array_interface__["data"][0] + w.shape[1] * base.itemsize):
        return base
    out = np.empty((w.shape[0], w.shape[1] + c.shape[1]), np.result_type(w.dtype, c.dtype))
    out[:, :w.shape[1]] = w
    out[:, w.shape[1]:] = c
    return out
