"""Mesh topology and per-mesh geometry, each written once (private).

Connectivity is plain numpy, run once per topology:

- :func:`unique_edges`: undirected edges ``(a, b)``, ``a < b``, lexicographic (the edge order
  that :mod:`facemocap_jax.subdivision` documents), the edge of each face side, faces per edge;
- :func:`one_ring`: the one-ring of every vertex as CSR rows over both edge directions;
- :func:`ring_table`: k-ring neighbours as a padded ``(V, K)`` int32 table (padded with the vertex
  itself) and a ``(V, K)`` bool mask;
- :func:`n_boundary_loops`: connected components of the boundary-edge graph.

Geometry:

- :func:`vertex_normals`: area-weighted, unnormalised vertex normals; traceable on JAX arrays
  (jit it in the caller), numpy in float64 on numpy arrays;
- :func:`closest_points`: closest point on a triangle mesh (libigl AABB tree, host, float64);
  :func:`barycentric` turns a closest point into weights of its triangle.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

# ----------------------------------------------------------------------------------------------
# connectivity (numpy, once per topology)
# ----------------------------------------------------------------------------------------------


def unique_edges(faces: np.ndarray, n_vertices: int):
    """Unique undirected edges of a triangle list.

    Parameters
    ----------
    faces : (F, 3) int
    n_vertices : int
        V (indices are below it).

    Returns
    -------
    edges : (E, 2) int64
        ``(a, b)`` with ``a <= b``, sorted lexicographically (the order of ``np.unique`` on
        ``a * V + b``); a face that repeats a vertex gives an edge ``(a, a)``.
    face_edge : (F, 3) int64
        Edge id of each face side, sides ``(f0, f1)``, ``(f1, f2)``, ``(f2, f0)``.
    counts : (E,) int64
        Number of face sides on each edge (1: boundary, 2: interior, 3+: non-manifold).
    """
    half = np.asarray(faces)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    lo = half.min(axis=1)
    hi = half.max(axis=1)
    key = lo * n_vertices + hi
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    edges = np.stack([uniq // n_vertices, uniq % n_vertices], axis=1)
    return edges, inverse.reshape(-1, 3), counts


class OneRing(NamedTuple):
    """One-ring neighbours in CSR form: entry ``i`` is the directed edge ``src[i] -> dst[i]``.

    Entries are sorted by ``(src, dst)``, so each vertex's neighbours are contiguous and
    ascending; ``slot[i]`` is the position of ``dst[i]`` in ``src[i]``'s row.
    """

    src: np.ndarray        # (2E,) int64
    dst: np.ndarray        # (2E,) int64
    edge: np.ndarray       # (2E,) int64, the undirected edge id of each entry
    slot: np.ndarray       # (2E,) int64
    valence: np.ndarray    # (V,) int64, neighbours per vertex
    rowstart: np.ndarray   # (V,) int64, first entry of each vertex


def one_ring(edges: np.ndarray, n_vertices: int) -> OneRing:
    """CSR one-ring from unique undirected edges (self-edges ``(a, a)`` are dropped).

    Parameters
    ----------
    edges : (E, 2) int
        Unique undirected edges (from :func:`unique_edges`).
    n_vertices : int

    Returns
    -------
    OneRing
    """
    edges = np.asarray(edges, dtype=np.int64)
    eid = np.flatnonzero(edges[:, 0] != edges[:, 1])
    a, b = edges[eid, 0], edges[eid, 1]
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    edge = np.concatenate([eid, eid])
    order = np.lexsort((dst, src))
    src, dst, edge = src[order], dst[order], edge[order]
    valence = np.bincount(src, minlength=n_vertices)
    rowstart = np.concatenate([[0], np.cumsum(valence)[:-1]]).astype(np.int64)
    slot = np.arange(src.size) - rowstart[src]
    return OneRing(src, dst, edge, slot, valence, rowstart)


def _padded(rows, cols, slot, valence, n_vertices: int):
    """CSR entries -> (V, K) table padded with the row's own vertex, and its mask."""
    k = max(int(valence.max(initial=0)), 1)
    table = np.repeat(np.arange(n_vertices, dtype=np.int64)[:, None], k, axis=1)
    mask = np.zeros((n_vertices, k), dtype=bool)
    table[rows, slot] = cols
    mask[rows, slot] = True
    return table.astype(np.int32), mask


def ring_table(faces: np.ndarray, n_vertices: int, rings: int = 1):
    """Padded k-ring neighbour table of a triangle mesh.

    Parameters
    ----------
    faces : (F, 3) int
    n_vertices : int
    rings : int, >= 1
        1: the one-ring; k: every vertex within k edges (the vertex itself excluded).

    Returns
    -------
    table : (V, K) int32
        Neighbour ids in ascending order, padded with the vertex's own id; K = the largest
        neighbourhood (at least 1).
    mask : (V, K) bool
        True on real neighbours.
    """
    edges, _, _ = unique_edges(faces, n_vertices)
    ring = one_ring(edges, n_vertices)
    if rings == 1:
        return _padded(ring.src, ring.dst, ring.slot, ring.valence, n_vertices)
    import scipy.sparse as sp

    a = sp.csr_matrix((np.ones(ring.src.size, dtype=np.int8), (ring.src, ring.dst)),
                      shape=(n_vertices, n_vertices))
    reach = a.copy()
    frontier = a.copy()
    for _ in range(rings - 1):
        frontier = (frontier @ a).astype(bool).astype(np.int8)
        reach = (reach + frontier).astype(bool).astype(np.int8)
    reach.setdiag(0)
    reach.eliminate_zeros()
    reach = reach.tocsr()
    reach.sort_indices()
    deg = np.diff(reach.indptr)
    rows = np.repeat(np.arange(n_vertices), deg)
    slot = np.arange(len(reach.indices)) - np.repeat(reach.indptr[:-1], deg)
    return _padded(rows, reach.indices, slot, deg, n_vertices)


def n_boundary_loops(edges: np.ndarray, counts: np.ndarray) -> int:
    """Number of boundary loops: connected components of the graph of the edges with
    ``counts == 1`` (from :func:`unique_edges`)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    b = edges[counts == 1]
    if b.size == 0:
        return 0
    ids, inv = np.unique(b.reshape(-1), return_inverse=True)
    inv = inv.reshape(-1, 2)
    g = sp.coo_matrix((np.ones(len(inv)), (inv[:, 0], inv[:, 1])), shape=(ids.size, ids.size))
    return int(connected_components(g, directed=False)[0])


# ----------------------------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------------------------

def cross(a, b):
    """Cross product over the last axis, written out (numpy or JAX arrays)."""
    xp = np if isinstance(a, np.ndarray) and isinstance(b, np.ndarray) else jnp
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def vertex_normals(vertices, faces):
    """Area-weighted vertex normals, unnormalised: the sum of the face normals around each
    vertex, each of length twice the face's area.

    Parameters
    ----------
    vertices : (V, 3) float
        JAX array (traceable; the caller jits) or numpy array (computed in numpy, same dtype).
    faces : (F, 3) int

    Returns
    -------
    (V, 3) float
        Zero at vertices used by no face (or only by degenerate faces).
    """
    p0, p1, p2 = (vertices[faces[:, k]] for k in range(3))
    fn = cross(p1 - p0, p2 - p0)                            # 2 * area * unit normal
    if isinstance(vertices, np.ndarray):
        n = np.zeros_like(vertices)
        for c in range(3):
            np.add.at(n, faces[:, c], fn)
        return n
    n = jnp.zeros_like(vertices)
    for c in range(3):
        n = n.at[faces[:, c]].add(fn)
    return n


def closest_points(points, vertices, faces):
    """Closest point on a triangle mesh for each point (libigl AABB tree, host, float64).

    Parameters
    ----------
    points : (N, 3) float
    vertices : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    closest : (N, 3) float64
    face : (N,) int64
        The triangle holding each closest point.
    distance : (N,) float64
    """
    import igl

    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64))
    f = np.ascontiguousarray(np.asarray(faces, dtype=np.int64))
    sq, tri, cp = igl.point_mesh_squared_distance(p, v, f)
    return (np.asarray(cp), np.asarray(tri, dtype=np.int64).ravel(),
            np.sqrt(np.maximum(np.asarray(sq).ravel(), 0.0)))


def barycentric(p, a, b, c):
    """Barycentric coordinates (N, 3) of points p in triangles (a, b, c), (N, 3) float each,
    clipped to be non-negative and renormalised (numpy, float64)."""
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    good = np.abs(den) > 1e-300
    den = np.where(good, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bc = np.stack([1.0 - v - w, v, w], axis=1)
    bc = np.where(good[:, None], bc, 1.0 / 3.0)
    bc = np.clip(bc, 0.0, None)
    return bc / bc.sum(axis=1, keepdims=True)
