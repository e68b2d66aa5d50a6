"""Training data for PoseNet: frames of a keyframe (or query) dataset, a seeded split, augmentations.

* **Frames.** ``rgb/<name>`` with its ``poses.csv`` pose; with ``semantic=True`` also
  ``semantic/<name>.png`` as an extra sample with the same pose (the paper's cross-domain
  samples). Label images become colours by class (a fixed palette keyed by the IFC class name),
  so the same class looks the same in every building.
* **Split.** 80/10/10 train/val/test by a seeded rule over *positions*: frames that share a
  camera centre (the orientations of one viewpoint) go to the same split, so a test frame never
  has a twin in training at the same spot. Positions are ordered by ``sha256(seed:x,y,z)``; the
  first 10 % (at least one) are test, the next 10 % (at least one) val, the rest train.
* **Augmentations** (batched, on the training device): a random crop of 80-100 % of the width
  and height resized to the input (``roi_align``), with the quaternion label turned towards the
  crop centre through the intrinsics; colour jitter (brightness, contrast, saturation, per-channel
  gain), Gaussian blur and sensor noise.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from .metrics import quat_multiply, quat_turning_z_to
from .posenet_model import IMAGENET_MEAN, IMAGENET_STD


@dataclass
class Frames:
    """A dataset's frames in memory: uint8 images [N,H,W,3], poses, and which are semantic."""

    names: list[str]
    images: np.ndarray
    positions: np.ndarray  # [N,3] world metres
    quats: np.ndarray  # [N,4] qw,qx,qy,qz, qw >= 0
    semantic: np.ndarray  # [N] bool
    intrinsics: dict
    rows: list[dict]

    def __len__(self) -> int:
        return len(self.names)


def read_manifest(dataset: Path) -> dict:
    return json.loads((Path(dataset) / "manifest.json").read_text())


def read_rows(dataset: Path) -> list[dict]:
    with open(Path(dataset) / "poses.csv", newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _image_path(folder: Path, name: str) -> Path:
    for ext in (".png", ".jpg", ".jpeg"):
        p = folder / f"{name}{ext}"
        if p.exists():
            return p
    raise FileNotFoundError(folder / f"{name}.png")


def class_colour(class_name: str) -> tuple[int, int, int]:
    """A fixed, well-spread RGB colour for an IFC class name (same in every dataset)."""
    h = hashlib.sha256(class_name.encode()).digest()
    return 40 + h[0] % 200, 40 + h[1] % 200, 40 + h[2] % 200


def colourise_semantic(label_rgb: np.ndarray, classes: dict[str, str]) -> np.ndarray:
    """``R = class`` label image -> a colour image (background black)."""
    lut = np.zeros((256, 3), np.uint8)
    for idx, name in classes.items():
        lut[int(idx)] = class_colour(name)
    return lut[label_rgb[..., 0]]


def pose_arrays(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    pos = np.array([[float(r[k]) for k in ("x", "y", "z")] for r in rows], np.float64)
    q = np.array([[float(r[k]) for k in ("qw", "qx", "qy", "qz")] for r in rows], np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return pos.reshape(-1, 3), q.reshape(-1, 4)


def split_of(rows: list[dict], seed: int = 0, fractions=(0.8, 0.1, 0.1)) -> list[str]:
    """``train``/``val``/``test`` per row, by position (see the module docstring)."""
    pos, _ = pose_arrays(rows)
    keys = [f"{p[0]:.3f},{p[1]:.3f},{p[2]:.3f}" for p in pos]
    groups = sorted(set(keys), key=lambda k: hashlib.sha256(f"{seed}:{k}".encode()).hexdigest())
    n = len(groups)
    n_test = max(1, round(fractions[2] * n)) if n >= 3 else 0
    n_val = max(1, round(fractions[1] * n)) if n >= 3 else 0
    which = {}
    for i, g in enumerate(groups):
        which[g] = "test" if i < n_test else ("val" if i < n_test + n_val else "train")
    return [which[k] for k in keys]


def load_frames(dataset: Path, split: str | None = None, seed: int = 0, semantic: bool = False) -> Frames:
    """The frames of ``dataset`` (one split of it, or all with ``split=None``), RGB first, then
    (with ``semantic``) the semantic renders of the same frames."""
    dataset = Path(dataset)
    manifest = read_manifest(dataset)
    rows = read_rows(dataset)
    if split is not None:
        rows = [r for r, s in zip(rows, split_of(rows, seed), strict=True) if s == split]
    pos, q = pose_arrays(rows)
    imgs = [np.asarray(Image.open(_image_path(dataset / "rgb", r["name"])).convert("RGB")) for r in rows]
    names = [r["name"] for r in rows]
    sem = [False] * len(rows)
    if semantic and (dataset / "semantic" / "labels.json").exists():
        classes = json.loads((dataset / "semantic" / "labels.json").read_text()).get("classes", {})
        for r in rows:
            lab = np.asarray(Image.open(dataset / "semantic" / f"{r['name']}.png").convert("RGB"))
            imgs.append(colourise_semantic(lab, classes))
        names += [f"{n}#semantic" for n in names]
        pos, q = np.concatenate([pos, pos]), np.concatenate([q, q])
        sem += [True] * len(rows)
        rows = rows + rows
    images = np.stack(imgs) if imgs else np.zeros((0, 1, 1, 3), np.uint8)
    return Frames(names, images, pos, q, np.array(sem, bool), manifest["camera"], rows)


def dataset_sha256(dataset: Path) -> str:
    """SHA-256 over the dataset's manifest, poses and images: each file's relative path and
    bytes, in sorted order (depth is left out: training does not read it)."""
    dataset = Path(dataset)
    h = hashlib.sha256()
    files = [dataset / "manifest.json", dataset / "poses.csv"]
    for sub in ("rgb", "semantic"):
        if (dataset / sub).is_dir():
            files += sorted(p for p in (dataset / sub).iterdir() if p.is_file())
    for p in files:
        h.update(str(p.relative_to(dataset)).encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


def resize_for_model(images: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear resize ignoring the aspect ratio (what the service does), uint8 [N,h,w,3]."""
    if images.shape[1:3] == (height, width):
        return images
    return np.stack(
        [np.asarray(Image.fromarray(im).resize((width, height), Image.BILINEAR)) for im in images]
    )


def normalise(images_uint8: np.ndarray, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> np.ndarray:
    """uint8 [N,H,W,3] -> float32 [N,3,H,W], ``(v / 255 - mean) / std``."""
    x = images_uint8.astype(np.float32).transpose(0, 3, 1, 2) / 255.0
    m = np.asarray(mean, np.float32).reshape(1, 3, 1, 1)
    s = np.asarray(std, np.float32).reshape(1, 3, 1, 1)
    return ((x - m) / s).astype(np.float32)


# --------------------------------------------------------------------------- batched augmentation


def crop_boxes(rng: np.random.Generator, n: int, width: int, height: int, scale=(0.8, 1.0)) -> np.ndarray:
    """Random crops [n, 4] (x0, y0, x1, y1) in pixel-edge coordinates, same aspect as the image."""
    s = rng.uniform(scale[0], scale[1], n)
    w, h = s * width, s * height
    x0 = rng.uniform(0, 1, n) * (width - w)
    y0 = rng.uniform(0, 1, n) * (height - h)
    return np.stack([x0, y0, x0 + w, y0 + h], axis=1)


def quats_for_crops(q: np.ndarray, boxes: np.ndarray, intr: dict) -> np.ndarray:
    """Labels for cropped images: the camera turned so that its axis goes through the crop centre.

    A crop centred at pixel ``(u, v)`` (centres at integers, so edge coordinate ``x`` is pixel
    ``x - 0.5``) sees along ``d = ((u - cx) / fx, (v - cy) / fy, 1)``; the new camera is
    ``R' = R * R_delta`` with ``R_delta`` the shortest arc from +z to ``d`` (exact for the
    optical axis, a small-angle approximation elsewhere in the crop)."""
    u = (boxes[:, 0] + boxes[:, 2]) / 2 - 0.5
    v = (boxes[:, 1] + boxes[:, 3]) / 2 - 0.5
    d = np.stack([(u - intr["cx"]) / intr["fx"], (v - intr["cy"]) / intr["fy"], np.ones_like(u)], axis=1)
    out = quat_multiply(q, quat_turning_z_to(d))
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 0] < 0] *= -1
    return out


class Augmenter:
    """Crops, colour jitter, blur and noise on a batch of uint8 images held as a torch tensor."""

    def __init__(
        self, size: int, intr: dict, crop_scale=(0.8, 1.0), augment: bool = True, seed: int = 0, strength=1.0
    ):
        self.strength = strength
        self.size = size
        self.intr = intr
        self.crop_scale = crop_scale
        self.augment = augment
        self.rng = np.random.default_rng(seed)

    def __call__(self, images_u8, quats: np.ndarray, device):
        """``images_u8`` torch uint8 [B,H,W,3] -> (normalised float [B,3,S,S], quaternion labels)."""
        import torch
        from torchvision.ops import roi_align

        b, h, w = images_u8.shape[0], images_u8.shape[1], images_u8.shape[2]
        x = images_u8.to(device).permute(0, 3, 1, 2).float() / 255.0
        if self.augment:
            boxes = crop_boxes(self.rng, b, w, h, self.crop_scale)
            quats = quats_for_crops(quats, boxes, self.intr)
        else:
            boxes = np.tile([0.0, 0.0, w, h], (b, 1))
        rois = torch.tensor(
            np.concatenate([np.arange(b)[:, None], boxes], 1), dtype=torch.float32, device=device
        )
        ratio = max(1, math.ceil(max(h, w) / self.size))
        x = roi_align(x, rois, (self.size, self.size), spatial_scale=1.0, sampling_ratio=ratio, aligned=True)
        if self.augment:
            x = self._photometric(x, torch)
        mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
        return (x - mean) / std, quats

    def _photometric(self, x, torch):
        b = x.shape[0]
        r = self.rng

        k = self.strength

        def per(lo, hi, shape=(b, 1, 1, 1)):  # a range around 1 (or from 0) narrowed by strength
            mid = 1.0 if lo < 1.0 < hi else lo
            lo, hi = mid + k * (lo - mid), mid + k * (hi - mid)
            return torch.tensor(r.uniform(lo, hi, shape), dtype=x.dtype, device=x.device)

        x = x * per(0.6, 1.4)  # brightness
        m = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - m) * per(0.6, 1.4) + m  # contrast
        g = x.mean(dim=1, keepdim=True)
        x = (x - g) * per(0.5, 1.5) + g  # saturation
        x = x * per(0.85, 1.15, (b, 3, 1, 1))  # white balance
        blur = r.uniform(0, 1, b) < 0.4 * k
        if blur.any():
            from torchvision.transforms.v2.functional import gaussian_blur

            sigma = float(r.uniform(0.4, 1.2)) * self.size / 128
            k = 2 * math.ceil(2 * sigma) + 1
            idx = torch.tensor(np.flatnonzero(blur), device=x.device)
            x[idx] = gaussian_blur(x[idx], [k, k], [sigma, sigma])
        x = x + torch.randn_like(x) * per(0.0, 0.04)  # sensor noise
        return x.clamp(0.0, 1.0)
