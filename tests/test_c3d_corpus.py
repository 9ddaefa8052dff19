"""C3D corpus: files written by ezc3d and by the library, altered byte by byte to reproduce the
quirks of real writers, a seeded fuzz of corruptions, long takes, and interrupted writes.

The byte-level editor below (parse / write, Intel <-> DEC <-> MIPS) follows the C3D
specification and shares no code with ``facemocap_jax.io._c3d``; ezc3d 1.7.2 is the reference
reader wherever it can read the file.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import time
import tracemalloc
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import ezc3d
import numpy as np
import pytest

import facemocap_jax as fm
from facemocap_jax import _files as fio_files
from facemocap_jax.cli import main
from facemocap_jax.io import _c3d as fio_c3d

INTEL, DEC, MIPS = 84, 85, 86
_FLOAT_BYTES = [12, 20] + [304 + 4 * k for k in range(18)]  # header scale, rate, event times

# ----------------------------------------------------------------------------------------------
# a byte-level C3D editor


def _end(proc):
    return ">" if proc == MIPS else "<"


def dec_to_float(words: np.ndarray) -> np.ndarray:
    """VAX F-floats, as uint16 words in file order -> float64."""
    w = words.reshape(-1, 2).astype(np.uint32)
    bits = (w[:, 0] << 16) | w[:, 1]
    exp = (bits >> 23) & 0xFF
    val = np.ldexp(1.0 + (bits & 0x7FFFFF) / 2.0**23, exp.astype(np.int64) - 129)
    return np.where(exp == 0, 0.0, np.where(bits >> 31, -val, val))


def float_to_dec(vals) -> np.ndarray:
    v = np.asarray(vals, dtype=np.float64).ravel()
    ieee = np.where(v == 0, 0, (v * 4.0).astype("<f4").view("<u4")).astype(np.uint32)
    return np.stack([ieee >> 16, ieee & 0xFFFF], axis=1).astype("<u2").ravel()


def enc_f32(vals, proc) -> bytes:
    if proc == DEC:
        return float_to_dec(vals).tobytes()
    return np.asarray(vals, dtype=_end(proc) + "f4").tobytes()


def dec_f32(b: bytes, proc) -> np.ndarray:
    if proc == DEC:
        return dec_to_float(np.frombuffer(b, "<u2"))
    return np.frombuffer(b, _end(proc) + "f4").astype(np.float64)


@dataclass
class Rec:
    """One parameter-section record; a group when ``typ`` is None."""
    gid: int
    name: str
    desc: bytes = b""
    typ: int | None = None
    dims: tuple = ()
    value: object = None  # bytes (char, byte), int array (int16), float array (float)
    locked: bool = False  # a negative name length

    @property
    def is_group(self):
        return self.typ is None


@dataclass
class C3D:
    proc: int
    words: np.ndarray      # the 256 header words
    floats: dict           # header byte offset -> float
    raw_header: bytes
    recs: list = field(default_factory=list)
    data: bytes = b""      # everything from the data start on

    def gid(self, group):
        return {r.name: r.gid for r in self.recs if r.is_group}[group]

    def find(self, group, name):
        gid = self.gid(group)
        return next((r for r in self.recs if not r.is_group and r.gid == gid and r.name == name),
                    None)

    def set(self, group, name, typ, value, dims=None):
        """Replace or add a parameter (and its group)."""
        if group not in {r.name for r in self.recs if r.is_group}:
            self.recs.append(Rec(max(abs(r.gid) for r in self.recs) + 1, group))
        if typ == -1:
            strs = [value] if isinstance(value, str) else list(value)
            width = max(len(s) for s in strs)
            value = b"".join(s.ljust(width).encode() for s in strs)
            dims = (width,) if len(strs) == 1 else (width, len(strs))
        else:
            value = np.atleast_1d(np.asarray(value, dtype=np.int64 if typ == 2 else np.float64))
            dims = dims if dims is not None else (() if value.size == 1 else (value.size,))
        new = Rec(self.gid(group), name, b"", typ, tuple(dims), value)
        old = self.find(group, name)
        if old is None:
            self.recs.append(new)
        else:
            self.recs[self.recs.index(old)] = new


def parse(b: bytes) -> C3D:
    poff = (b[0] - 1) * 512
    proc = b[poff + 3]
    e = _end(proc)
    words = np.array(struct.unpack(e + "256H", b[:512]), dtype=np.int64)
    c = C3D(proc, words, {o: float(dec_f32(b[o:o + 4], proc)[0]) for o in _FLOAT_BYTES}, b[:512])
    data_start = int(words[8])
    end = max(poff + 512 * b[poff + 2], (data_start - 1) * 512)
    pos = poff + 4
    while pos + 2 <= end:
        nlen, gid = struct.unpack_from("bb", b, pos)
        if nlen == 0:
            break
        name = b[pos + 2:pos + 2 + abs(nlen)].decode()
        q = pos + 2 + abs(nlen)
        (off,) = struct.unpack_from(e + "h", b, q)
        body = q + 2
        if gid < 0:
            c.recs.append(Rec(-gid, name, b[body + 1:body + 1 + b[body]], locked=nlen < 0))
        else:
            typ, ndim = struct.unpack_from("bB", b, body)
            dims = tuple(b[body + 2:body + 2 + ndim])
            d0 = body + 2 + ndim
            d1 = d0 + abs(typ) * (math.prod(dims) if ndim else 1)
            raw = b[d0:d1]
            val = (np.frombuffer(raw, e + "i2").astype(np.int64) if typ == 2 else
                   dec_f32(raw, proc) if typ == 4 else bytes(raw))
            c.recs.append(Rec(gid, name, b[d1 + 1:d1 + 1 + b[d1]], typ, dims, val, nlen < 0))
        if off == 0:
            break
        pos = q + off
    c.data = b[(data_start - 1) * 512:]
    return c


def _rec_bytes(r: Rec, proc, last: bool) -> bytes:
    e = _end(proc)
    nb = r.name.encode()
    if r.is_group:
        body, gid = bytes([len(r.desc)]) + r.desc, -r.gid
    else:
        if r.typ == 2:
            data = (np.asarray(r.value, dtype=np.int64) & 0xFFFF).astype(e + "u2").tobytes()
        elif r.typ == 4:
            data = enc_f32(r.value, proc)
        else:
            data = bytes(r.value)
        body = struct.pack("bB", r.typ, len(r.dims)) + bytes(r.dims) + data + \
            bytes([len(r.desc)]) + r.desc
        gid = r.gid
    nlen = -len(nb) if r.locked else len(nb)
    return struct.pack("bb", nlen, gid) + nb + struct.pack(e + "h", 0 if last else
                                                             2 + len(body)) + body


def write(c: C3D, *, proc=None, nblocks=None, last_offset_zero=False) -> bytes:
    """Serialize ``c``: ``proc`` converts every number (header, parameters, data: float data
    when the header scale is negative, else int16); ``nblocks`` overrides the declared
    parameter block count (the layout uses the real one)."""
    src, proc = c.proc, c.proc if proc is None else proc
    e = _end(proc)
    for _ in range(2):  # DATA_START depends on the section size, not the other way round
        body = b"".join(_rec_bytes(r, proc, last_offset_zero and i == len(c.recs) - 1)
                        for i, r in enumerate(c.recs))
        blocks = -(-(4 + len(body)) // 512)
        data_start = 2 + blocks
        if c.find("POINT", "DATA_START") is not None:
            c.find("POINT", "DATA_START").value = np.array([data_start])
    sect = bytearray((bytes([1, 0x50, 0, proc]) + body).ljust(blocks * 512, b"\0"))
    sect[2] = blocks if nblocks is None else nblocks
    words = c.words.copy()
    words[8] = data_start
    head = bytearray(struct.pack(e + "256H", *[int(w) & 0xFFFF for w in words]))
    head[0], head[1] = 2, 0x50
    for o, v in c.floats.items():
        head[o:o + 4] = enc_f32([v], proc)
    head[376:] = c.raw_header[376:]  # event flags and labels: bytes
    data = c.data
    if proc != src and c.floats[12] < 0:
        data = enc_f32(dec_f32(data[:len(data) // 4 * 4], src), proc)
    elif proc != src:
        data = np.frombuffer(data[:len(data) // 2 * 2], _end(src) + "i2").astype(e + "i2").tobytes()
    return bytes(head) + bytes(sect) + data


def frame_values(c: C3D) -> np.ndarray:
    """(T, values a frame) of a float file's data block, T from the header."""
    T = int(c.words[4] - c.words[3] + 1)
    n = 4 * int(c.find("POINT", "USED").value[0]) + int(c.words[2])
    return dec_f32(c.data[:T * n * 4], c.proc).reshape(T, n)


def set_frame_values(c: C3D, vals: np.ndarray) -> None:
    raw = enc_f32(vals.ravel(), c.proc)
    c.data = raw + b"\0" * (-len(raw) % 512)


# ----------------------------------------------------------------------------------------------
# the reference files


def _ref_points(path) -> np.ndarray:
    """(T, M, 3) from ezc3d, NaN where ezc3d flags the point or it is exactly at the origin."""
    c = ezc3d.c3d(str(path))
    xyz = np.transpose(np.asarray(c["data"]["points"])[:3], (2, 1, 0)).copy()
    xyz[np.all(xyz == 0, axis=-1)] = np.nan
    xyz[np.isnan(xyz).any(-1)] = np.nan
    return xyz


def _pos(take) -> np.ndarray:
    return np.asarray(take.positions, dtype=np.float64)


def _same(a, b, rtol=0.0):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(a, b, rtol=rtol, atol=0)


_T, _M = 36, 7  # 7 points x 36 frames: 4032 data bytes, padded to 4096


def _lib_take(T=_T, M=_M, seed=0, gaps=0.1):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-12, 12, size=(T, M, 3)).astype(np.float32)
    pos[rng.random((T, M)) < gaps] = np.nan
    return fm.MarkerTake(pos, [f"mk{i}" for i in range(M)], 120.0)


def _ezc3d_file(path, T=_T, M=_M, seed=1, analog=True, units="mm"):
    """ezc3d's own writer: mm, residual -1 gaps, analog channels, ezc3d's default groups."""
    rng = np.random.default_rng(seed)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(f"P{i} x" for i in range(M))
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    pts = np.ones((4, M, T))
    pts[:3] = rng.uniform(-200, 200, size=(3, M, T))
    res = np.full((1, M, T), 1.0)
    gone = rng.random((M, T)) < 0.1
    pts[:3, gone] = 0.0
    res[0, gone] = -1.0
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": res}
    if analog:
        c["parameters"]["ANALOG"]["RATE"]["value"] = [1000]
        c["parameters"]["ANALOG"]["LABELS"]["value"] = ("emg1", "emg2")
        c["data"]["analogs"] = rng.normal(size=(1, 2, T * 10))
    c.write(str(path))
    return Path(path)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """Two originals (bytes) and what each reads as (cm)."""
    d = tmp_path_factory.mktemp("c3d_corpus")
    take = _lib_take()
    fm.save_c3d(take, d / "lib.c3d")
    ez = _ezc3d_file(d / "ez.c3d")
    return {"dir": d, "lib": (d / "lib.c3d").read_bytes(), "lib_take": take,
            "ez": ez.read_bytes(), "ez_cm": _ref_points(ez) / 10.0,
            "ez_names": tuple(f"P{i} x" for i in range(_M))}


def _load(d, name, data, **kw):
    p = d / name
    p.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean file reads without warnings
        return fm.load_c3d(p, **kw)


def test_editor_round_trips_both_originals(corpus):
    for key in ("lib", "ez"):
        b = corpus[key]
        assert write(parse(b), last_offset_zero=key == "lib") == b


def test_reader_equals_ezc3d_on_intel_and_dec(corpus):
    d = corpus["dir"]
    lib, ez = corpus["lib"], corpus["ez"]
    for name, data in {"lib": lib, "ez": ez, "lib_dec": write(parse(lib), proc=DEC),
                       "ez_dec": write(parse(ez), proc=DEC)}.items():
        take = _load(d, f"{name}.c3d", data, units="cm" if "lib" in name else "mm")
        ref = _ref_points(d / f"{name}.c3d")  # ezc3d reads DEC files too
        _same(_pos(take), ref.astype(np.float32), rtol=1e-7 if "dec" in name else 0)
    _same(_pos(fm.load_c3d(d / "lib.c3d")), corpus["lib_take"].positions)
    ez_take = fm.load_c3d(d / "ez.c3d")
    assert ez_take.names == corpus["ez_names"] and ez_take.rate == 100.0
    assert 0.05 < np.isnan(_pos(ez_take)[..., 0]).mean() < 0.2


def test_integer_data(corpus):
    """Float data turned into int16 with POINT:SCALE 0.25 mm: values x scale, gaps kept."""
    d = corpus["dir"]
    c = parse(corpus["ez"])
    vals = frame_values(c)
    T = vals.shape[0]
    pts = vals[:, :4 * _M].reshape(T, _M, 4)
    ints = np.round(pts[..., :3] / 0.25).astype("<i2")
    resid = np.where(pts[..., 3] < 0, -1, 3).astype("<i2")
    analog = np.zeros((T, vals.shape[1] - 4 * _M), "<i2")
    block = np.concatenate([np.concatenate([ints, resid[..., None]], -1).reshape(T, -1), analog],
                           axis=1).tobytes()
    c.data = block + b"\0" * (-len(block) % 512)
    c.floats[12] = 0.25
    c.set("POINT", "SCALE", 4, [0.25])
    want = ints * np.float64(np.float32(0.25)) / 10.0
    want[pts[..., 3] < 0] = np.nan
    for proc in (INTEL, DEC, MIPS):
        take = _load(d, f"int{proc}.c3d", write(c, proc=proc))
        _same(_pos(take), want.astype(np.float32))
        if proc != MIPS:
            _same(_pos(take), (_ref_points(d / f"int{proc}.c3d") / 10).astype(np.float32))


def test_understated_block_count(corpus):
    """The parameters run past 512 * nblocks (Motion Analysis, Vicon Workstation 5.2)."""
    d = corpus["dir"]
    for key in ("lib", "ez"):
        c = parse(corpus[key])
        c.set("MANUFACTURER", "SOFTWARE", -1, ["a writer with a long name " * 4] * 6)  # > 1 block
        full = write(c)
        assert full[512 + 2] >= 2
        cut = write(c, nblocks=1)
        want = _load(d, f"full_{key}.c3d", full)
        got = _load(d, f"under_{key}.c3d", cut)
        _same(_pos(got), _pos(want))
        assert got.names == want.names
        assert ezc3d.c3d(str(d / f"under_{key}.c3d"))["data"]["points"].shape[2] == _T


def test_parameters_without_group_record(corpus):
    """DEC files of the c3d.org sample set: a parameter's group has no group record."""
    d = corpus["dir"]
    for key, group in (("ez", "ANALOG"), ("ez", "EZC3D"), ("lib", "ANALOG")):
        c = parse(corpus[key])
        c.recs = [r for r in c.recs if not (r.is_group and r.name == group)]
        take = _load(d, f"orphan_{key}_{group}.c3d", write(c, proc=DEC))
        want = corpus["ez_cm"] if key == "ez" else corpus["lib_take"].positions
        _same(_pos(take), np.asarray(want, np.float32), rtol=1e-7 if key == "ez" else 0)


def test_truncated_units(corpus):
    d = corpus["dir"]
    lib = corpus["lib_take"]
    for unit, cut in (("m", "mete"), ("mm", "mill"), ("cm", "cent"), ("m", "met")):
        fm.save_c3d(lib, d / "u.c3d", units=unit)
        c = parse((d / "u.c3d").read_bytes())
        c.set("POINT", "UNITS", -1, cut)
        take = _load(d, f"units_{cut}.c3d", write(c, last_offset_zero=True))
        _same(_pos(take), _pos(fm.load_c3d(d / "u.c3d")))
        np.testing.assert_allclose(_pos(take), _pos(lib), rtol=1e-6)
    c.set("POINT", "UNITS", -1, "me")  # too short to tell
    (d / "me.c3d").write_bytes(write(c))
    with pytest.raises(fm.C3DFormatError, match="me.c3d.*unknown units 'me'"):
        fm.load_c3d(d / "me.c3d")


def test_inconsistent_point_counts(corpus):
    d = corpus["dir"]
    lib = corpus["lib_take"]
    # header 7 (right), POINT:USED 8 with an 8th label: read 7, say so (ezc3d reads 8, garbled)
    c = parse(corpus["lib"])
    c.find("POINT", "USED").value = np.array([_M + 1])
    c.set("POINT", "LABELS", -1, list(lib.names) + ["extra"])
    (d / "used8.c3d").write_bytes(write(c))
    with pytest.warns(UserWarning, match=r"used8.c3d.*header says 7 points and POINT:USED 8; "
                                         r"read 7"):
        take = fm.load_c3d(d / "used8.c3d")
    _same(_pos(take), lib.positions)
    assert take.names == lib.names
    # header 6, POINT:USED 7 (right)
    c = parse(corpus["lib"])
    c.words[1] = _M - 1
    (d / "head6.c3d").write_bytes(write(c))
    with pytest.warns(UserWarning, match="header says 6 points and POINT:USED 7; read 7"):
        take = fm.load_c3d(d / "head6.c3d")
    _same(_pos(take), lib.positions)
    # neither fits the data: both named
    c.words[1], c.find("POINT", "USED").value = _M + 2, np.array([_M + 1])
    (d / "neither.c3d").write_bytes(write(c))
    with pytest.raises(fm.C3DFormatError, match=r"neither.c3d.*inconsistent: the header says 9 "
                                                r"points and POINT:USED 8"):
        fm.load_c3d(d / "neither.c3d")


def test_analog_only(corpus):
    """EMG / force-plate files: frames of analog values only."""
    d = corpus["dir"]
    c = parse(corpus["ez"])
    vals = frame_values(c)
    set_frame_values(c, vals[:, 4 * _M:])
    c.words[1] = 0
    c.find("POINT", "USED").value = np.array([0])
    (d / "analog.c3d").write_bytes(write(c))
    with pytest.raises(fm.C3DFormatError, match="analog.c3d.*holds no 3D points, only 2 analog "
                                                "channels"):
        fm.load_c3d(d / "analog.c3d")


def test_mips_big_endian(corpus):
    """MIPS / SGI files (big-endian IEEE), which ezc3d 1.7 refuses, read equal to the Intel file."""
    d = corpus["dir"]
    for key, want in (("lib", corpus["lib_take"].positions), ("ez", corpus["ez_cm"])):
        mips = write(parse(corpus[key]), proc=MIPS, last_offset_zero=key == "lib")
        assert mips[(mips[0] - 1) * 512 + 3] == MIPS
        take = _load(d, f"mips_{key}.c3d", mips)
        _same(_pos(take), np.asarray(want, np.float32), rtol=1e-7 if key == "ez" else 0)
        assert take.rate == (120.0 if key == "lib" else 100.0)
        with pytest.raises(RuntimeError, match="MIPS"):
            ezc3d.c3d(str(d / f"mips_{key}.c3d"))


def test_zero_gaps_and_warnings(corpus, tmp_path):
    d = corpus["dir"]
    c = parse(corpus["ez"])
    vals = frame_values(c)
    pts = vals[:, :4 * _M].reshape(_T, _M, 4)
    pts[5, 2] = [0, 0, 0, 2.0]        # a gap stored as the origin with a residual >= 0
    pts[:30, 4] = [0, 0, 0, 0.0]      # a marker mostly lost
    vals[:, :4 * _M] = pts.reshape(_T, -1)
    set_frame_values(c, vals)
    take = _load(d, "zeros.c3d", write(c))
    pos = _pos(take)
    assert np.isnan(pos[5, 2]).all() and np.isnan(pos[:30, 4]).all()
    assert not np.isnan(pos[30:, 4]).any()
    # more than half missing
    pts[:, :5] = [0, 0, 0, -1.0]
    vals[:, :4 * _M] = pts.reshape(_T, -1)
    set_frame_values(c, vals)
    (d / "sparse.c3d").write_bytes(write(c))
    with pytest.warns(UserWarning, match=r"sparse.c3d.*: \d+% of the marker samples are missing"):
        fm.load_c3d(d / "sparse.c3d")
    # no POINT:UNITS, values that look like metres (a face 0.2 wide)
    small = fm.MarkerTake(np.asarray(corpus["lib_take"].positions) / 100.0,
                          corpus["lib_take"].names, 120.0)
    fm.save_c3d(small, tmp_path / "m.c3d")
    c = parse((tmp_path / "m.c3d").read_bytes())
    c.recs.remove(c.find("POINT", "UNITS"))
    (d / "nounits.c3d").write_bytes(write(c))
    with pytest.warns(UserWarning, match="nounits.c3d.*POINT:UNITS is absent.*file_units='m'"):
        take = fm.load_c3d(d / "nounits.c3d")
    _same(_pos(take), _pos(small) / 10.0, rtol=1e-6)  # read as mm, as the standard says
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _same(_pos(fm.load_c3d(d / "nounits.c3d", file_units="m")), _pos(small) * 100, rtol=1e-6)


def test_info_reports_missing_per_marker(corpus, capsys):
    d = corpus["dir"]
    (d / "info.c3d").write_bytes(corpus["lib"])
    assert main(["info", str(d / "info.c3d")]) == 0
    out = capsys.readouterr().out
    frac = np.isnan(_pos(corpus["lib_take"])[..., 0]).mean(axis=0)
    assert f"{_T} frames x {_M} markers" in out
    for name, f in zip(corpus["lib_take"].names, frac):
        assert f"{name} {f:.1%}" in out


# ----------------------------------------------------------------------------------------------
# long takes


_LONG = 100_000


@pytest.fixture(scope="module")
def long_take():
    rng = np.random.default_rng(5)
    pos = rng.uniform(-20, 20, size=(_LONG, 3, 3)).astype(np.float32)
    pos[rng.random((_LONG, 3)) < 0.05] = np.nan
    pos[-1, 0] = [1.5, -2.5, 3.5]  # the last frame is there
    return fm.MarkerTake(pos, ["a", "b", "c"], 120.0)


def test_long_take_ours(long_take, tmp_path, monkeypatch):
    p = tmp_path / "long.c3d"
    fm.save_c3d(long_take, p)
    head = np.frombuffer(p.read_bytes()[:512], "<u2")
    assert (head[3], head[4]) == (1, 65535)  # the header frame count is clamped
    raw = ezc3d.c3d(str(p))
    assert raw["parameters"]["POINT"]["LONG_FRAMES"]["value"][0] == _LONG
    start = raw["parameters"]["TRIAL"]["ACTUAL_START_FIELD"]["value"]
    stop = raw["parameters"]["TRIAL"]["ACTUAL_END_FIELD"]["value"]
    assert list(start) == [1, 0] and (int(stop[0]) & 0xFFFF) + 65536 * int(stop[1]) == _LONG
    # ezc3d reads a file whose header says 65535 frames to its end: it gets all, equal
    _same(_ref_points(p), long_take.positions)
    monkeypatch.setattr(fio_c3d, "_CHUNK_BYTES", 1 << 16)  # many chunks, ragged last one
    tracemalloc.start()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = fm.load_c3d(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    _same(back.positions, long_take.positions)
    out_bytes = _LONG * 3 * 3 * 4
    assert peak < 1.5 * out_bytes, peak  # read in chunks: never the samples twice


def test_long_take_ezc3d_patched(long_take, tmp_path):
    """ezc3d writes all frames but only 65535 in the header; other writers add the length."""
    pts = np.ones((4, 3, _LONG))
    pos = np.asarray(long_take.positions, dtype=np.float64)
    miss = np.isnan(pos).any(-1)
    pts[:3] = np.transpose(np.where(miss[..., None], 0.0, pos), (2, 1, 0))
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [120]
    c["parameters"]["POINT"]["LABELS"]["value"] = long_take.names
    c["parameters"]["POINT"]["UNITS"]["value"] = ["cm"]
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": np.where(miss.T, -1.0, 0.0)[None]}
    c.write(str(tmp_path / "ez_long.c3d"))
    src = parse((tmp_path / "ez_long.c3d").read_bytes())
    assert src.words[4] == 65535 and len(src.data) >= _LONG * 3 * 16
    variants = {}
    v = parse((tmp_path / "ez_long.c3d").read_bytes())
    v.set("POINT", "LONG_FRAMES", 4, [_LONG])
    variants["long_float"] = v
    v = parse((tmp_path / "ez_long.c3d").read_bytes())
    v.set("TRIAL", "ACTUAL_START_FIELD", 2, [1, 0])
    v.set("TRIAL", "ACTUAL_END_FIELD", 2, [_LONG & 0xFFFF, _LONG >> 16])
    variants["trial"] = v
    for name, v in variants.items():
        take = _load(tmp_path, f"{name}.c3d", write(v))
        _same(take.positions, long_take.positions)
    # cut short: the clamped header is no count; the long count is, and the file is truncated
    data = write(variants["long_float"])
    (tmp_path / "cut.c3d").write_bytes(data[:len(data) - len(src.data) + (_LONG - 50) * 48])
    with pytest.raises(fm.C3DFormatError, match="cut.c3d.*LONG_FRAMES declares 100000 frames.*"
                                                "only 99950"):
        fm.load_c3d(tmp_path / "cut.c3d")


def test_long_frames_int_and_stale(corpus):
    d = corpus["dir"]
    lib = corpus["lib_take"]
    c = parse(corpus["lib"])
    c.words[4] = 20  # a header that says 20 frames
    c.set("POINT", "LONG_FRAMES", 2, [_T])  # an int LONG_FRAMES with the real count
    take = _load(d, "long_int.c3d", write(c))
    _same(_pos(take), lib.positions)
    c.set("POINT", "LONG_FRAMES", 4, [5 * _T])  # stale: more than the data hold
    (d / "stale.c3d").write_bytes(write(c))
    with pytest.warns(UserWarning, match="LONG_FRAMES says 180 frames .* read the header's 20"):
        take = fm.load_c3d(d / "stale.c3d")
    _same(_pos(take), _pos(lib)[:20])


# ----------------------------------------------------------------------------------------------
# fuzz


def _corrupt(rng, b: bytes) -> tuple[bytes, int]:
    b = bytearray(b)
    kind = rng.integers(0, 6)
    head_params = 512 * (1 + b[512 + 2])
    if kind == 0:    # flip bytes in header / parameters
        for _ in range(int(rng.integers(1, 6))):
            b[int(rng.integers(0, head_params))] = int(rng.integers(0, 256))
    elif kind == 1:  # flip bytes anywhere
        for _ in range(int(rng.integers(1, 9))):
            b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
    elif kind == 2:  # truncate
        del b[int(rng.integers(0, len(b))):]
    elif kind == 3:  # insert bytes
        at = int(rng.integers(0, len(b)))
        b[at:at] = rng.bytes(int(rng.integers(1, 700)))
    elif kind == 4:  # a random 16-bit header word
        w = int(rng.integers(0, 12))
        b[2 * w:2 * w + 2] = struct.pack("<H", int(rng.integers(0, 65536)))
    else:            # random bytes inside the data block only: the layout stays
        start = (struct.unpack_from("<H", b, 16)[0] - 1) * 512
        for _ in range(int(rng.integers(1, 9))):
            b[int(rng.integers(start, len(b)))] = int(rng.integers(0, 256))
    return bytes(b), kind


@pytest.mark.slow
def test_fuzz_1000_corruptions(corpus, tmp_path):
    """Every outcome is a take or a C3DFormatError naming the file; each under 5 s."""
    rng = np.random.default_rng(2024)
    d = corpus["dir"]
    originals = {k: (corpus[k], np.asarray(_load(d, f"orig_{k}.c3d", corpus[k]).positions))
                 for k in ("lib", "ez")}
    outcomes = {"error": 0, "take": 0}
    t_all = time.perf_counter()
    tracemalloc.start()
    for i in range(1000):
        key = "lib" if i % 2 else "ez"
        src, want = originals[key]
        data, kind = _corrupt(rng, src)
        p = tmp_path / f"fuzz{i}_{key}.c3d"
        p.write_bytes(data)
        t0 = time.perf_counter()
        tracemalloc.reset_peak()
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            try:
                take = fm.load_c3d(p)
            except fm.C3DFormatError as err:
                assert p.name in str(err), str(err)
                outcomes["error"] += 1
                take = None
        assert time.perf_counter() - t0 < 5.0
        assert tracemalloc.get_traced_memory()[1] < 64 << 20  # no allocation beyond the file
        assert all(issubclass(w.category, UserWarning) and p.name in str(w.message)
                   for w in seen)
        if take is not None:
            outcomes["take"] += 1
            pos = np.asarray(take.positions)
            assert take.n_frames >= 1 and take.n_markers >= 1 and np.isfinite(take.rate)
            assert take.rate > 0 and len(set(take.names)) == take.n_markers
            assert not np.isinf(pos).any()
            if kind == 5:  # data bytes only: same layout, every untouched frame equal
                assert pos.shape == want.shape
                diff = ~((pos == want) | (np.isnan(pos) & np.isnan(want))).all(axis=(1, 2))
                assert diff.sum() <= 8
        p.unlink()
    tracemalloc.stop()
    assert outcomes["error"] > 100 and outcomes["take"] > 100, outcomes
    assert time.perf_counter() - t_all < 60


# ----------------------------------------------------------------------------------------------
# writes: verified before the rename, removed on SIGTERM / SIGINT


def test_truncated_temp_file_is_not_renamed(tmp_path, monkeypatch):
    take = _lib_take()
    p = tmp_path / "t.c3d"
    p.write_bytes(b"old")
    real = fio_c3d._write_c3d

    def short(fh, prologue, data):  # a write that loses its tail without an error
        real(fh, prologue, data)
        fh.truncate(len(prologue) + 100)

    monkeypatch.setattr(fio_c3d, "_write_c3d", short)
    with pytest.raises(OSError, match="t.c3d.*does not read back as 36 frames x 7 points"):
        fm.save_c3d(take, p)
    assert p.read_bytes() == b"old" and sorted(os.listdir(tmp_path)) == ["t.c3d"]

    real_open = open

    class Lossy:
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            return self.fh.write(data[:len(data) // 2]) and len(data)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    monkeypatch.setattr(fio_files, "open", lambda *a, **k: Lossy(real_open(*a, **k)),
                        raising=False)
    for name, save in (("t.trc", fm.save_trc), ("t.csv", fm.save_marker_csv)):
        (tmp_path / name).write_bytes(b"old")
        with pytest.raises(OSError, match=f"{name}.*expected"):
            save(take, tmp_path / name)
        assert (tmp_path / name).read_bytes() == b"old"
    monkeypatch.undo()

    real_savez = np.savez

    def half_npz(fh, **arrays):
        import io
        buf = io.BytesIO()
        real_savez(buf, **arrays)
        fh.write(buf.getvalue()[:-40])  # no central directory: not an archive

    monkeypatch.setattr(np, "savez", half_npz)
    (tmp_path / "a.npz").write_bytes(b"old")
    anim = fm.Animation(np.eye(3), [[0, 1, 2]], np.zeros((1, 3, 3)), np.zeros((2, 1)), 30.0)
    with pytest.raises(OSError, match="a.npz.*does not read back"):
        fm.save_animation(anim, tmp_path / "a.npz")
    assert (tmp_path / "a.npz").read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["a.npz", "t.c3d", "t.csv", "t.trc"]


def test_sigterm_in_process_removes_temp_and_calls_previous_handler(tmp_path, monkeypatch):
    take = _lib_take()
    p = tmp_path / "t.c3d"
    p.write_bytes(b"old")
    calls = []
    real = fio_c3d._write_c3d

    def interrupted(fh, prologue, data):
        fh.write(prologue)
        signal.raise_signal(signal.SIGTERM)
        real(fh, prologue, data)

    monkeypatch.setattr(fio_c3d, "_write_c3d", interrupted)
    prev = signal.signal(signal.SIGTERM, lambda s, f: calls.append(s))
    try:
        with pytest.raises(InterruptedError, match="t.c3d.*interrupted by signal 15"):
            fm.save_c3d(take, p)
        handler = signal.getsignal(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, prev)
    assert calls == [signal.SIGTERM] and handler is not fio_files._raise_terminated
    assert p.read_bytes() == b"old" and os.listdir(tmp_path) == ["t.c3d"]


_SLOW_WRITER = """
import os, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # even if the parent ignores SIGINT
import numpy as np
import facemocap_jax as fm
from facemocap_jax import _files as fio_files
from facemocap_jax.io import _c3d

def slow(fh, prologue, data):
    fh.write(prologue)
    fh.flush()
    print("writing", flush=True)
    time.sleep(60)

_c3d._write_c3d = slow
try:
    fm.save_c3d(fm.MarkerTake(np.ones((5, 2, 3), np.float32), ["a", "b"], 30.0), sys.argv[1])
except KeyboardInterrupt:  # the write has cleaned up: leave without the interpreter's teardown
    os._exit(130)          # (one suite run hung past 60 s after the KeyboardInterrupt)
"""


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_during_write_leaves_old_file(tmp_path, sig):
    p = tmp_path / "t.c3d"
    p.write_bytes(b"old")
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(p)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1])
    try:
        assert proc.stdout.readline().strip() == "writing"
        assert len(os.listdir(tmp_path)) == 2  # the temp file is there
        proc.send_signal(sig)
        proc.wait(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == -sig or (sig == signal.SIGINT and proc.returncode != 0)
    assert p.read_bytes() == b"old" and os.listdir(tmp_path) == ["t.c3d"]


# ----------------------------------------------------------------------------------------------
# reliability: NUL padding, analog-only wording, duplicate labels, size bombs


def test_nul_padded_units_and_labels(corpus):
    d = corpus["dir"]
    c = parse(corpus["ez"])
    c.set("POINT", "UNITS", -1, "m\x00\x00\x00")  # as a real file pads it
    (d / "nul_units.c3d").write_bytes(write(c))
    take = fm.load_c3d(d / "nul_units.c3d")
    _same(_pos(take), corpus["ez_cm"] * 1000.0, rtol=1e-6)  # metres: x1000 the mm reading
    c.set("POINT", "LABELS", -1, [f"P{i}\x00\x00" for i in range(_M)])
    take = _load(d, "nul_labels.c3d", write(c))
    assert take.names == tuple(f"P{i}" for i in range(_M))


def test_analog_only_is_valid_wording(corpus):
    d = corpus["dir"]
    c = parse(corpus["ez"])
    set_frame_values(c, frame_values(c)[:, 4 * _M:])
    c.words[1] = 0
    c.find("POINT", "USED").value = np.array([0])
    (d / "emg.c3d").write_bytes(write(c))
    with pytest.raises(fm.C3DFormatError) as ei:
        fm.load_c3d(d / "emg.c3d")
    assert "not a valid" not in str(ei.value)
    assert "holds no 3D points, only 2 analog channels" in str(ei.value)
    c.find("ANALOG", "USED").value = np.array([0])  # no analog either
    c.words[2] = 0
    set_frame_values(c, frame_values(c)[:, :0])
    (d / "empty.c3d").write_bytes(write(c))
    with pytest.raises(fm.C3DFormatError, match="empty.c3d' holds no 3D points") as ei:
        fm.load_c3d(d / "empty.c3d")
    assert "not a valid" not in str(ei.value)


def test_duplicate_labels_warn(corpus):
    d = corpus["dir"]
    c = parse(corpus["lib"])
    labels = [f"m{i}" for i in range(_M)]
    labels[3] = labels[5] = labels[6] = "m1"
    c.set("POINT", "LABELS", -1, labels)
    (d / "dup.c3d").write_bytes(write(c))
    with pytest.warns(UserWarning, match=r"dup.c3d.*duplicate POINT:LABELS \{'m1': 4\}"):
        take = fm.load_c3d(d / "dup.c3d")
    assert take.names[:7] == ("m0", "m1", "m2", "m1_2", "m4", "m1_3", "m1_4")


def test_c3d_size_bombs_bounded(corpus):
    d = corpus["dir"]
    c = parse(corpus["lib"])
    cases = []
    c1 = parse(corpus["lib"])
    c1.set("POINT", "LONG_FRAMES", 4, [2.0e9])  # 2e9 frames in a few kB
    c1.words[4] = _HEADER_FRAMES_
    cases.append(("long.c3d", c1, r"long.c3d.*truncated: the POINT:LONG_FRAMES declares "
                                  r"2000000000 frames but the file \(\d+ bytes\) holds only"))
    c2 = parse(corpus["lib"])
    c2.words[1] = 65535
    c2.find("POINT", "USED").value = np.array([65535])
    cases.append(("points.c3d", c2, r"points.c3d.*truncated: the header declares \d+ frames"))
    del c
    for name, cc, pattern in cases:
        (d / name).write_bytes(write(cc))
        tracemalloc.start()
        try:
            with pytest.raises(fm.C3DFormatError, match=pattern):
                fm.load_c3d(d / name)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 64 * 2**20, (name, peak)
        assert (d / name).stat().st_size < 20000


_HEADER_FRAMES_ = 65535
