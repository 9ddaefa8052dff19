"""The ``facemocap`` command's parser (private): every subcommand and option, built without
importing the library (and so JAX). ``facemocap --help``, ``facemocap SUB --help`` and a usage
error end here, in a fraction of a second; the entry point (``facemocap_jax_cli``) loads this
module and the two it imports by file, before ``facemocap_jax`` itself.

Only the standard library may be imported at the top of this module, of ``_cli_options`` and of
``_cli_live``. The names the registries hold (solvers, formats) are checked by the command
after parsing, against the registries themselves; the lists below are for the help text
(``tests/test_cli.py`` checks that they match).
"""

from __future__ import annotations

import argparse
import re

from ._cli_live import add_parser as add_live
from ._cli_options import _add_take_options, _did_you_mean

__all__ = ["build_parser"]

#: The animation outputs of ``reconstruct --format`` / ``convert``, as the help lists them
#: (``fm.io.animation_formats("write", dot=False)`` and ``fm.io.named_animation_formats()``).
ANIMATION_FORMATS = ("glb", "gltf", "npz", "csv", "c3d", "usd", "usda", "usdc", "livelink")


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line on stderr, exit status 2:
    ``facemocap reconstruct: error: ...; see facemocap reconstruct --help``."""

    def error(self, message):  # noqa: D102 (argparse's hook)
        msg = " ".join(str(message).split())
        bad = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", msg)
        if bad:
            msg += _did_you_mean(bad.group(1), re.findall(r"'([^']*)'", bad.group(2)))
        self.exit(2, f"{self.prog}: error: {msg}; see {self.prog} --help\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``facemocap`` parser: every subcommand, its options and their help (no import of
    the library: ``--solver`` and ``--format`` are checked against the registries after
    parsing, by the command)."""
    p = _Parser(prog="facemocap", description="The facemocap command line: dense facial "
                "animation from sparse motion-capture markers.")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the whole method on the embedded synthetic face and take")
    d.add_argument("--out", default="facemocap_demo_out", help="output folder")
    d.add_argument("--frames", type=int, default=120)
    d.add_argument("--solver", default="hybrid", metavar="NAME",
                   help="a solver of fm.SOLVERS: hybrid (fm.Hybrid(), the library's default), "
                   "ga (fm.GA(key=...), the paper) or lsq (fm.LSQ()); both: ga and lsq; all: "
                   "the three (default hybrid)")
    d.add_argument("--noise", type=float, default=0.02, help="marker noise, cm")
    d.add_argument("--missing", type=float, default=0.02, help="fraction of missing markers")
    d.add_argument("--seed", type=int, default=0)

    i = sub.add_parser("info", help="describe mesh, marker, animation and calibration files")
    i.add_argument("files", nargs="+")

    n = sub.add_parser("normalize", help="remove head motion from a take")
    n.add_argument("take", help=".c3d, .trc, .csv or AnimFace-style .npz")
    n.add_argument("--rigid", nargs="+", default=None, help="three or more rigid head markers "
                   "(default the MPEG-4 head jig jig_top jig_left jig_right)")
    n.add_argument("--nose", default=None, help="the nose-tip marker of --translation nose "
                   "(default the MPEG-4 nose tip 9.3)")
    n.add_argument("--reference", default="auto", help="reference frame index or 'auto' "
                   "(picked from the data)")
    n.add_argument("--translation", choices=("nose", "rigid"), default="rigid",
                   help="head translation from the rigid markers (default) or the paper's "
                   "nose-tip rule")
    n.add_argument("-o", "--out", required=True, help="output file (.c3d, .trc or .csv)")
    n.add_argument("--motion", action="store_true",
                   help="write motion (frame - reference) instead of stabilized positions")

    k = sub.add_parser("calibrate", help="calibrate a performer on one take (a range of motion): "
                       "a calibration file for reconstruct --calibration")
    k.add_argument("take", help=".c3d, .trc, .csv or AnimFace .npz")
    _add_take_options(k)
    k.add_argument("-o", "--out", required=True, help="calibration file to write (.npz)")
    k.add_argument("--refine", choices=("markers",), default=None,
                   help="markers: move each marker's point on the databank face so the bank "
                   "explains this take's motion best (fm.refine_marker_map; for a range of "
                   "motion take)")
    k.add_argument("--corrective", type=int, default=None,
                   metavar="R", help="learn a rank-R per-performer correction of the bank from "
                   "this take (fm.learn_corrective; 2 R shapes performer:pc<i>+/-, after "
                   "--refine) and calibrate on the augmented bank")

    r = sub.add_parser("reconstruct", help="dense animation from takes")
    r.add_argument("take", nargs="+", help="takes: .c3d, .trc, .csv or AnimFace .npz")
    r.add_argument("--calibration", help="a calibration file (facemocap calibrate): every take "
                   "is solved with it; the calibrate options are then left out")
    _add_take_options(r)
    r.add_argument("-o", "--out", required=True, action="append",
                   help="output file (one take) or folder (many takes); repeat it for several "
                   "outputs of one solve (-o a.glb -o a.csv -o a.usda)")
    r.add_argument("--shapes-only", action="store_true",
                   help="write the databank shapes alone (their weights, without the solver's "
                   "corrective layer): a pure rig animation")
    r.add_argument("--format", action="append", default=None, metavar="F",
                   help=f"output format when --out is a folder (repeatable; default glb): "
                   f"{', '.join(ANIMATION_FORMATS)} (fm.io.animation_formats()); livelink: a "
                   "Live Link Face CSV of the ARKit curves (also for --out x.csv; the bank's "
                   "shapes must map onto ARKit, e.g. ict:PATH#shapes53)")
    r.add_argument("--report", help="write the take report (JSON) here (with "
                   "--scheduler: next to each output)")
    r.add_argument("--report-png", help="write a summary figure (PNG) here; needs matplotlib "
                   "(pip install matplotlib, or the facemocap_jax[docs] extra)")
    r.add_argument("--scheduler", metavar="ADDRESS",
                   help="run one task per take on a Dask cluster: 'local' (worker "
                   "processes on this machine) or a scheduler address "
                   "(tcp://host:8786); needs dask.distributed (the facemocap_jax[cluster] "
                   "extra)")
    r.add_argument("--workers", type=int, default=None,
                   help="worker processes of --scheduler local (default: one per core)")

    e = sub.add_parser("evaluate", help="leave-markers-out evaluation of the solvers on a take")
    e.add_argument("take", help=".c3d, .trc, .csv or AnimFace .npz")
    _add_take_options(e, calibrate=False)
    e.add_argument("--folds", type=int, default=5)
    e.add_argument("--step", type=int, default=5, help="evaluate every STEP-th frame")
    e.add_argument("--grouping", choices=("height", "mirror"), default="height",
                   help="'mirror': hold out mirror pairs together")
    e.add_argument("--methods", nargs="+", default=None,
                   help="method names of fm.METHODS (default: fm.DEFAULT_METHODS)")
    e.add_argument("--seed", type=int, default=0, help="GA key")
    e.add_argument("--per-marker", action="store_true", help="also print the per-marker table")
    e.add_argument("--json", help="write the evaluation as JSON here")
    e.add_argument("--png", help="write the per-marker figure here; needs matplotlib (pip "
                   "install matplotlib, or the facemocap_jax[docs] extra)")

    c = sub.add_parser("convert", help="convert a marker take between .c3d, .trc and .csv, or "
                       "an animation (.glb, .gltf, .npz, .usd, .usda, .usdc) to .glb, .gltf, "
                       ".npz, .csv, .c3d, .usd, .usda, .usdc, a Live Link Face CSV (--format "
                       "livelink) or a folder of OBJ frames")
    c.add_argument("input")
    c.add_argument("output")
    c.add_argument("--format", default=None, metavar="F", help="livelink: write the output "
                   ".csv as a Live Link Face CSV of the ARKit curves (the animation's shapes "
                   "must map onto ARKit); default: the output's suffix")
    c.add_argument("--dense", action="store_true",
                   help="animation to .npz: dense vertices per frame instead of the linear form")

    v = sub.add_parser("view", help="open an animation (.glb or .npz) in a browser viewer")
    v.add_argument("file")
    v.add_argument("--out", help="HTML page to write (default next to the file)")
    v.add_argument("--no-browser", action="store_true", help="only write the page")
    v.add_argument("--report", help="a take report (JSON) to show in the page")

    b = sub.add_parser("bench", help="run the benchmarks: one table and a JSON file (python -m "
                       "benchmarks in a source checkout)")
    b.add_argument("--quick", action="store_true", help="smoke run, small sizes (< 1 minute)")
    b.add_argument("--only", help="comma-separated stages (markers,rbf,subdivision,projection,"
                   "blending,retarget,pipeline,memory)")
    b.add_argument("--devices", help="also run the reconstruct rows on N host devices, e.g. 1,2,4")
    b.add_argument("--json", help="JSON file to write (default benchmarks/results/"
                   "<machine>-<date>.json)")
    b.add_argument("--machine", help="machine name in the JSON file name")

    add_live(sub)
    for action in sub._choices_actions:  # SUB --help opens with what SUB does
        child = sub.choices[action.dest]
        child.description = child.description or action.help
    return p
