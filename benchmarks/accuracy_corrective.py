"""A per-performer corrective, held out: learn on one AnimFace take, evaluate on another.

``fm.learn_corrective`` on take A (ICT shapes53, the shipped AnimFace -> ICT map,
``mpeg4.ANIMFACE_RIGID``, ``fm.ANIMFACE_SCALE_PAIRS``, reference frame ``"auto"``: the setting of
benchmarks/accuracy_evaluation.py), then ``fm.evaluate`` of take B != A with the augmented bank
(5 folds by height, every 5th frame), methods hybrid and lsq box, for each rank; rank 0 is the
plain bank. Held-out RMS in mm of the performer.

    python benchmarks/accuracy_corrective.py [--pairs Cheeks:Jaw ...] [--ranks 1 2 4 8]
        [--iterations 1] [--kind pairs|shapes]
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import facemocap_jax as fm  # noqa: E402
from benchmarks._harness import data_dir  # noqa: E402
from facemocap_jax import mpeg4  # noqa: E402

TAKES = ("Cheeks", "Eyebrows", "Jaw")
METHODS = ("hybrid", "lsq box")


def run(data: Path, pairs, ranks, iterations: int = 1, kind: str = "pairs") -> dict:
    bank = fm.databank_from_ict(data / "ict" / "ict_facekit_face.npz", bank="shapes53")
    common = dict(marker_map=fm.animface_ict_map(), rigid=mpeg4.ANIMFACE_RIGID,
                  scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    takes = {n: fm.datasets.load_animface(data, take=n) for n in {t for p in pairs for t in p}}
    out: dict = {}
    for a, b in pairs:
        for r in (0,) + tuple(ranks):
            t0 = time.perf_counter()
            aug = bank if r == 0 else fm.learn_corrective(takes[a], bank, rank=r,
                                                          iterations=iterations, kind=kind,
                                                          **common).databank
            t1 = time.perf_counter()
            ev = fm.evaluate(takes[b], aug, methods=list(METHODS), **common)
            s = ev.summary()
            out[(a, b, r)] = {m: s[m]["rms_mm"] for m in METHODS + ("rbf",)}
            print(f"{a} -> {b}, rank {r}: " + ", ".join(f"{m} {v:.2f}" for m, v in
                                                        out[(a, b, r)].items())
                  + f" (learn {t1 - t0:.1f} s, evaluate {time.perf_counter() - t1:.1f} s, load "
                  f"{os.getloadavg()[0]:.1f})", flush=True)
    head = " | ".join(f"rank {r}" for r in ranks)
    print(f"\nheld-out RMS (mm), hybrid / lsq box; kind {kind!r}, iterations {iterations}\n")
    print(f"| learned on | evaluated on | rbf | plain bank | {head} |")
    print("|---|---|---|---|" + "---|" * len(ranks))
    for a, b in pairs:
        cells = [f"{out[(a, b, r)]['hybrid']:.2f} / {out[(a, b, r)]['lsq box']:.2f}"
                 for r in (0,) + tuple(ranks)]
        print(f"| {a} | {b} | {out[(a, b, 0)]['rbf']:.2f} | " + " | ".join(cells) + " |")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", nargs="+", default=[f"{a}:{b}" for a, b in
                                                   itertools.permutations(TAKES, 2)],
                    help="A:B pairs: learn on take A, evaluate on take B")
    ap.add_argument("--ranks", nargs="+", type=int, default=[1, 2, 4, 8])
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--kind", choices=("pairs", "shapes"), default="pairs")
    args = ap.parse_args()
    pairs = []
    for p in args.pairs:
        a, _, b = p.partition(":")
        if a not in TAKES or b not in TAKES or a == b:
            ap.error(f"--pairs takes A:B with A != B among {TAKES}, got {p!r}")
        pairs.append((a, b))
    root = data_dir()
    if root is None:
        ap.error("the AnimFace takes and ICT are needed: set FACEMOCAP_DATA")
    run(root, pairs, args.ranks, args.iterations, args.kind)


if __name__ == "__main__":
    main()
