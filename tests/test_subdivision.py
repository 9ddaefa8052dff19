"""Loop subdivision: against igl.loop (Warren) and trimesh (Loop's beta), properties, bad input."""

from __future__ import annotations

import equinox as eqx
import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from conftest import assert_close, tol
from hypothesis import given
from hypothesis import strategies as st

import facemocap_jax as fm
from facemocap_jax import subdivision as sd
from facemocap_jax._topology import unique_edges
from facemocap_jax.subdivision import loop_reference_permutation

# ---------------------------------------------------------------------------------------------
# meshes
# ---------------------------------------------------------------------------------------------

def grid(n=5, m=4, seed=0):
    """(n x m) vertex grid, quads split along the same diagonal; z is random (non-planar)."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(m, dtype=np.float64),
                       indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), rng.normal(size=n * m) * 0.3], axis=1)
    f = []
    for i in range(n - 1):
        for j in range(m - 1):
            a, b, c, d = i * m + j, (i + 1) * m + j, (i + 1) * m + j + 1, i * m + j + 1
            f += [(a, b, d), (b, c, d)]
    return v, np.array(f, dtype=np.int64)


def strip(n_faces=1485, seed=0):
    """A ribbon of n_faces triangles (2 rows of vertices)."""
    rng = np.random.default_rng(seed)
    k = n_faces + 2
    i = np.arange(k)
    v = np.stack([i // 2 * 1.0, (i % 2) * 1.0, rng.normal(size=k) * 0.1], axis=1)
    f = np.stack([i[:-2], i[1:-1], i[2:]], axis=1)
    f[1::2] = f[1::2][:, [1, 0, 2]]           # consistent winding
    return v, f


def icosphere():
    s = trimesh.creation.icosphere(subdivisions=1)
    return np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64)


def ours(v, f, iterations, beta):
    """float64 under the x64 fixture, float32 otherwise."""
    op = fm.loop_subdivision_operator(f, len(v), iterations=iterations, beta=beta)
    return np.asarray(op(jnp.asarray(v, dtype=jnp.result_type(float))), dtype=np.float64), op


def compare(v, f, iterations, beta, ref):
    """Our result in the reference's vertex order, the reference, and the face check."""
    out, op = ours(v, f, iterations, beta)
    if ref == "igl":
        rv, rf = igl.loop(v, f, iterations)
    else:
        rv, rf = trimesh.remesh.subdivide_loop(v, f, iterations=iterations)
    perm = loop_reference_permutation(f, len(v), rf, iterations=iterations)
    assert np.array_equal(np.sort(perm), np.arange(op.n_out))
    # same faces as sets of vertex triples (and same winding: compare rotations to min first)
    inv = np.argsort(perm)
    ours_f = inv[np.asarray(op.faces)]

    def canon(ff):
        ff = np.asarray(ff)
        r = np.argmin(ff, axis=1)[:, None]
        rolled = np.take_along_axis(ff, (r + np.arange(3)[None]) % 3, axis=1)
        return np.unique(rolled, axis=0)
    assert np.array_equal(canon(ours_f), canon(np.asarray(rf)))
    return out[perm], rv


# ---------------------------------------------------------------------------------------------
# references
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("iterations", [1, 2])
def test_icosphere_matches_igl_and_trimesh(x64, iterations):
    v, f = icosphere()
    a, ra = compare(v, f, iterations, "warren", "igl")
    np.testing.assert_allclose(a, ra, atol=1e-12)
    b, rb = compare(v, f, iterations, "loop", "trimesh")
    np.testing.assert_allclose(b, rb, atol=1e-12)
    # the two betas differ at the valence-5 vertices (3/40 vs Loop's), so the test can tell
    assert np.abs(a - b).max() > 1e-3
    assert len(fm.loop_subdivide(fm.Mesh(v, f), iterations=iterations).faces) == 80 * 4 ** iterations


def test_boundary_grid_matches_igl_everywhere(x64):
    v, f = grid(6, 5)
    for it in (1, 2):
        a, ra = compare(v, f, it, "warren", "igl")
        np.testing.assert_allclose(a, ra, atol=1e-12)


def test_crease_rule_boundary_vertex_touching_third_boundary_vertex(x64):
    """A boundary vertex joined to a third boundary vertex by an interior edge.

    In the grid, corner quads split by the diagonal that joins two boundary vertices make such
    vertices. Standard crease rule (ours, libigl) uses only the two boundary-edge neighbours;
    trimesh also counts the third boundary vertex. Elsewhere trimesh agrees with us.
    """
    v, f = grid(5, 4)
    n = len(v)
    edges, _, counts = unique_edges(f, n)
    bverts = np.unique(edges[counts == 1])
    isb = np.zeros(n, bool)
    isb[bverts] = True
    inner = edges[(counts == 2) & isb[edges[:, 0]] & isb[edges[:, 1]]]
    special = np.unique(inner)
    assert special.size >= 2                                # the case exists in this mesh
    a, ra = compare(v, f, 1, "warren", "igl")
    np.testing.assert_allclose(a, ra, atol=1e-12)
    b, rb = compare(v, f, 1, "loop", "trimesh")
    d = np.linalg.norm(b - rb, axis=1)
    assert (d[special] > 1e-2).all()                         # trimesh differs exactly there
    other = np.setdiff1d(np.arange(len(d)), special)
    np.testing.assert_allclose(b[other], rb[other], atol=1e-12)
    # our crease vertex is 3/4 v + 1/8 (two boundary neighbours), checked by hand for one vertex
    s = int(special[0])
    nb = [int(e[0] + e[1] - s) for e, c in zip(edges, counts) if c == 1 and s in e]
    assert len(nb) == 2
    np.testing.assert_allclose(b[s], 0.75 * v[s] + 0.125 * (v[nb[0]] + v[nb[1]]), atol=1e-12)


def test_strip_1485_two_iterations_gives_23760(x64):
    v, f = strip(1485)
    a, ra = compare(v, f, 2, "warren", "igl")
    np.testing.assert_allclose(a, ra, atol=1e-12)
    m = fm.loop_subdivide(fm.Mesh(v, f), iterations=2)
    assert m.n_faces == 23760
    assert m.n_vertices == ra.shape[0]


@pytest.mark.slow
def test_ict_face_matches_igl_and_trimesh(data_dir):
    z = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    f = z["face_tris"].astype(np.int64)
    used = np.unique(f)
    assert used.size == 9409 and used.max() == 9408        # drop unused: keep [0, 9409)
    v = z["neutral"][:9409].astype(np.float64)
    for it in (1, 2):
        a, ra = compare(v, f, it, "warren", "igl")
        # float32 kernel on cm coordinates (|v| < 17): 1e-5 relative is 2e-4 cm absolute
        assert np.abs(a - ra).max() < 1e-5 * np.abs(ra).max()
        assert ra.shape[0] == a.shape[0] and len(f) * 4 ** it == 18460 * 4 ** it
    b, rb = compare(v, f, 2, "loop", "trimesh")
    assert np.abs(b - rb).max() < 1e-5 * np.abs(rb).max()


def test_ict_face_and_head_closed_to_trimesh(data_dir):
    """Face + head/neck of the ICT data (11,248 v): no boundary vertex there touches a third
    boundary vertex, so trimesh and we agree everywhere (the crease case ANCHORS saw is on the
    full 26,719-vertex ICT mesh, not shipped; the grid test above covers it)."""
    z = np.load(data_dir / "ict" / "ict_facekit_face.npz")
    f = np.concatenate([z["face_tris"], z["headneck_tris"]]).astype(np.int64)
    used, inv = np.unique(f, return_inverse=True)
    f = inv.reshape(-1, 3)
    v = z["neutral"][used].astype(np.float64)
    b, rb = compare(v, f, 1, "loop", "trimesh")
    assert np.abs(b - rb).max() < 1e-5 * np.abs(rb).max()


# ---------------------------------------------------------------------------------------------
# properties
# ---------------------------------------------------------------------------------------------

@given(st.integers(0, 10_000), st.sampled_from(["warren", "loop"]), st.integers(1, 2))
def test_affine_invariance(seed, beta, iterations):
    rng = np.random.default_rng(seed)
    v, f = grid(4, 4, seed=seed)
    op = fm.loop_subdivision_operator(f, len(v), iterations=iterations, beta=beta)
    A = rng.normal(size=(3, 3)).astype(np.float32)
    b = rng.normal(size=3).astype(np.float32)
    v32 = v.astype(np.float32)
    lhs = np.asarray(op(v32 @ A.T + b[None]))
    rhs = np.asarray(op(v32)) @ A.T + b[None]
    np.testing.assert_allclose(lhs, rhs, atol=1e-4 * (1 + np.abs(rhs).max()))


@pytest.mark.parametrize("beta", ["warren", "loop"])
def test_rows_sum_to_one_and_nonnegative(beta):
    v, f = icosphere()
    for mesh_v, mesh_f in ((v, f), grid(5, 5)):
        op = fm.loop_subdivision_operator(mesh_f, len(mesh_v), iterations=2, beta=beta)
        S = op.matrix()
        assert S.shape == (op.n_out, len(mesh_v))
        np.testing.assert_allclose(np.asarray(S.sum(axis=1)).ravel(), 1.0, atol=1e-6)
        assert S.data.min() >= 0


def test_dtype_follows_input_and_jit(dtype):
    v, f = grid(5, 4)
    op = fm.loop_subdivision_operator(f, len(v), iterations=2)
    x = jnp.asarray(v, dtype=dtype)
    out = op(x)
    assert out.dtype == dtype
    np.testing.assert_allclose(np.asarray(jax.jit(lambda o, y: o(y))(op, x)), np.asarray(out),
                               atol=tol(dtype, 1e-6, 1e-13))
    ref, _ = igl.loop(v, f, 2)
    perm = loop_reference_permutation(f, len(v), _, iterations=2)
    np.testing.assert_allclose(np.asarray(out)[perm], ref, atol=tol(dtype, 1e-5, 1e-12))


def test_batch_equals_loop_and_vmap():
    v, f = grid(5, 4)
    op = fm.loop_subdivision_operator(f, len(v), iterations=2)
    rng = np.random.default_rng(1)
    batch = (v[None, None] + rng.normal(size=(2, 3, len(v), 3))).astype(np.float32)
    out = np.asarray(op(batch))
    assert out.shape == (2, 3, op.n_out, 3)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(out[i, j], np.asarray(op(batch[i, j])), atol=1e-6)
    vm = np.asarray(jax.vmap(op)(batch[0]))
    np.testing.assert_allclose(vm, out[0], atol=1e-6)


def test_one_compile_and_weights_are_arguments():
    v, f = grid(5, 4)
    op = fm.loop_subdivision_operator(f, len(v), iterations=1)
    x = jnp.asarray(v, dtype=jnp.float32)
    op(x)
    n0 = sd._apply._cache_size()
    op(x + 1.0)
    # new weights (same shapes): no recompile, different result
    op2 = eqx.tree_at(lambda o: o.odd_w, op, tuple(jnp.full_like(w, 0.25) for w in op.odd_w))
    y2 = np.asarray(op2(x))
    assert sd._apply._cache_size() == n0
    assert np.abs(y2 - np.asarray(op(x))).max() > 1e-3


def test_unused_vertex_is_copied_and_input_untouched():
    v, f = grid(4, 3)
    v = np.vstack([v, [[9.0, 9.0, 9.0]]])
    before = v.copy()
    out = np.asarray(fm.loop_subdivision_operator(f, len(v))(v.astype(np.float32)))
    assert_close(out[len(v) - 1], np.full(3, 9.0, np.float32))
    np.testing.assert_array_equal(v, before)


def test_edge_order_documented():
    v, f = icosphere()
    op = fm.loop_subdivision_operator(f, len(v))
    out = np.asarray(op(v.astype(np.float32)))
    edges, _, _ = unique_edges(f, len(v))
    assert np.all(np.diff(edges[:, 0] * len(v) + edges[:, 1]) > 0)   # lexicographic (a < b)
    # on a sphere odd vertices lie near their edge midpoints (pushed outwards, not sideways)
    mid = 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])
    assert np.linalg.norm(out[len(v):] - mid, axis=1).max() < 0.1
    # new faces: (a, m_ab, m_ca) first
    a, b, c = f[0]
    e = {tuple(sorted(p)): i for i, p in enumerate(edges.tolist())}
    m_ab, m_ca = len(v) + e[tuple(sorted((a, b)))], len(v) + e[tuple(sorted((c, a)))]
    assert np.asarray(op.faces)[0].tolist() == [a, m_ab, m_ca]


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------

def test_bad_input():
    v, f = grid(4, 3)
    nm = np.vstack([f, [[0, 1, len(v) - 1]], [[1, 0, len(v) - 2]]])     # edge (0,1) in 3 faces
    with pytest.raises(ValueError, match="non-manifold"):
        fm.loop_subdivision_operator(nm, len(v))
    with pytest.raises(ValueError, match=r"faces must hold indices in \[0, 5\)"):
        fm.loop_subdivision_operator(f, 5)
    with pytest.raises(ValueError, match="beta must be one of"):
        fm.loop_subdivision_operator(f, len(v), beta="catmull")
    with pytest.raises(ValueError, match="iterations"):
        fm.loop_subdivision_operator(f, len(v), iterations=-1)
    with pytest.raises(ValueError, match="repeat a vertex"):
        fm.loop_subdivision_operator(np.vstack([f, [[0, 0, 1]]]), len(v))
    with pytest.raises(ValueError, match=r"faces must have shape \(F, 3\)"):
        fm.loop_subdivision_operator(np.zeros((3, 4), np.int64), len(v))
    with pytest.raises(ValueError, match="at least one triangle"):
        fm.loop_subdivision_operator(np.zeros((0, 3), np.int64), len(v))
    op = fm.loop_subdivision_operator(f, len(v))
    with pytest.raises(ValueError, match=r"vertices must have shape \(\.\.\., 12, 3\)"):
        op(np.zeros((11, 3), np.float32))
    with pytest.raises(ValueError, match="mesh must be a facemocap_jax.Mesh"):
        fm.loop_subdivide(v)
    with pytest.raises(ValueError, match="ref_faces must have shape"):
        loop_reference_permutation(f, len(v), np.asarray(op.faces)[:-1])
