"""The solver path never goes through jaxlib's batched LAPACK Cholesky (issue 12 item 5).

jaxlib 0.10.2's batched ``lapack_spotrf_ffi`` splits the batch over XLA's intra-op thread pool
from inside a pool thread; two such calls can deadlock the pool (the process hangs at 0% CPU).
``lsq_blend(constraint="convex")`` on the paper25 ICT bank with two empty marker columns hung in
10 of 16 fresh processes before the small SPD solves were written in plain XLA ops.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import facemocap_jax as fm

REPO = Path(__file__).resolve().parents[1]


def _targets(bank, n, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.dirichlet(np.ones(bank.n_examples), size=n).astype(np.float32)
    t = np.array(fm.blend_features(bank, w))
    t += rng.normal(scale=0.03, size=t.shape).astype(np.float32)
    t[:, :2] = np.nan  # two empty marker columns: the per-frame (masked) path
    return t


@pytest.mark.parametrize("constraint", ["convex", "box", "nonneg"])
def test_no_lapack_cholesky_on_the_solver_path(constraint):
    face = fm.datasets.synthetic_face()
    bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
    t = _targets(bank, 40)
    for x in (t, np.nan_to_num(t)):  # masked and shared-Hessian paths
        jaxpr = str(jax.make_jaxpr(
            lambda y: fm.lsq_blend(bank, y, constraint=constraint).weights)(jnp.asarray(x)))
        assert "cholesky" not in jaxpr and "lapack" not in jaxpr.lower()


_CASE = """
import numpy as np, facemocap_jax as fm
from pathlib import Path
data = Path({data!r})
if (data / "ict" / "ict_facekit_face.npz").is_file():
    bank = fm.databank_from_ict(data / "ict" / "ict_facekit_face.npz", bank="paper25")
else:
    bank = fm.databank_from_synthetic(fm.datasets.synthetic_face(),
                                      feature_names=fm.mpeg4.DEFAULT_MARKERS)
rng = np.random.default_rng({seed})
w = rng.dirichlet(np.ones(bank.n_examples), size=200).astype(np.float32)
t = np.array(fm.blend_features(bank, w)) + rng.normal(scale=0.03, size=(200, bank.n_features, 3)).astype(np.float32)
t[:, :2] = np.nan
r = fm.lsq_blend(bank, t, constraint="convex")
print("OK", int(np.asarray(r.valid).sum()), float(np.nanmax(np.asarray(r.fitness))))
"""


@pytest.mark.slow
def test_convex_gap_case_finishes_in_fresh_processes(data_dir):
    """The exact case that hung, in 4 fresh processes at once (seed 1 is one that broke the float32 active set), each with a timeout."""
    data = str(data_dir)
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(_CASE.format(
        data=data, seed=s))], cwd=str(REPO), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True) for s in range(4)]
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=420)
            outs.append((p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for rc, out, err in outs:
        assert rc == 0 and out.startswith("OK 200"), err[-2000:]


@pytest.mark.slow
def test_one_bad_sample_never_sinks_a_take():
    """1e30 on a face marker and on a jig marker: those samples are missing, every frame's
    result is finite or flagged (issue 12 item 6)."""
    face = fm.datasets.synthetic_face()
    bank = fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
    st = fm.datasets.synthetic_take(n_frames=60, seed=4, weights="convex", noise=0.01)
    pos = np.array(st.take.positions)
    face_m = st.take.index(fm.mpeg4.DEFAULT_MARKERS[5])
    jig = st.take.index(fm.mpeg4.HEAD_MARKERS[0])
    pos[20, face_m] = 1e30
    pos[40, jig] = -1e30
    take = fm.MarkerTake(pos, st.take.names, st.take.rate)
    for solver in (fm.LSQ(), fm.GA(key=jax.random.key(0))):
        rec = fm.reconstruct(take, bank, solver=solver, reference_frame=0)
        valid = np.asarray(rec.valid)
        assert valid.all()  # the 1e30 samples are missing markers; frame 40's pose is bridged
        assert np.isfinite(np.asarray(rec.fitness)).all()
        assert np.isfinite(np.asarray(rec.rigid_residual)[valid]).all()
        assert np.isfinite(np.asarray(rec.weights)).all()
        assert rec.implausible_samples == 2 and rec.report()["implausible_samples"] == 2
    # the solvers on their own: a 1e30 target is a missing marker; a non-finite solve is flagged
    t = np.array(fm.blend_features(bank, np.full((3, bank.n_examples), 1 / bank.n_examples,
                                                 np.float32)))
    t[1, 4] = 1e30
    for res, tol in ((fm.lsq_blend(bank, t), 1e-3), (fm.ga_blend(bank, t, key=jax.random.key(1)),
                                                     0.5)):  # the paper's GA is a weak search
        assert np.asarray(res.valid).all() and np.isfinite(np.asarray(res.fitness)).all()
        assert float(res.fitness[1]) < tol
