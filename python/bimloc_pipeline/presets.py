"""Named presets: every parameter of a run, in one frozen dataclass, so runs are reproducible.

``tiny`` is for tests (a handful of 64x48 views), ``demo`` is the 30-minute run on the Institute
building (2 cores), ``paper`` follows the seed paper (5 orientations per position, 640x480).
The default output directory encodes the preset: ``out/<model-stem>-<preset>``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .frames import Intrinsics


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera with square pixels and the principal point at the image centre."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 60.0

    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_hfov(self.width, self.height, self.hfov_deg)


@dataclass(frozen=True)
class RoomFilter:
    """Which IfcSpaces count as rooms a camera can stand in."""

    min_area: float = 2.0
    """Smallest footprint in m² (shafts and niches are smaller)."""
    min_height: float = 2.0
    """Smallest clear height (z_max - z_min) in metres."""


@dataclass(frozen=True)
class ViewpointConfig:
    """The keyframe poses along the inspection path (see :mod:`bimloc_pipeline.viewpoints`)."""

    offset: float = 0.5
    """Inward offset of the path from the room's outline, metres."""
    spacing: float = 1.0
    """Largest distance between consecutive positions along the offset outline, metres."""
    height: float = 1.6
    """Camera height above the room's floor, metres."""
    orientations: int = 5
    """View directions per position."""
    yaw_spread_deg: float = 90.0
    """Directions are spread evenly over ±this about the inward normal (±90° is along the path)."""
    pitch_deg: float = 10.0
    """Pitches cycle through 0, +pitch, -pitch."""
    clearance: float = 0.3
    """Free radius around the camera's body (tested at :attr:`probe_heights`)."""
    probe_heights: tuple[float, ...] = (0.5, 1.1)
    """Heights above the floor (besides the camera's) where clearance is tested."""
    inner_offset: float | None = 2.5
    """A room whose footprint still has area this far in gets a second loop there, its views
    facing the walls; ``None``: the wall loop only (the seed paper's path)."""
    inner_fallback_share: float | None = 0.7
    """A room too narrow for ``inner_offset`` gets its inner loop this share of its inradius
    in (when that is half a metre inside the wall loop; ``None`` or 0: no inner loop there)."""
    corner_distance: float | None = 1.0
    """Each convex corner of a room gets one more position this far from both its walls, one
    view looking into the corner (``None`` or 0: none). The wall loop looks away from the walls
    and the inner loop at them from ``inner_offset``; a photo from a metre before a corner had
    no keyframe within 40 deg of its direction nearer than 1.8 m. Both additions cover photos
    that no keyframe saw alike (``bimloc-pipeline coverage``: 65-83 % -> 75-92 % of photo poses
    on three buildings, for 33-39 % more keyframes; docs/benchmarks.md 0f)."""
    corner_pitch_deg: float = 0.0
    """The corner view's pitch (positive looks up)."""
    shift_step: float = 0.25
    """A position without clearance steps this far inward at a time (``0``: it is dropped)."""
    max_shift: float = 2.5
    """... up to this far from where the loop put it, metres."""
    max_positions: int | None = None
    """Keep only the first N positions of the path (tests)."""


@dataclass(frozen=True)
class RenderConfig:
    """How one image set is rendered."""

    look: str = "lit"
    """``lit``: path-traced room lights (photo-like, noisy at few samples); ``unlit``: textured
    emission shaded by a fixed function of the normal (noise-free, exact texture, 10x faster).
    RGB is always Cycles; depth and semantic images always come from an exact Workbench pass."""
    samples: int = 4
    denoise: bool = True
    max_bounces: int = 3
    light_scale: float = 1.0
    """Multiplies every room light (queries vary it per frame)."""


@dataclass(frozen=True)
class QueryConfig:
    """Evaluation views off the keyframe path, rendered to look more like photos."""

    count: int = 20
    height_range: tuple[float, float] = (1.3, 1.8)
    pitch_range_deg: float = 15.0
    roll_range_deg: float = 3.0
    min_path_distance: float = 0.3
    """Smallest distance to any keyframe position, metres."""
    light_range: tuple[float, float] = (0.4, 1.8)
    """Per-frame factor on room light power."""
    noise_sigma: tuple[float, float] = (1.0, 5.0)
    """Gaussian sensor noise, in 8-bit grey levels."""
    blur_sigma: tuple[float, float] = (0.0, 1.0)
    """Gaussian blur in pixels (at 640 px width; scaled with the image)."""
    render: RenderConfig = field(default_factory=lambda: RenderConfig(samples=16, max_bounces=4))
    texture_seed: int | None = None
    """Seeds the surface patterns of the query scene (``None``: the keyframes' patterns, from the
    run's seed). Another seed gives the same walls another surface (another realisation of the
    same procedural patterns); poses, tints, light and degradation do not depend on it."""


@dataclass(frozen=True)
class Preset:
    name: str
    camera: CameraConfig
    viewpoints: ViewpointConfig
    keyframes: RenderConfig
    queries: QueryConfig
    query_camera: CameraConfig | None = None
    """Camera of the queries; defaults to :attr:`camera`."""
    rooms: RoomFilter = field(default_factory=RoomFilter)
    seed: int = 0
    description: str = ""

    @property
    def query_intrinsics(self) -> Intrinsics:
        return (self.query_camera or self.camera).intrinsics()

    def with_overrides(self, **changes: object) -> Preset:
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny",
        description="tests: 4 positions x 3 orientations at 64x48, 2 queries",
        camera=CameraConfig(64, 48, 60.0),
        viewpoints=ViewpointConfig(spacing=2.0, orientations=3, yaw_spread_deg=45.0, max_positions=4),
        keyframes=RenderConfig(look="unlit", samples=2, denoise=False, max_bounces=1),
        queries=QueryConfig(count=2, render=RenderConfig(samples=4, denoise=False, max_bounces=2)),
    ),
    "demo": Preset(
        name="demo",
        description="the Institute building in about 30 min on 2 cores: 320x240 keyframes",
        camera=CameraConfig(320, 240, 60.0),
        # 1.5 m, not 2.5: photos of a wall from a metre had no keyframe like them (the
        # Institute's photos not tuned on: 75 -> 90 % covered, 16 -> 18 of 20 refined with a
        # prior; docs/benchmarks.md 0n)
        viewpoints=ViewpointConfig(spacing=1.5, orientations=3, yaw_spread_deg=60.0),
        keyframes=RenderConfig(look="unlit", samples=4, denoise=False, max_bounces=1),
        queries=QueryConfig(count=40, render=RenderConfig(samples=16, denoise=True, max_bounces=4)),
    ),
    "paper": Preset(
        name="paper",
        description="the seed paper's set-up: 5 orientations per position, 1.5 m spacing, 640x480",
        camera=CameraConfig(640, 480, 60.0),
        viewpoints=ViewpointConfig(spacing=1.5, orientations=5),
        keyframes=RenderConfig(look="unlit", samples=4, denoise=False, max_bounces=1),
        queries=QueryConfig(count=200, render=RenderConfig(samples=32, denoise=True, max_bounces=4)),
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None
