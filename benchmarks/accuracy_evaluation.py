"""Leave-markers-out accuracy on the real AnimFace takes (writes docs/evaluation.png).

ICT 53-shape bank (neutral ICT face), AnimFace's 41 markers through the shipped AnimFace -> ICT
map (``fm.animface_ict_map()``), rigid ``mpeg4.ANIMFACE_RIGID`` with the rigid translation rule,
reference frame ``"auto"``, scale of eq. 1 over ``fm.ANIMFACE_SCALE_PAIRS``, 5 folds dealt by
height over the 38 non-rigid markers, every 5th frame. Held-out RMS in mm of the performer.

Rows: the baselines, the paper's GA, exact least squares, then the hybrid's ingredients added
one at a time (so each row's gain is visible), then the default; then the correspondence
variants (vertex ids instead of surface points, a map calibrated on each take) and the
mirror-pair folds.

    python benchmarks/accuracy_evaluation.py [--takes Cheeks Eyebrows Jaw] [--plot PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

import facemocap_jax as fm  # noqa: E402
from facemocap_jax import mpeg4  # noqa: E402
from facemocap_jax.evaluate import _outline  # noqa: E402

LADDER = {
    "lsq convex": fm.LSQ(constraint="convex"),
    "lsq box (exact)": fm.LSQ(constraint="box"),
    "ga (paper)": fm.GA(),  # fm.evaluate fills the key per fold from its own key
    "box + ridge 0.05": fm.Hybrid(mix=1.0, ridge=0.05, symmetry=0.0, rigid_fields=False),
    "+ rigid fields": fm.Hybrid(mix=1.0, ridge=0.05, symmetry=0.0),
    "+ symmetry 0.25": fm.Hybrid(mix=1.0, ridge=0.05, symmetry=0.25),
    "+ ridge/symmetry by CV": fm.Hybrid(mix=1.0),
    "+ field, mix 0.5": fm.Hybrid(mix=0.5),
    "hybrid (default: all by CV)": fm.Hybrid(),
    "hybrid without rigid fields": fm.Hybrid(rigid_fields=False),
}


def run(data: Path, takes, plot: str | None):
    bank = fm.databank_from_ict(data / "ict" / "ict_facekit_face.npz", bank="shapes53")
    shipped = fm.animface_ict_map()
    common = dict(rigid=mpeg4.ANIMFACE_RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS,
                  key=jax.random.key(0))
    tables, extra, per_marker, timing = {}, {}, {}, {}
    for name in takes:
        take = fm.datasets.load_animface(data, take=name)
        t0 = time.perf_counter()
        ev = fm.evaluate(take, bank, marker_map=shipped, **common)  # the default call, timed
        timing[name] = (time.perf_counter() - t0, os.getloadavg()[0])
        lad = fm.evaluate(take, bank, marker_map=shipped, methods=LADDER, **common)
        tables[name] = {m: v["rms_mm"] for m, v in (ev.summary() | lad.summary()).items()}
        per_marker[name] = ev
        ex = fm.eyelid_vertices(bank)
        vertex = fm.marker_map(take, bank, anchors=fm.ANIMFACE_ICT_ANCHORS, exclude=ex,
                               surface=False, rigid=mpeg4.ANIMFACE_RIGID)
        own = fm.marker_map(take, bank, anchors=fm.ANIMFACE_ICT_ANCHORS, exclude=ex,
                            rigid=mpeg4.ANIMFACE_RIGID)
        nearest_all = fm.marker_map(take, bank, anchors=fm.ANIMFACE_ICT_ANCHORS, surface=False,
                                    rigid=mpeg4.ANIMFACE_RIGID)
        few = ["lsq box", "hybrid"]
        extra[name] = {}
        for label, mm, kw in (("nearest vertex, eyelids allowed", nearest_all, {}),
                              ("nearest vertex, eyelids excluded", vertex, {}),
                              ("surface points, calibrated on this take", own, {}),
                              ("mirror pairs held out together", shipped,
                               {"grouping": "mirror"})):
            e = fm.evaluate(take, bank, marker_map=mm, methods=few, **common, **kw)
            extra[name][label] = {m: v["rms_mm"] for m, v in e.summary().items()}
        print(f"{name}: done ({timing[name][0]:.1f} s for the default evaluation, load "
              f"{timing[name][1]:.1f})", flush=True)
    rows = list(next(iter(tables.values())))
    print("\n| method | " + " | ".join(takes) + " |")
    print("|---|" + "---|" * len(takes))
    for r in rows:
        print(f"| {r} | " + " | ".join(f"{tables[t][r]:.2f}" for t in takes) + " |")
    print("\n| variant (lsq box / rbf / hybrid) | " + " | ".join(takes) + " |")
    print("|---|" + "---|" * len(takes))
    for label in next(iter(extra.values())):
        print(f"| {label} | " + " | ".join(
            f"{extra[t][label]['lsq box']:.2f} / {extra[t][label]['rbf']:.2f} / "
            f"{extra[t][label]['hybrid']:.2f}" for t in takes) + " |")
    for name in takes:
        ev = per_marker[name]
        print(f"\n{name}: per-marker RMS (mm), settings {ev.settings['hybrid']}")
        print(ev.table(per_marker=True))
    print("\n| take | evaluation s | load |")
    for t, (s, load) in timing.items():
        print(f"| {t} | {s:.1f} | {load:.1f} |")
    if plot:
        ev = per_marker[takes[0]]
        ev.plot(plot, outline=_outline(bank), methods=["rbf", "ga (paper)", "lsq box", "hybrid"])
        print(f"wrote {plot}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--takes", nargs="+", default=["Cheeks", "Eyebrows", "Jaw"])
    ap.add_argument("--plot", default=str(Path(__file__).resolve().parents[1] / "docs"
                                          / "evaluation.png"))
    args = ap.parse_args()
    root = Path(os.environ.get("FACEMOCAP_DATA", Path(__file__).resolve().parents[2] / "shared"
                               / "data"))
    run(root, args.takes, args.plot)


if __name__ == "__main__":
    main()
