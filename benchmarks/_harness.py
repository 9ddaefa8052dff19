"""Shared benchmark harness: warm up, time with block_until_ready, one table format, one JSON.

Every stage script exposes ``rows(quick=False) -> list[dict]``; ``python benchmarks/bench_X.py``
prints its rows as the table below and ``python -m benchmarks`` prints all of them as ONE table
and writes ``benchmarks/results/<machine>-<date>.json``::

    stage  case  dtype  compile_s  ours_ms  reference  ref_ms  ratio  target  met  max_err  note

``ratio`` is ref_ms / ours_ms (> 1 means we are faster); ``target`` is the smallest ratio the
issue asks for (``>=100x``), ``met`` says whether this run reached it. Compile time (the first
call) is reported apart from the median of the warm runs. Progress goes to stderr while rows are
measured.
"""

from __future__ import annotations

import importlib
import math
import os
import platform
import statistics
import sys
import time
from importlib import metadata
from pathlib import Path

import jax

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

#: Free-text notes collected while rows are measured (printed under the table, kept in JSON).
NOTES: list[str] = []

#: Packages whose versions go into the header and the JSON (distribution names).
PACKAGES = ("facemocap_jax", "jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy", "scipy",
            "libigl", "trimesh", "embreex", "ezc3d", "pygltflib", "deap", "pygad", "dask",
            "distributed")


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


# ----------------------------------------------------------------------------------------------
# environment
# ----------------------------------------------------------------------------------------------

def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def environment() -> dict:
    """CPU, cores, memory, device, BLAS, load average and package versions of this run."""
    import numpy as np

    dev = jax.devices()[0]
    try:
        blas = np.__config__.CONFIG["Build Dependencies"]["blas"]["name"]
    except Exception:  # numpy < 1.26 or a custom build
        blas = "unknown"
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    import facemocap_jax

    # compile_s columns: a first call compiles, or reads the program from this persistent
    # compilation cache when an earlier process wrote it (FACEMOCAP_CACHE_DIR= turns it off)
    return {"compilation_cache": facemocap_jax.cache_dir(),
            "cpu": cpu_model(), "cores": os.cpu_count(), "memory_gib": mem,
            "device": f"{dev.platform}:{dev.device_kind}", "n_devices": jax.device_count(),
            "blas": blas, "python": platform.python_version(), "platform": platform.platform(),
            "loadavg_start": os.getloadavg(), "versions": versions()}


def header(modules=None, file=None):
    """Print one line: CPU, cores, device, load average and versions."""
    env = environment()
    vers = env["versions"]
    keys = modules or ("facemocap_jax", "jax", "numpy", "scipy")
    dist = {"igl": "libigl"}
    shown = ", ".join(f"{m} {vers.get(dist.get(m, m), _import_version(m))}" for m in keys)
    la = ", ".join(f"{x:.1f}" for x in env["loadavg_start"])
    print(f"# {env['cpu']}, {env['cores']} cores, device {env['device']}, BLAS {env['blas']}, "
          f"load average {la}; {shown}", file=file or sys.stdout)


def _import_version(m):
    try:
        mod = importlib.import_module(m)
        return getattr(mod, "__version__", "?")
    except Exception:
        return "(missing)"


# ----------------------------------------------------------------------------------------------
# rows and the table
# ----------------------------------------------------------------------------------------------

def row(stage, case, compile_s, run_ms, ref_name="", ref_ms=float("nan"), err=float("nan"),
        dtype="float32", *, target=None, met=None, target_text=None, note="", **extra) -> dict:
    """One measurement as a dict (also printed to stderr as progress).

    Parameters
    ----------
    stage, case : str
        What ran and on which sizes (``"T=1000 K=25 M=32"``).
    compile_s, run_ms : float
        First call (compile + run) in seconds; median warm run in ms.
    ref_name, ref_ms : str, float
        The reference and its median measured in the same run.
    err : float
        Largest difference from the reference (the stage script says in what).
    target : float, optional
        Smallest ratio the issue asks for; ``met`` is then ``ratio >= target``.
    met, target_text : bool, str, optional
        A target that is not a ratio (peak memory): its text and whether it was met.
    note : str
        Free text (frames/s, GB/s, peak RSS).
    """
    ratio = ref_ms / run_ms if run_ms and run_ms > 0 and not math.isnan(ref_ms) else float("nan")
    if target is not None:
        met = bool(ratio >= target) if not math.isnan(ratio) else False
        target_text = target_text or (f">={target:g}x" if target >= 1 else f">={target:.2g}x")
    r = {"stage": stage, "case": case, "dtype": dtype, "device": jax.devices()[0].platform,
         "compile_s": float(compile_s), "ours_ms": float(run_ms), "reference": ref_name,
         "ref_ms": float(ref_ms), "ratio": float(ratio), "target": target,
         "target_text": target_text or "", "met": met, "max_err": float(err), "note": note}
    r.update(extra)
    print(f"  {stage} [{case}] {dtype}: ours {run_ms:.3f} ms"
          + (f", {ref_name} {ref_ms:.3f} ms ({ratio:.1f}x)" if ref_name else "")
          + (f"; {note}" if note else ""), file=sys.stderr, flush=True)
    return r


def note(msg: str) -> None:
    """A free-text finding: printed to stderr now, listed under the table and kept in JSON."""
    NOTES.append(msg)
    print(f"# {msg}", file=sys.stderr, flush=True)


_COLS = (("stage", 28, "s", "stage"), ("case", 30, "s", "case"), ("dtype", 7, "s", "dtype"),
         ("compile_s", 9, ".2f", "compile_s"), ("ours_ms", 10, ".3f", "ours_ms"),
         ("reference", 28, "s", "reference"), ("ref_ms", 10, ".3f", "ref_ms"),
         ("ratio", 8, ".1f", "ratio"), ("target_text", 10, "s", "target"), ("met", 6, "s", "met"),
         ("max_err", 9, ".2e", "max_err"))


def _cell(r, key, width, fmt):
    v = r.get(key)
    if key == "met":
        v = "" if v is None else ("met" if v else "MISSED")
    if isinstance(v, float):
        if math.isnan(v):
            return f"{'-':>{width}}"
        return f"{v:>{width}{fmt}}"
    return f"{str(v)[:width]:<{width}}" if fmt == "s" else f"{str(v):>{width}}"


def format_table(rows) -> str:
    head = " ".join(f"{name:<{w}}" if f == "s" else f"{name:>{w}}" for _, w, f, name in _COLS)
    lines = [head + "  note"]
    for r in rows:
        lines.append(" ".join(_cell(r, k, w, f) for k, w, f, _ in _COLS)
                     + (f"  {r['note']}" if r.get("note") else ""))
    return "\n".join(lines)


def markdown_table(rows) -> str:
    """The rows as a Markdown table (for docs/scaling.md: ``python -m benchmarks --markdown
    RESULTS.json``)."""

    def num(v, fmt):
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)

    lines = ["| stage | case | dtype | compile s | ours ms | reference | ref ms | ratio | target "
             "| met | max err | note |", "|---|---|---|---:|---:|---|---:|---:|---|---|---:|---|"]
    for r in rows:
        met = "" if r.get("met") is None else ("met" if r["met"] else "**missed**")
        lines.append(" | ".join([
            f"| {r['stage']}", r["case"], r.get("dtype", ""), num(r.get("compile_s"), ".2f"),
            num(r.get("ours_ms"), ".1f"), r.get("reference") or "", num(r.get("ref_ms"), ".1f"),
            num(r.get("ratio"), ".2f"), r.get("target_text") or "", met,
            num(r.get("max_err"), ".1e"), (r.get("note") or "").replace("|", "/")]) + " |")
    return "\n".join(lines)


def print_table(rows, *, modules=None, notes=True) -> None:
    """The header line, the table and (optionally) the collected notes, on stdout."""
    header(modules)
    print(format_table(rows))
    if notes:
        for n in NOTES:
            print(f"# {n}")
