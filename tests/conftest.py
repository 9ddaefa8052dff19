"""Shared fixtures: strict JAX promotion, the real-data folder, float32/float64 runs."""

from __future__ import annotations

import importlib.util
import os
import shutil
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


#: The relative tolerance each float dtype supports for one result computed along two paths
#: (jit or not, chunked or whole, a file written and read back): a few units in the last place
#: (float32's eps is 1.19e-7, so numpy's default rtol of 1e-7 is below its resolution: two
#: float32 paths that differ by one rounding fail it).
RTOL = {np.dtype(np.float16): 4e-3, np.dtype(np.float32): 2e-6, np.dtype(np.float64): 1e-12}


def assert_close(actual, desired, *, rtol=None, atol=0.0, err_msg=""):
    """``np.testing.assert_allclose`` at the tolerance the compared dtypes support.

    ``rtol`` defaults to :data:`RTOL` of the least precise floating dtype among ``actual`` and
    ``desired`` (integers and Python floats count as float64). Every float comparison in the
    suite gives a tolerance, or goes through this helper (``tests/test_suite_rules.py``).
    """
    a, d = np.asarray(actual), np.asarray(desired)
    if rtol is None:
        floats = [x.dtype for x in (a, d) if np.issubdtype(x.dtype, np.floating)]
        rtol = max((RTOL.get(np.dtype(t), 1e-12) for t in floats), default=RTOL[np.dtype(
            np.float64)])
    np.testing.assert_allclose(a, d, rtol=rtol, atol=atol, err_msg=err_msg)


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


#: The client tools some tests drive, how to tell they are there, and the command that installs
#: each one. Missing locally: the test skips with that command; in CI (FACEMOCAP_REQUIRE_TOOLS=1,
#: .ci/run installs them all) it fails.
def _has_validator() -> bool:
    return shutil.which("node") is not None and (REPO / "node_modules" / "gltf-validator").is_dir()


def _has_chromium() -> bool:
    from facemocap_jax._chromium import find_chromium

    return find_chromium() is not None


TOOLS = {
    "gltf-validator": (_has_validator, "apt-get install -y nodejs npm, then `npm ci` in the "
                       "repository root (the Khronos glTF validator)"),
    "blender": (lambda: shutil.which("blender") is not None,
                "apt-get install -y blender python3-numpy (Debian's Blender)"),
    "chromium": (_has_chromium, "apt-get install -y chromium (or set FACEMOCAP_CHROMIUM)"),
    "sphinx": (lambda: importlib.util.find_spec("sphinx") is not None
               and importlib.util.find_spec("myst_nb") is not None, 'pip install -e ".[docs]"'),
}


def need_tool(name: str) -> None:
    """Skip the calling test when client tool ``name`` (a key of :data:`TOOLS`) is missing,
    naming the command that installs it; fail instead under ``FACEMOCAP_REQUIRE_TOOLS=1``."""
    found, install = TOOLS[name]
    if not found():
        msg = f"{name} is not installed (install it with: {install})"
        if os.environ.get("FACEMOCAP_REQUIRE_TOOLS") == "1":
            pytest.fail(f"{msg}; CI requires it (FACEMOCAP_REQUIRE_TOOLS=1, .ci/run installs it)")
        pytest.skip(msg)
