"""Stage 5, ``dataset``: ``manifest.json``, validation, and ``.tar`` packing (format v1).

The format is docs/dataset-format.md. :func:`validate` checks what an importer checks (every
file present, sizes, encodings, names, unit quaternions, intrinsics) and one thing more: that
depth agrees with the poses. For pairs of overlapping frames (a position's neighbouring
orientations, and one orientation at neighbouring positions) pixels of the first are
back-projected with their depth and pose, projected into the second, and compared with the
second's depth there. Occlusions make some disagree, so the check is on the fraction.

With ``mesh.ply`` (:mod:`bimloc_pipeline.mesh`) it also checks the mesh against the depth maps:
pixel rays of some keyframes, cast at the mesh, must hit where their depth says.

Depth may be smaller than its image with the same aspect ratio (a phone's 256x192 depth map
beside 1920x1440 colour): both checks work on the depth map's own pixels, with the image's
intrinsics scaled to it (:meth:`Intrinsics.scaled_to`). Sensor depth declares its noise
(``manifest.depth.sigma_m``, metres); the checks then allow three standard deviations more.
"""

from __future__ import annotations

import csv
import json
import math
import re
import tarfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from .frames import Intrinsics, WorldFromCamera

FORMAT = "bimloc-keyframes"
VERSION = 1
NAME_RE = re.compile(r"^[A-Za-z0-9._-]{1,128}$")
#: The largest depth noise a set may declare (``depth.sigma_m``, metres), as the importer.
MAX_DEPTH_SIGMA_M = 0.5
#: Depth agrees within this (metres), or 1 % of the depth, or 3 sigma of sensor noise.
DEPTH_AGREEMENT_M = 0.02


def depth_size_fits(depth_width: int, depth_height: int, width: int, height: int) -> bool:
    """Does a ``depth_width`` x ``depth_height`` depth map cover a ``width`` x ``height`` image?
    The same size, or smaller (at least 8x8) with the same aspect ratio: ``depth_width / width``
    and ``depth_height / height`` within 1 % of each other (the importer's rule)."""
    if (depth_width, depth_height) == (width, height):
        return True
    sx, sy = depth_width / width, depth_height / height
    return depth_width >= 8 and depth_height >= 8 and sx <= 1 and sy <= 1 and abs(sx - sy) <= 0.01 * sx


def depth_tolerance(depth: np.ndarray, sigma_m: float = 0.0, noisy_values: int = 1) -> np.ndarray:
    """Largest |difference| (metres) at which a depth ``depth`` agrees: 2 cm, 1 % of the depth,
    or 3 standard deviations of the difference of ``noisy_values`` sensor depths of noise
    ``sigma_m`` (0 for rendered depth)."""
    floor = max(DEPTH_AGREEMENT_M, 3.0 * sigma_m * math.sqrt(noisy_values))
    return np.maximum(floor, 0.01 * np.asarray(depth))


class DatasetError(Exception):
    """A dataset that an importer would refuse; ``problems`` lists every reason."""

    def __init__(self, problems: list[str]):
        super().__init__(f"{len(problems)} problem(s): " + "; ".join(problems[:10]))
        self.problems = problems


@dataclass
class ValidationReport:
    role: str
    frames: int
    width: int
    height: int
    pairs_checked: int = 0
    points_compared: int = 0
    depth_agreement: float | None = None
    """Fraction of co-visible reprojected points whose depths agree (within 2 cm or 1 %)."""
    median_depth_error_m: float | None = None
    depth_size: tuple[int, int] | None = None
    """The depth maps' width and height when they are smaller than the images."""
    depth_sigma_m: float = 0.0
    """``manifest.depth.sigma_m``: sensor depth's noise, 0 for rendered depth."""
    mesh: dict | None = None
    """With ``mesh.ply``: :func:`mesh_depth_check`'s figures (frames, pixels, |ray-cast depth -
    depth map| median and 95th percentile, agreement, misses)."""
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


def write_manifest(
    out_dir: str | Path,
    role: str,
    intrinsics: Intrinsics,
    source: dict,
    with_depth: bool = True,
    mesh: dict | None = None,
    depth_sigma_m: float | None = None,
) -> dict:
    """``<out>/manifest.json``; ``depth_sigma_m`` (sensor depth's noise, metres) goes into
    ``depth.sigma_m`` when given and not 0."""
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "role": role,
        "units": "m",
        "camera": intrinsics.as_dict(),
    }
    if with_depth:
        manifest["depth"] = {"encoding": "png16", "scale": 0.001, "kind": "z"}
        if depth_sigma_m:
            manifest["depth"]["sigma_m"] = float(depth_sigma_m)
    if mesh is not None:
        manifest["mesh"] = mesh
    manifest["source"] = source
    Path(out_dir, "manifest.json").write_text(json.dumps(manifest, indent=1, ensure_ascii=False))
    return manifest


def _read_rows(path: Path, problems: list[str]) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or header[:8] != ["name", "x", "y", "z", "qw", "qx", "qy", "qz"]:
            problems.append("poses.csv: header must start with name,x,y,z,qw,qx,qy,qz")
            return []
        rows = [dict(zip(header, r, strict=False)) for r in reader if r]
    return rows


def _pose_of(row: dict, problems: list[str]) -> WorldFromCamera | None:
    try:
        vals = [float(row[k]) for k in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    except (KeyError, ValueError):
        problems.append(f"{row.get('name')}: non-numeric pose")
        return None
    if not all(math.isfinite(v) for v in vals):
        problems.append(f"{row['name']}: non-finite pose")
        return None
    q = np.array(vals[3:])
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        problems.append(f"{row['name']}: quaternion norm {np.linalg.norm(q):.4f} is not 1")
        return None
    return WorldFromCamera.from_quat(np.array(vals[:3]), q)


def load_depth(path: Path, scale: float = 0.001) -> np.ndarray:
    """A png16 depth image in metres (0 = none)."""
    img = Image.open(path)
    if img.mode not in ("I;16", "I;16B", "I"):
        raise ValueError(f"{path.name}: depth must be 16-bit grey, is {img.mode}")
    return np.asarray(img, dtype=np.float64) * scale


def overlapping_pairs(rows: list[dict]) -> list[tuple[int, int]]:
    """Frame pairs likely to overlap: neighbouring orientations of a position, and one
    orientation at consecutive positions of a path (``path``, ``position``, ``orientation``
    columns, as the pipeline writes them). Without them, see :func:`nearby_pairs`."""
    if not rows or not all(k in rows[0] for k in ("path", "position", "orientation")):
        return []
    key = {(r.get("path"), r.get("position"), r.get("orientation")): i for i, r in enumerate(rows)}
    pairs = []
    for i, r in enumerate(rows):
        p, pos, o = r.get("path"), r.get("position"), r.get("orientation")
        nxt_o = key.get((p, pos, str(int(o) + 1)))
        if nxt_o is not None:
            pairs.append((i, nxt_o))
        nxt_p = key.get((p, str(int(pos) + 1), o))
        if nxt_p is not None:
            pairs.append((i, nxt_p))
    return pairs


def nearby_pairs(poses: list[WorldFromCamera], max_distance: float = 2.0, max_angle_deg: float = 50.0):
    """Frame pairs whose cameras stand within ``max_distance`` and look within ``max_angle_deg``."""
    if len(poses) < 2:
        return []
    c = np.array([p.t for p in poses])
    f = np.array([p.forward for p in poses])
    close = np.linalg.norm(c[:, None] - c[None], axis=2) < max_distance
    aligned = f @ f.T > np.cos(np.radians(max_angle_deg))
    i, j = np.nonzero(np.triu(close & aligned, k=1))
    return list(zip(i.tolist(), j.tolist(), strict=True))


def interpolate_depth(quad: np.ndarray, fu: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """Depth between 4 pixel centres ``(N, 4)`` (top-left, top-right, bottom-left, bottom-right).

    Interpolates inverse depth, which is affine in the pixel coordinates on a plane: exact on
    planar surfaces, where plain bilinear depth is not. Zeros give 0.
    """
    with np.errstate(divide="ignore"):
        inv = np.where(quad > 0, 1.0 / np.where(quad > 0, quad, 1.0), 0.0)
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1)
    inv_i = (inv * w).sum(axis=1)
    ok = (quad > 0).all(axis=1) & (inv_i > 0)
    return np.where(ok, 1.0 / np.where(ok, inv_i, 1.0), 0.0)


def reprojection_check(
    depth_a: np.ndarray,
    pose_a: WorldFromCamera,
    depth_b: np.ndarray,
    pose_b: WorldFromCamera,
    intr: Intrinsics,
    samples: int = 400,
    rng: np.random.Generator | None = None,
    sigma_m: float = 0.0,
) -> np.ndarray:
    """Points of A seen in B: ``(N, 2)`` columns ``z_predicted_in_b, z_predicted - depth_b``.

    ``intr`` is the images'; depth maps smaller than the images are read at their own pixels
    (``intr`` scaled to them). ``sigma_m``, sensor depth's noise, widens the test that B's four
    neighbouring depths lie on one surface."""
    rng = rng or np.random.default_rng(0)
    intr_a = intr.scaled_to(depth_a.shape[1], depth_a.shape[0])
    intr_b = intr.scaled_to(depth_b.shape[1], depth_b.shape[0])
    v, u = np.nonzero(depth_a > 0)
    if len(u) == 0:
        return np.zeros((0, 2))
    pick = rng.choice(len(u), size=min(samples, len(u)), replace=False)
    u, v = u[pick], v[pick]
    pts_world = pose_a.apply(intr_a.backproject(u, v, depth_a[v, u]))
    pts_b = pose_b.inverse().apply(pts_world)
    front = pts_b[:, 2] > 0.05
    pts_b = pts_b[front]
    if len(pts_b) == 0:
        return np.zeros((0, 2))
    uv = intr_b.project(pts_b)
    # Bilinear depth of B at the projection, only where the 4 neighbours lie on one surface.
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (u0 >= 0) & (u0 + 1 < intr_b.width) & (v0 >= 0) & (v0 + 1 < intr_b.height)
    u0, v0, uv, z = u0[inside], v0[inside], uv[inside], pts_b[inside, 2]
    quad = np.stack(
        [depth_b[v0, u0], depth_b[v0, u0 + 1], depth_b[v0 + 1, u0], depth_b[v0 + 1, u0 + 1]], axis=1
    )
    spread = np.maximum(0.05 * quad.max(axis=1), 4.0 * sigma_m)
    seen = (quad.min(axis=1) > 0) & (quad.max(axis=1) - quad.min(axis=1) < spread)
    db = interpolate_depth(quad, uv[:, 0] - u0, uv[:, 1] - v0)
    return np.column_stack([z[seen], z[seen] - db[seen]])


#: Keyframes whose pixel rays are cast at ``mesh.ply`` (spread evenly over poses.csv).
MESH_CHECK_FRAMES = 24
#: mesh.ply agrees with the depth maps when the median |difference| is at most this (metres) ...
MESH_MAX_MEDIAN_M = 0.02
#: ... and at least this fraction of pixels agree within 2 cm or 1 % of their depth (and, with
#: semantic images, hit the element they show).
MESH_MIN_AGREEMENT = 0.9


def mesh_depth_check(
    mesh,
    frames: list[tuple[WorldFromCamera, np.ndarray, np.ndarray | None]],
    intr: Intrinsics,
    pixels: int = 400,
    rng: np.random.Generator | None = None,
    sigma_m: float = 0.0,
) -> dict:
    """Cast pixel rays of each ``(pose, depth, semantic or None)`` at ``mesh`` and compare.

    Pixels are drawn uniformly from each depth map (``intr`` is the images', scaled to a smaller
    depth map; the semantic image is read at the pixel nearest the depth pixel's centre). With
    sensor depth (``sigma_m > 0``) a pixel agrees within 3 sigma too (:func:`depth_tolerance`).
    Where the depth map has a depth, the ray's first hit gives a planar depth (hit distance over
    the ray's length at z = 1) to compare, and the hit triangle's element index is compared with
    the semantic image's (``G * 256 + B``); where it has none (sky through a window, or beyond
    65.535 m), a hit nearer than 65.535 m counts as ``unexpected_hits``. Returns the counts, the
    |difference| median and 95th percentile, the fraction within 2 cm or 1 % (``agreement``) and
    the fraction of the same element.
    """
    from .ifcmodel import RayCaster

    rng = rng or np.random.default_rng(0)
    caster = RayCaster(mesh.vertices, mesh.triangles)
    diffs, depth_of_diff, same_element = [], [], []
    missed = unexpected = background = 0
    for pose, depth, semantic in frames:
        n = min(pixels, depth.size)
        v, u = np.unravel_index(rng.choice(depth.size, size=n, replace=False), depth.shape)
        intr_d = intr.scaled_to(depth.shape[1], depth.shape[0])
        rays = intr_d.backproject(u, v, np.ones(n))  # camera frame, z = 1
        if semantic is not None:  # the image pixel under each depth pixel's centre
            su = np.clip(np.rint((u + 0.5) * intr.width / intr_d.width - 0.5), 0, intr.width - 1)
            sv = np.clip(np.rint((v + 0.5) * intr.height / intr_d.height - 0.5), 0, intr.height - 1)
            su, sv = su.astype(int), sv.astype(int)
        dirs = rays @ pose.R.T
        for k in range(n):
            dist, tri = caster.first_hit(pose.t, dirs[k], 1e4)
            z = dist / float(np.linalg.norm(rays[k]))
            d = depth[v[k], u[k]]
            if d <= 0:
                background += 1
                unexpected += int(z <= 65.535)
            elif tri is None:
                missed += 1
            else:
                diffs.append(abs(z - d))
                depth_of_diff.append(d)
                if semantic is not None:
                    label = int(semantic[sv[k], su[k], 1]) * 256 + int(semantic[sv[k], su[k], 2])
                    same_element.append(label == int(mesh.element[tri]))
    out = {
        "frames": len(frames),
        "pixels_compared": len(diffs),
        "missed": missed,
        "background_pixels": background,
        "unexpected_hits": unexpected,
        "median_error_m": None,
        "p95_error_m": None,
        "agreement": None,
        "element_agreement": float(np.mean(same_element)) if same_element else None,
    }
    if diffs:
        a, d = np.array(diffs), np.array(depth_of_diff)
        out["median_error_m"] = float(np.median(a))
        out["p95_error_m"] = float(np.percentile(a, 95))
        out["agreement"] = float((a <= depth_tolerance(d, sigma_m)).mean())
    return out


def read_manifest_camera(dataset_dir: str | Path) -> Intrinsics:
    """The pinhole camera of a dataset's ``manifest.json``; :class:`DatasetError` if missing."""
    path = Path(dataset_dir) / "manifest.json"
    try:
        cam = json.loads(path.read_text())["camera"]
        return Intrinsics(
            int(cam["width"]), int(cam["height"]), *(float(cam[k]) for k in ("fx", "fy", "cx", "cy"))
        )
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise DatasetError([f"{path}: no usable camera ({e})"]) from None


def validate(dataset_dir: str | Path, check_depth: bool = True, max_pairs: int = 200) -> ValidationReport:
    """Check a dataset directory; raise :class:`DatasetError` listing every problem."""
    root = Path(dataset_dir)
    problems: list[str] = []
    try:
        manifest = json.loads((root / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError([f"manifest.json: {e}"]) from None
    for k, want in (("format", FORMAT), ("version", VERSION), ("units", "m")):
        if manifest.get(k) != want:
            problems.append(f"manifest.{k} must be {want!r}")
    role = manifest.get("role")
    if role not in ("keyframes", "queries"):
        problems.append("manifest.role must be keyframes or queries")
    cam = manifest.get("camera", {})
    try:
        intr = Intrinsics(
            int(cam["width"]), int(cam["height"]), *(float(cam[k]) for k in ("fx", "fy", "cx", "cy"))
        )
    except (KeyError, TypeError, ValueError):
        raise DatasetError([*problems, "manifest.camera incomplete"]) from None
    if cam.get("model") != "pinhole":
        problems.append("camera.model must be pinhole")
    if not (intr.fx > 0 and intr.fy > 0 and 0 <= intr.cx < intr.width and 0 <= intr.cy < intr.height):
        problems.append("camera intrinsics out of range")
    depth_info = manifest.get("depth")
    posed_photos = role == "keyframes" and not depth_info
    if depth_info and (depth_info.get("encoding") != "png16" or depth_info.get("kind") != "z"):
        problems.append("this writer only produces depth png16, kind z")
    scale = float(depth_info.get("scale", 0.001)) if depth_info else 0.001
    sigma_m = _depth_sigma(depth_info, problems)
    depth_sizes: set[tuple[int, int]] = set()

    rows = _read_rows(root / "poses.csv", problems)
    names: set[str] = set()
    poses: list[WorldFromCamera | None] = []
    has_semantic = (root / "semantic").is_dir()
    if has_semantic and not (root / "semantic" / "labels.json").is_file():
        problems.append("semantic/labels.json missing")
    for row in rows:
        name = row["name"]
        if not NAME_RE.match(name):
            problems.append(f"bad frame name {name!r}")
        if name in names:
            problems.append(f"duplicate frame name {name!r}")
        names.add(name)
        poses.append(_pose_of(row, problems))
        rgb = root / "rgb" / f"{name}.png"
        if not rgb.is_file():
            rgb = root / "rgb" / f"{name}.jpg"
        if not rgb.is_file():
            problems.append(f"{name}: rgb image missing")
        else:
            with Image.open(rgb) as im:
                if im.size != (intr.width, intr.height):
                    problems.append(f"{name}: rgb is {im.size}, manifest says {(intr.width, intr.height)}")
        if depth_info:
            d = root / "depth" / f"{name}.png"
            if not d.is_file():
                problems.append(f"{name}: depth missing")
            else:
                with Image.open(d) as im:
                    if im.mode not in ("I;16", "I;16B", "I"):
                        problems.append(f"{name}: depth is {im.mode}, not 16-bit grey")
                    if not depth_size_fits(*im.size, intr.width, intr.height):
                        problems.append(
                            f"{name}: depth is {im.size}, the image {(intr.width, intr.height)}: "
                            "depth must be the image's size, or smaller with its aspect ratio"
                        )
                    depth_sizes.add(im.size)
        if has_semantic:
            s = root / "semantic" / f"{name}.png"
            if s.is_file():
                with Image.open(s) as im:
                    if im.mode != "RGB" or im.size != (intr.width, intr.height):
                        problems.append(f"{name}: semantic must be RGB {intr.width}x{intr.height}")
    if not rows:
        problems.append("poses.csv has no frames")
    report = ValidationReport(role=str(role), frames=len(rows), width=intr.width, height=intr.height)
    report.depth_sigma_m = sigma_m
    if posed_photos:
        # A capture without a depth sensor: the service takes such frames only appended to a set
        # with a mesh, and ray-casts their depth from it at each pose.
        report.warnings.append(
            "keyframes without depth (posed photos): import them only with mode=append into a set "
            "that has a mesh, which gives each frame its depth"
        )
    smaller = sorted(s for s in depth_sizes if s != (intr.width, intr.height))
    if smaller:
        report.depth_size = smaller[0]
        if len(depth_sizes) > 1:
            report.warnings.append(f"depth maps of {len(depth_sizes)} sizes: {sorted(depth_sizes)}")
    mesh = _read_dataset_mesh(root, manifest, problems, report)
    if problems:
        raise DatasetError(problems)

    if check_depth and depth_info and len(rows) > 1:
        rng = np.random.default_rng(0)
        pairs = overlapping_pairs(rows) or nearby_pairs(poses)
        if len(pairs) > max_pairs:
            pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), max_pairs, replace=False))]
        diffs = []
        cache: dict[int, np.ndarray] = {}

        def depth_of(i: int) -> np.ndarray:
            if i not in cache:
                if len(cache) > 64:
                    cache.clear()
                cache[i] = load_depth(root / "depth" / f"{rows[i]['name']}.png", scale)
            return cache[i]

        moved = []  # pairs with a baseline: only they reveal a wrong depth scale
        for a, b in pairs:
            d = reprojection_check(
                depth_of(a), poses[a], depth_of(b), poses[b], intr, rng=rng, sigma_m=sigma_m
            )
            if len(d):
                report.pairs_checked += 1
                diffs.append(d)
                if np.linalg.norm(poses[a].t - poses[b].t) > 0.25:
                    moved.append(d)

        def agreement(parts: list[np.ndarray]) -> float:
            both = np.concatenate(parts)
            return float((np.abs(both[:, 1]) <= depth_tolerance(both[:, 0], sigma_m, 2)).mean())

        if diffs:
            both = np.concatenate(diffs)
            report.points_compared = len(both)
            report.depth_agreement = agreement(diffs)
            report.median_depth_error_m = float(np.median(np.abs(both[:, 1])))
            moved_points = sum(len(d) for d in moved)
            worst = min(report.depth_agreement, agreement(moved) if moved_points >= 100 else 1.0)
            if worst < 0.6:
                raise DatasetError(
                    [f"depth disagrees with poses: only {worst:.0%} of reprojected points agree"]
                )
        else:
            report.warnings.append("no overlapping frame pairs: depth/pose consistency not checked")
    if check_depth and depth_info and mesh is not None:
        # Keyframes spread over the whole set (every room's path), a fixed sample of pixels each.
        picks = np.unique(
            np.linspace(0, len(rows) - 1, min(MESH_CHECK_FRAMES, len(rows))).round().astype(int)
        )
        frames = []
        for i in picks:
            name = rows[i]["name"]
            sem = root / "semantic" / f"{name}.png"
            labels = np.asarray(Image.open(sem).convert("RGB")) if has_semantic and sem.is_file() else None
            frames.append((poses[i], load_depth(root / "depth" / f"{name}.png", scale), labels))
        report.mesh = {
            "triangles": len(mesh.triangles),
            **mesh_depth_check(mesh, frames, intr, sigma_m=sigma_m),
        }
        med, agree = report.mesh["median_error_m"], report.mesh["agreement"]
        # Sensor noise: the median |difference| of N(0, sigma) is 0.67 sigma.
        max_median = max(MESH_MAX_MEDIAN_M, sigma_m)
        same = report.mesh["element_agreement"]
        if med is None:
            raise DatasetError(["mesh.ply: no sampled depth pixel was hit by a ray cast at the mesh"])
        if med > max_median or agree < MESH_MIN_AGREEMENT:
            noise = f" or 3 x sigma_m {sigma_m} m" if sigma_m else ""
            raise DatasetError(
                [
                    f"mesh.ply disagrees with the depth maps: median |ray-cast depth - depth| "
                    f"{med * 100:.1f} cm, {agree:.0%} of pixels within 2 cm or 1 %{noise}"
                ]
            )
        if same is not None and same < MESH_MIN_AGREEMENT:
            raise DatasetError(
                [f"mesh.ply's element indices disagree with the semantic images: {same:.0%} agree"]
            )
    return report


def _depth_sigma(depth_info: dict | None, problems: list[str]) -> float:
    """``depth.sigma_m``: absent or 0 for rendered depth; else a number in [0, 0.5] (metres)."""
    value = (depth_info or {}).get("sigma_m", 0.0)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        problems.append(f"manifest.depth.sigma_m must be a number (metres), is {value!r}")
        return 0.0
    if not 0.0 <= value <= MAX_DEPTH_SIGMA_M:
        problems.append(f"manifest.depth.sigma_m {value} must be between 0 and {MAX_DEPTH_SIGMA_M} (metres)")
        return 0.0
    return float(value)


def _read_dataset_mesh(root: Path, manifest: dict, problems: list[str], report: ValidationReport):
    """``mesh.ply`` if there is one, checked against ``manifest.mesh`` (file, sha256, triangle
    count) and ``semantic/labels.json`` (element indices); ``None`` if there is none or it is bad."""
    from .ifcmodel import sha256_file
    from .mesh import FILE, MeshFormatError, read_ply

    entry = manifest.get("mesh")
    if entry is not None and (not isinstance(entry, dict) or entry.get("file") != FILE):
        problems.append(f"manifest.mesh must be an object with file {FILE!r}")
        return None
    path = root / FILE
    if not path.is_file():
        if entry is not None:
            problems.append(f"manifest.mesh names {FILE}, which is missing")
        return None
    if entry is None:
        report.warnings.append(f"{FILE} is not in manifest.mesh")
    elif str(entry.get("sha256", "")).lower() != sha256_file(path):
        problems.append(f"{FILE}: its sha256 is not manifest.mesh.sha256")
    try:
        mesh = read_ply(path)
    except MeshFormatError as e:
        problems.append(f"{FILE}: {e}")
        return None
    if entry is not None and entry.get("triangles") != len(mesh.triangles):
        problems.append(
            f"{FILE}: {len(mesh.triangles)} triangles, manifest.mesh says {entry.get('triangles')}"
        )
    if len(mesh.triangles) == 0:
        problems.append(f"{FILE}: no triangles")
    labels_path = root / "semantic" / "labels.json"
    if labels_path.is_file():
        known = {int(k) for k in json.loads(labels_path.read_text()).get("elements", {})} | {0}
        unknown = set(np.unique(mesh.element).tolist()) - known
        if unknown:
            problems.append(f"{FILE}: element indices not in semantic/labels.json: {sorted(unknown)[:5]}")
    return mesh


def pack_tar(dataset_dir: str | Path, tar_path: str | Path | None = None) -> Path:
    """``<dir>.tar`` holding one directory (as ``tar -cf set.tar set/``); subfolders other than
    the format's (e.g. ``queries/``) are left out."""
    root = Path(dataset_dir)
    tar_path = Path(tar_path) if tar_path else root.with_suffix(".tar")
    keep_dirs = {"rgb", "depth", "semantic"}
    keep_files = {"manifest.json", "poses.csv", "spaces.json", "mesh.ply"}
    with tarfile.open(tar_path, "w") as tar:
        tar.add(root, arcname=root.name, recursive=False)
        for p in sorted(root.iterdir()):
            if p.is_file() and p.name in keep_files:
                tar.add(p, arcname=f"{root.name}/{p.name}")
            elif p.is_dir() and p.name in keep_dirs:
                tar.add(p, arcname=f"{root.name}/{p.name}", recursive=False)
                for f in sorted(p.iterdir()):
                    if f.is_file() and not f.name.startswith("."):
                        tar.add(f, arcname=f"{root.name}/{p.name}/{f.name}")
    return tar_path


def source_base(model, preset, overrides: dict | None = None) -> dict:
    """The ``source`` fields every set of a run shares: the BIM file, pipeline, preset, seed."""
    from . import __version__

    return {
        "bim": model.path.name,
        "bim_sha256": model.sha256,
        "bim_schema": model.schema,
        "pipeline": f"bimloc-pipeline {__version__}",
        "preset": preset.name,
        "overrides": overrides or {},
        "seed": preset.seed,
    }


def write_set_manifest(role: str, root: Path, preset, base: dict, mesh: dict | None = None) -> dict:
    """``<root>/manifest.json`` of one set (its renderer settings and timings from
    ``render-stats.json``, and ``mesh``, the entry of its ``mesh.ply``), then :func:`validate`;
    returns the validation report."""
    from .blender import import_bpy

    intr = preset.camera.intrinsics() if role == "keyframes" else preset.query_intrinsics
    stats_path = root / "render-stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    settings = stats.get("settings", {})
    renderer = settings.get("renderer") or f"blender-{import_bpy().app.version_string} cycles"
    source = {
        **base,
        "renderer": renderer,
        "render": {k: v for k, v in settings.items() if k != "renderer"},
        "timing": stats.get("timing", {}),
    }
    if role == "keyframes":
        source["viewpoints"] = preset.as_dict()["viewpoints"]
    else:
        source["queries"] = preset.as_dict()["queries"]
    write_manifest(root, role, intr, source, with_depth=(root / "depth").is_dir(), mesh=mesh)
    return validate(root).as_dict()


def run(
    model,
    preset,
    out_dir: str | Path,
    tar: bool = False,
    overrides: dict | None = None,
    queries_dir: str = "queries",
) -> dict:
    """CLI entry: ``<out>/mesh.ply``, manifests for ``<out>`` (keyframes) and
    ``<out>/<queries_dir>``, validation of both, and ``<out>.tar`` (keyframes) if asked. Returns
    the validation reports (also written to ``<out>/validation.json``, the queries' keyed by
    their directory's name)."""
    from .mesh import write_dataset_mesh

    out = Path(out_dir)
    base = source_base(model, preset, overrides)
    reports = {}
    if (out / "poses.csv").exists():
        mesh = write_dataset_mesh(model, out)
        reports["keyframes"] = write_set_manifest("keyframes", out, preset, base, mesh)
    if (out / queries_dir / "poses.csv").exists():
        reports[queries_dir] = write_set_manifest("queries", out / queries_dir, preset, base)
    (out / "validation.json").write_text(json.dumps(reports, indent=1))
    if tar:
        pack_tar(out)
    return reports
