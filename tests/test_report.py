"""Take reports are strict JSON (undefined figures are null) and draw and embed whatever the
marker labels hold."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import datasets, viewer
from facemocap_jax.report import save_report, save_report_png, take_report


def _embedded_report(page: str):
    return json.loads(re.search(r'<script type="application/json" id="fm-report">(.*?)</script>',
                                page, re.S)[1])


@pytest.fixture(scope="module")
def short_rec(bank):
    """Two frames: the jitter (a second difference) is undefined."""
    st_ = datasets.synthetic_take(n_frames=2, seed=1, weights="convex")
    return fm.reconstruct(st_.take, bank, solver=fm.LSQ(), reference_frame=0,
                          performer_neutral=datasets.synthetic_face(identity=1).neutral)


@pytest.fixture(scope="module")
def gappy_rec(bank):
    """Eight frames, 2 and 5 invalid: no 3 consecutive valid frames."""
    st_ = datasets.synthetic_take(n_frames=8, seed=1, weights="convex")
    pos = np.asarray(st_.take.positions).copy()
    pos[[2, 5]] = np.nan
    return fm.reconstruct(fm.MarkerTake(pos, st_.take.names, st_.take.rate), bank,
                          solver=fm.LSQ(), reference_frame=0)


def test_undefined_jitter_is_none_not_nan(short_rec, gappy_rec):
    rep = take_report(short_rec)
    assert rep["n_frames"] == 2
    assert rep["jitter_mm"] == {"databank": None, "performer": None}
    rep = take_report(gappy_rec)
    assert np.asarray(gappy_rec.valid).tolist() == [True, True, False, True, True, False,
                                                    True, True]
    assert rep["jitter_mm"] == {"databank": None}
    assert [(r["start"], r["stop"]) for r in rep["invalid"]] == [(2, 3), (5, 6)]
    # strict JSON: no NaN or infinity anywhere
    json.dumps(rep, allow_nan=False)
    assert rep["residual_mm"]["rms"] is not None and math.isfinite(rep["residual_mm"]["rms"])


def test_short_take_report_saves_and_embeds(short_rec, tmp_path):
    rep = take_report(short_rec)
    save_report(rep, tmp_path / "r.json")
    back = json.loads((tmp_path / "r.json").read_text())
    assert back["jitter_mm"] == {"databank": None, "performer": None}
    assert back == rep
    page = viewer.save_viewer(short_rec.animation, tmp_path / "p.html", report=rep).read_text()
    assert _embedded_report(page) == rep
    save_report_png(short_rec, tmp_path / "r.png", report=rep)
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_save_report_writes_null_for_every_non_finite_number(tmp_path):
    rep = {"a": float("nan"), "b": np.float32(np.inf), "c": np.array([1.5, np.nan, -np.inf]),
           "d": {"e": [float("-inf"), 2, np.int64(3)], "f": (np.bool_(True), "x")},
           "g": None}
    save_report(rep, tmp_path / "r.json")
    text = (tmp_path / "r.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": None, "c": [1.5, None, None],
                                "d": {"e": [None, 2, 3], "f": [True, "x"]}, "g": None}
    page = viewer.viewer_html(viewer._glb_and_name(
        fm.Animation(np.eye(3), [[0, 1, 2]], np.ones((1, 3, 3)), np.zeros((4, 1)), 30.0))[0],
        report=rep)
    assert _embedded_report(page)["c"] == [1.5, None, None]
    with pytest.raises(TypeError, match="not JSON serialisable"):
        save_report({"x": object()}, tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists()


def test_cli_view_takes_a_report_with_nan(short_rec, tmp_path):
    """The CLI's --report: a report file holding NaN (e.g. written before this fix) still
    gives a page with strict JSON in it."""
    from facemocap_jax.cli import main

    fm.save_animation(short_rec.animation, tmp_path / "a.glb")
    (tmp_path / "r.json").write_text('{"jitter_mm": {"databank": NaN}, "rms": Infinity}')
    assert main(["view", str(tmp_path / "a.glb"), "--no-browser", "--report",
                 str(tmp_path / "r.json"), "--out", str(tmp_path / "p.html")]) == 0
    assert _embedded_report((tmp_path / "p.html").read_text()) == {
        "jitter_mm": {"databank": None}, "rms": None}


HOSTILE = ["$\\frac{$", "a$b", "$x^2$", "<!--", "</script><b>", "&amp;", "q\"'\\"]


def test_png_draws_labels_as_text_not_mathtext(short_rec, tmp_path):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    # the labels are really hostile to mathtext: drawn as they are, the first one fails
    fig = plt.figure()
    fig.text(0.5, 0.5, HOSTILE[0])
    with pytest.raises(ValueError):
        fig.savefig(tmp_path / "raw.png")
    plt.close(fig)
    rep = take_report(short_rec)
    marks = list(rep["markers"].values())
    rep["markers"] = {name: marks[i % len(marks)] for i, name in enumerate(HOSTILE)}
    save_report_png(short_rec, tmp_path / "r.png", report=rep)
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the tick labels are the names themselves (not parsed, not escaped)
    seen = []
    orig = plt.close
    try:
        plt.close = lambda fig=None: seen.append(fig)
        save_report_png(short_rec, tmp_path / "r2.png", report=rep)
    finally:
        plt.close = orig
    labels = [t.get_text() for t in seen[0].axes[1].get_xticklabels()]
    assert labels == HOSTILE
    assert all(not t.get_parse_math() for t in seen[0].axes[1].get_xticklabels())
    plt.close(seen[0])


def test_viewer_embeds_hostile_labels_as_valid_json(short_rec):
    rep = take_report(short_rec)
    marks = list(rep["markers"].values())
    rep["markers"] = {name: marks[0] for name in HOSTILE}
    page = viewer.viewer_html(fm.io.to_glb_bytes(short_rec.animation), report=rep)
    raw = re.search(r'<script type="application/json" id="fm-report">(.*?)</script>', page,
                    re.S)[1]
    assert "<" not in raw and ">" not in raw and "&" not in raw
    assert "\\u003c!--" in raw and "\\u003c/script\\u003e" in raw
    assert list(json.loads(raw)["markers"]) == HOSTILE  # JSON.parse reads the same
    assert page.count("<script") == page.count("</script>")
    assert "<!--" not in page


def test_jitter_is_the_dense_second_difference(bank):
    # The report's jitter through the basis' gram equals the RMS of the dense frames' second
    # difference over the valid interior frames (frame 4 invalid: 3, 4 and 5 drop out).
    st_ = datasets.synthetic_take(n_frames=12, seed=2, weights="convex", noise=0.05)
    pos = np.asarray(st_.take.positions).copy()
    pos[4] = np.nan
    rec = fm.reconstruct(fm.MarkerTake(pos, st_.take.names, st_.take.rate), bank,
                         solver=fm.LSQ(), reference_frame=0)
    valid = np.asarray(rec.valid)
    assert not valid[4] and valid.sum() == 11
    x = np.asarray(rec.frames, np.float64)
    d2 = x[2:] - 2 * x[1:-1] + x[:-2]
    ok = valid[2:] & valid[1:-1] & valid[:-2]
    want = 10.0 * np.sqrt(np.mean(np.sum(d2[ok] ** 2, axis=-1)))  # cm -> mm
    got = take_report(rec)["jitter_mm"]["databank"]
    assert want > 0.01 and got == pytest.approx(want, rel=1e-4)
