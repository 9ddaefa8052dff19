"""MPEG-4 facial feature points, the default marker set, and name maps.

Feature point (FDP) names and descriptions follow the MPEG-4 Face and Body Animation standard
(ISO/IEC 14496-2, Annex C). *Left* and *right* are the **subject's** left and right, which is +x
in ICT-FaceKit, in AnimFace and in :mod:`facemocap_jax.datasets` (+y up, +z out of the face).

Note on the eye corners: the standard names them "left/right corner of the left/right eye", so

* ``3.7``  = left corner of the left eye  = **outer** corner of the left eye,
* ``3.11`` = right corner of the left eye = **inner** corner of the left eye,
* ``3.8``  = left corner of the right eye = **inner** corner of the right eye,
* ``3.12`` = right corner of the right eye = **outer** corner of the right eye.

(The same convention as the eos landmark maps, which tag the Multi-PIE outer corners 3.7/3.12.)
``9.15`` is the bottom middle edge of the nose (where the columella meets the upper lip), the
point the standard's facial animation units use for the eye-nose and mouth-nose separations.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._validate import float_array
from .types import MarkerTake

__all__ = [
    "FEATURE_POINTS", "GROUPS", "group_of", "MIRROR_PAIRS", "mirror_of", "DEFAULT_MARKERS",
    "HEAD_MARKERS", "NOSE_TIP", "SCALE_PAIRS", "ANIMFACE_TO_MPEG4", "ANIMFACE_RIGID",
    "ANIMFACE_NOSE", "ICT_FEATURE_VERTICES", "ICT_HEAD_VERTICES", "animface_to_mpeg4",
    "marker_positions",
]

#: MPEG-4 FDP name -> description (ISO/IEC 14496-2 Annex C). Groups 2 (chin, jaw, inner lip),
#: 3 (eyes), 4 (brows), 5 (cheeks), 8 (outer lip), 9 (nose), 10 (ears), 11 (forehead, skull).
#: Groups 6 (tongue) and 7 (spine) are left out: no marker can sit there.
FEATURE_POINTS: dict[str, str] = {
    "2.1": "Bottom of the chin",
    "2.2": "Middle point of inner upper lip contour",
    "2.3": "Middle point of inner lower lip contour",
    "2.4": "Left corner of inner lip contour",
    "2.5": "Right corner of inner lip contour",
    "2.6": "Midpoint between f.p. 2.2 and 2.4 in the inner upper lip contour",
    "2.7": "Midpoint between f.p. 2.2 and 2.5 in the inner upper lip contour",
    "2.8": "Midpoint between f.p. 2.3 and 2.4 in the inner lower lip contour",
    "2.9": "Midpoint between f.p. 2.3 and 2.5 in the inner lower lip contour",
    "2.10": "Chin boss",
    "2.11": "Chin left corner",
    "2.12": "Chin right corner",
    "2.13": "Left corner of jaw bone",
    "2.14": "Right corner of jaw bone",
    "3.1": "Center of upper inner left eyelid",
    "3.2": "Center of upper inner right eyelid",
    "3.3": "Center of lower inner left eyelid",
    "3.4": "Center of lower inner right eyelid",
    "3.5": "Center of the pupil of left eye",
    "3.6": "Center of the pupil of right eye",
    "3.7": "Left corner of left eye (outer corner)",
    "3.8": "Left corner of right eye (inner corner)",
    "3.9": "Center of lower outer left eyelid",
    "3.10": "Center of lower outer right eyelid",
    "3.11": "Right corner of left eye (inner corner)",
    "3.12": "Right corner of right eye (outer corner)",
    "3.13": "Center of upper outer left eyelid",
    "3.14": "Center of upper outer right eyelid",
    "4.1": "Right corner of left eyebrow (inner end)",
    "4.2": "Left corner of right eyebrow (inner end)",
    "4.3": "Uppermost point of the left eyebrow",
    "4.4": "Uppermost point of the right eyebrow",
    "4.5": "Left corner of left eyebrow (outer end)",
    "4.6": "Right corner of right eyebrow (outer end)",
    "5.1": "Center of the left cheek",
    "5.2": "Center of the right cheek",
    "5.3": "Left cheek bone",
    "5.4": "Right cheek bone",
    "8.1": "Middle point of outer upper lip contour",
    "8.2": "Middle point of outer lower lip contour",
    "8.3": "Left corner of outer lip contour",
    "8.4": "Right corner of outer lip contour",
    "8.5": "Midpoint between f.p. 8.3 and 8.1 in outer upper lip contour",
    "8.6": "Midpoint between f.p. 8.4 and 8.1 in outer upper lip contour",
    "8.7": "Midpoint between f.p. 8.3 and 8.2 in outer lower lip contour",
    "8.8": "Midpoint between f.p. 8.4 and 8.2 in outer lower lip contour",
    "8.9": "Right high point of Cupid's bow",
    "8.10": "Left high point of Cupid's bow",
    "9.1": "Left nostril border",
    "9.2": "Right nostril border",
    "9.3": "Nose tip",
    "9.4": "Bottom right edge of nose",
    "9.5": "Bottom left edge of nose",
    "9.6": "Right upper edge of nose bone",
    "9.7": "Left upper edge of nose bone",
    "9.8": "Top of the upper teeth",
    "9.9": "Bottom of the lower teeth",
    "9.10": "Bottom of the upper teeth",
    "9.11": "Top of the lower teeth",
    "9.12": "Middle lower edge of nose bone (or nose bump)",
    "9.13": "Left lower edge of nose bone",
    "9.14": "Right lower edge of nose bone",
    "9.15": "Bottom middle edge of nose",
    "10.1": "Top of left ear",
    "10.2": "Top of right ear",
    "10.3": "Back of left ear",
    "10.4": "Back of right ear",
    "10.5": "Bottom of left ear lobe",
    "10.6": "Bottom of right ear lobe",
    "10.7": "Lower contact point between left lobe and face",
    "10.8": "Lower contact point between right lobe and face",
    "10.9": "Upper contact point between left ear and face",
    "10.10": "Upper contact point between right ear and face",
    "11.1": "Middle border between hair and forehead",
    "11.2": "Right border between hair and forehead",
    "11.3": "Left border between hair and forehead",
    "11.4": "Top of skull",
    "11.5": "Hair thickness over f.p. 11.4",
    "11.6": "Back of skull",
}


def _fp_key(name: str) -> tuple[int, int]:
    g, i = name.split(".")
    return int(g), int(i)


#: Group number -> its feature point names, in numeric order.
GROUPS: dict[int, tuple[str, ...]] = {
    g: tuple(sorted((n for n in FEATURE_POINTS if _fp_key(n)[0] == g), key=_fp_key))
    for g in sorted({_fp_key(n)[0] for n in FEATURE_POINTS})
}

#: (subject's left, subject's right) feature point pairs that are mirror images.
MIRROR_PAIRS: tuple[tuple[str, str], ...] = (
    ("2.4", "2.5"), ("2.6", "2.7"), ("2.8", "2.9"), ("2.11", "2.12"), ("2.13", "2.14"),
    ("3.1", "3.2"), ("3.3", "3.4"), ("3.5", "3.6"), ("3.7", "3.12"), ("3.9", "3.10"),
    ("3.11", "3.8"), ("3.13", "3.14"),
    ("4.1", "4.2"), ("4.3", "4.4"), ("4.5", "4.6"),
    ("5.1", "5.2"), ("5.3", "5.4"),
    ("8.3", "8.4"), ("8.5", "8.6"), ("8.7", "8.8"), ("8.10", "8.9"),
    ("9.1", "9.2"), ("9.5", "9.4"), ("9.7", "9.6"), ("9.13", "9.14"),
    ("10.1", "10.2"), ("10.3", "10.4"), ("10.5", "10.6"), ("10.7", "10.8"), ("10.9", "10.10"),
    ("11.3", "11.2"),
    ("jig_left", "jig_right"),
)
_MIRROR = {a: b for a, b in MIRROR_PAIRS} | {b: a for a, b in MIRROR_PAIRS}


def _check_name(name, table: Mapping, what: str) -> str:
    if not isinstance(name, str):
        raise ValueError(f"name must be a {what} name (str), got {type(name).__name__}: {name!r}")
    if name not in table:
        raise ValueError(f"name must be one of the {what} names {sorted(table, key=str)[:8]}..., "
                         f"got {name!r}")
    return name


def group_of(name: str) -> int:
    """The MPEG-4 group number of a feature point name.

    Parameters
    ----------
    name : str
        A key of :data:`FEATURE_POINTS`, e.g. ``"3.7"``.

    Returns
    -------
    group : int
        ``2`` for ``"2.10"``, ``9`` for ``"9.15"``, ...

    Examples
    --------
    >>> import facemocap_jax as fm
    >>> fm.mpeg4.group_of("9.15")
    9
    """
    return _fp_key(_check_name(name, FEATURE_POINTS, "MPEG-4 feature point"))[0]


def mirror_of(name: str) -> str:
    """The mirror-image partner of a feature point (or head marker); midline points map to
    themselves.

    Parameters
    ----------
    name : str
        A key of :data:`FEATURE_POINTS` or one of :data:`HEAD_MARKERS`.

    Returns
    -------
    partner : str
        ``"3.12"`` for ``"3.7"``, ``"9.3"`` for ``"9.3"``.
    """
    table = dict.fromkeys(FEATURE_POINTS) | dict.fromkeys(HEAD_MARKERS)
    return _MIRROR.get(_check_name(name, table, "feature point or head marker"), name)


#: The 32 face markers of the default marker set, after Zhu & Lee's layout: markers on the skin
#: only, so no eyelid (3.1-3.4, 3.9, 3.10, 3.13, 3.14), no pupil (3.5, 3.6) and no inner-lip
#: (2.2-2.9) points, and no forehead points (the head jig sits on the forehead). By region:
#:
#: * brows (6): 4.1-4.6, inner end, top and outer end of each brow;
#: * eye corners (4): 3.7, 3.11 (left outer, inner), 3.8, 3.12 (right inner, outer);
#: * nose (4): 9.3 tip (the nose-tip rule of normalization), 9.15 bottom middle, 9.1, 9.2 nostrils;
#: * cheeks (4): 5.1, 5.2 cheek centres, 5.3, 5.4 cheek bones;
#: * outer lips (8): 8.1-8.8, the middles, the corners and the four midpoints between them;
#: * chin and jaw (6): 2.1 bottom of the chin, 2.10 chin boss, 2.11, 2.12 chin corners,
#:   2.13, 2.14 jaw-bone corners.
#:
#: Contains every name used by :data:`SCALE_PAIRS` and :data:`NOSE_TIP`.
DEFAULT_MARKERS: tuple[str, ...] = (
    "4.1", "4.2", "4.3", "4.4", "4.5", "4.6",
    "3.7", "3.8", "3.11", "3.12",
    "9.1", "9.2", "9.3", "9.15",
    "5.1", "5.2", "5.3", "5.4",
    "8.1", "8.2", "8.3", "8.4", "8.5", "8.6", "8.7", "8.8",
    "2.1", "2.10", "2.11", "2.12", "2.13", "2.14",
)

#: The three markers of the rigid head jig: one on top of the forehead, one at each temple
#: (subject's left and right). They move with the skull only and fix the head frame.
HEAD_MARKERS: tuple[str, ...] = ("jig_top", "jig_left", "jig_right")

#: The nose tip: after rotating by the head markers, the nose-tip rule translates each frame so
#: that this marker stays where it is in the reference frame.
NOSE_TIP: str = "9.3"

#: The marker pairs of the paper's eq. 1 scale factors between a performer and the databank face:
#: two horizontal spans, (3.7, 3.12) across the eyes (left outer eye corner to right outer eye
#: corner, in the standard's numbering) and (8.3, 8.4) mouth corner to mouth corner, and two
#: vertical spans, (9.15, 9.3) nose bottom to nose tip and (9.3, 2.1) nose tip to chin.
#: A take that lacks some of these (AnimFace has no 9.15) uses the pairs it has.
SCALE_PAIRS: tuple[tuple[str, str], ...] = (
    ("3.7", "3.12"), ("8.3", "8.4"), ("9.15", "9.3"), ("9.3", "2.1"),
)

#: AnimFace marker name -> MPEG-4 feature point, for the markers with a reasonable match. Checked
#: on the three AnimFace takes (``L*`` markers have larger x, i.e. the performer's left; vertical
#: order brows > eyes > nose > mouth > chin). Deliberate differences from the name-based guess in
#: the data README:
#:
#: * Eye corners use the standard's numbering: ``Reye_Outside`` is 3.12 and ``Reye_Inside`` is
#:   3.8 (the README pairs 3.7/3.8 as both outer corners). These markers ring the eye socket: the
#:   outer pair is 11.6 cm apart, against 8.9 cm for ICT's eye corners.
#: * ``NoseTop`` (nose bridge, above the eye-corner line) is **not** 9.15: 9.15 is the bottom
#:   middle edge of the nose, and no MPEG-4 point sits on the nasion. AnimFace has no marker at
#:   9.15, so the (9.15, 9.3) scale pair is not available on it.
#: * ``Leye_Up``/``Reye_Up`` sit about 2.2 cm above the eye corners (on the upper rim of the
#:   socket, between brow and lid) and ``Leye_Down``/``Reye_Down`` on the lower rim; they are not
#:   eyelid points and are left out, as are ``ForeHead_*`` (no hair line), ``Eyebrow_Center``
#:   (glabella), ``NoseTop``, ``L/Rcheek_Down``, ``L/Rcheek_Outside`` and ``Chin_L2/R2``
#:   (on the jaw line at mouth height, well in front of the jaw-bone corners).
#: * Cheeks: ``L/Rcheek_Up`` (below the outer eye, at nostril height) are the cheek centres
#:   5.1/5.2. ``L/Rcheek_Outside`` sit on the side of the face, 3 cm behind the outer eye marker
#:   (4.3 cm from ICT's cheek bone after a similarity fit of the other markers), and
#:   ``L/Rcheek_Down`` beside the mouth corners: neither has an FDP, so AnimFace has no 5.3/5.4.
#: * ``Mouth_UpL1``/``Mouth_UpR1`` lie 58% of the way from the lip middle to the corners: the
#:   upper-lip midpoints 8.5/8.6 rather than the Cupid's-bow peaks.
ANIMFACE_TO_MPEG4: dict[str, str] = {
    "Leyebrow_Inside": "4.1", "Reyebrow_Inside": "4.2",
    "Leyebrow_M": "4.3", "Reyebrow_M": "4.4",
    "Leyebrow_Outside": "4.5", "Reyebrow_Outside": "4.6",
    "Leye_Outside": "3.7", "Reye_Inside": "3.8", "Leye_Inside": "3.11", "Reye_Outside": "3.12",
    "NoseHead_L": "9.1", "NoseHead_R": "9.2", "NoseHead": "9.3",
    "Lcheek_Up": "5.1", "Rcheek_Up": "5.2",
    "Mouth_Up": "8.1", "Mouth_Down": "8.2", "Mouth_Lend": "8.3", "Mouth_Rend": "8.4",
    "Mouth_UpL1": "8.5", "Mouth_UpR1": "8.6", "Mouth_DownL": "8.7", "Mouth_DownR": "8.8",
    "Chin": "2.1", "Chin_L1": "2.11", "Chin_R1": "2.12",
}

#: The AnimFace markers closest to rigid (there is no head jig in those takes): the two outer
#: forehead markers and the nose bridge. They still move 0.25-1.4 mm RMS with the brows.
ANIMFACE_RIGID: tuple[str, ...] = ("ForeHead_L", "ForeHead_R", "NoseTop")

#: The AnimFace nose-tip marker (maps to :data:`NOSE_TIP`).
ANIMFACE_NOSE: str = "NoseHead"

#: MPEG-4 feature point -> vertex id on the ICT-FaceKit generic neutral (original ICT ids, all in
#: the face region [0, 9409)). Derived offline from ``ict_facekit_face.npz`` (the derivation is
#: ``derive_ict_tables`` in tests/test_mpeg4.py, which re-runs it and checks these numbers):
#:
#: * from ``landmarks68`` (Multi-PIE 68, 0-based) directly: 2.1 = lm 8; 2.12/2.11 = lm 7/9;
#:   brows 4.6, 4.4, 4.2 = lm 17, 19, 21 and 4.1, 4.3, 4.5 = lm 22, 24, 26; nose 9.2, 9.15, 9.1 =
#:   lm 31, 33, 35, 9.3 = lm 30; eyes 3.12, 3.8 = lm 36, 39 and 3.11, 3.7 = lm 42, 45; outer lip
#:   8.4, 8.9, 8.1, 8.10, 8.3, 8.2 = lm 48, 50, 51, 52, 54, 57; inner lip 2.5, 2.7, 2.2, 2.6, 2.4,
#:   2.8, 2.3, 2.9 = lm 60-67;
#: * 8.5-8.8: the face vertex nearest the half-arc-length point of the landmark lip contour
#:   between the corner and the middle (lm 54-53-52-51, 48-49-50-51, 54-55-56-57, 48-59-58-57);
#: * 2.13/2.14: the jaw-contour landmark (lm 8..16 / 0..8) farthest from the chord between the
#:   contour's ends (where the jaw line turns): lm 12 / lm 4;
#: * 2.10: the frontmost (largest z) midline vertex in the lower 60% between 2.1 and 8.2;
#: * 5.3/5.4: the frontmost vertex within 0.35 cm (in x, y) of the point 1 cm lateral of the outer
#:   eye corner, halfway in height between the eye corner and the nose tip;
#: * 5.1/5.2: the frontmost vertex within 0.35 cm of (0.8 x of the outer eye corner, height of
#:   the nostril landmark);
#: * 11.1-11.3: the hair line one brow-to-nose-bottom height above the brows (facial thirds),
#:   capped 0.3 cm below the top of the face region; 11.2/11.3 at half the outer-brow x, 0.5 cm
#:   lower; frontmost vertex within 0.35 cm.
ICT_FEATURE_VERTICES: dict[str, int] = {
    "2.1": 966, "2.2": 5533, "2.3": 5517, "2.4": 6207, "2.5": 5702, "2.6": 6216, "2.7": 5711,
    "2.8": 6470, "2.9": 5966, "2.10": 968, "2.11": 3661, "2.12": 1447, "2.13": 3924,
    "2.14": 1719,
    "3.7": 3721, "3.8": 1528, "3.11": 3742, "3.12": 1507,
    "4.1": 3615, "4.2": 1401, "4.3": 4114, "4.4": 1914, "4.5": 2509, "4.6": 268,
    "5.1": 2261, "5.2": 20, "5.3": 2258, "5.4": 17,
    "8.1": 0, "8.2": 5518, "8.3": 6213, "8.4": 5708, "8.5": 6225, "8.6": 5720, "8.7": 6375,
    "8.8": 5870, "8.9": 2081, "8.10": 4275,
    "9.1": 3360, "9.2": 1140, "9.3": 4857, "9.15": 1147,
    "11.1": 8742, "11.2": 8428, "11.3": 8698,
}

#: Head-jig marker -> ICT vertex id, on ICT's rigid skull (``rigid_vertices`` in the npz; all in
#: the head region [9409, 11248)). ICT's rigid set is the skull cap, which does not reach the
#: temples, so: ``jig_top`` = the midline rigid vertex with the largest y + z (front edge of the
#: skull cap, 14.5 cm up); ``jig_left``/``jig_right`` = the rigid vertex with the largest
#: +-x + z among those between the brow top and 3 cm above it (the sides of the skull above and
#: behind the temples, x = +-5.9 cm). Same derivation script as :data:`ICT_FEATURE_VERTICES`.
ICT_HEAD_VERTICES: dict[str, int] = {"jig_top": 10558, "jig_left": 9804, "jig_right": 9596}


def animface_to_mpeg4(take: MarkerTake, *, keep: Sequence[str] = ()) -> MarkerTake:
    """Rename the AnimFace markers that have an MPEG-4 match; drop the others.

    Parameters
    ----------
    take : MarkerTake
        An AnimFace take (marker names as in the AnimFace files), positions (T, M, 3).
    keep : sequence of str, optional
        AnimFace markers to keep under their own names although they have no MPEG-4 match,
        e.g. :data:`ANIMFACE_RIGID` for head stabilization. Kept markers come last.

    Returns
    -------
    take : MarkerTake
        Positions (T, M', 3), same dtype and rate; the mapped markers in the input's order,
        named by :data:`ANIMFACE_TO_MPEG4`, then ``keep``.

    Examples
    --------
    >>> import numpy as np, facemocap_jax as fm
    >>> t = fm.MarkerTake(np.zeros((2, 2, 3)), ("NoseHead", "ForeHead_M"), 60.0)
    >>> fm.mpeg4.animface_to_mpeg4(t).names
    ('9.3',)
    """
    if not isinstance(take, MarkerTake):
        raise ValueError(f"take must be a MarkerTake, got {type(take).__name__}")
    if isinstance(keep, str):
        raise ValueError(f"keep must be a sequence of marker names, got the string {keep!r}")
    keep = tuple(keep)
    for k in keep:
        if k not in take.names:
            raise ValueError(f"keep must name markers of the take; {k!r} is not in "
                             f"{list(take.names)}")
        if k in ANIMFACE_TO_MPEG4:
            raise ValueError(f"keep must name unmapped markers; {k!r} is renamed to "
                             f"{ANIMFACE_TO_MPEG4[k]!r} anyway")
    src = [n for n in take.names if n in ANIMFACE_TO_MPEG4]
    if not src and not keep:
        raise ValueError(f"take has no AnimFace marker with an MPEG-4 match; its names are "
                         f"{list(take.names)}, expected some of {sorted(ANIMFACE_TO_MPEG4)}")
    idx = np.asarray(take.index(src + list(keep)), dtype=np.int32)
    names = tuple(ANIMFACE_TO_MPEG4[n] for n in src) + keep
    return MarkerTake(take.positions[:, idx], names, take.rate)


@jax.jit
def _gather(vertices, idx):
    return jnp.take(vertices, idx, axis=-2)


def marker_positions(vertices, names: Sequence[str], table: Mapping[str, int] | None = None):
    """Positions of named feature points on a mesh (or a batch of meshes).

    Parameters
    ----------
    vertices : (..., V, 3) float
        Vertex positions; any leading batch axes (frames, shapes).
    names : sequence of str, length M
        Feature point names, keys of ``table``.
    table : mapping str -> int, optional
        Name -> vertex id. Defaults to :data:`ICT_FEATURE_VERTICES` merged with
        :data:`ICT_HEAD_VERTICES`; pass ``SyntheticFace.feature_vertices`` for the synthetic face.

    Returns
    -------
    markers : (..., M, 3) float
        Same dtype as ``vertices``.

    Examples
    --------
    >>> import facemocap_jax as fm
    >>> face = fm.datasets.synthetic_face()
    >>> fm.mpeg4.marker_positions(face.neutral.vertices, ["9.3", "2.1"],
    ...                           face.feature_vertices).shape
    (2, 3)
    """
    if table is None:
        table = ICT_FEATURE_VERTICES | ICT_HEAD_VERTICES
    if not isinstance(table, Mapping):
        raise ValueError(f"table must be a mapping from names to vertex ids, got "
                         f"{type(table).__name__}")
    if isinstance(names, str):
        raise ValueError(f"names must be a sequence of names, got the string {names!r}")
    names = tuple(names)
    if not names:
        raise ValueError("names must hold at least one name, got an empty sequence")
    missing = [n for n in names if n not in table]
    if missing:
        raise ValueError(f"names must be keys of table; {missing} are not (table has "
                         f"{sorted(table, key=str)})")
    if not hasattr(vertices, "ndim") or np.ndim(vertices) < 2:
        vertices = np.asarray(vertices) if not hasattr(vertices, "ndim") else vertices
    if np.ndim(vertices) < 2 or np.shape(vertices)[-1] != 3:
        raise ValueError(f"vertices must have shape (..., V, 3), got {tuple(np.shape(vertices))}")
    v = float_array(vertices, "vertices")
    idx = np.asarray([int(table[n]) for n in names], dtype=np.int64)
    n_v = v.shape[-2]
    if idx.min() < 0 or idx.max() >= n_v:
        raise ValueError(f"table must hold vertex ids in [0, {n_v}) for these names, got ids in "
                         f"[{idx.min()}, {idx.max()}] (is it the table of another mesh?)")
    return _gather(v, jnp.asarray(idx, dtype=jnp.int32))


def rename_take(take: MarkerTake, rename: str, *, rigid: Sequence[str] = (),
                nose: str | None = None) -> MarkerTake:
    """``rename="animface"``: AnimFace names to MPEG-4 (:func:`animface_to_mpeg4`), keeping
    the ``rigid`` (and ``nose``) markers that have no MPEG-4 name under their own names (the
    head motion is read from them); ``"none"``: the take as it is. The one renaming of the
    command line and of :func:`~facemocap_jax.reconstruct_many`."""
    if rename == "none":
        return take
    if rename != "animface":
        raise ValueError(f"rename must be 'none' or 'animface', got {rename!r}")
    want = list(rigid) + ([nose] if nose else [])
    keep = [n for n in dict.fromkeys(want) if n in take.names and n not in ANIMFACE_TO_MPEG4]
    return animface_to_mpeg4(take, keep=keep)
