"""Cylindrical projection of points onto a scan surface (paper section 2, last step).

Each point ``p`` moves along the half-line that starts on the cylinder axis, runs perpendicular to
the axis and passes through ``p``, to where that half-line meets the scan. When the half-line meets
the scan several times, the hit whose distance from the axis (radius) is closest to the point's own
radius is chosen. Points with no hit keep their position and are flagged ``hit=False``.

Design: a cylindrical acceleration structure is built once in numpy (:func:`cylindrical_index`):
every triangle is expressed in the axis frame ``(x, y, h)`` and registered in each ``(theta,
height)`` cell its angular and height extent touch (triangles straddling ``theta = +-pi`` wrap
around; triangles whose projection surrounds or touches the axis go into every angular cell of
their height range). Cells are stored as CSR (``cell_start``, ``cell_tris``). The query
(:func:`project_cylindrical`) is jitted: per point it finds its cell, gathers the cell's candidate
triangles (padded to the largest cell, masked) and runs a vectorized Moller-Trumbore test of the
ray ``(0, 0, h) + t (cos theta, sin theta, 0)``, ``t > 0``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._checks import check_positive, float_array, is_concrete
from .types import Mesh

__all__ = ["CylIndex", "ProjectionInfo", "cylindrical_index", "project_cylindrical",
           "project_cylindrical_info", "snap_to_surface"]

_DEFAULT_CHUNK = 4096
_TARGET_PER_CELL = 4.0  # mean triangles per occupied cell for the automatic bin count


class CylIndex(eqx.Module):
    """Cylindrical acceleration structure of a scan (a pytree; build with :func:`cylindrical_index`).

    Attributes
    ----------
    origin : (3,) float
        A point on the cylinder axis (world coordinates).
    frame : (3, 3) float
        Orthonormal rows ``(e1, e2, axis)``; local coordinates are ``(p - origin) @ frame.T`` and
        ``theta = atan2(y, x)`` in ``[-pi, pi)``.
    tris : (F, 9) float
        Per triangle, in local coordinates: ``v0``, ``v1 - v0``, ``v2 - v0`` (vertex order of
        ``faces``).
    cell_start : (C + 1,) int32
        CSR offsets into ``cell_tris``; cell ``c = height_bin * n_theta + theta_bin``.
    cell_tris : (P,) int32
        Triangle ids, grouped by cell.
    h0, dh : () float
        Height of the first height bin's lower edge and the bin height.
    faces : (F, 3) int32
        The scan's faces (kept so barycentric coordinates can be turned into positions).
    n_theta, n_h : int (static)
        Number of angular and height bins.
    max_per_cell : int (static)
        Largest number of triangles in a cell (the padded candidate count per ray).
    """

    origin: Float[Array, " 3"]
    frame: Float[Array, "3 3"]
    tris: Float[Array, "F 9"]
    cell_start: Int[Array, " C1"]
    cell_tris: Int[Array, " P"]
    h0: Float[Array, ""]
    dh: Float[Array, ""]
    faces: Int[Array, "F 3"]
    n_theta: int = eqx.field(static=True)
    n_h: int = eqx.field(static=True)
    max_per_cell: int = eqx.field(static=True)

    @property
    def n_faces(self) -> int:
        return int(self.tris.shape[0])

    @property
    def axis_direction(self):
        return self.frame[2]


class ProjectionInfo(NamedTuple):
    """Result of :func:`project_cylindrical_info`.

    Attributes
    ----------
    projected : (N, 3) float
        Projected points (the input point where ``hit`` is False).
    hit : (N,) bool
        True where the ray met the scan.
    face : (N,) int32
        Index of the hit triangle, -1 where no hit.
    barycentric : (N, 3) float
        Barycentric coordinates of the hit in the triangle's vertex order (``faces[face]``),
        summing to 1; zeros where no hit.
    radius : (N,) float
        Distance of the hit from the axis (the ray parameter), 0 where no hit.
    """

    projected: Float[Array, "N 3"]
    hit: Bool[Array, " N"]
    face: Int[Array, " N"]
    barycentric: Float[Array, "N 3"]
    radius: Float[Array, " N"]


# --- index construction (numpy, once) -----------------------------------------------------------

def _axis_frame(direction: np.ndarray) -> np.ndarray:
    a = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    if abs(a[1]) > 0.9:  # vertical axis (the default): theta = 0 towards +z (the face)
        helper = np.array([0.0, 0.0, 1.0])
    e1 = helper - a * (helper @ a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return np.stack([e1, e2, a])


def _as_mesh(scan, name="scan") -> Mesh:
    if isinstance(scan, Mesh):
        return scan
    if isinstance(scan, tuple) and len(scan) == 2:
        return Mesh(*scan)
    if hasattr(scan, "vertices") and hasattr(scan, "faces"):  # trimesh.Trimesh and the like
        return Mesh(np.asarray(scan.vertices), np.asarray(scan.faces))
    raise ValueError(f"{name} must be a Mesh, a (vertices, faces) tuple or a CylIndex, got "
                     f"{type(scan).__name__}")


def _check_axis(axis_origin, axis_direction, lo, hi):
    d = np.asarray(axis_direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)):
        raise ValueError(f"axis_direction must be a finite 3-vector, got {axis_direction!r}")
    if np.linalg.norm(d) <= 1e-12:
        raise ValueError(f"axis_direction must be non-zero, got {axis_direction!r}")
    if axis_origin is None:
        o = (lo + hi) / 2
    else:
        o = np.asarray(axis_origin, dtype=np.float64)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"axis_origin must be a finite 3-vector, got {axis_origin!r}")
        slack = 1e-9 * max(float(np.max(hi - lo)), 1e-300)
        if np.any(o < lo - slack) or np.any(o > hi + slack):
            raise ValueError(
                f"axis_origin must lie inside the scan's bounding box [{lo.tolist()}, "
                f"{hi.tolist()}], got {o.tolist()}")
    return o, d / np.linalg.norm(d)


def cylindrical_index(scan, *, axis_origin=None, axis_direction=(0.0, 1.0, 0.0),
                      bins=None) -> CylIndex:
    """Build the cylindrical acceleration structure of a scan (numpy, once per scan).

    Parameters
    ----------
    scan : Mesh or (vertices (V, 3) float, faces (F, 3) int)
        The surface to project onto (e.g. a head scan cut at the shoulders).
    axis_origin : (3,) float, optional
        A point on the cylinder axis. Default: the centre of the scan's axis-aligned bounding
        box. Must lie inside that box (``ValueError`` otherwise).
    axis_direction : (3,) float, optional
        Direction of the axis (normalized here), default +y (up).
    bins : (int, int), optional
        ``(n_theta, n_h)`` angular and height bins. Default: about one cell per 4 triangles,
        with cells roughly square on the surface.

    Returns
    -------
    CylIndex
        Pytree reusable over many point sets / frames; float dtype of the scan's vertices.
    """
    mesh = _as_mesh(scan)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    origin, direction = _check_axis(axis_origin, axis_direction, lo, hi)
    frame = _axis_frame(direction)
    local = (verts - origin[None]) @ frame.T
    tv = local[faces]  # (F, 3 corners, 3)
    n_f = faces.shape[0]

    h = tv[:, :, 2]
    hmin, hmax = h.min(axis=1), h.max(axis=1)
    h_lo, h_hi = float(hmin.min()), float(hmax.max())
    extent = max(float(np.max(hi - lo)), 1e-30)
    r = np.hypot(tv[:, :, 0], tv[:, :, 1])

    if bins is None:
        height = max(h_hi - h_lo, 1e-6 * extent)
        circ = 2 * np.pi * max(float(np.median(r)), 1e-6 * extent)
        cells = max(n_f / _TARGET_PER_CELL, 1.0)
        n_theta = int(np.clip(round(math.sqrt(cells * circ / height)), 8, 4096))
        n_h = int(np.clip(round(cells / n_theta), 1, 4096))
    else:
        try:
            n_theta, n_h = (int(b) for b in bins)
        except (TypeError, ValueError):
            raise ValueError(f"bins must be a pair (n_theta, n_h) of positive ints, got "
                             f"{bins!r}") from None
        if n_theta < 1 or n_h < 1:
            raise ValueError(f"bins must be a pair (n_theta, n_h) of positive ints, got {bins!r}")
    dth = 2 * np.pi / n_theta
    dh = max(h_hi - h_lo, 1e-9 * extent) / n_h

    # angular extent of each triangle: offsets of corners 1, 2 from corner 0, wrapped to (-pi, pi]
    th = np.arctan2(tv[:, :, 1], tv[:, :, 0])
    off = np.remainder(th[:, 1:] - th[:, :1] + np.pi, 2 * np.pi) - np.pi
    t_lo = th[:, 0] + np.minimum(0.0, off.min(axis=1))
    t_hi = th[:, 0] + np.maximum(0.0, off.max(axis=1))
    near_axis = r.min(axis=1) <= 1e-7 * extent
    full = (t_hi - t_lo >= np.pi - 1e-6) | near_axis
    m_th = 1e-5 + 1e-3 * dth
    m_h = 1e-6 * extent + 1e-3 * dh
    i0 = np.floor((t_lo - m_th + np.pi) / dth).astype(np.int64)
    i1 = np.floor((t_hi + m_th + np.pi) / dth).astype(np.int64)
    n_t = np.minimum(i1 - i0 + 1, n_theta)
    i0 = np.where(full | (n_t >= n_theta), 0, i0)
    n_t = np.where(full, n_theta, n_t)
    j0 = np.clip(np.floor((hmin - m_h - h_lo) / dh).astype(np.int64), 0, n_h - 1)
    j1 = np.clip(np.floor((hmax + m_h - h_lo) / dh).astype(np.int64), 0, n_h - 1)
    n_j = j1 - j0 + 1
    counts = n_t * n_j
    total = int(counts.sum())
    tri = np.repeat(np.arange(n_f, dtype=np.int64), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    k = np.arange(total, dtype=np.int64) - first
    nt_rep = n_t[tri]
    ti = np.remainder(i0[tri] + k % nt_rep, n_theta)
    hj = j0[tri] + k // nt_rep
    cell = hj * n_theta + ti
    n_cells = n_theta * n_h
    order = np.argsort(cell, kind="stable")
    per_cell = np.bincount(cell, minlength=n_cells)
    cell_start = np.concatenate([[0], np.cumsum(per_cell)]).astype(np.int32)
    cell_tris = tri[order].astype(np.int32)

    dt = mesh.vertices.dtype
    tris = np.concatenate([tv[:, 0], tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]], axis=1)
    return CylIndex(origin=jnp.asarray(origin, dt), frame=jnp.asarray(frame, dt),
                    tris=jnp.asarray(tris, dt), cell_start=jnp.asarray(cell_start),
                    cell_tris=jnp.asarray(cell_tris), h0=jnp.asarray(h_lo, dt),
                    dh=jnp.asarray(dh, dt), faces=mesh.faces, n_theta=n_theta, n_h=n_h,
                    max_per_cell=max(int(per_cell.max()), 1))


# --- query (jitted) -----------------------------------------------------------------------------

def _query_one(index: CylIndex, p):
    """One point (3,) -> (projected, hit, face, bary (3,), radius)."""
    dt = p.dtype
    zero, one = jnp.zeros((), dt), jnp.ones((), dt)
    fr = index.frame.astype(dt)
    rel = p - index.origin.astype(dt)
    x = rel[0] * fr[0, 0] + rel[1] * fr[0, 1] + rel[2] * fr[0, 2]
    y = rel[0] * fr[1, 0] + rel[1] * fr[1, 1] + rel[2] * fr[1, 2]
    h = rel[0] * fr[2, 0] + rel[1] * fr[2, 1] + rel[2] * fr[2, 2]
    r = jnp.sqrt(x * x + y * y)
    ok = jnp.isfinite(r) & jnp.isfinite(h) & (r > 0)
    rs = jnp.where(ok, r, one)
    dx, dy = jnp.where(ok, x / rs, one), jnp.where(ok, y / rs, zero)
    hs = jnp.where(ok, h, zero)
    theta = jnp.arctan2(dy, dx)
    n_theta, n_h = index.n_theta, index.n_h
    dth = jnp.asarray(2 * np.pi / n_theta, dt)
    ti = jnp.clip(jnp.floor((theta + jnp.asarray(np.pi, dt)) / dth).astype(jnp.int32), 0,
                  n_theta - 1)
    hj_f = jnp.floor((hs - index.h0.astype(dt)) / index.dh.astype(dt))
    inside = (hj_f >= 0) & (hj_f < n_h)
    hj = jnp.clip(hj_f, 0, n_h - 1).astype(jnp.int32)
    cell = hj * n_theta + ti
    start = index.cell_start[cell]
    stop = index.cell_start[cell + 1]
    slot = start + jnp.arange(index.max_per_cell, dtype=jnp.int32)
    valid = (slot < stop) & ok & inside
    n_pairs = index.cell_tris.shape[0]
    tid = index.cell_tris[jnp.clip(slot, 0, n_pairs - 1)]
    tri = index.tris[tid].astype(dt)  # (K, 9)
    v0x, v0y, v0z = tri[:, 0], tri[:, 1], tri[:, 2]
    e1x, e1y, e1z = tri[:, 3], tri[:, 4], tri[:, 5]
    e2x, e2y, e2z = tri[:, 6], tri[:, 7], tri[:, 8]
    # Moller-Trumbore with origin (0, 0, h) and direction (dx, dy, 0)
    px, py, pz = dy * e2z, -dx * e2z, dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    sx, sy, sz = -v0x, -v0y, hs - v0z
    qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    scale = (jnp.abs(e1x) + jnp.abs(e1y) + jnp.abs(e1z)) * (jnp.abs(e2x) + jnp.abs(e2y)
                                                            + jnp.abs(e2z))
    good = jnp.abs(det) > jnp.asarray(np.finfo(dt).eps * 16, dt) * scale
    inv = one / jnp.where(good, det, one)
    u = (sx * px + sy * py + sz * pz) * inv
    v = (dx * qx + dy * qy) * inv
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    tol = jnp.asarray(1e-6 if dt == jnp.float64 else 1e-5, dt)
    hit_k = valid & good & (u >= -tol) & (v >= -tol) & (u + v <= one + tol) & (t > 0)
    score = jnp.where(hit_k, jnp.abs(t - rs), jnp.asarray(np.inf, dt))
    k = jnp.argmin(score)
    hit = hit_k[k]
    tk = jnp.where(hit, t[k], zero)
    uk, vk = jnp.where(hit, u[k], zero), jnp.where(hit, v[k], zero)
    bary = jnp.stack([jnp.where(hit, one - uk - vk, zero), uk, vk])
    # move along the radial direction: p + (t - r) * d_world (keeps precision near p)
    step = jnp.where(hit, tk - rs, zero)
    dwx = dx * fr[0, 0] + dy * fr[1, 0]
    dwy = dx * fr[0, 1] + dy * fr[1, 1]
    dwz = dx * fr[0, 2] + dy * fr[1, 2]
    proj = p + step * jnp.stack([dwx, dwy, dwz])
    face = jnp.where(hit, tid[k], -1)
    return proj, hit, face, bary, tk


@jax.jit(static_argnames=("chunk_size",))
def _query(index: CylIndex, points, chunk_size: int):
    n = points.shape[0]
    f = jax.vmap(_query_one, in_axes=(None, 0))
    if n <= chunk_size:
        return f(index, points)
    n_chunks = -(-n // chunk_size)
    pad = n_chunks * chunk_size - n
    padded = jnp.concatenate([points, jnp.zeros((pad, 3), points.dtype)], axis=0) \
        if pad else points
    outs = jax.lax.map(lambda c: f(index, c), padded.reshape(n_chunks, chunk_size, 3))
    return jax.tree_util.tree_map(lambda a: a.reshape((n_chunks * chunk_size,) + a.shape[2:])[:n],
                                  outs)


def _resolve_index(scan_or_index, axis_origin, axis_direction, bins) -> CylIndex:
    if isinstance(scan_or_index, CylIndex):
        if axis_origin is not None or bins is not None:
            raise ValueError("axis_origin and bins are fixed by the CylIndex; pass a Mesh to "
                             "build a new index, or leave them unset")
        d = np.asarray(axis_direction, dtype=np.float64)
        if is_concrete(scan_or_index.frame) and d.shape == (3,) and np.linalg.norm(d) > 0:
            have = np.asarray(scan_or_index.frame[2], dtype=np.float64)
            if not np.allclose(d / np.linalg.norm(d), have, atol=1e-6):
                raise ValueError(f"axis_direction {d.tolist()} differs from the CylIndex's axis "
                                 f"{have.tolist()}; build a new index with cylindrical_index")
        return scan_or_index
    return cylindrical_index(scan_or_index, axis_origin=axis_origin,
                             axis_direction=axis_direction, bins=bins)


def project_cylindrical_info(points, scan_or_index, *, axis_origin=None,
                             axis_direction=(0.0, 1.0, 0.0), bins=None,
                             chunk_size: int = _DEFAULT_CHUNK) -> ProjectionInfo:
    """Cylindrical projection with the hit triangle and barycentric coordinates.

    Parameters
    ----------
    points : (N, 3) float
        Points to project; NaN points are flagged ``hit=False`` and stay NaN.
    scan_or_index : Mesh or CylIndex
        The scan, or its prebuilt :func:`cylindrical_index` (reuse it across frames: building is
        numpy work, the query is jitted and vmappable over frames with the index unbatched).
    axis_origin, axis_direction, bins
        Used only to build an index from a Mesh (see :func:`cylindrical_index`).
    chunk_size : int, optional
        Points processed per chunk (static).

    Returns
    -------
    ProjectionInfo
        ``projected (N, 3)``, ``hit (N,) bool``, ``face (N,) int32`` (-1: no hit),
        ``barycentric (N, 3)``, ``radius (N,)``; floats in the dtype of ``points``.

    Notes
    -----
    The ray of a point is the half-line from its foot on the axis, perpendicular to the axis,
    through the point; only hits with a positive ray parameter count, and among several hits the
    one whose radius is closest to the point's radius wins. A point on the axis has no defined
    ray: it is flagged ``hit=False``. Rays touching a shared edge are accepted by either triangle
    (barycentric tolerance 1e-5 in float32, 1e-6 in float64).
    """
    index = _resolve_index(scan_or_index, axis_origin, axis_direction, bins)
    chunk_size = check_positive(chunk_size, "chunk_size", integer=True)
    pts = float_array(points, "points", (None, 3), what="(N, 3)", finite=True, allow_nan=True)
    if pts.shape[0] == 0:
        z = jnp.zeros((0,), pts.dtype)
        return ProjectionInfo(pts, jnp.zeros((0,), bool), jnp.zeros((0,), jnp.int32),
                              jnp.zeros((0, 3), pts.dtype), z)
    return ProjectionInfo(*_query(index, pts, chunk_size))


def project_cylindrical(points, scan_or_index, *, axis_origin=None,
                        axis_direction=(0.0, 1.0, 0.0), bins=None,
                        chunk_size: int = _DEFAULT_CHUNK):
    """Project points onto a scan along rays leaving a cylinder axis.

    Parameters
    ----------
    points : (N, 3) float
        Points to project (e.g. the subdivided, RBF-deformed generic mesh).
    scan_or_index : Mesh or CylIndex
        The scan surface or its :func:`cylindrical_index`.
    axis_origin : (3,) float, optional
        A point on the axis; default the centre of the scan's bounding box (must lie inside it).
    axis_direction : (3,) float, optional
        Axis direction, default +y; normalized. With a CylIndex it must match the index's axis.
    bins : (int, int), optional
        ``(n_theta, n_h)`` for a new index (see :func:`cylindrical_index`).
    chunk_size : int, optional
        Points per chunk (static).

    Returns
    -------
    projected : (N, 3) float
        The hit point on the scan; the input point where there is no hit. Dtype of ``points``.
    hit : (N,) bool
        True where the ray met the scan. False for NaN points and points on the axis.

    See Also
    --------
    project_cylindrical_info : also the hit triangle and barycentric coordinates.
    """
    info = project_cylindrical_info(points, scan_or_index, axis_origin=axis_origin,
                                    axis_direction=axis_direction, bins=bins,
                                    chunk_size=chunk_size)
    return info.projected, info.hit


def snap_to_surface(points, scan):
    """Closest point on a triangle mesh for each point (libigl AABB tree; not jittable).

    Parameters
    ----------
    points : (N, 3) float
        Query points (no NaN).
    scan : Mesh or (vertices, faces)
        The surface.

    Returns
    -------
    snapped : (N, 3) float
        Closest surface points, dtype of ``points``.
    distance : (N,) float
        Euclidean distance from each point to its snapped point.
    """
    import igl

    mesh = _as_mesh(scan)
    pts = float_array(points, "points", (None, 3), what="(N, 3)", finite=True, allow_nan=False)
    if not is_concrete(pts):
        raise ValueError("snap_to_surface needs concrete points (it runs libigl on the host); "
                         "call it outside jit")
    dt = pts.dtype
    if pts.shape[0] == 0:
        return pts, jnp.zeros((0,), dt)
    p64 = np.ascontiguousarray(np.asarray(pts, dtype=np.float64))
    v64 = np.ascontiguousarray(np.asarray(mesh.vertices, dtype=np.float64))
    f64 = np.ascontiguousarray(np.asarray(mesh.faces, dtype=np.int64))
    sq, _, closest = igl.point_mesh_squared_distance(p64, v64, f64)
    return jnp.asarray(closest, dt), jnp.asarray(np.sqrt(np.maximum(sq, 0.0)), dt)
