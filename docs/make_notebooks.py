"""Write the notebooks that walk real sessions (nbformat 4.5, no outputs) from the cells below.

* ``docs/take_to_blender_unreal.ipynb``: an AnimFace take as C3D -> calibrate -> reconstruct ->
  report -> viewer -> GLB (Blender), Live Link Face CSV (Unreal), USD.
* ``docs/is_the_face_right.ipynb``: ``fm.evaluate`` on a real take, the per-marker figure, what
  the numbers mean.
* ``docs/own_databank.ipynb``: scans -> ``fm.parameterize`` -> ``fm.databank_from_meshes`` ->
  reconstruct.

Run ``python docs/make_notebooks.py`` after editing a cell (``docs/make_quickstart.py`` writes
the quick start). ``tests/test_notebook.py`` checks that the committed notebooks are what this
script writes and runs them on the public data (``FACEMOCAP_DATA``); ``docs/build`` executes
them into the site. Code cells are plain Python (no IPython magics): the test runs them with
``exec``. Every file a notebook writes goes to a fresh temporary folder.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

_spec = importlib.util.spec_from_file_location("make_quickstart", HERE / "make_quickstart.py")
_quickstart = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_quickstart)

_SETUP = """\
import tempfile
import time
from pathlib import Path

import numpy as np

import facemocap_jax as fm

start = time.perf_counter()
data = fm.datasets.data_dir()            # $FACEMOCAP_DATA, else ../shared/data
out = Path(tempfile.mkdtemp(prefix="facemocap_session_"))   # everything written goes here
bank = fm.databank_from_ict(data / "ict" / "ict_facekit_face.npz", bank="shapes53")
print(f"data: {data}\\nbank: {bank.n_examples} ICT shapes, {bank.n_vertices:,} vertices")"""

TAKE_TO_BLENDER_UNREAL: list[tuple[str, str]] = [
    ("markdown", """\
# From a marker take to Blender and Unreal

A whole session on real data: a performer's marker takes arrive as C3D files; we **calibrate once**
on one take, **reconstruct** another with that calibration, read the **report**, look at the
result in the **viewer**, and write it for **Blender** (GLB morph targets), **Unreal** (a Live
Link Face CSV of ARKit curves) and any **USD** tool.

The takes are AnimFace's (41 optical markers on a real face, 60 Hz, by Miguel Ramos Carretero,
CC BY-SA 4.0, from the public data folder `../shared/data`, see its README); the databank is
ICT-FaceKit's 53 expression shapes. Nothing here is synthetic."""),
    ("code", _SETUP),
    ("markdown", """\
## The takes, as a capture studio hands them over

The data folder stores the AnimFace takes converted to npz. A studio sends C3D: we write the two
takes as C3D (`fm.save_c3d`, millimetres in the file) and start from those files, as you would.
`fm.load_markers` reads C3D, TRC and marker CSV alike; positions come back in centimetres, NaN where
a marker was not seen."""),
    ("code", """\
for name in ("Cheeks", "Jaw"):
    fm.save_c3d(fm.datasets.load_animface(data, take=name), out / f"{name}.c3d", units="mm")

rom = fm.load_markers(out / "Cheeks.c3d")     # the calibration take (range of motion)
take = fm.load_markers(out / "Jaw.c3d")       # the take to solve
for label, t in (("calibration", rom), ("take", take)):
    seen = np.isfinite(np.asarray(t.positions)).all(axis=-1).mean()
    print(f"{label}: {t.n_frames} frames at {t.rate:g} Hz ({t.n_frames / t.rate:.1f} s), "
          f"{t.n_markers} markers, {100 * seen:.2f}% of marker samples present")
print("markers:", ", ".join(take.names[:8]), "...")"""),
    ("markdown", """\
## Calibrate once per performer

`fm.calibrate` does the work every take of this performer shares: where each AnimFace marker
sits on the ICT face (`fm.animface_ict_map()`), the rigid head markers (`ForeHead_L`,
`ForeHead_R`, `NoseTop`) that remove the head's motion, the neutral frame, the scale `S` (the
paper's eq. 1, over AnimFace's eye/mouth/nose-chin pairs), the rotation onto the bank and the
default solver (`fm.Hybrid`, whose ridge, symmetry and mix are cross-validated on this take's own
markers). The calibration is one `.npz` file (no pickle) that `fm.load_calibration` reads back.
See [calibration.md](calibration.md)."""),
    ("code", """\
t0 = time.perf_counter()
cal = fm.calibrate(rom, bank, marker_map=fm.animface_ict_map(), rigid=fm.mpeg4.ANIMFACE_RIGID,
                   scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
fm.save_calibration(cal, out / "performer.npz")
cal = fm.load_calibration(out / "performer.npz")
calibrate_s = time.perf_counter() - t0
al = cal.alignment
print(f"calibrated in {calibrate_s:.1f} s: {len(al.markers)} markers, rigid {', '.join(al.rigid)}, "
      f"reference frame {al.reference_frame}, scale S = {al.scale:.4f}, "
      f"solver {type(cal.solver).__name__}")"""),
    ("markdown", """\
## Reconstruct the take

`fm.reconstruct(take, cal)` stabilizes, scales and rotates the take exactly as the calibration
says and solves every frame: the result is linear, `neutral + coefficients @ basis`, with the
53 ICT shapes' own weights first and the hybrid's corrective layer after them."""),
    ("code", """\
t0 = time.perf_counter()
rec = fm.reconstruct(take, cal)
reconstruct_s = time.perf_counter() - t0
anim = rec.animation
valid = np.asarray(rec.valid)
print(f"reconstructed {anim.n_frames} frames in {reconstruct_s:.1f} s: {valid.mean():.1%} valid, "
      f"{anim.n_basis} basis shapes ({len(bank.example_names)} ICT shapes + "
      f"{anim.n_basis - len(bank.example_names)} corrective)")
weights = np.asarray(anim.shapes_only().coefficients)
busiest = np.argsort(-np.abs(weights).max(axis=0))[:5]
print("busiest shapes:", ", ".join(f"{anim.basis_names[k]} (max {weights[:, k].max():.2f})"
                                   for k in busiest))"""),
    ("markdown", """\
## The report

`rec.report()` says how well the solved face meets the markers (per marker, in mm of the
performer), which frames are invalid and why, and how much the result jitters. A marker with a
large residual is one the bank cannot follow: [evaluation.md](evaluation.md) and the notebook
*Is the face right?* measure what that means away from the markers."""),
    ("code", """\
report = rec.report()
fm.save_report(report, out / "Jaw_report.json")
residual = report["residual_mm"]
print(f"{report['valid_fraction']:.1%} of {report['n_frames']} frames valid; marker residual "
      f"RMS {residual['rms']:.2f} mm, median {residual['median']:.2f}, p95 {residual['p95']:.2f}")
per_marker = {m: v["rms_mm"] for m, v in report["markers"].items() if v["rms_mm"] is not None}
worst = sorted(per_marker, key=per_marker.get, reverse=True)[:5]
print("largest per-marker RMS:", ", ".join(f"{m} {per_marker[m]:.2f} mm" for m in worst))
print(f"jitter {report['jitter_mm']['databank']:.3f} mm, "
      f"{report['active_shapes']['mean']:.1f} active basis shapes per frame on average")
print("invalid runs:", report["invalid"] or "none")"""),
    ("markdown", """\
## Look at it

`fm.viewer_html` makes one self-contained page (three.js inlined, the GLB embedded, no network);
`fm.show` puts it in the notebook as an `<iframe srcdoc>`. To keep this documentation page light,
it shows the first 20 seconds with the 12 busiest shapes; in your own notebook,
`fm.show(rec.animation)` shows all of it (drag to orbit, space to play)."""),
    ("code", """\
shapes = anim.shapes_only().slice(0, min(anim.n_frames, int(20 * anim.rate)))
keep = np.sort(busiest.tolist() + [k for k in np.argsort(-np.abs(weights).max(axis=0))
                                   if k not in busiest][:7])
light = fm.Animation(shapes.neutral, shapes.faces, shapes.basis[keep],
                     shapes.coefficients[:, keep], shapes.rate,
                     basis_names=[shapes.basis_names[k] for k in keep], valid=shapes.valid)
viewer = fm.show(light, title="AnimFace Jaw on ICT (12 shapes)", height=420)
viewer"""),
    ("markdown", """\
## Blender: GLB morph targets

`fm.save_animation(anim, "take.glb")` writes glTF 2.0: the neutral mesh, one morph target per
basis shape and the weights as an animation (the markers as animated empties). Blender clamps
shape keys to [0, 1], so a basis element with weights outside it (the hybrid's signed
`corrective:*` fields) is written as a `_pos` / `_neg` pair with weights in [0, 1]: the face
Blender shows is the solved face (docs/animation.md). Blender: *File >
Import > glTF 2.0*; the targets become shape keys, the weights their animation (the scene's fps
is set to the take's rate by the importer's *Set frame rate* or by hand). three.js reads the same
file (`morphTargetInfluences`). `fm.load_animation` reads it back."""),
    ("code", """\
glb = out / "Jaw.glb"
fm.save_animation(anim, glb)
back = fm.load_animation(glb)
glb_error = float(np.nanmax(np.abs(np.asarray(back.coefficients) - np.asarray(anim.coefficients))))
print(f"{glb.name}: {glb.stat().st_size / 1e6:.1f} MB, {back.n_basis} morph targets, "
      f"{back.n_frames} frames at {back.rate:g} Hz; weights read back within {glb_error:.1e}")"""),
    ("markdown", """\
## Unreal: a Live Link Face CSV

Unreal's Live Link Face app records CSV files of the 52 ARKit curves (plus head and eye angles);
`format="livelink"` writes the same layout from our animation: the ICT shapes are mapped onto the
ARKit names (`fm.to_arkit`), the head rotation goes to `HeadYaw/HeadPitch/HeadRoll`. Import it in
Unreal with the Live Link Face importer (or play it through Live Link) onto a MetaHuman or any
ARKit rig."""),
    ("code", """\
csv = out / "Jaw_livelink.csv"
fm.save_animation(anim, csv, format="livelink")
lines = csv.read_text().splitlines()
header = lines[0].split(",")
print(f"{csv.name}: {len(lines) - 1} rows, {len(header)} columns")
print(", ".join(header[:6]), "...", ", ".join(header[-3:]))
print(lines[1][:110], "...")"""),
    ("markdown", """\
## USD

A `.usd`, `.usda` or `.usdc` path writes a UsdSkel scene: the face mesh with its blend shapes
(sparse offsets) and a `SkelAnimation` holding the weights over time, readable by Blender,
Houdini, Maya, Omniverse and `usdview`. We open it with USD's own library (`pxr`, the
`usd-core` package) to check."""),
    ("code", """\
usd = out / "Jaw.usdc"
fm.save_animation(anim, usd)
from pxr import Usd, UsdSkel  # noqa: E402

stage = Usd.Stage.Open(str(usd))
skel_anims = [p for p in stage.Traverse() if p.IsA(UsdSkel.Animation)]
usd_shapes = len(UsdSkel.Animation(skel_anims[0]).GetBlendShapesAttr().Get())
usd_samples = len(UsdSkel.Animation(skel_anims[0]).GetBlendShapeWeightsAttr().GetTimeSamples())
print(f"{usd.name}: {usd.stat().st_size / 1e6:.1f} MB, {usd_shapes} blend shapes, "
      f"{usd_samples} time samples, {stage.GetTimeCodesPerSecond():g} time codes per second")
print(f"the whole session: {time.perf_counter() - start:.0f} s")"""),
]

IS_THE_FACE_RIGHT: list[tuple[str, str]] = [
    ("markdown", """\
# Is the face right?

A reconstruction always meets the markers it was solved from; what nobody can see is whether
the face is right *between* them. `fm.evaluate` measures it the only way real data allows:
**leave markers out**. The markers are dealt into folds by height (every fold spans the face);
each method is solved from the other folds' markers only and predicts the held-out markers'
motion from its reconstructed surface. The error against what the camera saw is the error of
the face at points that had no marker. [evaluation.md](evaluation.md) has the full method and
the measured tables.

Here on the AnimFace Jaw take (real markers) with the ICT 53-shape bank, in a cheap setting:
3 folds, every 10th frame (the docs' tables use 5 folds, every 5th frame)."""),
    ("code", _SETUP + """
take = fm.datasets.load_animface(data, take="Jaw")
print(f"take: {take.n_frames} frames, {take.n_markers} markers")"""),
    ("markdown", """\
## Evaluate

The methods: `zero` (no motion: the floor any method must beat), `rbf` (deform the face by
interpolating the training markers' displacements: the "feature-point animation" the paper
compares against), `rbf (marker positions)` (the same interpolant read at the held-out markers'
own positions: information a point without a marker does not have, an optimistic baseline),
`ga (paper)` (the paper's genetic algorithm), `lsq box` (exact bounded least squares on the bank)
and `hybrid` (the library default: a regularised blend plus a corrective feature-point layer,
its settings chosen by cross-validation inside each fold, so held-out markers never choose a
parameter)."""),
    ("code", """\
import jax  # noqa: E402

t0 = time.perf_counter()
ev = fm.evaluate(take, bank, marker_map=fm.animface_ict_map(), rigid=fm.mpeg4.ANIMFACE_RIGID,
                 scale_pairs=fm.ANIMFACE_SCALE_PAIRS, folds=3, step=10,
                 methods=("zero", "rbf", "rbf (marker positions)", "ga (paper)", "lsq box",
                          "hybrid"),
                 key=jax.random.key(0))
evaluate_s = time.perf_counter() - t0
summary = ev.summary()
held_out = sum(len(f) for f in ev.folds)
print(f"{evaluate_s:.0f} s: {len(ev.frames)} frames, {held_out} markers held out in "
      f"{len(ev.folds)} folds (the rigid ones stay in), reference frame {ev.reference_frame}")
print(ev.table())"""),
    ("markdown", """\
## What the numbers mean

* Every number is a distance **on the performer's face, in mm**: the held-out marker's captured
  displacement from the neutral frame against the one the method predicts there. `RMS` weighs the
  large misses, `median` is the typical point, `p95` the bad tail.
* `zero` is the size of the motion itself: a method is useful by how far below it gets.
* `rbf` is what you get without any databank; a blend that does not beat it is not worth its bank.
  On these real takes the paper's GA and exact least squares do not: the bank's shapes are not this
  performer's skin, and exact solvers chase the difference.
* `hybrid` (the default) is the best row: it keeps the bank's shapes where they explain the motion
  and lets the markers' own interpolant carry the rest.
* The median of every method is close: most markers are easy. The methods differ in the tail
  (p95), at the markers with the largest motion: the per-marker table and figure show where."""),
    ("code", """\
per_marker = ev.per_marker()                    # (methods, markers) held-out RMS in mm
row = np.asarray(per_marker[ev.methods.index("hybrid")])
hybrid_rms = {m: float(r) for m, r in zip(ev.markers, row) if np.isfinite(r)}
worst = sorted(hybrid_rms, key=hybrid_rms.get, reverse=True)[:6]
print("hybrid, largest held-out RMS:", ", ".join(f"{m} {hybrid_rms[m]:.1f} mm" for m in worst))
print("hybrid, smallest:", ", ".join(f"{m} {hybrid_rms[m]:.1f} mm"
                                     for m in sorted(hybrid_rms, key=hybrid_rms.get)[:4]))"""),
    ("markdown", """\
## Where on the face

`ev.plot` draws the per-marker held-out error on the face outline, one panel per method (and
`ev.save_json` keeps every number). The large errors sit at the border of the marker set (the
chin: no marker below it) and on skin that the ICT shapes do not move the way this performer's
moves. An in-sample regression from the other markers predicts them well (see evaluation.md):
what is missing there is a bank made of this performer's own expressions, the subject of the
notebook *Your own databank*."""),
    ("code", """\
from IPython.display import Image, display  # noqa: E402

png = out / "Jaw_evaluation.png"
ev.plot(png)
ev.save_json(out / "Jaw_evaluation.json")
display(Image(filename=str(png), width=900))
print(f"the whole notebook: {time.perf_counter() - start:.0f} s")"""),
]

OWN_DATABANK: list[tuple[str, str]] = [
    ("markdown", """\
# Your own databank

The paper's databank is a set of **scans of one face in different expressions**, each with its
own mesh. Surface blending needs them on **one topology**, vertex for vertex. The pipeline
(paper section 2, [parameterization.md](parameterization.md)): a coarse *generic* face and a few
landmarks on each scan -> `fm.parameterize` (thin-plate RBF warp onto the landmarks, two Loop
subdivisions, cylindrical projection onto the scan) -> one mesh per scan, all with the generic's
subdivided topology -> `fm.databank_from_meshes` -> reconstruct a take with it.

The public data has one real head scan (Lee Perry-Smith, neutral only) and no expression scans,
so the "scans" here are six ICT-FaceKit expressions exported as full-resolution meshes (9,409
vertices, their own dense topology), each treated exactly as a scan would be: only its vertices,
faces and landmark positions go in. On your scans you pick the landmarks yourself
(`fm.snap_landmarks` moves rough picks onto the surface)."""),
    ("code", """\
import tempfile
import time
from pathlib import Path

import numpy as np

import facemocap_jax as fm

start = time.perf_counter()
data = fm.datasets.data_dir()
out = Path(tempfile.mkdtemp(prefix="facemocap_bank_"))
ict = np.load(data / "ict" / "ict_facekit_face.npz")
n_face = 9409                                           # ICT's face region
expressions = list(ict["expression_names"])

SCANS = {"neutral": {}, "jawOpen": {"jawOpen": 1.0}, "jawLeft": {"jawLeft": 1.0},
         "smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0},
         "funnel": {"mouthFunnel": 1.0}, "mouthClose": {"jawOpen": 0.5, "mouthClose": 0.5}}
(out / "scans").mkdir()
for name, recipe in SCANS.items():
    v = ict["neutral"][:n_face].astype(np.float64)
    for shape, w in recipe.items():
        v = v + w * ict["expression_deltas"][expressions.index(shape)][:n_face]
    fm.save_mesh(fm.Mesh(v.astype(np.float32), ict["face_tris"]), out / "scans" / f"{name}.obj")
print("scans:", ", ".join(sorted(p.name for p in (out / "scans").iterdir())))"""),
    ("markdown", """\
## The generic face and the landmarks

The generic is ICT's face decimated to about 1,500 triangles (`fm.decimate_face`, which keeps
the landmark vertices exactly). The landmarks: ICT's 68 facial landmarks plus the 14 AnimFace
anchor points (brows, nose tip, mouth, chin), so that the finished bank knows where the
markers go. On a scan, a landmark is a 3D point you clicked; here it is read off the scan's
vertices."""),
    ("code", """\
anchor_ids = np.array(sorted(set(fm.ANIMFACE_ICT_ANCHORS.values())))
landmark_ids = np.unique(np.concatenate([ict["landmarks68"], anchor_ids]))
dense_neutral = fm.Mesh(ict["neutral"][:n_face], ict["face_tris"])
generic, generic_landmarks = fm.decimate_face(dense_neutral, feature_idx=landmark_ids)
generic_landmarks = np.asarray(generic_landmarks)
print(f"generic: {generic.n_vertices} vertices, {generic.n_faces} triangles; "
      f"{landmark_ids.size} landmarks")"""),
    ("markdown", """\
## Parameterize every scan

`fm.parameterize(generic, generic_landmarks, scan, scan_landmarks)` returns the fitted mesh
(12,034 vertices, 23,744 triangles after two Loop steps, the same for every scan), which
vertices the cylindrical rays hit (`hit`; misses get a harmonic fill from their neighbours) and
the landmark errors after the fit."""),
    ("code", """\
fitted, hits = {}, {}
(out / "bank").mkdir()
t0 = time.perf_counter()
for name in SCANS:
    scan = fm.load_mesh(out / "scans" / f"{name}.obj")
    res = fm.parameterize(generic, generic_landmarks, scan,
                          np.asarray(scan.vertices)[landmark_ids])
    fitted[name] = res.mesh
    hits[name] = float(np.asarray(res.hit).mean())
    fm.save_mesh(res.mesh, out / "bank" / f"{name}.obj")
    width = float(np.ptp(np.asarray(res.mesh.vertices)[:, 0]))
    print(f"{name:>10}: {res.mesh.n_vertices:,} vertices, {hits[name]:.1%} hits, "
          f"landmark error median {np.median(np.asarray(res.landmark_error)) * 10:.2f} mm "
          f"(face width {width:.1f} cm)")
parameterize_s = time.perf_counter() - t0
same_topology = all(np.array_equal(np.asarray(m.faces), np.asarray(fitted["neutral"].faces))
                    for m in fitted.values())
print(f"{parameterize_s:.0f} s; one topology for all: {same_topology}")"""),
    ("markdown", """\
## The databank

`fm.databank_from_meshes(folder, neutral="neutral", feature_idx=...)` reads every mesh of the
folder (they must share one topology) and makes the neutral and the examples (`example - neutral`
are the deltas the solvers blend). Loop subdivision keeps the generic's vertices first and in
order, so a generic landmark's vertex id is also its id on every fitted mesh: the AnimFace anchors
carry over by id, and `fm.marker_map` places all 41 AnimFace markers on the new face from them."""),
    ("code", """\
coarse_of = dict(zip(landmark_ids.tolist(), generic_landmarks.tolist()))
anchors = {m: coarse_of[v] for m, v in fm.ANIMFACE_ICT_ANCHORS.items()}
own = fm.databank_from_meshes(out / "bank", neutral="neutral",
                              feature_idx=np.array(sorted(anchors.values())))
take = fm.datasets.load_animface(data, take="Jaw")
mm = fm.marker_map(take, own, anchors=anchors, rigid=fm.mpeg4.ANIMFACE_RIGID)
print(f"databank: {own.n_examples} examples ({', '.join(own.example_names)}), "
      f"{own.n_vertices:,} vertices; {len(mm.names)} markers mapped, median "
      f"{np.median(np.asarray(mm.distance)) * 10:.1f} mm off the warped surface")"""),
    ("markdown", """\
## Reconstruct a take with it

The same call as with any bank. Five expressions are a small bank: the weights say which of
them the Jaw take uses, and the report's marker residual says how much of the motion the bank
(plus the hybrid's corrective layer) explains."""),
    ("code", """\
t0 = time.perf_counter()
rec = fm.reconstruct(take, own, marker_map=mm, rigid=fm.mpeg4.ANIMFACE_RIGID,
                     scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
reconstruct_s = time.perf_counter() - t0
shape_weights = np.asarray(rec.animation.shapes_only().coefficients)
report = rec.report()
print(f"{rec.animation.n_frames} frames in {reconstruct_s:.1f} s, {np.asarray(rec.valid).mean():.1%} "
      f"valid; marker residual RMS {report['residual_mm']['rms']:.2f} mm")
for k, name in enumerate(own.example_names):
    print(f"  {name:>10}: weight max {shape_weights[:, k].max():.2f}, "
          f"mean {shape_weights[:, k].mean():.2f}")
print(f"the whole notebook: {time.perf_counter() - start:.0f} s")"""),
]

NOTEBOOKS: dict[str, list[tuple[str, str]]] = {
    "take_to_blender_unreal": TAKE_TO_BLENDER_UNREAL,
    "is_the_face_right": IS_THE_FACE_RIGHT,
    "own_databank": OWN_DATABANK,
}


def path(name: str) -> Path:
    """The committed notebook's path."""
    return HERE / f"{name}.ipynb"


def render(name: str) -> str:
    """The text of notebook ``name`` (a key of :data:`NOTEBOOKS`)."""
    return _quickstart.render(NOTEBOOKS[name])


def write(name: str, out: str | Path | None = None) -> Path:
    """Write notebook ``name`` atomically (default: ``docs/<name>.ipynb``)."""
    return _quickstart.write(path(name) if out is None else out, NOTEBOOKS[name])


if __name__ == "__main__":
    for name in sys.argv[1:] or NOTEBOOKS:
        print(f"wrote {write(name)}")
