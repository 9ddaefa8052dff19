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


@pytest.mark.slow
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


@pytest.mark.slow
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
    assert f"{glb.rate:g} fps" in line
    # the file's own unit (glTF's metre), and the unit it reads back in (the source's)
    assert f"units m (glTF's; read back in {glb.units}, the source's)" in line
    # an unknown output suffix is refused before the animation is read
    assert main(["convert", str(anim_npz), str(tmp_path / "a.xyz")]) == 2
    assert "the output must end in one of" in capsys.readouterr().err


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


# ----------------------------------------------------------------------------------------------
# issue 32: a fast parser, errors that name the fix, one solve for several outputs, stage lines

#: A child that parses with the real entry point (facemocap_jax_cli) and reports, per argument
#: list, the exit status, stderr, and whether JAX (or the library's __init__) was imported.
_PARSE_ONLY = """
import contextlib, io, json, sys
from facemocap_jax_cli import main
out = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    out.append([rc, err.getvalue()])
print(json.dumps({"cases": out, "jax": "jax" in sys.modules,
                  "library": "facemocap_jax.types" in sys.modules}))
"""


def test_help_and_usage_errors_import_no_jax(tmp_path):
    """facemocap --help, SUB --help and argparse's usage errors end before the library (and
    JAX) is imported; a usage error is one line naming the help, exit 2, with the choice the
    user most likely meant."""
    cases = [["--help"], ["reconstruct", "--help"], ["live", "--help"], ["calibrate", "--help"],
             ["evaluate", "take.c3d", "--grouping", "hieght"], ["reconstruct"], [],
             ["calibrate", "t.c3d", "-o", "c.npz", "--marker-map", "AnimFace"]]
    r = subprocess.run([sys.executable, "-c", _PARSE_ONLY, json.dumps(cases)], cwd=tmp_path,
                       env=_child_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["jax"] is False and got["library"] is False
    rcs = [c[0] for c in got["cases"]]
    assert rcs == [0, 0, 0, 0, 2, 2, 2, 2]
    errs = [c[1] for c in got["cases"][4:]]
    assert all(len(e.strip().splitlines()) == 1 for e in errs), errs
    assert errs[0].strip() == ("facemocap evaluate: error: argument --grouping: invalid choice: "
                               "'hieght' (choose from 'height', 'mirror'); did you mean "
                               "'height'?; see facemocap evaluate --help")
    assert errs[1].startswith("facemocap reconstruct: error: the following arguments are "
                              "required: take, -o/--out") and \
        errs[1].strip().endswith("; see facemocap reconstruct --help")
    assert errs[2].strip() == ("facemocap: error: the following arguments are required: "
                               "command; see facemocap --help")
    assert "did you mean 'animface'?" in errs[3]


def test_the_console_script_is_the_fast_entry_point():
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "facemocap"]
    assert ep.value == "facemocap_jax_cli:main"


def test_the_help_lists_the_registries_names():
    """The formats the help lists (the commands check against the registry itself, so a
    format registered later works without an edit here) are the registry's, USD among them."""
    from facemocap_jax import _cli_parser

    registry = (*fm.io.animation_formats("write", dot=False), *fm.io.named_animation_formats())
    assert set(_cli_parser.ANIMATION_FORMATS) <= set(registry)
    assert {"usd", "usda", "usdc", "livelink", "glb", "npz"} <= set(_cli_parser.ANIMATION_FORMATS)
    p = _cli_parser.build_parser()
    sub = p._subparsers._group_actions[0].choices
    assert "usd" in sub["convert"].format_help() and "livelink" in sub["convert"].format_help()
    assert p.parse_args(["demo"]).solver == "hybrid"  # the library's default solver


def test_registry_names_are_checked_with_a_did_you_mean(tmp_path, take_csv, capsys):
    path = str(take_csv[0])
    cases = [(["reconstruct", path, "-o", str(tmp_path / "a.glb"), "--solver", "Hybird"],
              "facemocap reconstruct: error: --solver must be one of hybrid, lsq, ga, got "
              "'Hybird'; did you mean 'hybrid'?"),
             (["reconstruct", path, "-o", str(tmp_path), "--format", "usdz"],
              "facemocap reconstruct: error: --format must be one of glb, gltf, npz, csv, c3d, "
              "usd, usda, usdc, livelink, got 'usdz'; did you mean 'usd'?"),
             (["demo", "--out", str(tmp_path / "d"), "--solver", "lsx"],
              "facemocap demo: error: --solver must be one of hybrid, lsq, ga, both, all, got "
              "'lsx'; did you mean 'lsq'?"),
             (["reconstruct", path, "-o", str(tmp_path / "a.glb"), "-o",
               str(tmp_path / "a.glb")], "facemocap reconstruct: error: --out: the output "),
             (["reconstruct", path, "-o", str(tmp_path / "a.glb"), "--format", "livelink"],
              "facemocap reconstruct: error: --format livelink writes .csv files")]
    for argv, want in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and err.startswith(want), (argv, err)
    assert list(tmp_path.iterdir()) == []


def _animface_csv(tmp_path):
    """A small take labelled with the 41 AnimFace names (the synthetic face's motion)."""
    names = tuple(fm.ANIMFACE_ICT_MAP)
    pos = np.random.default_rng(0).normal(size=(4, len(names), 3)).astype(np.float32)
    path = tmp_path / "animface.csv"
    fm.save_marker_csv(fm.MarkerTake(pos, names, 30.0), path)
    return path


def test_an_animface_take_without_marker_map_names_the_option(tmp_path, capsys):
    path = _animface_csv(tmp_path)
    want = ("the take's labels are the animface markers (41 of 41: ForeHead_M, ForeHead_L, "
            "ForeHead_R, ...), not the databank's feature points (")
    assert main(["reconstruct", str(path), "--databank", "synthetic", "-o",
                 str(tmp_path / "a.glb")]) == 1
    err = capsys.readouterr().err
    assert f"facemocap reconstruct: {path}: error: {want}" in err
    assert "use --marker-map animface" in err and "'4.1'" not in err
    assert main(["calibrate", str(path), "-o", str(tmp_path / "c.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # refused before the solve: the stage lines and the one error line, no synthetic-face note
    assert not [e for e in err if "note:" in e]
    assert err[-1].startswith(f"facemocap calibrate: error: {path}: its labels are the "
                              "animface markers") and "use --marker-map animface" in err[-1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["animface.csv"]


def test_a_rigid_marker_typo_names_the_closest_label(tmp_path, take_csv, capsys):
    path = str(take_csv[0])
    assert main(["calibrate", path, "--databank", "synthetic", "--rigid", "Jig_Top",
                 "jig_left", "jig_right", "-o", str(tmp_path / "c.npz")]) == 2
    err = [e for e in capsys.readouterr().err.splitlines() if " error: " in e]
    assert len(err) == 1 and "Jig_Top" in err[0]
    err = err[0]
    assert "closest to 'Jig_Top': 'jig_top'" in err or "did you mean 'jig_top'" in err, err


def test_one_solve_writes_several_outputs_equal_to_separate_runs(tmp_path, take_csv, capsys):
    """-o a.glb -o a.npz -o a.usda: one solve; each file equals its own run's; a folder with
    two --format gets both files per take."""
    path, st = take_csv
    opts = ["--solver", "lsq", "--reference", str(st.reference_frame)]
    names = ("a.glb", "a.npz", "a.usda")
    argv = ["reconstruct", str(path), *opts]
    for n in names:
        argv += ["-o", str(tmp_path / n)]
    assert main(argv) == 0
    out = capsys.readouterr()
    assert out.out.count(f"{path}: solver LSQ(") == 1  # one solve
    assert "note: no --databank given" in out.err
    assert ", ".join(str(tmp_path / n) for n in names) in out.out
    sep = tmp_path / "sep"
    sep.mkdir()
    for n in names:
        assert main(["reconstruct", str(path), *opts, "-o", str(sep / n)]) == 0
        one = fm.load_animation(tmp_path / n)
        alone = fm.load_animation(sep / n)
        assert one.n_frames == alone.n_frames == 30 and one.basis_names == alone.basis_names
        np.testing.assert_array_equal(np.asarray(one.coefficients),
                                      np.asarray(alone.coefficients))
    folder = tmp_path / "many"
    assert main(["reconstruct", str(path), *opts, "-o", str(folder), "--format", "npz",
                 "--format", "csv"]) == 0
    assert sorted(p.name for p in folder.iterdir()) == ["take.csv", "take.npz"]
    np.testing.assert_array_equal(np.asarray(fm.load_animation(folder / "take.npz")
                                             .coefficients),
                                  np.asarray(fm.load_animation(tmp_path / "a.npz").coefficients))


def _arkit_animation():
    names = tuple(fm.arkit.NAMES)  # a shape per ARKit curve (ICT's names)
    rng = np.random.default_rng(3)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    neutral = rng.normal(size=(4, 3)).astype(np.float32)
    basis = rng.normal(size=(len(names), 4, 3)).astype(np.float32)
    coef = rng.uniform(0, 1, size=(12, len(names))).astype(np.float32)
    return fm.Animation(neutral, faces, basis, coef, 30.0, basis_names=names)


def test_convert_goes_between_the_result_formats(tmp_path, capsys):
    """GLB -> Live Link CSV, npz -> usda -> glb: the weights survive each step."""
    from facemocap_jax.io._livelink import is_livelink_csv

    anim = _arkit_animation()
    npz, glb = tmp_path / "a.npz", tmp_path / "a.glb"
    fm.save_animation(anim, npz)
    fm.save_animation(anim, glb)
    csv = tmp_path / "a.csv"
    assert main(["convert", str(glb), str(csv), "--format", "livelink"]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {csv}: 12 frames of ARKit curves")
    assert is_livelink_csv(csv)
    curves = fm.load_livelink(csv)
    for shape, n in (("jawOpen", "JawOpen"), ("eyeBlink_L", "EyeBlinkLeft"),
                     ("eyeBlink_R", "EyeBlinkRight")):
        col, j = list(curves.names).index(n), anim.basis_names.index(shape)
        np.testing.assert_allclose(curves.values[:, col], np.asarray(anim.coefficients)[:, j],
                                   atol=1e-4)
    usda, glb2 = tmp_path / "a.usda", tmp_path / "b.glb"
    assert main(["convert", str(npz), str(usda)]) == 0
    assert main(["convert", str(usda), str(glb2)]) == 0
    for f in (usda, glb2):
        np.testing.assert_allclose(np.asarray(fm.load_animation(f).coefficients),
                                   np.asarray(anim.coefficients), atol=1e-5)
    capsys.readouterr()
    assert main(["convert", str(npz), str(tmp_path / "x.glb"), "--format", "livelink"]) == 2
    assert "--format livelink writes .csv files" in capsys.readouterr().err


def test_calibrate_prints_stage_lines_when_not_a_terminal(tmp_path, take_csv, capsys):
    path, st = take_csv
    cal = tmp_path / "cal.npz"
    assert main(["calibrate", str(path), "--databank", "synthetic", "--solver", "lsq",
                 "-o", str(cal)]) == 0
    err = capsys.readouterr().err.strip().splitlines()  # captured: not a terminal
    stages = [
        "facemocap calibrate: [1] databank synthetic: loading",
        f"facemocap calibrate: [2] take {path}: reading",
        "facemocap calibrate: [3] calibrating 30 frames x 35 markers: fitting lsq",
        f"facemocap calibrate: [4] writing {cal}"]
    assert err == stages and cal.is_file()
    # without --databank: the same, and the synthetic face said once every input is checked
    assert main(["calibrate", str(path), "--solver", "lsq", "-o", str(cal)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [*stages[:2], "facemocap calibrate: note: no --databank given: solving on the "
                   "embedded synthetic face (--databank synthetic); for a real take give the ICT "
                   "face, --databank ict:PATH#shapes53", *stages[2:]]


def test_warnings_are_one_line(capsys):
    import argparse
    import warnings

    from facemocap_jax import cli

    def warns(args):
        warnings.warn("a take\nin metres?", UserWarning, stacklevel=1)
        return 0

    assert cli.run(argparse.Namespace(command="test", func=warns)) == 0
    assert capsys.readouterr().err == "facemocap: warning: a take in metres?\n"


# the guides' commands: every `facemocap ...` line of README.md and docs/*.md parses, and the
# ones that run on the embedded synthetic data run in a temporary folder

def _doc_commands():
    """(file, command) for each ``facemocap SUB ...`` line in a code block of the guides
    (backslash continuations joined, comments dropped)."""
    import re
    from pathlib import Path

    root = Path(fm.__file__).resolve().parent.parent
    out = []
    for f in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        block, cont = False, ""
        for line in f.read_text(encoding="utf-8").splitlines():
            if line.strip().startswith("```"):
                block, cont = not block, ""
                continue
            if not block:
                continue
            text = (cont + " " + line.strip()) if cont else line.strip()
            if text.endswith("\\"):
                cont = text[:-1]
                continue
            cont = ""
            text = re.sub(r"\s+#.*$", "", text.removeprefix("$ "))
            if re.match(r"facemocap [a-z]+\b", text):
                out.append((f.name, text))
    return out


def _concrete(cmd: str) -> list[str]:
    """A guide's synopsis as an argument list: optional [...] groups dropped, a|b -> a,
    placeholders -> names."""
    import re
    import shlex

    while re.search(r"\[[^\[\]]*\]", cmd):
        cmd = re.sub(r"\s*\[[^\[\]]*\]", "", cmd)
    words = []
    for w in shlex.split(cmd.replace("$FACEMOCAP_DATA", "DATA"))[1:]:
        w = w.split("|")[0].replace("...", "")
        words.append(w)
    return [w for w in words if w]


def test_every_guide_command_parses():
    from facemocap_jax._cli_parser import build_parser

    cmds = _doc_commands()
    assert len(cmds) >= 20 and {c.split()[1] for _, c in cmds} >= {
        "demo", "info", "convert", "normalize", "calibrate", "reconstruct", "evaluate", "view",
        "live", "bench"}
    p = build_parser()
    for where, cmd in cmds:
        try:
            p.parse_args(_concrete(cmd))
        except SystemExit:
            pytest.fail(f"{where}: {cmd!r} does not parse as {_concrete(cmd)}")


def test_the_readme_commands_run_on_the_synthetic_data(tmp_path, take_csv, capsys):
    """The README's concrete commands, on the embedded synthetic face and a small synthetic
    take (its MPEG-4 names; the ICT bank and AnimFace markers need the data folder)."""
    import shutil

    path, st = take_csv
    shutil.copy(path, tmp_path / "take.csv")
    table = [  # the README's lines, with the synthetic bank for ict:PATH
        "convert take.csv take.c3d",
        "convert take.c3d take.trc",
        "info take.c3d",
        "normalize take.c3d --reference auto --out stabilized.csv --motion",
        "calibrate take.c3d --databank synthetic --solver lsq -o cal.npz",
        "info cal.npz",
        "reconstruct take.c3d --calibration cal.npz -o anim.glb -o anim.npz",
        "reconstruct take.c3d --calibration cal.npz --shapes-only -o anim_rig.glb",
        "info anim.glb",
        "convert anim.npz anim.usda",
    ]
    import os

    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for line in table:
            assert main(line.split()) == 0, (line, capsys.readouterr().err)
    finally:
        os.chdir(cwd)
    for f in ("stabilized.csv", "cal.npz", "anim.glb", "anim.npz", "anim_rig.glb", "anim.usda"):
        assert (tmp_path / f).is_file(), f


def test_info_shows_the_calibration_steps(tmp_path, take_csv, capsys):
    """A calibration keeps calibrate's refine="markers" (file and info, with the corrective
    rank); one without it says none. (calibrate(refine=...) sets the field: test_refine's CLI
    test runs the refinement itself.)"""
    path, st = take_csv
    plain, refined = tmp_path / "plain.npz", tmp_path / "refined.npz"
    assert main(["calibrate", str(path), "--databank", "synthetic", "--solver", "lsq",
                 "--reference", str(st.reference_frame), "-o", str(plain)]) == 0
    cal = fm.load_calibration(plain)
    assert cal.refine is None
    fm.save_calibration(cal._replace(refine="markers"), refined)
    assert fm.load_calibration(refined).refine == "markers"
    capsys.readouterr()
    assert main(["info", str(plain), str(refined)]) == 0
    steps = [line.strip() for line in capsys.readouterr().out.splitlines() if "steps:" in line]
    assert steps == ["steps: refine none; corrective rank none",
                     "steps: refine markers; corrective rank none"]
