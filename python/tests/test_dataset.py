"""Validation refuses what an importer would refuse, and depth that disagrees with poses."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest
from PIL import Image

from bimloc_pipeline.dataset import DatasetError, validate


@pytest.fixture()
def copy(fzk_tiny, tmp_path):
    out, _ = fzk_tiny
    dst = tmp_path / "set"
    shutil.copytree(out, dst, ignore=shutil.ignore_patterns("queries"))
    return dst


def first_name(root):
    with open(root / "poses.csv") as f:
        return next(csv.DictReader(f))["name"]


def test_missing_rgb(copy):
    (copy / "rgb" / f"{first_name(copy)}.png").unlink()
    with pytest.raises(DatasetError, match="rgb image missing"):
        validate(copy)


def test_eight_bit_depth(copy):
    name = first_name(copy)
    Image.new("L", (64, 48)).save(copy / "depth" / f"{name}.png")
    with pytest.raises(DatasetError, match="not 16-bit grey"):
        validate(copy)


def test_wrong_image_size(copy):
    Image.new("RGB", (32, 24)).save(copy / "rgb" / f"{first_name(copy)}.png")
    with pytest.raises(DatasetError, match="manifest says"):
        validate(copy)


def test_non_unit_quaternion_and_duplicate_names(copy):
    lines = (copy / "poses.csv").read_text().splitlines()
    cells = lines[1].split(",")
    cells[4] = "2.0"
    lines[1] = ",".join(cells)
    lines.append(lines[2])
    (copy / "poses.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as e:
        validate(copy)
    text = " ".join(e.value.problems)
    assert "quaternion norm" in text and "duplicate frame name" in text


def test_depth_inconsistent_with_poses(copy):
    for p in (copy / "depth").glob("*.png"):
        d = np.asarray(Image.open(p)).astype(np.float64) * 1.25
        Image.fromarray(np.clip(d, 0, 65535).astype(np.uint16)).save(p)
    with pytest.raises(DatasetError, match="depth disagrees with poses"):
        validate(copy)


def test_poses_in_blender_camera_axes_are_caught(copy):
    """The classic bug: writing a Blender camera's rotation (-Z forward) as the pose."""
    from bimloc_pipeline.frames import BLENDER_FROM_OPENCV_AXES, matrix_from_quat, quat_from_matrix

    lines = (copy / "poses.csv").read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        R = matrix_from_quat([float(c) for c in cells[4:8]]) @ BLENDER_FROM_OPENCV_AXES
        cells[4:8] = [f"{c:.9f}" for c in quat_from_matrix(R)]
        out.append(",".join(cells))
    (copy / "poses.csv").write_text("\n".join(out) + "\n")
    with pytest.raises(DatasetError, match="depth disagrees with poses"):
        validate(copy)


def test_nearby_pairs_need_close_cameras_looking_alike():
    from bimloc_pipeline.dataset import nearby_pairs
    from bimloc_pipeline.frames import WorldFromCamera, rotation_from_yaw_pitch

    def pose(x, yaw_deg):
        return WorldFromCamera(rotation_from_yaw_pitch(np.radians(yaw_deg), 0.0), np.array([x, 0.0, 1.6]))

    poses = [pose(0, 0), pose(1, 30), pose(1.5, 120), pose(5, 0)]
    assert nearby_pairs(poses) == [(0, 1)]
