"""Paths and atomic file writes shared by every writer (``io`` and the reports).

:func:`_read_path` / :func:`_write_path` check a path before reading or writing it. Every file
write goes through :func:`_atomic_targets`: a temporary file next to each destination, flushed,
checked (its size, or a format's own check) and then moved onto the destination with
``os.replace``; on any error, KeyboardInterrupt or SIGTERM the temporary files are removed and
the destinations are unchanged. :func:`_atomic_write_files` writes bytes or sequences of parts
(:class:`LazyPart` made only when written) that way.
"""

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

__all__: list[str] = []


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


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (a temporary file in the same folder, fsynced, its
    size checked, then renamed; the old file stays on any failure or signal): what a new export
    format's writer should use (``fm.io.atomic_write_bytes``).

    Parameters
    ----------
    path : str or os.PathLike
        Destination (its folder must exist).
    data : bytes
    """
    _atomic_write_bytes(_write_path(path), bytes(data))
