"""docs/quickstart.ipynb: it is what docs/make_quickstart.py writes, and it runs.

The code cells are executed in order in one namespace with plain ``exec`` (matplotlib on the Agg
backend, so ``plt.show`` is harmless); the error variables the notebook computes against the
synthetic ground truth are then checked.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import re
import shutil
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import facemocap_jax as fm  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs"
NOTEBOOK = DOCS / "quickstart.ipynb"


def _generator():
    spec = importlib.util.spec_from_file_location("make_quickstart", DOCS / "make_quickstart.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _load():
    with open(NOTEBOOK, encoding="utf-8") as f:
        return json.load(f)


def _code_cells(nb):
    return ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]


@pytest.fixture(scope="module")
def namespace():
    """Run every code cell of the notebook, in order, in one namespace."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    ns: dict = {"__name__": "__quickstart__"}
    for i, src in enumerate(_code_cells(_load())):
        exec(compile(src, f"quickstart.ipynb code cell {i}", "exec"), ns)
    plt.close("all")
    return ns


def test_notebook_is_generated_and_clean(tmp_path):
    nb = _load()
    assert nb["nbformat"] == 4 and nb["nbformat_minor"] >= 4
    assert nb["metadata"]["kernelspec"]["language"] == "python"
    kinds = [c["cell_type"] for c in nb["cells"]]
    assert set(kinds) == {"markdown", "code"}
    assert kinds.count("code") >= 8 and kinds.count("markdown") >= 8
    ids = [c["id"] for c in nb["cells"]]
    assert len(set(ids)) == len(ids)
    for c in nb["cells"]:
        assert isinstance(c["source"], list) and all(isinstance(s, str) for s in c["source"])
        if c["cell_type"] == "code":
            assert c["outputs"] == [] and c["execution_count"] is None
            ast.parse("".join(c["source"]))            # plain Python, no IPython magics
    # the committed notebook is exactly what the generator writes (and the write is atomic)
    out = _generator().write(tmp_path / "nb.ipynb")
    assert out.read_text(encoding="utf-8") == NOTEBOOK.read_text(encoding="utf-8")
    assert [p.name for p in tmp_path.iterdir()] == ["nb.ipynb"]


def test_notebook_uses_the_whole_method():
    code = "\n".join(_code_cells(_load()))
    for call in ("fm.datasets.synthetic_face(", "synthetic_take(", "fm.normalize_markers(",
                 "fm.scale_factor(", "fm.databank_from_synthetic(", "fm.ga_blend(",
                 "fm.lsq_blend(", "fm.blend(", "fm.clone_motion(", "fm.reconstruct(",
                 "fm.datasets.data_dir()", "fm.datasets.load_animface(",
                 "fm.mpeg4.animface_to_mpeg4(", 'translation="rigid"'):
        assert call in code, call
    assert 'weights="convex"' in code and "noise=0.02" in code and "missing=0.02" in code
    assert "identity=1" in code


@pytest.mark.slow
def test_notebook_errors_against_ground_truth(namespace):
    ns = namespace
    ok = ns["ok"]
    # 2 % missing markers: the short gaps of the jig / nose tip are bridged (head pose
    # interpolated), so (nearly) every frame is stabilized; flagged ones are normalization's
    assert ok.shape == (120,) and 0.8 * ok.size <= ok.sum() <= ok.size
    assert ns["n_interp"] > 0
    assert np.array_equal(ok, ns["ok_norm"])
    # head motion up to ~15 degrees; 0.2 mm noise on the jig leaves ~0.35 degrees (median)
    assert ns["rotation_err_deg"] < 0.6 and ns["angle_deg"].max() < 1.5
    assert abs(ns["S"] - 1.0) < 0.02                           # take made from the bank's face
    # exact least squares on 0.2 mm noise: well under a millimetre everywhere on the face
    assert 0.05 < ns["lsq_marker_rms_mm"] < 0.5
    assert 0.05 < ns["lsq_dense_rms_mm"] < 1.0
    assert ns["lsq_weight_err"] < 0.5
    # the paper's GA (70 evaluations) is a weaker search of the same objective
    assert ns["lsq_dense_rms_mm"] < ns["ga_dense_rms_mm"] < 3.0
    assert ns["lsq_marker_rms_mm"] < ns["ga_marker_rms_mm"]
    assert np.all(np.isfinite(ns["ga_frames"][ok])) and np.all(np.isfinite(ns["lsq_frames"][ok]))
    # retargeting: cloning beats copying the motion unchanged onto the other person
    assert ns["performer_rms_mm"] < 1.0
    assert ns["performer_rms_mm"] < 0.8 * ns["naive_rms_mm"]
    # the one-call pipeline reproduces the step-by-step result
    assert np.array_equal(np.asarray(ns["rec"].valid), ok)
    assert abs(ns["rec_dense_rms_mm"] - ns["lsq_dense_rms_mm"]) < 0.05
    assert abs(ns["rec_performer_rms_mm"] - ns["performer_rms_mm"]) < 0.05
    assert abs(ns["rec"].scale - ns["S"]) < 1e-4


@pytest.mark.slow
def test_notebook_real_data_section(namespace, data_dir):
    # data_dir (the fixture) skips locally without the data; the notebook found it by itself
    ns = namespace
    assert ns["data"] is not None
    # docs/normalization.md: Jaw take, rigid rule, picked reference: 0.25 mm RMS
    assert 0.05 < ns["real_residual_rms_mm"] < 0.6
    assert ns["real_ref"] == fm.select_reference_frame(ns["real"], rigid=fm.mpeg4.ANIMFACE_RIGID)
    assert np.asarray(ns["real_rec"].valid).all()
    # the synthetic bank explains part of the real motion: fit error below the motion itself
    assert 0.0 < ns["real_fit_rms_mm"] < 0.8 * ns["real_motion_rms_mm"]


def test_notebook_skips_real_data_without_folder(namespace, monkeypatch, capsys):
    def missing(path=None):
        raise FileNotFoundError("no data folder (test)")

    monkeypatch.setattr(fm.datasets, "data_dir", missing)
    ns = dict(namespace)
    exec(compile(_code_cells(_load())[-1], "quickstart.ipynb last cell", "exec"), ns)
    assert ns["data"] is None and ns["real_residual_rms_mm"] is None
    assert ns["real_fit_rms_mm"] is None and ns["real_motion_rms_mm"] is None
    assert "skipped" in capsys.readouterr().out


# --- the notebooks that walk real sessions (docs/make_notebooks.py), on the public data ---------

SESSIONS = ("take_to_blender_unreal", "is_the_face_right", "own_databank")


def _sessions_generator():
    spec = importlib.util.spec_from_file_location("make_notebooks", DOCS / "make_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run_session(name: str) -> dict:
    """Run the session notebook's code cells in order in one namespace; remove what it wrote."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    with open(DOCS / f"{name}.ipynb", encoding="utf-8") as f:
        cells = _code_cells(json.load(f))
    ns: dict = {"__name__": f"__{name}__"}
    try:
        for i, src in enumerate(cells):
            exec(compile(src, f"{name}.ipynb code cell {i}", "exec"), ns)
    finally:
        plt.close("all")
        if isinstance(ns.get("out"), Path) and ns["out"].name.startswith("facemocap_"):
            shutil.rmtree(ns["out"], ignore_errors=True)
    return ns


@pytest.mark.parametrize("name", SESSIONS)
def test_session_notebook_is_generated_and_clean(name, tmp_path):
    gen = _sessions_generator()
    assert set(gen.NOTEBOOKS) == set(SESSIONS)
    text = (DOCS / f"{name}.ipynb").read_text(encoding="utf-8")
    out = gen.write(name, tmp_path / "nb.ipynb")
    assert out.read_text(encoding="utf-8") == text            # committed == generated
    nb = json.loads(text)
    assert nb["cells"][0]["cell_type"] == "markdown" and nb["cells"][0]["source"][0].startswith("# ")
    for c in nb["cells"]:
        if c["cell_type"] == "code":
            assert c["outputs"] == [] and c["execution_count"] is None
            ast.parse("".join(c["source"]))
    code = "\n".join(_code_cells(nb))
    assert "tempfile.mkdtemp(" in code and "fm.datasets.data_dir()" in code
    # each page's guide links point at pages that exist
    for link in re.findall(r"\]\(([\w-]+\.md)\)", text):
        assert (DOCS / link).is_file(), link


def test_session_notebooks_use_the_session_calls():
    code = {n: "\n".join(_code_cells(json.loads((DOCS / f"{n}.ipynb").read_text()))) for n in SESSIONS}
    for call in ("fm.save_c3d(", "fm.load_markers(", "fm.calibrate(", "fm.save_calibration(",
                 "fm.load_calibration(", "fm.reconstruct(take, cal)", "rec.report()",
                 "fm.show(", 'format="livelink"', '"Jaw.usdc"', '"Jaw.glb"', "fm.load_animation("):
        assert call in code["take_to_blender_unreal"], call
    assert "fm.evaluate(" in code["is_the_face_right"] and "ev.plot(" in code["is_the_face_right"]
    assert "folds=3, step=10" in code["is_the_face_right"]
    for call in ("fm.parameterize(", "fm.databank_from_meshes(", "fm.decimate_face(",
                 "fm.marker_map(", "fm.reconstruct("):
        assert call in code["own_databank"], call


@pytest.fixture(scope="module")
def session_blender_unreal(data_dir):
    return _run_session("take_to_blender_unreal")


@pytest.fixture(scope="module")
def session_evaluate(data_dir):
    return _run_session("is_the_face_right")


@pytest.fixture(scope="module")
def session_databank(data_dir):
    return _run_session("own_databank")


@pytest.mark.slow
def test_session_take_to_blender_unreal(session_blender_unreal, data_dir):
    ns = session_blender_unreal
    take, rec, anim = ns["take"], ns["rec"], ns["anim"]
    # the C3D round trip kept the real take (mm in the file, cm in memory)
    ref = fm.datasets.load_animface(data_dir, take="Jaw")
    assert take.names == ref.names and take.rate == pytest.approx(ref.rate, rel=1e-6)
    np.testing.assert_allclose(np.asarray(take.positions), np.asarray(ref.positions), atol=1e-3)
    assert ns["cal"].alignment.rigid == tuple(fm.mpeg4.ANIMFACE_RIGID)
    assert np.asarray(rec.valid).all() and anim.n_frames == 1590
    assert anim.basis_names[:53] == ns["bank"].example_names
    # the calibrated hybrid meets the markers it was solved from within a few mm
    res = ns["report"]["residual_mm"]
    assert 0.2 < res["rms"] < 2.0 and res["median"] < res["rms"] < res["p95"]   # measured 0.96
    assert ns["glb_error"] < 1e-6
    # the viewer cell holds the self-contained page (no network)
    html = ns["viewer"].data
    assert "<iframe srcdoc=" in html and "https://" not in html.split("srcdoc=")[0]
    assert ns["light"].n_basis == 12
    # Live Link Face CSV: the app's header and one row per frame, curves in [0, 1]
    lines = ns["lines"]
    assert ns["header"] == ["Timecode", "BlendShapeCount", *fm.arkit.LIVELINK_CSV_COLUMNS]
    assert len(lines) - 1 == anim.n_frames
    curves = np.array([[float(v) for v in line.split(",")[2:54]] for line in lines[1:]])
    assert curves.min() >= 0.0 and curves.max() <= 1.0 and curves.max() > 0.5
    # USD: pxr reads one blend shape per client-range element (each signed corrective as a
    # _pos / _neg pair, docs/usd.md) and one time sample per frame
    from facemocap_jax.io._client_range import client_range

    written = client_range(anim).animation.n_basis
    assert written > anim.n_basis  # the hybrid's signed correctives are split
    assert ns["usd_shapes"] == written and ns["usd_samples"] == anim.n_frames


@pytest.mark.slow
def test_session_is_the_face_right(session_evaluate):
    ns = session_evaluate
    s = ns["summary"]
    # docs/evaluation.md's ordering on Jaw, in this cheap setting (3 folds, every 10th frame)
    assert s["hybrid"]["rms_mm"] < s["rbf (marker positions)"]["rms_mm"] < s["rbf"]["rms_mm"]
    assert s["rbf"]["rms_mm"] < s["zero"]["rms_mm"]
    assert 1.0 < s["hybrid"]["rms_mm"] < 2.6                 # measured 1.87 mm
    assert 4.0 < s["zero"]["rms_mm"] < 6.5                   # the motion itself: 5.10 mm
    assert len(ns["ev"].folds) == 3 and len(ns["ev"].frames) == 159
    assert "Chin" in ns["worst"][:3]
    assert ns["png"].suffix == ".png" and not ns["png"].exists()        # removed with `out`


@pytest.mark.slow
def test_session_own_databank(session_databank):
    ns = session_databank
    assert ns["same_topology"] and len(ns["fitted"]) == 6
    assert min(ns["hits"].values()) > 0.85                   # measured 0.897 (jawOpen) - 0.98
    own = ns["own"]
    assert own.n_vertices == 12034 and set(own.example_names) == set(ns["SCANS"])
    rec = ns["rec"]
    assert np.asarray(rec.valid).all()
    assert 0.2 < ns["report"]["residual_mm"]["rms"] < 2.0   # measured 0.70 mm
    w = dict(zip(own.example_names, ns["shape_weights"].max(axis=0)))
    assert max(w["jawOpen"], w["jawLeft"]) > 0.3             # a jaw take uses the jaw scans
