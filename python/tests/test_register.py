"""``register``: a capture in its own frame brought into BIM coordinates through point pairs.

Synthetic ground truth, no Blender: a box-room keyframe set in BIM coordinates (``boxroom``)
is re-expressed in a seeded capture frame; the pairs are room corners in both frames."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from boxroom import ROOM_MAX, ROOM_MIN, box_poses, write_box_set

from bimloc_pipeline.capture import Y_UP_FROM_Z_UP, random_capture_from_bim
from bimloc_pipeline.cli import main
from bimloc_pipeline.frames import WorldFromCamera, rotation_from_yaw_pitch
from bimloc_pipeline.register import (
    CaptureFromBim,
    PointPair,
    Reason,
    RegistrationConfig,
    RegistrationError,
    Up,
    register,
    solve,
    write_pairs,
)
from bimloc_pipeline.viewpoints import read_poses_csv

CORNERS = np.array(
    [[x, y, z] for z in (ROOM_MIN[2], ROOM_MAX[2]) for x in (0.0, 10.0) for y in (0.0, 8.0)], dtype=float
)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return WorldFromCamera.from_quat(np.zeros(3), q / np.linalg.norm(q)).R


def make_capture(root, capture_from_bim: CaptureFromBim):
    """The box set in BIM coordinates (``root/bim``) and the same frames in the capture's frame
    (``root/capture``): poses moved, images and depth the same."""
    poses = box_poses()
    write_box_set(root / "bim", poses)
    write_box_set(root / "capture", [capture_from_bim.pose(p) for p in poses])
    return poses


def pairs_for(capture_from_bim: CaptureFromBim, points=CORNERS, noise=0.0, rng=None) -> list[PointPair]:
    out = []
    for i, p in enumerate(points):
        q = capture_from_bim.apply(p)
        if noise:
            q = q + rng.normal(0.0, noise, 3)
        out.append(PointPair(f"c{i}", q, p))
    return out


def assert_poses_close(out_dir, truth: list[WorldFromCamera], tol: float):
    rows = read_poses_csv(out_dir / "poses.csv")
    assert len(rows) == len(truth)
    for r, t in zip(rows, truth, strict=True):
        assert np.abs(r.pose.t - t.t).max() < tol
        assert np.abs(r.pose.R - t.R).max() < tol


def yaw_capture(seed: int, up: Up) -> CaptureFromBim:
    """A gravity-aligned capture frame: Y up (ARKit) or Z up."""
    T, _, _ = random_capture_from_bim(np.random.default_rng(seed))
    if up is Up.Z:  # drop the axis change
        T = CaptureFromBim(Y_UP_FROM_Z_UP.T @ T.R, Y_UP_FROM_Z_UP.T @ T.t)
    return T


@pytest.mark.parametrize("up", [Up.Y, Up.Z])
def test_two_exact_pairs_of_a_gravity_aligned_capture_give_the_poses_back(tmp_path, up):
    T = yaw_capture(3, up)
    truth = make_capture(tmp_path, T)
    pairs = pairs_for(T, CORNERS[[0, 7]])
    write_pairs(tmp_path / "pairs.csv", pairs)
    summary = register(
        tmp_path / "capture", tmp_path / "pairs.csv", tmp_path / "out", RegistrationConfig(up=up)
    )
    assert_poses_close(tmp_path / "out", truth, 1e-9)
    assert summary["method"] == "yaw-translation" and summary["pairs"] == 2
    assert summary["max_m"] < 1e-9 and summary["scale"] == 1.0
    assert summary["validation"]["depth_agreement"] > 0.95
    bim_from_capture = np.array(summary["bim_from_capture"])
    assert np.abs(bim_from_capture - T.inverse().matrix()).max() < 1e-9
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    entry = manifest["source"]["registration"]
    assert entry["up"] == up.value and entry["pairs"] == 2 and entry["scale"] == 1.0
    assert np.asarray(entry["bim_from_capture"]).shape == (4, 4)
    assert manifest["source"]["test"] == "box room"  # the capture's source is kept


def test_every_other_column_and_file_is_kept(tmp_path):
    T = yaw_capture(4, Up.Y)
    make_capture(tmp_path, T)
    write_pairs(tmp_path / "pairs.csv", pairs_for(T))
    (tmp_path / "capture" / "notes.txt").write_text("not part of the format")
    register(tmp_path / "capture", tmp_path / "pairs.csv", tmp_path / "out")
    with open(tmp_path / "capture" / "poses.csv") as f:
        before = list(csv.reader(f))
    with open(tmp_path / "out" / "poses.csv") as f:
        after = list(csv.reader(f))
    assert after[0] == before[0]
    for a, b in zip(after[1:], before[1:], strict=True):
        assert a[0] == b[0] and a[8:] == b[8:]  # name, fx..cy, space, storey, note
    for sub in ("rgb", "depth"):
        for f in (tmp_path / "capture" / sub).iterdir():
            assert (tmp_path / "out" / sub / f.name).read_bytes() == f.read_bytes()
    assert not (tmp_path / "out" / "notes.txt").exists()


def test_three_pairs_solve_a_full_rotation(tmp_path):
    rng = np.random.default_rng(5)
    T = CaptureFromBim(random_rotation(rng), rng.uniform(-30, 30, 3))
    truth = make_capture(tmp_path, T)
    write_pairs(tmp_path / "pairs.csv", pairs_for(T, CORNERS[[0, 3, 6]]))
    summary = register(
        tmp_path / "capture", tmp_path / "pairs.csv", tmp_path / "out", RegistrationConfig(up=Up.NONE)
    )
    assert summary["method"] == "kabsch-rigid"
    assert_poses_close(tmp_path / "out", truth, 1e-9)


@pytest.mark.parametrize("up", [Up.Y, Up.NONE])
def test_a_similarity_with_allow_scale(tmp_path, up):
    base = yaw_capture(6, Up.Y)
    T = CaptureFromBim(base.R, base.t, 1.0 / 1.2)  # the capture is 1.2 times too small
    truth = make_capture(tmp_path, T)
    write_pairs(tmp_path / "pairs.csv", pairs_for(T))
    with pytest.raises(RegistrationError) as e:
        register(tmp_path / "capture", tmp_path / "pairs.csv", tmp_path / "out", RegistrationConfig(up=up))
    assert e.value.reason is Reason.RESIDUAL_TOO_LARGE and "--allow-scale" in str(e.value)
    assert "scale 1.2000" in str(e.value)
    cfg = RegistrationConfig(up=up, allow_scale=True)
    summary = register(tmp_path / "capture", tmp_path / "pairs.csv", tmp_path / "out", cfg)
    assert summary["scale"] == pytest.approx(1.2, abs=1e-12)
    assert summary["method"] == ("yaw-translation-scale" if up is Up.Y else "umeyama-similarity")
    assert_poses_close(tmp_path / "out", truth, 1e-9)


def test_a_scale_off_by_more_than_5_percent_is_refused_even_when_it_fits():
    T = CaptureFromBim(np.eye(3), np.zeros(3), 1.1)
    small = CORNERS * 0.05  # 50 x 40 x 15 cm: a 10 % scale error moves no point 5 cm
    with pytest.raises(RegistrationError) as e:
        solve(pairs_for(T, small), RegistrationConfig(up=Up.Z, min_spread_m=0.01))
    assert e.value.reason is Reason.SCALE_MISMATCH
    reg = solve(pairs_for(T, small), RegistrationConfig(up=Up.Z, min_spread_m=0.01, allow_scale=True))
    assert reg.bim_from_capture.scale == pytest.approx(1 / 1.1)


def pose_error(a: WorldFromCamera, b: WorldFromCamera) -> tuple[float, float]:
    cos = (np.trace(a.R.T @ b.R) - 1) / 2
    return float(np.linalg.norm(a.t - b.t)), math.degrees(math.acos(min(1.0, cos)))


@pytest.mark.parametrize("up", [Up.Y, Up.NONE])
def test_noisy_pairs_give_the_poses_within_the_expected_error(up):
    """12 corners picked with 1 cm noise per axis, 20 seeded trials: the yaw's error is about
    sigma / (sqrt(n) * 4.3 m of spread) ~ 0.04 deg, a camera's position about sigma / sqrt(n) plus
    that angle times its distance from the points' centre (< 4 m): ~ 5 mm. The worst of the 240
    poses measured 9 mm and 0.06 deg (yaw only) / 0.12 deg (full rotation); the bounds are about
    twice that."""
    sigma = 0.01
    points = np.vstack([CORNERS, [[5.0, 0.0, 0.0], [5.0, 8.0, 3.0], [0.0, 4.0, 3.0], [10.0, 4.0, 0.0]]])
    worst_t = worst_r = 0.0
    for seed in range(20):
        rng = np.random.default_rng([seed, 11])
        T = yaw_capture(seed, Up.Y)
        reg = solve(pairs_for(T, points, sigma, rng), RegistrationConfig(up=up))
        # residuals: 3 sigma^2 per pair less the fit's degrees of freedom
        dof = 4 if up is Up.Y else 6
        assert 0.5 < reg.rms_m / (sigma * math.sqrt(3 * (1 - dof / (3 * len(points))))) < 1.6
        for pose in box_poses(seed=seed):
            t, r = pose_error(reg.bim_from_capture.pose(T.pose(pose)), pose)
            worst_t, worst_r = max(worst_t, t), max(worst_r, r)
    assert worst_t < 0.02
    assert worst_r < (0.2 if up is Up.Y else 0.4)


def run_cli(tmp_path, pairs: list[PointPair], *extra: str) -> int:
    write_pairs(tmp_path / "pairs.csv", pairs)
    args = ["register", str(tmp_path / "capture"), "--pairs", str(tmp_path / "pairs.csv")]
    return main([*args, "--out", str(tmp_path / "out"), *extra])


def no_output_left(tmp_path) -> bool:
    return not (tmp_path / "out").exists() and not [
        p for p in tmp_path.iterdir() if p.name.startswith(".out")
    ]


@pytest.mark.parametrize(
    ("points", "extra", "reason"),
    [
        ([0], [], "too_few_pairs"),
        ([0, 7], ["--up", "none"], "too_few_pairs"),
        ([0, 7, 7], ["--up", "none"], "degenerate_pairs"),  # a point twice: collinear
        ([0, 4], [], "degenerate_pairs"),  # one corner at floor and ceiling: no yaw
    ],
)
def test_the_cli_refuses_too_few_or_degenerate_pairs(tmp_path, capsys, points, extra, reason):
    T = yaw_capture(8, Up.Y)
    make_capture(tmp_path, T)
    assert run_cli(tmp_path, pairs_for(T, CORNERS[points]), *extra) == 1
    assert reason in capsys.readouterr().err
    assert no_output_left(tmp_path)


def test_the_cli_refuses_a_wrong_pair_and_names_it(tmp_path, capsys):
    T = yaw_capture(9, Up.Y)
    make_capture(tmp_path, T)
    pairs = pairs_for(T, CORNERS, 0.005, np.random.default_rng(1))
    pairs[3] = PointPair("wrong-corner", pairs[3].in_capture + np.array([0.4, 0.0, 0.0]), pairs[3].in_bim)
    assert run_cli(tmp_path, pairs) == 1
    err = capsys.readouterr().err
    assert "residual_too_large" in err and "'wrong-corner'" in err
    assert no_output_left(tmp_path)
    assert run_cli(tmp_path, pairs, "--max-residual-m", "1.0") == 0  # a looser limit takes it
    summary = json.loads(capsys.readouterr().out)
    worst = max(summary["residuals"], key=lambda r: r["residual_m"])
    assert worst["name"] == "wrong-corner" and summary["max_m"] == worst["residual_m"]


def test_the_cli_keeps_an_existing_output_unless_overwrite(tmp_path, capsys):
    T = yaw_capture(10, Up.Y)
    truth = make_capture(tmp_path, T)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("mine")
    assert run_cli(tmp_path, pairs_for(T)) == 1
    assert "output_exists" in capsys.readouterr().err
    assert (tmp_path / "out" / "keep.txt").read_text() == "mine"
    assert run_cli(tmp_path, pairs_for(T), "--overwrite") == 0
    assert not (tmp_path / "out" / "keep.txt").exists()
    assert_poses_close(tmp_path / "out", truth, 1e-9)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_compare_to_reports_the_error_against_true_poses(tmp_path, capsys):
    T = yaw_capture(12, Up.Y)
    make_capture(tmp_path, T)
    compare = ["--compare-to", str(tmp_path / "bim" / "poses.csv")]
    assert run_cli(tmp_path, pairs_for(T, CORNERS, 0.01, np.random.default_rng(2)), *compare) == 0
    cmp = json.loads(capsys.readouterr().out)["compared_to"]
    assert cmp["frames"] == 12 and 0 < cmp["position_m"]["max"] < 0.02 and cmp["angle_deg"]["max"] < 0.2


def test_the_capture_frame_is_arkit_like():
    for seed in range(10):
        T, yaw, offset = random_capture_from_bim(np.random.default_rng(seed))
        assert np.allclose(T.R @ T.R.T, np.eye(3)) and np.linalg.det(T.R) == pytest.approx(1.0)
        assert np.allclose(T.R @ [0, 0, 1], [0, 1, 0])  # BIM up is the capture's +Y
        assert 5.0 <= np.linalg.norm(offset) <= 50.0
        assert np.allclose(T.apply(np.zeros(3)), Y_UP_FROM_Z_UP @ offset)
        # a level camera's image "down" (camera +y, BIM -Z) is the capture's -Y
        level = WorldFromCamera(rotation_from_yaw_pitch(0.3, 0.0), np.zeros(3))
        assert np.allclose(T.pose(level).R[:, 1], [0, -1, 0])
        assert -180 <= yaw <= 180
