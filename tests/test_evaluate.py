"""Leave-markers-out evaluation: folds, baselines, tables, CLI, and the bounds on the real takes."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import datasets, mpeg4
from facemocap_jax.cli import main
from facemocap_jax.evaluate import _mirror_groups, _outline


@pytest.fixture(scope="module")
def synthetic():
    face = datasets.synthetic_face(identity=0)
    bank = fm.databank_from_synthetic(face, feature_names=mpeg4.DEFAULT_MARKERS)
    st = datasets.synthetic_take(n_frames=60, seed=2, face=face, weights="convex")
    ev = fm.evaluate(st.take, bank, methods=["lsq box", "hybrid"], step=2,
                     reference_frame=st.reference_frame)
    return bank, st, ev


@pytest.mark.slow
def test_exact_take_is_predicted_by_the_blends(synthetic):
    bank, st, ev = synthetic
    s = ev.summary()
    assert ev.methods == ("zero", "rbf", "rbf (marker positions)", "lsq box", "hybrid")
    assert s["lsq box"]["rms_mm"] < 0.05 and s["hybrid"]["rms_mm"] < 0.05
    assert s["rbf"]["rms_mm"] > 10 * s["hybrid"]["rms_mm"]
    assert s["zero"]["rms_mm"] > s["rbf"]["rms_mm"]
    # every non-rigid marker held out once; rigid markers never
    held = np.concatenate(ev.folds)
    assert len(held) == len(set(held.tolist())) == len(mpeg4.DEFAULT_MARKERS)
    assert np.isnan(ev.errors[:, :, [ev.markers.index(n) for n in ev.markers
                                      if np.all(np.isnan(ev.errors[0][:, ev.markers.index(n)]))]
                              ]).all()
    assert ev.frames[1] - ev.frames[0] == 2 and ev.reference_frame == st.reference_frame
    assert ev.reference_frame in ev.frames
    assert all(v["mix"] == 1.0 for v in ev.settings["hybrid"])


@pytest.mark.slow
def test_folds_span_the_face_and_mirror_grouping(synthetic):
    bank, st, ev = synthetic
    y = ev.positions[:, 1]
    span = np.ptp(y[np.concatenate(ev.folds)])
    for f in ev.folds:  # dealt round-robin by height: each fold reaches from brows to chin
        assert np.ptp(y[f]) > 0.7 * span
    pool = np.concatenate(ev.folds)
    groups = _mirror_groups(ev.positions, pool, 0.0)
    names = [ev.markers[i] for i in pool]
    for a, b in mpeg4.MIRROR_PAIRS:
        if a in names and b in names:
            assert groups[names.index(a)] == groups[names.index(b)], (a, b)
    mir = fm.evaluate(st.take, bank, methods=["lsq box"], step=4, grouping="mirror",
                      reference_frame=st.reference_frame)
    where = {ev.markers[i]: k for k, f in enumerate(mir.folds) for i in f}
    for a, b in mpeg4.MIRROR_PAIRS:
        if a in where and b in where:
            assert where[a] == where[b], (a, b)


def test_tables_json_and_figure(synthetic, tmp_path):
    bank, st, ev = synthetic
    md = ev.table()
    assert md.splitlines()[0].startswith("| method | RMS (mm)") and "| hybrid |" in md
    assert "| 9.3 |" in ev.table(per_marker=True)
    assert ev.per_marker().shape == (len(ev.methods), len(ev.markers))
    assert ev.per_fold().shape == (len(ev.methods), len(ev.folds))
    ev.save_json(tmp_path / "ev.json")
    d = json.loads((tmp_path / "ev.json").read_text())
    assert set(d["summary"]) == set(ev.methods) and len(d["folds"]) == 5
    ev.plot(tmp_path / "ev.png", outline=_outline(bank))
    assert (tmp_path / "ev.png").stat().st_size > 10_000


def test_bad_arguments(synthetic):
    bank, st, _ = synthetic
    with pytest.raises(ValueError, match="methods must be names"):
        fm.evaluate(st.take, bank, methods=["simplex"])
    with pytest.raises(ValueError, match="key must be"):
        fm.evaluate(st.take, bank, methods=["ga (paper)"])
    with pytest.raises(ValueError, match="folds must be >= 2"):
        fm.evaluate(st.take, bank, folds=1)
    with pytest.raises(ValueError, match="grouping"):
        fm.evaluate(st.take, bank, grouping="random")
    with pytest.raises(ValueError, match="hold_out"):
        fm.evaluate(st.take, bank, methods=["lsq box"], hold_out=["nope"])


def test_cli_evaluate(tmp_path, capsys):
    st = datasets.synthetic_take(n_frames=40, seed=1, weights="convex")
    path = tmp_path / "take.csv"
    fm.save_markers(st.take, path)
    rc = main(["evaluate", str(path), "--databank", "synthetic", "--methods", "lsq box",
               "--step", "4", "--reference", str(st.reference_frame), "--json", str(tmp_path / "e.json"), "--png", str(tmp_path / "e.png"),
               "--per-marker"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "| lsq box |" in out and "| marker |" in out
    assert json.loads((tmp_path / "e.json").read_text())["summary"]["lsq box"]["rms_mm"] < 0.1
    assert (tmp_path / "e.png").is_file()
    assert main(["evaluate", str(path), "--databank", "synthetic", "--methods", "nope"]) == 2


# ----------------------------------------------------------------------------------------------
# the real AnimFace takes on the ICT 53-shape bank (docs/evaluation.md): one table per take

#: Held-out RMS (mm) measured for docs/evaluation.md (Cheeks, Eyebrows, Jaw), every 5th frame,
#: 5 folds by height, shipped AnimFace -> ICT map, rigid translation, reference frame "auto".
MEASURED = {"Cheeks": {"hybrid": 2.76, "rbf": 3.11, "ga (paper)": 5.83, "lsq box": 3.90},
            "Eyebrows": {"hybrid": 1.84, "rbf": 2.15, "ga (paper)": 3.24, "lsq box": 2.88},
            "Jaw": {"hybrid": 1.85, "rbf": 2.11, "ga (paper)": 2.75, "lsq box": 2.66}}


@pytest.fixture(scope="module", params=sorted(MEASURED))
def real(request, data_dir):
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    take = fm.datasets.load_animface(data_dir, take=request.param)
    ev = fm.evaluate(take, bank, marker_map=fm.animface_ict_map(), rigid=mpeg4.ANIMFACE_RIGID,
                     scale_pairs=fm.ANIMFACE_SCALE_PAIRS, key=jax.random.key(0),
                     shapes_only=True)
    return request.param, ev


@pytest.mark.real_data
@pytest.mark.slow
def test_real_take_bounds(real):
    name, ev = real
    s = {m: v["rms_mm"] for m, v in ev.summary().items()}
    want = MEASURED[name]
    assert s["hybrid"] <= want["hybrid"] * 1.03  # the library default
    assert s["hybrid"] <= 0.9 * s["rbf"]  # feature-point animation of the face
    assert s["hybrid"] <= s["rbf (marker positions)"] + 0.02  # even the optimistic baseline
    assert s["hybrid"] < s["lsq box"] < s["ga (paper)"]  # the paper's GA is the worst blend
    for m in ("rbf", "ga (paper)", "lsq box"):
        assert abs(s[m] - want[m]) < 0.05 * want[m], m
    assert s["zero"] > 1.5 * s["hybrid"]
    # the hybrid's shapes alone (the rig curves, no corrective layer) still beat the exact
    # box least squares blend (measured 3.61 / 2.59 / 2.10 mm), and the GA's have no layer
    assert s["hybrid"] < s["hybrid (shapes only)"] < s["lsq box"]
    assert s["ga (paper) (shapes only)"] == pytest.approx(s["ga (paper)"], rel=1e-5)
    assert len(ev.folds) == 5 and sum(len(f) for f in ev.folds) == 38  # 41 - 3 rigid


@pytest.mark.real_data
@pytest.mark.slow
def test_real_take_per_marker_table(real):
    name, ev = real
    pm = ev.per_marker()
    h = ev.methods.index("hybrid")
    held = np.isfinite(pm[h])
    assert held.sum() == 38
    # the error sits around the mouth and chin (large motion), not on the forehead
    worst = [ev.markers[i] for i in np.argsort(-np.nan_to_num(pm[h]))[:5]]
    assert not any(n.startswith("ForeHead") for n in worst), worst
