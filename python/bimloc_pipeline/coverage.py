"""``coverage``: how much of what a photo can show has a keyframe that shows it alike.

Rendering a building and localizing its photos takes tens of minutes; whether the viewpoint
layout leaves a kind of photo without any keyframe like it is a question of geometry alone.
This stage answers it without rendering: it lays out the keyframe poses (stage 2), draws many
query poses the way stage 4 does (the same rooms, heights, headings, pitches, clearance), and
asks, for each photo, whether some keyframe sees the surfaces it sees from a similar viewpoint.

A photo's surfaces are the points where rays through a ``grid`` of its pixels first hit the
model. A keyframe *sees a point alike* when the point projects inside the keyframe's image, no
surface stands between them (a ray from the keyframe reaches the point within ``5 cm``), the
two viewing rays meet at the point at no more than ``max_angle_deg``, and the keyframe is at
most ``max_scale`` times nearer or farther than the photo (local features survive that much of
a change of viewpoint and scale). A photo is *covered* when one keyframe sees at least
``min_share`` of its points alike. The place definition of ``bench/accuracy`` (a keyframe
within 2 m whose optical axis is within 45 deg) is reported beside it.

The numbers are a property of the layout, not of the renders: a photo that is not covered has
no keyframe to match however good the features are; a covered one may still fail (texture,
light, blur), which only rendering and ``bench/accuracy`` tell.

With ``--photos DIR`` (a query set: ``manifest.json`` and ``poses.csv`` of dataset format v1)
the photos measured are that set's, one row each, against the preset's layout or, with
``--keyframes DIR``, against an existing keyframe set's poses and camera: whether the photos
that did not localize had a keyframe like them at all (:func:`run_photos`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .frames import Intrinsics, WorldFromCamera


@dataclass(frozen=True)
class CoverageConfig:
    grid: tuple[int, int] = (6, 4)
    """Pixels sampled across and down the photo (cell centres)."""
    max_angle_deg: float = 30.0
    max_scale: float = 2.0
    min_share: float = 0.5
    max_range: float = 30.0
    """Rays and keyframes farther than this (metres) are not considered."""


def _grid_rays(intr: Intrinsics, grid: tuple[int, int]) -> np.ndarray:
    """Unit rays in the camera frame through the centres of a ``grid`` of image cells."""
    nx, ny = grid
    u = (np.arange(nx) + 0.5) * intr.width / nx
    v = (np.arange(ny) + 0.5) * intr.height / ny
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1).reshape(
        -1, 3
    )
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def photo_points(pose: WorldFromCamera, intr: Intrinsics, raycaster, cfg: CoverageConfig) -> np.ndarray:
    """``(N, 3)`` points in world the photo's grid rays hit (rays that hit nothing are left out)."""
    points = []
    for ray in _grid_rays(intr, cfg.grid):
        direction = pose.R @ ray
        distance = raycaster.ray_distance(pose.t, direction, cfg.max_range)
        if math.isfinite(distance):
            points.append(pose.t + distance * direction)
    return np.asarray(points).reshape(-1, 3)


def share_seen_alike(
    points_in_world: np.ndarray,
    photo_centre: np.ndarray,
    keyframe: WorldFromCamera,
    intr: Intrinsics,
    raycaster,
    cfg: CoverageConfig,
) -> float:
    """The share of the photo's points that ``keyframe`` sees alike (see the module's text)."""
    if len(points_in_world) == 0:
        return 0.0
    points_in_camera = keyframe.inverse().apply(points_in_world)
    z = points_in_camera[:, 2]
    seen = 0
    cos_max = math.cos(math.radians(cfg.max_angle_deg))
    for point_in_world, point_in_camera, depth in zip(points_in_world, points_in_camera, z, strict=True):
        if depth <= 0.05:
            continue
        u = intr.fx * point_in_camera[0] / depth + intr.cx
        v = intr.fy * point_in_camera[1] / depth + intr.cy
        if not (0.0 <= u < intr.width and 0.0 <= v < intr.height):
            continue
        to_keyframe = keyframe.t - point_in_world
        to_photo = photo_centre - point_in_world
        d_keyframe = float(np.linalg.norm(to_keyframe))
        d_photo = float(np.linalg.norm(to_photo))
        if not (d_photo / cfg.max_scale <= d_keyframe <= d_photo * cfg.max_scale):
            continue
        if float(to_keyframe @ to_photo) < cos_max * d_keyframe * d_photo:
            continue
        hit = raycaster.ray_distance(keyframe.t, -to_keyframe / d_keyframe, d_keyframe + 0.5)
        if hit < d_keyframe - 0.05:
            continue
        seen += 1
    return seen / len(points_in_world)


@dataclass
class PhotoCoverage:
    name: str
    space: str
    best_share: float
    best_keyframe: str | None
    place: bool  # a keyframe within 2 m whose optical axis is within 45 deg


def measure(
    keyframes: Sequence[tuple[str, WorldFromCamera]],
    photos: Sequence[tuple[str, str, WorldFromCamera]],
    keyframe_intrinsics: Intrinsics,
    photo_intrinsics: Intrinsics,
    raycaster,
    cfg: CoverageConfig | None = None,
) -> list[PhotoCoverage]:
    """Coverage of each ``(name, space, pose)`` photo by the ``(name, pose)`` keyframes."""
    cfg = cfg or CoverageConfig()
    centres = np.array([pose.t for _, pose in keyframes]).reshape(-1, 3)
    axes = np.array([pose.R[:, 2] for _, pose in keyframes]).reshape(-1, 3)
    out = []
    for name, space, pose in photos:
        points = photo_points(pose, photo_intrinsics, raycaster, cfg)
        near = np.linalg.norm(centres - pose.t, axis=1)
        place = bool(np.any((near <= 2.0) & (axes @ pose.R[:, 2] >= math.cos(math.radians(45.0)))))
        best, best_name = 0.0, None
        if len(points):
            reach = float(np.max(np.linalg.norm(points - pose.t, axis=1))) * cfg.max_scale
            for i in np.flatnonzero(near <= min(reach + 1.0, cfg.max_range)):
                share = share_seen_alike(points, pose.t, keyframes[i][1], keyframe_intrinsics, raycaster, cfg)
                if share > best:
                    best, best_name = share, keyframes[i][0]
        out.append(PhotoCoverage(name, space, best, best_name, place))
    return out


def summarise(results: Sequence[PhotoCoverage], cfg: CoverageConfig | None = None) -> dict:
    cfg = cfg or CoverageConfig()
    n = max(len(results), 1)
    shares = np.array([r.best_share for r in results]) if results else np.zeros(0)
    return {
        "photos": len(results),
        "covered": round(float(np.sum(shares >= cfg.min_share)) / n, 3),
        "place_2m_45deg": round(sum(r.place for r in results) / n, 3),
        "best_share_median": round(float(np.median(shares)), 3) if len(shares) else None,
        "criteria": dataclasses.asdict(cfg),
    }


def median_distance(points_in_world: np.ndarray, centre: np.ndarray) -> float | None:
    """Median distance from ``centre`` to the photo's surface points (``None`` when none)."""
    if len(points_in_world) == 0:
        return None
    return float(np.median(np.linalg.norm(points_in_world - centre, axis=1)))


def run_photos(model, preset, photos_dir: Path, keyframes_dir: Path | None = None) -> dict:
    """Coverage of the query set in ``photos_dir`` (its poses and camera), one row per photo, by
    the keyframes of ``keyframes_dir`` (default: the preset's layout, as ``run`` lays it out)."""
    from .dataset import read_manifest_camera
    from .rooms import find_rooms
    from .viewpoints import ModelClearance, generate, read_poses_csv

    raycaster = model.raycaster()
    if keyframes_dir is None:
        rooms = find_rooms(model, preset.rooms).rooms
        views = generate(rooms, preset.viewpoints, ModelClearance(raycaster, preset.viewpoints))
        keyframes = [(v.name, v.pose) for v in views]
        keyframe_intrinsics = preset.camera.intrinsics()
    else:
        keyframes = [(r.name, r.pose) for r in read_poses_csv(keyframes_dir / "poses.csv")]
        keyframe_intrinsics = read_manifest_camera(keyframes_dir)
    rows = read_poses_csv(photos_dir / "poses.csv")
    photo_intrinsics = read_manifest_camera(photos_dir)
    cfg = CoverageConfig()
    photos = [(r.name, r.extra.get("space", ""), r.pose) for r in rows]
    results = measure(keyframes, photos, keyframe_intrinsics, photo_intrinsics, raycaster, cfg)
    summary = summarise(results, cfg)
    summary["keyframes"] = len(keyframes)
    summary["per_photo"] = [
        {
            "name": r.name,
            "space": r.space,
            "best_share": round(r.best_share, 3),
            "covered": r.best_share >= cfg.min_share,
            "best_keyframe": r.best_keyframe,
            "place_2m_45deg": r.place,
            "median_distance_m": (
                None
                if (d := median_distance(photo_points(pose, photo_intrinsics, raycaster, cfg), pose.t))
                is None
                else round(d, 2)
            ),
        }
        for r, (_, _, pose) in zip(results, photos, strict=True)
    ]
    return summary


def run(model, preset, samples: int, photos_preset=None) -> dict:
    """Lay out the preset's keyframes, draw ``samples`` query poses, measure their coverage.

    The photos are drawn off the keyframe positions of ``photos_preset``'s layout (default: the
    preset's own), so that layouts compared against each other are judged on the same photos."""
    from .queries import sample_queries
    from .rooms import find_rooms
    from .viewpoints import ModelClearance, generate

    rooms = find_rooms(model, preset.rooms).rooms
    raycaster = model.raycaster()
    clearance = ModelClearance(raycaster, preset.viewpoints)
    views = generate(rooms, preset.viewpoints, clearance)
    base = views
    if photos_preset is not None and photos_preset.viewpoints != preset.viewpoints:
        base = generate(rooms, photos_preset.viewpoints, ModelClearance(raycaster, photos_preset.viewpoints))
    kf_positions = np.array([v.pose.t for v in base]).reshape(-1, 3)
    qcfg = dataclasses.replace(preset.queries, count=samples)
    # another seed than the query sets', so that the benchmark's photos are not what is measured
    queries = sample_queries(rooms, kf_positions, qcfg, preset.seed + 1000, clearance, raycaster=raycaster)
    results = measure(
        [(v.name, v.pose) for v in views],
        [(q.name, q.space, q.pose) for q in queries],
        preset.camera.intrinsics(),
        preset.query_intrinsics,
        raycaster,
    )
    cfg = CoverageConfig()
    summary = summarise(results, cfg)
    summary["keyframes"] = len(views)
    summary["positions"] = len({(v.path, v.position) for v in views})
    by_room: dict[str, list[PhotoCoverage]] = {}
    for r in results:
        by_room.setdefault(r.space, []).append(r)
    summary["worst_rooms"] = sorted(
        (
            {
                "space": s,
                "photos": len(rs),
                "covered": round(sum(r.best_share >= cfg.min_share for r in rs) / len(rs), 2),
            }
            for s, rs in by_room.items()
            if len(rs) >= 3
        ),
        key=lambda d: d["covered"],
    )[:5]
    return summary
