"""The peer (bench/peer/localize.py and run.py) on the committed demo, without any service:
keyframe images sent as photos with a seeded prior 0.3 m / 10 deg off refine to their own pose
with either feature kind, and run.py reports bench/accuracy's summary."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "demo"
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "bench" / "peer"))
import localize as peer  # noqa: E402  bench/peer/localize.py
from harness import pose_error, read_controls, seeded_prior  # noqa: E402

TRUTH_M, TRUTH_DEG = 0.05, 1.0


def _subset(tmp_path, every):
    """Every ``every``-th demo keyframe as a dataset of its own (links to the files): SIFT on all
    288 takes half a minute on a loaded 2-core machine."""
    out = tmp_path / "keyframes"
    (out / "rgb").mkdir(parents=True)
    (out / "depth").mkdir()
    (out / "manifest.json").write_bytes((DEMO / "keyframes" / "manifest.json").read_bytes())
    with open(DEMO / "keyframes" / "poses.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)[::every]
        fields = reader.fieldnames
    with open(out / "poses.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    for row in rows:
        image = next((DEMO / "keyframes" / "rgb").glob(f"{row['name']}.*"))
        os.symlink(image, out / "rgb" / image.name)
        os.symlink(DEMO / "keyframes" / "depth" / f"{row['name']}.png", out / "depth" / f"{row['name']}.png")
    return out


@pytest.mark.parametrize("kind", ["orb", "sift"])
def test_keyframe_photos_refine_to_their_own_pose(tmp_path, kind):
    keyframes = DEMO / "keyframes" if kind == "orb" else _subset(tmp_path, 8)
    photos = read_controls(keyframes, 3)
    assert len(photos) == 3
    for photo in photos:
        prior = seeded_prior(photo["truth"], photo["name"], 0.3, 10.0, 0)
        answer = peer.localize(keyframes, photo["image"].read_bytes(), photo["intrinsics"], prior, kind=kind)
        assert answer["refined"], (kind, photo["name"], answer["reason"], answer["inliers"])
        assert answer["inliers"] >= peer.MIN_INLIERS
        dp, dr = pose_error(answer, photo["truth"])
        assert dp < TRUTH_M and dr < TRUTH_DEG, f"{kind} {photo['name']}: {dp:.3f} m, {dr:.2f} deg off"
        assert set(answer["timings_ms"]) >= {"decode", "features", "matching", "pnp", "total"}


def _capture_like(tmp_path, every, offset):
    """Every ``every``-th demo keyframe from ``offset``, renamed ``cap_*``, its depth a quarter
    of the image's size (nearest pixel centre, as a phone's): what --append adds."""
    import cv2

    out = tmp_path / "capture"
    (out / "rgb").mkdir(parents=True)
    (out / "depth").mkdir()
    manifest = json.loads((DEMO / "keyframes" / "manifest.json").read_text())
    with open(DEMO / "keyframes" / "poses.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)[offset::every]
        fields = reader.fieldnames
    for row in rows:
        image = next((DEMO / "keyframes" / "rgb").glob(f"{row['name']}.*"))
        depth = cv2.imread(str(DEMO / "keyframes" / "depth" / f"{row['name']}.png"), cv2.IMREAD_UNCHANGED)
        h, w = depth.shape
        small = depth[2::4, 2::4][: h // 4, : w // 4]
        row["name"] = f"cap_{row['name']}"
        os.symlink(image, out / "rgb" / f"{row['name']}{image.suffix}")
        cv2.imwrite(str(out / "depth" / f"{row['name']}.png"), small)
    with open(out / "poses.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def test_an_appended_capture_with_smaller_depth_lifts_the_points_full_depth_does(tmp_path):
    keyframes = peer.KeyframeSet(DEMO / "keyframes", "orb")
    before = len(keyframes.keyframes)
    capture = _capture_like(tmp_path, 40, 3)
    keyframes.extend(capture)
    assert len(keyframes.keyframes) == before + len(list((capture / "rgb").iterdir()))
    assert keyframes.positions.shape == (len(keyframes.keyframes), 3)
    # Each keyframe's 3D points from the quarter-size depth lie within 5 cm of the full-size
    # depth's (the nearest depth pixel centre, not the pixel of the same index).
    by_name = {k.name: k for k in keyframes.keyframes}
    for k in keyframes.keyframes[before:]:
        original = by_name[k.name.removeprefix("cap_")]
        assert len(k.points) > 0.5 * len(original.points)
        d = np.linalg.norm(k.points[:, None, :] - original.points[None, :, :], axis=2).min(axis=1)
        assert np.median(d) < 0.05, (k.name, float(np.median(d)))


def test_a_photo_of_noise_is_not_refined():
    """Noise matches nothing consistently: the answer is the prior, unrefined, with a reason."""
    photo = read_controls(DEMO / "keyframes", 1)[0]
    noise = np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8)
    prior = seeded_prior(photo["truth"], photo["name"], 0.3, 10.0, 0)
    answer = peer.localize(DEMO / "keyframes", noise, photo["intrinsics"], prior)
    assert not answer["refined"] and answer["reason"] in ("too_few_matches", "too_few_inliers")
    assert answer["pose"] == prior


def test_the_photo_is_resampled_to_the_keyframes_focal_length():
    photo = read_controls(DEMO / "keyframes", 1)[0]
    gray = peer.decode(photo["image"].read_bytes())
    k = photo["intrinsics"]
    half = {"fx": k["fx"] * 2, "fy": k["fy"] * 2, "cx": k["cx"], "cy": k["cy"]}
    out, scaled, s = peer.resample(gray, half, k["fx"])
    assert s == pytest.approx(0.5)
    assert out.shape == (gray.shape[0] // 2, gray.shape[1] // 2)
    assert scaled["fx"] == pytest.approx(k["fx"]) and scaled["cx"] == pytest.approx((k["cx"] + 0.5) / 2 - 0.5)


def test_run_reports_the_accuracy_summary(tmp_path):
    out = tmp_path / "peer.json"
    done = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "peer" / "run.py"),
            "--keyframes", str(DEMO / "keyframes"),
            "--queries", str(DEMO / "queries"),
            "--prior-m", "0.5",
            "--prior-deg", "10",
            "--features", "orb",
            "--limit", "3",
            "--out", str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(out.read_text())
    assert result["queries"]["count"] == 3 == len(result["queries_detail"])
    assert result["prior"] == {"metres": 0.5, "degrees": 10.0, "seed": 0} and result["features"] == "orb"
    assert result["coarse"]["median_m"] == pytest.approx(0.5) and result["coarse"][
        "median_deg"
    ] == pytest.approx(10)
    assert set(result["answer"]["recall"]) == {"0.05m_5deg", "0.25m_2deg", "1m_10deg"}
    refined = [q for q in result["queries_detail"] if q["refined"]]
    assert result["refined_share"] == len(refined) / 3
    assert result["false_accepts"]["count"] == sum(
        1 for q in refined if q["error_m"] > 0.25 or q["error_deg"] > 5.0
    )
    assert set(result["timings_ms_median"]) == {"decode_features", "matching", "pnp", "total"}
    assert len(result["machine"]["load_avg"]) == 3 and result["machine"]["nproc"] >= 1
    assert "false accepts" in done.stdout


def test_without_a_prior_every_keyframe_is_matched(tmp_path):
    """No prior: the keyframes with the most ratio-test matches of the whole set are the ones
    used, so a keyframe sent as the photo refines to its own pose and was ranked first itself."""
    keyframes = _subset(tmp_path, 8)
    photo = read_controls(keyframes, 1)[0]
    answer = peer.localize(keyframes, photo["image"].read_bytes(), photo["intrinsics"], None, kind="sift")
    assert answer["coarse_source"] == "exhaustive"
    assert answer["keyframes"][0]["name"] == photo["name"], answer["keyframes"]
    assert answer["refined"], (answer["reason"], answer["inliers"])
    dp, dr = pose_error(answer, photo["truth"])
    assert dp < TRUTH_M and dr < TRUTH_DEG
    assert pose_error({"pose": answer["coarse_pose"]}, photo["truth"]) == pytest.approx((0.0, 0.0), abs=1e-6)
