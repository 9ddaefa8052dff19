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

REPO = Path(__file__).resolve().parents[1]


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
