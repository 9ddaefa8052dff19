"""End-to-end: synthetic take with known head motion and weights -> reconstruct -> ground truth."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import facemocap_jax as fm
from facemocap_jax import datasets, mpeg4


def _take(face, **kw):
    kw.setdefault("weights", "convex")
    return datasets.synthetic_take(n_frames=40, seed=3, face=face, **kw)


@pytest.mark.parametrize("nose", [mpeg4.NOSE_TIP, None])
def test_exact_take_is_reconstructed_exactly_by_lsq(face, bank, nose):
    st = _take(face, head_motion=True)
    rec = fm.reconstruct(st.take, bank, solver=fm.LSQ(constraint="convex"),
                         reference_frame=st.reference_frame, nose=nose)
    assert np.asarray(rec.valid).all()
    assert rec.scale == pytest.approx(1.0, abs=1e-5)
    # The take's markers are the bank's feature points under head motion: exact targets.
    fv = np.asarray(bank.feature_idx)
    np.testing.assert_allclose(np.asarray(rec.targets), np.asarray(st.dense)[:, fv], atol=2e-4)
    err = np.linalg.norm(np.asarray(rec.frames) - np.asarray(st.dense), axis=-1)
    assert err.max() < 5e-3  # cm, float32
    # Weights: the bank's example 0 is the neutral, then the expressions in the take's order.
    np.testing.assert_allclose(np.asarray(rec.weights)[:, 1:], np.asarray(st.weights), atol=2e-3)


@pytest.mark.slow
def test_head_rotation_is_the_takes_head_motion_in_databank_axes(face, bank, tmp_path):
    st = _take(face, head_motion=True)
    # captured in a turned volume: the head's rotation still comes out in the bank's axes
    vol = Rotation.from_rotvec([0.2, 0.9, -0.3]).as_matrix()
    pos = np.einsum("ij,tmj->tmi", vol, np.asarray(st.take.positions, np.float64)) + 5.0
    take = fm.MarkerTake(pos.astype(np.float32), st.take.names, st.take.rate)
    rec = fm.reconstruct(take, bank, solver=fm.LSQ(), reference_frame=st.reference_frame)
    head = np.asarray(rec.animation.head_rotation)
    truth = np.asarray(st.rotations)  # markers = R @ p + t in the bank's head frame
    assert head.shape == (take.n_frames, 3, 3)
    angle = Rotation.from_matrix(truth).magnitude()
    assert angle.max() > 0.1  # the take really turns the head
    err = (Rotation.from_matrix(head) * Rotation.from_matrix(truth).inv()).magnitude()
    assert err.max() < 1e-3  # radians (float32)
    # kept by slice and shapes_only, and through npz
    np.testing.assert_array_equal(np.asarray(rec.animation.slice(3, 9).head_rotation), head[3:9])
    path = tmp_path / "a.npz"
    fm.save_animation(rec.animation, path)
    np.testing.assert_array_equal(np.asarray(fm.load_animation(path).head_rotation), head)
    # a short gap of the rigid markers: the head pose is interpolated across it; with no
    # bridging (max_gap=0) the frame is invalid and holds the identity
    bad = np.array(pos, np.float32)
    bad[5][list(take.index(list(mpeg4.HEAD_MARKERS)))] = np.nan
    bad_take = fm.MarkerTake(bad, take.names, take.rate)
    h2 = np.asarray(fm.reconstruct(bad_take, rec.calibration).animation.head_rotation)
    keep = np.arange(take.n_frames) != 5
    np.testing.assert_allclose(h2[keep], head[keep], atol=1e-6)
    assert (Rotation.from_matrix(h2[5]) * Rotation.from_matrix(truth[5]).inv()).magnitude() < 0.01
    rec3 = fm.reconstruct(bad_take, bank, solver=fm.LSQ(), reference_frame=st.reference_frame,
                          max_gap=0.0)
    assert not bool(rec3.valid[5])
    np.testing.assert_allclose(np.asarray(rec3.animation.head_rotation)[5], np.eye(3), atol=1e-7)


@pytest.mark.slow
def test_ga_is_worse_than_lsq_but_bounded(face, bank):
    st = _take(face)
    key = jax.random.key(0)
    ga = fm.reconstruct(st.take, bank, solver=fm.GA(key=key), reference_frame=0)
    lsq = fm.reconstruct(st.take, bank, solver=fm.LSQ(), reference_frame=0)
    e_ga = np.sqrt(np.mean((np.asarray(ga.frames) - np.asarray(st.dense)) ** 2))
    e_lsq = np.sqrt(np.mean((np.asarray(lsq.frames) - np.asarray(st.dense)) ** 2))
    assert e_lsq < 1e-3 < e_ga
    # The paper's weak GA still lands within a few mm of the truth on this small bank.
    assert e_ga < 0.3
    # Same key, same answer.
    ga2 = fm.reconstruct(st.take, bank, solver=fm.GA(key=key), reference_frame=0)
    np.testing.assert_array_equal(np.asarray(ga.weights), np.asarray(ga2.weights))


def test_scale_and_misaligned_axes_are_recovered(face, bank):
    st = _take(face, head_motion=False)
    # The same performance captured in millimetres in a turned capture volume.
    rot = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    pos = np.einsum("ij,tmj->tmi", rot, np.asarray(st.take.positions, dtype=np.float64)) * 10.0
    take = fm.MarkerTake(positions=pos.astype(np.float32), names=st.take.names, rate=60.0)
    rec = fm.reconstruct(take, bank, solver=fm.LSQ(), reference_frame=0)
    assert rec.scale == pytest.approx(0.1, rel=1e-4)
    # a scale given to the calibration is used as is
    forced = fm.reconstruct(take, fm.calibrate(take, bank, solver=fm.LSQ(), reference_frame=0,
                                               scale=0.1))
    np.testing.assert_allclose(np.asarray(forced.weights), np.asarray(rec.weights), atol=1e-3)
    np.testing.assert_allclose(np.asarray(rec.rotation) @ rot, np.eye(3), atol=1e-4)
    err = np.linalg.norm(np.asarray(rec.frames) - np.asarray(st.dense), axis=-1)
    assert err.max() < 5e-3


def test_missing_markers_flag_frames_not_nan(face, bank):
    st = _take(face, missing=0.1, noise=0.01)
    rec = fm.reconstruct(st.take, bank, solver=fm.LSQ(), reference_frame=0)
    valid = np.asarray(rec.valid)
    jig = np.asarray(st.take.positions)[:, [st.take.index(n) for n in mpeg4.HEAD_MARKERS]]
    lost_jig = np.isnan(jig).any(axis=(1, 2))
    assert lost_jig.any()
    # Frames that lost a jig marker: head pose interpolated across short gaps (status interpolated,
    # valid), flagged otherwise.
    interp = np.asarray(rec.normalize_status) == fm.Status.interpolated
    nose = np.isnan(np.asarray(st.take.positions)[:, st.take.index(mpeg4.NOSE_TIP)]).any(-1)
    assert interp[lost_jig].any() and not interp[~(lost_jig | nose)].any()
    assert valid[interp].all() and not valid[lost_jig & ~interp].any()
    assert np.isfinite(np.asarray(rec.frames)[valid]).all()
    err = np.linalg.norm(np.asarray(rec.frames) - np.asarray(st.dense), axis=-1)[valid]
    assert np.sqrt(np.mean(err**2)) < 0.05  # cm: 0.1 mm noise, 10 % missing


def test_performer_cloning_shapes(face, bank):
    st = _take(face)
    performer = datasets.synthetic_face(identity=1)
    rec = fm.reconstruct(st.take, bank, solver=fm.LSQ(), reference_frame=0,
                         performer_neutral=performer.neutral)
    out = np.asarray(rec.performer_frames)
    assert out.shape == (st.take.n_frames, performer.neutral.n_vertices, 3)
    truth = np.asarray(performer.shape(st.weights))
    assert np.sqrt(np.mean(np.sum((out - truth) ** 2, -1))) < 0.05  # cm


def test_bad_input(face, bank):
    st = _take(face)
    with pytest.raises(ValueError, match="key"):
        fm.reconstruct(st.take, bank, solver=fm.GA())
    with pytest.raises(ValueError, match="solver"):
        fm.reconstruct(st.take, bank, solver="simplex")
    with pytest.raises(ValueError, match=r"fm.GA\(\.\.\.\)"):  # the old string API: a hint
        fm.reconstruct(st.take, bank, solver="ga")
    small = st.take.select(st.take.names[:2] + mpeg4.HEAD_MARKERS)
    with pytest.raises(ValueError, match="at least 3"):
        fm.reconstruct(small, bank, solver=fm.LSQ())
    cal = fm.calibrate(st.take, bank, solver=fm.LSQ(), reference_frame=0)
    with pytest.raises(ValueError, match="rigid: fixed by the calibration"):
        fm.reconstruct(st.take, cal, rigid=mpeg4.HEAD_MARKERS)
    with pytest.raises(ValueError, match="source must be"):
        fm.reconstruct(st.take, "bank.npz")


@pytest.mark.slow
def test_take_with_fewer_markers_than_the_databank(face, bank):
    """Feature points without a marker are left out of the fit, not an error."""
    st = _take(face)
    keep = [n for n in st.take.names if n not in ("5.1", "5.2", "5.3", "5.4", "2.13", "2.14")]
    rec = fm.reconstruct(st.take.select(keep), bank, solver=fm.LSQ(), reference_frame=0)
    missing = [bank.feature_names.index(n) for n in ("5.1", "5.2", "2.13")]
    assert np.isnan(np.asarray(rec.targets)[:, missing]).all()
    assert np.asarray(rec.valid).all()
    # the same as a databank that only has the markers the take has
    sub = [n for n in mpeg4.DEFAULT_MARKERS if n in keep]
    small = fm.databank_from_synthetic(face, feature_names=sub)
    ref = fm.reconstruct(st.take.select(keep), small, solver=fm.LSQ(), reference_frame=0)
    cols = [bank.feature_names.index(n) for n in sub]
    np.testing.assert_allclose(np.asarray(rec.targets)[:, cols], np.asarray(ref.targets),
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(rec.fitness), np.asarray(ref.fitness), atol=1e-5)
    # float32, weakly determined directions (the fitness agrees to 1e-5 above: both optimal):
    # the blends agree to 0.1 mm (measured 78 micrometres, the zeroed rows of the absent
    # markers change the summation order of the solver's products)
    np.testing.assert_allclose(np.asarray(rec.frames), np.asarray(ref.frames), atol=1e-2)
    assert rec.scale == pytest.approx(ref.scale, rel=1e-6)


@pytest.mark.slow
def test_real_animface_take_on_the_ict_bank(data_dir):
    """AnimFace Jaw take (real markers, no jig) -> ICT 53-shape bank, end to end."""
    take = fm.datasets.load_animface(data_dir, take="Jaw").frames(0, 600)
    take = mpeg4.animface_to_mpeg4(take, keep=mpeg4.ANIMFACE_RIGID)
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    rec = fm.reconstruct(take, bank, rigid=mpeg4.ANIMFACE_RIGID,
                         reference_frame="auto", solver=fm.LSQ(constraint="box"))
    valid = np.asarray(rec.valid)
    assert valid.all()
    assert 0.5 < rec.scale < 1.0  # AnimFace's face is larger than ICT's (eye ring 11.6 cm vs 8.9)
    fit = np.asarray(rec.fitness)[valid]           # cm, over the markers the take has
    motion = np.asarray(rec.targets) - np.asarray(rec.targets)[rec.reference_frame][None]
    motion_rms = np.sqrt(np.nanmean(np.sum(motion ** 2, -1), axis=1))
    open_mouth = motion_rms > 0.5                  # frames with the jaw clearly open
    assert open_mouth.sum() > 50
    # the blend follows the real jaw motion: fit error well below the motion it explains
    assert np.median(fit[open_mouth] / motion_rms[open_mouth]) < 0.5
    w = np.asarray(rec.weights)
    jaw = bank.example_names.index("jawOpen")
    assert w[open_mouth, jaw].mean() > 3 * w[~open_mouth, jaw].mean()


def test_auto_reference_uses_the_databank_neutral(face):
    # Frame 0 is the neutral, then the performance: "auto" (align_take's databank rule) finds
    # the neutral where the rest-pose rule picks an expressive frame, and the dense error is
    # that of the true reference.
    bank = fm.databank_from_synthetic(face)
    st = datasets.synthetic_take(n_frames=120, seed=0, face=face, weights="convex", noise=0.02)
    old = fm.select_reference_frame(st.take)

    def err(ref):
        rec = fm.reconstruct(st.take, bank, solver=fm.LSQ(), reference_frame=ref)
        d = np.asarray(rec.frames) - np.asarray(st.dense)
        return rec, np.sqrt(np.mean(np.sum(d[np.asarray(rec.valid)] ** 2, -1)))

    rec, e_auto = err("auto")
    assert np.asarray(st.weights)[rec.reference_frame].sum() < 0.05
    assert np.asarray(st.weights)[old].sum() > 0.5
    _, e0 = err(0)
    _, e_old = err(old)
    assert e_auto < 1.1 * e0 < e_old


def test_ga_one_example_bank_says_two_are_needed(face, bank):
    one = fm.Databank(bank.neutral, bank.examples[:1], bank.faces, bank.feature_idx,
                      bank.feature_names, bank.example_names[:1])
    t = np.asarray(bank.examples)[:1, np.asarray(bank.feature_idx)]
    with pytest.raises(ValueError, match="at least 2 examples"):
        fm.ga_blend(one, t, key=jax.random.key(0))


@pytest.mark.parametrize("seed", range(4))
def test_align_to_databank_matches_scipy_kabsch(seed):
    # The rotation onto the databank (host Kabsch, no compiled program) against scipy's
    # align_vectors on the centred point sets, with a missing marker and a mirrored cloud
    # (a best-fit reflection must never be returned).
    rng = np.random.default_rng(seed)
    model = rng.normal(size=(20, 3)) * [3.0, 2.0, 1.0]
    rot = Rotation.random(random_state=seed)
    mocap = rot.apply(model) * 0.7 + rng.normal(size=3) + rng.normal(scale=0.01, size=model.shape)
    mocap[5] = np.nan
    ok = np.isfinite(mocap).all(1)
    ref, _ = Rotation.align_vectors(model[ok] - model[ok].mean(0), mocap[ok] - mocap[ok].mean(0))
    got = fm.align_to_databank(mocap, model)
    np.testing.assert_allclose(got, ref.as_matrix(), atol=1e-9)
    assert np.linalg.det(fm.align_to_databank(mocap * [-1, 1, 1], model)) == pytest.approx(1.0)
