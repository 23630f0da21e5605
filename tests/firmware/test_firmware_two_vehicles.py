"""Two ArduCopter SITL vehicles at once (``-I N``, ``--sysid S``): each client flies its own, and neither moves
the other. Skips with one line without the binary."""

import contextlib
import threading

import numpy as np
import pytest

from rephoto.drone.client import Drone
from rephoto.errors import FirmwareError
from rephoto.sim import firmware
from rephoto.sim.firmware import Firmware, FirmwareConfig

SPEEDUP = 10.0
READY_WALL_S = 60.0 / SPEEDUP + 10.0  # two cold starts on two cores

try:
    firmware.resolve_binary()
except FirmwareError as _e:
    pytest.skip(f"ArduPilot SITL not available: {_e}", allow_module_level=True)


@contextlib.contextmanager
def two_vehicles(tmp_path):
    first = firmware.free_instance(first=30)
    a = Firmware.start(FirmwareConfig(speedup=SPEEDUP, instance=first, sysid=11, run_dir=str(tmp_path / "a"),
                                      udp_port=0))
    try:
        b = Firmware.start(FirmwareConfig(speedup=SPEEDUP, instance=firmware.free_instance(first=first + 1),
                                          sysid=12, run_dir=str(tmp_path / "b"), udp_port=0))
        try:
            yield a, b
        finally:
            assert b.stop() in (0, -15), b.log_tail()
    finally:
        assert a.stop() in (0, -15), a.log_tail()


def _take_off(drone: Drone, alt_m: float, errors: list[BaseException]) -> None:
    try:
        drone.wait_ready(timeout_s=READY_WALL_S)
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(alt_m, timeout_s=30.0 / SPEEDUP + 10.0)
    except BaseException as e:  # reported by the test's thread join
        errors.append(e)


def test_two_firmware_vehicles_fly_side_by_side_each_on_its_own_instance_and_sysid(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with two_vehicles(tmp_path) as (a, b):
        assert a.config.tcp_port != b.config.tcp_port
        with Drone.connect(a.url, timeout_s=10) as da, Drone.connect(b.url, timeout_s=10) as db:
            assert (da.target_system, db.target_system) == (11, 12), "each link reaches its own vehicle"
            errors: list[BaseException] = []
            threads = [threading.Thread(target=_take_off, args=(d, alt, errors)) for d, alt in ((da, 2.0), (db, 3.0))]
            for t in threads:
                t.start()
            for t in threads:
                t.join(READY_WALL_S + 20.0)
            assert not errors, errors
            assert -da.telemetry().position_ned[2] == pytest.approx(2.0, abs=0.2)
            assert -db.telemetry().position_ned[2] == pytest.approx(3.0, abs=0.2)
            b_before = db.telemetry().position_ned.copy()
            target = da.telemetry().position_ned + np.array([2.0, 0.0, 0.0])
            tel = da.goto_ned(target, timeout_s=20.0 / SPEEDUP + 10.0, tolerance_m=0.15)
            assert np.linalg.norm(tel.position_ned - target) < 0.15
            assert np.linalg.norm(db.telemetry().position_ned - b_before) < 0.3, "the other vehicle held"
            assert db.telemetry().mode == "GUIDED" and db.telemetry().armed
