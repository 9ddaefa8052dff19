"""Rules the test suite keeps about itself (issue 31).

Every ``assert_allclose`` states its tolerance or goes through ``conftest.assert_close``, which
picks it per dtype: numpy's default ``rtol=1e-7`` is below float32's resolution (eps 1.19e-7),
so a float32 result computed along two paths failed it on one rounding with today's releases
(``test_animation_checks_its_arguments``: 1.2e-7).
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from conftest import RTOL, assert_close

TESTS = Path(__file__).resolve().parent


def _default_tolerance_calls(source: str) -> list[int]:
    """Lines of ``assert_allclose`` calls with neither ``rtol`` nor ``atol`` (nor a third
    positional argument)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        fn = node.func
        name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", None)
        if name == "assert_allclose" and len(node.args) < 3 \
                and not {"rtol", "atol"} & {k.arg for k in node.keywords}:
            out.append(node.lineno)
    return out


def test_the_scan_finds_a_default_tolerance():
    src = ("import numpy as np\n"
           "np.testing.assert_allclose(a, b)\n"
           "np.testing.assert_allclose(a, b, rtol=1e-6)\n"
           "np.testing.assert_allclose(a, b, 1e-6)\n"
           "assert_allclose(a, b, err_msg='x')\n")
    assert _default_tolerance_calls(src) == [2, 5]


def test_no_comparison_at_the_default_rtol():
    bad = {p.name: lines for p in sorted(TESTS.glob("*.py"))
           if (lines := _default_tolerance_calls(p.read_text(encoding="utf-8")))}
    assert not bad, ("assert_allclose at numpy's default rtol=1e-7 (below float32's "
                     f"resolution): give rtol/atol or use conftest.assert_close: {bad}")


def test_assert_close_tolerance_follows_the_dtype():
    one = np.float32(1.0)
    next_up = np.nextafter(one, np.float32(2.0))  # one rounding apart: 1.19e-7
    assert_close(np.array([next_up]), np.array([one]))
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(np.array([next_up]), np.array([one]), rtol=1e-7)  # numpy's
    with pytest.raises(AssertionError):  # float32's 2e-6 is not a licence for 1e-5
        assert_close(np.array([1.00001], np.float32), np.array([1.0], np.float32))
    # float64 keeps a tight tolerance: 1e-9 apart is a difference
    with pytest.raises(AssertionError):
        assert_close(np.array([1.0 + 1e-9]), np.array([1.0]))
    assert_close(np.array([1.0 + 1e-14]), np.array([1.0]))
    assert RTOL[np.dtype(np.float32)] > np.finfo(np.float32).eps


def _is_slow(decorators) -> bool:
    for d in decorators:
        txt = ast.unparse(d)
        if txt in ("pytest.mark.slow", "mark.slow") or txt.startswith("pytest.mark.slow("):
            return True
    return False


def _quick_tests(source: str) -> list[str]:
    """The test functions of a file that ``-m "not slow"`` keeps (a module-level
    ``pytestmark`` holding ``pytest.mark.slow`` keeps none)."""
    tree = ast.parse(source)
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "pytestmark"
                                                for t in node.targets):
            marks = node.value.elts if isinstance(node.value, ast.List | ast.Tuple) \
                else [node.value]
            if _is_slow(marks):
                return []
    out = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) \
                and node.name.startswith("test_") and not _is_slow(node.decorator_list):
            out.append(node.name)
        elif isinstance(node, ast.ClassDef) and node.name.startswith("Test") \
                and not _is_slow(node.decorator_list):
            out += [f"{node.name}.{f.name}" for f in node.body
                    if isinstance(f, ast.FunctionDef) and f.name.startswith("test_")
                    and not _is_slow(f.decorator_list)]
    return out


def test_the_quick_subset_keeps_a_test_of_every_file():
    """``pytest -m "not slow"`` (the README's quick subset, under 2 minutes) runs at least one
    test of every test file, so every stage module is exercised by it."""
    files = sorted(TESTS.glob("test_*.py"))
    assert len(files) > 30
    empty = [p.name for p in files if not _quick_tests(p.read_text(encoding="utf-8"))]
    assert not empty, f"test files with no test outside -m slow: {empty}"
    assert _quick_tests("import pytest\n@pytest.mark.slow\ndef test_a(): pass\n"
                        "def test_b(): pass\n") == ["test_b"]
    assert _quick_tests("import pytest\npytestmark = [pytest.mark.slow]\n"
                        "def test_b(): pass\n") == []
