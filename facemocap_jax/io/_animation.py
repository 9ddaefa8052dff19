"""Dense animations: the ``.npz`` layout of the command line and OBJ sequences."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._checks import check_positive
from ._common import (
    MeshFormatError,
    _atomic_target,
    _atomic_write_bytes,
    _check_size,
    _read_path,
    _write_path,
    read_npz,
)
from ._mesh import _obj_bytes


class Animation(NamedTuple):
    """A dense animation read by :func:`load_animation`.

    Attributes
    ----------
    vertices : (T, V, 3) float32
        Vertex positions per frame.
    faces : (F, 3) int32
        Triangles shared by all frames.
    rate : float
        Frames per second.
    valid : (T,) bool
        False for frames that the writer marked as failed (their vertices may be NaN).
    """

    vertices: Float[Array, "T V 3"]
    faces: Int[Array, "F 3"]
    rate: float
    valid: Bool[Array, " T"]



def _frames_faces(frames, faces) -> tuple[np.ndarray, np.ndarray]:
    fr = np.asarray(frames)
    if fr.dtype == object or not np.issubdtype(fr.dtype, np.number):
        raise ValueError(f"frames must be a float array, got dtype {fr.dtype}")
    if fr.ndim != 3 or fr.shape[-1] != 3 or fr.shape[0] == 0 or fr.shape[1] == 0:
        raise ValueError(f"frames must have shape (T, V, 3) with T, V >= 1, got {fr.shape}")
    fa = np.asarray(faces)
    if fa.ndim != 2 or fa.shape[1] != 3 or fa.shape[0] == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {fa.shape}")
    if not np.issubdtype(fa.dtype, np.integer):
        raise ValueError(f"faces must be an integer array, got dtype {fa.dtype}")
    if fa.min() < 0 or fa.max() >= fr.shape[1]:
        raise ValueError(f"faces must hold indices in [0, {fr.shape[1]}), got values in "
                         f"[{fa.min()}, {fa.max()}]")
    return fr, fa



def save_animation(path, frames, faces, *, rate: float = 30.0, valid=None,
                   compress: bool = True) -> None:
    """Write a dense animation as an ``.npz`` file (the command line's output format).

    Parameters
    ----------
    path : str or os.PathLike
        Destination; ``.npz`` is the expected suffix (not enforced). The folder must exist.
    frames : (T, V, 3) float
        Vertex positions per frame; stored as float32 ``vertices``.
    faces : (F, 3) int
        Triangles; stored as int32 ``faces``.
    rate : float, default 30.0
        Frames per second, > 0; stored as float64 ``rate``.
    valid : (T,) bool, optional
        Per-frame success flags (stored as ``valid``; all True when omitted). Frames whose
        flag is False may hold NaN; NaN or inf in a valid frame raises ``ValueError``.
    compress : bool, default True
        ``np.savez_compressed`` (True) or ``np.savez``.
    """
    fr, fa = _frames_faces(frames, faces)
    rate = check_positive(rate, "rate")
    T = fr.shape[0]
    if valid is None:
        ok = np.ones(T, dtype=bool)
    else:
        ok = np.asarray(valid)
        if ok.shape != (T,) or ok.dtype != bool:
            raise ValueError(f"valid must be a bool array of shape ({T},), got {ok.dtype} "
                             f"{ok.shape}")
    v32 = fr.astype(np.float32)
    bad = ~np.isfinite(v32).reshape(T, -1).all(axis=1) & ok
    if bad.any():
        raise ValueError(f"frames holds NaN/inf (or values beyond float32) in {int(bad.sum())} "
                         f"frames marked valid, first frame {int(np.argmax(bad))}; pass "
                         "valid=... to flag failed frames")
    p = _write_path(path)
    save = np.savez_compressed if compress else np.savez
    arrays = {"vertices": v32, "faces": fa.astype(np.int32), "rate": np.float64(rate), "valid": ok}
    with _atomic_target(p, lambda tmp: _verify_npz(tmp, p, arrays)) as tmp:
        with open(tmp, "wb") as fh:
            save(fh, **arrays)
            size = fh.tell()
        _check_size(tmp, p, size)


def _verify_npz(tmp: str, path: Path, arrays: dict) -> None:
    """The temp file is a whole npz archive holding the arrays' names and shapes."""
    try:
        with np.load(tmp, allow_pickle=False) as z:
            ok = sorted(z.files) == sorted(arrays) and all(
                z[k].shape == np.shape(v) for k, v in arrays.items() if k != "vertices")
    except Exception as err:
        raise OSError(f"writing {str(path)!r} failed: the temporary file does not read back "
                      f"({err}); the destination is unchanged") from None
    if not ok:
        raise OSError(f"writing {str(path)!r} failed: the temporary file does not hold the "
                      "arrays written; the destination is unchanged")


def load_animation(path) -> Animation:
    """Read an animation written by :func:`save_animation`.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.npz`` file with ``vertices`` (T, V, 3), ``faces`` (F, 3), ``rate`` and optionally
        ``valid`` (T,).

    Returns
    -------
    Animation
        ``vertices`` (T, V, 3) float32, ``faces`` (F, 3) int32, ``rate`` float, ``valid``
        (T,) bool.
    """
    p = _read_path(path, "animation file")
    z = read_npz(p, ("vertices", "faces", "rate"), MeshFormatError, optional=("valid",))
    v, f, rate = z["vertices"], z["faces"], z["rate"]
    ok = z["valid"] if "valid" in z else np.ones(v.shape[:1], dtype=bool)
    try:
        v, f = _frames_faces(v, f)
        rate = check_positive(rate, "rate")
    except ValueError as err:
        raise MeshFormatError(f"{str(p)!r}: {err}") from None
    if ok.shape != v.shape[:1] or ok.dtype != bool:
        raise MeshFormatError(f"{str(p)!r}: valid must be bool ({v.shape[0]},), got "
                                f"{ok.dtype} {ok.shape}")
    return Animation(jnp.asarray(v.astype(np.float32)), jnp.asarray(f.astype(np.int32)),
                     float(rate), jnp.asarray(ok))


def save_obj_sequence(folder, frames, faces, *, prefix: str = "frame_") -> list[Path]:
    """Write one OBJ per frame, ``<folder>/<prefix><index>.obj`` (index zero-padded).

    Parameters
    ----------
    folder : str or os.PathLike
        An existing folder.
    frames : (T, V, 3) float
        Vertex positions per frame (written with 9 significant digits for float32, 17 for
        float64).
    faces : (F, 3) int
        Triangles shared by all frames.
    prefix : str, default "frame_"
        File name prefix.

    Returns
    -------
    paths : list of pathlib.Path, length T
        The files written, in frame order. Each is written atomically.
    """
    fr, fa = _frames_faces(frames, faces)
    if isinstance(folder, (bytes, bytearray)) or not isinstance(folder, (str, os.PathLike)):
        raise ValueError(f"folder must be a str or os.PathLike, got {type(folder).__name__}")
    d = Path(folder)
    if not d.is_dir():
        raise FileNotFoundError(f"folder does not exist: {str(d)!r}")
    if not np.all(np.isfinite(fr)):
        raise ValueError("frames must be finite for an OBJ sequence; found NaN/inf")
    if not isinstance(prefix, str):
        raise ValueError(f"prefix must be a str, got {type(prefix).__name__}")
    if os.sep in prefix or (os.altsep and os.altsep in prefix):
        raise ValueError(f"prefix must be a file name prefix without separators, got {prefix!r}")
    width = max(5, len(str(fr.shape[0] - 1)))
    paths = []
    for t in range(fr.shape[0]):
        p = d / f"{prefix}{t:0{width}d}.obj"
        _atomic_write_bytes(p, _obj_bytes(fr[t], fa))
        paths.append(p)
    return paths


