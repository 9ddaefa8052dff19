"""The ``facemocap`` command line.

::

    facemocap demo [--out DIR] [--frames N] [--solver ga|lsq] [--seed S]
    facemocap info FILE...
    facemocap normalize TAKE --rigid A B C [--nose N] [--reference auto|K] --out OUT
    facemocap convert IN OUT [--dense]
    facemocap reconstruct TAKE... --databank ict:PATH|synthetic -o anim.glb|FOLDER [...]
        [--scheduler local|ADDRESS]
    facemocap view anim.glb|anim.npz
    facemocap evaluate TAKE --databank ict:PATH[#shapes53] [--marker-map animface] [...]
    facemocap bench [--quick] [...]

Every command prints what it did; errors in the input are reported in one line (exit status 2),
never as a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main"]


def _rms(a, axis=None):
    a = np.asarray(a, dtype=np.float64)
    return float(np.sqrt(np.nanmean(a**2, axis=axis)))


def _cmd_demo(args) -> int:
    import jax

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
    for solver in (["ga", "lsq"] if args.solver == "both" else [args.solver]):
        rec = reconstruct(st.take, bank, solver=solver, key=jax.random.key(args.seed),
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
    print(f"head motion removed (jig rotation, nose-tip translation): rigid-marker residual "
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
        if suffix in (".c3d", ".trc", ".csv"):
            describe(p, load_markers(p))
        elif suffix == ".npz":
            try:
                anim = load_animation(p)
                print(f"{p}: animation, {anim.n_frames} frames x {anim.n_vertices} vertices, "
                      f"{anim.faces.shape[0]} faces, {anim.n_basis} basis shapes, "
                      f"{anim.rate:g} fps")
            except ValueError:
                describe(p, load_markers(p))
        else:
            m = load_mesh(p)
            v = np.asarray(m.vertices)
            ext = v.max(0) - v.min(0)
            print(f"{p}: mesh, {m.n_vertices} vertices, {m.n_faces} triangles, bounding box "
                  f"{ext[0]:.3g} x {ext[1]:.3g} x {ext[2]:.3g}")
    return 0


def _cmd_normalize(args) -> int:
    from .io import load_markers, save_markers
    from .markers import normalize_markers, select_reference_frame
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


def _file_out(path: str, name: str, kinds: str) -> None:
    if Path(path).is_dir():
        raise ValueError(f"{name} names the folder {path!r}; give a file name ({kinds})")


def _cmd_convert(args) -> int:
    from .io import load_animation, load_markers, save_animation, save_markers

    src, dst = Path(args.input), Path(args.output)
    anim = None
    if src.suffix.lower() in (".glb", ".gltf"):
        anim = load_animation(src)
    elif src.suffix.lower() == ".npz" and dst.suffix.lower() not in (".c3d", ".trc", ".csv"):
        anim = load_animation(src)  # an npz take converts to .c3d/.trc/.csv only
    if anim is None:
        if args.dense:
            raise ValueError("--dense is for animations written to .npz")
        _file_out(args.output, "the output", ".c3d, .trc or .csv")
        take = load_markers(src)
        save_markers(take, dst)
        print(f"wrote {args.output}: {take.n_frames} frames x {take.n_markers} markers")
        return 0
    files = save_animation(anim, dst, dense=args.dense)
    where = args.output if len(files) == 1 else f"{len(files)} files in {args.output}"
    print(f"wrote {where}: {anim.n_frames} frames x {anim.n_vertices} vertices")
    return 0


def _load_databank(spec: str):
    from . import mpeg4
    from .databank import databank_from_ict, databank_from_synthetic

    if spec == "synthetic":
        from . import datasets

        return databank_from_synthetic(datasets.synthetic_face(), feature_names=mpeg4.DEFAULT_MARKERS)
    if spec.startswith("ict:"):
        rest = spec[4:]
        path, _, bank = rest.partition("#")
        return databank_from_ict(path or None, bank=bank or "paper25")
    raise ValueError(f"--databank must be 'synthetic', 'ict:PATH[#paper25|#shapes53]', got {spec!r}")


def _outputs(takes: list[str], out: str, fmt: str) -> list[Path]:
    """One output path per take: OUT is a file for one take, else a folder."""
    o = Path(out)
    if len(takes) == 1 and o.suffix and not o.is_dir():
        return [o]
    if o.exists() and not o.is_dir():
        raise ValueError(f"--out must be a folder for {len(takes)} takes, got the file {out!r}")
    o.mkdir(parents=True, exist_ok=True)
    stems = [Path(t).stem for t in takes]
    dup = sorted({x for x in stems if stems.count(x) > 1})
    if dup:
        raise ValueError(f"takes share the file names {dup}; give them different names")
    return [o / f"{st}.{fmt}" for st in stems]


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
    import jax

    from .io import load_markers, load_mesh, save_animation
    from .pipeline import reconstruct
    from .report import save_report, save_report_png

    outs = _outputs(args.take, args.out, args.format)
    bank = _load_databank(args.databank)
    performer = load_mesh(args.performer) if args.performer else None
    ref = args.reference if args.reference == "auto" else _int_arg(args.reference, "--reference")
    if args.scheduler:  # one task per take on a Dask cluster (facemocap_jax.batch)
        from .batch import _summary_table, reconstruct_many

        if args.report_png:
            raise ValueError("--report-png is not available with --scheduler (use --report)")
        records = reconstruct_many(
            args.take, bank, out=outs, client=None if args.scheduler == "local" else
            args.scheduler, n_workers=args.workers, rename=args.rename,
            report=bool(args.report), progress=sys.stderr.isatty(), rigid=args.rigid,
            nose=args.nose, reference_frame=ref, translation=args.translation,
            solver=args.solver, constraint=args.constraint, key=jax.random.key(args.seed),
            generations=args.generations, performer_neutral=performer)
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
            take = load_markers(path)
            if args.rename == "animface":
                from .mpeg4 import animface_to_mpeg4

                take = animface_to_mpeg4(take)
            rec = reconstruct(take, bank, rigid=args.rigid, nose=args.nose, reference_frame=ref,
                              translation=args.translation, solver=args.solver,
                              constraint=args.constraint, key=jax.random.key(args.seed),
                              generations=args.generations, performer_neutral=performer)
            anim = rec.performer if performer is not None else rec.animation
            save_animation(anim, out)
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


def _side(arg: str, out: Path, n: int, suffix: str) -> Path:
    """A report path: ARG itself for one take, else next to each output."""
    return Path(arg) if n == 1 else out.with_name(out.stem + "_report" + suffix)


def _int_arg(value: str, name: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name} must be a frame index or 'auto', got {value!r}") from None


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
    from .features import ANIMFACE_SCALE_PAIRS, animface_ict_map
    from .io import load_markers

    take = load_markers(args.take)
    bank = _load_databank(args.databank)
    mm, pairs = None, None
    if args.marker_map == "animface":
        mm, pairs = animface_ict_map(), ANIMFACE_SCALE_PAIRS
    elif args.rename == "animface":
        from .mpeg4 import animface_to_mpeg4

        keep = [n for n in args.rigid if n in take.names]
        take = animface_to_mpeg4(take, keep=keep)
    ref = args.reference if args.reference == "auto" else _int_arg(args.reference, "--reference")
    ev = evaluate(take, bank, methods=args.methods, folds=args.folds, marker_map=mm,
                  rigid=args.rigid, nose=args.nose, reference_frame=ref,
                  translation=args.translation, step=args.step, grouping=args.grouping,
                  scale_pairs=pairs, key=jax.random.key(args.seed))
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
    d.add_argument("--solver", choices=("ga", "lsq", "both"), default="both")
    d.add_argument("--noise", type=float, default=0.02, help="marker noise, cm")
    d.add_argument("--missing", type=float, default=0.02, help="fraction of missing markers")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)

    i = sub.add_parser("info", help="describe mesh, marker and animation files")
    i.add_argument("files", nargs="+")
    i.set_defaults(func=_cmd_info)

    for name, helptext in (("normalize", "remove head motion from a take"),
                           ("reconstruct", "dense animation from a take")):
        s = sub.add_parser(name, help=helptext)
        if name == "normalize":
            s.add_argument("take", help=".c3d, .trc, .csv or AnimFace-style .npz")
        else:
            s.add_argument("take", nargs="+", help="takes: .c3d, .trc, .csv or AnimFace .npz")
        s.add_argument("--rigid", nargs="+", default=list(mpeg4.HEAD_MARKERS))
        s.add_argument("--nose", default=mpeg4.NOSE_TIP)
        s.add_argument("--reference", default="auto", help="reference frame index or 'auto' "
                       "(picked from the data)")
        s.add_argument("--translation", choices=("nose", "rigid"), default="rigid",
                       help="head translation from the rigid markers (default) or the paper's "
                       "nose-tip rule")
        s.add_argument("-o", "--out", required=True,
                       help="output file (one take) or folder (many takes)")
        if name == "normalize":
            s.add_argument("--motion", action="store_true",
                           help="write motion (frame - reference) instead of stabilized positions")
            s.set_defaults(func=_cmd_normalize)
        else:
            s.add_argument("--databank", default="synthetic",
                           help="'synthetic' or 'ict:PATH[#paper25|#shapes53]'")
            s.add_argument("--rename", choices=("none", "animface"), default="none",
                           help="map marker names to MPEG-4 (AnimFace takes)")
            s.add_argument("--solver", choices=("hybrid", "ga", "lsq"), default="hybrid",
                           help="hybrid (default, see docs/evaluation.md), ga (the paper) or lsq")
            s.add_argument("--constraint", choices=("convex", "box", "none", "nonneg"),
                           default=None, help="weight constraint (default per solver)")
            s.add_argument("--generations", type=int, default=70)
            s.add_argument("--seed", type=int, default=0)
            s.add_argument("--performer", help="performer's neutral mesh (databank topology)")
            s.add_argument("--format", default="glb", choices=("glb", "gltf", "npz", "csv", "c3d"),
                           help="output format when --out is a folder")
            s.add_argument("--report", help="write the take report (JSON) here (with "
                           "--scheduler: next to each output)")
            s.add_argument("--report-png", help="write a summary figure (PNG) here")
            s.add_argument("--scheduler", metavar="ADDRESS",
                           help="run one task per take on a Dask cluster: 'local' (worker "
                           "processes on this machine) or a scheduler address "
                           "(tcp://host:8786); needs facemocap_jax[cluster]")
            s.add_argument("--workers", type=int, default=None,
                           help="worker processes of --scheduler local (default: one per core)")
            s.set_defaults(func=_cmd_reconstruct)

    e = sub.add_parser("evaluate", help="leave-markers-out evaluation of the solvers on a take")
    e.add_argument("take", help=".c3d, .trc, .csv or AnimFace .npz")
    e.add_argument("--databank", default="synthetic",
                   help="'synthetic' or 'ict:PATH[#paper25|#shapes53]'")
    e.add_argument("--marker-map", choices=("none", "animface"), default="none",
                   help="feature points: the databank's own, or the shipped AnimFace -> ICT map "
                   "(all 41 AnimFace markers)")
    e.add_argument("--rename", choices=("none", "animface"), default="none",
                   help="map marker names to MPEG-4 (AnimFace takes, without --marker-map)")
    e.add_argument("--rigid", nargs="+", default=list(mpeg4.HEAD_MARKERS))
    e.add_argument("--nose", default=mpeg4.NOSE_TIP)
    e.add_argument("--reference", default="auto")
    e.add_argument("--translation", choices=("nose", "rigid"), default="rigid")
    e.add_argument("--folds", type=int, default=5)
    e.add_argument("--step", type=int, default=5, help="evaluate every STEP-th frame")
    e.add_argument("--grouping", choices=("height", "mirror"), default="height",
                   help="'mirror': hold out mirror pairs together")
    e.add_argument("--methods", nargs="+", default=None,
                   help="method names of fm.METHODS (default: fm.DEFAULT_METHODS)")
    e.add_argument("--seed", type=int, default=0, help="GA key")
    e.add_argument("--per-marker", action="store_true", help="also print the per-marker table")
    e.add_argument("--json", help="write the evaluation as JSON here")
    e.add_argument("--png", help="write the per-marker figure here")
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
