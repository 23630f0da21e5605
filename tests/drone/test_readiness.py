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
