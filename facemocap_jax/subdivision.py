"""Loop subdivision as a precomputed sparse operator (paper section 2, step 2).

The connectivity work (unique edges, one-ring neighbours, boundary detection, stencils) is plain
numpy, done once per topology by :func:`loop_subdivision_operator`. Applying the operator to
vertex positions is a jitted gather + weighted sum (a padded-ELL sparse product), batched over any
leading axes, so the K databank meshes or the T frames of an animation that share a topology are
subdivided in one call.

Vertex order of one step
------------------------
Original ("even") vertices keep their indices ``0 .. V-1``; then one new ("odd") vertex per unique
edge, ``V + e``, where edges ``e`` are the unique undirected edges ``(a, b)`` with ``a < b``
sorted lexicographically by ``(a, b)`` (the order of ``np.unique`` on ``a * V + b``). Each face
``(a, b, c)`` becomes, in this order, ``(a, m_ab, m_ca)``, ``(m_ab, b, m_bc)``,
``(m_ca, m_bc, c)``, ``(m_ab, m_bc, m_ca)`` (winding kept), where ``m_xy`` is the new vertex of
edge ``(x, y)``. Over several iterations the rule repeats on the subdivided mesh.
libigl and trimesh also put the original vertices first but number the edges differently:
:func:`loop_reference_permutation` maps their output order onto ours.

Stencils
--------
- interior even vertex of valence ``n``: ``(1 - n beta) v + beta * sum(neighbours)``, with
  ``beta="warren"``: ``3/(8n)`` for ``n > 3`` and ``3/16`` for ``n <= 3`` (libigl ``igl.loop``), or
  ``beta="loop"``: ``(1/n)(5/8 - (3/8 + 1/4 cos(2 pi / n))^2)`` (Loop 1987; trimesh);
- interior odd (edge) vertex: ``3/8 (a + b) + 1/8 (c + d)`` with ``c, d`` opposite the edge;
- boundary (crease) even vertex: ``3/4 v + 1/8`` each of its TWO neighbours along boundary edges
  (an interior edge that joins two boundary vertices does not count; trimesh counts it);
- boundary odd vertex: ``1/2 (a + b)``;
- a vertex on more than two boundary edges (a "bowtie" where two fans meet) is kept fixed;
  a vertex used by no face is copied unchanged.
Edges shared by three or more faces raise ``ValueError``.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float, Int

from ._topology import one_ring, unique_edges
from ._validate import (
    check_option,
    check_positive,
    default_float,
    float_array,
    index_array,
    is_concrete,
)
from .types import Mesh

__all__ = ["LoopOperator", "loop_subdivision_operator", "loop_subdivide",
           "apply_loop_operator", "loop_reference_permutation"]

_BETAS = ("warren", "loop")


# ----------------------------------------------------------------------------------------------
# numpy topology (once per mesh topology)
# ----------------------------------------------------------------------------------------------

class _Level(NamedTuple):
    """One subdivision step in numpy: stencils in padded-ELL form plus the new faces."""
    n_in: int
    edges: np.ndarray          # (E, 2) int64, a < b, lexicographic
    even_idx: np.ndarray       # (V, We) int32
    even_w: np.ndarray         # (V, We) float64
    odd_idx: np.ndarray        # (E, 4) int32
    odd_w: np.ndarray          # (E, 4) float64
    faces: np.ndarray          # (4F, 3) int64


def _beta(n: np.ndarray, beta: str) -> np.ndarray:
    n = n.astype(np.float64)
    safe = np.maximum(n, 1.0)
    if beta == "warren":
        return np.where(n > 3, 3.0 / (8.0 * safe), 3.0 / 16.0)
    return (5.0 / 8.0 - (3.0 / 8.0 + 0.25 * np.cos(2.0 * np.pi / safe)) ** 2) / safe


def _subdivide_level(faces: np.ndarray, n_vertices: int, beta: str) -> _Level:
    faces = np.asarray(faces, dtype=np.int64)
    V = int(n_vertices)
    degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | \
        (faces[:, 2] == faces[:, 0])
    if degenerate.any():
        i = int(np.flatnonzero(degenerate)[0])
        raise ValueError(f"faces must not repeat a vertex within a triangle; face {i} is "
                         f"{faces[i].tolist()} ({int(degenerate.sum())} such faces)")
    edges, face_edge, counts = unique_edges(faces, V)
    if counts.max(initial=0) > 2:
        bad = np.flatnonzero(counts > 2)
        raise ValueError(
            f"faces must form a manifold mesh (each edge in at most 2 triangles); "
            f"{bad.size} edges are non-manifold, e.g. edge {edges[bad[0]].tolist()} is shared "
            f"by {int(counts[bad[0]])} triangles")
    # opposite vertex of each face side (sides (f0,f1), (f1,f2), (f2,f0))
    opp = faces[:, [2, 0, 1]].reshape(-1)
    flat_edge = face_edge.reshape(-1)
    order = np.argsort(flat_edge, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    c = opp[order[start]]
    interior = counts == 2
    d = np.where(interior, opp[order[np.minimum(start + 1, flat_edge.size - 1)]], c)
    a, b = edges[:, 0], edges[:, 1]
    odd_idx = np.stack([a, b, np.where(interior, c, a), np.where(interior, d, b)], axis=1)
    odd_w = np.where(interior[:, None], np.array([[3 / 8, 3 / 8, 1 / 8, 1 / 8]]),
                     np.array([[0.5, 0.5, 0.0, 0.0]]))

    # one-ring neighbours (CSR over both edge directions), boundary-edge neighbours
    ring = one_ring(edges, V)
    src, dst, slot = ring.src, ring.dst, ring.slot          # slot: position in the vertex's ring
    valence, rowstart = ring.valence, ring.rowstart
    bnd = ~interior[ring.edge]
    nbnd = np.bincount(src, weights=bnd, minlength=V).astype(np.int64)
    width = 1 + int(valence.max(initial=0))
    width = max(width, 3)
    verts = np.arange(V)
    even_idx = np.repeat(verts[:, None], width, axis=1)
    even_w = np.zeros((V, width))
    bt = _beta(valence, beta)
    is_int = nbnd == 0
    # interior vertices (and isolated ones, valence 0 -> weight 1 on itself)
    even_w[:, 0] = np.where(is_int, 1.0 - valence * bt, 0.0)
    sel = is_int[src]
    even_idx[src[sel], 1 + slot[sel]] = dst[sel]
    even_w[src[sel], 1 + slot[sel]] = bt[src[sel]]
    # crease vertices: exactly two boundary edges
    crease = nbnd == 2
    even_w[crease, 0] = 0.75
    sel = crease[src] & bnd
    bslot = np.cumsum(sel) - 1
    bslot = bslot - np.concatenate([[0], np.cumsum(sel)])[rowstart[src]]
    even_idx[src[sel], 1 + bslot[sel]] = dst[sel]
    even_w[src[sel], 1 + bslot[sel]] = 0.125
    # corners (1 or 3+ boundary edges): fixed
    corner = (nbnd != 0) & ~crease
    even_w[corner, 0] = 1.0

    m = V + face_edge              # (F, 3): m_ab, m_bc, m_ca
    f0, f1, f2 = faces[:, 0], faces[:, 1], faces[:, 2]
    new_faces = np.stack([
        np.stack([f0, m[:, 0], m[:, 2]], 1),
        np.stack([m[:, 0], f1, m[:, 1]], 1),
        np.stack([m[:, 2], m[:, 1], f2], 1),
        np.stack([m[:, 0], m[:, 1], m[:, 2]], 1),
    ], axis=1).reshape(-1, 3)
    return _Level(V, edges, even_idx.astype(np.int32), even_w, odd_idx.astype(np.int32), odd_w,
                  new_faces)


def _levels(faces, n_vertices: int, iterations: int, beta: str) -> list[_Level]:
    out = []
    f, v = np.asarray(faces, dtype=np.int64), int(n_vertices)
    for _ in range(iterations):
        lev = _subdivide_level(f, v, beta)
        out.append(lev)
        f, v = lev.faces, v + lev.edges.shape[0]
    return out


def _level_matrix(lev: _Level) -> sp.csr_matrix:
    V, E = lev.n_in, lev.edges.shape[0]
    rows = np.concatenate([np.repeat(np.arange(V), lev.even_idx.shape[1]),
                           V + np.repeat(np.arange(E), 4)])
    cols = np.concatenate([lev.even_idx.reshape(-1), lev.odd_idx.reshape(-1)])
    vals = np.concatenate([lev.even_w.reshape(-1), lev.odd_w.reshape(-1)])
    m = sp.csr_matrix((vals, (rows, cols)), shape=(V + E, V))
    m.eliminate_zeros()
    return m


# ----------------------------------------------------------------------------------------------
# the operator (a pytree) and its jitted application
# ----------------------------------------------------------------------------------------------

class LoopOperator(eqx.Module):
    """Precomputed Loop subdivision of one topology: ``op(vertices) -> subdivided vertices``.

    Build it with :func:`loop_subdivision_operator`. Its stencil tables are array leaves (indices
    int32; weights in the default float dtype at build time, cast to the input's dtype when
    applied), so one compiled kernel serves any weights; ``iterations`` and the vertex counts are
    static metadata. Build it with x64 enabled to get float64 weights for float64 input (the
    weights are then exact to 1e-16 instead of 1e-8).

    Attributes
    ----------
    even_idx, even_w : tuple of (V_k, W_k) int32 / float arrays, one per iteration
        Even (original) vertex stencils, padded with zero weights.
    odd_idx, odd_w : tuple of (E_k, 4) int32 / float arrays, one per iteration
        Edge vertex stencils (boundary edges use two entries and two zero weights).
    faces : (F * 4**iterations, 3) int32
        Faces of the subdivided mesh, in the documented order.
    n_vertices : int
        Input vertex count V.
    n_out : int
        Output vertex count V'.
    iterations : int
    beta : str
    """

    even_idx: tuple
    even_w: tuple
    odd_idx: tuple
    odd_w: tuple
    faces: Int[Array, "Fp 3"]
    n_vertices: int = eqx.field(static=True)
    n_out: int = eqx.field(static=True)
    iterations: int = eqx.field(static=True)
    beta: str = eqx.field(static=True)

    def __call__(self, vertices):
        return apply_loop_operator(self, vertices)

    def matrix(self) -> sp.csr_matrix:
        """The composed operator as a ``scipy.sparse`` CSR matrix (V', V), float64."""
        m = sp.identity(self.n_vertices, format="csr")
        for k in range(self.iterations):
            V = int(self.even_idx[k].shape[0])
            E = int(self.odd_idx[k].shape[0])
            lev = _Level(V, np.zeros((E, 2), np.int64), np.asarray(self.even_idx[k]),
                         np.asarray(self.even_w[k], dtype=np.float64),
                         np.asarray(self.odd_idx[k]), np.asarray(self.odd_w[k], dtype=np.float64),
                         np.zeros((0, 3), np.int64))
            m = _level_matrix(lev) @ m
        return m.tocsr()


def loop_subdivision_operator(faces, n_vertices: int, *, iterations: int = 1,
                              beta: str = "warren") -> LoopOperator:
    """Precompute Loop subdivision for one triangle topology (numpy, once).

    Parameters
    ----------
    faces : (F, 3) int
        Triangles, indices in ``[0, n_vertices)``. Must be edge-manifold (each edge in one or two
        triangles); vertices used by no face are allowed and copied unchanged.
    n_vertices : int
        Number of vertices V of the meshes the operator will be applied to.
    iterations : int, default 1
        Subdivision steps; the output has ``F * 4**iterations`` faces.
    beta : {"warren", "loop"}
        Even-vertex weight: Warren's ``3/(8n)`` (libigl) or Loop's original (trimesh).

    Returns
    -------
    LoopOperator
        Callable: ``op(vertices (..., V, 3)) -> (..., V', 3)``, same dtype; ``op.faces`` are the
        subdivided faces (int32).

    Raises
    ------
    ValueError
        Bad shapes, indices out of range, a repeated vertex in a face, a non-manifold edge, a bad
        ``beta`` or ``iterations``.
    """
    n_vertices = check_positive(n_vertices, "n_vertices", integer=True)
    iterations = check_positive(iterations, "iterations", integer=True, allow_zero=True)
    check_option(beta, "beta", _BETAS)
    f = np.asarray(index_array(faces, "faces", (None, 3), upper=n_vertices, what="(F, 3)"))
    if f.shape[0] == 0:
        raise ValueError("faces must hold at least one triangle, got shape (0, 3)")
    levels = _levels(f, n_vertices, iterations, beta)
    n_out = n_vertices + sum(lev.edges.shape[0] for lev in levels)
    out_faces = levels[-1].faces if levels else f
    if n_out >= 2 ** 31:
        raise ValueError(f"subdivided mesh too large for int32 indices ({n_out} vertices)")
    return LoopOperator(
        even_idx=tuple(jnp.asarray(lev.even_idx) for lev in levels),
        even_w=tuple(jnp.asarray(lev.even_w, dtype=default_float()) for lev in levels),
        odd_idx=tuple(jnp.asarray(lev.odd_idx) for lev in levels),
        odd_w=tuple(jnp.asarray(lev.odd_w, dtype=default_float()) for lev in levels),
        faces=jnp.asarray(out_faces, dtype=jnp.int32),
        n_vertices=n_vertices, n_out=int(n_out), iterations=iterations, beta=beta)


def _gather_sum(x, idx, w):
    """sum_k w[:, k] * x[idx[:, k]] for x (N, C): unrolled over the (small) stencil width.

    Indices were range-checked when the operator was built, hence ``promise_in_bounds``
    (measurably faster than the default clamping on CPU).
    """
    w = w.astype(x.dtype)
    acc = w[:, 0:1] * x.at[idx[:, 0]].get(mode="promise_in_bounds")
    for k in range(1, idx.shape[1]):
        acc = acc + w[:, k:k + 1] * x.at[idx[:, k]].get(mode="promise_in_bounds")
    return acc


def _apply_channels(op: LoopOperator, x):
    """The per-topology kernel on (V, C) channels (C = 3 per mesh)."""
    for ei, ew, oi, ow in zip(op.even_idx, op.even_w, op.odd_idx, op.odd_w):
        x = jnp.concatenate([_gather_sum(x, ei, ew), _gather_sum(x, oi, ow)], axis=0)
    return x


@jax.jit
def _apply(op: LoopOperator, x):
    batch = x.shape[:-2]
    flat = x.reshape((-1, op.n_vertices, 3))
    # the (V, 3) kernel vmapped over the batch; measured on CPU (ICT face, 25 meshes): 57 ms,
    # against 74 ms for folding the batch into channels (V, 25*3) and transposing back
    out = jax.vmap(lambda v: _apply_channels(op, v))(flat)
    return out.reshape(batch + (op.n_out, 3))


def apply_loop_operator(op: LoopOperator, vertices) -> Float[Array, "... Vp 3"]:
    """Subdivide vertex positions with a precomputed operator (jitted sparse product).

    Parameters
    ----------
    op : LoopOperator
        From :func:`loop_subdivision_operator`.
    vertices : (..., V, 3) float
        One mesh or any batch (K meshes, T frames, ...) sharing ``op``'s topology. float32, or
        float64 with x64 enabled; integers become the default float.

    Returns
    -------
    (..., V', 3) float
        Subdivided positions, same dtype as ``vertices``; original vertices first, then one per
        edge (see the module docstring for the order).
    """
    if not isinstance(op, LoopOperator):
        raise ValueError(f"op must be a LoopOperator, got {type(op).__name__}")
    x = float_array(vertices, "vertices", finite=True)
    if x.ndim < 2 or x.shape[-1] != 3 or x.shape[-2] != op.n_vertices:
        raise ValueError(f"vertices must have shape (..., {op.n_vertices}, 3), got {x.shape}")
    if op.iterations == 0:
        return x
    return _apply(op, x)


def loop_subdivide(mesh: Mesh, *, iterations: int = 1, beta: str = "warren") -> Mesh:
    """Loop-subdivide a mesh (builds the operator, then applies it once).

    Parameters
    ----------
    mesh : Mesh
        Edge-manifold triangle mesh, V vertices, F faces.
    iterations : int, default 1
    beta : {"warren", "loop"}

    Returns
    -------
    Mesh
        ``F * 4**iterations`` faces; vertices in the documented order, dtype of
        ``mesh.vertices``. To subdivide many meshes of one topology, build
        :func:`loop_subdivision_operator` once and call it on the batch.
    """
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a facemocap_jax.Mesh, got {type(mesh).__name__}")
    if not is_concrete(mesh.faces):
        raise ValueError("mesh.faces must be concrete (connectivity is built in numpy): call "
                         "loop_subdivide outside jit, or build loop_subdivision_operator once and "
                         "jit the operator's application to the vertices")
    op = loop_subdivision_operator(np.asarray(mesh.faces), mesh.n_vertices,
                                   iterations=iterations, beta=beta)
    return Mesh(op(mesh.vertices), op.faces)


# ----------------------------------------------------------------------------------------------
# matching the vertex order of other implementations (for tests and comparisons)
# ----------------------------------------------------------------------------------------------

def _parents_and_coarse(ref_faces: np.ndarray, n_coarse: int):
    """From one subdivided level: edge endpoints of each new vertex and the coarse faces."""
    f = np.asarray(ref_faces, dtype=np.int64)
    n_fine = int(f.max()) + 1
    pairs = np.concatenate([f[:, [i, j]] for i in range(3) for j in range(3) if i != j])
    pairs = pairs[(pairs[:, 0] >= n_coarse) & (pairs[:, 1] < n_coarse)]
    pairs = np.unique(pairs, axis=0)
    cnt = np.bincount(pairs[:, 0] - n_coarse, minlength=n_fine - n_coarse)
    if (cnt != 2).any():
        raise ValueError("ref_faces do not look like one Loop step on top of "
                         f"{n_coarse} vertices (an edge vertex without exactly two parents)")
    parents = pairs[:, 1].reshape(-1, 2)           # sorted by child, then by parent id
    centre = (f >= n_coarse).all(axis=1)
    cf = parents[f[centre] - n_coarse].reshape(-1, 6)
    coarse = np.sort(cf, axis=1)[:, ::2]
    return parents, coarse


def loop_reference_permutation(faces, n_vertices: int, ref_faces, *, iterations: int = 1):
    """Map another Loop implementation's vertex order onto ours (libigl, trimesh, ...).

    Works for any implementation that, like ``igl.loop`` and
    ``trimesh.remesh.subdivide_loop``, keeps the original vertices first and appends one vertex
    per edge at each step (edge order arbitrary). Each reference edge vertex is identified by
    the two coarser vertices it is joined to in the reference faces (its edge ``(a, b)``), level
    by level.

    Parameters
    ----------
    faces : (F, 3) int
        The coarse faces given to both implementations.
    n_vertices : int
        Coarse vertex count (every vertex must be used by a face).
    ref_faces : (F * 4**iterations, 3) int
        The reference's subdivided faces.
    iterations : int

    Returns
    -------
    perm : (V',) int64
        ``ours[perm]`` is in the reference's order: reference vertex ``j`` is our vertex
        ``perm[j]``.
    """
    n_vertices = check_positive(n_vertices, "n_vertices", integer=True)
    iterations = check_positive(iterations, "iterations", integer=True, allow_zero=True)
    f = np.asarray(index_array(faces, "faces", (None, 3), upper=n_vertices, what="(F, 3)"),
                   dtype=np.int64)
    if f.shape[0] == 0:
        raise ValueError("faces must hold at least one triangle, got shape (0, 3)")
    levels = _levels(f, n_vertices, iterations, "warren")
    sizes = [n_vertices]
    for lev in levels:
        sizes.append(sizes[-1] + lev.edges.shape[0])
    ref = np.asarray(index_array(ref_faces, "ref_faces", (None, 3), what="(F', 3)"),
                     dtype=np.int64)
    if ref.size == 0:
        raise ValueError(f"ref_faces must have shape ({f.shape[0] * 4 ** iterations}, 3), "
                         f"got {ref.shape}")
    if ref.shape != (f.shape[0] * 4 ** iterations, 3) or ref.max() + 1 != sizes[-1]:
        raise ValueError(f"ref_faces must have shape ({f.shape[0] * 4 ** iterations}, 3) over "
                         f"{sizes[-1]} vertices, got {ref.shape} over {int(ref.max()) + 1}")
    parents_per_level = []
    for k in range(iterations, 0, -1):
        parents, ref = _parents_and_coarse(ref, sizes[k - 1])
        parents_per_level.append(parents)
    parents_per_level.reverse()
    perm = np.arange(n_vertices, dtype=np.int64)
    for k, lev in enumerate(levels):
        V = sizes[k]
        p = perm[parents_per_level[k]]              # our coarse ids of each ref edge
        key = p.min(axis=1) * V + p.max(axis=1)
        ours = lev.edges[:, 0] * V + lev.edges[:, 1]
        pos = np.searchsorted(ours, key)
        if (pos >= ours.size).any() or (ours[np.minimum(pos, ours.size - 1)] != key).any():
            raise ValueError("ref_faces use an edge that is not in faces")
        perm = np.concatenate([perm, V + pos])
    return perm
