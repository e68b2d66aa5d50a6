"""Smoke runs of the PnP comparison and of the floor (seconds each, so they cannot rot).

The bench example (examples/bench.rs) dumps the pooled 2D-3D correspondences of a tiny seeded
synthetic scene, bench/pnp/compare.py runs every solver on them, and the floor mode times each
localize stage alone. The binary: $BIMLOC_BENCH_BIN, else the newest of
{$CARGO_TARGET_DIR or target}/{debug,release}/examples/bench, brought up to date with
`cargo build --example bench` (a no-op when fresh, as after `cargo test` in CI); built in debug
when there is none.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
COMPARE = ROOT / "bench" / "pnp" / "compare.py"
ORT_LIB = Path(os.environ.get("ORT_DYLIB_PATH") or ROOT / ".ort" / "lib" / "libonnxruntime.so")
MODEL = ROOT / "demo" / "model.onnx"
# Ours (and the reference solvers) must land this close to the synthetic truth where the
# correspondences are good (measured: ours within 3 cm / 0.6 deg, poselib and pycolmap within
# 1 cm / 0.2 deg); a wrong convention or a broken solver is metres or tens of degrees off.
TOLERANCE_M, TOLERANCE_DEG = 0.05, 1.0
EASY_GROUPS = ("synthetic", "synthetic-out0", "synthetic-out30")


def bench_binary() -> Path:
    if os.environ.get("BIMLOC_BENCH_BIN"):
        return Path(os.environ["BIMLOC_BENCH_BIN"])
    target = Path(os.environ.get("CARGO_TARGET_DIR") or ROOT / "target")
    if not target.is_absolute():
        target = ROOT / target
    built = [target / p / "examples" / "bench" for p in ("debug", "release")]
    built = [b for b in built if b.exists()]
    binary = max(built, key=lambda b: b.stat().st_mtime) if built else target / "debug" / "examples" / "bench"
    cargo = shutil.which("cargo")
    if cargo:
        profile = ["--release"] if binary.parent.parent.name == "release" else []
        subprocess.run(
            [cargo, "build", "--locked", "--example", "bench", *profile],
            cwd=ROOT,
            check=True,
            timeout=3600,
        )
    if not binary.exists():
        pytest.fail(f"no bench binary at {binary} and no cargo to build it")
    return binary


@pytest.fixture(scope="module")
def binary() -> Path:
    return bench_binary()


def run_bench(binary: Path, *args: str, env: dict | None = None) -> dict:
    done = subprocess.run(
        [str(binary), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, **(env or {})},
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def comparison(binary: Path, tmp_path_factory) -> tuple[dict, dict]:
    work = tmp_path_factory.mktemp("pnp")
    dump_path, results_path = work / "dump.json", work / "results.json"
    summary = run_bench(
        binary,
        "correspondences",
        "--synthetic",
        "--frames", "12",
        "--queries", "2",
        "--variant-points", "200",
        "--fractions", "0,30,60",
        "--repeat", "1",
        "--out", str(dump_path),
    )
    assert summary["cases"] == 8
    done = subprocess.run(
        [sys.executable, str(COMPARE), str(dump_path), "--repeat", "1", "--out", str(results_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert "## synthetic" in done.stdout
    return json.loads(dump_path.read_text()), json.loads(results_path.read_text())


def test_dump_holds_the_services_correspondences(comparison):
    dump, _ = comparison
    assert dump["format"] == "bimloc-pnp-correspondences"
    photos = [c for c in dump["cases"] if c["group"] == "synthetic"]
    assert len(photos) == 2
    for case in dump["cases"]:
        assert len(case["uv_in_image"]) == len(case["point_in_world"]) == case["count"] > 50
        assert len(case["world_from_camera_truth"]) == 4
    for case in photos:
        # The bench's steps give the service's own correspondences and inliers.
        assert case["meta"]["service"]["reproduced"], case["meta"]["service"]
        assert case["meta"]["service"]["refined"]
        # Photos at f=600 px are resampled to the keyframes' 520 px before ORB.
        assert case["intrinsics"]["fx"] == pytest.approx(520.0, rel=0.01)
        assert case["image_size"][0] < 640


def test_every_solver_ran(comparison):
    _, results = comparison
    import importlib.util

    spec = importlib.util.spec_from_file_location("compare", COMPARE)
    compare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare)
    expected = {*compare.OURS, *compare.solvers()}
    assert results["skipped"] == {}, "a solver's package is missing from .venv-bench"
    for group, per_solver in results["summary"].items():
        assert set(per_solver) == expected, group
    for row in results["cases"]:
        for solver in expected:
            assert row[solver]["time_ms"] is not None and row[solver]["time_ms"] > 0, (row["name"], solver)
            assert not str(row[solver].get("reason") or "").startswith("error"), (row["name"], solver, row[solver])


@pytest.mark.parametrize("solver", ["ours", "poselib", "pycolmap"])
def test_recovers_the_synthetic_truth(comparison, solver):
    _, results = comparison
    rows = [r for r in results["cases"] if r["group"] in EASY_GROUPS]
    assert len(rows) == 6
    for row in rows:
        r = row[solver]
        assert r["solved"], (row["name"], r)
        assert r["error_m"] < TOLERANCE_M and r["error_deg"] < TOLERANCE_DEG, (row["name"], r)
        assert r["inliers"] >= 0.7 * row["truth_inliers"], (row["name"], r, row["truth_inliers"])


@pytest.fixture(scope="module")
def floor(binary: Path, tmp_path_factory) -> tuple[dict, bool]:
    out = tmp_path_factory.mktemp("floor") / "floor.json"
    with_model = ORT_LIB.exists() and MODEL.exists()
    args = ["floor", "--synthetic", "--frames", "12", "--repeat", "3", "--out", str(out)]
    env = {}
    if with_model:
        args += ["--model", str(MODEL)]
        env["ORT_DYLIB_PATH"] = str(ORT_LIB)
    printed = run_bench(binary, *args, env=env)
    assert json.loads(out.read_text()) == printed
    return printed, with_model


def test_floor_stages_are_timed(floor):
    report, _ = floor
    # The feature stage is named for the keyframe set's kind (orb or sift); "solve" is PnP with
    # guided re-matching and the acceptance checks.
    kind = report["photo"]["feature_kind"]
    assert kind in ("orb", "sift")
    for stage in ("decode", "resample_gray", kind, "matching", "matching_one_thread", "solve"):
        s = report["stages_ms"][stage]
        assert s["runs"] == 3 and s["median_ms"] > 0, stage
    assert report["floor_ms"] > 0
    assert report["photo"]["features"] > 100 and report["photo"]["correspondences"] > 50
    assert report["photo"]["pnp"]["solved"]


def test_floor_times_posenet(floor):
    report, with_model = floor
    if not with_model:
        pytest.skip(f"no ONNX Runtime at {ORT_LIB} or no {MODEL}")
    for stage in ("posenet_preprocess", "posenet_inference", "posenet_predict"):
        assert report["stages_ms"][stage]["median_ms"] > 0, stage
    assert report["floor_ms"] > report["stages_ms"]["posenet_inference"]["median_ms"]
