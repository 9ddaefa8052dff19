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

_state: dict = {"dir": None, "done": False}


def _default_dir() -> Path | None:
    """The directory the environment asks for (None: the cache is turned off)."""
    if ENV in os.environ:
        value = os.environ[ENV]
        return Path(value).expanduser() if value.strip() else None
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "facemocap_jax"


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
    why = _writable(path)
    if why is not None:
        warnings.warn(f"facemocap_jax: the compilation cache directory {str(path)!r} is not "
                      f"writable ({why}); running without a persistent compilation cache (set "
                      f"{ENV} to another directory, or to an empty value to turn it off)",
                      RuntimeWarning, stacklevel=3)
        return None
    if cfg.jax_persistent_cache_min_compile_time_secs == 1.0:  # JAX's default: every program
        cfg.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if cfg.jax_persistent_cache_min_entry_size_bytes == 0:  # JAX's default: no size floor
        cfg.update("jax_persistent_cache_min_entry_size_bytes", -1)
    cfg.update("jax_compilation_cache_dir", str(path))
    from jax.experimental.compilation_cache import compilation_cache as _cc

    _cc.reset_cache()  # a program compiled before the import must not have fixed "no cache"
    _state["dir"] = str(path)
    return str(path)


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
