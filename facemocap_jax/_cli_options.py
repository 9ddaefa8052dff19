"""The command line's shared pieces (private): the take/calibration options every solving
command takes (``--databank``, ``--marker-map``, ``--rigid``, ``--solver``...), and the checks of
inputs, outputs and optional dependencies that run before any work."""

from __future__ import annotations

import errno
import importlib
import os
from pathlib import Path


def _check_input(path: str) -> None:
    """A take / input file must exist (one line, exit 2, before any work)."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{path!r} is a folder; give the files in it")
    if not p.exists():
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", str(path))


def _check_parent(path, name: str) -> None:
    """The folder of an output file must exist and be writable (checked before any work)."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{name} names the folder {str(path)!r}; give a file name")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{name}: the folder of {str(path)!r} does not exist: {str(parent)!r} "
                         "(create it first)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write {str(path)!r}: the folder {str(parent)!r} is not "
                         "writable")


def _check_folder(path: Path, name: str) -> None:
    """An output folder: it exists, or the nearest existing folder above it is writable (it is
    created, with its parents)."""
    q = path
    while not q.exists() and q != q.parent:
        q = q.parent
    if not q.is_dir():
        raise ValueError(f"{name}: cannot create the folder {str(path)!r}: {str(q)!r} is a file")
    if not os.access(q, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write into {str(path)!r}: the folder {str(q)!r} is not "
                         "writable")


#: Optional dependencies of some options: module -> (what to install, pip extra).
_OPTIONAL = {"matplotlib": ("matplotlib", "docs"), "distributed": ("dask[distributed]", "cluster")}


def _need(module: str, option: str) -> None:
    """One line (exit 2) before any work when OPTION's optional dependency is missing."""
    try:
        importlib.import_module(module)
    except ImportError:
        pkg, extra = _OPTIONAL[module]
        raise ValueError(f"{option} needs {module}, which is not installed: pip install "
                         f"\"{pkg}\" (or pip install \"facemocap_jax[{extra}]\")") from None


def _file_out(path: str, name: str, kinds: str) -> None:
    if Path(path).is_dir():
        raise ValueError(f"{name} names the folder {path!r}; give a file name ({kinds})")


def _load_databank(spec: str):
    from . import mpeg4
    from .databank import databank_from_ict, databank_from_synthetic

    if spec == "synthetic":
        from . import datasets

        return databank_from_synthetic(datasets.synthetic_face(), feature_names=mpeg4.DEFAULT_MARKERS)
    if spec.startswith("ict:"):
        rest = spec[4:]
        path, _, bank = rest.partition("#")
        return databank_from_ict(path or None, bank=bank or "shapes53")  # the docs' bank
    raise ValueError(f"--databank must be 'synthetic', 'ict:PATH[#paper25|#shapes53]', got {spec!r}")


def _did_you_mean(value: str, names) -> str:
    """``"; did you mean 'X'?"`` with the name of NAMES nearest VALUE (difflib, ignoring case),
    or ``""`` when none is near."""
    import difflib

    lower = {str(n).lower(): str(n) for n in names}
    hit = difflib.get_close_matches(str(value).lower(), list(lower), n=1, cutoff=0.6)
    return f"; did you mean {lower[hit[0]]!r}?" if hit else ""


def _check_one_of(value: str, names, what: str, aside: str = "") -> None:
    """Raise ``WHAT must be one of A, B[ASIDE], got 'V'; did you mean 'A'?`` (ValueError) unless
    VALUE is one of NAMES."""
    names = tuple(names)
    if value not in names:
        raise ValueError(f"{what} must be one of {', '.join(names)}{aside}, got {value!r}"
                         f"{_did_you_mean(value, names)}")


def _solver(name: str, *, constraint: str | None = None, seed: int = 0,
            generations: int | None = None):
    """The registered solver ``--solver`` (``fm.SOLVERS``), with the options it has as settings:
    ``--constraint`` (the solver's own default if None), ``--seed`` for a ``key``,
    ``--generations``."""
    import dataclasses

    import jax

    from .solvers import SOLVERS

    _check_one_of(name, SOLVERS, "--solver")
    cls = SOLVERS[name]
    fields = {f.name for f in dataclasses.fields(cls)}
    kw = {}
    for opt, flag, value in (("constraint", "--constraint", constraint),
                             ("generations", "--generations", generations)):
        if value is None:
            continue
        if opt not in fields:
            raise ValueError(f"{flag} is not a setting of --solver {name}")
        kw[opt] = value
    if "key" in fields:
        kw["key"] = jax.random.key(seed)
    return cls(**kw)


#: Options that make a calibration (``facemocap calibrate``; ``reconstruct --databank``):
#: argparse destination -> the option's spelling.
_CALIBRATE_OPTIONS = {"databank": "--databank", "marker_map": "--marker-map", "rigid": "--rigid",
                      "nose": "--nose", "solver": "--solver", "constraint": "--constraint",
                      "seed": "--seed", "generations": "--generations",
                      "reference": "--reference", "scale_pairs": "--scale-pairs",
                      "performer": "--performer"}


def _add_take_options(s, *, calibrate: bool = True) -> None:
    """The options that turn a take and a databank into targets (and, with ``calibrate``, a
    solver): shared by calibrate, reconstruct and evaluate. Defaults are None here so that
    reconstruct can tell what was given; :func:`_take_options` fills them in."""
    s.add_argument("--databank", default=None,
                   help="'synthetic' (default: the embedded face) or "
                   "'ict:PATH[#shapes53|#paper25]' (default #shapes53, the docs' bank, which the default "
                   "solver's box constraint is for)")
    s.add_argument("--marker-map", choices=("none", "animface"), default=None,
                   help="feature points: the databank's own (MPEG-4 names), or the shipped "
                   "AnimFace -> ICT map (all 41 AnimFace markers; --rigid then defaults to "
                   "ForeHead_L ForeHead_R NoseTop, --scale-pairs to animface)")
    s.add_argument("--rename", choices=("none", "animface"), default="none",
                   help="rename AnimFace markers to MPEG-4 (without --marker-map); the --rigid "
                   "and --nose markers are kept under their own names")
    s.add_argument("--rigid", nargs="+", default=None,
                   help="three or more rigid head markers (default the MPEG-4 head jig "
                   "jig_top jig_left jig_right)")
    s.add_argument("--nose", default=None,
                   help="the paper's nose-tip translation rule with this marker (default: the "
                   "rigid markers' least-squares translation)")
    s.add_argument("--reference", default=None, help="reference (neutral) frame index or "
                   "'auto' (default: picked from the data)")
    s.add_argument("--scale-pairs", choices=("mpeg4", "animface"), default=None,
                   help="marker pairs of the scale S (default animface with --marker-map "
                   "animface, else mpeg4)")
    s.add_argument("--subject", default=None, metavar="NAME",
                   help="Vicon labels Subject:Marker: keep this subject's markers, named "
                   "without the prefix (default: one subject's prefix is matched without it, "
                   "with a warning; several subjects are an error that names them)")
    s.add_argument("--file-units", choices=("mm", "cm", "m"), default=None,
                   help="the unit of the take file's numbers (default the file's own: C3D "
                   "POINT:UNITS, TRC Units; cm for .npz and .csv)")
    if calibrate:
        s.add_argument("--solver", default=None, metavar="NAME",
                       help="a solver of fm.SOLVERS: hybrid (default, see docs/evaluation.md), "
                       "ga (the paper) or lsq")
        s.add_argument("--constraint", choices=("convex", "box", "none", "nonneg"),
                       default=None, help="weight constraint (default per solver: hybrid box, "
                       "lsq and ga convex)")
        s.add_argument("--generations", type=int, default=None, help="GA generations (70)")
        s.add_argument("--seed", type=int, default=None, help="GA key (default 0)")
        s.add_argument("--performer", help="performer's neutral mesh (databank topology)")


def _take_options(args, *, calibrate: bool = True) -> dict:
    """The keyword options of fm.calibrate / reconstruct / evaluate from the parsed options."""
    from . import mpeg4
    from .features import ANIMFACE_SCALE_PAIRS, animface_ict_map

    animface = args.marker_map == "animface"
    if animface and args.rename == "animface":
        raise ValueError("--marker-map animface takes the AnimFace names as they are; leave "
                         "out --rename animface")
    ref = args.reference or "auto"
    pairs = args.scale_pairs or ("animface" if animface else "mpeg4")
    opts = {"marker_map": animface_ict_map() if animface else None,
            "rigid": tuple(args.rigid) if args.rigid else
            (mpeg4.ANIMFACE_RIGID if animface else tuple(mpeg4.HEAD_MARKERS)),
            "nose": args.nose,
            "reference_frame": ref if ref == "auto" else _int_arg(ref, "--reference"),
            "scale_pairs": ANIMFACE_SCALE_PAIRS if pairs == "animface" else None}
    if calibrate:
        from .io import load_mesh

        opts["solver"] = _solver(args.solver or "hybrid", constraint=args.constraint,
                                 seed=0 if args.seed is None else args.seed,
                                 generations=args.generations)
        opts["performer_neutral"] = load_mesh(args.performer) if args.performer else None
    return opts


def _rename(take, rename: str, rigid, nose=None):
    """``--rename animface``: AnimFace names to MPEG-4, keeping the rigid (and nose) markers
    that have no MPEG-4 name under their own names (they are what the head motion is read
    from). One helper for every command."""
    from .mpeg4 import rename_take

    return rename_take(take, rename, rigid=rigid, nose=nose)


def _check_marker_map(take, args, feature_names, path=None) -> None:
    """Without ``--marker-map`` / ``--rename``: a take whose labels are a known map's (the 41
    AnimFace markers) rather than the databank's feature points is refused in one line that
    names the option to add, before any solve (instead of the list of MPEG-4 numbers missing)."""
    from .features import ANIMFACE_ICT_MAP

    if args.marker_map not in (None, "none") or args.rename != "none":
        return
    names = set(take.names)
    if len(names & set(feature_names)) >= 3:
        return
    for key, known in {"animface": tuple(ANIMFACE_ICT_MAP)}.items():  # the known maps
        hit = [n for n in known if n in names]
        if len(hit) >= max(3, len(known) // 2):
            who = f"{path}: its" if path else "the take's"
            raise ValueError(
                f"{who} labels are the {key} markers ({len(hit)} of {len(known)}: "
                f"{', '.join(hit[:3])}, ...), not the databank's feature points "
                f"({', '.join(list(feature_names)[:3])}, ...): use --marker-map {key} (all "
                f"{len(known)} onto the ICT face, --databank ict:PATH#shapes53), or --rename "
                f"{key} for the MPEG-4-named subset")


def _load_take(path, args, rigid, nose=None):
    from .io import load_markers

    kw = {} if getattr(args, "file_units", None) is None else {"file_units": args.file_units}
    take = load_markers(path, subject=getattr(args, "subject", None), **kw)
    if args.rename != "none":  # Vicon's Subject:Marker labels, before the AnimFace names
        from .mpeg4 import ANIMFACE_TO_MPEG4
        from .subjects import resolve_subject

        take = resolve_subject(take, [*ANIMFACE_TO_MPEG4, *rigid, *([nose] if nose else [])],
                               name=str(path))
    return _rename(take, args.rename, rigid, nose)


def _int_arg(value: str, name: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name} must be a frame index or 'auto', got {value!r}") from None


# ----------------------------------------------------------------------------------------------
# ARKit curves / Live Link Face CSV (info, reconstruct --format livelink)


def _is_livelink(path) -> bool:
    from .io._livelink import is_livelink_csv

    return is_livelink_csv(path)


def _livelink_summary(path) -> str:
    """'Live Link Face CSV, T frames at R fps, D s, N columns (...)', with the timecodes."""
    import numpy as np

    from .arkit import LIVELINK_POSE
    from .io import load_livelink
    from .io._livelink import timecode_seconds

    c = load_livelink(path)
    t = timecode_seconds(c.timecodes)
    steps = np.diff(t)
    dropped = int((steps > 1.5 / c.rate).sum()) if steps.size else 0
    n_pose = sum(n in LIVELINK_POSE for n in c.names)
    moving = [n for j, n in enumerate(c.names) if n in LIVELINK_POSE
              and np.any(c.values[:, j] != 0)]
    span = t[-1] - t[0]
    drop = f", {dropped} dropped sample{'s' if dropped != 1 else ''}" if dropped else ""
    return (f"Live Link Face CSV, {c.values.shape[0]} frames at {c.rate:g} fps, "
            f"{span:.4g} s (timecodes {c.timecodes[0]} to {c.timecodes[-1]}{drop}), "
            f"{len(c.names)} columns ({len(c.names) - n_pose} ARKit curves + {n_pose} pose; "
            f"pose columns with motion: {', '.join(moving) if moving else 'none'})")


def _databank_in_takes(args) -> None:
    """A databank spec among the takes (``reconstruct take.c3d ict:PATH``) is ``--databank``."""
    specs = [t for t in args.take if t.startswith("ict:")]
    if not specs:
        return
    if len(specs) > 1 or args.databank or args.calibration:
        given = specs + ([f"--databank {args.databank}"] if args.databank else []) + \
            ([f"--calibration {args.calibration}"] if args.calibration else [])
        raise ValueError(f"give one databank: got {', '.join(given)}")
    args.databank = specs[0]
    args.take = [t for t in args.take if t != specs[0]]
    if not args.take:
        raise ValueError(f"no take given (only the databank {specs[0]!r})")


def _check_arkit(source, args, default_databank: str) -> None:
    """``--format livelink``: the bank's shapes must map onto the ARKit curves (before any
    solve)."""
    from .arkit import arkit_map

    names = (source.example_names if hasattr(source, "example_names")
             else source.features.example_names)
    where = (f"--calibration {args.calibration}" if args.calibration else
             f"the databank {args.databank or default_databank}")
    try:
        arkit_map(names)
    except ValueError as err:
        raise ValueError(f"--format livelink needs a bank whose shapes map onto ARKit curves "
                         f"(e.g. ict:PATH#shapes53); {where}: {err}") from None
