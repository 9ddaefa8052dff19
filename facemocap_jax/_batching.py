"""Batching helpers for per-item kernels (private).

Kernels are written for one item (one point, one ray, one frame) and batched here, so that
memory and compiled shapes stay bounded whatever the number of items:

- :func:`chunked_map`: apply a function over the leading axis of a pytree of ``(N, ...)`` arrays
  in fixed-size chunks (``lax.map`` over chunks, ``vmap`` inside a chunk), inside ``jit``; peak
  memory is one chunk's worth of intermediates.
- :func:`bucket` and :func:`map_frames`: run a per-frame kernel over the frame axis of a take
  from the host. A short take (``T <= chunk``) is padded with filler frames (NaN markers: every
  stage flags them invalid) to one of 4 sizes per octave and sliced back; a long take runs in
  fixed-size chunks (the last one padded), so any long length compiles nothing new and holds one
  chunk of the kernel's intermediates at a time. Outputs are assembled on the host.
- ``fixed=True`` runs every take, short or long, in full chunks (every take length runs the
  same compiled programs; what ``reconstruct`` does); ``mesh`` shards the frame axis over
  devices; ``progress`` is advanced per step. The callers pass them explicitly.
- :func:`frame_mesh`: the 1-D ``jax.sharding.Mesh`` of ``devices=`` / ``mesh=`` arguments. Each
  step of :func:`map_frames` then gives every device one block of frames (``NamedSharding``
  over the mesh's axis, everything else replicated) through ``shard_map``, so each device runs
  the single-device program on a block of the single-device size.

The kernel contract of :func:`map_frames`: ``kernel(offset, *args, *frames, **static)`` where
``offset`` is the (traced int32) index in the take of the first frame of the block, ``args``
are replicated pytrees (databank, options), ``frames`` arrays whose leading axis is the frame
axis, ``static`` hashable keyword arguments; it returns a pytree of per-frame outputs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = ["chunked_map", "bucket", "map_frames", "iter_chunks", "frame_mesh",
           "CHUNK", "DENSE_CHUNK", "MIN_BUCKET"]

#: Frames per chunk of a long take, and the largest bucket of a short one.
CHUNK = 4096
#: Frames per chunk of the kernels that make dense (V, 3) frames (blend, apply_clone,
#: Animation.iter_chunks): one chunk of a 24k-vertex face is 74 MB in float32.
DENSE_CHUNK = 256
#: The smallest bucket.
MIN_BUCKET = 16
#: Name of the frame axis of the meshes made by :func:`frame_mesh`.
AXIS = "frames"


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


# ----------------------------------------------------------------------------------------------
# frame-count buckets


def bucket(n: int, *, largest: int = CHUNK) -> int:
    """Frame count ``n`` padded up to one of 4 sizes per octave (<= 25% padding), >= 16.

    ``16, 20, 24, 28, 32, 40, ..., 896, 1024, 1280, ...``; capped at ``largest`` (a take longer
    than that runs in chunks of ``largest`` frames, see :func:`map_frames`).
    """
    n = int(n)
    if n <= MIN_BUCKET:
        return min(MIN_BUCKET, largest)
    step = 1 << max(0, (n - 1).bit_length() - 3)
    return min(-(-n // step) * step, largest)


def _plan(n: int, chunk: int, fixed: bool, n_dev: int) -> tuple[int, int]:
    """(frames per device per step, number of steps) for ``n`` frames."""
    if fixed or n > chunk * n_dev:
        per = chunk
    else:
        per = bucket(-(-n // n_dev), largest=chunk)
    return per, -(-n // (per * n_dev))


# ----------------------------------------------------------------------------------------------
# devices


def frame_mesh(devices=None, mesh=None) -> Mesh | None:
    """The 1-D device mesh of a ``devices=`` / ``mesh=`` argument pair (None when both are None).

    Parameters
    ----------
    devices : int, sequence of jax.Device or jax.sharding.Mesh, optional
        A count of local devices (the first ``devices`` of ``jax.local_devices()``), the
        devices themselves, or a 1-D mesh (as ``mesh``).
    mesh : jax.sharding.Mesh, optional
        A mesh with one axis (the frame axis); for multi-host runs, a mesh over
        ``jax.devices()`` after ``jax.distributed.initialize()``.
    """
    if devices is not None and mesh is not None:
        raise ValueError("give devices= or mesh=, not both")
    if isinstance(devices, Mesh):
        devices, mesh = None, devices
    if mesh is not None:
        if not isinstance(mesh, Mesh):
            raise ValueError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
        if len(mesh.axis_names) != 1:
            raise ValueError(f"mesh must have one axis (the frame axis), got axes "
                             f"{tuple(mesh.axis_names)}")
        return mesh
    if devices is None:
        return None
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        local = jax.local_devices()
        if not 1 <= int(devices) <= len(local):
            raise ValueError(f"devices must be between 1 and the {len(local)} local devices, "
                             f"got {int(devices)}")
        devs = local[: int(devices)]
    elif isinstance(devices, Sequence) and not isinstance(devices, (str, bytes)):
        devs = list(devices)
        if not devs or not all(isinstance(d, jax.Device) for d in devs):
            raise ValueError(f"devices must be an int or a non-empty sequence of jax devices, "
                             f"got {devices!r}")
        if len(set(devs)) != len(devs):
            raise ValueError(f"devices must be distinct, got {devs}")
    else:
        raise ValueError(f"devices must be an int or a sequence of jax devices, got "
                         f"{type(devices).__name__}: {devices!r}")
    return Mesh(np.asarray(devs, dtype=object), (AXIS,))


# ----------------------------------------------------------------------------------------------
# map_frames


def _concrete(tree) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _host(x) -> np.ndarray:
    """A host copy (a view for CPU arrays) of an output, gathered across processes if needed."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _replicate(tree, mesh: Mesh):
    rep = NamedSharding(mesh, P())

    def put(x):
        if not isinstance(x, (jax.Array, np.ndarray, np.generic)):
            return x
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.device_put(x, rep)
        if jax.process_count() == 1:
            return jax.device_put(x, rep)
        a = np.asarray(x)
        return jax.make_array_from_callback(a.shape, rep, lambda idx: a[idx])

    return jax.tree_util.tree_map(put, tree)


@functools.lru_cache(maxsize=64)
def _sharded(kernel, mesh: Mesh, static: tuple):
    """``kernel`` over a frame-sharded block: each device runs it on its own frames, the
    offset shifted to its block (cached, so a mesh and configuration compile once)."""
    axis = mesh.axis_names[0]
    kw = dict(static)

    def body(offset, args, frames):
        local = jax.tree_util.tree_leaves(frames)[0].shape[0]
        off = offset + jax.lax.axis_index(axis).astype(offset.dtype) * local
        return kernel(off, *args, *frames, **kw)

    return jax.jit(jax.shard_map(body, mesh=mesh, in_specs=(P(), P(), P(axis)),
                                 out_specs=P(axis), check_vma=False))


def iter_chunks(kernel: Callable, args: tuple, frames: tuple, *, fill, chunk: int = CHUNK,
                fixed: bool = False, mesh: Mesh | None = None, static: dict | None = None,
                progress=None) -> Iterator[tuple[int, int, object]]:
    """Run ``kernel`` over the frame axis step by step; yields ``(start, stop, outputs)``.

    ``outputs`` is the kernel's pytree as host numpy arrays of ``stop - start`` frames (the
    padding removed). Concrete input only (see :func:`map_frames` for the arguments).
    """
    fixed = bool(fixed)
    static = tuple(sorted((static or {}).items()))
    host = [np.asarray(x) for x in frames]
    n = host[0].shape[0]
    fills = tuple(fill) if isinstance(fill, (tuple, list)) else (fill,) * len(host)
    n_dev = 1 if mesh is None else mesh.devices.size
    per, steps = _plan(n, chunk, fixed, n_dev)
    size = per * n_dev
    if mesh is not None:
        call = _sharded(kernel, mesh, static)
        args = _replicate(args, mesh)
        shard = NamedSharding(mesh, P(mesh.axis_names[0]))
    else:
        kw = dict(static)
        call = lambda off, a, f: kernel(off, *a, *f, **kw)  # noqa: E731
    own_bar = progress is True
    if own_bar:
        from tqdm.auto import tqdm

        progress = tqdm(total=n, unit="frame", leave=False)

    def block(a):
        b = min(a + size, n)
        parts = []
        for x, fv in zip(host, fills):
            c = x[a:b]
            if b - a < size:
                pad = np.full((size - (b - a),) + x.shape[1:], fv, x.dtype)
                c = np.concatenate([c, pad])
            parts.append(c)
        if mesh is not None:
            parts = [jax.make_array_from_callback(c.shape, shard, lambda idx, c=c: c[idx])
                     for c in parts]
        return call(np.int32(a), args, tuple(parts)), b

    try:
        pending = block(0)
        for s in range(steps):
            a = s * size
            out, b = pending
            if s + 1 < steps:  # dispatch the next block before copying this one out
                pending = block(a + size)
            res = jax.tree_util.tree_map(lambda y, m=b - a: _host(y)[:m], out)
            if progress:
                progress.update(b - a)
            yield a, b, res
    finally:
        if own_bar:
            progress.close()


def map_frames(kernel: Callable, args: tuple, frames: tuple, *, fill, chunk: int = CHUNK,
               fixed: bool = False, mesh: Mesh | None = None, static: dict | None = None,
               host: bool = False, progress=None):
    """Apply ``kernel`` to every frame of a take in buckets / fixed-size chunks.

    Parameters
    ----------
    kernel : callable
        ``kernel(offset, *args, *frames, **static) -> pytree of (n, ...)`` for a block of ``n``
        frames starting at take frame ``offset`` (int32, traced). Frames must be independent.
    args : tuple
        Arguments shared by every frame (replicated across devices).
    frames : tuple of (T, ...) arrays
        Per-frame arguments, same T.
    fill : scalar or tuple of scalars
        Value of the padding frames, per frame argument (NaN for marker positions and targets,
        which every stage flags invalid; 0 for weights).
    chunk : int
        Frames per chunk (per device) of a long take; largest bucket of a short one.
    fixed : bool, optional
        Every take, short or long, runs in full chunks (one compiled size for any length).
    mesh : jax.sharding.Mesh, optional
        Shard each step's frames over this 1-D mesh.
    static : dict, optional
        Hashable keyword arguments of ``kernel``.
    host : bool
        Return numpy arrays (else JAX arrays on the default device).
    progress : object with ``update(n)``, or True
        Advanced by the frames of each step (True: a tqdm bar of its own).

    Returns
    -------
    pytree of (T, ...) arrays
        The kernel's outputs for the T frames. Under an outer ``jit`` (traced input) the kernel
        is called once on the whole input instead.
    """
    kw = dict(static or {})
    n = int(np.shape(frames[0])[0])
    if not _concrete((args, frames)) or n == 0:
        return kernel(jnp.int32(0), *args, *frames, **kw)
    if mesh is None and not fixed and n == bucket(n, largest=chunk) and progress is None:
        out = kernel(np.int32(0), *args, *frames, **kw)  # exactly one bucket: no padding
        return jax.tree_util.tree_map(np.array, out) if host else out  # writable
    leaves = treedef = None
    for a, b, res in iter_chunks(kernel, args, frames, fill=fill, chunk=chunk, fixed=fixed,
                                 mesh=mesh, static=static, progress=progress):
        got, td = jax.tree_util.tree_flatten(res)
        if leaves is None:
            treedef = td
            leaves = [np.empty((n,) + x.shape[1:], x.dtype) for x in got]
        for dst, src in zip(leaves, got):
            dst[a:b] = src
    if not host:
        for i in range(len(leaves)):  # one leaf at a time: the host copy is freed after each
            leaves[i] = jax.device_put(leaves[i])
    return jax.tree_util.tree_unflatten(treedef, leaves)
