"""Marker labels (private, a leaf): Vicon-style subject prefixes and short "did you mean" hints.

Vicon Nexus writes a labelled marker as ``Subject:Marker`` (``Anna:ForeHead_L``);
:func:`split_label` reads that convention, :func:`label_subjects` counts the subjects of a take's
labels, and :func:`names_hint` turns "these names are missing" into one short line (a few of the
missing names, a few of the labels there are, the closest label of the first ones, and the
subject prefix when the labels carry one) instead of the whole list of labels.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence

#: The separator of Vicon's ``Subject:Marker`` labels.
SUBJECT_SEPARATOR = ":"


def split_label(label: str) -> tuple[str | None, str]:
    """``"Anna:ForeHead_L"`` -> ``("Anna", "ForeHead_L")``; a label without a subject prefix
    (no ``:``, or nothing on one side of it) -> ``(None, label)``."""
    head, sep, tail = label.partition(SUBJECT_SEPARATOR)
    if sep and head.strip() and tail.strip():
        return head, tail
    return None, label


def label_subjects(labels: Iterable[str]) -> dict[str, int]:
    """Subject -> number of labels that carry it, in the order first met."""
    out: dict[str, int] = {}
    for lab in labels:
        s = split_label(lab)[0]
        if s is not None:
            out[s] = out.get(s, 0) + 1
    return out


def subjects_text(subjects: dict[str, int]) -> str:
    """``"'Anna' (41 markers), 'Bob' (41 markers)"``."""
    return ", ".join(f"{s!r} ({k} marker{'s' if k != 1 else ''})" for s, k in subjects.items())


def _few(names: Sequence[str], limit: int) -> str:
    shown = ", ".join(repr(n) for n in names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def closest(name: str, labels: Sequence[str]) -> str | None:
    """The label most like ``name`` (case and subject prefix ignored), or None."""
    if name in labels:
        return name
    keys = {}
    for lab in labels:
        keys.setdefault(split_label(lab)[1].lower(), lab)
    hit = difflib.get_close_matches(name.lower(), list(keys), n=1, cutoff=0.6)
    return keys[hit[0]] if hit else None


def names_hint(missing: Sequence[str], labels: Sequence[str], *, what: str = "the take",
               limit: int = 5) -> str:
    """One short clause for an error: a few of ``missing``, a few of ``labels`` (``what``'s),
    the closest label of the first missing names, and the subject prefix the labels carry.

    >>> names_hint(["ForeHead_L"], ["Anna:ForeHead_L", "Anna:NoseTop"])
    "missing 'ForeHead_L'; the take has 2 labels: 'Anna:ForeHead_L', 'Anna:NoseTop' (closest to \
'ForeHead_L': 'Anna:ForeHead_L'); its labels carry the subject prefix 'Anna:' (pass subject='Anna')"
    """
    missing, labels = list(missing), list(labels)
    out = f"missing {_few(missing, limit)}; {what} has {len(labels)} label" \
          f"{'s' if len(labels) != 1 else ''}: {_few(labels, limit)}"
    near = [(m, c) for m in missing[:3] if (c := closest(m, labels)) is not None and c != m]
    if near:
        out += " (" + "; ".join(f"closest to {m!r}: {c!r}" for m, c in near) + ")"
    subs = label_subjects(labels)
    if len(subs) == 1:
        (s,) = subs
        out += f"; its labels carry the subject prefix {s + SUBJECT_SEPARATOR!r} (pass " \
               f"subject={s!r})"
    elif subs:
        out += f"; its labels carry the subjects {subjects_text(subs)} (pick one with " \
               f"subject=...)"
    return out
