"""The :class:`~facemocap_jax.Animation` formats: one writer (and reader) per suffix, chosen by
:func:`~facemocap_jax.save_animation` / :func:`~facemocap_jax.load_animation` through
:mod:`._registry`.

=================  ===========================================================================
``.glb``/``.gltf``  glTF 2.0: neutral mesh + one morph target per basis element + a weights
                    animation at the take's rate (+ marker nodes); metres (see ``_gltf``).
``.npz``            linear (``neutral``, ``faces``, ``basis``, ``coefficients``, names, rate,
                    valid, markers, diagnostics) or, with ``dense=True``, ``vertices`` (T, V, 3)
                    streamed chunk by chunk into the archive (never all frames in memory).
``.csv``            the named coefficients per frame: ``frame,time,valid,<basis names>``.
``.c3d``            virtual markers: the solved surface at the marker points, same names and
                    rate as the take (needs ``solved_markers``).
a folder            one OBJ per frame (streamed in chunks).
=================  ===========================================================================

Every file is written atomically (a temporary file in the destination folder replaces the
destination only when complete).
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from .._files import (
    _atomic_target,
    _atomic_write_bytes,
    _atomic_write_files,
    _check_size,
)
from .._validate import check_positive
from ..types import DEFAULT_CHUNK, Animation, MarkerTake
from ._c3d import save_c3d
from ._common import MeshFormatError, read_npz
from ._gltf import read_gltf, write_gltf
from ._mesh import _obj_bytes

__all__ = ["save_obj_sequence"]

_LINEAR_KEYS = ("neutral", "faces", "basis", "coefficients", "rate")


def _npz_linear(anim: Animation, fh) -> None:
    arrays = {"format": np.array("facemocap-linear-1"),
              "neutral": np.asarray(anim.neutral, np.float32),
              "faces": np.asarray(anim.faces, np.int32),
              "basis": np.asarray(anim.basis, np.float32),
              "coefficients": np.asarray(anim.coefficients, np.float32),
              "basis_names": np.asarray(anim.basis_names, dtype=str),
              "rate": np.float64(anim.rate), "valid": np.asarray(anim.valid, bool),
              "units": np.array(anim.units)}
    for name in ("markers", "solved_markers", "fitness", "status", "offsets", "head_rotation"):
        x = getattr(anim, name)
        if x is not None:
            arrays[name] = np.asarray(x)
    if anim.markers is not None or anim.solved_markers is not None:
        arrays["marker_names"] = np.asarray(anim.marker_names, dtype=str)
    np.savez(fh, **arrays)


def _npz_dense(anim: Animation, fh, chunk: int, progress) -> None:
    """``vertices`` streamed into the zip entry chunk by chunk (ZIP64 for > 4 GB)."""
    t, v = anim.n_frames, anim.n_vertices
    small = {"faces": np.asarray(anim.faces, np.int32), "rate": np.float64(anim.rate),
             "valid": np.asarray(anim.valid, bool), "units": np.array(anim.units)}
    with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        with zf.open("vertices.npy", "w", force_zip64=True) as ent:
            np.lib.format.write_array_header_1_0(
                ent, {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)),
                      "fortran_order": False, "shape": (t, v, 3)})
            valid = small["valid"]
            for a, block in anim.iter_frames(chunk_size=chunk):
                ok = valid[a:a + block.shape[0]]
                if not ok.all():
                    block = np.where(ok[:, None, None], block, np.nan)
                block = np.ascontiguousarray(block, np.float32)
                ent.write(memoryview(block).cast("B"))  # the chunk's bytes, not a copy
                if progress is not None:
                    progress(block.shape[0])
        for name, arr in small.items():
            with zf.open(f"{name}.npy", "w") as ent:
                np.lib.format.write_array(ent, arr, allow_pickle=False)


def _csv_bytes(anim: Animation) -> bytes:
    names = anim.basis_names
    bad = [n for n in names if any(c in n for c in ',"\n\r')]
    if bad:
        raise ValueError(f"basis_names must not hold commas, quotes or newlines for CSV, got {bad}")
    t = anim.n_frames
    c = np.asarray(anim.coefficients, np.float64)
    cols = [np.arange(t).astype(str), np.char.mod("%.6f", np.arange(t) / anim.rate),
            np.asarray(anim.valid).astype(int).astype(str)]
    cols += [np.char.mod("%.9g", c[:, k]) for k in range(c.shape[1])]
    rows = [",".join(r) for r in zip(*cols)]
    header = ",".join(("frame", "time", "valid", *names))
    return ("\n".join([header, *rows]) + "\n").encode()


def _write_objs(d: Path, block: np.ndarray, faces: np.ndarray, prefix: str, first: int,
                width: int) -> list[Path]:
    """One OBJ per frame of ``block``, numbered from ``first``, each written atomically."""
    paths = []
    for i in range(block.shape[0]):
        p = d / f"{prefix}{first + i:0{width}d}.obj"
        _atomic_write_bytes(p, _obj_bytes(block[i], faces))
        paths.append(p)
    return paths


def _obj_folder(anim: Animation, d: Path, chunk: int, progress) -> list[Path]:
    faces = np.asarray(anim.faces)
    width = max(5, len(str(anim.n_frames - 1)))
    paths = []
    for a, block in anim.iter_frames(chunk_size=chunk):
        paths += _write_objs(d, block, faces, "frame_", a, width)
        if progress is not None:
            progress(block.shape[0])
    return paths


def _verify_npz(tmp: str, path: Path, names) -> None:
    """The temp file is a whole npz archive listing the arrays written (read before the rename)."""
    try:
        with zipfile.ZipFile(tmp) as zf:
            files = {n.removesuffix(".npy") for n in zf.namelist()}
    except Exception as err:
        raise OSError(f"writing {str(path)!r} failed: the temporary file does not read back "
                      f"({err}); the destination is unchanged") from None
    if not set(names) <= files:
        raise OSError(f"writing {str(path)!r} failed: the temporary file lacks "
                      f"{sorted(set(names) - files)}; the destination is unchanged")


# ----------------------------------------------------------------------------------------------
# the writers and readers of :mod:`._registry` (``save_animation`` / ``load_animation`` there)


def _save_gltf(anim: Animation, p: Path, *, markers: bool = True, **_) -> list[Path]:
    """``.glb`` (one file) or ``.gltf`` + ``<stem>.bin``, written together."""
    write_gltf(anim, p, _atomic_write_files, markers=markers)
    return [p] if p.suffix.lower() == ".glb" else [p.with_suffix(".bin"), p]


def _save_npz(anim: Animation, p: Path, *, dense: bool = False, chunk_size: int = DEFAULT_CHUNK,
              progress=None, **_) -> list[Path]:
    """The linear npz, or with ``dense`` the ``vertices`` streamed chunk by chunk."""
    need = ("vertices", "faces", "rate") if dense else ("neutral", "basis", "coefficients")
    with _atomic_target(p, lambda tmp: _verify_npz(tmp, p, need)) as tmp:
        with open(tmp, "wb") as fh:
            if dense:
                _npz_dense(anim, fh, chunk_size, progress)
            else:
                _npz_linear(anim, fh)
            size = fh.tell()
        _check_size(tmp, p, size)
    return [p]


def _save_csv(anim: Animation, p: Path, **_) -> list[Path]:
    """The named coefficients per frame."""
    _atomic_write_bytes(p, _csv_bytes(anim))
    return [p]


def _save_c3d(anim: Animation, p: Path, **_) -> list[Path]:
    """Virtual markers: the solved surface at the marker points."""
    if anim.solved_markers is None:
        raise ValueError("anim has no solved_markers: a .c3d of virtual markers needs the solved "
                         "surface at the marker points (animations from fm.reconstruct have it)")
    units = {"mm": 0.1, "cm": 1.0, "m": 100.0}[anim.units]
    take = MarkerTake(np.asarray(anim.solved_markers, np.float64) * units, anim.marker_names,
                      anim.rate)
    save_c3d(take, p)
    return [p]


def _load_gltf(p: Path) -> Animation:
    """A glTF / GLB animation (:func:`._gltf.read_gltf`)."""
    return read_gltf(p, MeshFormatError)


def _load_npz(p: Path) -> Animation:
    """A linear or dense npz animation."""
    z = read_npz(p, ("faces", "rate"), MeshFormatError,
                  optional=("vertices", "neutral", "basis", "coefficients", "basis_names",
                            "valid", "units", "markers", "solved_markers", "marker_names",
                            "fitness", "status", "offsets", "head_rotation"))
    try:
        rate = check_positive(float(np.asarray(z["rate"]).reshape(-1)[0]), "rate")
        units = str(z["units"]) if "units" in z else "cm"
        valid = z.get("valid")
        if "vertices" in z:
            v = z["vertices"]
            return Animation.from_frames(v, z["faces"], rate, valid=valid, units=units)
        missing = [k for k in _LINEAR_KEYS if k not in z]
        if missing:
            raise ValueError(f"it has neither 'vertices' nor the linear arrays {missing}")
        opt = {k: z[k] for k in ("markers", "solved_markers", "fitness", "status", "offsets",
                                 "head_rotation") if k in z}
        return Animation(z["neutral"], z["faces"], z["basis"], z["coefficients"], rate,
                         basis_names=[str(x) for x in z["basis_names"]] if "basis_names" in z
                         else None, valid=valid,
                         marker_names=[str(x) for x in z["marker_names"]]
                         if "marker_names" in z else None, units=units, **opt)
    except (ValueError, IndexError, TypeError) as err:
        raise MeshFormatError(f"{str(p)!r}: {err}") from None


# ----------------------------------------------------------------------------------------------
# OBJ sequences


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
    return _write_objs(d, fr, fa, prefix, 0, width)


