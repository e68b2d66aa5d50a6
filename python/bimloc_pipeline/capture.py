"""``capture-sim``: a simulated RGB-D capture of the "real building", for benchmarks.

It stands in for a phone with LiDAR walked through the building (what :mod:`register` brings
into the BIM's coordinates), rendered from the BIM at given poses:

* **RGB**: the keyframe look (unlit Cycles, no photo degradation), at the keyframe camera's
  field of view and ``width``, but on other surfaces: the patterns of ``texture_seed`` (another
  realisation of the same procedural patterns, exactly as ``--query-texture-seed`` draws them
  for queries), with the keyframes' tints, light and geometry. The real building never looks
  like its renders; query photos rendered with the same texture seed show the same surfaces.
* **Depth** like a phone's: the planar depth rendered (Workbench, exact) at ``k`` times the
  depth map's size, downsampled to ``depth_width`` by the median of each ``k x k`` block's valid
  pixels (0 when fewer than half are valid), Gaussian noise of ``depth_sigma_m`` added, a
  fraction ``depth_holes`` of pixels zeroed in small blobs (:func:`degrade_depth`). Written as
  png16, with ``manifest.depth.sigma_m``. Depth pixel centres sit at
  ``uv_in_image = (uv_in_depth + 0.5) / s - 0.5``, ``s = depth_width / width``.
* **Poses** in a capture frame like ARKit's (:func:`random_capture_from_bim`): right-handed, +Y
  up; ``capture_from_bim`` is a seeded yaw about BIM Z, a seeded offset of 5-50 m, then the axis
  change Z-up -> Y-up (``x_c = x, y_c = z, z_c = -y``). Camera axes stay OpenCV's.
* ``pairs.csv`` (the :mod:`register` input): corners of the rooms' footprints at floor and
  ceiling height (``z_min``, ``z_max`` of ``spaces.json``: above a sloped roof's wall the
  "ceiling" point is its ridge height, a point only a simulation can pick), exact in BIM
  coordinates, their capture coordinates perturbed by seeded Gaussian noise of
  ``pair_noise_m`` per axis; and ``capture-truth.json``, the true transform. Both lie inside
  the set, where readers ignore them. No semantic images, no ``mesh.ply``, no ``spaces.json``
  (a real capture has none of them; ``register --spaces`` adds the BIM's rooms).

Frames whose files exist are skipped (resumable); each frame's depth noise is seeded by the run's
seed and its name, so a resumed run writes what an uninterrupted one would.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
import warnings
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .frames import Intrinsics
from .register import CaptureFromBim, PointPair, write_pairs

log = logging.getLogger(__name__)

#: The axis change from a Z-up frame to ARKit's Y-up one: ``(x, y, z) -> (x, z, -y)``.
Y_UP_FROM_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: poses.csv columns kept from the input (``position``/``orientation``/``yaw_deg``/... describe
#: the BIM-frame path; per-frame intrinsics belong to another image size).
KEPT_COLUMNS = ("space", "storey", "path", "index")
PAIRS_FILE = "pairs.csv"
TRUTH_FILE = "capture-truth.json"


@dataclass(frozen=True)
class CaptureConfig:
    """A simulated capture (the ``capture-sim`` flags)."""

    width: int = 320
    texture_seed: int = 7
    depth_width: int = 128
    depth_sigma_m: float = 0.01
    depth_holes: float = 0.05
    """Fraction of the depth map's pixels zeroed, in blobs of radius up to :attr:`hole_radius_px`."""
    hole_radius_px: float = 2.5
    pair_noise_m: float = 0.01
    """Standard deviation per axis of the pairs' capture coordinates (a user's picks)."""
    pair_count: int = 12
    seed: int = 0
    """Seeds the capture frame, the pairs and the depth noise (the tints are the preset's)."""
    samples: int | None = None
    """Cycles samples per pixel (``None``: the preset's keyframe samples)."""
    min_offset_m: float = 5.0
    max_offset_m: float = 50.0


# --- depth like a phone's ------------------------------------------------------------------------


def block_median(depth: np.ndarray, width: int) -> np.ndarray:
    """``depth`` (metres, 0 = none) downsampled to ``width`` by whole blocks: each output pixel is
    the median of its ``k x k`` block's valid pixels, 0 when fewer than half are valid. The input
    must be ``k`` times the output's size (``k = depth.shape[1] / width``, an integer)."""
    h_in, w_in = depth.shape
    k = w_in // width
    if k < 1 or k * width != w_in or h_in % k:
        raise ValueError(f"a {w_in}x{h_in} depth map is not a whole number of blocks of a {width}-wide one")
    blocks = depth.reshape(h_in // k, k, width, k).transpose(0, 2, 1, 3).reshape(h_in // k, width, k * k)
    valid = blocks > 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks
        med = np.nanmedian(np.where(valid, blocks, np.nan), axis=2)
    return np.where(2 * valid.sum(axis=2) >= k * k, med, 0.0)


def add_depth_noise(depth: np.ndarray, sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise of ``sigma_m`` on the valid pixels (kept above 1 mm, png16's first step)."""
    noisy = depth + rng.normal(0.0, sigma_m, size=depth.shape)
    return np.where(depth > 0, np.maximum(noisy, 0.001), 0.0)


def punch_holes(
    depth: np.ndarray, fraction: float, rng: np.random.Generator, max_radius: float = 2.5
) -> np.ndarray:
    """Zero ``fraction`` of the pixels (of the whole map) in round blobs of radius 0.5 to
    ``max_radius`` pixels at random places: a sensor's dropouts (dark or shiny surfaces)."""
    h, w = depth.shape
    holes = np.zeros((h, w), dtype=bool)
    target = round(fraction * h * w)
    vv, uu = np.mgrid[0:h, 0:w]
    while holes.sum() < target:
        r = rng.uniform(0.5, max_radius)
        cu, cv = rng.uniform(0, w), rng.uniform(0, h)
        x0, x1 = max(0, int(cu - r - 1)), min(w, int(cu + r + 2))
        y0, y1 = max(0, int(cv - r - 1)), min(h, int(cv + r + 2))
        du, dv = uu[y0:y1, x0:x1] + 0.5 - cu, vv[y0:y1, x0:x1] + 0.5 - cv
        blob = du**2 + dv**2 <= r * r
        room = target - int(holes.sum())
        new = blob & ~holes[y0:y1, x0:x1]
        if new.sum() > room:  # the last blob: only as many new pixels as are still wanted
            idx = np.flatnonzero(new)
            keep = np.zeros(new.size, dtype=bool)
            keep[idx[:room]] = True
            new = keep.reshape(new.shape)
        holes[y0:y1, x0:x1] |= new
    return np.where(holes, 0.0, depth)


def degrade_depth(
    depth: np.ndarray,
    width: int,
    sigma_m: float,
    holes: float,
    rng: np.random.Generator,
    max_hole_radius: float = 2.5,
) -> np.ndarray:
    """Rendered planar depth (metres) -> a phone's: :func:`block_median` to ``width``,
    :func:`add_depth_noise`, then :func:`punch_holes`."""
    small = block_median(depth, width)
    if sigma_m > 0:
        small = add_depth_noise(small, sigma_m, rng)
    if holes > 0:
        small = punch_holes(small, holes, rng, max_hole_radius)
    return small


# --- the capture frame and the pairs -------------------------------------------------------------


def random_capture_from_bim(rng: np.random.Generator, min_offset_m: float = 5.0, max_offset_m: float = 50.0):
    """An ARKit-like capture frame: a yaw about BIM Z (uniform), an offset (uniform direction,
    length uniform in ``[min_offset_m, max_offset_m]``), then Z-up -> Y-up. Returns
    ``(capture_from_bim, yaw_deg, offset_m)``."""
    yaw = rng.uniform(-math.pi, math.pi)
    direction = rng.normal(size=3)
    offset = direction / np.linalg.norm(direction) * rng.uniform(min_offset_m, max_offset_m)
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return CaptureFromBim(Y_UP_FROM_Z_UP @ Rz, Y_UP_FROM_Z_UP @ offset), math.degrees(yaw), offset


def room_corners(rooms) -> list[tuple[str, np.ndarray]]:
    """Every footprint vertex of every room at its floor (``z_min``) and ceiling (``z_max``)
    height, in BIM coordinates, named ``<room>-c<i>-floor|ceiling``."""
    out = []
    for room in rooms:
        ring = np.asarray(room.footprint.exterior.coords)[:-1]
        for i, (x, y) in enumerate(ring):
            for label, z in (("floor", room.z_min), ("ceiling", room.z_max)):
                out.append((f"{room.number}-c{i}-{label}", np.array([x, y, z], dtype=float)))
    return out


def simulate_pairs(
    rooms, capture_from_bim: CaptureFromBim, count: int, noise_m: float, rng: np.random.Generator
) -> list[PointPair]:
    """``count`` room corners drawn at random (:func:`room_corners`): exact BIM coordinates,
    capture coordinates with Gaussian noise of ``noise_m`` per axis."""
    corners = room_corners(rooms)
    if len(corners) < count:
        raise ValueError(f"the rooms have {len(corners)} corners, fewer than the {count} pairs asked for")
    picks = sorted(rng.choice(len(corners), size=count, replace=False).tolist())
    pairs = []
    for i in picks:
        name, p = corners[i]
        q = capture_from_bim.apply(p) + rng.normal(0.0, noise_m, size=3)
        pairs.append(PointPair(name, q, p))
    return pairs


# --- the stage -----------------------------------------------------------------------------------


def depth_render_size(intr: Intrinsics, depth_width: int) -> tuple[int, int]:
    """``(depth_height, k)``: the depth map's height and the block size ``k`` (the depth is
    rendered at ``k`` times its size, at least the image's width). The depth map must have the
    image's aspect exactly (``depth_width * H / W`` a whole number)."""
    if not 8 <= depth_width <= intr.width:
        raise ValueError(f"--depth-width {depth_width} must be between 8 and the image width {intr.width}")
    if (depth_width * intr.height) % intr.width:
        raise ValueError(
            f"--depth-width {depth_width} gives no whole depth height for a {intr.width}x{intr.height} image"
        )
    depth_height = depth_width * intr.height // intr.width
    return depth_height, math.ceil(intr.width / depth_width)


def _frame_rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([seed, 3, zlib.crc32(name.encode())])


def run(
    model, poses_csv: str | Path, out_dir: str | Path, cfg: CaptureConfig, preset, overwrite: bool = False
) -> dict:
    """CLI entry: render the capture into ``out_dir`` (a keyframe dataset in the capture's
    frame, validated), with ``pairs.csv`` and ``capture-truth.json``; returns a summary."""
    import dataclasses

    from . import dataset
    from .dataset import write_manifest
    from .render import (
        BlenderScene,
        RenderStats,
        _write_stats,
        configure_camera,
        encode_depth_png16,
        write_png16,
    )
    from .rooms import find_rooms
    from .viewpoints import read_poses_csv

    out = Path(out_dir)
    if not 0 <= cfg.depth_sigma_m <= dataset.MAX_DEPTH_SIGMA_M:
        raise ValueError(f"--depth-sigma-m must be between 0 and {dataset.MAX_DEPTH_SIGMA_M}")
    if not 0 <= cfg.depth_holes < 1:
        raise ValueError("--depth-holes must be a fraction in [0, 1)")
    cam = preset.camera
    intr = Intrinsics.from_hfov(cfg.width, round(cfg.width * cam.height / cam.width), cam.hfov_deg)
    depth_height, k = depth_render_size(intr, cfg.depth_width)
    depth_render = Intrinsics.from_hfov(k * cfg.depth_width, k * depth_height, cam.hfov_deg)
    render_cfg = preset.keyframes
    if cfg.samples:
        render_cfg = dataclasses.replace(render_cfg, samples=cfg.samples)

    rows = read_poses_csv(poses_csv)
    with open(poses_csv, newline="", encoding="utf-8") as f:
        header = next(csv.reader(f))
    kept = [c for c in KEPT_COLUMNS if c in header]
    rooms = find_rooms(model, preset.rooms).rooms

    capture_from_bim, yaw_deg, offset = random_capture_from_bim(
        np.random.default_rng([cfg.seed, 1]), cfg.min_offset_m, cfg.max_offset_m
    )
    pairs = simulate_pairs(
        rooms, capture_from_bim, cfg.pair_count, cfg.pair_noise_m, np.random.default_rng([cfg.seed, 2])
    )

    for sub in ("rgb", "depth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    with open(out / "poses.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["name", "x", "y", "z", "qw", "qx", "qy", "qz", *kept])
        for r in rows:
            pose = capture_from_bim.pose(r.pose)
            w.writerow(
                [r.name, *(repr(float(c)) for c in (*pose.t, *pose.quat())), *(r.extra[c] for c in kept)]
            )
    write_pairs(out / PAIRS_FILE, pairs)
    truth = {
        "capture_from_bim": [[float(v) for v in row] for row in capture_from_bim.matrix()],
        "bim_from_capture": [[float(v) for v in row] for row in capture_from_bim.inverse().matrix()],
        "yaw_deg": yaw_deg,
        "offset_m": [float(c) for c in offset],
        "axes": "point_in_capture = A @ (Rz(yaw) @ point_in_bim + offset), A: (x, y, z) -> (x, z, -y)",
        "up": "y",
        "bim_poses": str(poses_csv),
    }
    (out / TRUTH_FILE).write_text(json.dumps(truth, indent=1))

    from .render import SceneLook

    look = SceneLook(
        seed=preset.seed, pattern_seed=cfg.texture_seed, keyframe_tints=True, unlit=render_cfg.look == "unlit"
    )
    todo_rgb = [r for r in rows if overwrite or not (out / "rgb" / f"{r.name}.png").exists()]
    todo_depth = [r for r in rows if overwrite or not (out / "depth" / f"{r.name}.png").exists()]
    stats = RenderStats(skipped=len(rows) - len(todo_rgb))
    if todo_rgb or todo_depth:
        scene = BlenderScene(model, rooms, look)
        stats.build_seconds = scene.build_seconds
        if todo_rgb:
            configure_camera(scene.bpy, scene.scene, intr)
            scene.use_cycles(render_cfg)
            for r in tqdm(todo_rgb, desc="capture rgb", unit="frame"):
                t0 = time.perf_counter()
                scene.render_rgb(r.pose, out / "rgb" / f"{r.name}.png")
                stats.rgb_seconds.append(time.perf_counter() - t0)
                stats.rendered += 1
        if todo_depth:
            configure_camera(scene.bpy, scene.scene, depth_render)
            scene.use_workbench()
            for r in tqdm(todo_depth, desc="capture depth", unit="frame"):
                t0 = time.perf_counter()
                depth, _ = scene.render_depth_semantic(r.pose)
                small = degrade_depth(
                    depth,
                    cfg.depth_width,
                    cfg.depth_sigma_m,
                    cfg.depth_holes,
                    _frame_rng(cfg.seed, r.name),
                    cfg.hole_radius_px,
                )
                write_png16(out / "depth" / f"{r.name}.png", encode_depth_png16(small))
                stats.aux_seconds.append(time.perf_counter() - t0)
    _write_stats(out, stats, render_cfg, look)

    from . import __version__
    from .render import renderer_settings

    source = {
        "capture": "simulated: bimloc-pipeline capture-sim (poses in the capture's frame, +Y up)",
        "pipeline": f"bimloc-pipeline {__version__}",
        "renderer": renderer_settings(render_cfg, look)["renderer"],
        "capture_sim": {
            "bim": model.path.name,
            "bim_sha256": model.sha256,
            "preset": preset.name,
            "tint_seed": preset.seed,
            "depth_height": depth_height,
            "depth_rendered_at": [depth_render.width, depth_render.height],
            "samples": render_cfg.samples,
            **asdict(cfg),
        },
    }
    write_manifest(out, "keyframes", intr, source, with_depth=True, depth_sigma_m=cfg.depth_sigma_m)
    validation = dataset.validate(out)
    return {
        "out": str(out),
        "frames": len(rows),
        "camera": intr.as_dict(),
        "depth": [cfg.depth_width, depth_height],
        "render": stats.summary(),
        "pairs": str(out / PAIRS_FILE),
        "truth": str(out / TRUTH_FILE),
        "validation": validation.as_dict(),
    }
