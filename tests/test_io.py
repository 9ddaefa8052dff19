"""Tests for facemocap_jax.io: meshes, animations, C3D / TRC / CSV / npz markers."""

from __future__ import annotations

import os
import re
import struct
from pathlib import Path

import ezc3d
import numpy as np
import pytest
import trimesh
from conftest import assert_close
from hypothesis import given
from hypothesis import strategies as st

import facemocap_jax as fm
from facemocap_jax.io import _c3d as fio_c3d

# ----------------------------------------------------------------------------------------------
# helpers


def _scrambled_mesh(dtype, seed=0):
    """A closed mesh (icosphere) whose vertices are shuffled and carry duplicate positions."""
    ico = trimesh.creation.icosphere(subdivisions=1)
    rng = np.random.default_rng(seed)
    v = np.asarray(ico.vertices)
    f = np.asarray(ico.faces)
    perm = rng.permutation(len(v))
    inv = np.argsort(perm)
    v = v[perm]
    f = inv[f]
    # duplicate positions: two extra vertices at the positions of vertices 0 and 5, used by
    # a copy of two faces, so order, not position, identifies a vertex
    v = np.concatenate([v, v[[0, 5]]])
    extra = f[:2].copy()
    extra[extra == 0] = len(v) - 2
    extra[extra == 5] = len(v) - 1
    f = np.concatenate([f, extra[:, ::-1]])
    assert not np.all(np.diff(v[:, 0]) >= 0)  # not sorted
    return fm.Mesh(v.astype(dtype), f.astype(np.int32))


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _take(rng, T, M, names=None, gaps=0.1, rate=60.0, dtype=np.float32):
    pos = rng.uniform(-30, 30, size=(T, M, 3)).astype(dtype)
    pos[rng.random((T, M)) < gaps] = np.nan
    names = names or [f"mk {i}" for i in range(M)]
    return fm.MarkerTake(pos, names, rate)


def _assert_take_equal(a, b, *, exact=True, rtol=0.0):
    assert a.names == b.names
    pa, pb = np.asarray(a.positions), np.asarray(b.positions)
    assert pa.shape == pb.shape
    np.testing.assert_array_equal(np.isnan(pa), np.isnan(pb))
    if exact:
        np.testing.assert_array_equal(pa, pb)
    else:
        np.testing.assert_allclose(pa, pb, rtol=rtol, atol=0)


# ----------------------------------------------------------------------------------------------
# meshes


@pytest.mark.parametrize("ext", ["obj", "off", "ply", "glb"])
def test_mesh_round_trip_keeps_order(tmp_path, dtype, ext):
    m = _scrambled_mesh(dtype)
    path = tmp_path / f"m.{ext}"
    fm.save_mesh(m, path)
    back = fm.load_mesh(path)
    assert back.vertices.dtype == m.vertices.dtype
    assert back.n_vertices == m.n_vertices and back.n_faces == m.n_faces
    np.testing.assert_array_equal(np.asarray(back.faces), np.asarray(m.faces))
    if ext == "glb" and dtype == np.float64:  # glTF stores float32
        np.testing.assert_array_equal(np.asarray(back.vertices),
                                      np.asarray(m.vertices).astype(np.float32))
    else:
        np.testing.assert_array_equal(np.asarray(back.vertices), np.asarray(m.vertices))
    # the trimesh reference reads our files with the same vertex order
    ref = trimesh.load(str(path), process=False, maintain_order=True, force="mesh")
    np.testing.assert_allclose(np.asarray(ref.vertices), np.asarray(back.vertices),
                               rtol=0, atol=1e-6 if ext in ("obj", "off") else 0)
    np.testing.assert_array_equal(np.asarray(ref.faces), np.asarray(back.faces))


def test_stl_round_trip_merges_corners(tmp_path):
    ico = trimesh.creation.icosphere(subdivisions=1)
    m = fm.Mesh(np.asarray(ico.vertices, np.float32), np.asarray(ico.faces, np.int32))
    fm.save_mesh(m, tmp_path / "m.stl")
    back = fm.load_mesh(tmp_path / "m.stl")
    # STL has no shared vertices; merged bit-identical corners rebuild the same surface
    assert back.n_vertices == m.n_vertices and back.n_faces == m.n_faces
    tri_a = np.asarray(m.vertices)[np.asarray(m.faces)]
    tri_b = np.asarray(back.vertices)[np.asarray(back.faces)]
    np.testing.assert_array_equal(tri_a, tri_b)


def test_obj_reader_matches_file_lines(tmp_path):
    text = """# quads, uv/normal indices, negative indices, a polygon and a continuation
o first
v 1 0 0
v 0 0 0
v 0 1 0 1.0
v 1 1 0
v 0 0 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
usemtl a
f 1/1/1 2/2/1 3/3/1 4/4/1
g second
v 2 0 0
v 2 1 \\
  0.5
f -2/1 -5/2 -1/3
f 1//1 4//1 6//1 7//1 3//1
"""
    path = tmp_path / "q.obj"
    path.write_text(text)
    m = fm.load_mesh(path)
    v_lines = np.array([[1, 0, 0], [0, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 0], [2, 0, 0],
                        [2, 1, 0.5]], np.float32)
    np.testing.assert_array_equal(np.asarray(m.vertices), v_lines)
    expected = [[0, 1, 2], [0, 2, 3], [5, 2, 6], [0, 3, 5], [0, 5, 6], [0, 6, 2]]
    np.testing.assert_array_equal(np.asarray(m.faces), expected)
    # same surface as trimesh's reader (which triangulates quads differently)
    ref = trimesh.load(str(path), process=False, maintain_order=True, force="mesh")
    assert ref.faces.shape[0] == m.n_faces
    np.testing.assert_allclose(m.to_trimesh().area, ref.area, rtol=1e-6)


def test_off_and_ply_polygons(tmp_path):
    off = tmp_path / "p.off"
    off.write_text("OFF\n# comment\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 2 0\n"
                   "4 0 1 2 3\n3 3 2 4\n")
    m = fm.load_mesh(off)
    np.testing.assert_array_equal(np.asarray(m.faces), [[0, 1, 2], [0, 2, 3], [3, 2, 4]])
    ply = tmp_path / "p.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
                   "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
                   "end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 2 0\n4 0 1 2 3\n3 3 2 4\n")
    mp = fm.load_mesh(ply)
    assert mp.n_faces == 3 and mp.n_vertices == 5
    np.testing.assert_array_equal(np.asarray(mp.vertices), np.asarray(m.vertices))
    np.testing.assert_allclose(mp.to_trimesh().area, 1.5, rtol=1e-6)
    np.testing.assert_allclose(m.to_trimesh().area, 1.5, rtol=1e-6)


def test_glb_scene_concatenated_in_order(tmp_path):
    a = trimesh.creation.box()
    b = trimesh.creation.icosphere(subdivisions=1)
    shift = np.eye(4)
    shift[:3, 3] = [5.0, 0.0, 0.0]
    scene = trimesh.Scene()
    scene.add_geometry(a, geom_name="a")
    scene.add_geometry(b, geom_name="b", transform=shift)
    path = tmp_path / "s.glb"
    path.write_bytes(scene.export(file_type="glb"))
    m = fm.load_mesh(path)
    assert m.n_vertices == len(a.vertices) + len(b.vertices)
    assert m.n_faces == len(a.faces) + len(b.faces)
    v = np.asarray(m.vertices)
    np.testing.assert_allclose(v[:len(a.vertices)], a.vertices, atol=1e-6)
    np.testing.assert_allclose(v[len(a.vertices):], b.vertices + [5.0, 0, 0], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m.faces)[len(a.faces):] - len(a.vertices), b.faces)
    # trimesh's own concatenation gives the same surface
    ref = trimesh.load(str(path), force="mesh", process=False)
    np.testing.assert_allclose(m.to_trimesh().area, ref.area, rtol=1e-6)


def test_glb_instanced_geometry_rejected(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(), geom_name="a", node_name="n1")
    shift = np.eye(4)
    shift[0, 3] = 3.0
    scene.graph.update(frame_to="n2", geometry="a", matrix=shift)
    (tmp_path / "inst.glb").write_bytes(scene.export(file_type="glb"))
    with pytest.raises(fm.MeshFormatError, match="instanced 2 times"):
        fm.load_mesh(tmp_path / "inst.glb")


def test_mesh_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        fm.load_mesh(tmp_path / "nope.obj")
    (tmp_path / "x.xyz3").write_text("")
    with pytest.raises(ValueError, match="suffix"):
        fm.load_mesh(tmp_path / "x.xyz3")
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n")
    with pytest.raises(fm.MeshFormatError, match="line 4"):
        fm.load_mesh(bad)
    bad.write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(fm.MeshFormatError, match="no faces"):
        fm.load_mesh(bad)
    bad.write_text("v 0 zero 0\n")
    with pytest.raises(fm.MeshFormatError, match="line 1"):
        fm.load_mesh(bad)
    (tmp_path / "g.ply").write_bytes(b"\x00\x01garbage" * 10)
    with pytest.raises(fm.MeshFormatError, match="g.ply"):
        fm.load_mesh(tmp_path / "g.ply")
    m = _scrambled_mesh(np.float32)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        fm.save_mesh(m, tmp_path / "missing" / "m.obj")
    with pytest.raises(ValueError, match="Mesh"):
        fm.save_mesh(np.zeros((3, 3)), tmp_path / "m.obj")
    with pytest.raises(ValueError, match="suffix"):
        fm.save_mesh(m, tmp_path / "m.gltf2")
    assert _files(tmp_path) == ["bad.obj", "g.ply", "x.xyz3"]


@pytest.mark.slow
def test_real_scan_ply(data_dir):
    z = np.load(data_dir / "scans" / "lee_perry_smith_head.npz")
    m = fm.load_mesh(data_dir / "scans" / "lee_perry_smith_head.ply")
    assert m.n_vertices == 8838 and m.n_faces == 17672
    np.testing.assert_array_equal(np.asarray(m.vertices), z["vertices"])
    np.testing.assert_array_equal(np.asarray(m.faces), z["triangles"])


# ----------------------------------------------------------------------------------------------
# animations


@pytest.mark.slow
def test_animation_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="none.npz"):
        fm.load_animation(tmp_path / "none.npz")
    np.savez(tmp_path / "m.npz", markers=np.zeros((2, 1, 3)))
    with pytest.raises(fm.MeshFormatError, match="lacks the arrays"):
        fm.load_animation(tmp_path / "m.npz")
    np.savez(tmp_path / "b.npz", vertices=np.zeros((2, 3, 3), np.float32),
             faces=np.array([[0, 1, 5]]), rate=np.float64(30))
    with pytest.raises(fm.MeshFormatError, match="faces must hold indices"):
        fm.load_animation(tmp_path / "b.npz")
    (tmp_path / "g.npz").write_bytes(b"garbage")
    with pytest.raises(fm.MeshFormatError, match="not an npz"):
        fm.load_animation(tmp_path / "g.npz")


@pytest.mark.slow
def test_animation_round_trip(tmp_path):
    """A dense animation (frames + faces) through fm.Animation.from_frames and .npz."""
    rng = np.random.default_rng(1)
    m = _scrambled_mesh(np.float32)
    frames = rng.normal(size=(4, m.n_vertices, 3)).astype(np.float32)
    frames[2] = np.nan
    valid = np.array([True, True, False, True])
    before = frames.copy()
    anim = fm.Animation.from_frames(frames, m.faces, 29.97, valid=valid)
    np.testing.assert_array_equal(frames, before)  # input untouched
    fm.save_animation(anim, tmp_path / "a.npz", dense=True)
    back = fm.load_animation(tmp_path / "a.npz")
    # neutral + offsets: float32 rounding of one add and one subtract
    np.testing.assert_allclose(back.frames()[valid], frames[valid], rtol=0, atol=4e-7)
    np.testing.assert_array_equal(np.asarray(back.faces), np.asarray(m.faces))
    np.testing.assert_array_equal(np.asarray(back.valid), valid)
    assert back.rate == 29.97 and back.frames().dtype == np.float32
    with np.load(tmp_path / "a.npz") as z:  # the documented on-disk layout
        assert z["vertices"].dtype == np.float32 and z["faces"].dtype == np.int32
        assert float(z["rate"]) == 29.97
        assert np.isnan(z["vertices"][2]).all()
    with pytest.raises(ValueError, match="frames must have shape"):
        fm.Animation.from_frames(frames[0], m.faces, 30.0)
    with pytest.raises(ValueError, match="faces must hold indices"):
        fm.Animation.from_frames(frames[:1], np.asarray(m.faces) + 100, 30.0)
    with pytest.raises(ValueError, match="rate"):
        fm.Animation.from_frames(frames[:1], m.faces, 0)
    with pytest.raises(ValueError, match="anim must be a facemocap_jax.Animation"):
        fm.save_animation(frames, tmp_path / "b.npz")
    assert not (tmp_path / "b.npz").exists()


def test_obj_sequence(tmp_path, dtype):
    m = _scrambled_mesh(dtype)
    rng = np.random.default_rng(2)
    frames = rng.normal(size=(3, m.n_vertices, 3)).astype(dtype)
    paths = fm.save_obj_sequence(tmp_path, frames, m.faces)
    assert [p.name for p in paths] == ["frame_00000.obj", "frame_00001.obj", "frame_00002.obj"]
    for t, p in enumerate(paths):
        back = fm.load_mesh(p)
        np.testing.assert_array_equal(np.asarray(back.vertices), frames[t])
        np.testing.assert_array_equal(np.asarray(back.faces), np.asarray(m.faces))
    with pytest.raises(FileNotFoundError):
        fm.save_obj_sequence(tmp_path / "none", frames, m.faces)


# ----------------------------------------------------------------------------------------------
# atomic writes


class _Boom(RuntimeError):
    pass


@pytest.mark.slow
def test_failed_writes_leave_nothing(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    take = _take(rng, 5, 3)
    m = _scrambled_mesh(np.float32)
    targets = {"m.obj": lambda p: fm.save_mesh(m, p), "m.glb": lambda p: fm.save_mesh(m, p),
               "t.c3d": lambda p: fm.save_c3d(take, p), "t.trc": lambda p: fm.save_trc(take, p),
               "t.csv": lambda p: fm.save_marker_csv(take, p),
               "a.npz": lambda p: fm.save_animation(
                   fm.Animation.from_frames(np.zeros((2, m.n_vertices, 3)), m.faces, 30.0), p)}
    for name in targets:
        (tmp_path / name).write_bytes(b"old content")

    real_replace = os.replace

    def failing_replace(src, dst):
        # the temp file is complete at this point; make the final step fail
        assert Path(src).parent == tmp_path and Path(src).stat().st_size > 0
        raise _Boom("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    for name, write in targets.items():
        with pytest.raises(_Boom):
            write(tmp_path / name)
        assert (tmp_path / name).read_bytes() == b"old content"
    monkeypatch.setattr(os, "replace", real_replace)

    # a failure while the data are being written (C3D point block, numpy) leaves no partial
    # temp file
    def half_write(fh, *a, **k):
        fh.write(b"partial")
        raise _Boom("crash mid-write")

    monkeypatch.setattr(fio_c3d, "_write_c3d", half_write)
    with pytest.raises(_Boom):
        fm.save_c3d(take, tmp_path / "new.c3d")

    def half_savez(fh, **arrays):
        fh.write(b"partial")
        raise _Boom("crash mid-write")

    monkeypatch.setattr(np, "savez", half_savez)
    lin = fm.Animation(m.vertices, m.faces, np.zeros((1, m.n_vertices, 3)), np.zeros((2, 1)), 30.0)
    with pytest.raises(_Boom):
        fm.save_animation(lin, tmp_path / "new.npz")
    assert _files(tmp_path) == sorted(targets)


def test_write_success_replaces_and_is_readable(tmp_path):
    rng = np.random.default_rng(4)
    take = _take(rng, 5, 3)
    p = tmp_path / "t.c3d"
    p.write_bytes(b"old")
    fm.save_c3d(take, p)
    assert _files(tmp_path) == ["t.c3d"]
    assert os.stat(p).st_mode & 0o444 == 0o444  # not the 0600 of a temp file
    _assert_take_equal(fm.load_c3d(p), take)


# ----------------------------------------------------------------------------------------------
# marker round trips

_NAME_CHARS = "abcXYZ019 _-.()"


@st.composite
def _takes(draw, chars=_NAME_CHARS):
    names = draw(st.lists(st.text(chars, min_size=1, max_size=12).map(str.strip).filter(bool),
                          min_size=1, max_size=6, unique=True))
    T = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    rate = draw(st.sampled_from([24.0, 29.97, 30.0, 59.94, 60.0, 100.0, 119.88, 120.0, 240.0]))
    gaps = draw(st.sampled_from([0.0, 0.2, 0.6]))
    return _take(np.random.default_rng(seed), T, len(names), names=names, gaps=gaps, rate=rate)


@pytest.mark.slow
@given(take=_takes())
def test_c3d_round_trip(tmp_path_factory, take):
    p = tmp_path_factory.mktemp("c3d") / "t.c3d"
    fm.save_c3d(take, p)
    back = fm.load_c3d(p)
    _assert_take_equal(back, take)
    assert back.rate == take.rate
    assert back.positions.dtype == np.float32


@pytest.mark.slow
@given(take=_takes())
def test_trc_round_trip(tmp_path_factory, take):
    p = tmp_path_factory.mktemp("trc") / "t.trc"
    fm.save_trc(take, p)
    back = fm.load_trc(p)
    _assert_take_equal(back, take)
    assert back.rate == take.rate


@given(take=_takes(chars=_NAME_CHARS + ',";'))
def test_csv_round_trip(tmp_path_factory, take):
    p = tmp_path_factory.mktemp("csv") / "t.csv"
    fm.save_marker_csv(take, p)
    back = fm.load_marker_csv(p, rate=None if take.n_frames > 1 else take.rate)
    _assert_take_equal(back, take)
    assert back.rate == take.rate


@pytest.mark.parametrize("ext", ["c3d", "trc", "csv"])
def test_round_trip_dtypes_and_units(tmp_path, dtype, ext):
    rng = np.random.default_rng(5)
    take = _take(rng, 6, 4, dtype=dtype, rate=100.0)
    p = tmp_path / f"t.{ext}"
    fm.save_markers(take, p)
    back = fm.load_markers(p)
    assert back.positions.dtype == dtype
    want = np.asarray(take.positions)
    if ext == "c3d":  # C3D stores float32
        want = want.astype(np.float32).astype(dtype)
    np.testing.assert_array_equal(np.asarray(back.positions), want)
    # written in mm, read back in cm; and read in mm
    fm.save_markers(take, p, units="mm")
    kw = {"file_units": "mm"} if ext == "csv" else {}  # a CSV has no unit field
    back_cm = np.asarray(fm.load_markers(p, **kw).positions)
    back_mm = np.asarray(fm.load_markers(p, units="mm", **kw).positions)
    if ext != "csv":  # the file says mm
        assert np.nanmax(np.abs(np.asarray(fm.load_markers(p, file_units="cm").positions)
                                - 10 * want)) < 1e-4 * np.nanmax(np.abs(want))
    rt = 2e-7 if (ext == "c3d" or dtype == np.float32) else 1e-15
    np.testing.assert_allclose(back_cm, want, rtol=rt)
    np.testing.assert_allclose(back_mm, 10 * want, rtol=rt)


def test_c3d_many_markers_labels2(tmp_path):
    rng = np.random.default_rng(6)
    take = _take(rng, 3, 300, names=[f"M{i:03d}" for i in range(300)])
    p = tmp_path / "big.c3d"
    fm.save_c3d(take, p)
    raw = ezc3d.c3d(str(p))["parameters"]["POINT"]
    assert len(raw["LABELS"]["value"]) == 255 and len(raw["LABELS2"]["value"]) == 45
    _assert_take_equal(fm.load_c3d(p), take)


def test_foreign_c3d_from_ezc3d(tmp_path):
    """A C3D written by ezc3d directly: mm, rate 100, residual -1 gaps, analog channels."""
    rng = np.random.default_rng(7)
    T, M = 30, 4
    labels = ("LFHD", "R FHD", "nose tip", "Chin")
    xyz_mm = rng.uniform(-300, 300, size=(3, M, T))
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100]
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    pts = np.ones((4, M, T))
    pts[:3] = xyz_mm
    res = np.full((1, M, T), 0.5)
    gaps = [(1, 3), (1, 4), (2, 0), (3, 29)]
    for m, t in gaps:  # VICON style: zero position, residual -1
        pts[:3, m, t] = 0.0
        res[0, m, t] = -1.0
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": res}
    c["parameters"]["ANALOG"]["RATE"]["value"] = [1000]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = ("emg1", "emg2")
    c["data"]["analogs"] = rng.normal(size=(1, 2, T * 10))
    p = tmp_path / "foreign.c3d"
    c.write(str(p))
    take = fm.load_c3d(p)
    assert take.names == labels and take.rate == 100.0 and take.n_frames == T
    pos = np.asarray(take.positions)
    want = np.transpose(xyz_mm, (2, 1, 0)).astype(np.float32).astype(np.float64) / 10.0
    for m, t in gaps:
        want[t, m] = np.nan
    np.testing.assert_array_equal(np.isnan(pos), np.isnan(want))
    np.testing.assert_allclose(pos, want, rtol=1e-7)
    valid = np.asarray(take.valid)
    assert valid.sum() == T * M - len(gaps) and not valid[3, 1] and not valid[29, 3]
    assert np.asarray(fm.load_c3d(p, units="m").positions)[0, 0, 0] == pytest.approx(
        want[0, 0, 0] / 100, rel=1e-6)
    assert fm.load_c3d(p, file_units="cm").positions[5, 0, 0] == pytest.approx(
        want[5, 0, 0] * 10, rel=1e-6)


# ----------------------------------------------------------------------------------------------
# A minimal third-party C3D writer: integer data (positive POINT:SCALE), written byte by byte
# from the C3D specification, so the reader is checked on a file ezc3d did not write.
def _rec_param(name, gid, typ, dims, data: bytes, last=False):
    nb = name.encode()
    body = struct.pack("<bB", typ, len(dims)) + bytes(dims) + data + b"\x00"
    off = 0 if last else 2 + len(body)
    return struct.pack("<bb", len(nb), gid) + nb + struct.pack("<h", off) + body

def _rec_group(name, gid):
    nb = name.encode()
    body = b"\x00"
    return struct.pack("<bb", len(nb), -gid) + nb + struct.pack("<h", 2 + len(body)) + body

def int_c3d_bytes(ints, labels, rate, scale, units="mm"):
    """ints: (T, M, 4) int16 (x, y, z, residual word)."""
    T, M, _ = ints.shape
    width = max(len(s) for s in labels)
    lab = b"".join(s.ljust(width).encode() for s in labels)
    nparam_blocks = 1
    data_start = 2 + nparam_blocks + 1
    recs = [
        _rec_group("POINT", 1),
        _rec_param("USED", 1, 2, [], struct.pack("<h", M)),
        _rec_param("SCALE", 1, 4, [], struct.pack("<f", scale)),
        _rec_param("RATE", 1, 4, [], struct.pack("<f", rate)),
        _rec_param("DATA_START", 1, 2, [], struct.pack("<h", data_start)),
        _rec_param("FRAMES", 1, 2, [], struct.pack("<h", T)),
        _rec_param("LABELS", 1, -1, [width, M], lab),
        _rec_param("UNITS", 1, -1, [len(units)], units.encode()),
        _rec_group("ANALOG", 2),
        _rec_param("USED", 2, 2, [], struct.pack("<h", 0), last=True),
    ]
    params = struct.pack("<BBBB", 1, 0x50, nparam_blocks, 84) + b"".join(recs)
    assert len(params) <= 512 * nparam_blocks
    params = params.ljust(512 * nparam_blocks, b"\x00")
    head = bytearray(512)
    struct.pack_into("<BBHHHHH", head, 0, 2, 0x50, M, 0, 1, T, 0)
    struct.pack_into("<fHHf", head, 12, scale, data_start, 0, rate)
    gap = b"\x00" * ((data_start - 1) * 512 - 512 - len(params))
    data = np.ascontiguousarray(ints, dtype="<i2").tobytes()
    return bytes(head) + params + gap + data


def test_foreign_integer_c3d(tmp_path):
    rng = np.random.default_rng(11)
    T, M, scale = 9, 3, 0.1
    ints = np.zeros((T, M, 4), np.int16)
    ints[..., :3] = rng.integers(-3000, 3000, size=(T, M, 3))
    ints[..., 3] = 2                       # residual word: camera mask 0, residual 2
    ints[2, 1] = [0, 0, 0, -1]             # gaps as VICON writes them
    ints[8, 0] = [0, 0, 0, -1]
    raw = int_c3d_bytes(ints, ["A", "Bee", "C c"], 120.0, scale)
    p = tmp_path / "int.c3d"
    p.write_bytes(raw)
    take = fm.load_c3d(p)
    assert take.names == ("A", "Bee", "C c") and take.rate == 120.0 and take.n_frames == T
    want = ints[..., :3] * np.float64(np.float32(scale)) / 10.0   # mm -> cm
    want[2, 1] = want[8, 0] = np.nan
    np.testing.assert_allclose(np.asarray(take.positions), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.isnan(np.asarray(take.positions)), np.isnan(want))
    (tmp_path / "int_cut.c3d").write_bytes(raw[:-9])  # 2-byte values: 24 bytes a frame
    with pytest.raises(fm.C3DFormatError, match="declares 9 frames .* only 8 complete"):
        fm.load_c3d(tmp_path / "int_cut.c3d")


# ----------------------------------------------------------------------------------------------
# corrupt C3D files


@pytest.fixture(scope="module")
def c3d_bytes(tmp_path_factory):
    rng = np.random.default_rng(8)
    take = _take(rng, 40, 50, names=[f"m{i}" for i in range(50)])
    p = tmp_path_factory.mktemp("c3dsrc") / "src.c3d"
    fm.save_c3d(take, p)
    return p.read_bytes()


def test_c3d_garbage_empty_and_text(tmp_path):
    rng = np.random.default_rng(9)
    cases = {"empty.c3d": b"", "garbage.c3d": rng.bytes(5000),
             "short.c3d": b"\x02\x50" + b"\0" * 100,
             "text.c3d": b"hello, this is not a c3d file\n" * 40}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(fm.C3DFormatError, match=name):
            fm.load_c3d(tmp_path / name)
    with pytest.raises(FileNotFoundError, match="missing.c3d"):
        fm.load_c3d(tmp_path / "missing.c3d")


def test_c3d_truncated(tmp_path, c3d_bytes):
    n = len(c3d_bytes)
    hdr = np.frombuffer(c3d_bytes[:512], dtype="<u2")
    data_start = (int(hdr[8]) - 1) * 512
    frame_bytes = 50 * 4 * 4
    # cut inside the header, the parameter section (ezc3d segfaults or hangs there), at the
    # data start, and inside the data
    cuts = [100, 511, 512 + 3, 700, 1500, data_start - 1, data_start, data_start + 7,
            data_start + 10 * frame_bytes + 5, n - frame_bytes]
    for cut in cuts:
        p = tmp_path / f"cut{cut}.c3d"
        p.write_bytes(c3d_bytes[:cut])
        with pytest.raises(fm.C3DFormatError, match=f"cut{cut}.c3d") as err:
            fm.load_c3d(p)
        if cut >= data_start:
            actual = (cut - data_start) // frame_bytes
            assert "declares 40 frames" in str(err.value)
            assert f"only {actual} complete frames" in str(err.value)
    # the untouched file reads
    (tmp_path / "ok.c3d").write_bytes(c3d_bytes)
    assert fm.load_c3d(tmp_path / "ok.c3d").n_frames == 40


def test_c3d_corrupt_bytes_never_crash(tmp_path, c3d_bytes):
    """Random byte changes in header and parameters: a clean error or a valid take."""
    rng = np.random.default_rng(10)
    outcomes = {"error": 0, "ok": 0}
    pblocks = c3d_bytes[512 + 2]
    for i in range(60):
        b = bytearray(c3d_bytes)
        for _ in range(int(rng.integers(1, 5))):
            b[int(rng.integers(0, 512 * (1 + pblocks)))] = int(rng.integers(0, 256))
        p = tmp_path / f"f{i}.c3d"
        p.write_bytes(bytes(b))
        try:
            take = fm.load_c3d(p)
        except fm.C3DFormatError:
            outcomes["error"] += 1
        else:
            assert take.n_markers >= 1 and take.rate > 0
            outcomes["ok"] += 1
    assert outcomes["error"] > 0


# ----------------------------------------------------------------------------------------------
# TRC and CSV from other writers, and their errors

_TRC = (
    "PathFileType\t4\t(X/Y/Z)\tforeign.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\t"
    "OrigNumFrames\n"
    "120.00\t120.00\t3\t2\tmm\t120.00\t1\t3\n"
    "Frame#\tTime\tR.ASIS\t\t\tnose tip\t\t\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
    "1\t0.000\t10.5\t20\t-30\t1\t2\t3\n"
    "2\t0.00833\t\t\t\t4\t5\t6\n"
    "3\t0.01667\t11\t21\t-31\n"
)


def test_foreign_trc(tmp_path):
    p = tmp_path / "foreign.trc"
    p.write_text(_TRC)
    take = fm.load_trc(p)
    assert take.names == ("R.ASIS", "nose tip") and take.rate == 120.0
    want = np.array([[[10.5, 20, -30], [1, 2, 3]],
                     [[np.nan] * 3, [4, 5, 6]],
                     [[11, 21, -31], [np.nan] * 3]]) / 10.0
    assert_close(np.asarray(take.positions), want.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(take.valid), ~np.isnan(want).any(-1))


def test_trc_errors(tmp_path):
    p = tmp_path / "e.trc"
    p.write_text(_TRC.replace("\t3\t2\tmm", "\t4\t2\tmm"))
    with pytest.raises(fm.MarkerFormatError, match="NumFrames is 4 but the file has 3"):
        fm.load_trc(p)
    p.write_text(_TRC.replace("\t3\t2\tmm", "\t3\t3\tmm"))
    with pytest.raises(fm.MarkerFormatError, match="NumMarkers is 3"):
        fm.load_trc(p)
    p.write_text(_TRC.replace("\tmm\t", "\tinch\t"))
    with pytest.raises(fm.MarkerFormatError, match="unknown units"):
        fm.load_trc(p)
    p.write_text(_TRC.replace("R.ASIS\t\t\tnose tip\t\t", "R.ASIS\tnose tip"))
    assert fm.load_trc(p).names == ("R.ASIS", "nose tip")  # unaligned names line
    p.write_text(_TRC.replace("\t4\t5\t6", "\tfour\t5\t6"))
    with pytest.raises(fm.MarkerFormatError, match="row 2"):
        fm.load_trc(p)
    p.write_text("not a trc\n")
    with pytest.raises(fm.MarkerFormatError, match="not a TRC"):
        fm.load_trc(p)
    with pytest.raises(ValueError, match="names for TRC"):
        fm.save_trc(fm.MarkerTake(np.zeros((1, 1, 3)), ["a\tb"], 30.0), tmp_path / "x.trc")
    assert not (tmp_path / "x.trc").exists()


def test_foreign_csv_and_errors(tmp_path):
    p = tmp_path / "f.csv"
    p.write_text('time,"a,b"_x,"a,b"_y,"a,b"_z,nose_X,nose_Y,nose_Z\n'
                 "0.5,1,2,3,4,5,6\n0.52,,,,7,8,9\n0.54,1,NaN,3,7,8,9\n")
    take = fm.load_marker_csv(p)
    assert take.names == ("a,b", "nose") and take.rate == 50.0
    v = np.asarray(take.valid)
    np.testing.assert_array_equal(v, [[True, True], [False, True], [False, True]])
    assert fm.load_marker_csv(p, rate=25).rate == 25.0
    sp = tmp_path / "spaced.csv"
    sp.write_text("time_s, a_x, a_y, a_z\n0, 1, 2, 3\n0.1, 4, , 6\n")  # spaces after commas
    spaced = fm.load_marker_csv(sp)
    assert spaced.names == ("a",) and spaced.rate == 10.0
    np.testing.assert_array_equal(np.asarray(spaced.valid), [[True], [False]])
    np.testing.assert_allclose(np.asarray(fm.load_marker_csv(p, file_units="mm").positions)[0],
                               [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], rtol=1e-6)
    bad = {
        "time,a_x,a_y\n0,1,2\n": "header",
        "t,a_x,a_y,a_z\n0,1,2,3\n": "header",
        "time,a_x,b_y,a_z\n0,1,2,3\n": "columns 2-4",
        "time,a_x,a_y,a_z\n0,1,2,3\n0.1,1,2\n": "row 2: 3 columns",
        "time,a_x,a_y,a_z\n0,1,2,3\n0.1,1,2,3\n0.3,1,2,3\n": "not uniform",
        "time,a_x,a_y,a_z\n0,1,2,3\n": "one frame",
        "time,a_x,a_y,a_z\n": "no data rows",
        "": "empty",
        "time,a_x,a_y,a_z\n0,1,x,3\n0.1,1,2,3\n": "row 1",
    }
    for text, msg in bad.items():
        p.write_text(text)
        with pytest.raises(fm.MarkerFormatError, match=msg):
            fm.load_marker_csv(p)
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        fm.load_markers(tmp_path / "nope.csv")
    (tmp_path / "f.mat").write_text("")
    with pytest.raises(ValueError, match="suffix"):
        fm.load_markers(tmp_path / "f.mat")


def test_marker_writer_errors(tmp_path):
    take = fm.MarkerTake(np.zeros((2, 1, 3)), [" lead"], 30.0)
    with pytest.raises(ValueError, match="C3D"):
        fm.save_c3d(take, tmp_path / "a.c3d")
    ok = fm.MarkerTake(np.zeros((2, 1, 3)), ["a"], 30.0)
    with pytest.raises(ValueError, match="CSV"):
        fm.save_marker_csv(take, tmp_path / "a.csv")
    with pytest.raises(ValueError, match="MarkerTake"):
        fm.save_c3d(np.zeros((2, 1, 3)), tmp_path / "a.c3d")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        fm.save_trc(ok, tmp_path / "no" / "a.trc")
    with pytest.raises(ValueError, match="units"):
        fm.save_marker_csv(ok, tmp_path / "a.csv", units="inch")
    # takes past 65535 frames are written whole now: tests/test_c3d_corpus.py
    with pytest.raises(ValueError, match="at least one frame"):
        fm.save_c3d(fm.MarkerTake(np.zeros((0, 1, 3)), ["a"], 30.0), tmp_path / "a.c3d")
    with pytest.raises(ValueError, match="units"):
        fm.load_c3d(tmp_path / "a.c3d", units="inch")
    assert _files(tmp_path) == []


# ----------------------------------------------------------------------------------------------
# real data


@pytest.mark.slow
@pytest.mark.parametrize("take_name", ["Jaw", "Eyebrows"])
def test_animface_round_trips(tmp_path, data_dir, take_name):
    src = data_dir / "mocap" / f"animface_{take_name}MoCap.npz"
    z = np.load(src)
    take = fm.load_markers(src)
    assert take.names == tuple(str(n) for n in z["marker_names"])
    np.testing.assert_array_equal(np.asarray(take.positions), z["markers"])
    assert take.rate == float(z["frame_rate"])
    # add gaps so the missing-marker paths are exercised on real data
    pos = np.array(take.positions)
    pos[100:130, take.index("Chin")] = np.nan
    pos[5, :3] = np.nan
    gappy = fm.MarkerTake(pos, take.names, take.rate)
    for ext in ("c3d", "trc", "csv"):
        fm.save_markers(gappy, tmp_path / f"t.{ext}")
        back = fm.load_markers(tmp_path / f"t.{ext}")
        _assert_take_equal(back, gappy)
        assert back.rate == pytest.approx(gappy.rate, rel=1e-9)


# ----------------------------------------------------------------------------------------------
# messages with the culprit (issue 12, item 10): file, line / row / face


def _ply_ascii_text(body: str, faces: int = 1) -> str:
    return ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {faces}\nproperty list uchar int vertex_indices\n"
            "end_header\n" + body)


def test_ply_body_errors_name_file_and_line(tmp_path):
    cases = {
        "word.ply": (_ply_ascii_text("0 0 0\n1 0 x\n0 1 0\n3 0 1 2\n"),
                     r"'.*word\.ply' line 11: vertex 1 of 3: cannot read '1 0 x'"),
        "index.ply": (_ply_ascii_text("0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"),
                      r"'.*index\.ply' line 13 \(face 0\): vertex index 7 is out of range"),
        "repeat.ply": (_ply_ascii_text("0 0 0\n1 0 0\n0 1 0\n3 0 1 1\n"),
                       r"'.*repeat\.ply' line 13 \(face 0\): the face \[0, 1, 1\] repeats"),
        "short.ply": (_ply_ascii_text("0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", faces=2),
                      r"'.*short\.ply': the file ends in face 1 of 2"),
    }
    for name, (text, match) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(fm.MeshFormatError, match=match):
            fm.load_mesh(tmp_path / name)
    m = _scrambled_mesh(np.float32)
    fm.save_mesh(m, tmp_path / "b.ply")
    raw = (tmp_path / "b.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[:len(raw) - 20])
    with pytest.raises(fm.MeshFormatError, match=rf"cut\.ply': the file ends in face "
                                                 rf"{m.n_faces - 2} of {m.n_faces}"):
        fm.load_mesh(tmp_path / "cut.ply")


def test_ply_binary_variants_match_trimesh(tmp_path):
    """Big-endian, mixed polygons (the row-by-row path), extra properties: as trimesh reads them."""
    box = trimesh.creation.box()
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5]])
    v = np.asarray(box.vertices, np.float64)
    head = ("ply\nformat binary_big_endian 1.0\nelement vertex 8\nproperty double x\n"
            "property double y\nproperty double z\nproperty uchar red\nelement face 3\n"
            "property uchar flags\nproperty list uchar int vertex_indices\nend_header\n")
    body = b"".join(np.asarray(r, ">f8").tobytes() + b"\x07" for r in v)
    for poly in ([0, 1, 3], *quads):
        body += b"\x01" + np.uint8(len(poly)).tobytes() + np.asarray(poly, ">i4").tobytes()
    (tmp_path / "be.ply").write_bytes(head.encode() + body)
    m = fm.load_mesh(tmp_path / "be.ply")  # (trimesh refuses lists of mixed lengths here)
    np.testing.assert_array_equal(np.asarray(m.vertices), v.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(m.faces),
                                  [[0, 1, 3], [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5]])
    # triangles only, big-endian: the one-dtype path, as trimesh reads it
    tm = trimesh.creation.icosphere(1)
    (tmp_path / "tri.ply").write_bytes(_big_endian_ply(tm))
    m = fm.load_mesh(tmp_path / "tri.ply")
    ref = trimesh.load(str(tmp_path / "tri.ply"), process=False, maintain_order=True)
    np.testing.assert_array_equal(np.asarray(m.vertices), np.asarray(ref.vertices, np.float32))
    np.testing.assert_array_equal(np.asarray(m.faces), ref.faces)


def _big_endian_ply(tm) -> bytes:
    head = (f"ply\nformat binary_big_endian 1.0\nelement vertex {len(tm.vertices)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            f"element face {len(tm.faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    rows = np.empty(len(tm.faces), dtype=[("n", "u1"), ("i", ">i4", (3,))])
    rows["n"], rows["i"] = 3, tm.faces
    return head.encode() + np.asarray(tm.vertices, ">f4").tobytes() + rows.tobytes()


def test_stl_garbage_and_degenerate_triangles(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "charset_normalizer", None)  # as where it is not installed
    (tmp_path / "g.stl").write_bytes(np.random.default_rng(0).integers(
        256, size=300).astype(np.uint8).tobytes())
    with pytest.raises(fm.MeshFormatError, match=r"'.*g\.stl' is not an STL file"):
        fm.load_mesh(tmp_path / "g.stl")
    (tmp_path / "w.stl").write_text("solid x\n  facet normal 0 0 1\n    outer loop\n"
                                    "      vertex 0 0 zero\n")
    with pytest.raises(fm.MeshFormatError, match=r"w\.stl' line 4: a 'vertex' line needs 3"):
        fm.load_mesh(tmp_path / "w.stl")
    ico = trimesh.creation.icosphere(1)
    tri = np.asarray(ico.vertices)[np.asarray(ico.faces)]
    tri = np.concatenate([tri, tri[:1]])
    tri[-1, 2] = tri[-1, 1]  # two corners at one point
    (tmp_path / "d.stl").write_bytes(trimesh.Trimesh(**trimesh.triangles.to_kwargs(tri)).export(
        file_type="stl"))
    with pytest.warns(UserWarning, match=r"d\.stl': dropped 1 of 81 triangles"):
        m = fm.load_mesh(tmp_path / "d.stl")
    assert m.n_faces == 80 and m.n_vertices == 42


def test_obj_off_degenerate_faces_and_huge_values_name_the_line(tmp_path):
    for name, text, match in (
            ("f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 1 1\n",
             r"f\.obj' line 5: the face \[1, 1, 1\] repeats a vertex"),
            ("q.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3 2\n", r"q\.obj' line 4"),
            ("f.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 0 1\n",
             r"f\.off' line 6 \(face 0\): the face \[0, 0, 1\] repeats"),
            ("big.obj", "v 1e39 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
             r"big\.obj' has 1 vertices with NaN or inf coordinates or beyond the float32")):
        (tmp_path / name).write_text(text)
        with pytest.raises(fm.MeshFormatError, match=match):
            fm.load_mesh(tmp_path / name)


def test_text_takes_name_the_culprit(tmp_path):
    cases = {
        "inf.csv": ("time,a_x,a_y,a_z\n0,1,2,3\n\n0.1,inf,2,3\n",
                    r"inf\.csv' data row 2, column 2 \(line 4\): 'inf' is infinite"),
        "word.csv": ("time,a_x,a_y,a_z\n0,1,2,3\n0.1,1,two,3\n",
                     r"word\.csv' data row 2, column 3 \(line 3\): 'two' is not a number"),
        "huge.csv": ("time,a_x,a_y,a_z\n0,1,2,3\n0.1,1e39,2,3\n",
                     r"huge\.csv': 1 samples are infinite or beyond the float32 range .*frame 2, "
                     r"marker 'a'"),
        "dup.csv": ("time,a_x,a_y,a_z,a_x,a_y,a_z\n0,1,2,3,1,2,3\n0.1,1,2,3,1,2,3\n",
                    r"dup\.csv': names must be unique"),
        "inf.trc": ("PathFileType\t4\t(X/Y/Z)\tx\nDataRate\tCameraRate\tNumFrames\tNumMarkers\t"
                    "Units\n10\t10\t2\t1\tmm\nFrame#\tTime\ta\t\t\n\t\tX1\tY1\tZ1\n\n"
                    "1\t0\t1\t2\t3\n2\t0.1\t-inf\t2\t3\n",
                    r"inf\.trc' data row 2, column 3 \(line 8\): '-inf' is infinite"),
    }
    for name, (text, match) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(fm.MarkerFormatError, match=match):
            fm.load_markers(tmp_path / name)
    take = fm.MarkerTake(np.full((2, 1, 3), 1e38, np.float32), ["a"], 30.0)
    with pytest.raises(ValueError, match="exceed the float32 range once converted to mm"):
        fm.save_c3d(take, tmp_path / "t.c3d", units="mm")  # was written as a gap
    assert not (tmp_path / "t.c3d").exists()


# ----------------------------------------------------------------------------------------------
# the suffix registry


def test_format_lists_come_from_the_registry():
    from facemocap_jax.io import _registry

    assert fm.io.ANIMATION_FORMATS == (".glb", ".gltf", ".npz", ".csv", ".c3d", ".usd", ".usda",
                                       ".usdc", "<folder>")
    assert fm.io.animation_formats(dot=False) == ("glb", "gltf", "npz", "csv", "c3d", "usd",
                                                  "usda", "usdc")
    assert fm.io.animation_formats("read") == (".glb", ".gltf", ".npz", ".usd", ".usda",
                                               ".usdc")
    assert fm.io.MARKER_FORMATS == fm.io.marker_formats() == (".c3d", ".trc", ".csv", ".npz")
    assert fm.io.MARKER_WRITE_FORMATS == fm.io.marker_formats("write", dot=True)
    assert fm.io.marker_formats("write", dot=False) == ("c3d", "trc", "csv")
    assert tuple(_registry.ANIMATION_WRITERS) == fm.io.ANIMATION_FORMATS[:-1]
    with pytest.raises(ValueError, match="mode must be one of"):
        fm.io.animation_formats("append")


def test_a_registered_writer_and_reader_are_chosen_by_suffix(tmp_path, monkeypatch):
    from facemocap_jax.io import _registry

    for table in ("ANIMATION_WRITERS", "ANIMATION_READERS", "MARKER_READERS", "MARKER_WRITERS"):
        monkeypatch.setattr(_registry, table, dict(getattr(_registry, table)))
    anim = fm.Animation(np.eye(3), [[0, 1, 2]], np.ones((1, 3, 3)), np.zeros((4, 1)), 30.0)
    calls = []

    def write_abc(a, path, **options):
        calls.append((a, path, sorted(options)))
        path.write_bytes(b"abc")
        return [path]

    fm.io.register_animation_writer(".abc", write_abc)
    fm.io.register_animation_reader(".abc", lambda path: anim)
    assert fm.io.animation_formats()[-1] == ".abc"
    assert fm.save_animation(anim, tmp_path / "t.ABC") == [tmp_path / "t.ABC"]
    assert calls == [(anim, tmp_path / "t.ABC", ["chunk_size", "dense", "markers", "progress"])]
    assert fm.load_animation(tmp_path / "t.ABC") is anim
    take = fm.MarkerTake(np.ones((2, 1, 3)), ("a",), 30.0)
    fm.io.register_marker_writer(".mk", lambda t, path, **kw: Path(path).write_bytes(b"m"))
    fm.io.register_marker_reader(".mk", lambda path, **kw: take)
    fm.save_markers(take, tmp_path / "t.mk")
    assert fm.load_markers(tmp_path / "t.mk") is take
    for bad in ("abc", ".ABC", ".", ".a b", 3):
        with pytest.raises(ValueError, match="suffix must be a lower-case file suffix"):
            fm.io.register_animation_writer(bad, write_abc)
    with pytest.raises(ValueError, match="must be callable"):
        fm.io.register_marker_reader(".x", "not a function")
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"path must end in one of \.glb, \.gltf, \.npz, \.csv, "
                       r"\.c3d, \.usd, \.usda, \.usdc or name an existing folder"):
        fm.save_animation(anim, tmp_path / "u.abc")


# ----------------------------------------------------------------------------------------------
# reliability: size bombs, long messages, far-off takes


def _peak_mb(fn, *args, **kw):
    """(exception, peak traced MB) of a call that must raise."""
    import tracemalloc

    tracemalloc.start()
    try:
        fn(*args, **kw)
    except Exception as err:  # noqa: BLE001 - returned for the caller's assertions
        exc = err
    else:
        exc = None
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    assert exc is not None, "the hostile file was read without an error"
    return exc, peak


_TRC_HEAD = ("PathFileType\t4\t(X/Y/Z)\tx.trc\nDataRate\tCameraRate\tNumFrames\tNumMarkers\t"
             "Units\n60\t60\t{T}\t{M}\tmm\nFrame#\tTime\t{names}\n\t\tX1\tY1\tZ1\n\n")


def _bomb_files(d: Path) -> dict:
    """One tiny hostile file per reader, each declaring a huge count: name -> (reader, regex)."""
    import io as _io
    import zipfile

    out = {}
    (d / "markers.trc").write_text(_TRC_HEAD.format(T=1, M=10**9, names="A\t\t") +
                                   "1\t0\t1\t2\t3\n")
    out["markers.trc"] = (fm.load_trc, r"markers.trc.*NumMarkers is 1000000000 but line 4 "
                                       r"names 1 markers")
    (d / "frames.trc").write_text(_TRC_HEAD.format(T=10**9, M=1, names="A\t\t") +
                                  "1\t0\t1\t2\t3\n")
    out["frames.trc"] = (fm.load_trc, r"frames.trc.*NumFrames is 1000000000 but the file has "
                                      r"2 lines after the header")
    names = "\t".join(f"M{i}\t\t" for i in range(20000))  # short rows: trailing markers missing
    (d / "sparse.trc").write_text(_TRC_HEAD.format(T=20000, M=20000, names=names) +
                                  "1\n" * 20000)
    out["sparse.trc"] = (fm.load_trc, r"sparse.trc.*NumFrames 20000 x NumMarkers 20000 declares "
                                      r"400000000 samples .* more than a \d+-byte file")
    (d / "wide.csv").write_text("time," + ",".join(f"m{i}_{a}" for i in range(50000)
                                                   for a in "xyz") + "\n0," + "1," * 10 + "\n")
    out["wide.csv"] = (fm.load_marker_csv, r"wide.csv' data row 1: 12 columns, the header has "
                                           r"150001")
    (d / "big.off").write_text("OFF\n1000000000 1000000000 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    out["big.off"] = (fm.load_mesh, r"big.off.*1000000000 vertices and 1000000000 faces, more "
                                    r"than the file holds")
    ply = ("ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\n"
           "property float z\nelement face {nf}\nproperty list uint int vertex_indices\n"
           "end_header\n")
    (d / "ascii.ply").write_text(ply.format(fmt="ascii", nv=10**9, nf=1) +
                                 "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    out["ascii.ply"] = (fm.load_mesh, r"ascii.ply.*ends in vertex 4 of 1000000000")
    (d / "bin.ply").write_bytes(ply.format(fmt="binary_little_endian", nv=10**9, nf=10**9)
                                .encode())
    out["bin.ply"] = (fm.load_mesh, r"bin.ply.*ends in vertex 0 of 1000000000")
    (d / "list.ply").write_bytes(ply.format(fmt="binary_little_endian", nv=3, nf=1).encode() +
                                 np.eye(3, dtype="<f4").tobytes() +
                                 struct.pack("<I", 4_000_000_000) + bytes(12))
    out["list.ply"] = (fm.load_mesh, r"list.ply.*face 0 of 1 .*declares a list of 4000000000 "
                                     r"values, more than the 12 bytes left")
    (d / "big.stl").write_bytes(bytes(80) + struct.pack("<I", 2**32 - 1) + bytes(50))
    out["big.stl"] = (fm.load_mesh, r"big.stl.*declares 4294967295 triangles .* the file has "
                                    r"134 bytes")
    (d / "big.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 " + "9" * 100000 + "\n")
    out["big.obj"] = (fm.load_mesh, r"big.obj' line 4: bad face index '9{20}.*\.\.\. "
                                    r"\(100002 characters\)")

    def npy(a):
        b = _io.BytesIO()
        np.save(b, a)
        return b.getvalue()

    head = _io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False,
                                                "shape": (10**9, 1, 3)})
    with zipfile.ZipFile(d / "header.npz", "w") as zf:  # an array header that lies
        zf.writestr("markers.npy", head.getvalue() + bytes(24))
        zf.writestr("marker_names.npy", npy(np.array(["a"])))
        zf.writestr("frame_rate.npy", npy(np.float64(60)))
    out["header.npz"] = (fm.load_markers, r"header.npz.*'markers' declares shape \(1000000000, 1, "
                                          r"3\) of float64 \(24000000000 bytes\) but its entry "
                                          r"holds 24 bytes")
    # a zip entry that lies about its size, and an array header that agrees with the lie
    head = _io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False,
                                                "shape": (10**8, 1, 3)})  # 2.4 GB: a zip32 size
    buf = _io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("vertices.npy", head.getvalue() + bytes(24))
        zf.writestr("faces.npy", npy(np.zeros((1, 3), np.int32)))
        zf.writestr("rate.npy", npy(np.float64(60)))
    raw = bytearray(buf.getvalue())
    lie = len(head.getvalue()) + 24 * 10**8
    lh = raw.find(b"PK\x03\x04")
    struct.pack_into("<I", raw, lh + 22, lie)
    cd = raw.find(b"PK\x01\x02")
    struct.pack_into("<I", raw, cd + 24, lie)
    (d / "entry.npz").write_bytes(bytes(raw))
    out["entry.npz"] = (fm.load_animation, r"entry.npz.*'vertices' declares 2400000\d+ bytes but "
                                           r"holds \d+ compressed bytes")
    return out


@pytest.mark.slow
def test_size_bombs_fail_fast_with_bounded_memory(tmp_path):
    for name, (reader, pattern) in _bomb_files(tmp_path).items():
        err, peak = _peak_mb(reader, tmp_path / name)
        assert isinstance(err, (fm.MarkerFormatError, fm.MeshFormatError)), (name, repr(err))
        assert re.search(pattern, str(err)), (name, str(err))
        assert peak < 64, f"{name}: {peak:.0f} MB traced before the error"
        assert len(str(err)) < 600, (name, len(str(err)))


@pytest.mark.slow
def test_long_values_are_cut_in_messages(tmp_path):
    from facemocap_jax.io._common import _short

    assert _short("x" * 10) == repr("x" * 10)
    cut = _short(list(range(10**6)))
    assert len(cut) < 260 and cut.endswith("characters)") and "..." in cut
    # an OBJ face that repeats a vertex a million times: a short one-line message
    (tmp_path / "rep.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 " + "3 " * 10**6 + "\n")
    with pytest.raises(fm.MeshFormatError, match=r"rep.obj' line 4: the face "
                                                 r"\[1, 2, 3, 3.*\.\.\. .*repeats a vertex") as ei:
        fm.load_mesh(tmp_path / "rep.obj")
    assert len(str(ei.value)) < 400 and "\n" not in str(ei.value)
    (tmp_path / "v.obj").write_text("v 0 0 " + "y" * 10**6 + "\n")
    with pytest.raises(fm.MeshFormatError, match="v.obj' line 1") as ei:
        fm.load_mesh(tmp_path / "v.obj")
    assert len(str(ei.value)) < 400
    (tmp_path / "cell.trc").write_text(_TRC_HEAD.format(T=1, M=1, names="A\t\t") +
                                       "1\t0\t" + "z" * 10**6 + "\t2\t3\n")
    with pytest.raises(fm.MarkerFormatError, match="cell.trc' data row 1, column 3") as ei:
        fm.load_trc(tmp_path / "cell.trc")
    assert len(str(ei.value)) < 400


def _far_take(offset_cm):
    rng = np.random.default_rng(3)
    pos = rng.normal(scale=5.0, size=(20, 4, 3)) + offset_cm
    return fm.MarkerTake(pos, ("a", "b", "c", "d"), 60.0)


@pytest.mark.parametrize("ext", ["trc", "csv", "npz", "c3d"])
def test_far_off_take_warns_and_keeps_coordinates(tmp_path, ext):
    """float64 file values 1e6 cm from the origin lose ~0.3 mm in float32: a warning naming
    the file suggests re-centring; the coordinates are not shifted."""
    import warnings

    far = tmp_path / f"far.{ext}"
    near = tmp_path / f"near.{ext}"
    big = _far_take(1e6)
    if ext == "npz":
        np.savez(far, markers=np.asarray(big.positions, np.float64),
                 marker_names=np.array(big.names), frame_rate=np.float64(60.0))
        np.savez(near, markers=np.asarray(big.positions, np.float64) - 1e6,
                 marker_names=np.array(big.names), frame_rate=np.float64(60.0))
    else:
        # the library writers take float32 positions (the default float): write float64 text
        save = {"trc": fm.save_trc, "csv": fm.save_marker_csv, "c3d": fm.save_c3d}[ext]
        save(big, far)
        save(_far_take(0.0), near)
    if np.dtype(fm.MarkerTake(np.zeros((1, 1, 3)), ("a",), 1.0).positions.dtype) != np.float32:
        pytest.skip("x64: float64 positions keep the precision")
    with pytest.warns(UserWarning, match=rf"far.{ext}.*reach 1\.0000\d*e\+06 cm from the origin.*"
                                         r"re-centre") as rec:
        take = fm.load_markers(far)
    assert len([w for w in rec if "re-centre" in str(w.message)]) == 1
    ref = np.asarray(big.positions, np.float64)
    got = np.asarray(take.positions, np.float64)
    assert np.nanmax(np.abs(got - ref)) < 0.1  # not re-centred: still at 1e6 cm
    assert abs(np.nanmean(got) - 1e6) < 10
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fm.load_markers(near)
