"""fm.Animation (one linear result type), its exports (glTF checked by the Khronos validator and
Blender, npz, csv, c3d, OBJ folders), the reconstruction's linear performer basis and reports."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import hypothesis.strategies as st
import jax
import numpy as np
import pytest
from _compile import compile_log
from conftest import assert_close, need_tool
from hypothesis import given, settings

import facemocap_jax as fm
from facemocap_jax import datasets

REPO = Path(__file__).resolve().parents[1]
VALIDATOR = REPO / "node_modules" / "gltf-validator"




@pytest.fixture(scope="module")
def rec(bank):
    st_ = datasets.synthetic_take(n_frames=90, noise=0.02, weights="convex", missing=0.05, seed=3)
    perf = datasets.synthetic_face(identity=1).neutral
    return fm.reconstruct(st_.take, bank, solver=fm.LSQ(), reference_frame=st_.reference_frame,
                          performer_neutral=perf), st_


def _random_anim(rng, t=7, j=3, v=11, m=2):
    faces = np.stack([np.arange(v - 2), np.arange(1, v - 1), np.arange(2, v)], 1)
    mk = rng.normal(size=(t, m, 3))
    mk[1, 0] = np.nan
    return fm.Animation(rng.normal(size=(v, 3)), faces, rng.normal(size=(j, v, 3)),
                        rng.uniform(size=(t, j)), 24.0, markers=mk, solved_markers=mk + 0.1,
                        basis_names=[f"s{i}" for i in range(j)],
                        marker_names=[f"m{i}" for i in range(m)])


# ----------------------------------------------------------------------------------------------
# the type


@settings(max_examples=20, deadline=None)
@given(t=st.integers(1, 40), j=st.integers(0, 5), chunk_size=st.integers(1, 17),
       start=st.integers(0, 40), seed=st.integers(0, 2**16))
def test_frames_equal_the_linear_formula(t, j, chunk_size, start, seed):
    rng = np.random.default_rng(seed)
    v = 6
    neutral = rng.normal(size=(v, 3)).astype(np.float32)
    basis = rng.normal(size=(j, v, 3)).astype(np.float32)
    coeff = rng.normal(size=(t, j)).astype(np.float32)
    a = fm.Animation(neutral, [[0, 1, 2], [3, 4, 5]], basis, coeff, 30.0)
    ref = neutral[None] + np.einsum("tj,jvc->tvc", coeff.astype(np.float64), basis)
    start = min(start, t)
    got = a.frames(start, None, chunk_size=chunk_size)
    np.testing.assert_allclose(got, ref[start:], rtol=1e-5, atol=1e-5)
    blocks = list(a.iter_frames(chunk_size=chunk_size))
    assert [b[0] for b in blocks] == list(range(0, t, chunk_size))
    assert sum(b[1].shape[0] for b in blocks) == t


def test_dense_frames_compile_once_for_any_length():
    rng = np.random.default_rng(0)
    _random_anim(rng, t=300).frames()  # warm the chunk kernel for this (J, V)
    with compile_log() as log:
        for t in (301, 777, 1000):
            _random_anim(rng, t=t).frames()
    assert not [x for x in log if "_dense_chunk" in x], log


def test_animation_checks_its_arguments():
    rng = np.random.default_rng(1)
    with pytest.raises(ValueError, match=r"basis must have shape \(J, 11, 3\)"):
        fm.Animation(np.zeros((11, 3)), [[0, 1, 2]], np.zeros((2, 10, 3)), np.zeros((4, 2)), 30)
    with pytest.raises(ValueError, match=r"coefficients must have shape \(T, 2\)"):
        fm.Animation(np.zeros((11, 3)), [[0, 1, 2]], np.zeros((2, 11, 3)), np.zeros((4, 3)), 30)
    with pytest.raises(ValueError, match="coefficients"):
        fm.Animation(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((1, 3, 3)), [[np.nan]], 30)
    with pytest.raises(ValueError, match="rate"):
        fm.Animation(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((1, 3, 3)), [[1.0]], 0)
    with pytest.raises(ValueError, match="basis_names must be unique"):
        fm.Animation(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((2, 3, 3)), [[1.0, 0]], 30,
                     basis_names=["a", "a"])
    a = _random_anim(rng)
    with pytest.raises(ValueError, match="frame range"):
        a.frames(3, 99)
    assert a.slice(2, 5).n_frames == 3
    assert_close(a.slice(2, 5).frames(), a.frames(2, 5))
    assert_close(a.frame(-1), a.frames()[-1])


# ----------------------------------------------------------------------------------------------
# the reconstruction in linear form


@pytest.mark.slow
def test_performer_from_cloned_basis_equals_cloning_dense_frames(rec, bank):
    r, _ = rec
    dense = r.frames
    perf = datasets.synthetic_face(identity=1).neutral
    ref = np.asarray(fm.clone_motion(fm.Mesh(bank.neutral, bank.faces), dense, perf).frames)
    np.testing.assert_allclose(r.performer_frames, ref, atol=1e-5)
    assert r.performer.n_basis == bank.n_examples
    assert r.animation.basis_names == bank.example_names


def test_reconstruction_keeps_its_fields(rec, bank):
    r, st_ = rec
    np.testing.assert_array_equal(np.asarray(r.weights), np.asarray(r.animation.coefficients))
    np.testing.assert_allclose(r.frames, np.asarray(fm.blend(bank, r.weights)), atol=1e-5)
    solved = np.asarray(fm.blend_features(bank, r.weights))
    np.testing.assert_allclose(np.asarray(r.animation.solved_markers), solved, atol=1e-6)
    assert r.animation.marker_names == bank.feature_names
    assert r.animation.rate == st_.take.rate


def test_report_measures_the_solve(rec):
    r, _ = rec
    rep = r.report()
    json.dumps(rep, allow_nan=False)  # JSON-ready, no NaN
    anim = r.animation
    ok = np.asarray(r.valid)
    err = np.linalg.norm(np.asarray(anim.solved_markers) - np.asarray(anim.markers), axis=-1)[ok]
    m0 = anim.marker_names[0]
    e0 = err[:, 0][np.isfinite(err[:, 0])]
    assert rep["markers"][m0]["rms_mm"] == pytest.approx(
        np.sqrt(np.mean(e0 ** 2)) * 10 / r.scale, rel=1e-6)
    dense = r.frames.astype(np.float64)
    d2 = dense[2:] - 2 * dense[1:-1] + dense[:-2]
    keep = ok[2:] & ok[1:-1] & ok[:-2]
    jitter = np.sqrt(np.mean(np.sum(d2[keep] ** 2, -1))) * 10
    assert rep["jitter_mm"]["databank"] == pytest.approx(jitter, rel=1e-4)
    assert rep["n_frames"] == 90 and len(rep["frames"]["fitness"]) == 90
    assert set(rep["timings_s"]) == {"targets", "solve"}
    assert rep["versions"]["jax"] == jax.__version__


@pytest.mark.slow
def test_report_names_invalid_frames(bank):
    st_ = datasets.synthetic_take(n_frames=60, seed=5, weights="convex")
    pos = np.asarray(st_.take.positions).copy()
    rigid = [st_.take.index(n) for n in fm.mpeg4.HEAD_MARKERS]
    pos[10:30, rigid[0]] = np.nan  # one rigid marker lost for 20 frames (1/3 s): too long to
    pos[40:43, rigid[1]] = np.nan  # bridge; 3 frames: head pose interpolated
    take = fm.MarkerTake(pos, st_.take.names, st_.take.rate)
    r = fm.reconstruct(take, bank, solver=fm.LSQ(), reference_frame=0)
    rep = r.report()
    assert rep["invalid"] == [{"start": 10, "stop": 30, "status": "too_few_rigid",
                              "reason": "fewer than 3 rigid markers"}]
    assert rep["head_pose_interpolated"] == 3
    from facemocap_jax.report import save_report_png

    save_report_png(r, Path(os.environ.get("TMPDIR", "/tmp")) / "facemocap_report_test.png")


# ----------------------------------------------------------------------------------------------
# exports


def test_npz_round_trips_linear_and_streams_dense(tmp_path, rec):
    r, _ = rec
    a = r.animation
    fm.save_animation(a, tmp_path / "lin.npz")
    back = fm.load_animation(tmp_path / "lin.npz")
    for name in ("neutral", "faces", "basis", "coefficients", "valid", "markers", "fitness"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(a, name)))
    assert back.basis_names == a.basis_names and back.marker_names == a.marker_names
    seen = []
    fm.save_animation(a, tmp_path / "dense.npz", dense=True, chunk_size=32, progress=seen.append)
    assert seen == [32, 32, 26]
    with np.load(tmp_path / "dense.npz") as z:
        v = z["vertices"]
        assert v.shape == (90, a.n_vertices, 3) and v.dtype == np.float32
        ok = np.asarray(a.valid)
        np.testing.assert_allclose(v[ok], a.frames()[ok], atol=1e-6)
        assert np.isnan(v[~ok]).all()
    d = fm.load_animation(tmp_path / "dense.npz")
    assert d.n_basis == 0
    np.testing.assert_allclose(d.frames()[ok], a.frames()[ok], atol=1e-5)


def test_csv_c3d_and_obj_folder(tmp_path, rec):
    r, _ = rec
    a = r.animation
    fm.save_animation(a, tmp_path / "w.csv")
    rows = (tmp_path / "w.csv").read_text().splitlines()
    assert rows[0].split(",") == ["frame", "time", "valid", *a.basis_names]
    vals = np.loadtxt(tmp_path / "w.csv", delimiter=",", skiprows=1)
    assert vals.shape == (90, 3 + a.n_basis)
    np.testing.assert_allclose(vals[:, 3:], np.asarray(a.coefficients), atol=1e-8)
    np.testing.assert_allclose(vals[:, 1], np.arange(90) / a.rate, atol=1e-6)
    fm.save_animation(a, tmp_path / "v.c3d")
    t = fm.load_c3d(tmp_path / "v.c3d")
    assert t.names == a.marker_names and t.rate == pytest.approx(a.rate)
    np.testing.assert_allclose(np.asarray(t.positions), np.asarray(a.solved_markers), atol=1e-5)
    (tmp_path / "objs").mkdir()
    paths = fm.save_animation(a.slice(0, 5), tmp_path / "objs")
    assert len(paths) == 5
    np.testing.assert_allclose(np.asarray(fm.load_mesh(paths[3]).vertices), a.frames(3, 4)[0],
                               atol=1e-5)
    with pytest.raises(ValueError, match="suffix|must end in"):
        fm.save_animation(a, tmp_path / "x.fbx")
    with pytest.raises(ValueError, match="solved_markers"):
        fm.save_animation(a.with_basis(a.neutral, a.basis), tmp_path / "y.c3d")
    assert not (tmp_path / "y.c3d").exists()


def test_glb_round_trip(tmp_path, rec):
    r, _ = rec
    a = r.animation
    fm.save_animation(a, tmp_path / "a.glb")
    back = fm.load_animation(tmp_path / "a.glb")
    np.testing.assert_allclose(np.asarray(back.coefficients), np.asarray(a.coefficients),
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.neutral), np.asarray(a.neutral), atol=1e-5)
    np.testing.assert_allclose(np.asarray(back.basis), np.asarray(a.basis), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(back.valid), np.asarray(a.valid))
    np.testing.assert_array_equal(np.asarray(back.faces), np.asarray(a.faces))
    assert back.basis_names == a.basis_names and back.rate == a.rate
    mk = np.asarray(a.markers)
    np.testing.assert_array_equal(np.isnan(np.asarray(back.markers)), np.isnan(mk))
    np.testing.assert_allclose(np.asarray(back.markers), mk, atol=1e-5)
    fm.save_animation(a, tmp_path / "b.gltf")
    assert (tmp_path / "b.bin").exists()
    np.testing.assert_allclose(fm.load_animation(tmp_path / "b.gltf").frames(), a.frames(),
                               atol=1e-5)
    (tmp_path / "bad.glb").write_bytes(b"glTF" + b"\0" * 30)
    with pytest.raises(fm.MeshFormatError, match="bad.glb"):
        fm.load_animation(tmp_path / "bad.glb")


def test_glb_size_bound(tmp_path, rec):
    r, _ = rec
    a = r.animation
    fm.save_animation(a, tmp_path / "a.glb", markers=False)
    t, j, v = a.n_frames, a.n_basis, a.n_vertices
    size = (tmp_path / "a.glb").stat().st_size
    assert size < 2 * (t * j * 4 + j * v * 12), size


def _validate(path: Path) -> dict:
    script = textwrap.dedent("""
        const v = require(process.argv[2]);
        const fs = require('fs');
        const path = require('path');
        const file = process.argv[1];
        v.validateBytes(new Uint8Array(fs.readFileSync(file)), {
            uri: path.basename(file), maxIssues: 1000,
            externalResourceFunction: (uri) => new Promise((ok, no) => {
                try { ok(new Uint8Array(fs.readFileSync(path.join(path.dirname(file), uri)))); }
                catch (e) { no(e.toString()); } })
        }).then((r) => console.log(JSON.stringify(r.issues)))
          .catch((e) => { console.error(e); process.exit(1); });
    """)
    out = subprocess.run(["node", "-e", script, str(path), str(VALIDATOR)], capture_output=True,
                         text=True, timeout=120, check=True)
    return json.loads(out.stdout)


def test_khronos_validator_zero_errors(tmp_path, rec):
    need_tool("gltf-validator")
    r, _ = rec
    files = {"databank.glb": (r.animation, True), "bank_nomarkers.glb": (r.animation, False),
             "performer.glb": (r.performer, True), "databank.gltf": (r.animation, True)}
    for name, (anim, markers) in files.items():
        fm.save_animation(anim, tmp_path / name, markers=markers)
        issues = _validate(tmp_path / name)
        errors = [m for m in issues["messages"] if m["severity"] == 0]
        assert issues["numErrors"] == 0, (name, errors[:5])
        assert issues["numWarnings"] == 0, (name, issues["messages"][:5])


_BLENDER_PROBE = """
import json, sys
import numpy
if not hasattr(numpy, "bool"):
    numpy.bool = bool  # Blender 3.4's glTF importer still uses numpy.bool
import bpy
path, fps = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.context.scene.render.fps = int(float(fps))
bpy.ops.import_scene.gltf(filepath=path)
out = {}
for ob in bpy.context.scene.objects:
    if ob.type == "MESH":
        sk = ob.data.shape_keys
        out = {"n_vertices": len(ob.data.vertices),
               "shape_keys": [k.name for k in sk.key_blocks],
               "range": list(sk.animation_data.action.frame_range)}
out["markers"] = sorted(o.name for o in bpy.context.scene.objects if o.name.startswith("marker:"))
print("PROBE" + json.dumps(out))
"""


@pytest.mark.slow
def test_blender_imports_shape_keys_and_frame_range(tmp_path, rec):
    need_tool("blender")
    r, _ = rec
    a = r.animation
    fm.save_animation(a, tmp_path / "a.glb")
    (tmp_path / "probe.py").write_text(_BLENDER_PROBE)
    out = subprocess.run(["blender", "-b", "--factory-startup", "--python",
                          str(tmp_path / "probe.py"), "--", str(tmp_path / "a.glb"),
                          str(a.rate)], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, PYTHONHOME="/usr"))  # Debian's Python, not ours
    line = next((x for x in out.stdout.splitlines() if x.startswith("PROBE")), None)
    assert line is not None, out.stdout[-2000:] + out.stderr[-2000:]
    got = json.loads(line[5:])
    assert got["shape_keys"] == ["Basis", *a.basis_names]
    assert got["range"] == [0.0, float(a.n_frames - 1)]
    assert got["n_vertices"] == a.n_vertices
    assert got["markers"] == sorted(f"marker:{n}" for n in a.marker_names)


# ----------------------------------------------------------------------------------------------
# long takes and the command line


@pytest.mark.slow
def test_100k_frame_take_to_glb_in_bounded_memory(tmp_path):
    """Reconstruct a 100,000-frame take to GLB in a fresh process; peak RSS under 2 GB."""
    script = textwrap.dedent(f"""
        import resource, sys, numpy as np
        import facemocap_jax as fm
        from facemocap_jax import datasets
        face = datasets.synthetic_face()
        bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
        st = datasets.synthetic_take(n_frames=1000, noise=0.02, weights="convex", seed=2)
        pos = np.tile(np.asarray(st.take.positions), (100, 1, 1))
        take = fm.MarkerTake(pos, st.take.names, st.take.rate)
        del st, pos
        rec = fm.reconstruct(take, bank, solver=fm.LSQ(), reference_frame=0)
        fm.save_animation(rec.animation, {str(tmp_path / 'long.glb')!r})
        # VmHWM: this process's own peak (ru_maxrss carries the forking parent's across exec)
        hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")]
        kb = int(hwm[0].split()[1]) if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print("RSS", kb, rec.animation.n_frames, float(np.asarray(rec.valid).mean()))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=600, cwd=str(REPO))
    line = next((x for x in out.stdout.splitlines() if x.startswith("RSS")), None)
    assert line is not None, out.stderr[-3000:]
    _, rss_kb, n, valid = line.split()
    assert int(n) == 100_000 and float(valid) > 0.99
    assert int(rss_kb) * 1024 < 2 * 1024**3, f"peak RSS {int(rss_kb) / 1024:.0f} MB"
    back = fm.load_animation(tmp_path / "long.glb")
    assert back.n_frames == 100_000


@pytest.mark.slow
def test_cli_batch_skips_a_corrupt_take(tmp_path, capsys):
    from facemocap_jax.cli import main

    for i in range(2):
        st_ = datasets.synthetic_take(n_frames=20, seed=10 + i, weights="convex")
        fm.save_c3d(st_.take, tmp_path / f"take{i}.c3d")
    (tmp_path / "broken.c3d").write_bytes(b"\x02\x50" + b"\x00" * 300)
    out = tmp_path / "out"
    takes = [str(tmp_path / n) for n in ("take0.c3d", "broken.c3d", "take1.c3d")]
    rc = main(["reconstruct", *takes, "--solver", "lsq", "-o", str(out), "--report",
               str(tmp_path / "r.json")])
    cap = capsys.readouterr()
    assert rc == 1
    assert sorted(p.name for p in out.iterdir()) == ["take0.glb", "take0_report.json",
                                                     "take1.glb", "take1_report.json"]
    assert "broken.c3d" in cap.err and "Traceback" not in cap.err
    assert "2 of 3 takes reconstructed" in cap.out
    a = fm.load_animation(out / "take1.glb")
    assert a.n_frames == 20


def test_cli_view_writes_a_self_contained_page(tmp_path, rec):
    from facemocap_jax.cli import main

    r, _ = rec
    fm.save_animation(r.animation, tmp_path / "a.npz")
    fm.save_animation(r.animation, tmp_path / "b.glb")
    fm.save_report(r.report(), tmp_path / "r.json")
    assert main(["view", str(tmp_path / "a.npz"), "--no-browser"]) == 0
    assert main(["view", str(tmp_path / "b.glb"), "--no-browser", "--report",
                 str(tmp_path / "r.json"), "--out", str(tmp_path / "page.html")]) == 0
    for page in (tmp_path / "a.html", tmp_path / "page.html"):
        text = page.read_text()
        assert "<html" in text.lower() and "http://" not in text and "https://" not in text
    assert '"residual_mm"' in (tmp_path / "page.html").read_text()
    assert main(["view", str(tmp_path / "missing.glb"), "--no-browser"]) == 2
