"""``LSQ``: exact bounded least squares on the feature points (the paper's baseline)."""

from __future__ import annotations

import numpy as np

from .._validate import check_option, check_positive
from ..blending import lsq_blend
from ..features import FeaturePoints
from ._base import Solution, Solver, feature_bank, masked_targets

__all__ = ["LSQ"]


class LSQ(Solver):
    """Exact least squares per frame (:func:`~facemocap_jax.lsq_blend`).

    Parameters
    ----------
    constraint : {"convex", "box", "nonneg", "none"}
        Weight constraint: ``"convex"`` (default; whole-face examples, the paper), ``"box"``
        (delta banks such as ICT's 53 shapes: each weight in [0, 1]), ``"nonneg"``, ``"none"``.
    ridge : float >= 0
        Tikhonov weight on ``|w|^2``.
    """

    name = "lsq"
    constraint: str = "convex"
    ridge: float = 0.0

    def __check_init__(self):
        check_option(self.constraint, "constraint", ("none", "convex", "box", "nonneg"))
        check_positive(self.ridge, "ridge", allow_zero=True)

    def solve(self, state, features: FeaturePoints, targets, *, mesh=None,
              progress=None) -> Solution:
        neutral = np.asarray(features.neutral)
        deltas = np.asarray(features.deltas, neutral.dtype)
        use = np.asarray(state.used)
        d = np.where(use[None, :, None], deltas, 0).astype(neutral.dtype)
        res = lsq_blend(feature_bank(neutral, d), masked_targets(targets, neutral, use),
                        constraint=self.constraint, ridge=np.asarray(self.ridge, neutral.dtype),
                        min_markers=0, fixed_chunks=True, devices=mesh, progress=progress)
        w = np.asarray(res.weights)
        return Solution(w, None, np.asarray(res.valid),
                        np.asarray(res.status, np.int32))
