"""Hostile files and interrupted or concurrent writes; same key, same result across processes.

* every reader (OBJ, OFF, PLY ASCII/binary, STL binary/ASCII, GLB meshes, TRC, CSV, npz takes,
  npz/GLB/glTF animations) on seeded random corruptions of a valid file: a loaded object or a
  ``ValueError`` subclass naming the file, each within 5 s (C3D: ``test_c3d_corpus.py``);
* a write the OS stops half way (the file-size limit, as a full disk does) leaves the previous
  file and nothing else; two processes writing the same path end with one complete file;
* ``ga_blend``, ``lsq_blend`` and ``reconstruct`` (both solvers) give bit-identical results in
  two fresh processes (different hash seeds) and across calls.
"""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

import facemocap_jax as fm

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, *args, env=None, cwd=None) -> subprocess.Popen:
    """A fresh interpreter running ``code`` with this checkout's package first on the path."""
    e = dict(os.environ, **(env or {}))
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in e.get("PYTHONPATH", "").split(
        os.pathsep) if p])
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], env=e, cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


# ----------------------------------------------------------------------------------------------
# readers on corrupted files


def _seed_files(d: Path) -> dict:
    ico = trimesh.creation.icosphere(1)
    v, f = np.asarray(ico.vertices, np.float32), np.asarray(ico.faces, np.int32)
    mesh = fm.Mesh(v, f)
    for ext in ("obj", "off", "ply", "glb", "stl"):
        fm.save_mesh(mesh, d / f"m.{ext}")
    tm = trimesh.Trimesh(v, f, process=False)
    (d / "a.ply").write_bytes(trimesh.exchange.ply.export_ply(tm, encoding="ascii"))
    (d / "a.stl").write_text(trimesh.exchange.stl.export_stl_ascii(tm))
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(6, 4, 3)).astype(np.float32)
    pos[2, 1] = np.nan
    take = fm.MarkerTake(pos, ["a", "b", "c", "d"], 30.0)
    fm.save_trc(take, d / "t.trc")
    fm.save_marker_csv(take, d / "t.csv")
    np.savez(d / "take.npz", markers=pos, marker_names=np.array(take.names),
             frame_rate=np.array(30.0))
    anim = fm.Animation(v, f, (rng.normal(size=(2, len(v), 3)) * 0.1).astype(np.float32),
                        rng.uniform(size=(6, 2)).astype(np.float32), 30.0, markers=pos,
                        solved_markers=pos + np.float32(0.01), marker_names=take.names)
    fm.save_animation(anim, d / "an.npz")
    fm.save_animation(anim, d / "dn.npz", dense=True)
    fm.save_animation(anim, d / "an.glb")
    fm.save_animation(anim, d / "an.gltf")
    mesh_reader = fm.load_mesh
    return {"m.obj": mesh_reader, "m.off": mesh_reader, "m.ply": mesh_reader,
            "a.ply": mesh_reader, "m.glb": mesh_reader, "m.stl": mesh_reader,
            "a.stl": mesh_reader, "t.trc": fm.load_trc, "t.csv": fm.load_marker_csv,
            "take.npz": fm.load_markers, "an.npz": fm.load_animation,
            "dn.npz": fm.load_animation, "an.glb": fm.load_animation,
            "an.gltf": fm.load_animation}


def _corrupt(b: bytes, rng) -> bytes:
    b = bytearray(b)
    n, kind = len(b), int(rng.integers(6))
    if kind == 0:  # random bytes anywhere
        for _ in range(int(rng.integers(1, 8))):
            b[rng.integers(n)] = rng.integers(256)
    elif kind == 1:  # truncated
        b = b[:rng.integers(n)]
    elif kind == 2:  # bytes inserted
        i = int(rng.integers(n))
        b[i:i] = rng.integers(256, size=int(rng.integers(1, 20))).astype(np.uint8).tobytes()
    elif kind == 3:  # bytes deleted
        i = int(rng.integers(n))
        del b[i:i + int(rng.integers(1, 30))]
    elif kind == 4:  # characters a text format is made of
        for _ in range(int(rng.integers(1, 5))):
            b[rng.integers(n)] = int(rng.choice(list(b"0123456789-.e+ \n\tnaif,")))
    else:  # 8 consecutive random bytes (a word of a binary body, a zip header)
        i = int(rng.integers(max(1, n - 200)))
        b[i:i + 8] = rng.integers(256, size=8).astype(np.uint8).tobytes()
    return bytes(b)


def _check_loaded(obj) -> None:
    """What a reader returns is usable: finite geometry, faces in range, no inf samples."""
    if isinstance(obj, fm.Mesh):
        f = np.asarray(obj.faces)
        assert np.isfinite(np.asarray(obj.vertices)).all()
        assert f.min() >= 0 and f.max() < obj.n_vertices
        assert ((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])).all()
    elif isinstance(obj, fm.MarkerTake):
        assert obj.n_frames >= 1 and obj.n_markers >= 1 and obj.rate > 0
        assert not np.isinf(np.asarray(obj.positions)).any()
    else:
        assert isinstance(obj, fm.Animation)
        assert np.isfinite(np.asarray(obj.neutral)).all() and obj.n_frames >= 1
        assert np.asarray(obj.faces).max() < obj.n_vertices


def test_readers_on_random_corruptions(tmp_path):
    """60 seeded corruptions of each of 14 valid files (840 cases, a few seconds in all)."""
    seeds = tmp_path / "seed"
    seeds.mkdir()
    readers = _seed_files(seeds)
    cases = tmp_path / "cases"
    cases.mkdir()
    (cases / "an.bin").write_bytes((seeds / "an.bin").read_bytes())  # the .gltf's buffer
    outcomes: dict[str, int] = {}
    for k, (name, load) in enumerate(readers.items()):
        src = (seeds / name).read_bytes()
        rng = np.random.default_rng(k)
        for i in range(60):
            p = cases / f"c{i:02d}_{name}"
            p.write_bytes(_corrupt(src, rng))
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    obj = load(p)
                _check_loaded(obj)
                for w in caught:  # a warning names the file too
                    assert p.name in str(w.message), (name, i, str(w.message))
                kind = "loaded"
            except ValueError as err:
                assert p.name in str(err), (name, i, type(err).__name__, str(err))
                kind = type(err).__name__
            assert time.perf_counter() - t0 < 5.0, (name, i)
            outcomes[kind] = outcomes.get(kind, 0) + 1
            p.unlink()
    assert outcomes.get("loaded", 0) > 50  # some corruptions leave a readable file
    assert set(outcomes) <= {"loaded", "MeshFormatError", "MarkerFormatError"}, outcomes


def test_huge_declared_sizes_are_refused_before_allocating(tmp_path):
    """Headers that declare terabytes (npz arrays, PLY/OFF counts, binary STL triangle counts)
    are errors naming the file, found before any allocation."""
    import io
    import zipfile

    def npz(path, arrays, fake_shape):
        with zipfile.ZipFile(path, "w") as zf:
            for k, a in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, a)
                raw = buf.getvalue()
                if k in fake_shape:
                    raw = raw.replace(repr(a.shape).encode(), fake_shape[k].encode(), 1)
                zf.writestr(k + ".npy", raw)

    npz(tmp_path / "take.npz", {"markers": np.zeros((2, 1, 3)), "marker_names": np.array(["a"]),
                                "frame_rate": np.array(30.0)}, {"markers": "(200000000, 1000, 3)"})
    npz(tmp_path / "dense.npz", {"vertices": np.zeros((2, 3, 3), np.float32),
                                 "faces": np.array([[0, 1, 2]], np.int32),
                                 "rate": np.array(30.0)}, {"vertices": "(90000000, 300000, 3)"})
    (tmp_path / "big.ply").write_text("ply\nformat binary_little_endian 1.0\nelement vertex "
                                      "4000000000\nproperty float x\nproperty float y\nproperty "
                                      "float z\nend_header\n")
    (tmp_path / "big.off").write_text("OFF\n4000000000 4000000000 0\n0 0 0\n")
    (tmp_path / "big.stl").write_bytes(b"\0" * 80 + np.uint32(4e9).tobytes() + b"\0" * 100)
    for name, load, match in (("take.npz", fm.load_markers, "declares shape"),
                              ("dense.npz", fm.load_animation, "declares shape"),
                              ("big.ply", fm.load_mesh, "ends in vertex 0 of 4000000000"),
                              ("big.off", fm.load_mesh, "more than the file holds"),
                              ("big.stl", fm.load_mesh, "declares 4000000000 triangles")):
        with pytest.raises(ValueError, match=match) as err:
            load(tmp_path / name)
        assert name in str(err.value)


# ----------------------------------------------------------------------------------------------
# writes stopped by the OS half way


@contextlib.contextmanager
def _file_size_limit(limit: int):
    """Writes past ``limit`` bytes fail with EFBIG, as a full disk fails them with ENOSPC."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # an error, not a killed process
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)


def test_a_write_the_os_stops_half_way_keeps_the_previous_file(tmp_path):
    face = fm.datasets.synthetic_face(n_rings=16, n_segments=16)
    n = face.neutral
    rng = np.random.default_rng(0)
    t = 2000  # every file > 64 KB: the CSV of 3 coefficients too
    basis = np.asarray(face.expressions[:3]) - np.asarray(n.vertices)[None]
    anim = fm.Animation(n.vertices, n.faces, basis, rng.uniform(size=(t, 3)).astype(np.float32),
                        30.0, solved_markers=rng.normal(size=(t, 20, 3)).astype(np.float32))
    take = fm.MarkerTake(rng.normal(size=(t, 20, 3)).astype(np.float32),
                         [f"m{i}" for i in range(20)], 60.0)
    limit = 64 * 1024
    writes = {
        "a.glb": lambda p: fm.save_animation(anim, p),
        "a.gltf": lambda p: fm.save_animation(anim, p),  # + a.bin: replaced together or not
        "a.npz": lambda p: fm.save_animation(anim, p),
        "d.npz": lambda p: fm.save_animation(anim, p, dense=True),
        "a.csv": lambda p: fm.save_animation(anim, p),
        "a.c3d": lambda p: fm.save_animation(anim, p),
        "m.obj": lambda p: fm.save_mesh(fm.loop_subdivide(n), p),
        "t.trc": lambda p: fm.save_trc(take, p),
    }
    for name, write in writes.items():
        p = tmp_path / name
        if name.endswith(".gltf"):
            (tmp_path / "a.bin").write_bytes(b"previous bin")
        p.write_bytes(b"previous " + name.encode())
        before = {q.name: q.read_bytes() for q in tmp_path.iterdir()}
        with _file_size_limit(limit), pytest.raises(
                OSError, match=f"writing .*{name}.* failed \\(File too large\\)"):
            write(p)
        after = {q.name: q.read_bytes() for q in tmp_path.iterdir()}
        assert after == before, name  # no temp file, nothing replaced
        write(p)  # and without the limit it works
        assert (p.with_suffix(".bin") if name.endswith(".gltf") else p).stat().st_size > limit


def test_a_gltf_and_its_bin_are_replaced_together(tmp_path, monkeypatch):
    """The .bin is complete but the .gltf fails its check: neither file is replaced."""
    from facemocap_jax import _files

    anim = fm.Animation(np.eye(3), [[0, 1, 2]], np.ones((1, 3, 3)), np.zeros((4, 1)), 30.0)
    old = {"a.gltf": b"previous gltf", "a.bin": b"previous bin"}
    for name, data in old.items():
        (tmp_path / name).write_bytes(data)
    real = _files._check_size

    def gltf_comes_out_short(tmp, path, expected):
        real(tmp, path, expected)
        if path.suffix == ".gltf":
            raise OSError(f"writing {str(path)!r} failed: the temporary file holds fewer bytes")

    monkeypatch.setattr(_files, "_check_size", gltf_comes_out_short)
    with pytest.raises(OSError, match="a.gltf"):
        fm.save_animation(anim, tmp_path / "a.gltf")
    assert {q.name: q.read_bytes() for q in tmp_path.iterdir()} == old
    monkeypatch.undo()
    fm.save_animation(anim, tmp_path / "a.gltf")
    assert fm.load_animation(tmp_path / "a.gltf").n_frames == 4


# ----------------------------------------------------------------------------------------------
# two processes writing the same paths

_WRITER = """
import sys, time
from pathlib import Path
import numpy as np
import facemocap_jax as fm
k, c3d, glb, go, n = float(sys.argv[1]), sys.argv[2], sys.argv[3], Path(sys.argv[4]), int(sys.argv[5])
pos = np.full((300, 8, 3), k, np.float32) + np.arange(8, dtype=np.float32)[:, None]
take = fm.MarkerTake(pos, [f"m{i}" for i in range(8)], 60.0)
v = np.random.default_rng(0).normal(size=(400, 3)).astype(np.float32)
f = np.stack([np.arange(398), np.arange(1, 399), np.arange(2, 400)], 1)
anim = fm.Animation(v, f, np.ones((2, 400, 3), np.float32), np.full((300, 2), k, np.float32), 60.0)
fm.save_c3d(take, c3d + f".warm{k}.c3d"); fm.save_animation(anim, glb + f".warm{k}.glb")
print("ready", flush=True)
while not go.exists():
    time.sleep(0.001)
for i in range(n):
    fm.save_c3d(take, c3d)
    fm.save_animation(anim, glb)
"""


@pytest.mark.slow
def test_two_processes_writing_the_same_paths_leave_one_complete_file(tmp_path):
    c3d, glb, go = tmp_path / "t.c3d", tmp_path / "a.glb", tmp_path / "go"
    procs = [_python(_WRITER, k, c3d, glb, go, 60) for k in (1, 2)]
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "ready", p.communicate()
        for q in tmp_path.glob("*.warm*"):
            q.unlink()
        go.touch()
        seen = set()
        while any(p.poll() is None for p in procs):  # readers never see a partial file
            if c3d.exists():
                seen.add(("c3d", float(np.asarray(fm.load_c3d(c3d).positions)[0, 0, 0])))
            if glb.exists():
                seen.add(("glb", float(np.asarray(fm.load_animation(glb).coefficients)[0, 0])))
        for p in procs:
            out, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
    finally:
        for p in procs:
            p.kill()
    assert seen <= {(kind, k) for kind in ("c3d", "glb") for k in (1.0, 2.0)}, seen
    final_take = fm.load_c3d(c3d)
    k = float(np.asarray(final_take.positions)[0, 0, 0])
    assert k in (1.0, 2.0)
    np.testing.assert_array_equal(np.asarray(final_take.positions),
                                  np.full((300, 8, 3), k, np.float32)
                                  + np.arange(8, dtype=np.float32)[:, None])
    anim = fm.load_animation(glb)
    k = float(np.asarray(anim.coefficients)[0, 0])
    assert k in (1.0, 2.0) and anim.n_frames == 300
    np.testing.assert_array_equal(np.asarray(anim.coefficients), np.full((300, 2), k))
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.glb", "go", "t.c3d"]


# ----------------------------------------------------------------------------------------------
# same key, same result: across calls and across fresh processes

_SOLVES = """
import sys
import numpy as np, jax, facemocap_jax as fm
face = fm.datasets.synthetic_face(n_rings=16, n_segments=16)
bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
st = fm.datasets.synthetic_take(n_frames=6, seed=3, face=face, noise=0.01, missing=0.05,
                                weights="convex")
out = {}
for rep in range(2):  # the second call of each hits the compiled programs of the first
    for s, solver in (("ga", fm.GA(key=jax.random.key(0), generations=5)), ("lsq", fm.LSQ())):
        rec = fm.reconstruct(st.take, bank, solver=solver)
        out[f"reconstruct_{s}_{rep}"] = np.asarray(rec.animation.coefficients)
        out[f"reconstruct_{s}_fitness_{rep}"] = np.asarray(rec.fitness)
    r = fm.ga_blend(bank, rec.targets, key=jax.random.key(0), generations=5)
    out[f"ga_blend_{rep}"] = np.asarray(r.weights)
    out[f"ga_blend_fitness_{rep}"] = np.asarray(r.fitness)
    r = fm.lsq_blend(bank, rec.targets)
    out[f"lsq_blend_{rep}"] = np.asarray(r.weights)
np.savez(sys.argv[1], **out)
"""


@pytest.mark.slow
def test_same_key_same_result_across_calls_and_processes(tmp_path):
    procs = [_python(_SOLVES, tmp_path / f"r{i}.npz", env={"PYTHONHASHSEED": str(i)})
             for i in (1, 2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    a, b = (dict(np.load(tmp_path / f"r{i}.npz")) for i in (1, 2))
    assert len(a) == 14 and a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k  # bit for bit, NaN included
        first = k[:-1] + "0"
        assert a[k].tobytes() == a[first].tobytes(), k  # and across calls
    assert np.isfinite(a["ga_blend_0"]).all() and np.isfinite(a["lsq_blend_0"]).all()
