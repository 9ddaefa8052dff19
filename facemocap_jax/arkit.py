"""ARKit face curves: the 52 names in their three spellings, the orders of Live Link Face, and the
linear map between a databank's shape weights and ARKit curves.

Apple's ARKit face tracking gives 52 blendshape coefficients in ``[0, 1]``
(``ARFaceAnchor.BlendShapeLocation``). Three spellings are in use:

=====================  ===================  ====================================
:data:`NAMES`          :data:`API_NAMES`    :data:`LIVELINK_NAMES`
=====================  ===================  ====================================
``mouthSmile_L``       ``mouthSmileLeft``   ``MouthSmileLeft``
``browInnerUp``        ``browInnerUp``      ``BrowInnerUp``
=====================  ===================  ====================================

:data:`NAMES` (Face Cap's and ICT-FaceKit's underscore spelling) is the library's; all three
tuples are in Apple's order, which is also the order of Live Link Face's UDP packets
(:data:`LIVELINK_UDP_ORDER`). The app's CSV files swap two pairs (``JawRight`` before
``JawLeft``, ``MouthRight`` before ``MouthLeft``: :data:`LIVELINK_CSV_ORDER`) and add nine pose
columns (:data:`LIVELINK_POSE`, radians).

A databank maps onto the curves by name (:func:`arkit_map`): a bank shape named like an ARKit
curve (any spelling) is that curve; ICT-FaceKit splits ``browInnerUp`` and ``cheekPuff`` into
``_L``/``_R`` shapes and has no ``tongueOut``. :func:`to_arkit` turns an animation's shape
weights into curves; :func:`facemocap_jax.animation_from_curves` goes the other way.

Head pose (Live Link's ``HeadYaw``, ``HeadPitch``, ``HeadRoll``): :func:`head_matrix` and
:func:`head_angles` convert between the three angles and a rotation matrix in the databank's
axes (ICT: x = the performer's left, y = up, z = out of the face)::

    R = Ry(yaw) @ Rx(pitch) @ Rz(roll)

each a right-handed rotation about that axis: positive yaw turns the nose towards the
performer's left (+x), positive pitch tips the nose down (towards -y), positive roll lifts the
performer's left side (the head tilts towards the right shoulder). This module imports only
numpy and the standard library (and the package's argument checks), so that
``Animation.to_arkit`` can use it without an import cycle.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import NamedTuple

import numpy as np

from ._validate import check_positive

__all__ = ["NAMES", "API_NAMES", "LIVELINK_NAMES", "LIVELINK_CSV_ORDER", "LIVELINK_UDP_ORDER",
           "LIVELINK_POSE", "LIVELINK_CSV_COLUMNS", "ICT_SPLIT", "MIN_CURVES", "Curves",
           "ArkitMap", "arkit_name", "livelink_name", "arkit_map", "find_arkit_map",
           "to_arkit", "head_matrix", "head_angles", "check_curves", "curve_columns"]

#: The 52 ARKit curves in Apple's ``ARFaceAnchor.BlendShapeLocation`` order (= Live Link Face's
#: UDP order), in ARKit's underscore spelling (Face Cap, ICT-FaceKit).
NAMES: tuple[str, ...] = (
    "eyeBlink_L", "eyeLookDown_L", "eyeLookIn_L", "eyeLookOut_L", "eyeLookUp_L", "eyeSquint_L",
    "eyeWide_L", "eyeBlink_R", "eyeLookDown_R", "eyeLookIn_R", "eyeLookOut_R", "eyeLookUp_R",
    "eyeSquint_R", "eyeWide_R", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose",
    "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmile_L", "mouthSmile_R",
    "mouthFrown_L", "mouthFrown_R", "mouthDimple_L", "mouthDimple_R", "mouthStretch_L",
    "mouthStretch_R", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPress_L", "mouthPress_R", "mouthLowerDown_L", "mouthLowerDown_R", "mouthUpperUp_L",
    "mouthUpperUp_R", "browDown_L", "browDown_R", "browInnerUp", "browOuterUp_L",
    "browOuterUp_R", "cheekPuff", "cheekSquint_L", "cheekSquint_R", "noseSneer_L",
    "noseSneer_R", "tongueOut")


def _api(name: str) -> str:
    if name.endswith("_L"):
        return name[:-2] + "Left"
    if name.endswith("_R"):
        return name[:-2] + "Right"
    return name


#: :data:`NAMES` in Apple's API spelling (``mouthSmileLeft``), same order.
API_NAMES: tuple[str, ...] = tuple(_api(n) for n in NAMES)
#: :data:`NAMES` in Live Link Face's spelling (``MouthSmileLeft``), same order.
LIVELINK_NAMES: tuple[str, ...] = tuple(n[0].upper() + n[1:] for n in API_NAMES)
#: The 52 curves in the order of Live Link Face's UDP packets (Apple's order).
LIVELINK_UDP_ORDER: tuple[str, ...] = LIVELINK_NAMES


def _csv_order(names: tuple[str, ...]) -> tuple[str, ...]:
    out = list(names)
    for a, b in (("JawLeft", "JawRight"), ("MouthLeft", "MouthRight")):
        i, j = out.index(a), out.index(b)
        out[i], out[j] = out[j], out[i]
    return tuple(out)


#: The 52 curves in the column order of Live Link Face's CSV files (``JawRight`` before
#: ``JawLeft``, ``MouthRight`` before ``MouthLeft``; otherwise the UDP order).
LIVELINK_CSV_ORDER: tuple[str, ...] = _csv_order(LIVELINK_NAMES)
#: The nine pose columns that follow the curves in Live Link Face's CSV and UDP data (radians).
LIVELINK_POSE: tuple[str, ...] = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw",
                                  "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw", "RightEyePitch",
                                  "RightEyeRoll")
#: The 61 value columns of a Live Link Face CSV file, in order (after ``Timecode`` and
#: ``BlendShapeCount``).
LIVELINK_CSV_COLUMNS: tuple[str, ...] = LIVELINK_CSV_ORDER + LIVELINK_POSE

#: ARKit curves that ICT-FaceKit splits into a left and a right shape.
ICT_SPLIT: dict[str, tuple[str, str]] = {"browInnerUp": ("browInnerUp_L", "browInnerUp_R"),
                                         "cheekPuff": ("cheekPuff_L", "cheekPuff_R")}
#: :func:`arkit_map` needs at least this many of the 52 curves to find bank shapes by name
#: (one suffices when ``mapping`` is given).
MIN_CURVES = 26

_CORRECTIVE = "corrective:"  # = facemocap_jax.CORRECTIVE (types.py is not imported here)

_SPELLINGS: dict[str, str] = {}
for _names in (NAMES, API_NAMES, LIVELINK_NAMES):
    for _n, _a in zip(_names, NAMES):
        _SPELLINGS[_n] = _a
_INDEX = {n: i for i, n in enumerate(NAMES)}
_TO_LIVELINK = dict(zip(NAMES, LIVELINK_NAMES))


def arkit_name(name: str) -> str:
    """An ARKit curve name in :data:`NAMES` spelling.

    Parameters
    ----------
    name : str
        A curve in any of the three spellings (``"mouthSmile_L"``, ``"mouthSmileLeft"``,
        ``"MouthSmileLeft"``).

    Returns
    -------
    str
        The :data:`NAMES` spelling (``"mouthSmile_L"``).

    Raises
    ------
    ValueError
        ``name`` is not an ARKit curve in one of the three spellings.
    """
    if not isinstance(name, str) or name not in _SPELLINGS:
        raise ValueError(f"name must be one of the 52 ARKit curves (e.g. 'mouthSmile_L', "
                         f"'mouthSmileLeft' or 'MouthSmileLeft'), got {name!r}")
    return _SPELLINGS[name]


def livelink_name(name: str) -> str:
    """An ARKit curve name in Live Link Face's spelling.

    Parameters
    ----------
    name : str
        A curve in any of the three spellings.

    Returns
    -------
    str
        The :data:`LIVELINK_NAMES` spelling (``"MouthSmileLeft"``).

    Raises
    ------
    ValueError
        ``name`` is not an ARKit curve.
    """
    return _TO_LIVELINK[arkit_name(name)]


class Curves(NamedTuple):
    """Named curves per frame: ARKit blendshape curves and, from Live Link Face, head and eye
    angles.

    Attributes
    ----------
    names : tuple of str
        The column names, as given (or as in the file).
    values : (T, N) float32
        One row per frame.
    rate : float
        Frames per second.
    timecodes : tuple of str, length T, or None
        Live Link Face timecodes (``"HH:MM:SS:FF.fff"``) as read, or None.
    """

    names: tuple[str, ...]
    values: np.ndarray
    rate: float
    timecodes: tuple[str, ...] | None = None


def unique_keys(names, key, duplicate) -> dict:
    """``{key(name): column}`` in column order for the ``names`` whose ``key`` is not None;
    a key met twice raises ``duplicate(key, first column, second column)``."""
    out: dict = {}
    for j, n in enumerate(names):
        c = key(n)
        if c is None:
            continue
        if c in out:
            raise duplicate(c, out[c], j)
        out[c] = j
    return out


def curve_columns(names, what: str = "curves.names") -> dict[int, int]:
    """``{index in NAMES: column}`` for the columns of ``names`` that are ARKit curves in any
    spelling (other names are skipped); two columns naming one curve are a ``ValueError``."""
    return unique_keys(
        names, lambda n: _INDEX.get(_SPELLINGS.get(n)) if isinstance(n, str) else None,
        lambda c, a, b: ValueError(f"{what} holds the curve {NAMES[c]!r} twice: "
                                   f"{names[a]!r} and {names[b]!r}"))


def check_curves(curves, name: str = "curves") -> tuple[tuple[str, ...], np.ndarray, float]:
    """``(names, values, rate)`` of a :class:`Curves`, checked: values (T, N) real and finite
    with T >= 1 and one column per name, names unique, rate > 0.

    Raises
    ------
    ValueError
        Naming ``name`` and what is wrong.
    """
    if not isinstance(curves, Curves):
        raise ValueError(f"{name} must be a facemocap_jax.Curves (e.g. fm.load_livelink(path)), "
                         f"got {type(curves).__name__}")
    names = tuple(curves.names)
    v = np.asarray(curves.values)
    if v.ndim != 2 or v.shape[1] != len(names) or v.shape[0] == 0:
        raise ValueError(f"{name}.values must have shape (T, {len(names)}) with T >= 1 (one "
                         f"column per name), got {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise ValueError(f"{name}.values must be a real float array, got dtype {v.dtype}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name}.values must be finite; found {int((~np.isfinite(v)).sum())} "
                         "NaN or inf values")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{name}.names must be unique, got duplicates {dup}")
    return names, v, check_positive(curves.rate, f"{name}.rate")


class ArkitMap(NamedTuple):
    """A linear map between a databank's K shape weights and the 52 ARKit curves.

    Attributes
    ----------
    shape_names : tuple of str, length K
        The bank's shape names, in basis order.
    to_arkit : (52, K) float64
        ``curves = weights @ to_arkit.T``. A curve split over several shapes (ICT's
        ``browInnerUp_L``/``_R``) is their mean; a curve with no shape is 0.
    from_arkit : (K, 52) float64
        ``weights = curves @ from_arkit.T``: every shape listed for a curve is driven with the
        curve's value (both halves of a split curve); a shape with no curve stays 0.
    """

    shape_names: tuple[str, ...]
    to_arkit: np.ndarray
    from_arkit: np.ndarray

    @property
    def curve_shapes(self) -> dict[str, tuple[str, ...]]:
        """``{curve (NAMES spelling): the bank shapes it drives}`` for the mapped curves."""
        out = {}
        for c, name in enumerate(NAMES):
            ks = np.flatnonzero(self.from_arkit[:, c])
            if ks.size:
                out[name] = tuple(self.shape_names[k] for k in ks)
        return out


def _shape_names(shape_names) -> tuple[str, ...]:
    if isinstance(shape_names, str) or not isinstance(shape_names, Iterable):
        raise ValueError(f"shape_names must be a sequence of str, got "
                         f"{type(shape_names).__name__}")
    names = tuple(shape_names)
    bad = [n for n in names if not isinstance(n, str)]
    if bad:
        raise ValueError(f"shape_names must hold str, got {bad[:3]!r}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"shape_names must be unique, got duplicates {dup}")
    return names


def _check_mapping(mapping, names: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    if not isinstance(mapping, Mapping):
        raise ValueError(f"mapping must be a dict {{ARKit curve: [bank shape names]}}, got "
                         f"{type(mapping).__name__}")
    out: dict[str, tuple[str, ...]] = {}
    for key, shapes in mapping.items():
        try:
            curve = arkit_name(key)
        except ValueError:
            raise ValueError(f"mapping keys must be ARKit curve names (any spelling), got "
                             f"{key!r}") from None
        if curve in out:
            raise ValueError(f"mapping names the curve {curve!r} twice (as {key!r})")
        if isinstance(shapes, str):
            shapes = [shapes]
        if not isinstance(shapes, Iterable):
            raise ValueError(f"mapping[{key!r}] must be a list of bank shape names, got "
                             f"{type(shapes).__name__}")
        shapes = tuple(shapes)
        unknown = [s for s in shapes if s not in names]
        if unknown:
            raise ValueError(f"mapping[{key!r}] names shapes the bank does not have: {unknown} "
                             f"(the bank's shapes: {list(names)})")
        out[curve] = shapes
    return out


def _auto_shapes(names: tuple[str, ...]) -> dict[str, list[str]]:
    """The bank shapes found by name for each curve: a shape spelled like the curve, else the
    ICT halves of a split curve (``browInnerUp_L`` / ``browInnerUpLeft``...)."""
    found: dict[str, list[str]] = {}
    for n in names:
        if not n.startswith(_CORRECTIVE) and n in _SPELLINGS:
            found.setdefault(_SPELLINGS[n], []).append(n)
    for curve, halves in ICT_SPLIT.items():
        if curve in found:
            continue
        got = []
        for half in halves:
            spellings = {half, _api(half), _api(half)[0].upper() + _api(half)[1:]}
            got += [n for n in names if n in spellings]
        if got:
            found[curve] = got
    return found


def _build(shape_names, mapping) -> tuple[ArkitMap | None, str]:
    """The map, or None and the reason."""
    names = _shape_names(shape_names)
    given = {} if mapping is None else _check_mapping(mapping, names)
    chosen = _auto_shapes(names)
    for curve, shapes in given.items():
        chosen[curve] = list(shapes)
    owner: dict[str, str] = {}
    for curve in NAMES:
        for s in chosen.get(curve, ()):
            if s.startswith(_CORRECTIVE):
                return None, (f"the curve {curve!r} is mapped to the corrective element {s!r}; "
                              "map curves to databank shapes")
            if s in owner:
                return None, (f"the bank shape {s!r} is mapped from two curves, {owner[s]!r} "
                              f"and {curve!r}; give each shape one curve (mapping=)")
            owner[s] = curve
    mapped = [c for c in NAMES if chosen.get(c)]
    need = 1 if mapping is not None else MIN_CURVES
    if len(mapped) < need:
        shapes = [n for n in names if not n.startswith(_CORRECTIVE)]
        unmapped_shapes = [n for n in shapes if n not in owner]
        unmapped = [c for c in NAMES if not chosen.get(c)]
        which = ("none of the 52 ARKit curves map to bank shapes by name" if not mapped else
                 f"only {len(mapped)} of the 52 ARKit curves map to bank shapes by name (at "
                 f"least {need} must); unmapped curves {_cut_list(unmapped)}")
        return None, (f"{which}; bank shapes with no curve {_cut_list(unmapped_shapes)}; name "
                      "the shapes like ARKit "
                      "('mouthSmile_L', 'mouthSmileLeft' or 'MouthSmileLeft') or pass "
                      "mapping={curve: [shape names]}")
    k = len(names)
    index = {n: i for i, n in enumerate(names)}
    to = np.zeros((len(NAMES), k))
    fro = np.zeros((k, len(NAMES)))
    for curve in mapped:
        c = _INDEX[curve]
        ks = [index[s] for s in chosen[curve]]
        to[c, ks] = 1.0 / len(ks)
        fro[ks, c] = 1.0
    return ArkitMap(names, to, fro), ""


def _cut_list(items: list, limit: int = 20) -> str:
    if len(items) <= limit:
        return str(items)
    return f"{items[:limit]} and {len(items) - limit} more"


def arkit_map(shape_names, mapping: Mapping | None = None) -> ArkitMap:
    """The linear map between a bank's shapes and the 52 ARKit curves.

    Curves are found by name: a shape named like a curve in any of the three spellings
    (:data:`NAMES`, :data:`API_NAMES`, :data:`LIVELINK_NAMES`) is that curve. A curve that
    ICT-FaceKit splits (:data:`ICT_SPLIT`: ``browInnerUp`` -> ``browInnerUp_L`` and
    ``browInnerUp_R``, ``cheekPuff`` -> ``cheekPuff_L`` and ``cheekPuff_R``) maps to both halves
    when the bank has no shape of the curve's own name. So the ICT shapes53 bank
    (:func:`facemocap_jax.databank_from_ict`, ``bank="shapes53"``) maps 51 curves: all but
    ``tongueOut``, which has no ICT shape. Names starting with ``corrective:`` (a solver's
    corrective layer) are ignored: they get zero columns.

    Parameters
    ----------
    shape_names : sequence of str, length K
        The bank's shape names in basis order (``Databank.example_names``,
        ``Animation.basis_names``).
    mapping : dict, optional
        ``{ARKit curve (any spelling): [bank shape names]}``; each entry replaces the
        automatic match for that curve (``[]`` leaves the curve unmapped). Every shape must be
        in ``shape_names``.

    Returns
    -------
    ArkitMap
        ``to_arkit`` (52, K): a curve is the **mean** of its shapes' weights;
        ``from_arkit`` (K, 52): every shape of a curve gets the curve's value.

    Raises
    ------
    ValueError
        Fewer than :data:`MIN_CURVES` (26) curves map (at least one with ``mapping``): the
        message names the unmapped curves and the bank shapes with no curve. Also a shape
        mapped from two curves, a mapping naming unknown curves or shapes.
    """
    out, why = _build(shape_names, mapping)
    if out is None:
        raise ValueError(why)
    return out


def find_arkit_map(shape_names, mapping: Mapping | None = None) -> ArkitMap | None:
    """:func:`arkit_map`, or None where it would raise because the names do not map.

    Parameters
    ----------
    shape_names : sequence of str
        The bank's shape names.
    mapping : dict, optional
        As in :func:`arkit_map`.

    Returns
    -------
    ArkitMap or None
    """
    try:
        out, _ = _build(shape_names, mapping)
    except ValueError:
        return None
    return out


def to_arkit(anim, *, mapping: Mapping | None = None) -> Curves:
    """The 52 ARKit curves of an animation's shape weights.

    Parameters
    ----------
    anim : Animation
        Its ``basis_names`` must map (:func:`arkit_map`); the corrective layer
        (``corrective:...``) is ignored. Anything with ``basis_names``, ``coefficients`` (T, J),
        ``rate`` and ``valid`` (T,) works.
    mapping : dict, optional
        As in :func:`arkit_map`.

    Returns
    -------
    Curves
        ``names`` = :data:`NAMES`, ``values`` (T, 52) float32 clipped to ``[0, 1]`` (a split
        curve is the mean of its shapes; ``tongueOut`` on ICT is 0), ``rate`` = the
        animation's; invalid frames hold 0; ``timecodes`` None.
    """
    for attr in ("basis_names", "coefficients", "rate", "valid"):
        if not hasattr(anim, attr):
            raise ValueError(f"anim must be a facemocap_jax.Animation (with {attr}), got "
                             f"{type(anim).__name__}")
    m = arkit_map(anim.basis_names, mapping)
    w = np.asarray(anim.coefficients, np.float64)
    if w.ndim != 2 or w.shape[1] != len(m.shape_names):
        raise ValueError(f"anim.coefficients must have shape (T, {len(m.shape_names)}), got "
                         f"{w.shape}")
    curves = np.clip(w @ m.to_arkit.T, 0.0, 1.0)
    valid = np.asarray(anim.valid, bool).reshape(-1)
    curves[~valid] = 0.0
    return Curves(NAMES, curves.astype(np.float32), check_positive(anim.rate, "anim.rate"))


# ----------------------------------------------------------------------------------------------
# head pose


def head_matrix(angles) -> np.ndarray:
    """Rotation matrices from head angles: ``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)``.

    Axes are the databank's (ICT: x = the performer's left, y = up, z = out of the face); each
    factor is a right-handed rotation about its axis: positive yaw turns the nose towards +x
    (the performer's left), positive pitch tips it down (towards -y), positive roll lifts the
    performer's left side. This is ``scipy.spatial.transform.Rotation.from_euler("YXZ",
    angles)`` (intrinsic) as a matrix.

    Parameters
    ----------
    angles : (..., 3) float
        ``[yaw, pitch, roll]`` in radians (Live Link's ``HeadYaw, HeadPitch, HeadRoll``).

    Returns
    -------
    (..., 3, 3) float64
    """
    a = np.asarray(angles, np.float64)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(f"angles must have shape (..., 3) (yaw, pitch, roll), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("angles must be finite")
    (cy, cp, cr), (sy, sp, sr) = np.moveaxis(np.cos(a), -1, 0), np.moveaxis(np.sin(a), -1, 0)
    rows = [[cy * cr + sy * sp * sr, -cy * sr + sy * sp * cr, sy * cp],
            [cp * sr, cp * cr, -sp],
            [-sy * cr + cy * sp * sr, sy * sr + cy * sp * cr, cy * cp]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def head_angles(rotation) -> np.ndarray:
    """Head angles of rotation matrices: the inverse of :func:`head_matrix`.

    Parameters
    ----------
    rotation : (..., 3, 3) float
        Rotations (e.g. ``Animation.head_rotation``).

    Returns
    -------
    (..., 3) float64
        ``[yaw, pitch, roll]`` in radians; yaw and roll in ``[-pi, pi]``, pitch in
        ``[-pi/2, pi/2]``. At pitch = +-pi/2 (gimbal lock) roll is 0 and yaw carries the rest.
    """
    r = np.asarray(rotation, np.float64)
    if r.ndim < 2 or r.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must have shape (..., 3, 3), got {r.shape}")
    if not np.isfinite(r).all():
        raise ValueError("rotation must be finite")
    pitch = np.arcsin(np.clip(-r[..., 1, 2], -1.0, 1.0))
    lock = np.hypot(r[..., 1, 0], r[..., 1, 1]) < 1e-9
    yaw = np.where(lock, np.arctan2(-r[..., 2, 0], r[..., 0, 0]),
                   np.arctan2(r[..., 0, 2], r[..., 2, 2]))
    roll = np.where(lock, 0.0, np.arctan2(r[..., 1, 0], r[..., 1, 1]))
    return np.stack([yaw, pitch, roll], -1)
