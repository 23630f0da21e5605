"""Stage 2's motion helpers: the latency-compensated goal, where the drone was, the capture servo's setpoint."""

import math

import numpy as np
import pytest

from rephoto.stage2.motion import ServoGoal, compensated_goal, position_then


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


class _History:
    """A drone whose telemetry history says it was at x = time_s metres north."""

    def position_at(self, t):
        return np.array([t, 0.0, -1.0]) if 0.0 <= t <= 10.0 else np.full(3, np.nan)

    def telemetry(self):
        class T:
            position_ned = np.array([10.0, 0.0, -1.0])
            velocity_ned = np.array([1.0, 0.0, 0.0])
            yaw = 0.0
        return T()


def test_where_the_drone_was_comes_from_its_history_else_from_its_velocity():
    drone = _History()
    assert position_then(drone, 4.0, 6.0) == pytest.approx([4.0, 0.0, -1.0])  # the history, not 10 - 1·6
    assert position_then(drone, 12.0, 0.5) == pytest.approx([9.5, 0.0, -1.0])  # outside it: now - v·lag


def _servo_flight(law, follow: float, drift_m: float, looks: int = 60) -> float:
    """A drone that covers ``follow`` of the way to its latest setpoint per look, whose estimate drifts
    ``drift_m`` per look (the viewpoint moves that much in its frame); the mean error over the last 20 looks."""
    x, target, goal, errors = np.zeros(3), np.array([0.10, 0.05, 0.0]), None, []
    for k in range(looks):
        error = target - x
        errors.append(float(np.linalg.norm(error)))
        goal = law(x, error, goal, 0.4 * k)  # a look every 0.4 s
        x = x + follow * (goal - x)
        target = target + np.array([drift_m, 0.0, 0.0])
    return float(np.mean(errors[-20:]))


def test_the_servo_goal_reaches_a_slow_follower_that_a_step_from_here_leaves_short():
    servo = ServoGoal(gain=0.5, max_step_m=0.1, deadband_m=0.0)

    def running(x, error, goal, t):
        return servo.update(x, error)  # without times: no drift tracked

    def from_here(x, error, goal, t):  # the old law: each step from where the drone is now
        return x + 0.5 * error

    slow_new, slow_old = _servo_flight(running, 0.3, 0.005), _servo_flight(from_here, 0.3, 0.005)
    assert slow_new < 0.7 * slow_old, (slow_new, slow_old)
    assert slow_new < 0.025
    servo = ServoGoal(gain=0.5, max_step_m=0.1, deadband_m=0.0)
    assert _servo_flight(running, 1.0, 0.0) < 1e-4  # a drone that arrives at once: the same end


def test_the_servo_goal_is_capped_and_holds_inside_its_deadband():
    servo = ServoGoal(gain=1.0, max_step_m=0.05, deadband_m=0.004)
    first = servo.update(np.zeros(3), np.array([0.3, 0.0, 0.0]))
    assert first == pytest.approx([0.05, 0.0, 0.0])
    assert servo.update(np.zeros(3), np.array([0.052, 0.0, 0.0])) is None  # 2 mm from the setpoint
    assert servo.goal == pytest.approx([0.05, 0.0, 0.0])


def test_tracking_the_viewpoints_drift_takes_out_most_of_a_slow_followers_lag():
    plain, tracked = ServoGoal(gain=0.5, max_step_m=0.1, deadband_m=0.0), ServoGoal(0.5, 0.1, 0.0)

    def untimed(x, error, goal, t):
        return plain.update(x, error)

    def timed(x, error, goal, t):
        return tracked.update(x, error, t, t)

    lagging, leading = _servo_flight(untimed, 0.3, 0.005, looks=80), _servo_flight(timed, 0.3, 0.005, looks=80)
    assert leading < 0.4 * lagging, (leading, lagging)  # 5 mm a look of estimate wander: 2.2 cm -> 0.4 cm
    assert float(np.linalg.norm(tracked.drift)) == pytest.approx(0.005 / 0.4, rel=0.2)
    still = ServoGoal(0.5, 0.1, 0.0)
    assert _servo_flight(lambda x, e, g, t: still.update(x, e, t, t), 0.3, 0.0) < 1e-4  # no wander: no drift
