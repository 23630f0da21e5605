import numpy as np
import pytest

from rephoto.stage1.pid import PID, PIDConfig, PoseController, PoseControllerConfig


def _simulate(pid, setpoint, steps, dt=0.05, tau=0.5, x0=0.0, disturbance=0.0):
    """First-order plant: velocity follows the command with time constant tau."""
    x, v = x0, 0.0
    xs, us = [], []
    for _ in range(steps):
        u = pid.update(setpoint, x, dt)
        v += (u - v) * dt / tau
        x += (v + disturbance) * dt
        xs.append(x)
        us.append(u)
    return np.array(xs), np.array(us)


def test_converges_on_first_order_plant_and_respects_limits():
    pid = PID(PIDConfig(kp=1.2, ki=0.2, kd=0.1, output_limit=0.5))
    xs, us = _simulate(pid, 3.0, 600)
    assert abs(xs[-1] - 3.0) < 0.02
    assert np.all(np.abs(us) <= 0.5 + 1e-12)
    assert xs.max() < 3.0 * 1.1  # modest overshoot


def test_integral_removes_steady_state_error_under_disturbance():
    pid = PID(PIDConfig(kp=1.0, ki=0.5, kd=0.0, output_limit=1.0, integral_limit=1.0))
    xs, _ = _simulate(pid, 1.0, 1500, disturbance=-0.2)
    assert abs(xs[-1] - 1.0) < 0.01
    p_only = PID(PIDConfig(kp=1.0, ki=0.0, kd=0.0))
    xs_p, _ = _simulate(p_only, 1.0, 1500, disturbance=-0.2)
    assert abs(xs_p[-1] - 1.0) > 0.1


def test_anti_windup_limits_overshoot_after_long_saturation():
    cfg = PIDConfig(kp=1.0, ki=0.5, kd=0.0, output_limit=0.3, integral_limit=10.0)
    pid = PID(cfg)
    xs, _ = _simulate(pid, 10.0, 2000)
    assert abs(pid.config.ki * pid.integral) < 0.3 + 1e-9  # integral not wound up during saturation
    assert xs.max() < 10.5


def test_derivative_on_measurement_has_no_setpoint_kick():
    pid = PID(PIDConfig(kp=0.0, ki=0.0, kd=5.0, output_limit=100.0, derivative_tau=0.0))
    pid.update(0.0, 0.0, 0.1)
    assert pid.update(10.0, 0.0, 0.1) == 0.0  # setpoint jump, measurement still
    assert pid.update(10.0, 1.0, 0.1) == pytest.approx(-50.0)  # measurement moves


def test_yaw_error_is_wrapped():
    pid = PID(PIDConfig(kp=1.0, ki=0.0, kd=0.0, output_limit=10.0, angular=True))
    u = pid.update(np.radians(179.0), np.radians(-179.0), 0.1)
    assert u == pytest.approx(np.radians(-2.0))


def test_pose_controller_reaches_tolerance():
    ctl = PoseController(PoseControllerConfig())
    target = {"x": 2.0, "y": -1.0, "z": 0.5, "yaw": np.radians(170.0), "pitch": -0.3}
    state = {"x": 0.0, "y": 0.0, "z": 0.0, "yaw": np.radians(-170.0), "pitch": 0.0}
    dt = 0.05
    steps = 0
    while steps < 2000 and not ctl.within_tolerance(target, state):
        steps += 1
        cmd = ctl.step(target, state, dt)
        for k in cmd:
            state[k] += cmd[k] * dt
        state["yaw"] = float(np.arctan2(np.sin(state["yaw"]), np.cos(state["yaw"])))
    assert ctl.within_tolerance(target, state) and steps < 2000
    assert abs(state["yaw"]) > np.radians(160)  # went the short way through ±180°


def test_bad_dt_rejected():
    from rephoto.errors import ConfigError

    with pytest.raises(ConfigError):
        PID().update(0.0, 0.0, 0.0)
