"""Vicon subject prefixes: ``Anna:ForeHead_L`` labels matched to ``ForeHead_L`` marker names.

Vicon Nexus labels every marker of a subject ``Subject:Marker``. :func:`strip_subject` takes the
prefix off (and, with ``subject=``, keeps one subject of a take that holds several);
:func:`resolve_subject` is what the pipeline's name matching does with any take
(:func:`~facemocap_jax.calibrate`, :func:`~facemocap_jax.reconstruct`,
:func:`~facemocap_jax.normalize_markers`, :func:`~facemocap_jax.evaluate`): a take whose labels
carry one subject's prefix is matched without it (a ``UserWarning`` names the prefix); a take
with several subjects is never merged: an error lists them. ``fm.load_markers(path,
subject="Anna")`` and ``facemocap ... --subject Anna`` choose explicitly.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable

import jax
import numpy as np

from ._names import SUBJECT_SEPARATOR, label_subjects, split_label, subjects_text
from ._validate import check_instance, is_concrete
from .types import MarkerTake

__all__ = ["strip_subject", "resolve_subject", "take_subjects"]


def take_subjects(take: MarkerTake) -> dict[str, int]:
    """The subjects of a take's labels (Vicon's ``Subject:Marker``).

    Parameters
    ----------
    take : MarkerTake

    Returns
    -------
    dict of str to int
        Subject -> how many markers carry its prefix, in label order (empty: no prefix).
    """
    check_instance(take, "take", MarkerTake)
    return label_subjects(take.names)


def _several(subs: dict[str, int], name: str) -> str:
    first = next(iter(subs))
    return (f"{name} holds the markers of {len(subs)} subjects ({subjects_text(subs)}); they "
            f"are not merged: pick one with subject={first!r} (fm.strip_subject(take, "
            f"{first!r}), fm.load_markers(path, subject={first!r}), --subject {first})")


def strip_subject(take: MarkerTake, subject: str | None = None, *,
                  name: str = "take") -> MarkerTake:
    """The take with the Vicon subject prefix taken off its labels.

    Parameters
    ----------
    take : MarkerTake
    subject : str, optional
        The subject to keep (``"Anna"`` for ``Anna:ForeHead_L``): its markers, named without
        the prefix; the other subjects' markers are dropped. Default: the take's only subject
        (a take whose labels carry no prefix is returned as it is).
    name : str
        What to call the take in messages (e.g. its file).

    Returns
    -------
    MarkerTake
        The same positions (only the kept columns), labels without the prefix, same rate.
        Labels with no prefix (a system's unlabelled trajectories) are kept as they are.

    Raises
    ------
    ValueError
        ``subject`` is None and the labels carry several subjects (the message names them);
        ``subject`` is not among the labels' subjects; a stripped label equals another label.
    """
    check_instance(take, "take", MarkerTake)
    subs = label_subjects(take.names)
    if subject is None:
        if not subs:
            return take
        if len(subs) > 1:
            raise ValueError(_several(subs, name))
        (subject,) = subs
    elif not isinstance(subject, str) or not subject or SUBJECT_SEPARATOR in subject:
        raise ValueError(f"subject must be a subject name without {SUBJECT_SEPARATOR!r} "
                         f"(e.g. 'Anna' for 'Anna:ForeHead_L'), got {subject!r}")
    elif subject not in subs:
        have = f"the subjects {subjects_text(subs)}" if subs else "no subject prefix"
        raise ValueError(f"subject {subject!r} is not in {name}: its labels carry {have}")
    keep, names = [], []
    for j, lab in enumerate(take.names):
        s, base = split_label(lab)
        if s is None or s == subject:
            keep.append(j)
            names.append(base)
    seen: dict[str, int] = {}
    for n in names:
        seen[n] = seen.get(n, 0) + 1
    dup = [n for n, k in seen.items() if k > 1]
    if dup:
        raise ValueError(f"{name}: taking the prefix {subject + SUBJECT_SEPARATOR!r} off the "
                         f"labels makes them collide with labels that have none: {dup[:5]}")
    if len(keep) == take.n_markers:
        return MarkerTake(take.positions, tuple(names), take.rate)
    idx = np.asarray(keep, np.int64)
    pos = take.positions
    pos = jax.device_put(np.asarray(pos)[:, idx]) if is_concrete(pos) else pos[:, idx]
    return MarkerTake(pos, tuple(names), take.rate)


def resolve_subject(take: MarkerTake, wanted: Iterable[str], *,
                    name: str = "take") -> MarkerTake:
    """The take whose labels match the marker names ``wanted`` (what the caller looks up).

    Parameters
    ----------
    take : MarkerTake
    wanted : iterable of str
        The marker names to be found (rigid markers, the marker map's or databank's names).
    name : str
        What to call the take in messages.

    Returns
    -------
    MarkerTake
        Returned as it is when its labels carry no subject prefix, or when they already match at
        least as many of ``wanted`` as they would without the prefix (names that hold a ``:``
        of their own keep working). Otherwise the labels carry one subject's prefix: it is
        taken off (:func:`strip_subject`) with a ``UserWarning`` naming it (``subject=``
        says so explicitly and silences it).

    Raises
    ------
    ValueError
        The labels would match only without a prefix and carry several subjects (the message
        lists them and says how to pick one).
    """
    subs = label_subjects(take.names)
    if not subs:
        return take
    wanted = set(wanted)
    raw = len(wanted.intersection(take.names))
    if len(wanted.intersection(split_label(n)[1] for n in take.names)) <= raw:
        return take
    if len(subs) > 1:
        raise ValueError(_several(subs, name))
    (s,) = subs
    warnings.warn(f"{name}: its labels carry the Vicon subject prefix {s + SUBJECT_SEPARATOR!r} "
                  f"({subs[s]} of {take.n_markers}); the markers are matched without it "
                  f"(subject={s!r} / --subject {s} says so and silences this)", UserWarning,
                  stacklevel=3)
    return strip_subject(take, s, name=name)
