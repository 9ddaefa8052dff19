"""Tests for facemocap_jax.retarget (expression cloning, Noh & Neumann 2001)."""

from __future__ import annotations

import json
import warnings

import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from conftest import REPO, tol
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import RBFInterpolator
from scipy.spatial.transform import Rotation

import facemocap_jax as fm
from facemocap_jax import retarget as rt

# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------

def _surface(u, v):
    return 0.35 * np.exp(-2.0 * (u ** 2 + v ** 2)) + 0.06 * np.sin(3.0 * u) * np.cos(2.0 * v)


def _grid(n=14, jitter=0.0, seed=0):
    """A bumpy height-field patch (a stand-in for a face), (n*n, 3) float64 and faces."""
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    if jitter:
        rng = np.random.default_rng(seed)
        step = 2.0 / (n - 1)
        inner = (np.abs(u) < 1) & (np.abs(v) < 1)
        u = u + inner * rng.uniform(-jitter, jitter, u.shape) * step
        v = v + inner * rng.uniform(-jitter, jitter, v.shape) * step
    verts = np.stack([u.ravel(), v.ravel(), _surface(u, v).ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return verts, faces


def _motion_field(p, t=0.0):
    """A smooth motion field (so interpolated motion is well defined)."""
    return 0.05 * np.stack([np.sin(2 * p[:, 1] + t), np.cos(1.5 * p[:, 0] - t),
                            0.5 * np.sin(p[:, 0] * p[:, 1] + t)], axis=1)


def _frames(verts, T=3):
    return np.stack([verts + _motion_field(verts, 0.4 * t) for t in range(T)])


def _mesh(v, f, dtype):
    return fm.Mesh(jnp.asarray(v, dtype), f)


def _similarity(seed):
    r = Rotation.random(random_state=seed).as_matrix()
    return r


# ---------------------------------------------------------------------------------------------
# exactness and covariance properties
# ---------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_identity_gives_source_motion_back(dtype):
    v, f = _grid(12, jitter=0.3)
    src = _mesh(v, f, dtype)
    frames = jnp.asarray(_frames(v, 4), dtype)
    out = fm.clone_motion(src, frames, src).frames
    assert out.dtype == np.dtype(dtype)
    np.testing.assert_allclose(np.asarray(out), np.asarray(frames), rtol=0,
                               atol=tol(dtype, 2e-6, 1e-14))
    cmap = fm.clone_map(src, src)
    np.testing.assert_allclose(np.asarray(cmap.matrix), np.broadcast_to(np.eye(3), (len(v), 3, 3)),
                               atol=tol(dtype, 1e-6, 1e-14))
    assert bool(cmap.valid.all())


@pytest.mark.slow
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.2, 5.0),
       shift=st.lists(st.floats(-10, 10), min_size=3, max_size=3))
def test_similarity_target_rotates_and_scales_motion(x64, seed, scale, shift):
    v, f = _grid(10, jitter=0.3, seed=1)
    r = _similarity(seed)
    t = np.asarray(shift)
    frames = _frames(v, 3)
    src = fm.Mesh(v, f)
    tgt = fm.Mesh(scale * v @ r.T + t[None], f)
    out = np.asarray(fm.clone_motion(src, frames, tgt).frames)
    expected = scale * frames @ r.T + t[None, None]
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-11 * max(scale, 1.0) * 10)
    cmap = fm.clone_map(src, tgt)
    np.testing.assert_allclose(np.asarray(cmap.scales), scale, rtol=1e-11)


@pytest.mark.slow
def test_local_frames_are_rotation_covariant(x64):
    v, f = _grid(12, jitter=0.3)
    r = _similarity(3)
    fr, ext, ok = fm.local_frames(fm.Mesh(v, f))
    fr2, ext2, ok2 = fm.local_frames(fm.Mesh(2.0 * v @ r.T, f))
    np.testing.assert_allclose(np.asarray(fr2), np.asarray(fr) @ r.T, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ext2), 2.0 * np.asarray(ext), rtol=1e-12)
    fr = np.asarray(fr)
    # orthonormal, right-handed
    np.testing.assert_allclose(fr @ fr.transpose(0, 2, 1), np.broadcast_to(np.eye(3), fr.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(fr), 1.0, atol=1e-12)
    assert bool(ok.all()) and bool(ok2.all())


@pytest.mark.slow
def test_normals_match_libigl_area_weighted(dtype):
    v, f = _grid(12, jitter=0.4)
    fr, _, _ = fm.local_frames(_mesh(v, f, dtype))
    ref = igl.per_vertex_normals(v, f.astype(np.int64), igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA)
    np.testing.assert_allclose(np.asarray(fr)[:, 2], ref, atol=tol(dtype, 1e-5, 1e-12))


def _numpy_reference_map(v_s, v_t, f, rings=2):
    """Independent numpy implementation of the transfer matrices (same definitions)."""
    def normals(v):
        n = igl.per_vertex_normals(v, f.astype(np.int64), igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    mesh = trimesh.Trimesh(v_t, f, process=False)
    nbrs = [set(x) for x in mesh.vertex_neighbors]
    ring = []
    for i in range(len(v_t)):
        cur = {i}
        for _ in range(rings):
            cur = cur | set().union(*(nbrs[j] for j in cur))
        cur.discard(i)
        ring.append(sorted(cur))
    n_s, n_t = normals(v_s), normals(v_t)
    mats = np.zeros((len(v_t), 3, 3))
    for i, nb in enumerate(ring):
        off_t = v_t[nb] - v_t[i]
        inpl = np.linalg.norm(off_t - (off_t @ n_t[i])[:, None] * n_t[i], axis=1)
        k = int(np.argmax(inpl))

        def frame(v, n):
            d = v[nb[k]] - v[i]
            t = d - d @ n * n
            t /= np.linalg.norm(t)
            return np.stack([t, np.cross(n, t), n])

        fs, ft = frame(v_s, n_s[i]), frame(v_t, n_t[i])
        ls = np.vstack([np.zeros(3), (v_s[nb] - v_s[i]) @ fs.T])
        lt = np.vstack([np.zeros(3), (v_t[nb] - v_t[i]) @ ft.T])
        s = np.ptp(lt, axis=0) / np.ptp(ls, axis=0)
        s[2] = np.sqrt(s[0] * s[1])
        mats[i] = ft.T @ np.diag(s) @ fs
    return mats


@pytest.mark.slow
def test_matrices_match_numpy_reference(x64):
    v_s, f = _grid(9, jitter=0.3, seed=2)
    # a non-similar target: anisotropic stretch + bend
    v_t = v_s * np.array([1.3, 0.9, 1.1])[None]
    v_t[:, 2] += 0.2 * v_t[:, 0] ** 2
    cmap = fm.clone_map(fm.Mesh(v_s, f), fm.Mesh(v_t, f), max_scale_ratio=100.0,
                        averaging_passes=0)
    ref = _numpy_reference_map(v_s, v_t, f)
    np.testing.assert_allclose(np.asarray(cmap.matrix), ref, atol=1e-12)


@pytest.mark.slow
def test_apply_matches_einsum_reference(dtype):
    v_s, f = _grid(10, jitter=0.3)
    v_t = v_s * np.array([1.2, 0.8, 1.0])[None]
    src, tgt = _mesh(v_s, f, dtype), _mesh(v_t, f, dtype)
    frames = jnp.asarray(_frames(v_s, 5), dtype)
    cmap = fm.clone_map(src, tgt)
    out = np.asarray(fm.apply_clone(cmap, frames).frames)
    m = np.asarray(cmap.matrix, np.float64)
    ref = v_t[None] + np.einsum("vij,tvj->tvi", m, np.asarray(frames, np.float64) - v_s[None])
    np.testing.assert_allclose(out, ref, atol=tol(dtype, 5e-6, 1e-13))
    # a non-similar target changes the motion (not a no-op), by a bounded amount
    assert np.abs(out - (v_t[None] + np.asarray(frames) - v_s[None])).max() > 1e-3


@pytest.mark.slow
def test_jit_vmap_single_frame_and_one_trace(dtype):
    v_s, f = _grid(10, jitter=0.3)
    src, tgt = _mesh(v_s, f, dtype), _mesh(1.5 * v_s, f, dtype)
    frames = jnp.asarray(_frames(v_s, 4), dtype)
    cmap = fm.clone_map(src, tgt)
    eager = fm.apply_clone(cmap, frames).frames
    jitted = jax.jit(lambda m, x: fm.apply_clone(m, x).frames)(cmap, frames)
    np.testing.assert_array_equal(np.asarray(jitted), np.asarray(eager))
    vm = jax.vmap(lambda x: fm.apply_clone(cmap, x).frames)(frames)
    loop = np.stack([np.asarray(fm.apply_clone(cmap, fr).frames) for fr in frames])
    np.testing.assert_allclose(np.asarray(vm), loop, atol=tol(dtype, 1e-6, 1e-14))
    np.testing.assert_allclose(np.asarray(eager), loop, atol=tol(dtype, 1e-6, 1e-14))
    assert fm.apply_clone(cmap, frames[0]).frames.shape == (len(v_s), 3)
    # same shapes -> one compilation of the kernel
    before = rt._apply._cache_size()
    fm.apply_clone(cmap, frames + 1.0)
    fm.apply_clone(cmap, frames * 0.5)
    assert rt._apply._cache_size() == before


@pytest.mark.slow
def test_inputs_not_modified(x64):
    v, f = _grid(8)
    frames = _frames(v, 2)
    keep_v, keep_fr = v.copy(), frames.copy()
    fm.clone_motion(fm.Mesh(v, f), frames, fm.Mesh(2 * v, f))
    np.testing.assert_array_equal(v, keep_v)
    np.testing.assert_array_equal(frames, keep_fr)


def test_scale_clamp_bounds_scales(x64):
    v_s, f = _grid(12)
    v_t = v_s.copy()
    # one region blown up 50x along the surface: scales must stay within g * [1/r, r]
    far = np.linalg.norm(v_s[:, :2] - 0.5, axis=1) < 0.3
    v_t[far, :2] = 0.5 + 50.0 * (v_s[far, :2] - 0.5)
    cmap = fm.clone_map(fm.Mesh(v_s, f), fm.Mesh(v_t, f), max_scale_ratio=2.0, warn=False)
    sc = np.asarray(cmap.scales)
    g = np.median(np.sqrt(sc[:, 0] * sc[:, 1]))
    assert sc.max() <= 2.0 * 1.0 + 1e-9 and sc.min() >= 0.5 - 1e-9
    assert 0.9 < g < 1.1
    loose = np.asarray(fm.clone_map(fm.Mesh(v_s, f), fm.Mesh(v_t, f), max_scale_ratio=1e3,
                                    warn=False).scales)
    assert loose.max() > 10.0  # the clamp is what bounded it


def test_flat_neighbourhood_normal_scale_bounded(x64):
    # a flat source patch: the bounding-box extent along the normal is ~0
    u, v = np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9))
    flat = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    _, f = _grid(9)
    bumpy = flat.copy()
    bumpy[:, 2] = 0.3 * np.sin(3 * u.ravel())
    for mode in ("tangent", "extent"):
        sc = np.asarray(fm.clone_map(fm.Mesh(flat, f), fm.Mesh(bumpy, f), normal_scale=mode,
                                     max_scale_ratio=3.0).scales)
        assert np.isfinite(sc).all()
        assert sc[:, 2].max() <= 3.0 * np.median(np.sqrt(sc[:, 0] * sc[:, 1])) + 1e-9


# ---------------------------------------------------------------------------------------------
# different topology
# ---------------------------------------------------------------------------------------------

def _two_resolutions():
    v_s, f_s = _grid(15, jitter=0.25, seed=4)
    v_t, f_t = _grid(11, jitter=0.3, seed=5)
    v_t = v_t * 0.95  # inside the source patch
    v_t[:, 2] = _surface(v_t[:, 0], v_t[:, 1])
    lm_t = np.array([0, 10, 60, 110, 120, 27, 93])
    return v_s, f_s, v_t, f_t, v_t[lm_t], lm_t


@pytest.mark.slow
def test_correspondence_matches_trimesh_closest_point(x64):
    v_s, f_s, v_t, f_t, lm_pts, lm_t = _two_resolutions()
    corr = fm.build_correspondence(fm.Mesh(v_s, f_s), fm.Mesh(v_t, f_t),
                                   source_landmarks=lm_pts, target_landmarks=lm_t)
    pts = np.einsum("vk,vkc->vc", np.asarray(corr.weights), v_s[np.asarray(corr.source_ids)])
    ref, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v_s, f_s, process=False), v_t)
    # landmarks sit on the source surface, so the RBF is the identity and projection is exact
    np.testing.assert_allclose(pts, ref, atol=1e-9)
    np.testing.assert_allclose(np.asarray(corr.distance), dist, atol=1e-9)
    w = np.asarray(corr.weights)
    assert (w >= 0).all() and np.allclose(w.sum(1), 1.0)


@pytest.mark.slow
def test_different_topology_interpolates_motion(dtype):
    v_s, f_s, v_t, f_t, lm_pts, lm_t = _two_resolutions()
    src, tgt = _mesh(v_s, f_s, dtype), _mesh(v_t, f_t, dtype)
    frames = jnp.asarray(_frames(v_s, 3), dtype)
    out = np.asarray(fm.clone_motion(src, frames, tgt, source_landmarks=jnp.asarray(lm_pts, dtype),
                                     target_landmarks=lm_t).frames)
    assert out.shape == (3, len(v_t), 3) and out.dtype == np.dtype(dtype)
    expected = np.stack([v_t + _motion_field(v_t, 0.4 * t) for t in range(3)])
    err = np.abs(out - expected).max()
    motion = np.abs(expected - v_t[None]).max()
    # same surface, so only discretisation differences between the two meshes' frames remain
    assert err < 0.12 * motion, (err, motion)


@pytest.mark.slow
def test_cylindrical_projection_and_max_distance(x64):
    v_s, f_s, v_t, f_t, lm_pts, lm_t = _two_resolutions()
    src, tgt = fm.Mesh(v_s, f_s), fm.Mesh(v_t, f_t)
    corr = fm.build_correspondence(src, tgt, source_landmarks=lm_pts, target_landmarks=lm_t,
                                   projection="cylindrical", axis_origin=(0.0, 0.0, 0.0))
    assert bool(np.all(np.asarray(corr.hit)))
    pts = np.einsum("vk,vkc->vc", np.asarray(corr.weights), v_s[np.asarray(corr.source_ids)])
    # each point lies on the source surface (trimesh) and on the ray from the vertical axis
    # through the target vertex
    _, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v_s, f_s, process=False), pts)
    assert dist.max() < 1e-6
    foot = np.stack([np.zeros(len(v_t)), v_t[:, 1], np.zeros(len(v_t))], 1)
    a, b = v_t - foot, pts - foot
    np.testing.assert_allclose(np.cross(a, b), 0.0, atol=1e-6)
    assert (np.einsum("ij,ij->i", a, b) > 0).all()
    # far vertices keep the neutral with max_distance
    v_far = v_t.copy()
    v_far[:5, 2] += 1.0
    far = fm.Mesh(v_far, f_t)
    frames = _frames(v_s, 2)
    cmap = fm.clone_map(src, far, source_landmarks=lm_pts[2:], target_landmarks=lm_t[2:],
                        max_distance=0.5)
    out = np.asarray(fm.apply_clone(cmap, frames).frames)
    np.testing.assert_allclose(out[:, :5], np.broadcast_to(v_far[:5], (2, 5, 3)), atol=1e-12)
    assert np.abs(out[:, 5:] - v_far[None, 5:]).max() > 1e-3


def test_different_topology_is_similarity_covariant(x64):
    v_s, f_s, v_t, f_t, lm_pts, lm_t = _two_resolutions()
    r, s, t = _similarity(7), 2.5, np.array([1.0, -3.0, 0.5])
    frames = _frames(v_s, 2)
    src = fm.Mesh(v_s, f_s)
    base = np.asarray(fm.clone_motion(src, frames, fm.Mesh(v_t, f_t), source_landmarks=lm_pts,
                                      target_landmarks=lm_t).frames)
    moved = np.asarray(fm.clone_motion(src, frames, fm.Mesh(s * v_t @ r.T + t, f_t),
                                       source_landmarks=lm_pts, target_landmarks=lm_t).frames)
    np.testing.assert_allclose(moved, s * base @ r.T + t, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_bad_frames_shape_and_dtype():
    v, f = _grid(8)
    src = fm.Mesh(v.astype(np.float32), f)
    cmap = fm.clone_map(src, src)
    with pytest.raises(ValueError, match="frames must have shape"):
        fm.apply_clone(cmap, np.zeros((2, len(v) + 1, 3), np.float32))
    with pytest.raises(ValueError, match="source_frames must have shape"):
        fm.clone_motion(src, np.zeros((2, len(v), 2), np.float32), src)
    with pytest.raises(ValueError, match="frames must have shape"):
        fm.apply_clone(cmap, np.zeros((1, 1, len(v), 3), np.float32))
    with pytest.raises(ValueError, match="cmap must be a CloneMap"):
        fm.apply_clone("map", np.zeros((len(v), 3), np.float32))
    with pytest.raises(ValueError, match="frames must be a float array"):
        fm.apply_clone(cmap, "frames")


def test_bad_options(x64):
    v, f = _grid(8)
    m = fm.Mesh(v, f)
    with pytest.raises(ValueError, match="normal_scale must be one of"):
        fm.clone_map(m, m, normal_scale="bbox")
    with pytest.raises(ValueError, match="max_scale_ratio must be >= 1"):
        fm.clone_map(m, m, max_scale_ratio=0.5)
    with pytest.raises(ValueError, match="rings must be"):
        fm.clone_map(m, m, rings=0)
    with pytest.raises(ValueError, match="target_neutral must be a facemocap_jax.Mesh"):
        fm.clone_map(m, v)
    with pytest.raises(ValueError, match="target_neutral must have the dtype"):
        fm.clone_map(m, fm.Mesh(v.astype(np.float32), f))
    v2, f2 = _grid(6)
    with pytest.raises(ValueError, match="source_landmarks is required"):
        fm.clone_map(m, fm.Mesh(v2, f2))
    with pytest.raises(ValueError, match="same length"):
        fm.clone_map(m, fm.Mesh(v2, f2), source_landmarks=[0, 1, 2, 3, 4], target_landmarks=[0, 1, 2, 3])
    with pytest.raises(ValueError, match="source_landmarks must hold indices"):
        fm.clone_map(m, fm.Mesh(v2, f2), source_landmarks=[0, 1, 2, 999], target_landmarks=[0, 1, 2, 3])
    with pytest.raises(ValueError, match="projection must be one of"):
        fm.clone_map(m, fm.Mesh(v2, f2), source_landmarks=[0, 1, 2, 3],
                     target_landmarks=[0, 1, 2, 3], projection="spherical")


def test_nan_frames_are_flagged(dtype):
    v, f = _grid(8)
    src = _mesh(v, f, dtype)
    tgt = _mesh(1.3 * v, f, dtype)
    frames = np.asarray(_frames(v, 4), dtype)
    frames[2, 5] = np.nan
    cmap = fm.clone_map(src, tgt)
    out, ok, status = fm.apply_clone(cmap, frames)
    assert np.asarray(ok).tolist() == [True, True, False, True]
    assert np.asarray(status).tolist() == [fm.Status.ok] * 2 + [fm.Status.non_finite,
                                                                fm.Status.ok]
    out = np.asarray(out)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[2, 5], 1.3 * v[5], atol=tol(dtype, 1e-6, 1e-14))
    good = np.asarray(fm.apply_clone(cmap, np.delete(frames, 2, axis=0)).frames)
    np.testing.assert_array_equal(np.delete(out, 2, axis=0), good)


@pytest.mark.slow
def test_degenerate_and_isolated_vertices_warn_and_stay_finite(x64):
    v, f = _grid(8)
    # an isolated vertex (in no face) and a degenerate triangle (repeated vertex positions)
    v_iso = np.vstack([v, [[5.0, 5.0, 5.0]]])
    v_deg = v_iso.copy()
    v_deg[9] = v_deg[10]
    frames = _frames(v_iso, 2)
    src = fm.Mesh(v_iso, f)
    with pytest.warns(UserWarning, match="isolated vertices"):
        cmap = fm.clone_map(src, fm.Mesh(2.0 * v_deg, f))
    assert not bool(cmap.valid[-1])  # the isolated vertex fell back
    out = np.asarray(fm.apply_clone(cmap, frames).frames)
    assert np.isfinite(out).all()
    # the isolated vertex has no neighbours: g * identity (g = 2 here)
    np.testing.assert_allclose(np.asarray(cmap.matrix[-1]), 2.0 * np.eye(3), atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fm.clone_map(fm.Mesh(v, f), fm.Mesh(v, f))  # a clean mesh does not warn


# ---------------------------------------------------------------------------------------------
# performer neutral from markers
# ---------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_fit_neutral_from_markers_matches_scipy(x64):
    v, f = _grid(12)
    idx = np.array([0, 11, 132, 143, 66, 40, 100, 77])
    rng = np.random.default_rng(0)
    markers = v[idx] * 1.1 + 0.02 * rng.standard_normal((len(idx), 3))
    fitted = fm.fit_neutral_from_markers(fm.Mesh(v, f), idx, markers)
    np.testing.assert_allclose(np.asarray(fitted.vertices[idx]), markers, atol=1e-9)
    ref = v + RBFInterpolator(v[idx], markers - v[idx], kernel="thin_plate_spline", degree=1)(v)
    np.testing.assert_allclose(np.asarray(fitted.vertices), ref, atol=1e-8)
    np.testing.assert_array_equal(np.asarray(fitted.faces), f)
    with pytest.raises(ValueError, match="markers must have shape"):
        fm.fit_neutral_from_markers(fm.Mesh(v, f), idx, markers[:-1])
    with pytest.raises(ValueError, match="feature_idx must hold indices"):
        fm.fit_neutral_from_markers(fm.Mesh(v, f), idx + 1000, markers)
    with pytest.raises(ValueError, match="markers must not contain"):
        bad = markers.copy()
        bad[0, 0] = np.nan
        fm.fit_neutral_from_markers(fm.Mesh(v, f), idx, bad)


# ---------------------------------------------------------------------------------------------
# real data: ICT-FaceKit identities driven by the Face Cap performance
# ---------------------------------------------------------------------------------------------

NF = 9409


def _ict(data_dir, n_frames=60):
    z = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    neu = z["neutral"][:NF].astype(np.float64)
    ex = z["expression_deltas"][:, :NF].astype(np.float64)
    idd = z["identity_deltas"][:, :NF].astype(np.float64)
    w = np.asarray(fm.datasets.facecap_to_ict_weights(
        fm.datasets.load_facecap(data_dir), [str(n) for n in z["expression_names"]],
        data_dir / "ict" / "arkit_to_ict.json"), np.float64)
    w = w[::max(1, len(w) // n_frames)][:n_frames]
    motion = np.einsum("tk,kvc->tvc", w, ex)
    c_a = np.array([1.0, -0.5, 0.3, 0, 0, 0, 0, 0])
    c_b = np.array([-1.0, 1.0, 0.5, -0.5, 0.8, 0, 0, 0])
    n_a = neu + np.einsum("k,kvc->vc", c_a, idd)
    n_b = neu + np.einsum("k,kvc->vc", c_b, idd)
    return n_a, n_b, motion, z["face_tris"]


def _err_mm(pred, gt):
    e = np.linalg.norm(pred - gt, axis=-1) * 10.0
    return float(np.sqrt((e ** 2).mean())), float(np.percentile(e, 95))


@pytest.mark.slow
def test_ict_identity_transfer(data_dir):
    n_a, n_b, motion, faces = _ict(data_dir)
    f32 = np.float32
    src = fm.Mesh(n_a.astype(f32), faces)
    fa = (n_a + motion).astype(f32)
    # (1) additive ICT ground truth: naive delta copy is exact by construction; cloning changes
    #     the motion by the local size ratio of the identities (a few mm at most on average)
    gt_b = n_b + motion
    out = np.asarray(fm.clone_motion(src, fa, fm.Mesh(n_b.astype(f32), faces), warn=False).frames)
    rms, p95 = _err_mm(out, gt_b)
    naive = n_b + fa - n_a
    assert _err_mm(naive, gt_b)[0] < 1e-3
    assert 0.3 < rms < 2.0 and p95 < 4.0, (rms, p95)
    # (2) B = A scaled 1.2x and rotated: cloning is exact (float32), the naive copy is not
    r = Rotation.from_euler("xyz", [10, 25, -5], degrees=True).as_matrix()
    t = np.array([3.0, -2.0, 1.0])
    n_d = 1.2 * n_a @ r.T + t
    gt_d = 1.2 * (n_a + motion) @ r.T + t
    out = np.asarray(fm.clone_motion(src, fa, fm.Mesh(n_d.astype(f32), faces), warn=False).frames)
    rms_c, p95_c = _err_mm(out, gt_d)
    rms_n, _ = _err_mm(n_d + fa - n_a, gt_d)
    assert rms_c < 0.01 and p95_c < 0.02, (rms_c, p95_c)
    assert rms_n > 1.0
    # (3) identity B scaled and rotated: cloning beats the naive copy
    n_c = 1.2 * n_b @ r.T + t
    gt_c = 1.2 * gt_b @ r.T + t
    out = np.asarray(fm.clone_motion(src, fa, fm.Mesh(n_c.astype(f32), faces), warn=False).frames)
    assert _err_mm(out, gt_c)[0] < 0.6 * _err_mm(n_c + fa - n_a, gt_c)[0]


# ---------------------------------------------------------------------------------------------
# real data: different topology (Lee Perry-Smith head)
# ---------------------------------------------------------------------------------------------

def _lps_landmarks():
    path = REPO / "tests" / "data" / "scan_landmarks_lps.json"
    d = json.loads(path.read_text())
    return np.asarray(d["ict_vertex_ids"]), np.asarray(d["scan_vertex_ids"])


def _lps_head(data_dir):
    s = np.load(data_dir / "scans" / "lee_perry_smith_head.npz")
    v, f = s["vertices"].astype(np.float64), s["triangles"].astype(np.int64)
    keep = v[:, 1] > -1.0
    fk = f[keep[f].all(1)]
    used = np.unique(fk)
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[fk], remap


@pytest.mark.slow
def test_lee_perry_smith_transfer(data_dir):
    ict_ids, scan_ids = _lps_landmarks()
    z = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    neu = z["neutral"][:NF].astype(np.float32)
    names = list(z["expression_names"])
    jaw = neu + z["expression_deltas"][names.index("jawOpen"), :NF]
    v, f, remap = _lps_head(data_dir)
    keep = remap[scan_ids] >= 0
    tgt = fm.Mesh(v.astype(np.float32), f)
    src = fm.Mesh(neu, z["face_tris"])
    cmap = fm.clone_map(src, tgt, source_landmarks=ict_ids[keep],
                        target_landmarks=remap[scan_ids[keep]], warn=False)
    out = np.asarray(fm.apply_clone(cmap, np.stack([neu, jaw])).frames)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[0], v, atol=1e-5)  # neutral in, neutral out
    disp = np.linalg.norm(out[1] - v, axis=1)
    # cm -> scan units: the map's global scale is ~1/4..1/5 (4-5 cm per unit)
    g = float(np.median(np.asarray(cmap.scales)[:, 0]))
    assert 0.12 < g < 0.4, g
    src_disp = np.linalg.norm(jaw - neu, axis=1)
    assert 0.5 * g * src_disp.max() < disp.max() < 1.5 * g * src_disp.max()  # no spikes
    # the chin moves down, the forehead stays
    chin = np.argmin(v[:, 1] + 10 * (np.abs(v[:, 0]) > 0.3) + 10 * (v[:, 2] < 1.0))
    assert out[1][chin, 1] < v[chin, 1] - 0.2 * g * src_disp.max()
    top = v[:, 1] > 2.0
    assert disp[top].max() < 0.05 * disp.max()


def test_fit_neutral_from_markers_ict(data_dir):
    """No-scan option: the generic ICT neutral bent onto identity B's 32 default markers."""
    z = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    neu = z["neutral"][:NF]
    c_b = np.array([-1.0, 1.0, 0.5, -0.5, 0.8, 0, 0, 0], np.float32)
    n_b = neu + np.einsum("k,kvc->vc", c_b, z["identity_deltas"][:, :NF])
    idx = np.array([fm.mpeg4.ICT_FEATURE_VERTICES[n] for n in fm.mpeg4.DEFAULT_MARKERS])
    fitted = fm.fit_neutral_from_markers(fm.Mesh(neu, z["face_tris"]), idx, n_b[idx])
    np.testing.assert_allclose(np.asarray(fitted.vertices[idx]), n_b[idx], atol=1e-4)
    def rms(a):
        return float(np.sqrt((np.linalg.norm(a - n_b, axis=1) ** 2).mean())) * 10.0
    # measured: 1.79 mm fitted vs 5.37 mm for the generic neutral
    assert rms(np.asarray(fitted.vertices)) < 0.45 * rms(neu)
