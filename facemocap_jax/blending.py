"""Surface blending (Zhu & Lee, section 4.2): blend, genetic-algorithm and least-squares solvers.

Weight convention
-----------------
One formula evaluates every blend (``Databank`` stores full shapes)::

    blend(w) = neutral + sum_k w_k (examples[k] - neutral)

* Whole-face examples (the paper's bank, ``databank_from_ict(bank="paper25")``): the weights are
  an affine (``constraint="none"``) or convex (``"convex"``: ``w >= 0``, ``sum w = 1``)
  combination; since ``sum w = 1`` the formula equals ``sum_k w_k examples[k]``.
* Delta shapes (ICT's 53 FACS-like shapes, ``bank="shapes53"``): each ``w_k`` in ``[0, 1]`` with
  no sum constraint (``constraint="box"``); ``w = 0`` is the neutral face.

Fitness
-------
Both solvers minimise the same objective: the feature-point error of the blend against the target
marker positions (in databank space). It is reported as the RMS distance over the markers present
in the frame, in the databank's units::

    fitness(w) = sqrt( sum_{m present} |blend(w)[feature_idx[m]] - target[m]|^2 / M_present )

Markers with a NaN coordinate are left out of that frame's fitness. A frame with fewer than
``min_markers`` (default 3) present markers is flagged ``valid=False``; its weights are all zero
(the neutral face under the formula above), its fitness is NaN (flagged, never silent).

The feature map is linear: with ``B = (examples - neutral)[:, feature_idx]`` flattened to (K, 3M),
the features of a blend are ``neutral[feature_idx] + w @ B``, so a fitness evaluation is one small
dot product; ``ga_blend`` evaluates whole generations of a whole take as one GEMM.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._batching import DENSE_CHUNK, frame_mesh, map_frames
from ._checks import check_option, check_positive, float_array, is_concrete
from .types import Databank, Mesh, Status

__all__ = [
    "Databank",
    "GAResult",
    "LSQResult",
    "blend",
    "blend_features",
    "ga_blend",
    "lsq_blend",
    "blend_fitness",
    "databank_from_meshes",
    "databank_from_ict",
    "databank_from_synthetic",
    "PAPER25_RECIPES",
]


# ----------------------------------------------------------------------------------------------
# results


class GAResult(NamedTuple):
    """Result of ``ga_blend``; leading axes ``...`` are the frame axes of the targets.

    Attributes
    ----------
    weights : (..., K) float
        Best individual found (blend weights).
    fitness : (..., ) float
        Its fitness (RMS feature-point distance over present markers); NaN where not ``valid``.
    history : (..., generations) float
        Best-so-far fitness after each generation.
    valid : (...,) bool
        False where the frame had fewer than ``min_markers`` present markers.
    status : (...,) int32
        :class:`~facemocap_jax.Status`: ``ok``, or ``too_few_markers`` (invalid frame).
    """

    weights: Array
    fitness: Array
    history: Array
    valid: Array
    status: Array


class LSQResult(NamedTuple):
    """Result of ``lsq_blend``.

    Attributes
    ----------
    weights : (..., K) float
        Least-squares weights.
    fitness : (...,) float
        RMS feature-point distance over present markers (ridge and temporal_smoothness terms
        excluded); NaN where not ``valid``.
    valid : (...,) bool
        False where the frame had fewer than ``min_markers`` present markers.
    status : (...,) int32
        :class:`~facemocap_jax.Status`: ``ok`` (converged: exact KKT point), ``max_iterations``
        (cap reached: weights feasible, maybe not optimal; valid) or ``too_few_markers``
        (invalid frame).
    iterations : (...,) int32
        Exact (factorising) solves plus active-set iterations used (0 for the closed forms;
        1 for a frame confirmed right after the screening).
    """

    weights: Array
    fitness: Array
    valid: Array
    status: Array
    iterations: Array


# ----------------------------------------------------------------------------------------------
# helpers


def _common_float(a, b):
    """The wider of two float dtypes (explicit, so it holds under strict dtype promotion)."""
    return jnp.dtype(np.promote_types(a, b))


def _check_weights(databank, weights):
    w = float_array(weights, "weights", finite=True, allow_nan=False)
    if w.ndim < 1 or w.shape[-1] != databank.n_examples:
        raise ValueError(f"weights must have shape (..., K) with K = {databank.n_examples}, "
                         f"got {tuple(w.shape)}")
    return w


def _check_databank(databank):
    if not isinstance(databank, Databank):
        raise ValueError(f"databank must be a facemocap_jax.Databank, got "
                         f"{type(databank).__name__}")


def _feature_map(databank: Databank, dtype):
    """(K, 3M) linear feature map and (3M,) neutral features."""
    idx = databank.feature_idx
    n0 = databank.neutral[idx].astype(dtype)  # (M, 3)
    ex = databank.examples[:, idx].astype(dtype)  # (K, M, 3)
    k, m = ex.shape[0], ex.shape[1]
    b = (ex - n0[None]).reshape(k, 3 * m)
    return b, n0.reshape(3 * m)


def _targets(databank, targets, name="targets"):
    """Validate targets -> (T, M, 3) array, squeeze flag, dtype."""
    _check_databank(databank)
    t = float_array(targets, name, finite=True, allow_nan=True)
    m = databank.n_features
    if t.ndim not in (2, 3) or t.shape[-1] != 3 or t.shape[-2] != m:
        raise ValueError(f"{name} must have shape (M, 3) or (T, M, 3) with M = {m} (the "
                         f"databank's feature points), got {tuple(t.shape)}")
    single = t.ndim == 2
    if single:
        t = t[None]
    dtype = _common_float(t.dtype, databank.neutral.dtype)
    t = t.astype(dtype)
    if is_concrete(t):  # implausible samples (e.g. 1e30) are missing markers, not targets
        far = _implausible(databank, np.asarray(t))
        if far.any():  # on the host: no eager op compiled per take length
            t = jnp.asarray(np.where(far[..., None], np.nan, np.asarray(t)).astype(dtype))
    return t, single, dtype


#: A target farther from the databank's feature centroid than this many times the databank's
#: extent (largest neutral-vertex distance from that centroid) is treated as a missing marker.
IMPLAUSIBLE_EXTENT = 100.0


def _implausible(databank, t: np.ndarray) -> np.ndarray:
    """(T, M) True where a target sample is beyond ``IMPLAUSIBLE_EXTENT`` databank extents."""
    n = np.asarray(databank.neutral, np.float64)
    c = n[np.asarray(databank.feature_idx)].mean(0)
    extent = float(np.linalg.norm(n - c, axis=1).max()) or 1.0
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.linalg.norm(t.astype(np.float64) - c, axis=-1)
    return np.isfinite(d) & (d > IMPLAUSIBLE_EXTENT * extent)


def _flag_non_finite(out):
    """Frames whose solve came out non-finite are invalid (``Status.non_finite``), weights 0."""
    if is_concrete(out.weights):  # on the host: no eager op compiled per take length
        w, f, v = (np.asarray(x) for x in (out.weights, out.fitness, out.valid))
        bad = v & ~(np.isfinite(w).all(-1) & np.isfinite(f))
        if not bad.any():
            return out
        st = np.where(bad, int(Status.non_finite), np.asarray(out.status)).astype(np.int32)
        return out._replace(weights=jnp.asarray(np.where(bad[..., None], 0, w).astype(w.dtype)),
                            fitness=jnp.asarray(np.where(bad, np.nan, f).astype(f.dtype)),
                            valid=jnp.asarray(v & ~bad), status=jnp.asarray(st))
    ok = jnp.isfinite(out.weights).all(-1) & jnp.isfinite(out.fitness)
    bad = out.valid & ~ok
    zero = jnp.zeros((), out.weights.dtype)
    return out._replace(
        weights=jnp.where(bad[..., None], zero, out.weights),
        fitness=jnp.where(bad, jnp.full((), jnp.nan, out.fitness.dtype), out.fitness),
        valid=out.valid & ~bad,
        status=jnp.where(bad, jnp.int32(Status.non_finite), out.status).astype(jnp.int32))


def _prepare(databank, t, dtype):
    """Displacements d (T, 3M) with NaN -> 0, mask (T, 3M), present count (T,)."""
    b, n0 = _feature_map(databank, dtype)
    tt, mm = t.shape[0], t.shape[1]
    present = ~jnp.isnan(t).any(axis=-1)  # (T, M)
    flat = t.reshape(tt, 3 * mm)
    m3 = jnp.broadcast_to(present[:, :, None], (tt, mm, 3)).reshape(tt, 3 * mm)
    d = jnp.where(m3, flat - n0[None], jnp.zeros((), dtype))
    return b, d, m3.astype(dtype), present.sum(axis=-1).astype(jnp.int32)


def _rms(sse, count, dtype):
    c = jnp.maximum(count, 1).astype(dtype)
    return jnp.sqrt(jnp.maximum(sse, jnp.zeros((), dtype)) / c)


# ----------------------------------------------------------------------------------------------
# blend


@jax.jit
def _blend_impl(databank, w):
    dtype = _common_float(w.dtype, databank.neutral.dtype)
    k, v = databank.examples.shape[0], databank.neutral.shape[0]
    n = databank.neutral.astype(dtype)
    deltas = (databank.examples.astype(dtype) - n[None]).reshape(k, 3 * v)
    lead = w.shape[:-1]
    flat = w.reshape(-1, k).astype(dtype)
    out = flat @ deltas + n.reshape(1, 3 * v)
    return out.reshape(*lead, v, 3)


def _blend_chunk(offset, databank, w):
    del offset  # frames are independent (the _batching kernel contract)
    return _blend_impl(databank, w)


def blend(databank: Databank, weights: Float[Array, "... K"]) -> Float[Array, "... V 3"]:
    """Blend the databank: ``neutral + sum_k w_k (examples[k] - neutral)``.

    Parameters
    ----------
    databank : Databank
        The example databank (K examples of V vertices).
    weights : (..., K) float
        Blend weights, any leading batch axes (e.g. frames).

    Returns
    -------
    vertices : (..., V, 3) float
        Blended faces; dtype is the common float type of ``weights`` and the databank.
    """
    _check_databank(databank)
    w = _check_weights(databank, weights)
    lead, k = w.shape[:-1], w.shape[-1]
    out = map_frames(_blend_chunk, (databank,), (w.reshape(-1, k),), fill=0.0,
                     chunk=DENSE_CHUNK)  # buckets / fixed chunks of frames (_batching)
    return out.reshape(lead + out.shape[1:])


@jax.jit
def _blend_features_impl(databank, w):
    dtype = _common_float(w.dtype, databank.neutral.dtype)
    b, n0 = _feature_map(databank, dtype)
    k, m = b.shape[0], databank.feature_idx.shape[0]
    lead = w.shape[:-1]
    out = w.reshape(-1, k).astype(dtype) @ b + n0[None]
    return out.reshape(*lead, m, 3)


def _blend_features_chunk(offset, databank, w):
    del offset  # frames are independent (the _batching kernel contract)
    return _blend_features_impl(databank, w)


def blend_features(databank: Databank, weights: Float[Array, "... K"]) -> Float[Array, "... M 3"]:
    """Feature points of a blend only (fast path of ``blend`` for the M markers).

    Parameters
    ----------
    databank : Databank
    weights : (..., K) float

    Returns
    -------
    features : (..., M, 3) float
        ``blend(databank, weights)[..., feature_idx, :]``.
    """
    _check_databank(databank)
    w = _check_weights(databank, weights)
    lead, k = w.shape[:-1], w.shape[-1]
    out = map_frames(_blend_features_chunk, (databank,), (w.reshape(-1, k),), fill=0.0)
    return out.reshape(lead + out.shape[1:])


@jax.jit
def _fitness_impl(databank, w, t):
    dtype = t.dtype
    b, d, m3, count = _prepare(databank, t, dtype)
    r = (w.astype(dtype) @ b - d) * m3
    return _rms((r * r).sum(-1), count, dtype)


def blend_fitness(databank: Databank, weights, targets) -> Float[Array, ...]:
    """The solvers' fitness: RMS feature-point distance over present (non-NaN) markers.

    Parameters
    ----------
    databank : Databank
    weights : (K,) or (T, K) float
    targets : (M, 3) or (T, M, 3) float, NaN = missing marker

    Returns
    -------
    fitness : () or (T,) float
        0 for a frame with no present marker.
    """
    t, single, dtype = _targets(databank, targets)
    w = float_array(weights, "weights")
    k = databank.n_examples
    if w.shape != ((k,) if single else (t.shape[0], k)):
        raise ValueError(f"weights must have shape {((k,) if single else (t.shape[0], k))}, "
                         f"got {tuple(w.shape)}")
    out = _fitness_impl(databank, w.reshape(-1, k).astype(dtype), t)
    return out[0] if single else out


# ----------------------------------------------------------------------------------------------
# genetic algorithm

#: Frames per GA chunk: every take runs in chunks of this size (the fastest per frame on the CPU,
#: where larger chunks fall out of cache), so padding and chunking never change a bit.
_GA_CHUNK = 256


def _maybe_nonzero(value, arr, name) -> bool:
    """Static switch for an optional term: False only when the value is known to be 0.

    Python numbers and concrete arrays are checked (>= 0, finite); a traced value turns the
    term on (it may be non-zero)."""
    if isinstance(value, (int, float, np.number)) or (is_concrete(arr) and not
                                                      isinstance(arr, jax.core.Tracer)):
        try:
            v = float(value) if isinstance(value, (int, float, np.number)) else float(arr)
        except Exception:  # concrete-looking but not convertible: treat as traced
            return True
        check_positive(v, name, allow_zero=True)
        return v != 0.0
    return True


def _distinct(u, p):
    """Map uniforms u (..., J) to J distinct ints in [0, p) (sequential draw without replacement).

    Draw j picks r uniformly among the p - j unused ids: r is shifted past every already chosen
    id <= it, scanning them in increasing order; the chosen ids are kept sorted by an insertion
    network of min/max (no sort op: XLA CPU sorts are slow on many tiny rows).
    """
    j_total = u.shape[-1]
    chosen, srt = [], []
    for j in range(j_total):
        r = jnp.floor(u[..., j] * (p - j)).astype(jnp.int32)
        r = jnp.minimum(r, p - j - 1)
        for c in srt:
            r = r + (r >= c).astype(jnp.int32)
        chosen.append(r)
        if not srt:
            srt = [r]
        else:
            new = [jnp.minimum(srt[0], r)]
            for i in range(1, len(srt)):
                new.append(jnp.maximum(srt[i - 1], jnp.minimum(srt[i], r)))
            new.append(jnp.maximum(srt[-1], r))
            srt = new
    return jnp.stack(chosen, axis=-1)


def _distinct_perm(u):
    """J distinct ints in [0, P) from uniforms u (..., P): the first J of their argsort."""
    return jnp.argsort(u, axis=-1).astype(jnp.int32)


def _project_simplex(v, iterations: int = 40):
    """Euclidean projection of rows of v (..., K) onto the probability simplex.

    ``max(v - theta, 0)`` with ``theta`` found by bisection on ``sum = 1`` (no sort op), then
    made exact on the support found: ``theta = (sum_{v > theta} v - 1) / |support|``.
    """
    one = jnp.ones((), v.dtype)
    lo = jnp.min(v, axis=-1, keepdims=True) - one
    hi = jnp.max(v, axis=-1, keepdims=True)

    def body(_, lh):
        lo, hi = lh
        mid = 0.5 * (lo + hi)
        s = jnp.maximum(v - mid, jnp.zeros((), v.dtype)).sum(-1, keepdims=True)
        big = s > one
        return jnp.where(big, mid, lo), jnp.where(big, hi, mid)

    lo, hi = jax.lax.fori_loop(0, iterations, body, (lo, hi))
    sup = v > lo
    cnt = jnp.maximum(sup.sum(-1, keepdims=True), 1).astype(v.dtype)
    theta = (jnp.where(sup, v, jnp.zeros((), v.dtype)).sum(-1, keepdims=True) - one) / cnt
    return jnp.maximum(v - theta, jnp.zeros((), v.dtype))


def _project(w, constraint):
    if constraint == "convex":
        return _project_simplex(w)
    return jnp.clip(w, jnp.zeros((), w.dtype), jnp.ones((), w.dtype))


@partial(jax.jit, static_argnames=("generations", "tournament_size", "offspring_per_generation",
                                   "constraint", "mutation", "impl", "fold"))
def _ga_impl(offset, databank, pop0, key_data, mutation_scale, min_markers, t, pop_t=None, *,
             generations, tournament_size, offspring_per_generation, constraint, mutation, impl,
             fold):
    """One chunk of frames (the _batching kernel contract): frame ``i`` of the chunk is frame
    ``offset + i`` of the take and draws from ``fold_in(key, offset + i)`` (``fold``), or from
    ``key`` itself (a single frame). ``pop_t``: per-frame populations (T, P, K), else ``pop0``."""
    dtype = t.dtype
    b, d, m3, count = _prepare(databank, t, dtype)
    tt = t.shape[0]
    if pop_t is not None:
        pop0 = pop_t
    p, k = pop0.shape[-2], pop0.shape[-1]
    key = jax.random.wrap_key_data(key_data, impl=impl)
    if fold:
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(
            offset + jnp.arange(tt, dtype=jnp.int32))
    else:
        keys = jax.vmap(lambda _: key)(jnp.arange(tt))
    n, ts = offspring_per_generation, tournament_size

    def draws(key):
        k1, k2 = jax.random.split(key)
        u = jax.random.uniform(k1, (generations, n * ts + n), dtype=dtype)
        z = (jax.random.normal(k2, (generations, n, k), dtype=dtype) if mutation
             else jnp.zeros((generations, n, 0), dtype))
        return u, z

    u, z = jax.vmap(draws)(keys)  # (T, G, n*ts+n), (T, G, n, K|0)
    idx = _distinct(u[..., : n * ts], p).reshape(tt, generations, n, ts)
    mix = u[..., n * ts:]  # (T, G, n)

    def sse(w):  # w (T, J, K) -> (T, J)
        r = (jnp.einsum("tjk,kc->tjc", w, b) - d[:, None]) * m3[:, None]
        return (r * r).sum(-1)

    pop = jnp.broadcast_to(pop0, (tt, p, k)) if pop0.ndim == 2 else pop0
    fit = sse(pop)
    best = jnp.argmin(fit, axis=-1)
    best_w = jnp.take_along_axis(pop, best[:, None, None], axis=1)[:, 0]
    best_f = jnp.take_along_axis(fit, best[:, None], axis=1)[:, 0]

    def step(carry, xs):
        pop, fit, best_w, best_f = carry
        ix, a, zz = xs  # (T, n, ts), (T, n), (T, n, K|0)
        fsel = jnp.take_along_axis(fit, ix.reshape(tt, n * ts), axis=1).reshape(tt, n, ts)
        # rank by reductions (no sort op): best, second best, worst of each tournament
        inf = jnp.full((), jnp.inf, dtype)
        pos = jnp.arange(ts, dtype=jnp.int32)[None, None]
        i1 = jnp.argmin(fsel, axis=-1).astype(jnp.int32)
        i2 = jnp.argmin(jnp.where(pos == i1[..., None], inf, fsel), axis=-1).astype(jnp.int32)
        i3 = jnp.argmax(jnp.where((pos == i1[..., None]) | (pos == i2[..., None]), -inf, fsel),
                        axis=-1).astype(jnp.int32)
        pick = lambda i: jnp.take_along_axis(ix, i[..., None], axis=-1)[..., 0]  # noqa: E731
        ranked = (pick(i1), pick(i2), pick(i3))
        w1 = jnp.take_along_axis(pop, ranked[0][..., None], axis=1)
        w2 = jnp.take_along_axis(pop, ranked[1][..., None], axis=1)
        child = a[..., None] * w1 + (jnp.ones((), dtype) - a[..., None]) * w2
        if mutation:
            child = _project(child + mutation_scale * zz, constraint)
        cf = sse(child)  # (T, n)
        loser = ranked[2]  # (T, n)
        onehot = loser[..., None] == jnp.arange(p, dtype=jnp.int32)[None, None]  # (T, n, P)
        hit = onehot.any(axis=1)  # (T, P)
        src = jnp.argmax(onehot, axis=1)  # (T, P) which child goes there
        new_w = jnp.take_along_axis(child, src[..., None], axis=1)
        new_f = jnp.take_along_axis(cf, src, axis=1)
        pop = jnp.where(hit[..., None], new_w, pop)
        fit = jnp.where(hit, new_f, fit)
        cb = jnp.argmin(cf, axis=-1)
        cbf = jnp.take_along_axis(cf, cb[:, None], axis=1)[:, 0]
        cbw = jnp.take_along_axis(child, cb[:, None, None], axis=1)[:, 0]
        better = cbf < best_f
        best_w = jnp.where(better[:, None], cbw, best_w)
        best_f = jnp.where(better, cbf, best_f)
        return (pop, fit, best_w, best_f), best_f

    xs = (jnp.moveaxis(idx, 1, 0), jnp.moveaxis(mix, 1, 0), jnp.moveaxis(z, 1, 0))
    (_, _, best_w, best_f), hist = jax.lax.scan(step, (pop, fit, best_w, best_f), xs)
    valid = count >= min_markers
    nan = jnp.full((), jnp.nan, dtype)
    weights = jnp.where(valid[:, None], best_w, jnp.zeros((), dtype))
    fitness = jnp.where(valid, _rms(best_f, count, dtype), nan)
    history = jnp.where(valid[:, None], _rms(hist.T, count[:, None], dtype), nan)
    status = jnp.where(valid, Status.ok, Status.too_few_markers).astype(jnp.int32)
    return GAResult(weights, fitness, history, valid, status)


def ga_blend(databank: Databank, targets, *, key, generations: int = 70,
             tournament_size: int = 3, offspring_per_generation: int = 1,
             constraint: str = "convex", mutation_scale=0.0, extra_individuals=None,
             min_markers: int = 3, devices=None, mesh=None) -> GAResult:
    """Blend weights by the paper's steady-state genetic algorithm (Zhu & Lee, section 4.2).

    Paper mode (the defaults): the initial population is the K databank examples (one-hot
    weights). Each generation draws ``tournament_size`` *distinct* individuals at random; the
    worst of them (by fitness) is replaced by the arithmetic crossover of the two best,
    ``child = a w1 + (1 - a) w2`` with ``a ~ U(0, 1)``, so every individual stays a convex
    combination of examples. The best individual over all generations is returned.

    Fitness is the RMS feature-point distance over present markers (module docstring).
    The paper's settings are a weak search (70 evaluations for 25 unknowns): the result barely
    improves on the best single example; see docs/blending.md. Stronger, documented options:
    more ``generations``, ``offspring_per_generation > 1`` (disjoint tournaments in parallel,
    ``offspring_per_generation * tournament_size <= P``), Gaussian ``mutation_scale`` (child
    projected back onto the constraint set) and ``extra_individuals`` (e.g. least-squares seeds).

    Parameters
    ----------
    databank : Databank
        K examples, M feature points.
    targets : (M, 3) or (T, M, 3) float
        Target feature-point positions in databank space; NaN marks a missing marker.
    key : jax.random.key
        Keyword-only PRNG key. Frame ``t`` of a (T, M, 3) call uses
        ``jax.random.fold_in(key, t)``; a single (M, 3) frame uses ``key`` itself. The same key
        gives the same answer, bit for bit, however the take is padded or chunked: frames run in
        chunks of 256 (the last one padded with missing frames), so any take length reuses one
        compilation.
    generations : int
        Number of generations (each evaluates ``offspring_per_generation`` children).
    tournament_size : int, >= 3
        Individuals per tournament.
    offspring_per_generation : int
        Disjoint tournaments run in parallel per generation (1 = the paper).
    constraint : {"convex", "box"}
        ``"convex"``: the population is the K one-hot examples (whole-face bank).
        ``"box"`` (delta bank): the all-zero individual (the neutral face) is added to the
        population, so crossovers span ``{w >= 0, sum w <= 1}``; with mutation each weight is
        clipped to [0, 1].
    mutation_scale : float
        Standard deviation of a Gaussian mutation added to each child (0 = the paper: none).
    extra_individuals : (E, K) or (T, E, K) float, optional
        Added to the initial population (e.g. least-squares solutions as seeds).
    min_markers : int
        Frames with fewer present markers are flagged invalid (weights 0, fitness NaN).
    devices : int or sequence of jax.Device, optional
        Shard the frames over these devices (a count of local devices, or the devices); each
        device runs the one-device program on its own chunks, so the result is the same bit for
        bit. See docs/scaling.md.
    mesh : jax.sharding.Mesh, optional
        Instead of ``devices``: a 1-D mesh.

    Returns
    -------
    GAResult
        ``weights (..., K)``, ``fitness (...)``, ``history (..., generations)``, ``valid (...)``,
        ``status (...)``;
        ``...`` is ``()`` for (M, 3) targets and ``(T,)`` for (T, M, 3).
    """
    t, single, dtype = _targets(databank, targets)
    generations = check_positive(generations, "generations", integer=True)
    tournament_size = check_positive(tournament_size, "tournament_size", integer=True)
    if tournament_size < 3:
        raise ValueError(f"tournament_size must be >= 3 (two winners and one loser), "
                         f"got {tournament_size}")
    offspring_per_generation = check_positive(offspring_per_generation,
                                              "offspring_per_generation", integer=True)
    check_option(constraint, "constraint", ("convex", "box"))
    min_markers = check_positive(min_markers, "min_markers", integer=True, allow_zero=True)
    k = databank.n_examples
    pop0 = jnp.eye(k, dtype=dtype)
    if constraint == "box":
        pop0 = jnp.concatenate([pop0, jnp.zeros((1, k), dtype)], axis=0)
    tt = t.shape[0]
    if extra_individuals is not None:
        e = float_array(extra_individuals, "extra_individuals", finite=True, allow_nan=False)
        if e.ndim == 2 and e.shape[1] == k:
            pop0 = jnp.concatenate([pop0, e.astype(dtype)], axis=0)
        elif e.ndim == 3 and e.shape[0] == tt and e.shape[2] == k:
            pop0 = np.concatenate([np.broadcast_to(np.asarray(pop0), (tt,) + pop0.shape),
                                   np.asarray(e.astype(dtype))], axis=1)  # host: any T
        else:
            raise ValueError(f"extra_individuals must have shape (E, {k}) or ({tt}, E, {k}), "
                             f"got {tuple(e.shape)}")
    p = pop0.shape[-2]
    if offspring_per_generation * tournament_size > p:
        raise ValueError(
            f"offspring_per_generation * tournament_size must be <= the population size {p} "
            f"(disjoint tournaments), got {offspring_per_generation} * {tournament_size}")
    try:
        kk = jnp.asarray(key)
        if not jax.dtypes.issubdtype(kk.dtype, jax.dtypes.prng_key):
            kk = jax.random.wrap_key_data(kk)
        if kk.shape != ():
            raise ValueError(f"one key, got shape {kk.shape}")
        impl, key_data = str(jax.random.key_impl(kk)), jax.random.key_data(kk)
    except Exception as err:
        raise ValueError(f"key must be a jax.random.key, got {type(key).__name__}: {err}") \
            from None
    ms = float_array(mutation_scale, "mutation_scale")
    if ms.ndim != 0:
        raise ValueError(f"mutation_scale must be a scalar, got shape {tuple(ms.shape)}")
    mutation = _maybe_nonzero(mutation_scale, ms, "mutation_scale")
    # fixed chunks of _GA_CHUNK frames for every take (_batching), frame keys from their index
    per_frame = pop0.ndim == 3
    out = map_frames(
        _ga_impl, (databank, None if per_frame else pop0, key_data, ms.astype(dtype),
                   jnp.asarray(min_markers, jnp.int32)),
        (t, pop0) if per_frame else (t,), fill=(np.nan, 0.0), chunk=_GA_CHUNK, fixed=True,
        mesh=frame_mesh(devices, mesh),
        static=dict(generations=generations, tournament_size=tournament_size,
                    offspring_per_generation=offspring_per_generation, constraint=constraint,
                    mutation=mutation, impl=impl, fold=not single))
    out = _flag_non_finite(out)
    if single:
        out = GAResult(*(x[0] for x in out))
    return out


# ----------------------------------------------------------------------------------------------
# least squares


# ----------------------------------------------------------------------------------------------
# small SPD solves in plain XLA ops: no LAPACK on the per-frame path


def _cholesky1(a):
    """Lower Cholesky factor of one SPD (K, K) matrix by a right-looking column loop.

    Plain XLA ops (a ``lax.fori_loop`` of rank-one updates), never jaxlib's LAPACK kernel:
    batched over frames, ``jax.scipy.linalg.cho_factor`` splits the batch over XLA's intra-op
    thread pool from inside a pool thread (``ParallelBatchMap``), and in jaxlib 0.10.2 two such
    calls can deadlock the pool (the process hangs at 0% CPU: issue 12). Where the matrix is not
    positive definite in floating point the factor is NaN from the failing column on.
    """
    k = a.shape[-1]
    idx = jnp.arange(k)
    zero = jnp.zeros((), a.dtype)

    def column(j, m):
        d = jnp.sqrt(m[j, j])
        below = jnp.where(idx > j, m[:, j] / d, zero)
        m = m - below[:, None] * below[None, :]
        col = jnp.where(idx == j, d, below)
        return jnp.where(idx[None, :] == j, col[:, None], m)

    return jnp.tril(jax.lax.fori_loop(0, k, column, a))


def _chol_solve1(l, b):
    """Solve ``L L' x = b`` (b (K, n)) by forward and back substitution in plain ops."""
    k = l.shape[-1]

    def forward(i, y):
        return y.at[i].set((b[i] - l[i] @ y) / l[i, i])

    y = jax.lax.fori_loop(0, k, forward, jnp.zeros_like(b))

    def backward(r, x):
        i = k - 1 - r
        return x.at[i].set((y[i] - l[:, i] @ x) / l[i, i])

    return jax.lax.fori_loop(0, k, backward, jnp.zeros_like(b))


#: (..., K, K) -> (..., K, K) and ((..., K, K), (..., K, n)) -> (..., K, n), any batch axes.
_cholesky = jnp.vectorize(_cholesky1, signature="(k,k)->(k,k)")
_chol_solve = jnp.vectorize(_chol_solve1, signature="(k,k),(k,n)->(k,n)")


#: Multiplier tolerance (in eps) of the screening acceptance and of the fast phase; the exact
#: phase confirms at 100 eps. A tighter target than the confirmation makes the fast phase
#: release bounds whose multipliers are small but above the rounding level.
_TIGHT = 10


def _multiplier(grad, free, a, use_eq):
    """Least-squares multiplier of ``a'v = 1`` from the free gradient: ``grad_F + nu a_F ~ 0``.

    Computed from the gradient at the point itself (not from the Newton system), so the KKT
    test below does not trust a step solved on a nearly singular free block.
    """
    zero = jnp.zeros((), grad.dtype)
    if not use_eq:
        return jnp.zeros(grad.shape[:-1], grad.dtype)
    af = jnp.where(free, a, zero)
    den = (af * af).sum(-1)
    num = -(af * grad).sum(-1)
    return jnp.where(den > zero, num / jnp.where(den > zero, den, 1), zero)


def _kkt_violation(h, habs, v, g, a, free, atlo, athi, use_eq, factor):
    """KKT test of a feasible point: (largest bound-multiplier violation per frame, index, free
    block stationary). Multipliers and the stationarity residual are computed from
    ``H v - g`` at ``v`` (to ``factor`` eps of the terms summed), with the equality multiplier
    from :func:`_multiplier`; with ``use_eq`` "stationary" also needs ``a'v = 1`` to the same
    tolerance. ``h`` (K, K) or (T, K, K), v (..., K)."""
    inf = jnp.full((), jnp.inf, v.dtype)
    gr = _mv(h, v) - g if v.ndim == 2 else h @ v - g
    nu = _multiplier(gr, free, a, use_eq)
    nua = nu[..., None] * a
    grn = gr + nua
    tol = _kkt_tol(habs, v, g, nua, factor)
    viol = jnp.where(atlo, -grn - tol, jnp.where(athi, grn - tol, -inf))
    stationary = jnp.all(jnp.where(free, jnp.abs(grn) <= tol, True), axis=-1)
    if use_eq:  # primal feasibility of a'v = 1 (the bounds hold by construction)
        av = (a * v).sum(-1)
        eps = jnp.finfo(v.dtype).eps
        stationary = stationary & (jnp.abs(av - 1) <= factor * eps * ((jnp.abs(a * v)).sum(-1)
                                                                      + 1))
    r = jnp.argmax(viol, axis=-1)
    return jnp.max(viol, axis=-1), r, stationary


def _step_and_release(w, p, free, lo, hi, atlo, athi, h, habs, g, a, use_eq, factor):
    """One primal active-set move shared by both phases.

    Takes the largest feasible step along ``p`` (the free block's Newton direction); if a bound
    blocks it, that variable j goes onto the bound. Otherwise the new point is tested against
    the KKT conditions (:func:`_kkt_violation` at ``factor`` eps): if the free block is not yet
    stationary (the step was solved on a nearly singular block) the next iteration refines it
    by another Newton step; if it is, the active bound whose multiplier most violates the sign
    condition is released (variable r). Returns ``(w_new, atlo_new, athi_new, j, r, blocked,
    optimal, release)``.
    """
    dtype = w.dtype
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    inf = jnp.full((), jnp.inf, dtype)
    idx = jnp.arange(w.shape[0])
    neg = free & (p < zero)
    pos = free & (p > zero)
    alo = jnp.where(neg, (lo - w) / jnp.where(neg, p, -one), inf)
    ahi = jnp.where(pos, (hi - w) / jnp.where(pos, p, one), inf)
    amin = jnp.minimum(alo, ahi)
    j = jnp.argmin(amin)
    alpha = jnp.clip(amin[j], zero, one)
    blocked = amin[j] < one
    w_new = w + alpha * p
    # blocked: put variable j on its bound
    to_lo = blocked & (alo[j] <= ahi[j])
    to_hi = blocked & ~(alo[j] <= ahi[j])
    onej = idx == j
    w_new = jnp.where(onej & to_lo, lo, jnp.where(onej & to_hi, hi, w_new))
    w_new = jnp.clip(w_new, lo, hi)
    atlo_n = atlo | (onej & to_lo)
    athi_n = athi | (onej & to_hi)
    # at the new point: multipliers of the active bounds (> 0 violation means release) and the
    # stationarity of the free block
    viol, r, stationary = _kkt_violation(h, habs, w_new, g, a, ~(atlo_n | athi_n), atlo_n,
                                         athi_n, use_eq, factor)
    opt = (viol <= zero) & stationary
    release = (~blocked) & stationary & ~opt
    onr = idx == r
    atlo_n = jnp.where(release & onr, False, atlo_n)
    athi_n = jnp.where(release & onr, False, athi_n)
    return w_new, atlo_n, athi_n, j, r, blocked, opt, release


def _kkt_tol(habs, w, g, nua, factor=100):
    """Per-variable tolerance of a bound multiplier: ``factor`` eps times the smaller of the frame's
    scale and the magnitude of the terms summed into the gradient ``H w - g + nu a`` (its
    rounding error scale)."""
    eps = jnp.finfo(w.dtype).eps
    one = jnp.ones((), w.dtype)
    # the frame's scale: max |g| + max diag(H) + 1 (the test of the first implementation)
    scale = (jnp.max(jnp.abs(g), axis=-1)
             + jnp.max(jnp.diagonal(habs, axis1=-2, axis2=-1), axis=-1) + one)[..., None]
    terms = _mv(habs, jnp.abs(w)) + jnp.abs(g) + jnp.abs(nua)
    return factor * eps * jnp.minimum(terms, scale) + jnp.finfo(w.dtype).tiny


def _active_set(h, g, lo, hi, a, use_eq, w0, atlo0, athi0, max_iter):
    """Primal active-set QP for one frame: min 0.5 w'Hw - g'w, lo <= w <= hi, (a'w = 1).

    Starts from a feasible ``w0`` with the bounds in ``atlo0`` active; each iteration solves the
    equality-constrained problem on the free set by a (K+1) KKT system, steps to it or to the
    first blocking bound (which becomes active), and at a stationary point releases the bound
    with the most negative multiplier (Lawson-Hanson style). Returns w, iterations, converged.
    """
    k = h.shape[0]
    dtype = h.dtype
    habs = jnp.abs(h)
    eye = jnp.eye(k, dtype=dtype)
    zero = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)

    def kkt(w, atlo, athi):
        free = ~(atlo | athi)
        gr = h @ w - g
        ff = free[:, None] & free[None, :]
        hk = jnp.where(ff, h, eye)  # SPD: free block of H, identity elsewhere
        rhs = jnp.where(free, -gr, zero)
        chol = _cholesky(hk)
        if use_eq:  # the step also restores a'(w + p) = 1 where rounding moved w off it
            af = jnp.where(free, a, zero)
            x = _chol_solve(chol, jnp.stack([rhs, af], axis=1))
            den = af @ x[:, 1]
            r0 = one - a @ w
            nu = jnp.where(den > zero, (af @ x[:, 0] - r0) / jnp.where(den > zero, den, one),
                           zero)
            p = x[:, 0] - nu * x[:, 1]
        else:
            p = _chol_solve(chol, rhs[:, None])[:, 0]
            nu = zero
        return free, gr, jnp.where(free, p, zero), nu

    def cond(state):
        _, _, _, it, done = state
        return (~done) & (it < max_iter)

    def body(state):
        w, atlo, athi, it, _ = state
        free, gr, p, nu = kkt(w, atlo, athi)
        bad = ~jnp.isfinite(p).all()  # the free block's Cholesky broke down (not PD in float)
        p = jnp.where(bad, zero, p)
        # largest feasible step along p
        w_new, atlo_n, athi_n, j, r, blocked, opt, release = _step_and_release(
            w, p, free, lo, hi, atlo, athi, h, habs, g, a, use_eq, 100)
        done = (~blocked) & opt & ~bad
        return w_new, atlo_n, athi_n, jnp.where(bad, max_iter, it + 1), done

    state = (w0, atlo0, athi0, jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    w, atlo, athi, it, done = jax.lax.while_loop(cond, body, state)
    return w, it, done, atlo, athi


def _active_set_fast(h, g, lo, hi, a, use_eq, w0, atlo0, athi0, max_iter):
    """The same active-set iteration with O(K^2) updates of the free-set inverse.

    ``minv`` is ``inv(H_FF)`` embedded in a K x K zero matrix. Fixing variable j on a bound is a
    rank-one downdate, freeing variable r a bordering update through its Schur complement, so
    one iteration costs a few matrix-vector products instead of a Cholesky factorisation. The
    inverse can drift in float32 on badly conditioned banks, so the result only seeds the exact
    (re-factorising) ``_active_set``, which then usually confirms it in one or two iterations.
    """
    k = h.shape[0]
    dtype = h.dtype
    habs = jnp.abs(h)
    eps = jnp.finfo(dtype).eps
    eye = jnp.eye(k, dtype=dtype)
    zero = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)
    ar = jnp.arange(k)
    free0 = ~(atlo0 | athi0)
    ff = free0[:, None] & free0[None, :]
    hk = jnp.where(ff, h, eye)
    minv0 = jnp.where(ff, _chol_solve(
        _cholesky(hk), eye), zero)

    def cond(state):
        return (~state[4]) & (state[3] < max_iter)

    def body(state):
        w, atlo, athi, it, _, minv = state
        free = ~(atlo | athi)
        gr = h @ w - g
        x1 = minv @ jnp.where(free, -gr, zero)
        if use_eq:
            af = jnp.where(free, a, zero)
            x2 = minv @ af
            den = af @ x2
            r0 = one - a @ w  # restore a'(w + p) = 1 (the drifting inverse moves w off it)
            nu = jnp.where(den > zero, (af @ x1 - r0) / jnp.where(den > zero, den, one), zero)
            p = jnp.where(free, x1 - nu * x2, zero)
        else:
            nu = zero
            p = jnp.where(free, x1, zero)
        bad = ~(jnp.isfinite(p).all() & jnp.isfinite(nu))  # drifted inverse: stop here
        p = jnp.where(bad, zero, p)
        nu = jnp.where(bad, zero, nu)
        w_new, atlo_n, athi_n, j, r, blocked, opt, release = _step_and_release(
            w, p, free, lo, hi, atlo, athi, h, habs, g, a, use_eq, _TIGHT)
        onr = ar == r
        # downdate (j fixed): minv - minv[:, j] minv[j, :] / minv[j, j]
        mj = minv[:, j]
        mjj = jnp.where(mj[j] != zero, mj[j], one)
        # update (r freed): minv + v v' / schur, v = minv h[:, r] - e_r
        u = minv @ h[:, r]
        schur = h[r, r] - h[r] @ u
        schur = jnp.where(schur > eps * h[r, r], schur, eps * h[r, r] + eps)
        v = u - onr.astype(dtype)
        # one rank-one change per iteration (or none)
        x = jnp.where(blocked, mj, v)
        c = jnp.where(blocked, -one / mjj, jnp.where(release, one / schur, zero))
        minv = minv + c * jnp.outer(x, x)
        # done at an optimum, or where the free block is not yet stationary: refining it
        # with the drifting inverse could diverge, the exact phase does it
        done = ((~blocked) & ~release) | bad
        keep = lambda old, new: jnp.where(bad, old, new)  # noqa: E731
        return (keep(w, w_new), keep(atlo, atlo_n), keep(athi, athi_n), it + 1, done,
                minv)

    state = (w0, atlo0, athi0, jnp.zeros((), jnp.int32), jnp.zeros((), bool), minv0)
    w, atlo, athi, it, _, _ = jax.lax.while_loop(cond, body, state)
    return w, atlo, athi, it


#: Frames per batch of the exact active-set fallback in ``_bounded_qp`` (compacted).
_FALLBACK_CHUNK = 64
#: ADMM penalty of the screening phase, relative to the unit diagonal of the scaled Hessian.
_SCREEN_RHO = {False: 0.1, True: 3.0}


def _mv(m, x):
    """Rows of x (T, K) times the symmetric m: (K, K) shared (one GEMM) or (T, K, K) per frame."""
    if m.ndim == 2:
        return x @ m
    return jnp.einsum("tkl,tl->tk", m, x)


def _bounded_qp(h, g, lo, hi, a, v0, atlo0, athi0, *, use_eq, max_iter, screen):
    """Exact bounded QPs for all frames: min 0.5 v'Hv - g'v, lo <= v <= hi (, a'v = 1).

    ``h`` is (K, K) when shared by all frames (no marker missing), else (T, K, K).

    1. Screening (``screen`` > 0 iterations): ADMM on all frames at once, the linear step with
       the one factorised ``(H + rho I)^-1`` (a GEMM per iteration when H is shared), the
       projection a clip; its bounds at the end are a guess of each frame's active set.
    2. One exact solve per frame on the guessed free set (batched masked Cholesky, a Newton
       step from the screened point) and a KKT check: primal feasibility and the sign of the
       bound multipliers to ``100 eps`` (the same test as ``_active_set``). Frames that pass
       are exact optima.
    3. The other frames (all of them when ``screen == 0``) continue from a feasible point in
       the exact primal active-set method (``_active_set_fast`` then ``_active_set``),
       compacted into batches of ``_FALLBACK_CHUNK`` frames so that the loop runs only as long
       as the slowest frame of each batch.

    Returns v (T, K), iterations (T,) int32 (exact factorising solves + active-set
    iterations; the screening iterations are the same for every frame and not counted) and
    converged (T,) bool.
    """
    tt, k = g.shape
    dtype = g.dtype
    zero = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)
    eye = jnp.eye(k, dtype=dtype)
    shared = h.ndim == 2
    if screen > 0:
        rho = jnp.asarray(_SCREEN_RHO[use_eq], dtype)
        if shared:
            minv = _chol_solve(
                _cholesky(h + rho * eye), eye)
        else:
            minv = jax.vmap(lambda hh: _chol_solve(
                _cholesky(hh + rho * eye), eye))(h)
        if use_eq:
            mia = _mv(minv, a)  # (T, K)
            den = (a * mia).sum(1, keepdims=True)
        relax = jnp.asarray(1.6, dtype)  # over-relaxation

        def admm(_, zu):
            z, u = zu
            x = _mv(minv, g + rho * (z - u))
            if use_eq:
                x = x - (((a * x).sum(1, keepdims=True) - one) / den) * mia
            xr = relax * x + (one - relax) * z
            zn = jnp.clip(xr + u, lo, hi)
            return zn, u + xr - zn

        z, _ = jax.lax.fori_loop(0, screen, admm, (v0, jnp.zeros_like(v0)))
        atlo = z <= lo
        athi = z >= hi
        free = ~(atlo | athi)
        ff = free[:, :, None] & free[:, None, :]
        hb = jnp.broadcast_to(h, (tt, k, k))
        hk = jnp.where(ff, hb, eye[None])  # (T, K, K): the free block of H, identity elsewhere
        rhs = jnp.where(free, g - _mv(h, z), zero)
        chol = _cholesky(hk)
        if use_eq:
            af = jnp.where(free, a, zero)
            x = _chol_solve(chol, jnp.stack([rhs, af], axis=2))
            r0 = one - (a * z).sum(1)
            d2 = (af * x[:, :, 1]).sum(1)
            ok_d = d2 > zero
            nu = jnp.where(ok_d, ((af * x[:, :, 0]).sum(1) - r0) / jnp.where(ok_d, d2, one),
                           zero)
            p = x[:, :, 0] - nu[:, None] * x[:, :, 1]
        else:
            p = _chol_solve(chol, rhs[:, :, None])[:, :, 0]
            nu = jnp.zeros((tt,), dtype)
        v = z + jnp.where(free, p, zero)
        feas = ((v >= lo) & (v <= hi)).all(1) & jnp.isfinite(v).all(1)
        viol, _, stationary = _kkt_violation(h, jnp.abs(h), v, g, a, free, atlo, athi, use_eq,
                                             _TIGHT)
        ok = feas & (viol <= zero) & stationary
        # fallback start: the exact free-set solution where feasible, else the screened point
        # (for a'v = 1 projected onto the simplex of the unscaled weights w = a * v)
        if use_eq:
            zp = _project_simplex(z * a) / a
            zp = jnp.where(zp > zero, zp, zero)
            atlo = jnp.where(feas[:, None], atlo, zp <= zero)
            z = zp
        start = jnp.where(feas[:, None], v, z)
        v_out = jnp.where(ok[:, None], v, z)
        iters = jnp.ones((tt,), jnp.int32)
        remaining = ~ok
    else:
        start, atlo, athi = v0, atlo0, athi0
        v_out = v0
        iters = jnp.zeros((tt,), jnp.int32)
        remaining = jnp.ones((tt,), bool)
    conv = ~remaining
    c = min(tt, _FALLBACK_CHUNK)
    fast = jax.vmap(partial(_active_set_fast, use_eq=use_eq, max_iter=max_iter))
    exact = jax.vmap(partial(_active_set, use_eq=use_eq, max_iter=max_iter))

    def chunk(state):
        rem, vv, it, cv = state
        idx = jnp.nonzero(rem, size=c, fill_value=tt)[0]
        gi = jnp.minimum(idx, tt - 1)
        hc = jnp.broadcast_to(h, (c, k, k)) if shared else h[gi]
        args = (hc, g[gi], lo[gi], hi[gi], a[gi])
        v1, lo1, hi1, it1 = fast(*args, w0=start[gi], atlo0=atlo[gi], athi0=athi[gi])
        v2, it2, cv2, _, _ = exact(*args, w0=v1, atlo0=lo1, athi0=hi1)
        vv = vv.at[idx].set(v2, mode="drop")
        it = it.at[idx].set(it[gi] + it1 + it2, mode="drop")
        cv = cv.at[idx].set(cv2, mode="drop")
        return rem.at[idx].set(False, mode="drop"), vv, it, cv

    _, v_out, iters, conv = jax.lax.while_loop(lambda st: st[0].any(), chunk,
                                               (remaining, v_out, iters, conv))
    return v_out, iters, conv


def _second_diff(t, dtype):
    """(T-2, T) second-difference matrix (numpy)."""
    d = np.zeros((max(t - 2, 0), t))
    for i in range(t - 2):
        d[i, i:i + 3] = (1.0, -2.0, 1.0)
    return jnp.asarray(d, dtype)


def _smooth_admm(h, g, smoothness, constraint, iterations):
    """Constrained least squares with temporal smoothness over the whole take, by ADMM.

    W-step: one dense joint system ``(blockdiag(H_t) + s D2'D2 (x) I + rho I)``, factorised once;
    Z-step: per-frame projection on the constraint set; ``iterations`` fixed. Returns the
    feasible iterate Z, the iteration count and a per-frame convergence flag (primal and dual
    residuals small relative to the weights).
    """
    tt, k = g.shape
    dtype = g.dtype
    dd = _second_diff(tt, dtype)
    lap = smoothness * (dd.T @ dd)
    rho = jnp.maximum(jnp.mean(jnp.diagonal(h, axis1=1, axis2=2)), jnp.finfo(dtype).tiny)
    big = (jnp.einsum("tkl,ts->tksl", h, jnp.eye(tt, dtype=dtype))
           + jnp.einsum("ts,kl->tksl", lap + rho * jnp.eye(tt, dtype=dtype),
                        jnp.eye(k, dtype=dtype)))
    n = tt * k
    chol = jax.scipy.linalg.cho_factor(big.reshape(n, n), lower=True)

    def proj(x):
        if constraint == "convex":
            return _project_simplex(x)
        if constraint == "box":
            return jnp.clip(x, jnp.zeros((), dtype), jnp.ones((), dtype))
        return jnp.maximum(x, jnp.zeros((), dtype))

    def body(_, state):
        z, u, _, _ = state
        w = jax.scipy.linalg.cho_solve(chol, (g + rho * (z - u)).reshape(n)).reshape(tt, k)
        z_new = proj(w + u)
        return z_new, u + w - z_new, w, z

    z0 = proj(jnp.zeros((tt, k), dtype) + jnp.full((), 1.0 / k, dtype))
    z, u, w, z_prev = jax.lax.fori_loop(0, iterations, body,
                                        (z0, jnp.zeros_like(z0), z0, z0))
    tol = jnp.sqrt(jnp.finfo(dtype).eps)
    scale = jnp.maximum(jnp.max(jnp.abs(z), axis=1), jnp.ones((), dtype))
    conv = (jnp.max(jnp.abs(w - z), axis=1) <= tol * scale) & \
        (jnp.max(jnp.abs(z - z_prev), axis=1) <= tol * scale)
    return z, jnp.full((tt,), iterations, jnp.int32), conv


@partial(jax.jit, static_argnames=("constraint", "masked", "max_iter", "smooth",
                                   "admm_iterations", "screen_iterations"))
def _lsq_impl(databank, t, ridge, smoothness, min_markers, *, constraint, masked, max_iter,
              smooth, admm_iterations, screen_iterations):
    dtype = t.dtype
    b, d, m3, count = _prepare(databank, t, dtype)
    tt = t.shape[0]
    k = b.shape[0]
    zero = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)
    valid = count >= min_markers
    iters = jnp.zeros((tt,), jnp.int32)
    conv = jnp.ones((tt,), bool)

    if constraint == "none":
        # w = 1/K + N z with N an orthonormal basis of {sum = 0}: unconstrained in z.
        q, _ = jnp.linalg.qr(jnp.concatenate(
            [jnp.ones((k, 1), dtype), jnp.eye(k, dtype=dtype)[:, : k - 1]], axis=1))
        nb = q[:, 1:]  # (K, K-1)
        w0 = jnp.full((k,), 1.0 / k, dtype)
        a = (nb.T @ b).T  # (3M, K-1)
        rhs = d - (w0 @ b)[None]  # (T, 3M)
        sr = jnp.sqrt(ridge)
        reg = sr * jnp.eye(k - 1, dtype=dtype)
        if smooth:
            am = m3[:, :, None] * a[None]  # (T, 3M, K-1)
            hz = jnp.einsum("tck,tcl->tkl", am, am) + ridge * jnp.eye(k - 1, dtype=dtype)[None]
            gz = jnp.einsum("tck,tc->tk", am, rhs * m3)
            dd = _second_diff(tt, dtype)
            lap = smoothness * (dd.T @ dd)  # (T, T)
            big = (jnp.einsum("tkl,ts->tksl", hz, jnp.eye(tt, dtype=dtype))
                   + jnp.einsum("ts,kl->tksl", lap, jnp.eye(k - 1, dtype=dtype)))
            n = tt * (k - 1)
            z = jnp.linalg.solve(big.reshape(n, n), gz.reshape(n)).reshape(tt, k - 1)
        elif masked:
            def one_frame(mrow, r):
                aa = jnp.concatenate([mrow[:, None] * a, reg], axis=0)
                rr = jnp.concatenate([mrow * r, jnp.zeros((k - 1,), dtype)])
                return jnp.linalg.pinv(aa) @ rr
            z = jax.vmap(one_frame)(m3, rhs)
        else:
            pinv = jnp.linalg.pinv(jnp.concatenate([a, reg], axis=0))[:, : a.shape[0]]
            z = rhs @ pinv.T
        w = w0[None] + z @ nb.T
    elif masked or smooth:
        bm = m3[:, None, :] * b[None]  # (T, K, 3M)
        h = jnp.einsum("tkc,tlc->tkl", bm, b[None] * m3[:, None, :]) \
            + ridge * jnp.eye(k, dtype=dtype)[None]
        g = jnp.einsum("tkc,tc->tk", bm, d)
    else:  # no marker missing: one Hessian shared by every frame, gradients by one GEMM
        h = b @ b.T + ridge * jnp.eye(k, dtype=dtype)
        g = d @ b.T
    if constraint != "none" and smooth:
        w, iters, conv = _smooth_admm(h, g, smoothness, constraint, admm_iterations)
    elif constraint != "none":
        # Jacobi scaling w = s * v for conditioning; h is (K, K) when shared by all frames
        shared = h.ndim == 2
        diag = jnp.diagonal(h, axis1=-2, axis2=-1)
        dmax = jnp.max(diag, axis=-1, keepdims=True)
        tiny = jnp.finfo(dtype).eps * dmax
        s = jnp.where(diag > tiny, 1.0 / jnp.sqrt(jnp.where(diag > tiny, diag, one)), one)
        hs = s[..., :, None] * h * s[..., None, :] + (30 * jnp.finfo(dtype).eps) * \
            (jnp.eye(k, dtype=dtype)[None] if h.ndim == 3 else jnp.eye(k, dtype=dtype))
        s = jnp.broadcast_to(s, (tt, k))
        gs = s * g
        if constraint == "convex":
            # augmented Lagrangian term (a'v - 1)^2 / 2 with a = s: unchanged on the feasible
            # set (same optimum, gradients and multipliers there), but H + s s' is positive
            # definite where H is singular only along an example that no present marker sees
            # (the neutral of a whole-face bank, whose column is zero). Without it that pivot is
            # the 30 eps ridge and every KKT solve loses ~1/(30 eps) in float32.
            s1 = s[0] if shared else s
            hs = hs + s1[..., :, None] * s1[..., None, :]
            gs = gs + s
        lo = jnp.zeros((tt, k), dtype)
        def unc(rhs):  # rhs (T, n, K) -> hs^-1 rhs per frame
            if shared:
                chol = _cholesky(hs)
                return _chol_solve(chol, rhs.reshape(-1, k).T).T.reshape(
                    rhs.shape)
            return jax.vmap(lambda hh, rr: _chol_solve(
                _cholesky(hh), rr.T).T)(hs, rhs)

        # warm start: the unconstrained (box) / affine (convex) solution projected onto the
        # feasible set; bounds active where the projection put a weight on them.
        if constraint in ("box", "nonneg"):
            box = constraint == "box"
            hi = 1.0 / s if box else jnp.full((tt, k), jnp.inf, dtype)
            wu = unc(gs[:, None])[:, 0] * s
            wst = jnp.clip(wu, zero, one) if box else jnp.maximum(wu, zero)
            atlo0 = wst <= zero
            athi0 = (wst >= one) if box else jnp.zeros((tt, k), bool)
            v0 = jnp.where(atlo0, zero, jnp.where(athi0, hi, wst / s))
            av = jnp.zeros((tt, k), dtype)
            use_eq = False
        else:
            hi = jnp.full((tt, k), jnp.inf, dtype)
            x = unc(jnp.stack([gs, s], axis=1))
            nu = ((s * x[:, 0]).sum(1) - one) / (s * x[:, 1]).sum(1)
            wu = (x[:, 0] - nu[:, None] * x[:, 1]) * s
            wst = _project_simplex(wu)
            atlo0 = wst <= zero
            athi0 = jnp.zeros((tt, k), bool)
            v0 = jnp.where(atlo0, zero, wst / s)
            av = s
            use_eq = True
        v, iters, conv = _bounded_qp(hs, gs, lo, hi, av, v0, atlo0, athi0, use_eq=use_eq,
                                     max_iter=max_iter, screen=screen_iterations)
        w = v * s
        if constraint == "box":
            w = jnp.clip(w, zero, one)
        elif constraint == "nonneg":
            w = jnp.maximum(w, zero)
        else:
            w = jnp.maximum(w, zero)
            w = w / w.sum(axis=1, keepdims=True)
    r = (w @ b - d) * m3
    fit = _rms((r * r).sum(-1), count, dtype)
    nan = jnp.full((), jnp.nan, dtype)
    status = jnp.where(valid, jnp.where(conv, Status.ok, Status.max_iterations),
                       Status.too_few_markers).astype(jnp.int32)
    return LSQResult(jnp.where(valid[:, None], w, zero), jnp.where(valid, fit, nan), valid,
                     status, iters.astype(jnp.int32))


def _lsq_chunk(offset, databank, ridge, smoothness, min_markers, t, **static):
    """:func:`_lsq_impl` under the _batching kernel contract (frames are independent)."""
    del offset
    return _lsq_impl(databank, t, ridge, smoothness, min_markers, **static)


def lsq_blend(databank: Databank, targets, *, constraint: str = "convex", ridge=0.0,
              temporal_smoothness=0.0, min_markers: int = 3, max_iterations: int | None = None,
              admm_iterations: int = 2000, screen_iterations: int = 100, devices=None,
              mesh=None) -> LSQResult:
    """Blend weights by least squares on the feature points (the baseline to ``ga_blend``).

    Minimises ``sum_{present m} |blend_features(w)[m] - target[m]|^2 + ridge |w|^2`` per frame
    (plus ``temporal_smoothness * sum_t |w_{t-1} - 2 w_t + w_{t+1}|^2`` jointly over the take),
    subject to

    * ``"none"``: affine, ``sum w = 1`` (closed form: a pseudo-inverse in the null space of the
      sum constraint, computed once per call; per frame when markers are missing);
    * ``"convex"``: simplex, ``w >= 0``, ``sum w = 1`` (whole-face bank);
    * ``"box"``: each ``w_k`` in [0, 1], no sum constraint (delta bank);
    * ``"nonneg"``: ``w >= 0`` only (non-negative least squares, as ``scipy.optimize.nnls``).

    ``"convex"``, ``"box"`` and ``"nonneg"`` are solved exactly per frame (Jacobi column
    scaling): an ADMM screening of all frames at once guesses the active sets (GEMMs with one
    shared Hessian when no marker is missing), one batched exact solve on each guessed free set
    is checked against the KKT conditions, and the frames that fail continue in a primal
    active-set method (Lawson-Hanson style) in a ``lax.while_loop`` with an iteration cap,
    compacted into batches of frames; ``status`` reports frames that hit the cap
    (``Status.max_iterations``). Accuracy follows the conditioning of the bank: the normal
    equations square it, so use float64 (x64) or a ridge for badly conditioned banks in float32.

    Parameters
    ----------
    databank : Databank
    targets : (M, 3) or (T, M, 3) float
        Target feature points in databank space; NaN = missing marker (left out of the fit).
    constraint : {"none", "convex", "box", "nonneg"}
    ridge : float >= 0
        Tikhonov weight on ``|w|^2`` (for ``"none"``: on the deviation from uniform weights).
    temporal_smoothness : float >= 0
        Weight of the second-difference penalty over frames (needs (T, M, 3) targets), solved
        jointly over the take with one dense system (keep T * K <= 12000): exactly for
        ``"none"``; for the bounded constraints by ADMM (``admm_iterations`` fixed iterations,
        the result is feasible; ``status`` ``max_iterations`` where it has not converged to
        sqrt(eps)).
    min_markers : int
        Frames with fewer present markers are flagged invalid (weights 0, fitness NaN).
    max_iterations : int, optional
        Active-set iteration cap (default ``3 K + 10``).
    admm_iterations : int
        ADMM iterations for ``temporal_smoothness > 0`` with ``"convex"``, ``"box"``, ``"nonneg"``.
    screen_iterations : int >= 0
        ADMM screening iterations of the bounded solvers (speed only: every frame's result is
        an exact KKT point either way); 0 runs the exact active-set method alone.
    devices : int or sequence of jax.Device, optional
        Shard the frames over these devices (a count of local devices, or the devices); equal
        to the one-device result to float tolerance. Not with ``temporal_smoothness``. See
        docs/scaling.md.
    mesh : jax.sharding.Mesh, optional
        Instead of ``devices``: a 1-D mesh.

    Without ``temporal_smoothness`` the frames are independent: a take of up to 4096 frames is padded
    (with missing frames) to one of 4 sizes per octave and a longer one runs in chunks of 4096
    frames, so nearby lengths share a compilation and memory holds one chunk of solver work
    arrays. With ``temporal_smoothness`` the frames are coupled and the whole take is one system (no
    padding, no chunks: each length compiles its own program).

    Returns
    -------
    LSQResult
        ``weights (..., K)``, ``fitness (...)``, ``valid (...)``, ``status (...)``,
        ``iterations (...)``.
    """
    t, single, dtype = _targets(databank, targets)
    check_option(constraint, "constraint", ("none", "convex", "box", "nonneg"))
    min_markers = check_positive(min_markers, "min_markers", integer=True, allow_zero=True)
    k = databank.n_examples
    if max_iterations is None:
        max_iterations = 3 * k + 10
    max_iter = check_positive(max_iterations, "max_iterations", integer=True)
    vals = {}
    for name, val in (("ridge", ridge), ("temporal_smoothness", temporal_smoothness)):
        arr = float_array(val, name)
        if arr.ndim != 0:
            raise ValueError(f"{name} must be a scalar, got shape {tuple(arr.shape)}")
        vals[name] = arr.astype(dtype)
        _maybe_nonzero(val, arr, name)
    smooth = _maybe_nonzero(temporal_smoothness, vals["temporal_smoothness"],
                            "temporal_smoothness")
    if smooth and single:
        raise ValueError("temporal_smoothness needs a take: targets of shape (T, M, 3), got "
                         "(M, 3)")
    admm_iterations = check_positive(admm_iterations, "admm_iterations", integer=True)
    screen_iterations = check_positive(screen_iterations, "screen_iterations", integer=True,
                                       allow_zero=True)
    if smooth and (devices is not None or mesh is not None):
        raise ValueError("devices= / mesh= shard independent frames: not with temporal_smoothness > 0 "
                         "(the frames are coupled)")
    if smooth and t.shape[0] * k > 12_000:
        raise ValueError(f"temporal_smoothness solves one dense system of T * K unknowns; "
                         f"T={t.shape[0]}, K={k} gives {t.shape[0] * k} > 12000: "
                         "split the take into overlapping chunks")
    if constraint == "none" and k < 2:
        raise ValueError("constraint='none' needs at least 2 examples (K >= 2), got K = 1")
    masked = (not is_concrete(t)) or bool(np.isnan(np.asarray(t)).any())
    args = (databank, vals["ridge"], vals["temporal_smoothness"],
            jnp.asarray(min_markers, jnp.int32))
    static = dict(constraint=constraint, masked=masked, max_iter=max_iter, smooth=smooth,
                  admm_iterations=admm_iterations, screen_iterations=screen_iterations)
    if smooth:  # frames coupled in time: the whole take in one system
        out = _lsq_chunk(0, *args, t, **static)
    else:  # per frame: buckets / fixed chunks of frames (_batching), NaN padding frames
        out = map_frames(_lsq_chunk, args, (t,), fill=np.nan, static=static,
                         mesh=frame_mesh(devices, mesh))
    out = _flag_non_finite(out)
    if single:
        out = LSQResult(*(x[0] for x in out))
    return out


# ----------------------------------------------------------------------------------------------
# builders

#: The 25-example whole-face bank of ``databank_from_ict(bank="paper25")``: neutral, 10
#: expressions and 14 visemes (the MPEG-4 viseme classes), each a combination of ICT shapes
#: (ICT name -> weight). The paper used 11 expressions and 14 visemes of one person; ICT has no
#: tongue shape, so tongue visemes (TH, T/D, N/L) differ only by jaw and lip shapes.
PAPER25_RECIPES: dict[str, dict[str, float]] = {
    "neutral": {},
    "smile": {"mouthSmile_L": 0.8, "mouthSmile_R": 0.8, "cheekSquint_L": 0.5,
              "cheekSquint_R": 0.5},
    "laugh": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "jawOpen": 0.4, "cheekSquint_L": 0.7,
              "cheekSquint_R": 0.7, "eyeSquint_L": 0.4, "eyeSquint_R": 0.4},
    "sad": {"mouthFrown_L": 0.8, "mouthFrown_R": 0.8, "browInnerUp_L": 0.7,
            "browInnerUp_R": 0.7, "mouthShrugLower": 0.3},
    "angry": {"browDown_L": 1.0, "browDown_R": 1.0, "noseSneer_L": 0.6, "noseSneer_R": 0.6,
              "mouthPress_L": 0.5, "mouthPress_R": 0.5, "eyeSquint_L": 0.4, "eyeSquint_R": 0.4},
    "surprise": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 1.0,
                 "browOuterUp_R": 1.0, "eyeWide_L": 1.0, "eyeWide_R": 1.0, "jawOpen": 0.5},
    "fear": {"browInnerUp_L": 0.8, "browInnerUp_R": 0.8, "eyeWide_L": 0.8, "eyeWide_R": 0.8,
             "mouthStretch_L": 0.7, "mouthStretch_R": 0.7, "jawOpen": 0.2},
    "disgust": {"noseSneer_L": 1.0, "noseSneer_R": 1.0, "mouthUpperUp_L": 0.7,
                "mouthUpperUp_R": 0.7, "browDown_L": 0.4, "browDown_R": 0.4,
                "cheekSquint_L": 0.4, "cheekSquint_R": 0.4},
    "smirk_left": {"mouthSmile_L": 0.7, "mouthDimple_L": 0.5, "eyeSquint_L": 0.2,
                   "mouthLeft": 0.2},
    "eyes_closed": {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0},
    "cheek_puff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0, "mouthPress_L": 0.3,
                   "mouthPress_R": 0.3},
    "viseme_PBM": {"mouthPress_L": 0.7, "mouthPress_R": 0.7, "mouthRollLower": 0.3,
                   "mouthRollUpper": 0.3},
    "viseme_FV": {"mouthRollLower": 0.6, "mouthUpperUp_L": 0.3, "mouthUpperUp_R": 0.3,
                  "jawOpen": 0.1},
    "viseme_TH": {"jawOpen": 0.2, "mouthLowerDown_L": 0.2, "mouthLowerDown_R": 0.2,
                  "mouthUpperUp_L": 0.2, "mouthUpperUp_R": 0.2},
    "viseme_TD": {"jawOpen": 0.15, "mouthStretch_L": 0.2, "mouthStretch_R": 0.2},
    "viseme_KG": {"jawOpen": 0.3, "mouthStretch_L": 0.2, "mouthStretch_R": 0.2},
    "viseme_CH": {"mouthFunnel": 0.6, "mouthShrugUpper": 0.3, "jawOpen": 0.15},
    "viseme_SZ": {"mouthStretch_L": 0.4, "mouthStretch_R": 0.4, "mouthSmile_L": 0.2,
                  "mouthSmile_R": 0.2, "jawOpen": 0.05},
    "viseme_NL": {"jawOpen": 0.2, "mouthLowerDown_L": 0.3, "mouthLowerDown_R": 0.3},
    "viseme_R": {"mouthPucker": 0.4, "mouthFunnel": 0.3, "jawOpen": 0.1},
    "viseme_AA": {"jawOpen": 0.7, "mouthLowerDown_L": 0.3, "mouthLowerDown_R": 0.3},
    "viseme_EH": {"jawOpen": 0.35, "mouthStretch_L": 0.4, "mouthStretch_R": 0.4,
                  "mouthSmile_L": 0.2, "mouthSmile_R": 0.2},
    "viseme_IH": {"jawOpen": 0.15, "mouthSmile_L": 0.5, "mouthSmile_R": 0.5,
                  "mouthStretch_L": 0.3, "mouthStretch_R": 0.3},
    "viseme_OH": {"jawOpen": 0.45, "mouthFunnel": 0.7},
    "viseme_UU": {"mouthPucker": 1.0, "mouthFunnel": 0.3, "jawOpen": 0.1},
}


def _load_ict(model):
    if model is None or (isinstance(model, (str, os.PathLike)) and Path(model).is_dir()):
        from . import datasets

        model = datasets.load_ict(model)  # the data folder / an ict folder
    if isinstance(model, (str, os.PathLike)):
        path = Path(model)
        if not path.is_file():
            raise FileNotFoundError(f"ict model path {str(path)!r} does not exist")
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    if hasattr(model, "_asdict"):  # datasets.ICTModel
        z = dict(model._asdict())
        if "face_tris" not in z and "faces" in z:
            z["face_tris"] = z["faces"]
        return z
    if isinstance(model, Mapping):
        return model
    if hasattr(model, "__dict__"):
        return {k: getattr(model, k) for k in dir(model) if not k.startswith("_")}
    raise ValueError(f"ict_model must be a path to ict_facekit_face.npz or a mapping of its "
                     f"arrays, got {type(model).__name__}")


def _feature_lookup(feature_names, feature_idx, n_vertices):
    if feature_idx is not None:
        idx = np.asarray(feature_idx)
        names = (tuple(feature_names) if feature_names is not None
                 else tuple(f"v{int(i)}" for i in idx))
        return idx, names
    from . import mpeg4

    table = getattr(mpeg4, "ICT_FEATURE_VERTICES", None)
    if table is None:
        raise ValueError("feature_idx is required: facemocap_jax.mpeg4.ICT_FEATURE_VERTICES "
                         "is not available")
    if feature_names is None:
        feature_names = mpeg4.DEFAULT_MARKERS
    missing = [n for n in feature_names if n not in table]
    if missing:
        raise ValueError(f"feature_names {missing} have no ICT vertex in "
                         f"mpeg4.ICT_FEATURE_VERTICES")
    return np.asarray([int(table[n]) for n in feature_names]), tuple(feature_names)


def databank_from_ict(ict_model, *, bank: str = "paper25", identity_coeffs=None,
                      region: str = "face", feature_names: Sequence[str] | None = None,
                      feature_idx=None, dtype=None) -> Databank:
    """A databank from the ICT-FaceKit model (``ict_facekit_face.npz``, centimetres).

    Parameters
    ----------
    ict_model : path, ``datasets.ICTModel``, mapping or None
        Path to ``ict_facekit_face.npz`` (or a folder / None: resolved by
        ``datasets.load_ict``), the result of ``datasets.load_ict``, or a mapping with the npz
        arrays (``neutral``, ``expression_names``, ``expression_deltas``,
        ``identity_deltas``, ``face_tris``, ``headneck_tris``).
    bank : {"paper25", "shapes53"}
        ``"paper25"``: 25 whole-face examples (neutral, 10 expressions, 14 visemes) made from
        the ICT shapes by ``PAPER25_RECIPES`` (use ``constraint="convex"``/``"none"``).
        ``"shapes53"``: the 53 ICT expression shapes, each ``neutral + delta`` (delta bank, use
        ``constraint="box"``).
    identity_coeffs : (<= 8,) float, optional
        ICT identity coefficients: neutral = generic neutral + sum_i c_i identity_deltas[i].
        The expression deltas are added to that neutral (as ICT-FaceKit does).
    region : {"face", "full"}
        ``"face"``: vertices [0, 9409) and ``face_tris`` (dense errors are about the face);
        ``"full"``: all 11248 kept vertices, face and head/neck triangles.
    feature_names : sequence of str, optional
        Marker names (default ``mpeg4.DEFAULT_MARKERS``), looked up in
        ``mpeg4.ICT_FEATURE_VERTICES`` unless ``feature_idx`` is given.
    feature_idx : (M,) int, optional
        Explicit feature vertex ids (overrides the lookup).
    dtype : numpy dtype, optional
        float32 (default) or float64 (with x64 enabled).

    Returns
    -------
    Databank

    Notes
    -----
    The ``paper25`` recipes (ICT shape: weight):

    ============  ===============================================================
    example       recipe
    ============  ===============================================================
    neutral       (none)
    smile         mouthSmile_L/R .8, cheekSquint_L/R .5
    laugh         mouthSmile_L/R 1, jawOpen .4, cheekSquint_L/R .7, eyeSquint_L/R .4
    sad           mouthFrown_L/R .8, browInnerUp_L/R .7, mouthShrugLower .3
    angry         browDown_L/R 1, noseSneer_L/R .6, mouthPress_L/R .5, eyeSquint_L/R .4
    surprise      browInnerUp_L/R 1, browOuterUp_L/R 1, eyeWide_L/R 1, jawOpen .5
    fear          browInnerUp_L/R .8, eyeWide_L/R .8, mouthStretch_L/R .7, jawOpen .2
    disgust       noseSneer_L/R 1, mouthUpperUp_L/R .7, browDown_L/R .4, cheekSquint_L/R .4
    smirk_left    mouthSmile_L .7, mouthDimple_L .5, eyeSquint_L .2, mouthLeft .2
    eyes_closed   eyeBlink_L/R 1
    cheek_puff    cheekPuff_L/R 1, mouthPress_L/R .3
    viseme_PBM    mouthPress_L/R .7, mouthRollLower .3, mouthRollUpper .3
    viseme_FV     mouthRollLower .6, mouthUpperUp_L/R .3, jawOpen .1
    viseme_TH     jawOpen .2, mouthLowerDown_L/R .2, mouthUpperUp_L/R .2
    viseme_TD     jawOpen .15, mouthStretch_L/R .2
    viseme_KG     jawOpen .3, mouthStretch_L/R .2
    viseme_CH     mouthFunnel .6, mouthShrugUpper .3, jawOpen .15
    viseme_SZ     mouthStretch_L/R .4, mouthSmile_L/R .2, jawOpen .05
    viseme_NL     jawOpen .2, mouthLowerDown_L/R .3
    viseme_R      mouthPucker .4, mouthFunnel .3, jawOpen .1
    viseme_AA     jawOpen .7, mouthLowerDown_L/R .3
    viseme_EH     jawOpen .35, mouthStretch_L/R .4, mouthSmile_L/R .2
    viseme_IH     jawOpen .15, mouthSmile_L/R .5, mouthStretch_L/R .3
    viseme_OH     jawOpen .45, mouthFunnel .7
    viseme_UU     mouthPucker 1, mouthFunnel .3, jawOpen .1
    ============  ===============================================================
    """
    check_option(bank, "bank", ("paper25", "shapes53"))
    check_option(region, "region", ("face", "full"))
    z = _load_ict(ict_model)
    for key_ in ("neutral", "expression_names", "expression_deltas", "face_tris"):
        if key_ not in z:
            raise ValueError(f"ict_model is missing the array {key_!r}")
    neutral = np.asarray(z["neutral"], np.float64)
    deltas = np.asarray(z["expression_deltas"], np.float64)
    names = [str(n) for n in np.asarray(z["expression_names"])]
    if identity_coeffs is not None:
        c = np.asarray(identity_coeffs, np.float64)
        ids = np.asarray(z["identity_deltas"], np.float64)
        if c.ndim != 1 or c.shape[0] > ids.shape[0]:
            raise ValueError(f"identity_coeffs must have shape (n <= {ids.shape[0]},), "
                             f"got {c.shape}")
        neutral = neutral + np.tensordot(c, ids[: c.shape[0]], axes=1)
    if region == "face":
        nv = 9409
        if "face_vertex_range" in z:
            nv = int(np.asarray(z["face_vertex_range"])[1])
        faces = np.asarray(z["face_tris"])
    else:
        nv = neutral.shape[0]
        if "headneck_tris" in z:
            faces = np.concatenate([np.asarray(z["face_tris"]), np.asarray(z["headneck_tris"])])
        else:  # datasets.ICTModel: head_faces = face + head-and-neck triangles
            faces = np.asarray(z["head_faces"])
    neutral = neutral[:nv]
    deltas = deltas[:, :nv]
    if bank == "shapes53":
        ex = neutral[None] + deltas
        ex_names = tuple(names)
    else:
        ex, ex_names = [], []
        for ename, recipe in PAPER25_RECIPES.items():
            shape = neutral.copy()
            for sname, wgt in recipe.items():
                shape += wgt * deltas[names.index(sname)]
            ex.append(shape)
            ex_names.append(ename)
        ex = np.stack(ex)
        ex_names = tuple(ex_names)
    idx, fnames = _feature_lookup(feature_names, feature_idx, nv)
    dt = np.dtype(dtype) if dtype is not None else np.dtype(np.float32)
    return Databank(jnp.asarray(neutral.astype(dt)), jnp.asarray(ex.astype(dt)), faces, idx,
                    fnames, ex_names)


def databank_from_meshes(folder_or_paths, *, neutral=None, feature_idx,
                         feature_names: Sequence[str] | None = None, include_neutral: bool = True,
                         dtype=None) -> Databank:
    """A databank from consistent meshes on disk (OBJ/PLY/..., read with trimesh process=False).

    Parameters
    ----------
    folder_or_paths : path or sequence of paths
        A folder (every ``.obj``/``.ply``/``.off``/``.stl`` file in it, sorted by name) or a list
        of mesh files. All must share one topology (vertex count and faces).
    neutral : path, str or int, optional
        The neutral face: a path, a file stem among the files, or an index into them. Default:
        the file whose stem is ``"neutral"``.
    feature_idx : (M,) int
        Feature vertex ids.
    feature_names : sequence of str, optional
        Default ``("f0", "f1", ...)``.
    include_neutral : bool
        Also put the neutral face in the examples (first), so convex blends can reach it.
    dtype : numpy dtype, optional
        float32 (default) or float64.

    Returns
    -------
    Databank
        Example names are the file stems.
    """
    import trimesh

    if isinstance(folder_or_paths, (str, os.PathLike)) and Path(folder_or_paths).is_dir():
        folder = Path(folder_or_paths)
        paths = sorted(p for p in folder.iterdir()
                       if p.suffix.lower() in (".obj", ".ply", ".off", ".stl"))
    elif isinstance(folder_or_paths, (str, os.PathLike)):
        raise ValueError(f"folder_or_paths {str(folder_or_paths)!r} is not a folder")
    else:
        paths = [Path(p) for p in folder_or_paths]
    if not paths:
        raise ValueError(f"folder_or_paths holds no mesh files, got {folder_or_paths!r}")
    stems = [p.stem for p in paths]
    if neutral is None:
        if "neutral" not in stems:
            raise ValueError("neutral must name the neutral mesh: no file called 'neutral.*' "
                             f"among {stems}")
        ni = stems.index("neutral")
    elif isinstance(neutral, int):
        if not -len(paths) <= neutral < len(paths):
            raise ValueError(f"neutral index must be in [0, {len(paths)}), got {neutral}")
        ni = neutral % len(paths)
    elif str(neutral) in stems:
        ni = stems.index(str(neutral))
    else:
        np_ = Path(neutral)
        if not np_.is_file():
            raise ValueError(f"neutral {str(neutral)!r} is neither a file nor one of {stems}")
        paths = [np_] + paths
        stems = [np_.stem] + stems
        ni = 0

    def load(p):
        if not p.is_file():
            raise ValueError(f"mesh file {str(p)!r} does not exist")
        m = trimesh.load(str(p), process=False, force="mesh")
        return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)

    nv, nf = load(paths[ni])
    shapes, names = [], []
    for i, p in enumerate(paths):
        if i == ni:
            if include_neutral:
                shapes.insert(0, nv)
                names.insert(0, stems[i])
            continue
        v, f = load(p)
        if v.shape != nv.shape or f.shape != nf.shape or not np.array_equal(f, nf):
            raise ValueError(f"mesh {str(p)!r} has another topology than the neutral "
                             f"{str(paths[ni])!r}: {v.shape[0]} vertices / {f.shape[0]} faces, "
                             f"expected {nv.shape[0]} / {nf.shape[0]} with identical faces")
        shapes.append(v)
        names.append(stems[i])
    if not shapes:
        raise ValueError("the databank needs at least one example (got only the neutral mesh "
                         "with include_neutral=False)")
    idx = np.asarray(feature_idx)
    if feature_names is None:
        feature_names = tuple(f"f{i}" for i in range(idx.shape[0]))
    dt = np.dtype(dtype) if dtype is not None else np.dtype(np.float32)
    return Databank(jnp.asarray(nv.astype(dt)), jnp.asarray(np.stack(shapes).astype(dt)), nf,
                    idx, tuple(feature_names), tuple(names))


def databank_from_synthetic(face=None, *, feature_names: Sequence[str] | None = None,
                            include_neutral: bool = True) -> Databank:
    """A databank from ``facemocap_jax.datasets.synthetic_face()`` (or a compatible tuple).

    Parameters
    ----------
    face : object, optional
        The result of ``datasets.synthetic_face()`` (default: call it). It must provide the
        neutral ``Mesh``, the expression full shapes ``(K, V, 3)`` (or a name -> shape mapping)
        and a ``feature_vertices`` mapping name -> vertex id, either as attributes
        (``neutral``, ``expressions``, ``feature_vertices``, optional ``expression_names``) or
        as a 3-tuple in that order.
    feature_names : sequence of str, optional
        Subset/order of the feature points (default ``mpeg4.DEFAULT_MARKERS`` when the face has
        them all, else every feature vertex in mapping order).
    include_neutral : bool
        Put the neutral face first in the examples.

    Returns
    -------
    Databank
    """
    if face is None:
        from . import datasets

        face = datasets.synthetic_face()
    if isinstance(face, tuple) and not hasattr(face, "_fields"):
        mesh, expr, fv = face[:3]
        enames = None
    else:
        get = face.get if isinstance(face, Mapping) else (lambda k, d=None: getattr(face, k, d))
        mesh = get("neutral")
        expr = get("expressions")
        if expr is None:
            expr = get("expression_shapes")
        fv = get("feature_vertices")
        enames = get("expression_names")
    if mesh is None or expr is None or fv is None:
        raise ValueError("face must provide neutral, expressions and feature_vertices")
    if isinstance(expr, Mapping):
        enames = list(expr.keys())
        expr = np.stack([np.asarray(v) for v in expr.values()])
    expr = np.asarray(expr)
    if isinstance(mesh, Mesh):
        nverts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    else:
        nverts, faces = np.asarray(mesh[0]), np.asarray(mesh[1])
    if enames is None:
        enames = [f"expression{i}" for i in range(expr.shape[0])]
    enames = [str(e) for e in enames]
    if isinstance(feature_names, str):
        raise ValueError(f"feature_names must be a sequence of names, got the string "
                         f"{feature_names!r}")
    if feature_names is None:
        from . import mpeg4

        default = tuple(getattr(mpeg4, "DEFAULT_MARKERS", ()))
        feature_names = default if default and all(n in fv for n in default) else list(fv)
    missing = [n for n in feature_names if n not in fv]
    if missing:
        raise ValueError(f"feature_names {missing} are not feature vertices of the face")
    idx = [int(fv[n]) for n in feature_names]
    ex = expr.astype(nverts.dtype)
    if include_neutral:
        ex = np.concatenate([nverts[None], ex])
        enames = ["neutral"] + enames
    return Databank(jnp.asarray(nverts), jnp.asarray(ex), faces, np.asarray(idx),
                    tuple(feature_names), tuple(enames))
