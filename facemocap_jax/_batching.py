"""Batching helpers for per-item kernels (private).

Kernels are written for one item (one point, one ray, one frame) and batched here, so that
memory and compiled shapes stay bounded whatever the number of items:

- :func:`chunked_map`: apply a function over the leading axis of a pytree of ``(N, ...)`` arrays
  in fixed-size chunks (``lax.map`` over chunks, ``vmap`` inside a chunk); peak memory is one
  chunk's worth of intermediates.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

__all__ = ["chunked_map"]


def chunked_map(fn: Callable, xs, chunk_size: int, *, batched: bool = False):
    """Apply ``fn`` over the leading axis of ``xs`` in chunks of ``chunk_size`` items.

    Call it inside ``jit``: ``N`` and ``chunk_size`` are static (shapes). With ``N <= chunk_size``
    the function runs once on the whole input. Otherwise ``N`` is padded to a multiple of
    ``chunk_size`` by repeating the first item (so the padding is as valid an input as the data
    and cannot make NaNs), ``jax.lax.map`` runs over the chunks, and the padding is sliced off.

    Parameters
    ----------
    fn : callable
        ``fn(item) -> pytree`` for one item (``batched=False``; it is vmapped), or
        ``fn(chunk) -> pytree`` on a leading axis of any length (``batched=True``; called as is,
        for kernels already written for a block, e.g. a matrix product).
    xs : pytree of (N, ...) arrays
        The items; every leaf has the same leading size N >= 1.
    chunk_size : int
        Items per chunk (static), >= 1.
    batched : bool, default False
        See ``fn``.

    Returns
    -------
    pytree of (N, ...) arrays
        ``fn`` applied to every item, in order.
    """
    f = fn if batched else jax.vmap(fn)
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if n <= chunk_size:
        return f(xs)
    n_chunks = -(-n // chunk_size)
    pad = n_chunks * chunk_size - n

    def split(a):
        if pad:
            a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], axis=0)
        return a.reshape((n_chunks, chunk_size) + a.shape[1:])

    out = jax.lax.map(f, jax.tree_util.tree_map(split, xs))
    return jax.tree_util.tree_map(
        lambda a: a.reshape((n_chunks * chunk_size,) + a.shape[2:])[:n], out)
