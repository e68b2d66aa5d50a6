"""Viewpoint coverage (``coverage``) on a box room with exact expectations, real BVH ray casts."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bimloc_pipeline.coverage import CoverageConfig, measure, photo_points, share_seen_alike, summarise
from bimloc_pipeline.frames import Intrinsics, WorldFromCamera, rotation_from_yaw_pitch
from bimloc_pipeline.ifcmodel import RayCaster

INTR = Intrinsics.from_hfov(320, 240, 60.0)


def box_room(x1: float, y1: float, z1: float) -> RayCaster:
    """The inside of the box [0, x1] x [0, y1] x [0, z1] as a triangle soup."""
    v = np.array([[x, y, z] for z in (0, z1) for y in (0, y1) for x in (0, x1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return RayCaster(v, np.array(tris))


def view(x: float, y: float, yaw_deg: float, pitch_deg: float = 0.0) -> WorldFromCamera:
    return WorldFromCamera(
        rotation_from_yaw_pitch(math.radians(yaw_deg), math.radians(pitch_deg)), np.array([x, y, 1.5])
    )


@pytest.fixture(scope="module")
def room() -> RayCaster:
    return box_room(10.0, 6.0, 3.0)


def test_a_photo_is_seen_alike_by_its_own_pose_and_not_from_behind(room):
    photo = view(5.0, 3.0, 0.0)  # facing the wall x = 10, 5 m away
    (result,) = measure(
        [("same", photo), ("behind", view(5.0, 3.0, 180.0))], [("p", "R", photo)], INTR, INTR, room
    )
    assert result.best_share == 1.0 and result.best_keyframe == "same" and result.place


def test_scale_angle_and_occlusion_limit_what_counts_as_alike(room):
    cfg = CoverageConfig()
    photo = view(8.5, 3.0, 0.0)  # 1.5 m before the wall x = 10
    points = photo_points(photo, INTR, room, cfg)
    assert len(points) == 24
    # 3 m back (4.5 m from the wall): 3x farther than the photo, beyond max_scale 2
    assert share_seen_alike(points, photo.t, view(5.5, 3.0, 0.0), INTR, room, cfg) == 0.0
    # 1.5 m back (3 m from the wall): 2x, within; it sees every point the photo sees
    assert share_seen_alike(points, photo.t, view(7.0, 3.0, 0.0), INTR, room, cfg) == 1.0
    # beside it, turned 45 deg: viewing rays meet at more than 30 deg on most points
    assert share_seen_alike(points, photo.t, view(8.5, 1.0, 45.0), INTR, room, cfg) < 0.5
    # a wall between them: the same keyframe behind a partition at x = 9 sees nothing
    v, t = room.vertices, room.triangles
    wall = np.array([[9.0, 0.0, 0.0], [9.0, 6.0, 0.0], [9.0, 6.0, 3.0], [9.0, 0.0, 3.0]])
    walled = RayCaster(np.concatenate([v, wall]), np.concatenate([t, [[8, 9, 10], [8, 10, 11]]]))
    far_photo = view(9.5, 3.0, 0.0)
    far_points = photo_points(far_photo, INTR, walled, cfg)
    assert share_seen_alike(far_points, far_photo.t, view(8.5, 3.0, 0.0), INTR, walled, cfg) == 0.0


def test_summary_counts_covered_photos_and_places(room):
    keyframes = [("k", view(5.0, 3.0, 0.0))]
    photos = [("ahead", "R", view(5.5, 3.0, 5.0)), ("away", "R", view(5.0, 3.0, 180.0))]
    results = measure(keyframes, photos, INTR, INTR, room)
    assert [r.best_share >= 0.5 for r in results] == [True, False]
    assert [r.place for r in results] == [True, False]
    s = summarise(results)
    assert s["photos"] == 2 and s["covered"] == 0.5 and s["place_2m_45deg"] == 0.5


def test_on_fzk_haus_corner_views_and_narrow_inner_loops_add_keyframes_and_never_lose_coverage(fzk_model):
    """The ``coverage`` stage on a real model: the extra views of ``corner_distance`` and
    ``inner_fallback_share`` (the defaults) are added beside the loops' (which stay as they
    were), so on the same photos (drawn off the loops alone) no photo's best share can drop."""
    import dataclasses

    from bimloc_pipeline.coverage import run
    from bimloc_pipeline.presets import get_preset

    richer = get_preset("demo")
    loops = dataclasses.replace(
        richer,
        viewpoints=dataclasses.replace(richer.viewpoints, corner_distance=None, inner_fallback_share=None),
    )
    base = run(fzk_model, loops, 40)
    more = run(fzk_model, richer, 40, photos_preset=loops)
    assert base["photos"] == more["photos"] == 40
    assert more["keyframes"] > base["keyframes"]
    assert more["covered"] >= base["covered"] and more["place_2m_45deg"] >= base["place_2m_45deg"]
    assert 0.3 < base["covered"] < 1.0  # a measure that can tell layouts apart


def test_a_query_sets_photos_are_measured_one_row_each_against_a_keyframe_set(fzk_model, tmp_path):
    """``coverage --photos DIR --keyframes DIR``: photos at three of the demo's keyframe poses
    (the demo's camera) are covered by those keyframes, all of their points, and the one turned
    round at the same place is not covered by the keyframe it turned away from."""
    import csv
    import json
    import shutil

    from bimloc_pipeline.coverage import run_photos
    from bimloc_pipeline.presets import get_preset
    from bimloc_pipeline.viewpoints import read_poses_csv

    demo = Path(__file__).resolve().parents[2] / "demo" / "keyframes"
    rows = read_poses_csv(demo / "poses.csv")
    picked = [rows[0], rows[40], rows[200]]
    photos = tmp_path / "photos"
    photos.mkdir()
    shutil.copy(demo / "manifest.json", photos / "manifest.json")
    turned = picked[0].pose.R @ np.diag([-1.0, 1.0, -1.0])  # yaw 180 deg about the camera's y axis
    with open(photos / "poses.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["name", "x", "y", "z", "qw", "qx", "qy", "qz", "space"])
        for name, pose in [(r.name, r.pose) for r in picked] + [
            ("turned", WorldFromCamera(turned, picked[0].pose.t))
        ]:
            w.writerow([name, *pose.t, *pose.quat(), "s"])
    keyframes = tmp_path / "keyframes"
    keyframes.mkdir()
    shutil.copy(demo / "manifest.json", keyframes / "manifest.json")
    with open(keyframes / "poses.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["name", "x", "y", "z", "qw", "qx", "qy", "qz"])
        for r in picked:
            w.writerow([r.name, *r.pose.t, *r.pose.quat()])
    summary = run_photos(fzk_model, get_preset("demo"), photos, keyframes)
    assert summary["keyframes"] == 3 and summary["photos"] == 4
    by_name = {row["name"]: row for row in summary["per_photo"]}
    for r in picked:
        assert by_name[r.name]["best_share"] == 1.0 and by_name[r.name]["best_keyframe"] == r.name
        assert by_name[r.name]["covered"] and by_name[r.name]["median_distance_m"] > 0.3
    assert not by_name["turned"]["covered"] and by_name["turned"]["best_share"] < 0.5
    assert json.loads(json.dumps(summary))["per_photo"] == summary["per_photo"]  # plain JSON types
