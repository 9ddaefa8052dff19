"""Tests for facemocap_jax.markers: normalize_markers, fit_rigid, select_reference_frame,
scale_factor. References: scipy.spatial.transform.Rotation.align_vectors, numpy."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import tol
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import facemocap_jax as fm
from facemocap_jax import markers as mk

# Fixed shapes keep the number of compilations small.
T, M = 16, 10
RIGID = ("r0", "r1", "r2", "r3")
NOSE = "nose"
NAMES = RIGID + (NOSE,) + tuple(f"m{i}" for i in range(M - len(RIGID) - 1))


def _face(rng):
    return rng.normal(scale=5.0, size=(M, 3)) + np.array([0.0, 0.0, 10.0])


def _rigid_take(rng, *, expression=0.3, angle=1.0, drop=True):
    """Ground truth (T, M, 3) in the reference pose and a take moved by random rigid motions.

    Markers 0-4 (rigid + nose) are rigid; the others move by a random expression. Frame 0 is
    the reference and is not moved. Some non-rigid markers and, in some frames, one rigid
    marker are dropped (NaN).
    """
    face = _face(rng)
    truth = np.repeat(face[None], T, axis=0)
    truth[:, 5:] += expression * rng.normal(size=(T, M - 5, 3))
    truth[0] = face
    rot = Rotation.from_rotvec(angle * rng.normal(size=(T, 3)))
    rmat = rot.as_matrix()
    rmat[0] = np.eye(3)
    trans = rng.normal(scale=3.0, size=(T, 3))
    trans[0] = 0
    pos = np.einsum("tij,tmj->tmi", rmat, truth) + trans[:, None]
    if drop:
        pos[1:, 5:][rng.uniform(size=(T - 1, M - 5)) < 0.2] = np.nan
        for t in range(2, T, 3):
            pos[t, rng.integers(0, 4)] = np.nan
    truth = np.where(np.isnan(pos), np.nan, truth)
    return pos, truth, rmat


def _align_vectors(cur, ref):
    """scipy reference: rotation of the present rigid markers of one frame onto the reference."""
    ok = ~np.isnan(cur).any(-1) & ~np.isnan(ref).any(-1)
    a, b = cur[ok], ref[ok]
    r, _ = Rotation.align_vectors(b - b.mean(0), a - a.mean(0))
    return r.as_matrix()


# ------------------------------------------------------------------------------------------
# normalize_markers: rigid motion removal against ground truth and scipy


@pytest.mark.slow
@settings(max_examples=15)
@given(seed=st.integers(0, 2**31 - 1), rule=st.sampled_from(["nose", "rigid"]))
def test_rigid_motion_removed_float64(x64, seed, rule):
    rng = np.random.default_rng(seed)
    pos, truth, _ = _rigid_take(rng)
    take = fm.MarkerTake(pos, NAMES, 60.0)
    out = fm.normalize_markers(take, rigid=RIGID, nose=NOSE, translation=rule)
    assert out.stabilized.dtype == np.float64
    assert bool(np.all(out.valid))
    st_ = np.asarray(out.stabilized)
    assert np.array_equal(np.isnan(st_), np.isnan(truth))
    np.testing.assert_allclose(st_, truth, atol=1e-10, rtol=0)
    assert float(np.nanmax(out.residual)) < 1e-10
    ref = pos[0, :4]
    for t in range(T):
        np.testing.assert_allclose(out.rotation[t], _align_vectors(pos[t, :4], ref), atol=1e-10)
    # stabilized = R x + t exactly as documented
    recon = np.einsum("tij,tmj->tmi", np.asarray(out.rotation), pos) + np.asarray(
        out.translation)[:, None]
    np.testing.assert_allclose(recon, st_, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.motion), st_ - st_[0][None], atol=1e-12)


def test_rigid_motion_removed(dtype):
    rng = np.random.default_rng(3)
    pos, truth, rmat = _rigid_take(rng)
    take = fm.MarkerTake(pos.astype(dtype), NAMES, 60.0)
    for rule in ("nose", "rigid"):
        out = fm.normalize_markers(take, rigid=RIGID, nose=NOSE, translation=rule)
        for arr in (out.stabilized, out.motion, out.rotation, out.translation, out.residual):
            assert arr.dtype == dtype
        assert out.status.dtype == np.int32 and out.valid.dtype == bool
        np.testing.assert_allclose(out.stabilized, truth, atol=tol(dtype, 2e-4, 1e-10))
        R = np.asarray(out.rotation, np.float64)
        np.testing.assert_allclose(np.einsum("tji,tjk->tik", R, R),
                                   np.broadcast_to(np.eye(3), (T, 3, 3)),
                                   atol=tol(dtype, 1e-6, 1e-13))
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=tol(dtype, 1e-6, 1e-13))
        # the rotation undoes the applied one
        np.testing.assert_allclose(np.einsum("tij,tjk->tik", R, rmat),
                                   np.broadcast_to(np.eye(3), (T, 3, 3)),
                                   atol=tol(dtype, 1e-5, 1e-10))
        assert np.all(np.asarray(out.motion)[0][~np.isnan(pos[0]).any(-1)] == 0)


@pytest.mark.slow
def test_weighted_fit_matches_scipy(x64):
    """fit_rigid with general weights against scipy align_vectors(weights=...)."""
    rng = np.random.default_rng(7)
    B, K = T, 4
    a = rng.normal(size=(B, K, 3))
    rot = Rotation.random(B, random_state=8)
    b = np.einsum("bij,bkj->bki", rot.as_matrix(), a) + rng.normal(size=(B, 1, 3))
    b += 0.05 * rng.normal(size=b.shape)  # not an exact fit
    w = rng.uniform(0.1, 2.0, size=(B, K))
    w[:, 0] = 0.0  # missing marker
    a[:, 0] = np.nan
    fit = fm.fit_rigid(a, b, w)
    for i in range(B):
        keep = w[i] > 0
        ai, bi, wi = a[i][keep], b[i][keep], w[i][keep]
        ca, cb = np.average(ai, 0, wi), np.average(bi, 0, wi)
        r, _ = Rotation.align_vectors(bi - cb, ai - ca, weights=wi)
        np.testing.assert_allclose(fit.rotation[i], r.as_matrix(), atol=1e-10)
        np.testing.assert_allclose(fit.translation[i], cb - r.as_matrix() @ ca, atol=1e-10)
        d = ai @ r.as_matrix().T + (cb - r.as_matrix() @ ca) - bi
        rms = np.sqrt(np.sum(wi * np.sum(d * d, -1)) / wi.sum())
        np.testing.assert_allclose(fit.rms[i], rms, rtol=1e-9)
    assert bool(np.all(fit.valid))
    for x, y in zip(fit, jax.jit(fm.fit_rigid)(a, b, w)):  # jit(f) == f
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-12)


@pytest.mark.slow
def test_jit_equals_nojit(dtype):
    rng = np.random.default_rng(11)
    pos, _, _ = _rigid_take(rng)
    take = fm.MarkerTake(pos.astype(dtype), NAMES, 60.0)

    def f(tk):
        # max_gap=0: the gap bridging runs on concrete input only (after the kernel)
        return tuple(fm.normalize_markers(tk, rigid=RIGID, nose=NOSE, reference_frame=2,
                                          max_gap=0)[:7])

    eager = f(take)
    jitted = jax.jit(f)(take)
    for x, y in zip(eager, jitted):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=tol(dtype, 1e-5, 1e-12))


@pytest.mark.slow
def test_vmap_equals_loop(x64):
    rng = np.random.default_rng(12)
    takes = np.stack([_rigid_take(rng, drop=False)[0] for _ in range(3)])

    def f(p):
        tk = fm.MarkerTake(p, NAMES, 60.0)
        return tuple(fm.normalize_markers(tk, rigid=RIGID, nose=NOSE)[:7])

    batched = jax.vmap(f)(takes)
    for i in range(3):
        for x, y in zip(batched, f(takes[i])):
            np.testing.assert_allclose(np.asarray(x)[i], np.asarray(y), atol=1e-12)
    # per-frame normalize == per-frame fit_rigid (rigid rule) looped over frames
    pos, _, _ = _rigid_take(rng)
    out = fm.normalize_markers(fm.MarkerTake(pos, NAMES, 60.0), rigid=RIGID,
                               translation="rigid")
    for t in range(T):
        fit = fm.fit_rigid(pos[t, :4], pos[0, :4])
        np.testing.assert_allclose(out.rotation[t], fit.rotation, atol=1e-12)
        np.testing.assert_allclose(out.translation[t], fit.translation, atol=1e-12)
        np.testing.assert_allclose(out.residual[t], fit.rms, atol=1e-12)


def test_reference_frame_is_traced():
    rng = np.random.default_rng(13)
    pos, _, _ = _rigid_take(rng, drop=False)
    take = fm.MarkerTake(pos.astype(np.float32), NAMES, 60.0)
    fm.normalize_markers(take, rigid=RIGID, nose=NOSE, reference_frame=0)
    # the jitted kernel's traces, and the programs kept by _export (one per signature)
    n0 = (mk._normalize_kernel._cache_size(), len(mk._normalize_kernel._calls))
    out = fm.normalize_markers(take, rigid=RIGID, nose=NOSE, reference_frame=5)
    assert (mk._normalize_kernel._cache_size(), len(mk._normalize_kernel._calls)) == n0
    assert out.reference_frame == 5
    assert float(np.abs(np.asarray(out.motion)[5]).max()) == 0.0
    np.testing.assert_allclose(out.rotation[5], np.eye(3), atol=1e-6)


def test_real_noise_residual(x64):
    """Non-rigid noise on the rigid markers: the residual equals scipy's RMS after alignment."""
    rng = np.random.default_rng(14)
    pos, _, _ = _rigid_take(rng, drop=False)
    pos[:, :4] += 0.05 * rng.normal(size=(T, 4, 3))
    out = fm.normalize_markers(fm.MarkerTake(pos, NAMES, 60.0), rigid=RIGID,
                               translation="rigid")
    for t in range(T):
        R = _align_vectors(pos[t, :4], pos[0, :4])
        a, b = pos[t, :4], pos[0, :4]
        d = (a - a.mean(0)) @ R.T + b.mean(0) - b
        np.testing.assert_allclose(out.residual[t], np.sqrt(np.mean(np.sum(d * d, -1))),
                                   rtol=1e-9, atol=1e-13)
    assert float(out.residual[0]) == 0.0 and float(np.min(np.asarray(out.residual)[1:])) > 0.01


# ------------------------------------------------------------------------------------------
# missing markers, degenerate frames, reflections, bad input


def test_invalid_frames_flagged():
    rng = np.random.default_rng(21)
    pos, truth, _ = _rigid_take(rng, drop=False)
    pos = pos.astype(np.float32)
    pos[3, [0, 1]] = np.nan          # only 2 rigid markers left
    pos[4, :4] = np.nan              # none left
    pos[5, :4] = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]])  # collinear
    pos[6, 4] = np.nan               # nose tip missing
    before = pos.copy()
    take = fm.MarkerTake(pos, NAMES, 60.0)
    out = fm.normalize_markers(take, rigid=RIGID, nose=NOSE, max_gap=0)
    np.testing.assert_array_equal(pos, before)  # input untouched
    status = np.asarray(out.status)
    assert status[3] == fm.Status.too_few_rigid and status[4] == fm.Status.too_few_rigid
    assert status[5] == fm.Status.collinear_rigid and status[6] == fm.Status.no_nose
    good = np.ones(T, bool)
    good[[3, 4, 5, 6]] = False
    np.testing.assert_array_equal(np.asarray(out.valid), good)
    for t in (3, 4, 5, 6):
        assert np.all(np.isnan(np.asarray(out.stabilized)[t]))
        assert np.all(np.isnan(np.asarray(out.motion)[t]))
        assert np.isnan(float(out.residual[t]))
        np.testing.assert_array_equal(np.asarray(out.rotation)[t], np.eye(3))
        np.testing.assert_array_equal(np.asarray(out.translation)[t], 0)
    # valid frames are finite and correct; only missing markers are NaN
    st_ = np.asarray(out.stabilized)[good]
    assert not np.isnan(st_).any()
    np.testing.assert_allclose(st_, truth[good], atol=2e-4)
    # with the rigid rule the missing nose tip does not matter
    out_r = fm.normalize_markers(take, rigid=RIGID, nose=NOSE, translation="rigid", max_gap=0)
    assert bool(out_r.valid[6]) and int(out_r.status[6]) == fm.Status.ok
    # 3 of 4 rigid markers are enough
    pos2 = before.copy()
    pos2[7, 0] = np.nan
    out2 = fm.normalize_markers(fm.MarkerTake(pos2, NAMES, 60.0), rigid=RIGID, nose=NOSE)
    assert bool(out2.valid[7])
    np.testing.assert_allclose(np.asarray(out2.stabilized)[7, 1:], truth[7, 1:], atol=2e-4)


def test_reflection_gives_proper_rotation(x64):
    """A mirrored frame: the best orthogonal map is a reflection; we return scipy's rotation."""
    rng = np.random.default_rng(22)
    pos, _, _ = _rigid_take(rng, drop=False)
    mirror = np.diag([-1.0, 1.0, 1.0])
    pos[1:] = pos[1:] @ mirror.T
    out = fm.normalize_markers(fm.MarkerTake(pos, NAMES, 60.0), rigid=RIGID,
                               translation="rigid")
    R = np.asarray(out.rotation)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    for t in range(1, T):
        np.testing.assert_allclose(R[t], _align_vectors(pos[t, :4], pos[0, :4]), atol=1e-9)
    assert bool(np.all(out.valid)) and float(np.min(np.asarray(out.residual)[1:])) > 0.1
    # three markers (always coplanar): the mirrored triangle is congruent to the original by a
    # proper rotation (180 degrees about an in-plane axis), so that rotation fits exactly
    w = np.ones((T, 4))
    w[:, 3] = 0.0
    out3 = fm.fit_rigid(pos[:, :4], np.broadcast_to(pos[0, :4], (T, 4, 3)), w)
    np.testing.assert_allclose(np.linalg.det(np.asarray(out3.rotation)), 1.0, atol=1e-12)
    for t in range(1, T):
        np.testing.assert_allclose(out3.rotation[t], _align_vectors(pos[t, :3], pos[0, :3]),
                                   atol=1e-9)
    assert float(np.max(np.asarray(out3.rms))) < 1e-9


def test_bad_input():
    rng = np.random.default_rng(23)
    pos, _, _ = _rigid_take(rng, drop=False)
    pos = pos.astype(np.float32)
    take = fm.MarkerTake(pos, NAMES, 60.0)
    with pytest.raises(ValueError,
                       match=r"not in the take: missing 'bogus'; the take has 10 labels: 'r0'"):
        fm.normalize_markers(take, rigid=("r0", "r1", "bogus"), nose=NOSE)
    with pytest.raises(ValueError, match="nose marker 'bogus'"):
        fm.normalize_markers(take, rigid=RIGID, nose="bogus")
    with pytest.raises(ValueError, match="nose must name"):
        fm.normalize_markers(take, rigid=RIGID, nose=None)
    fm.normalize_markers(take, rigid=RIGID, nose=None, translation="rigid")  # fine
    with pytest.raises(ValueError, match="at least 3"):
        fm.normalize_markers(take, rigid=("r0", "r1"), nose=NOSE)
    with pytest.raises(ValueError, match="translation must be one of"):
        fm.normalize_markers(take, rigid=RIGID, nose=NOSE, translation="kabsch")
    with pytest.raises(ValueError, match=r"reference_frame must be in \[0, 16\), got 16"):
        fm.normalize_markers(take, rigid=RIGID, nose=NOSE, reference_frame=T)
    with pytest.raises(ValueError, match="take must be a MarkerTake"):
        fm.normalize_markers(pos, rigid=RIGID, nose=NOSE)
    bad = pos.copy()
    bad[0, [0, 1]] = np.nan
    with pytest.raises(ValueError, match="reference_frame 0 is not valid: only 2 of its 4"):
        fm.normalize_markers(fm.MarkerTake(bad, NAMES, 60.0), rigid=RIGID, nose=NOSE)
    bad = pos.copy()
    bad[0, :4] = np.arange(4)[:, None] * np.ones(3)
    with pytest.raises(ValueError, match="collinear"):
        fm.normalize_markers(fm.MarkerTake(bad, NAMES, 60.0), rigid=RIGID, nose=NOSE)
    bad = pos.copy()
    bad[0, 4] = np.nan
    with pytest.raises(ValueError, match="nose tip 'nose' is missing"):
        fm.normalize_markers(fm.MarkerTake(bad, NAMES, 60.0), rigid=RIGID, nose=NOSE)
    with pytest.raises(ValueError, match="target must have shape"):
        fm.fit_rigid(pos[:, :4], pos[:, :3])
    with pytest.raises(ValueError, match="source must have shape"):
        fm.fit_rigid(pos[0, 0], pos[0, 0])


# ------------------------------------------------------------------------------------------
# select_reference_frame


def test_select_reference_frame_finds_rest():
    rng = np.random.default_rng(31)
    face = _face(rng)
    n, rest = T, 11
    truth = np.repeat(face[None], n, axis=0)
    truth[:, 5:] += 0.1 * rng.normal(size=(n, M - 5, 3))
    truth[rest] = face
    rot = Rotation.from_rotvec(0.3 * rng.normal(size=(n, 3))).as_matrix()
    pos = np.einsum("tij,tmj->tmi", rot, truth) + rng.normal(size=(n, 1, 3))
    pos = np.concatenate([pos, pos[:10] + 3.0])  # frames after the window must not matter
    take = fm.MarkerTake(pos.astype(np.float32), NAMES, 10.0)
    assert fm.select_reference_frame(take, rigid=RIGID, window=1.6) == rest
    pos[0, :2] = np.nan  # first frame invalid: another provisional reference is used
    take = fm.MarkerTake(pos.astype(np.float32), NAMES, 10.0)
    assert fm.select_reference_frame(take, rigid=RIGID, window=1.6) == rest
    with pytest.raises(ValueError, match="window must be finite and > 0"):
        fm.select_reference_frame(take, rigid=RIGID, window=0)
    bad = pos.copy()
    bad[:, :2] = np.nan
    with pytest.raises(ValueError, match="no valid frame"):
        fm.select_reference_frame(fm.MarkerTake(bad, NAMES, 10.0), rigid=RIGID)


# ------------------------------------------------------------------------------------------
# scale_factor


def test_scale_factor_hand_computation(dtype):
    rng = np.random.default_rng(41)
    a = rng.normal(size=(8, 3)).astype(dtype)
    b = rng.normal(size=(8, 3)).astype(dtype)
    pairs = np.array([[0, 1], [2, 5], [7, 3]])
    expect = np.mean([np.linalg.norm(b[i].astype(float) - b[j]) /
                      np.linalg.norm(a[i].astype(float) - a[j]) for i, j in pairs])
    s = fm.scale_factor(a, b, pairs)
    assert s.shape == () and s.dtype == dtype
    np.testing.assert_allclose(float(s), expect, rtol=tol(dtype, 1e-6, 1e-14))
    # jit == nojit
    np.testing.assert_allclose(float(jax.jit(lambda x, y: fm.scale_factor(x, y, pairs))(a, b)),
                               float(s),
                               rtol=tol(dtype, 1e-6, 1e-14))


def test_scale_factor_properties(x64):
    rng = np.random.default_rng(42)
    names = ("3.7", "3.12", "8.3", "8.4", "9.15", "9.3", "2.1", "x")
    mocap = rng.normal(scale=4.0, size=(8, 3))
    s_true = 1.7
    model = s_true * mocap
    # pairs=None uses the MPEG-4 SCALE_PAIRS by name
    S = fm.scale_factor(mocap, model, names=names)
    np.testing.assert_allclose(float(S), s_true, rtol=1e-14)
    S_inv = fm.scale_factor(model, mocap, names=names)
    np.testing.assert_allclose(float(S_inv), 1 / s_true, rtol=1e-14)
    np.testing.assert_allclose(float(S_inv) * model, mocap, rtol=1e-13)
    # invariant to a rigid motion of either side
    R = Rotation.random(random_state=3).as_matrix()
    moved = mocap @ R.T + np.array([1.0, -2.0, 5.0])
    np.testing.assert_allclose(float(fm.scale_factor(moved, model, names=names)), s_true,
                               rtol=1e-13)
    by_name = fm.scale_factor(mocap, 2 * mocap, [("3.7", "x"), ("2.1", "8.3")], names=names)
    np.testing.assert_allclose(float(by_name), 2.0, rtol=1e-14)


def test_scale_factor_bad_input():
    rng = np.random.default_rng(43)
    a = rng.normal(size=(5, 3)).astype(np.float32)
    b = rng.normal(size=(5, 3)).astype(np.float32)
    with pytest.raises(ValueError, match="names is required"):
        fm.scale_factor(a, b)
    with pytest.raises(ValueError, match=r"pair names \['nope'\] are not in names"):
        fm.scale_factor(a, b, [("a", "nope")], names=tuple("abcde"))
    with pytest.raises(ValueError, match="zero distance"):
        fm.scale_factor(a, b, [[0, 1], [2, 2]])
    nan = a.copy()
    nan[3] = np.nan
    with pytest.raises(ValueError, match=r"NaN in rows \[3\]"):
        fm.scale_factor(nan, b, [[0, 3]])
    fm.scale_factor(nan, b, [[0, 1]])  # unused NaN row is fine
    with pytest.raises(ValueError, match=r"indices in \[0, 5\)"):
        fm.scale_factor(a, b, [[0, 5]])
    with pytest.raises(ValueError, match="model_neutral must have shape"):
        fm.scale_factor(a, b[:4], [[0, 1]])
    with pytest.raises(ValueError, match="pairs must have shape"):
        fm.scale_factor(a, b, [0, 1])


# ------------------------------------------------------------------------------------------
# real data: AnimFace takes


ANIMFACE_RIGID = fm.mpeg4.ANIMFACE_RIGID
ANIMFACE_NOSE = fm.mpeg4.ANIMFACE_NOSE


ANIMFACE_TAKES = ("Cheeks", "Eyebrows", "Jaw")


@pytest.fixture(scope="module")
def animface_results(data_dir):
    """Normalize every AnimFace take with both rules and a data-picked reference frame.

    The takes are padded with missing (NaN) frames to the longest one, so that one compiled
    kernel serves all three (the padding must come back flagged invalid).
    """
    loaded = {n: np.load(data_dir / "mocap" / f"animface_{n}MoCap.npz") for n in ANIMFACE_TAKES}
    t_max = max(d["markers"].shape[0] for d in loaded.values())
    results = {}
    for name, d in loaded.items():
        pos = d["markers"]
        n = pos.shape[0]
        padded = np.concatenate([pos, np.full((t_max - n,) + pos.shape[1:], np.nan, pos.dtype)])
        take = fm.MarkerTake(padded, [str(s) for s in d["marker_names"]], float(d["frame_rate"]))
        ref = fm.select_reference_frame(take, rigid=ANIMFACE_RIGID)
        outs = {rule: fm.normalize_markers(take, rigid=ANIMFACE_RIGID, nose=ANIMFACE_NOSE,
                                           reference_frame=ref, translation=rule)
                for rule in ("rigid", "nose")}
        results[name] = (take, n, ref, outs)
    return results


@pytest.mark.slow
@pytest.mark.parametrize("name", ANIMFACE_TAKES)
def test_animface_residuals(animface_results, name):
    take, n, ref, outs = animface_results[name]
    assert 0 <= ref < int(1.5 * take.rate)
    res = {}
    for rule, out in outs.items():
        assert bool(np.all(out.valid[:n])) and not bool(np.any(out.valid[n:]))
        assert np.all(np.asarray(out.status)[n:] == fm.Status.too_few_rigid)
        r_mm = 10.0 * np.asarray(out.residual[:n], np.float64)
        res[rule] = (np.sqrt(np.mean(r_mm ** 2)), r_mm.mean(), np.percentile(r_mm, 95))
        print(f"{name} ref={ref} {rule}: rms {res[rule][0]:.2f} mm, mean {res[rule][1]:.2f}, "
              f"p95 {res[rule][2]:.2f}")
        # the stabilized head barely moves: rigid markers stay within 2 cm of the reference
        rig = np.asarray(out.stabilized[:n])[:, [take.index(m) for m in ANIMFACE_RIGID]]
        assert float(np.abs(rig - rig[ref][None]).max()) < 2.0
    # README: 0.25-1.4 mm RMS (rigid rule), 1.3-3.4 mm (nose rule)
    assert 0.1 < res["rigid"][0] < 2.5
    assert 0.8 < res["nose"][0] < 5.0
    assert res["nose"][0] > res["rigid"][0]


def test_synthetic_take_head_motion():
    """fm.datasets.synthetic_take: known head motion on a jig, expressions on the face."""
    syn = fm.datasets.synthetic_take(n_frames=T, seed=5, missing=0.1)
    take = syn.take
    out = fm.normalize_markers(take, translation="rigid", max_gap=0)  # rigid = HEAD_MARKERS
    R_true = np.asarray(syn.rotations, np.float64)
    jig = np.asarray(take.valid)[:, [take.index(n) for n in fm.mpeg4.HEAD_MARKERS]].all(1)
    assert 0 < jig.sum() < T  # some frames lost a jig marker
    np.testing.assert_array_equal(np.asarray(out.valid), jig)
    np.testing.assert_array_equal(np.asarray(out.status)[~jig], fm.Status.too_few_rigid)
    v = jig
    np.testing.assert_allclose(np.einsum("tij,tjk->tik", np.asarray(out.rotation, np.float64),
                                         R_true)[v], np.broadcast_to(np.eye(3), (v.sum(), 3, 3)),
                               atol=1e-5)
    idx = np.asarray([syn.face.feature_vertices[n] for n in take.names])
    truth = np.asarray(syn.dense, np.float64)[:, idx][v]
    st_ = np.asarray(out.stabilized, np.float64)[v]
    ok = ~np.isnan(st_)
    assert np.array_equal(ok, ~np.isnan(np.asarray(take.positions)[v]))
    assert np.all(np.isnan(np.asarray(out.stabilized)[~v]))
    np.testing.assert_allclose(st_[ok], truth[ok], atol=2e-4)
    assert float(np.nanmax(out.residual)) < 1e-4
    # the nose rule rotates the same way; it differs only by the nose tip's own motion
    out_n = fm.normalize_markers(take, max_gap=0)  # HEAD_MARKERS, NOSE_TIP, translation="nose"
    np.testing.assert_allclose(out_n.rotation[out_n.valid], out.rotation[out_n.valid],
                               atol=1e-6)


def test_head_pose_interpolated_across_short_gaps():
    """Short gaps of the rigid markers: slerp/linear head pose, status interpolated, valid; long gaps and
    gaps at the ends stay invalid."""
    syn = fm.datasets.synthetic_take(n_frames=200, seed=7, noise=0.0)
    pos = np.asarray(syn.take.positions).copy()
    jig = [syn.take.index(n) for n in fm.mpeg4.HEAD_MARKERS]
    pos[50:56, jig[0]] = np.nan        # 6 frames = 0.1 s at 60 Hz: bridged
    pos[100:130, jig[1]] = np.nan      # 30 frames = 0.5 s: too long
    pos[195:, jig[2]] = np.nan         # at the end: never extrapolated
    take = fm.MarkerTake(pos, syn.take.names, syn.take.rate)
    out = fm.normalize_markers(take, translation="rigid")
    status = np.asarray(out.status)
    np.testing.assert_array_equal(status[50:56], fm.Status.interpolated)
    assert np.asarray(out.valid)[50:56].all()
    assert (status[100:130] == fm.Status.too_few_rigid).all() and (status[195:] == fm.Status.too_few_rigid).all()
    # the interpolated pose is close to the truth (the synthetic head moves smoothly)
    R_true = np.asarray(syn.rotations, np.float64)[50:56]
    err = np.einsum("tij,tjk->tik", np.asarray(out.rotation, np.float64)[50:56], R_true)
    ang = np.degrees(np.arccos(np.clip((np.trace(err, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 0.5, ang
    full = fm.normalize_markers(syn.take, translation="rigid")
    e = np.linalg.norm(np.asarray(out.stabilized)[50:56] - np.asarray(full.stabilized)[50:56],
                       axis=-1)
    assert np.nanmax(e) < 0.05  # cm
    off = fm.normalize_markers(take, translation="rigid", max_gap=0)
    assert (np.asarray(off.status)[50:56] == fm.Status.too_few_rigid).all()
    with pytest.raises(ValueError, match="max_gap"):
        fm.normalize_markers(take, translation="rigid", max_gap=-1)


# ------------------------------------------------------------------------------------------
# select_neutral_frame (the databank-aware reference frame)


def test_select_neutral_frame_finds_a_short_neutral_at_the_start():
    from facemocap_jax.neutral import select_neutral_frame

    # Frame 0 is the true neutral, then the performance ramps up within 0.2 s: the rest-pose
    # rule (median of the first 1.5 s) lands on an expressive frame; the databank rule does not.
    face = fm.datasets.synthetic_face()
    fp = fm.feature_points(fm.databank_from_synthetic(face))
    for seed, n in [(0, 120), (1, 600)]:
        st = fm.datasets.synthetic_take(n_frames=n, seed=seed, face=face, weights="convex",
                                        noise=0.01)
        w = np.asarray(st.weights).sum(1)
        old = fm.select_reference_frame(st.take)
        new = select_neutral_frame(st.take, fp.neutral, fp.names)
        assert w[old] > 0.5 and w[new] < 0.05
        assert fm.select_reference_frame(st.take, neutral=fp.neutral, names=fp.names) == new
        # a long take: only max_frames candidates (the start, then evenly spaced frames)
        assert select_neutral_frame(st.take, fp.neutral, fp.names, max_frames=50) == new
    # margin: a take at rest at its start keeps the rest-pose frame unless clearly beaten
    assert select_neutral_frame(st.take, fp.neutral, fp.names, margin=0.999) == old
    with pytest.raises(ValueError, match="margin must be in"):
        select_neutral_frame(st.take, fp.neutral, fp.names, margin=1.0)
    with pytest.raises(ValueError, match="neutral must have shape"):
        select_neutral_frame(st.take, np.zeros((3, 3)), fp.names)
    with pytest.raises(ValueError, match="at least 4 markers"):
        select_neutral_frame(st.take, fp.neutral[:3], fp.names[:3])
    with pytest.raises(ValueError, match="neutral and names go together"):
        fm.select_reference_frame(st.take, neutral=fp.neutral)


def _frame_ok_reference(pts, tol):
    """The per-frame check as it was written before the batched one (the reference)."""
    p = pts[~np.isnan(pts).any(-1)].astype(np.float64)
    if len(p) < 3:
        return False
    p = p - p.mean(0)
    c = p.T @ p
    tr = np.trace(c)
    i2 = 0.5 * (tr * tr - np.sum(c * c))
    return not (tr <= 0 or i2 / (tr * tr) <= tol)


@given(seed=st.integers(0, 10_000), r=st.integers(1, 6))
@settings(max_examples=30, deadline=None)
def test_batched_frame_check_equals_the_per_frame_one(seed, r):
    from facemocap_jax.markers import _frames_ok, _numpy_frame_ok

    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(40, r, 3))
    pts[rng.random((40, r)) < 0.25] = np.nan  # missing markers
    line = rng.normal(size=3)
    pts[::5] = np.arange(r)[None, :, None] * line + 1e-9 * rng.normal(size=(8, r, 3))  # collinear
    pts[::7] = pts[::7, :1]  # all at one point
    got = _frames_ok(pts, 1e-6)
    want = np.array([_frame_ok_reference(p, 1e-6) for p in pts])
    np.testing.assert_array_equal(got, want)
    assert [bool(_numpy_frame_ok(p, 1e-6)[0]) for p in pts] == want.tolist()


def _gate_reference(x):
    """The implausible-sample gate's statistics as first written: np.median and np.percentile
    over the float64 sampled points (the reference of the faster markers._gate)."""
    from facemocap_jax._memory import finite_points, point_distances

    step = max(1, -(-x.shape[0] // mk._ROBUST_FRAMES))
    xs = x[::step]
    oks = finite_points(xs)
    if not oks.any():
        xs, oks = x, finite_points(x)
        if not oks.any():
            return None
    pts = xs[oks].astype(np.float64)
    c = np.median(pts, axis=0)
    extent = float(np.percentile(point_distances(pts[None], c)[0], 90))
    return c, mk.IMPLAUSIBLE_EXTENT * extent + 1.0


@given(seed=st.integers(0, 10_000), frames=st.integers(1, 5000), markers=st.integers(1, 12),
       f64=st.booleans(), kind=st.sampled_from(["plain", "gaps", "far", "ties", "sparse"]))
@settings(max_examples=40, deadline=None)
def test_gate_statistics_equal_median_and_percentile(seed, frames, markers, f64, kind):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(frames, markers, 3)) * 10.0 ** rng.uniform(-3, 3)
    if kind == "ties":
        x = np.round(x)
    if kind in ("gaps", "far", "sparse"):
        x[rng.random((frames, markers)) < (0.995 if kind == "sparse" else 0.3)] = np.nan
    if kind == "far":
        x[rng.random((frames, markers)) < 0.01] = 1e30
        x[rng.random((frames, markers)) < 0.01, 1] = np.inf
    x = x.astype(np.float64 if f64 else np.float32)
    want, got = _gate_reference(x), mk._gate(x)
    if want is None:
        assert got is None
        return
    np.testing.assert_array_equal(got[0], want[0])  # bit-identical: same flagged samples
    assert got[1] == want[1]
    np.testing.assert_array_equal(mk.implausible_samples(x), mk._host_far(x, *want))
