"""Damaged and inconsistent calibration files (facemocap_jax/_calfile.py, issue 30).

Each hostile file is made here from one small calibration: a field changed in ``meta.json`` or
an array, or members added. ``load_calibration`` must refuse each one with one line naming the
file and the field (a ``CalibrationFormatError``, a ``ValueError``), never load it (it used to,
with wrong weights), never raise another type (KeyError, RecursionError, ...), and never
decompress a member the layout does not name or one larger than the others imply.
"""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import _calfile


@pytest.fixture(scope="module")
def saved(tmp_path_factory, face, bank):
    """(path, arrays, meta, calibration) of a small Hybrid calibration saved to disk."""
    st = fm.datasets.synthetic_take(n_frames=30, seed=3, face=face, weights="convex")
    cal = fm.calibrate(st.take, bank, reference_frame=st.reference_frame,
                       solver=fm.Hybrid(ridge=0.01, symmetry=0.0, mix=0.5))
    path = tmp_path_factory.mktemp("cal") / "cal.npz"
    fm.save_calibration(cal, path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(bytes(arrays["meta.json"]).decode())
    return path, arrays, meta, cal


def _write(path, arrays: dict, meta: dict | None = None, meta_text: str | None = None):
    arrays = dict(arrays)
    if meta is not None or meta_text is not None:
        text = meta_text if meta_text is not None else json.dumps(meta)
        arrays["meta.json"] = np.frombuffer(text.encode(), np.uint8)
    np.savez(path, **arrays)
    return path


def _rotation_x(deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])


def _swap(a):
    a = np.array(a)
    i, j = np.flatnonzero(a >= 0)[:2]
    a[[i, j]] = a[[j, i]]
    return a


# (name, field named in the message, change of meta, change of the arrays)
DAMAGES = [
    ("scale zero", "alignment.scale", lambda m: m["alignment"].update(scale=0.0), None),
    ("scale negative", "alignment.scale", lambda m: m["alignment"].update(scale=-2.0), None),
    ("scale NaN", "alignment.scale", lambda m: m["alignment"].update(scale=float("nan")), None),
    ("scale a string", "alignment.scale", lambda m: m["alignment"].update(scale="1"), None),
    ("rotation times 2", "alignment.rotation", None,
     lambda a: a.update({"alignment.rotation": 2 * a["alignment.rotation"]})),
    ("rotation a reflection", "alignment.rotation", None,
     lambda a: a.update({"alignment.rotation": a["alignment.rotation"] * [1, 1, -1]})),
    ("rotation NaN", "alignment.rotation", None,
     lambda a: a.update({"alignment.rotation": np.full((3, 3), np.nan)})),
    ("feature_columns swapped", "alignment.feature_columns", None,
     lambda a: a.update({"alignment.feature_columns": _swap(a["alignment.feature_columns"])})),
    ("feature column out of range", "alignment.feature_columns", None,
     lambda a: a.update({"alignment.feature_columns": np.where(
         np.arange(len(a["alignment.feature_columns"])) == 0, 999,
         a["alignment.feature_columns"])})),
    ("feature_columns floats", "alignment.feature_columns", None,
     lambda a: a.update({"alignment.feature_columns":
                         a["alignment.feature_columns"].astype(np.float32)})),
    ("duplicate marker names", "alignment.markers",
     lambda m: m["alignment"]["markers"].__setitem__(1, m["alignment"]["markers"][0]), None),
    ("duplicate feature names", "features.names",
     lambda m: m["features"]["names"].__setitem__(1, m["features"]["names"][0]), None),
    ("duplicate basis names", "basis_names",
     lambda m: m["basis_names"].__setitem__(1, m["basis_names"][0]), None),
    ("basis names reordered", "basis_names",
     lambda m: m["basis_names"].reverse(), None),
    ("rigid marker not among the markers", "alignment.rigid",
     lambda m: m["alignment"]["rigid"].__setitem__(0, "nowhere"), None),
    ("rigid markers missing", "alignment.rigid", lambda m: m["alignment"].pop("rigid"), None),
    ("alignment a list", "alignment", lambda m: m.update(alignment=[1, 2]), None),
    ("nose unknown", "alignment.nose", lambda m: m["alignment"].update(nose="9.9"), None),
    ("max_gap 1e308", "alignment.max_gap", lambda m: m["alignment"].update(max_gap=1e308), None),
    ("max_gap negative", "alignment.max_gap", lambda m: m["alignment"].update(max_gap=-1.0),
     None),
    ("reference_frame a float", "alignment.reference_frame",
     lambda m: m["alignment"].update(reference_frame=2.5), None),
    ("example_names not a list", "features.example_names",
     lambda m: m["features"].update(example_names="abc"), None),
    ("solver unknown", "solver", lambda m: m["solver"].update(name="magic"), None),
    ("solver setting of another type", "solver",
     lambda m: m["solver"]["settings"].update(ridge="lots"), None),
    ("state mix out of range", "state.mix", lambda m: m["state"].update(mix=5.0), None),
    ("state ridge NaN", "state.ridge", lambda m: m["state"].update(ridge=float("nan")), None),
    ("state field missing", "state", lambda m: m["state"].pop("md"), None),
    ("state.used of another length", "state.used", None,
     lambda a: a.update({"state.used": np.ones(2, bool)})),
    ("reference inf", "alignment.reference", None,
     lambda a: a.update({"alignment.reference": np.full_like(a["alignment.reference"], np.inf)})),
    ("reference NaN at the rigid markers", "alignment.reference", None,
     lambda a: a.update({"alignment.reference": np.full_like(a["alignment.reference"], np.nan)})),
    ("basis NaN", "basis", None,
     lambda a: a.update({"basis": np.where(True, np.nan, a["basis"]).astype(a["basis"].dtype)})),
    ("basis of another vertex count", "basis", None,
     lambda a: a.update({"basis": a["basis"][:, :-1]})),
    ("deltas of another shape count", "features.deltas", None,
     lambda a: a.update({"features.deltas": a["features.deltas"][:-1]})),
    ("feature_basis not the deltas", "feature_basis", None,
     lambda a: a.update({"feature_basis": a["feature_basis"] * 2})),
    ("face index out of range", "faces", None,
     lambda a: a.update({"faces": a["faces"] + 10_000})),
    ("faces 2-d of 4", "faces", None,
     lambda a: a.update({"faces": np.zeros((3, 4), np.int32)})),
    ("an array missing", "lacks the array 'basis'", None, lambda a: a.pop("basis")),
    ("an object array", "neutral", None,
     lambda a: a.update({"neutral": a["neutral"].astype(np.complex64)})),
]


@pytest.mark.parametrize("name,field,meta_fn,arrays_fn", DAMAGES, ids=[d[0] for d in DAMAGES])
def test_inconsistent_calibration_is_one_line_naming_file_and_field(saved, tmp_path, name,
                                                                    field, meta_fn, arrays_fn):
    path, arrays, meta, _ = saved
    meta = json.loads(json.dumps(meta))
    arrays = dict(arrays)
    if meta_fn is not None:
        meta_fn(meta)
    if arrays_fn is not None:
        arrays_fn(arrays)
    bad = _write(tmp_path / "bad.npz", arrays, meta)
    with pytest.raises(fm.CalibrationFormatError) as info:
        fm.load_calibration(bad)
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    assert "\n" not in msg and str(bad) in msg and field in msg, msg


def test_the_valid_file_loads_and_solves_as_saved(saved):
    path, _, _, cal = saved
    back = fm.load_calibration(path)
    np.testing.assert_array_equal(np.asarray(back.basis), np.asarray(cal.basis))
    assert back.alignment.markers == cal.alignment.markers
    assert back.state.mix == cal.state.mix


def test_damaged_meta_json_is_one_line(saved, tmp_path):
    path, arrays, meta, _ = saved
    cases = {
        "deep": "[" * 100_000 + "]" * 100_000,  # RecursionError in json
        "nested": json.dumps({**meta, "alignment": {**meta["alignment"],
                                                    "markers": [[[["a"]]]]}}),
        "not json": "{format: 1",
        "not utf-8": None,
        "a list": "[1, 2, 3]",
    }
    for label, text in cases.items():
        if text is None:
            a = dict(arrays)
            a["meta.json"] = np.frombuffer(b"\xff\xfe{}", np.uint8)
            bad = _write(tmp_path / f"{label}.npz", a)
        else:
            bad = _write(tmp_path / f"{label}.npz", arrays, meta_text=text)
        with pytest.raises(fm.CalibrationFormatError) as info:
            fm.load_calibration(bad)
        msg = str(info.value)
        assert "\n" not in msg and str(bad) in msg, (label, msg)
        assert "meta.json" in msg or "alignment.markers" in msg, (label, msg)


def test_live_solver_gap_is_clamped_to_int32():
    """An in-memory calibration with an enormous max_gap (a file is refused at load): the
    held-pose gap is clamped to int32, not an OverflowError."""
    from facemocap_jax.live.solver import _gap_frames

    assert _gap_frames(1e308, 60.0) == 2**31 - 1
    assert _gap_frames(float("inf"), 60.0) == 2**31 - 1
    assert _gap_frames(float("nan"), 60.0) == 0 and _gap_frames(0.25, 60.0) == 15


def _read_arrays(monkeypatch) -> list[tuple]:
    """Record the shape of every npy array numpy decompresses from here on."""
    seen = []
    read = np.lib.format.read_array

    def recording(fh, *a, **k):
        out = read(fh, *a, **k)
        seen.append(out.shape)
        return out

    monkeypatch.setattr(np.lib.format, "read_array", recording)
    return seen


def test_unused_members_are_never_decompressed(saved, tmp_path, monkeypatch):
    path, arrays, meta, _ = saved
    bad = tmp_path / "extra.npz"
    _write(bad, arrays)
    with zipfile.ZipFile(bad, "a", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("junk.npy", "w", force_zip64=True) as fh:  # 8 MB of zeros, ~8 KB stored
            np.lib.format.write_array_header_1_0(
                fh, {"descr": "<f8", "fortran_order": False, "shape": (1 << 20,)})
            fh.write(bytes(8 << 20))
    seen = _read_arrays(monkeypatch)
    back = fm.load_calibration(bad)
    assert back.alignment.markers == tuple(meta["alignment"]["markers"])
    assert (1 << 20,) not in seen  # junk.npy: listed in the zip directory, never read


@pytest.mark.slow
def test_decompression_bomb_in_a_named_member_is_refused_before_reading(saved, tmp_path,
                                                                        monkeypatch):
    path, arrays, meta, _ = saved
    monkeypatch.setattr(_calfile, "FREE_BYTES", 1 << 20)  # the bound, scaled down to 1 MB
    v = arrays["neutral"].shape[0]
    j = len(meta["basis_names"])
    a = dict(arrays)
    a.pop("basis")
    bad = tmp_path / "bomb.npz"
    _write(bad, a)
    with zipfile.ZipFile(bad, "a", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("basis.npy", "w", force_zip64=True) as fh:  # zeros: ~1000:1
            np.lib.format.write_array_header_1_0(
                fh, {"descr": "<f4", "fortran_order": False, "shape": (j * 64, v, 3)})
            fh.write(bytes(j * 64 * v * 3 * 4))
    seen = _read_arrays(monkeypatch)
    with pytest.raises(fm.CalibrationFormatError,
                       match="decompression bomb.*refused before decompressing") as info:
        fm.load_calibration(bad)
    assert "basis.npy" in str(info.value) and str(bad) in str(info.value)
    assert seen == [arrays["meta.json"].shape]  # from the zip directory: no array but meta
