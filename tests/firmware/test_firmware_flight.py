"""The drone client on the real flight firmware: ArduPilot Copter SITL (``rephoto.sim.firmware``).

Without the binary the whole module skips, with one line. One firmware process (``--speedup SPEEDUP``, in a
tmp folder) serves the whole module; each flight test brings the vehicle to the state it needs (ready, GUIDED,
airborne). Bounds are in simulated seconds where the firmware sets them (its pre-arm wait, FS_GCS_TIMEOUT) and
in wall seconds for the client's waits.
"""

import math
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from module_firmware import module_firmware

from rephoto.drone.client import Drone
from rephoto.drone.failsafe import FS_OPT_CONTINUE_IF_LANDING, FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL
from rephoto.errors import FirmwareError, ModeChanged, UnknownParameter, VehicleNotReady
from rephoto.sim import firmware
from rephoto.sim.firmware import FirmwareConfig

SPEEDUP = 10.0  # stable on this 2-core machine: ready ~4.3 s wall after the start (42 s simulated)
READY_SIM_S = 60.0  # pre-arm checks pass ~42 s of simulated time after a cold start
FS_GCS_TIMEOUT_S = 5.0  # ArduCopter's default


def _sim_wall(sim_s: float, margin_s: float = 5.0) -> float:
    """A wall-clock bound for ``sim_s`` simulated seconds."""
    return sim_s / SPEEDUP + margin_s


try:
    firmware.resolve_binary()
except FirmwareError as _e:
    pytest.skip(f"ArduPilot SITL not available: {_e}", allow_module_level=True)


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    yield from module_firmware(tmp_path_factory, firmware.free_instance(first=20), SPEEDUP)


@pytest.fixture(scope="module")
def drone(fw):
    d = Drone.connect(fw.url, timeout_s=10)
    try:
        yield d
    finally:
        d.close()


def _airborne(drone, alt_m=3.0):
    """Ready, GUIDED, armed and at ``alt_m`` (taken over where it is when already flying)."""
    drone.wait_ready(timeout_s=_sim_wall(READY_SIM_S))
    drone.set_mode("GUIDED")
    tel = drone.telemetry()
    if not (tel.armed and tel.landed is False):
        drone.arm()
        return drone.takeoff(alt_m, timeout_s=_sim_wall(20.0))
    return drone.goto_ned(np.array([*tel.position_ned[:2], -alt_m]), timeout_s=_sim_wall(20.0), tolerance_m=0.15)


# ---- flying it ---------------------------------------------------------------------------------


def test_ready_within_the_firmware_pre_arm_wait(fw, drone):
    assert drone.autopilot == "MAV_AUTOPILOT_ARDUPILOTMEGA" and fw.url.endswith(str(fw.config.tcp_port))
    t0 = time.monotonic()
    tel = drone.wait_ready(timeout_s=_sim_wall(READY_SIM_S))
    wall = time.monotonic() - t0
    ok, missing = drone.readiness()
    assert ok, missing
    assert tel.time_s < READY_SIM_S, f"ready at {tel.time_s:.1f} s of simulated time"
    assert not tel.armed and np.all(np.isfinite(tel.position_ned))
    print(f"ready at {tel.time_s:.1f} s simulated, {wall:.1f} s wall after connect; time scale "
          f"{drone.time_scale:.1f}")


def test_not_ready_without_gps_carries_the_firmwares_own_pre_arm_reason(fw):
    cfg = FirmwareConfig(speedup=SPEEDUP, instance=firmware.free_instance(first=fw.config.instance + 1),
                         udp_port=0, params={"SIM_GPS1_ENABLE": 0})  # from the extra defaults file
    with firmware.running_firmware(cfg) as no_gps, Drone.connect(no_gps.url, timeout_s=10) as d:
        assert d.get_param("SIM_GPS1_ENABLE") == 0
        d.set_mode("GUIDED")  # the pre-arm checks of the mode it will arm in: GUIDED needs a position
        t0 = time.monotonic()
        with pytest.raises(VehicleNotReady, match=r"EKF not healthy .*CONST_POS_MODE.*PreArm: ") as e:
            d.wait_ready(timeout_s=2.5)
        assert time.monotonic() - t0 < 4.0 and "\n" not in str(e.value)
        print(e.value)


def test_guided_take_off_to_3_m(drone):
    tel = _airborne(drone, 3.0)
    assert tel.mode == "GUIDED" and tel.armed
    assert -tel.position_ned[2] == pytest.approx(3.0, abs=0.15)


def test_position_speed_yaw_and_velocity_setpoints(drone):
    start = _airborne(drone, 3.0).position_ned
    # DO_CHANGE_SPEED, every type accepted, set before the first position target after the take-off (which
    # restarts ArduPilot's position controller at its default 5 m/s: the client sends the speeds again)
    assert drone.set_speed(1.0, climb_m_s=1.0, descent_m_s=1.0)
    fastest = []

    def on_message(direction, msg):
        if direction == "rx" and msg.get_type() == "LOCAL_POSITION_NED":
            fastest.append(math.hypot(msg.vx, msg.vy))

    drone.add_listener(on_message)
    target = start + np.array([4.0, 0.0, 0.0])
    t0 = drone.telemetry().time_s
    tel = drone.goto_ned(target, yaw=0.0, timeout_s=_sim_wall(20.0), tolerance_m=0.1)
    drone.remove_listener(on_message)
    assert np.linalg.norm(tel.position_ned - target) < 0.1
    assert 0.9 < max(fastest) < 1.15, f"the speed limit holds: {max(fastest):.2f} m/s"
    assert tel.time_s - t0 < 12.0, "4 m at 1 m/s"
    target = start + np.array([4.0, 2.0, 0.0])  # the 2 m target
    tel = drone.goto_ned(target, yaw=0.0, timeout_s=_sim_wall(15.0), tolerance_m=0.1)
    assert np.linalg.norm(tel.position_ned - target) < 0.1
    tel = drone.goto_ned(target, yaw=math.pi / 2, timeout_s=_sim_wall(15.0), tolerance_m=0.15)  # face east
    assert abs(math.remainder(tel.yaw - math.pi / 2, 2 * math.pi)) < math.radians(3)
    # velocity: 1 m/s east for ~2 s of simulated time, re-sent as ArduPilot wants
    t_end = drone.telemetry().time_s + 2.0
    seen = []
    while drone.telemetry().time_s < t_end:
        drone.send_velocity_ned(0.0, 1.0, 0.0)
        seen.append(drone.telemetry().velocity_ned[1])
        time.sleep(0.02)
    assert max(seen) > 0.8, f"east speed reached {max(seen):.2f} m/s"
    drone.hover()


def test_an_unknown_parameter_is_one_typed_line_naming_it(drone):
    t0 = time.monotonic()
    with pytest.raises(UnknownParameter, match="NO_SUCH_PARAM") as e:
        drone.set_param("NO_SUCH_PARAM", 1.0, timeout_s=1.0)
    assert time.monotonic() - t0 < 2.0 and "\n" not in str(e.value)
    with pytest.raises(UnknownParameter, match="NOR_THIS_ONE"):
        drone.get_param("NOR_THIS_ONE", timeout_s=1.0)
    assert drone.get_param("FS_GCS_TIMEOUT") == pytest.approx(FS_GCS_TIMEOUT_S)  # a real one still reads


def test_land_then_a_gcs_loss_rtl_ends_the_wait_at_once_naming_the_mode(drone):
    _airborne(drone, 3.0)
    drone.land(wait=True, timeout_s=_sim_wall(20.0))
    assert drone.telemetry().mode == "LAND" and not drone.telemetry().armed

    start = _airborne(drone, 3.0).position_ned
    settings = drone.configure_link_loss("RTL", loss_timeout_s=FS_GCS_TIMEOUT_S)
    assert (settings.enable_param, settings.enable_value, settings.timeout_s) == ("FS_GCS_ENABLE", 1, 5.0)
    assert settings.options & FS_OPT_CONTINUE_IF_LANDING and not settings.options & FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL
    drone.set_speed(0.5)  # a long way to go: the failsafe comes first
    hover_t = drone.telemetry().time_s
    drone.wait_for(lambda t: t.time_s > hover_t + 1.5 * FS_GCS_TIMEOUT_S, _sim_wall(10.0),
                   "no failsafe while the heartbeat goes on")
    assert drone.telemetry().mode == "GUIDED", "the client's heartbeat kept the vehicle in GUIDED"

    stopped = {}

    def stop_later():
        time.sleep(0.3)
        drone.stop_heartbeat()

    def on_message(direction, msg):  # simulated times of the client's last HEARTBEAT and the first in RTL
        if msg.get_type() != "HEARTBEAT":
            return
        if direction == "tx":
            stopped["t"] = drone.telemetry().time_s
        elif msg.custom_mode == 6 and "rtl" not in stopped:
            stopped["rtl"] = drone.telemetry().time_s

    drone.add_listener(on_message)
    threading.Thread(target=stop_later, daemon=True).start()
    t_wall = time.monotonic()
    with pytest.raises(ModeChanged, match=r"to RTL on its own .*GCS Failsafe") as e:
        drone.goto_ned(start + np.array([8.0, 0.0, 0.0]), timeout_s=40.0, tolerance_m=0.1)
    wall = time.monotonic() - t_wall
    drone.remove_listener(on_message)
    tel = drone.telemetry()
    delay = stopped["rtl"] - stopped["t"]
    print(f"RTL {delay:.2f} s of simulated time after the last heartbeat; wait ended {wall:.1f} s wall after it "
          f"began: {e.value}")
    assert tel.mode == "RTL"
    assert FS_GCS_TIMEOUT_S - 1.0 < delay <= FS_GCS_TIMEOUT_S + 1.0, f"RTL {delay:.2f} s after the heartbeat stopped"
    assert wall < _sim_wall(FS_GCS_TIMEOUT_S + 1.0, margin_s=2.0), "the wait ended at once, not at its 40 s"
    assert "\n" not in str(e.value)


def test_the_vehicle_process_prints_ready_flies_a_client_and_stops_on_sigterm(fw):
    instance = firmware.free_instance(first=fw.config.instance + 2)
    proc = subprocess.Popen([sys.executable, "-m", "rephoto.sim.firmware", "-I", str(instance), "--sysid", "7",
                             "--speedup", str(SPEEDUP), "--udp-port", "0", "--param", "SIM_WIND_SPD=2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline().strip()  # bounded by the process: it prints READY or exits
        assert line.startswith("READY mavlink=tcp:127.0.0.1:"), (line, proc.stderr.read() if proc.poll() else "")
        url = dict(p.split("=", 1) for p in line.split()[1:])["connect"]
        assert url.endswith(f":{5760 + 10 * instance}")
        with Drone.connect(url, timeout_s=10) as d:
            assert d.target_system == 7 and d.get_param("SIM_WIND_SPD") == pytest.approx(2.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
