"""Stage 4, ``queries``: evaluation views that imitate photos, with ground-truth poses.

Queries stand where no keyframe stands: random positions inside rooms (with the same clearance
test as keyframes, and at least ``min_path_distance`` from every keyframe position), random
heights, headings, pitches and a little roll. They are rendered to look like photos rather than
like keyframes, to imitate the gap between renders and real images:

* path-traced Cycles lighting (keyframes use the noise-free unlit look), with the room lights'
  power and colour temperature, and the daylight, changed per frame;
* material variation: another seed for the per-element colour tints, twice as strong (the
  surface patterns stay the keyframes': a photo shows the same walls, in other light; with
  ``QueryConfig.texture_seed`` they are another realisation of the same patterns, as a real
  building's surfaces never look like the renders, while poses and tints stay as they were);
* sensor noise (Gaussian, per channel) and defocus blur, drawn per frame from the preset's
  ranges, and a camera's auto white balance (grey world) with a small residual error.

Everything is drawn from generators seeded by the run's seed, so a run repeats exactly. The
drawn parameters are written to ``poses.csv`` (extra columns, ignored by importers).
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageFilter
from shapely.geometry import Point

from .frames import Intrinsics, WorldFromCamera, rotation_from_yaw_pitch
from .presets import QueryConfig
from .render import SceneLook
from .rooms import Room
from .viewpoints import ClearanceTest, _safe

log = logging.getLogger(__name__)

QUERY_HEADER = ["name", "x", "y", "z", "qw", "qx", "qy", "qz", "space", "storey"]
QUERY_EXTRA = ["light_scale", "light_kelvin", "noise_sigma", "blur_sigma", "yaw_deg", "pitch_deg", "roll_deg"]


@dataclass
class QueryView:
    name: str
    pose: WorldFromCamera
    space: str
    storey: str
    light_scale: float
    light_kelvin: float
    noise_sigma: float
    blur_sigma: float
    yaw_deg: float
    pitch_deg: float
    roll_deg: float


def kelvin_to_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate linear RGB of a black body (normalised to max 1), 2000-10000 K."""
    t = kelvin / 100.0
    r = 1.0 if t <= 66 else min(1.0, 1.2929 * (t - 60) ** -0.1332)
    g = 0.3901 * math.log(t) - 0.6318 if t <= 66 else 1.1298 * (t - 60) ** -0.0755
    b = 1.0 if t >= 66 else (0.0 if t <= 19 else 0.5432 * math.log(t - 10) - 1.1963)
    rgb = np.clip([r, g, b], 0.0, 1.0) ** 2.2  # sRGB-ish to linear
    return tuple(float(c) for c in rgb / rgb.max())


def sample_queries(
    rooms: Sequence[Room],
    keyframe_positions: np.ndarray,
    cfg: QueryConfig,
    seed: int,
    clearance: ClearanceTest | None = None,
    view_distance: float = 0.8,
    raycaster=None,
    max_tries: int = 200_000,
) -> list[QueryView]:
    """Stage entry (poses): ``cfg.count`` query views off the keyframe path, reproducibly.

    Rooms are drawn in proportion to their floor area; positions uniformly inside the footprint
    less a 0.3 m margin. With a ``raycaster`` a view must also see at least ``view_distance``
    ahead (no photo of a wall from 10 cm).
    """
    rng = np.random.default_rng([seed, 7919])
    usable = [(r, r.footprint.buffer(-0.3)) for r in rooms]
    usable = [(r, inner) for r, inner in usable if not inner.is_empty and inner.area > 0.2]
    if not usable:
        return []
    weights = np.array([inner.area for _, inner in usable])
    weights /= weights.sum()
    kf = np.asarray(keyframe_positions, dtype=float).reshape(-1, 3)
    out: list[QueryView] = []
    tries = 0
    while len(out) < cfg.count and tries < max_tries:
        tries += 1
        room, inner = usable[int(rng.choice(len(usable), p=weights))]
        x0, y0, x1, y1 = inner.bounds
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        h = rng.uniform(*cfg.height_range)
        yaw = rng.uniform(-180.0, 180.0)
        pitch = rng.uniform(-cfg.pitch_range_deg, cfg.pitch_range_deg)
        roll = rng.uniform(-cfg.roll_range_deg, cfg.roll_range_deg)
        light = rng.uniform(*cfg.light_range)
        kelvin = rng.uniform(2700.0, 6500.0)
        noise = rng.uniform(*cfg.noise_sigma)
        blur = rng.uniform(*cfg.blur_sigma)
        if not inner.contains(Point(x, y)):
            continue
        position = np.array([x, y, room.z_min + h])
        if room.z_min + h > room.z_max - 0.3:
            continue
        if len(kf) and np.min(np.linalg.norm(kf - position, axis=1)) < cfg.min_path_distance:
            continue
        if clearance is not None and not clearance(position, room.z_min):
            continue
        R = rotation_from_yaw_pitch(math.radians(yaw), math.radians(pitch), math.radians(roll))
        if raycaster is not None and raycaster.ray_distance(position, R[:, 2], 100.0) < view_distance:
            continue
        out.append(
            QueryView(
                name=f"q{len(out):05d}_{_safe(room.number)}",
                pose=WorldFromCamera(R, position),
                space=room.number,
                storey=room.storey,
                light_scale=light,
                light_kelvin=kelvin,
                noise_sigma=noise,
                blur_sigma=blur,
                yaw_deg=yaw,
                pitch_deg=pitch,
                roll_deg=roll,
            )
        )
    if len(out) < cfg.count:
        log.warning("only %d of %d query views found room in %d tries", len(out), cfg.count, tries)
    return out


def write_queries_csv(views: Sequence[QueryView], path: str | Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(QUERY_HEADER + QUERY_EXTRA)
        for v in views:
            q = v.pose.quat()
            w.writerow(
                [v.name, *(f"{c:.6f}" for c in v.pose.t), *(f"{c:.9f}" for c in q), v.space, v.storey]
                + [
                    f"{v.light_scale:.4f}",
                    f"{v.light_kelvin:.0f}",
                    f"{v.noise_sigma:.3f}",
                    f"{v.blur_sigma:.3f}",
                ]
                + [f"{v.yaw_deg:.3f}", f"{v.pitch_deg:.3f}", f"{v.roll_deg:.3f}"]
            )


def degrade_photo(path: Path, view: QueryView, intrinsics: Intrinsics, seed: int, index: int) -> None:
    """Blur, auto white balance with a residual error, and sensor noise, in place
    (deterministic per frame)."""
    rng = np.random.default_rng([seed, 104729, index])
    img = Image.open(path).convert("RGB")
    blur = view.blur_sigma * intrinsics.width / 640.0
    if blur > 0.05:
        img = img.filter(ImageFilter.GaussianBlur(radius=blur))
    a = np.asarray(img, dtype=np.float32)
    # A camera's auto white balance (grey world), then its residual error.
    a *= (a.mean() / np.maximum(a.reshape(-1, 3).mean(axis=0), 1.0))[None, None, :]
    a *= rng.uniform(0.93, 1.07, size=3)[None, None, :]
    a += rng.normal(0.0, view.noise_sigma, size=a.shape)
    out = np.clip(np.rint(a), 0, 255).astype(np.uint8)
    tmp = path.with_name(f".{path.stem}.noise.png")
    Image.fromarray(out).save(tmp, format="PNG")
    tmp.replace(path)


def query_look(preset) -> SceneLook:
    texture_seed = preset.queries.texture_seed
    return SceneLook(
        seed=preset.seed + 1,
        pattern_seed=preset.seed if texture_seed is None else texture_seed,
        tint_strength=0.12,
        # The room lights are sized for the unlit keyframes' brightness; path-traced, they
        # overexpose white walls (and clip their patterns) by about a stop and a half.
        exposure=-1.5,
        unlit=preset.queries.render.look == "unlit",
    )


def plan_queries(model, preset, out_dir: str | Path) -> list[QueryView]:
    """The query views of a run (no rendering): :func:`sample_queries` in the rooms of
    ``<out>/spaces.json``, off the keyframes of ``<out>/poses.csv``, with the model's clearance."""
    from .rooms import read_spaces_json
    from .viewpoints import ModelClearance, read_poses_csv

    out = Path(out_dir)
    rooms = read_spaces_json(out / "spaces.json")
    kf = (
        np.array([r.pose.t for r in read_poses_csv(out / "poses.csv")])
        if (out / "poses.csv").exists()
        else np.zeros((0, 3))
    )
    raycaster = model.raycaster()
    clearance = ModelClearance(raycaster, preset.viewpoints)
    return sample_queries(rooms, kf, preset.queries, preset.seed, clearance, raycaster=raycaster)


def run(model, preset, out_dir: str | Path, overwrite: bool = False, queries_dir: str = "queries"):
    """CLI entry: ``<out>/<queries_dir>/`` (default ``queries``): poses, photo-like RGB, depth
    and semantic images. The poses depend on the keyframes' ``<out>/poses.csv`` and the seed
    only, so a set in another directory (e.g. retextured) has the same poses."""
    from .render import BlenderScene, Frame, _write_stats, render_frames
    from .rooms import read_spaces_json

    out = Path(out_dir)
    qdir = out / queries_dir
    qdir.mkdir(parents=True, exist_ok=True)
    rooms = read_spaces_json(out / "spaces.json")
    cfg = preset.queries
    views = plan_queries(model, preset, out)
    write_queries_csv(views, qdir / "poses.csv")
    (qdir / "spaces.json").write_text((out / "spaces.json").read_text())
    intr = preset.query_intrinsics
    look = query_look(preset)
    by_name = {v.name: v for v in views}
    frames = [Frame(v.name, v.pose) for v in views]

    def before(i: int, frame: Frame, scene: BlenderScene) -> None:
        v = by_name[frame.name]
        color = kelvin_to_rgb(v.light_kelvin)
        for light, base in zip(scene.lights, scene.light_base, strict=True):
            light.energy = base * v.light_scale
            light.color = color
        scene.world_bg.inputs["Strength"].default_value = look.world_strength * (0.5 + v.light_scale)

    def after(i: int, frame: Frame, path: Path) -> None:
        degrade_photo(path, by_name[frame.name], intr, preset.seed, i)

    scene = None
    need = overwrite or any(
        not (qdir / sub / f"{f.name}.png").exists() for f in frames for sub in ("rgb", "depth", "semantic")
    )
    from .render import RenderStats

    stats = RenderStats(skipped=len(frames))
    if need:
        scene = BlenderScene(model, rooms, look)
        stats = render_frames(scene, frames, intr, cfg.render, qdir, overwrite, before, after, desc="queries")
    _write_stats(qdir, stats, cfg.render, look)
    return views, stats
