"""Stage 3, ``render``: the Blender scene of an IFC building, and RGB / depth / semantic frames.

The scene is built from the IFC geometry in world coordinates (one object per element and
surface style), with procedural materials (:mod:`bimloc_pipeline.materials`) and area lights
under each room's ceiling. Each frame is rendered twice:

* **RGB** with Cycles (CPU) at the preset's samples, optionally denoised: procedural textures
  need a path tracer, and Workbench cannot show them;
* **depth and semantic** with Workbench, without anti-aliasing, into one float EXR: its Z pass
  is exact planar depth along the optical axis (it matches Cycles' within 0.1 mm), and the
  flat colours of one merged label mesh carry the class and element ids. Glass is left out of
  this pass, so depth and labels show what the RGB image shows through windows; background
  reads 0 in both.

Renders are resumable: a frame whose files exist is skipped unless ``overwrite``. Files are
written under a temporary name and renamed, so an interrupted run leaves no half file.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from .blender import import_bpy, quiet_stdout
from .frames import Intrinsics, WorldFromCamera, blender_from_opencv_camera
from .ifcmodel import Element, IfcModel, surface_mesh
from .materials import build_material, family_for
from .presets import RenderConfig
from .rooms import Room

log = logging.getLogger(__name__)

DEPTH_SCALE = 0.001  # png16 millimetres
DEPTH_MAX_M = 65.535
SENSOR_WIDTH_MM = 36.0


@dataclass(frozen=True)
class Frame:
    """A view to render: its file name (no extension) and its pose."""

    name: str
    pose: WorldFromCamera


@dataclass(frozen=True)
class SceneLook:
    """What varies between a keyframe scene and a query scene."""

    seed: int = 0
    """Seeds the per-element colour tints."""
    pattern_seed: int | None = None
    """Seeds the per-element surface patterns (``None``: :attr:`seed`, with the tints drawn from
    the same generator). Given, the tints come from a generator of their own seeded by
    :attr:`seed`, so they do not depend on it. Queries change the tints but keep the keyframes'
    patterns: a wall is the same wall in a photo, only its colour and light change, and the
    patterns are what ORB matches. Retextured queries (``--query-texture-seed``) keep the
    queries' tints and draw other patterns: the same walls with another surface."""
    keyframe_tints: bool = False
    """With :attr:`pattern_seed`: the tints are exactly those of a scene of :attr:`seed` without
    one (the keyframes' tints, drawn between its patterns), on the patterns of
    :attr:`pattern_seed`. A simulated capture of the real building (:mod:`bimloc_pipeline.capture`)
    shows the keyframes' colours on the retextured queries' surfaces."""
    tint_strength: float = 0.06
    """Per-element colour jitter (relative)."""
    light_power_per_m2: float = 12.0
    """Area-light power (W) per m² of room floor."""
    light_color: tuple[float, float, float] = (1.0, 0.96, 0.9)
    world_strength: float = 0.4
    exposure: float = 0.0
    unlit: bool = False
    """Keyframe look: noise-free textured emission instead of path-traced lighting."""


@dataclass
class RenderStats:
    rgb_seconds: list[float] = field(default_factory=list)
    aux_seconds: list[float] = field(default_factory=list)
    rendered: int = 0
    skipped: int = 0
    build_seconds: float = 0.0

    def summary(self) -> dict:
        def mean(v: list[float]) -> float | None:
            return round(float(np.mean(v)), 4) if v else None

        return {
            "frames_rendered": self.rendered,
            "frames_skipped": self.skipped,
            "scene_build_s": round(self.build_seconds, 2),
            "rgb_s_per_frame": mean(self.rgb_seconds),
            "depth_semantic_s_per_frame": mean(self.aux_seconds),
        }


# --- labels --------------------------------------------------------------------------------------


def semantic_labels(elements: Sequence[Element]) -> dict:
    """``labels.json``: class indices (1-based, sorted by name) and element indices."""
    classes = sorted({e.ifc_class for e in elements})
    if len(classes) > 255 or len(elements) > 65535:
        raise ValueError("too many classes or elements for the 8-bit RGB label encoding")
    return {
        "classes": {str(i + 1): c for i, c in enumerate(classes)},
        "elements": {
            str(e.index): {"ifc_class": e.ifc_class, "global_id": e.global_id, "name": e.name}
            for e in elements
        },
    }


def semantic_color(class_index: int, element_index: int) -> tuple[int, int, int]:
    return class_index, element_index // 256, element_index % 256


# --- camera --------------------------------------------------------------------------------------


def configure_camera(bpy, scene, intrinsics: Intrinsics):
    """Create (or reuse) the scene camera so that it has exactly ``intrinsics``.

    Blender has one focal length and square pixels, and its principal point sits at the image
    centre, i.e. at ``(W/2 - 0.5, H/2 - 0.5)`` in OpenCV pixels: other intrinsics are refused.
    """
    if abs(intrinsics.fx - intrinsics.fy) > 1e-6 * intrinsics.fx:
        raise ValueError("Blender cameras have square pixels: fx must equal fy")
    if (
        abs(intrinsics.cx - (intrinsics.width / 2 - 0.5)) > 1e-9
        or abs(intrinsics.cy - (intrinsics.height / 2 - 0.5)) > 1e-9
    ):
        raise ValueError("principal point must be the image centre (cx = W/2 - 0.5, cy = H/2 - 0.5)")
    cam_obj = scene.camera
    if cam_obj is None:
        cam = bpy.data.cameras.new("bimloc-camera")
        cam_obj = bpy.data.objects.new("bimloc-camera", cam)
        scene.collection.objects.link(cam_obj)
        scene.camera = cam_obj
    cam = cam_obj.data
    cam.type = "PERSP"
    cam.sensor_fit = "HORIZONTAL"
    cam.sensor_width = SENSOR_WIDTH_MM
    cam.lens = intrinsics.blender_lens(SENSOR_WIDTH_MM)
    cam.shift_x = cam.shift_y = 0.0
    cam.clip_start = 0.05
    cam.clip_end = 500.0
    scene.render.resolution_x = intrinsics.width
    scene.render.resolution_y = intrinsics.height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    return cam_obj


def place_camera(cam_obj, pose: WorldFromCamera) -> None:
    """Put the Blender camera at an OpenCV ``world_from_camera`` pose."""
    from mathutils import Matrix

    cam_obj.matrix_world = Matrix(blender_from_opencv_camera(pose).tolist())


# --- scene ---------------------------------------------------------------------------------------


def _mesh_object(
    bpy, name: str, vertices: np.ndarray, triangles: np.ndarray, corner_rgb: np.ndarray | None = None
):
    """A mesh object from triangles; ``corner_rgb`` ``(3M, 3)`` becomes its active colour."""
    mesh = bpy.data.meshes.new(name)
    n_v, n_t = len(vertices), len(triangles)
    mesh.vertices.add(n_v)
    mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    mesh.loops.add(3 * n_t)
    mesh.loops.foreach_set("vertex_index", triangles.astype(np.int32).ravel())
    mesh.polygons.add(n_t)
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * n_t, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    if corner_rgb is not None:  # before validate(), which may drop degenerate faces
        attr = mesh.color_attributes.new("label", "FLOAT_COLOR", "CORNER")
        rgba = np.column_stack([corner_rgb, np.ones(len(corner_rgb))]).astype(np.float32)
        attr.data.foreach_set("color", rgba.ravel())
        mesh.color_attributes.active_color = attr
    mesh.validate(verbose=False)
    return bpy.data.objects.new(name, mesh)


def _light_points(room: Room, spacing: float = 4.0) -> list[tuple[float, float]]:
    """Light positions: a grid of ``spacing`` inside the room (at least its representative point)."""
    from shapely.geometry import Point

    inner = room.footprint.buffer(-0.4)
    if inner.is_empty:
        inner = room.footprint
    x0, y0, x1, y1 = inner.bounds
    nx, ny = max(1, round((x1 - x0) / spacing)), max(1, round((y1 - y0) / spacing))
    pts = []
    for i in range(nx):
        for j in range(ny):
            x, y = x0 + (i + 0.5) * (x1 - x0) / nx, y0 + (j + 0.5) * (y1 - y0) / ny
            if inner.contains(Point(x, y)):
                pts.append((x, y))
    if not pts:
        p = room.footprint.representative_point()
        pts = [(p.x, p.y)]
    return pts


def element_looks(count: int, look: SceneLook) -> list[tuple[float, np.ndarray]]:
    """Per element (in :attr:`IfcModel.elements` order): its pattern seed (``bimloc_seed``, in
    [0, 100)) and its RGB tint (``bimloc_tint``, 1 ± :attr:`SceneLook.tint_strength`).

    One draw sequence (pattern, tint, pattern, tint, ...) from the pattern seed, so the
    keyframes' patterns do not depend on the tint seed; with an explicit
    :attr:`SceneLook.pattern_seed` the tints come from their own generator (seeded by
    :attr:`SceneLook.seed`), so the patterns can change without the tints; with
    :attr:`SceneLook.keyframe_tints` that generator draws as a keyframe scene's does (pattern,
    tint, ...), so the tints are the keyframes'.
    """
    pattern_seed = look.seed if look.pattern_seed is None else look.pattern_seed
    rng = np.random.default_rng(pattern_seed)
    tint_rng = None if look.pattern_seed is None else np.random.default_rng(look.seed)
    out = []
    for _ in range(count):
        el_seed = float(rng.uniform(0.0, 100.0))
        el_jitter = rng.uniform(-1.0, 1.0, size=3)
        if tint_rng is not None:
            if look.keyframe_tints:
                tint_rng.uniform(0.0, 100.0)  # the pattern that this tint follows in a keyframe scene
            el_jitter = tint_rng.uniform(-1.0, 1.0, size=3)
        out.append((el_seed, 1.0 + look.tint_strength * el_jitter))
    return out


class BlenderScene:
    """A bpy scene of the building, ready to render frames from OpenCV poses."""

    def __init__(self, model: IfcModel, rooms: Sequence[Room], look: SceneLook = SceneLook()):
        self.bpy = bpy = import_bpy()
        t0 = time.perf_counter()
        with quiet_stdout():
            bpy.ops.wm.read_factory_settings(use_empty=True)
        self.scene = bpy.context.scene
        self.look = look
        self.elements = model.elements
        labels = semantic_labels(self.elements)
        class_index = {c: int(i) for i, c in labels["classes"].items()}
        self.glass_objects = []
        self.lights = []
        materials: dict[tuple[str, str], object] = {}
        collection = self.scene.collection
        looks = element_looks(len(self.elements), look)
        for el, (el_seed, el_tint) in zip(self.elements, looks, strict=True):
            for k, part in enumerate(el.parts):
                family = family_for(el.ifc_class, part.style.is_glass)
                key = (family, part.style.name)
                if key not in materials:
                    materials[key] = build_material(
                        bpy,
                        f"{family}:{part.style.name}",
                        family,
                        part.style.color,
                        part.style.transparency,
                        unlit=look.unlit,
                    )
                obj = _mesh_object(bpy, f"e{el.index:05d}_{k}", part.vertices, part.triangles)
                obj.data.materials.append(materials[key])
                obj["bimloc_seed"] = el_seed
                obj["bimloc_tint"] = [float(c) for c in el_tint]
                collection.objects.link(obj)
                if part.style.is_glass:
                    self.glass_objects.append(obj)
        self.element_objects = [o for o in collection.objects if o.type == "MESH"]
        self.label_object = self._label_mesh(bpy, class_index)
        collection.objects.link(self.label_object)
        self.light_base: list[float] = []
        raycaster = model.raycaster() if rooms else None
        for room in rooms:
            pts = _light_points(room)
            power = look.light_power_per_m2 * room.area / len(pts)
            for i, (x, y) in enumerate(pts):
                # Just under the ceiling above the point: a room's z_max is its highest point
                # (a sloped roof's ridge), which lies outside the room away from the ridge.
                eye = min(room.z_min + 1.6, room.z_max - 0.1)
                up = raycaster.ray_distance(np.array([x, y, eye]), np.array([0.0, 0.0, 1.0]))
                z = min(room.z_max, eye + up) - 0.05
                light = bpy.data.lights.new(f"light-{room.number}-{i}", "AREA")
                light.shape = "SQUARE"
                light.size = 0.6
                light.energy = power
                light.color = look.light_color
                obj = bpy.data.objects.new(light.name, light)
                obj.location = (x, y, z)
                collection.objects.link(obj)
                self.lights.append(light)
                self.light_base.append(power)
        world = bpy.data.worlds.new("bimloc-world")
        world.use_nodes = True
        bg = world.node_tree.nodes.get("Background") or world.node_tree.nodes.new("ShaderNodeBackground")
        bg.inputs["Color"].default_value = (0.55, 0.65, 0.8, 1.0)
        bg.inputs["Strength"].default_value = look.world_strength
        self.world_bg = bg
        self.scene.world = world
        self.scene.view_layers[0].use_pass_z = True
        self.build_seconds = time.perf_counter() - t0
        log.info(
            "scene: %d objects, %d materials, %d lights (%.1f s)",
            len(collection.objects),
            len(materials),
            len(self.lights),
            self.build_seconds,
        )

    def _label_mesh(self, bpy, class_index: dict[str, int]):
        """All opaque geometry in one mesh whose face-corner colours are the label encoding.

        Workbench draws one object in a fraction of the time it takes for a thousand, and the
        colours are exact (a float attribute, flat-shaded, no anti-aliasing).
        """
        mesh = surface_mesh(self.elements)  # the triangles of mesh.ply (dataset.write_mesh)
        color_of = np.zeros((max(el.index for el in self.elements) + 1, 3), dtype=np.float32)
        for el in self.elements:
            color_of[el.index] = np.array(semantic_color(class_index[el.ifc_class], el.index)) / 255.0
        corner_rgb = np.repeat(color_of[mesh.element], 3, axis=0)
        obj = _mesh_object(bpy, "bimloc-labels", mesh.vertices, mesh.triangles, corner_rgb)
        obj.hide_render = True
        return obj

    def _show(self, labels: bool) -> None:
        self.label_object.hide_render = not labels
        for obj in self.element_objects:
            obj.hide_render = labels

    # -- engines ----------------------------------------------------------------------------------

    def use_cycles(self, cfg: RenderConfig) -> None:
        sc = self.scene
        sc.render.engine = "CYCLES"
        cy = sc.cycles
        cy.device = "CPU"
        cy.samples = cfg.samples
        cy.use_adaptive_sampling = cfg.samples > 8
        cy.use_denoising = cfg.denoise
        if cfg.denoise:
            cy.denoiser = "OPENIMAGEDENOISE"
        cy.max_bounces = cfg.max_bounces
        cy.diffuse_bounces = min(cfg.max_bounces, 2)
        cy.glossy_bounces = min(cfg.max_bounces, 1)
        cy.transmission_bounces = cfg.max_bounces
        cy.transparent_max_bounces = 8
        cy.caustics_reflective = cy.caustics_refractive = False
        cy.seed = 0
        sc.render.use_persistent_data = True
        sc.render.film_transparent = False
        # Standard (the sRGB curve, as a phone's JPEG): AgX's film curve flattens the mid-tone
        # contrast that the surface patterns live in, and photos clip their highlights anyway.
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        sc.view_settings.exposure = self.look.exposure
        sc.render.dither_intensity = 1.0
        self._show(labels=False)
        for light, base in zip(self.lights, self.light_base, strict=True):
            light.energy = base * cfg.light_scale
        s = sc.render.image_settings
        s.media_type = "IMAGE"
        s.file_format = "PNG"
        s.color_mode = "RGB"
        s.color_depth = "8"
        s.compression = 15

    def use_workbench(self) -> None:
        sc = self.scene
        sc.render.engine = "BLENDER_WORKBENCH"
        sh = sc.display.shading
        sh.light = "FLAT"
        sh.color_type = "VERTEX"
        sh.background_type = "WORLD"
        for attr in (
            "show_object_outline",
            "show_cavity",
            "show_shadows",
            "show_specular_highlight",
            "show_xray",
        ):
            setattr(sh, attr, False)
        sh.use_dof = False
        sc.display.render_aa = "OFF"
        sc.render.film_transparent = True
        sc.render.use_persistent_data = False
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        sc.view_settings.exposure = 0.0
        sc.render.dither_intensity = 0.0
        self._show(labels=True)
        s = sc.render.image_settings
        s.media_type = "MULTI_LAYER_IMAGE"
        s.file_format = "OPEN_EXR_MULTILAYER"
        s.color_depth = "32"
        s.exr_codec = "NONE"

    # -- one frame --------------------------------------------------------------------------------

    def _render_to(self, path: Path) -> None:
        self.scene.render.filepath = str(path)
        with quiet_stdout():
            self.bpy.ops.render.render(write_still=True)

    def render_rgb(self, pose: WorldFromCamera, path: Path) -> None:
        place_camera(self.scene.camera, pose)
        tmp = path.with_name(f".{path.stem}.tmp.png")
        self._render_to(tmp)
        os.replace(tmp, path)

    def render_depth_semantic(self, pose: WorldFromCamera) -> tuple[np.ndarray, np.ndarray]:
        """Planar depth (metres, 0 = none) and the RGB label image (uint8) of one pose."""
        place_camera(self.scene.camera, pose)
        with tempfile.TemporaryDirectory(prefix="bimloc-") as tmp:
            exr = Path(tmp) / "aux.exr"
            self._render_to(exr)
            channels = read_exr_channels(exr)
        depth = channels["Depth.Z"].astype(np.float64)
        alpha = channels["Combined.A"]
        rgb = np.stack([channels[f"Combined.{c}"] for c in "RGB"], axis=-1)
        labels = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
        hit = (alpha > 0.5) & np.isfinite(depth) & (depth < 1e9)
        labels[~hit] = 0
        depth = np.where(hit, depth, 0.0)
        return depth, labels


def read_exr_channels(path: Path) -> dict[str, np.ndarray]:
    """Every channel of a (multi-part) EXR, keyed ``Pass.Channel`` without the view layer."""
    import OpenEXR

    out = {}
    with OpenEXR.File(str(path), separate_channels=True) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                key = ".".join(name.split(".")[-2:])
                out[key] = np.asarray(ch.pixels)
    return out


def encode_depth_png16(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres; 0 where there is no depth or it is out of range."""
    mm = np.rint(np.asarray(depth_m) / DEPTH_SCALE)
    valid = np.isfinite(mm) & (mm > 0) & (mm <= 65535)
    return np.where(valid, mm, 0).astype(np.uint16)


def write_png16(path: Path, values: np.ndarray) -> None:
    tmp = path.with_name(f".{path.stem}.tmp.png")
    Image.fromarray(np.ascontiguousarray(values.astype(np.uint16))).save(tmp, format="PNG")
    os.replace(tmp, path)


def write_png_rgb(path: Path, rgb: np.ndarray) -> None:
    tmp = path.with_name(f".{path.stem}.tmp.png")
    Image.fromarray(np.ascontiguousarray(rgb.astype(np.uint8))).save(tmp, format="PNG")
    os.replace(tmp, path)


# --- the stage -----------------------------------------------------------------------------------


def render_frames(
    scene: BlenderScene,
    frames: Sequence[Frame],
    intrinsics: Intrinsics,
    cfg: RenderConfig,
    out_dir: str | Path,
    overwrite: bool = False,
    before_rgb: Callable[[int, Frame, BlenderScene], None] | None = None,
    after_rgb: Callable[[int, Frame, Path], None] | None = None,
    desc: str = "render",
) -> RenderStats:
    """Stage entry: render ``frames`` into ``out_dir/{rgb,depth,semantic}`` (and ``labels.json``).

    ``before_rgb`` may change the scene per frame (queries vary their lighting) and ``after_rgb``
    may post-process the written image (queries add sensor noise and blur).
    """
    out = Path(out_dir)
    for sub in ("rgb", "depth", "semantic"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    (out / "semantic" / "labels.json").write_text(json.dumps(semantic_labels(scene.elements), indent=1))
    stats = RenderStats(build_seconds=scene.build_seconds)
    configure_camera(scene.bpy, scene.scene, intrinsics)

    todo_rgb = [
        (i, f) for i, f in enumerate(frames) if overwrite or not (out / "rgb" / f"{f.name}.png").exists()
    ]
    stats.skipped = len(frames) - len(todo_rgb)
    if todo_rgb:
        scene.use_cycles(cfg)
        for i, f in tqdm(todo_rgb, desc=f"{desc} rgb", unit="frame"):
            if before_rgb is not None:
                before_rgb(i, f, scene)
            path = out / "rgb" / f"{f.name}.png"
            t0 = time.perf_counter()
            scene.render_rgb(f.pose, path)
            stats.rgb_seconds.append(time.perf_counter() - t0)
            if after_rgb is not None:
                after_rgb(i, f, path)
            stats.rendered += 1

    todo_aux = [
        f
        for f in frames
        if overwrite
        or not (out / "depth" / f"{f.name}.png").exists()
        or not (out / "semantic" / f"{f.name}.png").exists()
    ]
    if todo_aux:
        scene.use_workbench()
        for f in tqdm(todo_aux, desc=f"{desc} depth+semantic", unit="frame"):
            t0 = time.perf_counter()
            depth, labels = scene.render_depth_semantic(f.pose)
            write_png16(out / "depth" / f"{f.name}.png", encode_depth_png16(depth))
            write_png_rgb(out / "semantic" / f"{f.name}.png", labels)
            stats.aux_seconds.append(time.perf_counter() - t0)
    return stats


def renderer_settings(cfg: RenderConfig, look: SceneLook) -> dict:
    bpy = import_bpy()
    return {
        "renderer": f"blender-{bpy.app.version_string} cycles",
        "rgb": {"engine": "cycles-cpu", **asdict(cfg)},
        "depth_semantic": {"engine": "workbench", "anti_aliasing": "off", "glass": "not rendered"},
        "look": asdict(look),
    }


def hfov_deg(intr: Intrinsics) -> float:
    return math.degrees(2 * math.atan(intr.width / 2 / intr.fx))


def keyframe_look(preset) -> SceneLook:
    return SceneLook(seed=preset.seed, unlit=preset.keyframes.look == "unlit")


def run(model, preset, out_dir: str | Path, overwrite: bool = False) -> RenderStats:
    """CLI entry: render every keyframe of ``<out>/poses.csv`` into ``<out>``."""
    from .rooms import read_spaces_json
    from .viewpoints import read_poses_csv

    out = Path(out_dir)
    rows = read_poses_csv(out / "poses.csv")
    frames = [Frame(r.name, r.pose) for r in rows]
    look = keyframe_look(preset)
    need = overwrite or any(
        not (out / sub / f"{f.name}.png").exists() for f in frames for sub in ("rgb", "depth", "semantic")
    )
    stats = RenderStats(skipped=len(frames))
    if need:
        scene = BlenderScene(model, read_spaces_json(out / "spaces.json"), look)
        stats = render_frames(
            scene, frames, preset.camera.intrinsics(), preset.keyframes, out, overwrite, desc="keyframes"
        )
    _write_stats(out, stats, preset.keyframes, look)
    return stats


def _write_stats(out: Path, stats: RenderStats, cfg: RenderConfig, look: SceneLook) -> None:
    path = out / "render-stats.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    summary = stats.summary()
    for key, value in previous.get("timing", {}).items():
        if summary.get(key) is None:  # a resumed run keeps the timings of passes it skipped
            summary[key] = value
    path.write_text(json.dumps({"timing": summary, "settings": renderer_settings(cfg, look)}, indent=1))
