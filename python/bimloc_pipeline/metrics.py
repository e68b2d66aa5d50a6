"""Pose errors, recalls and PoseNet losses: pure functions, numpy for metrics, torch for losses.

Quaternions are ``(qw, qx, qy, qz)`` (Hamilton, ``world_from_camera``, as in ``poses.csv``).
``q`` and ``-q`` are the same rotation, so every function here is invariant to the sign of either
quaternion: the rotation error is ``2 acos(|<q1, q2>|)`` and the losses take the nearer of
``q`` and ``-q``.
"""

from __future__ import annotations

import math

import numpy as np

#: (metres, degrees) thresholds reported by ``evaluate``.
RECALL_THRESHOLDS: tuple[tuple[float, float], ...] = (
    (0.05, 5.0),
    (0.25, 2.0),
    (0.50, 5.0),
    (1.0, 10.0),
    (5.0, 10.0),
)


def normalize_quat(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rotation_error_deg(q_pred: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Angle of the rotation between two (not necessarily unit) quaternions, degrees, in [0, 180].

    Uses ``2 atan2(|v|, |w|)`` of the relative quaternion rather than ``2 acos(|dot|)``: acos is
    ill-conditioned near 0 deg (a float error of 1e-8 in the dot gives 0.016 deg)."""
    a = normalize_quat(q_pred)
    b = normalize_quat(q_true)
    a, b = np.broadcast_arrays(a, b)
    # relative quaternion r = conj(b) * a
    bw, bv = b[..., :1], -b[..., 1:]
    aw, av = a[..., :1], a[..., 1:]
    rw = bw * aw - np.sum(bv * av, axis=-1, keepdims=True)
    rv = bw * av + aw * bv + np.cross(bv, av)
    ang = 2.0 * np.arctan2(np.linalg.norm(rv, axis=-1), np.abs(rw[..., 0]))
    return np.degrees(ang)


def translation_error(p_pred: np.ndarray, p_true: np.ndarray) -> np.ndarray:
    """Euclidean distance between camera centres (the units of the inputs, metres here)."""
    return np.linalg.norm(np.asarray(p_pred, float) - np.asarray(p_true, float), axis=-1)


def recall(t_err: np.ndarray, r_err: np.ndarray, t_max: float, r_max_deg: float) -> float:
    """Fraction of poses within ``t_max`` metres and ``r_max_deg`` degrees (0 for no poses)."""
    t_err, r_err = np.asarray(t_err), np.asarray(r_err)
    if t_err.size == 0:
        return 0.0
    return float(np.mean((t_err <= t_max) & (r_err <= r_max_deg)))


def recall_key(t_max: float, r_max_deg: float) -> str:
    t = f"{round(t_max * 100)}cm" if t_max < 1 else f"{t_max:g}m"
    return f"{t}_{r_max_deg:g}deg"


def summarize(t_err: np.ndarray, r_err: np.ndarray) -> dict:
    """Median/mean errors and the recalls at :data:`RECALL_THRESHOLDS`."""
    t_err, r_err = np.asarray(t_err, float), np.asarray(r_err, float)
    n = int(t_err.size)
    out: dict[str, object] = {"count": n}
    if n == 0:
        return out
    out.update(
        median_translation_m=float(np.median(t_err)),
        mean_translation_m=float(np.mean(t_err)),
        median_rotation_deg=float(np.median(r_err)),
        mean_rotation_deg=float(np.mean(r_err)),
        recall={recall_key(t, r): recall(t_err, r_err, t, r) for t, r in RECALL_THRESHOLDS},
    )
    return out


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``(w, x, y, z)`` quaternions (broadcasting)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_turning_z_to(d: np.ndarray) -> np.ndarray:
    """Shortest-arc quaternion taking the camera's +z axis to direction(s) ``d`` [..., 3]."""
    d = np.asarray(d, float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    # axis z x d = (-dy, dx, 0); half-angle form: q = (1 + dz, -dy, dx, 0) normalised
    q = np.stack([1.0 + d[..., 2], -d[..., 1], d[..., 0], np.zeros_like(d[..., 0])], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- torch losses


def _torch():
    import torch

    return torch


def pose_terms(pred_pos, pred_q, true_pos, true_q):
    """Per-sample ``|x - x'|_2`` and the sign-invariant ``min(|q - q'/|q'||, |q + q'/|q'||)``.

    ``pred_q`` need not be unit length; ``true_q`` is. Returns two tensors of shape [N]."""
    torch = _torch()
    qn = pred_q / pred_q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    t = (pred_pos - true_pos).norm(dim=-1)
    r = torch.minimum((qn - true_q).norm(dim=-1), (qn + true_q).norm(dim=-1))
    return t, r


def beta_loss(pred_pos, pred_q, true_pos, true_q, beta: float):
    """PoseNet (Kendall et al. 2015): mean of ``|x - x'| + beta |q - q'/|q'||``."""
    t, r = pose_terms(pred_pos, pred_q, true_pos, true_q)
    return (t + beta * r).mean()


def learned_loss(pred_pos, pred_q, true_pos, true_q, s_x, s_q):
    """Learned homoscedastic weighting (Kendall & Cipolla 2017):
    ``|x - x'| exp(-s_x) + s_x + |q - q'/|q'|| exp(-s_q) + s_q`` (means over the batch)."""
    torch = _torch()
    t, r = pose_terms(pred_pos, pred_q, true_pos, true_q)
    return t.mean() * torch.exp(-s_x) + s_x + r.mean() * torch.exp(-s_q) + s_q


def quat_error_for_angle(angle_deg: float) -> float:
    """``|q - q'|`` of two unit quaternions ``angle_deg`` apart (the nearer sign): 2 sin(angle/4)."""
    return 2.0 * math.sin(math.radians(angle_deg) / 4.0)
