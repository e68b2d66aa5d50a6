"""Smoke run of the latency benchmark (bench/latency/run.py --smoke, about a minute on a loaded
2-core machine): the Rust service and the peer (bench/peer: the opencv-python + PoseLib script a
user would write instead, behind FastAPI) on the demo project, both really localizing photos sent
with a seeded prior 0.3 m / 10 deg off.

Nothing here compares the service with the Python twin: the twin is frozen at the algorithm of
commit fcc46cd (bench/python_twin/README.md), and the service's algorithm is free to move on.
The peer is judged by the truth, as the service is: each must put the demo's keyframe images,
sent as photos, within 5 cm / 1 deg of their own pose.

The service binary: $BIMLOC_BIN (`make test` points it at the debug build), else
{$CARGO_TARGET_DIR or target}/release/bimloc, else .../debug/bimloc.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RUN = ROOT / "bench" / "latency" / "run.py"
ORT_LIB = Path(os.environ.get("ORT_DYLIB_PATH") or ROOT / ".ort" / "lib" / "libonnxruntime.so")
# Keyframe images sent with a prior 0.3 m / 10 deg off refine to their own pose (measured: the
# service within 0.1 mm, the peer within 2 mm / 0.01 deg); a wrong frame convention or a broken
# stage is metres or degrees off, or not refined.
TRUTH_M, TRUTH_DEG = 0.05, 1.0
SERVICES = ("rust", "peer")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory, service_binary):
    binary = service_binary
    if shutil.which("wrk") is None:
        pytest.skip("wrk is missing: run make setup")
    if not ORT_LIB.is_file():
        pytest.skip(f"{ORT_LIB} is missing: run make setup")
    out = tmp_path_factory.mktemp("latency") / "latency-smoke.json"
    done = subprocess.run(
        [sys.executable, str(RUN), "--smoke", "--bin", str(binary), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert done.returncode == 0, f"run.py --smoke failed:\n{done.stdout}\n{done.stderr}"
    assert "rust/peer" in done.stdout, done.stdout
    return json.loads(out.read_text())


def test_the_results_have_the_numbers(smoke):
    with open(ROOT / "demo/keyframes/poses.csv", newline="") as f:
        keyframes = sum(1 for _ in csv.DictReader(f))
    assert smoke["import"]["keyframes"] == keyframes
    assert smoke["import"]["keyframes_per_s_server"] > 0
    assert smoke["machine"]["nproc"] >= 1 and smoke["machine"]["cpu_model"]
    assert len(smoke["machine"]["loadavg_at_start"]) == 3
    assert smoke["config"]["against"] == ["peer"]
    assert smoke["config"]["prior"] == {"metres": 0.3, "degrees": 10.0, "seed": 0}
    assert "twin" not in smoke["services"] and "agreement" not in smoke
    for name in SERVICES:
        s = smoke["services"][name]
        seq = s["sequential"]
        assert seq["photos"] == 6 and seq["http_errors"] == 0, seq
        assert seq["refined_share"] == seq["refined"] / seq["photos"]
        for p in ("p50", "p95", "p99"):
            assert seq["client_ms"][p] > 0
        for stage in ("decode", "features", "matching", "pnp", "total"):
            assert seq["server_ms"][stage]["p50"] >= 0
        assert seq["server_ms"]["total"]["p50"] <= seq["client_ms"]["p50"] * 1.5
        assert [r["concurrency"] for r in s["load"]] == [1, 2, 4, 8]
        for r in s["load"]:
            assert r["requests"] > 0 and r["requests_per_s"] > 0, r
            assert r["errors"]["status"] == 0, f"{name} answered errors under load: {r}"
        assert s["memory"]["peak_rss_mib"] > 10
    peer = smoke["services"]["peer"]
    assert len(peer["memory"]["peak_rss_mib_per_worker"]) == peer["workers"] == 2
    ratios = smoke["ratios"]["peer"]
    assert ratios["latency_p50"] > 0 and ratios["peak_rss"] > 0
    assert set(ratios["throughput"]) == {"1", "2", "4", "8"}


def _error(answer, truth):
    p, o = answer["pose"]["position"], answer["pose"]["orientation"]
    dp = math.dist((p["x"], p["y"], p["z"]), truth["position"])
    q = [o["qw"], o["qx"], o["qy"], o["qz"]]
    dot = min(1.0, abs(sum(a * b for a, b in zip(q, truth["orientation"], strict=False))))
    return dp, math.degrees(2 * math.acos(dot))


def test_the_service_and_the_peer_localize_the_keyframe_photos(smoke):
    truth = {}
    with open(ROOT / "demo/keyframes/poses.csv", newline="") as f:
        for r in csv.DictReader(f):
            q = [float(r[c]) for c in ("qw", "qx", "qy", "qz")]
            n = math.sqrt(sum(v * v for v in q))
            truth[r["name"]] = {"position": [float(r[c]) for c in "xyz"], "orientation": [v / n for v in q]}
    photos = [p for p in smoke["photos"] if p["group"] == "keyframes"]
    assert len(photos) == 3
    for p in photos:
        for name in SERVICES:
            answer = p[name]
            assert answer["status"] == 200 and answer["refined"], (
                f"{name} did not refine {p['photo']}: {answer}"
            )
            # The prior really was 0.3 m / 10 deg off (the coarse pose answered is the prior).
            dp, dr = _error({"pose": answer["coarse_pose"]}, truth[p["photo"]])
            assert abs(dp - 0.3) < 1e-3 and abs(dr - 10.0) < 0.01, (name, p["photo"], dp, dr)
            dp, dr = _error(answer, truth[p["photo"]])
            assert dp < TRUTH_M and dr < TRUTH_DEG, f"{name} on {p['photo']}: {dp:.3f} m, {dr:.2f} deg off"
            assert answer["inliers"] >= 20  # both accept a pose with at least 20 inliers
