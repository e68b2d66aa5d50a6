"""The viewpoint algorithm on simple footprints, with exact expectations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from shapely.geometry import Point, Polygon, box

from bimloc_pipeline.presets import ViewpointConfig
from bimloc_pipeline.rooms import Room
from bimloc_pipeline.viewpoints import (
    PolygonObstacles,
    corner_positions,
    generate,
    inner_loops,
    inradius,
    inward_loops,
    read_poses_csv,
    walk_loop,
    write_poses_csv,
)


def loops_only(**kwargs) -> ViewpointConfig:
    """The layout of wall and inner loops, without the added corner views and narrow rooms'
    inner loops (their own tests below)."""
    return ViewpointConfig(corner_distance=None, inner_fallback_share=None, **kwargs)


CFG = loops_only(offset=0.5, spacing=1.0, height=1.6, orientations=5, yaw_spread_deg=90.0, pitch_deg=10.0)


def room(
    number: str, footprint: Polygon, elevation: float = 0.0, storey: str = "EG", kind: str = "room"
) -> Room:
    return Room(
        number,
        f"Room {number}",
        storey,
        elevation,
        elevation,
        elevation + 2.5,
        footprint,
        f"gid{number}",
        kind,
    )


def positions(views):
    seen = {}
    for v in views:
        seen.setdefault((v.path, v.position), v.pose.t[:2])
    return np.array(list(seen.values()))


SQUARE_PATH = [
    (0.5, 0.5), (1.5, 0.5), (2.5, 0.5), (3.5, 0.5), (3.5, 1.5), (3.5, 2.5),
    (3.5, 3.5), (2.5, 3.5), (1.5, 3.5), (0.5, 3.5), (0.5, 2.5), (0.5, 1.5),
]  # fmt: skip


def test_square_offset_spacing_and_walk_order():
    views = generate([room("A", box(0, 0, 4, 4))], CFG)
    np.testing.assert_allclose(positions(views), SQUARE_PATH, atol=1e-12)
    assert len(views) == 12 * 5
    assert all(v.pose.t[2] == pytest.approx(1.6) for v in views)
    assert [v.index for v in views] == list(range(60))
    assert {v.path for v in views} == {0}


def test_square_orientations_spread_around_the_inward_normal():
    views = generate([room("A", box(0, 0, 4, 4))], CFG)
    first = views[:5]  # position (0.5, 0.5): walking +x, the room is on the left (+y)
    assert [v.orientation for v in first] == [0, 1, 2, 3, 4]
    assert [round(v.yaw_deg, 9) for v in first] == [0.0, 45.0, 90.0, 135.0, 180.0 - 360.0]
    assert [v.pitch_deg for v in first] == [0.0, 10.0, -10.0, 0.0, 10.0]
    np.testing.assert_allclose(first[0].pose.quat(), [0.5, -0.5, 0.5, -0.5], atol=1e-9)  # along the path, +x
    np.testing.assert_allclose(first[2].pose.forward[:2] / np.cos(np.radians(10)), [0, 1], atol=1e-9)
    fifth = views[20:25]  # position 4 = (3.5, 1.5): walking +y, inward is -x
    assert [round(v.yaw_deg, 9) for v in fifth] == [90.0, 135.0, -180.0, -135.0, -90.0]
    assert [v.pitch_deg for v in fifth] == [10.0, -10.0, 0.0, 10.0, -10.0]  # cycle shifted by the position
    for v in views:
        assert abs(np.linalg.norm(v.pose.quat()) - 1) < 1e-12
        assert v.pose.R[:, 0][2] == pytest.approx(0.0, abs=1e-12)  # no roll: image x stays level


@pytest.mark.parametrize(("spacing", "count"), [(1.0, 12), (0.8, 15), (0.7, 18), (5.0, 3), (100.0, 1)])
def test_spacing_is_even_and_never_exceeded(spacing, count):
    loop = inward_loops(box(0, 0, 4, 4), 0.5)[0]
    walk = walk_loop(loop, spacing)
    assert len(walk) == count
    ring = Polygon(loop).exterior
    s = np.array([ring.project(Point(p.xy)) for p in walk])
    arcs = np.diff(np.append(s, s[0])) % ring.length
    np.testing.assert_allclose(arcs if count > 1 else [12.0], 12.0 / count, atol=1e-9)
    assert 12.0 / count <= spacing + 1e-12


def test_l_shape_keeps_the_offset_at_the_reflex_corner():
    footprint = Polygon([(0, 0), (6, 0), (6, 2), (2, 2), (2, 6), (0, 6)])
    views = generate([room("L", footprint)], CFG)
    pos = positions(views)
    assert len(pos) == 20  # offset outline: 5 + 1 + 4 + 4 + 1 + 5 = 20 m
    for corner in [(0.5, 0.5), (5.5, 0.5), (5.5, 1.5), (1.5, 1.5), (1.5, 5.5), (0.5, 5.5)]:
        assert np.min(np.linalg.norm(pos - corner, axis=1)) < 1e-9
    dist = [footprint.exterior.distance(Point(p)) for p in pos]
    assert min(dist) == pytest.approx(0.5)
    assert all(footprint.contains(Point(p)) for p in pos)
    assert Point(1.5, 1.5).distance(Point(2, 2)) > 0.5  # the reflex vertex stays farther than the offset


def test_corridor_walks_both_sides_looking_across():
    views = generate([room("F", box(0, 0, 10, 2), kind="corridor")], CFG)
    pos = positions(views)
    assert len(pos) == 20  # 9 x 1 m offset outline
    assert set(np.round(pos[:, 1], 9)) == {0.5, 1.5}
    middle = [v for v in views if v.orientation == 2]  # the inward normal
    for v in middle:
        y = v.pose.t[1]
        if 0.6 < v.pose.t[0] < 9.4:
            assert np.sign(v.pose.forward[1]) == (1 if y < 1 else -1)


def test_narrow_corridor_falls_back_to_half_the_offset_then_to_one_position():
    views = generate([room("N", box(0, 0, 10, 0.8))], CFG)
    pos = positions(views)
    assert len(pos) == 20  # 9.5 x 0.3 m outline (offset 0.25), 19.6 m -> 20 positions
    assert set(np.round(pos[:, 1], 9)) == {0.25, 0.55}
    tiny = generate([room("T", box(0, 0, 3, 0.4))], CFG)
    assert len(tiny) == 5 and len(positions(tiny)) == 1
    assert sorted(round(v.yaw_deg) for v in tiny) == [-126, -54, 18, 90, 162]  # the full circle from +y


def test_a_blocked_position_steps_inward_until_it_is_clear():
    column = Point(2.5, 0.5).buffer(0.1)
    views = generate([room("A", box(0, 0, 4, 4))], CFG, PolygonObstacles([column], radius=0.3))
    pos = positions(views)
    assert len(pos) == 12
    np.testing.assert_allclose(pos[2], [2.5, 1.0])  # 0.5 m in: the first 0.25 m step clear of the column
    assert [v.position for v in views[::5]] == list(range(12))


def test_clearance_removes_positions_that_cannot_step_clear():
    wall = box(2.0, 0.0, 3.0, 4.0)  # a block across the whole room: no inward step frees (2.5, y)
    views = generate([room("A", box(0, 0, 4, 4))], CFG, PolygonObstacles([wall], radius=0.3))
    pos = positions(views)
    assert len(pos) == 10  # (2.5, 0.5) and (2.5, 3.5) gone; (1.5, y) is 0.5 m from the block, free
    assert np.min(np.abs(pos[:, 0] - 2.5)) >= 1.0
    no_shift = generate(
        [room("A", box(0, 0, 4, 4))],
        dataclasses.replace(CFG, shift_step=0.0),
        PolygonObstacles([Point(2.5, 0.5).buffer(0.1)], radius=0.3),
    )
    assert len(positions(no_shift)) == 11  # without shifting the blocked position is dropped
    assert [v.position for v in no_shift[::5]] == list(range(11))  # positions renumbered along the path


def test_a_shifted_position_never_lands_on_one_already_kept():
    # everything within 1.2 m of the south wall is blocked: the south side's positions step to
    # y = 1.25; (0.5, 1.25) would crowd the west side's free (0.5, 1.5) and is dropped, the corner
    # (3.5, 0.5) steps west along the blocked strip and is dropped, (1.5|2.5, 1.25) are kept
    low = box(0.0, 0.0, 4.0, 0.9)
    views = generate([room("A", box(0, 0, 4, 4))], CFG, PolygonObstacles([low], radius=0.3))
    pos = positions(views)
    south = pos[np.isclose(pos[:, 1], 1.25)]
    np.testing.assert_allclose(sorted(south[:, 0]), [1.5, 2.5])
    for i in range(len(pos)):
        others = np.delete(pos, i, axis=0)
        assert np.min(np.linalg.norm(others - pos[i], axis=1)) >= 0.5 - 1e-9


def test_a_large_room_gets_an_inner_loop_facing_the_walls():
    views = generate([room("H", box(0, 0, 8, 6))], loops_only(orientations=1, pitch_deg=0.0))
    outer = [v for v in views if min(v.pose.t[0], 8 - v.pose.t[0], v.pose.t[1], 6 - v.pose.t[1]) < 1.0]
    inner = [v for v in views if v not in outer]
    assert len(outer) == 24  # the 7 x 5 m wall loop, every <= 1 m
    assert len(inner) == 8  # the 3 x 1 m loop 2.5 m in
    for v in inner:
        x, y = v.pose.t[:2]
        assert 2.5 - 1e-9 <= x <= 5.5 + 1e-9 and 2.5 - 1e-9 <= y <= 3.5 + 1e-9
        # facing outward: the view's direction takes it nearer the walls
        ahead = v.pose.t[:2] + 0.5 * v.pose.forward[:2] / np.linalg.norm(v.pose.forward[:2])
        assert min(ahead[0], 8 - ahead[0], ahead[1], 6 - ahead[1]) < min(x, 8 - x, y, 6 - y)
    assert [v.index for v in views] == list(range(len(views)))  # walked after the wall loop
    assert views.index(inner[0]) == len(outer)
    wall_loop_only = loops_only(orientations=1, inner_offset=None)
    assert len(generate([room("H", box(0, 0, 8, 6))], wall_loop_only)) == 24
    no_room_for_it = generate([room("S", box(0, 0, 5, 5))], loops_only(orientations=1))
    assert len(no_room_for_it) == 16


def test_corner_views_look_into_each_convex_corner_from_their_distance():
    l_shape = Polygon([(0, 0), (6, 0), (6, 3), (3, 3), (3, 6), (0, 6)])  # five convex corners, one reflex
    corners = corner_positions(l_shape, 1.0)
    assert len(corners) == 5
    expected = {
        (1.0, 1.0): (0, 0),
        (5.0, 1.0): (6, 0),
        (5.0, 2.0): (6, 3),
        (2.0, 5.0): (3, 6),
        (1.0, 5.0): (0, 6),
    }
    for p in corners:
        xy = tuple(np.round(p.xy, 9))
        assert xy in expected
        corner = np.array(expected[xy], dtype=float)
        to_corner = (corner - p.xy) / np.linalg.norm(corner - p.xy)
        np.testing.assert_allclose(-p.inward, to_corner, atol=1e-9)  # faces the corner
        assert p.corner
    # an obtuse bend (a wall kinked by 20 deg) is no corner
    kinked = Polygon([(0, 0), (4, 0), (8, 1.4559), (8, 6), (0, 6)])
    assert len(corner_positions(kinked, 1.0)) == 4
    assert corner_positions(l_shape, None) == []


def test_generate_gives_each_corner_one_view_at_the_corner_pitch():
    cfg = ViewpointConfig(orientations=3, inner_offset=None, corner_distance=1.0, corner_pitch_deg=5.0)
    views = generate([room("A", box(0, 0, 4, 4))], cfg)
    wall = [v for v in views if min(v.pose.t[0], 4 - v.pose.t[0], v.pose.t[1], 4 - v.pose.t[1]) < 0.75]
    corner = [v for v in views if v not in wall]
    assert len(wall) == 12 * 3 and len(corner) == 4
    assert len({v.position for v in corner}) == 4  # one view per position
    for v in corner:
        x, y = v.pose.t[:2]
        assert {round(x, 9), round(y, 9)} <= {1.0, 3.0}
        forward = v.pose.forward
        assert math.degrees(math.asin(forward[2])) == pytest.approx(5.0)
        heading = forward[:2] / np.linalg.norm(forward[:2])
        nearest = np.array([0.0 if x < 2 else 4.0, 0.0 if y < 2 else 4.0])
        np.testing.assert_allclose(
            heading, (nearest - v.pose.t[:2]) / np.linalg.norm(nearest - v.pose.t[:2]), atol=1e-9
        )


def test_a_room_too_narrow_for_the_inner_loop_gets_one_at_a_share_of_its_inradius():
    narrow = box(0, 0, 4, 7)  # inradius 2: no loop 2.5 m in
    assert inradius(narrow) == pytest.approx(2.0, abs=0.01)
    assert inner_loops(narrow, 2.5) == []
    (loop,) = inner_loops(narrow, 2.5, fallback_share=0.7, wall_offset=0.5)  # 1.4 m in
    np.testing.assert_allclose(loop.min(axis=0), [1.4, 1.4], atol=0.01)
    np.testing.assert_allclose(loop.max(axis=0), [2.6, 5.6], atol=0.01)
    # a room whose fallback loop would stand within half a metre of the wall loop gets none
    assert inner_loops(box(0, 0, 2.4, 7), 2.5, fallback_share=0.7, wall_offset=0.5) == []
    views = generate([room("N", narrow)], ViewpointConfig(orientations=1, inner_fallback_share=0.7))
    outward = [v for v in views if 1.3 < v.pose.t[0] < 2.7 and 1.3 < v.pose.t[1] < 5.7]
    assert len(outward) == 11  # the 1.2 x 4.2 m loop (10.8 m), every <= 1 m
    for v in outward:  # facing the walls
        ahead = v.pose.t[:2] + 0.5 * v.pose.forward[:2] / np.linalg.norm(v.pose.forward[:2])
        x, y = v.pose.t[:2]
        assert min(ahead[0], 4 - ahead[0], ahead[1], 7 - ahead[1]) < min(x, 4 - x, y, 7 - y)


@pytest.mark.parametrize(("k", "yaws"), [(1, [0.0]), (2, [-90.0, 90.0]), (3, [-90.0, 0.0, 90.0])])
def test_orientation_counts(k, yaws):
    cfg = loops_only(orientations=k)
    views = generate([room("A", box(0, 0, 4, 4))], cfg)
    assert len(views) == 12 * k
    heading = 90.0  # first position's inward normal
    assert [round((v.yaw_deg - heading + 180) % 360 - 180, 9) for v in views[:k]] == yaws


def test_path_order_room_by_room_and_per_storey():
    a, b, c = box(0, 0, 4, 4), box(4.2, 0, 8.2, 4), box(8.4, 0, 12.4, 4)
    up = box(0, 0, 4, 4)
    rooms = [
        room("C", c),
        room("U", up, elevation=3.0, storey="OG"),
        room("A", a),
        room("B", b, kind="corridor"),
    ]
    views = generate(rooms, CFG)
    order = []
    for v in views:
        if not order or order[-1] != (v.path, v.space):
            order.append((v.path, v.space))
    assert order == [(0, "A"), (0, "B"), (0, "C"), (1, "U")]
    ground = [v for v in views if v.path == 0]
    assert [v.index for v in ground] == list(range(len(ground)))
    upper = [v for v in views if v.path == 1]
    assert upper[0].index == 0 and upper[0].pose.t[2] == pytest.approx(4.6)
    # B is entered at its offset-outline vertex nearest to where A's walk ended, (0.5, 1.5)
    first_b = next(v for v in views if v.space == "B")
    np.testing.assert_allclose(first_b.pose.t[:2], [4.7, 0.5])
    assert first_b.name == "k00_B_p0012_o0"
    assert len({v.name for v in views}) == len(views)


def test_max_positions_truncates_the_path():
    views = generate([room("A", box(0, 0, 4, 4))], loops_only(max_positions=4, orientations=3))
    assert len(views) == 12


def test_poses_csv_round_trip(tmp_path):
    views = generate([room("A", box(0, 0, 4, 4))], CFG)
    write_poses_csv(views, tmp_path / "poses.csv")
    header = (tmp_path / "poses.csv").read_text().splitlines()[0]
    assert header.startswith("name,x,y,z,qw,qx,qy,qz,space,storey,path,index")
    rows = read_poses_csv(tmp_path / "poses.csv")
    assert [r.name for r in rows] == [v.name for v in views]
    for r, v in zip(rows, views, strict=True):
        np.testing.assert_allclose(r.pose.R, v.pose.R, atol=1e-8)
        np.testing.assert_allclose(r.pose.t, v.pose.t, atol=1e-6)
        assert r.extra["space"] == "A" and int(r.extra["index"]) == v.index


def test_inward_normal_points_into_the_room_everywhere():
    footprint = Polygon([(0, 0), (6, 0), (6, 2), (2, 2), (2, 6), (0, 6)])
    views = generate([room("L", footprint)], loops_only(orientations=1, pitch_deg=0.0))
    for v in views:
        ahead = v.pose.t[:2] + 0.3 * v.pose.forward[:2] / np.linalg.norm(v.pose.forward[:2])
        assert footprint.contains(Point(ahead)), v.name
    assert math.isclose(views[0].yaw_deg, 90.0)


def test_corner_views_and_narrow_inner_loops_leave_every_other_view_as_it_was():
    rooms = [
        room("A", box(0, 0, 8, 6)),  # has the inner loop
        room("B", box(8, 0, 12, 7)),  # too narrow for it: gets the fallback loop
        room("C", Polygon([(0, 6), (6, 6), (6, 9), (3, 9), (3, 12), (0, 12)])),
    ]
    base = loops_only(orientations=3, yaw_spread_deg=60.0)
    more = dataclasses.replace(base, corner_distance=1.0, inner_fallback_share=0.7)

    def poses(views):
        return {
            (round(v.pose.t[0], 9), round(v.pose.t[1], 9), round(v.yaw_deg, 6), v.pitch_deg) for v in views
        }

    before, after = generate(rooms, base), generate(rooms, more)
    assert poses(before) < poses(after)
    added = len(after) - len(before)
    # a view per convex corner (4 + 4 + 5); 3 views at each position of the narrow rooms' loops:
    # B's 1.2 x 4.2 m loop 1.4 m in (11 positions), C's L (3 m arms, inradius 1.5) 1.05 m in (16)
    assert added == (4 + 4 + 5) + 3 * (11 + 16)
