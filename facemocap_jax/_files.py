"""Paths and atomic file writes shared by every writer (``io`` and the reports).

:func:`_read_path` / :func:`_write_path` check a path before reading or writing it. Every file
write goes through :func:`_atomic_targets`: a temporary file next to each destination, flushed,
checked (its size, or a format's own check) and then moved onto the destination with
``os.replace``; on any error, KeyboardInterrupt or SIGTERM the temporary files are removed and
the destinations are unchanged. :func:`_atomic_write_files` writes bytes or sequences of parts
(:class:`LazyPart` made only when written) that way.

Temporary files are named ``.<name>.<pid>.<8 random>.tmp<suffix>`` next to the destination
``<name>``. A process killed by SIGKILL leaves its temp file behind: the next write to that
destination removes such files whose writer process is gone (no live pid on this machine, and
untouched for :data:`_STALE_DEAD_S` seconds), and files of the pid-less pattern of earlier
versions untouched for :data:`_STALE_LEGACY_S` seconds; a live writer's file is never removed.

Several destinations (a .gltf and its .bin) are replaced one after the other; before that, every
existing destination but the last is hard-linked to a temp name, so that when a later rename
fails (or SIGTERM arrives) the ones already replaced are put back: the pair stays the old pair.
A process killed between the renames leaves a new .bin beside the old .gltf, which the glTF
reader detects (the .gltf records the length and SHA-256 of its .bin).
"""

from __future__ import annotations

import os
import re
import secrets
import signal
import tempfile
import threading
import time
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


_STALE_DEAD_S = 60.0  # a dead writer's temp file untouched this long is removed
_STALE_LEGACY_S = 3600.0  # a temp file without a pid (earlier versions) untouched this long
_RESCAN_S = 600.0  # a folder's listing is reused this long (an OBJ sequence writes many files)
_scans: dict[str, tuple[float, list[str]]] = {}
_scans_lock = threading.Lock()


def _tmp_prefix(path: Path) -> str:
    return f".{path.name}.{os.getpid()}."


def _tmp_suffix(path: Path) -> str:
    return ".tmp" + path.suffix


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return True  # not a pid we wrote: keep the file
    if pid == os.getpid():
        return True  # this process (another thread may be writing)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError, OverflowError):
        return True  # exists (another user), or cannot tell: keep it
    return True


def _hidden_temps(folder: str) -> list[str]:
    """The names in ``folder`` that may be temp files (hidden, containing ``.tmp``); the listing
    is cached for :data:`_RESCAN_S` seconds per folder (stale files only come from dead
    processes, so a fresh listing per write is not needed)."""
    key = os.path.abspath(folder)
    now = time.monotonic()
    with _scans_lock:
        hit = _scans.get(key)
        if hit is not None and now - hit[0] < _RESCAN_S:
            return hit[1]
    with os.scandir(folder) as it:
        names = [e.name for e in it if e.name.startswith(".") and ".tmp" in e.name]
    with _scans_lock:
        if len(_scans) > 256:
            _scans.clear()
        _scans[key] = (now, names)
    return names


def _remove_stale_temps(path: Path) -> list[str]:
    """Remove the temp files a dead writer left for ``path`` (see the module docstring); best
    effort, never raises. Returns the names removed."""
    removed: list[str] = []
    try:
        folder = str(path.parent) if str(path.parent) else "."
        name, suffix = re.escape(path.name), re.escape(_tmp_suffix(path))
        ours = re.compile(rf"\.{name}\.(\d+)\.[a-z0-9_]{{8}}{suffix}")
        legacy = re.compile(rf"\.{name}\.[a-z0-9_]{{8}}{suffix}")
        candidates = _hidden_temps(folder)
        now = time.time()
        for cand in candidates:
            m = ours.fullmatch(cand)
            if m is None and legacy.fullmatch(cand) is None:
                continue
            full = os.path.join(folder, cand)
            try:
                st = os.lstat(full)
            except FileNotFoundError:
                continue
            age = now - st.st_mtime
            if m is not None:
                stale = age >= _STALE_DEAD_S and not _pid_alive(int(m.group(1)))
            else:
                stale = age >= _STALE_LEGACY_S
            if stale:
                try:
                    os.unlink(full)
                    removed.append(cand)
                except OSError:
                    pass
        if removed:
            with _scans_lock:
                hit = _scans.get(os.path.abspath(folder))
                if hit is not None:
                    _scans[os.path.abspath(folder)] = (hit[0], [c for c in hit[1]
                                                               if c not in removed])
    except (OSError, ValueError):
        pass
    return removed


def _backup(path: Path) -> str | None:
    """A hard link to the existing ``path`` under a temp name (None: no file, or no links)."""
    folder = str(path.parent) if str(path.parent) else "."
    for _ in range(8):
        bak = os.path.join(folder, f"{_tmp_prefix(path)}{secrets.token_hex(4)}"
                           f"{_tmp_suffix(path)}")
        try:
            os.link(path, bak, follow_symlinks=False)
            return bak
        except FileExistsError:
            continue
        except (OSError, NotImplementedError):
            return None
    return None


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
    backups: list[str] = []
    try:
        with _term_guard():
            for path in paths:
                _remove_stale_temps(path)
                folder = str(path.parent) if str(path.parent) else "."
                try:
                    fd, tmp = tempfile.mkstemp(dir=folder, prefix=_tmp_prefix(path),
                                               suffix=_tmp_suffix(path))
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
            _replace_all(tmps, paths, backups)
    except BaseException as err:
        for tmp in tmps + backups:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        if isinstance(err, _Terminated):
            signal.raise_signal(err.signum)  # the previous handler runs (default: terminate)
            raise InterruptedError(f"writing {str(paths[0])!r} was interrupted by signal "
                                   f"{err.signum}; the destination is unchanged") from None
        raise


def _replace_all(tmps: list[str], paths: Sequence[Path], backups: list[str]) -> None:
    """``os.replace`` each temp file onto its path; if one fails (or SIGTERM arrives), put the
    paths already replaced back (from hard-link backups made first) and raise."""
    saved: list[str | None] = []
    if len(paths) > 1:
        for path in paths[:-1]:
            bak = _backup(path) if os.path.lexists(path) else None
            saved.append(bak)
            if bak is not None:
                backups.append(bak)
    done = 0
    try:
        for tmp, path in zip(tmps, paths):
            os.replace(tmp, path)
            done += 1
    except BaseException as err:
        restored = True
        for i in range(done):
            try:
                if saved[i] is not None:
                    os.replace(saved[i], paths[i])
                else:
                    os.unlink(paths[i])
            except OSError:
                restored = False
        if isinstance(err, OSError) and done:
            state = ("the files already replaced were restored" if restored else
                     "the files already replaced could not all be restored")
            raise OSError(err.errno, f"replacing {', '.join(repr(str(p)) for p in paths)} "
                          f"failed at {str(paths[done])!r} ({err.strerror or err}); "
                          f"{state}") from None
        raise
    for bak in backups:
        try:
            os.unlink(bak)
        except OSError:
            pass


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
