"""JAX's persistent compilation cache, on by default (private; ``fm.cache_dir()`` is public).

Nearly all of a first ``reconstruct`` in a fresh process is XLA compilation (issue 22). JAX can
keep compiled programs on disk across processes (``jax_compilation_cache_dir``); importing
``facemocap_jax`` turns that on, once, with:

* the directory ``$FACEMOCAP_CACHE_DIR`` when that variable is set (an empty value turns the
  cache off), else ``$XDG_CACHE_HOME/facemocap_jax``, else ``~/.cache/facemocap_jax``;
* every program cached, however quick to compile (``jax_persistent_cache_min_compile_time_secs
  = 0``, no size floor): the default ``reconstruct`` compiles ~25 programs, and the small ones
  together still cost about a second (docs/scaling.md).

Nothing is changed when the user already chose a cache directory (``jax_compilation_cache_dir``,
e.g. ``JAX_COMPILATION_CACHE_DIR``) or turned the cache off (``jax_enable_compilation_cache =
False``): ``cache_dir()`` then reports theirs (or None). Thresholds the user set stay as set. A
directory that cannot be created or written gives one warning and no cache, never an error.
Nothing is written anywhere but that directory. Processes on one machine (CLI calls, Dask
workers: they import the package) share it.

In that directory (ours, not a user's own) JAX's file cache is replaced by :class:`_CheckedCache`
(issue 30): an entry is written to a temporary file and renamed (a full disk or a kill leaves no
half-written entry); an entry that does not decompress (truncated, damaged: zlib's checksum, or
zstd's frame) is removed with one warning naming it and compiled anew, and an entry JAX could not
load is replaced when JAX writes it again (JAX's own cache never replaces an existing file, so one
broken entry warned and recompiled in every later run). A directory that exists and can be read
but not written (a render farm's shared, pre-filled cache), or any directory with
``$FACEMOCAP_CACHE_READONLY=1``, is used read-only: entries are read, nothing is written (no
warning per program; one warning when the directory was found unwritable, none when asked for).
Root ignores file permissions, so the tests use the variable.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import jax

__all__ = ["cache_dir", "enable_cache"]

#: Environment variable naming the cache directory ("" turns the cache off).
ENV = "FACEMOCAP_CACHE_DIR"
#: Environment variable: "1" uses the cache directory read-only (a shared, pre-filled cache).
ENV_READONLY = "FACEMOCAP_CACHE_READONLY"

_state: dict = {"dir": None, "done": False, "read_only": False, "patched": False}


def _default_dir() -> Path | None:
    """The directory the environment asks for (None: the cache is turned off)."""
    if ENV in os.environ:
        value = os.environ[ENV]
        return Path(value).expanduser() if value.strip() else None
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "facemocap_jax"


def _readable(path: Path) -> bool:
    """``path`` is a directory whose entries can be listed and read."""
    return path.is_dir() and os.access(path, os.R_OK | os.X_OK)


def _writable(path: Path) -> str | None:
    """None when ``path`` exists (created if needed) and takes a file; else why not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def _choose(path: Path) -> bool | None:
    """How to use the directory ``path``: False read-write, True read-only (asked for with
    ``$FACEMOCAP_CACHE_READONLY``, or found readable but not writable: one warning), None not
    at all (one warning)."""
    if os.environ.get(ENV_READONLY, "").strip().lower() in ("1", "true", "yes"):
        if _readable(path):
            return True
        warnings.warn(f"facemocap_jax: {ENV_READONLY}=1 but the compilation cache directory "
                      f"{str(path)!r} is not a readable directory; running without a "
                      f"persistent compilation cache", RuntimeWarning, stacklevel=4)
        return None
    why = _writable(path)
    if why is None:
        return False
    if _readable(path):
        warnings.warn(f"facemocap_jax: the compilation cache directory {str(path)!r} is not "
                      f"writable ({why}); using it read-only (set {ENV_READONLY}=1 to say so "
                      f"and silence this)", RuntimeWarning, stacklevel=4)
        return True
    warnings.warn(f"facemocap_jax: the compilation cache directory {str(path)!r} is not "
                  f"writable ({why}); running without a persistent compilation cache (set "
                  f"{ENV} to another directory, or to an empty value to turn it off)",
                  RuntimeWarning, stacklevel=4)
    return None


def enable_cache() -> str | None:
    """Turn the persistent compilation cache on (once per process; what the import does).

    Returns
    -------
    str or None
        The cache directory in use (the user's own when they configured one), or None.
    """
    if _state["done"]:
        return cache_dir()
    _state["done"] = True
    cfg = jax.config
    if cfg.jax_compilation_cache_dir or not cfg.jax_enable_compilation_cache:
        return cache_dir()  # the user's own choice: left alone
    path = _default_dir()
    if path is None:
        return None
    read_only = _choose(path)
    if read_only is None:
        return None
    if cfg.jax_persistent_cache_min_compile_time_secs == 1.0:  # JAX's default: every program
        cfg.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if cfg.jax_persistent_cache_min_entry_size_bytes == 0:  # JAX's default: no size floor
        cfg.update("jax_persistent_cache_min_entry_size_bytes", -1)
    cfg.update("jax_compilation_cache_dir", str(path))
    from jax.experimental.compilation_cache import compilation_cache as _cc

    _state["dir"] = str(path)
    _state["read_only"] = read_only
    _install_checked_cache()
    _cc.reset_cache()  # a program compiled before the import must not have fixed "no cache"
    return str(path)


def read_only() -> bool:
    """Whether the cache directory in use is ours and read-only (nothing may be written)."""
    return bool(_state["read_only"]) and cache_dir() == _state["dir"]


def cache_dir() -> str | None:
    """The persistent compilation cache directory in use, or None.

    ``facemocap_jax`` turns JAX's persistent compilation cache on at import:
    ``$FACEMOCAP_CACHE_DIR`` (an empty value: off), else ``$XDG_CACHE_HOME/facemocap_jax``, else
    ``~/.cache/facemocap_jax``. A cache directory configured through JAX itself
    (``jax_compilation_cache_dir``) is left as it is and reported here. See docs/scaling.md.

    Returns
    -------
    str or None
        The directory, or None when no persistent cache is in use.
    """
    if not jax.config.jax_enable_compilation_cache:
        return None
    d = jax.config.jax_compilation_cache_dir
    return str(d) if d else None


# ----------------------------------------------------------------------------------------------
# JAX's file cache, checked (issue 30)


def _damage(value: bytes) -> str | None:
    """Why a cache entry's bytes cannot be an entry JAX wrote (None: they can)."""
    from jax._src import compilation_cache as _cc

    try:
        raw = _cc.decompress_executable(value)
    except Exception as err:  # zlib's checksum, a truncated stream, a damaged zstd frame
        return f"it does not decompress ({type(err).__name__}: {err})"
    if len(raw) <= _cc._TIME_BYTES:
        return f"it holds no executable ({len(raw)} bytes once decompressed)"
    return None


def _checked_cache_class():
    from jax._src.lru_cache import _CACHE_SUFFIX, LRUCache

    class _CheckedCache(LRUCache):
        """JAX's LRU file cache with damaged entries removed, atomic writes that replace an
        entry JAX could not load, and a read-only mode (see the module)."""

        def __init__(self, path, *, max_size: int, read_only: bool = False):
            self.read_only = read_only
            self._warned: set = set()
            # read-only: no eviction (it writes access times and a lock file)
            super().__init__(path, max_size=-1 if read_only else max_size)

        def _entry(self, key: str) -> Path:
            return Path(str(self.path)) / f"{key}{_CACHE_SUFFIX}"

        def _warn_once(self, what: str, msg: str) -> None:
            if what not in self._warned:
                self._warned.add(what)
                warnings.warn(f"facemocap_jax: {msg}", RuntimeWarning, stacklevel=2)

        def get(self, key: str):
            if not key:
                raise ValueError("key cannot be empty")
            path = self._entry(key)
            if self.eviction_enabled:
                value = super().get(key)
            else:
                try:
                    value = path.read_bytes()
                except FileNotFoundError:
                    return None
            if value is None:
                return None
            why = _damage(value)
            if why is None:
                return value
            if self.read_only:
                self._warn_once(key, f"the compilation cache entry {str(path)!r} is damaged "
                                f"({why}); compiled anew (read-only cache: left as it is)")
                return None
            try:
                path.unlink()
                done = "removed and compiled anew"
            except OSError as err:
                done = f"compiled anew (it could not be removed: {err})"
            self._warn_once(key, f"the compilation cache entry {str(path)!r} is damaged "
                            f"({why}); {done}")
            return None

        def put(self, key: str, value: bytes) -> None:
            if not key:
                raise ValueError("key cannot be empty")
            if self.read_only:
                return
            from ._files import _atomic_write_bytes

            if self.eviction_enabled:
                if len(value) > self.max_size:
                    return super().put(key, value)  # JAX's warning
                self.lock.acquire(timeout=self.lock_timeout_secs)
            try:
                self._evict_if_needed(additional_size=len(value))
                _atomic_write_bytes(self._entry(key), bytes(value))  # replaces a broken one
                if self.eviction_enabled:
                    import time

                    (Path(str(self.path)) / f"{key}-atime").write_bytes(
                        time.time_ns().to_bytes(8, "little"))
            except OSError as err:  # full or read-only: once, not once per program
                self._warn_once("\0write", f"cannot write to the compilation cache "
                                f"{str(self.path)!r} ({err}); compiled programs are not kept")
            finally:
                if self.eviction_enabled:
                    self.lock.release()

    return _CheckedCache


def _install_checked_cache() -> None:
    """Make JAX build a :class:`_CheckedCache` for our directory (its ``get_file_cache``,
    looked up at each cache initialization, wrapped once; other directories: JAX's own)."""
    if _state["patched"]:
        return
    try:  # JAX internals: another JAX version without them keeps JAX's own cache
        from jax._src import compilation_cache as cc

        original = cc.get_file_cache
        cc.decompress_executable, cc._TIME_BYTES, cc.VerificationCache  # noqa: B018
        cls = _checked_cache_class()
    except (ImportError, AttributeError):
        return

    def get_file_cache(path: str):
        if _state["dir"] is None or str(path) != _state["dir"]:
            return original(path)
        cache = cls(path, max_size=jax.config.jax_compilation_cache_max_size,
                    read_only=_state["read_only"])
        if jax.config.jax_compilation_cache_check_contents:
            return cc.VerificationCache(cache), path
        return cache, path

    get_file_cache._facemocap = True
    cc.get_file_cache = get_file_cache
    _state["patched"] = True
