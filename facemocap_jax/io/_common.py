"""Shared pieces of the readers and writers: errors, path checks, atomic writes, units, npz."""

from __future__ import annotations

import os
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .._checks import check_option, default_float
from ..types import MarkerTake

_UNITS_TO_CM = {"mm": 0.1, "cm": 1.0, "m": 100.0}


class MeshFormatError(ValueError):
    """A mesh or animation file that cannot be read (bad syntax, bad indices, no triangles)."""


class MarkerFormatError(ValueError):
    """A marker file (TRC, CSV, npz) whose content does not match its format."""


class C3DFormatError(MarkerFormatError):
    """A C3D file that is not a C3D file, is corrupt, or is truncated."""



# ----------------------------------------------------------------------------------------------
# paths and atomic writes


def _read_path(path, what: str = "file") -> Path:
    if isinstance(path, (bytes, bytearray)) or not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} not found: {str(p)!r}")
    if p.is_dir():
        raise IsADirectoryError(f"{what} path is a directory, expected a file: {str(p)!r}")
    return p


def _write_path(path) -> Path:
    if isinstance(path, (bytes, bytearray)) or not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"the folder of {str(p)!r} does not exist: {str(parent)!r}")
    if p.is_dir():
        raise IsADirectoryError(f"path is a directory, expected a file name: {str(p)!r}")
    return p


def _umask() -> int:
    try:  # Linux: read it without changing it (os.umask is process-wide, racy under threads)
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


class _Terminated(BaseException):
    """SIGTERM arrived while a file was being written (private: turned into a re-delivery)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise _Terminated(signum)


@contextmanager
def _term_guard() -> Iterator[None]:
    """While a write runs, SIGTERM raises instead of killing the process, so that the ``except``
    of :func:`_atomic_target` removes the temp file. Only in the main thread (Python delivers
    signals there), never when SIGTERM is ignored; the previous handler is restored."""
    prev = None
    if threading.current_thread() is threading.main_thread():
        try:
            if signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN:
                prev = signal.signal(signal.SIGTERM, _raise_terminated)
                prev = signal.SIG_DFL if prev is None else prev
        except (ValueError, OSError):  # no signals here (embedded interpreter)
            prev = None
    try:
        yield
    finally:
        if prev is not None:
            signal.signal(signal.SIGTERM, prev)


def _fsync(tmp: str) -> None:
    fd = os.open(tmp, os.O_RDWR)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _check_size(tmp: str, path: Path, expected: int) -> None:
    got = os.path.getsize(tmp)
    if got != expected:
        raise OSError(f"writing {str(path)!r} failed: the temporary file holds {got} bytes, "
                      f"expected {expected} (disk full?); the destination is unchanged")


@contextmanager
def _atomic_targets(paths: Sequence[Path], verify: Sequence[Callable[[str], None] | None]
                    ) -> Iterator[list[str]]:
    """Yield one temporary file name next to each of ``paths``; when the body is done, flush
    and ``verify`` every one, and only then move each onto its path (so files written together,
    a .gltf and its .bin, are replaced together or not at all).

    On any error, KeyboardInterrupt or SIGTERM the temp files are removed and ``paths`` are
    unchanged; an OS error (disk full, ...) names the destination. A SIGTERM is then passed on
    to the handler that was installed before (by default it ends the process).
    """
    tmps: list[str] = []
    try:
        with _term_guard():
            for path in paths:
                folder = str(path.parent) if str(path.parent) else "."
                try:
                    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.",
                                               suffix=".tmp" + path.suffix)
                except OSError as err:  # read-only folder, ...: name the destination
                    raise type(err)(err.errno, f"cannot write {str(path)!r}: cannot create a "
                                    f"file in the folder {folder!r} ({err.strerror})") from None
                os.close(fd)
                tmps.append(tmp)
            try:
                yield list(tmps)
                for tmp in tmps:
                    _fsync(tmp)
            except OSError as err:
                if err.errno is None or err.filename is not None and err.filename not in tmps:
                    raise
                raise type(err)(err.errno, f"writing {', '.join(repr(str(p)) for p in paths)} "
                                f"failed ({err.strerror}); the destination is unchanged") \
                    from None
            for tmp, check in zip(tmps, verify):
                if check is not None:
                    check(tmp)
            mode = 0o666 & ~_umask()
            for tmp in tmps:
                os.chmod(tmp, mode)
            for tmp, path in zip(tmps, paths):
                os.replace(tmp, path)
    except BaseException as err:
        for tmp in tmps:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        if isinstance(err, _Terminated):
            signal.raise_signal(err.signum)  # the previous handler runs (default: terminate)
            raise InterruptedError(f"writing {str(paths[0])!r} was interrupted by signal "
                                   f"{err.signum}; the destination is unchanged") from None
        raise


@contextmanager
def _atomic_target(path: Path, verify: Callable[[str], None] | None = None) -> Iterator[str]:
    """Yield a temporary file name next to ``path``; move it onto ``path`` on success
    (:func:`_atomic_targets` with one file: flushed, ``verify(tmp)``, then ``os.replace``)."""
    with _atomic_targets([path], [verify]) as tmps:
        yield tmps[0]


class LazyPart(NamedTuple):
    """A part of a file made only when it is written (so a writer never holds every part of a
    large file at once): ``make()`` returns a contiguous array or bytes of ``nbytes`` bytes."""

    nbytes: int
    make: Callable[[], object]


def _part_size(part) -> int:
    return int(part.nbytes) if hasattr(part, "nbytes") else len(part)


def _part_data(part):
    """The bytes-like data of a part (a :class:`LazyPart` is made now, and its size checked)."""
    if not isinstance(part, LazyPart):
        return part
    data = part.make()
    if _part_size(data) != part.nbytes:
        raise RuntimeError(f"a lazily made part has {_part_size(data)} bytes, expected "
                           f"{part.nbytes}")
    return data


def _parts(data) -> list:
    """``data`` (bytes, or a sequence of parts) as a list of parts."""
    return [data] if isinstance(data, (bytes, bytearray, memoryview)) else list(data)


def _atomic_write_files(items: Sequence[tuple[Path, object]]) -> None:
    """Write ``(path, data)`` pairs atomically and together; each temp file's size is checked.

    ``data`` is ``bytes`` or a sequence of parts (bytes, contiguous numpy arrays,
    :class:`LazyPart`) written one after the other, so a large file is never assembled in
    memory first.
    """
    paths = [p for p, _ in items]
    parts = [_parts(d) for _, d in items]
    checks = [partial(_check_size, path=p, expected=sum(map(_part_size, ps)))
              for p, ps in zip(paths, parts)]
    with _atomic_targets(paths, checks) as tmps:
        for tmp, ps in zip(tmps, parts):
            with open(tmp, "wb") as fh:
                for part in ps:
                    fh.write(_part_data(part))


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    _atomic_write_files([(path, data)])


def _suffix(path: Path, allowed: Sequence[str], what: str) -> str:
    ext = path.suffix.lower().lstrip(".")
    if ext not in allowed:
        raise ValueError(f"{what} format is chosen by the file suffix, one of "
                         f"{tuple('.' + a for a in allowed)}; got {path.suffix!r} in {str(path)!r}")
    return ext


def _fmt_for(dtype) -> str:
    return "%.17g" if np.dtype(dtype) == np.float64 else "%.9g"



# ----------------------------------------------------------------------------------------------
# npz


def read_npz(p: Path, keys: Sequence[str], error=ValueError, *, optional: Sequence[str] = (),
             what: str = "") -> dict:
    """The named arrays of an ``.npz`` file (no pickles), read once.

    Parameters
    ----------
    p : pathlib.Path
        The file.
    keys : sequence of str
        Arrays that must be present.
    error : type, default ValueError
        The exception raised (with the file name and what is wrong).
    optional : sequence of str
        Arrays returned when present. With neither ``keys`` nor ``optional`` naming an array it
        is not returned, unless ``optional`` is ``"*"`` (every array).
    what : str
        A prefix for the messages (the calling function's name).
    """
    pre = f"{what}: " if what else ""
    try:
        z = np.load(str(p), allow_pickle=False)
    except Exception as err:  # not a zip / not npz / truncated
        raise error(f"{pre}{str(p)!r} is not an npz file (cannot read it as an .npz archive: "
                    f"{err})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise error(f"{pre}{str(p)!r} is not an npz file (cannot read it as an .npz archive: "
                    "it holds a single array)")
    with z:
        missing = [k for k in keys if k not in z.files]
        if missing:
            raise error(f"{pre}{str(p)!r} is not the expected file; it lacks the arrays "
                        f"{missing} (it has {sorted(z.files)})")
        names = z.files if optional == "*" else [k for k in (*keys, *optional) if k in z.files]
        try:
            for k in names:
                _check_npy_size(z.zip, k)
            return {k: z[k] for k in names}
        except Exception as err:
            raise error(f"{pre}cannot read {str(p)!r} ({err})") from None


def _check_npy_size(zf, key: str) -> None:
    """The array ``key`` of an npz archive declares no more bytes than its entry holds (so a
    corrupt header cannot make numpy allocate terabytes before the read fails)."""
    info = zf.getinfo(key + ".npy")
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)  # 2.0 and 3.0: the same layout
        shape, _, dtype = read(fh)
        head = fh.tell() if fh.seekable() else 0
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if dtype.hasobject or need > info.file_size - head:
        raise ValueError(f"the array {key!r} declares shape {shape} of {dtype} ({need} bytes) "
                         f"but its entry holds {info.file_size - head} bytes")


# ----------------------------------------------------------------------------------------------
# markers: shared helpers


def _check_take(take) -> tuple[np.ndarray, tuple[str, ...], float]:
    if not isinstance(take, MarkerTake):
        raise ValueError(f"take must be a facemocap_jax.MarkerTake, got {type(take).__name__}")
    pos = np.asarray(take.positions)
    if pos.shape[0] == 0 or pos.shape[1] == 0:
        raise ValueError(f"take must hold at least one frame and one marker, got positions "
                         f"of shape {pos.shape}")
    return pos, take.names, float(take.rate)


_UNIT_WORDS = {"millimeters": "mm", "millimetres": "mm", "millimeter": "mm", "millimetre": "mm",
               "centimeters": "cm", "centimetres": "cm", "centimeter": "cm", "centimetre": "cm",
               "meters": "m", "metres": "m", "meter": "m", "metre": "m"}


def _unit_factor(file_units: str, units: str, path: Path, err=MarkerFormatError) -> float:
    """Factor from ``file_units`` to ``units``. Unit words may be cut short (C3D writers store
    ``'mete'`` or ``'mill'``): three or more letters that start exactly one unit's name read as
    that unit."""
    check_option(units, "units", tuple(_UNITS_TO_CM))
    fu = str(file_units).strip().lower()
    if fu not in _UNITS_TO_CM:
        hits = {u for w, u in _UNIT_WORDS.items() if len(fu) >= 3 and w.startswith(fu)}
        if len(hits) != 1:
            raise err(f"{str(path)!r}: unknown units {file_units!r}; expected one of "
                      f"{tuple(_UNITS_TO_CM)} (pass file_units= to override)")
        fu = hits.pop()
    return _UNITS_TO_CM[fu] / _UNITS_TO_CM[units]


def _finish(pos64: np.ndarray, names, rate, factor: float, path: Path) -> MarkerTake:
    """The take of a marker file: scaled, a sample with a NaN coordinate all NaN, in the
    default float; values beyond its range and a bad take (duplicate names, ...) are errors
    naming the file."""
    with np.errstate(over="ignore", invalid="ignore"):
        pos = (pos64 * factor).astype(default_float())
    pos[np.isnan(pos).any(axis=-1)] = np.nan
    inf = np.isinf(pos).any(axis=-1)
    if inf.any():
        t, m = (int(i) for i in np.argwhere(inf)[0])
        raise MarkerFormatError(
            f"{str(path)!r}: {int(inf.sum())} samples are infinite or beyond the {pos.dtype} "
            f"range once scaled (first: frame {t + 1}, marker {names[m]!r}, file value "
            f"{pos64[t, m].tolist()})")
    try:
        return MarkerTake(pos, tuple(names), rate)
    except ValueError as err:
        raise MarkerFormatError(f"{str(path)!r}: {err}") from None


def _unique_names(labels: Sequence[str]) -> list[str]:
    out: list[str] = []
    seen: set[str] = set()
    for i, lab in enumerate(labels):
        base = lab if lab else f"M{i + 1:03d}"
        name, k = base, 2
        while name in seen:
            name, k = f"{base}_{k}", k + 1
        seen.add(name)
        out.append(name)
    return out


def _scaled_for_write(pos: np.ndarray, units: str) -> np.ndarray:
    check_option(units, "units", tuple(_UNITS_TO_CM))
    if units == "cm":
        return pos
    scaled = pos.astype(np.float64) / _UNITS_TO_CM[units]
    big = np.abs(scaled) > np.finfo(pos.dtype).max
    if big.any():
        t, m = (int(i) for i in np.argwhere(big.any(axis=-1))[0])
        raise ValueError(f"take positions exceed the {pos.dtype} range once converted to "
                         f"{units} ({int(big.any(axis=-1).sum())} samples; first: frame {t}, "
                         f"marker {m}, {pos[t, m].tolist()} cm)")
    return scaled.astype(pos.dtype)


