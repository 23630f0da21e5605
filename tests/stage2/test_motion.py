"""Stage 2's motion helpers: the latency-compensated goal."""

import math

import numpy as np
import pytest

from rephoto.stage2.motion import compensated_goal


def test_a_late_frame_steps_from_where_the_drone_was_when_it_was_captured():
    p, v = np.array([1.0, 2.0, -1.5]), np.array([0.1, 0.0, -0.05])
    goal = compensated_goal(p, v, 0.2, np.array([0.03, 0.0, 0.0]), math.pi / 2)  # 3 cm forward, facing east
    assert goal == pytest.approx([1.0 - 0.02, 2.0 + 0.03, -1.5 + 0.01])


def test_no_lag_or_no_velocity_is_the_plain_step():
    p = np.array([0.0, 0.0, -1.0])
    d = np.array([0.0, 0.05, 0.0])
    assert compensated_goal(p, np.zeros(3), 0.3, d, 0.0) == pytest.approx([0.0, 0.05, -1.0])
    assert compensated_goal(p, np.full(3, np.nan), 0.3, d, 0.0) == pytest.approx([0.0, 0.05, -1.0])
    assert compensated_goal(p, np.ones(3), -1.0, d, 0.0) == pytest.approx([0.0, 0.05, -1.0])
