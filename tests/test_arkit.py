"""ARKit curves: the names in three spellings, Live Link's CSV and UDP orders (against the real
file's header and pylivelinkface's enum), the map onto ICT-FaceKit's shapes53 (against the shared
arkit_to_ict.json), to_arkit / animation_from_curves, and the head-angle convention (against
scipy's Rotation)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from conftest import assert_close
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import facemocap_jax as fm
from facemocap_jax import arkit

ROM = "performance/livelink_alex_rom_3.csv"


def _header(data_dir) -> list[str]:
    with open(data_dir / ROM, newline="") as fh:
        return next(csv.reader(fh))


# ----------------------------------------------------------------------------------------------
# names and orders


def test_three_spellings_map_onto_each_other_for_all_52():
    assert len(arkit.NAMES) == len(set(arkit.NAMES)) == 52
    for names in (arkit.API_NAMES, arkit.LIVELINK_NAMES):
        assert len(set(names)) == 52
    for ours, api, ll in zip(arkit.NAMES, arkit.API_NAMES, arkit.LIVELINK_NAMES):
        for spelling in (ours, api, ll):
            assert arkit.arkit_name(spelling) == ours
            assert arkit.livelink_name(spelling) == ll
        assert ll == api[0].upper() + api[1:]
        assert api == ours.replace("_L", "Left").replace("_R", "Right")
    assert arkit.arkit_name("mouthSmileLeft") == "mouthSmile_L"
    assert arkit.livelink_name("browInnerUp") == "BrowInnerUp"
    for bad in ("mouthsmileleft", "MouthSmile_L", "HeadYaw", "", None, 3):
        with pytest.raises(ValueError, match="52 ARKit curves"):
            arkit.arkit_name(bad)


def test_udp_order_is_pylivelinkface_enum_and_apples():
    from pylivelinkface import FaceBlendShape

    enum = [m.name for m in sorted(FaceBlendShape, key=lambda m: m.value)]
    assert tuple(enum[:52]) == arkit.LIVELINK_UDP_ORDER == arkit.LIVELINK_NAMES
    assert tuple(enum[52:]) == arkit.LIVELINK_POSE
    # Apple's BlendShapeLocation groups: left eye, right eye, jaw/mouth, brows, cheeks, nose,
    # tongue
    assert arkit.NAMES[0] == "eyeBlink_L" and arkit.NAMES[7] == "eyeBlink_R"
    assert arkit.NAMES[14:18] == ("jawForward", "jawLeft", "jawRight", "jawOpen")
    assert arkit.NAMES[-1] == "tongueOut"


def test_csv_and_udp_orders_differ_exactly_in_the_two_swapped_pairs():
    csv_o, udp = arkit.LIVELINK_CSV_ORDER, arkit.LIVELINK_UDP_ORDER
    assert sorted(csv_o) == sorted(udp)
    diff = [i for i in range(52) if csv_o[i] != udp[i]]
    assert [udp[i] for i in diff] == ["JawLeft", "JawRight", "MouthLeft", "MouthRight"]
    assert [csv_o[i] for i in diff] == ["JawRight", "JawLeft", "MouthRight", "MouthLeft"]
    assert diff[1] == diff[0] + 1 and diff[3] == diff[2] + 1
    assert arkit.LIVELINK_CSV_COLUMNS == csv_o + arkit.LIVELINK_POSE
    assert len(arkit.LIVELINK_CSV_COLUMNS) == 61


@pytest.mark.real_data
def test_csv_order_is_the_real_files_header(data_dir):
    header = _header(data_dir)
    assert header[:2] == ["Timecode", "BlendShapeCount"]
    assert tuple(header[2:]) == arkit.LIVELINK_CSV_COLUMNS


@pytest.mark.real_data
def test_api_spelling_is_the_jsons(data_dir):
    mapping = json.loads((data_dir / "ict" / "arkit_to_ict.json").read_text())["mapping"]
    assert len(mapping) == 52
    api = dict(zip(arkit.NAMES, arkit.API_NAMES))
    assert {m["arkit"] for m in mapping} == set(arkit.NAMES)
    for m in mapping:
        assert api[m["arkit"]] == m["arkit_api_name"]


# ----------------------------------------------------------------------------------------------
# the ICT map


@pytest.fixture(scope="module")
def ict(data_dir):
    """(ICT expression names of the shared model, the json's mapping, the ArkitMap)."""
    names = tuple(str(n) for n in np.load(data_dir / "ict" / "ict_facekit_face.npz")
                  ["expression_names"])
    mapping = json.loads((data_dir / "ict" / "arkit_to_ict.json").read_text())["mapping"]
    return names, mapping, fm.arkit_map(names)


@pytest.mark.real_data
def test_ict_map_is_the_jsons(ict):
    names, mapping, m = ict
    assert len(names) == 53 and m.shape_names == names
    assert m.to_arkit.shape == (52, 53) and m.from_arkit.shape == (53, 52)
    for entry in mapping:
        c = arkit.NAMES.index(entry["arkit"])
        assert [names[k] for k in entry["ict_index"]] == entry["ict"]
        assert sorted(np.flatnonzero(m.from_arkit[:, c]).tolist()) == sorted(entry["ict_index"])
        col = np.zeros(53)
        col[entry["ict_index"]] = 1.0
        np.testing.assert_array_equal(m.from_arkit[:, c], col)
        # the export is the mean of the curve's shapes (both halves of a split curve)
        row = np.zeros(53)
        if entry["ict_index"]:
            row[entry["ict_index"]] = 1.0 / len(entry["ict_index"])
        np.testing.assert_array_equal(m.to_arkit[c], row)
    t = arkit.NAMES.index("tongueOut")
    assert not m.from_arkit[:, t].any() and not m.to_arkit[t].any()
    assert m.curve_shapes["browInnerUp"] == ("browInnerUp_L", "browInnerUp_R")
    assert m.curve_shapes["cheekPuff"] == ("cheekPuff_L", "cheekPuff_R")
    assert len(m.curve_shapes) == 51
    # every ICT shape is driven by exactly one curve
    np.testing.assert_array_equal(m.from_arkit.sum(1), np.ones(53))


@pytest.mark.real_data
@given(st.lists(st.floats(0, 1, allow_nan=False, width=32), min_size=52, max_size=52))
def test_ict_round_trip_of_curves_without_tongue(ict, values):
    _, _, m = ict
    c = np.array(values)
    c[arkit.NAMES.index("tongueOut")] = 0.0
    np.testing.assert_array_equal(c @ m.from_arkit.T @ m.to_arkit.T, c)


def _synthetic_names(spelling):
    """An ICT-like bank: the ARKit curves in ``spelling``, browInnerUp / cheekPuff split."""
    out = []
    for ours, s in zip(arkit.NAMES, spelling):
        if ours in arkit.ICT_SPLIT:
            out += list(arkit.ICT_SPLIT[ours])
        elif ours != "tongueOut":
            out.append(s)
    return out


def test_a_bank_named_in_api_or_livelink_spelling_maps():
    for spelling in (arkit.API_NAMES, arkit.LIVELINK_NAMES, arkit.NAMES):
        names = list(reversed(spelling))  # any basis order
        m = fm.arkit_map(names)
        for c in range(52):
            k = names.index(spelling[c])
            assert m.from_arkit[k, c] == 1.0 and m.to_arkit[c, k] == 1.0
        np.testing.assert_array_equal(m.to_arkit @ m.from_arkit, np.eye(52))
    # split halves in the API spelling too
    m = fm.arkit_map(["browInnerUpLeft", "browInnerUpRight", *arkit.API_NAMES[:30]])
    assert m.curve_shapes["browInnerUp"] == ("browInnerUpLeft", "browInnerUpRight")


def test_correctives_are_ignored_and_mapping_overrides():
    names = _synthetic_names(arkit.API_NAMES) + ["corrective:rigid_x", "corrective:fp_0"]
    m = fm.arkit_map(names)
    assert not m.to_arkit[:, -2:].any() and not m.from_arkit[-2:].any()
    assert len(m.curve_shapes) == 51
    # a custom shape for jawOpen, a curve left out, the two halves of a split curve on one shape
    names2 = names + ["mouth_open", "tongue"]
    m2 = fm.arkit_map(names2, {"JawOpen": ["mouth_open"], "mouthClose": [],
                               "tongueOut": "tongue"})
    jaw, close, tongue = (arkit.NAMES.index(n) for n in ("jawOpen", "mouthClose", "tongueOut"))
    assert m2.curve_shapes["jawOpen"] == ("mouth_open",)
    assert m2.curve_shapes["tongueOut"] == ("tongue",)
    assert "mouthClose" not in m2.curve_shapes
    assert not m2.from_arkit[names2.index("jawOpen")].any()  # the automatic match replaced
    assert m2.to_arkit[jaw, names2.index("mouth_open")] == 1.0
    assert not m2.to_arkit[close].any()
    assert m2.to_arkit[tongue, names2.index("tongue")] == 1.0
    # a few custom names are enough with an explicit mapping
    m3 = fm.arkit_map(["open", "smile"], {"jawOpen": ["open"], "mouthSmileLeft": ["smile"]})
    assert m3.curve_shapes == {"jawOpen": ("open",), "mouthSmile_L": ("smile",)}


def test_unmappable_banks_are_errors_naming_curves_and_shapes():
    with pytest.raises(ValueError, match=r"none of the 52 ARKit curves.*'jaw_open'"):
        fm.arkit_map(["neutral", "jaw_open", "smile_L"])
    assert fm.arkit.find_arkit_map(["neutral", "jaw_open"]) is None
    few = list(arkit.NAMES[:10]) + ["blink"]
    with pytest.raises(ValueError, match=r"only 10 of the 52.*at least 26.*'jawForward'.*"
                       r"\['blink'\]"):
        fm.arkit_map(few)
    assert arkit.find_arkit_map(list(arkit.NAMES[:26])) is not None
    names = list(arkit.NAMES)
    with pytest.raises(ValueError, match="mapping keys must be ARKit curve names"):
        fm.arkit_map(names, {"jaw_open": ["jawOpen"]})
    with pytest.raises(ValueError, match=r"does not have: \['nope'\]"):
        fm.arkit_map(names, {"jawOpen": ["nope"]})
    with pytest.raises(ValueError, match="mapped from two curves, 'jawOpen' and 'mouthClose'"):
        fm.arkit_map(names, {"mouthClose": ["jawOpen"]})
    with pytest.raises(ValueError, match="names the curve 'jawOpen' twice"):
        fm.arkit_map(names, {"jawOpen": ["jawOpen"], "JawOpen": ["jawOpen"]})
    with pytest.raises(ValueError, match="corrective element"):
        fm.arkit_map(names + ["corrective:a"], {"jawOpen": ["corrective:a"]})
    with pytest.raises(ValueError, match="must be unique"):
        fm.arkit_map(["jawOpen", "jawOpen"])
    with pytest.raises(ValueError, match="sequence of str"):
        fm.arkit_map("jawOpen")
    with pytest.raises(ValueError, match="mapping must be a dict"):
        fm.arkit_map(names, [("jawOpen", "jawOpen")])


# ----------------------------------------------------------------------------------------------
# to_arkit and animation_from_curves on a small bank


def _bank(names, n_vertices=12, seed=0):
    rng = np.random.default_rng(seed)
    neutral = rng.normal(size=(n_vertices, 3)).astype(np.float32)
    examples = neutral[None] + rng.normal(size=(len(names), n_vertices, 3)).astype(np.float32)
    faces = np.array([[0, 1, 2], [2, 3, 4]], np.int32)
    return fm.Databank(neutral, examples, faces, [0, 1, 2], ["a", "b", "c"], names)


def test_to_arkit_is_the_mean_of_shape_weights_clipped_and_zero_on_invalid_frames():
    names = _synthetic_names(arkit.NAMES) + ["corrective:x"]
    k = len(names)
    rng = np.random.default_rng(1)
    w = rng.uniform(-0.2, 1.2, size=(6, k)).astype(np.float32)
    valid = np.array([True, True, False, True, True, False])
    anim = fm.Animation(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((k, 3, 3)), w, 60.0,
                        basis_names=names, valid=valid)
    c = fm.to_arkit(anim)
    assert isinstance(c, fm.Curves)
    assert c.names == arkit.NAMES and c.rate == 60.0 and c.timecodes is None
    assert c.values.dtype == np.float32 and c.values.shape == (6, 52)
    assert np.array_equal(anim.to_arkit().values, c.values)
    w64 = w.astype(np.float64)
    for curve_i, curve in enumerate(arkit.NAMES):
        if curve == "tongueOut":
            expect = np.zeros(6)
        elif curve in arkit.ICT_SPLIT:
            left, right = arkit.ICT_SPLIT[curve]
            expect = (w64[:, names.index(left)] + w64[:, names.index(right)]) / 2
        else:
            expect = w64[:, names.index(curve)]
        expect = np.where(valid, np.clip(expect, 0, 1), 0.0).astype(np.float32)
        np.testing.assert_array_equal(c.values[:, curve_i], expect, err_msg=curve)
    with pytest.raises(ValueError, match="Animation"):
        fm.to_arkit(np.zeros((3, 52)))


def test_animation_from_curves_drives_every_shape_of_a_curve_and_reads_the_head():
    names = _synthetic_names(arkit.LIVELINK_NAMES)
    bank = _bank(names)
    rng = np.random.default_rng(2)
    t = 5
    vals = rng.uniform(0, 1, size=(t, 61)).astype(np.float32)
    ypr = rng.uniform(-0.5, 0.5, size=(t, 3))
    vals[:, 52:55] = ypr
    curves = fm.Curves(arkit.LIVELINK_CSV_COLUMNS, vals, 30.0)
    anim = fm.animation_from_curves(bank, curves)
    assert anim.basis_names == tuple(names) and anim.rate == 30.0 and anim.n_frames == t
    w = np.asarray(anim.coefficients)
    col = {n: j for j, n in enumerate(arkit.LIVELINK_CSV_COLUMNS)}
    for k, n in enumerate(names):
        curve = next((c for c, h in arkit.ICT_SPLIT.items() if n in h), n)
        np.testing.assert_array_equal(w[:, k], vals[:, col[arkit.livelink_name(curve)]])
    # the frames are neutral + weights @ deltas
    deltas = np.asarray(bank.examples, np.float64) - np.asarray(bank.neutral, np.float64)
    expect = np.asarray(bank.neutral) + np.einsum("tk,kvc->tvc", w.astype(np.float64), deltas)
    np.testing.assert_allclose(anim.frames(), expect, atol=1e-5)
    # HeadYaw/Pitch/Roll -> head_rotation (R = Ry Rx Rz, scipy's intrinsic YXZ)
    ref = Rotation.from_euler("YXZ", vals[:, 52:55].astype(np.float64)).as_matrix()
    np.testing.assert_allclose(np.asarray(anim.head_rotation), ref, atol=1e-6)
    # and back: the curves (the 51 the bank has) come out of to_arkit unchanged
    back = anim.to_arkit()
    for c, curve in enumerate(arkit.NAMES):
        got = back.values[:, c]
        want = 0 if curve == "tongueOut" else vals[:, col[arkit.livelink_name(curve)]]
        np.testing.assert_allclose(got, want, atol=1e-7, err_msg=curve)
    # no pose columns: no head rotation; a 52-column Curves in NAMES spelling works the same
    anim52 = fm.animation_from_curves(bank, back)
    assert anim52.head_rotation is None
    np.testing.assert_allclose(np.asarray(anim52.coefficients), w, atol=1e-7)


def test_animation_from_curves_errors():
    bank = _bank(_synthetic_names(arkit.NAMES))
    good = fm.Curves(arkit.NAMES, np.zeros((2, 52), np.float32), 30.0)
    with pytest.raises(ValueError, match="databank must be a facemocap_jax.Databank"):
        fm.animation_from_curves("bank", good)
    with pytest.raises(ValueError, match="curves must be a facemocap_jax.Curves"):
        fm.animation_from_curves(bank, np.zeros((2, 52)))
    bad = good._replace(values=np.full((2, 52), np.nan, np.float32))
    with pytest.raises(ValueError, match="must be finite; found 104"):
        fm.animation_from_curves(bank, bad)
    with pytest.raises(ValueError, match=r"shape \(T, 52\)"):
        fm.animation_from_curves(bank, good._replace(values=np.zeros((2, 51))))
    with pytest.raises(ValueError, match="curves.rate"):
        fm.animation_from_curves(bank, good._replace(rate=0))
    with pytest.raises(ValueError, match="none of the bank's mapped ARKit curves"):
        fm.animation_from_curves(bank, fm.Curves(("HeadYaw",), np.zeros((2, 1)), 30.0))
    with pytest.raises(ValueError, match="holds the curve 'jawOpen' twice"):
        fm.animation_from_curves(bank, fm.Curves(("jawOpen", "JawOpen"), np.zeros((2, 2)), 30))
    with pytest.raises(ValueError, match="none of the 52 ARKit curves"):
        fm.animation_from_curves(_bank(["x", "y"]), good)


@pytest.mark.real_data
def test_the_real_rom_drives_ict_and_comes_back(data_dir):
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    curves = fm.load_livelink(data_dir / ROM)
    anim = fm.animation_from_curves(bank, curves)
    assert anim.n_frames == 4030 and anim.rate == 30.0 and anim.n_basis == 53
    back = anim.to_arkit()
    col = {n: j for j, n in enumerate(curves.names)}
    for c, curve in enumerate(arkit.NAMES):
        got = back.values[:, c]
        if curve == "tongueOut":  # no ICT shape: written 0
            assert not got.any()
            continue
        want = np.clip(curves.values[:, col[arkit.livelink_name(curve)]], 0, 1)
        np.testing.assert_allclose(got, want, atol=1e-7, err_msg=curve)
    # the take's head columns are 0: the identity
    assert_close(np.asarray(anim.head_rotation), np.broadcast_to(np.eye(3), (4030, 3, 3)))


# ----------------------------------------------------------------------------------------------
# head angles


def test_head_matrix_is_scipys_intrinsic_yxz_and_head_angles_inverts_it():
    rng = np.random.default_rng(3)
    a = np.c_[rng.uniform(-np.pi, np.pi, 200), rng.uniform(-1.55, 1.55, 200),
              rng.uniform(-np.pi, np.pi, 200)]
    r = arkit.head_matrix(a)
    np.testing.assert_allclose(r, Rotation.from_euler("YXZ", a).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(arkit.head_angles(r), a, atol=1e-9)
    # from scipy's matrices of random rotations: angles -> R again
    q = Rotation.random(100, random_state=4)
    got = arkit.head_angles(q.as_matrix())
    np.testing.assert_allclose(arkit.head_matrix(got), q.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(got, q.as_euler("YXZ"), atol=1e-9)
    # the signs: yaw turns the nose (+z) towards the performer's left (+x), pitch tips it down,
    # roll lifts the performer's left side (+x towards +y)
    s = np.sin(0.3)
    assert_close(arkit.head_matrix([0.3, 0, 0]) @ [0, 0, 1], [s, 0, np.cos(0.3)])
    assert_close(arkit.head_matrix([0, 0.3, 0]) @ [0, 0, 1], [0, -s, np.cos(0.3)])
    assert_close(arkit.head_matrix([0, 0, 0.3]) @ [1, 0, 0], [np.cos(0.3), s, 0])
    # gimbal lock: roll 0, the matrix reproduced
    lock = arkit.head_matrix([[0.4, np.pi / 2, 0.1], [0.4, -np.pi / 2, 0.1]])
    ang = arkit.head_angles(lock)
    assert np.all(ang[:, 2] == 0)
    np.testing.assert_allclose(arkit.head_matrix(ang), lock, atol=1e-12)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        arkit.head_matrix(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        arkit.head_angles(np.full((1, 3, 3), np.nan))
