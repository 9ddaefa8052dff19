"""Solvers as objects: the settings live on the solver (as in optimistix and lineax).

* :class:`Hybrid` (the default): the regularised blend with a corrective feature-point field,
  its settings cross-validated on the calibration take;
* :class:`LSQ`: exact bounded least squares (the paper's baseline);
* :class:`GA`: the paper's genetic algorithm, exactly as published.

Every solver follows one protocol (:class:`Solver`, in ``_base.py``): ``fit`` once on a
calibration, then ``solve`` chunks of frames into the databank shapes' weights (never scaled)
plus an optional corrective layer. A new solver is one file here and one line in
:data:`SOLVERS` (docs/extending.md).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._validate import float_array
from ..features import FeaturePoints
from ._base import NoState as NoState
from ._base import Solution as Solution
from ._base import Solver as Solver
from ._base import coefficients as coefficients
from ._base import feature_bank as feature_bank
from ._base import masked_targets as masked_targets
from ._base import pose_apply as pose_apply
from ._base import pose_displacement as pose_displacement
from ._base import pose_remove as pose_remove
from ._base import pose_rotation as pose_rotation
from .ga import GA as GA
from .hybrid import RIDGE_GRID as RIDGE_GRID
from .hybrid import SYMMETRY_GRID as SYMMETRY_GRID
from .hybrid import Hybrid as Hybrid
from .hybrid import HybridState as HybridState
from .lsq import LSQ as LSQ

#: Re-exported as ``fm.*``; the helpers for writing a solver (``NoState``, ``feature_bank``,
#: ``masked_targets``, ``check_solver``, ``solver_from_settings``) are ``fm.solvers.*``.
__all__ = ["Solver", "Solution", "Hybrid", "HybridState", "LSQ", "GA", "SOLVERS", "RIDGE_GRID",
           "SYMMETRY_GRID", "MarkerFit", "fit_markers"]

#: The registry: solver name (saved in calibrations) -> class. Add a line for a new solver.
SOLVERS: dict[str, type[Solver]] = {
    "hybrid": Hybrid,
    "lsq": LSQ,
    "ga": GA,
}


def check_solver(solver, name: str = "solver") -> Solver:
    """``solver`` if it is a registered :class:`Solver` instance (default :class:`Hybrid`)."""
    if solver is None:
        return Hybrid()
    if isinstance(solver, type) and issubclass(solver, Solver):
        raise ValueError(f"{name} must be a solver instance such as fm.{solver.__name__}(), got "
                         f"the class {solver.__name__}")
    if not isinstance(solver, Solver):
        hint = ""
        if isinstance(solver, str) and solver in SOLVERS:
            hint = f" (solver={solver!r} is now fm.{SOLVERS[solver].__name__}(...))"
        raise ValueError(f"{name} must be a facemocap_jax solver ({', '.join(c.__name__ for c in SOLVERS.values())}), "
                         f"got {type(solver).__name__}: {solver!r}{hint}")
    if SOLVERS.get(solver.name) is not type(solver):
        raise ValueError(f"{name}: {type(solver).__name__} is not registered in "
                         f"facemocap_jax.solvers.SOLVERS (name {solver.name!r})")
    return solver


def solver_from_settings(name: str, settings: dict) -> Solver:
    """The registered solver ``name`` with ``settings`` (:meth:`Solver.settings`)."""
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; registered: {sorted(SOLVERS)}")
    return SOLVERS[name].from_settings(settings)


class MarkerFit(NamedTuple):
    """A solver fitted and run on feature-point targets (:func:`fit_markers`).

    Attributes
    ----------
    solver : Solver
    state : NamedTuple
        The fitted state (:meth:`Solver.fit`).
    solution : Solution
        Weights, corrective coefficients, valid, status per frame.
    features : FeaturePoints
    """

    solver: Solver
    state: NamedTuple
    solution: Solution
    features: FeaturePoints

    @property
    def weights(self) -> np.ndarray:
        """(T, K) the databank shapes' weights."""
        return self.solution.weights

    def coefficients(self) -> np.ndarray:
        """(T, K + E): the weights, then the corrective layer's coefficients."""
        return coefficients(self.solution)

    def basis(self, deltas, points):
        """``(basis (K + E, Q, 3), corrective names)`` at query points.

        Parameters
        ----------
        deltas : (K, Q, 3) float
            The bank's example deltas at the query points.
        points : (Q, 3) float
            The bank's neutral at the query points.
        """
        q = float_array(points, "points", (None, 3), what="(Q, 3)")
        k = self.solution.weights.shape[1]
        d = float_array(deltas, "deltas", (k, q.shape[0], 3), what=f"({k}, {q.shape[0]}, 3)")
        corr, names = self.solver.corrective(self.state, self.features, np.asarray(q),
                                             np.asarray(d))
        return np.concatenate([np.asarray(d, corr.dtype), corr]), names

    def surface(self, deltas, points, *, posed: bool = True) -> np.ndarray:
        """(T, Q, 3) the solved surface at the query points (``points + coefficients @
        basis``), moved by the solution's ``pose`` when ``posed`` (where the markers are: the
        targets hold the stabilization's error that the pose models)."""
        b, _ = self.basis(deltas, points)
        c = self.coefficients()
        out = np.asarray(points)[None] + np.einsum("tj,jqk->tqk", c, b)
        if posed and self.solution.pose is not None:
            out = pose_apply(self.solution.pose, out).astype(out.dtype)
        return out


def fit_markers(features: FeaturePoints, targets, *, solver: Solver | None = None,
                positions=None) -> MarkerFit:
    """Fit a solver on feature-point targets and solve them (no take, no normalization).

    Parameters
    ----------
    features : FeaturePoints
        The databank at the markers (:func:`~facemocap_jax.feature_points`), M markers.
    targets : (T, M, 3) float
        Marker positions in databank space; NaN = missing; a marker missing in every frame is
        left out.
    solver : Solver, optional
        Default :class:`Hybrid`.
    positions : (M, 3) float, optional
        The markers' neutral positions in the performer's geometry (databank frame); default
        ``features.neutral``.

    Returns
    -------
    MarkerFit
    """
    if not isinstance(features, FeaturePoints):
        raise ValueError(f"features must be a facemocap_jax.FeaturePoints, got "
                         f"{type(features).__name__}")
    solver = check_solver(solver)
    solver.check()
    neutral = np.asarray(features.neutral)
    m = neutral.shape[0]
    t = np.asarray(float_array(targets, "targets", (None, m, 3), what=f"(T, {m}, 3)"),
                   neutral.dtype)
    pos = None if positions is None else np.asarray(
        float_array(positions, "positions", (m, 3), what=f"({m}, 3)"), neutral.dtype)
    state = solver.fit(features, t, pos)
    return MarkerFit(solver, state, solver.solve(state, features, t), features)
