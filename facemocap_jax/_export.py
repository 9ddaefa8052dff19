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
* Entries are written atomically (:mod:`._files`), each with the SHA-256 of its bytes in a
  sidecar file ``<entry>.sha256``, written after it. The digest is checked before the bytes reach
  ``jax.export.deserialize`` (a flipped bit never reaches the StableHLO parser, which can crash).
  An entry with no digest or another one (damaged, half-written by an old writer, replaced),
  that cannot be deserialized, whose stored signature is not the call's, or whose program fails
  on its first call while the kernel itself runs is ignored with one ``RuntimeWarning`` naming
  it: the kernel is traced as without this module, and the entry and its digest written anew
  (not in a read-only cache, :func:`._cache.read_only`). An entry is written only once its
  program has run. The digest catches damage, not a writer who can also rewrite the sidecar:
  as for JAX's own cache, whoever can write the cache directory can make the process run code
  of their choosing (keep a shared cache read-only, ``FACEMOCAP_CACHE_READONLY=1``).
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
import warnings
from pathlib import Path

import jax
import numpy as np

__all__ = ["exported"]

#: Folder of the serialized programs inside the cache directory.
SUBDIR = "exported"
#: Suffix of an entry's digest file (``<entry>.sha256``: 64 hex digits of its SHA-256).
DIGEST = ".sha256"
#: Largest entry read (bytes): a bigger file is not one of ours.
MAX_ENTRY = 1 << 28

_NOTHING = object()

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
                    call, out = self._load_or_export(folder, sig, args, static)
                    self._calls[sig] = call
                    if out is not _NOTHING:
                        return out
        if call is self._fn:
            return self._fn(*args, **static)
        return call(*args)

    def _load_or_export(self, folder: Path, sig: tuple, args, static: dict):
        """``(call, output of this first call)``: the stored program when its entry is sound
        and its first call runs, else the kernel traced (and its entry written anew)."""
        from jax import export

        path = folder / f"{self._name.lstrip('_')}-{_key(self._name, sig, self._module)}.jaxexport"
        data, why = _read_entry(path)
        if data is not None:
            try:
                exp = export.deserialize(bytearray(data))
                ok = _matches(exp, self._name, args)
                why = None if ok else "holds another program (its signature is not the call's)"
            except Exception as err:  # foreign bytes with a digest of their own
                ok, why = False, f"cannot be deserialized ({type(err).__name__}: {err})"
            if ok:
                call = _named_call(exp, self._name)
                try:
                    return call, call(*args)
                except Exception as err:  # e.g. "Failed to deserialize StableHLO"
                    first = err
                out = self._fn(*args, **static)  # raises when the input is at fault
                why = f"failed on its first call ({type(first).__name__}: {first})"
                return self._export(path, sig, args, static, why, out)
        return self._export(path, sig, args, static, why, _NOTHING)

    def _export(self, path: Path, sig: tuple, args, static: dict, why: str | None, out):
        """Trace the kernel into a program, run it once (unless ``out`` is the kernel's output
        already) and write its entry; ``why``: what was wrong with the entry there (warned)."""
        from jax import export

        from ._cache import read_only

        if why is not None:
            warnings.warn(f"facemocap_jax: the cached program {str(path)!r} {why}; ignored and "
                          + ("traced again (read-only cache: left as it is)" if read_only()
                             else "traced again; the entry is rewritten"),
                          RuntimeWarning, stacklevel=4)
        try:
            exp = export.export(_flat(self._fn, sig[0], static, self._name))(
                *jax.tree_util.tree_leaves(args))
            data = bytes(exp.serialize())
        except Exception:  # a program jax.export cannot serialize: the kernel as it is
            return self._fn, (self._fn(*args, **static) if out is _NOTHING else out)
        call = _named_call(exp, self._name)
        if out is _NOTHING:
            try:
                out = call(*args)
            except Exception:  # the re-lowered program does not run: the kernel as it is
                return self._fn, self._fn(*args, **static)
        if not read_only():
            _write_entry(path, data)
        return call, out


def _digest_path(path: Path) -> Path:
    return path.with_name(path.name + DIGEST)


def _read_entry(path: Path) -> tuple[bytes | None, str | None]:
    """``(bytes, None)`` of an entry whose SHA-256 is the one in its digest file, else
    ``(None, why not)`` (``why`` None: there is no entry)."""
    try:
        size = path.stat().st_size
    except OSError:
        return None, None
    if size > MAX_ENTRY:
        return None, f"is {size} bytes, more than any program kept ({MAX_ENTRY})"
    try:
        data = path.read_bytes()
        with open(_digest_path(path), "rb") as fh:
            want = fh.read(65).decode("ascii", "replace").strip()
    except FileNotFoundError:
        return None, f"has no digest file ({_digest_path(path).name})"
    except OSError as err:
        return None, f"cannot be read ({type(err).__name__}: {err})"
    got = hashlib.sha256(data).hexdigest()
    if got != want:
        return None, (f"does not match its digest ({_digest_path(path).name}: sha256 "
                      f"{want[:16]!r}..., the bytes {got[:16]!r}...): damaged or replaced")
    return data, None


def _write_entry(path: Path, data: bytes) -> None:
    """The entry, then its digest (each atomically; a reader of the entry alone, or of a new
    entry with the old digest, sees a mismatch and traces again)."""
    from ._files import _atomic_write_bytes

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write_bytes(path, data)
        _atomic_write_bytes(_digest_path(path), hashlib.sha256(data).hexdigest().encode())
    except OSError:  # read-only or full: this process still uses the program
        pass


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
