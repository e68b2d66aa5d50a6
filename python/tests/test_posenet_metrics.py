"""PoseNet losses and pose metrics on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bimloc_pipeline import metrics
from bimloc_pipeline.frames import matrix_from_quat
from bimloc_pipeline.posenet_data import quats_for_crops, split_of


def quat_axis_angle(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    h = math.radians(deg) / 2
    return np.array([math.cos(h), *(math.sin(h) * axis)])


def test_rotation_error_sign_ambiguity():
    q = quat_axis_angle([0.3, -0.5, 0.8], 37.0)
    assert metrics.rotation_error_deg(q, -q) == pytest.approx(0.0, abs=1e-6)
    assert metrics.rotation_error_deg(q, q) == pytest.approx(0.0, abs=1e-6)
    # 170 deg apart, either sign: 170, never 190
    a, b = quat_axis_angle([1, 0, 0], 0), quat_axis_angle([1, 0, 0], 170)
    assert metrics.rotation_error_deg(a, b) == pytest.approx(170.0, abs=1e-6)
    assert metrics.rotation_error_deg(a, -b) == pytest.approx(170.0, abs=1e-6)
    # not unit length: normalised first
    assert metrics.rotation_error_deg(3 * a, b) == pytest.approx(170.0, abs=1e-6)


def test_rotation_error_near_0_and_180():
    ident = np.array([1.0, 0, 0, 0])
    for deg in (1e-4, 1e-2, 0.5):
        assert metrics.rotation_error_deg(ident, quat_axis_angle([0, 0, 1], deg)) == pytest.approx(
            deg, rel=1e-6
        )
    for deg in (179.0, 179.99, 180.0):
        assert metrics.rotation_error_deg(ident, quat_axis_angle([0, 1, 0], deg)) == pytest.approx(
            deg, abs=1e-6
        )
    # 190 deg one way is 170 deg the other
    assert metrics.rotation_error_deg(ident, quat_axis_angle([0, 1, 0], 190.0)) == pytest.approx(
        170.0, abs=1e-6
    )
    # batched
    e = metrics.rotation_error_deg(np.tile(ident, (2, 1)), np.stack([ident, quat_axis_angle([1, 0, 0], 90)]))
    np.testing.assert_allclose(e, [0.0, 90.0], atol=1e-6)


def test_translation_error_recall_and_summary():
    t = metrics.translation_error([[0, 0, 0], [1, 1, 1]], [[3, 4, 0], [1, 1, 1]])
    np.testing.assert_allclose(t, [5.0, 0.0])
    t_err = np.array([0.01, 0.2, 0.4, 0.9, 4.0, 10.0])
    r_err = np.array([1.0, 3.0, 4.0, 9.0, 9.0, 1.0])
    assert metrics.recall(t_err, r_err, 0.05, 5) == pytest.approx(1 / 6)
    assert metrics.recall(t_err, r_err, 0.25, 2) == pytest.approx(1 / 6)  # 0.2 m but 3 deg: out
    assert metrics.recall(t_err, r_err, 0.5, 5) == pytest.approx(3 / 6)
    assert metrics.recall(t_err, r_err, 1.0, 10) == pytest.approx(4 / 6)
    assert metrics.recall(t_err, r_err, 5.0, 10) == pytest.approx(5 / 6)
    s = metrics.summarize(t_err, r_err)
    assert s["median_translation_m"] == pytest.approx(0.65)
    assert s["mean_rotation_deg"] == pytest.approx(27 / 6)
    assert set(s["recall"]) == {"5cm_5deg", "25cm_2deg", "50cm_5deg", "1m_10deg", "5m_10deg"}
    assert metrics.summarize([], [])["count"] == 0


def test_losses_hand_computed():
    torch = pytest.importorskip("torch")
    pp = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    tp = torch.tensor([[3.0, 4.0, 0.0], [1.0, 2.0, 3.0]])
    tq = torch.tensor([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    # predictions are normalised first, and -q is as good as q
    pq = torch.tensor([[2.0, 0.0, 0.0, 0.0], [-0.5, 0.0, 0.0, 0.0]])
    t, r = metrics.pose_terms(pp, pq, tp, tq)
    np.testing.assert_allclose(t.numpy(), [5.0, 0.0])
    np.testing.assert_allclose(r.numpy(), [0.0, 0.0], atol=1e-7)
    # 90 deg about z: |q - q'| = 2 sin(22.5 deg)
    q90 = torch.tensor(quat_axis_angle([0, 0, 1], 90)[None], dtype=torch.float32)
    _, r = metrics.pose_terms(pp[:1], q90, tp[:1], tq[:1])
    assert float(r) == pytest.approx(2 * math.sin(math.radians(22.5)), rel=1e-6)
    assert metrics.quat_error_for_angle(90) == pytest.approx(float(r), rel=1e-6)
    # sign-invariant near 180 deg: -q of a 179 deg turn is 1 deg from the identity's far side
    q179 = torch.tensor(quat_axis_angle([1, 0, 0], 179)[None], dtype=torch.float32)
    _, r1 = metrics.pose_terms(pp[:1], q179, tp[:1], tq[:1])
    _, r2 = metrics.pose_terms(pp[:1], -q179, tp[:1], tq[:1])
    assert float(r1) == pytest.approx(float(r2)) == pytest.approx(metrics.quat_error_for_angle(179), rel=1e-5)
    # beta loss: mean(t + beta r)
    pq2 = torch.cat([q90, tq[1:]])
    loss = metrics.beta_loss(pp, pq2, tp, tq, beta=10.0)
    assert float(loss) == pytest.approx((5.0 + 10 * metrics.quat_error_for_angle(90)) / 2, rel=1e-6)
    # learned loss at s_x = s_q = 0 is mean(t) + mean(r); s shifts it by exp(-s) and +s
    zero = torch.tensor(0.0)
    ll = metrics.learned_loss(pp, pq2, tp, tq, zero, zero)
    assert float(ll) == pytest.approx(2.5 + metrics.quat_error_for_angle(90) / 2, rel=1e-6)
    ll = metrics.learned_loss(pp, pq2, tp, tq, torch.tensor(1.0), torch.tensor(-3.0))
    want = 2.5 * math.exp(-1) + 1 + metrics.quat_error_for_angle(90) / 2 * math.exp(3) - 3
    assert float(ll) == pytest.approx(want, rel=1e-6)


def test_crop_labels_turn_the_camera_towards_the_crop_centre():
    intr = {"fx": 100.0, "fy": 100.0, "cx": 31.5, "cy": 23.5}
    q = quat_axis_angle([0.2, 1.0, -0.3], 50)[None]
    # the full image: unchanged
    np.testing.assert_allclose(quats_for_crops(q, np.array([[0.0, 0.0, 64.0, 48.0]]), intr), q, atol=1e-12)
    # a crop whose centre is pixel (41.5, 23.5): 10 px right of the principal point
    box = np.array([[10.0, 0.0, 74.0, 48.0]])
    q2 = quats_for_crops(q, box, intr)[0]
    axis_world = matrix_from_quat(q2) @ [0, 0, 1]
    want = matrix_from_quat(q[0]) @ np.array([0.1, 0.0, 1.0])
    np.testing.assert_allclose(axis_world, want / np.linalg.norm(want), atol=1e-12)
    assert metrics.rotation_error_deg(q2, q[0]) == pytest.approx(math.degrees(math.atan(0.1)), rel=1e-9)


def test_split_is_seeded_by_position():
    rows = [
        {"x": str(i // 3), "y": "0", "z": "1.6", "qw": "1", "qx": "0", "qy": "0", "qz": "0"}
        for i in range(3 * 50)
    ]
    s = split_of(rows, seed=0)
    assert s == split_of(rows, seed=0)
    assert s != split_of(rows, seed=1)
    for i in range(0, len(rows), 3):  # the orientations of one position share a split
        assert len(set(s[i : i + 3])) == 1
    assert (s.count("train"), s.count("val"), s.count("test")) == (120, 15, 15)
    small = split_of(rows[:12], seed=0)  # 4 positions: still one val and one test position
    assert small.count("val") == 3 and small.count("test") == 3
