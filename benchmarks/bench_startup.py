"""Startup: ``import facemocap_jax``, a cold and a warm ``facemocap reconstruct`` (issue 22).

    python benchmarks/bench_startup.py [--quick]

Each command runs in a fresh process (what a user's shell, a script or a Dask worker pays), in
one run, side by side:

- ``python -c "import facemocap_jax"``: the floor every CLI call pays;
- ``facemocap reconstruct`` of a 10,000-frame x 41-marker take (the pipeline benchmark's take,
  written as C3D) on the ICT paper25 bank (the synthetic face without the data folder), default
  solver (Hybrid), ``--format npz``: *cold* with an empty ``FACEMOCAP_CACHE_DIR`` (every program
  compiled and written to the persistent compilation cache), then *warm* with the same directory
  (every program read from it, and the traced programs of the kernels that keep them,
  ``facemocap_jax/_export.py``, so those are not traced again).

Targets: warm within import + 2 s, cold within import + 8 s (the rows' reference is that budget,
so ratio >= 1 is met). Medians of ``repeat`` runs each (cold: a new empty directory each time).
``--quick``: 1,000 frames, the synthetic bank, ``--solver lsq``, one run each.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _harness import REPO, data_dir, note, print_table, row

import facemocap_jax as fm

WARM_BUDGET_S = 2.0
COLD_BUDGET_S = 8.0


def _env(cache_dir) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["FACEMOCAP_CACHE_DIR"] = str(cache_dir)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _wall(cmd, env, cwd) -> tuple[float, float]:
    """(wall s, CPU s: user + system) of one fresh process (fails loudly). On a shared machine
    the CPU time is the steadier figure: the wall time waits for the cores."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=str(cwd), capture_output=True, text=True, timeout=900)
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"{cmd[:4]}... exited {p.returncode}: {p.stderr[-2000:]}")
    return dt, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _cli() -> list[str]:
    exe = shutil.which("facemocap")
    if exe:
        return [exe]
    return [sys.executable, "-c", "import sys; from facemocap_jax.cli import main; "
            "sys.exit(main(sys.argv[1:]))"]


def rows(quick: bool = False) -> list[dict]:
    from bench_pipeline import take41

    frames = 1000 if quick else 10_000
    repeat = 1 if quick else 3
    root = data_dir()
    ict = None if root is None else root / "ict" / "ict_facekit_face.npz"
    bank = f"ict:{ict}#paper25" if (ict is not None and ict.is_file() and not quick) \
        else "synthetic"
    out = []
    with tempfile.TemporaryDirectory(prefix="fm_startup_") as tmp:
        tmp = Path(tmp)
        take = tmp / "take.c3d"
        fm.save_c3d(take41(frames), take)
        off = _env("")  # import: no cache involved
        imp = [_wall([sys.executable, "-c", "import facemocap_jax"], off, tmp)
               for _ in range(repeat)]
        solver = "lsq" if quick else "hybrid"  # the smoke run: the cheaper compile
        cmd = _cli() + ["reconstruct", str(take), "--databank", bank, "-o",
                        str(tmp / "out.npz"), "--format", "npz", "--solver", solver]
        cold, warm = [], []
        for i in range(repeat):
            cache = tmp / f"cache{i}"
            cold.append(_wall(cmd, _env(cache), tmp))
            warm.append(_wall(cmd, _env(cache), tmp))
        files = [p for p in (tmp / "cache0").iterdir() if p.is_file()]
        n_entries = len(files)
        size_mb = sum(p.stat().st_size for p in files) / 1e6
        exp_dir = tmp / "cache0" / "exported"  # traced programs (facemocap_jax/_export.py)
        n_exported = len(list(exp_dir.iterdir())) if exp_dir.is_dir() else 0
    med = statistics.median
    imp_s, cold_s, warm_s = (med([w for w, _ in x]) for x in (imp, cold, warm))
    imp_c, cold_c, warm_c = (med([c for _, c in x]) for x in (imp, cold, warm))

    def runs(x):
        return ", ".join(f"{w:.1f}" for w, _ in x)

    case = f"T={frames} M=41 {bank.split(':')[0]} {'lsq' if quick else 'hybrid'}"
    out.append(row("startup: import facemocap_jax", "fresh process", 0.0, imp_s * 1e3,
                   note=f"runs {runs(imp)} s; CPU {imp_c:.2f} s"))
    out.append(row("startup: reconstruct cold", case, 0.0, cold_s * 1e3,
                   f"import + {COLD_BUDGET_S:g} s", (imp_s + COLD_BUDGET_S) * 1e3, target=1,
                   target_text=f"<=import+{COLD_BUDGET_S:g}s",
                   note=f"empty cache dir; runs {runs(cold)} s; CPU {cold_c:.1f} s (import "
                   f"{imp_c:.1f}); wrote {n_entries} programs, {size_mb:.1f} MB, "
                   f"{n_exported} traced programs"))
    out.append(row("startup: reconstruct warm", case, 0.0, warm_s * 1e3,
                   f"import + {WARM_BUDGET_S:g} s", (imp_s + WARM_BUDGET_S) * 1e3, target=1,
                   target_text=f"<=import+{WARM_BUDGET_S:g}s",
                   note=f"same cache dir again; runs {runs(warm)} s; CPU {warm_c:.1f} s"))
    note(f"startup rows: fresh processes, {repeat} run(s) each, medians; load average "
         f"{os.getloadavg()[0]:.1f} at the end")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    print_table(rows(ap.parse_args().quick))
