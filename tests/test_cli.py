"""The facemocap command line: demo on the embedded default, info/convert/normalize/reconstruct,
calibrate -> info -> reconstruct --calibration on a real AnimFace take written as C3D."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import datasets, mpeg4
from facemocap_jax.cli import main


@pytest.fixture(scope="module")
def take_csv(tmp_path_factory):
    st = datasets.synthetic_take(n_frames=30, seed=1, weights="convex", noise=0.005)
    path = tmp_path_factory.mktemp("cli") / "take.csv"
    fm.save_marker_csv(st.take, path)
    return path, st


def test_demo_writes_animations_and_reports_errors(tmp_path, capsys):
    rc = main(["demo", "--out", str(tmp_path), "--frames", "24", "--solver", "both"])
    out = capsys.readouterr().out
    assert rc == 0
    for solver in ("ga", "lsq"):
        db = fm.load_animation(tmp_path / f"demo_{solver}_databank.npz")
        perf = fm.load_animation(tmp_path / f"demo_{solver}_performer.glb")
        assert db.n_frames == perf.n_frames == 24
        assert np.isfinite(db.frames()).all()
        rep = json.loads((tmp_path / f"demo_{solver}_report.json").read_text())
        # 0.2 mm noise; the paper's GA (70 evaluations) stays further off than least squares
        assert rep["n_frames"] == 24 and rep["residual_mm"]["rms"] < (1.0 if solver == "lsq"
                                                                     else 3.0)
    assert "facemocap view" in out
    lsq_row = next(line for line in out.splitlines() if line.startswith("lsq"))
    marker_mm, dense_mm = (float(x) for x in lsq_row.split()[1:3])
    assert dense_mm < 1.0 and marker_mm < 1.0  # 0.2 mm noise, known ground truth


def test_info_convert_normalize(tmp_path, take_csv, capsys):
    path, st = take_csv
    c3d = tmp_path / "take.c3d"
    assert main(["convert", str(path), str(c3d)]) == 0
    back = fm.load_c3d(c3d)
    np.testing.assert_allclose(np.asarray(back.positions), np.asarray(st.take.positions),
                               atol=1e-4, equal_nan=True)
    assert main(["info", str(c3d)]) == 0
    assert "30 frames x 35 markers" in capsys.readouterr().out
    out = tmp_path / "motion.trc"
    assert main(["normalize", str(c3d), "--out", str(out), "--motion"]) == 0
    motion = fm.load_trc(out)
    # the command's defaults are the ones real takes need: rigid translation, reference "auto"
    norm = fm.normalize_markers(back, translation="rigid",
                                reference_frame=fm.select_reference_frame(back))
    np.testing.assert_allclose(np.asarray(motion.positions), np.asarray(norm.motion), atol=1e-4,
                               equal_nan=True)


def test_reconstruct_command(tmp_path, take_csv, capsys):
    """--solver builds the solver object, --nose picks the paper's nose-tip rule: the file
    equals fm.reconstruct with the same options."""
    path, st = take_csv
    out = tmp_path / "anim.npz"
    assert main(["reconstruct", str(path), "--out", str(out), "--solver", "lsq", "--nose",
                 mpeg4.NOSE_TIP, "--reference", str(st.reference_frame)]) == 0
    anim = fm.load_animation(out)
    err = np.linalg.norm(anim.frames() - np.asarray(st.dense), axis=-1)
    assert np.sqrt(np.mean(err**2)) < 0.05  # cm
    out_text = capsys.readouterr().out
    assert "1 of 1 takes reconstructed" in out_text
    # the summary names the solver, the bank, the scale and the reference frame
    summary = next(line for line in out_text.splitlines() if line.startswith(f"{path}: solver"))
    assert "solver LSQ(" in summary and "databank synthetic" in summary
    assert "scale S = " in summary and summary.endswith(f"reference frame {st.reference_frame}")
    bank = fm.databank_from_synthetic(datasets.synthetic_face(),
                                      feature_names=mpeg4.DEFAULT_MARKERS)
    rec = fm.reconstruct(fm.load_marker_csv(path), bank, solver=fm.LSQ(), nose=mpeg4.NOSE_TIP,
                         reference_frame=st.reference_frame)
    np.testing.assert_allclose(np.asarray(anim.coefficients),
                               np.asarray(rec.animation.coefficients), atol=1e-5)
    # a solver setting it cannot take: one line, exit 2, before any work
    assert main(["reconstruct", str(path), "-o", str(out), "--solver", "hybrid", "--constraint",
                 "convex"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "constraint" in err


def test_convert_and_info_say_what_the_files_hold(tmp_path, take_csv, capsys):
    """convert's status line in the output's own terms (virtual markers for a .c3d, curves for
    a .csv, morph targets for a .glb); info on a .glb: frames, morph targets, rate, units."""
    path, st = take_csv
    anim_npz = tmp_path / "anim.npz"
    assert main(["reconstruct", str(path), "-o", str(anim_npz), "--solver", "lsq",
                 "--reference", str(st.reference_frame)]) == 0
    anim = fm.load_animation(anim_npz)
    capsys.readouterr()
    n_markers = np.asarray(anim.solved_markers).shape[1]
    want = {"a.c3d": f"{anim.n_frames} frames x {n_markers} virtual markers",
            "a.csv": f"{anim.n_frames} frames x {anim.n_basis} coefficient curves",
            "a.glb": f"{anim.n_frames} frames x {anim.n_vertices} vertices, {anim.n_basis} "
                     "morph targets"}
    for name, text in want.items():
        assert main(["convert", str(anim_npz), str(tmp_path / name)]) == 0
        line = capsys.readouterr().out.strip()
        assert line.startswith(f"wrote {tmp_path / name}: {text}"), line
    assert f"{anim.n_vertices} vertices" not in want["a.c3d"]
    assert fm.load_c3d(tmp_path / "a.c3d").n_markers == n_markers
    assert main(["info", str(tmp_path / "a.glb")]) == 0
    line = capsys.readouterr().out.strip()
    glb = fm.load_animation(tmp_path / "a.glb")
    assert line.startswith(f"{tmp_path / 'a.glb'}: animation, {glb.n_frames} frames x "
                           f"{glb.n_vertices} vertices, {glb.n_basis} morph targets"), line
    assert f"{glb.rate:g} fps" in line and f"units {glb.units}" in line
    # an unknown output suffix is refused before the animation is read
    assert main(["convert", str(anim_npz), str(tmp_path / "a.xyz")]) == 2
    assert "the output must end in one of" in capsys.readouterr().err


def test_outputs_and_optional_dependencies_are_checked_before_any_work(tmp_path, take_csv,
                                                                       monkeypatch, capsys):
    """Every output path (suffix, folder), every take and the optional dependencies of
    --report-png / --scheduler / evaluate --png: one line, exit 2, before the databank or the
    calibration is even loaded, and nothing written."""
    import facemocap_jax.cli as cli

    def no_work(*a, **k):
        raise AssertionError("the command started working before checking its arguments")

    monkeypatch.setattr(cli, "_load_databank", no_work)
    monkeypatch.setattr(cli, "_load_take", no_work)
    take = str(take_csv[0])
    missing = tmp_path / "missing"
    cases = [
        (["reconstruct", take, "-o", str(tmp_path / "out.xyz")], "--out must end in one of .glb"),
        (["reconstruct", take, "-o", str(missing / "o.glb")], "the folder of"),
        (["reconstruct", take, "-o", str(tmp_path / "o.glb"), "--report",
          str(missing / "r.json")], "--report: the folder of"),
        (["reconstruct", take, "-o", str(tmp_path / "o.glb"), "--report-png",
          str(missing / "r.png")], "--report-png: the folder of"),
        (["reconstruct", take, "-o", str(tmp_path / "o.glb"), "--report-png",
          str(tmp_path / "r.txt")], "--report-png must be a .png file"),
        (["reconstruct", str(tmp_path / "missing.c3d"), "-o", str(tmp_path / "o.glb")],
         f"No such file or directory: {str(tmp_path / 'missing.c3d')!r}"),
        (["reconstruct", take, str(tmp_path / "gone.csv"), "-o", str(tmp_path / "many")],
         "No such file or directory"),
        (["reconstruct", take, "-o", str(tmp_path / "o.glb"), "--calibration",
          str(tmp_path / "nope.npz")], "No such file or directory"),
        (["evaluate", take, "--json", str(missing / "ev.json")], "--json: the folder of"),
    ]
    for argv, want in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and want in err, (argv, err)
    # the optional dependencies, as after a plain `pip install .`
    import shutil

    (tmp_path / "in").mkdir()
    other = str(shutil.copy(take, tmp_path / "in" / "other.csv"))
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "distributed", None)
    cases = [
        (["reconstruct", take, "-o", str(tmp_path / "o.glb"), "--report-png",
          str(tmp_path / "r.png")], "--report-png needs matplotlib", "facemocap_jax[docs]"),
        (["reconstruct", take, other, "-o", str(tmp_path / "many"), "--report-png", "x.png"],
         "--report-png needs matplotlib", "pip install \"matplotlib\""),
        (["reconstruct", take, "-o", str(tmp_path / "folder"), "--scheduler", "local"],
         "--scheduler needs distributed", "facemocap_jax[cluster]"),
        (["evaluate", take, "--png", str(tmp_path / "ev.png")], "--png needs matplotlib",
         "facemocap_jax[docs]"),
    ]
    for argv, want, extra in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and want in err and extra in err, (argv, err)
    assert [p.name for p in tmp_path.iterdir()] == ["in"]  # not even the output folders
    # the extras are named in --help too
    r = subprocess.run([sys.executable, "-m", "facemocap_jax.cli", "reconstruct", "--help"],
                       capture_output=True, text=True, timeout=120)
    helptext = " ".join(r.stdout.split())
    assert "facemocap_jax[docs]" in helptext and "facemocap_jax[cluster]" in helptext


def test_solver_options_build_the_solver_objects():
    import jax

    from facemocap_jax.cli import _solver

    assert _solver("hybrid") == fm.Hybrid()
    assert _solver("lsq", constraint="box") == fm.LSQ(constraint="box")
    ga = _solver("ga", seed=3, generations=12, constraint="box")
    assert isinstance(ga, fm.GA) and ga.generations == 12 and ga.constraint == "box"
    np.testing.assert_array_equal(jax.random.key_data(ga.key),
                                  jax.random.key_data(jax.random.key(3)))
    with pytest.raises(ValueError, match="--generations is not a setting of --solver lsq"):
        _solver("lsq", generations=5)
    # the choices come from the registry: a registered solver is on the command line too
    fm.SOLVERS["nnls_test"] = fm.LSQ
    try:
        assert _solver("nnls_test", constraint="nonneg") == fm.LSQ(constraint="nonneg")
    finally:
        del fm.SOLVERS["nnls_test"]


def test_rename_animface_keeps_the_rigid_markers():
    """--rename animface keeps --rigid (and --nose) markers without an MPEG-4 name under their
    own names (they used to be dropped, so --rigid ForeHead_L ForeHead_R NoseTop failed)."""
    from facemocap_jax.cli import _rename

    names = ("ForeHead_L", "ForeHead_R", "NoseTop", "NoseHead", "Chin", "Mouth_Lend")
    take = fm.MarkerTake(np.zeros((2, len(names), 3), np.float32), names, 60.0)
    out = _rename(take, "animface", mpeg4.ANIMFACE_RIGID)
    assert set(mpeg4.ANIMFACE_RIGID) <= set(out.names)
    assert mpeg4.ANIMFACE_TO_MPEG4["NoseHead"] in out.names and "NoseHead" not in out.names
    assert _rename(take, "none", mpeg4.ANIMFACE_RIGID) is take


def test_bad_input_is_one_line_exit_2(tmp_path, capsys):
    rc = main(["info", str(tmp_path / "nope.c3d")])
    err = capsys.readouterr().err
    assert rc == 2 and "error" in err and "Traceback" not in err
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"\x00" * 100)
    assert main(["info", str(bad)]) == 2


def test_calibration_bad_input_is_one_line_exit_2(tmp_path, take_csv, capsys):
    """--calibration with a file that is not a calibration, calibrate options next to
    --calibration, calibrate -o not .npz: one line each, exit 2, nothing written."""
    take = str(take_csv[0])
    anim = tmp_path / "anim.npz"
    fm.save_animation(fm.Animation(np.zeros((4, 3), np.float32), np.array([[0, 1, 2], [0, 2, 3]]),
                                   np.zeros((1, 4, 3), np.float32),
                                   np.zeros((2, 1), np.float32), 30.0), anim)
    out = tmp_path / "o.glb"
    cases = [
        (["reconstruct", take, "-o", str(out), "--calibration", str(anim)],
         f"facemocap reconstruct: error: --calibration {str(anim)!r} is not a calibration file"),
        (["reconstruct", take, "-o", str(out), "--calibration", take],
         f"facemocap reconstruct: error: --calibration {take!r} is not a calibration file"),
        (["reconstruct", take, "-o", str(out), "--calibration", str(tmp_path / "nope.npz")],
         "facemocap reconstruct: error: "),
        (["reconstruct", take, "-o", str(out), "--calibration", str(anim), "--rigid", "a", "b",
          "c", "--solver", "ga"], "facemocap reconstruct: error: --rigid, --solver: fixed by "
         "--calibration (give them to facemocap calibrate)"),
        (["calibrate", take, "-o", str(tmp_path / "cal.glb")],
         "facemocap calibrate: error: --out must be an .npz file"),
    ]
    for argv, want in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and err.startswith(want), (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim.npz"]


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "facemocap_jax.cli", "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "demo" in r.stdout


# ----------------------------------------------------------------------------------------------
# the real command in subprocesses: one line and exit 2 for bad input, 130 on Ctrl-C


#: First in every child: SIGINT raises KeyboardInterrupt again, as in a shell, even when this
#: suite runs in a job that ignores SIGINT (SIG_IGN is inherited across exec, and Python then
#: leaves it ignored). No preexec_fn: that would fork this multithreaded (JAX) process.
_DEFAULT_SIGINT = "import signal\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"


def _cli(args, cwd, *, hook: str | None = None):
    """The CLI's main on ARGS in a fresh ``python`` in ``cwd``, importing this checkout's
    package, SIGINT reset to KeyboardInterrupt (with ``hook``: that code runs before main)."""
    env = _child_env()
    code = (_DEFAULT_SIGINT + (hook or "") +
            "\nimport sys\nfrom facemocap_jax.cli import main\nsys.exit(main())")
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _child_env() -> dict:
    import os
    from pathlib import Path

    root = str(Path(fm.__file__).resolve().parent.parent)
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
        [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))


#: A child that runs the CLI's main on each argument list in turn: [(exit status, stderr)].
_CASES_RUNNER = """
import contextlib, io, json, sys
from facemocap_jax.cli import main

def run(cases):
    out = []
    for args in cases:
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            try:
                code = main(args)
            except SystemExit as e:
                code = e.code
        out.append((code, err.getvalue()))
    return out
"""


def _refusing_folder(tmp_path):
    """A folder this process cannot create files in (chmod 555; as root, /sys), or None."""
    import os
    import tempfile

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    for d in (ro, "/sys"):
        try:
            fd, name = tempfile.mkstemp(dir=d)
        except OSError:
            return str(d)
        os.close(fd)
        os.unlink(name)
    return None


def test_bad_input_in_subprocesses_is_one_line_exit_2(tmp_path, take_csv):
    """Every case the issue lists, as a user runs them (all at once: each is mostly start-up)."""
    take = str(take_csv[0])
    folder = tmp_path / "folder"
    folder.mkdir()
    npz = tmp_path / "empty_rate.npz"
    np.savez(npz, markers=np.zeros((2, 1, 3)), marker_names=np.array(["a"]),
             frame_rate=np.array([]))
    cases = {
        "a folder as input (info)": (["info", str(folder)], "is a folder"),
        "a folder as input (normalize)": (["normalize", str(folder), "--out", "o.trc"],
                                          "is a directory"),
        "--out naming a folder (normalize)": (["normalize", take, "--out", str(folder)],
                                              "names the folder"),
        "output naming a folder (convert)": (["convert", take, str(folder)], "names the folder"),
        "--out a file for two takes": (["reconstruct", take, take, "--out", take],
                                       "must be a folder for 2 takes"),
        "demo --out naming a file": (["demo", "--out", take, "--frames", "4"],
                                     "--out must be a folder"),
        "npz with an empty frame_rate": (["info", str(npz)], "frame_rate must hold a number"),
        "--reference abc (normalize)": (["normalize", take, "--out", "o.trc", "--reference",
                                         "abc"], "--reference must be a frame index or 'auto'"),
        "--reference abc (reconstruct)": (["reconstruct", take, "--out", "o.glb",
                                           "--reference", "abc"], "--reference must be a frame"),
        "a missing take (reconstruct)": (["reconstruct", "missing.c3d", "-o", "o.glb"],
                                         "No such file or directory: 'missing.c3d'"),
        "an unknown output suffix": (["reconstruct", take, "-o", "out.xyz"],
                                     "--out must end in one of"),
        "--report into a missing folder": (["reconstruct", take, "-o", "o.glb", "--report",
                                            "nope/r.json"], "--report: the folder of"),
    }
    ro = _refusing_folder(tmp_path)
    if ro is not None:
        cases["a read-only output folder"] = (["convert", take, f"{ro}/x.c3d"],
                                              f"cannot write '{ro}/x.c3d'")
    # One fresh process runs every case through the real main, one after the other (a process
    # each would pay the import 13 times): its exit status and stderr per case.
    runner = (_CASES_RUNNER + f"\nprint(json.dumps(run({json.dumps([a for a, _ in cases.values()])})))")
    proc = subprocess.run([sys.executable, "-c", runner], cwd=tmp_path, env=_child_env(),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    for (name, (_, expected)), (code, err) in zip(cases.items(), results, strict=True):
        lines = err.strip().splitlines()
        assert code == 2, (name, code, err)
        assert len(lines) == 1 and lines[0].startswith("facemocap ") and "error: " in lines[0], \
            (name, err)
        assert expected in lines[0], (name, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty_rate.npz", "folder", "ro"]
    assert list(folder.iterdir()) == []


#: Run before the CLI in the child: the dense npz write announces itself on stdout once its
#: temporary file exists, then waits (interruptibly) for the test's SIGINT, so that the signal
#: lands in the middle of the write however loaded the machine is.
_SLOW_DENSE_WRITE = """
import sys, time
from facemocap_jax.io import _animation

_write = _animation._npz_dense

def _slow(*args, **kwargs):
    print("writing", flush=True)
    time.sleep(120)
    return _write(*args, **kwargs)

_animation._npz_dense = _slow
"""


@pytest.mark.parametrize("parent_ignores_sigint", [False, True])
def test_sigint_during_a_long_write_exits_130_and_keeps_the_old_file(tmp_path,
                                                                     parent_ignores_sigint):
    """Ctrl-C while `facemocap convert` streams a dense npz: exit 130, one line, the previous
    file byte for byte, no temporary file; also when the suite itself was started with SIGINT
    ignored (a background job), which children inherit."""
    import os
    import signal

    rng = np.random.default_rng(0)
    v = rng.normal(size=(500, 3)).astype(np.float32)
    f = np.stack([np.arange(498), np.arange(1, 499), np.arange(2, 500)], 1)
    anim = fm.Animation(v, f, rng.normal(size=(4, 500, 3)).astype(np.float32),
                        rng.normal(size=(200, 4)).astype(np.float32), 30.0)
    fm.save_animation(anim, tmp_path / "linear.npz")
    old = b"the previous file"
    (tmp_path / "dense.npz").write_bytes(old)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if parent_ignores_sigint else None
    try:
        proc = _cli(["convert", "linear.npz", "dense.npz", "--dense"], tmp_path,
                    hook=_SLOW_DENSE_WRITE)
    finally:
        if parent_ignores_sigint:
            signal.signal(signal.SIGINT, previous)
    try:
        assert proc.stdout.readline() == "writing\n", proc.communicate()
        assert any(p.name.startswith(".dense.npz.") for p in tmp_path.iterdir())
        os.kill(proc.pid, signal.SIGINT)  # the temp file exists: the write is under way
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, (out, err)
    assert err == "facemocap convert: interrupted\n" and "wrote" not in out
    assert (tmp_path / "dense.npz").read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dense.npz", "linear.npz"]


# ----------------------------------------------------------------------------------------------
# a real AnimFace take (the first 200 frames of Jaw) written as C3D, on the ICT 53-shape bank:
# through the command line only, the same numbers as the API


AF_RIGID = list(mpeg4.ANIMFACE_RIGID)  # ForeHead_L ForeHead_R NoseTop


@pytest.fixture(scope="module")
def animface_c3d(data_dir, tmp_path_factory):
    """(c3d path, ict spec, bank, the API's reconstruction of the C3D)."""
    take = fm.datasets.load_animface(data_dir, take="Jaw")
    short = fm.MarkerTake(np.asarray(take.positions)[:200], take.names, take.rate)
    c3d = tmp_path_factory.mktemp("animface") / "jaw.c3d"
    fm.save_c3d(short, c3d)
    ict = data_dir / "ict" / "ict_facekit_face.npz"
    bank = fm.databank_from_ict(ict, bank="shapes53")
    rec = fm.reconstruct(fm.load_c3d(c3d), bank, marker_map=fm.animface_ict_map(),
                         rigid=AF_RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    return c3d, f"ict:{ict}#shapes53", bank, rec


@pytest.mark.real_data
def test_animface_c3d_through_the_cli_equals_the_api(animface_c3d, tmp_path, capsys):
    c3d, spec, bank, rec = animface_c3d
    out = tmp_path / "anim.npz"
    assert main(["reconstruct", str(c3d), "--databank", spec, "--marker-map", "animface",
                 "--rigid", *AF_RIGID, "--scale-pairs", "animface", "-o", str(out)]) == 0
    assert "1 of 1 takes reconstructed" in capsys.readouterr().out
    anim = fm.load_animation(out)
    assert anim.basis_names == rec.animation.basis_names
    assert anim.n_frames == 200 and np.asarray(anim.valid).all()
    np.testing.assert_allclose(np.asarray(anim.coefficients),
                               np.asarray(rec.animation.coefficients), atol=1e-5)
    # --marker-map animface alone defaults --rigid and --scale-pairs to AnimFace's
    out2 = tmp_path / "anim2.npz"
    assert main(["reconstruct", str(c3d), "--databank", spec, "--marker-map", "animface",
                 "-o", str(out2)]) == 0
    np.testing.assert_array_equal(np.asarray(fm.load_animation(out2).coefficients),
                                  np.asarray(anim.coefficients))


@pytest.mark.real_data
def test_calibrate_info_reconstruct_with_the_calibration(animface_c3d, tmp_path, capsys):
    c3d, spec, bank, rec = animface_c3d
    cal = tmp_path / "cal.npz"
    assert main(["calibrate", str(c3d), "--databank", spec, "--marker-map", "animface",
                 "--rigid", *AF_RIGID, "-o", str(cal)]) == 0
    out = capsys.readouterr().out
    assert "markers (41, in order): ForeHead_M, ForeHead_L" in out and f"wrote {cal}" in out
    assert "solver: Hybrid(" in out and "53 shapes" in out
    assert main(["info", str(cal)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{cal}: calibration (format facemocap_jax.calibration v2)")
    assert "rigid: ForeHead_L, ForeHead_R, NoseTop; translation: rigid markers" in out
    # the file the command wrote is the API's calibration
    api = rec.calibration
    loaded = fm.load_calibration(cal)
    assert loaded.alignment.markers == api.alignment.markers
    np.testing.assert_allclose(loaded.alignment.scale, api.alignment.scale, rtol=1e-6)

    full, shapes = tmp_path / "full.npz", tmp_path / "shapes.npz"
    assert main(["reconstruct", str(c3d), "--calibration", str(cal), "-o", str(full)]) == 0
    assert main(["reconstruct", str(c3d), "--calibration", str(cal), "--shapes-only",
                 "-o", str(shapes)]) == 0
    anim = fm.load_animation(full)
    assert anim.basis_names == rec.animation.basis_names
    np.testing.assert_allclose(np.asarray(anim.coefficients),
                               np.asarray(rec.animation.coefficients), atol=1e-5)
    only = fm.load_animation(shapes)
    assert only.n_basis == 53 == len(bank.example_names)
    assert list(only.basis_names) == list(bank.example_names)
    assert not any(n.startswith("corrective:") for n in only.basis_names)
    np.testing.assert_allclose(np.asarray(only.coefficients),
                               np.asarray(rec.animation.coefficients)[:, :53], atol=1e-5)
    capsys.readouterr()
    # options that belong to the calibration: one line, exit 2, nothing written
    bad = tmp_path / "bad.npz"
    assert main(["reconstruct", str(c3d), "--calibration", str(cal), "--nose", "NoseHead",
                 "--marker-map", "animface", "-o", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == ("facemocap reconstruct: error: --marker-map, --nose: fixed by "
                           "--calibration (give them to facemocap calibrate)")
    assert not bad.exists()
