"""Cylindrical projection of points onto a scan surface (paper section 2, last step).

Each point ``p`` moves along the half-line that starts on the cylinder axis, runs perpendicular to
the axis and passes through ``p``, to where that half-line meets the scan. When the half-line meets
the scan several times, the hit whose distance from the axis (radius) is closest to the point's own
radius is chosen. Points with no hit keep their position and are flagged ``hit=False``.

Design: a cylindrical acceleration structure is built once in numpy (:func:`cylindrical_index`):
every triangle is expressed in the axis frame ``(x, y, h)`` and registered in each ``(theta,
height)`` cell its angular and height extent touch (triangles straddling ``theta = +-pi`` wrap
around; triangles whose projection surrounds or touches the axis go into every angular cell of
their height range). A coarse grid is refined per cell (up to 32 x 32 leaves) where triangles are
dense, and each leaf's triangles are stored contiguously (CSR, structure of arrays). The query
(:func:`project_cylindrical`) is jitted: per point it finds its leaf, reads the leaf's candidate
block (``k_cap`` slots, masked) and runs a vectorized Moller-Trumbore test of the ray
``(0, 0, h) + t (cos theta, sin theta, 0)``, ``t > 0``; the rays whose leaf holds more
triangles (dense areas, surfaces seen edge-on such as the inside of the lips) go on ``k_cap``
slots at a time (a ``lax.while_loop`` over compacted batches), so the work follows each ray's own
leaf size.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._batching import chunked_map
from ._topology import closest_points
from ._validate import check_positive, check_surface, float_array, is_concrete
from .types import Mesh

__all__ = ["CylIndex", "ProjectionInfo", "cylindrical_index", "project_cylindrical",
           "project_cylindrical_info", "snap_to_surface"]

_DEFAULT_CHUNK = 4096
_COARSE_PER_CELL = 64.0  # triangles per coarse cell for the automatic bin count
_LEAF_TARGET = 8.0  # coarse cells are split until a leaf holds about this many triangles
_MAX_SUB = 32  # at most 32 x 32 leaves per coarse cell
_CAP_QUANTILE = 0.6
_CROWDED_BATCH = 2048  # rays per step when finishing crowded leaves
_BARY_TOL = {"float32": 1e-5, "float64": 1e-6}  # shared edges: accepted by both triangles


class CylIndex(eqx.Module):
    """Cylindrical acceleration structure of a scan (a pytree; see :func:`cylindrical_index`).

    A coarse ``(n_h, n_theta)`` grid over (height, angle); each coarse cell ``c`` is split into
    ``sub[c] x sub[c]`` leaves (1 where sparse, up to 32 where triangles are dense), and each leaf
    lists the triangles that touch it (CSR).

    Attributes
    ----------
    origin : (3,) float
        A point on the cylinder axis (world coordinates).
    frame : (3, 3) float
        Orthonormal rows ``(e1, e2, axis)``; local coordinates are ``(p - origin) @ frame.T`` and
        ``theta = atan2(y, x)`` in ``[-pi, pi)``.
    leaf_geom : (9, P + k_max) float
        Per (leaf, triangle) pair, grouped by leaf (structure of arrays, so a ray reads one
        contiguous block per row): the triangle in local coordinates, ``v0``, ``v1 - v0``,
        ``v2 - v0`` (vertex order of ``faces``); zero padding at the end.
    leaf_base : (C,) int32
        First leaf of each coarse cell ``c = height_bin * n_theta + theta_bin``.
    sub : (C,) int32
        Subdivision of each coarse cell (leaves ``sub x sub``, row-major in height).
    leaf_start : (n_leaves + 1,) int32
        CSR offsets into ``leaf_tris``.
    leaf_tris : (P + k_max,) int32
        Triangle id of each pair (padding: 0).
    h0, dh : () float
        Height of the lowest coarse edge and the coarse bin height.
    faces : (F, 3) int32
        The scan's faces.
    n_theta, n_h : int (static)
        Coarse angular and height bins.
    k_cap : int (static)
        Candidate slots a ray tests per step: every ray tests the first ``k_cap`` slots of its
        leaf; rays whose leaf holds more go on, ``k_cap`` slots at a time.
    k_max : int (static)
        The largest leaf (the padding at the end of ``leaf_geom``).
    """

    origin: Float[Array, " 3"]
    frame: Float[Array, "3 3"]
    leaf_geom: Float[Array, "9 P"]
    leaf_base: Int[Array, " C"]
    sub: Int[Array, " C"]
    leaf_start: Int[Array, " L1"]
    leaf_tris: Int[Array, " P"]
    h0: Float[Array, ""]
    dh: Float[Array, ""]
    faces: Int[Array, "F 3"]
    n_theta: int = eqx.field(static=True)
    n_h: int = eqx.field(static=True)
    k_cap: int = eqx.field(static=True)
    k_max: int = eqx.field(static=True)

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_leaves(self) -> int:
        return int(self.leaf_start.shape[0]) - 1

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


def _as_mesh(scan, name="scan", index_ok=True) -> Mesh:
    if isinstance(scan, Mesh):
        return scan
    if isinstance(scan, tuple) and len(scan) == 2:
        return Mesh(*scan)
    if hasattr(scan, "vertices") and hasattr(scan, "faces"):  # trimesh.Trimesh and the like
        return Mesh(np.asarray(scan.vertices), np.asarray(scan.faces))
    kinds = "a Mesh, a (vertices, faces) tuple or a CylIndex" if index_ok else \
        "a Mesh or a (vertices, faces) tuple"
    raise ValueError(f"{name} must be {kinds}, got {type(scan).__name__}")


def _vec(x, name: str) -> np.ndarray:
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite 3-vector, got {x!r}") from None


def _check_axis(axis_origin, axis_direction, lo, hi):
    d = _vec(axis_direction, "axis_direction")
    if d.shape != (3,) or not np.all(np.isfinite(d)):
        raise ValueError(f"axis_direction must be a finite 3-vector, got {axis_direction!r}")
    if np.linalg.norm(d) <= 1e-12:
        raise ValueError(f"axis_direction must be non-zero, got {axis_direction!r}")
    if axis_origin is None:
        o = (lo + hi) / 2
    else:
        o = _vec(axis_origin, "axis_origin")
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"axis_origin must be a finite 3-vector, got {axis_origin!r}")
        slack = 1e-9 * max(float(np.max(hi - lo)), 1e-300)
        if np.any(o < lo - slack) or np.any(o > hi + slack):
            raise ValueError(
                f"axis_origin must lie inside the scan's bounding box [{lo.tolist()}, "
                f"{hi.tolist()}], got {o.tolist()}")
    return o, d / np.linalg.norm(d)


def cylindrical_index(scan, *, axis_origin=None, axis_direction=(0.0, 1.0, 0.0),
                      bins=None, k_cap=None) -> CylIndex:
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
        ``(n_theta, n_h)`` coarse angular and height bins. Default: about one coarse cell per 64
        triangles, cells roughly square on the surface. Coarse cells are then split into up to
        32 x 32 leaves so that a leaf holds about 8 triangles where the mesh is dense.
    k_cap : int, optional
        Candidate slots tested per ray and step (static in the query); rays whose leaf holds
        more continue ``k_cap`` slots at a time. Default: the size of the leaves holding 60%
        of the triangle references, rounded up to a multiple of 8.

    Returns
    -------
    CylIndex
        Pytree reusable over many point sets / frames; float dtype of the scan's vertices.
    """
    mesh = _as_mesh(scan)
    if not (is_concrete(mesh.vertices) and is_concrete(mesh.faces)):
        raise ValueError("scan must be concrete (the index is built in numpy): build "
                         "cylindrical_index outside jit and pass the CylIndex into the jitted "
                         "function")
    check_surface(mesh.vertices, mesh.faces, "scan")
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    origin, direction = _check_axis(axis_origin, axis_direction, lo, hi)
    frame = _axis_frame(direction)
    local_t = np.ascontiguousarray(((verts - origin[None]) @ frame.T).T)  # (3, V)
    n_f = faces.shape[0]
    fc = np.ascontiguousarray(faces.T)
    cx, cy, ch = (np.stack([local_t[k, fc[c]] for c in range(3)]) for k in range(3))  # (3, F)

    hmin = np.minimum(np.minimum(ch[0], ch[1]), ch[2])
    hmax = np.maximum(np.maximum(ch[0], ch[1]), ch[2])
    h_lo, h_hi = float(hmin.min()), float(hmax.max())
    extent = max(float(np.max(hi - lo)), 1e-30)
    r = np.hypot(cx, cy)  # (3, F)

    if bins is None:
        height = max(h_hi - h_lo, 1e-6 * extent)
        circ = 2 * np.pi * max(float(np.median(r)), 1e-6 * extent)
        cells = max(n_f / _COARSE_PER_CELL, 1.0)
        n_theta = int(np.clip(round(math.sqrt(cells * circ / height)), 8, 2048))
        n_h = int(np.clip(round(cells / n_theta), 1, 2048))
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
    th = np.arctan2(cy, cx)
    off1 = np.remainder(th[1] - th[0] + np.pi, 2 * np.pi) - np.pi
    off2 = np.remainder(th[2] - th[0] + np.pi, 2 * np.pi) - np.pi
    m_th = 2e-5  # margins (radians, length) absorb float32 rounding of the query
    m_h = 2e-6 * extent
    t_lo = th[0] + np.minimum(0.0, np.minimum(off1, off2)) - m_th
    t_hi = th[0] + np.maximum(0.0, np.maximum(off1, off2)) + m_th
    near_axis = np.minimum(np.minimum(r[0], r[1]), r[2]) <= 1e-7 * extent
    full = (t_hi - t_lo >= np.pi - 1e-6) | near_axis
    hmin, hmax = hmin - m_h, hmax + m_h
    # unwrapped coarse angular range [i0, i0 + n_t) and height range [j0, j0 + n_j)
    i0 = np.floor((t_lo + np.pi) / dth).astype(np.int64)
    i1 = np.floor((t_hi + np.pi) / dth).astype(np.int64)
    n_t = i1 - i0 + 1
    full |= n_t >= n_theta
    i0 = np.where(full, 0, i0)
    n_t = np.where(full, n_theta, n_t)
    j0 = np.clip(np.floor((hmin - h_lo) / dh).astype(np.int64), 0, n_h - 1)
    j1 = np.clip(np.floor((hmax - h_lo) / dh).astype(np.int64), 0, n_h - 1)
    tri, (k_t, k_h) = _expand(n_t, j1 - j0 + 1)
    ti_unw = i0[tri] + k_t
    hj = j0[tri] + k_h
    cell = hj * n_theta + np.remainder(ti_unw, n_theta)
    n_cells = n_theta * n_h
    per_cell = np.bincount(cell, minlength=n_cells)
    sub = np.clip(2 ** np.ceil(np.log2(np.sqrt(np.maximum(per_cell, 1) / _LEAF_TARGET))),
                  1, _MAX_SUB).astype(np.int64)
    leaf_base = np.concatenate([[0], np.cumsum(sub * sub)[:-1]])
    n_leaves = int((sub * sub).sum())

    # sub-cell ranges of each (triangle, coarse cell) pair
    sp = sub[cell]
    ft = np.where(full[tri], 0.0, (t_lo[tri] + np.pi) / dth - ti_unw)
    gt = np.where(full[tri], 1.0, (t_hi[tri] + np.pi) / dth - ti_unw)
    fh = (hmin[tri] - h_lo) / dh - hj
    gh = (hmax[tri] - h_lo) / dh - hj
    st0 = np.clip(np.floor(ft * sp), 0, sp - 1).astype(np.int64)
    st1 = np.clip(np.floor(gt * sp), 0, sp - 1).astype(np.int64)
    sh0 = np.clip(np.floor(fh * sp), 0, sp - 1).astype(np.int64)
    sh1 = np.clip(np.floor(gh * sp), 0, sp - 1).astype(np.int64)
    pair, (q_t, q_h) = _expand(st1 - st0 + 1, sh1 - sh0 + 1)
    leaf = (leaf_base[cell[pair]] + (sh0[pair] + q_h) * sp[pair] + st0[pair] + q_t)
    leaf = leaf.astype(np.int32 if n_leaves < 2**31 else np.int64)
    order = np.argsort(leaf)  # the order inside a leaf does not matter
    per_leaf = np.bincount(leaf, minlength=n_leaves)
    leaf_start = np.concatenate([[0], np.cumsum(per_leaf)]).astype(np.int32)
    leaf_tris = tri[pair[order]].astype(np.int32)
    k_max = max(int(per_leaf.max()), 1)
    if k_cap is None:
        # enough for the leaves holding 60% of the triangle references (points sample the
        # surface about as densely as its triangles do), a multiple of 8
        srt = np.sort(per_leaf)
        cum = np.cumsum(srt)
        q = int(srt[min(int(np.searchsorted(cum, _CAP_QUANTILE * cum[-1])), srt.size - 1)])
        k_cap = min(k_max, max(8, -(-q // 8) * 8))
    else:
        k_cap = min(check_positive(k_cap, "k_cap", integer=True), k_max)

    dt = np.dtype(mesh.vertices.dtype)
    tris = np.stack([cx[0], cy[0], ch[0], cx[1] - cx[0], cy[1] - cy[0], ch[1] - ch[0],
                     cx[2] - cx[0], cy[2] - cy[0], ch[2] - ch[0]]).astype(dt)  # (9, F)
    geom = np.empty((9, leaf_tris.size + k_max), dt)
    geom[:, leaf_tris.size:] = 0
    take = leaf_tris.astype(np.intp)
    for row in range(9):
        np.take(tris[row], take, out=geom[row, :leaf_tris.size])
    leaf_tris = np.concatenate([leaf_tris, np.zeros(k_max, np.int32)])
    return CylIndex(origin=jnp.asarray(origin, dt), frame=jnp.asarray(frame, dt),
                    leaf_geom=jnp.asarray(geom), leaf_base=jnp.asarray(leaf_base, jnp.int32),
                    sub=jnp.asarray(sub, jnp.int32), leaf_start=jnp.asarray(leaf_start),
                    leaf_tris=jnp.asarray(leaf_tris), h0=jnp.asarray(h_lo, dt),
                    dh=jnp.asarray(dh, dt), faces=mesh.faces, n_theta=n_theta, n_h=n_h,
                    k_cap=int(k_cap), k_max=int(k_max))


def _expand(n_a: np.ndarray, n_b: np.ndarray):
    """Enumerate the ``n_a[i] * n_b[i]`` grid points of every item ``i`` (item ids, offsets)."""
    counts = n_a * n_b
    total = int(counts.sum())
    it = np.int32 if total < 2**31 else np.int64
    item = np.repeat(np.arange(counts.size, dtype=it), counts)
    k = np.arange(total, dtype=it) - np.repeat((np.cumsum(counts) - counts).astype(it), counts)
    na = n_a.astype(it)[item]
    q = k // na
    return item, (k - q * na, q)


# --- query (jitted) -----------------------------------------------------------------------------

class _Ray(NamedTuple):
    ok: Array      # () bool: finite, off the axis, inside the height range
    r: Array       # () radius of the point (1 where not ok)
    dx: Array      # () local unit direction
    dy: Array
    h: Array       # () height
    start: Array   # () int32 first candidate slot of its leaf
    stop: Array    # () int32 one past the last


class _Best(NamedTuple):
    score: Array   # () |t - r| of the best hit, inf if none
    t: Array
    u: Array
    v: Array
    slot: Array    # () int32 pair slot of the best hit


def _ray(index: CylIndex, p) -> _Ray:
    """The ray of one point (3,) and its leaf's candidate range."""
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
    n_theta, n_h = index.n_theta, index.n_h
    tf = (jnp.arctan2(dy, dx) + jnp.asarray(np.pi, dt)) * jnp.asarray(n_theta / (2 * np.pi), dt)
    hf = (hs - index.h0.astype(dt)) / index.dh.astype(dt)
    ok = ok & (hf >= 0) & (hf <= n_h)
    ti = jnp.clip(jnp.floor(tf), 0, n_theta - 1)
    hj = jnp.clip(jnp.floor(hf), 0, n_h - 1)
    cell = hj.astype(jnp.int32) * n_theta + ti.astype(jnp.int32)
    sp = index.sub[cell]
    spf = sp.astype(dt)
    st = jnp.clip(jnp.floor((tf - ti) * spf), 0, spf - 1).astype(jnp.int32)
    sh = jnp.clip(jnp.floor((hf - hj) * spf), 0, spf - 1).astype(jnp.int32)
    leaf = index.leaf_base[cell] + sh * sp + st
    start = index.leaf_start[leaf]
    stop = jnp.where(ok, index.leaf_start[leaf + 1], start)
    return _Ray(ok, rs, dx, dy, hs, start, stop)


def _best(index: CylIndex, ray: _Ray, k: int) -> _Best:
    """Moller-Trumbore of one ray against the first ``k`` candidates of its leaf."""
    dt = ray.r.dtype
    one = jnp.ones((), dt)
    dx, dy, hs = ray.dx, ray.dy, ray.h
    valid = jnp.arange(k, dtype=jnp.int32) < ray.stop - ray.start
    tri = jax.lax.dynamic_slice_in_dim(index.leaf_geom, ray.start, k, axis=1).astype(dt)
    v0x, v0y, v0z = tri[0], tri[1], tri[2]
    e1x, e1y, e1z = tri[3], tri[4], tri[5]
    e2x, e2y, e2z = tri[6], tri[7], tri[8]
    # origin (0, 0, h), direction (dx, dy, 0)
    px, py, pz = dy * e2z, -dx * e2z, dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    sx, sy, sz = -v0x, -v0y, hs - v0z
    qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    size = (jnp.abs(e1x) + jnp.abs(e1y) + jnp.abs(e1z)) * (jnp.abs(e2x) + jnp.abs(e2y)
                                                           + jnp.abs(e2z))
    good = jnp.abs(det) > jnp.asarray(np.finfo(dt).eps * 16, dt) * size
    inv = one / jnp.where(good, det, one)
    u = (sx * px + sy * py + sz * pz) * inv
    v = (dx * qx + dy * qy) * inv
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    tol = jnp.asarray(_BARY_TOL[np.dtype(dt).name], dt)
    hit = valid & good & (u >= -tol) & (v >= -tol) & (u + v <= one + tol) & (t > 0)
    score = jnp.where(hit, jnp.abs(t - ray.r), jnp.asarray(np.inf, dt))
    j = jnp.argmin(score).astype(jnp.int32)
    return _Best(score[j], t[j], u[j], v[j], ray.start + j)


def _crowded_blocks(index: CylIndex, rays: _Ray, best: _Best, k: int) -> _Best:
    """Finish the rays whose leaf holds more than ``k`` candidates, ``k`` slots at a time.

    Each step of a ``lax.while_loop`` takes up to ``_CROWDED_BATCH`` unfinished rays
    (``jnp.nonzero`` with a static size), tests their next block of ``k`` slots and keeps the
    better hit, so the work follows each ray's own leaf size and one kernel shape serves all.
    """
    n = rays.r.shape[0]
    hb = int(min(n, _CROWDED_BATCH))
    todo0 = (rays.stop - rays.start) > k
    off0 = jnp.full((n,), k, jnp.int32)

    def body(state):
        todo, off, acc = state
        ids = jnp.nonzero(todo, size=hb, fill_value=0)[0]
        live = jnp.arange(hb) < jnp.sum(todo)
        write = jnp.where(live, ids, n)  # n: dropped by the scatters below
        sub = jax.tree_util.tree_map(lambda a: a[ids], rays)
        o = off[ids]
        new = jax.vmap(lambda ray: _best(index, ray, k))(sub._replace(start=sub.start + o))
        old = jax.tree_util.tree_map(lambda a: a[ids], acc)
        better = new.score < old.score  # strict: ties keep the earlier slot, like argmin
        merged = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), new, old)
        acc = jax.tree_util.tree_map(lambda a, b: a.at[write].set(b, mode="drop"), acc, merged)
        nxt = o + k
        off = off.at[write].set(nxt, mode="drop")
        todo = todo.at[write].set(sub.start + nxt < sub.stop, mode="drop")
        return todo, off, acc

    return jax.lax.while_loop(lambda st: jnp.any(st[0]), body, (todo0, off0, best))[2]


@jax.jit(static_argnames=("chunk_size",))
def _query(index: CylIndex, points, chunk_size: int):
    dt = points.dtype
    rays = jax.vmap(_ray, in_axes=(None, 0))(index, points)
    # visit rays in leaf order: neighbouring rays read neighbouring candidate blocks
    order = jnp.argsort(rays.start)
    inv = jnp.zeros_like(order).at[order].set(jnp.arange(order.shape[0], dtype=order.dtype))
    srays = jax.tree_util.tree_map(lambda a: a[order], rays)
    k = index.k_cap
    best = chunked_map(lambda ray: _best(index, ray, k), srays, chunk_size)
    if index.k_max > k:
        best = _crowded_blocks(index, srays, best, k)
    best = jax.tree_util.tree_map(lambda a: a[inv], best)
    zero, one = jnp.zeros((), dt), jnp.ones((), dt)
    hit = jnp.isfinite(best.score)
    t = jnp.where(hit, best.t, zero)
    u = jnp.where(hit, best.u, zero)
    v = jnp.where(hit, best.v, zero)
    bary = jnp.stack([jnp.where(hit, one - u - v, zero), u, v], axis=1)
    # move along the radial direction: p + (t - r) * d_world (keeps precision near p)
    fr = index.frame.astype(dt)
    step = jnp.where(hit, t - rays.r, zero)
    dworld = rays.dx[:, None] * fr[0][None] + rays.dy[:, None] * fr[1][None]
    proj = points + step[:, None] * dworld
    face = jnp.where(hit, index.leaf_tris[best.slot], -1)
    return proj, hit, face, bary, t


def _resolve_index(scan_or_index, axis_origin, axis_direction, bins) -> CylIndex:
    if isinstance(scan_or_index, CylIndex):
        if axis_origin is not None or bins is not None:
            raise ValueError("axis_origin and bins are fixed by the CylIndex; pass a Mesh to "
                             "build a new index, or leave them unset")
        d = _vec(axis_direction, "axis_direction")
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
    mesh = _as_mesh(scan, index_ok=False)
    pts = float_array(points, "points", (None, 3), what="(N, 3)", finite=True, allow_nan=False)
    if not is_concrete(pts):
        raise ValueError("snap_to_surface needs concrete points (it runs libigl on the host); "
                         "call it outside jit")
    dt = pts.dtype
    if pts.shape[0] == 0:
        return pts, jnp.zeros((0,), dt)
    closest, _, dist = closest_points(pts, mesh.vertices, mesh.faces)
    return jnp.asarray(closest, dt), jnp.asarray(dist, dt)
