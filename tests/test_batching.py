"""Frame-count buckets and fixed-size chunks (facemocap_jax._batching): padding and chunking never
change a result, nearby and long take lengths compile nothing new, frames shard over devices."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _compile import compile_log, compiled
from hypothesis import given, settings

import facemocap_jax as fm
from facemocap_jax import _batching, datasets, markers, mpeg4

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def short(face):
    """A 1,000-frame take with noise and a few missing markers (tiled into long takes)."""
    return datasets.synthetic_take(n_frames=1000, seed=5, face=face, noise=0.02,
                                   weights="convex").take


def tiled(take, n: int) -> fm.MarkerTake:
    pos = np.asarray(take.positions)
    return fm.MarkerTake(np.tile(pos, (-(-n // pos.shape[0]), 1, 1))[:n], take.names, take.rate)


def targets_for(bank, n: int, seed: int = 0, noise: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = rng.dirichlet(np.ones(bank.n_examples), size=n).astype(np.float32)
    t = np.asarray(fm.blend_features(bank, w))
    return (t + rng.normal(0, noise, t.shape)).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# the buckets and the chunk loop


def test_buckets_four_per_octave():
    sizes = sorted({_batching.bucket(n) for n in range(1, _batching.CHUNK + 1)})
    assert sizes[0] == _batching.MIN_BUCKET and sizes[-1] == _batching.CHUNK
    octave = [s for s in sizes if 1024 < s <= 2048]
    assert octave == [1280, 1536, 1792, 2048]
    for n in range(_batching.MIN_BUCKET, _batching.CHUNK + 1):
        b = _batching.bucket(n)
        assert n <= b <= 1.25 * n
    assert _batching.bucket(50_000) == _batching.CHUNK


def _kernel(offset, scale, x, y):
    i = offset + jnp.arange(x.shape[0], dtype=jnp.int32)
    return {"a": x * scale + y.sum(-1, keepdims=True), "i": i}


@pytest.mark.slow
@settings(max_examples=15)
@given(n=st.integers(1, 700), chunk=st.sampled_from([16, 64, 256]), fixed=st.booleans())
def test_map_frames_equals_one_call(n, chunk, fixed):
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 3)).astype(np.float32)
    y = rng.normal(size=(n, 2)).astype(np.float32)
    out = _batching.map_frames(_kernel, (jnp.float32(2.0),), (x, y), fill=(np.nan, 0.0),
                               chunk=chunk, fixed=fixed)
    ref = _kernel(0, jnp.float32(2.0), x, y)
    np.testing.assert_allclose(out["a"], ref["a"], rtol=1e-6)
    # the offset is the take's frame index, whatever the chunk
    np.testing.assert_array_equal(out["i"], np.arange(n))


# ----------------------------------------------------------------------------------------------
# padding and chunking never change a result


@pytest.mark.slow
@pytest.mark.parametrize("n", [37, 1000, 4096, 4500, 9000])
def test_normalize_padded_and_chunked_equal_whole(short, n):
    take = tiled(short, n)
    out = fm.normalize_markers(take, reference_frame=3, max_gap=0)
    pos = jnp.asarray(take.positions)
    _, rigid_idx, nose_idx = markers._resolve_names(take, mpeg4.HEAD_MARKERS, mpeg4.NOSE_TIP,
                                                    "nose")
    # the kernel on the whole, unpadded take in one call
    # (no implausible-sample gate: centre 0, limit inf)
    y, R, t, ok, res, status = markers._normalize_kernel(
        0, pos[3], jnp.asarray(rigid_idx), jnp.asarray(nose_idx, jnp.int32),
        jnp.float32(1e-6), jnp.asarray(True), jnp.zeros(3, jnp.float32), jnp.float32(jnp.inf),
        pos)[:6]
    np.testing.assert_allclose(out.stabilized, y, atol=2e-5)
    np.testing.assert_allclose(out.motion, y - y[3][None], atol=2e-5)
    np.testing.assert_allclose(out.rotation, R, atol=1e-6)
    np.testing.assert_array_equal(out.status, status)
    np.testing.assert_array_equal(out.valid, ok)


@pytest.mark.slow
@pytest.mark.parametrize("n", [300, 5000])
def test_lsq_padded_and_chunked_equal_whole(bank, n):
    t = targets_for(bank, n, seed=n)
    t[::7, 3] = np.nan  # missing markers: the masked solver
    for x in (t, np.where(np.isnan(t), 0.0, t).astype(np.float32)):
        for constraint in ("convex", "box"):
            got = fm.lsq_blend(bank, x, constraint=constraint)
            for a in range(0, n, 1000):  # against pieces solved on their own
                b = min(a + 1000, n)
                part = fm.lsq_blend(bank, x[a:b], constraint=constraint)
                # the same exact KKT point to float32 rounding of this bank's normal equations
                np.testing.assert_allclose(got.fitness[a:b], part.fitness, rtol=1e-5)
                np.testing.assert_allclose(got.weights[a:b], part.weights, atol=1e-4)
                np.testing.assert_array_equal(got.status[a:b], part.status)


@pytest.mark.slow
def test_ga_identical_bit_for_bit_across_chunks(bank):
    n = 2100  # three GA chunks (1024 frames), the last one padded
    t = targets_for(bank, n, seed=3)
    key = jax.random.key(7)
    for kw in ({}, {"constraint": "box", "mutation_scale": 0.05,
                    "offspring_per_generation": 3, "generations": 40}):
        whole = fm.ga_blend(bank, t, key=key, **kw)
        for stop in (1, 100, 1024, 1100, 2049):  # prefixes padded to other sizes
            part = fm.ga_blend(bank, t[:stop], key=key, **kw)
            # the search (draws, selections, weights) is identical bit for bit; the fitness
            # GEMM may round differently by one ulp at another batch shape on the CPU
            for name in ("weights", "valid", "status"):
                np.testing.assert_array_equal(np.asarray(getattr(whole, name))[:stop],
                                              np.asarray(getattr(part, name)))
            for name in ("fitness", "history"):
                np.testing.assert_allclose(np.asarray(getattr(whole, name))[:stop],
                                           np.asarray(getattr(part, name)), rtol=1e-6)


def test_reconstruct_ga_bit_for_bit_on_prefixes(bank, short):
    take = tiled(short, 1500)
    key = jax.random.key(1)
    whole = fm.reconstruct(take, bank, solver=fm.GA(key=key))
    part = fm.reconstruct(take.frames(0, 700), bank, solver=fm.GA(key=key))
    np.testing.assert_array_equal(np.asarray(whole.weights)[:700], np.asarray(part.weights))
    np.testing.assert_array_equal(np.asarray(whole.fitness)[:700], np.asarray(part.fitness))


@pytest.mark.slow
def test_apply_clone_and_blend_chunked_equal(bank, face):
    rng = np.random.default_rng(4)
    w = rng.dirichlet(np.ones(bank.n_examples), size=600).astype(np.float32)
    dense = fm.blend(bank, w)
    np.testing.assert_allclose(dense[:300], fm.blend(bank, w[:300]), atol=1e-5)
    np.testing.assert_allclose(dense[77], fm.blend(bank, w[77]), atol=1e-5)
    src = fm.Mesh(bank.neutral, bank.faces)
    tgt = datasets.synthetic_face(identity=1).neutral
    cmap = fm.clone_map(src, tgt)
    out = fm.apply_clone(cmap, dense).frames
    np.testing.assert_allclose(out[450:], fm.apply_clone(cmap, dense[450:]).frames, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# compile once


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["hybrid", "lsq", "ga"])
def test_reconstruct_nearby_lengths_compile_nothing(bank, short, solver, tmp_path):
    solver = {"hybrid": fm.Hybrid(), "lsq": fm.LSQ(),
              "ga": fm.GA(key=jax.random.key(0))}[solver]
    first = tiled(short, 120)
    rec = fm.reconstruct(first, bank, solver=solver)
    fm.save_animation(rec.animation, tmp_path / "a.npz")
    fm.save_animation(rec.animation, tmp_path / "a.glb")
    # within 10% of the first take, and (the chunks are fixed) far from it
    for n in (108, 121, 132, 1000, 1100):
        take = tiled(short, n)
        with compile_log() as log:
            rec = fm.reconstruct(take, bank, solver=solver)
            fm.save_animation(rec.animation, tmp_path / f"{n}.npz")
            fm.save_animation(rec.animation, tmp_path / f"{n}.glb")
        assert not compiled(log), (n, compiled(log))


@pytest.mark.slow
def test_long_takes_compile_nothing(bank, short):
    key = jax.random.key(0)
    fm.reconstruct(tiled(short, 20_000), bank, solver=fm.LSQ())
    fm.reconstruct(tiled(short, 20_000), bank, solver=fm.GA(key=key))
    for n in (25_000, 33_333):
        take = tiled(short, n)
        with compile_log() as log:
            lsq = fm.reconstruct(take, bank, solver=fm.LSQ())
            ga = fm.reconstruct(take, bank, solver=fm.GA(key=key))
        assert not compiled(log), compiled(log)
        assert lsq.weights.shape == ga.weights.shape == (n, bank.n_examples)
    # the public solvers on long targets, too
    t = targets_for(bank, 20_000)
    fm.lsq_blend(bank, t)
    fm.ga_blend(bank, t, key=key)
    t = targets_for(bank, 25_000, seed=1)
    with compile_log() as log:
        fm.lsq_blend(bank, t)
        fm.ga_blend(bank, t, key=key)
        fm.normalize_markers(tiled(short, 30_000))
    assert not compiled(log), compiled(log)


def test_reconstruct_progress_bar(bank, short, capsys):
    rec = fm.reconstruct(tiled(short, 5000), bank, solver=fm.LSQ(), progress=True)
    assert rec.weights.shape[0] == 5000
    err = capsys.readouterr().err
    assert "solve" in err and "frame" in err


# ----------------------------------------------------------------------------------------------
# devices


@pytest.mark.slow
def test_devices_argument_checks(bank, short):
    take = short.frames(0, 50)
    with pytest.raises(ValueError, match="devices must be between 1 and"):
        fm.reconstruct(take, bank, solver=fm.LSQ(), devices=len(jax.local_devices()) + 1)
    with pytest.raises(ValueError, match="devices must be an int or a"):
        fm.reconstruct(take, bank, solver=fm.LSQ(), devices="cpu")
    with pytest.raises(ValueError, match="mesh must have one axis"):
        mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]).reshape(1, 1), ("a", "b"))
        fm.reconstruct(take, bank, solver=fm.LSQ(), devices=mesh)  # a Mesh goes to devices=
    with pytest.raises(ValueError, match="not both"):
        fm.lsq_blend(bank, targets_for(bank, 4), devices=1, mesh=_batching.frame_mesh(1))
    rec = fm.reconstruct(take, bank, solver=fm.LSQ(), devices=1)
    np.testing.assert_allclose(rec.weights, fm.reconstruct(take, bank, solver=fm.LSQ()).weights,
                               atol=1e-6)


_SHARDED = textwrap.dedent("""
    import json, sys, time
    import jax, numpy as np
    import facemocap_jax as fm
    from facemocap_jax import datasets, mpeg4
    assert jax.device_count() == 4, jax.devices()
    face = datasets.synthetic_face()
    bank = fm.databank_from_synthetic(face, feature_names=mpeg4.DEFAULT_MARKERS)
    st = datasets.synthetic_take(n_frames=1000, seed=5, face=face, noise=0.02, missing=0.01,
                                 weights="convex")
    pos = np.asarray(st.take.positions)
    take = fm.MarkerTake(np.tile(pos, (int(sys.argv[1]), 1, 1)), st.take.names, st.take.rate)
    key = jax.random.key(0)
    out, times = {}, {}
    counts = [int(c) for c in sys.argv[2].split(",")]
    for solver in ("lsq", "ga"):
        sv = fm.LSQ() if solver == "lsq" else fm.GA(key=key)
        runs = {}
        for d in [None] + counts:
            kw = {"devices": d} if d else {}
            fm.reconstruct(take.frames(0, 1000), bank, solver=sv, **kw)  # compile
            t0 = time.perf_counter()
            rec = fm.reconstruct(take, bank, solver=sv, **kw)
            times[f"{solver}-{d or 0}"] = time.perf_counter() - t0
            runs[d] = rec
        ref = runs[None]
        for d in counts:
            r = runs[d]
            out[f"{solver}-{d}"] = {
                "weights": float(np.max(np.abs(np.asarray(r.weights) - np.asarray(ref.weights)))),
                "exact": bool(np.array_equal(np.asarray(r.weights), np.asarray(ref.weights))),
                "valid": bool(np.array_equal(np.asarray(r.valid), np.asarray(ref.valid))),
                "dense": float(np.max(np.abs(r.animation.frames(0, 600, devices=d)
                                             - ref.animation.frames(0, 600)))),
            }
    print(json.dumps({"diff": out, "seconds": times}))
""")


@pytest.mark.slow
def test_sharded_over_four_host_devices_equals_one(tmp_path):
    script = tmp_path / "sharded.py"
    script.write_text(_SHARDED)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, str(script), "6", "4"], capture_output=True, text=True,
                          env=env, cwd=REPO, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    for name, d in res["diff"].items():
        assert d["valid"], name
        assert d["weights"] <= 1e-5, (name, d)
        assert d["dense"] <= 1e-4, (name, d)
        if name.startswith("ga"):  # every device runs the one-device GA program on its chunks
            assert d["exact"], (name, d)
