"""Shared fixtures: strict JAX promotion, the real-data folder, float32/float64 runs."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

import facemocap_jax as fm

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

settings.register_profile(
    "default", deadline=None, max_examples=25,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile(
    "ci", deadline=None, max_examples=25, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.load_profile("ci" if os.environ.get("CI") else "default")

REPO = Path(__file__).resolve().parents[1]


def _data_root() -> Path:
    return Path(os.environ.get("FACEMOCAP_DATA", REPO.parent / "shared" / "data")).resolve()


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The public data folder (``FACEMOCAP_DATA``, default ``../shared/data``).

    Tests that use it are skipped when it is missing, except under ``FACEMOCAP_REQUIRE_DATA=1``
    (set by ``.ci/run``), where a missing folder fails them.
    """
    root = _data_root()
    if not (root / "ict" / "ict_facekit_face.npz").is_file():
        msg = f"real data folder not found at {root} (set FACEMOCAP_DATA)"
        if os.environ.get("FACEMOCAP_REQUIRE_DATA"):
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    """Run a test in float32 and, with x64 enabled for its duration, in float64."""
    if request.param == "float64":
        with jax.enable_x64(True):
            yield np.float64
    else:
        yield np.float32


def tol(dtype, f32: float, f64: float) -> float:
    """Pick a tolerance per dtype."""
    return f64 if np.dtype(dtype) == np.float64 else f32


@pytest.fixture
def x64():
    """Enable float64 for one test."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="session")
def face():
    """The embedded synthetic face (identity 0), shared by the test files."""
    return fm.datasets.synthetic_face()


@pytest.fixture(scope="session")
def bank(face):
    """The synthetic databank on the MPEG-4 default markers."""
    return fm.databank_from_synthetic(face, feature_names=fm.mpeg4.DEFAULT_MARKERS)
