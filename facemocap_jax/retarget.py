"""Retargeting by expression cloning (Noh & Neumann, "Expression cloning", SIGGRAPH 2001).

Paper section 5. A source animation (frames of a source mesh) is carried onto a target face:
each motion vector ``frame - source_neutral`` is re-expressed in the target's local surface frame
(direction) and re-sized by the ratio of the local surface extents (magnitude)::

    target_frame[j] = target_neutral[j] + M_j @ motion(j)
    M_j = F_t(j)^T diag(s_j) F_s(j)

``F_s``/``F_t`` are orthonormal frames (rows: tangent, bitangent, normal) of the source surface at
the point that corresponds to target vertex ``j`` and of the target at ``j``; ``s_j`` are the
per-axis scales (target extent / source extent of the same neighbourhood, measured in each
frame: Noh & Neumann's local bounding-box scaling).

Everything that depends only on the two neutral faces is precomputed once by :func:`clone_map`
into a :class:`CloneMap`; :func:`apply_clone` is then one jitted, frame-vectorized kernel
(gathers and explicit per-component multiply-adds). :func:`clone_motion` = both.

Same topology (the paper's case, e.g. a scan parameterized to the databank topology with
``fm.parameterize``) is the fast path: vertex ``j`` of the target corresponds to vertex ``j`` of
the source. For a different topology, :func:`build_correspondence` builds a dense
correspondence from landmark pairs (RBF deformation of the source onto the target landmarks,
then closest-point or cylindrical projection of every target vertex onto the deformed source
surface; source motion is interpolated barycentrically).

Local frames
------------
- normal: area-weighted vertex normal (sum of the unnormalised face normals around the vertex).
- tangent: the direction to one neighbour of the *target* vertex, projected into the tangent
  plane: the neighbour with the largest in-plane offset (chosen on the target, and the *same*
  neighbour, through the correspondence, on the source). Both choices are rotation-covariant,
  so a rotated target gives rotated frames.
- scales: bounding box of the k-ring neighbourhood offsets (including the vertex itself) in each
  frame; ``s_t``, ``s_b`` = target/source extent along tangent and bitangent. The normal scale is
  the geometric mean ``sqrt(s_t s_b)`` by default (``normal_scale="tangent"``): a near-flat
  neighbourhood has a tiny, meaningless extent along the normal. ``normal_scale="extent"`` uses
  the bounding-box ratio along the normal as in the paper. Every scale is clamped to
  ``[g / max_scale_ratio, g * max_scale_ratio]`` where ``g`` is the median of ``sqrt(s_t s_b)``
  over the valid vertices (so the clamp follows the global size ratio and works in any unit);
  default ``max_scale_ratio=2``.
- averaging: the matrices are then averaged over the target's one-ring ``averaging_passes``
  times (default 3, valid vertices only): a constant field (identity, similarity) stays exact, the per-vertex
  noise of the bounding boxes goes (ICT identity transfer: 1.11 -> 1.00 mm RMS).

Degenerate input
----------------
Vertices whose frame cannot be built (isolated vertices, only degenerate triangles around them,
zero-length neighbourhoods) are flagged ``valid = False`` in the map: their transfer matrix is
the mean of their valid neighbours' matrices, or ``g * I`` when no neighbour is valid. A
``UserWarning`` says how many vertices fell back. Non-finite frame values never spread: motion
is set to zero where a frame is not finite and the frame is flagged (``valid`` False, ``status``
``Status.non_finite`` in the :class:`CloneResult`), never raised: one bad frame does not stop a
take.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._batching import DENSE_CHUNK, map_frames
from ._topology import barycentric, closest_points, cross, ring_table, vertex_normals
from ._validate import (
    check_option,
    check_positive,
    check_surface,
    float_array,
    index_array,
    is_concrete,
)
from .rbf import RBF_KERNELS
from .types import Mesh, Status

__all__ = [
    "CloneMap",
    "CloneResult",
    "Correspondence",
    "build_correspondence",
    "clone_map",
    "apply_clone",
    "clone_motion",
    "fit_neutral_from_markers",
    "local_frames",
]

_NORMAL_SCALES = ("tangent", "extent")
_PROJECTIONS = ("closest", "cylindrical")


class Correspondence(eqx.Module):
    """Dense correspondence: each target vertex as a barycentric point of the source surface.

    Attributes
    ----------
    source_ids : (V', 3) int32
        Source vertex ids of the source triangle that holds each target vertex's point.
    weights : (V', 3) float
        Barycentric weights (non-negative, summing to one) on ``source_ids``.
    distance : (V',) float
        Distance from the target vertex to its point on the *deformed* source surface, in target
        units (0 for a same-topology identity correspondence).
    hit : (V',) bool
        True where the point came from the requested projection (cylindrical hit); False where
        the closest-point fallback was used. All True for ``projection="closest"``.
    """

    source_ids: Int[Array, "V 3"]
    weights: Float[Array, "V 3"]
    distance: Float[Array, " V"]
    hit: Bool[Array, " V"]


class CloneMap(eqx.Module):
    """Precomputed expression-cloning map for one (source, target) pair (a pytree).

    Attributes
    ----------
    matrix : (V', 3, 3) float
        Per-target-vertex transfer matrix ``M_j``: target motion = ``M_j @ source motion``.
    scales : (V', 3) float
        Per-axis scales (tangent, bitangent, normal) after clamping (diagnostic).
    valid : (V',) bool
        False where the local frame could not be built and the matrix is a fallback.
    source_neutral : (V, 3) float
        Source neutral vertices (motion = frame - source_neutral).
    target_neutral : (V', 3) float
        Target neutral vertices (output = target_neutral + transferred motion).
    source_ids, weights : (V', 3) int32 / float, or None
        Correspondence (None on the same-topology fast path: target vertex j <- source vertex j).
    """

    matrix: Float[Array, "V 3 3"]
    scales: Float[Array, "V 3"]
    valid: Bool[Array, " V"]
    source_neutral: Float[Array, "Vs 3"]
    target_neutral: Float[Array, "V 3"]
    source_ids: Int[Array, "V 3"] | None
    weights: Float[Array, "V 3"] | None

    @property
    def same_topology(self) -> bool:
        return self.source_ids is None

    @property
    def n_source_vertices(self) -> int:
        return int(self.source_neutral.shape[0])

    @property
    def n_target_vertices(self) -> int:
        return int(self.target_neutral.shape[0])


class CloneResult(NamedTuple):
    """Result of :func:`apply_clone` and :func:`clone_motion`.

    Attributes
    ----------
    frames : (T, V', 3) or (V', 3) float
        ``target_neutral + M_j @ (interpolated source motion)``; zero motion where a source
        value is NaN or inf.
    valid : (T,) or () bool
        True where the source frame was finite.
    status : (T,) or () int32
        :class:`~facemocap_jax.Status`: ``ok``, or ``non_finite`` (NaN or inf in the frame).
    """

    frames: Float[Array, "*T V 3"]
    valid: Bool[Array, " *T"]
    status: Int[Array, " *T"]


# ----------------------------------------------------------------------------------------------
# topology (numpy, once)
# ----------------------------------------------------------------------------------------------

def _face_checks(mesh: Mesh):
    """Count isolated vertices and degenerate triangles (numpy; for warnings)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area2 = np.linalg.norm(cr, axis=1)
    scale = np.ptp(v, axis=0).max() if len(v) > 1 else 1.0
    degenerate = area2 <= 1e-12 * max(scale, 1e-30) ** 2
    return int((~used).sum()), int(degenerate.sum())


# ----------------------------------------------------------------------------------------------
# numerics (jitted)
# ----------------------------------------------------------------------------------------------

def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _normalize(x, eps):
    ln = jnp.sqrt(_dot(x, x))
    ok = ln > eps
    return x / jnp.where(ok, ln, 1.0)[..., None], ok


@jax.jit
def _normals(vertices, faces):
    n = vertex_normals(vertices, faces)
    size = jnp.max(jnp.max(vertices, axis=0) - jnp.min(vertices, axis=0))
    eps = jnp.asarray(jnp.finfo(vertices.dtype).eps, vertices.dtype) * 10.0 * size * size
    return _normalize(n, eps)


def _frames(points, normals, table, mask, pick, eps):
    """Orthonormal frames (V, 3, 3) with rows (t, b, n), local offsets and validity.

    ``pick`` (V,) is the neighbour slot giving the tangent direction.
    """
    off = points[table] - points[:, None, :]                             # (V, K, 3)
    nb = off[jnp.arange(points.shape[0]), pick]                           # (V, 3)
    t = nb - _dot(nb, normals)[:, None] * normals
    t, ok_t = _normalize(t, eps)
    b = cross(normals, t)
    fr = jnp.stack([t, b, normals], axis=1)                              # (V, 3, 3)
    loc = jnp.stack([_dot(off, t[:, None, :]), _dot(off, b[:, None, :]),
                     _dot(off, normals[:, None, :])], axis=-1)           # (V, K, 3)
    big = jnp.asarray(jnp.inf, points.dtype)
    hi = jnp.maximum(jnp.max(jnp.where(mask[..., None], loc, -big), axis=1), 0.0)
    lo = jnp.minimum(jnp.min(jnp.where(mask[..., None], loc, big), axis=1), 0.0)
    return fr, hi - lo, ok_t


@jax.jit
def _build_matrices(tgt_pts, tgt_nrm, tgt_nok, src_pts, src_nrm, src_nok, table, mask,
                    max_scale_ratio, normal_extent):
    """Per-target-vertex transfer matrices from both frames (see module docstring)."""
    dt = tgt_pts.dtype
    n = tgt_pts.shape[0]
    size_t = jnp.max(jnp.max(tgt_pts, axis=0) - jnp.min(tgt_pts, axis=0))
    size_s = jnp.max(jnp.max(src_pts, axis=0) - jnp.min(src_pts, axis=0))
    feps = jnp.asarray(jnp.finfo(dt).eps, dt)
    eps_t = feps * 100.0 * size_t
    eps_s = feps * 100.0 * size_s
    # tangent neighbour: largest in-plane offset on the target
    off_t = tgt_pts[table] - tgt_pts[:, None, :]
    inplane = _dot(off_t, off_t) - _dot(off_t, tgt_nrm[:, None, :]) ** 2
    pick = jnp.argmax(jnp.where(mask, inplane, -1.0), axis=1)
    ft, ext_t, ok_tt = _frames(tgt_pts, tgt_nrm, table, mask, pick, eps_t)
    fs, ext_s, ok_st = _frames(src_pts, src_nrm, table, mask, pick, eps_s)
    has_nb = jnp.any(mask, axis=1)
    ok_ext = jnp.all(ext_s[:, :2] > eps_s, axis=1) & jnp.all(ext_t[:, :2] > eps_t, axis=1)
    valid = tgt_nok & src_nok & ok_tt & ok_st & has_nb & ok_ext
    safe = jnp.where(valid[:, None], ext_s, 1.0)
    ratio = jnp.where(valid[:, None], ext_t, 1.0) / safe
    tan_mean = jnp.sqrt(ratio[:, 0] * ratio[:, 1])
    s_n_ext = jnp.where(ext_s[:, 2] > eps_s, ext_t[:, 2] / jnp.where(ext_s[:, 2] > eps_s,
                                                                    ext_s[:, 2], 1.0), tan_mean)
    s_n = jnp.where(normal_extent, s_n_ext, tan_mean)
    scales = jnp.stack([ratio[:, 0], ratio[:, 1], s_n], axis=1)
    g = jnp.nanmedian(jnp.where(valid, tan_mean, jnp.nan))
    g = jnp.where(jnp.isfinite(g), g, size_t / jnp.where(size_s > 0, size_s, 1.0))
    lo = g / max_scale_ratio
    hi = g * max_scale_ratio
    scales = jnp.clip(scales, lo, hi)
    # M = F_t^T diag(s) F_s ; M[i, j] = sum_a ft[a, i] s[a] fs[a, j]
    m = jnp.einsum("vai,va,vaj->vij", ft, scales, fs)
    # fallback: mean of valid neighbours' matrices, else g * I
    eye = jnp.eye(3, dtype=dt)
    nb_valid = mask & valid[table]
    cnt = jnp.sum(nb_valid, axis=1)
    m_valid = jnp.where(valid[:, None, None], m, 0.0)
    nb_sum = jnp.sum(jnp.where(nb_valid[..., None, None], m_valid[table], 0.0), axis=1)
    m_nb = nb_sum / jnp.maximum(cnt, 1).astype(dt)[:, None, None]
    m_fb = jnp.where((cnt > 0)[:, None, None], m_nb, g * eye[None])
    m = jnp.where(valid[:, None, None], m, m_fb)
    s_fb = jnp.broadcast_to(g, (n, 3))
    scales = jnp.where(valid[:, None], scales, s_fb)
    return m, scales, valid


@jax.jit(static_argnames=("passes",))
def _smooth_matrices(m, valid, table, mask, passes):
    """Average each valid vertex's matrix with its valid one-ring neighbours', ``passes`` times."""
    w = (mask & valid[table]).astype(m.dtype)                            # (V, K)
    cnt = 1.0 + jnp.sum(w, axis=1)
    for _ in range(passes):
        nb = jnp.sum(m[table] * w[:, :, None, None], axis=1)
        m = jnp.where(valid[:, None, None], (m + nb) / cnt[:, None, None], m)
    return m


def local_frames(mesh: Mesh, *, rings: int = 2):
    """Per-vertex local frames of a mesh (the frames :func:`clone_map` uses on the target).

    Parameters
    ----------
    mesh : Mesh
        (V, 3) float vertices, (F, 3) int faces.
    rings : int
        Neighbourhood size (k-ring) used for the tangent choice and the extents.

    Returns
    -------
    frames : (V, 3, 3) float
        Rows: tangent, bitangent, area-weighted normal (orthonormal, right-handed).
    extents : (V, 3) float
        Bounding-box extents of the k-ring offsets along the three axes.
    valid : (V,) bool
        False for isolated / degenerate vertices (their frame is meaningless).
    """
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a facemocap_jax.Mesh, got {type(mesh).__name__}")
    rings = check_positive(rings, "rings", integer=True)
    if not is_concrete(mesh.faces):
        raise ValueError("mesh.faces must be concrete (the k-ring table is built in numpy): "
                         "call local_frames outside jit")
    table, mask = ring_table(np.asarray(mesh.faces), mesh.n_vertices, rings)
    return _local_frames(mesh.vertices, mesh.faces, jnp.asarray(table), jnp.asarray(mask))


@jax.jit
def _local_frames(vertices, faces, table, mask):
    nrm, nok = _normals(vertices, faces)
    size = jnp.max(jnp.max(vertices, axis=0) - jnp.min(vertices, axis=0))
    eps = jnp.asarray(jnp.finfo(vertices.dtype).eps, vertices.dtype) * 100.0 * size
    off = vertices[table] - vertices[:, None, :]
    inplane = _dot(off, off) - _dot(off, nrm[:, None, :]) ** 2
    pick = jnp.argmax(jnp.where(mask, inplane, -1.0), axis=1)
    fr, ext, ok_t = _frames(vertices, nrm, table, mask, pick, eps)
    return fr, ext, nok & ok_t & jnp.any(mask, axis=1)


# ----------------------------------------------------------------------------------------------
# correspondence for different topologies
# ----------------------------------------------------------------------------------------------

def _landmark_points(lm, mesh: Mesh, name: str):
    if lm is None:
        raise ValueError(f"{name} is required when the meshes have different topology "
                         "(vertex ids (L,) or points (L, 3)); got None")
    arr = np.asarray(lm)
    if arr.ndim == 1:
        idx = index_array(arr, name, (None,), upper=mesh.n_vertices, what="(L,)")
        return np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(idx)]
    pts = float_array(arr, name, (None, 3), what="(L,) vertex ids or (L, 3) points",
                      finite=True, allow_nan=False)
    return np.asarray(pts, dtype=np.float64)


def build_correspondence(source_neutral: Mesh, target_neutral: Mesh, *, source_landmarks,
                         target_landmarks, kernel: str = "thin_plate_spline",
                         smoothing: float = 0.0, projection: str = "closest",
                         axis_origin=None, axis_direction=(0.0, 1.0, 0.0)) -> Correspondence:
    """Dense correspondence between meshes of different topology, from landmark pairs.

    1. ``fm.rbf_deform`` moves the source neutral so its landmarks land on the target's.
    2. Every target vertex is projected onto the deformed source surface: ``"closest"`` = closest
       point (libigl ``point_mesh_squared_distance``); ``"cylindrical"`` = ``fm``'s cylindrical
       projection about ``axis_origin``/``axis_direction`` with barycentric output, falling back
       to the closest point for rays that miss (``hit = False`` there).
    3. The point is stored as (source triangle vertex ids, barycentric weights), so it refers to
       the *undeformed* source as well.

    This is numpy/libigl precompute, run once per (source, target) pair.

    Parameters
    ----------
    source_neutral, target_neutral : Mesh
        (V, 3) / (V', 3) float vertices; any topologies.
    source_landmarks, target_landmarks : (L,) int vertex ids or (L, 3) float points
        Corresponding landmarks, L >= 4 and not coplanar (for the affine part of the RBF).
    kernel : str
        RBF kernel passed to ``fm.rbf_deform``.
    smoothing : float
        RBF smoothing (0 = interpolate the landmarks exactly).
    projection : {"closest", "cylindrical"}
    axis_origin, axis_direction : (3,) float, optional
        Cylinder axis for ``projection="cylindrical"`` (default origin: the target's centroid).

    Returns
    -------
    Correspondence
        (V', 3) int32 source ids, (V', 3) float weights, (V',) distance, (V',) bool hit.
    """
    for m, nm in ((source_neutral, "source_neutral"), (target_neutral, "target_neutral")):
        if not isinstance(m, Mesh):
            raise ValueError(f"{nm} must be a facemocap_jax.Mesh, got {type(m).__name__}")
    check_option(projection, "projection", _PROJECTIONS)
    src_lm = _landmark_points(source_landmarks, source_neutral, "source_landmarks")
    tgt_lm = _landmark_points(target_landmarks, target_neutral, "target_landmarks")
    if len(src_lm) != len(tgt_lm):
        raise ValueError(f"source_landmarks and target_landmarks must have the same length, got "
                         f"{len(src_lm)} and {len(tgt_lm)}")
    if len(src_lm) < 4:
        raise ValueError(f"source_landmarks must hold at least 4 landmarks, got {len(src_lm)}")
    from .rbf import rbf_deform

    dt = source_neutral.vertices.dtype
    deformed = rbf_deform(source_neutral.vertices, jnp.asarray(src_lm, dt),
                          jnp.asarray(tgt_lm, dt), kernel=kernel, smoothing=smoothing)
    dverts = np.asarray(deformed, dtype=np.float64)
    sf = np.asarray(source_neutral.faces, dtype=np.int64)
    tv = np.asarray(target_neutral.vertices, dtype=np.float64)
    cp, tri, dist = closest_points(tv, dverts, sf)
    bc = barycentric(cp, dverts[sf[tri, 0]], dverts[sf[tri, 1]], dverts[sf[tri, 2]])
    hit = np.ones(len(tv), dtype=bool)
    if projection == "cylindrical":
        from .projection import project_cylindrical_info

        origin = tv.mean(axis=0) if axis_origin is None else np.asarray(axis_origin, np.float64)
        info = project_cylindrical_info(
            jnp.asarray(tv, dt), Mesh(jnp.asarray(dverts, dt), source_neutral.faces),
            axis_origin=origin, axis_direction=np.asarray(axis_direction, np.float64))
        h = np.asarray(info.hit).astype(bool)
        ctri = np.asarray(info.face).astype(np.int64)
        cbc = np.clip(np.asarray(info.barycentric, np.float64), 0.0, None)
        cbc = cbc / np.maximum(cbc.sum(axis=1, keepdims=True), 1e-300)
        tri = np.where(h, np.maximum(ctri, 0), tri)
        bc = np.where(h[:, None], cbc, bc)
        dist = np.where(h, np.linalg.norm(np.asarray(info.projected, np.float64) - tv, axis=1),
                        dist)
        hit = h
    fdt = target_neutral.vertices.dtype
    return Correspondence(jnp.asarray(sf[tri], jnp.int32), jnp.asarray(bc, fdt),
                          jnp.asarray(dist, fdt), jnp.asarray(hit))


# ----------------------------------------------------------------------------------------------
# public: clone_map / apply_clone / clone_motion
# ----------------------------------------------------------------------------------------------

def _same_faces(a: Mesh, b: Mesh) -> bool:
    if a.n_vertices != b.n_vertices or a.faces.shape != b.faces.shape:
        return False
    return bool(np.array_equal(np.asarray(a.faces), np.asarray(b.faces)))


def clone_map(source_neutral: Mesh, target_neutral: Mesh, *, correspondence=None,
              source_landmarks=None, target_landmarks=None, rings: int = 2,
              normal_scale: str = "tangent", max_scale_ratio: float = 2.0,
              averaging_passes: int = 3, max_distance=None,
              kernel: str = "thin_plate_spline", smoothing: float = 0.0,
              projection: str = "closest", warn: bool = True) -> CloneMap:
    """Precompute the expression-cloning map from a source face to a target face.

    Parameters
    ----------
    source_neutral : Mesh
        Source neutral face, (V, 3) float vertices, (F, 3) int faces.
    target_neutral : Mesh
        Target neutral face, (V', 3) float vertices (same dtype), (F', 3) int faces.
    correspondence : Correspondence, optional
        Precomputed correspondence (:func:`build_correspondence`). Default: identity when both
        meshes have the same faces (the fast path), else built from the landmarks.
    source_landmarks, target_landmarks : (L,) int or (L, 3) float, optional
        Landmark pairs, needed for different topologies without ``correspondence``.
    rings : int
        k-ring neighbourhood for the tangent choice and the local extents (default 2: on ICT
        identities it gives smoother scales than the one-ring).
    normal_scale : {"tangent", "extent"}
        Normal-axis scale: geometric mean of the tangent scales (default, robust on flat
        neighbourhoods) or the bounding-box ratio along the normal (paper; clamped).
    max_scale_ratio : float
        Clamp: every scale lies in ``[g / r, g * r]`` with ``g`` the median tangential scale.
    kernel, smoothing, projection
        Passed to :func:`build_correspondence` when it is built here.
    averaging_passes : int
        Passes of neighbourhood averaging of the transfer matrices over the target's one-ring
        (valid vertices only; 0 = none). Averaging keeps a constant field (identity,
        similarity) exact and removes per-vertex noise of the bounding-box scales.
    max_distance : float, optional
        Target vertices farther than this from their corresponding point on the deformed source
        (``Correspondence.distance``, target units) get a zero matrix: they keep the target
        neutral (e.g. the back of a scanned head when the source is a face mask). Different
        topology only; default None = no cut.
    warn : bool
        Warn about isolated vertices, degenerate triangles and fallback frames.

    Returns
    -------
    CloneMap
        ``matrix (V', 3, 3)``, ``scales (V', 3)``, ``valid (V',)`` and the neutrals.
    """
    for m, nm in ((source_neutral, "source_neutral"), (target_neutral, "target_neutral")):
        if not isinstance(m, Mesh):
            raise ValueError(f"{nm} must be a facemocap_jax.Mesh, got {type(m).__name__}")
    if source_neutral.vertices.dtype != target_neutral.vertices.dtype:
        raise ValueError(f"target_neutral must have the dtype of source_neutral "
                         f"({source_neutral.vertices.dtype}), got "
                         f"{target_neutral.vertices.dtype}")
    for m, nm in ((source_neutral, "source_neutral"), (target_neutral, "target_neutral")):
        check_surface(m.vertices, m.faces, nm)
    rings = check_positive(rings, "rings", integer=True)
    check_option(normal_scale, "normal_scale", _NORMAL_SCALES)
    check_option(projection, "projection", _PROJECTIONS)
    check_option(kernel, "kernel", RBF_KERNELS)
    ratio = check_positive(max_scale_ratio, "max_scale_ratio")
    if ratio < 1.0:
        raise ValueError(f"max_scale_ratio must be >= 1, got {max_scale_ratio!r}")
    dt = target_neutral.vertices.dtype
    if correspondence is None and _same_faces(source_neutral, target_neutral):
        corr = None
    elif correspondence is None:
        corr = build_correspondence(source_neutral, target_neutral,
                                    source_landmarks=source_landmarks,
                                    target_landmarks=target_landmarks, kernel=kernel,
                                    smoothing=smoothing, projection=projection)
    else:
        if not isinstance(correspondence, Correspondence):
            raise ValueError(f"correspondence must be a Correspondence "
                             f"(fm.build_correspondence), got {type(correspondence).__name__}")
        corr = correspondence
        if corr.source_ids.shape != (target_neutral.n_vertices, 3):
            raise ValueError(f"correspondence must have one entry per target vertex: "
                             f"source_ids shape ({target_neutral.n_vertices}, 3), got "
                             f"{tuple(corr.source_ids.shape)}")
        index_array(corr.source_ids, "correspondence.source_ids", (None, 3),
                    upper=source_neutral.n_vertices)
    if warn:
        for m, nm in ((source_neutral, "source_neutral"), (target_neutral, "target_neutral")):
            iso, deg = _face_checks(m)
            if iso or deg:
                warnings.warn(f"{nm} has {iso} isolated vertices and {deg} degenerate "
                              "triangles; their local frames fall back to neighbours' "
                              "(or identity) transfer", UserWarning, stacklevel=2)
    table, mask = ring_table(np.asarray(target_neutral.faces), target_neutral.n_vertices, rings)
    table, mask = jnp.asarray(table), jnp.asarray(mask)
    src_nrm, src_nok = _normals(source_neutral.vertices, source_neutral.faces)
    tgt_nrm, tgt_nok = _normals(target_neutral.vertices, target_neutral.faces)
    if corr is None:
        src_pts, s_nrm, s_nok = source_neutral.vertices, src_nrm, src_nok
        ids = w = None
    else:
        ids = corr.source_ids
        w = corr.weights.astype(dt)
        src_pts, s_nrm, s_nok = _interp_frame_inputs(source_neutral.vertices, src_nrm,
                                                     src_nok, ids, w)
    passes = check_positive(averaging_passes, "averaging_passes", integer=True,
                            allow_zero=True)
    m, scales, valid = _build_matrices(
        target_neutral.vertices, tgt_nrm, tgt_nok, src_pts, s_nrm, s_nok, table, mask,
        jnp.asarray(ratio, dt), jnp.asarray(normal_scale == "extent"))
    if passes:
        t1, k1 = (table, mask) if rings == 1 else (jnp.asarray(a) for a in ring_table(
            np.asarray(target_neutral.faces), target_neutral.n_vertices, 1))
        m = _smooth_matrices(m, valid, t1, k1, passes)
    if max_distance is not None:
        cut = check_positive(max_distance, "max_distance")
        if corr is not None:
            near = corr.distance <= jnp.asarray(cut, corr.distance.dtype)
            m = jnp.where(near[:, None, None], m, jnp.zeros((), m.dtype))
    if warn and is_concrete(valid):
        n_bad = int(np.size(valid) - np.count_nonzero(np.asarray(valid)))
        if n_bad:
            warnings.warn(f"{n_bad} target vertices have no usable local frame; their transfer "
                          "uses the mean of their neighbours' (or g * identity)", UserWarning,
                          stacklevel=2)
    return CloneMap(m, scales, valid, source_neutral.vertices, target_neutral.vertices, ids, w)


@jax.jit
def _interp_frame_inputs(src_verts, src_nrm, src_nok, ids, w):
    pts = jnp.sum(src_verts[ids] * w[..., None], axis=1)
    nrm = jnp.sum(src_nrm[ids] * w[..., None], axis=1)
    nrm, ok = _normalize(nrm, jnp.asarray(1e-6, src_verts.dtype))
    return pts, nrm, ok & jnp.all(src_nok[ids], axis=1)


def _apply_batch(matrix, src_neutral, tgt_neutral, ids, w, frames):
    """Frames (T, V, 3) -> (T, V', 3) target frames and a per-frame finite flag (T,).

    Written for the whole batch with explicit broadcasting (batch axis first): XLA on the CPU
    runs this several times faster than a vmapped per-frame 3x3 product. Per component:
    ``out = tn + M[:, :, 0] * dx + M[:, :, 1] * dy + M[:, :, 2] * dz`` (columns of M).
    """
    # cheap exact-enough flag: a float sum is non-finite iff a value is NaN/inf (or, for
    # values > ~1e33, overflows; apply_clone re-checks flagged frames exactly on the host).
    # Taken on the raw frames (the neutral is finite): reducing ``frames - neutral`` instead
    # made XLA-CPU run the whole kernel ~1.7x slower.
    ok = jnp.isfinite(jnp.sum(frames.reshape(frames.shape[0], -1 if frames.shape[0] else 0),
                              axis=1))
    d = frames - src_neutral[None]
    if ids is not None:
        # planar gathers (T, V) per component; the barriers keep XLA from fusing (and
        # recomputing) the gathers inside their consumers, which is ~5-10x slower on the CPU
        planes = []
        for c in range(3):
            x = jax.lax.optimization_barrier(d[:, :, c])
            g = [x.at[:, ids[:, k]].get(mode="promise_in_bounds") for k in range(3)]
            planes.append(g[0] * w[None, :, 0] + g[1] * w[None, :, 1] + g[2] * w[None, :, 2])
        dx, dy, dz = jax.lax.optimization_barrier(planes)
        fin = jnp.isfinite(dx) & jnp.isfinite(dy) & jnp.isfinite(dz)
        dx, dy, dz = (jnp.where(fin, x, 0.0) for x in (dx, dy, dz))
        m = matrix
        out = jnp.stack([tgt_neutral[None, :, i] + m[None, :, i, 0] * dx + m[None, :, i, 1] * dy
                         + m[None, :, i, 2] * dz for i in range(3)], axis=-1)
        return out, ok
    fin = (jnp.isfinite(d[:, :, 0:1]) & jnp.isfinite(d[:, :, 1:2]) & jnp.isfinite(d[:, :, 2:3]))
    d = jnp.where(fin, d, 0.0)
    out = tgt_neutral[None] + (matrix[None, :, :, 0] * d[:, :, 0:1]
                               + matrix[None, :, :, 1] * d[:, :, 1:2]
                               + matrix[None, :, :, 2] * d[:, :, 2:3])
    return out, ok


@jax.jit
def _apply(offset, cmap: CloneMap, frames):
    del offset  # frames are independent (the _batching kernel contract)
    return _apply_batch(cmap.matrix, cmap.source_neutral, cmap.target_neutral, cmap.source_ids,
                        cmap.weights, frames)


def apply_clone(cmap: CloneMap, frames) -> CloneResult:
    """Carry source frames onto the target with a precomputed :class:`CloneMap`.

    Like every per-frame stage, bad frame values are flagged, not raised: a frame holding NaN or
    inf gets zero motion there (the target neutral) and ``status`` ``Status.non_finite``.

    Parameters
    ----------
    cmap : CloneMap
        From :func:`clone_map`.
    frames : (T, V, 3) or (V, 3) float
        Source frames (same dtype as the map), V = ``cmap.n_source_vertices``.

    Returns
    -------
    CloneResult
        ``frames (T, V', 3)`` (or ``(V', 3)``), ``valid (T,)`` and ``status (T,)`` (or ``()``).
    """
    if not isinstance(cmap, CloneMap):
        raise ValueError(f"cmap must be a CloneMap (fm.clone_map), got {type(cmap).__name__}")
    nv = cmap.n_source_vertices
    f = float_array(frames, "frames")
    if f.ndim not in (2, 3) or f.shape[-1] != 3 or f.shape[-2] != nv:
        raise ValueError(f"frames must have shape (T, {nv}, 3) or ({nv}, 3) (V = the source "
                         f"neutral's vertex count), got {tuple(f.shape)}")
    if f.dtype != cmap.matrix.dtype:
        raise ValueError(f"frames must have the dtype of the clone map ({cmap.matrix.dtype}), "
                         f"got {f.dtype}")
    single = f.ndim == 2
    # padded to a bucket / fixed chunks of frames (_batching); NaN padding frames are flagged
    out, ok = map_frames(_apply, (cmap,), (f[None] if single else f,), fill=np.nan,
                         chunk=DENSE_CHUNK)
    if single:
        out, ok = out[0], ok[0]
    if is_concrete(ok) and not bool(np.all(np.asarray(ok))):
        # the kernel's flag is a sum test: confirm the flagged frames exactly
        okn = np.atleast_1d(np.asarray(ok)).copy()
        fr = np.asarray(f).reshape((-1, nv, 3))
        for i in np.flatnonzero(~okn):
            okn[i] = bool(np.isfinite(fr[i]).all())
        ok = jnp.asarray(okn[0] if single else okn)
    status = jnp.where(ok, Status.ok, Status.non_finite).astype(jnp.int32)
    return CloneResult(out, ok, status)


def clone_motion(source_neutral: Mesh, source_frames, target_neutral: Mesh, *,
                 correspondence=None, source_landmarks=None, target_landmarks=None,
                 **map_options) -> CloneResult:
    """Expression cloning: ``apply_clone(clone_map(source_neutral, target_neutral), frames)``.

    Parameters
    ----------
    source_neutral : Mesh
        (V, 3) float vertices, (F, 3) faces.
    source_frames : (T, V, 3) or (V, 3) float
        Source animation.
    target_neutral : Mesh
        (V', 3) float vertices, (F', 3) faces (same topology as the source, or any topology with
        ``correspondence`` or landmark pairs).
    correspondence, source_landmarks, target_landmarks, **map_options
        See :func:`clone_map`.

    Returns
    -------
    CloneResult
        ``frames``, ``valid``, ``status``: see :func:`apply_clone`.
    """
    if isinstance(source_neutral, Mesh):
        nv = source_neutral.n_vertices
        shp = tuple(np.shape(source_frames))
        if len(shp) not in (2, 3) or shp[-1] != 3 or shp[-2] != nv:
            raise ValueError(f"source_frames must have shape (T, {nv}, 3) or ({nv}, 3) (V = the "
                             f"source neutral's vertex count), got {shp}")
    cmap = clone_map(source_neutral, target_neutral, correspondence=correspondence,
                     source_landmarks=source_landmarks, target_landmarks=target_landmarks,
                     **map_options)
    return apply_clone(cmap, source_frames)


def fit_neutral_from_markers(databank_neutral: Mesh, feature_idx, markers, *,
                             kernel: str = "thin_plate_spline", smoothing: float = 0.0) -> Mesh:
    """A performer's neutral face from neutral markers, when there is no scan (lower quality).

    RBF-deforms the databank neutral so its feature vertices land on the (scaled, normalized)
    neutral-pose markers. Only the M marker positions constrain the shape; everything between
    them is the databank face's shape, smoothly bent. Prefer a scan parameterized with
    ``fm.parameterize`` to the databank topology when one exists.

    Parameters
    ----------
    databank_neutral : Mesh
        (V, 3) float vertices, (F, 3) faces.
    feature_idx : (M,) int
        Databank vertex id of each marker, M >= 4 (e.g. ``fm.mpeg4.ICT_FEATURE_VERTICES``).
    markers : (M, 3) float
        Neutral marker positions in databank space (same dtype), no NaN.
    kernel : str
        RBF kernel (``fm.rbf_deform``).
    smoothing : float
        RBF smoothing (0 = markers reproduced exactly).

    Returns
    -------
    Mesh
        The databank topology with the fitted vertices (same dtype).
    """
    if not isinstance(databank_neutral, Mesh):
        raise ValueError(f"databank_neutral must be a facemocap_jax.Mesh, got "
                         f"{type(databank_neutral).__name__}")
    idx = index_array(feature_idx, "feature_idx", (None,), upper=databank_neutral.n_vertices,
                      what="(M,)")
    m = idx.shape[0]
    mk = float_array(markers, "markers", (m, 3), what=f"({m}, 3) (one row per feature_idx)",
                     finite=True, allow_nan=False)
    if m < 4:
        raise ValueError(f"feature_idx must hold at least 4 vertices, got {m}")
    if len(np.unique(np.asarray(idx))) != m:
        raise ValueError("feature_idx must not repeat a vertex")
    if mk.dtype != databank_neutral.vertices.dtype:
        raise ValueError(f"markers must have the dtype of databank_neutral "
                         f"({databank_neutral.vertices.dtype}), got {mk.dtype}")
    from .rbf import rbf_deform

    v = databank_neutral.vertices
    out = rbf_deform(v, v[idx], mk, kernel=kernel, smoothing=smoothing)
    return databank_neutral.with_vertices(out)
