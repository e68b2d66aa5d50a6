"""Stage 2, ``viewpoints``: keyframe camera poses along an inspection path -> ``poses.csv``.

The seed paper's Revit algorithm, made explicit:

1. **Offset.** Each room's footprint is offset inward by ``offset`` (mitred corners). When the
   room is too narrow for that, half the offset is tried; when even that leaves nothing, the room
   gets one position at its representative point, looking around the full circle.
2. **Walk.** The offset outline is walked counter-clockwise from the vertex nearest to where the
   path arrives. A loop of length ``L`` gets ``n = ceil(L / spacing)`` positions spaced evenly
   ``L / n <= spacing`` apart, the first on that vertex.
3. **Inner loop.** A room with space for it (its footprint offset inward by ``inner_offset``
   is not empty) gets a second loop there, walked the same way, whose views look *outward*, at
   the walls: from the wall path a wall is only ever seen from across the room, and a photo
   taken in a large room's middle, facing the near wall, would have no keyframe like it (the
   FZK-Haus attic's two photos had none).
   A room too narrow for it gets its inner loop ``inner_fallback_share`` of its inradius in
   instead, when that stands half a metre inside the wall loop (a 4 m wide room: 1.4 m in):
   otherwise a photo of a wall from a metre or two has only keyframes from across the room.
   **Corner views** (``corner_distance``): each convex corner of the footprint (interior angle
   at most 150 deg) gets one position that far from both its walls, with one view looking into
   the corner along the bisector (pitch ``corner_pitch_deg``); the wall loop looks away from
   the corners and the inner loop at them from far or askew.
4. **Clearance.** A position is kept only if the camera has free space around it: a
   :data:`ClearanceTest` tests it against the model's geometry (walls, furniture, headroom, a
   floor under the camera, see :class:`ModelClearance`) or, in tests, against obstacle
   polygons. A blocked position steps inward along its loop's inward normal, ``shift_step`` at
   a time up to ``max_shift``, and is kept at the first free spot that is still ``offset``
   inside the footprint and not within half a ``spacing`` of a kept position of its own loop
   kind (wall or inner: those face the other way, so they are no duplicate): under a
   sloped roof the path moves in to where a person can stand instead of losing that side of
   the room, and a camera blocked by a cabinet stands in front of it.
5. **Orient.** Each position gets ``orientations`` view directions, their yaw spread evenly over
   ``±yaw_spread`` about the inward normal (the outward one on an inner loop; with ±90° the
   extreme views look along the path); their pitch cycles through ``0, +pitch, -pitch``
   (shifted by one per position). No roll. The camera stands ``height`` above the room's floor
   (the space's lowest point).
6. **Order.** One inspection path per storey, lowest storey first, path ids from 0. Rooms
   (corridors included) are visited nearest-first: from the storey's south-west corner, the next
   room is the one whose offset outline has the vertex nearest to the current position; the walk
   around it starts at that vertex, goes on to its inner loop (from the vertex nearest to where
   the wall loop ended), then its corner views (in the order of the corners), and the path
   goes on from its last position. Frames are numbered
   along their path (``index``), orientations of a position consecutively.

Poses are ``world_from_camera`` in OpenCV axes (see :mod:`bimloc_pipeline.frames`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from shapely.geometry import MultiPolygon, Point, Polygon
from shapely.geometry.polygon import orient

from .frames import Intrinsics, WorldFromCamera, rotation_from_yaw_pitch
from .presets import ViewpointConfig
from .rooms import Room

#: ``(camera_position, floor_z) -> bool``: may a camera stand there?
ClearanceTest = Callable[[np.ndarray, float], bool]

POSES_HEADER = ["name", "x", "y", "z", "qw", "qx", "qy", "qz", "space", "storey", "path", "index"]
EXTRA_COLUMNS = ["position", "orientation", "yaw_deg", "pitch_deg"]


@dataclass
class Viewpoint:
    """One keyframe's pose and where it sits on the inspection path."""

    name: str
    pose: WorldFromCamera
    space: str
    storey: str
    path: int
    index: int  # the frame's position along its path
    position: int  # the camera position's index along its path
    orientation: int  # which of the position's view directions
    yaw_deg: float
    pitch_deg: float


@dataclass
class PathPosition:
    """A camera position on an offset outline, with the walk's local frame."""

    xy: np.ndarray
    tangent: np.ndarray  # unit, along the walk
    inward: np.ndarray  # unit, into the room (left of the tangent on a CCW loop)
    full_circle: bool = False  # fallback position: look all around
    outward: bool = False  # on an inner loop: the views face the walls
    corner: bool = False  # a corner view: one direction, along ``-inward``, into the corner
    added: bool = False  # a corner view or a narrow room's inner loop: beside the loops, not among them


def inward_loops(footprint: Polygon, offset: float) -> list[np.ndarray]:
    """The footprint offset inward: counter-clockwise loops ``(N, 2)``, not closed.

    Tries ``offset``, then ``offset / 2``; returns ``[]`` when the room is narrower than that.
    """
    for off in (offset, offset / 2.0):
        loops = _inset_loops(footprint, off)
        if loops:
            return loops
    return []


def _inset_loops(footprint: Polygon, offset: float) -> list[np.ndarray]:
    """The footprint offset inward by ``offset`` as counter-clockwise loops, or ``[]``."""
    inset = footprint.buffer(-offset, join_style="mitre")
    if inset.is_empty or inset.area < 1e-6:
        return []
    parts = list(inset.geoms) if isinstance(inset, MultiPolygon) else [inset]
    return [_drop_collinear(np.asarray(orient(Polygon(p.exterior), 1.0).exterior.coords)[:-1]) for p in parts]


def _drop_collinear(ring: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    keep = []
    n = len(ring)
    for i in range(n):
        a, b, c = ring[i - 1], ring[i], ring[(i + 1) % n]
        cross = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
        if abs(cross) > eps:
            keep.append(b)
    return np.asarray(keep) if len(keep) >= 3 else ring


def default_start(loop: np.ndarray) -> np.ndarray:
    """Where a walk starts without a previous position: the south-west-most vertex."""
    order = np.lexsort((loop[:, 0], loop[:, 0] + loop[:, 1]))
    return loop[order[0]]


def walk_loop(loop: np.ndarray, spacing: float, start: np.ndarray | None = None) -> list[PathPosition]:
    """Positions every ``<= spacing`` metres around a CCW loop, from its vertex nearest ``start``."""
    if spacing <= 0:
        raise ValueError("spacing must be positive")
    start = default_start(loop) if start is None else np.asarray(start, dtype=float)
    first = int(np.argmin(np.linalg.norm(loop - start, axis=1)))
    ring = np.roll(loop, -first, axis=0)
    seg_start = ring
    seg_vec = np.roll(ring, -1, axis=0) - ring
    seg_len = np.linalg.norm(seg_vec, axis=1)
    total = float(seg_len.sum())
    n = max(1, math.ceil(total / spacing - 1e-9))
    step = total / n
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    out = []
    for k in range(n):
        s = k * step
        i = min(int(np.searchsorted(cum, s + 1e-9, side="right") - 1), len(seg_len) - 1)
        t = seg_vec[i] / seg_len[i]
        xy = seg_start[i] + t * (s - cum[i])
        out.append(PathPosition(xy=xy, tangent=t, inward=np.array([-t[1], t[0]])))
    return out


def orientation_angles(
    cfg: ViewpointConfig, position_index: int, full_circle: bool = False
) -> list[tuple[float, float]]:
    """``(yaw offset from the inward normal, pitch)`` in degrees for each view of a position."""
    k = cfg.orientations
    if full_circle:
        yaws = [360.0 * j / k for j in range(k)]
    elif k == 1:
        yaws = [0.0]
    else:
        yaws = list(np.linspace(-cfg.yaw_spread_deg, cfg.yaw_spread_deg, k))
    cycle = (0.0, cfg.pitch_deg, -cfg.pitch_deg)
    return [(float(y), cycle[(position_index + j) % 3]) for j, y in enumerate(yaws)]


def _walk_loops(
    loops: list[np.ndarray], spacing: float, start: np.ndarray | None, outward: bool = False
) -> list[PathPosition]:
    """Walk each loop in turn, the next one from the vertex nearest to where the last ended."""
    positions: list[PathPosition] = []
    current = start
    remaining = list(loops)
    while remaining:
        if current is None:
            loop = min(remaining, key=lambda lp: tuple(default_start(lp)[::-1]))
        else:
            loop = min(remaining, key=lambda lp: float(np.min(np.linalg.norm(lp - current, axis=1))))
        remaining = [lp for lp in remaining if lp is not loop]
        walk = walk_loop(loop, spacing, current)
        for p in walk:
            p.outward = outward
        positions.extend(walk)
        current = walk[-1].xy
    return positions


def corner_positions(
    footprint: Polygon, distance: float | None, max_angle_deg: float = 150.0
) -> list[PathPosition]:
    """A position ``distance`` from both walls of each convex corner of the footprint, facing it.

    They are the vertices of the footprint offset inward by ``distance`` whose interior angle
    is at most ``max_angle_deg`` (a wall's slight bend is no corner); each looks along the
    bisector out of the room, into the corner it stands before (``inward`` points away from it).
    """
    if distance is None or distance <= 0:
        return []
    out = []
    for loop in _inset_loops(footprint, distance):
        n = len(loop)
        for i in range(n):
            a, b, c = loop[i - 1], loop[i], loop[(i + 1) % n]
            t_in = (b - a) / np.linalg.norm(b - a)
            t_out = (c - b) / np.linalg.norm(c - b)
            turn = t_in[0] * t_out[1] - t_in[1] * t_out[0]  # > 0: a left turn, convex on a CCW loop
            interior = 180.0 - math.degrees(math.acos(float(np.clip(t_in @ t_out, -1.0, 1.0))))
            if turn <= 0 or interior > max_angle_deg:
                continue
            n_in = np.array([-t_in[1], t_in[0]])
            n_out = np.array([-t_out[1], t_out[0]])
            bisector = (n_in + n_out) / np.linalg.norm(n_in + n_out)
            out.append(
                PathPosition(
                    xy=np.array(b, dtype=float), tangent=t_out, inward=bisector, corner=True, added=True
                )
            )
    return out


def inradius(footprint: Polygon, tolerance: float = 0.01) -> float:
    """How far the footprint can be offset inward before nothing is left (metres)."""
    lo, hi = (
        0.0,
        0.5 * min(footprint.bounds[2] - footprint.bounds[0], footprint.bounds[3] - footprint.bounds[1]),
    )
    while hi - lo > tolerance:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _inset_loops(footprint, mid) else (lo, mid)
    return lo


def inner_loops(
    footprint: Polygon,
    inner_offset: float | None,
    fallback_share: float | None = None,
    wall_offset: float = 0.0,
) -> list[np.ndarray]:
    """The footprint offset inward by ``inner_offset``, or ``[]``; with ``fallback_share``, a
    room too narrow for it gets :func:`narrow_room_loops` instead."""
    if inner_offset is None or inner_offset <= 0:
        return []
    return _inset_loops(footprint, inner_offset) or narrow_room_loops(footprint, fallback_share, wall_offset)


def narrow_room_loops(footprint: Polygon, share: float | None, wall_offset: float) -> list[np.ndarray]:
    """The inner loop of a room too narrow for ``inner_offset``: the footprint offset inward by
    ``share`` of its inradius when that is at least half a metre inside the wall loop
    (``wall_offset``), else ``[]``: in a room 4 m wide no view faces a wall from nearer than
    across the room."""
    if not share:
        return []
    depth = share * inradius(footprint)
    if depth < wall_offset + 0.5:
        return []
    return _inset_loops(footprint, depth)


def _place(
    p: PathPosition,
    allowed: Polygon,
    kept: list[np.ndarray],
    cfg: ViewpointConfig,
    is_free: Callable[[np.ndarray], bool],
) -> PathPosition | None:
    """The first free spot stepping inward from the blocked ``p``, or ``None``."""
    if p.full_circle or cfg.shift_step <= 0:
        return None
    steps = math.floor(cfg.max_shift / cfg.shift_step + 1e-9)
    for k in range(1, steps + 1):
        xy = p.xy + p.inward * (k * cfg.shift_step)
        if not allowed.covers(Point(xy[0], xy[1])):
            return None
        if any(np.linalg.norm(xy - q) < 0.5 * cfg.spacing for q in kept):
            return None
        if is_free(xy):
            return dataclasses.replace(p, xy=xy)
    return None


def room_positions(
    room: Room, cfg: ViewpointConfig, start: np.ndarray | None, clearance: ClearanceTest | None
) -> list[PathPosition]:
    """The kept positions of one room, in walking order: its wall loop, then its inner loop."""
    loops = inward_loops(room.footprint, cfg.offset)
    if not loops:
        p = room.footprint.representative_point()
        candidates = [PathPosition(np.array([p.x, p.y]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), True)]
    else:
        candidates = _walk_loops(loops, cfg.spacing, start)
        inner = inner_loops(room.footprint, cfg.inner_offset)
        if inner:
            candidates += _walk_loops(inner, cfg.spacing, candidates[-1].xy, outward=True)
        elif cfg.inner_offset is not None and cfg.inner_offset > 0:
            narrow = narrow_room_loops(room.footprint, cfg.inner_fallback_share, cfg.offset)
            if narrow:
                walk = _walk_loops(narrow, cfg.spacing, candidates[-1].xy, outward=True)
                candidates += [dataclasses.replace(p, added=True) for p in walk]
        candidates += corner_positions(room.footprint, cfg.corner_distance)
    if clearance is None:
        return candidates
    floor = room.z_min
    allowed = room.footprint.buffer(-cfg.offset + 1e-9, join_style="mitre")

    def is_free(xy: np.ndarray) -> bool:
        return clearance(np.array([xy[0], xy[1], floor + cfg.height]), floor)

    # the free positions first, so that a shifted one never crowds one that needed no shift
    placed: dict[int, PathPosition] = {i: p for i, p in enumerate(candidates) if is_free(p.xy)}
    for i, p in enumerate(candidates):
        if i not in placed:
            facing_alike = [q.xy for q in placed.values() if (q.outward, q.corner) == (p.outward, p.corner)]
            moved = _place(p, allowed, facing_alike, cfg, is_free)
            if moved is not None:
                placed[i] = moved
    return [placed[i] for i in sorted(placed)]


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "-", text).strip("-") or "x"


def order_rooms(rooms: Sequence[Room]) -> list[list[Room]]:
    """Rooms grouped into storeys (lowest first); order within a storey is set by :func:`generate`."""
    by_storey: dict[tuple[float, str], list[Room]] = {}
    for r in rooms:
        by_storey.setdefault((r.elevation, r.storey), []).append(r)
    return [by_storey[k] for k in sorted(by_storey)]


def generate(
    rooms: Sequence[Room], cfg: ViewpointConfig = ViewpointConfig(), clearance: ClearanceTest | None = None
) -> list[Viewpoint]:
    """Stage entry: every keyframe pose, ordered along the storeys' inspection paths."""
    views: list[Viewpoint] = []
    total_positions = 0
    for path_id, storey_rooms in enumerate(order_rooms(rooms)):
        xs = np.concatenate([np.asarray(r.footprint.exterior.coords) for r in storey_rooms])
        current = xs.min(axis=0)
        todo = list(storey_rooms)
        pos_index = 0
        frame_index = 0
        # the pitch cycle of the loops' positions counts only them, that of the added ones
        # only those: adding corner views leaves every other view as it was
        loop_index = added_index = 0
        while todo:

            def distance(r: Room, here: np.ndarray = current) -> tuple[float, str]:
                loops = inward_loops(r.footprint, cfg.offset)
                if not loops:
                    return (r.footprint.distance(Point(here)), r.number)
                return (min(float(np.min(np.linalg.norm(lp - here, axis=1))) for lp in loops), r.number)

            room = min(todo, key=distance)
            todo.remove(room)
            positions = room_positions(room, cfg, current, clearance)
            if not positions:
                continue
            for p in positions:
                if cfg.max_positions is not None and total_positions >= cfg.max_positions:
                    break
                facing = -p.inward if (p.outward or p.corner) else p.inward
                heading = math.degrees(math.atan2(facing[1], facing[0]))
                angles = (
                    [(0.0, cfg.corner_pitch_deg)]
                    if p.corner
                    else orientation_angles(cfg, added_index if p.added else loop_index, p.full_circle)
                )
                for j, (dyaw, pitch) in enumerate(angles):
                    yaw = heading + dyaw
                    R = rotation_from_yaw_pitch(math.radians(yaw), math.radians(pitch))
                    t = np.array([p.xy[0], p.xy[1], room.z_min + cfg.height])
                    views.append(
                        Viewpoint(
                            name=f"k{path_id:02d}_{_safe(room.number)}_p{pos_index:04d}_o{j}",
                            pose=WorldFromCamera(R, t),
                            space=room.number,
                            storey=room.storey,
                            path=path_id,
                            index=frame_index,
                            position=pos_index,
                            orientation=j,
                            yaw_deg=(yaw + 180.0) % 360.0 - 180.0,
                            pitch_deg=pitch,
                        )
                    )
                    frame_index += 1
                if p.added:
                    added_index += 1
                else:
                    loop_index += 1
                pos_index += 1
                total_positions += 1
            # corner views and a narrow room's inner loop are a detour: the path goes on from
            # where the other loops ended, so those do not depend on whether they are walked
            current = next((p.xy for p in reversed(positions) if not p.added), positions[-1].xy)
    return views


class PolygonObstacles:
    """Clearance against obstacle outlines on the plan (tests, or a plan without a model)."""

    def __init__(self, obstacles: Sequence[Polygon], radius: float):
        self.obstacles = list(obstacles)
        self.radius = radius

    def __call__(self, position: np.ndarray, floor_z: float) -> bool:
        pt = Point(position[0], position[1])
        return all(ob.distance(pt) >= self.radius for ob in self.obstacles)


class ModelClearance:
    """Clearance against the building's geometry.

    A position is free when no surface lies within ``clearance`` of the camera or of the points
    ``probe_heights`` above the floor below it (a person's body), and a ray straight down from
    the camera meets the floor at about the camera height (no void, no furniture top under it).
    """

    def __init__(self, raycaster, cfg: ViewpointConfig, floor_tolerance: float = 0.25):
        self.raycaster = raycaster
        self.cfg = cfg
        self.floor_tolerance = floor_tolerance

    def __call__(self, position: np.ndarray, floor_z: float) -> bool:
        x, y, z = (float(c) for c in position)
        for h in (*self.cfg.probe_heights, z - floor_z):
            if not self.raycaster.is_clear((x, y, floor_z + h), self.cfg.clearance):
                return False
        down = self.raycaster.ray_distance((x, y, z), (0.0, 0.0, -1.0), 10.0)
        return abs(down - (z - floor_z)) <= self.floor_tolerance


def write_poses_csv(
    views: Sequence[Viewpoint], path: str | Path, intrinsics: Intrinsics | None = None
) -> None:
    """``poses.csv`` of dataset format v1 (plus ``position, orientation, yaw_deg, pitch_deg``)."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(POSES_HEADER + EXTRA_COLUMNS)
        for v in views:
            q = v.pose.quat()
            w.writerow(
                [v.name, *(f"{c:.6f}" for c in v.pose.t), *(f"{c:.9f}" for c in q)]
                + [v.space, v.storey, v.path, v.index, v.position, v.orientation]
                + [f"{v.yaw_deg:.3f}", f"{v.pitch_deg:.3f}"]
            )


@dataclass
class PoseRow:
    name: str
    pose: WorldFromCamera
    extra: dict[str, str]


def read_poses_csv(path: str | Path) -> list[PoseRow]:
    rows = []
    with open(path, newline="", encoding="utf-8") as f:
        for rec in csv.DictReader(f):
            t = np.array([float(rec["x"]), float(rec["y"]), float(rec["z"])])
            q = np.array([float(rec[k]) for k in ("qw", "qx", "qy", "qz")])
            extra = {k: v for k, v in rec.items() if k not in ("name", "x", "y", "z", "qw", "qx", "qy", "qz")}
            rows.append(PoseRow(rec["name"], WorldFromCamera.from_quat(t, q), extra))
    return rows


def run(model, preset, out_dir: str | Path) -> list[Viewpoint]:
    """CLI entry: ``<out>/poses.csv`` from ``<out>/spaces.json`` (made first if missing)."""
    from . import rooms as rooms_stage

    out = Path(out_dir)
    spaces = out / "spaces.json"
    if not spaces.exists():
        rooms_stage.write_spaces_json(rooms_stage.find_rooms(model, preset.rooms).rooms, spaces)
    rooms = rooms_stage.read_spaces_json(spaces)
    cfg = preset.viewpoints
    views = generate(rooms, cfg, ModelClearance(model.raycaster(), cfg))
    write_poses_csv(views, out / "poses.csv")
    return views
