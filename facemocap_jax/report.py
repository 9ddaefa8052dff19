"""Per-take reports: what a solve did and how well, as JSON and as a one-page figure.

``take_report(rec)`` (also ``rec.report()``) measures a :class:`~facemocap_jax.Reconstruction`:

* ``markers``: per-marker RMS residual of the solved surface against the captured marker (mm
  of the performer: databank units divided by the scale ``S``, centimetres to mm), over valid
  frames, and the fraction of frames each marker was present;
* ``head_pose_interpolated``: frames whose head pose was interpolated across a short gap of
  the rigid markers (valid);
* ``frames``: per-frame fitness (databank units), rigid-marker residual (mm), active shapes
  (coefficients above ``active_threshold``), and the runs of invalid frames with their
  :class:`~facemocap_jax.Status` (``status``: the name, ``reason``: its message);
* ``jitter_mm``: RMS of the second difference of the vertex positions over valid runs of
  frames (mm/frame^2, databank face; performer face too when there is one), computed exactly
  from the coefficients through the basis Gram matrix (no dense frames); ``None`` when it is
  undefined (fewer than 3 frames, or no 3 consecutive valid frames);
* the scale, the reference frame, seconds per stage, library and dependency versions.

A figure that is undefined (no valid frame, a marker never present, ...) is ``None`` (JSON
``null``), never NaN or infinity: the report is strict JSON. ``save_report`` and the viewer pass
any dict through the same sanitiser (non-finite numbers become ``null``, numpy values become
numbers and lists), so a hand-edited report writes too.

``save_report_png`` draws residual over time, per-marker bars and a weights heat map.
"""

from __future__ import annotations

import math
import platform
from importlib import metadata
from typing import Any

import numpy as np

from ._files import _atomic_target, _write_path
from ._status import Status

__all__ = ["take_report", "save_report", "save_report_png"]

_CM_TO_MM = 10.0


def _versions() -> dict:
    out = {"python": platform.python_version()}
    for name in ("facemocap_jax", "jax", "jaxlib", "equinox", "numpy", "scipy", "ezc3d",
                 "pygltflib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _json_ready(obj: Any) -> Any:
    """``obj`` as strict JSON values: numpy / jax arrays and scalars become lists and numbers,
    tuples lists, and every non-finite float (NaN, +-inf) ``None`` (JSON ``null``)."""
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {(k if isinstance(k, str | int | float | bool) or k is None else str(k)):
                _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, np.generic | np.ndarray) or hasattr(obj, "tolist"):
        return _json_ready(obj.tolist())
    if hasattr(obj, "item"):
        return _json_ready(obj.item())
    raise TypeError(f"report value of type {type(obj).__name__} is not JSON serialisable")


def _jitter(anim, valid: np.ndarray) -> float | None:
    """RMS over vertices and valid interior frames of ``x[t+1] - 2 x[t] + x[t-1]`` (databank
    units/frame^2); ``None`` with fewer than 3 frames or no 3 consecutive valid frames."""
    c = np.asarray(anim.coefficients, np.float64)
    if c.shape[0] < 3:
        return None
    d2 = c[2:] - 2 * c[1:-1] + c[:-2]
    ok = valid[2:] & valid[1:-1] & valid[:-2]
    if not ok.any():
        return None
    # |d B|^2 through the (J, J) gram of the basis: float32 for the product over the vertices
    # (a third of the float64 time; 1e-6 relative here), float64 for the frames.
    b = np.asarray(anim.basis, np.float32).reshape(anim.n_basis, -1)
    gram = (b @ b.T).astype(np.float64)
    d = d2[ok]
    sse = float(((d @ gram) * d).sum())
    return float(np.sqrt(max(sse, 0.0) / (d.shape[0] * anim.n_vertices)))


def _describe(code: int) -> tuple[str, str]:
    """A status code's name and message (an unknown code, e.g. from a file, as itself)."""
    try:
        st = Status(code)
    except ValueError:
        return str(code), f"status {code}"
    return st.name, st.message


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]])
    d = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b)) for a, b in zip(d[::2], d[1::2])]


def _check_reconstruction(rec) -> None:
    # by its fields, not by importing the type (types.Reconstruction.report imports this module)
    if not all(hasattr(rec, f) for f in ("animation", "valid", "rigid_residual",
                                         "normalize_status", "timings")):
        raise ValueError(f"rec must be a facemocap_jax.Reconstruction (from fm.reconstruct), got "
                         f"{type(rec).__name__}")


def take_report(rec, *, active_threshold: float = 1e-3) -> dict:
    """A JSON-ready dict describing a reconstruction (fields in the module docstring).

    Parameters
    ----------
    rec : Reconstruction
        The result of :func:`~facemocap_jax.reconstruct`.
    active_threshold : float
        A basis element counts as active in a frame when ``|coefficient|`` exceeds this.

    Returns
    -------
    dict
        JSON-serialisable (no NaN or infinity: a figure that is undefined, e.g. ``jitter_mm``
        of a take with fewer than 3 frames or no 3 consecutive valid frames, a marker never
        present, the residual of a take with no valid frame, is ``None``).
    """
    _check_reconstruction(rec)
    anim = rec.animation
    valid = np.asarray(rec.valid, bool)
    s = float(rec.scale)
    mm = _CM_TO_MM / s  # databank units -> performer mm
    tgt = np.asarray(anim.markers, np.float64)
    sol = np.asarray(anim.solved_markers, np.float64)
    err = np.linalg.norm(sol - tgt, axis=-1)  # (T, M), NaN where missing
    err = np.where(valid[:, None], err, np.nan)
    present = np.isfinite(err)
    cnt = present.sum(axis=0)
    sq = np.where(present, err * err, 0.0).sum(axis=0)
    per_marker = np.where(cnt > 0, np.sqrt(sq / np.maximum(cnt, 1)), np.nan) * mm
    markers = {n: {"rms_mm": None if not np.isfinite(r) else float(r),
                   "present": float(present[:, m].mean())}
               for m, (n, r) in enumerate(zip(anim.marker_names, per_marker))}
    nstat = np.asarray(rec.normalize_status)
    # the animation's status is the normalization's where that failed, else the solver's
    stat = np.asarray(anim.status) if anim.status is not None else nstat
    invalid = []
    for a, b in _runs(~valid):
        for t in range(a, b):
            name, reason = _describe(int(stat[t]))
            if invalid and invalid[-1]["status"] == name and invalid[-1]["stop"] == t:
                invalid[-1]["stop"] = t + 1
            else:
                invalid.append({"start": t, "stop": t + 1, "status": name, "reason": reason})
    coeff = np.asarray(anim.coefficients)
    active = (np.abs(coeff) > active_threshold).sum(axis=1)
    fit = np.asarray(rec.fitness, np.float64)
    rigid = np.asarray(rec.rigid_residual, np.float64) * _CM_TO_MM
    fin = lambda x: [None if not np.isfinite(v) else float(v) for v in x]  # noqa: E731
    all_err = err[present] * mm
    out = {
        "n_frames": int(anim.n_frames), "rate": float(anim.rate),
        "valid_fraction": float(valid.mean()),
        "implausible_samples": int(getattr(rec, "implausible_samples", 0)),
        "head_pose_interpolated": int((nstat == Status.interpolated).sum()),
        "scale": s, "reference_frame": int(rec.reference_frame),
        "residual_mm": {"rms": float(np.sqrt(np.mean(all_err ** 2))) if all_err.size else None,
                        "median": float(np.median(all_err)) if all_err.size else None,
                        "p95": float(np.percentile(all_err, 95)) if all_err.size else None},
        "markers": markers,
        "rigid_residual_mm": {"rms": float(np.sqrt(np.nanmean(rigid[valid] ** 2)))
                              if valid.any() else None},
        "jitter_mm": {"databank": _mm(_jitter(anim, valid))},
        "active_shapes": {"mean": float(active[valid].mean()) if valid.any() else 0.0,
                          "max": int(active.max()), "threshold": active_threshold},
        "invalid": invalid,
        "warnings": list(getattr(rec, "warnings", ())),
        "timings_s": dict(rec.timings),
        "versions": _versions(),
        "frames": {"fitness": fin(fit), "rigid_residual_mm": fin(rigid),
                   "active_shapes": [int(x) for x in active], "valid": valid.tolist()},
    }
    if rec.performer is not None:
        out["jitter_mm"]["performer"] = _mm(_jitter(rec.performer, valid))
    return _json_ready(out)


def _mm(x: float | None) -> float | None:
    return None if x is None else x * _CM_TO_MM


def save_report(report: dict, path) -> None:
    """Write a report dict as JSON, atomically.

    Parameters
    ----------
    report : dict
        From :func:`take_report` (or any dict of JSON values, numpy values included): every
        non-finite number is written as ``null``, so the file is strict JSON.
    path : str or os.PathLike
        Destination ``.json``; the folder must exist.
    """
    import json

    text = json.dumps(_json_ready(report), indent=1, allow_nan=False)
    p = _write_path(path)
    with _atomic_target(p) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)


def save_report_png(rec, path, *, report: dict | None = None) -> None:
    """A one-page summary figure: residual over time, per-marker bars, weights heat map.

    Parameters
    ----------
    rec : Reconstruction
    path : str or os.PathLike
        Destination ``.png`` (written atomically; needs matplotlib).
    report : dict, optional
        A report already computed for ``rec``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    rep = take_report(rec) if report is None else report
    anim = rec.animation
    t = np.arange(anim.n_frames) / anim.rate
    fig, ax = plt.subplots(3, 1, figsize=(10, 10), constrained_layout=True)
    fit = np.asarray(rec.fitness, np.float64) * _CM_TO_MM / float(rec.scale)
    ax[0].plot(t, fit, lw=0.8, label="marker RMS residual")
    ax[0].plot(t, np.asarray(rep["frames"]["rigid_residual_mm"], dtype=float), lw=0.8,
               label="rigid-marker residual")
    ax[0].set(xlabel="time (s)", ylabel="mm", title="Residual over time")
    ax[0].legend(loc="upper right")
    names = list(rep["markers"])
    vals = [rep["markers"][n]["rms_mm"] or 0.0 for n in names]
    ax[1].bar(range(len(names)), vals)
    # marker names are text, not mathtext: "$...$" in a label must not be parsed as TeX
    ax[1].set_xticks(range(len(names)), [str(n) for n in names], rotation=90, fontsize=7,
                     parse_math=False, usetex=False)
    ax[1].set(ylabel="RMS mm", title="Per-marker residual (valid frames)")
    im = ax[2].imshow(np.asarray(anim.coefficients).T, aspect="auto", interpolation="nearest",
                      extent=(t[0], t[-1] if len(t) > 1 else 1.0, anim.n_basis, 0),
                      cmap="viridis")
    ax[2].set(xlabel="time (s)", ylabel="basis", title="Weights")
    fig.colorbar(im, ax=ax[2])
    p = _write_path(path)
    with _atomic_target(p) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
