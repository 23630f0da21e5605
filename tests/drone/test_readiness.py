"""The client's readiness wait and its mode policing on rephoto's own simulated vehicle (in-process, UDP
loopback); the same code flies ArduPilot SITL in tests/firmware."""

import contextlib
import time

import numpy as np
import pytest

from rephoto.drone import link
from rephoto.drone.client import ClientConfig, Drone
from rephoto.errors import ModeChanged, VehicleNotReady
from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

SPEEDUP = 4.0
FENCE = Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0))


@contextlib.contextmanager
def connected(start_ned=(0.0, 0.0, 0.0)):
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    v = Vehicle(VehicleConfig(), fence=FENCE, seed=3, start_ned=start_ned)
    ap = Autopilot(v, server, SimClock(SPEEDUP), None, AutopilotConfig())
    with running(ap), Drone.connect(link.peer_url(server.url), timeout_s=5,
                                    config=ClientConfig(command_timeout_s=0.5)) as drone:
        yield drone


def test_ready_at_once_and_a_goto_outside_guided_ends_at_once_naming_the_mode():
    with connected() as drone:
        t0 = time.monotonic()
        tel = drone.wait_ready(timeout_s=5.0)
        assert time.monotonic() - t0 < 1.5 and drone.readiness() == (True, "")
        assert tel.mode == "STABILIZE" and not tel.armed
        t0 = time.monotonic()
        with pytest.raises(ModeChanged, match="in STABILIZE, not GUIDED"):
            drone.goto_ned(np.array([1.0, 0.0, -2.0]), timeout_s=20.0)
        assert time.monotonic() - t0 < 0.5, "no waiting out the timeout"


def test_a_vehicle_that_cannot_pass_its_pre_arm_checks_is_not_waited_for_until_the_timeout():
    with connected(start_ned=(15.0, 0.0, 0.0)) as drone:  # outside the fence: arming is refused
        t0 = time.monotonic()
        with pytest.raises(VehicleNotReady, match="pre-arm checks failing") as e:
            drone.wait_ready(timeout_s=30.0, prearm_patience_s=2.0)
        assert time.monotonic() - t0 < 2.0 / SPEEDUP + 3.0, "the patience, in vehicle time, not the 30 s"
        assert "\n" not in str(e.value) and "kept failing for 2 s" in str(e.value)


class _Failing:
    """A vehicle whose pre-arm checks fail until ``ready_at_s`` of vehicle time, saying ``texts`` (stands in
    for the link: ``TelemetryPlugin.wait_ready``'s decisions alone)."""

    def __init__(self, texts: list[str], ready_at_s: float) -> None:
        import threading

        from rephoto.drone.telemetry import TelemetryPlugin

        self.t, self.texts, self.ready_at_s = 0.0, texts, ready_at_s
        self.plugin = TelemetryPlugin.__new__(TelemetryPlugin)
        self.plugin._core = type("Core", (), {"cond": threading.Condition(), "url": "fake:0"})()
        self.plugin.readiness = lambda: (True, "") if self.t >= ready_at_s else (False, "pre-arm checks failing")
        self.plugin.telemetry = self._tick
        self.plugin.check_heartbeat = lambda tel, what: None
        self.plugin._prearm_reasons = lambda fresh: self.texts

    def _tick(self):
        self.t += 0.5  # half a second of vehicle time per look
        return type("Tel", (), {"time_s": self.t})()


@pytest.mark.parametrize("text", ["PreArm: Gyros inconsistent", "PreArm: Accels inconsistent"])
def test_a_consistency_check_that_clears_by_itself_is_waited_out_within_the_timeout(text):
    from rephoto.drone.telemetry import settling_prearm

    v = _Failing([text], ready_at_s=12.0)  # ArduPilot: 10 s of agreeing IMUs after boot
    v.plugin.wait_ready(timeout_s=30.0, prearm_patience_s=3.0)  # returns: the patience started again
    assert v.t >= 12.0
    assert settling_prearm([text]) and not settling_prearm([text, "PreArm: Fence requires position"])
    assert not settling_prearm([])


def test_a_settling_check_beside_another_failure_still_ends_at_the_patience():
    v = _Failing(["PreArm: Gyros inconsistent", "PreArm: Battery 1 below minimum arming voltage"], 12.0)
    with pytest.raises(VehicleNotReady, match=r"kept failing for 3 s.*Battery 1 below"):
        v.plugin.wait_ready(timeout_s=30.0, prearm_patience_s=3.0)
    assert v.t < 5.0
