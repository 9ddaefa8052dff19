"""The persistent compilation cache (facemocap_jax/_cache.py, issue 22 item 1).

Fresh processes with a fresh ``FACEMOCAP_CACHE_DIR``: the first one compiles and writes every
program of a small reconstruct; a second one (and a Dask worker process) with the same directory
compiles nothing (JAX's log: "Persistent compilation cache hit for '<program>'" for each program,
no "PERSISTENT COMPILATION CACHE MISS"). An empty value writes nothing; ``XDG_CACHE_HOME`` and
``~/.cache`` are the defaults; a user's own ``JAX_COMPILATION_CACHE_DIR`` is left alone; an
unwritable directory warns once and runs without a cache.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# A small reconstruct (the embedded synthetic face and take; LSQ's closed form keeps the cold
# compile short), JAX's compile log captured; prints one JSON line.
_RECONSTRUCT = """
import json, logging, sys
msgs = []
class H(logging.Handler):
    def emit(self, record):
        msgs.append(record.getMessage())
for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler",
             "jax._src.compilation_cache"):
    lg = logging.getLogger(name)
    lg.addHandler(H(level=logging.DEBUG))
    lg.setLevel(logging.DEBUG)
import jax
jax.config.update("jax_log_compiles", True)
import numpy as np
import facemocap_jax as fm
face = fm.datasets.synthetic_face()
bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
take = fm.datasets.synthetic_take(n_frames=40, seed=3, noise=0.01).take
rec = fm.reconstruct(take, bank, solver=fm.LSQ(constraint="none"), reference_frame=0)
print(json.dumps({"dir": fm.cache_dir(), "log": msgs,
                  "coef": np.asarray(rec.animation.coefficients).tolist()}))
"""

# The same reconstruct on a Dask worker process (fm.reconstruct_many on a LocalCluster), the
# worker's compile log captured there.
_DASK = """
import json, logging
from pathlib import Path
import numpy as np
import facemocap_jax as fm
from distributed import Client, LocalCluster

def install():
    import logging, jax
    import facemocap_jax
    msgs = []
    class H(logging.Handler):
        def emit(self, record):
            msgs.append(record.getMessage())
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler"):
        lg = logging.getLogger(name)
        lg.addHandler(H(level=logging.DEBUG))
        lg.setLevel(logging.DEBUG)
    jax.config.update("jax_log_compiles", True)
    facemocap_jax._test_log = msgs
    return facemocap_jax.cache_dir()

def log():
    import facemocap_jax
    return facemocap_jax._test_log

if __name__ == "__main__":
    face = fm.datasets.synthetic_face()
    bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
    take = fm.datasets.synthetic_take(n_frames=40, seed=3, noise=0.01).take
    path = Path({tmp!r}) / "take.c3d"
    fm.save_c3d(take, path)
    with LocalCluster(processes=True, n_workers=1, threads_per_worker=1,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        dirs = list(client.run(install).values())
        recs = fm.reconstruct_many([path], bank, client=client, progress=False,
                                   solver=fm.LSQ(constraint="none"), reference_frame=0)
        logs = list(client.run(log).values())
    print(json.dumps({{"dirs": dirs, "log": logs[0], "status": recs[0]["status"],
                      "coef": np.asarray(recs[0]["animation"].coefficients).tolist()}}))
"""


def _env(**over) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("FACEMOCAP_CACHE_DIR", "XDG_CACHE_HOME", "JAX_COMPILATION_CACHE_DIR",
                        "JAX_LOG_COMPILES")}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    for k, v in over.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = str(v)
    return env


def _run(code: str, env: dict, cwd) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=str(cwd), env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return p


def _json(p: subprocess.CompletedProcess) -> dict:
    return json.loads(p.stdout.strip().splitlines()[-1])


def _compiled(log) -> list[str]:
    """Program names of JAX's 'Finished XLA compilation of jit(name) in ...' lines."""
    out = []
    for m in log:
        if m.startswith("Finished XLA compilation of "):
            out.append(m[len("Finished XLA compilation of "):].split(" in ")[0])
    return out


def _hits(log) -> list[str]:
    return [m.split("'")[1] for m in log if m.startswith("Persistent compilation cache hit for")]


def _misses(log) -> list[str]:
    return [m for m in log if m.startswith("PERSISTENT COMPILATION CACHE MISS")]


@pytest.fixture(scope="module")
def filled(tmp_path_factory):
    """(cache dir, cold run, warm run): two fresh processes with one fresh cache directory."""
    tmp = tmp_path_factory.mktemp("cache")
    cache = tmp / "jaxcache"
    env = _env(FACEMOCAP_CACHE_DIR=cache, HOME=tmp / "home", XDG_CACHE_HOME=tmp / "xdg")
    cold = _json(_run(_RECONSTRUCT, env, tmp))
    warm = _json(_run(_RECONSTRUCT, env, tmp))
    return tmp, cache, cold, warm


@pytest.mark.slow
def test_second_process_compiles_nothing_that_is_cached(filled):
    tmp, cache, cold, warm = filled
    assert cold["dir"] == warm["dir"] == str(cache)
    # cold: every program compiled, missed and written (no "Not writing ..." for a quick one)
    progs = _compiled(cold["log"])
    assert "jit(_normalize_kernel)" in progs and "jit(_lsq_impl)" in progs
    assert len(_misses(cold["log"])) == len(progs) and not _hits(cold["log"])
    assert not [m for m in cold["log"] if m.startswith("Not writing persistent cache entry")]
    entries = [p.name for p in cache.iterdir()]
    assert any(n.startswith("jit__lsq_impl-") for n in entries)
    assert any(n.startswith("jit__normalize_kernel-") for n in entries)
    # warm: the same programs, every one a cache hit, nothing missed
    assert sorted(_compiled(warm["log"])) == sorted(progs)
    assert not _misses(warm["log"])
    hits = _hits(warm["log"])
    assert len(hits) == len(progs)
    assert "jit__lsq_impl" in hits and "jit__normalize_kernel" in hits
    assert warm["coef"] == cold["coef"]  # the cached programs give the same numbers
    # nothing written outside the cache directory (HOME and XDG_CACHE_HOME point at tmp)
    assert not (tmp / "home").exists() and not (tmp / "xdg").exists()


@pytest.mark.slow
def test_dask_worker_processes_use_the_shared_cache(filled):
    pytest.importorskip("distributed")
    tmp, cache, cold, _ = filled
    env = _env(FACEMOCAP_CACHE_DIR=cache, HOME=tmp / "home", XDG_CACHE_HOME=tmp / "xdg")
    out = _json(_run(_DASK.format(tmp=str(tmp)), env, tmp))
    assert out["status"] == "ok" and out["dirs"] == [str(cache)]
    worker = out["log"]
    assert "jit(_lsq_impl)" in _compiled(worker) and "jit(_normalize_kernel)" in _compiled(worker)
    hits = _hits(worker)
    assert "jit__lsq_impl" in hits and "jit__normalize_kernel" in hits
    # the programs of the take are those the first process wrote: the worker compiled none
    # of them itself (anything it did compile is another program, e.g. of the batch wrapper)
    missed = [m.split("'")[1] for m in _misses(worker)]
    assert "jit__lsq_impl" not in missed and "jit__normalize_kernel" not in missed
    np.testing.assert_allclose(out["coef"], cold["coef"], atol=1e-5)  # through a C3D file


_SMALL = """
import json, warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import jax
    import facemocap_jax as fm
    import facemocap_jax._cache as c
    c.enable_cache()  # a second call: no second warning
    y = float(jax.jit(lambda x: x * 2.0 + 1.0)(3.0))
print(json.dumps({"dir": fm.cache_dir(), "y": y,
                  "min_time": jax.config.jax_persistent_cache_min_compile_time_secs,
                  "warnings": [str(w.message) for w in caught
                               if "facemocap_jax" in str(w.message)]}))
"""


def _files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file()] if root.exists() else []


@pytest.mark.slow
def test_empty_value_turns_the_cache_off_and_writes_nothing(tmp_path):
    env = _env(FACEMOCAP_CACHE_DIR="", HOME=tmp_path / "home", XDG_CACHE_HOME=tmp_path / "xdg")
    out = _json(_run(_SMALL, env, tmp_path))
    assert out["dir"] is None and out["y"] == 7.0 and out["warnings"] == []
    assert out["min_time"] == 1.0  # JAX's own default left as it was
    assert _files(tmp_path) == []


@pytest.mark.slow
def test_xdg_cache_home_then_home(tmp_path):
    env = _env(FACEMOCAP_CACHE_DIR=None, HOME=tmp_path / "home", XDG_CACHE_HOME=tmp_path / "xdg")
    out = _json(_run(_SMALL, env, tmp_path))
    want = tmp_path / "xdg" / "facemocap_jax"
    assert out["dir"] == str(want) and out["min_time"] == 0.0
    assert [p.name.split("-")[0] for p in _files(want)] == ["jit__lambda"]
    assert not (tmp_path / "home").exists()
    env = _env(FACEMOCAP_CACHE_DIR=None, XDG_CACHE_HOME=None, HOME=tmp_path / "home")
    out = _json(_run(_SMALL, env, tmp_path))
    assert out["dir"] == str(tmp_path / "home" / ".cache" / "facemocap_jax")
    assert len(_files(tmp_path / "home" / ".cache" / "facemocap_jax")) == 1


@pytest.mark.slow
def test_the_users_own_jax_cache_dir_is_left_alone(tmp_path):
    env = _env(JAX_COMPILATION_CACHE_DIR=tmp_path / "mine", FACEMOCAP_CACHE_DIR=tmp_path / "ours",
               HOME=tmp_path / "home")
    out = _json(_run(_SMALL, env, tmp_path))
    assert out["dir"] == str(tmp_path / "mine")
    assert out["min_time"] == 1.0  # their thresholds: JAX's defaults, untouched
    assert not (tmp_path / "ours").exists() and not (tmp_path / "home").exists()


@pytest.mark.slow
def test_unwritable_dir_warns_once_and_runs_without_a_cache(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    env = _env(FACEMOCAP_CACHE_DIR=blocker / "cache", HOME=tmp_path / "home")
    out = _json(_run(_SMALL, env, tmp_path))
    assert out["dir"] is None and out["y"] == 7.0
    assert len(out["warnings"]) == 1 and "not writable" in out["warnings"][0]
    assert str(blocker / "cache") in out["warnings"][0]
    assert sorted(p.name for p in _files(tmp_path)) == ["a_file"]


# ----------------------------------------------------------------------------------------------
# traced programs kept across processes (facemocap_jax/_export.py)

# normalize_markers and fit_rigid in a fresh process, counting how often the kernels' Python
# bodies run (each runs once per trace); prints one JSON line.
_KERNELS = """
import json, sys
import numpy as np
import facemocap_jax as fm
from facemocap_jax import markers as mk
counts = {"normalize": 0, "fit_rigid": 0}
block, fit = mk._normalize_block, mk._fit_batch
def counted_block(*a, **k):
    counts["normalize"] += 1
    return block(*a, **k)
def counted_fit(*a, **k):
    counts["fit_rigid"] += 1
    return fit(*a, **k)
mk._normalize_block, mk._fit_batch = counted_block, counted_fit
syn = fm.datasets.synthetic_take(n_frames=120, seed=1, noise=0.01)
out = fm.normalize_markers(syn.take, translation="rigid")
pos = np.asarray(syn.take.positions)
r = fm.fit_rigid(pos[:40, :6], np.repeat(pos[:1, :6], 40, axis=0))
print(json.dumps({"dir": fm.cache_dir(), "counts": counts,
                  "y": np.asarray(out.stabilized).tolist(), "R": np.asarray(r.rotation).tolist()},
                 allow_nan=True))
"""


def _exported_files(cache: Path) -> dict[str, bytes]:
    """The entries (``*.jaxexport``; each has a ``.sha256`` digest file beside it)."""
    d = cache / "exported"
    if not d.is_dir():
        return {}
    out = {p.name: p.read_bytes() for p in sorted(d.glob("*.jaxexport"))}
    assert sorted(p.name for p in d.iterdir()) == sorted([*out, *(n + ".sha256" for n in out)])
    return out


@pytest.mark.slow
def test_second_process_traces_nothing_for_the_exported_kernels(tmp_path):
    pytest.importorskip("flatbuffers")  # jax.export's serialization
    cache = tmp_path / "jaxcache"
    env = _env(FACEMOCAP_CACHE_DIR=cache, HOME=tmp_path / "home")
    cold = _json(_run(_KERNELS, env, tmp_path))
    assert cold["counts"] == {"normalize": 1, "fit_rigid": 1}  # traced, then kept
    files = _exported_files(cache)
    assert sorted(n.split("-")[0] for n in files) == ["fit_rigid_kernel", "normalize_kernel"]
    warm = _json(_run(_KERNELS, env, tmp_path))
    assert warm["counts"] == {"normalize": 0, "fit_rigid": 0}  # nothing traced
    assert warm["y"] == cold["y"] and warm["R"] == cold["R"]  # bit for bit
    assert _exported_files(cache) == files  # read, not rewritten
    # the user's own JAX cache directory (here the same folder): used, nothing traced
    mine = _env(JAX_COMPILATION_CACHE_DIR=cache, FACEMOCAP_CACHE_DIR=tmp_path / "ours",
                HOME=tmp_path / "home")
    theirs = _json(_run(_KERNELS, mine, tmp_path))
    assert theirs["dir"] == str(cache) and theirs["counts"] == warm["counts"]
    assert not (tmp_path / "ours").exists()
    # corrupt and foreign entries are ignored: traced again, same numbers, written anew
    names = sorted(files)
    (cache / "exported" / names[0]).write_bytes(b"not a program")
    (cache / "exported" / names[1]).write_bytes(files[names[0]])  # another kernel's program
    again = _json(_run(_KERNELS, env, tmp_path))
    assert again["counts"] == {"normalize": 1, "fit_rigid": 1}
    assert again["y"] == cold["y"] and again["R"] == cold["R"]
    assert _exported_files(cache) == files
    assert not [p for p in (cache / "exported").iterdir() if p.name.startswith(".")]  # no temps
    assert not (tmp_path / "home").exists()


@pytest.mark.slow
def test_no_cache_dir_no_exported_programs(tmp_path):
    env = _env(FACEMOCAP_CACHE_DIR="", HOME=tmp_path / "home", XDG_CACHE_HOME=tmp_path / "xdg")
    out = _json(_run(_KERNELS, env, tmp_path))
    assert out["dir"] is None and out["counts"] == {"normalize": 1, "fit_rigid": 1}
    assert _files(tmp_path) == []


def test_exported_key_changes_with_versions_and_sources(monkeypatch):
    import jax

    import facemocap_jax
    from facemocap_jax import _export

    mod = "facemocap_jax.markers"
    sig = _export._signature((np.zeros((4, 3), np.float32), np.int32(0)))
    sig = (*sig, _export._static({"mode": "a"}))
    base = _export._key("_k", sig, mod)
    assert _export._key("_k", sig, mod) == base  # stable
    assert _export._key("_other", sig, mod) != base
    assert _export._key("_k", (*sig[:2], _export._static({"mode": "b"})), mod) != base
    wider = _export._signature((np.zeros((5, 3), np.float32), np.int32(0)))
    assert _export._key("_k", (*wider, sig[2]), mod) != base
    monkeypatch.setattr(facemocap_jax, "__version__", "0.0.0-other")
    assert _export._key("_k", sig, mod) != base
    monkeypatch.undo()
    monkeypatch.setattr(jax, "__version__", "0.0.0-other")
    assert _export._key("_k", sig, mod) != base
    monkeypatch.undo()
    assert "facemocap_jax.types" in _export._package_modules(mod)  # Status: traced too
    _export._source_hash(mod)
    monkeypatch.setitem(_export._state["source"], mod, "an edited source file")
    assert _export._key("_k", sig, mod) != base
    monkeypatch.undo()
    assert _export._key("_k", sig, mod) == base
    # traced arguments and unstable static values are never exported
    assert _export._static({"f": print}) is None
    seen = []
    jax.jit(lambda x: seen.append(_export._signature((x,))) or x)(np.zeros(2, np.float32))
    assert seen == [None]


# ----------------------------------------------------------------------------------------------
# damaged, replaced and read-only caches (issue 30)

def _toy(x, y):
    return x * 2.0 + y


def _evil(x, y):
    return x * 2.0 + y + 1.0  # the same signature, other numbers


@pytest.fixture
def toy(tmp_path, monkeypatch):
    """(kernel, args, entries folder): an exported toy kernel whose entries go to a temporary
    folder (the process's own cache directory is never touched)."""
    pytest.importorskip("flatbuffers")
    import jax

    from facemocap_jax import _export

    folder = tmp_path / "exported"
    monkeypatch.setattr(_export, "_folder", lambda: folder)
    kernel = _export.exported(jax.jit(_toy))
    monkeypatch.setattr(_export, "_registry", [kernel])
    args = (np.arange(6, dtype=np.float32).reshape(2, 3), np.float32(0.5))
    return kernel, args, folder


def _entry(folder: Path) -> Path:
    (path,) = folder.glob("*.jaxexport")
    return path


def _assert_sound(kernel, args, path: Path, want) -> None:
    """The entry was rewritten with its digest: a fresh load runs it without a warning."""
    import hashlib
    import warnings

    from facemocap_jax import _export

    data = path.read_bytes()
    assert (path.parent / (path.name + ".sha256")).read_text() == hashlib.sha256(
        data).hexdigest()
    _export.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(np.asarray(kernel(*args)), want)


def _warned(record) -> list[str]:
    return [str(w.message) for w in record if "facemocap_jax" in str(w.message)]


def test_exported_entry_replaced_with_another_program_is_not_run(toy):
    import jax

    from facemocap_jax import _export

    kernel, args, folder = toy
    want = np.asarray(_toy(*args))
    np.testing.assert_array_equal(np.asarray(kernel(*args)), want)
    path = _entry(folder)
    sig = _export._signature(args)
    evil = jax.export.export(_export._flat(jax.jit(_evil), sig[0], {}, "_toy"))(*args)
    path.write_bytes(bytes(evil.serialize()))  # same name, devices, platform and shapes
    _export.clear()
    with pytest.warns(RuntimeWarning) as record:
        got = np.asarray(kernel(*args))
    np.testing.assert_array_equal(got, want)  # not want + 1
    (msg,) = _warned(record)
    assert str(path) in msg and "does not match its digest" in msg and "rewritten" in msg
    _assert_sound(kernel, args, path, want)


def test_exported_entry_with_a_flipped_bit_never_reaches_the_parser(toy, monkeypatch):
    import jax

    from facemocap_jax import _export

    kernel, args, folder = toy
    want = np.asarray(kernel(*args))
    path = _entry(folder)
    good = path.read_bytes()
    bad = bytearray(good)
    bad[len(bad) // 2] ^= 0x10
    path.write_bytes(bytes(bad))
    seen = []
    deserialize = jax.export.deserialize
    monkeypatch.setattr(jax.export, "deserialize",
                        lambda b: seen.append(bytes(b)) or deserialize(b))
    _export.clear()
    with pytest.warns(RuntimeWarning, match="does not match its digest"):
        np.testing.assert_array_equal(np.asarray(kernel(*args)), want)
    assert bytes(bad) not in seen
    _assert_sound(kernel, args, path, want)  # rewritten: the next process loads it
    assert seen[-1] == path.read_bytes()


def test_exported_program_failing_on_first_use_falls_back_and_is_rewritten(toy, monkeypatch):
    from facemocap_jax import _export

    kernel, args, folder = toy
    want = np.asarray(kernel(*args))
    path = _entry(folder)
    inode = path.stat().st_ino
    named = _export._named_call
    calls = []

    def broken_once(exp, name):
        calls.append(name)
        if len(calls) > 1:
            return named(exp, name)

        def fail(*a):
            raise RuntimeError("Failed to deserialize StableHLO module")
        return fail

    monkeypatch.setattr(_export, "_named_call", broken_once)
    _export.clear()
    with pytest.warns(RuntimeWarning, match="failed on its first call"):
        np.testing.assert_array_equal(np.asarray(kernel(*args)), want)
    assert path.stat().st_ino != inode  # written anew
    np.testing.assert_array_equal(np.asarray(kernel(*args)), want)  # the new program


def test_exported_entries_in_a_read_only_cache_are_read_not_written(toy, monkeypatch):
    import facemocap_jax._cache as c
    from facemocap_jax import _export

    kernel, args, folder = toy
    want = np.asarray(kernel(*args))
    path = _entry(folder)
    monkeypatch.setattr(c, "read_only", lambda: True)
    path.write_bytes(b"damaged")
    _export.clear()
    with pytest.warns(RuntimeWarning, match="read-only cache: left as it is"):
        np.testing.assert_array_equal(np.asarray(kernel(*args)), want)
    assert path.read_bytes() == b"damaged"
    other = (np.zeros((4, 3), np.float32), np.float32(1.0))  # a new signature: not written
    np.testing.assert_array_equal(np.asarray(kernel(*other)), np.full((4, 3), 1.0, np.float32))
    assert sorted(p.name for p in folder.iterdir()) == [path.name, path.name + ".sha256"]


_LAMBDA = """
import json, logging, warnings
msgs = []
class H(logging.Handler):
    def emit(self, record):
        msgs.append(record.getMessage())
lg = logging.getLogger("jax._src.compiler")
lg.addHandler(H(level=logging.DEBUG))
lg.setLevel(logging.DEBUG)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import jax
    import facemocap_jax as fm
    y = float(jax.jit(lambda x: x * 2.0 + 1.0)(3.0))
    if {other}:
        y += float(jax.jit(lambda x: x * 3.0)(1.0))
read_only = getattr(fm._cache, "read_only", lambda: None)()  # (None: a version without it)
print(json.dumps({{"dir": fm.cache_dir(), "y": y, "read_only": read_only,
                  "hits": [m for m in msgs if m.startswith("Persistent compilation cache hit")],
                  "warnings": [str(w.message) for w in caught]}}))
"""


@pytest.mark.slow
def test_half_written_jax_cache_entry_is_replaced_once(tmp_path):
    import zlib

    cache = tmp_path / "jaxcache"
    env = _env(FACEMOCAP_CACHE_DIR=cache, HOME=tmp_path / "home")
    first = _json(_run(_LAMBDA.format(other=False), env, tmp_path))
    assert first["warnings"] == [] and first["y"] == 7.0
    (entry,) = cache.glob("*-cache")
    good = entry.read_bytes()
    for damaged in (good[:len(good) // 2],  # a kill or a full disk mid-write
                    zlib.compress(b"\0\0\0\1" + b"junk" * 64)):  # decompresses, JAX refuses it
        entry.write_bytes(damaged)
        again = _json(_run(_LAMBDA.format(other=False), env, tmp_path))
        assert again["y"] == 7.0 and len(again["warnings"]) == 1 and not again["hits"]
        assert entry.read_bytes() == good  # replaced by the recompiled program
        healed = _json(_run(_LAMBDA.format(other=False), env, tmp_path))
        assert healed["warnings"] == [] and len(healed["hits"]) == 1  # not poisoned for good
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]  # no temp files left


@pytest.mark.slow
def test_read_only_prefilled_cache_is_read_and_never_written(tmp_path):
    cache = tmp_path / "jaxcache"
    env = _env(FACEMOCAP_CACHE_DIR=cache, HOME=tmp_path / "home")
    _json(_run(_LAMBDA.format(other=False), env, tmp_path))
    before = {p.name: p.read_bytes() for p in cache.iterdir()}
    # tests run as root, who may write anyway: FACEMOCAP_CACHE_READONLY=1 is the library's
    # own switch (what a render farm's workers set; a directory they cannot write is detected)
    os.chmod(cache, 0o555)
    try:
        out = _json(_run(_LAMBDA.format(other=True), _env(FACEMOCAP_CACHE_READONLY=1, **{
            "FACEMOCAP_CACHE_DIR": cache, "HOME": tmp_path / "home"}), tmp_path))
    finally:
        os.chmod(cache, 0o755)
    assert out["dir"] == str(cache) and out["read_only"] is True and out["y"] == 10.0
    assert len(out["hits"]) == 1 and out["warnings"] == []  # read, no warning storm
    assert {p.name: p.read_bytes() for p in cache.iterdir()} == before  # nothing written


def test_unwritable_but_readable_dir_is_used_read_only(tmp_path, monkeypatch):
    from facemocap_jax import _cache as c

    shared = tmp_path / "shared"
    shared.mkdir()
    monkeypatch.delenv(c.ENV_READONLY, raising=False)
    # root writes anywhere: the probe's failure on a read-only mount, simulated
    monkeypatch.setattr(c, "_writable", lambda path: "OSError: [Errno 30] Read-only file system")
    with pytest.warns(RuntimeWarning, match="using it read-only") as record:
        assert c._choose(shared) is True
    assert len(record) == 1 and str(shared) in str(record[0].message)
    with pytest.warns(RuntimeWarning, match="without a persistent compilation cache"):
        assert c._choose(tmp_path / "missing") is None
    monkeypatch.setenv(c.ENV_READONLY, "1")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # asked for: silent
        assert c._choose(shared) is True


def test_checked_cache_full_disk_warns_once_and_leaves_no_entry(tmp_path, monkeypatch):
    """A full disk: each put fails, one warning in all (not one per program), no partial entry
    left, and the cache still reads what it holds."""
    import zlib

    from facemocap_jax import _cache as c
    from facemocap_jax import _files

    cache = c._checked_cache_class()(str(tmp_path), max_size=-1)
    good = zlib.compress(b"\0\0\0\1" + b"executable" * 10)
    cache.put("k0", good)
    assert cache.get("k0") == good

    def full(path, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_files, "_atomic_write_bytes", full)
    with pytest.warns(RuntimeWarning, match="cannot write to the compilation cache") as record:
        for i in range(1, 6):
            cache.put(f"k{i}", good)
    assert len([w for w in record if "facemocap_jax" in str(w.message)]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k0-cache"]
    (tmp_path / "k9-cache").write_bytes(good[:7])  # a kill mid-write by another writer
    with pytest.warns(RuntimeWarning, match="is damaged"):
        assert cache.get("k9") is None
    assert not (tmp_path / "k9-cache").exists() and cache.get("k0") == good
