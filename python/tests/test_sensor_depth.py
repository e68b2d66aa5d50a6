"""Sensor depth in the format: depth maps smaller than their images (same aspect ratio) and
``manifest.depth.sigma_m``, checked by the validator on a synthetic box room (no Blender)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from boxroom import box_depth, box_poses, write_box_set
from PIL import Image

from bimloc_pipeline.dataset import DatasetError, depth_size_fits, reprojection_check, validate
from bimloc_pipeline.frames import Intrinsics


def test_scaled_intrinsics_map_pixel_centres_as_the_format_says():
    intr = Intrinsics.from_hfov(1920, 1440, 60.0)
    d = intr.scaled_to(256, 192)
    s = 256 / 1920
    point = np.array([[0.3, -0.2, 2.0]])
    uv_rgb, uv_d = intr.project(point)[0], d.project(point)[0]
    assert np.allclose(uv_rgb, (uv_d + 0.5) / s - 0.5)
    assert d.cx == pytest.approx(127.5) and d.fx == pytest.approx(intr.fx * s)
    assert intr.scaled_to(1920, 1440) is intr


def test_depth_size_rule():
    assert depth_size_fits(640, 480, 640, 480)
    assert depth_size_fits(256, 192, 1920, 1440)
    assert depth_size_fits(128, 96, 320, 240)
    assert depth_size_fits(200, 151, 800, 600)  # 0.25 and 0.2517: within 1 %
    assert not depth_size_fits(200, 152, 800, 600)  # 0.25 and 0.2533
    assert not depth_size_fits(256, 144, 1920, 1440)  # 16:9 beside 4:3
    assert not depth_size_fits(1280, 960, 640, 480)  # larger
    assert not depth_size_fits(4, 3, 640, 480)  # under 8 x 8


def test_smaller_depth_of_the_same_aspect_validates_and_agrees(tmp_path):
    write_box_set(tmp_path, box_poses(), 64, 48, depth_size=(32, 24))
    report = validate(tmp_path)
    assert report.depth_size == (32, 24) and report.depth_sigma_m == 0.0
    assert report.pairs_checked > 5 and report.depth_agreement > 0.97
    assert report.median_depth_error_m < 0.003


def test_depth_read_at_the_image_size_would_disagree(tmp_path):
    """The check really reads small depth at its own pixels: the same maps read through the
    image's intrinsics (as if full size) disagree."""
    intr = Intrinsics.from_hfov(64, 48, 60.0)
    small = intr.scaled_to(32, 24)
    poses = box_poses()
    da, db = box_depth(poses[0], small), box_depth(poses[1], small)
    right = reprojection_check(da, poses[0], db, poses[1], intr)
    wrong = reprojection_check(da, poses[0], db, poses[1], _as_full())
    assert np.median(np.abs(right[:, 1])) < 0.005
    assert len(wrong) == 0 or np.median(np.abs(wrong[:, 1])) > 0.05


def _as_full() -> Intrinsics:
    """Intrinsics that claim the small map is the image (its own size): the principal point and
    focal length of a 64x48 image applied to 32x24 pixels."""
    full = Intrinsics.from_hfov(64, 48, 60.0)
    return Intrinsics(32, 24, full.fx, full.fy, full.cx, full.cy)


def test_another_aspect_is_refused(tmp_path):
    write_box_set(tmp_path, box_poses(3), 64, 48, depth_size=(32, 20))
    with pytest.raises(DatasetError, match=r"depth is \(32, 20\), the image \(64, 48\)"):
        validate(tmp_path)


def test_larger_depth_is_refused(tmp_path):
    write_box_set(tmp_path, box_poses(3), 64, 48)
    Image.fromarray(np.full((96, 128), 2000, dtype=np.uint16)).save(tmp_path / "depth" / "f000.png")
    with pytest.raises(DatasetError, match="smaller with its aspect ratio"):
        validate(tmp_path)


def test_noisy_sensor_depth_validates_with_its_sigma(tmp_path):
    write_box_set(tmp_path, box_poses(), 64, 48, depth_size=(32, 24), sigma_m=0.08)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["depth"]["sigma_m"] == 0.08
    report = validate(tmp_path)
    assert report.depth_sigma_m == 0.08 and report.depth_agreement > 0.9
    # Without its sigma the same maps fail: 8 cm of noise is more than 2 cm or 1 % (at 2-8 m).
    del manifest["depth"]["sigma_m"]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="depth disagrees with poses"):
        validate(tmp_path)


@pytest.mark.parametrize("bad", [-0.01, 0.6, "0.01", True, None])
def test_bad_sigma_is_refused(tmp_path, bad):
    write_box_set(tmp_path, box_poses(3), 64, 48)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["depth"]["sigma_m"] = bad
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="sigma_m"):
        validate(tmp_path)


def test_the_mesh_check_reads_smaller_noisy_depth(tmp_path):
    """mesh.ply of the box against 32x24 depth maps with 1 cm of noise (needs bpy's BVH)."""
    pytest.importorskip("bpy", reason="the ray caster needs bpy")
    from bimloc_pipeline.ifcmodel import SurfaceMesh, sha256_file
    from bimloc_pipeline.mesh import FILE, add_to_manifest, write_ply

    write_box_set(tmp_path, box_poses(), 64, 48, depth_size=(32, 24), sigma_m=0.01)
    v = np.array([[x, y, z] for x in (0.0, 10.0) for y in (0.0, 8.0) for z in (0.0, 3.0)])
    quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    write_ply(tmp_path / FILE, SurfaceMesh(v, tris, np.ones(len(tris), dtype=np.int64)))
    add_to_manifest(tmp_path, {"file": FILE, "triangles": len(tris), "sha256": sha256_file(tmp_path / FILE)})
    mesh = validate(tmp_path).mesh
    assert mesh["missed"] == 0 and mesh["agreement"] > 0.95
    assert 0.004 < mesh["median_error_m"] < 0.01  # 0.67 sigma


def test_keyframes_without_depth_validate_as_posed_photos(tmp_path):
    """A capture without a depth sensor (posed photos): valid, with a warning that only an append
    into a set with a mesh takes it; frames with depth missing in a set that declares depth are
    still refused."""
    write_box_set(tmp_path, box_poses(), 64, 48)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    (tmp_path / "manifest.json").write_text(json.dumps({k: v for k, v in manifest.items() if k != "depth"}))
    for f in (tmp_path / "depth").iterdir():
        f.unlink()
    report = validate(tmp_path)
    assert report.frames == len(box_poses())
    assert report.pairs_checked == 0
    assert any("posed photos" in w and "mode=append" in w for w in report.warnings), report.warnings
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="depth missing"):
        validate(tmp_path)
