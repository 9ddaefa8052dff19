"""The benchmark command cannot rot: ``python -m benchmarks --quick`` runs every stage's rows.

The smoke run uses small sizes (under a minute on an idle 2-core machine); the numbers are not
checked, the table, the JSON record and the targets' met/missed column are.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_benchmark_prints_one_table_and_writes_json(tmp_path):
    out = tmp_path / "quick.json"
    env = dict(os.environ)
    env.setdefault("FACEMOCAP_DATA", str(REPO.parent / "shared" / "data"))
    res = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--json", str(out)],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    lines = res.stdout.splitlines()
    heads = [i for i, line in enumerate(lines) if line.startswith("stage ")]
    assert len(heads) == 1, "one table"
    assert "ratio" in lines[heads[0]] and "target" in lines[heads[0]]
    doc = json.loads(out.read_text())
    assert doc["quick"] is True and not doc["failed_stages"]
    env_ = doc["environment"]
    assert env_["cores"] >= 1 and env_["cpu"] and env_["device"].startswith(("cpu", "gpu", "cuda"))
    assert env_["versions"]["jax"] != "missing" and env_["versions"]["numpy"] != "missing"
    stages = {r["stage"] for r in doc["rows"]}
    for st in ("normalize_markers", "rbf_deform tps", "apply_clone same-topo",
               "reconstruct lsq -> coefs", "reconstruct lsq -> dense", "machine copy rate",
               "save_animation GLB", "save_animation npz linear", "memory: reconstruct->glb",
               "memory: reconstruct->npz"):
        assert st in stages, st
    if (Path(env["FACEMOCAP_DATA"]) / "ict" / "ict_facekit_face.npz").is_file():
        for st in ("loop_subdiv_x2", "project_cylindrical", "ga_blend paper", "lsq_blend box",
                   "lsq_blend convex"):
            assert st in stages, st
    for r in doc["rows"]:
        assert r["ours_ms"] is None or r["ours_ms"] >= 0, r
        if r["target_text"]:
            assert isinstance(r["met"], bool), r
    mem = [r for r in doc["rows"] if r["stage"].startswith("memory")]
    assert all(r["peak_rss_mb"] > 0 for r in mem)


def test_a_results_file_renders_as_markdown():
    """``python -m benchmarks --markdown FILE`` (docs/scaling.md's tables): every row of a
    stored results file becomes one table row, with its stage, case and met/missed."""
    results = sorted((REPO / "benchmarks" / "results").glob("*-2c-*.json"))
    assert results, "no stored benchmark results"
    rows = json.loads(results[-1].read_text())["rows"]
    res = subprocess.run([sys.executable, "-m", "benchmarks", "--markdown", str(results[-1])],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    body = [line for line in res.stdout.splitlines() if line.startswith("| ")][1:]
    assert len(body) == len(rows)
    for line, row in zip(body, rows):
        assert line.startswith(f"| {row['stage']} | {row['case']} |")
        if row.get("met") is not None:
            assert ("**missed**" in line) != bool(row["met"])
