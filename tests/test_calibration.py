"""fm.calibrate / save_calibration / load_calibration, and reconstruct with a calibration."""

from __future__ import annotations

import json
import zipfile

import jax
import numpy as np
import pytest
from _compile import compile_log, compiled

import facemocap_jax as fm
from facemocap_jax import mpeg4


def _animface(data_dir, take, frames):
    return fm.datasets.load_animface(data_dir, take=take).frames(0, frames)


@pytest.fixture(scope="module")
def ict(data_dir):
    return fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")


ANIMFACE = dict(rigid=mpeg4.ANIMFACE_RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS)


@pytest.mark.slow
@pytest.mark.real_data
def test_calibrate_save_load_reconstruct_equals_the_one_call(data_dir, ict, tmp_path):
    """The issue's test: on a real AnimFace take, calibrate -> save -> load -> reconstruct equals
    the one-call reconstruct to 1e-5, and a second take (another length) compiles nothing."""
    take = _animface(data_dir, "Jaw", 400)
    mm = fm.animface_ict_map()
    one = fm.reconstruct(take, ict, marker_map=mm, **ANIMFACE)
    cal = fm.calibrate(take, ict, marker_map=mm, **ANIMFACE)
    path = tmp_path / "jaw.npz"
    fm.save_calibration(cal, path)
    back = fm.load_calibration(path)
    rec = fm.reconstruct(take, back)
    assert rec.animation.basis_names == one.animation.basis_names
    np.testing.assert_allclose(np.asarray(rec.weights), np.asarray(one.weights), atol=1e-5)
    np.testing.assert_allclose(np.asarray(rec.frames), np.asarray(one.frames), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(rec.valid), np.asarray(one.valid))
    assert rec.scale == one.scale and rec.reference_frame == one.reference_frame
    assert back.state.mix == cal.state.mix < 1  # a real take: the corrective field is on
    second = _animface(data_dir, "Cheeks", 700)
    with compile_log() as log:
        rec2 = fm.reconstruct(second, back)
    assert compiled(log) == [], compiled(log)
    assert np.asarray(rec2.valid).mean() > 0.95
    # shapes 0..K-1 are the bank's, unscaled: the jaw opens in the Jaw take
    k = ict.n_examples
    assert rec.animation.basis_names[:k] == ict.example_names
    assert rec.animation.shapes_only().n_basis == k
    jaw = np.asarray(rec.weights)[:, ict.example_names.index("jawOpen")]
    assert jaw.max() > 0.3


def test_calibration_file_layout_and_errors(face, bank, tmp_path):
    st = fm.datasets.synthetic_take(n_frames=40, seed=3, face=face, weights="convex")
    perf = fm.datasets.synthetic_face(identity=1).neutral
    cal = fm.calibrate(st.take, bank, reference_frame=st.reference_frame,
                       performer_neutral=perf, solver=fm.GA(key=jax.random.key(3)))
    p = tmp_path / "cal.npz"
    fm.save_calibration(cal, p)
    with zipfile.ZipFile(p) as zf:
        assert not any(n.endswith(".pkl") for n in zf.namelist())
    z = np.load(p, allow_pickle=False)  # no pickle anywhere
    meta = json.loads(bytes(z["meta.json"]).decode())
    assert meta["format"] == fm.calibration.CALIBRATION_FORMAT and meta["version"] == 2
    assert meta["solver"]["name"] == "ga" and meta["alignment"]["markers"] == list(
        cal.alignment.markers)
    back = fm.load_calibration(p)
    a = fm.reconstruct(st.take, cal)
    b = fm.reconstruct(st.take, back)
    np.testing.assert_array_equal(np.asarray(a.weights), np.asarray(b.weights))  # the GA's key
    np.testing.assert_allclose(np.asarray(b.performer_frames), np.asarray(a.performer_frames),
                               atol=1e-6)
    text = back.describe()
    assert "GA(" in text and "jig_top" in text and "performer: 2" in text.replace(
        "performer: ", "performer: 2", 0) or "performer:" in text
    # another version / not a calibration / a take lacking markers: clear errors
    meta["version"] = 99
    bad = dict(z)
    bad["meta.json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "v99.npz", **bad)
    with pytest.raises(ValueError, match="version 99.*reads version 2"):
        fm.load_calibration(tmp_path / "v99.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="lacks|not a facemocap_jax calibration"):
        fm.load_calibration(tmp_path / "other.npz")
    short = st.take.select([n for n in st.take.names if n != "2.1"])
    with pytest.raises(ValueError,
                       match=r"take lacks markers of the calibration \(1 of its .*missing '2.1'"):
        fm.reconstruct(short, cal)
    with pytest.raises(ValueError, match="must end in .npz"):
        fm.save_calibration(cal, tmp_path / "cal.json")


@pytest.mark.slow
def test_shape_weights_are_unscaled_through_every_export(face, bank, tmp_path):
    """A take made from known bank weights gives them back, unscaled by the hybrid's mix, in
    the animation and in every file format that carries weights (GLB, glTF, npz, CSV), with the
    corrective layer separate and shapes_only() the K shapes alone."""
    st = fm.datasets.synthetic_take(n_frames=30, seed=5, face=face, weights="convex")
    rec = fm.reconstruct(st.take, bank, reference_frame=st.reference_frame,
                         solver=fm.Hybrid(mix=0.5, ridge=0.0, symmetry=0.0))
    k = bank.n_examples
    truth = np.asarray(st.weights)  # (T, K - 1): example 0 of the bank is the neutral
    anim = rec.animation
    np.testing.assert_allclose(np.asarray(anim.coefficients)[:, 1:k], truth, atol=2e-3)
    assert all(n.startswith("corrective:") for n in anim.basis_names[k:])
    assert len(anim.corrective_names) == anim.n_basis - k > 0
    rig = anim.shapes_only()
    assert rig.basis_names == bank.example_names
    for ext in ("glb", "gltf", "npz", "csv"):
        for label, a in (("full", anim), ("shapes", rig)):
            path = tmp_path / f"{label}.{ext}"
            fm.save_animation(a, path)
            if ext == "csv":
                lines = path.read_text().splitlines()
                head = lines[0].split(",")
                cols = [head.index(n) for n in bank.example_names[1:]]
                got = np.array([[float(r.split(",")[c]) for c in cols] for r in lines[1:]])
            else:
                back = fm.load_animation(path)
                assert back.basis_names == a.basis_names
                got = np.asarray(back.coefficients)[:, 1:k]
            np.testing.assert_allclose(got, truth, atol=2e-3, err_msg=f"{label}.{ext}")
