"""``capture-sim`` without rendering: a phone's depth from a rendered one, the capture's look,
the pairs, and the pairs through ``register``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from shapely.geometry import Polygon

from bimloc_pipeline.capture import (
    add_depth_noise,
    block_median,
    degrade_depth,
    depth_render_size,
    punch_holes,
    random_capture_from_bim,
    room_corners,
    simulate_pairs,
)
from bimloc_pipeline.frames import Intrinsics
from bimloc_pipeline.presets import get_preset
from bimloc_pipeline.queries import query_look
from bimloc_pipeline.register import RegistrationConfig, solve
from bimloc_pipeline.render import SceneLook, element_looks, keyframe_look
from bimloc_pipeline.rooms import Room


def plane(h: int, w: int) -> np.ndarray:
    """A tilted plane's depth, linear in the pixel coordinates (2 to about 3.5 m)."""
    v, u = np.mgrid[0:h, 0:w]
    return 2.0 + 0.004 * u + 0.003 * v


def test_block_median_takes_each_blocks_centre_on_a_plane():
    depth = plane(288, 384)
    small = block_median(depth, 128)
    assert small.shape == (96, 128)
    # the median of a 3x3 block of a linear ramp is its centre pixel
    assert np.allclose(small, depth[1::3, 1::3])


def test_block_median_ignores_invalid_pixels_and_needs_half_valid():
    depth = np.full((6, 6), 2.0)
    depth[0:3, 0:3] = [[0, 0, 0], [0, 1.0, 3.0], [5.0, 7.0, 9.0]]  # 5 of 9 valid: median 5
    depth[0:3, 3:6] = [[0, 0, 0], [0, 0, 4.0], [4.0, 4.0, 4.0]]  # 4 of 9: none
    small = block_median(depth, 2)
    assert small[0, 0] == 5.0 and small[0, 1] == 0.0 and (small[1] == 2.0).all()
    with pytest.raises(ValueError, match="whole number of blocks"):
        block_median(np.ones((240, 320)), 128)


def test_noise_has_the_asked_sigma_and_keeps_holes():
    depth = np.full((192, 256), 3.0)
    depth[:10] = 0.0
    noisy = add_depth_noise(depth, 0.01, np.random.default_rng(0))
    valid = noisy[10:] - 3.0
    assert abs(valid.std() - 0.01) < 0.0003 and abs(valid.mean()) < 0.0003
    assert (noisy[:10] == 0).all()


@pytest.mark.parametrize("fraction", [0.05, 0.2])
def test_holes_zero_the_asked_fraction_in_blobs(fraction):
    depth = np.full((96, 128), 3.0)
    out = punch_holes(depth, fraction, np.random.default_rng(1), max_radius=2.5)
    holes = out == 0
    assert holes.sum() == round(fraction * depth.size)
    assert (out[~holes] == 3.0).all()
    # blobs, not salt: most hole pixels have a hole beside them
    pad = np.pad(holes, 1)
    neighbour = pad[:-2, 1:-1] | pad[2:, 1:-1] | pad[1:-1, :-2] | pad[1:-1, 2:]
    assert (neighbour & holes).sum() > 0.85 * holes.sum()


def test_degrade_depth_end_to_end_is_seeded():
    depth = plane(288, 384)
    a = degrade_depth(depth, 128, 0.01, 0.05, np.random.default_rng([0, 3, 9]))
    b = degrade_depth(depth, 128, 0.01, 0.05, np.random.default_rng([0, 3, 9]))
    assert np.array_equal(a, b) and a.shape == (96, 128)
    valid = a > 0
    assert abs(1 - valid.mean() - 0.05) < 1e-3
    err = a[valid] - depth[1::3, 1::3][valid]
    assert abs(err.std() - 0.01) < 0.001


def test_depth_render_size():
    intr = Intrinsics.from_hfov(320, 240, 60.0)
    assert depth_render_size(intr, 128) == (96, 3)
    assert depth_render_size(intr, 100) == (75, 4)
    assert depth_render_size(intr, 320) == (240, 1)
    with pytest.raises(ValueError, match="whole depth height"):
        depth_render_size(intr, 130)
    with pytest.raises(ValueError, match="between 8"):
        depth_render_size(intr, 640)


def test_the_capture_look_is_the_keyframes_tints_on_the_retextured_queries_patterns():
    preset = get_preset("demo")
    n = 300
    capture = element_looks(n, SceneLook(seed=preset.seed, pattern_seed=7, keyframe_tints=True))
    keyframes = element_looks(n, keyframe_look(preset))
    queries = dataclasses.replace(preset.queries, texture_seed=7)
    retextured = element_looks(n, query_look(preset.with_overrides(queries=queries)))
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(capture, keyframes, strict=True))
    assert [s for s, _ in capture] == [s for s, _ in retextured]
    assert sum(a != b for (a, _), (b, _) in zip(capture, keyframes, strict=True)) == n


def rooms() -> list[Room]:
    def room(number, ring, z0, z1):
        return Room(number, number, "EG", z0, z0, z1, Polygon(ring), "", "room")

    return [
        room("1", [(0, 0), (5, 0), (5, 4), (0, 4)], 0.0, 2.5),
        room("2", [(5.2, 0), (9, 0), (9, 4), (7, 6), (5.2, 4)], 0.0, 2.5),
        room("3", [(0, 0), (9, 0), (9, 6), (0, 6)], 2.7, 5.5),
    ]


def test_pairs_are_room_corners_through_the_capture_frame():
    corners = room_corners(rooms())
    assert len(corners) == 2 * (4 + 5 + 4)
    assert ("2-c3-ceiling", (7.0, 6.0, 2.5)) in [(n, tuple(p)) for n, p in corners]
    T, _, _ = random_capture_from_bim(np.random.default_rng(1))
    exact = simulate_pairs(rooms(), T, 12, 0.0, np.random.default_rng(2))
    assert len({p.name for p in exact}) == 12
    for p in exact:
        assert np.allclose(T.apply(p.in_bim), p.in_capture)
    noisy = simulate_pairs(rooms(), T, 26, 0.01, np.random.default_rng(2))
    d = np.array([p.in_capture - T.apply(p.in_bim) for p in noisy])
    assert 0.005 < d.std() < 0.015
    with pytest.raises(ValueError, match="fewer than"):
        simulate_pairs(rooms(), T, 27, 0.0, np.random.default_rng(2))


def test_register_recovers_the_simulated_truth():
    T, _, _ = random_capture_from_bim(np.random.default_rng(4))
    reg = solve(simulate_pairs(rooms(), T, 12, 0.0, np.random.default_rng(5)), RegistrationConfig())
    assert np.abs(reg.bim_from_capture.matrix() - T.inverse().matrix()).max() < 1e-9
    reg = solve(simulate_pairs(rooms(), T, 12, 0.01, np.random.default_rng(5)), RegistrationConfig())
    assert reg.max_m < 0.05 and reg.rms_m < 0.03
