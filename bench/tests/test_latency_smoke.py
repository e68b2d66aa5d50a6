"""Smoke run of the latency benchmark (bench/latency/run.py --smoke, about a minute on a loaded
2-core machine): the Rust service and the Python twin (bench/python_twin) on the demo project,
both really localizing. Also: the twin's vectorised retrieval against a literal port of the
service's loop (src/localize/direct.rs), without any service.

The service binary: $BIMLOC_BIN (`make test` points it at the debug build), else
target/release/bimloc, else target/debug/bimloc.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
RUN = ROOT / "bench" / "latency" / "run.py"
TWIN = ROOT / "bench" / "python_twin" / "localize.py"
ORT_LIB = Path(os.environ.get("ORT_DYLIB_PATH") or ROOT / ".ort" / "lib" / "libonnxruntime.so")
# Keyframe images sent with a prior 0.3 m / 10 deg off refine to their own pose (measured: within
# 0.1 mm); a wrong frame convention or a broken stage is metres or degrees off, or not refined.
TRUTH_M, TRUTH_DEG = 0.05, 1.0
# Both services run the same algorithm on the same features and, with --png, on the same pixels:
# measured 1e-8 m apart on the demo's keyframe images (the two OpenCV versions' descriptors
# differ on 0.3 % of the keypoints, which may move a weak solution, but not these).
APART_M, APART_DEG = 0.001, 0.01
# Solutions with at least this many inliers on both sides count as well-conditioned.
STRONG_INLIERS = 60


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


def _as_truth(answer):
    p, o = answer["pose"]["position"], answer["pose"]["orientation"]
    return {"position": [p["x"], p["y"], p["z"]], "orientation": [o["qw"], o["qx"], o["qy"], o["qz"]]}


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
    # Well-conditioned solutions agree to the last millimetre. A weak one (a few dozen inliers)
    # may settle on another inlier set when the two OpenCV versions' last bits differ (measured:
    # a 29-inlier photo 0.13 m apart, same correspondences), so only strong ones are compared.
    strong = 0
    for p in smoke["photos"]:
        rust, twin = p["rust"], p["twin"]
        if not (rust["refined"] and twin["refined"]) or min(rust["inliers"], twin["inliers"]) < STRONG_INLIERS:
            continue
        strong += 1
        dp, dr = _error(rust, _as_truth(twin))
        assert dp < APART_M and dr < APART_DEG, f"{p['photo']}: {dp:.6f} m, {dr:.4f} deg apart; " + drift
    assert strong >= 3, f"only {strong} photos refined strongly by both"


def _twin():
    """bench/python_twin/localize.py, under a name of its own."""
    spec = importlib.util.spec_from_file_location("bimloc_twin_localize", TWIN)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


twin = _twin()


def _query_as_the_service_loops(index, descriptors):
    """DirectIndex::query's loop, line by line, with DirectConfig::default()'s numbers: (photo
    feature, feature) of each match."""
    words = twin._packed(descriptors)
    bits = twin._bits(descriptors)
    none = 2**32 - 1
    separation2 = np.float32(0.15 * 0.15)
    out = []
    for qi in range(len(descriptors)):
        near = [(none, none)] * 8
        for t, table in enumerate(index.keys):
            key = sum(int(bits[qi, b]) << i for i, b in enumerate(table))
            lo, hi = index.starts[t, key], index.starts[t, key + 1]
            if hi - lo > 256:
                continue
            for f in index.order[t * index.n + lo : t * index.n + hi].tolist():
                d = sum(bin(int(words[qi, w]) ^ int(index.words[w][f])).count("1") for w in range(4))
                if d >= near[-1][0] or any(g == f for _, g in near):
                    continue
                i = len(near) - 1
                while i > 0 and near[i - 1][0] > d:
                    near[i] = near[i - 1]
                    i -= 1
                near[i] = (d, f)
        best_d, best_f = near[0]
        if best_f == none or best_d > 64:
            continue
        at = index.points[best_f]
        second = None
        for d, f in near[1:]:
            v = index.points[f] - at if f != none else None
            if v is not None and (v[0] * v[0] + v[1] * v[1]) + v[2] * v[2] > separation2:
                second = d
                break
        if second is None:
            accepted = best_d <= 40
        else:
            accepted = np.float32(best_d) < np.float32(0.8) * np.float32(second)
        if accepted:
            out.append((qi, best_f))
    return out


def test_the_twins_retrieval_matches_the_services_loop():
    """The vectorised query keeps the loop's 8 nearest and its tie-breaking. The keyframes see
    the same 400 points, each through noisy copies of one descriptor: a photo feature has many
    candidates at equal distances, met in different tables, and which one comes first decides
    which keyframe gets the vote. Far copies (about 40 bits off) often have no competitor at
    another point. A crowd of near-identical features fills buckets over 256. (The index's
    bit positions are the twin's own here; that they are the service's shows in the smoke run's
    `same_keyframes`.)"""
    rng = np.random.default_rng(7)
    base = (rng.random((400, 256)) < rng.uniform(0.2, 0.8, 256)).astype(np.uint8)
    points = rng.uniform(0, 5, (400, 3))

    def noisy(rows, p):
        return np.packbits(rows ^ (rng.random(rows.shape) < p), axis=1, bitorder="little")

    keyframes = []
    for _ in range(20):
        seen = rng.integers(0, 400, 300)
        keyframes.append((noisy(base[seen], 0.02), points[seen] + rng.uniform(-0.02, 0.02, (300, 3))))
    keyframes += [
        (noisy(np.repeat(base[:1], n, axis=0), p), rng.uniform(0, 5, (n, 3)).round(0))
        for n, p in ((300, 0.01), (280, 0.004), (200, 0.03))
    ]
    index = twin.DirectIndex(keyframes)
    assert (np.diff(index.starts, axis=1) > twin.DIRECT_MAX_BUCKET).any()
    photo = np.concatenate(
        [
            noisy(base[rng.integers(0, 400, 300)], 0.03),
            noisy(base[rng.integers(0, 400, 200)], 0.15),
            noisy(np.repeat(base[:1], 60, axis=0), 0.02),
            np.packbits(rng.integers(0, 2, (50, 256)).astype(np.uint8), axis=1, bitorder="little"),
        ]
    )
    query, feature = index.query(photo)
    expected = _query_as_the_service_loops(index, photo)
    assert len(expected) > 100
    assert list(zip(query.tolist(), feature.tolist(), strict=True)) == expected
