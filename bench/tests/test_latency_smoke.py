"""Smoke run of the latency benchmark (bench/latency/run.py --smoke, about 30 s): the Rust service
and the Python twin (bench/python_twin) on the demo project, both really localizing.

The service binary: $BIMLOC_BIN (`make test` points it at the debug build), else
target/release/bimloc, else target/debug/bimloc.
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
# Keyframe images sent with a prior 0.3 m / 10 deg off refine to their own pose (measured: within
# 0.1 mm); a wrong frame convention or a broken stage is metres or degrees off, or not refined.
TRUTH_M, TRUTH_DEG = 0.05, 1.0
# Both services run the same algorithm on the same features and, with --png, on the same pixels:
# measured 1e-8 m apart on the demo's keyframe images (the two OpenCV versions' descriptors
# differ on 0.3 % of the keypoints, which may move a weak solution, but not these).
APART_M, APART_DEG = 0.001, 0.01


def service_binary() -> Path:
    if os.environ.get("BIMLOC_BIN"):
        path = Path(os.environ["BIMLOC_BIN"])
        assert path.is_file(), f"BIMLOC_BIN={path} does not exist"
        return path
    for candidate in (ROOT / "target/release/bimloc", ROOT / "target/debug/bimloc"):
        if candidate.is_file():
            return candidate
    pytest.skip("no bimloc binary: cargo build --bin bimloc (or set BIMLOC_BIN)")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    binary = service_binary()
    if shutil.which("wrk") is None:
        pytest.skip("wrk is missing: run make setup")
    if not ORT_LIB.is_file():
        pytest.skip(f"{ORT_LIB} is missing: run make setup")
    out = tmp_path_factory.mktemp("latency") / "latency-smoke.json"
    done = subprocess.run(
        [sys.executable, str(RUN), "--smoke", "--bin", str(binary), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert done.returncode == 0, f"run.py --smoke failed:\n{done.stdout}\n{done.stderr}"
    assert "rust/twin" in done.stdout, done.stdout
    return json.loads(out.read_text())


def test_the_results_have_the_numbers(smoke):
    with open(ROOT / "demo/keyframes/poses.csv", newline="") as f:
        keyframes = sum(1 for _ in csv.DictReader(f))
    assert smoke["import"]["keyframes"] == keyframes
    assert smoke["import"]["keyframes_per_s_server"] > 0
    assert smoke["machine"]["nproc"] >= 1 and smoke["machine"]["cpu_model"]
    assert len(smoke["machine"]["loadavg_at_start"]) == 3
    for name in ("rust", "twin"):
        s = smoke["services"][name]
        seq = s["sequential"]
        assert seq["photos"] == 6 and seq["http_errors"] == 0, seq
        for p in ("p50", "p95", "p99"):
            assert seq["client_ms"][p] > 0
        for stage in ("decode", "coarse", "features", "matching", "pnp", "total"):
            assert seq["server_ms"][stage]["p50"] >= 0
        assert seq["server_ms"]["total"]["p50"] <= seq["client_ms"]["p50"] * 1.5
        assert [r["concurrency"] for r in s["load"]] == [1, 2, 4, 8]
        for r in s["load"]:
            assert r["requests"] > 0 and r["requests_per_s"] > 0, r
            assert r["errors"]["status"] == 0, f"{name} answered errors under load: {r}"
        assert s["memory"]["peak_rss_mib"] > 10
    twin = smoke["services"]["twin"]
    assert len(twin["memory"]["peak_rss_mib_per_worker"]) == twin["workers"]
    ratios = smoke["ratios"]
    assert ratios["latency_p50_rust_over_twin"] > 0
    assert set(ratios["throughput_rust_over_twin"]) == {"1", "2", "4", "8"}


def _error(answer, truth):
    p, o = answer["pose"]["position"], answer["pose"]["orientation"]
    dp = math.dist((p["x"], p["y"], p["z"]), truth["position"])
    q = [o["qw"], o["qx"], o["qy"], o["qz"]]
    dot = min(1.0, abs(sum(a * b for a, b in zip(q, truth["orientation"], strict=False))))
    return dp, math.degrees(2 * math.acos(dot))


def test_both_services_localize_the_keyframe_photos(smoke):
    truth = {}
    with open(ROOT / "demo/keyframes/poses.csv", newline="") as f:
        for r in csv.DictReader(f):
            q = [float(r[c]) for c in ("qw", "qx", "qy", "qz")]
            n = math.sqrt(sum(v * v for v in q))
            truth[r["name"]] = {"position": [float(r[c]) for c in "xyz"], "orientation": [v / n for v in q]}
    photos = [p for p in smoke["photos"] if p["group"] == "keyframes"]
    assert len(photos) == 3
    for p in photos:
        for name in ("rust", "twin"):
            answer = p[name]
            assert answer["status"] == 200 and answer["refined"], (
                f"{name} did not refine {p['photo']}: {answer}"
            )
            dp, dr = _error(answer, truth[p["photo"]])
            assert dp < TRUTH_M and dr < TRUTH_DEG, f"{name} on {p['photo']}: {dp:.3f} m, {dr:.2f} deg off"
            assert answer["inliers"] >= 20  # PnpConfig::default().min_inliers


def test_the_twin_agrees_with_the_service(smoke):
    """The twin is only a fair comparator while it computes what the service computes: the same
    coarse poses (PoseNet on the same pixels), the same correspondences and the same poses.
    When the service's algorithm changes, bench/python_twin must follow."""
    agreement = smoke["agreement"]
    drift = (
        "the service and the twin no longer compute the same thing: if the service's localize "
        "algorithm changed, port the change to bench/python_twin/localize.py. "
    )
    counts = [
        (p["photo"], p["rust"]["correspondences"], p["twin"]["correspondences"]) for p in smoke["photos"]
    ]
    keyframes = [
        (p["photo"], [k["id"] for k in p["rust"]["keyframes"]], [k["id"] for k in p["twin"]["keyframes"]])
        for p in smoke["photos"]
    ]
    assert agreement["photos"] == 6
    assert agreement["same_refined_flag"] == 6, drift + str(agreement)
    # The keyframes matched against: the shortlist, then retrieval's (the queries have no prior).
    assert agreement["same_keyframes"] >= 5, drift + f"(photo, rust, twin) keyframe ids: {keyframes}"
    assert agreement["same_correspondences"] >= 5, drift + f"(photo, rust, twin) correspondences: {counts}"
    assert agreement["coarse_position_apart_m"]["max"] < 1e-6, agreement
    assert agreement["refined_by_both"] >= 3
    assert agreement["position_apart_m"]["max"] < APART_M, agreement
    assert agreement["rotation_apart_deg"]["max"] < APART_DEG, agreement
