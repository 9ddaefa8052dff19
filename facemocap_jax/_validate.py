"""Input validation shared by every stage.

Every public function checks its arguments *before* tracing: shapes, ndim, dtypes and option
strings raise ``ValueError`` naming the argument, the expected and the actual value. Value checks
(finite numbers, index ranges) run only on concrete arrays; under ``jit`` they are skipped here and
the kernels use masks or ``eqx.error_if`` instead.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__: list[str] = []


def is_concrete(x) -> bool:
    """True when ``x`` holds values (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def _shape_str(shape: Sequence) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"


def check_shape(x, name: str, shape: Sequence, *, what: str | None = None) -> None:
    """Raise ``ValueError`` unless ``x.shape`` matches ``shape`` (``None`` = any size).

    ``what`` is an optional human label for the expected shape, e.g. ``"(V, 3)"``.
    """
    expected = what or _shape_str(shape)
    xs = tuple(np.shape(x))
    if len(xs) != len(shape) or any(s is not None and s != a for s, a in zip(shape, xs)):
        raise ValueError(f"{name} must have shape {expected}, got {xs}")


def default_float():
    """The default float dtype: float64 when the user enabled x64, else float32."""
    return jnp.result_type(float)


def float_array(x, name: str, shape: Sequence | None = None, *, what: str | None = None,
                finite: bool = False, allow_nan: bool = True):
    """Convert ``x`` to a floating JAX array, checking shape and (when concrete) values.

    Floating input keeps its dtype (float64 becomes float32 unless x64 is enabled); integer,
    boolean and half-precision (float16, bfloat16) input becomes the default float. ``finite=True`` rejects inf (and NaN unless
    ``allow_nan``).
    """
    if isinstance(x, (str, bytes)) or x is None:
        raise ValueError(f"{name} must be a float array, got {type(x).__name__}")
    if not hasattr(x, "dtype"):
        try:
            x = np.asarray(x)
        except Exception as err:  # ragged lists and the like
            raise ValueError(f"{name} must be a float array, got {type(x).__name__}: {err}") from None
    if x.dtype == object or not (np.issubdtype(x.dtype, np.number) or x.dtype == bool):
        raise ValueError(f"{name} must be a float array, got dtype {x.dtype}")
    if np.issubdtype(x.dtype, np.complexfloating):
        raise ValueError(f"{name} must be a real float array, got dtype {x.dtype}")
    if shape is not None:
        check_shape(x, name, shape, what=what)
    keep = jnp.issubdtype(x.dtype, jnp.floating) and jnp.dtype(x.dtype).itemsize >= 4
    if isinstance(x, (jax.Array, jax.core.Tracer)):
        out = jnp.asarray(x) if keep else jnp.asarray(x, dtype=default_float())
    else:  # host data: one device_put (jnp.asarray compiles a copy per shape and copies twice)
        # integers, booleans and half precision (float16, bfloat16) -> the default float
        out = jax.device_put(np.asarray(x) if keep else np.asarray(x, dtype=default_float()))
    if finite and is_concrete(out) and out.size:
        arr = np.asarray(out)
        bad = ~np.isfinite(arr) if not allow_nan else np.isinf(arr)
        if bad.any():
            kind = "inf" if allow_nan else "NaN or inf"
            raise ValueError(f"{name} must not contain {kind}; found {int(bad.sum())} such values")
    return out


def index_array(x, name: str, shape: Sequence | None = None, *, upper: int | None = None,
                what: str | None = None):
    """Convert ``x`` to an int32 JAX array of indices, checking shape and range ``[0, upper)``."""
    if not hasattr(x, "dtype"):
        x = np.asarray(x)
    if x.size and not (np.issubdtype(x.dtype, np.integer)):
        if np.issubdtype(x.dtype, np.floating) and is_concrete(x):
            arr = np.asarray(x)
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise ValueError(f"{name} must hold integer indices, got non-integer values "
                                 f"(dtype {x.dtype})")
        else:
            raise ValueError(f"{name} must be an integer array, got dtype {x.dtype}")
    if shape is not None:
        check_shape(x, name, shape, what=what)
    if upper is not None and is_concrete(x) and np.size(x):
        arr = np.asarray(x)
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi >= upper:
            raise ValueError(f"{name} must hold indices in [0, {upper}), got values in [{lo}, {hi}]")
    return jnp.asarray(x, dtype=jnp.int32)


def check_option(value, name: str, allowed: Sequence[str]) -> str:
    """Raise ``ValueError`` unless ``value`` is one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {tuple(allowed)}, got {value!r}")
    return value


def check_instance(value, name: str, cls: type, *, optional: bool = False):
    """Raise ``ValueError`` unless ``value`` is a ``cls`` (or None when ``optional``): "NAME
    must be a facemocap_jax.CLS [or None], got TYPE"."""
    if not (isinstance(value, cls) or (optional and value is None)):
        raise ValueError(f"{name} must be a facemocap_jax.{cls.__name__}"
                         f"{' or None' if optional else ''}, got {type(value).__name__}")
    return value


def check_known(items, known, message: str) -> None:
    """Raise ``ValueError(message.format(bad=..., known=...))`` when some of ``items`` are not
    in ``known`` (``bad``: those items, in order; ``known``: ``list(known)``)."""
    bad = [x for x in items if x not in known]
    if bad:
        raise ValueError(message.format(bad=bad, known=list(known)))


def check_positive(value, name: str, *, integer: bool = False, allow_zero: bool = False):
    """Raise ``ValueError`` unless ``value`` is a positive (or non-negative) finite number."""
    if isinstance(value, (str, bytes)):
        raise ValueError(f"{name} must be a number, got the string {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if integer and (v != int(v) or isinstance(value, bool)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        rel = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {rel}, got {value!r}")
    return int(v) if integer else v


def check_surface(vertices, faces, name: str) -> None:
    """Raise ``ValueError`` when a concrete mesh has no area: the vertices its faces use are
    identical or collinear, or every triangle is degenerate (numpy; skipped under jit)."""
    if not (is_concrete(vertices) and is_concrete(faces)):
        return
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[0] == 0:
        return
    v = np.asarray(vertices, dtype=np.float64)[np.unique(f)]
    if not np.all(np.isfinite(v)):
        return  # the callers' finiteness checks say so
    s = np.linalg.svd(v - v.mean(axis=0), compute_uv=False) if v.shape[0] > 1 else np.zeros(1)
    if s[0] == 0 or s.size < 2 or s[1] <= 1e-6 * s[0]:
        d = np.linalg.norm(v - np.median(v, axis=0), axis=1)
        typical = float(np.median(d))
        if s[0] > 0 and 0 < typical and d.max() > 1e6 * typical:
            raise ValueError(f"{name} is numerically a line: a vertex lies {d.max():.3g} from "
                             f"the median vertex, over 1e6 times the typical {typical:.3g} (a "
                             "corrupt coordinate?); a surface is needed")
        kind = "identical" if s[0] == 0 else "collinear"
        raise ValueError(f"{name} has zero area: the {v.shape[0]} vertices of its faces are "
                         f"{kind}; a surface is needed")
    p = np.asarray(vertices, dtype=np.float64)
    cross = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    area = 0.5 * float(np.linalg.norm(cross, axis=1).sum())
    extent = float(np.ptp(v, axis=0).max())
    if area <= 1e-9 * extent**2:
        raise ValueError(f"{name} has zero area: all its {f.shape[0]} triangles are degenerate "
                         f"(total area {area:.3g}, extent {extent:.3g})")
