"""The ``facemocap`` command line.

::

    facemocap demo [--out DIR] [--frames N] [--solver hybrid|ga|lsq|both|all] [--seed S]
    facemocap info FILE...                      (takes, meshes, animations, calibrations)
    facemocap normalize TAKE --rigid A B C [--nose N] [--reference auto|K] --out OUT
    facemocap convert IN OUT [--dense] [--format livelink]   (any result format to any other)
    facemocap calibrate TAKE [--databank synthetic|ict:PATH[#paper25|#shapes53]]
        [--marker-map animface] [--rename animface] [--rigid A B C] [--nose N]
        [--solver hybrid|lsq|ga] [--constraint C] [--seed S] [--reference auto|K]
        [--scale-pairs animface|mpeg4] [--performer MESH] [--refine markers]
        [--corrective R] -o cal.npz
    facemocap reconstruct TAKE... --calibration cal.npz -o anim.glb|FOLDER [--shapes-only] [...]
    facemocap reconstruct TAKE --calibration cal.npz -o a.glb -o a.usda -o a.csv   (one solve)
    facemocap reconstruct TAKE... [--databank SPEC] [the calibrate options] -o anim.glb|FOLDER
        [--shapes-only] [--format F|livelink] [--report r.json] [--report-png r.png]
        [--scheduler local|ADDRESS]
    facemocap reconstruct TAKE ict:PATH [...] -o take.csv --format livelink   (ARKit curves)
    facemocap view anim.glb|anim.npz
    facemocap live --calibration cal.npz --source osc://HOST:PORT|replay:PATH
        --send livelink://HOST:PORT [--send osc://HOST:PORT] [--view] [--filter one-euro]
    facemocap evaluate TAKE --databank ict:PATH#shapes53 [--marker-map animface] [...]
    facemocap bench [--quick] [...]

``--databank`` defaults to ``synthetic`` (the embedded face); the real ICT-FaceKit bank of the
docs is ``ict:PATH#shapes53``. ``--marker-map animface`` takes all 41 AnimFace markers onto ICT
(with ``--rigid`` defaulting to ``ForeHead_L ForeHead_R NoseTop`` and ``--scale-pairs`` to
``animface``); ``--rename animface`` instead renames the AnimFace markers to MPEG-4 names,
keeping the ``--rigid`` (and ``--nose``) markers under their own names. Head translation: the
rigid markers' least squares, or the paper's nose-tip rule with ``--nose N``.

``--format livelink`` writes a Live Link Face CSV of the shape weights' ARKit curves (the bank's
shapes must map onto ARKit, e.g. ICT shapes53; docs/arkit.md): ``-o take.csv`` for one take, or
``<take>.csv`` in an output folder. A databank spec (``ict:PATH[#...]``) may also be given after
the takes instead of ``--databank``.

Every command prints what it did; errors in the input are reported in one line (exit status 2),
never as a traceback; so are usage errors (``...; see facemocap SUB --help``) and warnings
(``facemocap: warning: ...``). The parser is ``_cli_parser.py``; the ``facemocap`` script
(``facemocap_jax_cli``) parses before it imports this module, so ``--help`` and usage errors
need no JAX. ``calibrate`` prints one line per stage on stderr when stderr is not a terminal.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from ._cli_options import (  # noqa: F401 (_solver, _rename: tested through this module)
    _CALIBRATE_OPTIONS,
    _add_take_options,
    _check_arkit,
    _check_folder,
    _check_input,
    _check_marker_map,
    _check_one_of,
    _check_parent,
    _databank_in_takes,
    _file_out,
    _int_arg,
    _is_livelink,
    _livelink_summary,
    _load_databank,
    _load_take,
    _need,
    _rename,
    _solver,
    _take_options,
)

__all__ = ["main"]


def _io_formats() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(marker file suffixes other than .npz, animation output file suffixes), from the io
    package's suffix registry (``facemocap_jax/io/_registry.py``)."""
    from . import io

    markers = tuple(x for x in io.marker_formats("read") if x != ".npz")
    anims = tuple(x for x in io.animation_formats("write") if x.startswith("."))  # no <folder>
    return markers, anims


def _named_formats() -> dict[str, tuple[str, ...]]:
    """The named animation formats of ``save_animation(format=...)`` -> the suffixes they
    write (``{"livelink": (".csv",)}``)."""
    from .io._registry import NAMED_ANIMATION_WRITERS

    return {k: v[0] for k, v in NAMED_ANIMATION_WRITERS.items()}


_MARKER_SUFFIXES, _ANIMATION_SUFFIXES = _io_formats()
_NAMED_FORMATS = _named_formats()
#: ``--format`` of reconstruct (an output folder's files; a named format also for a file).
_ANIMATION_FORMATS = (*(x.lstrip(".") for x in _ANIMATION_SUFFIXES), *_NAMED_FORMATS)


def _rms(a, axis=None):
    a = np.asarray(a, dtype=np.float64)
    return float(np.sqrt(np.nanmean(a**2, axis=axis)))


def _cmd_demo(args) -> int:
    from . import datasets, mpeg4
    from .databank import databank_from_synthetic
    from .io import save_animation
    from .pipeline import reconstruct
    from .report import save_report
    from .solvers import SOLVERS

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out must be a folder, got the file {str(out)!r}")
    _check_one_of(args.solver, (*SOLVERS, "both", "all"), "--solver")
    t0 = time.perf_counter()
    face = datasets.synthetic_face(identity=0)
    bank = databank_from_synthetic(face, feature_names=mpeg4.DEFAULT_MARKERS)
    st = datasets.synthetic_take(n_frames=args.frames, noise=args.noise, head_motion=True,
                                 seed=args.seed, face=face, missing=args.missing,
                                 weights="convex")
    performer_face = datasets.synthetic_face(identity=1)
    performer = performer_face.neutral
    # The performer's ground truth: its own face driven by the same weights.
    truth_performer = np.asarray(performer_face.shape(st.weights))
    print(f"databank: synthetic face, {bank.examples.shape[0]} examples, "
          f"{bank.neutral.shape[0]} vertices, {len(bank.feature_names)} feature points")
    print(f"take: {st.take.n_frames} frames x {st.take.n_markers} markers at {st.take.rate:g} Hz "
          f"(noise {args.noise:g} cm, {args.missing:.0%} missing, random head motion)")
    rows = []
    out.mkdir(parents=True, exist_ok=True)
    names = {"both": ["ga", "lsq"], "all": ["hybrid", "ga", "lsq"]}.get(args.solver,
                                                                         [args.solver])
    for solver in names:
        rec = reconstruct(st.take, bank, solver=_solver(solver, seed=args.seed),
                          reference_frame=st.reference_frame, performer_neutral=performer)
        frames = np.asarray(rec.frames)
        ok = np.asarray(rec.valid)
        dense_err = np.linalg.norm(frames - np.asarray(st.dense), axis=-1)[ok]  # cm
        fv = np.asarray(bank.feature_idx)
        marker_err = dense_err[:, fv]
        perf_err = np.linalg.norm(np.asarray(rec.performer_frames) - truth_performer, axis=-1)[ok]
        naive = np.asarray(performer.vertices)[None] + frames - np.asarray(bank.neutral)[None]
        naive_err = np.linalg.norm(naive - truth_performer, axis=-1)[ok]
        rows.append((solver, _rms(marker_err) * 10, _rms(dense_err) * 10,
                     float(np.max(dense_err)) * 10, _rms(perf_err) * 10, _rms(naive_err) * 10,
                     int(ok.sum())))
        for kind, anim in (("databank", rec.animation), ("performer", rec.performer)):
            save_animation(anim, out / f"demo_{solver}_{kind}.npz")
            save_animation(anim, out / f"demo_{solver}_{kind}.glb")
        save_report(rec.report(), out / f"demo_{solver}_report.json")
    resid = _rms(rec.rigid_residual) * 10
    print(f"head motion removed (jig rotation and translation): rigid-marker residual "
          f"{resid:.3g} mm RMS; scale S = {rec.scale:.4f}")
    print("errors against the known ground truth, over valid frames:")
    print(f"{'solver':<8}{'marker RMS mm':>15}{'dense RMS mm':>15}{'dense max mm':>15}"
          f"{'performer RMS mm':>18}{'naive copy mm':>15}{'valid':>8}")
    for r in rows:
        print(f"{r[0]:<8}{r[1]:>15.3f}{r[2]:>15.3f}{r[3]:>15.3f}{r[4]:>18.3f}{r[5]:>15.3f}"
              f"{r[6]:>8d}")
    print("(performer = expression cloning of the blended motion onto another synthetic person, "
          "against that person driven directly; naive copy = the same motion added unchanged)")
    print(f"wrote {out}/demo_*_databank.npz/.glb, demo_*_performer.npz/.glb and "
          f"demo_*_report.json ({time.perf_counter() - t0:.1f} s)")
    print(f"view them: facemocap view {out}/demo_{solver}_performer.glb  (a self-contained HTML "
          "page), or open the .glb in Blender (File > Import > glTF 2.0)")
    return 0


def _cmd_info(args) -> int:
    from .calibration import load_calibration
    from .io import load_animation, load_markers, load_mesh

    def describe(p, take) -> None:
        missing = 1 - np.asarray(take.valid).mean(axis=0)  # per marker
        print(f"{p}: marker take, {take.n_frames} frames x {take.n_markers} markers at "
              f"{take.rate:g} Hz, {missing.mean():.1%} missing")
        print("  missing per marker: " + ", ".join(f"{n} {f:.1%}"
                                                    for n, f in zip(take.names, missing)))

    for p in args.files:
        if Path(p).is_dir():
            raise ValueError(f"{p!r} is a folder; give the files in it")
        suffix = Path(p).suffix.lower()
        if suffix == ".csv" and _is_livelink(p):
            print(f"{p}: {_livelink_summary(p)}")
        elif suffix in _MARKER_SUFFIXES:
            describe(p, load_markers(p))
        elif suffix == ".npz":
            if _is_calibration(p):
                print(f"{p}: " + load_calibration(p).describe())
                continue
            try:
                anim = load_animation(p)
                print(f"{p}: animation, {anim.n_frames} frames x {anim.n_vertices} vertices, "
                      f"{anim.faces.shape[0]} faces, {anim.n_basis} basis shapes, "
                      f"{anim.rate:g} fps, units {anim.units}")
            except ValueError:
                describe(p, load_markers(p))
        else:
            if suffix in (".glb", ".gltf", ".usd", ".usda", ".usdc"):
                try:
                    anim = load_animation(p)
                except ValueError:  # a static glTF mesh: described as a mesh below
                    if suffix not in (".glb", ".gltf"):
                        raise
                    anim = None
                if anim is not None and anim.n_frames > 0:
                    units = (f"units m (glTF's; read back in {anim.units}, the source's)"
                             if suffix in (".glb", ".gltf") else f"units {anim.units}")
                    print(f"{p}: animation, {_animation_summary(anim)}, {anim.rate:g} fps, "
                          f"{anim.duration:.3g} s, {units}")
                    continue
            m = load_mesh(p)
            v = np.asarray(m.vertices)
            ext = v.max(0) - v.min(0)
            print(f"{p}: mesh, {m.n_vertices} vertices, {m.n_faces} triangles, bounding box "
                  f"{ext[0]:.3g} x {ext[1]:.3g} x {ext[2]:.3g}")
    return 0


def _is_calibration(path) -> bool:
    """Whether an ``.npz`` is meant as a calibration (it holds the ``meta.json`` member that
    :func:`~facemocap_jax.save_calibration` writes): then its load errors are the ones to show."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            return "meta.json.npy" in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def _cmd_normalize(args) -> int:
    from . import mpeg4
    from .io import load_markers, save_markers
    from .markers import normalize_markers
    from .neutral import select_reference_frame
    from .types import MarkerTake

    _file_out(args.out, "--out", ".c3d, .trc or .csv")
    args.rigid = args.rigid or list(mpeg4.HEAD_MARKERS)
    args.nose = args.nose or mpeg4.NOSE_TIP
    take = load_markers(args.take)
    ref = select_reference_frame(take, rigid=args.rigid) if args.reference == "auto" \
        else _int_arg(args.reference, "--reference")
    norm = normalize_markers(take, rigid=args.rigid, nose=args.nose, reference_frame=ref,
                             translation=args.translation)
    data = norm.motion if args.motion else norm.stabilized
    save_markers(MarkerTake(positions=np.asarray(data), names=take.names, rate=take.rate), args.out)
    res = np.asarray(norm.residual)
    ok = np.asarray(norm.valid)
    print(f"normalized {take.n_frames} frames (reference frame {ref}); {int((~ok).sum())} frames "
          f"flagged; rigid residual {np.nanmean(res) * 10:.3g} mm mean, "
          f"{np.nanpercentile(res, 95) * 10:.3g} mm 95th percentile; wrote {args.out}")
    return 0














def _cmd_convert(args) -> int:
    from .io import animation_formats, load_animation, load_markers, save_animation, save_markers

    src, dst = Path(args.input), Path(args.output)
    _check_input(args.input)
    if not dst.is_dir():
        _check_parent(args.output, "the output")
    named = None
    if args.format is not None:
        _check_one_of(args.format, _NAMED_FORMATS, "convert --format",
                      " (else the output's suffix says the format)")
        named = args.format
        if dst.suffix.lower() not in _NAMED_FORMATS[named]:
            raise ValueError(f"--format {named} writes {' or '.join(_NAMED_FORMATS[named])} "
                             f"files, got the output {args.output!r}")
    anim = None
    if src.suffix.lower() in animation_formats("read") and src.suffix.lower() != ".npz":
        anim = load_animation(src)
    elif src.suffix.lower() == ".npz":
        try:  # an animation npz (to .c3d: its virtual markers; to .csv: its curves)
            anim = load_animation(src)
        except ValueError:  # an npz take converts to .c3d/.trc/.csv only
            if dst.suffix.lower() not in _MARKER_SUFFIXES or named:
                raise
    if anim is None:
        if args.dense or named:
            raise ValueError(f"{'--dense' if args.dense else '--format ' + named} is for "
                             f"animations ({', '.join(animation_formats('read'))}), got the "
                             f"marker take {args.input!r}")
        _file_out(args.output, "the output", ".c3d, .trc or .csv")
        take = load_markers(src)
        save_markers(take, dst)
        print(f"wrote {args.output}: {take.n_frames} frames x {take.n_markers} markers")
        return 0
    if not dst.is_dir() and dst.suffix.lower() not in _ANIMATION_SUFFIXES:
        raise ValueError(f"the output must end in one of {', '.join(_ANIMATION_SUFFIXES)} or "
                         f"name an existing folder (OBJ frames), got {args.output!r}")
    files = save_animation(anim, dst, dense=args.dense, format=named)
    where = args.output if len(files) == 1 else f"{len(files)} files in {args.output}"
    what = (f"{anim.n_frames} frames of ARKit curves (Live Link Face CSV)" if named == "livelink"
            else _written(anim, dst, dense=args.dense))
    print(f"wrote {where}: {what}")
    return 0


def _animation_summary(anim) -> str:
    """'T frames x V vertices, K morph targets (J shapes + C correctives)'."""
    n_corr = len(anim.corrective_names)
    parts = f" ({anim.n_basis - n_corr} shapes + {n_corr} corrective)" if n_corr else ""
    return (f"{anim.n_frames} frames x {anim.n_vertices} vertices, {anim.n_basis} morph "
            f"targets{parts}")


def _written(anim, dst: Path, *, dense: bool = False) -> str:
    """What :func:`~facemocap_jax.save_animation` wrote to DST, in the output's own terms."""
    ext = dst.suffix.lower()
    if dst.is_dir():
        return f"{anim.n_frames} OBJ frames x {anim.n_vertices} vertices"
    if ext == ".c3d":
        return (f"{anim.n_frames} frames x {np.asarray(anim.solved_markers).shape[1]} virtual "
                "markers (the solved surface at the marker points)")
    if ext == ".csv":
        return f"{anim.n_frames} frames x {anim.n_basis} coefficient curves"
    if ext == ".npz" and dense:
        return f"{anim.n_frames} frames x {anim.n_vertices} vertices (dense)"
    return _animation_summary(anim)


#: ``--databank``'s default: the embedded synthetic face (needs no data; ``facemocap demo``'s).
DEFAULT_DATABANK = "synthetic"


def _databank(args):
    """``--databank``'s bank, or the embedded synthetic face (see :func:`_default_note`)."""
    return _load_databank(args.databank or DEFAULT_DATABANK)


def _default_note(args, command: str) -> None:
    """Without ``--databank`` (and ``--calibration``): one line on stderr, once every input is
    checked and the solve starts, that the embedded synthetic face is the bank (a real take
    needs a real one: ``--databank ict:PATH#shapes53``)."""
    if args.databank is None and not getattr(args, "calibration", None):
        print(f"facemocap {command}: note: no --databank given: solving on the embedded "
              f"synthetic face (--databank {DEFAULT_DATABANK}); for a real take give the ICT "
              "face, --databank ict:PATH#shapes53", file=sys.stderr, flush=True)


def _stage(command: str):
    """``stage(text)``: one line ``facemocap CMD: [i] text`` on stderr per stage when stderr is
    not a terminal (a log file, CI), where no progress bar shows; a no-op on a terminal."""
    count = [0]

    def stage(text: str) -> None:
        if sys.stderr.isatty():
            return
        count[0] += 1
        print(f"facemocap {command}: [{count[0]}] {text}", file=sys.stderr, flush=True)

    return stage


def _cmd_calibrate(args) -> int:
    from .calibration import calibrate, save_calibration

    _file_out(args.out, "--out", ".npz")
    if Path(args.out).suffix.lower() != ".npz":
        raise ValueError(f"--out must be an .npz file (the calibration), got {args.out!r}")
    stage = _stage("calibrate")
    stage(f"databank {args.databank or DEFAULT_DATABANK}: loading")
    bank = _databank(args)
    opts = _take_options(args)
    stage(f"take {args.take}: reading")
    take = _load_take(args.take, args, opts["rigid"], opts["nose"])
    _check_marker_map(take, args, bank.feature_names, args.take)
    t0 = time.perf_counter()
    steps = (["refining the marker map (fm.refine_marker_map)"] if args.refine else []) + \
        ([f"learning a rank-{args.corrective} corrective (fm.learn_corrective)"]
         if args.corrective else []) + [f"fitting {opts['solver'].name}"]
    _default_note(args, "calibrate")
    stage(f"calibrating {take.n_frames} frames x {take.n_markers} markers: "
          + ", then ".join(steps))
    cal = calibrate(take, bank, refine=args.refine, corrective=args.corrective, **opts)
    stage(f"writing {args.out}")
    save_calibration(cal, args.out)
    print(f"{args.take}: {take.n_frames} frames x {take.n_markers} markers calibrated in "
          f"{time.perf_counter() - t0:.1f} s")
    print(cal.describe())
    print(f"wrote {args.out}")
    return 0


def _formats(fmts: list[str] | None) -> list[str]:
    """``--format`` (repeatable; default glb), each checked against the io registry."""
    fmts = fmts or ["glb"]
    for f in fmts:
        _check_one_of(f, _ANIMATION_FORMATS, "--format")
    return list(dict.fromkeys(fmts))


def _outputs(takes: list[str], outs: list[str], fmts: list[str]) -> list[list[tuple]]:
    """The outputs of each take, ``[(path, named format or None), ...]``: each ``-o`` is a file
    for one take (its suffix says the format; a named ``--format`` such as livelink claims the
    files of its suffixes), else a folder with one file per take and ``--format`` (created by
    the caller once everything is checked). Every path is checked here, before any work."""
    named = [f for f in fmts if f in _NAMED_FORMATS]
    per_take: list[list[tuple]] = [[] for _ in takes]
    used = set()
    for out in outs:
        o = Path(out)
        if len(takes) == 1 and o.suffix and not o.is_dir():
            claim = [f for f in named if o.suffix.lower() in _NAMED_FORMATS[f]]
            if named and not claim and len(outs) == 1:
                sx = " or ".join(_NAMED_FORMATS[named[0]])
                raise ValueError(f"--format {named[0]} writes {sx} files: --out must end in "
                                 f"{sx} (or name a folder), got {out!r}")
            if o.suffix.lower() not in _ANIMATION_SUFFIXES:
                raise ValueError(f"--out must end in one of {', '.join(_ANIMATION_SUFFIXES)} (or "
                                 f"name a folder), got {out!r}")
            _check_parent(o, "--out")
            per_take[0].append((o, claim[0] if claim else None))
            used.update(claim)
            continue
        if o.exists() and not o.is_dir():
            raise ValueError(f"--out must be a folder for {len(takes)} takes, got the file "
                             f"{out!r}")
        _check_folder(o, "--out")
        stems = [Path(t).stem for t in takes]
        dup = sorted({x for x in stems if stems.count(x) > 1})
        if dup:
            raise ValueError(f"takes share the file names {dup}; give them different names")
        for f in fmts:
            ext = _NAMED_FORMATS[f][0] if f in _NAMED_FORMATS else "." + f
            for i, st in enumerate(stems):
                per_take[i].append((o / f"{st}{ext}", f if f in _NAMED_FORMATS else None))
        used.update(named)
    unused = [f for f in named if f not in used]
    if unused:
        raise ValueError(f"--format {unused[0]} writes {' or '.join(_NAMED_FORMATS[unused[0]])} "
                         f"files: no --out ends so (or names a folder), got {', '.join(outs)}")
    paths = [str(p.resolve()) for take in per_take for p, _ in take]
    twice = sorted({p for p in paths if paths.count(p) > 1})
    if twice:
        raise ValueError(f"--out: the output {twice[0]!r} is given twice")
    return per_take


def _progress(total: int, desc: str):
    """A tqdm bar on an interactive terminal, else a no-op with the same interface."""
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        tqdm = None
    if tqdm is None or not sys.stderr.isatty():
        class _Quiet:
            def update(self, n=1):
                pass

            def close(self):
                pass

        return _Quiet()
    return tqdm(total=total, desc=desc, unit="take", leave=False)


def _cmd_reconstruct(args) -> int:
    from .io import save_animation
    from .pipeline import reconstruct
    from .report import save_report, save_report_png

    if args.calibration:
        given = [opt for dest, opt in _CALIBRATE_OPTIONS.items()
                 if getattr(args, dest) is not None]
        if given:
            raise ValueError(f"{', '.join(given)}: fixed by --calibration (give "
                             f"{'it' if len(given) == 1 else 'them'} to facemocap calibrate)")
    _databank_in_takes(args)
    fmts = _formats(args.format)
    # every check before any work: the takes, each output path, the optional dependencies
    for path in args.take:
        _check_input(path)
    outputs = _outputs(args.take, args.out, fmts)
    named = {f for take in outputs for _, f in take if f is not None}
    if args.scheduler:
        for flag, name in ((args.report_png, "--report-png"), (args.shapes_only,
                                                                "--shapes-only"),
                           (any(len(o) > 1 for o in outputs), "more than one output per take"),
                           (named - {"livelink"}, f"--format {', '.join(sorted(named))}"),
                           (args.subject, "--subject"), (args.file_units, "--file-units")):
            if flag:
                raise ValueError(f"{name} is not available with --scheduler")
        _need("distributed", "--scheduler")
    if args.report and len(args.take) == 1:
        _check_parent(args.report, "--report")
    if args.report_png:
        if Path(args.report_png).suffix.lower() != ".png" and len(args.take) == 1:
            raise ValueError(f"--report-png must be a .png file, got {args.report_png!r}")
        if len(args.take) == 1:
            _check_parent(args.report_png, "--report-png")
        _need("matplotlib", "--report-png")
    if args.calibration:
        _check_input(args.calibration)
    for out in args.out:  # the output folders (a file output is one of the paths itself)
        if not any(Path(out) == p for take in outputs for p, _ in take):
            Path(out).mkdir(parents=True, exist_ok=True)
    if args.calibration:
        from .calibration import load_calibration

        if Path(args.calibration).is_file() and not _is_calibration(args.calibration):
            raise ValueError(f"--calibration {args.calibration!r} is not a calibration file "
                             "(write one with facemocap calibrate)")
        cal = load_calibration(args.calibration)
        source, opts = cal, {}
        rigid, nose = cal.alignment.rigid, cal.alignment.nose
    else:
        opts = _take_options(args)
        opts["solver"].check()  # e.g. a GA without a key: before any take is read
        source = _databank(args)
        rigid, nose = opts["rigid"], opts["nose"]
    if "livelink" in named:  # the bank's shapes must map onto ARKit: before any solve
        _check_arkit(source, args, DEFAULT_DATABANK)
    _default_note(args, "reconstruct")
    if args.scheduler:  # one task per take on a Dask cluster (facemocap_jax.batch)
        from .batch import _summary_table, reconstruct_many

        records = reconstruct_many(
            args.take, source, out=[o[0][0] for o in outputs], client=None if args.scheduler == "local" else
            args.scheduler, n_workers=args.workers, rename=args.rename,
            report=bool(args.report), progress=sys.stderr.isatty(),
            fmt="livelink" if "livelink" in named else "glb",
            log=lambda line: print(f"facemocap reconstruct: {line}", file=sys.stderr,
                                   flush=True), **opts)
        for r in records:
            if r["status"] != "ok":
                print(f"facemocap reconstruct: {r['path']}: error: {r['error']}", file=sys.stderr)
        print(_summary_table(records))
        return 1 if any(r["status"] != "ok" for r in records) else 0
    rows, failed = [], 0
    bar = _progress(len(args.take), "takes")
    for path, outs in zip(args.take, outputs):
        out = outs[0][0]  # the reports go next to the first output
        t0 = time.perf_counter()
        try:
            take = _load_take(path, args, rigid, nose)
            if not args.calibration:
                _check_marker_map(take, args, source.feature_names)
            # within a take: tqdm bars over the frames of each stage on a terminal
            rec = reconstruct(take, source, progress=sys.stderr.isatty(), **opts)
            print(_solve_summary(path, rec, args))
            anim = rec.performer if rec.performer is not None else rec.animation
            if args.shapes_only:
                anim = anim.shapes_only()
            for file, fmt in outs:  # one solve, every output
                save_animation(anim, file, format=fmt)
            report = rec.report()
            if args.report:
                save_report(report, _side(args.report, out, len(args.take), ".json"))
            if args.report_png:
                save_report_png(rec, _side(args.report_png, out, len(args.take), ".png"),
                                report=report)
            rows.append((path, "ok", take.n_frames, float(np.asarray(rec.valid).mean()),
                         report["residual_mm"]["rms"], time.perf_counter() - t0,
                         ", ".join(str(p) for p, _ in outs)))
        except (ValueError, OSError) as err:
            failed += 1
            print(f"facemocap reconstruct: {path}: error: {_message(err)}", file=sys.stderr)
            rows.append((path, "FAILED", 0, 0.0, None, time.perf_counter() - t0, ""))
        bar.update(1)
    bar.close()
    print(f"{'take':<32}{'status':>8}{'frames':>8}{'valid':>8}{'resid mm':>10}{'s':>7}  output")
    for r in rows:
        res = "-" if r[4] is None else f"{r[4]:.3g}"
        print(f"{Path(r[0]).name[:31]:<32}{r[1]:>8}{r[2]:>8}{r[3]:>8.1%}{res:>10}{r[5]:>7.1f}"
              f"  {r[6]}")
    print(f"{len(rows) - failed} of {len(rows)} takes reconstructed")
    return 1 if failed else 0


def _solve_summary(path, rec, args) -> str:
    """One line per take: the solver, the bank, the scale and the reference frame used."""
    cal = rec.calibration
    bank = (f"calibration {args.calibration}" if args.calibration else
            f"databank {args.databank or DEFAULT_DATABANK}")
    return (f"{path}: solver {cal.solver}; {bank} ({cal.n_shapes} shapes, "
            f"{len(cal.basis_names) - cal.n_shapes} corrective); scale S = {rec.scale:.6g}; "
            f"reference frame {rec.reference_frame}")


def _side(arg: str, out: Path, n: int, suffix: str) -> Path:
    """A report path: ARG itself for one take, else next to each output."""
    return Path(arg) if n == 1 else out.with_name(out.stem + "_report" + suffix)




def _cmd_view(args) -> int:
    import json

    from .io import load_animation, save_animation
    from .viewer import save_viewer, view_main

    p = Path(args.file)
    if args.report:
        report = json.loads(Path(args.report).read_text())
        html = Path(args.out) if args.out else p.with_suffix(".html")
        if p.suffix.lower() == ".npz":
            save_viewer(load_animation(p), html, title=p.stem, report=report)
        else:
            save_viewer(p, html, report=report)
        if not args.no_browser:
            import webbrowser

            webbrowser.open(html.resolve().as_uri())
        print(f"wrote {html}")
        return 0
    if p.suffix.lower() == ".npz":
        import tempfile

        anim = load_animation(p)
        with tempfile.TemporaryDirectory() as d:
            glb = Path(d) / (p.stem + ".glb")
            save_animation(anim, glb)
            html = view_main(glb, out=args.out or p.with_suffix(".html"),
                             open_browser=not args.no_browser)
    else:
        html = view_main(p, out=args.out, open_browser=not args.no_browser)
    print(f"wrote {html}")
    return 0


def _cmd_evaluate(args) -> int:
    import jax

    from .evaluate import evaluate

    _check_input(args.take)
    if args.json:
        _check_parent(args.json, "--json")
    if args.png:
        _check_parent(args.png, "--png")
        _need("matplotlib", "--png")
    bank = _databank(args)
    opts = _take_options(args, calibrate=False)
    take = _load_take(args.take, args, opts["rigid"], opts["nose"])
    _check_marker_map(take, args, bank.feature_names, args.take)
    _default_note(args, "evaluate")
    ev = evaluate(take, bank, methods=args.methods, folds=args.folds, step=args.step,
                  grouping=args.grouping, key=jax.random.key(args.seed), **opts)
    print(f"{args.take}: {len(ev.frames)} frames (every {args.step}th), {len(ev.folds)} folds of "
          f"{sum(len(f) for f in ev.folds)} held-out markers, reference frame "
          f"{ev.reference_frame}; {ev.seconds['total']:.1f} s")
    print(ev.table())
    if args.per_marker:
        print(ev.table(per_marker=True))
    if args.json:
        ev.save_json(args.json)
        print(f"wrote {args.json}")
    if args.png:
        from .evaluate import _outline

        ev.plot(args.png, outline=_outline(bank))
        print(f"wrote {args.png}")
    return 0


def _cmd_bench(args) -> int:
    folder = Path(__file__).resolve().parents[1] / "benchmarks"
    if not (folder / "__main__.py").is_file():
        raise ValueError(f"the benchmarks are not in this install ({folder} is missing): they "
                         "ship with the source checkout; run facemocap bench from it")
    sys.path.insert(0, str(folder))
    import importlib.util

    spec = importlib.util.spec_from_file_location("_facemocap_benchmarks", folder / "__main__.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    argv = ["--quick"] if args.quick else []
    for opt in ("only", "devices", "json", "machine"):
        if getattr(args, opt):
            argv += [f"--{opt}", getattr(args, opt)]
    return mod.run(argv)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning on the command line: ``facemocap: warning: MESSAGE`` (one line)."""
    text = " ".join(str(message).split())
    print(f"facemocap: warning: {text}", file=sys.stderr if file is None else file, flush=True)


#: ``facemocap SUB`` -> the function that runs it (``live`` is ``_cli_live.main``).
_COMMANDS = {"demo": _cmd_demo, "info": _cmd_info, "normalize": _cmd_normalize,
             "calibrate": _cmd_calibrate, "reconstruct": _cmd_reconstruct,
             "evaluate": _cmd_evaluate, "convert": _cmd_convert, "view": _cmd_view,
             "bench": _cmd_bench}


def _message(err: Exception) -> str:
    """One line for a ValueError or OSError (no errno prefix; the file when the OS names it)."""
    if isinstance(err, OSError) and err.strerror:
        return err.strerror + (f": {err.filename!r}" if err.filename else "")
    return str(err).replace("\n", " ")


def main(argv=None) -> int:
    """Run ``facemocap`` on ARGV (default ``sys.argv[1:]``); returns the exit status."""
    from ._cli_parser import build_parser

    return run(build_parser().parse_args(argv))


def run(args) -> int:
    """Run a parsed ``facemocap`` command (``facemocap_jax_cli`` parses before importing the
    library); ValueError and OSError are one line on stderr, exit status 2."""
    import warnings

    func = _COMMANDS.get(args.command) or args.func  # live: its own module's main
    try:
        with warnings.catch_warnings():  # one line each, not the library's file and line
            warnings.showwarning = _show_warning
            return func(args)
    except (ValueError, OSError) as err:
        print(f"facemocap {args.command}: error: {_message(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"facemocap {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
