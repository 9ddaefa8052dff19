"""Client-range weights: every coefficient an exported file holds lies in ``[0, 1]``.

Clients clamp blend-shape weights to a slider range: Blender's glTF and USD importers give every
shape key the range ``[0, 1]`` and evaluate a key at its clamped value (a ``-0.04`` on the fcurve
is evaluated as ``0``). The hybrid solver's corrective layer (``corrective:field_<marker>_<axis>``)
has signed coefficients, and any element may go above 1 (a field in mm). Written as they are, the
face a client shows is not the face that was solved.

:func:`client_range` rewrites an animation so that it shows the same face with every coefficient
in ``[0, 1]``. Per basis element ``k`` with coefficients ``c`` (over the take):

* ``0 <= c <= 1`` everywhere: kept as it is (same name, delta and weights; the databank / ARKit
  shapes of a bounded solve always are);
* else its positive part becomes ``<name>_pos`` (delta ``s+ * delta_k``, weights
  ``max(c, 0) / s+``) and its negative part ``<name>_neg`` (delta ``-s- * delta_k``, weights
  ``max(-c, 0) / s-``); a part that is zero over the whole take is left out. (Not ``+`` / ``-``:
  USD tokens and Maya / Unreal names hold only ``[A-Za-z0-9_]``, where both would become
  ``_``.) ``s+`` (``s-``) is the smallest power of two at least the largest positive
  (negative) coefficient: the weights peak in ``(0.5, 1]``, and scaling by a power of two is
  exact in floating point, so ``weights * delta`` is the very
  product ``c * delta_k`` and :func:`merge_client_range` gives back ``c`` and ``delta_k`` bit
  for bit.

``neutral + coefficients @ basis`` is unchanged (to the rounding of a sum with more terms). The
mapping is recorded per client element as its ``source`` element and signed ``scale``:
``c_k = sum of scale[p] * w_p over the parts p of k`` and ``delta_k = basis_p / scale[p]``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..types import Animation, _check_animation

__all__ = ["ClientRange", "client_range", "merge_client_range"]


class ClientRange(NamedTuple):
    """An animation in client range and how its elements map to the source's.

    Attributes
    ----------
    animation : Animation
        Every coefficient in ``[0, 1]``; the same frames as the source animation. The source
        itself when all its coefficients already are in range.
    source : (J',) int64
        The source basis element of each element of ``animation``.
    scale : (J',) float64
        Signed power of two (1 for a kept element): ``animation.basis[p] = scale[p] *
        source.basis[source[p]]`` and ``source.coefficients[:, k] = sum over p with source[p] == k
        of scale[p] * animation.coefficients[:, p]``.
    changed : bool
        Whether any element was rewritten.
    """

    animation: Animation
    source: np.ndarray
    scale: np.ndarray
    changed: bool


def _pow2_at_least(x: float) -> float:
    """The smallest power of two >= ``x`` (``x > 0``)."""
    m, e = np.frexp(x)  # x = m * 2**e, m in [0.5, 1)
    return float(np.ldexp(1.0, int(e) - 1 if m == 0.5 else int(e)))


def _unique(name: str, taken: set[str]) -> str:
    out, i = name, 2
    while out in taken:
        out, i = f"{name}_{i}", i + 1
    taken.add(out)
    return out


def client_range(anim: Animation) -> ClientRange:
    """Rewrite ``anim`` so that every coefficient lies in ``[0, 1]`` and the face is unchanged.

    Parameters
    ----------
    anim : Animation
        Any linear animation (``basis`` (J, V, 3), ``coefficients`` (T, J)); offsets, markers,
        validity, head rotation and units are carried over.

    Returns
    -------
    ClientRange
        ``animation``: the elements whose coefficients are in ``[0, 1]`` over the whole take
        kept as they are; each other element ``name`` replaced, in place, by ``name_pos``
        (its positive part) and / or ``name_neg`` (its negative part), each scaled by a power
        of two so that its weights peak in ``(0.5, 1]`` (module notes). Names stay unique
        (``_2``, ``_3``... is appended to a generated name that is already taken).
        ``source`` / ``scale`` record the mapping (:func:`merge_client_range` reverses it).

    Examples
    --------
    >>> import numpy as np, facemocap_jax as fm
    >>> from facemocap_jax.io._client_range import client_range
    >>> a = fm.Animation(np.zeros((3, 3)), [[0, 1, 2]], np.ones((2, 3, 3)),
    ...                  [[0.5, -0.3], [1.0, 0.2]], 30.0, basis_names=["jaw", "corrective:x"])
    >>> cr = client_range(a)
    >>> cr.animation.basis_names
    ('jaw', 'corrective:x_pos', 'corrective:x_neg')
    >>> np.asarray(cr.animation.coefficients).tolist()
    [[0.5, 0.0, 0.6000000238418579], [1.0, 0.800000011920929, 0.0]]
    >>> cr.scale.tolist()
    [1.0, 0.25, -0.5]
    """
    anim = _check_animation(anim)
    coeff = np.asarray(anim.coefficients)
    j = anim.n_basis
    lo, hi = (coeff.min(axis=0), coeff.max(axis=0)) if j else (np.zeros(0), np.zeros(0))
    bad = (lo < 0) | (hi > 1)
    if not bad.any():
        return ClientRange(anim, np.arange(j, dtype=np.int64), np.ones(j), False)
    basis = np.asarray(anim.basis)
    taken = {n for k, n in enumerate(anim.basis_names) if not bad[k]}
    names, source, scale, cols, deltas = [], [], [], [], []
    for k, name in enumerate(anim.basis_names):
        if not bad[k]:
            parts = [(name, 1.0, coeff[:, k])]
        else:
            parts = []
            for sign, top in ((1.0, float(hi[k])), (-1.0, -float(lo[k]))):
                if top > 0:
                    s = _pow2_at_least(top)
                    w = np.maximum(sign * coeff[:, k], 0) / coeff.dtype.type(s)  # exact
                    parts.append((_unique(name + ("_pos" if sign > 0 else "_neg"), taken),
                                  sign * s, w.astype(coeff.dtype)))
        for n, s, w in parts:
            names.append(n)
            source.append(k)
            scale.append(s)
            cols.append(w)
            deltas.append(basis[k] if s == 1.0 else basis[k] * basis.dtype.type(s))
    out = Animation(anim.neutral, anim.faces, np.stack(deltas), np.stack(cols, axis=1),
                    anim.rate, basis_names=names, valid=anim.valid, markers=anim.markers,
                    solved_markers=anim.solved_markers,
                    marker_names=anim.marker_names if (anim.markers is not None or
                                                       anim.solved_markers is not None) else None,
                    fitness=anim.fitness, status=anim.status, offsets=anim.offsets,
                    head_rotation=anim.head_rotation, units=anim.units)
    return ClientRange(out, np.asarray(source, np.int64), np.asarray(scale, np.float64), True)


def merge_client_range(coefficients: np.ndarray, basis: np.ndarray | None, source, scale,
                       n_source: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The source animation's coefficients (and basis) from client-range ones.

    Parameters
    ----------
    coefficients : (T, J') float
        Client-range weights.
    basis : (J', V, 3) float or None
        Client-range deltas (None: only the coefficients are merged).
    source : (J',) int
        Source element of each client element, each in ``[0, n_source)``; every source element
        has at least one part.
    scale : (J',) float
        Nonzero finite signed scale of each client element.
    n_source : int
        Number of source elements ``J``.

    Returns
    -------
    coefficients : (T, J) float
        Same dtype as given.
    basis : (J, V, 3) float or None
        ``basis[p] / scale[p]`` of each source element's first part.

    Raises
    ------
    ValueError
        ``source`` / ``scale`` do not describe a mapping of ``J'`` client elements onto
        ``n_source`` source elements.
    """
    c = np.asarray(coefficients)
    src = np.asarray(source)
    sc = np.asarray(scale, np.float64)
    jp = c.shape[1] if c.ndim == 2 else -1
    if c.ndim != 2 or src.shape != (jp,) or sc.shape != (jp,):
        raise ValueError(f"coefficients (T, J'), source (J',) and scale (J',) must agree, got "
                         f"{c.shape}, {src.shape} and {sc.shape}")
    if not np.issubdtype(src.dtype, np.integer) or (jp and (src.min() < 0 or
                                                           src.max() >= n_source)):
        raise ValueError(f"source must hold integers in [0, {n_source}), got {src.tolist()[:8]}")
    if not (np.isfinite(sc).all() and (sc != 0).all()):
        raise ValueError(f"scale must be finite and nonzero, got {sc.tolist()[:8]}")
    first = np.full(n_source, -1, np.int64)
    for p in range(jp - 1, -1, -1):
        first[src[p]] = p
    if (first < 0).any():
        raise ValueError(f"source must give every one of the {n_source} source elements a part, "
                         f"element {int(np.argmax(first < 0))} has none")
    out = np.zeros((c.shape[0], n_source), np.float64)
    for p in range(jp):  # one column at a time: no (T, J') float64 copy
        out[:, src[p]] += c[:, p].astype(np.float64) * sc[p]
    merged = None
    if basis is not None:
        b = np.asarray(basis)
        merged = (b[first].astype(np.float64) / sc[first, None, None]).astype(b.dtype)
    return out.astype(c.dtype), merged
