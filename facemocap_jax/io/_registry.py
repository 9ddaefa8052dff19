"""The one suffix -> reader / writer table of animations and marker takes, and the functions that
choose by suffix: :func:`save_animation`, :func:`load_animation`, :func:`load_markers` and
:func:`save_markers`.

Adding a format is one reader or writer (in its own module) and one line in the tables below, or
a call of :func:`register_animation_writer` (and its siblings) at run time. The lists of formats
that other modules show or check (``batch``'s ``fmt=``, the CLI) come from
:func:`animation_formats` and :func:`marker_formats`.

Signatures
----------
animation writer
    ``writer(anim, path, *, markers, dense, chunk_size, progress) -> list[Path]``: ``path`` is a
    checked :class:`~pathlib.Path` (its folder exists); the keyword arguments are those of
    :func:`save_animation` (a writer takes ``**options`` and ignores the ones it has no use
    for); it returns the files written.
animation reader
    ``reader(path) -> Animation``, ``path`` an existing file.
marker reader
    ``reader(path, **kwargs) -> MarkerTake``, the keyword arguments of :func:`load_markers`.
marker writer
    ``writer(take, path, **kwargs) -> None``, the keyword arguments of :func:`save_markers`.

Meshes keep their own tables in ``_mesh.py`` (one reader per format, trimesh for glTF).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from .._files import _read_path, _write_path
from .._validate import check_option, check_positive
from ..subjects import strip_subject
from ..types import DEFAULT_CHUNK, Animation, MarkerTake, _check_animation
from ._animation import (
    _load_gltf,
    _load_npz,
    _obj_folder,
    _save_c3d,
    _save_csv,
    _save_gltf,
    _save_npz,
)
from ._c3d import load_c3d, save_c3d
from ._common import _suffix
from ._livelink import _save_livelink_animation, is_livelink_csv
from ._markers import _load_npz_markers
from ._text import load_marker_csv, load_trc, save_marker_csv, save_trc
from ._usd import _load_usd, _save_usd

__all__ = ["save_animation", "load_animation", "load_markers", "save_markers",
           "animation_formats", "marker_formats", "register_animation_writer",
           "register_animation_reader", "register_marker_reader", "register_marker_writer",
           "ANIMATION_FORMATS", "MARKER_FORMATS", "MARKER_WRITE_FORMATS",
           "named_animation_formats", "NAMED_ANIMATION_WRITERS"]

# ----------------------------------------------------------------------------------------------
# the tables (suffix, lower case with its dot -> function); the order is the order of messages

#: Animation writers of :func:`save_animation` (a folder is always one OBJ per frame).
ANIMATION_WRITERS: dict[str, Callable[..., list[Path]]] = {
    ".glb": _save_gltf,
    ".gltf": _save_gltf,
    ".npz": _save_npz,
    ".csv": _save_csv,
    ".c3d": _save_c3d,
    ".usd": _save_usd,
    ".usda": _save_usd,
    ".usdc": _save_usd,
}

#: Animation writers chosen by name, ``save_animation(..., format=name)``, whatever the format
#: of the suffix: name -> (the suffixes the file may have, writer).
NAMED_ANIMATION_WRITERS: dict[str, tuple[tuple[str, ...], Callable[..., list[Path]]]] = {
    "livelink": ((".csv",), _save_livelink_animation),  # Live Link Face CSV (ARKit curves)
}

#: Animation readers of :func:`load_animation`; a suffix not listed is read as ``.npz``.
ANIMATION_READERS: dict[str, Callable[[Path], Animation]] = {
    ".glb": _load_gltf,
    ".gltf": _load_gltf,
    ".npz": _load_npz,
    ".usd": _load_usd,
    ".usda": _load_usd,
    ".usdc": _load_usd,
}

#: Marker take readers of :func:`load_markers`.
MARKER_READERS: dict[str, Callable[..., MarkerTake]] = {
    ".c3d": load_c3d,
    ".trc": load_trc,
    ".csv": load_marker_csv,
    ".npz": _load_npz_markers,
}

#: Marker take writers of :func:`save_markers`.
MARKER_WRITERS: dict[str, Callable[..., None]] = {
    ".c3d": save_c3d,
    ".trc": save_trc,
    ".csv": save_marker_csv,
}

_DEFAULT_ANIMATION_READER = ".npz"

#: The built-in animation formats :func:`save_animation` writes (``"<folder>"``: OBJ frames).
ANIMATION_FORMATS = (*ANIMATION_WRITERS, "<folder>")
#: The built-in marker formats :func:`load_markers` reads.
MARKER_FORMATS = tuple(MARKER_READERS)
#: The built-in marker formats :func:`save_markers` writes.
MARKER_WRITE_FORMATS = tuple(MARKER_WRITERS)


def _formats(table: dict, dot: bool) -> tuple[str, ...]:
    return tuple(table) if dot else tuple(s.lstrip(".") for s in table)


def animation_formats(mode: str = "write", *, dot: bool = True) -> tuple[str, ...]:
    """The animation file suffixes in the registry, in order.

    Parameters
    ----------
    mode : {"write", "read"}
        The suffixes :func:`save_animation` writes, or those :func:`load_animation` reads.
    dot : bool, default True
        ``(".glb", ...)``; ``False`` gives ``("glb", ...)`` (e.g. for a ``fmt=`` option).

    Returns
    -------
    tuple of str
        Lower case; a folder (OBJ frames) is not among them.
    """
    check_option(mode, "mode", ("write", "read"))
    return _formats(ANIMATION_WRITERS if mode == "write" else ANIMATION_READERS, dot)


def named_animation_formats() -> tuple[str, ...]:
    """The names :func:`save_animation` takes as ``format=`` (``("livelink",)``), in order.

    Returns
    -------
    tuple of str
        Each writes its own format whatever the format of its file suffix (the suffixes it
        accepts are in ``NAMED_ANIMATION_WRITERS``).
    """
    return tuple(NAMED_ANIMATION_WRITERS)


def marker_formats(mode: str = "read", *, dot: bool = True) -> tuple[str, ...]:
    """The marker file suffixes in the registry, in order.

    Parameters
    ----------
    mode : {"read", "write"}
        The suffixes :func:`load_markers` reads, or those :func:`save_markers` writes.
    dot : bool, default True
        ``(".c3d", ...)``; ``False`` gives ``("c3d", ...)``.

    Returns
    -------
    tuple of str
        Lower case.
    """
    check_option(mode, "mode", ("read", "write"))
    return _formats(MARKER_READERS if mode == "read" else MARKER_WRITERS, dot)


def _register(table: dict, suffix, fn, what: str) -> None:
    if not isinstance(suffix, str) or not suffix.startswith(".") or len(suffix) < 2 \
            or suffix != suffix.lower() or any(c in suffix for c in "/\\ " + os.sep):
        raise ValueError(f"suffix must be a lower-case file suffix with its dot, like '.abc', "
                         f"got {suffix!r}")
    if not callable(fn):
        raise ValueError(f"the {what} for {suffix!r} must be callable, got {type(fn).__name__}")
    table[suffix] = fn


def register_animation_writer(suffix: str, writer: Callable[..., list[Path]]) -> None:
    """Make :func:`save_animation` write ``suffix`` with ``writer`` (replacing any before).

    Parameters
    ----------
    suffix : str
        Lower case with its dot, e.g. ``".abc"``.
    writer : callable
        ``writer(anim, path, *, markers, dense, chunk_size, progress, **options) -> list[Path]``
        (see the module's notes); it writes atomically (``facemocap_jax._files``).
    """
    _register(ANIMATION_WRITERS, suffix, writer, "animation writer")


def register_animation_reader(suffix: str, reader: Callable[[Path], Animation]) -> None:
    """Make :func:`load_animation` read ``suffix`` with ``reader(path) -> Animation``.

    Parameters
    ----------
    suffix : str
        Lower case with its dot.
    reader : callable
        ``reader(path) -> Animation``.
    """
    _register(ANIMATION_READERS, suffix, reader, "animation reader")


def register_marker_reader(suffix: str, reader: Callable[..., MarkerTake]) -> None:
    """Make :func:`load_markers` read ``suffix`` with ``reader(path, **kwargs) -> MarkerTake``.

    Parameters
    ----------
    suffix : str
        Lower case with its dot.
    reader : callable
        ``reader(path, **kwargs) -> MarkerTake``.
    """
    _register(MARKER_READERS, suffix, reader, "marker reader")


def register_marker_writer(suffix: str, writer: Callable[..., None]) -> None:
    """Make :func:`save_markers` write ``suffix`` with ``writer(take, path, **kwargs)``.

    Parameters
    ----------
    suffix : str
        Lower case with its dot.
    writer : callable
        ``writer(take, path, **kwargs) -> None``, atomic.
    """
    _register(MARKER_WRITERS, suffix, writer, "marker writer")


# ----------------------------------------------------------------------------------------------
# by suffix


def save_animation(anim: Animation, path, *, format: str | None = None, markers: bool = True,
                   dense: bool = False, chunk_size: int = DEFAULT_CHUNK, progress=None):
    """Write an :class:`~facemocap_jax.Animation`; the format follows the suffix, or ``format``.

    Parameters
    ----------
    anim : Animation
    path : str or os.PathLike
        ``.glb``, ``.gltf`` (+ ``<stem>.bin``), ``.npz``, ``.csv``, ``.c3d`` (see
        :func:`animation_formats`), or an existing folder (one OBJ per frame). The folder of a
        file must exist.
    markers : bool, default True
        glTF: include the captured / solved markers as animated empty nodes.
    dense : bool, default False
        ``.npz``: write dense ``vertices`` (T, V, 3) float32 (NaN on invalid frames), streamed
        in chunks, instead of the linear form.
    chunk_size : int
        Frames per chunk for the dense outputs (bounded memory).
    progress : callable, optional
        Called with the number of frames written after each chunk (e.g. ``tqdm.update``).

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    anim = _check_animation(anim)
    chunk = check_positive(chunk_size, "chunk_size", integer=True)
    if isinstance(path, (bytes, bytearray)) or not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    if format is not None:
        check_option(format, "format", (None, *NAMED_ANIMATION_WRITERS))
        suffixes, named = NAMED_ANIMATION_WRITERS[format]
        if p.is_dir() or p.suffix.lower() not in suffixes:
            raise ValueError(f"format={format!r} writes a file ending in "
                             f"{' or '.join(suffixes)}; path must end so, got {str(p)!r}")
        return named(anim, _write_path(p), markers=markers, dense=dense, chunk_size=chunk,
                     progress=progress)
    if p.is_dir():
        return _obj_folder(anim, p, chunk, progress)
    ext = p.suffix.lower()
    writer = ANIMATION_WRITERS.get(ext)
    if writer is None:
        raise ValueError(f"path must end in one of {', '.join(ANIMATION_WRITERS)} or name an "
                         f"existing folder (OBJ frames), got {str(p)!r}")
    p = _write_path(p)
    return writer(anim, p, markers=markers, dense=dense, chunk_size=chunk, progress=progress)


def load_animation(path) -> Animation:
    """Read an animation written by :func:`save_animation` (``.glb``, ``.gltf``, ``.npz``).

    A dense ``.npz`` (``vertices``) gives an Animation with no basis and per-frame ``offsets``;
    a glTF gives the neutral, morph targets, weights and markers back (units from the file's
    ``facemocap`` extras; metres for a foreign glTF).

    Parameters
    ----------
    path : str or os.PathLike
        ``.glb``, ``.gltf`` or ``.npz`` (linear or dense); see :func:`animation_formats`
        (``mode="read"``). Another suffix is read as ``.npz``.

    Returns
    -------
    Animation
    """
    p = _read_path(path, "animation file")
    if p.suffix.lower() == ".csv" and is_livelink_csv(p):
        raise ValueError(f"{str(p)!r} is a Live Link Face CSV: ARKit curves, not an animation; "
                         "read it with fm.load_livelink and drive a databank with "
                         "fm.animation_from_curves(bank, curves)")
    reader = ANIMATION_READERS.get(p.suffix.lower(), ANIMATION_READERS[_DEFAULT_ANIMATION_READER])
    return reader(p)


def load_markers(path, *, subject: str | None = None, **kwargs) -> MarkerTake:
    """Read a marker take, choosing the reader by suffix.

    Parameters
    ----------
    path : str or os.PathLike
        ``.c3d`` (:func:`load_c3d`), ``.trc`` (:func:`load_trc`), ``.csv``
        (:func:`load_marker_csv`) or ``.npz`` (AnimFace layout: ``markers`` (T, M, 3) cm,
        ``marker_names`` (M,), ``frame_rate`` ()); see :func:`marker_formats`.
    subject : str, optional
        Vicon's ``Subject:Marker`` labels: keep this subject's markers, named without the
        prefix (:func:`~facemocap_jax.strip_subject`; the labels are kept as they are without
        it, and the pipeline matches a single subject's labels without the prefix by itself).
    **kwargs
        Passed to the reader (``units``, ``file_units``, ``rate`` for CSV). For ``.npz``,
        ``units`` and ``file_units`` (default ``"cm"``).

    Returns
    -------
    take : MarkerTake
        ``positions`` (T, M, 3) float32 (float64 with x64), cm by default.
    """
    p = _read_path(path, "marker file")
    ext = _suffix(p, marker_formats("read", dot=False), "marker")
    take = MARKER_READERS["." + ext](p, **kwargs)
    return take if subject is None else strip_subject(take, subject, name=repr(str(p)))


def save_markers(take: MarkerTake, path, **kwargs) -> None:
    """Write a take, choosing the writer by suffix (``.c3d``, ``.trc`` or ``.csv``).

    Parameters
    ----------
    take : MarkerTake
        ``positions`` (T, M, 3) in cm.
    path : str or os.PathLike
        Destination; the folder must exist. See :func:`marker_formats` (``mode="write"``).
    **kwargs
        Passed to :func:`save_c3d`, :func:`save_trc` or :func:`save_marker_csv` (``units``).
    """
    ext = _suffix(Path(path), marker_formats("write", dot=False), "marker")
    MARKER_WRITERS["." + ext](take, path, **kwargs)
