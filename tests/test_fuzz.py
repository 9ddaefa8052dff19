"""Mutation fuzz of every reader, in worker processes under a memory cap and a timeout.

Seeds: small valid files written by the library (C3D, TRC, CSV and npz takes; OBJ, OFF, PLY,
STL, GLB and glTF meshes; GLB, glTF, npz and CSV animations; a calibration; USD text, dense and
crate; Live Link CSV). Mutants: ``FACEMOCAP_FUZZ_N`` (default 24) per seed from
``numpy.random.default_rng(FACEMOCAP_FUZZ_SEED)`` (default 0; ``FACEMOCAP_FUZZ_ONLY``, a regex
of seed labels, keeps some seeds only): byte flips, insertions, deletions, truncations, chunk
copies, integer and float fields set to extremes; for text, numbers replaced by ``1e300``, ``nan``,
``-0``, huge integers or non-ASCII digits, lines repeated, deleted or swapped, invalid UTF-8;
for JSON (glTF, GLB's JSON chunk, a calibration's ``meta.json``) nodes replaced, removed or
repeated and nesting bombs; for npz, member headers (shapes, dtypes, order), data, members
removed or repeated. Each mutant either loads (and the result is usable) or raises the
library's ``ValueError`` naming the file; anything else (another exception type, a foreign
``ValueError`` such as ``UnicodeDecodeError``, a crash, a hang past ``FACEMOCAP_FUZZ_TIMEOUT``
(20 s), a ``MemoryError`` under ``RLIMIT_DATA`` = ``FACEMOCAP_FUZZ_MEM_MB`` (2048 MB), one
file raising the worker's resident size by more than ``FACEMOCAP_FUZZ_GROWTH_MB`` (512 MB)) fails
the test, listing every failing mutant with its format, mutation and outcome, and the folder where
the mutants are kept, with the command that reads one again (``python tests/_fuzz.py --read
READER PATH``, under the same memory cap, with the full traceback).
"""

from __future__ import annotations

import collections
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from _fuzz import _json_nodes, make_cases, run_cases, write_seeds

OK = {"loaded", "error"}


@pytest.mark.slow
def test_readers_survive_mutation_fuzz(tmp_path):
    n = int(os.environ.get("FACEMOCAP_FUZZ_N", "24"))
    timeout = float(os.environ.get("FACEMOCAP_FUZZ_TIMEOUT", "20"))
    only = os.environ.get("FACEMOCAP_FUZZ_ONLY", "")  # a regex of seed labels, e.g. "USD"
    seeds_dir, cases_dir = tmp_path / "seeds", tmp_path / "cases"
    seeds_dir.mkdir()
    cases_dir.mkdir()
    seeds = [s for s in write_seeds(seeds_dir) if re.search(only, s.label)]
    assert len(seeds) >= (1 if only else 26)
    rng = np.random.default_rng(int(os.environ.get("FACEMOCAP_FUZZ_SEED", "0")))
    jobs = make_cases(seeds_dir, seeds, cases_dir, n, rng)
    results, stats = run_cases(jobs, tmp_path, lanes=2, timeout=timeout)
    assert len(results) == len(jobs) == n * len(seeds)
    bad = sorted((r for r in results if r["outcome"] not in OK), key=lambda r: r["id"])
    if bad:  # keep the failing mutants where they can be read again
        keep = Path(tempfile.mkdtemp(prefix="facemocap_fuzz_"))
        for r in bad:
            shutil.copytree(Path(r["mutant"]).parent, keep / Path(r["mutant"]).parent.name)
        lines = [f"{r['label']}: {r['mutation']}\n    -> {r['outcome']} {r['type']}: "
                 f"{r['message']}\n    python tests/_fuzz.py --read {r['reader']} "
                 f"{keep / Path(r['path']).parent.name / Path(r['path']).name}" for r in bad]
        raise AssertionError(f"{len(bad)} of {len(results)} mutants failed (mutants kept in "
                             f"{keep}; each line ends with the command that reads it again):\n"
                             + "\n".join(lines))
    # the mutants are not all refused at the first byte: many still load, of most seeds
    loaded = collections.Counter(r["label"] for r in results if r["outcome"] == "loaded")
    assert sum(loaded.values()) > 0.15 * len(results) and len(loaded) >= 0.7 * len(seeds), loaded


def test_ply_element_counts_are_ascii_and_bounded(tmp_path):
    """Found by the fuzz: a PLY element count of 100,000 digits gave int()'s ValueError
    ("Exceeds the limit (4300 digits)"), naming no file; non-ASCII digits were read as a count."""
    import pytest

    import facemocap_jax as fm

    for name, count in (("long.ply", "1" * 100_000), ("arabic.ply", "\u0663"),
                        ("super.ply", "\u00b3")):
        (tmp_path / name).write_bytes(
            f"ply\nformat ascii 1.0\nelement vertex {count}\nproperty float x\nproperty float "
            "y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n"
            "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n".encode())
        with pytest.raises(fm.MeshFormatError, match=f"{name}' header line 3: cannot read"):
            fm.load_mesh(tmp_path / name)
    ok = (tmp_path / "arabic.ply").read_text().replace("\u0663", "3")
    (tmp_path / "ok.ply").write_text(ok)
    assert fm.load_mesh(tmp_path / "ok.ply").n_vertices == 3


@pytest.mark.slow
def test_fuzz_harness_sees_every_kind_of_failure(tmp_path):
    """The harness itself: a hang, an abort, a memory bomb (past the cap, or 128 MB for one
    file against a 64 MB growth limit), another exception type, a foreign or unnamed
    ValueError and an inf result are each reported as such (and the workers that died are
    replaced); a named ValueError and a clean result pass."""
    kinds = {"hang": "hang", "abort": "crash", "memory": "exception", "grow": "memory",
             "keyerror": "exception",
             "foreign": "foreign-error", "unnamed": "unnamed-error", "inf": "bad-result",
             "named": "error", "fine": "loaded", "prints": "loaded"}
    jobs = []
    for i, what in enumerate(kinds):
        p = tmp_path / f"case{i}.txt"
        p.write_text(what)
        jobs.append({"id": i, "reader": "selftest", "path": str(p), "label": what,
                     "mutation": "-", "mutant": str(p)})
    results, stats = run_cases(jobs, tmp_path, lanes=2, timeout=3.0, preload=False, growth=64)
    got = {r["label"]: r["outcome"] for r in results}
    assert got == kinds
    by = {r["label"]: r for r in results}
    assert by["memory"]["type"] == "MemoryError" and by["keyerror"]["type"] == "KeyError"
    assert "SIGABRT" in by["abort"]["type"] or "-6" in by["abort"]["type"]
    assert "time.sleep" in by["hang"]["message"] or "_selftest" in by["hang"]["message"]
    assert stats["workers_started"] == 4  # the two first, one after the hang, one after abort


def test_npz_strings_that_are_not_unicode_are_refused(tmp_path):
    """Found by the fuzz: an npz take whose marker_names hold a 32-bit value past U+10FFFF gave
    a SystemError from str(); every npz reader (takes, animations, calibrations) goes through
    read_npz, which now refuses such arrays, and surrogates, naming the file and the array."""
    import pytest

    import facemocap_jax as fm

    for name, code in (("past.npz", 0xFFFF0034), ("surrogate.npz", 0xD800)):
        names = np.array(["a", "b"])
        names.view(np.uint32)[1] = code
        np.savez(tmp_path / name, markers=np.zeros((2, 2, 3)), marker_names=names,
                 frame_rate=np.array(30.0))
        with pytest.raises(fm.MarkerFormatError,
                           match=f"{name}' .*'marker_names' holds 1 values that are not Unicode "
                                 f"characters \\(first: code point {code:#x}\\)"):
            fm.load_markers(tmp_path / name)
    np.savez(tmp_path / "ok.npz", markers=np.zeros((2, 2, 3)),
             marker_names=np.array(["\u00e9", "\U0001f600"]).astype(">U1"),
             frame_rate=np.array(30.0))
    assert fm.load_markers(tmp_path / "ok.npz").names == ("\u00e9", "\U0001f600")


def test_text_takes_take_ascii_numbers_only(tmp_path):
    """TRC and CSV cells and the TRC header's counts: float() and int() read other scripts'
    digits ('\u0663' is 3) and underscores ('1_0' is 10); these readers, like Live Link's, take
    ASCII numbers only and name the file, row, column and line of the first other one."""
    import pytest

    import facemocap_jax as fm

    take = fm.MarkerTake(np.arange(12, dtype=np.float32).reshape(2, 2, 3) + 1, ["a", "b"], 30.0)
    fm.save_trc(take, tmp_path / "t.trc")
    fm.save_marker_csv(take, tmp_path / "t.csv")
    trc = (tmp_path / "t.trc").read_text().splitlines(keepends=True)
    csv = (tmp_path / "t.csv").read_text().splitlines(keepends=True)
    cases = {"cell.trc": (trc, 6, "4", "\u0664", "data row 1, column 6 \\(line 7\\): '\u0664'"),
             "under.trc": (trc, 6, "4", "4_0", "data row 1, column 6 \\(line 7\\): '4_0'"),
             "count.trc": (trc, 2, "\t2\t2\t", "\t\u0662\t2\t", "bad DataRate/NumFrames"),
             "cell.csv": (csv, 1, "2", "\u0662", "data row 1, column 3 \\(line 2\\): '\u0662'")}
    for name, (lines, i, old, new, match) in cases.items():
        bad = list(lines)
        assert old in bad[i], (name, bad[i])
        bad[i] = bad[i].replace(old, new, 1)
        (tmp_path / name).write_text("".join(bad))
        with pytest.raises(fm.MarkerFormatError, match=f"{name}'.*{match}"):
            fm.load_markers(tmp_path / name)
    for name in ("t.trc", "t.csv"):  # the files as written still read back exactly
        np.testing.assert_array_equal(fm.load_markers(tmp_path / name).positions, take.positions)


def test_ascii_ply_nan_or_inf_in_a_face_row_names_the_line(tmp_path):
    """Found by the fuzz: an ASCII PLY whose first face row's list length is NaN gave
    "cannot convert float NaN to integer", naming no file; an index of 30 digits an
    OverflowError."""
    import pytest

    import facemocap_jax as fm

    head = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
            "end_header\n0 0 0\n1 0 0\n0 1 0\n")
    for name, row in (("nan.ply", "NaN 0 1 2"), ("inf.ply", "inf 0 1 2"),
                      ("vinf.ply", "3 0 1 inf"), ("huge.ply", "3 0 1 " + "9" * 30)):
        (tmp_path / name).write_text(head + row + "\n")
        with pytest.raises(fm.MeshFormatError, match=f"{name}' line 13: face 0 of 1: cannot "
                                                     "read"):
            fm.load_mesh(tmp_path / name)
    (tmp_path / "ok.ply").write_text(head + "3 0 1 2\n")
    assert fm.load_mesh(tmp_path / "ok.ply").faces.tolist() == [[0, 1, 2]]


def test_usd_files_the_fuzz_found(tmp_path):
    """Text USD files made from the fuzz's findings (a seed written by save_usd, one edit each:
    attributes of an unknown type, a blend-shape target that does not exist, a scalar
    facemocap:valid, a dense sample of another point count): each is read or refused with the
    library's error naming the file."""
    import pytest

    import facemocap_jax as fm

    pytest.importorskip("pxr")
    import trimesh

    tri = trimesh.creation.icosahedron()
    v, f = np.asarray(tri.vertices, np.float32), np.asarray(tri.faces, np.int32)
    rng = np.random.default_rng(0)
    anim = fm.Animation(v, f, (rng.normal(size=(2, len(v), 3)) * 0.1).astype(np.float32),
                        rng.uniform(size=(3, 2)).astype(np.float32), 30.0)
    fm.save_usd(anim, tmp_path / "an.usda")
    fm.save_usd(anim, tmp_path / "dn.usda", dense=True)
    text = (tmp_path / "an.usda").read_text()
    dense = (tmp_path / "dn.usda").read_text()
    first_sample = dense[dense.index("points.timeSamples"):].split("\n")[1]
    short = first_sample[:first_sample.index("[") + 1] + "(0, 0, 0), (1, 0, 0)],"
    cases = {  # name: (text, what it gave)
        "type.usda": (text.replace("point3f[] points", "point\u0663f[] points", 1),
                      "TypeError: object of type 'UnregisteredValue' has no len()"),
        "offsets.usda": (text.replace("uniform vector3f[] offsets", "uniform vector0x10f[] "
                                      "offsets", 1),
                         "TypeError: float() argument must be ..., not 'UnregisteredValue'"),
        "target.usda": (text.replace("/shape_01>", "/shape_1e300>", 1),
                        "RuntimeError: Accessed schema on invalid prim"),
        "valid.usda": (text.replace("uniform bool[] facemocap:valid = [1, 1, 1]",
                                    "uniform bool facemocap:valid = 1", 1),
                       "TypeError: object of type 'bool' has no len()"),
        "short.usda": (dense.replace(first_sample, short, 1),
                       "ValueError: cannot reshape array of size 6 into shape (12,3), no file"),
    }
    failed = []
    for name, (body, then) in cases.items():
        assert body != (dense if name == "short.usda" else text), name  # the edit applies
        (tmp_path / name).write_text(body)
        try:
            fm.load_usd(tmp_path / name)
        except ValueError as err:
            if name not in str(err) or type(err).__module__.split(".")[0] != "facemocap_jax":
                failed.append(f"{name} (was {then}): {type(err).__name__}: {err}")
        except Exception as err:  # noqa: BLE001 - the defect this test is about
            failed.append(f"{name} (was {then}): {type(err).__name__}: {err}")
    assert not failed, "\n".join(failed)


def test_calibration_and_glb_files_the_fuzz_found(tmp_path):
    """Two more findings, for the owners of those readers: a calibration whose meta.json holds
    an integer past int64 (``take.fit_residual`` = 10**26) gave a TypeError from np.isfinite,
    ``alignment.max_gap`` = 10**400 an OverflowError (every number of the meta is tried with
    10**400, NaN and -1);
    a GLB animation whose marker translation is 3.4e38 m loaded with an inf marker (x 100 to
    cm, in float32)."""
    import io
    import json
    import struct
    import zipfile

    import facemocap_jax as fm

    failed = []
    face = fm.datasets.synthetic_face(n_rings=16, n_segments=16)
    st = fm.datasets.synthetic_take(n_frames=8, face=face, seed=1)
    bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
    cal = fm.calibrate(st.take, bank, reference_frame=st.reference_frame, solver=fm.LSQ())
    fm.save_calibration(cal, tmp_path / "cal.npz")
    with zipfile.ZipFile(tmp_path / "cal.npz") as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    meta = json.loads(np.load(io.BytesIO(members["meta.json.npy"])).tobytes())
    meta.setdefault("take", {})["fit_residual"] = 10**26
    buf = io.BytesIO()
    np.save(buf, np.frombuffer(json.dumps(meta).encode(), np.uint8))
    members["meta.json.npy"] = buf.getvalue()
    with zipfile.ZipFile(tmp_path / "bigint.npz", "w") as zf:
        for n, b in members.items():
            zf.writestr(n, b)
    try:
        fm.load_calibration(tmp_path / "bigint.npz")
    except ValueError as err:
        if "bigint.npz" not in str(err):
            failed.append(f"bigint.npz: {type(err).__name__} naming no file: {err}")
    except Exception as err:  # noqa: BLE001 - the defect this test is about
        failed.append(f"bigint.npz (was TypeError from np.isfinite): {type(err).__name__}: "
                      f"{err}")
    # every number of the meta set to 10**400 (alignment.max_gap gave an OverflowError), NaN, -1
    meta = json.loads(np.load(io.BytesIO(members["meta.json.npy"])).tobytes())

    # the numbers of the meta (the first 3 items of each list), walked by the fuzz's own walker
    paths = [path for path, v in _json_nodes(meta)
             if isinstance(v, (int, float)) and not isinstance(v, bool)
             and all(not isinstance(k, int) or k < 3 for k in path)]
    assert len(paths) >= 5, paths
    for j, path in enumerate(paths):
        for label, value in (("10**400", 10**400), ("NaN", float("nan")), ("-1", -1)):
            doc = json.loads(json.dumps(meta))
            node = doc
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = value
            buf = io.BytesIO()
            np.save(buf, np.frombuffer(json.dumps(doc).encode(), np.uint8))
            name = f"meta{j}.npz"
            with zipfile.ZipFile(tmp_path / name, "w") as zf:
                for n, b in members.items():
                    zf.writestr(n, buf.getvalue() if n == "meta.json.npy" else b)
            try:
                fm.load_calibration(tmp_path / name)
            except ValueError as err:
                if name not in str(err):
                    failed.append(f"meta {list(path)} = {label}: {type(err).__name__} naming "
                                  f"no file: {err}")
            except Exception as err:  # noqa: BLE001 - the defect this test is about
                failed.append(f"meta {list(path)} = {label}: {type(err).__name__}: {err}")

    rng = np.random.default_rng(0)
    nv = face.neutral.n_vertices
    pos = np.asarray(st.take.positions)[:3, :4]
    anim = fm.Animation(face.neutral.vertices, face.neutral.faces,
                        (rng.normal(size=(2, nv, 3)) * 0.1).astype(np.float32),
                        rng.uniform(size=(3, 2)).astype(np.float32), 30.0, markers=pos,
                        marker_names=st.take.names[:4])
    fm.save_animation(anim, tmp_path / "an.glb")
    raw = bytearray((tmp_path / "an.glb").read_bytes())
    jlen = struct.unpack_from("<I", raw, 12)[0]
    doc = json.loads(raw[20:20 + jlen])
    bin_at = 20 + jlen + 8
    marker_nodes = {i for i, n in enumerate(doc["nodes"]) if n.get("name", "").startswith(
        "marker:")}
    ch = next(c for a in doc["animations"] for c in a["channels"]
              if c["target"].get("node") in marker_nodes and c["target"]["path"] == "translation")
    smp = next(a for a in doc["animations"] if ch in a["channels"])["samplers"][ch["sampler"]]
    acc = doc["accessors"][smp["output"]]
    view = doc["bufferViews"][acc["bufferView"]]
    struct.pack_into("<f", raw, bin_at + view.get("byteOffset", 0) + acc.get("byteOffset", 0),
                     3.4e38)
    (tmp_path / "huge.glb").write_bytes(bytes(raw))
    try:
        got = fm.load_animation(tmp_path / "huge.glb")
        if np.isinf(np.asarray(got.markers)).any():
            failed.append("huge.glb: loaded with an inf marker (a marker translation of 3.4e38 m "
                          "x 100 overflows float32)")
    except ValueError as err:
        if "huge.glb" not in str(err):
            failed.append(f"huge.glb: {type(err).__name__} naming no file: {err}")
    assert not failed, "\n".join(failed)


@pytest.mark.parametrize("name", [
    "deleted.usdc",
    pytest.param("byte.usdc", marks=pytest.mark.xfail(strict=True, reason=(
        "known, not bounded: USD expands a crate value's array (its count read from the damaged "
        "byte) before it checks it against the file; load_usd refuses the file, but after ~1 GB "
        "(docs/reliability.md, USD composition row)"))),
])
def test_usd_crate_memory_bombs_the_fuzz_found(tmp_path, name):
    """Found by the fuzz: the fuzz's crate seed (2,724 bytes) with 30 bytes deleted at 923
    (``FACEMOCAP_FUZZ_ONLY=usdc FACEMOCAP_FUZZ_SEED=1 FACEMOCAP_FUZZ_N=36``), or its byte 2022
    set from 233 to 6 (``FACEMOCAP_FUZZ_ONLY='GLB|glTF|calibration|USD|Live Link|CSV animation'
    FACEMOCAP_FUZZ_SEED=3 FACEMOCAP_FUZZ_N=200``), makes USD's crate reader allocate about 1 GB
    before it fails; load_usd must refuse each within the fuzz's growth limit. The reads by pxr
    alone check that each file is still such a bomb for pxr (if save_usd's crate layout
    changes, find new ones with the fuzz)."""
    import pytest

    pytest.importorskip("pxr")
    seeds = tmp_path / "seeds"
    seeds.mkdir()
    write_seeds(seeds, calibration=False)
    src = (seeds / "an.usdc").read_bytes()
    assert len(src) == 2724 and src[2022] == 233, (len(src), src[2022])  # the seed of the fuzz
    bombs = {"deleted.usdc": src[:923] + src[953:],
             "byte.usdc": src[:2022] + bytes([6]) + src[2023:]}
    bombs = {name: bombs[name]}
    jobs = []
    for name, data in bombs.items():
        (tmp_path / name).write_bytes(data)
        for reader in ("pxr_open", "load_usd"):
            jobs.append({"id": len(jobs), "reader": reader, "path": str(tmp_path / name),
                         "label": f"{reader} {name}", "mutation": name,
                         "mutant": str(tmp_path / name)})
    results, _ = run_cases(jobs, tmp_path, lanes=2)
    by = {r["label"]: r for r in results}
    for name in bombs:
        assert by[f"pxr_open {name}"]["outcome"] == "memory", by[f"pxr_open {name}"]
        r = by[f"load_usd {name}"]
        assert r["outcome"] in OK, (name, r["outcome"], r["message"])
