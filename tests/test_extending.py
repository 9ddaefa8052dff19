"""docs/extending.md runs as written: its ``python`` blocks, executed in order, add an NNLS
solver and a ``.tsv`` export format, and give the numbers the page claims."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize

import facemocap_jax as fm
from facemocap_jax.io import _registry
from facemocap_jax.targets import take_targets

DOC = Path(__file__).resolve().parents[1] / "docs" / "extending.md"


def _blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", DOC.read_text(), flags=re.S | re.M)


@pytest.fixture(scope="module")
def doc(tmp_path_factory):
    """The namespace after running every python block of the page (in a temporary folder);
    the registry entries it adds are removed afterwards."""
    blocks = _blocks()
    assert len(blocks) >= 5, "docs/extending.md lost its python blocks"
    assert "nnls" not in fm.solvers.SOLVERS and ".tsv" not in _registry.ANIMATION_WRITERS
    ns = {"__name__": "extending_doc"}
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("extending"))
    try:
        for i, code in enumerate(blocks):
            exec(compile(code, f"{DOC.name}[python block {i}]", "exec", dont_inherit=True), ns)
        ns["folder"] = Path.cwd()
        yield ns
    finally:
        os.chdir(cwd)
        fm.solvers.SOLVERS.pop("nnls", None)
        _registry.ANIMATION_WRITERS.pop(".tsv", None)


@pytest.mark.slow
def test_nnls_weights_are_the_nonnegative_least_squares_solution(doc):
    cal, take, st, w = doc["cal"], doc["take"], doc["st"], doc["weights"]
    assert type(cal.solver).__name__ == "NNLS" and cal.solver.name == "nnls"
    assert w.shape == (60, len(doc["bank"].example_names))  # no corrective layer
    assert cal.basis_names == tuple(doc["bank"].example_names)
    assert np.asarray(doc["rec"].valid).all()
    assert (np.asarray(doc["rec"].animation.status) == int(fm.Status.ok)).all()
    assert (w >= 0).all()
    # scipy's NNLS per frame on the same feature-point system, in float64
    fp = cal.features
    tg = take_targets(take, cal.alignment, fp)
    a = np.asarray(fp.deltas, np.float64).reshape(len(fp.deltas), -1).T  # (3M, K)
    b = (np.asarray(tg.targets, np.float64) - np.asarray(fp.neutral, np.float64)[None])
    ref = np.stack([scipy.optimize.nnls(a, bt.ravel())[0] for bt in b])
    np.testing.assert_allclose(w, ref, atol=1e-4)
    # exact data: the weights the take was made with (the bank's first example is the neutral)
    assert doc["bank"].example_names[0] == "neutral"
    np.testing.assert_allclose(w[:, 1:], np.asarray(st.weights), atol=1e-4)
    assert float(np.nanmax(np.asarray(doc["rec"].fitness))) < 1e-4


@pytest.mark.slow
def test_calibration_round_trip_gives_identical_coefficients(doc):
    cal, loaded = doc["cal"], doc["cal_loaded"]
    assert type(loaded.solver) is type(cal.solver)
    assert loaded.solver.settings() == cal.solver.settings() == {"ridge": 0.0}
    assert type(loaded.state) is fm.solvers.NoState
    np.testing.assert_array_equal(loaded.state.used, cal.state.used)
    np.testing.assert_array_equal(np.asarray(doc["rec_loaded"].animation.coefficients),
                                  np.asarray(doc["rec"].animation.coefficients))
    with np.load(doc["folder"] / "actor_nnls.npz") as z:
        meta = json.loads(bytes(z["meta.json"]).decode())
    assert meta["solver"] == {"name": "nnls", "settings": {"ridge": 0.0}}


def test_tsv_writer_writes_the_shape_weights(doc):
    path = doc["folder"] / "actor_nnls_weights.tsv"
    assert [Path(p).resolve() for p in doc["written"]] == [path.resolve()]
    lines = path.read_text().splitlines()
    assert lines[0].split("\t") == ["frame", "time", "valid", *doc["bank"].example_names]
    rows = np.array([[float(x) for x in ln.split("\t")] for ln in lines[1:]])
    assert rows.shape == (60, 3 + len(doc["bank"].example_names))
    np.testing.assert_array_equal(rows[:, 0], np.arange(60))
    np.testing.assert_allclose(rows[:, 1], np.arange(60) / doc["take"].rate, atol=1e-6)
    np.testing.assert_array_equal(rows[:, 2], 1)
    np.testing.assert_allclose(rows[:, 3:], doc["weights"], rtol=1e-7, atol=1e-12)


def test_unregistered_solver_is_refused(doc):
    nnls = doc["NNLS"]

    class Unlisted(nnls):
        name = "unlisted"

    with pytest.raises(ValueError, match="not registered"):
        fm.calibrate(doc["take"], doc["bank"], solver=Unlisted())
    with pytest.raises(ValueError, match="solver instance"):  # the class, not an object
        fm.calibrate(doc["take"], doc["bank"], solver=nnls)
    with pytest.raises(ValueError, match="ridge"):
        nnls(ridge=-1.0)

