"""Feature points for any marker set: marker name -> a point on the databank surface.

A :class:`MarkerMap` names, for each marker, the surface point of the databank face it sits on: a
triangle (three vertex ids) and barycentric weights. A vertex id is the special case
``(v, v, v), (1, 0, 0)``. Every example of the databank is read at the same surface points, so the
solvers see a marker set of any size (AnimFace's 41 markers, MPEG-4 sets, custom sets).

:func:`marker_map` calibrates a map from one neutral frame of a take (the rule, numpy/libigl, run
once per take or per performer):

1. a thin-plate warp (``fm.rbf_deform``; its affine part holds the similarity) of the databank
   neutral through a few *anchor* pairs (marker name -> databank vertex id) onto those markers,
2. each marker's closest point on the warped surface, restricted to triangles whose three vertices
   are allowed (``exclude`` removes e.g. the eyelids, :func:`eyelid_vertices`: a marker on the rim
   of the eye socket must not follow the lid),
3. the point kept as (triangle, barycentric weights), so it refers to the unwarped databank too.

The distance of each marker to the warped surface is kept (``distance``): markers sit on the skin
1-15 mm away from where a vertex id puts them.

:data:`ANIMFACE_ICT_MAP` is that rule run on the AnimFace Jaw take (reference frame from
``select_reference_frame``, rigid ``mpeg4.ANIMFACE_RIGID``) with the 14 anchors
:data:`ANIMFACE_ICT_ANCHORS` and the ICT eyelids excluded; ``tests/test_features.py`` re-derives it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from . import mpeg4
from ._validate import (
    check_instance,
    check_known,
    check_positive,
    float_array,
    index_array,
    is_concrete,
)
from .types import Databank, MarkerTake, Mesh

__all__ = ["MarkerMap", "marker_map", "eyelid_vertices", "feature_points", "FeaturePoints",
           "ANIMFACE_ICT_ANCHORS", "ANIMFACE_ICT_MAP", "ANIMFACE_SCALE_PAIRS", "animface_ict_map"]


class MarkerMap(NamedTuple):
    """Marker name -> surface point of the databank face (triangle + barycentric weights).

    Attributes
    ----------
    names : tuple of str, length M
        Marker names (as in the take).
    vertices : (M, 3) int32 numpy array
        The three databank vertex ids of each marker's triangle (``(v, v, v)`` for a vertex).
    weights : (M, 3) float64 numpy array
        Barycentric weights, >= 0, each row sums to 1.
    distance : (M,) float64 numpy array
        Distance of the marker to the warped databank surface when the map was calibrated, in
        the take's units (0 for maps built from vertex ids).
    """

    names: tuple
    vertices: np.ndarray
    weights: np.ndarray
    distance: np.ndarray

    @classmethod
    def from_vertex_ids(cls, names: Sequence[str], ids) -> MarkerMap:
        """A map that puts each marker on one databank vertex.

        Parameters
        ----------
        names : sequence of str, length M
            Marker names.
        ids : (M,) int
            Databank vertex id of each marker.
        """
        names = _unique_names(names, "names")
        idx = np.asarray(index_array(ids, "ids", (len(names),), what=f"({len(names)},)"),
                         np.int32)
        w = np.zeros((len(names), 3))
        w[:, 0] = 1.0
        return cls(names, np.repeat(idx[:, None], 3, axis=1), w, np.zeros(len(names)))

    @property
    def n_markers(self) -> int:
        return len(self.names)

    def positions(self, vertices):
        """The map's points on a mesh (or a batch of meshes) of the databank topology.

        Parameters
        ----------
        vertices : (..., V, 3) float
            Vertex positions; leading batch axes (frames, examples) are kept.

        Returns
        -------
        points : (..., M, 3) float
            Same dtype as ``vertices``.
        """
        v = float_array(vertices, "vertices")
        if v.ndim < 2 or v.shape[-1] != 3:
            raise ValueError(f"vertices must have shape (..., V, 3), got {tuple(v.shape)}")
        if int(self.vertices.max()) >= v.shape[-2]:
            raise ValueError(f"vertices must hold the databank's vertices (> "
                             f"{int(self.vertices.max())}), got V = {v.shape[-2]}")
        w = jnp.asarray(self.weights, v.dtype)
        g = jnp.take(v, jnp.asarray(self.vertices.reshape(-1)), axis=-2)
        g = g.reshape(v.shape[:-2] + self.vertices.shape + (3,))
        return jnp.einsum("...mkj,mk->...mj", g, w)

    def select(self, names: Sequence[str]) -> MarkerMap:
        """The entries of ``names`` (in that order).

        Parameters
        ----------
        names : sequence of str
            Names of this map.
        """
        names = _unique_names(names, "names")
        missing = [n for n in names if n not in self.names]
        if missing:
            raise ValueError(f"names must be markers of the map; {missing} are not (it has "
                             f"{list(self.names)})")
        i = [self.names.index(n) for n in names]
        return MarkerMap(names, self.vertices[i], self.weights[i], self.distance[i])

    def to_dict(self) -> dict:
        """``{name: ((v0, v1, v2), (w0, w1, w2))}``, the form of :data:`ANIMFACE_ICT_MAP`."""
        return {n: (tuple(int(x) for x in v), tuple(round(float(x), 6) for x in w))
                for n, v, w in zip(self.names, self.vertices, self.weights)}

    @classmethod
    def from_dict(cls, table: Mapping) -> MarkerMap:
        """Inverse of :meth:`to_dict` (values ``((v0, v1, v2), (w0, w1, w2))`` or a vertex id).

        Parameters
        ----------
        table : mapping str -> vertex id or ((3,) ids, (3,) weights)
        """
        if not isinstance(table, Mapping) or not table:
            raise ValueError(f"table must be a non-empty mapping of marker names, got {table!r}")
        names, vs, ws = [], [], []
        for n, val in table.items():
            names.append(str(n))
            if isinstance(val, (int, np.integer)):
                vs.append((int(val),) * 3)
                ws.append((1.0, 0.0, 0.0))
                continue
            try:
                v, w = val
                v = [int(x) for x in v]
                w = [float(x) for x in w]
            except (TypeError, ValueError):
                raise ValueError(f"table[{n!r}] must be a vertex id or ((v0, v1, v2), (w0, w1, "
                                 f"w2)), got {val!r}") from None
            if len(v) != 3 or len(w) != 3 or min(w) < 0 or abs(sum(w) - 1) > 1e-4:
                raise ValueError(f"table[{n!r}] must hold 3 vertex ids and 3 weights >= 0 that "
                                 f"sum to 1, got {val!r}")
            vs.append(v)
            ws.append(w)
        w = np.asarray(ws, np.float64)
        return cls(_unique_names(names, "table"), np.asarray(vs, np.int32),
                   w / w.sum(1, keepdims=True), np.zeros(len(names)))


def _unique_names(names, what: str) -> tuple:
    if isinstance(names, str) or not isinstance(names, Sequence):
        raise ValueError(f"{what} must be a sequence of names, got {names!r}")
    out = tuple(str(n) for n in names)
    if not out:
        raise ValueError(f"{what} must hold at least one name")
    dup = sorted({n for n in out if out.count(n) > 1})
    if dup:
        raise ValueError(f"{what} must be unique, got duplicates {dup}")
    return out


class FeaturePoints(NamedTuple):
    """The databank read at the markers: what the solvers see.

    Attributes
    ----------
    names : tuple of str, length M
        Marker names.
    neutral : (M, 3) float
        Feature points of the neutral face.
    deltas : (K, M, 3) float
        Feature points of each example minus the neutral's.
    example_names : tuple of str, length K
    """

    names: tuple
    neutral: jnp.ndarray
    deltas: jnp.ndarray
    example_names: tuple


def feature_points(databank: Databank, marker_map: MarkerMap | None = None) -> FeaturePoints:
    """The databank's neutral and example deltas at the feature points of a marker map.

    Parameters
    ----------
    databank : Databank
        The examples.
    marker_map : MarkerMap, optional
        Default: the databank's own ``feature_idx`` / ``feature_names`` (vertex ids).

    Returns
    -------
    FeaturePoints
        ``neutral (M, 3)``, ``deltas (K, M, 3)`` in the databank's dtype.
    """
    check_instance(databank, "databank", Databank)
    if marker_map is None:
        if is_concrete(databank.examples):  # on the host: a gather, no device program
            idx = np.asarray(databank.feature_idx)
            n = np.asarray(databank.neutral)[idx]
            d = np.asarray(databank.examples)[:, idx] - n[None]
        else:
            idx = jnp.asarray(databank.feature_idx)
            n = databank.neutral[idx]
            d = databank.examples[:, idx] - n[None]
        return FeaturePoints(databank.feature_names, n, d, databank.example_names)
    if not isinstance(marker_map, MarkerMap):
        raise ValueError(f"marker_map must be a facemocap_jax.MarkerMap or None, got "
                         f"{type(marker_map).__name__}")
    n = marker_map.positions(databank.neutral)
    d = marker_map.positions(databank.examples) - n[None]
    return FeaturePoints(marker_map.names, n, d, databank.example_names)


def eyelid_vertices(databank: Databank, *, examples: Sequence[str] = ("eyeBlink_L", "eyeBlink_R"),
                    threshold: float = 0.2) -> np.ndarray:
    """Vertices that the databank's blink examples move: where no skin marker can sit.

    Parameters
    ----------
    databank : Databank
        A bank with examples named ``examples`` (ICT ``shapes53`` has ``eyeBlink_L/R``).
    examples : sequence of str
        Example names whose motion marks the eyelids.
    threshold : float
        Displacement (databank units; ICT: cm, so 0.2 = 2 mm) above which a vertex is an
        eyelid vertex.

    Returns
    -------
    ids : (N,) int64 numpy array
        Vertex ids, sorted (empty when the bank has none of ``examples``).
    """
    check_instance(databank, "databank", Databank)
    threshold = check_positive(threshold, "threshold")
    ks = [databank.example_names.index(e) for e in examples if e in databank.example_names]
    if not ks:
        return np.zeros(0, np.int64)
    ex = np.asarray(databank.examples, np.float64)[ks]
    move = np.linalg.norm(ex - np.asarray(databank.neutral, np.float64)[None], axis=-1).max(0)
    return np.flatnonzero(move > threshold)


def marker_map(neutral, databank: Databank | Mesh, *, anchors: Mapping[str, int],
               names: Sequence[str] | None = None, exclude=None, surface: bool = True,
               rigid: Sequence[str] = mpeg4.HEAD_MARKERS,
               reference_frame: int | str = "auto") -> MarkerMap:
    """Calibrate where each marker sits on the databank face, from a neutral frame.

    The rule (module docstring): thin-plate warp of the databank neutral through the anchor
    pairs onto the neutral markers, then each marker's closest point on the warped surface
    (allowed triangles only), kept as triangle + barycentric weights.

    Parameters
    ----------
    neutral : MarkerTake or (M, 3) float
        A take (its ``reference_frame`` is used) or the neutral marker positions (then ``names``
        is required).
    databank : Databank or Mesh
        The face the markers are mapped onto (``databank.neutral`` and ``faces``).
    anchors : mapping str -> int
        At least 4 marker names -> databank vertex id, not coplanar: the landmark pairs of the
        warp (e.g. :data:`ANIMFACE_ICT_ANCHORS`).
    names : sequence of str, length M, optional
        Marker names of ``neutral`` when it is an array.
    exclude : (N,) int, optional
        Vertex ids no marker may sit on (a triangle is allowed when none of its vertices is
        excluded), e.g. :func:`eyelid_vertices`.
    surface : bool
        True: the closest surface point. False: the corner of that triangle with the largest
        weight (a vertex id per marker, the plain feature-point convention).
    rigid : sequence of str
        Rigid markers, only for ``reference_frame="auto"``.
    reference_frame : int or "auto"
        Frame of ``neutral`` (a take) that is the neutral face; ``"auto"`` uses
        :func:`~facemocap_jax.select_reference_frame`. Frames with a NaN marker cannot be used.

    Returns
    -------
    MarkerMap
        One entry per marker of ``neutral`` (in its order); ``distance`` in the take's units.
    """
    from .retarget import build_correspondence

    if isinstance(neutral, MarkerTake):
        if names is not None:
            raise ValueError("names must be None when neutral is a MarkerTake (it has names)")
        names = neutral.names
        if reference_frame == "auto":
            from .neutral import select_reference_frame

            reference_frame = select_reference_frame(neutral, rigid=rigid)
        if isinstance(reference_frame, bool) or not isinstance(reference_frame,
                                                               (int, np.integer)):
            raise ValueError(f"reference_frame must be an int or 'auto', got "
                             f"{reference_frame!r}")
        if not 0 <= int(reference_frame) < neutral.n_frames:
            raise ValueError(f"reference_frame must be in [0, {neutral.n_frames}), got "
                             f"{reference_frame}")
        pts = np.asarray(neutral.positions[int(reference_frame)], np.float64)
    else:
        if names is None:
            raise ValueError("names is required when neutral is an array of marker positions")
        pts = np.asarray(float_array(neutral, "neutral", (None, 3), what="(M, 3)"), np.float64)
    names = _unique_names(names, "names")
    if len(names) != pts.shape[0]:
        raise ValueError(f"names must have one entry per marker (M={pts.shape[0]}), got "
                         f"{len(names)}")
    if not np.isfinite(pts).all():
        bad = [n for n, p in zip(names, pts) if not np.isfinite(p).all()]
        raise ValueError(f"neutral markers must all be present; {bad} are NaN there")
    if isinstance(databank, Databank):
        mesh = Mesh(databank.neutral, databank.faces)
    elif isinstance(databank, Mesh):
        mesh = databank
    else:
        raise ValueError(f"databank must be a facemocap_jax.Databank or Mesh, got "
                         f"{type(databank).__name__}")
    if not isinstance(anchors, Mapping):
        raise ValueError(f"anchors must be a mapping of marker name -> vertex id, got "
                         f"{type(anchors).__name__}")
    check_known(anchors, names, "anchors must name markers of the take; {bad} are not in {known}")
    if len(anchors) < 4:
        raise ValueError(f"anchors must hold at least 4 pairs, got {len(anchors)}")
    a_ids = np.asarray(index_array(list(anchors.values()), "anchors", (len(anchors),),
                                   upper=mesh.n_vertices, what="vertex ids"), np.int64)
    a_pts = pts[[names.index(a) for a in anchors]]
    faces = np.asarray(mesh.faces)
    if exclude is not None:
        ex = np.asarray(index_array(exclude, "exclude", (None,), upper=mesh.n_vertices,
                                    what="(N,) vertex ids"), np.int64)
        keep = ~np.isin(faces, ex).any(axis=1)
        if not keep.any():
            raise ValueError("exclude removes every triangle of the databank face")
        faces = faces[keep]
    dt = mesh.vertices.dtype
    src = Mesh(mesh.vertices, faces)
    tgt = Mesh(jnp.asarray(pts, dt), np.zeros((1, 3), np.int32))
    corr = build_correspondence(src, tgt, source_landmarks=a_ids,
                                target_landmarks=jnp.asarray(a_pts, dt))
    ids = np.asarray(corr.source_ids, np.int32)
    w = np.asarray(corr.weights, np.float64)
    w = w / w.sum(1, keepdims=True)
    if not surface:
        best = ids[np.arange(len(ids)), np.argmax(w, axis=1)]
        ids = np.repeat(best[:, None], 3, axis=1)
        w = np.zeros_like(w)
        w[:, 0] = 1.0
    return MarkerMap(names, ids, w, np.asarray(corr.distance, np.float64))


#: The 14 AnimFace markers anchoring the AnimFace -> ICT warp, each -> its ICT vertex (through
#: :data:`~facemocap_jax.mpeg4.ANIMFACE_TO_MPEG4` and :data:`~facemocap_jax.mpeg4.ICT_FEATURE_VERTICES`):
#: the six brow points, the nose tip, the four mouth middles and corners, the chin and the two
#: chin corners. Left out on purpose: the eye markers (they ring the socket, 11.6 cm apart against
#: ICT's 8.9 cm eye corners), the nostrils (4.7 cm apart against 2.5 cm) and the cheek centres
#: (no precise landmark).
ANIMFACE_ICT_ANCHORS: dict[str, int] = {
    n: mpeg4.ICT_FEATURE_VERTICES[mpeg4.ANIMFACE_TO_MPEG4[n]] for n in (
        "Leyebrow_Inside", "Reyebrow_Inside", "Leyebrow_M", "Reyebrow_M", "Leyebrow_Outside",
        "Reyebrow_Outside", "NoseHead", "Mouth_Up", "Mouth_Down", "Mouth_Lend", "Mouth_Rend",
        "Chin", "Chin_L1", "Chin_R1")}

#: AnimFace's 41 markers on the ICT-FaceKit neutral (face region), ``{name: ((v0, v1, v2),
#: (w0, w1, w2))}``: :func:`marker_map` on the AnimFace Jaw take (reference frame
#: ``select_reference_frame(take, rigid=mpeg4.ANIMFACE_RIGID)``), anchors
#: :data:`ANIMFACE_ICT_ANCHORS`, ``exclude=eyelid_vertices(bank)``, ``surface=True``, on
#: ``databank_from_ict(..., bank="shapes53")``. Re-derived by tests/test_features.py.
ANIMFACE_ICT_MAP: dict[str, tuple[tuple[int, int, int], tuple[float, float, float]]] = {
    "ForeHead_M": ((8586, 3467, 8585), (0.6106, 0.2611, 0.1283)),
    "ForeHead_L": ((4107, 4063, 4106), (0.1967, 0.7580, 0.0453)),
    "ForeHead_R": ((347, 1817, 1816), (0.6669, 0.2378, 0.0953)),
    "Leyebrow_M": ((3249, 4113, 4114), (0.0000, 0.0000, 1.0000)),
    "Leyebrow_Inside": ((4250, 3615, 3616), (0.0000, 1.0000, 0.0000)),
    "Leyebrow_Outside": ((2509, 2672, 2673), (1.0000, 0.0000, 0.0000)),
    "Eyebrow_Center": ((1398, 4212, 3613), (0.1518, 0.2190, 0.6292)),
    "Reyebrow_M": ((1030, 1915, 1914), (0.0001, 0.0000, 0.9999)),
    "Reyebrow_Inside": ((1401, 2055, 2050), (0.9999, 0.0001, 0.0000)),
    "Reyebrow_Outside": ((432, 268, 995), (0.0001, 0.9999, 0.0000)),
    "NoseTop": ((4527, 4523, 4522), (0.4997, 0.0877, 0.4126)),
    "NoseHead": ((5193, 5316, 4857), (0.0000, 0.0000, 1.0000)),
    "NoseHead_L": ((3356, 2305, 3357), (0.4684, 0.1616, 0.3700)),
    "NoseHead_R": ((1138, 1168, 1169), (0.1788, 0.0685, 0.7527)),
    "Leye_Up": ((2918, 3259, 2937), (0.0000, 0.6096, 0.3904)),
    "Leye_Down": ((3306, 3300, 3307), (0.3703, 0.5041, 0.1256)),
    "Leye_Inside": ((4492, 4466, 4486), (0.2241, 0.5531, 0.2228)),
    "Leye_Outside": ((3407, 4355, 3461), (0.8205, 0.0961, 0.0834)),
    "Reye_Up": ((697, 698, 650), (0.3152, 0.6848, 0.0000)),
    "Reye_Down": ((2222, 2223, 944), (0.2115, 0.1497, 0.6388)),
    "Reye_Inside": ((4485, 4494, 4487), (0.2872, 0.0603, 0.6525)),
    "Reye_Outside": ((39, 215, 1191), (0.8070, 0.1617, 0.0313)),
    "Lcheek_Up": ((4405, 3146, 3147), (0.1155, 0.4590, 0.4255)),
    "Lcheek_Down": ((2450, 2446, 2438), (0.1373, 0.3398, 0.5229)),
    "Lcheek_Outside": ((4287, 2660, 4289), (0.3001, 0.3773, 0.3226)),
    "Rcheek_Up": ((354, 2215, 2214), (0.6268, 0.1997, 0.1735)),
    "Rcheek_Down": ((204, 209, 1462), (0.7764, 0.0000, 0.2236)),
    "Rcheek_Outside": ((378, 1777, 1776), (0.1068, 0.5617, 0.3315)),
    "Mouth_Up": ((171, 5525, 0), (0.0000, 0.0001, 0.9999)),
    "Mouth_Down": ((5933, 5520, 5518), (0.0000, 0.0000, 1.0000)),
    "Mouth_UpL1": ((2335, 2390, 2389), (0.3810, 0.3671, 0.2519)),
    "Mouth_Lend": ((6185, 6238, 6213), (0.0000, 0.0001, 0.9999)),
    "Mouth_UpR1": ((149, 93, 94), (0.9482, 0.0312, 0.0206)),
    "Mouth_Rend": ((5708, 5929, 5733), (1.0000, 0.0000, 0.0000)),
    "Mouth_DownL": ((6474, 6475, 6375), (0.4825, 0.0989, 0.4186)),
    "Mouth_DownR": ((5971, 5877, 5972), (0.4884, 0.0571, 0.4545)),
    "Chin": ((878, 966, 962), (0.0000, 1.0000, 0.0000)),
    "Chin_R1": ((1442, 1446, 1447), (0.0000, 0.0000, 1.0000)),
    "Chin_R2": ((2203, 279, 768), (0.1176, 0.6525, 0.2299)),
    "Chin_L1": ((3655, 3661, 3656), (0.0000, 1.0000, 0.0000)),
    "Chin_L2": ((4393, 2501, 4392), (0.2582, 0.0987, 0.6431)),
}


#: :data:`~facemocap_jax.mpeg4.SCALE_PAIRS` in AnimFace names (eq. 1 with a map of AnimFace
#: markers): outer eye markers, mouth corners, nose tip to chin. AnimFace has no 9.15.
ANIMFACE_SCALE_PAIRS: tuple[tuple[str, str], ...] = (
    ("Leye_Outside", "Reye_Outside"), ("Mouth_Lend", "Mouth_Rend"), ("NoseHead", "Chin"))


def animface_ict_map() -> MarkerMap:
    """:data:`ANIMFACE_ICT_MAP` as a :class:`MarkerMap` (AnimFace's 41 markers on ICT).

    Returns
    -------
    MarkerMap
        ``distance`` is zero (the calibration distances are not stored).
    """
    return MarkerMap.from_dict(ANIMFACE_ICT_MAP)
