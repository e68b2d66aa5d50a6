"""Smoke run of `bench probe` and `bench/probe/stability.py` (seconds, so they cannot rot).

`bench probe --synthetic` localizes a few photos of the seeded box room with priors 0.5 m /
10 deg off, then measures the guided support at their true and answered poses and runs the
solve stage from the truth; `stability.py` reads its inliers. In the textured box room every
photo is well determined: the answers and the truth agree within centimetres, and the checks
must say so. The binary is found as in test_pnp_smoke.py.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from test_pnp_smoke import ROOT, bench_binary, run_bench

STABILITY = ROOT / "bench" / "probe" / "stability.py"


@pytest.fixture(scope="module")
def probed() -> dict:
    return run_bench(
        bench_binary(), "probe", "--synthetic", "--queries", "3", "--inliers"
    )


def test_truth_and_answer_are_supported_alike(probed):
    rows = probed["queries"]
    assert [r["query"] for r in rows] == ["q_000", "q_001", "q_002"]
    for row in rows:
        assert row["refined"], row["query"]
        assert row["error_m"] < 0.05 and row["error_deg"] < 1.0, row["query"]
        truth, answer = row["at_truth"], row["at_answer"]
        assert truth["consistent"] > 100, row["query"]
        assert truth["pnp_error_m"] < 0.05, row["query"]
        # Matches near the answer and near the truth are nearly the same set here.
        assert (
            abs(answer["consistent"] - truth["consistent"]) <= 0.1 * truth["consistent"]
        )
        assert len(answer["inliers"]) == answer["pnp_inliers"]
        inlier = answer["inliers"][0]
        assert set(inlier) == {
            "uv",
            "point_in_world",
            "depth_m",
            "uv_at_truth",
            "keyframe",
        }
        assert inlier["depth_m"] > 0
        started = row["from_truth"]
        assert started["refined"] and started["error_m"] < 0.05, row["query"]


def test_stability_reads_the_inliers(probed, tmp_path):
    path = tmp_path / "probe.json"
    path.write_text(json.dumps(probed))
    done = subprocess.run(
        [sys.executable, str(STABILITY), str(path)],
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 3
    for line in lines:
        assert "WRONG" not in line
        move = float(line.split("largest half move ")[1].split(" m")[0])
        assert move < 0.05, line
