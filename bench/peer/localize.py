"""The peer: what a user would write in an afternoon instead of bimloc, with opencv-python and
PoseLib, given a keyframe dataset (docs/dataset-format.md) and a photo with its intrinsics and a
prior pose (an app's last fix):

1. the photo, decoded grey, resampled so that its focal length in pixels is the keyframes'
   median fx (its intrinsics scaled with it);
2. features of one kind, `orb` (cv2.ORB_create(2000, fastThreshold=7, edgeThreshold=19,
   patchSize=19)) or `sift` (RootSIFT: cv2.SIFT_create(2000, contrastThreshold=0.01),
   L1-normalised, square root); the keyframes' features are extracted once per (dataset, kind)
   and kept in memory, each with its 3D point lifted from the depth image
   (X = R * (depth * K^-1 [u v 1]) + C);
3. the 6 keyframes nearest the prior by (distance in m + angle in deg / 30), among those whose
   forward axis is within 100 deg of the prior's; without a prior, the 6 keyframes with the
   most ratio-test matches (step 4) of every keyframe in the set (exhaustive: what a script
   without a learned global descriptor can do; seconds a photo on a large set);
4. brute-force 2-NN matching (cv2.BFMatcher, NORM_HAMMING for ORB, NORM_L2 for RootSIFT) of the
   photo against each of them, ratio test 0.8, the surviving 2D-3D correspondences pooled;
5. poselib.estimate_absolute_pose (a 'PINHOLE' camera, max_reproj_error 3 px of the original
   photo, scaled to the resampled one; PoseLib's default iterations and refinement); the pose is
   accepted with at least 20 inliers.

Poses are world_from_camera in OpenCV camera axes (+x right, +y down, +z forward), quaternions
(qw, qx, qy, qz), as in the service's API; the answer has the fields of the service's localize
answer that the benchmarks read (`pose`, `refined`, `reason`, `coarse_pose`, `inliers`,
`correspondences`, `keyframes`, `intrinsics`, `timings_ms`). Not refined, the answer's pose is the
prior (without one: the pose of the keyframe with the most matches), as the service answers its
coarse pose.

    from localize import localize
    answer = localize("demo/keyframes", open("photo.jpg", "rb").read(),
                      {"fx": 554.26, "fy": 554.26, "cx": 319.5, "cy": 239.5}, prior, kind="sift")
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import poselib

KINDS = ("orb", "sift")
MAX_FEATURES = 2000
TOP_K = 6
DEGREES_PER_METRE = 30.0
MAX_VIEW_ANGLE_DEG = 100.0
RATIO = 0.8
MAX_REPROJ_PX = 3.0
MIN_INLIERS = 20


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


def pose_json(position, q):
    """A pose as the API writes it, with the canonical quaternion (qw >= 0)."""
    q = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return {
        "position": dict(zip("xyz", (float(v) for v in position), strict=True)),
        "orientation": dict(zip(("qw", "qx", "qy", "qz"), (float(v) for v in q), strict=True)),
    }


def pose_of(pose):
    """(position, rotation matrix) of an API pose dict."""
    p, o = pose["position"], pose["orientation"]
    return np.array([p["x"], p["y"], p["z"]], float), quat_to_matrix([o["qw"], o["qx"], o["qy"], o["qz"]])


# --- features -------------------------------------------------------------------------------


def extractor(kind):
    if kind == "orb":
        return cv2.ORB_create(MAX_FEATURES, fastThreshold=7, edgeThreshold=19, patchSize=19)
    if kind == "sift":
        return cv2.SIFT_create(MAX_FEATURES, contrastThreshold=0.01)
    raise ValueError(f"unknown feature kind {kind!r}: one of {KINDS}")


def matcher(kind):
    return cv2.BFMatcher(cv2.NORM_HAMMING if kind == "orb" else cv2.NORM_L2)


def features(detector, kind, gray):
    """(keypoint positions (N, 2) float64, descriptors) of a grey image; RootSIFT for sift."""
    keypoints, descriptors = detector.detectAndCompute(gray, None)
    if descriptors is None or not keypoints:
        width = 32 if kind == "orb" else 128
        return np.zeros((0, 2)), np.zeros((0, width), np.uint8 if kind == "orb" else np.float32)
    uv = np.array([k.pt for k in keypoints], dtype=np.float64)
    if kind == "sift":
        descriptors = descriptors / (np.abs(descriptors).sum(axis=1, keepdims=True) + 1e-7)
        descriptors = np.sqrt(descriptors).astype(np.float32)
    return uv, descriptors


# --- keyframes ------------------------------------------------------------------------------


@dataclass
class Keyframe:
    name: str
    position: np.ndarray  # camera centre in the world
    rotation: np.ndarray  # world_from_camera
    quaternion: list  # the same, (qw, qx, qy, qz) as poses.csv gives it
    points: np.ndarray  # (N, 3) world points of the features with depth
    descriptors: np.ndarray

    @property
    def forward(self):
        return self.rotation[:, 2]


class KeyframeSet:
    """A keyframe dataset's frames with their features of one kind, extracted once."""

    def __init__(self, directory, kind):
        directory = Path(directory)
        self.directory, self.kind = directory, kind
        self.keyframes, self._fxs, self.seconds = [], [], 0.0
        self.extend(directory)

    def extend(self, directory):
        """Adds the frames of another dataset (a capture appended to the renders), described with
        this set's kind. Depth may be smaller than the image (same aspect): each keypoint reads
        the depth pixel whose centre is nearest, as a user's script would."""
        directory = Path(directory)
        started = time.perf_counter()
        manifest = json.loads((directory / "manifest.json").read_text())
        camera, depth = manifest["camera"], manifest.get("depth") or {}
        if depth.get("encoding", "png16") != "png16":
            raise ValueError(f"{directory}: depth encoding {depth.get('encoding')!r}; the peer reads png16")
        scale = float(depth.get("scale", 0.001))
        kind = self.kind
        detector = extractor(kind)
        with open(directory / "poses.csv", newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        for row in rows:
            k = {c: float(row[c]) if row.get(c) else float(camera[c]) for c in ("fx", "fy", "cx", "cy")}
            self._fxs.append(k["fx"])
            image = next(directory.glob(f"rgb/{row['name']}.*"))
            gray = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
            depth_m = cv2.imread(str(directory / "depth" / f"{row['name']}.png"), cv2.IMREAD_UNCHANGED)
            uv, descriptors = features(detector, kind, gray)
            h, w = depth_m.shape
            sx, sy = w / gray.shape[1], h / gray.shape[0]
            col = np.clip(np.rint((uv[:, 0] + 0.5) * sx - 0.5).astype(int), 0, w - 1)
            line = np.clip(np.rint((uv[:, 1] + 0.5) * sy - 0.5).astype(int), 0, h - 1)
            d = depth_m[line, col].astype(np.float64) * scale
            keep = d > 0
            uv, d, descriptors = uv[keep], d[keep], descriptors[keep]
            in_camera = np.stack(
                [d * (uv[:, 0] - k["cx"]) / k["fx"], d * (uv[:, 1] - k["cy"]) / k["fy"], d], axis=1
            )
            position = np.array([float(row[c]) for c in "xyz"])
            quaternion = [float(row[c]) for c in ("qw", "qx", "qy", "qz")]
            rotation = quat_to_matrix(quaternion)
            self.keyframes.append(
                Keyframe(
                    row["name"], position, rotation, quaternion, in_camera @ rotation.T + position, descriptors
                )
            )
        self.median_fx = float(np.median(self._fxs))
        self.seconds += time.perf_counter() - started
        self.positions = np.array([k.position for k in self.keyframes])
        self.forwards = np.array([k.forward for k in self.keyframes])

    def feature_count(self):
        return sum(len(k.points) for k in self.keyframes)

    def nearest(self, position, rotation, top_k=TOP_K):
        """Indices of the top_k keyframes by distance + angle / 30 among those looking within
        100 deg of the pose's forward axis."""
        cos = np.clip(self.forwards @ rotation[:, 2], -1.0, 1.0)
        angle = np.degrees(np.arccos(cos))
        score = np.linalg.norm(self.positions - position, axis=1) + angle / DEGREES_PER_METRE
        score[angle > MAX_VIEW_ANGLE_DEG] = np.inf
        order = np.argsort(score, kind="stable")[:top_k]
        return [int(i) for i in order if np.isfinite(score[i])]


_SETS: dict[tuple[str, str], KeyframeSet] = {}


def keyframe_set(directory, kind="orb"):
    """The dataset's KeyframeSet for ``kind``, loaded on first use and kept in memory."""
    key = (str(Path(directory).resolve()), kind)
    if key not in _SETS:
        _SETS[key] = KeyframeSet(directory, kind)
    return _SETS[key]


# --- one photo ------------------------------------------------------------------------------


def _ms(since):
    return (time.perf_counter() - since) * 1000.0


def decode(image):
    """A grey image from encoded bytes, a path, or an array (BGR or grey) as it is."""
    if isinstance(image, np.ndarray):
        return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if isinstance(image, (str, Path)):
        image = Path(image).read_bytes()
    gray = cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise ValueError("the photo is not an image OpenCV can decode")
    return gray


def resample(gray, intrinsics, target_fx):
    """The photo scaled so that its fx is ``target_fx``, with its intrinsics and the scale."""
    s = target_fx / float(intrinsics["fx"])
    if abs(s - 1.0) < 1e-6:
        return gray, dict(intrinsics), 1.0
    h, w = gray.shape
    size = (max(1, round(w * s)), max(1, round(h * s)))
    gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    k = {
        "fx": intrinsics["fx"] * s,
        "fy": intrinsics["fy"] * s,
        "cx": (intrinsics["cx"] + 0.5) * s - 0.5,
        "cy": (intrinsics["cy"] + 0.5) * s - 0.5,
    }
    return gray, k, s


def localize(keyframes, image, intrinsics, prior, kind="orb"):
    """Localizes one photo. ``keyframes``: a dataset directory (its features are extracted on
    first use, then cached) or a KeyframeSet; ``image``: encoded bytes, a path or an array;
    ``intrinsics``: {fx, fy, cx, cy} of the photo as given (None: 1.2 x the longer side);
    ``prior``: an API pose dict (world_from_camera), or None (every keyframe is matched). Returns
    the answer dict (see the module's docstring)."""
    kf = keyframes if isinstance(keyframes, KeyframeSet) else keyframe_set(keyframes, kind)
    kind = kf.kind
    timings = {"decode": 0.0, "coarse": 0.0, "features": 0.0, "matching": 0.0, "pnp": 0.0}
    total = time.perf_counter()

    t = time.perf_counter()
    gray = decode(image)
    if intrinsics is None:  # as the service guesses without EXIF: f = 1.2 x the longer side
        h, w = gray.shape
        intrinsics = {"fx": 1.2 * max(w, h), "fy": 1.2 * max(w, h), "cx": (w - 1) / 2, "cy": (h - 1) / 2}
    gray, k, scale = resample(gray, intrinsics, kf.median_fx)
    timings["decode"] = _ms(t)

    t = time.perf_counter()
    uv, descriptors = features(extractor(kind), kind, gray)
    timings["features"] = _ms(t)

    bf = matcher(kind)

    def ratio_matches(frame):
        if len(descriptors) < 2 or len(frame.descriptors) < 2:
            return []
        return [
            m[0]
            for m in bf.knnMatch(descriptors, frame.descriptors, k=2)
            if len(m) == 2 and m[0].distance < RATIO * m[1].distance
        ]

    t = time.perf_counter()
    matched = {}
    if prior is not None:
        prior_position, prior_rotation = pose_of(prior)
        shortlist = kf.nearest(prior_position, prior_rotation)
        coarse, source = prior, "prior"
    else:
        for i, frame in enumerate(kf.keyframes):
            matched[i] = ratio_matches(frame)
        shortlist = sorted(matched, key=lambda i: (-len(matched[i]), i))[:TOP_K]
        best = kf.keyframes[shortlist[0]] if shortlist else None
        coarse = pose_json(best.position, best.quaternion) if best else None
        source = "exhaustive"
        timings["coarse"] = _ms(t)
    t = time.perf_counter()
    photo_uv, world, used = [], [], []
    for i in shortlist:
        frame = kf.keyframes[i]
        pairs = matched[i] if i in matched else ratio_matches(frame)
        photo_uv += [uv[m.queryIdx] for m in pairs]
        world += [frame.points[m.trainIdx] for m in pairs]
        used.append({"name": frame.name, "matches": len(pairs)})
    timings["matching"] = _ms(t)

    answer = {
        "pose": coarse,
        "frame": "world_from_camera",
        "refined": False,
        "reason": None,
        "coarse_pose": coarse,
        "coarse_source": source,
        "inliers": 0,
        "inlier_ratio": 0.0,
        "correspondences": len(world),
        "keyframes": used,
        "features": len(descriptors),
        "intrinsics": dict(k, scale=scale, width=int(gray.shape[1]), height=int(gray.shape[0])),
        "timings_ms": timings,
    }
    if not shortlist:
        answer["reason"] = "no_keyframes"
    elif len(descriptors) == 0:
        answer["reason"] = "features_failed"
    elif len(world) < MIN_INLIERS:
        answer["reason"] = "too_few_matches"
    else:
        t = time.perf_counter()
        camera = {
            "model": "PINHOLE",
            "width": int(gray.shape[1]),
            "height": int(gray.shape[0]),
            "params": [k["fx"], k["fy"], k["cx"], k["cy"]],
        }
        pose, info = poselib.estimate_absolute_pose(
            np.asarray(photo_uv), np.asarray(world), camera, {"max_reproj_error": MAX_REPROJ_PX * scale}, {}
        )
        timings["pnp"] = _ms(t)
        inliers = int(info.get("num_inliers", 0))
        mask = np.asarray(info.get("inliers", []), dtype=bool)
        if mask.size == len(world):
            at = 0
            for entry in used:
                entry["inliers"] = int(mask[at : at + entry["matches"]].sum())
                at += entry["matches"]
        answer["inliers"] = inliers
        answer["inlier_ratio"] = inliers / len(world)
        if inliers >= MIN_INLIERS:
            # poselib gives camera_from_world (x_cam = R X + t): the centre is -R^T t and the
            # world_from_camera quaternion the conjugate of pose.q.
            r, tvec = np.asarray(pose.R), np.asarray(pose.t)
            w, x, y, z = (float(v) for v in pose.q)
            answer["pose"] = pose_json(-r.T @ tvec, [w, -x, -y, -z])
            answer["refined"] = True
        else:
            answer["reason"] = "too_few_inliers"
    timings["total"] = _ms(total)
    return answer
