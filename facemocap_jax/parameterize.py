"""Consistent parameterization of face scans (paper section 2).

A coarse *generic* face is fitted to every scan so that all scans share one topology:

1. :func:`facemocap_jax.rbf_deform` carries the generic's landmark vertices onto the scan's
   landmarks and moves every other vertex smoothly with them;
2. :func:`facemocap_jax.loop_subdivision_operator` subdivides the deformed generic (``iterations``
   Loop steps, ``F * 4**iterations`` faces; original vertices first, so the landmark ids stay
   valid);
3. :func:`facemocap_jax.project_cylindrical` moves each vertex along the ray from a vertical axis
   through it onto the scan;
4. optionally, vertices whose ray missed the scan get their offset by a light Laplacian (harmonic)
   fill from their neighbours' offsets (only misses move).

The generic itself is built once by :func:`decimate_face`: "generic = ICT face region decimated to
~1,485 triangles" (``fast_simplification``, quadric decimation). The library ships no ICT data;
the user runs :func:`decimate_face` on their copy (``ict_facekit_face.npz``: ``neutral[:9409]``
with ``face_tris``).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._topology import n_boundary_loops, ring_table, unique_edges
from ._validate import check_positive, check_surface, float_array, index_array
from .projection import project_cylindrical, snap_to_surface
from .rbf import rbf_deform
from .subdivision import loop_subdivision_operator
from .types import Mesh

__all__ = ["ParameterizeResult", "decimate_face", "parameterize", "snap_landmarks"]


class ParameterizeResult(NamedTuple):
    """Output of :func:`parameterize`.

    Attributes
    ----------
    mesh : Mesh
        The subdivided generic topology fitted to the scan, (V', 3) vertices, F * 4**s faces.
    hit : (V',) bool
        True where the cylindrical ray hit the scan (False: the vertex was filled).
    deformed : (V', 3) float
        The RBF-deformed, subdivided generic before projection.
    landmark_error : (L,) float
        Distance from each fitted landmark vertex to its scan landmark (scan units).
    """

    mesh: Mesh
    hit: Bool[Array, " Vp"]
    deformed: Float[Array, "Vp 3"]
    landmark_error: Float[Array, " L"]


def _check_mesh(mesh, name: str) -> Mesh:
    if not isinstance(mesh, Mesh):
        raise ValueError(f"{name} must be a facemocap_jax.Mesh, got {type(mesh).__name__}")
    return mesh


def decimate_face(mesh: Mesh, *, target_faces: int = 1485, feature_idx=(), aggressiveness=7):
    """Coarse generic face from a dense face mesh by quadric decimation.

    Unused vertices are dropped first. Decimation uses ``fast_simplification.simplify``
    (Fast-Quadric-Mesh-Simplification). Each feature vertex in ``feature_idx`` is then mapped to
    the nearest coarse vertex (distinct vertices, nearest first) and that coarse vertex is moved
    onto the feature's exact position, so landmarks stay where they were.
    "generic = ICT face region decimated to ~1,485 triangles": on ICT-FaceKit's face region
    (``neutral[:9409]``, ``face_tris``) the defaults give 781 vertices / 1,484 triangles.

    Parameters
    ----------
    mesh : Mesh
        Dense edge-manifold face mesh (V, F).
    target_faces : int, default 1485
        Wanted number of triangles (the result is within a few of it).
    feature_idx : (K,) int, optional
        Feature vertex ids of ``mesh`` (e.g. ICT ``landmarks68``) to keep.
    aggressiveness : int, default 7
        ``agg`` of ``fast_simplification`` (higher: closer to ``target_faces``).

    Returns
    -------
    coarse : Mesh
        The decimated mesh (float32 vertices unless the input was float64 under x64).
    kept_index : (K,) int32
        Coarse vertex id of each feature vertex.

    Raises
    ------
    ValueError
        ``target_faces`` not in ``[4, F)``, feature ids out of range, more features than coarse
        vertices, or a decimation that produced non-manifold edges or changed the number of
        boundary loops (holes of eyes/mouth and the outer boundary must survive).
    """
    import fast_simplification

    mesh = _check_mesh(mesh, "mesh")
    faces = np.asarray(mesh.faces, dtype=np.int64)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    n_f = faces.shape[0]
    target_faces = check_positive(target_faces, "target_faces", integer=True)
    if not 4 <= target_faces < n_f:
        raise ValueError(f"target_faces must be in [4, {n_f}) for this mesh, got {target_faces}")
    keep = np.asarray(index_array(np.asarray(feature_idx).reshape(-1),
                                  "feature_idx", (None,), upper=mesh.n_vertices))
    aggressiveness = check_positive(aggressiveness, "aggressiveness", integer=True)
    used, inv = np.unique(faces.reshape(-1), return_inverse=True)
    f = inv.reshape(-1, 3)
    v = verts[used]
    e0, _, c0 = unique_edges(f, v.shape[0])
    if c0.max() > 2:
        raise ValueError("mesh must be edge-manifold (an edge is shared by 3+ triangles)")
    loops0 = n_boundary_loops(e0, c0)
    pts, tri = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32),
                                            target_count=int(target_faces),
                                            agg=int(aggressiveness))
    tri = np.asarray(tri, dtype=np.int64)
    u2, inv2 = np.unique(tri.reshape(-1), return_inverse=True)
    tri = inv2.reshape(-1, 3)
    pts = np.asarray(pts, dtype=np.float64)[u2]
    e1, _, c1 = unique_edges(tri, pts.shape[0])
    if c1.max() > 2:
        raise ValueError("decimation produced non-manifold edges; try another target_faces "
                         "or aggressiveness")
    loops1 = n_boundary_loops(e1, c1)
    if loops1 != loops0:
        raise ValueError(f"decimation changed the number of boundary loops ({loops0} -> "
                         f"{loops1}); try another target_faces or aggressiveness")
    if keep.size > pts.shape[0]:
        raise ValueError(f"feature_idx has {keep.size} entries but the coarse mesh has only "
                         f"{pts.shape[0]} vertices")
    kept = np.empty(keep.size, dtype=np.int64)
    if keep.size:
        from scipy.spatial import cKDTree

        target = verts[keep]
        k = min(pts.shape[0], 16)
        dist, cand = cKDTree(pts).query(target, k=k)
        dist, cand = dist.reshape(keep.size, -1), cand.reshape(keep.size, -1)
        taken: set[int] = set()
        for i in np.argsort(dist[:, 0], kind="stable"):
            for c in cand[i]:
                if int(c) not in taken:
                    kept[i] = c
                    taken.add(int(c))
                    break
            else:
                raise ValueError(f"feature_idx: no free coarse vertex near feature {int(keep[i])}")
        pts[kept] = target
    out_dtype = mesh.vertices.dtype
    coarse = Mesh(jnp.asarray(pts, dtype=out_dtype), tri.astype(np.int32))
    return coarse, jnp.asarray(kept, dtype=jnp.int32)


def _snap(points, scan: Mesh):
    """Closest points on ``scan`` (float64 numpy), the points taken in the scan's dtype."""
    snapped, dist = snap_to_surface(jnp.asarray(points, dtype=scan.vertices.dtype), scan)
    return np.asarray(snapped, dtype=np.float64), np.asarray(dist, dtype=np.float64)


def _bbox_diagonal(mesh: Mesh) -> float:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def snap_landmarks(scan: Mesh, rough, *, max_move=None):
    """Snap roughly placed landmarks onto the scan surface (semi-automatic landmarking).

    Parameters
    ----------
    scan : Mesh
        The scan.
    rough : (L, 3) float
        Approximate landmark positions (e.g. clicked in a viewer, or mapped from a template).
    max_move : float, optional
        Largest acceptable snap distance; default 2% of the scan's bounding-box diagonal.

    Returns
    -------
    snapped : (L, 3) float
        Closest points on the scan (dtype of ``rough``).
    moved_far : (L,) bool
        True where the snap moved a landmark farther than ``max_move`` (check those by hand).
    distance : (L,) float
        Snap distances.
    """
    scan = _check_mesh(scan, "scan")
    r = float_array(rough, "rough", (None, 3), what="(L, 3)", finite=True, allow_nan=False)
    if r.shape[0] == 0:
        raise ValueError("rough must hold at least one landmark, got shape (0, 3)")
    limit = 0.02 * _bbox_diagonal(scan) if max_move is None else \
        check_positive(max_move, "max_move")
    snapped, dist = _snap(r, scan)
    return (jnp.asarray(snapped, dtype=r.dtype), jnp.asarray(dist > limit),
            jnp.asarray(dist, dtype=r.dtype))


@partial(jax.jit, static_argnames=("iterations",))
def _fill_misses(projected, deformed, hit, nbr, nbr_mask, *, iterations: int):
    """Harmonic fill of the offsets of missed vertices (Jacobi iterations; hits fixed)."""
    dt = projected.dtype
    hitf = hit[:, None]
    offset = jnp.where(hitf, projected - deformed, jnp.zeros((), dt))
    m = nbr_mask.astype(dt)
    cnt = jnp.maximum(m.sum(axis=1), jnp.ones((), dt))[:, None]

    def body(_, off):
        mean = (off[nbr] * m[:, :, None]).sum(axis=1) / cnt
        return jnp.where(hitf, off, mean)

    offset = jax.lax.fori_loop(0, iterations, body, offset)
    return deformed + offset


def parameterize(generic: Mesh, generic_landmarks, scan: Mesh, scan_landmarks, *,
                 iterations: int = 2, kernel: str = "thin_plate_spline", smoothing=0.0,
                 axis_origin=None, axis_direction=(0.0, 1.0, 0.0), beta: str = "warren",
                 max_landmark_distance=None, fill_iterations: int = 50) -> ParameterizeResult:
    """Fit the generic face topology to a scan: RBF deform, Loop subdivide, project.

    Parameters
    ----------
    generic : Mesh
        Coarse generic face (V, F), e.g. from :func:`decimate_face`.
    generic_landmarks : (L,) int
        Landmark vertex ids of ``generic``, L >= 4, distinct.
    scan : Mesh
        The scan (any topology), in any units; ``scan_landmarks`` use the same units.
    scan_landmarks : (L, 3) float
        Landmark positions on the scan, in the order of ``generic_landmarks``.
    iterations : int, default 2
        Loop steps (2 turns 1,485 triangles into 23,760).
    kernel, smoothing
        RBF options, see :func:`facemocap_jax.rbf_deform`.
    axis_origin, axis_direction
        Cylinder axis, see :func:`facemocap_jax.project_cylindrical`.
    beta : {"warren", "loop"}
        Loop even-vertex weights.
    max_landmark_distance : float, optional
        A scan landmark farther than this from the scan surface is an error; default 2% of
        the scan's bounding-box diagonal.
    fill_iterations : int, default 50
        Jacobi steps of the harmonic fill that gives vertices whose ray missed the scan their
        offset from their neighbours'; 0: misses stay at their deformed position.

    Returns
    -------
    ParameterizeResult
        ``mesh`` (V', 3) with faces ``F * 4**iterations``, ``hit`` (V',) bool, ``deformed``
        (V', 3), ``landmark_error`` (L,). Float dtype follows ``generic.vertices``.

    Raises
    ------
    ValueError
        Landmark counts differ, ids out of range or repeated, fewer than 4 landmarks, scan
        landmarks off the scan, non-manifold generic, a generic or scan of zero area (its
        vertices identical or collinear).
    """
    generic = _check_mesh(generic, "generic")
    scan = _check_mesh(scan, "scan")
    check_surface(generic.vertices, generic.faces, "generic")
    check_surface(scan.vertices, scan.faces, "scan")
    gl = np.asarray(index_array(generic_landmarks, "generic_landmarks", (None,),
                                upper=generic.n_vertices, what="(L,)"))
    sl = float_array(scan_landmarks, "scan_landmarks", (None, 3), what="(L, 3)", finite=True,
                     allow_nan=False)
    if sl.shape[0] != gl.shape[0]:
        raise ValueError(f"scan_landmarks must have one row per generic landmark "
                         f"({gl.shape[0]}), got {sl.shape[0]}")
    if gl.shape[0] < 4:
        raise ValueError(f"need at least 4 landmark pairs, got {gl.shape[0]}")
    if np.unique(gl).size != gl.size:
        raise ValueError("generic_landmarks must be distinct vertex ids")
    iterations = check_positive(iterations, "iterations", integer=True, allow_zero=True)
    fill_iterations = check_positive(fill_iterations, "fill_iterations", integer=True,
                                     allow_zero=True)
    limit = 0.02 * _bbox_diagonal(scan) if max_landmark_distance is None else \
        check_positive(max_landmark_distance, "max_landmark_distance")
    _, dist = _snap(sl, scan)
    far = np.flatnonzero(dist > limit)
    if far.size:
        raise ValueError(f"scan_landmarks must lie on the scan (within {limit:.4g}); landmarks "
                         f"{far.tolist()} are {np.round(dist[far], 4).tolist()} away")
    dt = generic.vertices.dtype
    gv = generic.vertices
    sl = sl.astype(dt)
    coarse = rbf_deform(gv, gv[jnp.asarray(gl)], sl, kernel=kernel, smoothing=smoothing)
    op = loop_subdivision_operator(np.asarray(generic.faces), generic.n_vertices,
                                   iterations=iterations, beta=beta)
    deformed = op(coarse)
    projected, hit = project_cylindrical(deformed, scan, axis_origin=axis_origin,
                                         axis_direction=axis_direction)
    projected = jnp.asarray(projected, dtype=dt)
    hit = jnp.asarray(hit, dtype=bool)
    if fill_iterations > 0:
        nbr, mask = (jnp.asarray(a) for a in ring_table(np.asarray(op.faces), op.n_out))
        fitted = _fill_misses(projected, deformed, hit, nbr, mask, iterations=fill_iterations)
    else:
        fitted = jnp.where(hit[:, None], projected, deformed)
    err = jnp.linalg.norm(fitted[jnp.asarray(gl)] - sl, axis=-1)
    return ParameterizeResult(Mesh(fitted, op.faces), hit, deformed, err)
