"""Client-side speed cap and geofence: GuardedDrone against a fake that records what is sent."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from rephoto import geometry as g
from rephoto.drone.limits import FenceViolation, GuardedDrone, SafetyLimits
from rephoto.errors import ConfigError


class Recorder:
    def __init__(self, p=(0.0, 0.0, -1.0), yaw=0.0):
        self.p, self.yaw, self.sent, self.speeds, self.mode = np.array(p, float), yaw, [], [], "GUIDED"

    def telemetry(self):
        return SimpleNamespace(position_ned=self.p.copy(), yaw=self.yaw, time_s=0.0, mode=self.mode)

    def set_speed(self, ground_m_s, climb_m_s=None, descent_m_s=None, timeout_s=None):
        self.speeds.append((ground_m_s, climb_m_s, descent_m_s))
        return True

    def send_velocity_body(self, vx, vy, vz, yaw_rate=0.0):
        self.sent.append(("body", np.array([vx, vy, vz]), yaw_rate))

    def send_velocity_ned(self, vn, ve, vd, yaw_rate=0.0):
        self.sent.append(("ned", np.array([vn, ve, vd]), yaw_rate))

    def send_position_ned(self, position, yaw=None):
        self.sent.append(("pos", np.asarray(position, float), yaw))

    def goto_ned(self, position, yaw=None, timeout_s=30.0, tolerance_m=None):
        self.sent.append(("goto", np.asarray(position, float), yaw))

    def move_body(self, dx, dy, dz, dyaw=0.0, timeout_s=30.0, tolerance_m=None):
        self.sent.append(("move", np.array([dx, dy, dz]), dyaw))

    def capture_still(self):
        return "http://x/1.jpg"


FENCE = dict(fence_min_ned=(-5.0, -5.0, -4.0), fence_max_ned=(5.0, 5.0, 0.0), margin_m=0.5)


def test_speed_and_yaw_rate_are_capped_keeping_the_direction():
    d = GuardedDrone(Recorder(yaw=0.7), SafetyLimits(max_speed_m_s=0.5, max_yaw_rate=0.2))
    d.send_velocity_body(3.0, 4.0, 0.0, 1.0)
    _, v, rate = d.inner.sent[-1]
    assert np.linalg.norm(v) == pytest.approx(0.5) and v[1] / v[0] == pytest.approx(4 / 3)
    assert rate == pytest.approx(0.2)
    d.send_velocity_body(0.1, 0.0, 0.05, -0.1)  # within the limits: untouched
    np.testing.assert_allclose(d.inner.sent[-1][1], [0.1, 0.0, 0.05], atol=1e-12)
    assert d.clamps["speed"] == 1 and d.clamps["yaw_rate"] == 1
    assert d.capture_still() == "http://x/1.jpg"  # everything else passes through


def test_velocity_out_of_the_fence_is_stopped_inwards_kept():
    rec = Recorder(p=(4.3, 0.0, -1.0), yaw=math.pi / 2)  # 0.2 m from the north face's margin, facing east
    d = GuardedDrone(rec, SafetyLimits(max_speed_m_s=1.0, lookahead_s=1.0, **FENCE))
    d.send_velocity_body(0.0, -0.4, 0.0)  # body left = north: out of the box
    v_ned = g.frd_to_ned(rec.sent[-1][1], rec.yaw)
    assert abs(v_ned[0]) < 1e-9
    d.send_velocity_body(0.3, 0.4, 0.0)  # east and south: both fine
    np.testing.assert_allclose(g.frd_to_ned(rec.sent[-1][1], rec.yaw), [-0.4, 0.3, 0.0], atol=1e-9)
    d.send_velocity_ned(0.5, 0.2, -0.1)  # north component dropped, east and up kept
    np.testing.assert_allclose(rec.sent[-1][1], [0.0, 0.2, -0.1], atol=1e-9)
    assert d.clamps["fence"] == 2


def test_position_targets_are_clipped_or_refused():
    rec = Recorder(p=(4.0, 0.0, -1.0))
    d = GuardedDrone(rec, SafetyLimits(**FENCE))
    d.goto_ned(np.array([9.0, -1.0, -6.0]), 0.0)
    np.testing.assert_allclose(rec.sent[-1][1], [4.5, -1.0, -3.5])
    d.move_body(2.0, 0.0, 0.0)  # facing north from x=4: only 0.5 m is left
    np.testing.assert_allclose(rec.sent[-1][1], [0.5, 0.0, 0.0], atol=1e-9)
    d.send_position_ned(np.array([0.0, 0.0, -2.0]))
    np.testing.assert_allclose(rec.sent[-1][1], [0.0, 0.0, -2.0])
    strict = GuardedDrone(rec, SafetyLimits(refuse_outside=True, **FENCE))
    n = len(rec.sent)
    with pytest.raises(FenceViolation, match="outside the fence"):
        strict.goto_ned(np.array([0.0, 9.0, -1.0]))
    assert len(rec.sent) == n


def test_limits_reject_bad_values():
    with pytest.raises(ConfigError, match="max_speed"):
        SafetyLimits(max_speed_m_s=0.0)
    with pytest.raises(ConfigError, match="both"):
        SafetyLimits(fence_min_ned=(0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="empty"):
        SafetyLimits(fence_min_ned=(0.0, 0.0, -1.0), fence_max_ned=(0.5, 5.0, 0.0), margin_m=0.3)


def test_position_moves_tell_the_autopilot_the_cap_once_per_split_mode_and_cap():
    rec = Recorder(p=(0.0, 0.0, -2.0))
    d = GuardedDrone(rec, SafetyLimits(max_speed_m_s=0.5))
    d.goto_ned(np.array([3.0, 0.0, -2.0]))  # level: nearly all of the cap horizontal
    xy, up, down = rec.speeds[-1]
    assert rec.sent[-1][0] == "goto" and len(rec.speeds) == 1
    assert 0.45 < xy < 0.5 and up == down and 0.1 < up < 0.15
    assert math.hypot(xy, up) <= 0.5
    d.goto_ned(np.array([-2.0, 1.0, -2.0]))  # level again: same split, nothing re-sent
    d.move_body(0.5, 0.0, 0.0)
    assert len(rec.speeds) == 1 and d.speed_sets == 1
    d.move_body(0.0, 0.0, -1.0)  # a climb: most of the cap vertical
    xy, up, _ = rec.speeds[-1]
    assert len(rec.speeds) == 2 and up > 0.45 and math.hypot(xy, up) <= 0.5
    d.goto_ned(np.array([3.0, 3.0, -5.0]))  # diagonal: split, the vector sum still within the cap
    xy, up, _ = rec.speeds[-1]
    assert abs(xy - up) > 0.01 and 0.49 < math.hypot(xy, up) <= 0.5
    n = len(rec.speeds)
    d.send_velocity_body(0.2, 0.0, 0.0)
    d.goto_ned(np.array([3.0, 3.0, -5.0]))  # after velocity control: told again
    assert len(rec.speeds) == n + 1
    rec.mode = "LOITER"
    d.goto_ned(np.array([3.0, 3.0, -5.0]))  # another mode (GUIDED re-entered resets ArduPilot's speeds)
    assert len(rec.speeds) == n + 2
    d.limits = SafetyLimits(max_speed_m_s=0.2)
    d.send_position_ned(np.array([0.0, 0.0, -2.0]))  # a new cap: told even for a setpoint stream
    d.send_position_ned(np.array([0.1, 0.0, -2.0]))  # the stream keeps whatever split was sent
    assert len(rec.speeds) == n + 3 and math.hypot(*rec.speeds[-1][:2]) <= 0.2


def test_refused_targets_send_no_speed_and_a_drone_without_set_speed_still_flies(caplog):
    rec = Recorder(p=(0.0, 0.0, -1.0))
    strict = GuardedDrone(rec, SafetyLimits(refuse_outside=True, **FENCE))
    with pytest.raises(FenceViolation):
        strict.move_body(9.0, 0.0, 0.0)
    assert rec.speeds == [] and rec.sent == []
    bare = SimpleNamespace(telemetry=rec.telemetry, goto_ned=rec.goto_ned)
    d = GuardedDrone(bare, SafetyLimits(max_speed_m_s=0.5))
    d.goto_ned(np.array([1.0, 0.0, -1.0]))
    d.goto_ned(np.array([2.0, 0.0, -1.0]))
    assert len(rec.sent) == 2
    assert sum("not speed-capped" in r.message for r in caplog.records) == 1
