"""Smoke run of bench/accuracy (the committed demo over HTTP, seconds), so the benchmark cannot rot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_accuracy_smoke_reports_every_query_and_the_controls_refine(tmp_path, service_binary):
    out = tmp_path / "accuracy.json"
    binary = service_binary
    run = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "accuracy" / "run.py"),
            "--smoke",
            "--bin",
            str(binary),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    result = json.loads(out.read_text())
    queries = (ROOT / "demo" / "queries" / "poses.csv").read_text().strip().splitlines()[1:]
    assert result["queries"]["count"] == len(queries) == len(result["queries_detail"])
    for stage in ("coarse", "answer"):
        summary = result[stage]
        assert summary["count"] == len(queries)
        assert summary["median_m"] >= 0.0 and 0.0 <= summary["median_deg"] <= 180.0
        assert set(summary["recall"]) == {"0.05m_5deg", "0.25m_2deg", "1m_10deg"}
    refined = sum(1 for q in result["queries_detail"] if q["refined"])
    assert result["refined_share"] == refined / len(queries)
    assert sum(result["failure_reasons"].values()) == len(queries) - refined
    assert result["refined_count"] == refined
    false_accepts = result["false_accepts"]
    assert false_accepts["count"] == len(false_accepts["photos"]) <= refined
    assert result["prior"] is None and len(result["machine"]["load_avg"]) == 3
    # A keyframe image sent as the photo (no prior: PoseNet, then retrieval) refines to
    # millimetres; if not, localization is broken, whatever the renders look like.
    assert len(result["controls"]) == 2
    for control in result["controls"]:
        assert control["refined"], control
        assert control["error_m"] < 0.01 and control["error_deg"] < 0.5, control
    assert "coarse (PoseNet alone)" in run.stdout
