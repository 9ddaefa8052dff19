"""Cylindrical projection against trimesh ray casting, plus properties and bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from conftest import tol
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import facemocap_jax as fm

# --- helpers ------------------------------------------------------------------------------------

def _tube(radius=1.0, height=2.0, n_theta=24, n_h=6, phase=0.0, y0=-1.0):
    """An open cylinder (y axis) as a triangle mesh; ``phase`` rotates the seam."""
    th = phase + np.arange(n_theta) * 2 * np.pi / n_theta
    ys = y0 + np.linspace(0.0, height, n_h + 1)
    verts = np.array([[radius * np.sin(t), y, radius * np.cos(t)] for y in ys for t in th])
    faces = []
    for j in range(n_h):
        for i in range(n_theta):
            a, b = j * n_theta + i, j * n_theta + (i + 1) % n_theta
            c, d = a + n_theta, b + n_theta
            faces += [[a, b, d], [a, d, c]]
    return verts, np.asarray(faces)


def _two_tubes():
    v1, f1 = _tube(1.0)
    v2, f2 = _tube(2.0, n_theta=30, phase=0.1)
    return np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)])


def _rays(points, origin, axis):
    rel = points - origin
    h = rel @ axis
    foot = origin + h[:, None] * axis
    d = points - foot
    r = np.linalg.norm(d, axis=1)
    return foot, d / np.maximum(r, 1e-300)[:, None], r


def _reference(verts, faces, points, origin, axis, intersector="exact"):
    """Hit mask and chosen hit (radius closest to the point's) from trimesh ray casting."""
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if intersector == "exact":
        inter = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    else:
        inter = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)
    foot, dirs, r = _rays(points, origin, axis)
    loc, ray_id, tri_id = inter.intersects_location(foot, dirs, multiple_hits=True)
    t = np.einsum("ij,ij->i", loc - foot[ray_id], dirs[ray_id])
    keep = t > 0
    loc, ray_id, t = loc[keep], ray_id[keep], t[keep]
    score = np.abs(t - r[ray_id])
    best = np.full(len(points), np.inf)
    np.minimum.at(best, ray_id, score)
    chosen = np.full((len(points), 3), np.nan)
    sel = score == best[ray_id]
    chosen[ray_id[sel]] = loc[sel]
    n_hits = np.bincount(ray_id, minlength=len(points))
    return np.isfinite(best), chosen, n_hits


def _face_width(verts, faces, face_ids):
    tri = verts[faces[face_ids]]
    return np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)


def _lee_perry_smith(data_dir):
    d = np.load(data_dir / "scans" / "lee_perry_smith_head.npz")
    v = d["vertices"].astype(np.float64)
    f = d["triangles"].astype(np.int64)
    f = f[(v[f][:, :, 1] > -1.0).all(axis=1)]
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def _scan_700k(data_dir):
    import igl

    d = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    v = d["neutral"].astype(np.float64)
    f = np.concatenate([d["face_tris"], d["headneck_tris"]]).astype(np.int64)
    v2, f2 = igl.upsample(v, f, 2)
    n_extra = (700_000 - f2.shape[0]) // 3
    v3, f3 = trimesh.remesh.subdivide(v2, f2, face_index=np.arange(n_extra))
    return np.asarray(v3), np.asarray(f3)


def _near_surface(verts, n, seed, noise):
    rng = np.random.default_rng(seed)
    return verts[rng.integers(0, len(verts), n)] + rng.normal(0.0, noise, (n, 3))


# --- synthetic geometry -------------------------------------------------------------------------

@pytest.mark.slow
def test_tube_projects_to_radius(dtype):
    v, f = _tube(1.5, n_theta=64)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.normal(size=200), rng.uniform(-0.9, 0.9, 200),
                           rng.normal(size=200)]).astype(dtype)
    proj, hit = fm.project_cylindrical(pts, fm.Mesh(v.astype(dtype), f),
                                       axis_origin=(0.0, 0.0, 0.0))
    assert proj.dtype == dtype and hit.dtype == bool and bool(hit.all())
    proj = np.asarray(proj, np.float64)
    # same height and angle, radius on the polygonal tube (between apothem and 1.5)
    np.testing.assert_allclose(proj[:, 1], pts[:, 1], atol=tol(dtype, 1e-5, 1e-12))
    ang = np.arctan2(proj[:, 0], proj[:, 2]) - np.arctan2(pts[:, 0], pts[:, 2])
    assert np.abs(np.remainder(ang + np.pi, 2 * np.pi) - np.pi).max() < tol(dtype, 1e-4, 1e-10)
    rad = np.hypot(proj[:, 0], proj[:, 2])
    assert (rad >= 1.5 * np.cos(np.pi / 64) - 1e-5).all() and (rad <= 1.5 + 1e-5).all()


@pytest.mark.slow
def test_no_hit_keeps_position():
    v, f = _tube(1.0)
    pts = np.array([[0.5, 3.0, 0.2], [0.0, -5.0, 1.0], [0.3, 0.0, 0.4]], np.float32)
    proj, hit = fm.project_cylindrical(pts, fm.Mesh(v, f), axis_origin=(0.0, 0.0, 0.0))
    np.testing.assert_array_equal(np.asarray(hit), [False, False, True])
    np.testing.assert_array_equal(np.asarray(proj)[:2], pts[:2])


@pytest.mark.slow
def test_multiple_hits_closest_radius_wins(dtype):
    v, f = _two_tubes()
    mesh = fm.Mesh(v.astype(dtype), f)
    pts = np.array([[0.0, 0.1, 1.2], [0.0, 0.1, 1.8], [1.3, -0.5, 0.0], [0.0, 0.3, 3.5],
                    [0.0, 0.2, 0.1]], dtype)
    info = fm.project_cylindrical_info(pts, mesh, axis_origin=(0.0, 0.0, 0.0))
    rad = np.hypot(np.asarray(info.projected)[:, 0], np.asarray(info.projected)[:, 2])
    assert np.asarray(info.hit).all()
    expect = np.array([1.0, 2.0, 1.0, 2.0, 1.0])
    assert np.abs(rad - expect).max() < 0.03  # polygonal tubes: within the sagitta
    np.testing.assert_allclose(np.asarray(info.radius), rad, atol=tol(dtype, 1e-5, 1e-12))
    # against trimesh on the same rays
    ref_hit, ref_loc, n_hits = _reference(v, f, pts.astype(np.float64), np.zeros(3),
                                          np.array([0.0, 1.0, 0.0]))
    assert (n_hits == 2).all() and ref_hit.all()
    np.testing.assert_allclose(np.asarray(info.projected, np.float64), ref_loc,
                               atol=tol(dtype, 1e-5, 1e-10))


def test_points_on_axis_and_nan_are_flagged():
    v, f = _tube(1.0)
    pts = np.array([[0.0, 0.2, 0.0], [np.nan, 0.0, 0.5], [0.5, 0.0, 0.0]], np.float32)
    info = fm.project_cylindrical_info(pts, fm.Mesh(v, f), axis_origin=(0.0, 0.0, 0.0))
    np.testing.assert_array_equal(np.asarray(info.hit), [False, False, True])
    np.testing.assert_array_equal(np.asarray(info.face)[:2], [-1, -1])
    np.testing.assert_array_equal(np.asarray(info.projected)[0], pts[0])
    np.testing.assert_array_equal(np.asarray(info.projected)[1], pts[1])  # NaN kept, flagged
    assert np.isfinite(np.asarray(info.projected)[[0, 2]]).all()


@pytest.mark.slow
@pytest.mark.parametrize("phase", [0.0, np.pi / 24, 1e-7])
def test_theta_wrap_around(phase):
    # tube seams exactly at and near theta = +-pi, points just either side of it
    v, f = _tube(1.0, n_theta=24, phase=phase)
    index = fm.cylindrical_index(fm.Mesh(v, f), axis_origin=(0.0, 0.0, 0.0))
    e1, e2 = np.asarray(index.frame)[0], np.asarray(index.frame)[1]
    angles = np.pi + np.array([-1e-3, -1e-6, 0.0, 1e-6, 1e-3, -np.pi])
    pts = 0.5 * (np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2)
    pts = pts.astype(np.float32) + np.float32([0.0, 0.3, 0.0])
    proj, hit = fm.project_cylindrical(pts, index)
    assert np.asarray(hit).all()
    rad = np.hypot(np.asarray(proj)[:, 0], np.asarray(proj)[:, 2])
    assert (np.abs(rad - 1.0) < 0.01).all()


@pytest.mark.slow
def test_triangles_around_the_axis():
    # a horizontal cap pierced by the axis (its triangles surround the axis) plus a tube
    v, f = _tube(1.0, n_theta=12)
    n = len(v)
    cap_v = np.array([[0.3, 0.5, 0.3], [-0.4, 0.5, 0.1], [0.1, 0.5, -0.5]])
    tilted = np.array([[0.3, 0.4, 0.3], [-0.4, 0.6, 0.1], [0.1, 0.5, -0.5]])
    vv = np.concatenate([v, cap_v, tilted])
    ff = np.concatenate([f, [[n, n + 1, n + 2], [n + 3, n + 4, n + 5]]])
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.8, 0.8, 300), rng.uniform(0.35, 0.65, 300),
                           rng.uniform(-0.8, 0.8, 300)])
    with jax.enable_x64(True):
        info = fm.project_cylindrical_info(pts, fm.Mesh(vv, ff), axis_origin=(0.0, 0.0, 0.0))
        ref_hit, ref_loc, n_hits = _reference(vv, ff, pts, np.zeros(3), np.array([0, 1.0, 0]))
    assert (n_hits >= 2).any()  # some rays cross the tilted triangle and the tube
    np.testing.assert_array_equal(np.asarray(info.hit), ref_hit)
    np.testing.assert_allclose(np.asarray(info.projected)[ref_hit], ref_loc[ref_hit], atol=1e-9)


@pytest.mark.slow
def test_barycentric_reconstructs_the_hit(dtype):
    v, f = _two_tubes()
    mesh = fm.Mesh(v.astype(dtype), f)
    pts = _near_surface(v, 300, 4, 0.2).astype(dtype)
    info = fm.project_cylindrical_info(pts, mesh)
    hit = np.asarray(info.hit)
    assert hit.mean() > 0.8
    bary = np.asarray(info.barycentric, np.float64)[hit]
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=tol(dtype, 1e-5, 1e-12))
    assert bary.min() > -tol(dtype, 1e-4, 1e-6)
    tri = v[f[np.asarray(info.face)[hit]]]
    rec = np.einsum("nk,nkd->nd", bary, tri)
    np.testing.assert_allclose(rec, np.asarray(info.projected, np.float64)[hit],
                               atol=tol(dtype, 2e-5, 1e-10))
    assert (np.asarray(info.face)[~hit] == -1).all()


@pytest.mark.slow
@settings(max_examples=10)
@given(seed=st.integers(0, 2**31 - 1))
def test_points_on_the_surface_stay_put(seed):
    # property: a point on the scan projects onto itself (|t - r| = 0 is the best score)
    v, f = _two_tubes()
    rng = np.random.default_rng(seed)
    fid = rng.integers(0, len(f), 100)
    b = rng.dirichlet(np.ones(3), 100)
    pts = np.einsum("nk,nkd->nd", b, v[f[fid]])
    with jax.enable_x64(True):
        proj, hit = fm.project_cylindrical(pts, fm.Mesh(v, f), axis_origin=(0.0, 0.0, 0.0))
    assert np.asarray(hit).all()
    np.testing.assert_allclose(np.asarray(proj), pts, atol=1e-9)


@pytest.mark.slow
def test_rotated_axis_equals_rotated_problem(x64):
    v, f = _two_tubes()
    pts = _near_surface(v, 200, 5, 0.3)
    rot = Rotation.from_rotvec([0.4, -0.2, 0.7])
    a = rot.apply([0.0, 1.0, 0.0])
    base, hit0 = fm.project_cylindrical(pts, fm.Mesh(v, f), axis_origin=(0.0, 0.0, 0.0))
    moved, hit1 = fm.project_cylindrical(rot.apply(pts), fm.Mesh(rot.apply(v), f),
                                         axis_origin=(0.0, 0.0, 0.0), axis_direction=a)
    np.testing.assert_array_equal(np.asarray(hit0), np.asarray(hit1))
    np.testing.assert_allclose(np.asarray(moved), rot.apply(np.array(base)), atol=1e-9)


# --- jit / vmap / chunks / index settings -------------------------------------------------------

@pytest.mark.slow
def test_jit_vmap_chunks_and_index_settings_agree(dtype):
    v, f = _two_tubes()
    mesh = fm.Mesh(v.astype(dtype), f)
    index = fm.cylindrical_index(mesh)
    frames = np.stack([_near_surface(v, 257, s, 0.3) for s in range(3)]).astype(dtype)
    eager = [fm.project_cylindrical_info(p, index) for p in frames]
    jitted = jax.jit(fm.project_cylindrical_info)(frames[0], index)
    vm = jax.vmap(lambda p: fm.project_cylindrical_info(p, index))(jnp.asarray(frames))
    chunked = fm.project_cylindrical_info(frames[1], index, chunk_size=50)
    a = 1e-6 if dtype == np.float32 else 1e-12
    cases = [(jitted, eager[0]), (chunked, eager[1])] + \
        [(jax.tree_util.tree_map(lambda x: x[i], vm), eager[i]) for i in range(3)]
    if dtype == np.float32:  # index variants (each one compiles anew): float32 only
        small_cap = fm.cylindrical_index(mesh, k_cap=1)  # forces the crowded-leaf pass
        assert small_cap.k_cap < small_cap.k_max
        other_bins = fm.cylindrical_index(mesh, bins=(5, 3))
        cases += [(fm.project_cylindrical_info(frames[2], ix), eager[2])
                  for ix in (small_cap, other_bins)]
    for got, ref in cases:
        np.testing.assert_array_equal(np.asarray(got.hit), np.asarray(ref.hit))
        np.testing.assert_allclose(np.asarray(got.projected), np.asarray(ref.projected), atol=a)
        np.testing.assert_allclose(np.asarray(got.radius), np.asarray(ref.radius), atol=a)
    assert eager[0].projected.dtype == dtype


def test_inputs_not_modified():
    v, f = _tube(1.0)
    pts = _near_surface(v, 50, 6, 0.2).astype(np.float32)
    keep_v, keep_p = v.copy(), pts.copy()
    fm.project_cylindrical(pts, fm.Mesh(v, f))
    np.testing.assert_array_equal(v, keep_v)
    np.testing.assert_array_equal(pts, keep_p)


# --- real data ----------------------------------------------------------------------------------

@pytest.mark.slow
def test_lee_perry_smith_against_trimesh(data_dir):
    v, f = _lee_perry_smith(data_dir)
    pts = _near_surface(v, 1500, 7, 0.05)
    origin = (v.min(0) + v.max(0)) / 2
    with jax.enable_x64(True):
        info = fm.project_cylindrical_info(pts, fm.Mesh(v, f))
    ref_hit, ref_loc, n_hits = _reference(v, f, pts, origin, np.array([0.0, 1.0, 0.0]))
    hit = np.asarray(info.hit)
    assert hit.sum() == ref_hit.sum() and (hit == ref_hit).all()
    assert (n_hits > 1).sum() > 25  # the ears and the neck give several hits per ray
    width = _face_width(v, f, np.asarray(info.face)[hit])
    err = np.linalg.norm(np.asarray(info.projected)[hit] - ref_loc[hit], axis=1)
    assert (err <= 1e-4 * width).all()
    # float32 path on the same rays
    proj32, hit32 = fm.project_cylindrical(pts.astype(np.float32),
                                           fm.Mesh(v.astype(np.float32), f))
    h32 = np.asarray(hit32)
    assert (h32 != ref_hit).sum() <= 2
    both = h32 & ref_hit
    err32 = np.linalg.norm(np.asarray(proj32, np.float64)[both] - ref_loc[both], axis=1)
    assert np.percentile(err32 / width[both[hit]], 99) <= 2e-3


@pytest.mark.slow
def test_700k_triangle_scan_against_embree(data_dir):
    v, f = _scan_700k(data_dir)
    assert len(f) >= 690_000
    pts = _near_surface(v, 24_000, 8, 0.3)
    index = fm.cylindrical_index(fm.Mesh(v.astype(np.float32), f))
    proj, hit = fm.project_cylindrical(pts.astype(np.float32), index)
    ref_hit, ref_loc, _ = _reference(v, f, pts, np.asarray(index.origin, np.float64),
                                     np.asarray(index.frame[2], np.float64), "embree")
    hit = np.asarray(hit)
    assert abs(int(hit.sum()) - int(ref_hit.sum())) <= 2 and (hit != ref_hit).sum() <= 4
    both = hit & ref_hit
    err = np.linalg.norm(np.asarray(proj, np.float64)[both] - ref_loc[both], axis=1)
    assert np.percentile(err, 99.9) < 1e-4 and err.max() < 1e-2


# --- snap_to_surface ----------------------------------------------------------------------------

def test_snap_to_surface_matches_trimesh(dtype):
    v, f = _two_tubes()
    pts = _near_surface(v, 200, 9, 0.3)
    snapped, dist = fm.snap_to_surface(pts.astype(dtype), fm.Mesh(v.astype(dtype), f))
    assert snapped.dtype == dtype and dist.shape == (200,)
    closest, ref_dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False),
                                                           pts)
    np.testing.assert_allclose(np.asarray(dist, np.float64), ref_dist,
                               atol=tol(dtype, 1e-5, 1e-10))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(snapped, np.float64) - pts, axis=1),
                               ref_dist, atol=tol(dtype, 1e-5, 1e-10))
    on, d0 = fm.snap_to_surface(np.asarray(snapped), fm.Mesh(v.astype(dtype), f))
    assert float(np.max(np.asarray(d0))) < tol(dtype, 1e-5, 1e-10)


# --- bad input ----------------------------------------------------------------------------------

def test_bad_inputs():
    v, f = _tube(1.0)
    mesh = fm.Mesh(v, f)
    pts = np.zeros((4, 3), np.float32) + 0.5
    with pytest.raises(ValueError, match="axis_direction must be non-zero"):
        fm.project_cylindrical(pts, mesh, axis_direction=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="axis_origin must lie inside"):
        fm.project_cylindrical(pts, mesh, axis_origin=(5.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        fm.project_cylindrical(pts[:, :2], mesh)
    with pytest.raises(ValueError, match="scan must be"):
        fm.project_cylindrical(pts, "scan.ply")
    with pytest.raises(ValueError, match="faces must hold at least one"):
        fm.project_cylindrical(pts, (v, np.zeros((0, 3), np.int64)))
    with pytest.raises(ValueError, match="bins"):
        fm.cylindrical_index(mesh, bins=(0, 4))
    index = fm.cylindrical_index(mesh)
    with pytest.raises(ValueError, match="fixed by the CylIndex"):
        fm.project_cylindrical(pts, index, axis_origin=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="differs from the CylIndex"):
        fm.project_cylindrical(pts, index, axis_direction=(1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="chunk_size"):
        fm.project_cylindrical(pts, index, chunk_size=0)
    with pytest.raises(ValueError, match="points must not contain inf"):
        fm.project_cylindrical(np.full((2, 3), np.inf, np.float32), index)
    with pytest.raises(ValueError, match="points must not contain NaN"):
        fm.snap_to_surface(np.full((2, 3), np.nan, np.float32), mesh)
    empty = fm.project_cylindrical_info(np.zeros((0, 3), np.float32), index)
    assert empty.projected.shape == (0, 3) and empty.hit.shape == (0,)
