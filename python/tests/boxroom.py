"""A synthetic keyframe set without Blender: cameras inside a box room, depth ray-cast exactly.

The room is ``[0, 10] x [0, 8] x [0, 3]`` (BIM metres, Z up). Depth maps may be smaller than the
images (``depth_size``) and carry Gaussian noise (``sigma_m``)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from PIL import Image

from bimloc_pipeline.dataset import write_manifest
from bimloc_pipeline.frames import Intrinsics, WorldFromCamera, rotation_from_yaw_pitch

ROOM_MIN = np.array([0.0, 0.0, 0.0])
ROOM_MAX = np.array([10.0, 8.0, 3.0])


def box_depth(pose: WorldFromCamera, intr: Intrinsics) -> np.ndarray:
    """Planar depth of the box's inside at every pixel of ``intr``."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    rays = intr.backproject(u.ravel(), v.ravel(), np.ones(u.size))  # z = 1: t is planar depth
    d = rays @ pose.R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(d > 0, ROOM_MAX, ROOM_MIN)
        t = np.where(np.abs(d) > 1e-12, (bound - pose.t) / d, np.inf)
    return t.min(axis=1).reshape(intr.height, intr.width)


def box_poses(n: int = 12, seed: int = 0) -> list[WorldFromCamera]:
    """Cameras 1.5 m above the floor on a ring around the room's centre, turning slowly, so
    neighbours overlap."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        c = np.array([5.0 + 2.5 * math.cos(a), 4.0 + 2.0 * math.sin(a), 1.5 + rng.uniform(-0.1, 0.1)])
        yaw = a + math.pi / 2 + rng.uniform(-0.2, 0.2)
        out.append(WorldFromCamera(rotation_from_yaw_pitch(yaw, rng.uniform(-0.15, 0.15)), c))
    return out


def write_box_set(
    root: Path,
    poses: list[WorldFromCamera],
    width: int = 64,
    height: int = 48,
    depth_size: tuple[int, int] | None = None,
    sigma_m: float = 0.0,
    seed: int = 0,
) -> Intrinsics:
    """A keyframe set of the box room at ``poses`` (poses.csv written with full precision, plus
    per-frame intrinsics, ``space``, ``storey`` and an unknown column)."""
    intr = Intrinsics.from_hfov(width, height, 60.0)
    dw, dh = depth_size or (width, height)
    intr_d = intr.scaled_to(dw, dh)
    rng = np.random.default_rng(seed)
    for sub in ("rgb", "depth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    with open(root / "poses.csv", "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(
            ["name", "x", "y", "z", "qw", "qx", "qy", "qz", "fx", "fy", "cx", "cy", "space", "storey", "note"]
        )
        for i, pose in enumerate(poses):
            name = f"f{i:03d}"
            cells = [repr(float(c)) for c in (*pose.t, *pose.quat())]
            w.writerow([name, *cells, intr.fx, intr.fy, intr.cx, intr.cy, "001", "EG", f"note {i}"])
            depth = box_depth(pose, intr_d)
            if sigma_m:
                depth = depth + rng.normal(0.0, sigma_m, depth.shape)
            mm = np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
            Image.fromarray(mm).save(root / "depth" / f"{name}.png")
            grey = (rng.uniform(0, 255, (height, width, 3))).astype(np.uint8)
            Image.fromarray(grey).save(root / "rgb" / f"{name}.png")
    write_manifest(root, "keyframes", intr, {"test": "box room"}, depth_sigma_m=sigma_m or None)
    return intr
