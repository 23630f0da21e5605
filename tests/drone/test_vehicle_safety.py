"""Safety on the vehicle over real UDP loopback: the link-loss action set by parameter and taken by the
simulated vehicle, and the speed cap told to its autopilot with DO_CHANGE_SPEED (in-process sim)."""

import contextlib
import math
import threading
import time

import numpy as np
import pytest

from rephoto.drone import link
from rephoto.drone.client import ClientConfig, Drone
from rephoto.drone.limits import GuardedDrone, SafetyLimits
from rephoto.errors import CommandRejected, ConfigError, LinkError, ModeChanged, UnknownParameter
from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

SPEEDUP = 4.0
FS_TIMEOUT_S = 2.5  # sim seconds; the client's heartbeat is 1 Hz of vehicle time (ArduPilot's minimum is 2 s)
FENCE = Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0))


@contextlib.contextmanager
def flying_drone(alt_m=2.0, **vehicle):
    """An in-process sim vehicle (FS_GCS_ENABLE 1 = RTL, as VehicleConfig's default) and a Drone flying it."""
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    v = Vehicle(VehicleConfig(**vehicle), fence=FENCE, seed=3)
    ap = Autopilot(v, server, SimClock(SPEEDUP), None, AutopilotConfig())
    with running(ap), Drone.connect(link.peer_url(server.url), timeout_s=5,
                                    config=ClientConfig(command_timeout_s=0.5)) as drone:
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(alt_m, timeout_s=20)
        yield ap, drone


def _modes_until(drone, done, timeout_s):
    """Every flight mode telemetry showed until ``done(telemetry)``."""
    seen, end = [], time.monotonic() + timeout_s
    while time.monotonic() < end:
        tel = drone.telemetry()
        if not seen or seen[-1] != tel.mode:
            seen.append(tel.mode)
        if done(tel):
            return seen, tel
        time.sleep(0.02)
    raise AssertionError(f"not reached in {timeout_s} s; modes {seen}")


def test_link_loss_land_is_set_on_the_vehicle_and_it_lands_where_it_is_not_home():
    with flying_drone(gcs_failsafe_timeout_s=FS_TIMEOUT_S) as (ap, drone):
        assert drone.autopilot == "MAV_AUTOPILOT_ARDUPILOTMEGA"
        assert drone.get_param("FS_GCS_ENABLE") == 1
        drone.set_link_loss_action("land")
        assert drone.get_param("FS_GCS_ENABLE") == 5 and ap.vehicle.config.gcs_failsafe == 5
        away = drone.goto_ned(np.array([3.0, -2.0, -2.0]), timeout_s=20).position_ned
        drone.stop_heartbeat()
        t_stop = drone.telemetry().time_s
        # disarmed (HEARTBEAT) and landed (EXTENDED_SYS_STATE, a slower stream): wait for both, since
        # one telemetry snapshot can hold the first before the second arrives
        modes, tel = _modes_until(drone, lambda t: not t.armed and t.landed, timeout_s=20.0 / SPEEDUP + 10)
        assert modes[0] == "GUIDED" and "LAND" in modes and "RTL" not in modes, modes
        assert tel.time_s - t_stop < FS_TIMEOUT_S + 2.0 / 0.5 + 3.0, "the timeout, then LAND_SPEED"
        np.testing.assert_allclose(tel.position_ned[:2], away[:2], atol=0.3)  # straight down, not home
        assert "GCS Failsafe" in drone.statustexts()


def test_link_loss_hold_brakes_and_holds_and_rtl_returns():
    with flying_drone(gcs_failsafe_timeout_s=FS_TIMEOUT_S) as (ap, drone):
        drone.set_link_loss_action("HOLD")
        assert ap.vehicle.config.gcs_failsafe == 7  # "brake or land"
        drone.set_link_loss_action("RTL")
        assert ap.vehicle.config.gcs_failsafe == 1
        drone.set_link_loss_action("HOLD")
        here = drone.goto_ned(np.array([2.0, 2.0, -2.5]), timeout_s=20).position_ned
        drone.stop_heartbeat()
        modes, _ = _modes_until(drone, lambda t: t.mode == "BRAKE", timeout_s=5.0 / SPEEDUP + 5)
        assert modes == ["GUIDED", "BRAKE"], modes
        t0 = drone.telemetry().time_s
        with pytest.raises(ModeChanged, match=r"from GUIDED to BRAKE on its own .*GCS Failsafe"):
            drone.wait_for(lambda t: False, 5.0, "a wait after a mode the client did not ask for")
        drone.wait_mode("BRAKE", timeout_s=1.0)  # the client takes the failsafe's mode: waits go on
        drone.wait_for(lambda t: t.time_s - t0 > 4.0, 4.0 / SPEEDUP + 5, "4 s of sim time")
        tel = drone.telemetry()
        assert tel.mode == "BRAKE" and tel.armed and not tel.landed
        np.testing.assert_allclose(tel.position_ned, here, atol=0.3)


def test_link_loss_bad_action_refused_value_and_unknown_parameter_are_typed_errors():
    with flying_drone() as (_ap, drone):
        with pytest.raises(ConfigError, match="RTL, LAND, HOLD"):
            drone.set_link_loss_action("circle")
        with pytest.raises(CommandRejected, match="reports 1"):
            drone.set_param("FS_GCS_ENABLE", 9, timeout_s=1.0)  # not an FS_GCS_ENABLE value: the echo keeps 1
        t0 = time.monotonic()
        with pytest.raises(UnknownParameter, match="NO_SUCH_PARAM"):
            drone.set_param("NO_SUCH_PARAM", 1.0, timeout_s=0.6)  # ArduPilot ignores unknown names
        assert time.monotonic() - t0 < 1.5


def test_link_loss_parameters_per_autopilot_and_px4_bytewise_encoding():
    d = link.mavlink_dialect()
    assert link.link_loss_param(d.MAV_AUTOPILOT_ARDUPILOTMEGA, "hold")[:2] == ("FS_GCS_ENABLE", 7)
    assert link.link_loss_param(d.MAV_AUTOPILOT_PX4, "HOLD")[:2] == ("NAV_DLL_ACT", 1)
    assert link.link_loss_param(d.MAV_AUTOPILOT_PX4, "RTL")[:2] == ("NAV_DLL_ACT", 2)
    assert link.link_loss_param(d.MAV_AUTOPILOT_PX4, "LAND")[:2] == ("NAV_DLL_ACT", 3)
    with pytest.raises(LinkError, match="not ArduPilot or PX4"):
        link.link_loss_param(d.MAV_AUTOPILOT_GENERIC, "RTL")
    i32 = d.MAV_PARAM_TYPE_INT32
    raw = link.param_encode(d.MAV_AUTOPILOT_PX4, 3, i32)
    assert raw != 3.0 and link.param_decode(d.MAV_AUTOPILOT_PX4, raw, i32) == 3.0  # the int's bytes
    assert link.param_encode(d.MAV_AUTOPILOT_ARDUPILOTMEGA, 5, d.MAV_PARAM_TYPE_INT8) == 5.0  # a cast
    assert link.param_encode(d.MAV_AUTOPILOT_PX4, 0.25, d.MAV_PARAM_TYPE_REAL32) == 0.25


class _SpeedLog:
    """Samples telemetry speed (total and horizontal) in a thread while a move runs."""

    def __init__(self, drone):
        self.drone, self.total, self.horizontal = drone, [], []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.01):
            v = self.drone.telemetry().velocity_ned
            self.total.append(float(np.linalg.norm(v)))
            self.horizontal.append(float(math.hypot(v[0], v[1])))

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(2)


def test_speed_cap_reaches_the_autopilot_for_goto_and_move_body():
    cap = 0.5
    with flying_drone() as (ap, drone):
        guarded = GuardedDrone(drone, SafetyLimits(max_speed_m_s=cap))
        start = drone.telemetry()
        with _SpeedLog(drone) as log:
            end = guarded.goto_ned(start.position_ned + [3.0, 0.0, 0.0], timeout_s=40)
        assert max(log.total) <= cap * 1.1, f"max speed {max(log.total):.3f} m/s over the {cap} m/s cap"
        assert max(log.horizontal) > 0.8 * cap, "it flew at the cap, not below it"
        assert end.time_s - start.time_s >= 3.0 / cap, "3 m at ≤ 0.5 m/s takes ≥ 6 s of sim time"
        assert ap.vehicle._speed_xy == pytest.approx(guarded.speed_split(np.array([3.0, 0.0, 0.0]))[0])
        assert guarded.speed_sets == 1

        start = drone.telemetry()
        with _SpeedLog(drone) as log:  # a climbing diagonal: horizontal and vertical limits split the cap
            end = guarded.goto_ned(start.position_ned + [-2.0, 0.0, -1.0], timeout_s=40)
        assert max(log.total) <= cap * 1.1 and guarded.speed_sets == 2
        assert end.time_s - start.time_s >= math.hypot(2.0, 1.0) / cap

        with _SpeedLog(drone) as log:  # the calibration-style body move, level: the first split again
            guarded.move_body(0.0, 1.5, 0.0, timeout_s=40)
        assert max(log.total) <= cap * 1.1 and guarded.speed_sets == 3

        drone.set_mode("LOITER")
        drone.set_mode("GUIDED")  # the vehicle is back at its default speeds: the cap is told again
        assert ap.vehicle._speed_xy == ap.vehicle.config.speed_xy_mps
        with _SpeedLog(drone) as log:
            guarded.move_body(1.5, 0.0, 0.0, timeout_s=40)
        assert max(log.total) <= cap * 1.1 and guarded.speed_sets == 4
