"""The per-performer corrective (corrective.py): a motion the bank lacks, learned on one take,
explains another take driven by it; an exact bank gets a negligible corrective; the calibration
carries it (save/load, CLI); ARKit export ignores the new shapes."""

from __future__ import annotations

import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import datasets
from facemocap_jax.corrective import PERFORMER_PREFIX

HIDDEN = "lip_pucker"


@pytest.fixture(scope="module")
def hidden(face):
    """The synthetic face's bank without one expression; two takes driven by all of them."""
    names = face.expression_names
    keep = np.asarray([i for i, n in enumerate(names) if n != HIDDEN])
    small = face._replace(expressions=face.expressions[keep],
                          expression_names=tuple(names[i] for i in keep))
    bank = fm.databank_from_synthetic(small, feature_names=fm.mpeg4.DEFAULT_MARKERS)
    a = datasets.synthetic_take(n_frames=120, seed=1, face=face, noise=0.01)
    b = datasets.synthetic_take(n_frames=120, seed=2, face=face, noise=0.01)
    learned = fm.learn_corrective(a.take, bank, rank=1, reference_frame=0)
    return bank, a, b, learned


@pytest.mark.slow
def test_the_missing_motion_is_learned_and_predicts_held_out_markers(face, hidden):
    bank, _, b, learned = hidden
    aug = learned.databank
    assert aug.n_examples == bank.n_examples + 2
    assert aug.example_names[:bank.n_examples] == bank.example_names
    assert aug.example_names[bank.n_examples:] == ("performer:pc0+", "performer:pc0-")
    # one direction explains nearly all of what the bank leaves; the residual drops to about
    # the noise (0.01 cm per coordinate: 0.017 RMS per marker)
    assert learned.explained[0] > 0.95
    assert learned.residual_rms[0] > 0.05 and learned.residual_rms[1] < 0.025
    # the direction is the hidden shape's delta at the markers, up to what the bank spans
    fv = np.asarray([face.feature_vertices[n] for n in fm.mpeg4.DEFAULT_MARKERS])
    hid = np.asarray(face.deltas, np.float64)[list(face.expression_names).index(HIDDEN)][fv]
    span = (np.asarray(bank.examples, np.float64) - np.asarray(bank.neutral)[None])[:, fv]
    a = span.reshape(span.shape[0], -1).T
    perp = hid.ravel() - a @ np.linalg.lstsq(a, hid.ravel(), rcond=None)[0]
    d = learned.directions[0].ravel()
    assert abs(d @ perp) / np.linalg.norm(perp) > 0.85  # 0.89 measured
    # held out on another take driven by the same hidden shape: markers the solve never saw
    # are predicted from the corrective's values there
    kw = dict(methods=["hybrid"], reference_frame=0, step=3)
    plain = fm.evaluate(b.take, bank, **kw).summary()["hybrid"]["rms_mm"]
    got = fm.evaluate(b.take, aug, **kw).summary()["hybrid"]["rms_mm"]
    assert plain > 1.0
    assert got < 0.4 * plain and got < 0.5


@pytest.mark.slow
def test_dense_shapes_read_at_the_markers_are_the_directions(hidden):
    bank, a, _, learned = hidden
    fp = fm.feature_points(learned.databank)
    k = bank.n_examples
    d = np.asarray(fp.deltas, np.float64)[k:]  # (2, M, 3): +, -
    unit = learned.directions[0]
    plus = np.sum(d[0] * unit)
    minus = np.sum(d[1] * unit)
    assert plus > 0 > minus
    np.testing.assert_allclose(d[0], plus * unit, atol=1e-5)
    np.testing.assert_allclose(d[1], minus * unit, atol=1e-5)
    # the thin-plate extension moves the face between the markers too, smoothly: no vertex
    # moves much more than the largest marker
    dense = np.asarray(learned.databank.examples[k:]) - np.asarray(bank.neutral)[None]
    top = np.linalg.norm(d, axis=-1).max()
    assert np.linalg.norm(dense, axis=-1).max() < 3 * top
    assert np.count_nonzero(np.linalg.norm(dense[0], axis=-1) > 0.05 * top) > 3 * unit.shape[0]
    np.testing.assert_array_equal(np.asarray(learned.databank.neutral), np.asarray(bank.neutral))


def test_surface_point_map_reads_back_exactly(hidden):
    # markers on surface points (barycentric), not vertices: the dense shape read through the
    # map is still the direction (the hidden fixture's bank and take: its programs are compiled)
    bank, a, _, _ = hidden
    rng = np.random.default_rng(3)
    faces = np.asarray(bank.faces)
    neutral = np.asarray(bank.neutral, np.float64)
    ids, ws = [], []
    for v in np.asarray(bank.feature_idx):
        f = faces[np.flatnonzero((faces == v).any(1))[0]]
        w = rng.dirichlet(np.ones(3))
        ids.append(f)
        ws.append(w)
    mm = fm.MarkerMap(bank.feature_names, np.asarray(ids, np.int32), np.asarray(ws),
                      np.zeros(len(ids)))
    c = fm.learn_corrective(a.take, bank, rank=1, marker_map=mm, reference_frame=0)
    d = np.asarray(fm.feature_points(c.databank, mm).deltas, np.float64)[bank.n_examples:]
    u = c.directions[0]
    for j in range(2):
        np.testing.assert_allclose(d[j], np.sum(d[j] * u) * u, atol=1e-5)
    # read at the vertices instead, the shape is not the direction: the map's points count
    at_vertex = np.asarray(fm.feature_points(c.databank).deltas, np.float64)[bank.n_examples]
    assert np.abs(at_vertex - np.sum(d[0] * u) * u).max() > 1e-3
    assert c.explained[0] > 0.5 and np.linalg.norm(neutral) > 0


@pytest.mark.slow
def test_a_bank_that_explains_the_take_gets_a_negligible_corrective(face, bank):
    take = datasets.synthetic_take(n_frames=80, seed=5, face=face, noise=0.0)
    c = fm.learn_corrective(take.take, bank, rank=2, reference_frame=0)
    assert c.databank.example_names[-4:] == ("performer:pc0+", "performer:pc0-",
                                             "performer:pc1+", "performer:pc1-")
    assert c.directions.shape == (2, bank.n_features, 3)
    d = np.asarray(c.databank.examples[bank.n_examples:]) - np.asarray(bank.neutral)[None]
    typical = np.abs(np.asarray(bank.examples) - np.asarray(bank.neutral)[None]).max()
    assert c.residual_rms[0] < 1e-3
    assert np.abs(d).max() < 1e-3 * typical


def test_shapes_kind_corrects_a_shape_that_moves_differently(face):
    # the performer's jaw_open moves the lips like the bank's jaw_open plus half a pucker: the
    # bank given has the plain jaw_open; kind="shapes" learns the difference on the shape itself
    names = list(face.expression_names)
    j, p = names.index("jaw_open"), names.index("lip_pucker")
    keep = np.asarray([i for i in range(len(names)) if i != p])
    deltas = np.asarray(face.deltas)
    performer = deltas.copy()
    performer[j] = deltas[j] + 0.5 * deltas[p]
    given = face._replace(expressions=face.expressions[keep],
                          expression_names=tuple(names[i] for i in keep))
    performer = performer[keep]  # the performer's take moves only the bank's expressions
    perf_face = given._replace(expressions=np.asarray(face.neutral.vertices)[None] + performer)
    bank = fm.databank_from_synthetic(given, feature_names=fm.mpeg4.DEFAULT_MARKERS)
    a = datasets.synthetic_take(n_frames=120, seed=1, face=perf_face, noise=0.01)
    c = fm.learn_corrective(a.take, bank, rank=1, reference_frame=0, kind="shapes")
    assert c.databank.example_names == bank.example_names  # no new shape
    assert c.mix.shape == (bank.n_examples, 1)
    # the correction sits on jaw_open (its row of mix dominates)
    jaw = list(bank.example_names).index("jaw_open")
    assert np.abs(c.mix[jaw, 0]) > 5 * np.delete(np.abs(c.mix[:, 0]), jaw).max()
    assert c.residual_rms[1] < 0.6 * c.residual_rms[0] and c.residual_rms[1] < 0.025  # noise
    fv = np.asarray([face.feature_vertices[n] for n in fm.mpeg4.DEFAULT_MARKERS])
    got = np.asarray(fm.feature_points(c.databank).deltas)[jaw]
    want = performer[list(given.expression_names).index("jaw_open")][fv]
    before = np.asarray(fm.feature_points(bank).deltas)[jaw]
    assert np.linalg.norm(got - want) < 0.65 * np.linalg.norm(before - want)
    with pytest.raises(ValueError, match="kind"):
        fm.learn_corrective(a.take, bank, kind="nope")
    with pytest.raises(ValueError, match="K = 10 shapes"):
        fm.learn_corrective(a.take, bank, kind="shapes", rank=11)


def test_bad_arguments_raise_before_any_work(face, bank, hidden):
    take = datasets.synthetic_take(n_frames=20, seed=6, face=face).take
    for rank, want in ((0, "rank"), (-1, "rank"), (1.5, "rank"), ("2", "rank"), (True, "rank"),
                       (bank.n_features + 1, "rank must be <= min")):
        with pytest.raises(ValueError, match=want):
            fm.learn_corrective(take, bank, rank=rank)
    with pytest.raises(ValueError, match="frames - 1 = 19"):
        fm.learn_corrective(take, bank, rank=20)
    with pytest.raises(ValueError, match="take must be"):
        fm.learn_corrective(np.zeros((3, 4, 3)), bank)
    with pytest.raises(ValueError, match="databank must be"):
        fm.learn_corrective(take, face)
    with pytest.raises(ValueError, match="marker_map must be"):
        fm.learn_corrective(take, bank, marker_map={"2.1": 3})
    with pytest.raises(ValueError, match="iterations"):
        fm.learn_corrective(take, bank, iterations=0)
    with pytest.raises(ValueError, match="already holds a performer corrective"):
        fm.learn_corrective(take, hidden[3].databank)
    with pytest.raises(ValueError, match="rigid"):  # take / bank mismatch: markers not in it
        fm.learn_corrective(take, bank, rigid=["nope", "nada", "nix"])
    for bad in (0, True, 1.5, "1"):
        with pytest.raises(ValueError, match="corrective"):
            fm.calibrate(take, bank, corrective=bad)
    with pytest.raises(ValueError, match="corrective must be <= min"):
        fm.calibrate(take, bank, corrective=40)


def test_calibration_carries_the_corrective_and_round_trips(hidden, tmp_path):
    bank, a, b, learned = hidden
    cal = fm.calibrate(a.take, bank, corrective=1, reference_frame=0)
    assert cal.n_shapes == bank.n_examples + 2 and cal.n_performer == 2
    assert cal.features.example_names[-2:] == ("performer:pc0+", "performer:pc0-")
    np.testing.assert_allclose(np.asarray(cal.features.deltas)[-2:],
                               np.asarray(fm.feature_points(learned.databank).deltas)[-2:],
                               atol=1e-6)
    assert "per-performer corrective" in cal.describe()
    path = tmp_path / "cal.npz"
    fm.save_calibration(cal, path)
    got = fm.load_calibration(path)
    assert got.basis_names == cal.basis_names and got.n_performer == 2
    np.testing.assert_array_equal(np.asarray(got.basis), np.asarray(cal.basis))
    r0 = fm.reconstruct(b.take, cal)
    r1 = fm.reconstruct(b.take, got)
    np.testing.assert_allclose(np.asarray(r1.animation.coefficients),
                               np.asarray(r0.animation.coefficients), atol=1e-6)
    # the performer shapes are bank shapes: kept by shapes_only, and they fit the other take
    assert "performer:pc0+" in r0.animation.shapes_only().basis_names
    plain = fm.reconstruct(b.take, fm.calibrate(a.take, bank, reference_frame=0))
    assert np.nanmean(np.asarray(r0.fitness)) < 0.3 * np.nanmean(np.asarray(plain.fitness))


@pytest.mark.slow
def test_refine_first_then_the_corrective_with_the_refined_map(hidden, monkeypatch):
    # calibrate(refine="markers", corrective=r): the corrective is learned with the map the
    # refinement returns (the refinement itself is tested in test_refine.py; stubbed here)
    from facemocap_jax import calibration

    bank, a, _, _ = hidden
    names = bank.feature_names
    ids = np.asarray(bank.feature_idx)
    faces = np.asarray(bank.faces)
    tri = np.asarray([faces[np.flatnonzero((faces == v).any(1))[0]] for v in ids], np.int32)
    moved = fm.MarkerMap(names, tri, np.full((len(ids), 3), 1 / 3), np.zeros(len(ids)))
    seen = []

    def refined(take, databank, marker_map, **kw):
        seen.append(marker_map)
        return moved

    monkeypatch.setattr(calibration, "_refined_map", refined)
    cal = fm.calibrate(a.take, bank, refine="markers", corrective=1, reference_frame=0,
                       solver=fm.Hybrid(mix=1.0))
    assert seen == [None]
    want = fm.learn_corrective(a.take, bank, rank=1, marker_map=moved, reference_frame=0)
    np.testing.assert_allclose(np.asarray(cal.features.deltas)[-2:],
                               np.asarray(fm.feature_points(want.databank, moved).deltas)[-2:],
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(cal.features.neutral),
                               np.asarray(moved.positions(bank.neutral)), atol=1e-6)


def test_arkit_export_ignores_performer_shapes():
    rng = np.random.default_rng(0)
    names = tuple(fm.arkit.NAMES) + ("performer:pc0+", "performer:pc0-")
    w = rng.uniform(0, 1, (5, len(names)))
    anim = fm.Animation(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]]),
                        np.zeros((len(names), 3, 3), np.float32), w.astype(np.float32), 30.0,
                        basis_names=names)
    curves = anim.to_arkit()
    np.testing.assert_allclose(curves.values, w[:, :52], atol=1e-6)
    assert not any(n.startswith(PERFORMER_PREFIX) for n in curves.names)


@pytest.mark.slow
def test_cli_calibrate_corrective_is_the_api(hidden, tmp_path, capsys):
    from facemocap_jax.cli import main

    bank, a, _, _ = hidden
    # the CLI's synthetic bank is the full face: the take is explained, the corrective is
    # learned all the same and saved with the calibration
    c3d = tmp_path / "rom.c3d"
    fm.save_c3d(a.take, c3d)
    out = tmp_path / "cal.npz"
    assert main(["calibrate", str(c3d), "--reference", "0", "--corrective", "2",
                 "-o", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    got = fm.load_calibration(out)
    full = fm.databank_from_synthetic(feature_names=fm.mpeg4.DEFAULT_MARKERS)
    api = fm.calibrate(fm.load_c3d(c3d), full, reference_frame=0, corrective=2)
    assert got.basis_names == api.basis_names and got.n_performer == 4
    np.testing.assert_allclose(np.asarray(got.features.deltas), np.asarray(api.features.deltas),
                               atol=1e-6)
    assert main(["calibrate", str(c3d), "--corrective", "0", "-o", str(out)]) == 2
    assert "corrective" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.real_data
def test_ict_bank_with_a_corrective_still_exports_arkit(data_dir):
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    take = fm.datasets.load_animface(data_dir, take="Jaw").frames(0, 400)
    kw = dict(marker_map=fm.animface_ict_map(), rigid=fm.mpeg4.ANIMFACE_RIGID,
              scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    c = fm.learn_corrective(take, bank, rank=2, **kw)
    assert c.databank.n_examples == 57
    assert c.residual_rms[1] < 0.9 * c.residual_rms[0]
    rec = fm.reconstruct(take, c.databank, solver=fm.LSQ(constraint="box"), **kw)
    curves = rec.animation.to_arkit()
    assert curves.values.shape == (400, 52)
    # the curves are the ICT shapes' weights, the performer shapes' columns left out
    jaw = list(curves.names).index("jawOpen")
    col = list(rec.animation.basis_names).index("jawOpen")
    np.testing.assert_allclose(curves.values[:, jaw],
                               np.clip(np.asarray(rec.animation.coefficients)[:, col], 0, 1),
                               atol=1e-6)
