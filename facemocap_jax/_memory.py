"""Host and device memory helpers shared by every stage.

Host arrays placed on the device without compiling (:func:`device_array`), host-side loops over
long takes in blocks of ``HOST_BLOCK`` frames (:func:`host_blocks`, :func:`point_distances`,
:func:`finite_points`), and handing freed heap pages back to the OS between the stages of a
long take (:func:`release_memory`).
"""

from __future__ import annotations

from collections.abc import Iterator

import jax
import numpy as np

__all__: list[str] = []


def device_array(x, dtype=None) -> jax.Array:
    """``x`` on the default device without compiling anything.

    In jax 0.10 ``jnp.asarray`` of a NumPy array binds a ``stage`` primitive that compiles once
    per shape, so host results turned into arrays with it recompile for every take length;
    ``jax.device_put`` copies without a program.
    """
    if isinstance(x, jax.Array) and (dtype is None or x.dtype == np.dtype(dtype)):
        return x
    return jax.device_put(np.asarray(x, dtype))


#: Frames per block of the host-side helpers below (float64 temporaries of one block only).
HOST_BLOCK = 65536


def host_blocks(n: int) -> Iterator[slice]:
    """Slices of ``HOST_BLOCK`` frames covering ``range(n)``: host-side work on a long take
    holds the temporaries of one block only."""
    for a in range(0, n, HOST_BLOCK):
        yield slice(a, min(a + HOST_BLOCK, n))


def point_distances(x, center) -> np.ndarray:
    """(T, M) float32 distances of the points ``x`` (T, M, 3) from ``center`` (3,), in ``x``'s
    float precision (at least float32) one block of ``HOST_BLOCK`` frames at a time (no
    (T, M, 3) temporary of a long take). NaN where a point has NaN; a distance beyond float32
    (or whose square overflows) is float32's largest value, so finite points give finite
    distances."""
    x = np.asarray(x)
    dt = np.result_type(x.dtype, np.float32)
    c = np.asarray(center, dt)
    out = np.empty(x.shape[:-1], np.float32)
    big = float(np.finfo(np.float32).max)
    with np.errstate(invalid="ignore", over="ignore"):
        for b in host_blocks(x.shape[0]):
            blk = x[b]
            sq = np.square(blk[..., 0] - c[0])  # per coordinate: 3x faster than a reduction
            sq += np.square(blk[..., 1] - c[1])  # over a last axis of length 3
            sq += np.square(blk[..., 2] - c[2])
            out[b] = np.minimum(np.sqrt(sq), big)
    return out


def finite_points(x) -> np.ndarray:
    """(...) True where the point ``x[..., :]`` (last axis 3) is finite in all coordinates
    (7x faster than ``np.isfinite(x).all(-1)``, a reduction over a length-3 axis)."""
    f = np.isfinite(np.asarray(x))
    return f[..., 0] & f[..., 1] & f[..., 2]


def release_memory(n_frames: int) -> None:
    """Hand the C heap's free pages back to the OS (glibc ``malloc_trim``; nothing elsewhere),
    for takes of at least ``TRIM_FRAMES`` frames (a trim costs ~4 ms: 13 ms of a 71 ms
    1,000-frame reconstruction when it ran for every take).

    The per-chunk buffers of a long take are below glibc's mmap threshold, so after a stage
    they sit free but resident in the heap arenas; trimming between the stages of a long take
    keeps its peak resident set near what is alive (measured: 1.66 -> 1.38 GB peak for a
    300,000-frame hybrid reconstruction to GLB).
    """
    global _LIBC
    if n_frames < TRIM_FRAMES:
        return
    if _LIBC is None:
        try:
            import ctypes

            _LIBC = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC(0)


_LIBC = None
#: Takes shorter than this are not worth a heap trim (see :func:`release_memory`).
TRIM_FRAMES = 20_000
