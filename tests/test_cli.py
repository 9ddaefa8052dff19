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
