"""The ``facemocap`` command line.

::

    facemocap demo [--out DIR] [--frames N] [--solver hybrid|ga|lsq|both|all] [--seed S]
    facemocap info FILE...                      (takes, meshes, animations, calibrations)
    facemocap normalize TAKE --rigid A B C [--nose N] [--reference auto|K] --out OUT
    facemocap convert IN OUT [--dense]
    facemocap calibrate TAKE [--databank synthetic|ict:PATH[#paper25|#shapes53]]
        [--marker-map animface] [--rename animface] [--rigid A B C] [--nose N]
        [--solver hybrid|lsq|ga] [--constraint C] [--seed S] [--reference auto|K]
        [--scale-pairs animface|mpeg4] [--performer MESH] [--refine markers]
        [--corrective R] -o cal.npz
    facemocap reconstruct TAKE... --calibration cal.npz -o anim.glb|FOLDER [--shapes-only] [...]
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
never as a traceback.
"""

from __future__ import annotations

import argparse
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
    _solver_names,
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

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out must be a folder, got the file {str(out)!r}")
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
                    print(f"{p}: animation, {_animation_summary(anim)}, {anim.rate:g} fps, "
                          f"{anim.duration:.3g} s, units {anim.units}")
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
    from .io import load_markers, save_markers
    from .markers import normalize_markers
    from .neutral import select_reference_frame
    from .types import MarkerTake

    _file_out(args.out, "--out", ".c3d, .trc or .csv")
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
    from .io import load_animation, load_markers, save_animation, save_markers

    src, dst = Path(args.input), Path(args.output)
    _check_input(args.input)
    if not dst.is_dir():
        _check_parent(args.output, "the output")
    anim = None
    if src.suffix.lower() in (".glb", ".gltf"):
        anim = load_animation(src)
    elif src.suffix.lower() == ".npz":
        try:  # an animation npz (to .c3d: its virtual markers; to .csv: its curves)
            anim = load_animation(src)
        except ValueError:  # an npz take converts to .c3d/.trc/.csv only
            if dst.suffix.lower() not in _MARKER_SUFFIXES:
                raise
    if anim is None:
        if args.dense:
            raise ValueError("--dense is for animations written to .npz")
        _file_out(args.output, "the output", ".c3d, .trc or .csv")
        take = load_markers(src)
        save_markers(take, dst)
        print(f"wrote {args.output}: {take.n_frames} frames x {take.n_markers} markers")
        return 0
    if not dst.is_dir() and dst.suffix.lower() not in _ANIMATION_SUFFIXES:
        raise ValueError(f"the output must end in one of {', '.join(_ANIMATION_SUFFIXES)} or "
                         f"name an existing folder (OBJ frames), got {args.output!r}")
    files = save_animation(anim, dst, dense=args.dense)
    where = args.output if len(files) == 1 else f"{len(files)} files in {args.output}"
    print(f"wrote {where}: {_written(anim, dst, dense=args.dense)}")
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


def _cmd_calibrate(args) -> int:
    from .calibration import calibrate, save_calibration

    _file_out(args.out, "--out", ".npz")
    if Path(args.out).suffix.lower() != ".npz":
        raise ValueError(f"--out must be an .npz file (the calibration), got {args.out!r}")
    bank = _load_databank(args.databank or DEFAULT_DATABANK)
    opts = _take_options(args)
    take = _load_take(args.take, args, opts["rigid"], opts["nose"])
    t0 = time.perf_counter()
    cal = calibrate(take, bank, refine=args.refine, corrective=args.corrective, **opts)
    save_calibration(cal, args.out)
    print(f"{args.take}: {take.n_frames} frames x {take.n_markers} markers calibrated in "
          f"{time.perf_counter() - t0:.1f} s")
    print(cal.describe())
    print(f"wrote {args.out}")
    return 0


def _outputs(takes: list[str], out: str, fmt: str) -> list[Path]:
    """One output path per take: OUT is a file for one take, else a folder (created by the
    caller once everything is checked). Every path is checked here, before any work."""
    o = Path(out)
    named = _NAMED_FORMATS.get(fmt)
    if len(takes) == 1 and o.suffix and not o.is_dir():
        if named is not None and o.suffix.lower() not in named:
            raise ValueError(f"--format {fmt} writes {' or '.join(named)} files: --out must "
                             f"end in {' or '.join(named)} (or name a folder), got {out!r}")
        if o.suffix.lower() not in _ANIMATION_SUFFIXES:
            raise ValueError(f"--out must end in one of {', '.join(_ANIMATION_SUFFIXES)} (or "
                             f"name a folder), got {out!r}")
        _check_parent(o, "--out")
        return [o]
    if o.exists() and not o.is_dir():
        raise ValueError(f"--out must be a folder for {len(takes)} takes, got the file {out!r}")
    _check_folder(o, "--out")
    stems = [Path(t).stem for t in takes]
    dup = sorted({x for x in stems if stems.count(x) > 1})
    if dup:
        raise ValueError(f"takes share the file names {dup}; give them different names")
    ext = named[0] if named is not None else "." + fmt
    return [o / f"{st}{ext}" for st in stems]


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
    named = args.format if args.format in _NAMED_FORMATS else None
    # every check before any work: the takes, each output path, the optional dependencies
    for path in args.take:
        _check_input(path)
    outs = _outputs(args.take, args.out, args.format)
    if args.scheduler:
        for flag, name in ((args.report_png, "--report-png"), (args.shapes_only,
                                                                "--shapes-only"),
                           (named not in (None, "livelink"), f"--format {named}")):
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
    if len(outs) > 1 or outs[0] != Path(args.out):
        Path(args.out).mkdir(parents=True, exist_ok=True)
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
        source = _load_databank(args.databank or DEFAULT_DATABANK)
        rigid, nose = opts["rigid"], opts["nose"]
    if named == "livelink":  # the bank's shapes must map onto ARKit: before any solve
        _check_arkit(source, args, DEFAULT_DATABANK)
    if args.scheduler:  # one task per take on a Dask cluster (facemocap_jax.batch)
        from .batch import _summary_table, reconstruct_many

        records = reconstruct_many(
            args.take, source, out=outs, client=None if args.scheduler == "local" else
            args.scheduler, n_workers=args.workers, rename=args.rename,
            report=bool(args.report), progress=sys.stderr.isatty(),
            fmt="livelink" if named == "livelink" else "glb",
            log=lambda line: print(f"facemocap reconstruct: {line}", file=sys.stderr,
                                   flush=True), **opts)
        for r in records:
            if r["status"] != "ok":
                print(f"facemocap reconstruct: {r['path']}: error: {r['error']}", file=sys.stderr)
        print(_summary_table(records))
        return 1 if any(r["status"] != "ok" for r in records) else 0
    rows, failed = [], 0
    bar = _progress(len(args.take), "takes")
    for path, out in zip(args.take, outs):
        t0 = time.perf_counter()
        try:
            take = _load_take(path, args, rigid, nose)
            # within a take: tqdm bars over the frames of each stage on a terminal
            rec = reconstruct(take, source, progress=sys.stderr.isatty(), **opts)
            print(_solve_summary(path, rec, args))
            anim = rec.performer if rec.performer is not None else rec.animation
            if args.shapes_only:
                anim = anim.shapes_only()
            save_animation(anim, out, format=named)
            report = rec.report()
            if args.report:
                save_report(report, _side(args.report, out, len(args.take), ".json"))
            if args.report_png:
                save_report_png(rec, _side(args.report_png, out, len(args.take), ".png"),
                                report=report)
            rows.append((path, "ok", take.n_frames, float(np.asarray(rec.valid).mean()),
                         report["residual_mm"]["rms"], time.perf_counter() - t0, str(out)))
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
    bank = _load_databank(args.databank or DEFAULT_DATABANK)
    opts = _take_options(args, calibrate=False)
    take = _load_take(args.take, args, opts["rigid"], opts["nose"])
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


def _parser() -> argparse.ArgumentParser:
    from . import mpeg4

    p = argparse.ArgumentParser(prog="facemocap", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the whole method on the embedded synthetic face and take")
    d.add_argument("--out", default="facemocap_demo_out", help="output folder")
    d.add_argument("--frames", type=int, default=120)
    d.add_argument("--solver", choices=(*_solver_names(), "both", "all"), default="both",
                   help="fm.Hybrid(), fm.GA(key=...) (the paper), fm.LSQ(); both: ga and lsq "
                   "(default); all three")
    d.add_argument("--noise", type=float, default=0.02, help="marker noise, cm")
    d.add_argument("--missing", type=float, default=0.02, help="fraction of missing markers")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)

    i = sub.add_parser("info", help="describe mesh, marker, animation and calibration files")
    i.add_argument("files", nargs="+")
    i.set_defaults(func=_cmd_info)

    n = sub.add_parser("normalize", help="remove head motion from a take")
    n.add_argument("take", help=".c3d, .trc, .csv or AnimFace-style .npz")
    n.add_argument("--rigid", nargs="+", default=list(mpeg4.HEAD_MARKERS))
    n.add_argument("--nose", default=mpeg4.NOSE_TIP)
    n.add_argument("--reference", default="auto", help="reference frame index or 'auto' "
                   "(picked from the data)")
    n.add_argument("--translation", choices=("nose", "rigid"), default="rigid",
                   help="head translation from the rigid markers (default) or the paper's "
                   "nose-tip rule")
    n.add_argument("-o", "--out", required=True, help="output file (.c3d, .trc or .csv)")
    n.add_argument("--motion", action="store_true",
                   help="write motion (frame - reference) instead of stabilized positions")
    n.set_defaults(func=_cmd_normalize)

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
    k.set_defaults(func=_cmd_calibrate)

    r = sub.add_parser("reconstruct", help="dense animation from takes")
    r.add_argument("take", nargs="+", help="takes: .c3d, .trc, .csv or AnimFace .npz")
    r.add_argument("--calibration", help="a calibration file (facemocap calibrate): every take "
                   "is solved with it; the calibrate options are then left out")
    _add_take_options(r)
    r.add_argument("-o", "--out", required=True,
                   help="output file (one take) or folder (many takes)")
    r.add_argument("--shapes-only", action="store_true",
                   help="write the databank shapes alone (their weights, without the solver's "
                   "corrective layer): a pure rig animation")
    r.add_argument("--format", default="glb", choices=_ANIMATION_FORMATS,
                   help="output format when --out is a folder; livelink: a Live Link Face "
                   "CSV of the ARKit curves (also for --out x.csv; the bank's shapes must map "
                   "onto ARKit, e.g. ict:PATH#shapes53)")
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
    r.set_defaults(func=_cmd_reconstruct)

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
    e.set_defaults(func=_cmd_evaluate)

    c = sub.add_parser("convert", help="convert a marker take between .c3d, .trc and .csv, or "
                       "an animation (.glb, .gltf, .npz) to .glb, .gltf, .npz, .csv, .c3d or a "
                       "folder of OBJ frames")
    c.add_argument("input")
    c.add_argument("output")
    c.add_argument("--dense", action="store_true",
                   help="animation to .npz: dense vertices per frame instead of the linear form")
    c.set_defaults(func=_cmd_convert)

    v = sub.add_parser("view", help="open an animation (.glb or .npz) in a browser viewer")
    v.add_argument("file")
    v.add_argument("--out", help="HTML page to write (default next to the file)")
    v.add_argument("--no-browser", action="store_true", help="only write the page")
    v.add_argument("--report", help="a take report (JSON) to show in the page")
    v.set_defaults(func=_cmd_view)

    b = sub.add_parser("bench", help="run the benchmarks: one table and a JSON file (python -m "
                       "benchmarks in a source checkout)")
    b.add_argument("--quick", action="store_true", help="smoke run, small sizes (< 1 minute)")
    b.add_argument("--only", help="comma-separated stages (markers,rbf,subdivision,projection,"
                   "blending,retarget,pipeline,memory)")
    b.add_argument("--devices", help="also run the reconstruct rows on N host devices, e.g. 1,2,4")
    b.add_argument("--json", help="JSON file to write (default benchmarks/results/"
                   "<machine>-<date>.json)")
    b.add_argument("--machine", help="machine name in the JSON file name")
    b.set_defaults(func=_cmd_bench)

    from ._cli_live import add_parser as add_live  # facemocap live (its own module)

    add_live(sub)
    return p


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


def _message(err: Exception) -> str:
    """One line for a ValueError or OSError (no errno prefix; the file when the OS names it)."""
    if isinstance(err, OSError) and err.strerror:
        return err.strerror + (f": {err.filename!r}" if err.filename else "")
    return str(err).replace("\n", " ")


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as err:
        print(f"facemocap {args.command}: error: {_message(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"facemocap {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
