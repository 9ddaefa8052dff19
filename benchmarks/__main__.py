"""One benchmark command, one table: ``python -m benchmarks [--quick]`` (or ``facemocap bench``).

Runs every stage's rows (``bench_<stage>.rows``) in this process, the bounded-memory rows in
fresh subprocesses, prints ONE table (ours, each reference measured in the same run, ratio,
target met/missed, max error) and writes ``benchmarks/results/<machine>-<date>.json`` with the
rows, the notes, the package versions, the CPU and the device. ``--quick`` is a smoke run
(small sizes, under a minute on an idle 2-core machine; tests/test_benchmarks.py runs it); the
full run takes under 15 minutes on the 2-core reference machine. Timings are medians after a
warm-up; on a shared machine whole runs move by 10-30%, so compare rows of one run.

    python -m benchmarks [--quick] [--only markers,blending] [--devices 1,2,4] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import _harness  # noqa: E402

#: Stage name -> module; each module has ``rows(quick=False, ...) -> list[dict]``.
STAGES = ("markers", "rbf", "subdivision", "projection", "blending", "retarget", "pipeline",
          "memory", "startup", "live")


def _machine_slug(env: dict) -> str:
    cpu = re.sub(r"\(r\)|\(tm\)|cpu|processor|@.*", "", env["cpu"].lower())
    cpu = re.sub(r"[^a-z0-9]+", "-", cpu).strip("-") or "cpu"
    return f"{cpu}-{env['cores']}c"


def _clean(x):
    """JSON-safe: NaN -> None, tuples -> lists."""
    if isinstance(x, float) and (math.isnan(x) or math.isinf(x)):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def run(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: small sizes (< 1 minute)")
    ap.add_argument("--only", default=None,
                    help=f"comma-separated stages (default all: {','.join(STAGES)})")
    ap.add_argument("--devices", default=None,
                    help="also run the reconstruct rows on N host devices each, e.g. 1,2,4")
    ap.add_argument("--json", default=None,
                    help="where to write the JSON (default benchmarks/results/<machine>-<date>"
                    ".json)")
    ap.add_argument("--machine", default=None, help="machine name in the JSON file name")
    ap.add_argument("--markdown", default=None, metavar="RESULTS.json",
                    help="print the rows of a results file as a Markdown table and exit")
    a = ap.parse_args(argv)
    if a.markdown:
        print(_harness.markdown_table(json.loads(Path(a.markdown).read_text())["rows"]))
        return 0
    stages = STAGES if a.only is None else tuple(s.strip() for s in a.only.split(","))
    bad = [s for s in stages if s not in STAGES]
    if bad:
        ap.error(f"--only: unknown stages {bad}; choose from {list(STAGES)}")
    devices = [int(x) for x in a.devices.split(",")] if a.devices else None

    import importlib

    env = _harness.environment()
    t_start = time.perf_counter()
    rows, timing, failed = [], {}, []
    started = None
    if a.quick and "memory" in stages:  # the smoke run overlaps the memory subprocess
        import bench_memory

        started = bench_memory.start(quick=True)
    for st in stages:
        print(f"[{st}]", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(f"bench_{st}")
            kw = {"devices": devices} if st == "pipeline" and devices else {}
            if st == "memory" and started:
                kw = {"started": started}
            rows += mod.rows(a.quick, **kw)
        except Exception as err:  # one broken stage must not hide the others' rows
            import traceback

            traceback.print_exc()
            failed.append(st)
            _harness.note(f"stage {st} FAILED: {type(err).__name__}: {err}")
        timing[st] = time.perf_counter() - t0
    total = time.perf_counter() - t_start
    import os

    env["loadavg_end"] = os.getloadavg()
    kind = ("quick" if a.quick else "full") if stages == STAGES else "partial"
    _harness.note(f"{kind} run: {total:.0f} s wall ("
                  + ", ".join(f"{k} {v:.0f} s" for k, v in timing.items())
                  + "); medians of warm runs on a shared machine, load average "
                  f"{env['loadavg_start'][0]:.1f} at start, {env['loadavg_end'][0]:.1f} at end")
    _harness.print_table(rows)
    targets = [r for r in rows if r.get("met") is not None]
    print(f"# targets: {sum(bool(r['met']) for r in targets)} of {len(targets)} met")
    date = time.strftime("%Y-%m-%d")
    path = Path(a.json) if a.json else (HERE / "results"
                                        / f"{a.machine or _machine_slug(env)}-{date}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "quick": a.quick, "stages": stages,
           "wall_s": total, "stage_wall_s": timing, "environment": env, "rows": rows,
           "notes": list(_harness.NOTES), "failed_stages": failed}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_clean(doc), indent=1) + "\n")
    tmp.replace(path)
    print(f"# wrote {path}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(run())
