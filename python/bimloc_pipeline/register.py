"""``register``: a capture of the real building (a phone with LiDAR, a scanner), as a keyframe
set in the BIM's coordinates.

A capture is a keyframe dataset (format v1, role ``keyframes``) whose ``poses.csv`` is in the
capture's own world frame: metres, OpenCV camera axes, but an origin and heading of its own (an
ARKit or ARCore session starts wherever the phone was). A few points that the user finds in
both (room corners picked in the capture's point cloud and in the BIM), ``PAIRS.csv``, give the
transform between the two frames:

* **capture**: the capture's world frame. ``up`` says which of its axes points up: ``y``
  (ARKit and ARCore world frames are gravity-aligned with +Y up), ``z`` (scanners, most
  point-cloud tools) or ``none`` (unknown).
* **bim**: the IFC project's coordinates, metres, Z up.
* :class:`BimFromCapture`: ``point_in_bim = scale * R @ point_in_capture + t``; a camera's pose
  becomes ``bim_from_camera = bim_from_capture * capture_from_camera`` (the rotation composes,
  the camera centre is transformed; ``scale`` changes positions only).

With a known up axis only a yaw about the vertical and a translation are solved (two pairs
suffice, and gravity, which the phone measures far better than a user clicks corners, is kept);
without one a full rotation (Kabsch / Umeyama, at least three non-collinear pairs). A scale is
estimated always and applied only with ``allow_scale``.

Depth, images and per-frame intrinsics are in the camera frame: they are copied unchanged (with
a scale, depth keeps its sensor's metres). ``mesh.ply``, in the capture's world frame, is
transformed; ``spaces.json`` is taken to be in BIM coordinates already (the rooms come from the
BIM: ``bimloc-pipeline rooms``, or ``spaces`` here).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from .frames import WorldFromCamera, quat_from_matrix

log = logging.getLogger(__name__)

PAIR_COLUMNS = ["capture_x", "capture_y", "capture_z", "bim_x", "bim_y", "bim_z"]
#: Files of the format copied into the registered set (``mesh.ply`` is transformed, ``poses.csv``
#: and ``manifest.json`` rewritten; other files, e.g. a capture's own notes, stay behind).
COPIED_DIRS = ("rgb", "depth", "semantic")
COPIED_FILES = ("spaces.json",)


class Up(StrEnum):
    """Which axis of the capture's world frame points up."""

    Y = "y"
    """ARKit / ARCore: gravity-aligned, +Y up."""
    Z = "z"
    """Gravity-aligned, +Z up (scanners, point-cloud tools)."""
    NONE = "none"
    """Unknown: solve a full rotation."""


#: Rotation taking a gravity-aligned capture frame's vectors to a Z-up frame (its heading is
#: the capture's; the yaw solved afterwards turns it to the BIM's).
Z_UP_FROM_CAPTURE = {
    Up.Y: np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    Up.Z: np.eye(3),
}


class Reason(StrEnum):
    """Why a registration was refused (stable names, printed by the CLI)."""

    BAD_PAIRS = "bad_pairs"
    TOO_FEW_PAIRS = "too_few_pairs"
    DEGENERATE_PAIRS = "degenerate_pairs"
    RESIDUAL_TOO_LARGE = "residual_too_large"
    SCALE_MISMATCH = "scale_mismatch"
    OUTPUT_EXISTS = "output_exists"
    BAD_CAPTURE = "bad_capture"


class RegistrationError(Exception):
    """A registration refused; :attr:`reason` says why in a stable name."""

    def __init__(self, reason: Reason, message: str):
        super().__init__(f"{reason.value}: {message}")
        self.reason = reason


@dataclass(frozen=True)
class _Similarity:
    R: np.ndarray
    t: np.ndarray
    scale: float = 1.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3)`` or ``(3,)`` points of the source frame in the target frame."""
        return self.scale * np.asarray(points, dtype=float) @ self.R.T + self.t

    def matrix(self) -> np.ndarray:
        """4x4 ``[[scale R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.R
        m[:3, 3] = self.t
        return m

    def pose(self, source_from_camera: WorldFromCamera) -> WorldFromCamera:
        """``target_from_camera = self * source_from_camera`` (OpenCV camera axes)."""
        return WorldFromCamera(self.R @ source_from_camera.R, self.apply(source_from_camera.t))

    def _inverse_parts(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self.R.T, -self.R.T @ self.t / self.scale, 1.0 / self.scale


@dataclass(frozen=True)
class BimFromCapture(_Similarity):
    """``point_in_bim = scale * R @ point_in_capture + t``."""

    def inverse(self) -> CaptureFromBim:
        return CaptureFromBim(*self._inverse_parts())


@dataclass(frozen=True)
class CaptureFromBim(_Similarity):
    """``point_in_capture = scale * R @ point_in_bim + t``."""

    def inverse(self) -> BimFromCapture:
        return BimFromCapture(*self._inverse_parts())


@dataclass(frozen=True)
class PointPair:
    """One physical point in both frames."""

    name: str
    in_capture: np.ndarray
    in_bim: np.ndarray


@dataclass(frozen=True)
class RegistrationConfig:
    """How ``bim_from_capture`` is solved and when it is refused."""

    up: Up = Up.Y
    max_residual_m: float = 0.05
    """Refuse when a pair is further than this from where the transform puts it (metres)."""
    allow_scale: bool = False
    """Solve a similarity (Umeyama 1991) and apply its scale; without it the fit is rigid."""
    max_scale_error: float = 0.05
    """Without :attr:`allow_scale`, refuse when the similarity's scale is further than this from
    1 (a capture not in metres)."""
    min_spread_m: float = 0.1
    """Points closer together than this (RMS, metres: in plan with a known up axis, away from
    their best-fit line without one) leave the rotation undetermined."""


@dataclass
class Registration:
    bim_from_capture: BimFromCapture
    method: str
    up: Up
    pairs: list[PointPair]
    residuals_m: np.ndarray
    """Per pair: ``bim_from_capture(in_capture) - in_bim``, ``(N, 3)``."""
    scale_estimate: float
    """The similarity's scale (whether applied or not)."""

    @property
    def distances_m(self) -> np.ndarray:
        return np.linalg.norm(self.residuals_m, axis=1)

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.distances_m**2)))

    @property
    def max_m(self) -> float:
        return float(self.distances_m.max())

    def manifest_entry(self) -> dict:
        """``manifest.source.registration``."""
        return {
            "method": self.method,
            "up": self.up.value,
            "pairs": len(self.pairs),
            "rms_m": round(self.rms_m, 6),
            "max_m": round(self.max_m, 6),
            "bim_from_capture": [[float(v) for v in row] for row in self.bim_from_capture.matrix()],
            "scale": float(self.bim_from_capture.scale),
        }

    def summary(self) -> dict:
        out = {**self.manifest_entry(), "scale_estimate": round(self.scale_estimate, 6)}
        if self.up is not Up.NONE:
            # the yaw about BIM Z: where the levelled capture's +X points in the BIM's plan
            x = self.bim_from_capture.R @ Z_UP_FROM_CAPTURE[self.up].T[:, 0]
            out["yaw_deg"] = round(math.degrees(math.atan2(x[1], x[0])), 6)
        out["residuals"] = [
            {"name": p.name, "residual_m": round(float(d), 6), "delta_m": [round(float(c), 6) for c in r]}
            for p, d, r in zip(self.pairs, self.distances_m, self.residuals_m, strict=True)
        ]
        return out


# --- pairs ---------------------------------------------------------------------------------------


def read_pairs(path: str | os.PathLike) -> list[PointPair]:
    """``PAIRS.csv``: header ``capture_x,capture_y,capture_z,bim_x,bim_y,bim_z`` (any order,
    optional ``name``), one point a row, metres."""
    pairs = []
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f)
        missing = [c for c in PAIR_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise RegistrationError(Reason.BAD_PAIRS, f"{path}: header lacks {', '.join(missing)}")
        for line, rec in enumerate(reader, start=2):
            if not any((v or "").strip() for v in rec.values()):
                continue
            try:
                values = np.array([float(rec[c]) for c in PAIR_COLUMNS])
            except (TypeError, ValueError):
                raise RegistrationError(
                    Reason.BAD_PAIRS, f"{path}:{line}: a coordinate is not a number"
                ) from None
            if not np.isfinite(values).all():
                raise RegistrationError(Reason.BAD_PAIRS, f"{path}:{line}: a coordinate is not finite")
            name = (rec.get("name") or "").strip() or f"pair{len(pairs) + 1}"
            pairs.append(PointPair(name, values[:3], values[3:]))
    return pairs


def write_pairs(path: str | os.PathLike, pairs: list[PointPair]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["name", *PAIR_COLUMNS])
        for p in pairs:
            w.writerow([p.name, *(repr(float(c)) for c in (*p.in_capture, *p.in_bim))])


# --- solvers -------------------------------------------------------------------------------------


def fit_yaw(
    points_in_capture: np.ndarray, points_in_bim: np.ndarray, up: Up, with_scale: bool = False
) -> BimFromCapture:
    """Least squares yaw about BIM Z, translation (and scale) for a gravity-aligned capture.

    The capture's points are levelled (:data:`Z_UP_FROM_CAPTURE`); the yaw is the 2D Procrustes
    angle of the centred points in plan, the scale Umeyama's with that rotation."""
    level = Z_UP_FROM_CAPTURE[up]
    q = np.asarray(points_in_capture, dtype=float) @ level.T
    p = np.asarray(points_in_bim, dtype=float)
    qc, pc = q - q.mean(axis=0), p - p.mean(axis=0)
    a = float(np.sum(qc[:, 0] * pc[:, 0] + qc[:, 1] * pc[:, 1]))
    b = float(np.sum(qc[:, 0] * pc[:, 1] - qc[:, 1] * pc[:, 0]))
    yaw = math.atan2(b, a)
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    scale = 1.0
    if with_scale:
        scale = (a * c + b * s + float(np.sum(qc[:, 2] * pc[:, 2]))) / float(np.sum(qc**2))
    R = Rz @ level
    return BimFromCapture(R, p.mean(axis=0) - scale * Rz @ q.mean(axis=0), scale)


def fit_umeyama(
    points_in_capture: np.ndarray, points_in_bim: np.ndarray, with_scale: bool = False
) -> BimFromCapture:
    """Least squares rotation, translation (and scale): Kabsch, or Umeyama (1991) with scale."""
    x = np.asarray(points_in_capture, dtype=float)
    y = np.asarray(points_in_bim, dtype=float)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    U, D, Vt = np.linalg.svd(yc.T @ xc / len(x))
    S = np.diag([1.0, 1.0, 1.0 if np.linalg.det(U) * np.linalg.det(Vt) > 0 else -1.0])
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / np.mean(np.sum(xc**2, axis=1))) if with_scale else 1.0
    return BimFromCapture(R, my - scale * R @ mx, scale)


def _check_spread(points: np.ndarray, frame: str, up: Up, cfg: RegistrationConfig) -> None:
    if up is not Up.NONE:
        plan = (points @ Z_UP_FROM_CAPTURE[up].T)[:, :2] if frame == "capture" else points[:, :2]
        spread = float(np.sqrt(np.mean(np.sum((plan - plan.mean(axis=0)) ** 2, axis=1))))
        if spread < cfg.min_spread_m:
            raise RegistrationError(
                Reason.DEGENERATE_PAIRS,
                f"the {frame} points lie within {spread:.3f} m of each other in plan (RMS): the yaw "
                f"is undetermined; pick points at least {cfg.min_spread_m} m apart",
            )
        return
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    spread = float(np.sqrt(np.sum(sv**2) / len(points)))
    off_line = float(np.sqrt(np.sum(sv[1:] ** 2) / len(points)))
    if spread < cfg.min_spread_m:
        raise RegistrationError(
            Reason.DEGENERATE_PAIRS, f"the {frame} points coincide (RMS spread {spread:.3f} m)"
        )
    if off_line < cfg.min_spread_m:
        raise RegistrationError(
            Reason.DEGENERATE_PAIRS,
            f"the {frame} points are collinear (RMS {off_line:.3f} m from their line): a rotation "
            "about it is undetermined; add a point off the line, or give the up axis (--up y|z)",
        )


def solve(pairs: list[PointPair], cfg: RegistrationConfig = RegistrationConfig()) -> Registration:
    """``bim_from_capture`` from point pairs; :class:`RegistrationError` when refused."""
    up = Up(cfg.up)
    need = 2 if up is not Up.NONE else 3
    if len(pairs) < need:
        what = "a yaw and a translation" if up is not Up.NONE else "a full rotation (--up none)"
        raise RegistrationError(Reason.TOO_FEW_PAIRS, f"{len(pairs)} pair(s): {what} needs at least {need}")
    x = np.array([p.in_capture for p in pairs])
    y = np.array([p.in_bim for p in pairs])
    _check_spread(x, "capture", up, cfg)
    _check_spread(y, "bim", up, cfg)

    def fit(with_scale: bool) -> BimFromCapture:
        return fit_yaw(x, y, up, with_scale) if up is not Up.NONE else fit_umeyama(x, y, with_scale)

    similarity = fit(True)
    if up is not Up.NONE:
        method = "yaw-translation-scale" if cfg.allow_scale else "yaw-translation"
    else:
        method = "umeyama-similarity" if cfg.allow_scale else "kabsch-rigid"
    transform = similarity if cfg.allow_scale else fit(False)
    reg = Registration(transform, method, up, pairs, transform.apply(x) - y, similarity.scale)
    if reg.max_m > cfg.max_residual_m:
        worst = int(np.argmax(reg.distances_m))
        hint = ""
        if not cfg.allow_scale and abs(similarity.scale - 1) > cfg.max_scale_error:
            hint = f"; the best similarity has scale {similarity.scale:.4f} (--allow-scale)"
        elif up is Up.Y:
            hint = "; if the capture is Z-up, pass --up z (or --up none)"
        raise RegistrationError(
            Reason.RESIDUAL_TOO_LARGE,
            f"pair {pairs[worst].name!r} is {reg.max_m:.3f} m from where the {method} fit puts it "
            f"(limit {cfg.max_residual_m} m, RMS {reg.rms_m:.3f} m over {len(pairs)} pairs){hint}",
        )
    if not cfg.allow_scale and abs(similarity.scale - 1) > cfg.max_scale_error:
        raise RegistrationError(
            Reason.SCALE_MISMATCH,
            f"the capture's scale is {similarity.scale:.4f} of the BIM's (more than "
            f"{cfg.max_scale_error:.0%} off): is it in metres? --allow-scale applies it",
        )
    return reg


# --- the dataset ---------------------------------------------------------------------------------


def transform_poses_csv(src: Path, dst: Path, bim_from_capture: BimFromCapture) -> int:
    """``poses.csv`` with every pose in BIM coordinates, every other column as it was."""
    with open(src, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], [r for r in rows[1:] if r]
    with open(dst, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for r in body:
            values = [float(v) for v in r[1:8]]
            pose = bim_from_capture.pose(
                WorldFromCamera.from_quat(np.array(values[:3]), np.array(values[3:]))
            )
            cells = [repr(float(c)) for c in (*pose.t, *quat_from_matrix(pose.R))]
            w.writerow([r[0], *cells, *r[8:]])
    return len(body)


def _transform_mesh(src: Path, dst: Path, bim_from_capture: BimFromCapture) -> dict:
    from .ifcmodel import SurfaceMesh, sha256_file
    from .mesh import FILE, read_ply, write_ply

    mesh = read_ply(src)
    moved = SurfaceMesh(bim_from_capture.apply(mesh.vertices), mesh.triangles, mesh.element)
    write_ply(dst, moved, ["capture mesh registered to BIM coordinates (bimloc-pipeline register)"])
    return {"file": FILE, "triangles": len(mesh.triangles), "sha256": sha256_file(dst)}


def pose_errors(reference_csv: str | os.PathLike, poses_csv: str | os.PathLike) -> dict:
    """How far the poses of ``poses_csv`` are from those of ``reference_csv`` (matched by name):
    camera centre distance (m) and rotation angle (deg), median and max."""
    from .viewpoints import read_poses_csv

    ref = {r.name: r.pose for r in read_poses_csv(reference_csv)}
    dist, ang = [], []
    for r in read_poses_csv(poses_csv):
        if r.name in ref:
            dist.append(float(np.linalg.norm(r.pose.t - ref[r.name].t)))
            cos = (np.trace(ref[r.name].R.T @ r.pose.R) - 1.0) / 2.0
            ang.append(math.degrees(math.acos(min(1.0, max(-1.0, cos)))))
    if not dist:
        return {"frames": 0}
    return {
        "frames": len(dist),
        "position_m": {"median": float(np.median(dist)), "max": float(np.max(dist))},
        "angle_deg": {"median": float(np.median(ang)), "max": float(np.max(ang))},
    }


def register(
    capture_dir: str | os.PathLike,
    pairs_csv: str | os.PathLike,
    out_dir: str | os.PathLike,
    cfg: RegistrationConfig = RegistrationConfig(),
    overwrite: bool = False,
    spaces: str | os.PathLike | None = None,
    compare_to: str | os.PathLike | None = None,
) -> dict:
    """Stage entry: ``out_dir``, the capture in BIM coordinates, validated; returns a summary.

    Refuses (:class:`RegistrationError`, nothing written) a non-empty ``out_dir`` unless
    ``overwrite``, and every refusal of :func:`solve`. The set is built in a temporary
    directory beside ``out_dir`` and renamed to it at the end, so no partial set is left.
    ``spaces`` (a ``spaces.json`` in BIM coordinates) replaces the capture's; ``compare_to`` (a
    poses.csv in BIM coordinates, e.g. the true poses of a simulated capture) adds
    :func:`pose_errors` to the summary.
    """
    from . import dataset

    capture, out = Path(capture_dir), Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise RegistrationError(
            Reason.OUTPUT_EXISTS, f"{out} exists and is not empty (--overwrite replaces it)"
        )
    if out.resolve() == capture.resolve():
        raise RegistrationError(Reason.OUTPUT_EXISTS, f"{out} is the capture itself")
    try:
        report = dataset.validate(capture, check_depth=False)
    except dataset.DatasetError as e:
        raise RegistrationError(Reason.BAD_CAPTURE, f"{capture}: {e}") from None
    manifest = json.loads((capture / "manifest.json").read_text())
    if report.role != "keyframes":
        raise RegistrationError(Reason.BAD_CAPTURE, f"{capture}: role {report.role!r}, not keyframes")
    reg = solve(read_pairs(pairs_csv), cfg)
    T = reg.bim_from_capture

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        for sub in COPIED_DIRS:
            if (capture / sub).is_dir():
                shutil.copytree(capture / sub, tmp / sub)
        for name in COPIED_FILES:
            if (capture / name).is_file():
                shutil.copy2(capture / name, tmp / name)
        if spaces is not None:
            shutil.copy2(spaces, tmp / "spaces.json")
        frames = transform_poses_csv(capture / "poses.csv", tmp / "poses.csv", T)
        from .mesh import FILE as MESH_FILE

        if (capture / MESH_FILE).is_file():
            entry = _transform_mesh(capture / MESH_FILE, tmp / MESH_FILE, T)
            if "mesh" in manifest:
                manifest["mesh"] = entry
        source = manifest.get("source")
        manifest["source"] = {
            **(source if isinstance(source, dict) else {}),
            "registration": reg.manifest_entry(),
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1, ensure_ascii=False))
        try:
            validation = dataset.validate(tmp)
        except dataset.DatasetError as e:
            raise RegistrationError(
                Reason.BAD_CAPTURE, f"the registered set does not validate: {e}"
            ) from None
        if out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary = {"out": str(out), "frames": frames, **reg.summary(), "validation": validation.as_dict()}
    if T.scale != 1.0:
        summary["note"] = "depth is copied unchanged (the sensor's metres); only the poses are scaled"
    if compare_to is not None:
        summary["compared_to"] = {"poses": str(compare_to), **pose_errors(compare_to, out / "poses.csv")}
    log.info("registered %d frames: %s, RMS %.4f m, max %.4f m", frames, reg.method, reg.rms_m, reg.max_m)
    return summary
