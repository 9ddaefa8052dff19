"""Shared benchmark harness: warm up, time with block_until_ready, print one table format.

Every benchmark prints a header (library versions, device) and rows of::

    stage  device  dtype  shape  compile_s  run_ms_median  ref  ref_ms  ratio  max_abs_err

``ratio`` is ref_ms / run_ms (> 1 means we are faster). Compile time is reported apart.
"""

from __future__ import annotations

import importlib
import os
import platform
import statistics
import sys
import time
from importlib import metadata
from pathlib import Path

import jax

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def data_dir() -> Path | None:
    root = Path(os.environ.get("FACEMOCAP_DATA", REPO.parent / "shared" / "data"))
    return root if root.is_dir() else None


def _block(x):
    return jax.block_until_ready(x)


def time_jax(fn, *args, repeat: int = 7, **kwargs):
    """Return (compile_s, median_ms, result): first call timed as compile, then ``repeat`` runs."""
    t0 = time.perf_counter()
    out = _block(fn(*args, **kwargs))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = _block(fn(*args, **kwargs))
        times.append((time.perf_counter() - t0) * 1e3)
    return compile_s, statistics.median(times), out


def time_ref(fn, *args, repeat: int = 5, warmup: int = 1, **kwargs):
    """Return (median_ms, result) of a reference (numpy/scipy/...) function."""
    out = None
    for _ in range(warmup):
        out = fn(*args, **kwargs)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), out


def header(modules=("jax", "numpy", "scipy")):
    vers = []
    dists = {"igl": "libigl", "sklearn": "scikit-learn"}
    for m in modules:
        try:
            mod = importlib.import_module(m)
            v = getattr(mod, "__version__", None) or metadata.version(dists.get(m, m))
            vers.append(f"{m} {v}")
        except Exception:
            vers.append(f"{m} (missing)")
    dev = jax.devices()[0]
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"device {dev.platform}:{dev.device_kind}; " + ", ".join(vers))
    print(f"{'stage':<22} {'device':<6} {'dtype':<8} {'shape':<26} {'compile_s':>9} "
          f"{'run_ms':>10} {'ref':<22} {'ref_ms':>10} {'ratio':>8} {'max_abs_err':>11}")


def row(stage, shape, compile_s, run_ms, ref_name="", ref_ms=float("nan"), err=float("nan"),
        dtype="float32"):
    ratio = ref_ms / run_ms if run_ms > 0 else float("nan")
    dev = jax.devices()[0].platform
    print(f"{stage:<22} {dev:<6} {dtype:<8} {shape:<26} {compile_s:>9.2f} {run_ms:>10.3f} "
          f"{ref_name:<22} {ref_ms:>10.3f} {ratio:>8.1f} {err:>11.2e}", flush=True)
