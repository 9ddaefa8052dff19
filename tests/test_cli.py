"""The facemocap command line: demo on the embedded default, info/convert/normalize/reconstruct."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import datasets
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
    path, st = take_csv
    out = tmp_path / "anim.npz"
    assert main(["reconstruct", str(path), "--out", str(out), "--solver", "lsq", "--reference",
                 str(st.reference_frame)]) == 0
    anim = fm.load_animation(out)
    err = np.linalg.norm(anim.frames() - np.asarray(st.dense), axis=-1)
    assert np.sqrt(np.mean(err**2)) < 0.05  # cm
    assert "1 of 1 takes reconstructed" in capsys.readouterr().out


def test_bad_input_is_one_line_exit_2(tmp_path, capsys):
    rc = main(["info", str(tmp_path / "nope.c3d")])
    err = capsys.readouterr().err
    assert rc == 2 and "error" in err and "Traceback" not in err
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"\x00" * 100)
    assert main(["info", str(bad)]) == 2


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "facemocap_jax.cli", "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "demo" in r.stdout


# ----------------------------------------------------------------------------------------------
# the real command in subprocesses: one line and exit 2 for bad input, 130 on Ctrl-C


def _cli(args, cwd):
    """`python -m facemocap_jax.cli ARGS` in ``cwd``, importing this checkout's package."""
    import os
    from pathlib import Path

    root = str(Path(fm.__file__).resolve().parent.parent)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    return subprocess.Popen([sys.executable, "-m", "facemocap_jax.cli", *args], cwd=cwd,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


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
    }
    ro = _refusing_folder(tmp_path)
    if ro is not None:
        cases["a read-only output folder"] = (["convert", take, f"{ro}/x.c3d"],
                                              f"cannot write '{ro}/x.c3d'")
    procs = {name: _cli(args, tmp_path) for name, (args, _) in cases.items()}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        lines = err.strip().splitlines()
        assert proc.returncode == 2, (name, proc.returncode, err)
        assert len(lines) == 1 and lines[0].startswith("facemocap ") and "error: " in lines[0], \
            (name, err)
        assert cases[name][1] in lines[0], (name, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty_rate.npz", "folder", "ro"]
    assert list(folder.iterdir()) == []


def test_sigint_during_a_long_write_exits_130_and_keeps_the_old_file(tmp_path):
    """Ctrl-C while `facemocap convert` streams a dense npz: exit 130, one line, the previous
    file byte for byte, no temporary file."""
    import os
    import signal
    import time

    rng = np.random.default_rng(0)
    v = rng.normal(size=(5000, 3)).astype(np.float32)
    f = np.stack([np.arange(4998), np.arange(1, 4999), np.arange(2, 5000)], 1)
    anim = fm.Animation(v, f, rng.normal(size=(4, 5000, 3)).astype(np.float32),
                        rng.normal(size=(2000, 4)).astype(np.float32), 30.0)  # 120 MB dense
    fm.save_animation(anim, tmp_path / "linear.npz")
    old = b"the previous file"
    (tmp_path / "dense.npz").write_bytes(old)
    proc = _cli(["convert", "linear.npz", "dense.npz", "--dense"], tmp_path)
    t0 = time.monotonic()
    while not any(p.name.startswith(".dense.npz.") for p in tmp_path.iterdir()):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < 120
        time.sleep(0.002)
    os.kill(proc.pid, signal.SIGINT)  # the temp file exists: the write is under way
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    assert err == "facemocap convert: interrupted\n" and "wrote" not in out
    assert (tmp_path / "dense.npz").read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dense.npz", "linear.npz"]
