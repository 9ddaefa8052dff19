"""Hostile glTF sizes, a .gltf and its .bin as a pair, and temp files a killed writer left."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import tracemalloc

import numpy as np
import pytest
from conftest import assert_close

import facemocap_jax as fm
from facemocap_jax import _files
from facemocap_jax.io import _gltf
from facemocap_jax.io._common import MeshFormatError


def _anim(seed: int = 0, t: int = 40) -> fm.Animation:
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(12, 3)).astype(np.float32)
    f = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8], [8, 9, 10], [9, 10, 11]])
    basis = rng.normal(size=(3, 12, 3)).astype(np.float32) * 0.1
    return fm.Animation(v, f, basis, rng.uniform(size=(t, 3)).astype(np.float32), 30.0)


def _hidden(d) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.startswith("."))


# ----------------------------------------------------------------------------------------------
# size bombs


def _glb_with(tmp_path, edit) -> os.PathLike:
    doc, data = _gltf.gltf_document(_anim(), markers=False)
    edit(doc)
    p = tmp_path / "x.glb"
    p.write_bytes(_gltf.glb_bytes(doc, data))
    return p


def _pos(doc):  # the POSITION accessor and its buffer view
    a = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    return a, doc["bufferViews"][a["bufferView"]]


def _set(which, key, value):
    def edit(doc):
        a, bv = _pos(doc)
        target = {"acc": a, "view": bv, "buf": doc["buffers"][0]}[which]
        target[key] = value
    return edit


def _both(*edits):
    def edit(doc):
        for e in edits:
            e(doc)
    return edit


HOSTILE = {
    "stride 0, count 5e7": (_both(_set("view", "byteStride", 0), _set("acc", "count", 50_000_000)),
                            r"byteStride is 0"),
    "count 1e12": (_set("acc", "count", 10**12), r"accessor \d+: 1000000000000 x VEC3"),
    "count 5e7": (_set("acc", "count", 50_000_000), r"need \d+ bytes"),
    "negative stride": (_set("view", "byteStride", -12), r"byteStride is -12"),
    "huge stride": (_set("view", "byteStride", 10**9), r"byteStride is 1000000000"),
    "negative view offset": (_set("view", "byteOffset", -4096), r"byteOffset is -4096"),
    "negative accessor offset": (_set("acc", "byteOffset", -8), r"byteOffset is -8"),
    "view past the buffer": (_set("view", "byteLength", 2**40), r"byteLength 1099511627776"),
    "buffer past the data": (_set("buf", "byteLength", 2**40), r"buffers\[0\]\.byteLength"),
    "float count": (_set("acc", "count", 5e7), r"50000000 x VEC3.* need 600000000 bytes"),
    "zero count": (_set("acc", "count", 0), r"count is 0"),
    "bad component type": (_set("acc", "componentType", 5130), r"componentType is 5130"),
    "bad type": (_set("acc", "type", "MAT9"), r"type is 'MAT9'"),
    "missing view": (_set("acc", "bufferView", 999), r"bufferView 999 does not exist"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_glb_sizes_raise_with_bounded_memory(tmp_path, case):
    edit, message = HOSTILE[case]
    p = _glb_with(tmp_path, edit)
    tracemalloc.start()
    try:
        with pytest.raises(MeshFormatError, match=message) as info:
            fm.load_animation(p)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "x.glb" in str(info.value)
    assert peak < 16 * 2**20, peak  # the file is a few KB: nothing near the claimed sizes


def test_an_unedited_glb_still_reads(tmp_path):
    p = _glb_with(tmp_path, lambda doc: None)
    assert_close(fm.load_animation(p).coefficients, _anim().coefficients)


def test_a_strided_view_within_bounds_reads(tmp_path):
    """A legitimate interleaved-style stride (12 bytes of VEC3 in 24-byte rows) still reads."""
    a0 = _anim()
    doc, data = _gltf.gltf_document(a0, markers=False)
    a, bv = _pos(doc)
    v = np.asarray(a0.neutral, np.float32)
    rows = np.zeros((len(v), 6), np.float32)
    rows[:, :3] = v * np.float32(_gltf._TO_METRES[a0.units])  # glTF holds metres
    extra = rows.tobytes()
    total = sum(_gltf._part_size(x) for x in data)
    bv.update(byteOffset=total, byteLength=len(extra), byteStride=24)
    doc["buffers"][0]["byteLength"] = total + len(extra)
    p = tmp_path / "s.glb"
    p.write_bytes(_gltf.glb_bytes(doc, [*data, extra]))
    np.testing.assert_allclose(fm.load_animation(p).neutral, v, rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# a .gltf and its .bin


def test_save_gltf_returns_the_pair_and_records_the_bin_hash(tmp_path):
    import hashlib
    import json

    paths = fm.save_animation(_anim(), tmp_path / "a.gltf")
    assert [p.name for p in paths] == ["a.bin", "a.gltf"]
    doc = json.loads((tmp_path / "a.gltf").read_text())
    buf = doc["buffers"][0]
    data = (tmp_path / "a.bin").read_bytes()
    assert buf["byteLength"] == len(data)
    assert buf["extras"]["facemocap_bin_sha256"] == hashlib.sha256(data).hexdigest()
    assert _hidden(tmp_path) == []  # no temp file, no backup link left


def test_a_failed_second_rename_keeps_the_old_pair(tmp_path, monkeypatch):
    old, new = _anim(0), _anim(1)
    fm.save_animation(old, tmp_path / "a.gltf")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    real, calls = os.replace, []

    def second_fails(src, dst, *args, **kw):
        calls.append(str(dst))
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(src, dst, *args, **kw)

    monkeypatch.setattr(os, "replace", second_fails)
    with pytest.raises(OSError, match=r"a\.gltf.*restored"):
        fm.save_animation(new, tmp_path / "a.gltf")
    monkeypatch.undo()
    assert calls[0].endswith("a.bin") and calls[1].endswith("a.gltf")
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # nothing left over
    np.testing.assert_array_equal(fm.load_animation(tmp_path / "a.gltf").coefficients,
                                  old.coefficients)


def test_a_new_bin_beside_the_old_gltf_is_detected_at_equal_length(tmp_path):
    """What a process killed between the two renames leaves: the new .bin, the old .gltf."""
    old, new = _anim(0), _anim(1)
    fm.save_animation(old, tmp_path / "a.gltf")
    old_gltf = (tmp_path / "a.gltf").read_bytes()
    old_bin = (tmp_path / "a.bin").read_bytes()
    fm.save_animation(new, tmp_path / "a.gltf")
    assert len((tmp_path / "a.bin").read_bytes()) == len(old_bin)
    (tmp_path / "a.gltf").write_bytes(old_gltf)
    assert np.abs(np.asarray(old.coefficients) - np.asarray(new.coefficients)).max() > 0.5
    with pytest.raises(MeshFormatError, match=r"a\.gltf.*a\.bin.*do not belong together"):
        fm.load_animation(tmp_path / "a.gltf")
    (tmp_path / "a.bin").write_bytes(old_bin)  # the right .bin back: it reads
    np.testing.assert_array_equal(fm.load_animation(tmp_path / "a.gltf").coefficients,
                                  old.coefficients)


def test_a_bin_of_another_length_is_detected(tmp_path):
    fm.save_animation(_anim(0), tmp_path / "a.gltf")
    gltf = (tmp_path / "a.gltf").read_bytes()
    fm.save_animation(_anim(1, t=80), tmp_path / "a.gltf")  # a longer take
    (tmp_path / "a.gltf").write_bytes(gltf)
    with pytest.raises(MeshFormatError, match=r"a\.gltf.*a\.bin.*holds \d+ bytes.*has \d+"):
        fm.load_animation(tmp_path / "a.gltf")


def test_a_gltf_from_elsewhere_without_the_hash_still_reads(tmp_path):
    import json

    a0 = _anim()
    fm.save_animation(a0, tmp_path / "a.gltf")
    doc = json.loads((tmp_path / "a.gltf").read_text())
    del doc["buffers"][0]["extras"]
    (tmp_path / "a.gltf").write_text(json.dumps(doc))
    assert_close(fm.load_animation(tmp_path / "a.gltf").coefficients, a0.coefficients)


# ----------------------------------------------------------------------------------------------
# temp files a killed writer left

_KILLED = """
import os, sys
from pathlib import Path
from facemocap_jax._files import _atomic_target
with _atomic_target(Path(sys.argv[1])) as tmp:
    open(tmp, "wb").write(b"half a file")
    print(tmp, flush=True)
    os.kill(os.getpid(), 9)
"""


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _age(path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(path, (t, t))


@pytest.mark.slow
def test_a_sigkilled_writers_temp_file_is_removed_on_the_next_write(tmp_path):
    target = tmp_path / "out.glb"
    proc = subprocess.run([sys.executable, "-c", _KILLED, str(target)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    left = os.path.basename(proc.stdout.strip())
    assert left.startswith(".out.glb.") and left.endswith(".tmp.glb")
    assert _hidden(tmp_path) == [left] and not target.exists()
    _age(tmp_path / left, 2 * _files._STALE_DEAD_S)
    fm.save_animation(_anim(), target)
    assert _hidden(tmp_path) == []
    assert fm.load_animation(target).n_frames == 40


def test_only_stale_temp_files_of_that_target_are_removed(tmp_path):
    dead = _dead_pid()
    names = {
        "dead": f".a.glb.{dead}.abcd1234.tmp.glb",  # removed
        "dead, just now": f".a.glb.{dead}.abcd5678.tmp.glb",  # too recent: kept
        "live (this process)": f".a.glb.{os.getpid()}.zzzz0000.tmp.glb",  # kept
        "old pattern, old": ".a.glb.k2j_x9q0.tmp.glb",  # removed
        "old pattern, recent": ".a.glb.k2j_x9q1.tmp.glb",  # kept
        "other target": f".b.glb.{dead}.abcd1234.tmp.glb",  # kept
        "not ours": f".a.glb.{dead}.abcd1234.tmp.glb.keep",  # kept
    }
    for key, name in names.items():
        (tmp_path / name).write_bytes(b"x")
        if "recent" not in key and "just now" not in key:
            _age(tmp_path / name, 2 * _files._STALE_LEGACY_S)
    fm.save_animation(_anim(), tmp_path / "a.glb")
    kept = set(_hidden(tmp_path))
    assert kept == {n for k, n in names.items() if k not in ("dead", "old pattern, old")}


def test_temp_names_carry_the_writers_pid(tmp_path):
    with _files._atomic_target(tmp_path / "z.npz") as tmp:
        name = os.path.basename(tmp)
        assert name.startswith(f".z.npz.{os.getpid()}.") and name.endswith(".tmp.npz")
        open(tmp, "wb").close()
