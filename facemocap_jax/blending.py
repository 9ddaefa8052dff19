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

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._batching import CHUNK, DENSE_CHUNK, frame_mesh, map_frames
from ._export import exported
from ._memory import device_array, point_distances
from ._qp import bounded_lsq, project, smooth_admm, temporal_system
from ._validate import check_option, check_positive, float_array, is_concrete
from .types import Databank, Status

__all__ = [
    "Databank",
    "GAResult",
    "LSQResult",
    "blend",
    "blend_features",
    "ga_blend",
    "lsq_blend",
    "blend_fitness",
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
    d = point_distances(t, c)
    return np.isfinite(d) & (d > IMPLAUSIBLE_EXTENT * extent)


def _flag_non_finite(out):
    """Frames whose solve came out non-finite are invalid (``Status.non_finite``), weights 0."""
    if is_concrete(out.weights):  # on the host: no eager op compiled per take length
        w, f, v = (np.asarray(x) for x in (out.weights, out.fitness, out.valid))
        bad = v & ~(np.isfinite(w).all(-1) & np.isfinite(f))
        if not bad.any():
            return out
        st = np.where(bad, int(Status.non_finite), np.asarray(out.status)).astype(np.int32)
        return out._replace(weights=device_array(np.where(bad[..., None], 0, w).astype(w.dtype)),
                            fitness=device_array(np.where(bad, np.nan, f).astype(f.dtype)),
                            valid=device_array(v & ~bad), status=device_array(st))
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


@partial(jax.jit, static_argnames=("features",))
def _blend_impl(databank, w, *, features=False):
    """``neutral + w @ deltas`` of all vertices, or of the feature points only (``features``)."""
    dtype = _common_float(w.dtype, databank.neutral.dtype)
    if features:
        b, n0 = _feature_map(databank, dtype)
    else:
        n = databank.neutral.astype(dtype)
        b = (databank.examples.astype(dtype) - n[None]).reshape(databank.examples.shape[0], -1)
        n0 = n.reshape(-1)
    lead = w.shape[:-1]
    out = w.reshape(-1, b.shape[0]).astype(dtype) @ b + n0[None]
    return out.reshape(*lead, b.shape[1] // 3, 3)  # explicit: a take may have 0 frames


def _blend_chunk(offset, databank, w, *, features):
    del offset  # frames are independent (the _batching kernel contract)
    return _blend_impl(databank, w, features=features)


def _blend_frames(databank, weights, *, features: bool, chunk: int):
    _check_databank(databank)
    w = _check_weights(databank, weights)
    lead, k = w.shape[:-1], w.shape[-1]
    out = map_frames(_blend_chunk, (databank,), (w.reshape(-1, k),), fill=0.0, chunk=chunk,
                     static={"features": features})  # buckets / fixed chunks (_batching)
    return out.reshape(lead + out.shape[1:])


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
    return _blend_frames(databank, weights, features=False, chunk=DENSE_CHUNK)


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
    return _blend_frames(databank, weights, features=True, chunk=CHUNK)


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
    w = float_array(weights, "weights", finite=True, allow_nan=False)  # a NaN fitness is a flag
    k = databank.n_examples
    if w.shape != ((k,) if single else (t.shape[0], k)):
        raise ValueError(f"weights must have shape {((k,) if single else (t.shape[0], k))}, "
                         f"got {tuple(w.shape)}")
    out = _fitness_impl(databank, w.reshape(-1, k).astype(dtype), t)
    return out[0] if single else out


# ----------------------------------------------------------------------------------------------
# genetic algorithm

#: Frames per GA chunk: every take runs in chunks of this size, so padding and chunking never
#: change a bit. The fastest per frame on this 2-core CPU (paper settings, K=25, 8,000 frames:
#: 33.6k frames/s in chunks of 256, 38.7k in 512, 48.0k in 1024, 42.8k in 2048; the 70
#: generations are a loop of small ops whose dispatch a larger chunk amortises until it falls
#: out of cache).
_GA_CHUNK = 1024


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

    rows = jnp.arange(tt, dtype=jnp.int32)[:, None]  # (T, 1) frame of each child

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
            child = project(child + mutation_scale * zz, constraint)
        cf = sse(child)  # (T, n)
        loser = ranked[2]  # (T, n), distinct within a frame (disjoint tournaments)
        # the children replace the losers in place (a scatter of T n rows, not a rewrite of
        # the (T, P, K) population every generation)
        pop = pop.at[rows, loser].set(child, unique_indices=True)
        fit = fit.at[rows, loser].set(cf, unique_indices=True)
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
             min_markers: int = 3, devices=None, mesh=None, progress=None) -> GAResult:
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
        chunks of 1024 (the last one padded with missing frames), so any take length reuses one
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
    progress : object with ``update(n)``, optional
        Advanced by the frames of each chunk (e.g. a tqdm bar).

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
    if k < 2 and offspring_per_generation * tournament_size > p:
        raise ValueError(
            f"the GA needs a databank of at least 2 examples (its first population is one "
            f"individual per example), got {k} example(s) {list(databank.example_names)}")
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
        mesh=frame_mesh(devices, mesh), progress=progress,
        static=dict(generations=generations, tournament_size=tournament_size,
                    offspring_per_generation=offspring_per_generation, constraint=constraint,
                    mutation=mutation, impl=impl, fold=not single))
    out = _flag_non_finite(out)
    if single:
        out = GAResult(*(x[0] for x in out))
    return out


# ----------------------------------------------------------------------------------------------
# least squares (the bounded solvers are in _qp.py)


@partial(jax.jit, static_argnames=("constraint", "masked", "max_iter", "smooth",
                                   "admm_iterations", "screen_iterations"))
def _lsq_impl(databank, t, ridge, smoothness, min_markers, *, constraint, masked, max_iter,
              smooth, admm_iterations, screen_iterations):
    dtype = t.dtype
    b, d, m3, count = _prepare(databank, t, dtype)
    tt = t.shape[0]
    k = b.shape[0]
    zero = jnp.zeros((), dtype)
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
            z = jnp.linalg.solve(temporal_system(hz, smoothness),
                                 gz.reshape(-1)).reshape(tt, k - 1)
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
        w, iters, conv = smooth_admm(h, g, smoothness, constraint, admm_iterations)
    elif constraint != "none":
        w, iters, conv = bounded_lsq(h, g, constraint, max_iter=max_iter,
                                     screen=screen_iterations)
    r = (w @ b - d) * m3
    fit = _rms((r * r).sum(-1), count, dtype)
    nan = jnp.full((), jnp.nan, dtype)
    status = jnp.where(valid, jnp.where(conv, Status.ok, Status.max_iterations),
                       Status.too_few_markers).astype(jnp.int32)
    return LSQResult(jnp.where(valid[:, None], w, zero), jnp.where(valid, fit, nan), valid,
                     status, iters.astype(jnp.int32))


# its traced program kept in the cache directory (_export.py): a warm process skips the trace
_lsq_impl = exported(_lsq_impl, namedtuples=(LSQResult,))

#: Frames per chunk of lsq_blend (a long take, or every take in reconstruct's fixed chunks): the
#: frames of a chunk iterate the active set together, so a smaller chunk pads a short take less
#: (measured on 1,000 pipeline frames, convex K=25: 195 ms in chunks of 1024, 400 ms in 4096);
#: on long takes 512 to 4096 cost the same per frame.
_LSQ_CHUNK = 1024


def _lsq_chunk(offset, databank, ridge, smoothness, min_markers, t, **static):
    """:func:`_lsq_impl` under the _batching kernel contract (frames are independent)."""
    del offset
    return _lsq_impl(databank, t, ridge, smoothness, min_markers, **static)


def lsq_blend(databank: Databank, targets, *, constraint: str = "convex", ridge=0.0,
              temporal_smoothness=0.0, min_markers: int = 3, max_iterations: int | None = None,
              admm_iterations: int = 2000, screen_iterations: int | None = None, devices=None,
              mesh=None, fixed_chunks: bool = False, progress=None) -> LSQResult:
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
    screen_iterations : int >= 0, optional
        ADMM screening iterations of the bounded solvers (speed only: every frame's result is
        an exact KKT point either way); 0 runs the exact active-set method alone. Default
        ``max(100, 4 K)`` for ``"convex"`` (the sum constraint settles slower on larger banks:
        1,000 noisy ICT frames took 38 / 58 ms with 100 / 300 iterations at K=25, 293 / 240 ms
        at K=53) and 100 otherwise.
    devices : int or sequence of jax.Device, optional
        Shard the frames over these devices (a count of local devices, or the devices); equal
        to the one-device result to float tolerance. Not with ``temporal_smoothness``. See
        docs/scaling.md.
    mesh : jax.sharding.Mesh, optional
        Instead of ``devices``: a 1-D mesh.
    fixed_chunks : bool or int, default False
        Run every take in full chunks of 1024 frames (one compiled program for any length; what
        the pipeline's solvers do) instead of padding a short take to its bucket; an int: in
        full chunks of that many frames (the Hybrid's cross-validation and solve share chunks
        of 128: one program for both).
    progress : object with ``update(n)``, optional
        Advanced by the frames of each chunk (e.g. a tqdm bar).

    Without ``temporal_smoothness`` the frames are independent: a take of up to 1024 frames is padded
    (with missing frames) to one of 4 sizes per octave and a longer one runs in chunks of 1024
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
    if screen_iterations is None:
        screen_iterations = max(100, 4 * k) if constraint == "convex" else 100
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
    chunk = _LSQ_CHUNK
    if not isinstance(fixed_chunks, (bool, np.bool_)):
        chunk = check_positive(fixed_chunks, "fixed_chunks", integer=True)
    masked = (not is_concrete(t)) or bool(np.isnan(np.asarray(t)).any())
    args = (databank, vals["ridge"], vals["temporal_smoothness"],
            jnp.asarray(min_markers, jnp.int32))
    static = dict(constraint=constraint, masked=masked, max_iter=max_iter, smooth=smooth,
                  admm_iterations=admm_iterations, screen_iterations=screen_iterations)
    if smooth:  # frames coupled in time: the whole take in one system
        out = _lsq_chunk(0, *args, t, **static)
    else:  # per frame: buckets / fixed chunks of frames (_batching), NaN padding frames
        out = map_frames(_lsq_chunk, args, (t,), fill=np.nan, static=static, chunk=chunk,
                         mesh=frame_mesh(devices, mesh), fixed=bool(fixed_chunks),
                         progress=progress)
    out = _flag_non_finite(out)
    if single:
        out = LSQResult(*(x[0] for x in out))
    return out
