"""Live Link Face CSV: the real take from the app read exactly (against a plain csv-module parse)
and written back byte for byte; the layout, the timecodes and the rate; columns by name; every
class of bad input; save_animation(format="livelink"); and the CLI (info, and reconstruct
--format livelink from a real AnimFace take written as C3D)."""

from __future__ import annotations

import csv
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import facemocap_jax as fm
from facemocap_jax import arkit, mpeg4
from facemocap_jax.cli import main
from facemocap_jax.io import LiveLinkFormatError

ROM = "performance/livelink_alex_rom_3.csv"
HEADER = "Timecode,BlendShapeCount," + ",".join(arkit.LIVELINK_CSV_COLUMNS)


@pytest.fixture(scope="module")
def rom(data_dir):
    """(path, the csv module's rows of the real take)."""
    p = data_dir / ROM
    with open(p, newline="") as fh:
        return p, list(csv.reader(fh))


def _curves(t=5, rate=30.0, seed=0, timecodes=None) -> fm.Curves:
    rng = np.random.default_rng(seed)
    v = rng.uniform(0, 1, size=(t, 61)).astype(np.float32)
    v[:, 52:] = rng.uniform(-0.5, 0.5, size=(t, 9))
    return fm.Curves(arkit.LIVELINK_CSV_COLUMNS, v, rate, timecodes)


def _file(tmp_path, text: str, name="t.csv"):
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8"))
    return p


def _lines(tmp_path, t=4, **kw) -> list[str]:
    """A small valid file's lines (header first)."""
    p = tmp_path / "base.csv"
    fm.save_livelink(_curves(t), p, **kw)
    return p.read_text().splitlines()


# ----------------------------------------------------------------------------------------------
# the real take


@pytest.mark.real_data
def test_the_real_take_reads_exactly(rom):
    p, rows = rom
    c = fm.load_livelink(p)
    assert c.names == tuple(rows[0][2:]) == arkit.LIVELINK_CSV_COLUMNS
    ref = np.array([[np.float32(x) for x in r[2:]] for r in rows[1:]], np.float32)
    assert c.values.dtype == np.float32 and c.values.shape == (4030, 61)
    np.testing.assert_array_equal(c.values, ref)
    assert c.timecodes == tuple(r[0] for r in rows[1:])
    assert c.timecodes[0] == "13:13:04:31.652" and c.timecodes[-1] == "13:15:18:54.561"
    assert c.rate == 30.0  # the frame field counts at 60, rows step by 2 (4 at 3 drops)
    secs = fm.io._livelink.timecode_seconds(c.timecodes)
    steps = np.round(np.diff(secs) * 60, 2)
    assert sorted(set(steps.tolist())) == [2.0, 4.0]
    assert int((steps == 4).sum()) == 3
    # the curves are in [0, 1] (to 0.4%: the app's values reach 1.0033); the head columns are 0
    assert c.values[:, :52].min() >= 0 and c.values[:, :52].max() < 1.004
    assert not c.values[:, 52:55].any()


@pytest.mark.real_data
def test_the_real_take_writes_back_line_for_line(rom, tmp_path):
    p, _ = rom
    c = fm.load_livelink(p)
    out = tmp_path / "again.csv"
    fm.save_livelink(c, out)
    assert out.read_bytes() == p.read_bytes()  # header, timecodes, 10 decimals, LF: identical
    again = fm.load_livelink(out)
    assert again.names == c.names and again.timecodes == c.timecodes and again.rate == c.rate
    np.testing.assert_array_equal(again.values, c.values)
    # new timecodes when the rate is given: from the first one, the frame field at 60
    out2 = tmp_path / "30.csv"
    fm.save_livelink(c, out2, rate=30)
    lines = out2.read_text().splitlines()
    assert lines[1].startswith("13:13:04:31.652,61,") and lines[2].startswith("13:13:04:33.652,")
    assert lines[-1].startswith("13:15:18:49.652,")  # 4029 rows later (the 3 drops gone)
    np.testing.assert_array_equal(fm.load_livelink(out2).values, c.values)


@pytest.mark.real_data
def test_columns_are_read_by_name_in_any_order_with_extra_columns(rom, tmp_path):
    p, rows = rom
    rows = rows[:60]
    rng = np.random.default_rng(0)
    order = rng.permutation(63).tolist()
    extra = [["Notes", "Take"]] + [[f"n{i}", "x,y"] for i in range(len(rows) - 1)]
    with open(tmp_path / "perm.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        for r, e in zip(rows, extra):
            w.writerow([r[j] for j in order[:30]] + e[:1] + [r[j] for j in order[30:]] + e[1:])
    c = fm.load_livelink(tmp_path / "perm.csv")
    ref = fm.load_livelink(_file(tmp_path, "\n".join(",".join(r) for r in rows) + "\n"))
    assert sorted(c.names) == sorted(ref.names) and c.names != ref.names
    assert c.timecodes == ref.timecodes and c.rate == ref.rate == 30.0
    for j, n in enumerate(c.names):
        np.testing.assert_array_equal(c.values[:, j], ref.values[:, ref.names.index(n)])
    # written back by name: the app's layout again
    fm.save_livelink(c, tmp_path / "back.csv")
    assert (tmp_path / "back.csv").read_text().splitlines() == [",".join(r) for r in rows]


@pytest.mark.real_data
def test_a_bom_and_crlf_line_ends_are_accepted(rom, tmp_path):
    p, rows = rom
    text = "\r\n".join(",".join(r) for r in rows[:40]) + "\r\n"
    c = fm.load_livelink(_file(tmp_path, "\ufeff" + text))
    ref = fm.load_livelink(_file(tmp_path, text.replace("\r\n", "\n"), "lf.csv"))
    assert c.names == ref.names == arkit.LIVELINK_CSV_COLUMNS
    assert c.timecodes == ref.timecodes
    np.testing.assert_array_equal(c.values, ref.values)


# ----------------------------------------------------------------------------------------------
# layout, timecodes and rate


def _anim(t=70, *, head=True, valid=None):
    names = [n for n in arkit.API_NAMES if n != "tongueOut"] + ["corrective:x"]
    rng = np.random.default_rng(5)
    w = rng.uniform(-0.1, 1.1, size=(t, len(names))).astype(np.float32)
    angles = np.c_[rng.uniform(-1, 1, t), rng.uniform(-0.7, 0.7, t), rng.uniform(-1, 1, t)]
    rot = Rotation.from_euler("YXZ", angles).as_matrix().astype(np.float32) if head else None
    anim = fm.Animation(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((len(names), 3, 3)), w, 30.0,
                        basis_names=names, valid=valid, head_rotation=rot)
    return anim, angles


def test_an_animation_is_written_in_the_apps_layout(tmp_path):
    valid = np.ones(70, bool)
    valid[3] = False
    anim, angles = _anim(valid=valid)
    p = tmp_path / "anim.csv"
    fm.save_livelink(anim, p)
    lines = p.read_text().splitlines()
    assert lines[0] == HEADER and len(lines) == 71
    number = re.compile(r"-?\d+\.\d{10}")
    for line in lines[1:]:
        cells = line.split(",")
        assert len(cells) == 63 and cells[1] == "61"
        assert all(number.fullmatch(x) for x in cells[2:]), line
    # 30 fps, the frame field at 60 (as the app's 30 fps takes), rolling over each second
    stamps = [ln.split(",")[0] for ln in lines[1:]]
    assert stamps[:3] == ["00:00:00:00.000", "00:00:00:02.000", "00:00:00:04.000"]
    assert stamps[29:31] == ["00:00:00:58.000", "00:00:01:00.000"]
    assert stamps[-1] == "00:00:02:18.000"
    c = fm.load_livelink(p)
    assert c.rate == 30.0 and c.timecodes == tuple(stamps)
    k = fm.to_arkit(anim)
    for j, name in enumerate(arkit.LIVELINK_CSV_ORDER):
        want = k.values[:, arkit.NAMES.index(arkit.arkit_name(name))]
        np.testing.assert_allclose(c.values[:, j], want, atol=6e-11, err_msg=name)
    assert not c.values[:, arkit.LIVELINK_CSV_ORDER.index("TongueOut")].any()
    # the head's yaw, pitch, roll (R = Ry Rx Rz, scipy's "YXZ"); 0 on the invalid frame; eyes 0
    head = c.values[:, 52:55].astype(np.float64)
    ok = np.flatnonzero(valid)
    np.testing.assert_allclose(head[ok], angles[ok], atol=2e-6)  # float32 rotations
    assert not head[3].any() and not c.values[:, 55:].any()
    # without a head rotation the pose columns are 0
    fm.save_livelink(_anim(t=3, head=False)[0], p)
    assert not fm.load_livelink(p).values[:, 52:].any()


def test_save_animation_format_livelink(tmp_path):
    anim, _ = _anim(t=10)
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert fm.save_animation(anim, a, format="livelink") == [a]
    fm.save_livelink(anim, b)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_text().startswith(HEADER + "\n")
    with pytest.raises(ValueError, match="is a Live Link Face CSV: ARKit curves, not an "
                       "animation; read it with fm.load_livelink"):
        fm.load_animation(a)
    fm.save_animation(anim, tmp_path / "coeffs.csv")  # by suffix: the coefficient CSV
    assert (tmp_path / "coeffs.csv").read_text().startswith("frame,time,valid,")
    assert fm.io.named_animation_formats() == ("livelink",)
    with pytest.raises(ValueError, match=r"format='livelink' writes a file ending in \.csv"):
        fm.save_animation(anim, tmp_path / "a.glb", format="livelink")
    with pytest.raises(ValueError, match=r"format='livelink' writes a file ending in \.csv"):
        fm.save_animation(anim, tmp_path, format="livelink")
    with pytest.raises(ValueError, match="format must be one of"):
        fm.save_animation(anim, a, format="arkit")
    assert not (tmp_path / "a.glb").exists()
    # an animation whose shapes are not ARKit's: the map's error, nothing written
    other = fm.Animation(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((2, 3, 3)), np.zeros((4, 2)),
                         30.0, basis_names=["a", "b"])
    with pytest.raises(ValueError, match="none of the 52 ARKit curves"):
        fm.save_animation(other, tmp_path / "c.csv", format="livelink")
    assert not (tmp_path / "c.csv").exists()


def test_curves_write_by_name_and_timecodes_follow_the_options(tmp_path):
    anim, _ = _anim(t=4, head=False)
    c52 = fm.to_arkit(anim)  # 52 columns, NAMES spelling, no timecodes
    p = tmp_path / "c.csv"
    fm.save_livelink(c52, p)
    back = fm.load_livelink(p)
    assert back.names == arkit.LIVELINK_CSV_COLUMNS and not back.values[:, 52:].any()
    for j, n in enumerate(c52.names):
        np.testing.assert_allclose(back.values[:, back.names.index(arkit.livelink_name(n))],
                                   c52.values[:, j], atol=6e-11)
    fm.save_livelink(c52, p, start_timecode="01:02:03:04.500")
    assert [ln[:15] for ln in p.read_text().splitlines()[1:3]] == ["01:02:03:04.500",
                                                                    "01:02:03:06.500"]
    fm.save_livelink(c52, p, rate=120)
    c = fm.load_livelink(p)
    assert c.rate == 120.0 and c.timecodes[:2] == ("00:00:00:00.000", "00:00:00:00.500")
    fm.save_livelink(c52, p, rate=25, timecode_rate=25)
    assert fm.load_livelink(p).timecodes[1] == "00:00:00:01.000"


@pytest.mark.parametrize("rate, base, rows", [(30, None, 95), (60, None, 130), (25, None, 60),
                                              (24, None, 60), (120, None, 300), (50, 50, 120),
                                              (29.97, None, 100), (30, None, 8)])
def test_the_rate_comes_back_from_the_timecodes(tmp_path, rate, base, rows):
    p = tmp_path / "r.csv"
    fm.save_livelink(_curves(rows, rate=rate), p, timecode_rate=base)
    assert fm.load_livelink(p).rate == pytest.approx(rate, rel=1e-6)
    assert fm.load_livelink(p, rate=7.5).rate == 7.5


def test_a_take_through_midnight_keeps_its_rate(tmp_path):
    p = tmp_path / "m.csv"
    fm.save_livelink(_curves(40), p, start_timecode="23:59:59:30.000")
    c = fm.load_livelink(p)
    assert c.timecodes[14:16] == ("23:59:59:58.000", "00:00:00:00.000") and c.rate == 30.0


# ----------------------------------------------------------------------------------------------
# bad input


def _bad(tmp_path, lines, match):
    p = _file(tmp_path, "\n".join(lines) + "\n", "bad.csv")
    with pytest.raises(LiveLinkFormatError, match=match):
        fm.load_livelink(p)


def test_bad_files_are_clear_errors_with_the_line(tmp_path):
    base = _lines(tmp_path)
    head, rows = base[0], base[1:]
    assert issubclass(LiveLinkFormatError, ValueError)
    _bad(tmp_path, [], "is empty")
    _bad(tmp_path, ["", "  ", ""], "is empty")
    _bad(tmp_path, [head], "has a header but no data rows")
    _bad(tmp_path, [head.replace("Timecode,", "Time,")], "has no 'Timecode' column")
    _bad(tmp_path, [head.replace(",JawOpen,", ",Jaw,").replace(",TongueOut", ",Tongue")],
         r"lacks the ARKit curves \['JawOpen', 'TongueOut'\]")
    _bad(tmp_path, [head.replace(",JawOpen,", ",jawOpen,JawOpen,")],
         "names 'jawOpen' twice")
    cut = rows[1].rsplit(",", 1)[0]
    _bad(tmp_path, [head, rows[0], cut, rows[2]], "line 3: 62 columns, the header has 63")
    _bad(tmp_path, [head, rows[0], rows[1] + ",1"], "line 3: 64 columns")

    def at(row, col, value):
        cells = rows[row].split(",")
        cells[col] = value
        out = list(rows)
        out[row] = ",".join(cells)
        return [head, *out]

    for tc in ("12:00:00", "25:00:00:00.000", "00:61:00:00.000", "0:00:00:00.000", "x"):
        _bad(tmp_path, at(2, 0, tc), f"line 4: the timecode '{re.escape(tc)}' is not "
             "HH:MM:SS:FF")
    _bad(tmp_path, at(2, 0, rows[1].split(",")[0]), r"'/.*bad.csv' line 4: the timecode does "
         r"not increase \(the row before, line 3, is at the same time or later\)")
    long = _lines(tmp_path, t=40)  # rolls over a second: the frame field counts at 60
    cells = long[2].split(",")
    _bad(tmp_path, [*long[:2], ",".join(["00:00:00:61.000", *cells[1:]]), *long[3:]],
         "line 3: the frame field 61 is not below the timecode rate 60")
    _bad(tmp_path, at(1, 1, "60"), r"line 3 \(data row 2\): BlendShapeCount is '60', expected 61")
    _bad(tmp_path, at(3, 1, ""), r"line 5 \(data row 4\): BlendShapeCount is ''")
    _bad(tmp_path, at(1, 4, "abc"), r"line 3, column 5 \(EyeLookInLeft\): 'abc' is not a number")
    _bad(tmp_path, at(0, 20, ""), r"line 2, column 21 \(MouthClose\): '' is not a number")
    for v in ("nan", "NaN", "inf", "-Infinity", "1e999"):
        _bad(tmp_path, at(2, 62, v), rf"line 4, column 63 \(RightEyeRoll\): '{v}' is not finite")
    _bad(tmp_path, [head, rows[0][:20] + "x" * 200_000], "line 2: not valid CSV")
    _bad(tmp_path, [head + ",x" * 5000], "the header has 5063 columns")
    _bad(tmp_path, [head, rows[0]], "one row cannot give a rate; pass rate=")
    one = fm.load_livelink(_file(tmp_path, "\n".join([head, rows[0]]), "one.csv"), rate=60)
    assert one.values.shape == (1, 61) and one.rate == 60.0
    with pytest.raises(ValueError, match="rate must be finite and > 0"):
        fm.load_livelink(_file(tmp_path, "\n".join(base), "ok.csv"), rate=0)
    with pytest.raises(FileNotFoundError):
        fm.load_livelink(tmp_path / "missing.csv")


@pytest.mark.slow
def test_reading_takes_memory_proportional_to_the_file(tmp_path):
    """No count in the file is trusted and rows are parsed one at a time into float32: the
    densest text (every value '0', 2 bytes a value for 4 bytes of float32) peaks below 4 bytes
    of memory per byte of file."""
    import tracemalloc

    cells = ",".join(["0"] * 61)
    rows = [HEADER] + [f"00:{t // 1800:02d}:{t // 30 % 60:02d}:{2 * t % 60:02d}.000,61,{cells}"
                       for t in range(8000)]
    p = _file(tmp_path, "\n".join(rows) + "\n", "dense.csv")
    tracemalloc.start()
    try:
        c = fm.load_livelink(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert c.values.shape == (8000, 61) and c.rate == 30.0
    assert peak < 4 * p.stat().st_size, (peak, p.stat().st_size)


def test_files_without_pose_columns_or_with_a_count_of_all_columns_read(tmp_path):
    base = _lines(tmp_path)
    keep = 2 + 52
    lines = [",".join(ln.split(",")[:keep]) for ln in base]
    c = fm.load_livelink(_file(tmp_path, "\n".join(lines) + "\n"))
    assert c.names == arkit.LIVELINK_CSV_ORDER and c.values.shape == (4, 52)
    # a BlendShapeCount of 52 (its value columns) is accepted there too; 61 still
    lines52 = [lines[0]] + [re.sub(r"^([^,]*),61,", r"\1,52,", ln) for ln in lines[1:]]
    assert fm.load_livelink(_file(tmp_path, "\n".join(lines52), "b.csv")).values.shape == (4, 52)


def test_bad_data_to_write_is_an_error_and_the_old_file_stays(tmp_path):
    p = tmp_path / "keep.csv"
    p.write_text("old")
    c = _curves()
    nan = c.values.copy()
    nan[1, 3] = np.nan
    cases = [
        (np.zeros((3, 61)), "data must be a facemocap_jax.Curves or Animation"),
        (c._replace(values=nan), "must be finite"),
        (c._replace(names=("Tongue",) + c.names[1:]), "got 'Tongue'"),
        (c._replace(names=c.names[:-1], values=c.values[:, :-1]), None),  # no RightEyeRoll: ok
        (c._replace(names=c.names[1:], values=c.values[:, 1:]),
         r"lacks the ARKit curves \['EyeBlinkLeft'\]"),
        (c._replace(names=("EyeBlinkLeft", "eyeBlink_L") + c.names[2:]), "holds 'eyeBlink_L' "
         "twice"),
        (c._replace(timecodes=("00:00:00:00.000",)), "one entry per row"),
        (c._replace(timecodes=("bad",) * 5), "must be 'HH:MM:SS:FF.fff' strings"),
        (c._replace(rate=-1), "data.rate"),
    ]
    for data, match in cases:
        if match is None:
            fm.save_livelink(data, tmp_path / "fine.csv")
            continue
        with pytest.raises(ValueError, match=match):
            fm.save_livelink(data, p)
        assert p.read_text() == "old"
    with pytest.raises(ValueError, match="start_timecode must be"):
        fm.save_livelink(c, p, start_timecode="00:00:00:60.000")
    with pytest.raises(ValueError, match="timecode_rate must be a whole number"):
        fm.save_livelink(c, p, timecode_rate=29.97)
    assert p.read_text() == "old"


# ----------------------------------------------------------------------------------------------
# the command line


@pytest.mark.real_data
def test_info_describes_a_live_link_csv(rom, tmp_path, capsys):
    p, _ = rom
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out.strip()
    assert out == (f"{p}: Live Link Face CSV, 4030 frames at 30 fps, 134.4 s (timecodes "
                   "13:13:04:31.652 to 13:15:18:54.561, 3 dropped samples), 61 columns (52 "
                   "ARKit curves + 9 pose; pose columns with motion: LeftEyeYaw, LeftEyePitch, "
                   "LeftEyeRoll, RightEyeYaw, RightEyePitch, RightEyeRoll)")
    q = tmp_path / "small.csv"
    fm.save_livelink(_curves(31), q)
    assert main(["info", str(q)]) == 0
    assert capsys.readouterr().out.strip() == (
        f"{q}: Live Link Face CSV, 31 frames at 30 fps, 1 s (timecodes 00:00:00:00.000 to "
        "00:00:01:00.000), 61 columns (52 ARKit curves + 9 pose; pose columns with motion: "
        "HeadYaw, HeadPitch, HeadRoll, LeftEyeYaw, LeftEyePitch, LeftEyeRoll, RightEyeYaw, "
        "RightEyePitch, RightEyeRoll)")
    bad = _file(tmp_path, HEADER + "\n", "bad.csv")
    assert main(["info", str(bad)]) == 2
    assert "has a header but no data rows" in capsys.readouterr().err


AF_RIGID = list(mpeg4.ANIMFACE_RIGID)


@pytest.fixture(scope="module")
def animface_c3d(data_dir, tmp_path_factory):
    """(C3D of 150 frames of AnimFace's Jaw take, the ict spec, the API's reconstruction)."""
    take = fm.datasets.load_animface(data_dir, take="Jaw")
    short = fm.MarkerTake(np.asarray(take.positions)[:150], take.names, take.rate)
    c3d = tmp_path_factory.mktemp("livelink") / "jaw.c3d"
    fm.save_c3d(short, c3d)
    ict = data_dir / "ict" / "ict_facekit_face.npz"
    bank = fm.databank_from_ict(ict, bank="shapes53")
    rec = fm.reconstruct(fm.load_c3d(c3d), bank, marker_map=fm.animface_ict_map(),
                         rigid=AF_RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    return c3d, f"ict:{ict}#shapes53", rec


@pytest.mark.slow
@pytest.mark.real_data
def test_reconstruct_writes_live_link_csv_from_a_c3d(animface_c3d, rom, tmp_path, capsys):
    c3d, spec, rec = animface_c3d
    out = tmp_path / "jaw.csv"
    # the databank spec after the take, as in docs/arkit.md
    assert main(["reconstruct", str(c3d), spec, "--marker-map", "animface", "-o", str(out),
                 "--format", "livelink"]) == 0
    assert "1 of 1 takes reconstructed" in capsys.readouterr().out
    lines = out.read_text().splitlines()
    real = rom[1][0]
    got = lines[0].split(",")
    assert len(got) == len(real) == 63
    for j, (a, b) in enumerate(zip(got, real)):
        assert a == b, f"column {j + 1}: {a!r} != {b!r}"
    c = fm.load_livelink(out)
    assert c.values.shape == (150, 61) and c.rate == 60.0
    assert c.timecodes[:2] == ("00:00:00:00.000", "00:00:00:01.000")
    api = fm.to_arkit(rec.animation)
    for j, name in enumerate(arkit.LIVELINK_CSV_ORDER):
        np.testing.assert_allclose(c.values[:, j],
                                   api.values[:, arkit.NAMES.index(arkit.arkit_name(name))],
                                   atol=2e-5, err_msg=name)
    assert c.values[:, arkit.LIVELINK_CSV_ORDER.index("JawOpen")].max() > 0.1  # the jaw moves
    # the head: reconstruct fills head_rotation; the file holds its angles
    angles = arkit.head_angles(np.asarray(rec.animation.head_rotation))
    assert np.abs(angles).max() > 0.01  # the performer's head moves (~1 degree)
    np.testing.assert_allclose(c.values[:, 52:55], angles, atol=1e-5)
    assert not c.values[:, 55:].any()
    # an output folder gets <take>.csv
    folder = tmp_path / "many"
    assert main(["reconstruct", str(c3d), "--databank", spec, "--marker-map", "animface",
                 "-o", str(folder), "--format", "livelink"]) == 0
    assert (folder / "jaw.csv").read_bytes() == out.read_bytes()


@pytest.mark.slow
@pytest.mark.real_data
def test_reconstruct_livelink_errors_come_before_any_work(animface_c3d, tmp_path, capsys):
    c3d, spec, _ = animface_c3d
    out = tmp_path / "x.csv"
    # a bank whose shapes are not ARKit's: one line, exit 2, nothing solved or written
    assert main(["reconstruct", str(c3d), "--marker-map", "animface", "-o", str(out),
                 "--format", "livelink"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("facemocap reconstruct: error: --format livelink needs a bank whose "
                          "shapes map onto ARKit curves (e.g. ict:PATH#shapes53); the databank "
                          "synthetic: none of the 52 ARKit curves map")
    assert "\n" not in err and not out.exists()
    assert main(["reconstruct", str(c3d), spec, "-o", str(tmp_path / "x.glb"),
                 "--format", "livelink"]) == 2
    assert "--format livelink writes .csv files: --out must end in .csv" in \
        capsys.readouterr().err
    assert main(["reconstruct", str(c3d), spec, "--databank", spec, "-o", str(out),
                 "--format", "livelink"]) == 2
    assert "give one databank" in capsys.readouterr().err
    assert not out.exists()  # (--format livelink with --scheduler: tests/test_batch.py)
