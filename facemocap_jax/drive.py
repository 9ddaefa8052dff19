"""Driving a databank with ARKit curves: :func:`animation_from_curves`.

The inverse of :func:`facemocap_jax.arkit.to_arkit`: ARKit curves (from a Live Link Face CSV,
:func:`facemocap_jax.load_livelink`, or any :class:`~facemocap_jax.arkit.Curves`) become the
shape weights of an :class:`~facemocap_jax.Animation` on the bank's shapes.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from . import arkit
from ._validate import check_instance
from .types import Animation, Databank

__all__ = ["animation_from_curves"]

_HEAD = arkit.LIVELINK_POSE[:3]  # HeadYaw, HeadPitch, HeadRoll


def animation_from_curves(databank: Databank, curves, *, mapping: Mapping | None = None
                          ) -> Animation:
    """An animation of a databank's shapes driven by ARKit curves.

    Parameters
    ----------
    databank : Databank
        A bank whose ``example_names`` map onto ARKit curves (:func:`~facemocap_jax.arkit_map`:
        ARKit-named shapes in any spelling, e.g. ICT-FaceKit's shapes53 bank, or ``mapping``).
        Its shapes are used as deltas: ``frame = neutral + sum_k w_k (examples[k] - neutral)``.
    curves : Curves
        Curves by name: the columns named like ARKit curves (any spelling) are used; an ARKit
        curve the curves lack is 0 (``tongueOut`` and the like are simply not needed when the
        bank has no shape for them). Live Link's pose columns: ``HeadYaw``, ``HeadPitch`` and
        ``HeadRoll`` (radians, :func:`facemocap_jax.arkit.head_matrix`) become the
        animation's ``head_rotation`` when all three are there; the eye angles and any other
        column are ignored.
    mapping : dict, optional
        ``{ARKit curve: [bank shape names]}`` overrides, as in :func:`~facemocap_jax.arkit_map`.

    Returns
    -------
    Animation
        ``neutral`` and ``faces`` of the bank, ``basis`` = its shape deltas (K, V, 3),
        ``basis_names`` = ``example_names``, ``coefficients`` (T, K) = ``curves @
        from_arkit.T`` (every shape of a split curve gets the curve's value; shapes with no
        curve are 0), ``rate`` = ``curves.rate``; every frame valid.

    Raises
    ------
    ValueError
        ``databank`` is not a Databank, its shapes do not map, ``curves`` is not a
        :class:`~facemocap_jax.Curves` with finite (T, N) values, or no column of ``curves``
        is a mapped ARKit curve.
    """
    check_instance(databank, "databank", Databank)
    names, values, rate = arkit.check_curves(curves)
    m = arkit.arkit_map(databank.example_names, mapping)
    cols = arkit.curve_columns(names)
    used = [c for c in cols if m.from_arkit[:, c].any()]
    if not used:
        raise ValueError(f"curves.names holds none of the bank's mapped ARKit curves (got "
                         f"{list(names)[:8]}...); name the columns like ARKit "
                         "('jawOpen', 'JawOpen')")
    full = np.zeros((values.shape[0], len(arkit.NAMES)))
    for c, j in cols.items():
        full[:, c] = values[:, j]
    dt = np.dtype(databank.neutral.dtype)
    weights = (full @ m.from_arkit.T).astype(dt)
    neutral = np.asarray(databank.neutral)
    basis = np.asarray(databank.examples) - neutral[None]
    kw = {}
    if all(h in names for h in _HEAD):
        ypr = np.stack([values[:, names.index(h)] for h in _HEAD], -1)
        kw["head_rotation"] = arkit.head_matrix(ypr).astype(dt)
    return Animation(neutral, databank.faces, basis, weights, rate,
                     basis_names=databank.example_names, **kw)
