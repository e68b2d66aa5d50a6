"""Frame conversions: quaternions, Blender <-> OpenCV cameras, intrinsics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bimloc_pipeline.frames import (
    Intrinsics,
    WorldFromCamera,
    blender_from_opencv_camera,
    look_rotation,
    matrix_from_quat,
    opencv_from_blender_camera,
    quat_from_matrix,
    rotation_from_yaw_pitch,
)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return matrix_from_quat(q / np.linalg.norm(q))


def test_quaternion_round_trip_100_random_rotations():
    rng = np.random.default_rng(1)
    for _ in range(100):
        R = random_rotation(rng)
        q = quat_from_matrix(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(matrix_from_quat(q), R, atol=1e-12)


def test_dataset_format_example_camera_looks_along_world_x():
    # docs/dataset-format.md's example: looks along world +X, level, image 'down' along world -Z
    R = look_rotation([1.0, 0.0, 0.0])
    np.testing.assert_allclose(quat_from_matrix(R), [0.5, -0.5, 0.5, -0.5], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)  # image right = world -Y
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # image down = world -Z
    np.testing.assert_allclose(rotation_from_yaw_pitch(0.0, 0.0), R, atol=1e-12)


def test_pitch_up_looks_up_and_roll_keeps_the_optical_axis():
    R = rotation_from_yaw_pitch(math.radians(90), math.radians(10))
    np.testing.assert_allclose(
        R[:, 2], [0, math.cos(math.radians(10)), math.sin(math.radians(10))], atol=1e-12
    )
    Rr = rotation_from_yaw_pitch(math.radians(90), math.radians(10), math.radians(5))
    np.testing.assert_allclose(Rr[:, 2], R[:, 2], atol=1e-12)
    assert math.degrees(math.acos(np.clip(Rr[:, 0] @ R[:, 0], -1, 1))) == pytest.approx(5.0)


KNOWN_BLENDER_POSES = [
    # (Blender camera rotation, its OpenCV forward (+z), OpenCV down (+y))
    (np.eye(3), [0, 0, -1], [0, -1, 0]),  # Blender's default: looks down world -Z, image up = +Y
    (  # Euler X 90 deg: Blender's classic front view, looking along +Y, image up = +Z
        np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=float),
        [0, 1, 0],
        [0, 0, -1],
    ),
    (  # Euler X 90 then Z -90: looking along +X, image up = +Z
        np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], dtype=float),
        [1, 0, 0],
        [0, 0, -1],
    ),
]


@pytest.mark.parametrize(("R_bl", "forward", "down"), KNOWN_BLENDER_POSES)
def test_opencv_from_blender_camera_known_poses(R_bl, forward, down):
    m = np.eye(4)
    m[:3, :3] = R_bl
    m[:3, 3] = [1.0, 2.0, 3.0]
    pose = opencv_from_blender_camera(m)
    np.testing.assert_allclose(pose.forward, forward, atol=1e-12)
    np.testing.assert_allclose(pose.R[:, 1], down, atol=1e-12)
    np.testing.assert_allclose(pose.t, [1, 2, 3])
    np.testing.assert_allclose(blender_from_opencv_camera(pose), m, atol=1e-12)


def test_blender_opencv_round_trip_random_and_scaled():
    rng = np.random.default_rng(2)
    for _ in range(50):
        pose = WorldFromCamera(random_rotation(rng), rng.normal(size=3) * 10)
        m = blender_from_opencv_camera(pose)
        back = opencv_from_blender_camera(m)
        np.testing.assert_allclose(back.R, pose.R, atol=1e-12)
        np.testing.assert_allclose(back.t, pose.t, atol=1e-12)
        m_scaled = m.copy()
        m_scaled[:3, :3] *= 2.5  # Blender allows scaled cameras: scale is not rotation
        np.testing.assert_allclose(opencv_from_blender_camera(m_scaled).R, pose.R, atol=1e-12)


def test_conversion_agrees_with_a_real_blender_camera():
    """The bpy camera placed at an OpenCV pose looks along the pose's +z, its image up is -y."""
    from bimloc_pipeline.blender import import_bpy
    from bimloc_pipeline.render import place_camera

    bpy = import_bpy()
    cam = bpy.data.objects.new("test-cam", bpy.data.cameras.new("test-cam"))
    pose = WorldFromCamera(rotation_from_yaw_pitch(0.7, -0.2, 0.1), np.array([3.0, -1.0, 1.6]))
    place_camera(cam, pose)
    mw = np.array(cam.matrix_world)
    np.testing.assert_allclose(mw[:3, :3] @ [0, 0, -1], pose.forward, atol=1e-6)  # Blender looks down -Z
    np.testing.assert_allclose(mw[:3, :3] @ [0, 1, 0], -pose.R[:, 1], atol=1e-6)  # Blender +Y is image up
    back = opencv_from_blender_camera(mw)
    np.testing.assert_allclose(back.R, pose.R, atol=1e-6)
    bpy.data.objects.remove(cam)


def test_world_camera_inverse_and_apply():
    rng = np.random.default_rng(3)
    pose = WorldFromCamera(random_rotation(rng), np.array([1.0, 2.0, 3.0]))
    pts = rng.normal(size=(10, 3))
    np.testing.assert_allclose(pose.inverse().apply(pose.apply(pts)), pts, atol=1e-12)
    np.testing.assert_allclose(pose.inverse().inverse().matrix(), pose.matrix(), atol=1e-12)


def test_intrinsics_from_hfov_follow_opencv_pixel_centres():
    intr = Intrinsics.from_hfov(640, 480, 60.0)
    assert intr.fx == pytest.approx(554.2562584)
    assert (intr.cx, intr.cy) == (319.5, 239.5)
    assert intr.blender_lens(36.0) == pytest.approx(31.17691454)
    # the optical axis hits the image centre, the left image border (u = -0.5) is at hfov/2
    np.testing.assert_allclose(intr.project(np.array([[0.0, 0.0, 2.0]])), [[319.5, 239.5]])
    edge = np.array([[-math.tan(math.radians(30)), 0.0, 1.0]])
    np.testing.assert_allclose(intr.project(edge), [[-0.5, 239.5]], atol=1e-9)
    uv = np.array([[10.0, 20.0], [600.5, 470.25]])
    pts = intr.backproject(uv[:, 0], uv[:, 1], np.array([1.5, 4.0]))
    np.testing.assert_allclose(intr.project(pts), uv, atol=1e-9)
    np.testing.assert_allclose(pts[:, 2], [1.5, 4.0])
