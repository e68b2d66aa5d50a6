"""The seeded prior that bench/accuracy and bench/peer send (harness.seeded_prior): exactly the
asked distance and angle off the true pose, and the same draw for the same (seed, photo)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import pose_error, quat_multiply, seeded_prior

TRUTH = {"position": [1.0, 2.0, 1.6], "orientation": [0.612372436, -0.612372436, 0.353553391, -0.353553391]}


def _as_answer(prior):
    return {"pose": prior}


@pytest.mark.parametrize(("metres", "degrees"), [(0.5, 10.0), (0.3, 10.0), (2.0, 45.0), (0.0, 0.0)])
def test_the_prior_is_exactly_that_far_off(metres, degrees):
    for name in ("q00000_2", "q00001_7", "k00_6_p0000_o0"):
        for seed in (0, 1, 7):
            dp, dr = pose_error(_as_answer(seeded_prior(TRUTH, name, metres, degrees, seed)), TRUTH)
            assert dp == pytest.approx(metres, abs=1e-9)
            assert dr == pytest.approx(degrees, abs=1e-5)


def test_the_draw_depends_on_seed_and_name_only():
    a = seeded_prior(TRUTH, "q00003_5", 0.5, 10.0, 0)
    assert a == seeded_prior(TRUTH, "q00003_5", 0.5, 10.0, 0)
    assert a != seeded_prior(TRUTH, "q00003_5", 0.5, 10.0, 1)
    assert a != seeded_prior(TRUTH, "q00004_4", 0.5, 10.0, 0)
    assert a["orientation"]["qw"] >= 0


def test_the_turn_is_composed_on_the_camera_side():
    """q_prior = q_true * q(axis, deg): the turn's axis is fixed in the camera frame."""
    prior = seeded_prior(TRUTH, "q00003_5", 0.0, 30.0, 3)
    q = np.array([prior["orientation"][c] for c in ("qw", "qx", "qy", "qz")])
    conj = np.array(TRUTH["orientation"]) * [1, -1, -1, -1]
    turn = quat_multiply(conj, q)  # q_true^-1 * q_prior
    assert math.degrees(2 * math.acos(min(1.0, abs(turn[0])))) == pytest.approx(30.0, abs=1e-6)
