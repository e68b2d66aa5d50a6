"""One photo's way, as the Rust service goes it (src/localize, src/vision, src/posenet), in
Python: decode -> coarse pose (PoseNet or the client's prior) -> ORB on the photo -> shortlist of
keyframes near the coarse pose, plus (for PoseNet's coarse poses) the keyframes with the most
votes of a hashed matching against every keyframe feature (retrieval) -> Hamming matches against
each keyframe -> LO-RANSAC PnP on the pooled 2D-3D correspondences -> the answer.

Every parameter is the Rust default (`LocalizeConfig::default()`), and the keyframes, their
features, the ORB settings they were extracted with, the rooms and the PoseNet model all come
from the Rust service's SQLite database. Where the Rust code makes a choice that changes numbers
(the grey conversion, the resampling filter, the RANSAC sampler, tie-breaking in matching), this
module makes the same choice; README.md lists what still differs.

Frames as in src/geometry: poses are `world_from_camera` (camera centre and the rotation taking
camera vectors to the world), OpenCV camera axes (+x right, +y down, +z forward), quaternions
(qw, qx, qy, qz); PnP solves `camera_from_world`, and [`world_from_camera`] is the one place that
inverts it.
"""

from __future__ import annotations

import json
import math
import sqlite3
import struct
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import onnxruntime as ort

# LocalizeConfig::default() (src/localize/mod.rs), MatchConfig / PnpConfig::default()
# (src/vision/matching.rs, src/vision/pnp.rs).
TOP_K = 6
RETRIEVAL_K = 6
MIN_VOTES = 4  # retrieval adds a keyframe only with at least this many votes
DEGREES_PER_METRE = 30.0
MAX_VIEW_ANGLE_DEG = 100.0
RESAMPLE_PHOTO = True
MAX_FEATURES = 2000
MIN_MATCHES = 20
RATIO = np.float32(0.8)
MAX_DISTANCE = np.float32(64.0)
MUTUAL = True
PNP_ITERATIONS = 10_000
PNP_THRESHOLD_PX = float(np.float32(2.0))
PNP_CONFIDENCE = 0.9999
PNP_MIN_INLIERS = 20
PNP_REFINE = True
LM_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-10)
# DirectConfig::default() (src/localize/direct.rs): the retrieval's hashed index.
DIRECT_TABLES = 12
DIRECT_BITS = 14
DIRECT_RATIO = np.float32(0.8)
DIRECT_MAX_DISTANCE = 64
DIRECT_MAX_DISTANCE_ALONE = 40
DIRECT_MIN_SEPARATION = 0.15
DIRECT_MAX_BUCKET = 256
DIRECT_SEED = 0x05EE_DB17
DIRECT_KEEP = 8  # the nearest few kept per photo feature (`KEEP` in DirectIndex::query)
# src/localize/photo.rs
DEFAULT_FOCAL_FACTOR = 1.2
FULL_FRAME_DIAGONAL_MM = 43.266_615
MAX_PHOTO_PIXELS = 80_000_000  # src/http/localize.rs


# --- geometry -------------------------------------------------------------------------------


def quat_to_matrix(q):
    """The rotation matrix of quaternion (qw, qx, qy, qz), normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r):
    """(qw, qx, qy, qz) of a rotation matrix, by nalgebra's `from_rotation_matrix` (so that the
    signs of the answer's quaternions agree with the Rust service's)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        d = math.sqrt(tr + 1.0) * 2.0
        q = (0.25 * d, (r[2, 1] - r[1, 2]) / d, (r[0, 2] - r[2, 0]) / d, (r[1, 0] - r[0, 1]) / d)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        d = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2.0
        q = ((r[2, 1] - r[1, 2]) / d, 0.25 * d, (r[0, 1] + r[1, 0]) / d, (r[0, 2] + r[2, 0]) / d)
    elif r[1, 1] > r[2, 2]:
        d = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2.0
        q = ((r[0, 2] - r[2, 0]) / d, (r[0, 1] + r[1, 0]) / d, 0.25 * d, (r[1, 2] + r[2, 1]) / d)
    else:
        d = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2.0
        q = ((r[1, 0] - r[0, 1]) / d, (r[0, 2] + r[2, 0]) / d, (r[1, 2] + r[2, 1]) / d, 0.25 * d)
    q = np.array(q)
    return q / np.linalg.norm(q)


def angle_between_deg(a, b):
    """Angle of the rotation between unit quaternions (rows of `a`) and `b`, degrees."""
    dot = np.minimum(np.abs(np.asarray(a) @ np.asarray(b)), 1.0)
    return np.degrees(2.0 * np.arccos(dot))


@dataclass
class Pose:
    """`world_from_camera`: camera centre in the world and unit quaternion (qw, qx, qy, qz)."""

    position: np.ndarray
    orientation: np.ndarray

    def rotation(self):
        return quat_to_matrix(self.orientation)

    def forward(self):
        """The optical axis (+z) in the world."""
        return self.rotation()[:, 2]

    def json(self):
        p, q = self.position, self.orientation
        return {
            "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "orientation": {"qw": float(q[0]), "qx": float(q[1]), "qy": float(q[2]), "qz": float(q[3])},
        }


def world_from_camera(r_cfw, t_cfw):
    """The camera's pose from PnP's `camera_from_world` (point_in_camera = R p + t): the one
    place that inverts it. Centre = -R^T t; the orientation is the conjugate of R's quaternion,
    as nalgebra's `Isometry3::inverse` gives it."""
    qw, qx, qy, qz = matrix_to_quat(r_cfw)
    position = -r_cfw.T @ t_cfw
    return Pose(position, np.array([qw, -qx, -qy, -qz]))


@dataclass
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float

    def scaled(self, s):
        """The same camera for an image resampled by `s`, pixel centres kept (OpenCV convention)."""
        return Intrinsics(self.fx * s, self.fy * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5)

    def matrix(self):
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# --- errors ---------------------------------------------------------------------------------


class LocalizeError(Exception):
    """A refusal with the Rust service's status and stable code."""

    def __init__(self, status, code, message):
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


# --- the database ---------------------------------------------------------------------------


@dataclass
class Keyframe:
    id: int
    name: str
    pose: Pose
    intrinsics: Intrinsics
    uv: np.ndarray  # n x 2 f32, keyframe pixels
    descriptors: np.ndarray  # n x 32 u8
    points_in_world: np.ndarray  # n x 3 f64


@dataclass
class ProjectIndex:
    """A project's active keyframe set, its ORB settings and its rooms (src/localize/index.rs)."""

    set_id: str
    keyframes: list
    orb: dict
    spaces: list
    positions: np.ndarray = field(init=False)
    orientations: np.ndarray = field(init=False)
    forwards: np.ndarray = field(init=False)
    direct: DirectIndex = field(init=False)
    median_fx: float = field(init=False)

    def __post_init__(self):
        self.positions = np.array([k.pose.position for k in self.keyframes]).reshape(-1, 3)
        self.orientations = np.array([k.pose.orientation for k in self.keyframes]).reshape(-1, 4)
        self.forwards = np.array([k.pose.forward() for k in self.keyframes]).reshape(-1, 3)
        self.direct = DirectIndex([(k.descriptors, k.points_in_world) for k in self.keyframes])
        # The median focal length of the keyframes: photos are resampled to it.
        focal = sorted(k.intrinsics.fx for k in self.keyframes)
        self.median_fx = focal[len(focal) // 2] if focal else 0.0


def connect(db_path):
    conn = sqlite3.connect(db_path, check_same_thread=False)
    conn.execute("pragma foreign_keys = on")
    return conn


def project_exists(conn, project):
    return conn.execute("select 1 from project where id = ?", (project,)).fetchone() is not None


def active_set_id(conn, project):
    row = conn.execute(
        "select id from keyframe_set where project_id = ? and state = 'active'", (project,)
    ).fetchone()
    return row[0] if row else None


def load_index(conn, set_id, project):
    """The keyframes of set `set_id` with their features (store::keyframes::load_features)."""
    (feature_config,) = conn.execute(
        "select feature_config from keyframe_set where id = ?", (set_id,)
    ).fetchone()
    # Frozen at fcc46cd, which stored ORB only; later services may store other kinds.
    columns = {row[1] for row in conn.execute("pragma table_info(keyframe_set)")}
    if "feature_kind" in columns:
        (kind,) = conn.execute("select feature_kind from keyframe_set where id = ?", (set_id,)).fetchone()
        if kind != "orb":
            raise RuntimeError(
                f"keyframe set {set_id} holds {kind} features: the twin (frozen at commit fcc46cd) "
                "reads ORB sets only; import with the field features=orb"
            )
    orb = json.loads(feature_config)["orb"]
    rows = conn.execute(
        """select k.id, k.name, k.x, k.y, k.z, k.qw, k.qx, k.qy, k.qz, k.fx, k.fy, k.cx, k.cy,
                  f.feature_count, f.uv_in_image, f.descriptors, f.points_in_world
           from keyframe k join keyframe_feature f on f.keyframe_id = k.id
           where k.set_id = ? order by k.id""",
        (set_id,),
    ).fetchall()
    keyframes = []
    for kid, name, x, y, z, qw, qx, qy, qz, fx, fy, cx, cy, n, uv, desc, pts in rows:
        q = np.array([qw, qx, qy, qz])
        keyframes.append(
            Keyframe(
                id=kid,
                name=name,
                pose=Pose(np.array([x, y, z]), q / np.linalg.norm(q)),
                intrinsics=Intrinsics(fx, fy, cx, cy),
                uv=np.frombuffer(uv, dtype="<f4").reshape(n, 2),
                descriptors=np.frombuffer(desc, dtype=np.uint8).reshape(n, 32),
                points_in_world=np.frombuffer(pts, dtype="<f8").reshape(n, 3),
            )
        )
    spaces = [
        {
            "number": number,
            "name": sname,
            "storey": storey,
            "z_min": z_min,
            "z_max": z_max,
            "footprint": json.loads(footprint) or [],
        }
        for (number, sname, storey, z_min, z_max, footprint) in conn.execute(
            """select number, name, storey, z_min, z_max, footprint from space
               where project_id = ? order by elevation, storey, number""",
            (project,),
        )
    ]
    return ProjectIndex(set_id, keyframes, orb, spaces)


def model_sha256(conn, project):
    row = conn.execute("select sha256 from model where project_id = ?", (project,)).fetchone()
    return row[0] if row else None


# --- PoseNet (src/posenet) ------------------------------------------------------------------


class PoseNet:
    """One onnxruntime session for a posenet-v1 model, with the Rust service's thread settings:
    1 intra-op thread (`--onnx-threads` default), 1 inter-op thread, no spinning."""

    def __init__(self, onnx, width, height, mean, std):
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(onnx, options, providers=["CPUExecutionProvider"])
        self.width, self.height = width, height
        std = np.asarray(std, dtype=np.float32)
        mean = np.asarray(mean, dtype=np.float32)
        self.scale = (np.float32(1.0) / (np.float32(255.0) * std)).astype(np.float32)
        self.offset = (mean / std).astype(np.float32)

    @classmethod
    def from_db(cls, conn, project):
        row = conn.execute(
            "select input_width, input_height, metadata, onnx from model where project_id = ?",
            (project,),
        ).fetchone()
        width, height, metadata, onnx = row
        meta = json.loads(metadata)
        return cls(onnx, width, height, meta["mean"], meta["std"])

    def predict(self, rgb):
        """The coarse pose of an upright RGB photo: triangle-filter resize to the input size,
        `(v / 255 - mean) / std`, run, quaternion unit-normalised (PoseNet::predict)."""
        if rgb.shape[1] != self.width or rgb.shape[0] != self.height:
            rgb = resize_triangle(rgb, self.width, self.height)
        chw = rgb.astype(np.float32) * self.scale - self.offset  # h x w x 3
        tensor = np.ascontiguousarray(chw.transpose(2, 0, 1)[None])
        position, orientation = self.session.run(["position", "orientation"], {"image": tensor})
        p = position[0].astype(np.float64)
        q = orientation[0].astype(np.float64)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))) or np.linalg.norm(q) < 1e-6:
            raise LocalizeError(500, "internal", "the PoseNet model's output is unusable")
        return Pose(p, q / np.linalg.norm(q))


# --- the photo (src/localize/photo.rs) ------------------------------------------------------


def _tiff_tags(tiff):
    """Orientation (0x0112) and FocalLengthIn35mmFilm (0xA405) from EXIF's TIFF structure."""
    if len(tiff) < 8 or tiff[:2] not in (b"II", b"MM"):
        return None, None
    e = "<" if tiff[:2] == b"II" else ">"

    def ifd(offset):
        out = {}
        if offset + 2 > len(tiff):
            return out
        (count,) = struct.unpack_from(e + "H", tiff, offset)
        for i in range(count):
            at = offset + 2 + 12 * i
            if at + 12 > len(tiff):
                break
            tag, kind, n = struct.unpack_from(e + "HHI", tiff, at)
            if n != 1:
                continue
            if kind == 3:  # SHORT
                out[tag] = struct.unpack_from(e + "H", tiff, at + 8)[0]
            elif kind == 4:  # LONG
                out[tag] = struct.unpack_from(e + "I", tiff, at + 8)[0]
            elif kind == 1:  # BYTE
                out[tag] = tiff[at + 8]
        return out

    (first,) = struct.unpack_from(e + "I", tiff, 4)
    ifd0 = ifd(first)
    exif = ifd(ifd0[0x8769]) if 0x8769 in ifd0 else {}
    return ifd0.get(0x0112), exif.get(0xA405)


def _header(data, fmt):
    """(width, height, raw EXIF) read from the file's header, or None."""
    exif = None
    if fmt == "png":
        if len(data) < 24:
            return None
        width, height = struct.unpack_from(">II", data, 16)
        at = 8
        while at + 8 <= len(data):
            (length,) = struct.unpack_from(">I", data, at)
            kind = data[at + 4 : at + 8]
            if kind == b"eXIf":
                exif = data[at + 8 : at + 8 + length]
            if kind == b"IDAT":
                break
            at += 12 + length
        return width, height, exif
    at, size = 2, None
    while at + 4 <= len(data):
        if data[at] != 0xFF:
            at += 1
            continue
        marker = data[at + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            at += 2
            continue
        (length,) = struct.unpack_from(">H", data, at + 2)
        body = data[at + 4 : at + 2 + length]
        if marker == 0xE1 and body[:6] == b"Exif\0\0" and exif is None:
            exif = body[6:]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and len(body) >= 5:
            height, width = struct.unpack_from(">HH", body, 1)
            size = (width, height)
        if marker == 0xDA:
            break
        at += 2 + length
    return (size[0], size[1], exif) if size else None


@dataclass
class Photo:
    rgb: np.ndarray  # upright, h x w x 3 u8
    intrinsics: Intrinsics
    source: str  # request | exif | default


def _orient(img, orientation):
    """EXIF orientation applied as the image crate's `apply_orientation` does."""
    rot = {6: cv2.ROTATE_90_CLOCKWISE, 3: cv2.ROTATE_180, 8: cv2.ROTATE_90_COUNTERCLOCKWISE}
    if orientation in rot:
        return cv2.rotate(img, rot[orientation])
    if orientation == 2:
        return cv2.flip(img, 1)
    if orientation == 4:
        return cv2.flip(img, 0)
    if orientation in (5, 7):
        turned = cv2.rotate(
            img, cv2.ROTATE_90_CLOCKWISE if orientation == 5 else cv2.ROTATE_90_COUNTERCLOCKWISE
        )
        return cv2.flip(turned, 1)
    return img


def _orient_intrinsics(k, width, height, orientation):
    w, h = float(width), float(height)
    if orientation in (None, 1):
        return k
    if orientation == 6:
        return Intrinsics(k.fy, k.fx, h - 1.0 - k.cy, k.cx)
    if orientation == 3:
        return Intrinsics(k.fx, k.fy, w - 1.0 - k.cx, h - 1.0 - k.cy)
    if orientation == 8:
        return Intrinsics(k.fy, k.fx, k.cy, w - 1.0 - k.cx)
    raise LocalizeError(
        422, "intrinsics_invalid", "intrinsics: the photo's EXIF orientation mirrors it; send it unmirrored"
    )


def decode(data, given):
    """JPEG or PNG bytes -> the upright RGB photo and its intrinsics: `given` (for the stored
    pixel grid), else EXIF's 35 mm equivalent focal length, else 1.2 x the longer side."""
    if not data:
        raise LocalizeError(400, "empty_image", "the image is empty")
    if data[:3] == b"\xff\xd8\xff":
        fmt = "jpeg"
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        fmt = "png"
    else:
        raise LocalizeError(415, "unsupported_image_format", "the image is not a JPEG or PNG")
    header = _header(data, fmt)
    if header is None or header[0] == 0 or header[1] == 0:
        raise LocalizeError(422, "image_invalid", "the image cannot be decoded")
    width, height, exif = header
    if width * height > MAX_PHOTO_PIXELS:
        raise LocalizeError(
            413,
            "image_too_large",
            f"the image is {width}x{height} pixels, more than the limit of {MAX_PHOTO_PIXELS} pixels",
        )
    orientation, focal_35mm = _tiff_tags(exif) if exif else (None, None)
    if orientation is not None and not 1 <= orientation <= 8:
        orientation = None
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None or bgr.shape[1] != width or bgr.shape[0] != height:
        raise LocalizeError(422, "image_invalid", "the image cannot be decoded")
    rgb = cv2.cvtColor(_orient(bgr, orientation), cv2.COLOR_BGR2RGB)
    up_h, up_w = rgb.shape[:2]
    if given is not None:
        ok_focal = all(math.isfinite(v) and v > 0 for v in (given.fx, given.fy))
        ok_centre = (-0.5 <= given.cx < width - 0.5) and (-0.5 <= given.cy < height - 0.5)
        if not ok_focal:
            raise LocalizeError(
                422, "intrinsics_invalid", "intrinsics: focal lengths must be finite and positive"
            )
        if not ok_centre:
            raise LocalizeError(
                422, "intrinsics_invalid", "intrinsics: principal point lies outside the image"
            )
        return Photo(rgb, _orient_intrinsics(given, width, height, orientation), "request")
    if focal_35mm:
        f = focal_35mm / FULL_FRAME_DIAGONAL_MM * math.hypot(up_w, up_h)
        source = "exif"
    else:
        f = DEFAULT_FOCAL_FACTOR * max(up_w, up_h)
        source = "default"
    return Photo(rgb, Intrinsics(f, f, up_w / 2.0 - 0.5, up_h / 2.0 - 0.5), source)


# --- pixels ---------------------------------------------------------------------------------


def _triangle_weights(n_in, n_out):
    """Per output pixel: the input indices and normalised weights of the image crate's
    `resize(.., FilterType::Triangle)` (separable, support widened by the ratio when
    shrinking), computed in f32 as it does."""
    f32 = np.float32
    ratio = f32(n_in) / f32(n_out)
    sratio = max(ratio, f32(1.0))
    support = f32(1.0) * sratio
    centre = (np.arange(n_out, dtype=f32) + f32(0.5)) * ratio
    left = np.clip(np.floor(centre - support).astype(np.int64), 0, n_in - 1)
    right = np.clip(np.ceil(centre + support).astype(np.int64), left + 1, n_in)
    taps = int((right - left).max())
    index = left[:, None] + np.arange(taps)[None, :]
    valid = index < right[:, None]
    x = (index.astype(f32) - (centre - f32(0.5))[:, None]) / sratio
    w = np.where(valid & (np.abs(x) < 1.0), f32(1.0) - np.abs(x), f32(0.0)).astype(f32)
    w = (w / np.cumsum(w, axis=1, dtype=f32)[:, -1:]).astype(f32)  # summed in order, as Rust
    return np.minimum(index, n_in - 1), w


def resize_triangle(img, width, height):
    """The image crate's triangle-filter resize: rows first into f32, then columns, rounded."""
    h, w = img.shape[:2]
    rows, wr = _triangle_weights(h, height)
    cols, wc = _triangle_weights(w, width)
    src = img.astype(np.float32)
    tmp = np.zeros((height,) + src.shape[1:], np.float32)
    for k in range(rows.shape[1]):
        tmp += wr[:, k, None, None] * src[rows[:, k]]
    out = np.zeros((height, width) + src.shape[2:], np.float32)
    for k in range(cols.shape[1]):
        out += wc[None, :, k, None] * tmp[:, cols[:, k]]
    return np.floor(np.clip(out, 0.0, 255.0).astype(np.float64) + 0.5).astype(np.uint8)


# The Y row of moxcms's BT.709/D65 RGB-to-XYZ matrix as f32 bits: the luma weights the image
# crate's `into_luma8` uses for sRGB images.
_LUMA = np.array([1046069339, 1060574716, 1033097077], np.uint32).view(np.float32)


def to_gray(rgb):
    """The image crate's `into_luma8`: v / 255 in f32, r kr + g kg + b kb, x 255, rounded."""
    c = rgb.astype(np.float32) * np.float32(1.0 / 255.0)
    luma = (c[..., 0] * _LUMA[0] + c[..., 1] * _LUMA[1]) + c[..., 2] * _LUMA[2]
    return np.clip(np.floor((luma * np.float32(255.0)).astype(np.float64) + 0.5), 0, 255).astype(np.uint8)


# --- ORB (src/vision/orb.rs) ----------------------------------------------------------------


def extract_orb(gray, orb_config, max_features):
    """ORB with the keyframes' settings: over-detect 3x, keep an equal share of the strongest
    (Harris response) per grid cell, round-robin by rank, then describe. (uv n x 2, desc n x 32)."""
    height, width = gray.shape
    patch = int(orb_config["patch_size"])
    if width < 2 * patch or height < 2 * patch:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    if orb_config.get("clahe_clip", 0.0) > 0.0:
        gray = cv2.createCLAHE(float(orb_config["clahe_clip"]), (8, 8)).apply(gray)
    orb = cv2.ORB_create(
        nfeatures=max_features * 3,
        scaleFactor=float(orb_config["scale_factor"]),
        nlevels=int(orb_config["levels"]),
        edgeThreshold=patch,
        firstLevel=0,
        WTA_K=2,
        scoreType=cv2.ORB_HARRIS_SCORE,
        patchSize=patch,
        fastThreshold=int(orb_config["fast_threshold"]),
    )
    detected = orb.detect(gray, None)
    if not detected:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    cols, rows = int(orb_config["grid_cols"]), int(orb_config["grid_rows"])
    pts = cv2.KeyPoint_convert(detected).astype(np.float32).reshape(-1, 2)
    response = np.fromiter((k.response for k in detected), np.float32, len(detected))
    col = np.minimum((pts[:, 0] / np.float32(width) * np.float32(cols)).astype(np.int64), cols - 1)
    row = np.minimum((pts[:, 1] / np.float32(height) * np.float32(rows)).astype(np.int64), rows - 1)
    cell = row * cols + col
    n = len(detected)
    # Rank of each keypoint in its cell by response (stable), then every cell's best, every
    # cell's second, ...: the Rust round-robin, as one sort.
    by_cell = np.lexsort((np.arange(n), -response, cell))
    sorted_cells = cell[by_cell]
    starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank = np.empty(n, np.int64)
    rank[by_cell] = np.arange(n) - starts
    kept = np.lexsort((cell, rank))[:max_features]
    keypoints, descriptors = orb.compute(gray, [detected[i] for i in kept])
    if descriptors is None or not keypoints:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    return cv2.KeyPoint_convert(keypoints).astype(np.float32).reshape(-1, 2), descriptors


# --- matching (src/vision/matching.rs) ------------------------------------------------------


def match(query, train):
    """Hamming 2-NN with the ratio test, the 64-bit cap and the mutual check: (query idx, train
    idx). OpenCV's brute-force Hamming (`batchDistance`, what `BFMatcher` runs) gives each query
    its nearest two and each train descriptor its nearest query; ties go to the lower index, as
    in the Rust matcher."""
    if len(query) == 0 or len(train) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist, nearest = cv2.batchDistance(query, train, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    best = dist[:, 0].astype(np.float32)
    second = dist[:, 1].astype(np.float32)
    ok = (best <= MAX_DISTANCE) & (best < RATIO * second)
    q = np.nonzero(ok)[0]
    t = nearest[q, 0].astype(np.int64)
    if MUTUAL:
        _, back = cv2.batchDistance(train, query, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
        mutual = back[t, 0] == q
        q, t = q[mutual], t[mutual]
    return q, t


# --- PnP (src/vision/pnp.rs) ----------------------------------------------------------------


class _Rng:
    """synthetic::Rng (SplitMix64), so that RANSAC draws the same samples as the Rust service."""

    MASK = (1 << 64) - 1

    def __init__(self, seed):
        self.state = (seed ^ 0x9E37_79B9_7F4A_7C15) & self.MASK

    def next_u64(self):
        self.state = (self.state + 0x9E37_79B9_7F4A_7C15) & self.MASK
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58_476D_1CE4_E5B9) & self.MASK
        z = ((z ^ (z >> 27)) * 0x94D0_49BB_1331_11EB) & self.MASK
        return z ^ (z >> 31)


def _inlier_masks(rs, ts, k, points, uv, threshold):
    """Per pose (rs: h x 3 x 3, ts: h x 3), which correspondences reproject within `threshold`
    pixels in front of the camera: h x n booleans."""
    p = points @ rs.transpose(0, 2, 1) + ts[:, None, :]
    z = p[..., 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    du = k.fx * p[..., 0] / zs + k.cx - uv[:, 0]
    dv = k.fy * p[..., 1] / zs + k.cy - uv[:, 1]
    return front & (du * du + dv * dv <= threshold * threshold)


def _inliers(r, t, k, points, uv, threshold):
    return np.nonzero(_inlier_masks(r[None], t[None], k, points, uv, threshold)[0])[0]


def _refine_lm(rvec, tvec, points, uv, subset, kmat):
    rvec, tvec = cv2.solvePnPRefineLM(
        points[subset], uv[subset], kmat, None, rvec.copy(), tvec.copy(), criteria=LM_CRITERIA
    )
    return rvec, tvec


def _well_spread(points, uv, a, b, c):
    """Distinct, non-collinear 3D points (area > 1e-4) and image points over 2 px apart."""
    (ax, ay, az), (bx, by, bz), (cx, cy, cz) = points[a], points[b], points[c]
    ux, uy, uz = bx - ax, by - ay, bz - az
    vx, vy, vz = cx - ax, cy - ay, cz - az
    area = math.sqrt((uy * vz - uz * vy) ** 2 + (uz * vx - ux * vz) ** 2 + (ux * vy - uy * vx) ** 2)
    if not area > 1e-4:
        return False
    (pa, qa), (pb, qb), (pc, qc) = uv[a], uv[b], uv[c]
    return (
        math.hypot(pa - pb, qa - qb) > 2.0
        and math.hypot(pa - pc, qa - qc) > 2.0
        and math.hypot(pb - pc, qb - qc) > 2.0
    )


def _optimise(model, points, uv, k, kmat, rounds, go_on):
    """LM on the inliers and rescoring, at most ``rounds`` times: a refit with fewer inliers is
    dropped and ends it; ``go_on(old, new)`` says whether to continue after a kept refit (as
    pnp.rs's two loops)."""
    rvec, tvec, r, inliers = model
    for _ in range(rounds):
        try:
            rvec2, tvec2 = _refine_lm(rvec, tvec, points, uv, inliers, kmat)
        except cv2.error:
            break
        r2 = cv2.Rodrigues(rvec2)[0]
        more = _inliers(r2, tvec2.ravel(), k, points, uv, PNP_THRESHOLD_PX)
        if len(more) < len(inliers):
            break
        again = go_on(inliers, more)
        rvec, tvec, r, inliers = rvec2, tvec2, r2, more
        if not again:
            break
    return rvec, tvec, r, inliers


def solve_pnp_lo_ransac(points_in_world, uv, k):
    """LO-RANSAC around `solveP3P` (AP3P) with LM on each new best model's inliers, scored on
    every point, the same sampler and adaptive stop as the Rust service (see src/vision/pnp.rs
    for why not cv2.solvePnPRansac). (R, t) of camera_from_world, the inlier indices, the
    median inlier reprojection error; None when there are fewer than 20 inliers."""
    n = len(points_in_world)
    if n < max(PNP_MIN_INLIERS, 4):
        return None
    centre = np.cumsum(points_in_world, axis=0)[-1] / n
    points = points_in_world - centre
    kmat = k.matrix()
    rng = _Rng(0xB1A7_10C0 ^ n)
    plain_points, plain_uv = points.tolist(), uv.tolist()  # the sample checks in plain floats
    best = None  # (rvec, tvec, r, inliers)
    needed = PNP_ITERATIONS
    iterations = 0
    while iterations < min(needed, PNP_ITERATIONS):
        iterations += 1
        a, b, c = (rng.next_u64() % n for _ in range(3))
        if a in (b, c) or b == c:
            continue
        if not _well_spread(plain_points, plain_uv, a, b, c):
            continue
        sample = [a, b, c]
        try:
            count, rvecs, tvecs = cv2.solveP3P(points[sample], uv[sample], kmat, None, cv2.SOLVEPNP_AP3P)
        except cv2.error:
            continue
        h = min(max(count, 0), len(rvecs))
        if h == 0:
            continue
        # Score the sample's poses in one go; then take them in turn, as the Rust loop does.
        rs = np.array([cv2.Rodrigues(rvecs[i])[0] for i in range(h)])
        masks = _inlier_masks(
            rs, np.array([tvecs[i].ravel() for i in range(h)]), k, points, uv, PNP_THRESHOLD_PX
        )
        counts = np.count_nonzero(masks, axis=1)
        for i in range(h):
            if counts[i] < 4 or (best is not None and counts[i] <= len(best[3])):
                continue
            rvec, tvec, r = rvecs[i], tvecs[i], rs[i]
            inliers = np.nonzero(masks[i])[0]
            if PNP_REFINE:
                # Local optimisation: at most 3 rounds, while the inlier count grows.
                rvec, tvec, r, inliers = _optimise(
                    (rvec, tvec, r, inliers), points, uv, k, kmat, 3, lambda old, new: len(new) > len(old)
                )
            all_good = (len(inliers) / n) ** 3
            if all_good >= 1.0 - 1e-12:
                needed = iterations
            else:
                needed = max(math.ceil(math.log(1.0 - PNP_CONFIDENCE) / math.log(1.0 - all_good)), 1)
            best = (rvec, tvec, r, inliers)
    if best is None:
        return None
    rvec, tvec, r, inliers = best
    if PNP_REFINE:
        # The final fit, as pnp.rs: LM and rescoring until the inlier set stops changing.
        rvec, tvec, r, inliers = _optimise(
            (rvec, tvec, r, inliers), points, uv, k, kmat, 10, lambda old, new: not np.array_equal(new, old)
        )
    if len(inliers) < PNP_MIN_INLIERS:
        return None
    t = tvec.ravel()
    return r, t - r @ centre, inliers, _median_error(r, t, k, points[inliers], uv[inliers])


def solve_pnp_opencv(points_in_world, uv, k):
    """The variant a Python service would usually write: cv2.solvePnPRansac (AP3P, same
    threshold, iterations and confidence), then solvePnPRefineLM on its inliers. Not the Rust
    algorithm (see README.md); selected with BIMLOC_TWIN_PNP=opencv."""
    n = len(points_in_world)
    if n < max(PNP_MIN_INLIERS, 4):
        return None
    centre = points_in_world.mean(axis=0)
    points = points_in_world - centre
    kmat = k.matrix()
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points,
        uv,
        kmat,
        None,
        iterationsCount=PNP_ITERATIONS,
        reprojectionError=PNP_THRESHOLD_PX,
        confidence=PNP_CONFIDENCE,
        flags=cv2.SOLVEPNP_AP3P,
    )
    if not ok or inliers is None or len(inliers) < 4:
        return None
    rvec, tvec = _refine_lm(rvec, tvec, points, uv, inliers.ravel(), kmat)
    r = cv2.Rodrigues(rvec)[0]
    t = tvec.ravel()
    inliers = _inliers(r, t, k, points, uv, PNP_THRESHOLD_PX)
    if len(inliers) < PNP_MIN_INLIERS:
        return None
    return r, t - r @ centre, inliers, _median_error(r, t, k, points[inliers], uv[inliers])


def _median_error(r, t, k, points, uv):
    p = points @ r.T + t
    z = p[:, 2]
    err = np.where(
        z > 1e-9,
        np.hypot(
            k.fx * p[:, 0] / np.where(z > 1e-9, z, 1.0) + k.cx - uv[:, 0],
            k.fy * p[:, 1] / np.where(z > 1e-9, z, 1.0) + k.cy - uv[:, 1],
        ),
        np.inf,
    )
    return float(np.sort(err)[len(err) // 2])


# --- retrieval (src/localize/direct.rs) ----------------------------------------------------


def _bits(descriptors):
    """n x 256 bits (0/1) of n x 32-byte descriptors, numbered as the Rust code numbers them in
    its packed descriptors: bit b is bit b % 64 of little-endian word b / 64, which is bit b % 8
    of byte b / 8."""
    return np.unpackbits(descriptors, axis=1, bitorder="little")


def _packed(descriptors):
    """n x 4 u64 words (vision::pack: little-endian, 8 bytes each)."""
    return np.ascontiguousarray(descriptors).view("<u8").reshape(-1, 4)


class DirectIndex:
    """Every keyframe feature of the set, hashed: DirectIndex::build / query with
    DirectConfig::default(), the same bit positions (the same seeded draw), the same buckets
    (a stable counting sort by key), and the same nearest-8 list with its tie-breaking, so that
    the matches, and hence the votes, are the Rust service's."""

    def __init__(self, keyframes):
        """`keyframes`: per keyframe (descriptors n x 32 u8, points n x 3 f64), index order."""
        keyframes = keyframes or [(np.zeros((0, 32), np.uint8), np.zeros((0, 3)))]
        descriptors = np.concatenate([d for d, _ in keyframes])
        # The packed descriptors word by word: one array per u64 word gathers faster.
        self.words = [np.ascontiguousarray(_packed(descriptors)[:, w]) for w in range(4)]
        # Point3<f64>::cast::<f32>: rounded to nearest.
        self.points = np.concatenate([p for _, p in keyframes]).astype(np.float32)
        self.owner = np.concatenate([np.full(len(d), k, np.int32) for k, (d, _) in enumerate(keyframes)])
        n = len(descriptors)
        bits = min(max(DIRECT_BITS, 1), 24)
        # Keys draw from the 128 bits whose share of ones is nearest one half (ties: lower bit).
        # 256 x n: one bit of every feature per row (numbered as in _bits).
        by_bit = np.unpackbits(np.ascontiguousarray(descriptors.T), axis=0, bitorder="little")
        ones = by_bit.sum(axis=1, dtype=np.int64)
        skew = np.abs(ones / float(max(n, 1)) - 0.5)
        balanced = np.lexsort((np.arange(256), skew))[: max(128, bits)].tolist()
        rng = _Rng(DIRECT_SEED)
        keys = []
        for _ in range(DIRECT_TABLES):
            pool = list(balanced)  # `bits` distinct positions: a partial Fisher-Yates shuffle
            for i in range(bits):
                j = i + rng.next_u64() % (len(pool) - i)
                pool[i], pool[j] = pool[j], pool[i]
            keys.append(pool[:bits])
        self.keys = np.array(keys, np.int64).reshape(DIRECT_TABLES, bits)  # tables x bits
        self.weights = np.int64(1) << np.arange(bits, dtype=np.int64)
        buckets = 1 << bits
        key_type = np.uint16 if bits <= 16 else np.uint32  # 16 bits: numpy's stable sort is a radix sort
        order, starts = [], []
        for table in self.keys:
            keyed = np.zeros(n, key_type)
            for i, b in enumerate(table):
                keyed |= by_bit[b].astype(key_type) << key_type(i)
            # The counting sort's order: by key, and by feature index within a key.
            order.append(np.argsort(keyed, kind="stable").astype(np.int32))
            starts.append(np.concatenate([[0], np.cumsum(np.bincount(keyed, minlength=buckets))]))
        self.order = np.concatenate(order) if order else np.zeros(0, np.int32)  # table t at t * n
        self.starts = np.array(starts, np.int64).reshape(DIRECT_TABLES, buckets + 1)
        self.n = n

    def __len__(self):
        return self.n

    def query(self, descriptors):
        """(photo feature, set-wide feature) of every photo feature that has a match, in photo
        order. Per photo feature, the Rust loop scans its bucket in table 0, 1, ... (skipping
        buckets of more than 256) and keeps the 8 nearest distinct features, an equal distance
        going to the one met first. That is: the candidates sorted by (distance, first
        encounter), the first 8, which is what is computed here for all photo features at once."""
        nq, n, tables = len(descriptors), self.n, len(self.keys)
        none = np.zeros(0, np.int64), np.zeros(0, np.int64)
        if n == 0 or nq == 0:
            return none
        q_packed = _packed(descriptors)
        q_keys = _bits(descriptors)[:, self.keys].astype(np.int64) @ self.weights  # nq x tables
        t = np.arange(tables)[None, :]
        lo = self.starts[t, q_keys]
        size = self.starts[t, q_keys + 1] - lo
        size[size > DIRECT_MAX_BUCKET] = 0
        # Every (photo feature, candidate) pair in scan order: photo feature, table, bucket order.
        size = size.ravel()
        total = int(size.sum())
        if total == 0:
            return none
        seg_start = np.cumsum(size) - size
        within = np.arange(total) - np.repeat(seg_start, size)
        feature = np.take(self.order, np.repeat((lo + t * n).ravel(), size) + within)
        query = np.repeat(np.arange(nq), size.reshape(nq, tables).sum(axis=1))
        distance = np.zeros(total, np.int16)
        for w in range(4):
            x = np.take(np.ascontiguousarray(q_packed[:, w]), query)
            x ^= np.take(self.words[w], feature)
            distance += np.bitwise_count(x)
        # Only the pairs that can be among a photo feature's 8 nearest: a feature is met at most
        # once per table, so its 8 nearest distinct features lie within its 8 x 12 nearest pairs
        # (every pair at that distance kept, so that each kept feature keeps all its pairs).
        counts = np.cumsum(np.bincount(query * 257 + distance, minlength=nq * 257).reshape(nq, 257), axis=1)
        reach = np.where(
            counts[:, -1] >= DIRECT_KEEP * tables, np.argmax(counts >= DIRECT_KEEP * tables, axis=1), 256
        )
        kept = np.nonzero(distance <= reach[query])[0]
        # First encounters only, then by (photo feature, distance, encounter).
        _, first = np.unique(query[kept] * n + feature[kept], return_index=True)
        first = kept[first]
        first = first[np.argsort((query[first] * 257 + distance[first]) * total + first)]
        qs = query[first]
        rank = np.arange(len(first)) - np.searchsorted(qs, qs, side="left")
        keep = rank < DIRECT_KEEP
        near_f = np.full((nq, DIRECT_KEEP), -1, np.int64)
        near_d = np.full((nq, DIRECT_KEEP), np.iinfo(np.int64).max, np.int64)
        near_f[qs[keep], rank[keep]] = feature[first[keep]]
        near_d[qs[keep], rank[keep]] = distance[first[keep]]
        best_f, best_d = near_f[:, 0], near_d[:, 0]
        found = (best_f >= 0) & (best_d <= DIRECT_MAX_DISTANCE)
        # The ratio test against the nearest whose 3D point lies more than 0.15 m away (f32, as
        # nalgebra's norm_squared sums it: (x x + y y) + z z).
        at = self.points[np.maximum(best_f, 0)]
        diff = self.points[np.maximum(near_f[:, 1:], 0)] - at[:, None, :]
        far2 = (diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]) + diff[..., 2] * diff[..., 2]
        other = (near_f[:, 1:] >= 0) & (far2 > np.float32(DIRECT_MIN_SEPARATION * DIRECT_MIN_SEPARATION))
        has_second = other.any(axis=1)
        second = np.where(has_second, near_d[np.arange(nq), 1 + np.argmax(other, axis=1)], 0)
        ratio_ok = best_d.astype(np.float32) < DIRECT_RATIO * second.astype(np.float32)
        accepted = found & np.where(has_second, ratio_ok, best_d <= DIRECT_MAX_DISTANCE_ALONE)
        matched = np.nonzero(accepted)[0]
        return matched, best_f[matched]


# --- one photo's way (src/localize/mod.rs) --------------------------------------------------


def shortlist(index, coarse, top_k):
    """The `top_k` keyframes by distance (m) + viewing-angle difference (deg) / 30, among those
    looking within 100 degrees of the coarse pose's direction."""
    cos = np.clip(index.forwards @ coarse.forward(), -1.0, 1.0)
    visible = np.nonzero(np.degrees(np.arccos(cos)) <= MAX_VIEW_ANGLE_DEG)[0]
    distance = np.linalg.norm(index.positions[visible] - coarse.position, axis=1)
    angle = angle_between_deg(index.orientations[visible], coarse.orientation)
    score = distance + angle / DEGREES_PER_METRE
    order = np.argsort(score, kind="stable")[:top_k]
    return [index.keyframes[i] for i in visible[order]]


def _ms(since):
    return (time.perf_counter() - since) * 1000.0


def retrieve(index, descriptors, candidates, retrieval_k):
    """`candidates` plus the `retrieval_k` keyframes with the most votes (at least 4; ties: the
    keyframe first in the index) of the photo's hashed matches, those not already in."""
    if retrieval_k <= 0:
        return candidates
    _, features = index.direct.query(descriptors)
    votes = np.bincount(index.direct.owner[features], minlength=len(index.keyframes))
    ranked = np.nonzero(votes >= MIN_VOTES)[0]
    ranked = ranked[np.lexsort((ranked, -votes[ranked]))][:retrieval_k]
    ids = {kf.id for kf in candidates}
    return candidates + [index.keyframes[k] for k in ranked if index.keyframes[k].id not in ids]


def refine(index, photo, coarse, top_k, retrieval_k, max_features, pnp):
    """ORB on the (resampled) photo, the keyframes to match (the shortlist around the coarse
    pose, then retrieval's), matching and PnP: a dict of the refinement's results."""
    out = refine_failed(None)
    if not index.keyframes:
        out["reason"] = "no_keyframes"
        return out
    # Resample the photo to the keyframes' (median) focal length.
    started = time.perf_counter()
    scale = 1.0
    if RESAMPLE_PHOTO and index.median_fx > 0.0:
        s = min(max(index.median_fx / photo.intrinsics.fx, 0.2), 2.0)
        if abs(s - 1.0) > 0.1:
            scale = s
    if scale != 1.0:
        h, w = photo.rgb.shape[:2]
        nw, nh = max(math.floor(w * scale + 0.5), 1), max(math.floor(h * scale + 0.5), 1)
        scale = nw / w
        gray = to_gray(resize_triangle(photo.rgb, nw, nh))
        intrinsics = photo.intrinsics.scaled(scale)
    else:
        gray = to_gray(photo.rgb)
        intrinsics = photo.intrinsics
    uv_photo, desc_photo = extract_orb(gray, index.orb, max_features)
    out["features_ms"] = _ms(started)

    # The matching's time includes the shortlist and the retrieval, as the service's does.
    started = time.perf_counter()
    candidates = retrieve(index, desc_photo, shortlist(index, coarse, top_k), retrieval_k)
    if not candidates:
        out["reason"] = "no_keyframes"
        out["matching_ms"] = _ms(started)
        return out
    points, uvs, origin = [], [], []
    for k, kf in enumerate(candidates):
        q, t = match(desc_photo, kf.descriptors)
        uvs.append(uv_photo[q])
        points.append(kf.points_in_world[t])
        origin.append(np.full(len(q), k))
        out["keyframes"].append({"id": kf.id, "name": kf.name, "matches": len(q), "inliers": 0})
    points_in_world = np.concatenate(points)
    uv_in_image = np.concatenate(uvs).astype(np.float64)
    origin = np.concatenate(origin)
    out["matching_ms"] = _ms(started)
    out["correspondences"] = n = len(points_in_world)
    if n < MIN_MATCHES:
        out["reason"] = "too_few_matches"
        return out
    started = time.perf_counter()
    try:
        solution = pnp(points_in_world, uv_in_image, intrinsics)
    except cv2.error:
        out["pnp_ms"] = _ms(started)
        out["reason"] = "pnp_failed"
        return out
    out["pnp_ms"] = _ms(started)
    if solution is None:
        out["reason"] = "too_few_inliers"
        return out
    r, t, inliers, median_error = solution
    for k in origin[inliers]:
        out["keyframes"][k]["inliers"] += 1
    out["inliers"] = len(inliers)
    out["reprojection_error_px"] = median_error / scale
    out["pose"] = world_from_camera(r, t)
    return out


def space_at(spaces, position):
    """The smallest room whose footprint holds the position and whose z range (0.3 m slack) does."""
    x, y, z = position

    def contains(poly):
        inside = False
        for i in range(len(poly)):
            xi, yi = poly[i]
            xj, yj = poly[i - 1]
            if (yi > y) != (yj > y) and x < (xj - xi) * (y - yi) / (yj - yi) + xi:
                inside = not inside
        return inside

    def area(poly):
        return (
            abs(
                sum(
                    poly[i][0] * poly[(i + 1) % len(poly)][1] - poly[(i + 1) % len(poly)][0] * poly[i][1]
                    for i in range(len(poly))
                )
            )
            / 2.0
        )

    found = [s for s in spaces if s["z_min"] - 0.3 <= z <= s["z_max"] + 0.3 and contains(s["footprint"])]
    if not found:
        return None
    s = min(found, key=lambda s: area(s["footprint"]))
    return {"number": s["number"], "name": s["name"], "storey": s["storey"]}


def localize(index, image, intrinsics, prior, options, posenet, model_sha, pnp):
    """The whole way for one photo; the answer as the Rust service's JSON (without id/stored)."""
    total = time.perf_counter()
    started = time.perf_counter()
    photo = decode(image, intrinsics)
    decode_ms = _ms(started)
    started = time.perf_counter()
    if prior is not None:
        coarse, source = prior, "prior"
    elif posenet is not None:
        coarse, source = posenet.predict(photo.rgb), "posenet"
    else:
        raise LocalizeError(422, "no_coarse_pose", "the project has no PoseNet model; send a prior pose")
    coarse_ms = _ms(started)
    top_k = min(max(options["top_k"], 1), 64) if options.get("top_k") is not None else TOP_K
    # Retrieval is for PoseNet's coarse poses; a client's prior is trusted (off unless asked).
    retrieval_k = 0 if source == "prior" else RETRIEVAL_K
    if options.get("retrieval_k") is not None:
        retrieval_k = min(options["retrieval_k"], 64)
    max_features = (
        min(max(options["max_features"], 100), 10_000)
        if options.get("max_features") is not None
        else MAX_FEATURES
    )
    if not options.get("refine", True):
        result = refine_failed("refine_disabled")
    elif index is None:
        result = refine_failed("no_keyframes")
    else:
        result = refine(index, photo, coarse, top_k, retrieval_k, max_features, pnp)
    pose = result["pose"] or coarse
    h, w = photo.rgb.shape[:2]
    k = photo.intrinsics
    n = result["correspondences"]
    return {
        "pose": pose.json(),
        "frame": "world_from_camera",
        "refined": result["pose"] is not None,
        "reason": result["reason"],
        "coarse_pose": coarse.json(),
        "coarse_source": source,
        "inliers": result["inliers"],
        "inlier_ratio": result["inliers"] / n if n else 0.0,
        "reprojection_error_px": result["reprojection_error_px"],
        "correspondences": n,
        "keyframes": result["keyframes"],
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "source": photo.source},
        "image_size": [w, h],
        "space": space_at(index.spaces, pose.position) if index is not None else None,
        "timings_ms": {
            "decode": decode_ms,
            "coarse": coarse_ms,
            "features": result["features_ms"],
            "matching": result["matching_ms"],
            "pnp": result["pnp_ms"],
            "total": _ms(total),
        },
        "model_sha256": model_sha if source == "posenet" else None,
    }


def refine_failed(reason):
    return {
        "pose": None,
        "reason": reason,
        "inliers": 0,
        "correspondences": 0,
        "reprojection_error_px": None,
        "keyframes": [],
        "features_ms": 0.0,
        "matching_ms": 0.0,
        "pnp_ms": 0.0,
    }
