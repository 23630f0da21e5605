"""GUIDED position targets shaped as ArduCopter's (jerk-limited, critically damped near the target)."""

import numpy as np
import pytest

from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig
from rephoto.sim.vehicle.shaping import HorizontalShaper

DT = 1.0 / 400.0


def _shape(distance_m: float, seconds: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    s = HorizontalShaper(accel_mps2=2.5, jerk_mps3=5.0)
    s.reset((0.0, 0.0), (0.0, 0.0))
    xs, accs = [], []
    for _ in range(round(seconds / DT)):
        s.step((distance_m, 0.0), 5.0, DT)
        xs.append(s.p[0])
        accs.append(s.a[0])
    return np.array(xs), np.array(accs)


def test_a_small_step_is_critically_damped_at_jerk_over_accel():
    x, _ = _shape(0.05)
    t50 = np.argmax(x >= 0.025) * DT
    # 1 − (1 + ωt)·e^(−ωt) = ½ at ωt = 1.678, with ω = k_v = 5 / 2.5 = 2 /s
    assert t50 == pytest.approx(1.678 / 2.0, abs=0.03)
    assert x.max() < 0.05 * 1.005 and x[-1] == pytest.approx(0.05, abs=1e-4)


def test_a_long_move_keeps_to_the_acceleration_and_jerk_limits():
    x, a = _shape(2.0)
    assert np.abs(a).max() <= 2.5 + 1e-9
    assert np.abs(np.diff(a)).max() / DT <= 5.0 + 1e-6
    assert x[-1] == pytest.approx(2.0, abs=1e-3)


def _half_time(shape: bool) -> tuple[float, float]:
    cfg = VehicleConfig(nav_drift_m=0.0, turbulence_mps2=0.0, shape_position_targets=shape)
    v = Vehicle(cfg, fence=Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0)), seed=0)
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(2.0).ok
    v.run(8.0)
    p0 = v.state().est_position_ned.copy()
    assert v.set_position_target(p0 + [0.05, 0.0, 0.0], yaw=0.0).ok
    xs = []
    for _ in range(round(4.0 / cfg.dt_s)):
        v.step()
        xs.append(v.state().est_position_ned[0] - p0[0])
    x = np.array(xs)
    return float(np.argmax(x >= 0.025) * cfg.dt_s), float(abs(x[-1] - 0.05))


def test_the_vehicle_answers_a_5_cm_target_later_than_its_bare_loop_and_still_arrives():
    bare, bare_left = _half_time(False)
    shaped, shaped_left = _half_time(True)
    assert shaped > bare + 0.1  # measured: 1.0 against 0.84 s (ArduCopter SITL, paper, yard: 0.8–1.4 s)
    assert max(bare_left, shaped_left) < 0.005


def test_a_position_target_after_a_velocity_target_starts_the_shaper_where_the_vehicle_is():
    cfg = VehicleConfig(nav_drift_m=0.0, turbulence_mps2=0.0)
    v = Vehicle(cfg, fence=Fence((-20.0, -20.0, -6.0), (20.0, 20.0, 0.0)), seed=0)
    assert v.set_mode("GUIDED").ok and v.arm().ok and v.takeoff(2.0).ok
    v.run(8.0)
    p0 = v.state().est_position_ned.copy()
    assert v.set_position_target(p0 + [1.0, 0.0, 0.0], yaw=0.0).ok
    v.run(5.0)  # the shaper's point is now 1 m north
    assert v.set_velocity_target(np.array([0.0, 1.0, 0.0])).ok
    v.run(2.0)  # 2 m east, still under velocity control (its timeout is 3 s)
    here, moving = v.state().est_position_ned.copy(), v.state().velocity_ned.copy()
    assert v.set_position_target(here, yaw=0.0).ok
    v.step()
    assert np.linalg.norm(np.subtract(v._shaper.p, here[:2])) < 0.01  # not the old point, 2 m away
    assert np.linalg.norm(np.subtract(v._shaper.v, moving[:2])) < 0.1  # and moving as the vehicle moves
    track = []
    for _ in range(round(6.0 / cfg.dt_s)):
        v.step()
        track.append(v.state().est_position_ned[:2] - here[:2])
    assert max(float(np.linalg.norm(t)) for t in track) < 0.7  # it brakes (jerk-limited) and comes back
    assert float(np.linalg.norm(track[-1])) < 0.02
