"""Bounded memory for long takes: peak RSS and time of fm.reconstruct -> npz / GLB per take length.

    python benchmarks/bench_memory.py [--quick] [--frames 10000,100000,432000]

Each length runs in a fresh subprocess (so the peak is that take's alone): a synthetic take of
N frames x 41 markers (a 1,000-frame ``fm.datasets.synthetic_take`` tiled, see
``bench_pipeline.take41``), ``fm.reconstruct`` with the default solver (``fm.Hybrid()``, what
``facemocap reconstruct`` runs; ``--solver lsq`` for ``fm.LSQ()``) on the pipeline bank
(``bench_pipeline.pipeline_bank``), then ``save_animation`` to npz (linear coefficients) and then
to GLB. The peak RSS (``VmHWM`` of ``/proc/self/status``; ``ru_maxrss`` where there is no
/proc: on Linux ``getrusage(RUSAGE_SELF).ru_maxrss`` carries the forking parent's peak across
exec, see ``_peak_mb``) is read after the setup (imports, bank, take), after the
reconstruction, after the npz and after the GLB: it is a high-water mark, so the GLB figure
includes everything before it. Times are wall seconds in a
fresh process (compilation included). 432,000 frames is one hour at 120 Hz; target: peak RSS
under 2 GB. ``--quick`` runs 10,000 frames only.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _harness import REPO, note, print_table, row

FULL = (10_000, 100_000, 432_000)
BUDGET_MB = 2048.0


def _peak_mb() -> float:
    """This process's peak resident set (MB): VmHWM where Linux has it, else ru_maxrss.

    On Linux ``getrusage(RUSAGE_SELF).ru_maxrss`` keeps the high-water mark of the process
    that forked this one across ``fork``/``exec`` (the kernel copies it into the child's signal
    struct at exec), so a worker started by a large benchmark process reports that process's
    peak; ``VmHWM`` in ``/proc/self/status`` belongs to the address space exec created.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return _ru_maxrss_mb()


def _ru_maxrss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2**20 if sys.platform == "darwin" else r / 1024.0  # bytes on macOS, KiB on Linux


def _worker(frames: int, folder: str, quick: bool, solver: str = "hybrid") -> dict:
    import jax
    from bench_pipeline import pipeline_bank, take41

    import facemocap_jax as fm

    ru_start = _ru_maxrss_mb()  # inherited from the parent on Linux (see _peak_mb)
    out = {"frames": frames, "solver": solver, "rss_imports_mb": _peak_mb()}
    bank, what = pipeline_bank(quick)
    take = take41(frames)
    out.update(bank=what, markers=take.n_markers, vertices=bank.n_vertices,
               rss_setup_mb=_peak_mb())
    t0 = time.perf_counter()
    solvers = {"hybrid": fm.Hybrid(), "lsq": fm.LSQ(), "ga": fm.GA(key=jax.random.key(0))}
    rec = fm.reconstruct(take, bank, solver=solvers[solver], reference_frame=0)
    jax.block_until_ready(rec.animation.coefficients)
    out.update(reconstruct_s=time.perf_counter() - t0, rss_reconstruct_mb=_peak_mb(),
               valid=float(jax.numpy.mean(rec.valid)))
    out["ru_maxrss_start_mb"] = ru_start
    for fmt in ("npz", "glb"):
        p = Path(folder) / f"take.{fmt}"
        t0 = time.perf_counter()
        fm.save_animation(rec.animation, p)
        out[f"{fmt}_s"] = time.perf_counter() - t0
        out[f"rss_{fmt}_mb"] = _peak_mb()
        out[f"{fmt}_mb"] = p.stat().st_size / 1e6
        p.unlink()
    out["ru_maxrss_end_mb"] = _ru_maxrss_mb()
    return out


class _Run:
    """One length's worker subprocess (started now, collected by :meth:`result`)."""

    def __init__(self, frames: int, quick: bool, solver: str = "hybrid"):
        self.frames = frames
        self._dir = tempfile.TemporaryDirectory(dir=REPO / "benchmarks")
        cmd = [sys.executable, str(Path(__file__)), "--worker", str(frames), self._dir.name,
               "--solver", solver]
        self._proc = subprocess.Popen(cmd + (["--quick"] if quick else []), cwd=REPO,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def result(self) -> dict:
        out, err = self._proc.communicate()
        self._dir.cleanup()
        if self._proc.returncode != 0:
            raise RuntimeError(f"memory worker for {self.frames} frames failed: {err[-2000:]}")
        return json.loads(out.strip().splitlines()[-1])


def start(quick: bool = False, *, lengths=None) -> list[_Run]:
    """Start the workers now (the quick run overlaps them with the other stages)."""
    return [_Run(n, quick) for n in (lengths or ((10_000,) if quick else FULL))]


def rows(quick: bool = False, *, lengths=None, started=None, solver: str = "hybrid"
         ) -> list[dict]:
    """Two rows per take length (npz, GLB): wall time, peak RSS, met = under 2 GB.

    The lengths run one after the other (each alone on the machine), unless ``started`` holds
    runs from :func:`start`.
    """
    lengths = lengths or ((10_000,) if quick else FULL)
    out, recs = [], []
    for i, n in enumerate(lengths):
        r = started[i].result() if started else _Run(n, quick, solver).result()
        recs.append(r)
        case = f"T={n} M={r['markers']} V={r['vertices']} {r['solver']}"
        for fmt in ("npz", "glb"):
            peak = r[f"rss_{fmt}_mb"]
            out.append(row(f"memory: reconstruct->{fmt}", case, 0.0,
                           (r["reconstruct_s"] + r[f"{fmt}_s"]) * 1e3,
                           target_text="RSS<2GB", met=peak < BUDGET_MB, peak_rss_mb=peak,
                           record=r,
                           note=f"peak RSS {peak:,.0f} MB (setup {r['rss_setup_mb']:,.0f}, "
                           f"after solve {r['rss_reconstruct_mb']:,.0f}); reconstruct "
                           f"{r['reconstruct_s']:.1f} s + {fmt} {r[f'{fmt}_s']:.1f} s; "
                           f"{r[f'{fmt}_mb']:.0f} MB file; fresh process"
                           + ("; overlapped with the other stages" if started else "")))
    for a, b in zip(recs, recs[1:]):
        per = (b["rss_glb_mb"] - a["rss_glb_mb"]) * 2**20 / (b["frames"] - a["frames"])
        note(f"memory growth {a['frames']:,} -> {b['frames']:,} frames: {per:,.0f} bytes/frame "
             f"of peak RSS (the take itself is {recs[0]['markers'] * 12} bytes/frame float32)")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--frames", default=None, help="comma-separated take lengths")
    ap.add_argument("--solver", default="hybrid", help="fm.reconstruct solver: hybrid (default, fm.Hybrid()), lsq or ga")
    ap.add_argument("--worker", nargs=2, metavar=("FRAMES", "DIR"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(_worker(int(a.worker[0]), a.worker[1], a.quick, a.solver)))
        return
    lengths = [int(x) for x in a.frames.split(",")] if a.frames else None
    print_table(rows(a.quick, lengths=lengths, solver=a.solver))


if __name__ == "__main__":
    main()
