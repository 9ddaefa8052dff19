"""``GA``: the paper's steady-state genetic algorithm (Zhu & Lee, section 4.2), as published."""

from __future__ import annotations

import jax
import numpy as np

from .._validate import check_option, check_positive
from ..blending import ga_blend
from ..features import FeaturePoints
from ..types import Status
from ._base import Solution, Solver, feature_bank, masked_targets

__all__ = ["GA"]


class GA(Solver):
    """The paper's genetic algorithm per frame (:func:`~facemocap_jax.ga_blend`).

    Parameters
    ----------
    key : jax PRNG key
        Frame ``t`` of a take uses ``fold_in(key, t)``: the same key gives the same result, bit
        for bit. Required to solve (``fm.evaluate`` fills it per fold from its own ``key``).
    generations : int
        Generations (paper: 70).
    offspring_per_generation : int
        Disjoint tournaments per generation (paper: 1).
    constraint : {"convex", "box"}
        ``"convex"`` (the paper: the population is the K one-hot examples) or ``"box"`` (the
        neutral face added, for delta banks).
    tournament_size : int >= 3
    mutation_scale : float >= 0
        Gaussian mutation of each child (paper: 0, none).
    """

    name = "ga"
    key: jax.Array | None = None
    generations: int = 70
    offspring_per_generation: int = 1
    constraint: str = "convex"
    tournament_size: int = 3
    mutation_scale: float = 0.0

    def __check_init__(self):
        check_positive(self.generations, "generations", integer=True)
        check_positive(self.offspring_per_generation, "offspring_per_generation", integer=True)
        check_option(self.constraint, "constraint", ("convex", "box"))
        check_positive(self.tournament_size, "tournament_size", integer=True)
        check_positive(self.mutation_scale, "mutation_scale", allow_zero=True)

    def check(self) -> None:
        if self.key is None:
            raise ValueError("GA needs a PRNG key: fm.GA(key=jax.random.key(0)), got key=None")

    def solve(self, state, features: FeaturePoints, targets, *, mesh=None,
              progress=None) -> Solution:
        self.check()
        neutral = np.asarray(features.neutral)
        deltas = np.asarray(features.deltas, neutral.dtype)
        use = np.asarray(state.used)
        d = np.where(use[None, :, None], deltas, 0).astype(neutral.dtype)
        res = ga_blend(feature_bank(neutral, d), masked_targets(targets, neutral, use),
                       key=self.key, generations=self.generations,
                       offspring_per_generation=self.offspring_per_generation,
                       constraint=self.constraint, tournament_size=self.tournament_size,
                       mutation_scale=self.mutation_scale, min_markers=0, devices=mesh,
                       progress=progress)
        w = np.asarray(res.weights)
        ok = np.asarray(res.valid)
        return Solution(w, None, ok,
                        np.where(ok, int(Status.ok), np.asarray(res.status)).astype(np.int32))
