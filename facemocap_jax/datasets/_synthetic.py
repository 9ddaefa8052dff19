"""The embedded synthetic face and take (procedural: nothing is read from disk).

:func:`synthetic_face` builds a small head/face mesh with MPEG-4 feature vertices, head-jig
vertices and a few expression shapes; :func:`synthetic_take` animates it with known weights and
known rigid head motion and samples the markers, so ``facemocap demo`` runs on a fresh machine.
Units are centimetres; +y up, +z out of the face, +x the subject's left. Re-exported by
:mod:`facemocap_jax.datasets`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import mpeg4
from .._topology import vertex_normals
from .._validate import check_option, check_positive, default_float, float_array
from ..types import MarkerTake, Mesh
from ._public import _identity_kernel

__all__ = ["SyntheticFace", "synthetic_face", "SyntheticTake", "synthetic_take",
           "SYNTHETIC_EXPRESSIONS"]


# --------------------------------------------------------------------------------------------
# synthetic face
# --------------------------------------------------------------------------------------------

#: Names of the procedural expressions of :func:`synthetic_face`, in order.
SYNTHETIC_EXPRESSIONS: tuple[str, ...] = (
    "jaw_open", "smile_L", "smile_R", "brow_raise", "brow_frown", "lip_pucker", "cheek_puff",
    "mouth_stretch", "lip_corners_down", "nose_wrinkle",
)


class SyntheticFace(NamedTuple):
    """A procedural face (see :func:`synthetic_face`).

    Attributes
    ----------
    neutral : Mesh
        Neutral face, (V, 3) cm and (F, 3) triangles, outward winding, open boundary.
    expressions : (K, V, 3) float
        Full expression shapes (same topology), K = len(expression_names).
    expression_names : tuple of str
    feature_vertices : dict str -> int
        Vertex id of every name in ``mpeg4.DEFAULT_MARKERS`` and ``mpeg4.HEAD_MARKERS`` (same ids
        for every identity).
    rigid_vertices : (R,) int32 numpy
        Vertices that no expression moves above the eyes (forehead top and temples): the skull.
    identity : int
    """

    neutral: Mesh
    expressions: jax.Array
    expression_names: tuple
    feature_vertices: dict
    rigid_vertices: np.ndarray
    identity: int

    @property
    def deltas(self) -> jax.Array:
        """(K, V, 3) expression minus neutral."""
        return self.expressions - self.neutral.vertices[None]

    def shape(self, weights) -> jax.Array:
        """``neutral + sum_k w_k (expression_k - neutral)`` for weights (..., K) -> (..., V, 3)."""
        w = float_array(weights, "weights")
        if w.ndim < 1 or w.shape[-1] != len(self.expression_names):
            raise ValueError(f"weights must have shape (..., {len(self.expression_names)}), got "
                             f"{tuple(w.shape)}")
        d = self.deltas
        dt = np.promote_types(w.dtype, d.dtype)
        return _identity_kernel(self.neutral.vertices.astype(dt), d.astype(dt), w.astype(dt))


# Anatomical layout in normalized front-view coordinates (X, Y) = (x / a_x, y / a_y) of the base
# ellipsoid (a_x = half width, a_y = half height; the nose tip sits at Y = 0). Left = +X.
_LAYOUT = {
    "4.1": (0.16, 0.56), "4.3": (0.40, 0.60), "4.5": (0.66, 0.52),
    "3.11": (0.21, 0.34), "3.7": (0.56, 0.33),
    "9.3": (0.0, 0.0), "9.15": (0.0, -0.14), "9.1": (0.16, -0.10),
    "5.1": (0.46, -0.16), "5.3": (0.66, 0.13),
    "8.1": (0.0, -0.29), "8.2": (0.0, -0.45), "8.3": (0.33, -0.37),
    "8.5": (0.17, -0.31), "8.7": (0.17, -0.43),
    "2.1": (0.0, -0.80), "2.10": (0.0, -0.67), "2.11": (0.20, -0.76), "2.13": (0.72, -0.50),
    "jig_top": (0.0, 0.92), "jig_left": (0.84, 0.58),
}


def _full_layout() -> dict:
    out = dict(_LAYOUT)
    for name, (x, y) in _LAYOUT.items():
        m = mpeg4.mirror_of(name)
        if m != name:
            out[m] = (-x, y)
    return out


def _wendland(r):
    """C2 Wendland function: 1 at r = 0, 0 for r >= 1, smooth."""
    r = np.clip(r, 0.0, 1.0)
    return (1.0 - r) ** 4 * (4.0 * r + 1.0)


def _smoothstep(a, b, x):
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _identity_params(identity: int) -> dict:
    p = dict(ax=7.6, ay=10.0, az=9.0, nose=1.0, chin=1.0, brow=1.0, cheek=1.0, lips=1.0)
    if identity:
        rng = np.random.default_rng(1000 + int(identity))
        p["ax"] *= rng.uniform(0.88, 1.12)
        p["ay"] *= rng.uniform(0.88, 1.12)
        p["az"] *= rng.uniform(0.9, 1.1)
        for k in ("nose", "chin", "brow", "cheek", "lips"):
            p[k] = rng.uniform(0.75, 1.3)
    return p


def _grid(n_rings: int, n_segments: int):
    """(u, v) parameters of a (n_rings + 1) x (n_segments + 1) vertex grid and its triangles."""
    u = np.linspace(-np.deg2rad(100.0), np.deg2rad(100.0), n_segments + 1)
    # elevation: asin of a uniform height, so rows are evenly spaced in height on the face
    v = np.arcsin(np.linspace(-0.86, 0.97, n_rings + 1))
    uu, vv = np.meshgrid(u, v)  # rows = rings (bottom to top), columns = segments (right to left)
    idx = np.arange(uu.size).reshape(uu.shape)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, 1:], idx[1:, :-1]
    # split each quad along alternating diagonals, mirror-symmetric about the midline
    half = n_segments // 2
    left = (np.arange(n_segments) >= half)[None, :].repeat(n_rings, 0)
    t1 = np.where(left[..., None], np.stack([a, b, c], -1), np.stack([a, b, d], -1))
    t2 = np.where(left[..., None], np.stack([a, c, d], -1), np.stack([b, c, d], -1))
    faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)], 0).astype(np.int32)
    return uu.ravel(), vv.ravel(), faces


_LAT_EXPONENT = 0.5  # superquadric exponent over latitude: a flatter profile than a sphere


def _unit_surface(u, v):
    """Unit superquadric front: (X, Y, Z), X = x / a_x etc."""
    c = np.cos(v) ** _LAT_EXPONENT
    return c * np.sin(u), np.sin(v), c * np.cos(u)


def _base_surface(u, v, p):
    """Ellipsoid front with features, in cm; returns (points (V,3), outward unit normals)."""
    X, Y, Z = _unit_surface(u, v)
    front = np.clip(np.cos(u), 0.0, 1.0)  # features fade out to the sides
    g = lambda x0, y0, sx, sy: np.exp(-0.5 * (((X - x0) / sx) ** 2 + ((Y - y0) / sy) ** 2))  # noqa
    bump = np.zeros_like(X)
    # nose: tip and bridge ridge
    bump += 1.5 * p["nose"] * g(0.0, -0.01, 0.10, 0.075)
    bump += 0.9 * p["nose"] * g(0.0, 0.16, 0.07, 0.13)
    bump += 0.5 * p["nose"] * (g(0.14, -0.08, 0.06, 0.05) + g(-0.14, -0.08, 0.06, 0.05))
    # brow ridge and eye sockets
    bump += 0.55 * p["brow"] * (g(0.36, 0.55, 0.22, 0.06) + g(-0.36, 0.55, 0.22, 0.06))
    bump -= 0.75 * (g(0.38, 0.34, 0.14, 0.07) + g(-0.38, 0.34, 0.14, 0.07))
    # cheeks (zygoma)
    bump += 0.5 * p["cheek"] * (g(0.55, 0.05, 0.16, 0.12) + g(-0.55, 0.05, 0.16, 0.12))
    # lips and a shallow mouth line, chin
    bump += 0.55 * p["lips"] * g(0.0, -0.30, 0.25, 0.045)
    bump += 0.45 * p["lips"] * g(0.0, -0.44, 0.21, 0.045)
    bump -= 0.25 * g(0.0, -0.37, 0.30, 0.018)
    bump -= 0.3 * g(0.0, -0.55, 0.17, 0.04)  # labiomental fold
    bump += 0.7 * p["chin"] * g(0.0, -0.68, 0.17, 0.08)
    # narrower jaw: pull the lower sides in
    jaw = _smoothstep(-0.2, -0.9, Y) * np.abs(X)
    pts = np.stack([p["ax"] * X * (1.0 - 0.25 * jaw), p["ay"] * Y,
                    p["az"] * Z + bump * front ** 2], axis=-1)
    return pts


def _feature_ids(u, v) -> dict:
    """Grid vertex nearest to each layout point, in normalized (X, Y) of the base ellipsoid."""
    X, Y, Z = _unit_surface(u, v)
    front = Z > 0.2
    out = {}
    for name, (x0, y0) in _full_layout().items():
        d = np.where(front, (X - x0) ** 2 + (Y - y0) ** 2, np.inf)
        out[name] = int(np.argmin(d))
    return out


def _expression_fields(pts, nrm, fv, p):
    """Displacements (K, V, 3) in cm, one per SYNTHETIC_EXPRESSIONS entry."""
    P = lambda n: pts[fv[n]]  # noqa: E731
    ax, ay = p["ax"], p["ay"]
    dist = lambda c: np.linalg.norm(pts - c[None], axis=1)  # noqa: E731
    w = lambda c, r: _wendland(dist(c) / r)[:, None]  # noqa: E731
    V = pts.shape[0]
    out = []
    # jaw open: rotate the lower face 14 degrees about a horizontal axis behind the mouth,
    # weight rising from the upper lip to the lower lip, fading towards the ears
    y_up, y_lo = P("8.1")[1], P("8.2")[1]
    wj = _smoothstep(y_up + 0.3, y_lo - 0.1 * ay, pts[:, 1]) * _smoothstep(0.95 * ax, 0.55 * ax, np.abs(pts[:, 0]))
    ang = np.deg2rad(14.0)
    piv = np.array([0.0, P("9.15")[1], 0.0])
    q = pts - piv[None]
    # chin down and back: (y, z) rotated by +ang about the x axis through the pivot
    rot = np.stack([q[:, 0], np.cos(ang) * q[:, 1] - np.sin(ang) * q[:, 2],
                    np.sin(ang) * q[:, 1] + np.cos(ang) * q[:, 2]], -1)
    out.append(wj[:, None] * (rot - q))
    # smiles: mouth corner up, out and back
    for side, s in (("8.3", 1.0), ("8.4", -1.0)):
        out.append(w(P(side), 0.33 * ax) * np.array([0.45 * s, 0.55, -0.25])[None])
    # brow raise: both brows up, fading out before the forehead top and temples
    br = 0.5 * (P("4.3") + P("4.4"))
    wb = (_smoothstep(0.8 * ax, 0.45 * ax, np.abs(pts[:, 0]))
          * _wendland(np.abs(pts[:, 1] - br[1]) / (0.22 * ay)))
    out.append(wb[:, None] * np.array([0.0, 0.75, 0.1])[None])
    # frown: inner brows down and together
    d = np.zeros((V, 3))
    for side, s in (("4.1", 1.0), ("4.2", -1.0)):
        d += w(P(side), 0.2 * ax) * np.array([-0.3 * s, -0.45, 0.1])[None]
    out.append(d)
    # pucker: lips forward and towards the midline
    mc = 0.5 * (P("8.1") + P("8.2"))
    wm = w(mc, 0.42 * ax)
    out.append(wm * np.stack([-0.35 * (pts[:, 0] - mc[0]), np.zeros(V), np.full(V, 0.8)], -1))
    # cheek puff: cheeks out along the normal
    d = np.zeros((V, 3))
    for side in ("5.1", "5.2"):
        d += w(P(side) + np.array([0.0, -0.05 * ay, 0.0]), 0.3 * ax) * 0.7 * nrm
    out.append(d)
    # mouth stretch: corners sideways
    d = np.zeros((V, 3))
    for side, s in (("8.3", 1.0), ("8.4", -1.0)):
        d += w(P(side), 0.3 * ax) * np.array([0.55 * s, -0.1, -0.15])[None]
    out.append(d)
    # lip corners down
    d = np.zeros((V, 3))
    for side in ("8.3", "8.4"):
        d += w(P(side), 0.3 * ax) * np.array([0.0, -0.5, 0.0])[None]
    out.append(d)
    # nose wrinkle: nostril wings up
    d = np.zeros((V, 3))
    for side in ("9.1", "9.2"):
        d += w(P(side), 0.2 * ax) * np.array([0.0, 0.35, 0.12])[None]
    out.append(d)
    return np.stack(out, 0)


def synthetic_face(*, identity: int = 0, n_rings: int = 44, n_segments: int = 50
                   ) -> SyntheticFace:
    """A procedural face mesh with feature vertices and expressions (nothing read from disk).

    The front of an ellipsoid (about 15.2 cm wide, 18 cm from chin to forehead top, in cm;
    +y up, +z out of the face, +x the subject's left) with a nose (bridge and tip), brow ridge,
    eye sockets, cheek bones, lips with a mouth line, a labiomental fold and a chin. A regular
    (u, v) grid, triangulated mirror-symmetrically: a manifold disc with one open boundary,
    outward winding, no degenerate triangles.

    Parameters
    ----------
    identity : int, >= 0
        0 = the reference person; other values change the proportions (width, height, depth,
        nose, chin, brow, cheeks, lips) deterministically: another person, same topology and
        the same feature vertex ids.
    n_rings, n_segments : int
        Grid rows and columns of quads (vertices: ``(n_rings + 1) * (n_segments + 1)``; the
        default gives 2295). ``n_segments`` must be even (a midline column).

    Returns
    -------
    face : SyntheticFace
        ``expressions`` (K = 10, V, 3) full shapes in the order of
        :data:`SYNTHETIC_EXPRESSIONS`: jaw open, smile left/right, brow raise, brow frown, lip
        pucker, cheek puff, mouth stretch, lip corners down, nose wrinkle. Each is a smooth,
        compactly supported displacement field (Wendland C2 / smoothstep weights), at most
        about 1-2 cm, that leaves the forehead top and temples (the head-jig vertices) and the
        nose tip (9.3) fixed, so both the jig and the nose-tip rule are exact on this face.
        Arrays are float32 (float64 when x64 is enabled).
    """
    identity = check_positive(identity, "identity", integer=True, allow_zero=True)
    n_rings = check_positive(n_rings, "n_rings", integer=True)
    n_segments = check_positive(n_segments, "n_segments", integer=True)
    if n_rings < 16 or n_segments < 16 or n_segments % 2:
        raise ValueError(f"n_rings and n_segments must be >= 16 and n_segments even, got "
                         f"n_rings={n_rings}, n_segments={n_segments}")
    p = _identity_params(identity)
    u, v, faces = _grid(n_rings, n_segments)
    pts = _base_surface(u, v, p)
    fn = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
    if np.mean(np.sum(fn * pts[faces].mean(1), axis=1)) < 0:  # make the winding outward
        faces = faces[:, ::-1].copy()
    nrm = vertex_normals(pts, faces)
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    fv = _feature_ids(u, v)
    disp = _expression_fields(pts, nrm, fv, p)
    moving = np.abs(disp).max(axis=(0, 2)) > 0
    rigid = np.flatnonzero(~moving & (pts[:, 1] > pts[fv["3.7"], 1])).astype(np.int32)
    dt = default_float()
    neutral = Mesh(jnp.asarray(pts, dtype=dt), faces)
    expr = jnp.asarray(pts[None] + disp, dtype=dt)
    order = list(mpeg4.DEFAULT_MARKERS) + list(mpeg4.HEAD_MARKERS)
    return SyntheticFace(neutral=neutral, expressions=expr,
                         expression_names=SYNTHETIC_EXPRESSIONS,
                         feature_vertices={n: fv[n] for n in order}, rigid_vertices=rigid,
                         identity=identity)


# --------------------------------------------------------------------------------------------
# synthetic take
# --------------------------------------------------------------------------------------------

class SyntheticTake(NamedTuple):
    """A synthetic marker take with its ground truth (see :func:`synthetic_take`).

    Attributes
    ----------
    take : MarkerTake
        positions (T, 35, 3) cm: ``mpeg4.DEFAULT_MARKERS + mpeg4.HEAD_MARKERS``, with head motion,
        noise and NaN for missing markers.
    weights : (T, K) float
        Ground-truth expression weights (frame 0 all zero).
    dense : (T, V, 3) float
        Ground-truth face vertices in the head frame (no head motion, no noise).
    rotations : (T, 3, 3) float
        Head rotation applied to each frame: ``markers = R @ p + t``.
    translations : (T, 3) float
    reference_frame : int
        The neutral frame (0): zero weights, identity rotation, zero translation.
    face : SyntheticFace
        The face that was animated.
    """

    take: MarkerTake
    weights: jax.Array
    dense: jax.Array
    rotations: jax.Array
    translations: jax.Array
    reference_frame: int
    face: SyntheticFace


def _rodrigues(w):
    """(T, 3) axis-angle -> (T, 3, 3) rotation matrices (numpy)."""
    th = np.linalg.norm(w, axis=1)
    k = w / np.where(th > 0, th, 1.0)[:, None]
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


def synthetic_take(*, n_frames: int = 120, rate: float = 60.0, noise: float = 0.0,
                   head_motion: bool = True, missing: float = 0.0, key=None, seed: int = 0,
                   identity: int = 0, weights: str = "box", face: SyntheticFace | None = None
                   ) -> SyntheticTake:
    """Markers sampled from the synthetic face animated by known weights and head motion.

    Parameters
    ----------
    n_frames : int, >= 2
    rate : float
        Frames per second.
    noise : float, >= 0
        Standard deviation (cm) of gaussian noise added to every marker coordinate (also at the
        reference frame; not in ``dense``).
    head_motion : bool
        Apply a smooth random rigid motion (rotation up to about 15 degrees, translation up to
        about 3 cm), identity at frame 0.
    missing : float in [0, 1)
        Probability that a marker is missing (NaN) in a frame; frame 0 is always complete.
    key : jax PRNG key, optional
        Seeds the take (a numpy generator is drawn from it); else ``seed`` does.
    seed : int
        Used when ``key`` is None. Same key/seed, same take.
    identity : int
        The performer (see :func:`synthetic_face`); ignored when ``face`` is given.
    weights : {"box", "convex"}
        "box": each weight smooth in time in [0, 1), independent; "convex": scaled so that the
        weights sum to at most 1 (a convex combination of neutral and expressions).
    face : SyntheticFace, optional
        The face to animate (default ``synthetic_face(identity=identity)``).

    Returns
    -------
    take : SyntheticTake
        Ground truth: ``take.positions[t] == rotations[t] @ dense[t, feature] + translations[t]``
        (before noise and NaN), with ``dense = neutral + weights @ deltas``.
    """
    n_frames = check_positive(n_frames, "n_frames", integer=True)
    if n_frames < 2:
        raise ValueError(f"n_frames must be >= 2, got {n_frames}")
    rate = check_positive(rate, "rate")
    noise = check_positive(noise, "noise", allow_zero=True)
    missing = check_positive(missing, "missing", allow_zero=True)
    if missing >= 1.0:
        raise ValueError(f"missing must be in [0, 1), got {missing}")
    check_option(weights, "weights", ("box", "convex"))
    if face is None:
        face = synthetic_face(identity=identity)
    elif not isinstance(face, SyntheticFace):
        raise ValueError(f"face must be a SyntheticFace, got {type(face).__name__}")
    if key is not None:
        if not (hasattr(key, "dtype") and (jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
                                           or (key.dtype == np.uint32 and key.shape == (2,)))):
            raise ValueError(f"key must be a JAX PRNG key (jax.random.key(0)), got "
                             f"{type(key).__name__} {getattr(key, 'dtype', '')}".rstrip())
        seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    else:
        seed = check_positive(seed, "seed", integer=True, allow_zero=True)
    rng = np.random.default_rng(seed)
    T, K = n_frames, len(face.expression_names)
    t = np.arange(T, dtype=np.float64)
    ramp = _smoothstep(0.0, max(0.1 * T, 2.0), t)  # exactly 0 at frame 0
    # weights: a few gaussian pulses per expression, squashed into [0, 1)
    acc = np.zeros((T, K))
    for k in range(K):
        for _ in range(rng.integers(1, 4)):
            c = rng.uniform(0.1, 1.0) * T
            s = rng.uniform(0.05, 0.2) * T
            acc[:, k] += rng.uniform(0.3, 2.0) * np.exp(-0.5 * ((t - c) / s) ** 2)
    w = (1.0 - np.exp(-acc)) * ramp[:, None]
    if weights == "convex":
        w = w / np.maximum(1.0, w.sum(1, keepdims=True))
    neutral = np.asarray(face.neutral.vertices, dtype=np.float64)
    deltas = np.asarray(face.expressions, dtype=np.float64) - neutral[None]
    dense = neutral[None] + np.einsum("tk,kvc->tvc", w, deltas)
    # head motion: smooth sums of sines, identity at frame 0
    if head_motion:
        tt = t / max(T - 1, 1)
        aa = np.zeros((T, 3))
        tr = np.zeros((T, 3))
        for j in range(3):
            for f in (1, 2):
                aa[:, j] += rng.uniform(-1, 1) * np.sin(2 * np.pi * f * tt + rng.uniform(0, 6.3))
                tr[:, j] += rng.uniform(-1, 1) * np.sin(2 * np.pi * f * tt + rng.uniform(0, 6.3))
        aa = aa - aa[:1]
        tr = tr - tr[:1]
        ang = np.linalg.norm(aa, axis=1).max()
        aa *= np.deg2rad(15.0) / max(ang, 1e-12) * ramp[:, None]
        tr *= 3.0 / max(np.linalg.norm(tr, axis=1).max(), 1e-12) * ramp[:, None]
    else:
        aa = np.zeros((T, 3))
        tr = np.zeros((T, 3))
    R = _rodrigues(aa)
    names = tuple(mpeg4.DEFAULT_MARKERS) + tuple(mpeg4.HEAD_MARKERS)
    idx = np.asarray([face.feature_vertices[n] for n in names])
    pos = np.einsum("tij,tmj->tmi", R, dense[:, idx]) + tr[:, None, :]
    if noise:
        pos = pos + rng.normal(0.0, noise, pos.shape)
    if missing:
        drop = rng.random(pos.shape[:2]) < missing
        drop[0] = False
        pos[drop] = np.nan
    dt = default_float()
    return SyntheticTake(take=MarkerTake(jnp.asarray(pos, dt), names, rate),
                         weights=jnp.asarray(w, dt), dense=jnp.asarray(dense, dt),
                         rotations=jnp.asarray(R, dt), translations=jnp.asarray(tr, dt),
                         reference_frame=0, face=face)
