"""Client-range weights (issue 32): every weight a GLB, a USD file or the viewer holds lies in
[0, 1] (what clients clamp to) and shows the solved face. The mapping itself (property-tested on
random signed coefficients), the files, the viewer's ARKit panel, and Debian's Blender 3.4 glTF
importer evaluating the mesh against ``Animation.frames()``."""

from __future__ import annotations

import base64
import json
import os
import re
import subprocess

import hypothesis.strategies as st
import numpy as np
import pytest
from conftest import need_tool
from hypothesis import given

import facemocap_jax as fm
from facemocap_jax import arkit, datasets, viewer
from facemocap_jax.io._client_range import client_range, merge_client_range
from facemocap_jax.io._gltf import _accessor, _parse, glb_bytes, gltf_document


def _face_size(neutral) -> float:
    n = np.asarray(neutral, np.float64)
    return float(np.linalg.norm(n.max(0) - n.min(0)))


def _dense(neutral, coefficients, basis) -> np.ndarray:
    """neutral + coefficients @ basis in float64, summed element by element in order (a numpy
    reference of Animation.frames whose rounding does not depend on the number of elements)."""
    c, b = np.asarray(coefficients, np.float64), np.asarray(basis, np.float64)
    out = np.broadcast_to(np.asarray(neutral, np.float64), (c.shape[0], *b.shape[1:])).copy()
    for k in range(b.shape[0]):
        out += c[:, k, None, None] * b[k]
    return out


@pytest.fixture(scope="module")
def hybrid(bank):
    """A short synthetic take solved by the default solver (fm.Hybrid) with its corrective layer
    on (on exact synthetic markers the cross-validation turns it off, so ``mix`` is given):
    signed ``corrective:field_*`` weights, bank weights in [0, 1]."""
    take = datasets.synthetic_take(n_frames=12, noise=0.05, seed=3).take
    anim = fm.reconstruct(take, bank, solver=fm.Hybrid(mix=0.6, ridge=0.01, symmetry=0.1)
                          ).animation
    c = np.asarray(anim.coefficients)
    shapes = [k for k, n in enumerate(anim.basis_names) if not n.startswith("corrective:")]
    assert anim.corrective_names and (c < 0).any()  # what Blender clamped before
    assert 0 <= c[:, shapes].min() and c[:, shapes].max() <= 1
    return anim


# ----------------------------------------------------------------------------------------------
# the mapping


@st.composite
def _signed_animations(draw):
    """Small animations whose columns are in [0, 1], signed, all negative, above 1, or zero,
    over magnitudes 1e-3 to 1e3."""
    t, j = draw(st.integers(1, 8)), draw(st.integers(1, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kinds = draw(st.lists(st.sampled_from(["unit", "signed", "negative", "big", "zero"]),
                          min_size=j, max_size=j))
    cols = []
    for kind in kinds:
        mag = 10.0 ** rng.uniform(-3, 3)
        cols.append({"unit": rng.uniform(0, 1, t), "signed": rng.uniform(-mag, mag, t),
                     "negative": -rng.uniform(0, mag, t), "big": 1 + rng.uniform(0, mag, t),
                     "zero": np.zeros(t)}[kind])
    coeff = np.stack(cols, 1).astype(np.float32)
    v = 4
    return fm.Animation(rng.normal(size=(v, 3)).astype(np.float32), [[0, 1, 2], [0, 2, 3]],
                        rng.normal(size=(j, v, 3)).astype(np.float32), coeff, 30.0,
                        basis_names=[f"s{k}" for k in range(j - 1)] + ["corrective:f"])


@given(anim=_signed_animations())
def test_client_range_weights_in_unit_range_and_the_same_face(anim):
    cr = client_range(anim)
    out = cr.animation
    c, w = np.asarray(anim.coefficients), np.asarray(out.coefficients)
    assert w.min() >= 0 and w.max() <= 1
    assert out.coefficients.dtype == anim.coefficients.dtype and out.basis.dtype == anim.basis.dtype
    # power-of-two scales: every product weight * delta is the source's c * delta, bit for bit
    np.testing.assert_array_equal(_dense(out.neutral, w, out.basis),
                                  _dense(anim.neutral, c, anim.basis))
    assert len(set(out.basis_names)) == out.n_basis
    assert cr.changed == bool(((c < 0) | (c > 1)).any())
    for k, name in enumerate(anim.basis_names):
        parts = np.flatnonzero(cr.source == k)
        if c[:, k].min() >= 0 and c[:, k].max() <= 1:  # kept: name, weights and delta
            assert [out.basis_names[p] for p in parts] == [name]
            np.testing.assert_array_equal(w[:, parts[0]], c[:, k])
            np.testing.assert_array_equal(np.asarray(out.basis[parts[0]]),
                                          np.asarray(anim.basis[k]))
            continue
        want = [name + "_pos"] * bool(c[:, k].max() > 0) + [name + "_neg"] * bool(
            c[:, k].min() < 0)
        assert [out.basis_names[p] for p in parts] == want
        for p in parts:  # each part uses the range well: it peaks in (0.5, 1]
            assert 0.5 < w[:, p].max() <= 1
            assert np.log2(abs(cr.scale[p])) == round(np.log2(abs(cr.scale[p])))
    back_c, back_b = merge_client_range(w, np.asarray(out.basis), cr.source, cr.scale,
                                        anim.n_basis)
    np.testing.assert_array_equal(back_c, c)
    np.testing.assert_array_equal(back_b, np.asarray(anim.basis))


def test_client_range_frames_and_carried_fields(hybrid):
    """Animation.frames() of the client-range animation equals the solve's (float32), and
    everything but the basis and weights is carried over."""
    cr = client_range(hybrid)
    out = cr.animation
    a, b = hybrid.frames(), out.frames()
    assert np.abs(a - b).max() <= 1e-6 * np.abs(a).max()
    assert out.n_basis > hybrid.n_basis and cr.changed
    assert out.basis_names[:11] == hybrid.basis_names[:11]  # the bank shapes: untouched
    assert [n for n in out.basis_names if n.startswith("corrective:field_")][:2] == [
        n + s for n in hybrid.corrective_names[:1] for s in ("_pos", "_neg")]
    assert out.shapes_only().basis_names == hybrid.shapes_only().basis_names
    for field in ("valid", "markers", "solved_markers", "fitness", "status", "head_rotation"):
        x, y = getattr(hybrid, field), getattr(out, field)
        assert (x is None) == (y is None), field
        if x is not None:
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x))
    assert (out.marker_names, out.rate, out.units) == (hybrid.marker_names, hybrid.rate,
                                                       hybrid.units)


def test_client_range_cases(dtype):
    n = np.zeros((3, 3), dtype)
    basis = np.ones((5, 3, 3), dtype)
    coeff = np.array([[0.25, -0.5, 3.0, 0.0, 0.5], [1.0, -0.125, 2.0, 0.0, -0.25]], dtype)
    names = ["jaw", "neg", "big", "zero", "x"]
    a = fm.Animation(n, [[0, 1, 2]], basis, coeff, 24.0, basis_names=names)
    cr = client_range(a)
    assert cr.animation.coefficients.dtype == cr.animation.basis.dtype == dtype  # dtype kept
    assert cr.animation.basis_names == ("jaw", "neg_neg", "big_pos", "zero", "x_pos", "x_neg")
    # -0.5 is a power of two: its weight is exactly 1; 3.0 scales by 4
    np.testing.assert_array_equal(np.asarray(cr.animation.coefficients),
                                  [[0.25, 1.0, 0.75, 0.0, 1.0, 0.0],
                                   [1.0, 0.25, 0.5, 0.0, 0.0, 1.0]])
    assert cr.scale.tolist() == [1.0, -0.5, 4.0, 1.0, 0.5, -0.25]
    assert cr.source.tolist() == [0, 1, 2, 3, 4, 4]
    # an in-range animation is returned as it is
    inside = fm.Animation(n, [[0, 1, 2]], basis[:2], np.clip(coeff[:, :2], 0, 1), 24.0)
    assert client_range(inside).animation is inside and not client_range(inside).changed
    # a generated name already taken gets a number
    b = fm.Animation(n, [[0, 1, 2]], basis[:2], [[-1.0, 0.5]], 24.0,
                     basis_names=["m", "m_neg"])
    assert client_range(b).animation.basis_names == ("m_neg_2", "m_neg")


def test_merge_client_range_rejects_a_bad_mapping():
    w = np.zeros((2, 3), np.float32)
    with pytest.raises(ValueError, match=r"must agree, got \(2, 3\), \(2,\)"):
        merge_client_range(w, None, [0, 1], [1.0, 1.0], 2)
    with pytest.raises(ValueError, match=r"source must hold integers in \[0, 2\)"):
        merge_client_range(w, None, [0, 1, 2], [1.0, 1.0, 1.0], 2)
    with pytest.raises(ValueError, match="scale must be finite and nonzero"):
        merge_client_range(w, None, [0, 1, 1], [1.0, 0.0, 1.0], 2)
    with pytest.raises(ValueError, match="element 1 has none"):
        merge_client_range(w, None, [0, 0, 0], [1.0, 1.0, 1.0], 2)


# ----------------------------------------------------------------------------------------------
# the files


def _glb_weights(path) -> tuple[list[str], np.ndarray]:
    doc, data = _parse(path, ValueError)
    names = doc["meshes"][0]["extras"]["targetNames"]
    sampler = doc["animations"][0]["samplers"][0]
    return names, _accessor(doc, data, sampler["output"]).reshape(-1, len(names))


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_glb_holds_weights_in_unit_range_and_reads_back_exactly(hybrid, tmp_path, suffix):
    path = tmp_path / f"take{suffix}"
    fm.save_animation(hybrid, path)
    names, w = _glb_weights(path)
    assert w.min() >= 0 and w.max() <= 1
    assert names == list(client_range(hybrid).animation.basis_names)
    assert names[:11] == list(hybrid.basis_names[:11])
    back = fm.load_animation(path)  # the targets merged back onto the solve's own elements
    assert back.basis_names == hybrid.basis_names
    np.testing.assert_array_equal(np.asarray(back.coefficients), np.asarray(hybrid.coefficients))
    a, b = hybrid.frames(), back.frames()
    assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()


def test_khronos_validator_zero_errors_on_client_range_targets(hybrid, tmp_path):
    from test_animation import _validate

    need_tool("gltf-validator")
    for name in ("take.glb", "take.gltf"):
        fm.save_animation(hybrid, tmp_path / name)
        issues = _validate(tmp_path / name)
        assert issues["numErrors"] == 0, (name, issues["messages"][:5])
        assert issues["numWarnings"] == 0, (name, issues["messages"][:5])
    first = hybrid.corrective_names[0]  # a signed element, as two targets
    assert _glb_weights(tmp_path / "take.glb")[0][11:13] == [first + "_pos", first + "_neg"]


def test_glb_whose_mapping_does_not_fit_reads_as_its_targets(hybrid, tmp_path):
    """A record that does not fit the targets (another tool's edit) is not used: the targets
    alone are the same face."""
    doc, data = gltf_document(hybrid, markers=False)
    info = doc["scenes"][0]["extras"]["facemocap"]
    j = len(info["client_range"]["source"])
    info["client_range"]["source"] = info["client_range"]["source"][:-1]
    (tmp_path / "edited.glb").write_bytes(glb_bytes(doc, data))
    back = fm.load_animation(tmp_path / "edited.glb")
    assert back.n_basis == j and back.basis_names == client_range(hybrid).animation.basis_names
    a, b = hybrid.frames(), back.frames()
    assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()


def test_usd_holds_weights_in_unit_range_and_the_same_face(hybrid, tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdSkel

    path = tmp_path / "take.usdc"
    fm.save_animation(hybrid, path)
    stage = Usd.Stage.Open(str(path))
    weights = UsdSkel.Animation(stage.GetPrimAtPath("/Face/Animation")).GetBlendShapeWeightsAttr()
    w = np.stack([np.asarray(weights.Get(t)) for t in weights.GetTimeSamples()])
    assert w.shape == (hybrid.n_frames, client_range(hybrid).animation.n_basis)
    assert w.min() >= 0 and w.max() <= 1
    back = fm.load_animation(path)
    a, b = hybrid.frames(), back.frames()
    assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()


def test_viewer_plays_unit_range_weights_and_the_solved_curves(tmp_path):
    """The page's GLB holds [0, 1] weights; its ARKit panel shows the curves of the solved
    shapes, also when one of them had weights outside [0, 1] (written as _pos / _neg)."""
    rng = np.random.default_rng(0)
    names = list(arkit.NAMES[:30]) + ["corrective:field_x"]
    coeff = rng.uniform(0, 1, (6, len(names))).astype(np.float32)
    coeff[:, 0] -= 0.5  # an unbounded solve: a negative ARKit weight
    coeff[:, -1] = rng.uniform(-0.3, 0.3, 6)
    anim = fm.Animation(rng.normal(size=(4, 3)).astype(np.float32), [[0, 1, 2], [0, 2, 3]],
                        rng.normal(size=(len(names), 4, 3)).astype(np.float32), coeff, 30.0,
                        basis_names=names)
    page = viewer.viewer_html(fm.io.to_glb_bytes(anim))
    glb = base64.b64decode(re.search(r'id="fm-glb">([^<]*)<', page)[1])
    (tmp_path / "page.glb").write_bytes(glb)
    targets, w = _glb_weights(tmp_path / "page.glb")
    assert w.min() >= 0 and w.max() <= 1 and targets[:2] == [names[0] + "_pos",
                                                             names[0] + "_neg"]
    doc, data = viewer._glb_chunks(glb)
    got_names, got = viewer._curves_arrays(glb, doc, data, True)
    want_names, want = viewer._checked_curves(arkit.to_arkit(anim), anim.n_frames)
    assert got_names == want_names
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert np.ptp(want[:, 0]) > 0  # the curve of the split shape moves


# ----------------------------------------------------------------------------------------------
# Blender


_BLENDER_PROBE = r"""
import json, sys
import numpy
if not hasattr(numpy, "bool"):
    numpy.bool = bool  # Blender 3.4's glTF importer still uses numpy.bool
import bpy
path, fps, out_path, frames = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = int(fps), 1.0
bpy.ops.import_scene.gltf(filepath=path)
ob = next(o for o in scene.objects if o.type == "MESH")
keys = ob.data.shape_keys.key_blocks
n = len(ob.data.vertices)
out = []
for f in [int(x) for x in frames.split(",")]:
    scene.frame_set(f)
    ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    co = numpy.zeros(n * 3)
    me.vertices.foreach_get("co", co)
    m = numpy.array(ev.matrix_world)
    out.append(co.reshape(n, 3) @ m[:3, :3].T + m[:3, 3])  # world, Z up, metres
    ev.to_mesh_clear()
numpy.save(out_path, numpy.stack(out))
print("PROBE" + json.dumps({"version": bpy.app.version_string, "n_vertices": n,
                            "names": [k.name for k in keys[1:]],
                            "sliders": [[k.slider_min, k.slider_max] for k in keys[1:]]}))
"""


@pytest.mark.slow
def test_blender_shows_the_solved_face(hybrid, tmp_path):
    """Debian's Blender 3.4 imports the GLB (shape keys clamped to their [0, 1] sliders) and its
    evaluated mesh is Animation.frames() to 1e-4 of the face size; clamping the solve's own
    weights would not be."""
    need_tool("blender")
    assert float(hybrid.rate).is_integer()  # Blender's fps is an integer: frame i at i / rate
    c = np.asarray(hybrid.coefficients)
    frames = sorted({0, int(np.argmin(c.min(axis=1))), hybrid.n_frames - 1})
    fm.save_animation(hybrid, tmp_path / "take.glb", markers=False)
    (tmp_path / "probe.py").write_text(_BLENDER_PROBE)
    r = subprocess.run(["blender", "-b", "--factory-startup", "--python",
                        str(tmp_path / "probe.py"), "--", str(tmp_path / "take.glb"),
                        str(int(hybrid.rate)), str(tmp_path / "mesh.npy"),
                        ",".join(map(str, frames))],
                       capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONHOME="/usr"))  # Debian's Python, not ours
    line = next((x for x in r.stdout.splitlines() if x.startswith("PROBE")), None)
    assert line is not None, r.stdout[-2000:] + r.stderr[-2000:]
    got = json.loads(line[5:])
    assert got["n_vertices"] == hybrid.n_vertices
    assert got["names"] == list(client_range(hybrid).animation.basis_names)
    assert {tuple(s) for s in got["sliders"]} == {(0.0, 1.0)}  # what Blender clamps to
    z_up = np.load(tmp_path / "mesh.npy")
    # Blender's importer turns glTF's Y up to Z up: (x, y, z) -> (x, -z, y); metres -> cm
    mesh = np.stack([z_up[..., 0], z_up[..., 2], -z_up[..., 1]], -1) * 100.0
    want = hybrid.frames()[frames]
    size = _face_size(hybrid.neutral)
    err = np.linalg.norm(mesh - want, axis=-1).max()
    assert err <= 1e-4 * size, (err, size)
    # what the solve's own weights, clamped as Blender clamps them, would have shown
    clamped = _dense(hybrid.neutral, np.clip(c[frames], 0, 1), hybrid.basis)
    assert np.linalg.norm(clamped - want, axis=-1).max() > 10 * 1e-4 * size
