"""Write ``docs/quickstart.ipynb`` (nbformat 4.5, no outputs) from the cells below.

Run ``python docs/make_quickstart.py [OUT]`` after editing a cell; ``tests/test_notebook.py``
checks that the committed notebook is what this script writes, and executes it. Only ``json`` is
used (no nbformat needed). The file is written atomically.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "quickstart.ipynb"

# (kind, source) in notebook order. Code cells must run top to bottom in one namespace with no
# IPython magics (the test executes them with plain ``exec``).
CELLS: list[tuple[str, str]] = [
    ("markdown", """\
# facemocap_jax quick start

Dense facial animation from sparse motion-capture markers, after Zhu & Lee, *"Facial animation
with motion capture based on surface blending"*:

1. **Consistent parameterization**: every databank face shares one mesh topology.
2. **Marker normalization**: remove the head's rigid motion (head markers + nose tip).
3. **Scale**: bring the marker motion into the databank's units (eq. 1).
4. **Surface blending**: per frame, find the blend of databank examples whose feature points
   match the markers (the paper's genetic algorithm; least squares as the baseline).
5. **Retargeting**: carry the dense motion onto the performer's own face by expression cloning
   (Noh & Neumann).

Everything below runs on the **embedded synthetic face and take** (no data folder): the take is
made from known weights and known head motion, so every step is checked against the ground truth.
Units are centimetres; errors are printed in millimetres. The last section (optional) shows the
same calls on a real AnimFace marker take when the public data folder is present."""),
    ("code", """\
import time

import jax
import matplotlib.pyplot as plt
import numpy as np

import facemocap_jax as fm


def rms(x, axis=None):
    \"\"\"Root mean square, ignoring NaN (numpy float64).\"\"\"
    x = np.asarray(x, dtype=np.float64)
    return np.sqrt(np.nanmean(x**2, axis=axis))


print("jax", jax.__version__, "on", jax.default_backend())"""),
    ("markdown", """\
## The data: a synthetic face and a take with known ground truth

`fm.datasets.synthetic_face()` is a procedural face (2,295 vertices, about 15 cm wide) with the
MPEG-4 feature points as vertices, three head-jig markers on the skull, and 10 expression shapes.
`synthetic_take` animates it with known weights (`weights="convex"`: a convex combination of the
neutral and the expressions), applies a known random head motion (up to about 15 degrees and 3 cm),
adds 0.2 mm of marker noise and drops 2% of the markers (NaN), as a real capture would."""),
    ("code", """\
face = fm.datasets.synthetic_face()
st = fm.datasets.synthetic_take(n_frames=120, noise=0.02, missing=0.02, weights="convex",
                                face=face, seed=0)
take = st.take                        # fm.MarkerTake: positions (T, M, 3) cm, NaN = missing
print(f"face: {face.neutral.n_vertices} vertices, {face.neutral.n_faces} triangles, "
      f"expressions {face.expression_names}")
print(f"take: {take.n_frames} frames x {take.n_markers} markers at {take.rate:g} Hz, "
      f"{np.isnan(np.asarray(take.positions)).any(-1).mean():.1%} of the markers missing")
print("markers:", ", ".join(take.names))"""),
    ("markdown", """\
## Step 1 - consistent parameterization (paper section 2)

Blending needs every databank example on **one topology**, so that vertex `i` is the same point
of the face in every example. For real scans `fm.parameterize` does it: a generic face is
RBF-deformed onto the scan's landmarks (`fm.rbf_deform`), Loop-subdivided twice
(`fm.loop_subdivide`) and projected onto the scan along cylindrical rays (`fm.project_cylindrical`);
see `docs/parameterization.md`. The synthetic expressions already share the neutral's topology,
so the databank is built directly: the neutral plus 10 expressions, and the 32 MPEG-4 feature
points (`fm.mpeg4.DEFAULT_MARKERS`) that the markers correspond to."""),
    ("code", """\
bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
print(f"databank: {bank.examples.shape[0]} examples {bank.example_names}")
print(f"{bank.neutral.shape[0]} vertices, {len(bank.feature_names)} feature points")"""),
    ("markdown", """\
## Step 2 - marker normalization (paper section 3)

The markers move with the head as well as with the expression. Per frame,
`fm.normalize_markers` finds the rotation of the rigid head markers (`fm.mpeg4.HEAD_MARKERS`, a
head jig) onto their position in the neutral reference frame, and the paper's translation rule
puts the nose tip (`fm.mpeg4.NOSE_TIP`, MPEG-4 point 9.3) back on its reference position.
`stabilized` is the take without head motion, `motion = stabilized - stabilized[reference]` the
expression alone. Short gaps of the rigid markers or the nose tip (up to `max_gap=0.25` s with a
stabilized frame on both sides) are bridged by interpolating the head pose (status
`fm.Status.interpolated`); frames that still cannot be stabilized (fewer than 3 rigid markers, or
the nose tip missing, for longer) are flagged in `valid` with a `status` that names the reason
(`fm.Status`), never filled with garbage."""),
    ("code", """\
ref = st.reference_frame               # the neutral frame (fm.select_reference_frame finds one)
norm = fm.normalize_markers(take, rigid=fm.mpeg4.HEAD_MARKERS, nose=fm.mpeg4.NOSE_TIP,
                            reference_frame=ref, translation="nose")
ok_norm = np.asarray(norm.valid)
# Ground truth: markers = R_true @ p + t_true, so the recovered rotation should be R_true^T.
r_true = np.asarray(st.rotations, dtype=np.float64)
r_found = np.asarray(norm.rotation, dtype=np.float64)
cos = (np.trace(r_found @ r_true, axis1=1, axis2=2) - 1.0) / 2.0
angle_deg = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))[ok_norm]
rotation_err_deg = float(np.median(angle_deg))
n_interp = int((np.asarray(norm.status) == fm.Status.interpolated).sum())
print(f"{ok_norm.sum()} of {take.n_frames} frames stabilized ({n_interp} by interpolating the head "
      f"pose across a short gap); flagged frames: {np.flatnonzero(~ok_norm).tolist()} (status "
      f"{[fm.Status(s).name for s in np.asarray(norm.status)[~ok_norm]]})")
print(f"head-rotation error {rotation_err_deg:.2f} degrees median, {angle_deg.max():.2f} max "
      "(0.2 mm noise on a jig a few cm across)")
print(f"rigid-marker residual {10 * rms(np.asarray(norm.residual)[ok_norm]):.2f} mm RMS (the nose "
      "rule carries the nose tip's noise into the translation)")"""),
    ("markdown", """\
## Step 3 - scale into databank space (paper section 4.1, eq. 1)

The performer's face and the databank face differ in size. The scale `S` is the mean ratio of
databank to mocap distances over a few marker pairs (`fm.mpeg4.SCALE_PAIRS`: eye corner to eye
corner, mouth corner to mouth corner, nose to chin). The targets for the blending are then the
databank's neutral feature points plus `S` times the normalized motion. Here the take was made
from the databank face itself, so `S` should be 1 up to the marker noise. (`fm.reconstruct` also
rotates the take's axes onto the databank's; the synthetic take already shares them.)"""),
    ("code", """\
cols = list(take.index(list(bank.feature_names)))       # take columns of the feature points
model_neutral = np.asarray(bank.neutral)[np.asarray(bank.feature_idx)]    # (32, 3)
mocap_neutral = np.asarray(norm.stabilized)[ref][cols]
S = float(fm.scale_factor(mocap_neutral, model_neutral, names=bank.feature_names))
targets = model_neutral[None] + S * np.asarray(norm.motion)[:, cols]    # (T, 32, 3), NaN kept
print(f"S = {S:.4f} databank cm per mocap cm; targets {targets.shape}")"""),
    ("markdown", """\
## Step 4 - surface blending (paper section 4.2)

Each frame is a blend of the databank examples, `blend(w) = neutral + sum_k w_k (example_k -
neutral)`, with convex weights. The weights are chosen so that the blend's feature points match the
targets (fitness = RMS feature-point distance over the markers present in that frame).

* `fm.ga_blend` is the paper's steady-state genetic algorithm: the population starts as the
  examples themselves; each of the 70 generations draws a tournament of 3 and replaces the worst
  by an arithmetic crossover of the two best. It is vmapped over all frames at once.
* `fm.lsq_blend` solves the same objective exactly (constrained least squares): the baseline.

`fm.blend` then gives the dense surface of every frame. The ground truth `st.dense` is known, so
we measure the error of **every vertex**, not only at the markers."""),
    ("code", """\
t0 = time.perf_counter()
ga = fm.ga_blend(bank, targets, key=jax.random.key(0))    # the paper's settings
ga_frames = np.asarray(fm.blend(bank, ga.weights))
t_ga = time.perf_counter() - t0
t0 = time.perf_counter()
lsq = fm.lsq_blend(bank, targets, constraint="convex")
lsq_frames = np.asarray(fm.blend(bank, lsq.weights))
t_lsq = time.perf_counter() - t0

ok = ok_norm & np.asarray(ga.valid) & np.asarray(lsq.valid)   # frames solved by both
truth = np.asarray(st.dense)
fidx = np.asarray(bank.feature_idx)
ga_err = np.linalg.norm(ga_frames - truth, axis=-1)            # (T, V) cm
lsq_err = np.linalg.norm(lsq_frames - truth, axis=-1)
ga_dense_rms_mm = 10 * rms(ga_err[ok])
lsq_dense_rms_mm = 10 * rms(lsq_err[ok])
ga_marker_rms_mm = 10 * rms(ga_err[ok][:, fidx])
lsq_marker_rms_mm = 10 * rms(lsq_err[ok][:, fidx])
# weights: the bank's first example is the neutral, the others the 10 expressions
lsq_weight_err = float(np.abs(np.asarray(lsq.weights)[ok][:, 1:] - np.asarray(st.weights)[ok]).max())
print(f"errors against the ground truth over {ok.sum()} valid frames (mm):")
print(f"{'solver':<6}{'marker RMS':>12}{'dense RMS':>12}{'dense max':>12}{'time s':>9}")
for name, err, secs in (("GA", ga_err, t_ga), ("LSQ", lsq_err, t_lsq)):
    print(f"{name:<6}{10 * rms(err[ok][:, fidx]):>12.3f}{10 * rms(err[ok]):>12.3f}"
          f"{10 * err[ok].max():>12.3f}{secs:>9.2f}")
print(f"largest LSQ weight error {lsq_weight_err:.3f} (the 0.2 mm noise on a poorly conditioned "
      "bank); the GA with the paper's 70 evaluations barely improves on the best single example")"""),
    ("markdown", """\
Per-frame dense error of both solvers, and one reconstructed frame seen from the front (the
colour is the LSQ error of each vertex; crosses are the marker targets)."""),
    ("code", """\
frame = int(np.argmax(np.where(ok, rms(truth - np.asarray(bank.neutral)[None], axis=(1, 2)), 0.0)))
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
t_axis = np.arange(take.n_frames) / take.rate
ax0.plot(t_axis, np.where(ok, 10 * rms(ga_err, axis=1), np.nan), label="GA (paper settings)")
ax0.plot(t_axis, np.where(ok, 10 * rms(lsq_err, axis=1), np.nan), label="least squares")
ax0.axvline(frame / take.rate, color="0.6", lw=0.8, ls="--")
ax0.set_xlabel("time (s)")
ax0.set_ylabel("dense RMS error (mm)")
ax0.set_title("per-frame error against the ground truth")
ax0.legend()
v = lsq_frames[frame]
sc = ax1.scatter(v[:, 0], v[:, 1], c=10 * lsq_err[frame], s=4, cmap="viridis")
ax1.plot(targets[frame, :, 0], targets[frame, :, 1], "r+", ms=7, label="targets")
ax1.set_aspect("equal")
ax1.set_xlabel("x (cm)")
ax1.set_ylabel("y (cm)")
ax1.set_title(f"frame {frame}, LSQ blend (front view)")
fig.colorbar(sc, ax=ax1, label="error (mm)")
ax1.legend(loc="upper right", fontsize="small")
fig.tight_layout()
plt.show()"""),
    ("markdown", """\
## Step 5 - retargeting by expression cloning (paper section 5)

The blended motion lives on the databank face. `fm.clone_motion` carries it onto another face, the
performer's neutral (here a second synthetic person, `identity=1`: other proportions, same
topology), by Noh & Neumann's expression cloning: each vertex's motion is re-expressed in the
local surface frame of the target and rescaled to its local size. The performer driven directly by
the true weights is the ground truth; "naive copy" adds the databank motion unchanged."""),
    ("code", """\
performer = fm.datasets.synthetic_face(identity=1)
source = fm.Mesh(bank.neutral, bank.faces)
perf_frames = np.asarray(fm.clone_motion(source, lsq_frames, performer.neutral).frames)
perf_truth = np.asarray(performer.shape(st.weights))
naive = np.asarray(performer.neutral.vertices)[None] + lsq_frames - np.asarray(bank.neutral)[None]
performer_rms_mm = 10 * rms(np.linalg.norm(perf_frames - perf_truth, axis=-1)[ok])
naive_rms_mm = 10 * rms(np.linalg.norm(naive - perf_truth, axis=-1)[ok])
print(f"performer: {performer.neutral.n_vertices} vertices; dense RMS error {performer_rms_mm:.3f} mm "
      f"cloned, {naive_rms_mm:.3f} mm naive copy")"""),
    ("markdown", """\
## All of it in one call: `fm.reconstruct`

`fm.reconstruct` chains steps 2 to 5 (normalize, align and scale, blend, clone) and returns the
dense frames, the weights, the per-frame fitness and `valid` flags, and the cloned performer
frames. Solvers are objects: `solver=fm.GA(key=jax.random.key(0))` is the paper's genetic
algorithm, `solver=fm.LSQ()` the exact baseline; the default, `fm.Hybrid()`, mixes a regularised
blend with the feature-point field (see docs/evaluation.md). `nose=fm.mpeg4.NOSE_TIP` repeats the
step-by-step normalization above (the paper's nose rule; the default, `nose=None`, is the
rigid-marker translation). For many takes of one performer, `cal = fm.calibrate(take, bank,
...)` once and then `fm.reconstruct(other_take, cal)`. The same
call with `fm.load_c3d("session.c3d")` as the take runs a real capture (the databank's
feature-point names must be marker names of the take)."""),
    ("code", """\
rec = fm.reconstruct(take, bank, solver=fm.LSQ(), reference_frame=ref, nose=fm.mpeg4.NOSE_TIP,
                     performer_neutral=performer.neutral)
rec_ok = np.asarray(rec.valid)
rec_dense_rms_mm = 10 * rms(np.linalg.norm(np.asarray(rec.frames) - truth, axis=-1)[rec_ok])
rec_performer_rms_mm = 10 * rms(
    np.linalg.norm(np.asarray(rec.performer_frames) - perf_truth, axis=-1)[rec_ok])
print(f"reconstruct: S = {rec.scale:.4f}, {rec_ok.sum()} valid frames, dense RMS "
      f"{rec_dense_rms_mm:.3f} mm, performer RMS {rec_performer_rms_mm:.3f} mm")
print(f"step by step above: dense RMS {lsq_dense_rms_mm:.3f} mm, performer RMS "
      f"{performer_rms_mm:.3f} mm")"""),
    ("markdown", """\
## The result: `fm.Animation`, files and a viewer

`rec.animation` (databank face) and `rec.performer` are `fm.Animation`s: `neutral +
coefficients[t] @ basis` with the K example deltas (cloned once onto the performer) as the basis
(the default `fm.Hybrid` appends its corrective layer, named `corrective:...`;
`anim.shapes_only()` keeps the K shapes alone), so nothing dense is kept unless asked (`anim.frames(a, b)`, `anim.iter_frames(chunk_size=...)`).
`fm.save_animation` picks the format by suffix: `.glb` (glTF morph targets + a weights animation:
Blender, three.js, game engines), `.npz`, `.csv` (channel curves), `.c3d` (virtual markers), or a
folder of OBJs. `rec.report()` measures the solve; `fm.show(anim)` plays it right here (a
self-contained three.js page in an iframe)."""),
    ("code", """\
import tempfile
from pathlib import Path

anim = rec.performer
print(anim.n_frames, "frames,", anim.n_basis, "basis shapes,", anim.n_vertices, "vertices")
out = Path(tempfile.mkdtemp())
fm.save_animation(anim, out / "take.glb")
back = fm.load_animation(out / "take.glb")
print("GLB", (out / "take.glb").stat().st_size // 1024, "kB; coefficients back to",
      float(np.abs(np.asarray(back.coefficients) - np.asarray(anim.coefficients)).max()))
report = rec.report()
print("marker residual RMS", round(report["residual_mm"]["rms"], 3), "mm; jitter",
      round(report["jitter_mm"]["databank"], 4), "mm/frame^2; invalid frames:", report["invalid"])
fm.show(anim, height=360)"""),
    ("markdown", """\
## Optional: a real take (AnimFace, needs the public data folder)

AnimFace (Miguel Ramos Carretero, github.com/bigoMay/AnimFace, CC BY-SA 4.0, converted) has 41
facial markers at 60 Hz and **no head jig**. The markers with an MPEG-4 match are renamed
(`fm.mpeg4.animface_to_mpeg4`), the three most rigid ones (`fm.mpeg4.ANIMFACE_RIGID`: both
forehead markers and the top of the nose) are kept under their own names to stand in for the jig,
and since the nose tip moves with the expression the least-squares translation of the rigid
markers is used (`translation="rigid"`; in `fm.reconstruct`, `nose=None`). The residual of the rigid markers after normalization
shows how well the head motion is removed. Then the take drives the synthetic databank
(restricted to the feature points the take has): a real performance on a face it was not
captured from, so only the marker fit is measured (and `jaw_open` saturates at 1 where the real
jaw opens wider than the synthetic expression). Skipped when no data folder is found
(`fm.datasets.data_dir()` looks at `$FACEMOCAP_DATA`, then `../shared/data`)."""),
    ("code", """\
try:
    data = fm.datasets.data_dir()
except FileNotFoundError:
    data = None
real_residual_rms_mm = real_fit_rms_mm = real_motion_rms_mm = None
if data is None:
    print("no data folder found: the real-data section is skipped")
else:
    raw = fm.datasets.load_animface(data, take="Jaw")
    real = fm.mpeg4.animface_to_mpeg4(raw, keep=fm.mpeg4.ANIMFACE_RIGID)
    real_ref = fm.select_reference_frame(real, rigid=fm.mpeg4.ANIMFACE_RIGID)
    real_norm = fm.normalize_markers(real, rigid=fm.mpeg4.ANIMFACE_RIGID,
                                     nose=fm.mpeg4.ANIMFACE_NOSE, reference_frame=real_ref,
                                     translation="rigid")
    real_ok = np.asarray(real_norm.valid)
    real_res = 10 * np.asarray(real_norm.residual, dtype=np.float64)[real_ok]
    real_residual_rms_mm = float(rms(real_res))
    print(f"AnimFace Jaw: {real.n_frames} frames, {real.n_markers} markers kept, reference frame "
          f"{real_ref}; rigid-marker residual {real_residual_rms_mm:.2f} mm RMS, "
          f"{np.percentile(real_res, 95):.2f} mm 95th percentile")

    names = [n for n in fm.mpeg4.DEFAULT_MARKERS if n in real.names]
    real_bank = fm.databank_from_synthetic(face, feature_names=names)
    real_rec = fm.reconstruct(real, real_bank, rigid=fm.mpeg4.ANIMFACE_RIGID,
                              nose=None, reference_frame=real_ref, solver=fm.LSQ())
    rv = np.asarray(real_rec.valid)
    real_fit_rms_mm = float(10 * rms(np.asarray(real_rec.fitness)[rv]))
    moved = np.asarray(real_rec.targets) - np.asarray(real_rec.targets)[real_ref][None]
    real_motion_rms_mm = float(10 * rms(np.linalg.norm(moved, axis=-1)[rv]))
    print(f"synthetic databank on {len(names)} feature points: S = {real_rec.scale:.3f}, "
          f"marker fit {real_fit_rms_mm:.2f} mm RMS for {real_motion_rms_mm:.2f} mm RMS of "
          "marker motion (a synthetic bank of 10 expressions, another person's face)")
    jaw = real_bank.example_names.index("jaw_open")
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(np.arange(real.n_frames) / real.rate, np.asarray(real_rec.weights)[:, jaw])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("jaw_open weight")
    ax.set_title("AnimFace Jaw take blended on the synthetic databank")
    fig.tight_layout()
    plt.show()"""),
]


def _lines(text: str) -> list[str]:
    parts = text.split("\n")
    return [p + "\n" for p in parts[:-1]] + [parts[-1]]


def notebook(cells_in: list[tuple[str, str]] | None = None) -> dict:
    """The notebook of ``cells_in`` (default :data:`CELLS`) as a JSON-ready dict (nbformat 4.5,
    outputs empty)."""
    cells = []
    for i, (kind, src) in enumerate(CELLS if cells_in is None else cells_in):
        cell = {"cell_type": kind, "id": f"cell-{i:02d}", "metadata": {}, "source": _lines(src)}
        if kind == "code":
            cell["execution_count"] = None
            cell["outputs"] = []
        cells.append(cell)
    return {
        "cells": cells,
        "metadata": {
            "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
            "language_info": {"name": "python", "pygments_lexer": "ipython3"},
        },
        "nbformat": 4,
        "nbformat_minor": 5,
    }


def render(cells: list[tuple[str, str]] | None = None) -> str:
    """The notebook file's text."""
    return json.dumps(notebook(cells), indent=1, ensure_ascii=False) + "\n"


def write(path: str | os.PathLike = DEFAULT_OUT, cells: list[tuple[str, str]] | None = None
          ) -> Path:
    """Write the notebook atomically (temp file in the same folder, then ``os.replace``)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(render(cells))
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


if __name__ == "__main__":
    print(f"wrote {write(sys.argv[1] if len(sys.argv) > 1 else DEFAULT_OUT)}")
