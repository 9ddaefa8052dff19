"""The public API: every stage's names are re-exported from facemocap_jax, and documented."""

from __future__ import annotations

import importlib
import inspect

import pytest

import facemocap_jax as fm

STAGES = ("types", "io", "markers", "rbf", "subdivision", "projection", "parameterize", "blending",
          "retarget", "pipeline", "report", "viewer", "batch", "databank", "features", "solvers", "neutral",
          "targets", "calibration", "evaluate")


@pytest.mark.parametrize("stage", STAGES)
def test_stage_names_are_reexported(stage):
    mod = importlib.import_module(f"facemocap_jax.{stage}")
    for name in mod.__all__:
        assert getattr(fm, name) is getattr(mod, name), name
        assert name in fm.__all__, name


def test_all_is_exact_and_documented():
    assert len(set(fm.__all__)) == len(fm.__all__)
    for name in fm.__all__:
        obj = getattr(fm, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            doc = inspect.getdoc(obj) or ""
            assert len(doc) > 40, f"{name} has no real docstring"
        if inspect.isfunction(obj) and inspect.signature(obj).parameters:
            assert "Parameters" in (obj.__doc__ or ""), f"{name} docstring lacks Parameters"
