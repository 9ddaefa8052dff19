"""Run every public entry point on bad arguments and print what each gives, as Markdown.

    python docs/make_reliability.py > /tmp/sweep.md     # ~2 min on 2 CPU cores

The tables under "Bad arguments" in ``docs/reliability.md`` are this script's output (the
outcome column is what happened, never what should): ``ValueError: <message>``, ``ok`` (with
``NaN out`` when a floating output holds NaN, ``inf out`` for inf) or ``CRASH <type>: ...`` for
anything that is neither a result nor a ``ValueError``. A case taking more than 5 s is marked
``(slow: N s)``; each case gets 120 s before the script stops with a traceback (a hang).
"""

from __future__ import annotations

import faulthandler
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

import facemocap_jax as fm  # noqa: E402

ROWS: list[tuple[str, str, str, str]] = []
SECTION = ""


def _leaves(x):
    if isinstance(x, (np.ndarray, jax.Array)):
        return [np.asarray(x)]
    if isinstance(x, (tuple, list)):
        return [a for y in x for a in _leaves(y)]
    if hasattr(x, "__dataclass_fields__") or hasattr(x, "_fields") or hasattr(x, "tree_flatten") \
            or type(x).__module__.startswith("facemocap_jax"):
        try:
            return [np.asarray(a) for a in jax.tree_util.tree_leaves(x)
                    if isinstance(a, (np.ndarray, jax.Array))]
        except Exception:
            return []
    return []


def case(entry: str, tried: str, fn) -> None:
    faulthandler.dump_traceback_later(120, exit=True)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = fn()
            jax.block_until_ready(out) if isinstance(out, jax.Array) else None
        floats = [a for a in _leaves(out) if np.issubdtype(a.dtype, np.floating) and a.size]
        notes = []
        if any(np.isnan(a).any() for a in floats):
            notes.append("NaN out")
        if any(np.isinf(a).any() for a in floats):
            notes.append("inf out")
        if caught:
            notes.append("warns: " + _short(str(caught[0].message), 90))
        res = "ok" + (f" ({'; '.join(notes)})" if notes else "")
    except ValueError as err:
        res = f"{type(err).__name__}: {_short(str(err), 150)}"
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError) as err:
        res = f"{type(err).__name__}: {_short(str(err), 120)}"
    except Exception as err:  # noqa: BLE001 - the point is to see them
        res = f"CRASH {type(err).__name__}: {_short(str(err), 150)}"
    finally:
        faulthandler.cancel_dump_traceback_later()
    dt = time.perf_counter() - t0
    if dt > 5:
        res += f" (slow: {dt:.0f} s)"
    ROWS.append((SECTION, entry, tried, res))
    print(f"{entry:24s} {tried:45s} {res}", file=sys.stderr, flush=True)


def _short(s: str, n: int) -> str:
    s = " ".join(s.split()).replace("|", "\\|")
    s = s.replace(str(TMP) + "/", "").replace(str(TMP), "<folder>")
    return s if len(s) <= n else s[: n - 3] + "..."


def section(name: str) -> None:
    global SECTION
    SECTION = name


def variants(x, *, batch: bool = True, last: int = 3):
    """The usual bad versions of a float array ``x`` (first axis = frames/points)."""
    x = np.asarray(x)
    nan, inf, huge = x.copy(), x.copy(), x.copy()
    nan.reshape(-1)[0] = np.nan
    inf.reshape(-1)[0] = np.inf
    huge.reshape(-1)[0] = 1e30
    out = {"float16": x.astype(np.float16), "int32": np.round(x).astype(np.int32),
           "one NaN": nan, "one inf": inf, "one 1e30": huge,
           f"wrong last axis (..., {last - 1})": x[..., : last - 1]}
    if batch:
        out["empty (0 rows)"] = x[:0]
        out["one row"] = x[:1]
    return out


# ----------------------------------------------------------------------------------------------
TMP = Path(tempfile.mkdtemp())
os.chdir(TMP)
KEY = jax.random.key(0)
ico = trimesh.creation.icosphere(2)
SPHERE = fm.Mesh(np.asarray(ico.vertices, np.float32), np.asarray(ico.faces, np.int32))
FACE = fm.datasets.synthetic_face(n_rings=16, n_segments=16)
FACE1 = fm.datasets.synthetic_face(identity=1, n_rings=16, n_segments=16)
N0 = FACE.neutral
BANK = fm.databank_from_synthetic(FACE, feature_names=fm.mpeg4.DEFAULT_MARKERS)
ST = fm.datasets.synthetic_take(n_frames=8, seed=1, face=FACE, weights="convex")
TAKE = ST.take
TG = np.asarray(fm.blend_features(BANK, np.full((4, BANK.n_examples), 0.05, np.float32)))
V = np.asarray(N0.vertices)
F = np.asarray(N0.faces)
ZERO = fm.Mesh(np.zeros_like(V), F)
LINE = fm.Mesh(np.stack([V[:, 0], V[:, 0] * 2, V[:, 0] * 3], 1), F)
DEG = F.copy()
DEG[0] = [DEG[0, 0], DEG[0, 0], DEG[0, 1]]
# a non-manifold edge: a third triangle on the first face's edge, to a new vertex
NM_V = np.concatenate([V, V[:1] + np.float32(0.3)])
NM = fm.Mesh(NM_V, np.concatenate([F, [[F[0, 0], F[0, 1], len(V)]]]))


def take_with(pos=None, names=None, rate=None):
    return fm.MarkerTake(TAKE.positions if pos is None else pos,
                         TAKE.names if names is None else names,
                         TAKE.rate if rate is None else rate)


def pos_with(fn):
    p = np.asarray(TAKE.positions).copy()
    fn(p)
    return p


# ----------------------------------------------------------------------------------------------
section("Types")
for k, x in variants(V).items():
    case("Mesh", f"vertices {k}", lambda x=x: fm.Mesh(x, F if len(x) == len(V) else F[:0]))
case("Mesh", "faces out of range", lambda: fm.Mesh(V, F + len(V)))
case("Mesh", "faces negative", lambda: fm.Mesh(V, F - 1))
case("Mesh", "faces float", lambda: fm.Mesh(V, F.astype(np.float32) + 0.5))
case("Mesh", "faces (F, 4)", lambda: fm.Mesh(V, np.concatenate([F, F[:, :1]], 1)))
case("Mesh", "no faces (0, 3)", lambda: fm.Mesh(V, F[:0]))
case("Mesh", "a face repeating a vertex", lambda: fm.Mesh(V, DEG))
for k, x in variants(TAKE.positions).items():
    case("MarkerTake", f"positions {k}", lambda x=x: take_with(x))
case("MarkerTake", "no markers (T, 0, 3)", lambda: take_with(np.zeros((4, 0, 3)), names=[]))
case("MarkerTake", "duplicate names", lambda: take_with(names=["a"] * TAKE.n_markers))
case("MarkerTake", "names of the wrong length", lambda: take_with(names=TAKE.names[:-1]))
for r in (0.0, -1.0, np.nan, np.inf, "60"):
    case("MarkerTake", f"rate {r!r}", lambda r=r: take_with(rate=r))
ex = np.asarray(BANK.examples)
bank_args = dict(neutral=BANK.neutral, examples=ex, faces=BANK.faces,
                 feature_idx=BANK.feature_idx, feature_names=BANK.feature_names,
                 example_names=BANK.example_names)


def bank_with(**kw):
    return fm.Databank(**{**bank_args, **kw})


case("Databank", "duplicate feature_names",
     lambda: bank_with(feature_names=("4.1",) * BANK.n_features))
case("Databank", "duplicate feature_idx", lambda: bank_with(
    feature_idx=np.zeros(BANK.n_features, np.int32)))
case("Databank", "feature_idx out of range",
     lambda: bank_with(feature_idx=np.asarray(BANK.feature_idx) + len(V)))
case("Databank", "examples of another vertex count", lambda: bank_with(examples=ex[:, :-1]))
case("Databank", "NaN in an example", lambda: bank_with(examples=np.where(
    np.arange(ex.size).reshape(ex.shape) == 0, np.nan, ex).astype(ex.dtype)))
case("Databank", "float16 examples", lambda: bank_with(examples=ex.astype(np.float16)))
case("Databank", "no examples (0, V, 3)", lambda: bank_with(examples=ex[:0], example_names=()))
basis = ex[:2] - V[None]
for k, x in {"NaN": np.nan, "inf": np.inf, "1e30": 1e30}.items():
    c = np.zeros((3, 2), np.float32)
    c[0, 0] = x
    case("Animation", f"coefficients with {k}", lambda c=c: fm.Animation(V, F, basis, c, 30.0))
case("Animation", "coefficients float16", lambda: fm.Animation(
    V, F, basis, np.zeros((3, 2), np.float16), 30.0))
case("Animation", "basis of another vertex count", lambda: fm.Animation(
    V, F, basis[:, :-1], np.zeros((3, 2)), 30.0))
case("Animation", "faces out of range", lambda: fm.Animation(V, F + len(V), basis,
                                                              np.zeros((3, 2)), 30.0))
case("Animation", "no frames", lambda: fm.Animation(V, F, basis, np.zeros((0, 2)), 30.0))
case("Animation", "rate 0", lambda: fm.Animation(V, F, basis, np.zeros((3, 2)), 0.0))
case("Animation", "duplicate basis_names", lambda: fm.Animation(
    V, F, basis, np.zeros((3, 2)), 30.0, basis_names=["a", "a"]))

# ----------------------------------------------------------------------------------------------
section("Markers and head motion")
rigid = list(fm.mpeg4.HEAD_MARKERS)
case("normalize_markers", "rigid names not in the take",
     lambda: fm.normalize_markers(TAKE, rigid=["x", "y", "z"]))
case("normalize_markers", "two rigid markers", lambda: fm.normalize_markers(TAKE, rigid=rigid[:2]))
case("normalize_markers", "a rigid marker twice",
     lambda: fm.normalize_markers(TAKE, rigid=[rigid[0], rigid[0], rigid[1]]))
case("normalize_markers", "nose not in the take", lambda: fm.normalize_markers(TAKE, nose="x"))
case("normalize_markers", "reference_frame out of range",
     lambda: fm.normalize_markers(TAKE, reference_frame=99))
case("normalize_markers", "reference_frame -1", lambda: fm.normalize_markers(
    TAKE, reference_frame=-1))
case("normalize_markers", "one frame", lambda: fm.normalize_markers(take_with(
    np.asarray(TAKE.positions)[:1])))
ri = TAKE.index(rigid[0])
case("normalize_markers", "a rigid marker missing in every frame", lambda: fm.normalize_markers(
    take_with(pos_with(lambda p: p.__setitem__((slice(None), ri), np.nan)))))
case("normalize_markers", "reference frame with a rigid marker missing",
     lambda: fm.normalize_markers(take_with(pos_with(lambda p: p.__setitem__((0, ri),
                                                                             np.nan)))))
case("normalize_markers", "one sample 1e30 on a rigid marker", lambda: fm.normalize_markers(
    take_with(pos_with(lambda p: p.__setitem__((3, ri), 1e30)))))
case("normalize_markers", "one sample 1e30 on a face marker", lambda: fm.normalize_markers(
    take_with(pos_with(lambda p: p.__setitem__((3, 0), 1e30)))))
case("normalize_markers", "rigid markers collinear", lambda: fm.normalize_markers(take_with(
    pos_with(lambda p: p.__setitem__((slice(None), TAKE.index(rigid[2])),
                                     2 * p[:, TAKE.index(rigid[1])] - p[:, ri])))))
case("select_reference_frame", "rigid names not in the take",
     lambda: fm.select_reference_frame(TAKE, rigid=["x", "y", "z"]))
case("select_reference_frame", "all frames missing a rigid marker",
     lambda: fm.select_reference_frame(take_with(pos_with(
         lambda p: p.__setitem__((slice(None), ri), np.nan)))))
P = np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)
for k, x in variants(P).items():
    case("fit_rigid", f"source {k}", lambda x=x: fm.fit_rigid(x, P[: len(x), : x.shape[-1]]
                                                             if len(x) else P[:0]))
case("fit_rigid", "collinear points", lambda: fm.fit_rigid(np.outer(np.arange(4.0), [1, 2, 3]),
                                                           np.outer(np.arange(4.0), [1, 2, 3])))
case("fit_rigid", "source and target of different lengths", lambda: fm.fit_rigid(P, P[:5]))
case("fit_rigid", "negative weights", lambda: fm.fit_rigid(P, P, -np.ones(6)))
mn = np.asarray(TAKE.positions)[0]
model = np.asarray(BANK.neutral)[np.asarray(BANK.feature_idx)]
case("scale_factor", "pair names not in names", lambda: fm.scale_factor(
    model, model, [("x", "y")], names=BANK.feature_names))
case("scale_factor", "a pair of the same marker", lambda: fm.scale_factor(
    model, model, [("4.1", "4.1")], names=BANK.feature_names))
case("scale_factor", "NaN in mocap_neutral", lambda: fm.scale_factor(
    np.where(np.arange(model.size).reshape(model.shape) < 3, np.nan, model), model,
    [(BANK.feature_names[0], BANK.feature_names[1])], names=BANK.feature_names))
case("align_to_databank", "NaN", lambda: fm.align_to_databank(
    np.where(np.arange(model.size).reshape(model.shape) == 0, np.nan, model), model))
case("align_to_databank", "collinear", lambda: fm.align_to_databank(
    np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3])))
case("mpeg4.animface_to_mpeg4", "names it does not map", lambda: fm.mpeg4.animface_to_mpeg4(
    fm.MarkerTake(np.zeros((2, 2, 3)), ["foo", "bar"], 30.0)))

# ----------------------------------------------------------------------------------------------
section("Geometry: RBF, subdivision, projection, parameterization")
src = np.random.default_rng(1).normal(size=(12, 3)).astype(np.float32)
dst = src + np.float32(0.1)
for k, x in variants(src).items():
    case("rbf_fit", f"source {k}", lambda x=x: fm.rbf_fit(x, dst[: len(x), : x.shape[-1]]))
case("rbf_fit", "duplicate control points", lambda: fm.rbf_fit(np.concatenate([src, src[:1]]),
                                                                np.concatenate([dst, dst[:1] + 1])))
case("rbf_fit", "coplanar control points (thin plate)", lambda: fm.rbf_fit(
    src * np.array([1, 1, 0], np.float32), dst))
case("rbf_fit", "kernel 'x'", lambda: fm.rbf_fit(src, dst, kernel="x"))
warp = fm.rbf_fit(src, dst)
for k, x in variants(src).items():
    case("rbf_apply", f"points {k}", lambda x=x: fm.rbf_apply(warp, x))
for k, x in variants(V).items():
    case("loop_subdivide", f"vertices {k}", lambda x=x: fm.loop_subdivide(
        fm.Mesh(x, F if len(x) == len(V) else F[:0])))
case("loop_subdivide", "a face repeating a vertex", lambda: fm.loop_subdivide(fm.Mesh(V, DEG)))
case("loop_subdivide", "a non-manifold edge", lambda: fm.loop_subdivide(NM))
case("loop_subdivide", "zero-area mesh", lambda: fm.loop_subdivide(ZERO))
for it in (0, -1, 1.5):
    case("loop_subdivide", f"iterations {it}", lambda it=it: fm.loop_subdivide(SPHERE,
                                                                            iterations=it))
case("loop_subdivision_operator", "faces out of range",
     lambda: fm.loop_subdivision_operator(F, len(V) - 5))
op = fm.loop_subdivision_operator(SPHERE.faces, SPHERE.n_vertices)
for k, x in variants(SPHERE.vertices, batch=False).items():
    case("apply_loop_operator", f"vertices {k}", lambda x=x: fm.apply_loop_operator(op, x))
case("apply_loop_operator", "vertices of another mesh", lambda: fm.apply_loop_operator(op, V))
pts = np.asarray(SPHERE.vertices)[:20] * np.float32(1.2)
for k, x in variants(pts).items():
    case("project_cylindrical", f"points {k}", lambda x=x: fm.project_cylindrical(x, SPHERE))
case("cylindrical_index", "zero-area scan (one point)", lambda: fm.cylindrical_index(ZERO))
case("cylindrical_index", "zero-area scan (collinear)", lambda: fm.cylindrical_index(LINE))
case("cylindrical_index", "scan with a non-manifold edge", lambda: fm.cylindrical_index(NM))
case("cylindrical_index", "scan with a degenerate face", lambda: fm.cylindrical_index(
    fm.Mesh(V, DEG)))
case("cylindrical_index", "axis_direction (0, 0, 0)",
     lambda: fm.cylindrical_index(SPHERE, axis_direction=(0, 0, 0)))
case("cylindrical_index", "scan vertices 1e30", lambda: fm.cylindrical_index(fm.Mesh(
    np.where(np.arange(V.size).reshape(V.shape) == 0, 1e30, V).astype(np.float32), F)))
for k, x in variants(pts).items():
    case("snap_to_surface", f"points {k}", lambda x=x: fm.snap_to_surface(x, SPHERE))
case("snap_to_surface", "zero-area scan", lambda: fm.snap_to_surface(pts, ZERO))
case("snap_to_surface", "scan with a degenerate face", lambda: fm.snap_to_surface(
    pts, fm.Mesh(V, DEG)))
gl = np.asarray(BANK.feature_idx)[:8]
sl = V[gl] * np.float32(1.05)
case("parameterize", "landmarks repeated", lambda: fm.parameterize(N0, np.r_[gl[:7], gl[0]],
                                                                    N0, sl))
case("parameterize", "landmark ids out of range", lambda: fm.parameterize(N0, gl + len(V), N0,
                                                                           sl))
case("parameterize", "NaN scan landmark", lambda: fm.parameterize(N0, gl, N0, np.where(
    np.arange(sl.size).reshape(sl.shape) == 0, np.nan, sl)))
case("parameterize", "3 landmarks", lambda: fm.parameterize(N0, gl[:3], N0, sl[:3]))
case("parameterize", "zero-area scan", lambda: fm.parameterize(N0, gl, ZERO, sl))
case("parameterize", "zero-area generic", lambda: fm.parameterize(LINE, gl, N0, sl))
for tf in (0, 10 ** 6):
    case("decimate_face", f"target_faces {tf}", lambda tf=tf: fm.decimate_face(
        N0, target_faces=tf))
case("decimate_face", "feature_idx out of range", lambda: fm.decimate_face(
    N0, target_faces=100, feature_idx=[len(V)]))

# ----------------------------------------------------------------------------------------------
section("Blending (blending.py, _qp.py, databank.py)")
w = np.full((4, BANK.n_examples), 0.05, np.float32)
for k, x in variants(w, last=BANK.n_examples).items():
    case("blend", f"weights {k}", lambda x=x: fm.blend(BANK, x))
for k, x in variants(TG).items():
    case("ga_blend", f"targets {k}", lambda x=x: fm.ga_blend(BANK, x, key=KEY, generations=5))
    case("lsq_blend", f"targets {k}", lambda x=x: fm.lsq_blend(BANK, x))
allnan = TG.copy()
allnan[1] = np.nan
case("ga_blend", "one frame all NaN", lambda: fm.ga_blend(BANK, allnan, key=KEY, generations=5))
case("lsq_blend", "one frame all NaN", lambda: fm.lsq_blend(BANK, allnan))
cols = TG.copy()
cols[:, :2] = np.nan
case("lsq_blend", "two NaN marker columns", lambda: fm.lsq_blend(BANK, cols))
case("ga_blend", "targets (T, M - 1, 3)", lambda: fm.ga_blend(BANK, TG[:, 1:], key=KEY))
for kk in (None, 0, np.zeros(2)):
    case("ga_blend", f"key {kk!r}", lambda kk=kk: fm.ga_blend(BANK, TG, key=kk, generations=5))
case("ga_blend", "generations 0", lambda: fm.ga_blend(BANK, TG, key=KEY, generations=0))
case("lsq_blend", "constraint 'x'", lambda: fm.lsq_blend(BANK, TG, constraint="x"))
case("blend_fitness", "weights NaN", lambda: fm.blend_fitness(BANK, np.full(
    BANK.n_examples, np.nan, np.float32), TG[0]))
case("databank_from_synthetic", "feature names not in MPEG-4",
     lambda: fm.databank_from_synthetic(FACE, feature_names=["4.1", "nope"]))
case("databank_from_synthetic", "duplicate feature names",
     lambda: fm.databank_from_synthetic(FACE, feature_names=["4.1", "4.1", "4.2"]))
for i, e in enumerate(np.asarray(FACE.expressions)[:3]):
    fm.save_mesh(fm.Mesh(e, F), TMP / f"ex{i}.obj")
fm.save_mesh(SPHERE, TMP / "sphere.obj")
exs = [TMP / "ex0.obj", TMP / "ex1.obj", TMP / "ex2.obj"]
case("databank_from_meshes", "neutral given as a Mesh",
     lambda: fm.databank_from_meshes(exs, neutral=N0, feature_idx=[0, 1, 2]))
case("databank_from_meshes", "feature_idx out of range", lambda: fm.databank_from_meshes(
    exs, neutral=0, feature_idx=[len(V)]))
case("databank_from_meshes", "duplicate feature_idx", lambda: fm.databank_from_meshes(
    exs, neutral=0, feature_idx=[0, 0, 1]))
case("databank_from_meshes", "a missing file", lambda: fm.databank_from_meshes(
    exs[:1] + [TMP / "nope.obj"], neutral=0, feature_idx=[0, 1, 2]))
case("databank_from_meshes", "a file of another topology", lambda: fm.databank_from_meshes(
    exs + [TMP / "sphere.obj"], neutral=0, feature_idx=[0, 1, 2]))
case("databank_from_meshes", "neutral stem not among the files", lambda: fm.databank_from_meshes(
    exs, neutral="nope", feature_idx=[0, 1, 2]))

# ----------------------------------------------------------------------------------------------
section("Retargeting")
expr = np.asarray(FACE.expressions)[:3]
case("clone_map", "zero-area target (one point)", lambda: fm.clone_map(N0, ZERO, warn=False))
case("clone_map", "zero-area target (collinear)", lambda: fm.clone_map(N0, LINE, warn=False))
case("clone_map", "zero-area source", lambda: fm.clone_map(ZERO, N0, warn=False))
case("clone_map", "both with a face repeating a vertex", lambda: fm.clone_map(
    fm.Mesh(V, DEG), fm.Mesh(np.asarray(FACE1.neutral.vertices), DEG)))
case("clone_map", "target with a non-manifold edge (landmarks)", lambda: fm.clone_map(
    N0, NM, source_landmarks=gl, target_landmarks=gl, warn=False))
case("clone_map", "float64 source, float32 target", lambda: fm.clone_map(
    fm.Mesh(V.astype(np.float64), F), FACE1.neutral, warn=False))
case("clone_map", "different topology without landmarks", lambda: fm.clone_map(
    N0, SPHERE, warn=False))
cmap = fm.clone_map(N0, FACE1.neutral, warn=False)
for k, x in variants(expr).items():
    case("apply_clone", f"frames {k}", lambda x=x: fm.apply_clone(cmap, x))
case("apply_clone", "frames of another vertex count", lambda: fm.apply_clone(cmap, expr[:, :-1]))
case("clone_motion", "zero-area target", lambda: fm.clone_motion(N0, expr, ZERO))
case("build_correspondence", "landmarks out of range", lambda: fm.build_correspondence(
    N0, SPHERE, source_landmarks=gl + len(V), target_landmarks=np.arange(8)))
case("build_correspondence", "landmark counts differ", lambda: fm.build_correspondence(
    N0, SPHERE, source_landmarks=gl, target_landmarks=np.arange(7)))
case("fit_neutral_from_markers", "NaN marker", lambda: fm.fit_neutral_from_markers(
    N0, gl, np.where(np.arange(sl.size).reshape(sl.shape) == 0, np.nan, sl)))
case("fit_neutral_from_markers", "duplicate feature_idx", lambda: fm.fit_neutral_from_markers(
    N0, np.r_[gl[:7], gl[0]], sl))
case("local_frames", "a non-manifold edge", lambda: fm.local_frames(NM))
case("local_frames", "zero-area mesh", lambda: fm.local_frames(ZERO))

# ----------------------------------------------------------------------------------------------
section("reconstruct")


SOLVERS = {"lsq": fm.LSQ(), "ga": fm.GA(key=KEY, generations=5)}


def rec(take=None, solver="lsq", **kw):
    """fm.reconstruct on the small take; ``solver`` names one of SOLVERS (anything else is
    passed as is)."""
    solver = SOLVERS.get(solver, solver) if isinstance(solver, str) else solver
    return fm.reconstruct(TAKE if take is None else take, BANK, solver=solver, **kw)


names_none = [f"x{i}" for i in range(TAKE.n_markers)]
case("reconstruct", "marker names not in the databank", lambda: rec(take_with(names=names_none)))
case("reconstruct", "one frame", lambda: rec(take_with(np.asarray(TAKE.positions)[:1])))
case("reconstruct", "float16 take", lambda: rec(take_with(np.asarray(TAKE.positions).astype(
    np.float16))))
case("reconstruct", "int take (cm rounded)", lambda: rec(take_with(np.round(np.asarray(
    TAKE.positions)).astype(np.int32))))
for s in ("lsq", "ga"):
    case("reconstruct", f"one sample 1e30 on a face marker ({s})", lambda s=s: rec(take_with(
        pos_with(lambda p: p.__setitem__((3, 0), 1e30))), solver=s).fitness)
    case("reconstruct", f"one sample 1e30 on a jig marker ({s})", lambda s=s: rec(take_with(
        pos_with(lambda p: p.__setitem__((3, ri), 1e30))), solver=s).fitness)
    case("reconstruct", f"two marker columns all NaN ({s})", lambda s=s: rec(take_with(pos_with(
        lambda p: p.__setitem__((slice(None), slice(0, 2)), np.nan))), solver=s).fitness)
case("reconstruct", "reference_frame 99", lambda: rec(reference_frame=99))
case("reconstruct", "reference_frame 'x'", lambda: rec(reference_frame="x"))
case("reconstruct", "solver 'x'", lambda: fm.reconstruct(TAKE, BANK, solver="x"))
case("reconstruct", "solver 'ga' (the old string API)", lambda: fm.reconstruct(TAKE, BANK,
                                                                               solver="ga"))
case("reconstruct", "ga without a key", lambda: fm.reconstruct(TAKE, BANK, solver=fm.GA()))
case("reconstruct", "zero-area performer", lambda: rec(performer_neutral=ZERO))
case("reconstruct", "performer of another vertex count", lambda: rec(performer_neutral=SPHERE))
r = rec()
case("take_report", "a reconstruction", lambda: fm.take_report(r))
case("take_report", "not a reconstruction", lambda: fm.take_report("x"))
case("save_report", "a folder that does not exist", lambda: fm.save_report(
    fm.take_report(r), TMP / "nope" / "r.json"))

# ----------------------------------------------------------------------------------------------
section("Writers and the viewer")
case("save_mesh", "NaN vertex", lambda: fm.save_mesh(fm.Mesh(np.where(
    np.arange(V.size).reshape(V.shape) == 0, np.nan, V).astype(np.float32), F), TMP / "n.obj"))
case("save_mesh", "path is a folder", lambda: fm.save_mesh(N0, TMP))
case("save_mesh", "suffix .xyz", lambda: fm.save_mesh(N0, TMP / "m.xyz"))
case("save_c3d", "one sample 1e30", lambda: fm.save_c3d(take_with(pos_with(
    lambda p: p.__setitem__((0, 0), 1e30))), TMP / "t.c3d"))
case("save_c3d", "1e30 then read back", lambda: fm.load_c3d(TMP / "t.c3d"))
case("save_c3d", "one sample 1e38 cm, written in mm", lambda: fm.save_c3d(take_with(pos_with(
    lambda p: p.__setitem__((0, 0), 1e38))), TMP / "t2.c3d", units="mm"))
case("save_trc", "a marker name with a tab", lambda: fm.save_trc(take_with(
    names=["a\tb"] + list(TAKE.names[1:])), TMP / "t.trc"))
case("save_marker_csv", "1e30 then read back", lambda: (fm.save_marker_csv(take_with(pos_with(
    lambda p: p.__setitem__((0, 0), 1e30))), TMP / "t.csv"), fm.load_marker_csv(TMP / "t.csv"))[1])
anim = r.animation
case("save_animation", "a dense animation to .glb", lambda: fm.save_animation(
    fm.Animation.from_frames(np.asarray(anim.frames()), anim.faces, 30.0), TMP / "d.glb"))
case("save_animation", "suffix .obj", lambda: fm.save_animation(anim, TMP / "a.obj"))
case("save_animation", "chunk_size 0", lambda: fm.save_animation(anim, TMP / "a.npz", chunk_size=0))
case("save_animation", "basis_names with a comma to .csv", lambda: fm.save_animation(
    fm.Animation(anim.neutral, anim.faces, anim.basis, anim.coefficients, 30.0,
                 basis_names=["a,b"] + [f"s{i}" for i in range(anim.n_basis - 1)]),
    TMP / "a.csv"))
case("save_obj_sequence", "NaN frames", lambda: fm.save_obj_sequence(
    TMP, np.full((2, len(V), 3), np.nan, np.float32), F))
case("viewer_html", "bytes that are not a GLB", lambda: fm.viewer_html(b"garbage"))
case("save_viewer", "a GLB path that does not exist", lambda: fm.save_viewer(
    TMP / "nope.glb", TMP / "v.html"))


# ----------------------------------------------------------------------------------------------
section("Readers: hand-made bad files")
BAD = {
    "trunc.ply": None,
    "word.ply": "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                "end_header\n0 0 0\n1 0 x\n0 1 0\n3 0 1 2\n",
    "index.ply": "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
    "garbage.stl": bytes(np.random.default_rng(0).integers(256, size=300).astype(np.uint8)),
    "words.stl": "solid x\nfoo bar\n",
    "repeat.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 1 1\n",
    "big.obj": "v 1e39 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "repeat.off": "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 0 1\n",
    "inf.csv": "time,a_x,a_y,a_z\n0,1,2,3\n0.1,inf,2,3\n",
    "dup.csv": "time,a_x,a_y,a_z,a_x,a_y,a_z\n0,1,2,3,1,2,3\n0.1,1,2,3,1,2,3\n",
    "nul.csv": "time,a_x,a_y,a_z\n0,1,2,3\n0.1,\"1\n",
    "big.csv": "time,a_x,a_y,a_z\n0,1,2,3\n0.1,1e39,2,3\n",
    "inf.trc": "PathFileType\t4\t(X/Y/Z)\tx\nDataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\n"
               "10\t10\t2\t1\tmm\nFrame#\tTime\ta\t\t\n\t\tX1\tY1\tZ1\n\n1\t0\t1\t2\t3\n"
               "2\t0.1\tinf\t2\t3\n",
}
fm.save_mesh(SPHERE, TMP / "whole.ply")
BAD["trunc.ply"] = (TMP / "whole.ply").read_bytes()[:3000]
np.savez(TMP / "rate.npz", markers=np.zeros((2, 1, 3)), marker_names=np.array(["a"]),
         frame_rate=np.array([]))
np.savez(TMP / "names.npz", markers=np.zeros((2, 1, 3)), marker_names=np.array("a"),
         frame_rate=np.array(30.0))
np.savez(TMP / "strings.npz", markers=np.array([["x"]]), marker_names=np.array(["a"]),
         frame_rate=np.array(30.0))
for name, data in BAD.items():
    (TMP / name).write_bytes(data if isinstance(data, bytes) else data.encode())
for name in [*BAD, "rate.npz", "names.npz", "strings.npz"]:
    load = fm.load_markers if name.endswith((".csv", ".trc", ".npz")) else fm.load_mesh
    case(load.__name__, name + ": " + {
        "trunc.ply": "binary body cut short", "word.ply": "a word among the numbers",
        "index.ply": "face index out of range", "garbage.stl": "300 random bytes",
        "words.stl": "'solid' then words", "repeat.obj": "`f 1 1 1`",
        "big.obj": "a coordinate 1e39 (beyond float32)", "repeat.off": "`3 0 0 1`",
        "inf.csv": "an `inf` cell", "dup.csv": "a marker twice", "nul.csv": "an open quote",
        "big.csv": "a cell 1e39", "inf.trc": "an `inf` cell", "rate.npz": "empty frame_rate",
        "names.npz": "marker_names 0-d", "strings.npz": "markers of strings"}[name],
        lambda name=name, load=load: load(TMP / name))


def reader_sweep() -> None:
    """The seeded corruptions of ``tests/test_reliability.py``, counted per file."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "_rel", Path(__file__).resolve().parents[1] / "tests" / "test_reliability.py")
    rel = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rel)
    d = Path(tempfile.mkdtemp())
    readers = rel._seed_files(d)
    print("\n| file (writer) | reader | loaded | error naming the file | other | slowest |\n"
          "|---|---|---|---|---|---|")
    for k, (name, load) in enumerate(readers.items()):
        src = (d / name).read_bytes()
        rng = np.random.default_rng(k)
        counts, slow, errs = {"loaded": 0, "named": 0, "other": 0}, 0.0, set()
        for i in range(60):
            p = d / f"c{i:02d}_{name}"
            p.write_bytes(rel._corrupt(src, rng))
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    rel._check_loaded(load(p))
                counts["loaded"] += 1
            except ValueError as err:
                counts["named" if p.name in str(err) else "other"] += 1
                errs.add(type(err).__name__)
            except Exception:  # noqa: BLE001
                counts["other"] += 1
            slow = max(slow, time.perf_counter() - t0)
            p.unlink()
        print(f"| `{name}` | `{load.__name__}` | {counts['loaded']} | {counts['named']} "
              f"({', '.join(sorted(errs))}) | {counts['other']} | {slow * 1e3:.0f} ms |")


# ----------------------------------------------------------------------------------------------
def main() -> None:
    cur = None
    for sec, entry, tried, res in ROWS:
        if sec != cur:
            print(f"\n### {sec}\n\n| entry point | tried | outcome |\n|---|---|---|")
            cur = sec
        print(f"| `{entry}` | {tried} | {res} |")
    print("\n### Readers: 60 seeded random corruptions of each valid file")
    reader_sweep()
    crashes = [r for r in ROWS if r[3].startswith("CRASH")]
    print(f"\n{len(ROWS)} cases, {len(crashes)} crashes.", file=sys.stderr)


main()
