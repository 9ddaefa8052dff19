"""Bad-input regressions across the public API (a fresh-eyes review).

Every case here used to crash deep inside (TypeError / AttributeError / ZeroDivisionError /
TracerArrayConversionError), or to accept a bad value silently. Each must now raise a
``ValueError`` (or ``FileNotFoundError``) whose message names the argument, before any heavy
work; a few cases check that an edge case (0 frames) now works. Small inputs only: fast.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import facemocap_jax as fm


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(1)
    return fm.Mesh(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64))


@pytest.fixture(scope="module")
def faces_pair():
    f0 = fm.datasets.synthetic_face(n_rings=16, n_segments=16)
    f1 = fm.datasets.synthetic_face(identity=1, n_rings=16, n_segments=16)
    return f0, f1


@pytest.fixture(scope="module")
def bank():
    return fm.databank_from_synthetic(feature_names=fm.mpeg4.DEFAULT_MARKERS)


@pytest.fixture(scope="module")
def take():
    return fm.datasets.synthetic_take(n_frames=4).take


def _raises(fn, match, exc=ValueError):
    with pytest.raises(exc, match=match):
        fn()


# ----------------------------------------------------------------------------------------------
# subdivision


def test_apply_loop_operator_rejects_a_non_operator(sphere):
    _raises(lambda: fm.apply_loop_operator("x", sphere.vertices), r"op must be a LoopOperator")
    _raises(lambda: fm.apply_loop_operator(None, sphere.vertices), r"op must be a LoopOperator")


@pytest.mark.slow
def test_loop_subdivide_under_jit_says_to_build_the_operator_outside(sphere):
    _raises(lambda: jax.jit(fm.loop_subdivide)(sphere), r"mesh\.faces must be concrete")
    # the documented jittable path works
    op = fm.loop_subdivision_operator(sphere.faces, sphere.n_vertices)
    out = jax.jit(fm.apply_loop_operator)(op, sphere.vertices)
    np.testing.assert_allclose(np.asarray(out), np.asarray(fm.loop_subdivide(sphere).vertices),
                               rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("ref, match", [
    ("x", r"ref_faces must be an integer array"),
    (np.zeros((0, 3), np.int64), r"ref_faces must have shape"),
    (np.zeros((4, 2), np.int64), r"ref_faces must have shape"),
])
def test_loop_reference_permutation_checks_ref_faces(sphere, ref, match):
    _raises(lambda: fm.loop_reference_permutation(sphere.faces, sphere.n_vertices, ref), match)


@pytest.mark.parametrize("kw, match", [
    (dict(faces="x"), r"faces must be an integer array"),
    (dict(n_vertices=0), r"n_vertices must be"),
    (dict(iterations=-1), r"iterations must be"),
])
def test_loop_reference_permutation_checks_coarse_inputs(sphere, kw, match):
    args = dict(faces=sphere.faces, n_vertices=sphere.n_vertices, iterations=1)
    args.update(kw)
    ref = fm.loop_subdivide(sphere).faces
    _raises(lambda: fm.loop_reference_permutation(args["faces"], args["n_vertices"], ref,
                                                  iterations=args["iterations"]), match)


# ----------------------------------------------------------------------------------------------
# projection


def test_axis_strings_name_the_argument(sphere):
    _raises(lambda: fm.cylindrical_index(sphere, axis_direction="y"), r"axis_direction must be")
    _raises(lambda: fm.cylindrical_index(sphere, axis_origin="c"), r"axis_origin must be")
    idx = fm.cylindrical_index(sphere)
    pts = np.zeros((2, 3), np.float32) + np.float32(0.5)
    _raises(lambda: fm.project_cylindrical(pts, idx, axis_direction="y"),
            r"axis_direction must be")


@pytest.mark.slow
def test_index_building_under_jit_is_a_clear_error(sphere):
    pts = np.full((3, 3), 0.3, np.float32)
    _raises(lambda: jax.jit(fm.cylindrical_index)(sphere), r"scan must be concrete")
    _raises(lambda: jax.jit(fm.project_cylindrical)(pts, sphere), r"scan must be concrete")
    idx = fm.cylindrical_index(sphere)
    a = jax.jit(fm.project_cylindrical)(pts, idx)
    b = fm.project_cylindrical(pts, idx)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_snap_to_surface_does_not_offer_a_cylindex(sphere):
    idx = fm.cylindrical_index(sphere)
    with pytest.raises(ValueError, match=r"scan must be a Mesh or a \(vertices, faces\) tuple, "
                                         r"got CylIndex"):
        fm.snap_to_surface(np.zeros((2, 3), np.float32), idx)


# ----------------------------------------------------------------------------------------------
# markers, pipeline helpers, types


def test_fit_rigid_zero_points():
    z = np.zeros((0, 3), np.float32)
    _raises(lambda: fm.fit_rigid(z, z), r"source must hold at least one point")
    _raises(lambda: fm.fit_rigid(z[None], z[None]), r"source must hold at least one point")


def test_align_to_databank_shapes_and_types():
    a = np.random.default_rng(0).normal(size=(6, 3))
    _raises(lambda: fm.align_to_databank(a, a[:5]), r"model_neutral must have shape \(6, 3\)")
    _raises(lambda: fm.align_to_databank("x", a), r"mocap_neutral must be a float array")
    _raises(lambda: fm.align_to_databank(a[:, :2], a[:, :2]), r"mocap_neutral must have shape")
    r = fm.align_to_databank(a, a)
    np.testing.assert_allclose(r, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("names", [None, 3, 1.5])
def test_marker_take_names_not_a_sequence(names):
    _raises(lambda: fm.MarkerTake(np.zeros((2, 1, 3), np.float32), names, 30.0),
            r"names must be a sequence of marker names")


@pytest.mark.parametrize("which", ["feature_names", "example_names"])
def test_databank_names_not_a_sequence(which):
    v = np.eye(3, dtype=np.float32)
    args = dict(neutral=v, examples=v[None], faces=np.array([[0, 1, 2]]),
                feature_idx=np.array([0]), feature_names=("a",), example_names=("e",))
    args[which] = None
    _raises(lambda: fm.Databank(**args), rf"{which} must be a sequence of names")


# ----------------------------------------------------------------------------------------------
# io


def test_save_obj_sequence_argument_types(tmp_path, sphere):
    frames = np.stack([np.asarray(sphere.vertices)] * 2)
    _raises(lambda: fm.save_obj_sequence(tmp_path, frames, sphere.faces, prefix=3),
            r"prefix must be a str, got int")
    _raises(lambda: fm.save_obj_sequence(None, frames, sphere.faces), r"folder must be a str")
    assert list(tmp_path.iterdir()) == []          # nothing half-written
    paths = fm.save_obj_sequence(tmp_path, frames, sphere.faces, prefix="f")
    assert [p.name for p in paths] == ["f00000.obj", "f00001.obj"]


# ----------------------------------------------------------------------------------------------
# retarget


@pytest.mark.slow
def test_apply_clone_zero_frames(faces_pair):
    f0, f1 = faces_pair
    cmap = fm.clone_map(f0.neutral, f1.neutral, warn=False)
    empty = np.zeros((0, f0.neutral.n_vertices, 3), np.float32)
    out, ok, status = fm.apply_clone(cmap, empty)
    assert out.shape == (0, f1.neutral.n_vertices, 3) and ok.shape == (0,)
    assert status.shape == (0,)
    # and one frame still matches the batch path
    one = np.asarray(f0.expressions[:1])
    np.testing.assert_allclose(np.asarray(fm.apply_clone(cmap, one[0]).frames),
                               np.asarray(fm.apply_clone(cmap, one).frames)[0], rtol=1e-6,
                               atol=1e-6)


@pytest.mark.parametrize("kw, match", [
    (dict(projection="x"), r"projection must be one of"),
    (dict(kernel="x"), r"kernel must be one of"),
])
def test_clone_map_same_topology_still_checks_options(faces_pair, kw, match):
    f0, f1 = faces_pair
    _raises(lambda: fm.clone_map(f0.neutral, f1.neutral, warn=False, **kw), match)


def test_local_frames_under_jit(faces_pair):
    _raises(lambda: jax.jit(fm.local_frames)(faces_pair[0].neutral), r"mesh\.faces must be concrete")


# ----------------------------------------------------------------------------------------------
# datasets, parameterize


@pytest.mark.parametrize("fn", ["load_ict", "load_animface", "load_facecap",
                                "load_lee_perry_smith", "data_dir"])
@pytest.mark.parametrize("path", [3, b"/tmp", 1.5])
def test_dataset_paths_of_the_wrong_type(fn, path):
    _raises(lambda: getattr(fm.datasets, fn)(path), r"path must be None, a str or an os\.PathLike")


def test_dataset_missing_folder_is_file_not_found(tmp_path):
    for fn in ("load_ict", "load_animface", "load_facecap", "load_lee_perry_smith", "data_dir"):
        with pytest.raises(FileNotFoundError):
            getattr(fm.datasets, fn)(tmp_path / "nope")


@pytest.mark.parametrize("kw, match", [
    (dict(key="x"), r"key must be a JAX PRNG key"),
    (dict(key=np.zeros(3)), r"key must be a JAX PRNG key"),
    (dict(seed=-1), r"seed must be finite and >= 0"),
    (dict(seed=1.5), r"seed must be an integer"),
])
def test_synthetic_take_key_and_seed(kw, match):
    _raises(lambda: fm.datasets.synthetic_take(n_frames=3, **kw), match)


@pytest.mark.slow
def test_synthetic_take_keys_agree():
    a = fm.datasets.synthetic_take(n_frames=3, key=jax.random.key(0)).take.positions
    b = fm.datasets.synthetic_take(n_frames=3, key=jax.random.PRNGKey(0)).take.positions
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("kw, match", [
    (dict(feature_idx="a"), r"feature_idx must be an integer array"),
    (dict(feature_idx=[0.5]), r"feature_idx must hold integer indices"),
    (dict(aggressiveness=-1), r"aggressiveness must be finite and > 0"),
    (dict(aggressiveness="a"), r"aggressiveness must be a number"),
])
def test_decimate_face_arguments(sphere, kw, match):
    _raises(lambda: fm.decimate_face(fm.loop_subdivide(sphere), target_faces=100, **kw), match)


# ----------------------------------------------------------------------------------------------
# reconstruct: checked before any work


def _ga():
    return fm.GA(key=jax.random.key(0), generations=1)


@pytest.mark.parametrize("kw, match", [
    (dict(take="x"), r"take must be a facemocap_jax\.MarkerTake"),
    (dict(source="x"), r"source must be a facemocap_jax\.Calibration or Databank"),
    (dict(performer_neutral="x"), r"performer_neutral must be a facemocap_jax\.Mesh"),
    (dict(scale_pairs=[1, 2]), r"scale_pairs must be a sequence of \(name, name\) pairs"),
    (dict(scale_pairs="ab"), r"scale_pairs must be a sequence of \(name, name\) pairs"),
    (dict(solver="ga"), r"solver='ga' is now fm\.GA\(\.\.\.\)"),
    (dict(solver=fm.GA()), r"GA needs a PRNG key"),
])
def test_reconstruct_arguments(take, bank, kw, match):
    args = dict(take=take, source=bank, solver=_ga())
    args.update(kw)
    t, b = args.pop("take"), args.pop("source")
    _raises(lambda: fm.reconstruct(t, b, **args), match)


def test_solver_settings_are_checked_when_made():
    _raises(lambda: fm.GA(key=jax.random.key(0), generations=1, constraint="x"),
            r"constraint must be one of")
    _raises(lambda: fm.LSQ(constraint="x"), r"constraint must be one of")
    _raises(lambda: fm.Hybrid(mix=2.0), r"mix must be in \[0, 1\]")


@pytest.mark.parametrize("kw, match", [
    (dict(databank="x"), r"databank must be a facemocap_jax\.Databank"),
    (dict(align="no"), r"align must be a bool"),
    (dict(scale=0.0), r"scale must be finite and > 0"),
    (dict(scale=float("nan")), r"scale must be finite and > 0"),
    (dict(scale="a"), r"scale must be a number"),
])
def test_calibrate_arguments(take, bank, kw, match):
    """``scale=`` and ``align=`` moved from reconstruct to fm.calibrate."""
    args = dict(databank=bank, solver=_ga())
    args.update(kw)
    b = args.pop("databank")
    _raises(lambda: fm.calibrate(take, b, **args), match)


# ----------------------------------------------------------------------------------------------
# read-only inputs are accepted and never modified


@pytest.mark.slow
def test_read_only_inputs_are_not_modified(sphere, faces_pair):
    rng = np.random.default_rng(0)
    src = rng.normal(size=(8, 3)).astype(np.float32)
    tgt = (src + np.float32(0.1)).astype(np.float32)
    pts = rng.normal(size=(5, 3)).astype(np.float32)
    f0, f1 = faces_pair
    frames = np.asarray(f0.expressions[:2])
    arrays = [src, tgt, pts, frames, np.asarray(sphere.vertices).copy()]
    for a in arrays:
        a.setflags(write=False)
    before = [a.copy() for a in arrays]
    fm.rbf_deform(pts, src, tgt)
    fm.fit_rigid(src, tgt)
    op = fm.loop_subdivision_operator(sphere.faces, sphere.n_vertices)
    op(arrays[4])
    fm.project_cylindrical(pts, sphere)
    fm.apply_clone(fm.clone_map(f0.neutral, f1.neutral, warn=False), frames)
    for a, b in zip(arrays, before):
        np.testing.assert_array_equal(a, b)
    assert isinstance(fm.rbf_deform(jnp.asarray(pts), src, tgt), jax.Array)


def test_numeric_strings_are_not_numbers():
    from facemocap_jax._validate import check_positive

    with pytest.raises(ValueError, match="iterations must be a number, got the string '2'"):
        check_positive("2", "iterations", integer=True)
    with pytest.raises(ValueError, match="rate"):
        fm.MarkerTake(positions=np.zeros((2, 1, 3)), names=["a"], rate="60")


@pytest.mark.slow
def test_blend_rejects_nan_weights_and_promotes_dtypes():
    bank = fm.databank_from_synthetic(fm.datasets.synthetic_face(n_rings=16, n_segments=16),
                                      feature_names=fm.mpeg4.DEFAULT_MARKERS)
    w = np.zeros((2, bank.n_examples), np.float32)
    w[1, 0] = np.nan
    for f in (fm.blend, fm.blend_features):
        with pytest.raises(ValueError, match="weights must not contain NaN"):
            f(bank, w)
    with jax.enable_x64(True):
        out = fm.blend(bank, np.full((1, bank.n_examples), 1.0 / bank.n_examples))
        assert out.dtype == np.float64  # float32 bank, float64 weights: the wider type
        t = np.asarray(bank.neutral)[np.asarray(bank.feature_idx)].astype(np.float64)
        res = fm.lsq_blend(bank, t, constraint="convex")
        assert bool(res.valid) and float(res.fitness) < 1e-6


def test_databank_builders_reject_bad_names_and_paths(tmp_path):
    with pytest.raises(ValueError, match="feature_names must be a sequence"):
        fm.databank_from_synthetic(feature_names="4.1")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        fm.databank_from_ict(tmp_path / "nope.npz")


# ----------------------------------------------------------------------------------------------
# zero-area meshes and overflowing values (issue 12, item 10 and the sweep in reliability.md)


def _zero_area(mesh):
    v = np.asarray(mesh.vertices)
    line = np.stack([v[:, 0], 2 * v[:, 0], 3 * v[:, 0]], axis=1).astype(v.dtype)
    return {"identical": fm.Mesh(np.zeros_like(v), mesh.faces), "collinear": fm.Mesh(line,
                                                                                     mesh.faces)}


def test_zero_area_performer_and_scan_are_refused(faces_pair, bank, take):
    f0, f1 = faces_pair
    frames = np.asarray(f0.expressions[:2])
    for kind, flat in _zero_area(f1.neutral).items():
        match = rf"target_neutral has zero area: .* are {kind}"
        _raises(lambda flat=flat: fm.clone_map(f0.neutral, flat, warn=False), match)
        _raises(lambda flat=flat: fm.clone_motion(f0.neutral, frames, flat), match)
        _raises(lambda flat=flat: fm.clone_map(flat, f1.neutral, warn=False),
                r"source_neutral has zero area")
        _raises(lambda flat=flat: fm.cylindrical_index(flat), rf"scan has zero area: .* {kind}")
        _raises(lambda flat=flat: fm.project_cylindrical(np.zeros((2, 3), np.float32), flat),
                r"scan has zero area")
        gl = np.arange(0, 40, 5)
        sl = np.asarray(f1.neutral.vertices)[gl]
        _raises(lambda flat=flat: fm.parameterize(f0.neutral, gl, flat, sl),
                r"scan has zero area")
        _raises(lambda flat=flat: fm.parameterize(flat, gl, f1.neutral, sl),
                r"generic has zero area")
    perf = _zero_area(fm.Mesh(bank.neutral, bank.faces))["identical"]
    _raises(lambda: fm.reconstruct(take, bank, solver=fm.LSQ(), performer_neutral=perf),
            r"performer_neutral has zero area")
    v = np.asarray(f1.neutral.vertices).copy()
    v[0] = 1e30  # one corrupt coordinate: not "collinear" but named as what it is
    _raises(lambda: fm.cylindrical_index(fm.Mesh(v, f1.neutral.faces)),
            r"scan is numerically a line: a vertex lies 1.73e\+30 from the median vertex")
    flat_z = np.asarray(f1.neutral.vertices).copy()
    flat_z[:, 2] = 0  # planar is a surface
    fm.cylindrical_index(fm.Mesh(flat_z, f1.neutral.faces))


@pytest.mark.slow
def test_rbf_and_subdivision_refuse_inf_and_name_overflow(sphere):
    rng = np.random.default_rng(1)
    src = rng.normal(size=(12, 3)).astype(np.float32)
    warp = fm.rbf_fit(src, src + np.float32(0.1))
    pts = rng.normal(size=(5, 3)).astype(np.float32)
    pts[2, 0] = np.inf
    _raises(lambda: fm.rbf_apply(warp, pts), r"points must not contain inf")
    pts[2, 0] = 1e30  # was NaN out of finite input
    _raises(lambda: fm.rbf_apply(warp, pts), r"points \[2\] \(1 in all\) are too far from the "
                                             r"landmarks: the RBF field overflows float32")
    pts[2, 0] = np.nan  # a missing point stays missing, alone
    out = np.asarray(fm.rbf_apply(warp, pts))
    assert np.isnan(out[2]).all() and np.isfinite(np.delete(out, 2, axis=0)).all()
    op = fm.loop_subdivision_operator(sphere.faces, sphere.n_vertices)
    v = np.asarray(sphere.vertices).copy()
    v[0, 0] = np.inf
    _raises(lambda: fm.apply_loop_operator(op, v), r"vertices must not contain inf")


def test_take_report_checks_its_argument():
    _raises(lambda: fm.take_report("x"), r"rec must be a facemocap_jax\.Reconstruction")
