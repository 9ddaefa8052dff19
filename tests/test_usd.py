"""USD export (UsdSkel blend shapes) and import: checked by usd-core's own validators
(``pxr.UsdValidation``), read back through ``UsdSkel``, on the embedded synthetic face and a real
ICT reconstruction; a stage built by hand in another valid layout; the command line; Blender."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
from conftest import assert_close, need_tool
from hypothesis import given, settings

import facemocap_jax as fm
from facemocap_jax import mpeg4
from facemocap_jax.io._client_range import client_range
from facemocap_jax.io._usd import SPARSE_TOLERANCE, load_usd, save_usd, usd_name

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, UsdValidation, Vt  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SUFFIXES = (".usda", ".usdc", ".usd")




# ----------------------------------------------------------------------------------------------
# usd-core's validators


@pytest.fixture(scope="module")
def validators(request):
    """Every validator usd-core registers (plugins loaded); their count is written once to the
    test output (and recorded as a property of the first test that uses it)."""
    found = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    names = sorted(v.GetMetadata().name for v in found)
    v = Usd.GetVersion()
    line = f"USD {v[1]}.{v[2]:02d}: {len(names)} UsdValidation validators run on every " \
           "written stage"
    capman = request.config.pluginmanager.getplugin("capturemanager")
    if capman is not None:
        with capman.global_and_fixture_disabled():
            print("\n" + line)
    else:
        print(line)
    return found, names


def _errors(validators, path: Path) -> list[str]:
    ctx = UsdValidation.ValidationContext(validators[0])
    stage = Usd.Stage.Open(str(path))
    return [f"{e.GetValidator().GetMetadata().name if e.GetValidator() else '?'}: "
            f"{e.GetMessage()}" for e in ctx.Validate(stage)
            if e.GetType() == UsdValidation.ValidationErrorType.Error]


def test_the_validators_are_loaded_and_find_a_broken_binding(validators, tmp_path,
                                                            record_property):
    """The validators that matter here are registered, and they do report an error: a mesh with
    skel:blendShapes but no SkelBindingAPI, outside any SkelRoot."""
    _, names = validators
    record_property("usd_validators", ", ".join(names))
    assert len(names) >= 20  # usd-core 25.8: 24, 26.11: 30
    for need in ("usdSkelValidators:SkelBindingApiAppliedValidator",
                 "usdSkelValidators:SkelBindingApiValidator",
                 "usdGeomValidators:StageMetadataChecker"):
        assert need in names
    stage = Usd.Stage.CreateNew(str(tmp_path / "broken.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/Mesh")
    mesh.GetPrim().CreateAttribute("skel:blendShapes", Sdf.ValueTypeNames.TokenArray).Set(["a"])
    stage.GetRootLayer().Save()
    errors = _errors(validators, tmp_path / "broken.usda")
    assert any("SkelBindingApiAppliedValidator" in e for e in errors), errors
    assert any("StageMetadataChecker" in e for e in errors), errors  # no upAxis, no defaultPrim


# ----------------------------------------------------------------------------------------------
# names


def test_usd_names_of_correctives_digits_spaces_and_non_ascii():
    assert usd_name("corrective:rigid_tx") == "corrective__rigid_tx"
    assert usd_name("jawOpen") == "jawOpen"
    assert usd_name("3 mouth") == "_3_mouth"
    assert usd_name("bouche_fermée") == "bouche_ferm_e"
    assert usd_name("") == "_"
    assert usd_name("a.b-c") == "a_b_c"


@given(st.text(max_size=24))
def test_usd_name_is_always_an_identifier(name):
    tok = usd_name(name)
    assert Sdf.Path.IsValidIdentifier(tok)
    assert tok == usd_name(name)  # deterministic
    assert usd_name(tok) == tok  # a valid identifier maps to itself (":" never survives)


def test_colliding_names_are_an_error_before_any_file(bank, tmp_path):
    z = np.zeros((2, bank.n_vertices, 3), np.float32)
    a = fm.Animation(bank.neutral, bank.faces, z, np.zeros((3, 2)), 30.0,
                     basis_names=["mouth left", "mouth-left"])
    with pytest.raises(ValueError, match="'mouth left' and 'mouth-left' map to the same USD "
                                         "name 'mouth_left'"):
        save_usd(a, tmp_path / "a.usda")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# the synthetic face: layout, read-back, validators


@pytest.fixture(scope="module")
def synthetic(bank):
    """The embedded face's databank shapes plus a corrective layer (a rigid-like field, a
    localised field, an unused one), random weights, two invalid frames, a head rotation, and
    names USD cannot hold as they are."""
    rng = np.random.default_rng(0)
    n = np.asarray(bank.neutral, np.float32)
    shapes = np.asarray(bank.examples, np.float32) - n
    local = np.zeros_like(n)
    local[:40] = rng.normal(size=(40, 3)) * 0.1
    corr = np.stack([np.tile([0.5, 0.0, 0.0], (n.shape[0], 1)).astype(np.float32), local,
                     np.zeros_like(n)])
    basis = np.concatenate([shapes, corr])
    names = [*bank.example_names[:-1], "3 lèvres", "corrective:rigid_tx",
             "corrective:feature 2.1", "corrective:unused"]
    t = 24
    coeff = rng.uniform(-0.2, 1.0, size=(t, basis.shape[0])).astype(np.float32)
    valid = np.ones(t, bool)
    valid[[4, 17]] = False
    coeff[~valid] = 0
    ang = rng.normal(size=(t, 3)) * 0.1
    rot = np.stack([_rotation(a) for a in ang])
    rot[~valid] = np.eye(3)
    return fm.Animation(n, bank.faces, basis, coeff, 30.0, basis_names=names, valid=valid,
                        head_rotation=rot)


def _rotation(v) -> np.ndarray:
    """Rodrigues' formula (a reference independent of USD's quaternions)."""
    th = np.linalg.norm(v)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / th
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def _face_size(neutral) -> float:
    n = np.asarray(neutral, np.float64)
    return float(np.linalg.norm(n.max(0) - n.min(0)))


def _as_written(anim: fm.Animation) -> fm.Animation:
    """What the file holds: the client-range form of ``anim`` (every weight in [0, 1]; an element
    whose weights leave it as ``<name>_pos`` / ``<name>_neg`` shapes, docs/usd.md), which
    load_usd reads as it is (the same frames)."""
    return client_range(anim).animation


def _check_read_back(anim: fm.Animation, back: fm.Animation):
    """Neutral exact, every blend shape's offsets to SPARSE_TOLERANCE of the face size (exact
    where written), every frame's weights exact (float32) and in [0, 1], the frames (of the
    animation given) to 1e-5 relative."""
    source, anim = anim, _as_written(anim)
    c = np.asarray(back.coefficients)
    assert c.size == 0 or (c.min() >= 0 and c.max() <= 1)
    np.testing.assert_array_equal(np.asarray(back.neutral), np.asarray(anim.neutral, np.float32))
    np.testing.assert_array_equal(np.asarray(back.faces), np.asarray(anim.faces))
    assert back.basis_names == anim.basis_names
    size = _face_size(anim.neutral)
    err = np.abs(np.asarray(back.basis, np.float64) - np.asarray(anim.basis, np.float64))
    assert err.max(initial=0) <= SPARSE_TOLERANCE * size, err.max() / size
    w = np.where(np.asarray(anim.valid)[:, None], np.asarray(anim.coefficients, np.float32), 0)
    np.testing.assert_array_equal(np.asarray(back.coefficients), w)
    np.testing.assert_array_equal(np.asarray(back.valid), np.asarray(anim.valid))
    assert back.rate == anim.rate and back.units == anim.units
    a, b = source.frames(), back.frames()
    assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()
    return err.max(initial=0) / size


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_synthetic_face_writes_valid_usd_and_reads_back(synthetic, validators, tmp_path,
                                                        suffix):
    path = tmp_path / f"face{suffix}"
    assert save_usd(synthetic, path) == [path]
    assert _errors(validators, path) == []
    _check_read_back(synthetic, load_usd(path))
    head = path.read_bytes()[:9]
    assert head == b"#usda 1.0" if suffix == ".usda" else head[:8] == b"PXR-USDC"


@settings(max_examples=12, deadline=None)
@given(t=st.integers(1, 9), j=st.integers(0, 4), v=st.integers(3, 12), seed=st.integers(0, 99),
       sparsity=st.floats(0.0, 1.0), suffix=st.sampled_from(SUFFIXES),
       units=st.sampled_from(["mm", "cm", "m"]), rate=st.sampled_from([24.0, 29.97, 60.0]))
def test_any_small_animation_round_trips(tmp_path_factory, t, j, v, seed, sparsity, suffix,
                                         units, rate):
    """Random sizes, shapes that move any fraction of the vertices (none to all), invalid
    frames, any units and rate: the read-back rules of _check_read_back hold."""
    rng = np.random.default_rng(seed)
    faces = np.stack([np.arange(v - 2), np.arange(1, v - 1), np.arange(2, v)], 1)
    basis = rng.normal(size=(j, v, 3)) * (rng.uniform(size=(j, v, 1)) < sparsity)
    valid = rng.uniform(size=t) < 0.8
    coeff = rng.normal(size=(t, j)) * valid[:, None]
    anim = fm.Animation(rng.normal(size=(v, 3)), faces, basis, coeff, rate, valid=valid,
                        units=units, basis_names=[f"s{k}:{k % 2}" for k in range(j)])
    path = tmp_path_factory.mktemp("any") / f"a{suffix}"
    save_usd(anim, path)
    _check_read_back(anim, load_usd(path))


def test_float64_in_float64_out(synthetic, tmp_path, x64):
    """USD stores float32 (point3f, float[]): under x64 the file reads as float64 holding those
    float32 values."""
    a = fm.Animation(np.asarray(synthetic.neutral, np.float64), synthetic.faces,
                     np.asarray(synthetic.basis, np.float64),
                     np.asarray(synthetic.coefficients, np.float64), synthetic.rate)
    save_usd(a, tmp_path / "f64.usdc")
    back = load_usd(tmp_path / "f64.usdc")
    assert back.neutral.dtype == back.basis.dtype == back.coefficients.dtype == np.float64
    np.testing.assert_array_equal(np.asarray(back.coefficients),
                                  np.asarray(_as_written(a).coefficients).astype(np.float32))


def test_the_stage_layout(synthetic, tmp_path):
    """What a USD tool sees: the metadata, the prims, the binding, sparse shapes, T samples."""
    path = tmp_path / "face.usda"
    save_usd(synthetic, path)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01  # cm
    assert stage.GetTimeCodesPerSecond() == 30.0 == stage.GetFramesPerSecond()
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 23.0)
    root = stage.GetDefaultPrim()
    assert root.GetPath() == "/Face" and root.IsA(UsdSkel.Root)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Face/Mesh"))
    assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
    assert set(mesh.GetFaceVertexCountsAttr().Get()) == {3}
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()),
                                  np.asarray(synthetic.faces).reshape(-1))
    n = np.asarray(synthetic.neutral)
    assert_close(np.asarray(mesh.GetExtentAttr().Get()), np.stack([n.min(0), n.max(0)]))
    binding = UsdSkel.BindingAPI(mesh.GetPrim())
    assert mesh.GetPrim().HasAPI(UsdSkel.BindingAPI)
    written = _as_written(synthetic)  # the signed weights as _pos / _neg shapes
    tokens = [usd_name(x) for x in written.basis_names]
    assert list(binding.GetBlendShapesAttr().Get()) == tokens
    assert tokens[-8:] == ["_3_l_vres_pos", "_3_l_vres_neg", "corrective__rigid_tx_pos",
                           "corrective__rigid_tx_neg", "corrective__feature_2_1_pos",
                           "corrective__feature_2_1_neg", "corrective__unused_pos",
                           "corrective__unused_neg"]
    prim = mesh.GetPrim()  # how they map back onto the animation's own basis
    assert list(prim.GetAttribute("facemocap:clientRange:sourceNames").Get()) == \
        list(synthetic.basis_names)
    src = np.asarray(prim.GetAttribute("facemocap:clientRange:source").Get())
    scale = np.asarray(prim.GetAttribute("facemocap:clientRange:scale").Get())
    assert src[-2:].tolist() == [synthetic.n_basis - 1] * 2 and scale[-1] < 0 < scale[-2]
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    assert [str(t) for t in targets] == [f"/Face/Mesh/{t}" for t in tokens]
    v = synthetic.n_vertices
    shape = {t: UsdSkel.BlendShape(stage.GetPrimAtPath(f"/Face/Mesh/{t}")) for t in tokens}
    # the rigid field moves every vertex: all offsets, no pointIndices; the local one 40 of them
    assert not shape["corrective__rigid_tx_pos"].GetPointIndicesAttr().HasAuthoredValue()
    assert len(shape["corrective__rigid_tx_neg"].GetOffsetsAttr().Get()) == v
    np.testing.assert_array_equal(
        np.asarray(shape["corrective__feature_2_1_pos"].GetPointIndicesAttr().Get()),
        np.arange(40))
    assert len(shape["corrective__unused_neg"].GetOffsetsAttr().Get()) == 1
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(binding.GetSkeletonRel().GetTargets()[0]))
    assert list(skel.GetJointsAttr().Get()) == ["root"]
    src = UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets()
    anim = UsdSkel.Animation(stage.GetPrimAtPath(src[0]))
    assert list(anim.GetBlendShapesAttr().Get()) == tokens
    weights = anim.GetBlendShapeWeightsAttr()
    assert weights.GetTimeSamples() == [float(t) for t in range(24)]
    assert not np.asarray(weights.Get(4)).any() and not np.asarray(weights.Get(17)).any()
    np.testing.assert_array_equal(np.asarray(weights.Get(5)),
                                  np.asarray(written.coefficients)[5])
    assert (np.asarray(synthetic.coefficients) < 0).any()  # and no weight a client clamps:
    for t in range(24):
        assert 0 <= np.asarray(weights.Get(t)).min() <= np.asarray(weights.Get(t)).max() <= 1


def test_head_rotation_turns_the_face_in_usd(synthetic, tmp_path):
    """USD's own transform of the root at frame t takes a mesh point p to head_rotation[t] @ p
    (USD composes row vectors: the file must hold the transpose)."""
    path = tmp_path / "face.usdc"
    save_usd(synthetic, path)
    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath("/Face/Mesh")
    p = np.asarray(synthetic.neutral, np.float64)[:5]
    for t in (0, 9, 23):
        m = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(t)))
        world = p @ m[:3, :3] + m[3, :3]
        np.testing.assert_allclose(world, p @ np.asarray(synthetic.head_rotation[t]).T,
                                   atol=1e-5)
    back = load_usd(path)
    np.testing.assert_allclose(np.asarray(back.head_rotation),
                               np.asarray(synthetic.head_rotation), atol=1e-6)


@pytest.mark.parametrize("option", [{"shapes_only": True}, {"correctives": False}])
def test_shapes_only_leaves_the_correctives_out(synthetic, validators, tmp_path, option):
    path = tmp_path / "rig.usdc"
    save_usd(synthetic, path, **option)
    assert _errors(validators, path) == []
    back = load_usd(path)
    rig = synthetic.shapes_only()
    assert back.basis_names == _as_written(rig).basis_names and not back.corrective_names
    _check_read_back(rig, back)


def test_dense_animations_are_time_sampled_points(synthetic, validators, tmp_path):
    """A dense animation (offsets) has no blend-shape form: one points sample per frame, and
    dense=True writes a linear one that way too; the frames read back to 1e-5 relative."""
    frames = synthetic.frames()
    dense = fm.Animation.from_frames(frames, synthetic.faces, synthetic.rate,
                                     valid=np.asarray(synthetic.valid))
    for anim, kw, name in ((dense, {}, "dense.usdc"), (synthetic, {"dense": True}, "pts.usda")):
        path = tmp_path / name
        calls = []
        save_usd(anim, path, chunk_size=7, progress=calls.append, **kw)
        assert calls == [7, 7, 7, 3]
        assert _errors(validators, path) == []
        stage = Usd.Stage.Open(str(path))
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Face/Mesh"))
        assert mesh.GetPointsAttr().GetNumTimeSamples() == 24
        assert not mesh.GetPrim().HasAPI(UsdSkel.BindingAPI)
        back = load_usd(path)
        assert back.n_basis == 0 and back.offsets is not None
        got = back.frames()
        assert np.abs(got - anim.frames()).max() <= 1e-5 * np.abs(frames).max()
        np.testing.assert_array_equal(np.asarray(back.valid), np.asarray(synthetic.valid))


def test_save_animation_and_load_animation_choose_usd_by_suffix(synthetic, tmp_path):
    assert {".usd", ".usda", ".usdc"} <= set(fm.io.animation_formats("write"))
    assert {".usd", ".usda", ".usdc"} <= set(fm.io.animation_formats("read"))
    for suffix in SUFFIXES:
        path = tmp_path / f"a{suffix}"

        class Bar:
            n = 0

            def update(self, k):
                Bar.n += k

        assert fm.save_animation(synthetic, path, progress=Bar().update) == [path]
        assert Bar.n == synthetic.n_frames
        _check_read_back(synthetic, fm.load_animation(path))
    assert fm.save_usd is save_usd and fm.load_usd is load_usd


def test_writes_are_atomic(synthetic, tmp_path, monkeypatch):
    """Ctrl-C while the stage is built, or a temporary file that does not read back: the old
    file stays, and no temporary file is left."""
    path = tmp_path / "face.usdc"
    save_usd(synthetic.slice(0, 3), path)
    old = path.read_bytes()

    def interrupt(n):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        save_usd(synthetic, path, progress=interrupt)
    assert path.read_bytes() == old and sorted(tmp_path.iterdir()) == [path]

    from facemocap_jax.io import _usd

    def truncate(tmp, path):
        Path(tmp).write_bytes(b"PXR-USDC")
        return real(tmp, path)

    real = _usd._verify
    monkeypatch.setattr(_usd, "_verify", truncate)
    with pytest.raises(OSError, match="does not read back as a USD layer"):
        save_usd(synthetic, path)
    assert path.read_bytes() == old and sorted(tmp_path.iterdir()) == [path]


def test_bad_input_names_the_argument(synthetic, tmp_path):
    with pytest.raises(ValueError, match="anim must be a facemocap_jax.Animation"):
        save_usd(np.zeros(3), tmp_path / "a.usda")
    with pytest.raises(ValueError, match=r"path must end in one of \.usd, \.usda, \.usdc"):
        save_usd(synthetic, tmp_path / "a.usdz")
    with pytest.raises(ValueError, match="shapes_only must be a bool, got str"):
        save_usd(synthetic, tmp_path / "a.usda", shapes_only="yes")
    with pytest.raises(ValueError, match="chunk_size"):
        save_usd(synthetic, tmp_path / "a.usda", chunk_size=0)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_usd(synthetic, tmp_path / "missing" / "a.usda")
    assert list(tmp_path.iterdir()) == []
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\n(\n  this is not usd\n")
    with pytest.raises(fm.MeshFormatError, match="not a readable USD file"):
        load_usd(bad)
    empty = tmp_path / "empty.usda"
    stage = Usd.Stage.CreateNew(str(empty))
    stage.GetRootLayer().Save()
    with pytest.raises(fm.MeshFormatError, match="no Mesh prim"):
        load_usd(empty)
    with pytest.raises(FileNotFoundError):
        load_usd(tmp_path / "nothing.usdc")


# ----------------------------------------------------------------------------------------------
# a file we did not write


def _foreign_stage(path: Path):
    """A valid UsdSkel face of another tool: Z up, metres, a quad, the mesh under a translated
    Xform, BlendShape prims named unlike their tokens, no pointIndices, and a SkelAnimation
    whose blendShapes order differs from the binding's (and lacks one shape)."""
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0.5, 0.2]], np.float32)
    offs = {"a": np.eye(5, 3, dtype=np.float32), "b": np.full((5, 3), 0.25, np.float32),
            "c": -np.arange(15, dtype=np.float32).reshape(5, 3) / 10}
    w_c = np.linspace(0, 1, 5, dtype=np.float32)
    w_a = np.linspace(1, 0, 5, dtype=np.float32) ** 2
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(24)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(4)
    root = UsdSkel.Root.Define(stage, "/Character")
    stage.SetDefaultPrim(root.GetPrim())
    geo = UsdGeom.Xform.Define(stage, "/Character/Geo")
    geo.AddTranslateOp().Set(Gf.Vec3d(1, 2, 3))
    mesh = UsdGeom.Mesh.Define(stage, "/Character/Geo/Head")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr([4, 3])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 1, 4, 2])
    targets = []
    for tok, prim_name in (("a", "ShapeAlpha"), ("b", "ShapeBeta"), ("c", "ShapeGamma")):
        bs = UsdSkel.BlendShape.Define(stage, f"/Character/Shapes/{prim_name}")
        bs.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offs[tok]))
        targets.append(bs.GetPath())
    skel = UsdSkel.Skeleton.Define(stage, "/Character/Rig")
    skel.CreateJointsAttr(["head", "head/jaw"])
    eye = Vt.Matrix4dArray([Gf.Matrix4d(1), Gf.Matrix4d(1)])
    skel.CreateBindTransformsAttr(eye)
    skel.CreateRestTransformsAttr(eye)
    anim = UsdSkel.Animation.Define(stage, "/Character/Rig/Clip")
    anim.CreateBlendShapesAttr(["c", "a"])
    wattr = anim.CreateBlendShapeWeightsAttr()
    for t in range(5):
        wattr.Set(Vt.FloatArray([float(w_c[t]), float(w_a[t])]), t)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets(
        [anim.GetPath()])
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateBlendShapesAttr(["a", "b", "c"])
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    stage.GetRootLayer().Save()
    return pts, offs, w_a, w_c


def test_a_foreign_usdskel_face_reads(validators, tmp_path):
    path = tmp_path / "other.usda"
    pts, offs, w_a, w_c = _foreign_stage(path)
    assert _errors(validators, path) == []  # a valid file, not only one we can parse
    back = load_usd(path)
    z_to_y = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)  # (x, y, z) -> (x, z, -y)
    np.testing.assert_allclose(np.asarray(back.neutral), (pts + [1, 2, 3]) @ z_to_y, atol=1e-6)
    assert back.neutral[0, 1] == pytest.approx(3.0)  # the Xform's z = 3 is now up
    np.testing.assert_array_equal(np.asarray(back.faces), [[0, 1, 2], [0, 2, 3], [1, 4, 2]])
    assert back.basis_names == ("a", "b", "c")
    for k, tok in enumerate("abc"):
        np.testing.assert_allclose(np.asarray(back.basis[k]), offs[tok] @ z_to_y, atol=1e-6)
    want = np.stack([w_a, np.zeros(5, np.float32), w_c], axis=1)  # b is not animated: 0
    np.testing.assert_array_equal(np.asarray(back.coefficients), want)
    assert back.rate == 24.0 and back.units == "m" and np.asarray(back.valid).all()
    assert back.head_rotation is None


def test_a_foreign_animated_transform_is_taken_at_its_first_sample(tmp_path):
    """A transform with time samples and no default value (a tool's animated Xform) places the
    rest mesh at the first sample, not at the identity."""
    path = tmp_path / "moving.usda"
    pts, _, _, _ = _foreign_stage(path)
    stage = Usd.Stage.Open(str(path))
    op = UsdGeom.Xformable(stage.GetPrimAtPath("/Character/Geo")).GetOrderedXformOps()[0]
    op.GetAttr().Clear()
    op.Set(Gf.Vec3d(5, 0, 0), 0)
    op.Set(Gf.Vec3d(9, 0, 0), 4)
    stage.GetRootLayer().Save()
    back = load_usd(path)
    z_to_y = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)
    np.testing.assert_allclose(np.asarray(back.neutral), (pts + [5, 0, 0]) @ z_to_y, atol=1e-6)


def test_foreign_inches_are_scaled_to_cm(tmp_path):
    path = tmp_path / "inch.usda"
    pts, offs, _, _ = _foreign_stage(path)
    stage = Usd.Stage.Open(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.inches)
    stage.GetRootLayer().Save()
    back = load_usd(path)
    assert back.units == "cm"
    # b = 0.25 in, all three axes; Z up -> Y up turns (x, y, z) into (x, z, -y)
    np.testing.assert_allclose(np.asarray(back.basis[1]),
                               np.tile([0.635, 0.635, -0.635], (5, 1)), rtol=1e-6)


# ----------------------------------------------------------------------------------------------
# a real ICT reconstruction (shapes53 and the hybrid's corrective layer)


@pytest.fixture(scope="module")
def ict_rec(data_dir):
    take = fm.datasets.load_animface(data_dir, take="Jaw").frames(0, 300)
    bank = fm.databank_from_ict(data_dir / "ict" / "ict_facekit_face.npz", bank="shapes53")
    rec = fm.reconstruct(take, bank, marker_map=fm.animface_ict_map(),
                         rigid=mpeg4.ANIMFACE_RIGID, scale_pairs=fm.ANIMFACE_SCALE_PAIRS)
    return rec.animation, bank


@pytest.mark.slow
@pytest.mark.real_data
def test_real_ict_reconstruction_is_valid_usd_and_reads_back(ict_rec, validators, tmp_path,
                                                             record_property):
    anim, bank = ict_rec
    assert anim.basis_names[:53] == bank.example_names
    assert anim.n_basis > 53 and anim.corrective_names  # the hybrid's corrective layer is on
    for suffix in (".usda", ".usdc"):
        path = tmp_path / f"jaw{suffix}"
        save_usd(anim, path)
        assert _errors(validators, path) == [], suffix
        rel = _check_read_back(anim, load_usd(path))
        record_property(f"usd_offset_error_over_face_size{suffix}", float(rel))
    # ICT shapes are sparse: most BlendShapes carry pointIndices, and the file is smaller
    stage = Usd.Stage.Open(str(tmp_path / "jaw.usdc"))
    tokens = [usd_name(n) for n in anim.basis_names[:53]]
    sparse = [t for t in tokens if UsdSkel.BlendShape(stage.GetPrimAtPath(
        f"/Face/Mesh/{t}")).GetPointIndicesAttr().HasAuthoredValue()]
    assert len(sparse) > 40, len(sparse)
    dense_bytes = (_as_written(anim).n_basis * anim.n_vertices * 12)
    assert (tmp_path / "jaw.usdc").stat().st_size < dense_bytes


# ----------------------------------------------------------------------------------------------
# the command line


@pytest.mark.slow
def test_cli_reconstruct_writes_usdc(tmp_path, validators):
    """``facemocap reconstruct`` in a subprocess: --out x.usdc and --format usdc into a folder."""
    sim = fm.datasets.synthetic_take(n_frames=20, seed=1, weights="convex", noise=0.005)
    take = tmp_path / "take.csv"
    fm.save_marker_csv(sim.take, take)
    folder = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "facemocap_jax.cli", "reconstruct", str(take),
                        "--solver", "lsq", "--reference", str(sim.reference_frame),
                        "--out", str(folder), "--format", "usdc"], capture_output=True,
                       text=True, timeout=300, cwd=str(REPO))
    assert r.returncode == 0, r.stderr[-3000:]
    out = folder / "take.usdc"
    assert out.read_bytes()[:8] == b"PXR-USDC"
    assert _errors(validators, out) == []
    back = load_usd(out)
    assert back.n_frames == 20 and back.basis_names[0] == "neutral"
    err = np.linalg.norm(back.frames() - np.asarray(sim.dense), axis=-1)
    assert np.sqrt(np.mean(err**2)) < 0.05  # cm: the solve's own accuracy survives the file


# ----------------------------------------------------------------------------------------------
# Blender


_BLENDER_PROBE = r"""
import json, sys
import bpy
path, turning, back = sys.argv[sys.argv.index("--") + 1:]
out = {"version": bpy.app.version_string, "usd": bool(bpy.app.build_options.usd)}
if out["usd"]:
    # the head rotation: the SkelRoot's world matrix per frame
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=turning)
    root = bpy.data.objects["Face"]
    out["root_constraints"] = [c.type for c in root.constraints]
    out["root_matrix"] = {}
    for f in (0, 9):
        bpy.context.scene.frame_set(f)
        out["root_matrix"][f] = [list(r)[:3] for r in root.matrix_world.to_3x3()]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=path)
    for ob in bpy.context.scene.objects:
        if ob.type == "MESH":
            sk = ob.data.shape_keys
            out["n_vertices"] = len(ob.data.vertices)
            out["n_faces"] = len(ob.data.polygons)
            out["shape_keys"] = [k.name for k in sk.key_blocks] if sk else []
            if sk and sk.animation_data and sk.animation_data.action:
                act = sk.animation_data.action
                out["range"] = list(act.frame_range)
                out["curves"] = {fc.data_path: [fc.evaluate(f) for f in (0, 5, 9)]
                                 for fc in act.fcurves}
            if sk:
                key = sk.key_blocks[1]
                out["key1_v0"] = list(key.data[0].co)
    # and out again: Blender's own UsdSkel export of what it imported (another tool's file)
    bpy.ops.wm.usd_export(filepath=back, export_animation=True, export_shapekeys=True)
print("PROBE" + json.dumps(out))
"""


def _blenders():
    """(id, command prefix) of each Blender here: Debian's ``blender`` and, when
    FACEMOCAP_BPY_PYTHON names a Python with PyPI's ``bpy`` module, that one."""
    py = os.environ.get("FACEMOCAP_BPY_PYTHON")
    return [pytest.param("debian-blender", ["blender", "-b", "--factory-startup", "--python"],
                         id="debian-blender"),
            pytest.param("bpy-module", [py] if py else None, id="bpy-module")]


@pytest.mark.slow
@pytest.mark.parametrize("which,prefix", _blenders())
def test_blender_imports_the_usd_face(synthetic, tmp_path, which, prefix):
    """Blender's USD importer brings in the mesh and the blend shapes as shape keys with their
    weight curves. Debian's 3.4.1 is built without USD (no ``wm.usd_import``): that case is
    skipped with its reason (docs/usd.md); PyPI's ``bpy`` 4.2 imports them."""
    if which == "debian-blender":
        need_tool("blender")
    elif prefix is None:
        pytest.skip("FACEMOCAP_BPY_PYTHON (a Python with `pip install bpy`) not set")
    short = synthetic.slice(0, 10)
    save_usd(short, tmp_path / "turning.usdc")
    # and without the head rotation, for the round trip through Blender's export
    anim = fm.Animation(short.neutral, short.faces, short.basis, short.coefficients, short.rate,
                        basis_names=short.basis_names, valid=short.valid)
    path = tmp_path / "face.usdc"
    save_usd(anim, path)
    (tmp_path / "probe.py").write_text(_BLENDER_PROBE)
    env = dict(os.environ, PYTHONHOME="/usr") if which == "debian-blender" else None
    r = subprocess.run([*prefix, str(tmp_path / "probe.py"), "--", str(path),
                        str(tmp_path / "turning.usdc"), str(tmp_path / "blender.usda")],
                       capture_output=True, text=True, timeout=300, env=env)
    line = next((x for x in r.stdout.splitlines() if x.startswith("PROBE")), None)
    assert line is not None, r.stdout[-2000:] + r.stderr[-2000:]
    got = json.loads(line[5:])
    if not got["usd"]:
        pytest.skip(f"Blender {got['version']} ({which}) is built without USD "
                    "(bpy.app.build_options.usd is False): it has no USD importer")
    assert got["n_vertices"] == anim.n_vertices and got["n_faces"] == anim.faces.shape[0]
    written = _as_written(anim)  # what the file holds: every weight in [0, 1]
    tokens = [usd_name(n) for n in written.basis_names]
    assert got["shape_keys"] == ["Basis", *tokens]
    np.testing.assert_allclose(got["key1_v0"],
                               np.asarray(written.neutral[0] + written.basis[0, 0]), atol=1e-5)
    assert got["range"] == [0.0, 9.0]
    # the head turns in Blender: its Z-up world is USD's Y-up one turned +90 deg about x
    y_to_z = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)
    assert got["root_constraints"] == ["TRANSFORM_CACHE"]
    for f in (0, 9):
        np.testing.assert_allclose(got["root_matrix"][str(f)],
                                   y_to_z @ np.asarray(short.head_rotation[f]), atol=1e-5)
    w = np.asarray(written.coefficients)
    for k, tok in enumerate(tokens):
        curve = got["curves"][f'key_blocks["{tok}"].value']
        np.testing.assert_allclose(curve, w[[0, 5, 9], k], atol=1e-6)
    # Blender's export reads back: Z up with the face under a rotated Xform, metres, a joint
    # binding, every shape with pointIndices. Blender keeps the numbers of the file it imported
    # (its importer does not apply metersPerUnit) and its scene's 24 fps.
    theirs = load_usd(tmp_path / "blender.usda")
    assert theirs.units == "m" and theirs.rate == 24.0 and theirs.n_frames == 10
    # names: the tokens (no facemocap:basisNames there), the corrective prefix read back
    assert theirs.basis_names == tuple("corrective:" + t[12:] if t.startswith("corrective__")
                                       else t for t in tokens)
    assert theirs.basis_names[-3:] == ("corrective:rigid_tx", "corrective:feature_2_1",
                                       "corrective:unused")  # in [0, 1] over these frames
    assert theirs.basis_names[-5:-3] == ("_3_l_vres_pos", "_3_l_vres_neg")  # signed: as two
    np.testing.assert_array_equal(np.asarray(theirs.faces), np.asarray(anim.faces))
    scale = np.abs(np.asarray(anim.neutral)).max()
    np.testing.assert_allclose(np.asarray(theirs.neutral), np.asarray(anim.neutral),
                               atol=1e-6 * scale)
    np.testing.assert_allclose(np.asarray(theirs.basis), np.asarray(written.basis),  # sparsity
                               atol=SPARSE_TOLERANCE * _face_size(anim.neutral) + 1e-6 * scale)
    # Blender evaluates a shape key's value within its slider range, [0, 1] by default (its
    # export clips the weights its import kept on the curves): the signed weights were written
    # as _pos / _neg shapes with weights in [0, 1], so nothing is clipped and the face survives
    assert (np.asarray(anim.coefficients) < 0).any() and 0 <= w.min() <= w.max() <= 1
    np.testing.assert_allclose(np.asarray(theirs.coefficients), w, atol=1e-6)
    np.testing.assert_allclose(theirs.frames(), anim.frames(),
                               atol=1e-4 * _face_size(anim.neutral))


def test_cli_info_describes_a_usd_animation(synthetic, tmp_path, capsys):
    from facemocap_jax.cli import main

    p = tmp_path / "face.usdc"
    fm.save_animation(synthetic, p)
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out.strip()
    w = _as_written(synthetic)  # the file's shapes: each signed one as _pos and _neg
    assert (w.n_basis, len(w.corrective_names)) == (28, 6)
    assert out.startswith(f"{p}: animation, 24 frames x {synthetic.n_vertices} vertices, "
                          f"{w.n_basis} morph targets (22 shapes + 6 corrective), 30 fps")
