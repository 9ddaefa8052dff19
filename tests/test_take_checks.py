"""What a take brings that the pipeline must catch (issue 32, items 2 and 3): Vicon's
``Subject:Marker`` labels, and a take read in the wrong unit (metres labelled mm)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax._names import names_hint
from facemocap_jax.cli import main
from facemocap_jax.plausibility import check_extent, check_residual

RIGID = fm.mpeg4.ANIMFACE_RIGID
# the Hybrid's settings given (no cross-validation): the fixture calibrates in a few seconds
SOLVER = fm.Hybrid(mix=0.5, ridge=0.05, symmetry=0.25)


def _take(n=6, t=4, names=None):
    rng = np.random.default_rng(0)
    names = names or [f"Anna:m{i}" for i in range(n)]
    return fm.MarkerTake(rng.normal(size=(t, len(names), 3)).astype(np.float32), names, 60.0)


def _relabel(take, prefix):
    return fm.MarkerTake(take.positions, [prefix + n for n in take.names], take.rate)


def _scaled(take, f):
    return fm.MarkerTake(np.asarray(take.positions) * np.float32(f), take.names, take.rate)


@pytest.fixture(scope="module")
def real(data_dir):
    """The three AnimFace takes and a calibration on the first 200 frames of Jaw (ICT)."""
    takes = {n: fm.datasets.load_animface(data_dir, take=n) for n in ("Cheeks", "Eyebrows",
                                                                       "Jaw")}
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    jaw = takes["Jaw"].frames(0, 200)
    cal = fm.calibrate(jaw, bank, solver=SOLVER, marker_map=fm.animface_ict_map(), rigid=RIGID,
                       scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    return takes, bank, jaw, cal, fm.reconstruct(jaw, cal)


# ----------------------------------------------------------------------------------------------
# subjects


def test_strip_subject_keeps_one_subject():
    take = _take(names=["Anna:a", "Anna:b", "Anna:c", "*3"])
    out = fm.strip_subject(take)
    assert out.names == ("a", "b", "c", "*3")
    np.testing.assert_array_equal(np.asarray(out.positions), np.asarray(take.positions))
    assert fm.take_subjects(take) == {"Anna": 3}
    plain = _take(names=["a", "b", "c"])
    assert fm.strip_subject(plain) is plain  # no prefix: as it is
    two = _take(names=["Anna:a", "Bob:a", "Anna:b", "Bob:b"])
    with pytest.raises(ValueError, match=r"2 subjects \('Anna' \(2 markers\), 'Bob' \(2 "
                                         r"markers\)\); they are not merged"):
        fm.strip_subject(two)
    bob = fm.strip_subject(two, "Bob")
    assert bob.names == ("a", "b")
    np.testing.assert_array_equal(np.asarray(bob.positions),
                                  np.asarray(two.positions)[:, [1, 3]])
    with pytest.raises(ValueError, match="subject 'Eve' is not in take: its labels carry the "
                                         "subjects 'Anna'"):
        fm.strip_subject(two, "Eve")
    with pytest.raises(ValueError, match="its labels carry no subject prefix"):
        fm.strip_subject(plain, "Anna")
    with pytest.raises(ValueError, match="subject must be a subject name without ':'"):
        fm.strip_subject(two, "Anna:a")
    with pytest.raises(ValueError, match=r"collide with labels that have none: \['a'\]"):
        fm.strip_subject(_take(names=["Anna:a", "a", "Anna:b"]))


def test_resolve_subject_only_when_it_matches_more():
    take = _take(names=["Anna:a", "Anna:b", "Anna:c"])
    # names with a ':' of their own that match as they are: left alone
    assert fm.resolve_subject(take, ["Anna:a", "Anna:b"]) is take
    with pytest.warns(UserWarning, match="Vicon subject prefix 'Anna:' \\(3 of 3\\)"):
        out = fm.resolve_subject(take, ["a", "b"])
    assert out.names == ("a", "b", "c")
    two = _take(names=["Anna:a", "Bob:a"])
    with pytest.raises(ValueError, match="'Anna'.*'Bob'.*subject='Anna'.*--subject Anna"):
        fm.resolve_subject(two, ["a"])


def test_names_hint_is_short_and_names_the_closest_label():
    names = [f"Anna:{n}" for n in fm.ANIMFACE_ICT_MAP]
    msg = names_hint(["ForeHead_L", "Forehead_R"], names)
    assert len(msg) < 400
    assert "closest to 'ForeHead_L': 'Anna:ForeHead_L'" in msg
    assert "closest to 'Forehead_R': 'Anna:ForeHead_R'" in msg
    assert "subject prefix 'Anna:' (pass subject='Anna')" in msg
    assert "and 36 more" in msg  # not the 41 names
    # a rigid marker the take lacks: the same short line, not the take's names
    with pytest.raises(ValueError, match="closest to 'Forehead_L': 'ForeHead_L'") as err:
        fm.normalize_markers(fm.MarkerTake(np.zeros((2, 41, 3), np.float32),
                                           list(fm.ANIMFACE_ICT_MAP), 60.0),
                             rigid=["Forehead_L", "ForeHead_R", "NoseTop"])
    assert len(str(err.value)) < 450


def test_load_markers_subject(tmp_path):
    take = _take(names=["Anna:a", "Anna:b", "Anna:c", "Bob:a", "Bob:b", "Bob:c"])
    path = tmp_path / "two.c3d"
    fm.save_c3d(take, path)
    assert fm.load_markers(path).names == take.names  # the labels as the file has them
    bob = fm.load_markers(path, subject="Bob")
    assert bob.names == ("a", "b", "c")
    np.testing.assert_allclose(np.asarray(bob.positions), np.asarray(take.positions)[:, 3:],
                               atol=1e-5)
    with pytest.raises(ValueError, match="subject 'Eve' is not in '.*two.c3d'"):
        fm.load_markers(path, subject="Eve")


@pytest.mark.slow
@pytest.mark.real_data
def test_prefixed_take_reconstructs_as_the_original(real):
    takes, bank, jaw, cal, rec = real
    anna = _relabel(jaw, "Anna:")
    with pytest.warns(UserWarning, match="prefix 'Anna:' \\(41 of 41\\)"):
        got = fm.reconstruct(anna, cal)
    np.testing.assert_array_equal(np.asarray(got.animation.coefficients),
                                  np.asarray(rec.animation.coefficients))
    assert got.animation.marker_names == rec.animation.marker_names
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said explicitly: no warning
        got = fm.reconstruct(fm.strip_subject(anna, "Anna"), cal)
    np.testing.assert_array_equal(np.asarray(got.animation.coefficients),
                                  np.asarray(rec.animation.coefficients))
    # the calibration's stages (normalization, alignment onto the bank) match it too
    fp = fm.feature_points(bank, fm.animface_ict_map())
    with pytest.warns(UserWarning, match="'Anna:'"):
        al, _ = fm.align_take(anna, fp, rigid=RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS,
                              reference_frame=cal.alignment.reference_frame)
    assert al.markers == cal.alignment.markers
    np.testing.assert_allclose(al.scale, cal.alignment.scale, rtol=1e-6)
    with pytest.warns(UserWarning, match="'Anna:'"):
        norm = fm.normalize_markers(anna, rigid=RIGID, translation="rigid")
    ref = fm.normalize_markers(jaw, rigid=RIGID, translation="rigid")
    np.testing.assert_array_equal(np.asarray(norm.stabilized), np.asarray(ref.stabilized))


@pytest.mark.real_data
def test_two_subjects_are_not_merged(real):
    takes, bank, jaw, cal, rec = real
    two = fm.MarkerTake(np.concatenate([np.asarray(jaw.positions) + 50, jaw.positions], 1),
                        [f"Anna:{n}" for n in jaw.names] + [f"Bob:{n}" for n in jaw.names],
                        jaw.rate)
    for source, kw in ((cal, {}), (bank, {"marker_map": fm.animface_ict_map(), "rigid": RIGID})):
        with pytest.raises(ValueError, match="2 subjects \\('Anna' \\(41 markers\\), 'Bob' "
                                             "\\(41 markers\\)\\)"):
            fm.reconstruct(two, source, **kw)
    got = fm.reconstruct(fm.strip_subject(two, "Bob"), cal)
    np.testing.assert_array_equal(np.asarray(got.animation.coefficients),
                                  np.asarray(rec.animation.coefficients))


@pytest.mark.real_data
def test_cli_subject(real, tmp_path, capsys):
    takes, bank, jaw, cal, rec = real
    cal_path = tmp_path / "cal.npz"
    fm.save_calibration(cal, cal_path)
    anna = tmp_path / "anna.c3d"
    fm.save_c3d(_relabel(jaw, "Anna:"), anna)
    two = tmp_path / "two.c3d"
    fm.save_c3d(fm.MarkerTake(np.concatenate([np.asarray(jaw.positions) + 50, jaw.positions], 1),
                              [f"Anna:{n}" for n in jaw.names] + [f"Bob:{n}" for n in jaw.names],
                              jaw.rate), two)
    plain = tmp_path / "plain.c3d"
    fm.save_c3d(jaw, plain)
    base = fm.reconstruct(fm.load_c3d(plain), cal).animation.coefficients
    out = tmp_path / "a.npz"
    capsys.readouterr()
    assert main(["reconstruct", str(anna), "--calibration", str(cal_path), "-o", str(out)]) == 0
    assert "subject prefix 'Anna:'" in capsys.readouterr().err
    np.testing.assert_array_equal(np.asarray(fm.load_animation(out).coefficients),
                                  np.asarray(base))
    assert main(["reconstruct", str(two), "--calibration", str(cal_path), "-o",
                 str(tmp_path / "t.npz")]) == 1
    err = capsys.readouterr().err
    assert "2 subjects ('Anna' (41 markers), 'Bob' (41 markers))" in err and "--subject" in err
    assert not (tmp_path / "t.npz").exists()
    out2 = tmp_path / "b.npz"
    assert main(["reconstruct", str(two), "--calibration", str(cal_path), "--subject", "Bob",
                 "-o", str(out2)]) == 0
    assert "prefix" not in capsys.readouterr().err
    np.testing.assert_array_equal(np.asarray(fm.load_animation(out2).coefficients),
                                  np.asarray(base))
    assert main(["reconstruct", str(plain), "--calibration", str(cal_path), "--subject", "Eve",
                 "-o", str(tmp_path / "e.npz")]) == 1
    assert "subject 'Eve' is not in" in capsys.readouterr().err
    # the cluster path reads the takes itself: refused, not ignored
    assert main(["reconstruct", str(two), "--calibration", str(cal_path), "--subject", "Bob",
                 "--scheduler", "local", "-o", str(tmp_path / "s.npz")]) == 2
    assert "--subject is not available with --scheduler" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# units


def test_check_extent_names_the_unit():
    assert check_extent(6.60, 6.63) is None  # two takes of one performer
    for f, true, read in ((1e-3, "metres", "millimetres"), (1e-2, "metres", "centimetres"),
                          (0.1, "centimetres", "millimetres"), (10, "millimetres",
                                                                 "centimetres"),
                          (100, "centimetres", "metres"), (1000, "millimetres", "metres")):
        with pytest.raises(fm.TakeUnitsError, match=f"looks like {true} read as {read}"):
            check_extent(6.6 * f * 1.3, 6.6, name="jaw.c3d")
        note = check_extent(6.6 * f, 6.6, against="databank")
        assert f"looks like {true} read as {read}" in note
    with pytest.raises(fm.TakeUnitsError, match=r"about 10\^6 times off"):
        check_extent(6.6e6, 6.6)
    assert "another performer" in check_extent(6.6 * 3, 6.6)  # neither: a warning
    assert check_extent(6.6 * 3, 6.6, against="databank") is None
    assert check_extent(float("nan"), 6.6) is None
    assert check_residual(0.5, 0.04) is not None and check_residual(0.3, 0.04) is None
    assert check_residual(0.5, None) is None


@pytest.mark.real_data
def test_the_three_takes_pass_a_calibration_of_one(real):
    takes, bank, jaw, cal, rec = real
    assert rec.warnings == ()
    assert 6.5 < cal.marker_extent < 6.8 and cal.fit_residual > 0
    for name, take in takes.items():
        assert check_extent(fm.marker_extent(take, cal.alignment.markers),
                            cal.marker_extent) is None, name
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            got = fm.reconstruct(take.frames(0, 200), cal)
        assert got.warnings == () and np.asarray(got.valid).all(), name


@pytest.mark.real_data
def test_a_take_in_the_wrong_unit_is_refused(real):
    takes, bank, jaw, cal, rec = real
    cheeks = takes["Cheeks"].frames(0, 200)
    with pytest.raises(fm.TakeUnitsError, match=r"take: its markers span 0.0065.*1/10[01][0-9] "
                       r"of the calibration take's 6.6.*metres read as millimetres: load it with "
                       r"file_units='m'"):
        fm.reconstruct(_scaled(cheeks, 1e-3), cal)
    with pytest.raises(fm.TakeUnitsError, match="millimetres read as centimetres.*'mm'"):
        fm.reconstruct(_scaled(cheeks, 10), cal)
    with pytest.warns(UserWarning, match="another performer") as rec_w:
        got = fm.reconstruct(_scaled(cheeks, 2.5), cal)
    # a face 2.5 times as large: warned about, and so is the residual it gives
    assert len(got.warnings) == 2 and "2.478 times the calibration take's" in got.warnings[0]
    assert "median marker residual" in got.warnings[1]
    assert got.report()["warnings"] == list(got.warnings)
    assert [str(w.message) for w in rec_w if "another" in str(w.message)] == list(got.warnings)


@pytest.mark.real_data
def test_absurd_residual_is_warned_about(real):
    takes, bank, jaw, cal, rec = real
    tight = cal._replace(fit_residual=cal.fit_residual / 100)
    with pytest.warns(UserWarning, match="median marker residual .* times the calibration"):
        got = fm.reconstruct(jaw, tight)
    assert any("median marker residual" in w for w in got.report()["warnings"])
    assert rec.report()["warnings"] == []


@pytest.mark.real_data
def test_calibration_file_keeps_the_extent_and_old_files_load(real, tmp_path):
    takes, bank, jaw, cal, rec = real
    path = tmp_path / "cal.npz"
    fm.save_calibration(cal, path)
    back = fm.load_calibration(path)
    assert back.marker_extent == pytest.approx(cal.marker_extent, rel=1e-12)
    assert back.fit_residual == pytest.approx(cal.fit_residual, rel=1e-12)
    assert "marker extent 6.6" in back.describe()
    # a file written before the checks: no "take" member in meta.json
    z = dict(np.load(path))
    meta = json.loads(bytes(z["meta.json"]).decode())
    del meta["take"]
    z["meta.json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "old.npz", **z)
    old = fm.load_calibration(tmp_path / "old.npz")
    assert old.fit_residual is None
    assert old.marker_extent == pytest.approx(cal.marker_extent, rel=0.05)  # the reference's
    with pytest.raises(fm.TakeUnitsError, match="metres read as millimetres"):
        fm.reconstruct(_scaled(jaw, 1e-3), old)


@pytest.mark.real_data
def test_cli_metres_labelled_mm(real, tmp_path, capsys):
    takes, bank, jaw, cal, rec = real
    cal_path = tmp_path / "cal.npz"
    fm.save_calibration(cal, cal_path)
    bad = tmp_path / "metres.c3d"
    fm.save_c3d(_scaled(jaw, 1e-3), bad, units="mm")  # metres' numbers, POINT:UNITS mm
    out = tmp_path / "m.npz"
    capsys.readouterr()
    assert main(["reconstruct", str(bad), "--calibration", str(cal_path), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "metres.c3d: error: take: its markers span" in err
    assert "metres read as millimetres" in err and "--file-units m" in err
    assert not out.exists()
    assert main(["reconstruct", str(bad), "--calibration", str(cal_path), "--file-units", "m",
                 "-o", str(out)]) == 0
    np.testing.assert_allclose(np.asarray(fm.load_animation(out).coefficients),
                               np.asarray(rec.animation.coefficients), atol=1e-4)


@pytest.mark.real_data
def test_live_replay_matches_prefixed_labels(real):
    from facemocap_jax.live.replay import ReplaySource

    takes, bank, jaw, cal, rec = real
    markers = tuple(cal.alignment.markers)
    with pytest.warns(UserWarning, match="'Anna:'"):
        src = ReplaySource(_relabel(jaw.frames(0, 3), "Anna:"), markers, speed=1000.0)
    got = src.recv(1.0)[0].markers
    np.testing.assert_array_equal(got, np.asarray(jaw.positions)[0, list(jaw.index(markers))])
    with pytest.raises(ValueError, match="replay: the take lacks markers of the calibration: "
                                         "missing 'ForeHead_M'"):
        ReplaySource(jaw.select([n for n in jaw.names if n != "ForeHead_M"]), markers)
