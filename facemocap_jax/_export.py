"""Traced programs kept across processes (``jax.export``), next to the compilation cache (private).

JAX's persistent compilation cache (:mod:`._cache`) keeps compiled executables, but a fresh
process still traces every jitted kernel in Python and lowers it to StableHLO before it can look
the executable up (issue 22; measured in fresh processes with a warm cache, load ~10 on 2 cores:
the first ``_normalize_kernel`` call 0.63-0.94 s traced, 0.23-0.31 s deserialized;
``_fit_rigid_kernel`` 0.35-0.46 s against 0.13-0.20 s). :func:`exported` wraps a
jitted kernel so that a process serializes its traced program (``jax.export``) into the cache
directory once, and later processes deserialize it instead of tracing: calling the deserialized
program lowers a call to the stored module (no Python tracing of the kernel) and its executable
comes from the compilation cache as before.

Rules (those of the compilation cache):

* Nothing happens without a cache directory in use (``facemocap_jax.cache_dir()`` is None:
  ``FACEMOCAP_CACHE_DIR=`` empty, or the user turned JAX's cache off); the files go under
  ``<cache dir>/exported/``, the user's own JAX cache directory included when they chose one.
* An entry's name is a hash of the kernel's name, every argument's shape, dtype and weak type,
  the argument tree, ``jax_enable_x64`` and the promotion settings, the backend, the jax and
  jaxlib versions, the package version and a hash of the sources of the package modules the
  kernel's module reaches through its globals (transitively): a new package or jax version, or
  an edited source file the kernel can trace, never reuses an old entry.
* Entries are written atomically (:mod:`._files`); an entry that cannot be read or
  deserialized, or whose stored signature is not the call's, is ignored (the kernel is traced
  as without this module, and the entry written anew).
* Traced arguments (an outer ``jit``, ``vmap``, ``shard_map``), a keyword argument that is not
  plain hashable configuration, or no
  ``flatbuffers`` package (``jax.export``'s serialization needs it) call the jitted kernel
  itself.

The deserialized program is wrapped in a ``jax.jit`` function carrying the kernel's name, so
JAX's compile log and cache entries keep it (``jit(_normalize_kernel)``).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import sys
import threading
import types
from pathlib import Path

import jax
import numpy as np

__all__ = ["exported"]

#: Folder of the serialized programs inside the cache directory.
SUBDIR = "exported"

_lock = threading.Lock()
_state: dict = {"source": {}, "ok": None}


def _package_modules(name: str) -> list[str]:
    """The package's modules that module ``name`` reaches through its globals (modules and
    the modules of the objects it imported), transitively: those its kernels can trace."""
    pkg = __name__.split(".")[0]
    seen, todo = set(), [name]
    while todo:
        mod = sys.modules.get(todo.pop())
        if mod is None or mod.__name__ in seen or not getattr(mod, "__file__", None):
            continue
        seen.add(mod.__name__)
        for v in vars(mod).values():
            m = v.__name__ if isinstance(v, types.ModuleType) else getattr(v, "__module__", None)
            if isinstance(m, str) and (m == pkg or m.startswith(pkg + ".")) and m not in seen:
                todo.append(m)
    return sorted(seen)


def _source_hash(name: str) -> str:
    """sha256 of the sources of the package modules that module ``name`` reaches (once per
    process and module): editing any of them makes new entries."""
    got = _state["source"].get(name)
    if got is None:
        h = hashlib.sha256()
        for m in _package_modules(name):
            h.update(m.encode())
            h.update(Path(sys.modules[m].__file__).read_bytes())
        got = _state["source"][name] = h.hexdigest()
    return got


def _available() -> bool:
    """jax.export's serialization can run (it needs the ``flatbuffers`` package)."""
    if _state["ok"] is None:
        _state["ok"] = importlib.util.find_spec("flatbuffers") is not None
    return _state["ok"]


def _folder() -> Path | None:
    from ._cache import cache_dir

    d = cache_dir()
    return None if d is None else Path(d) / SUBDIR


def _signature(args) -> tuple | None:
    """(treedef, ((shape, dtype, weak_type), ...)) of concrete arguments; None if any is
    traced or is not an array or scalar, or the tree's text is not the same in every process
    (an object's address in a static field)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    if " at 0x" in str(tree):
        return None
    sig = []
    for x in leaves:
        if isinstance(x, jax.core.Tracer):
            return None
        if isinstance(x, jax.Array):
            sig.append((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))))
        elif isinstance(x, (np.ndarray, np.generic)):
            sig.append((tuple(x.shape), str(jax.dtypes.canonicalize_dtype(x.dtype)), False))
        elif isinstance(x, (bool, int, float)):
            aval = jax.typeof(x)
            sig.append(((), str(aval.dtype), True))
        else:
            return None
    return tree, tuple(sig)


def _static(static: dict) -> tuple | None:
    """The static keyword arguments as a sorted tuple (None: a value that is not plain
    hashable configuration, which is then not exported)."""
    plain = (str, int, float, bool, type(None))

    def ok(v):
        return isinstance(v, plain) or (isinstance(v, tuple) and all(map(ok, v)))

    if not all(ok(v) for v in static.values()) or " at 0x" in repr(static):
        return None
    return tuple(sorted((k, type(v).__name__, v) for k, v in static.items()))


def _key(name: str, sig: tuple, module: str) -> str:
    pkg = sys.modules.get("facemocap_jax")
    import jaxlib

    cfg = jax.config
    parts = (name, str(sig[0]), repr(sig[1:]), bool(cfg.jax_enable_x64),
             str(cfg.jax_numpy_dtype_promotion), str(cfg.jax_numpy_rank_promotion),
             str(cfg.jax_default_matmul_precision), jax.default_backend(), jax.__version__,
             jaxlib.__version__, getattr(pkg, "__version__", "?"), _source_hash(module))
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:32]


def _named_call(exp, name: str):
    """``jax.jit`` of the deserialized program (a function of the arguments' leaves), named
    like the kernel; called with the arguments themselves."""

    def call(*leaves):
        return exp.call(*leaves)

    call.__name__ = call.__qualname__ = name
    jitted = jax.jit(call)
    return lambda *args: jitted(*jax.tree_util.tree_leaves(args))


def _flat(fn, tree, static: dict, name: str):
    """``fn`` as a jitted function of the arguments' leaves (so a custom pytree argument, e.g.
    an equinox Module, needs no serialization of its own: its structure is in the key)."""

    def flat(*leaves):
        return fn(*jax.tree_util.tree_unflatten(tree, leaves), **static)

    flat.__name__ = flat.__qualname__ = name
    return jax.jit(flat)


def _matches(exp, name: str, args) -> bool:
    try:
        avals = tuple(jax.typeof(x) for x in jax.tree_util.tree_leaves(args))
        return (exp.fun_name.endswith(name) and exp.nr_devices == 1
                and jax.export.default_export_platform() in exp.platforms
                and len(exp.in_avals) == len(avals)
                and all(a.shape == b.shape and a.dtype == b.dtype
                        for a, b in zip(exp.in_avals, avals)))
    except Exception:  # a foreign object: never trusted
        return False


class _Exported:
    """A jitted kernel that keeps its traced program in the cache directory (see module)."""

    def __init__(self, fn):
        self._fn = fn
        self._name = getattr(fn, "__name__", "kernel")
        self._module = getattr(fn, "__module__", None) or __name__
        self._calls: dict[tuple, object] = {}
        functools.update_wrapper(self, fn)

    def __getattr__(self, attr):  # lower, _cache_size, ...: those of the jitted kernel
        return getattr(self._fn, attr)

    def __hash__(self):
        return hash(self._fn)

    def __eq__(self, other):
        return self is other

    def __call__(self, *args, **static):
        if not _available():
            return self._fn(*args, **static)
        sig = _signature(args)
        static_key = _static(static)
        if sig is None or static_key is None:
            return self._fn(*args, **static)
        sig = (*sig, static_key)
        call = self._calls.get(sig)
        if call is None:
            folder = _folder()
            if folder is None:
                return self._fn(*args, **static)
            with _lock:
                call = self._calls.get(sig)
                if call is None:
                    call = self._load_or_export(folder, sig, args, static)
                    self._calls[sig] = call
        if call is self._fn:
            return self._fn(*args, **static)
        return call(*args)

    def _load_or_export(self, folder: Path, sig: tuple, args, static: dict):
        from jax import export

        path = folder / f"{self._name.lstrip('_')}-{_key(self._name, sig, self._module)}.jaxexport"
        try:
            exp = export.deserialize(bytearray(path.read_bytes()))
            if _matches(exp, self._name, args):
                return _named_call(exp, self._name)
        except Exception:  # missing, half-written by an old writer, corrupt, foreign: ignored
            pass
        try:
            exp = export.export(_flat(self._fn, sig[0], static, self._name))(
                *jax.tree_util.tree_leaves(args))
            data = exp.serialize()
        except Exception:  # a program jax.export cannot serialize: the kernel as it is
            return self._fn
        try:
            from ._files import _atomic_write_bytes

            folder.mkdir(parents=True, exist_ok=True)
            _atomic_write_bytes(path, bytes(data))
        except OSError:  # read-only or full: this process still uses the program
            pass
        return _named_call(exp, self._name)


_registry: list = []


def exported(fn, *, namedtuples: tuple = ()):
    """Wrap the jitted kernel ``fn`` so its traced program is kept in the cache directory.

    Parameters
    ----------
    fn : jax.stages.Wrapped
        A ``jax.jit`` function: positional pytrees of arrays, and static arguments (if any)
        given by keyword with plain hashable values (str, int, float, bool, None, tuples).
        They are part of an entry's key; the program is called with the positional ones.
    namedtuples : tuple of NamedTuple classes
        NamedTuple types among ``fn``'s outputs (e.g. a result tuple): registered with
        ``jax.export`` here, at import, so a fresh process can deserialize them. An output type
        jax.export cannot serialize makes ``fn`` run as it is (traced).

    Returns
    -------
    callable
        Called like ``fn``, with the same results; attributes (``lower``, ...) are ``fn``'s.
    """
    if namedtuples and _available():
        from jax import export

        for nt in namedtuples:
            try:
                export.register_namedtuple_serialization(
                    nt, serialized_name=f"{nt.__module__}.{nt.__qualname__}")
            except ValueError:  # registered already (a reload)
                pass
    obj = _Exported(fn)
    _registry.append(obj)
    return obj


def clear() -> None:
    """Forget this process's deserialized programs (tests)."""
    _state["source"].clear()
    for obj in _registry:
        obj._calls.clear()
