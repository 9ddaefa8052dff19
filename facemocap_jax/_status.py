"""The per-frame status codes of every result (re-exported as ``fm.Status``)."""

from __future__ import annotations

import enum

__all__ = ["Status"]


class Status(enum.IntEnum):
    """Why a frame came out as it did: the one status code of every per-frame result.

    Modelled on optimistix's ``RESULTS``: every stage run over many frames returns a per-frame
    ``status`` (int32 array) instead of raising, so one bad frame never kills the batch, and the
    codes are named here instead of being bare integers. The ``status`` fields hold these values
    (compare with ``res.status == fm.Status.too_few_markers``; ``fm.Status(code).name`` and
    ``.message`` give the name and a short reason). Used by :class:`~facemocap_jax.NormalizedTake`,
    :class:`~facemocap_jax.GAResult`, :class:`~facemocap_jax.LSQResult`,
    :class:`~facemocap_jax.CloneResult`, :class:`~facemocap_jax.Animation` and
    :class:`~facemocap_jax.Reconstruction` (``normalize_status``).

    Frames with ``ok``, ``interpolated`` or ``max_iterations`` are valid (``valid`` True); every
    other code marks an invalid frame (zero weights, NaN fitness or markers).

    Attributes
    ----------
    ok : 0
        Success: the frame was normalized, the solve converged, the frame was cloned.
    too_few_rigid : 1
        Normalization: fewer than 3 rigid markers present (in this frame and the reference).
    collinear_rigid : 2
        Normalization: the present rigid markers are (nearly) collinear.
    no_nose : 3
        Normalization: ``translation="nose"`` and the nose tip is missing in this frame.
    bad_reference : 4
        Normalization: the reference frame itself is invalid (only seen under a user's ``jit``;
        on concrete input it is a ``ValueError``).
    interpolated : 5
        Normalization, valid: the head pose was interpolated across a short gap of the rigid
        markers (or the nose tip).
    max_iterations : 6
        Solver, valid: the iteration cap was reached; the weights are feasible, maybe not
        optimal.
    too_few_markers : 7
        Solver: fewer than ``min_markers`` face markers present in the frame.
    non_finite : 8
        Retargeting: the source frame holds NaN or inf (its motion is set to zero: the target
        neutral).
    """

    ok = 0, "ok"
    too_few_rigid = 1, "fewer than 3 rigid markers"
    collinear_rigid = 2, "rigid markers collinear"
    no_nose = 3, "nose tip missing"
    bad_reference = 4, "reference frame invalid"
    interpolated = 5, "head pose interpolated across a short gap"
    max_iterations = 6, "solver iteration cap"
    too_few_markers = 7, "too few face markers"
    non_finite = 8, "non-finite (NaN or inf) frame values"

    def __new__(cls, value: int, message: str = ""):
        obj = int.__new__(cls, value)
        obj._value_ = value
        obj.message = message
        return obj
