"""The performer-calibration ladder (issue 20): what each calibration step gains, held out.

Every step is calibrated on one AnimFace take (A) and evaluated on another (B != A), never on
the take it was calibrated on: ``fm.evaluate`` of B (5 folds by height, every 5th frame, ICT
shapes53, ``mpeg4.ANIMFACE_RIGID``, ``fm.ANIMFACE_SCALE_PAIRS``; the setting of
benchmarks/accuracy_evaluation.py). Steps that learn nothing from A (solver settings) are the
same for both A. Each cell is the mean over the two calibration takes of the held-out RMS (mm),
then each pair's figure.

Steps:

* ``rbf``: the feature-point animation (the baseline the goal is set against: 25% below);
* ``hybrid``: the default solver, shipped map;
* ``ridge 0.01``: ``fm.Hybrid(ridge=0.01)`` (no cross-validation of the ridge);
* ``pose lm``: ``fm.Hybrid(pose="lm")`` and with ridge 0.01;
* ``refined map``: ``fm.refine_marker_map`` on A (what ``calibrate(refine="markers")`` does: the
  eyelids excluded, ridge 0.01), evaluated with ``Hybrid(ridge=0.01)``;
* ``corrective r``: ``fm.learn_corrective(A, rank=r)``, B evaluated on the augmented bank;
* ``refined + corrective``, and with ``pose lm``: everything together.

    python benchmarks/ladder_performer.py [--rank 2] [--takes Cheeks Eyebrows Jaw] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import facemocap_jax as fm  # noqa: E402
from benchmarks._harness import data_dir  # noqa: E402
from facemocap_jax import mpeg4  # noqa: E402

TAKES = ("Cheeks", "Eyebrows", "Jaw")

#: Steps that depend on the solver only (evaluated once per take, shipped map, plain bank).
SETTINGS = {
    "hybrid (default)": fm.Hybrid(),
    "ridge 0.01": fm.Hybrid(ridge=0.01),
    "pose lm": fm.Hybrid(pose="lm"),
    "ridge 0.01 + pose lm": fm.Hybrid(ridge=0.01, pose="lm"),
}
#: Steps calibrated on another take: the solvers run on the refined map / the augmented bank.
CALIBRATED = {
    "hybrid": fm.Hybrid(),
    "ridge 0.01": fm.Hybrid(ridge=0.01),
    "ridge 0.01 + pose lm": fm.Hybrid(ridge=0.01, pose="lm"),
}


def _rms(ev) -> dict:
    return {m: v["rms_mm"] for m, v in ev.summary().items()}


def run(data: Path, takes, rank: int, log=print) -> dict:
    bank = fm.databank_from_ict(data / "ict" / "ict_facekit_face.npz", bank="shapes53")
    shipped = fm.animface_ict_map()
    norm = dict(rigid=mpeg4.ANIMFACE_RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    loaded = {n: fm.datasets.load_animface(data, take=n) for n in takes}
    exclude = fm.eyelid_vertices(bank)
    cells: dict = {}  # (step, B) -> {A or "": rms}
    seconds: dict = {}

    def put(step, b, a, value):
        cells.setdefault((step, b), {})[a] = value

    refined, corrected = {}, {}
    for a in takes:
        t0 = time.perf_counter()
        refined[a] = fm.refine_marker_map(loaded[a], bank, shipped, exclude=exclude,
                                          **norm).marker_map
        seconds[f"refine {a}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        corrected[a] = fm.learn_corrective(loaded[a], bank, rank=rank, marker_map=shipped,
                                           **norm).databank
        corrected[a, "refined"] = fm.learn_corrective(loaded[a], bank, rank=rank,
                                                      marker_map=refined[a], **norm).databank
        seconds[f"corrective {a}"] = time.perf_counter() - t0
        log(f"calibrated on {a}: refine {seconds[f'refine {a}']:.0f} s, correctives "
            f"{seconds[f'corrective {a}']:.0f} s (load {os.getloadavg()[0]:.1f})")
    for b in takes:
        t0 = time.perf_counter()
        base = _rms(fm.evaluate(loaded[b], bank, marker_map=shipped, methods=SETTINGS, **norm))
        put("rbf", b, "", base["rbf"])
        for step in SETTINGS:
            put(step, b, "", base[step])
        for a in (t for t in takes if t != b):
            variants = (("refined map", bank, refined[a]),
                        (f"corrective {rank}", corrected[a], shipped),
                        (f"refined + corrective {rank}", corrected[a, "refined"], refined[a]))
            for label, db, mm in variants:
                got = _rms(fm.evaluate(loaded[b], db, marker_map=mm, methods=CALIBRATED, **norm))
                for m, v in got.items():
                    if m in CALIBRATED:
                        put(f"{label}: {m}", b, a, v)
        seconds[f"evaluate {b}"] = time.perf_counter() - t0
        log(f"evaluated {b}: {seconds[f'evaluate {b}']:.0f} s (load {os.getloadavg()[0]:.1f})")
    return {"rank": rank, "takes": list(takes), "seconds": seconds,
            "cells": [{"step": s, "take": b, "by_calibration": v} for (s, b), v in cells.items()]}


def table(result) -> str:
    takes = result["takes"]
    by = {(c["step"], c["take"]): c["by_calibration"] for c in result["cells"]}
    steps = list(dict.fromkeys(c["step"] for c in result["cells"]))
    rbf = {b: by["rbf", b][""] for b in takes}
    lines = ["| step | " + " | ".join(takes) + " | per calibration take (A -> B) |",
             "|---|" + "---:|" * len(takes) + "---|"]
    for s in steps:
        cells, pairs = [], []
        for b in takes:
            v = by.get((s, b), {})
            mean = sum(v.values()) / len(v) if v else float("nan")
            gain = 100 * (1 - mean / rbf[b])
            cells.append(f"{mean:.2f}" + ("" if s == "rbf" else f" ({-gain:+.0f}%)"))
            pairs += [f"{a[0]}->{b[0]} {x:.2f}" for a, x in v.items() if a]
        lines.append(f"| {s} | " + " | ".join(cells) + " | " + ", ".join(pairs) + " |")
    lines.append("")
    lines.append("Percentages: against the feature-point animation (rbf) of the same take; the "
                 "goal is -25% on every take: " + ", ".join(
                     f"{b} <= {0.75 * rbf[b]:.2f} mm" for b in takes) + ".")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--takes", nargs="+", default=list(TAKES), choices=TAKES)
    ap.add_argument("--rank", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    root = data_dir()
    if root is None:
        print("the shared data folder is missing (FACEMOCAP_DATA)", file=sys.stderr)
        return 1
    if len(args.takes) < 2:
        ap.error("--takes needs at least two takes (calibrate on one, evaluate on another)")
    t0 = time.perf_counter()
    res = run(root, tuple(args.takes), args.rank, log=lambda s: print(s, flush=True))
    res["wall_s"] = time.perf_counter() - t0
    print(table(res))
    print(f"\n{res['wall_s']:.0f} s wall")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
