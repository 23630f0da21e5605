"""The drone client against the vehicle process over real UDP loopback (no camera)."""

import contextlib
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from rephoto.drone import link
from rephoto.drone.client import ClientConfig, Drone
from rephoto.errors import ConfigError, LinkTimeout
from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
from rephoto.sim.serve import ServeConfig, vehicle_process
from rephoto.sim.sites import get_site
from rephoto.sim.truth import TruthClient
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

SPEEDUP = 5.0


def test_connect_to_an_endpoint_that_does_not_answer_times_out():
    port = link.free_udp_port()
    url = f"udpout:127.0.0.1:{port}"
    t0 = time.monotonic()
    with pytest.raises(LinkTimeout, match=url):
        Drone.connect(url, timeout_s=1.0)
    assert time.monotonic() - t0 < 2.5


def test_vehicle_process_flies_right_and_fails_safe_when_the_heartbeat_stops():
    cfg = ServeConfig(
        camera=False,
        mavlink="udpin:127.0.0.1:0",
        speedup=SPEEDUP,
        fence=Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0)),
        start_ned=(0.0, 0.0, 0.0),
    )
    with vehicle_process(cfg, timeout_s=60) as (proc, info):
        assert info.mavlink.startswith("udpin:127.0.0.1:") and info.connect == link.peer_url(info.mavlink)
        truth = TruthClient(info.truth)
        with Drone.connect(info.connect, timeout_s=10) as drone:
            tel = drone.telemetry()
            assert tel.mode == "STABILIZE" and not tel.armed and tel.landed
            home = drone.request_message("HOME_POSITION", 5.0)
            lat, lon, alt = get_site(cfg.site).geo_origin  # where the site is, as the firmware's --home has it
            assert (home.latitude / 1e7, home.longitude / 1e7, home.altitude / 1e3) == pytest.approx((lat, lon, alt))
            drone.set_mode("GUIDED")
            drone.arm()
            up = drone.takeoff(2.0, timeout_s=30)
            assert -up.position_ned[2] == pytest.approx(2.0, abs=0.1)
            assert up.yaw == pytest.approx(0.0, abs=0.05)
            before = drone.telemetry()
            true_before = np.array(truth.state()["position_ned"])
            after = drone.move_body(0.0, 1.0, 0.0, timeout_s=30)  # 1 m to the right; yaw 0: east
            moved = after.position_ned - before.position_ned
            assert moved[1] == pytest.approx(1.0, abs=0.1)
            assert abs(moved[0]) < 0.1 and abs(moved[2]) < 0.1
            true_moved = np.array(truth.state()["position_ned"]) - true_before
            assert true_moved[1] == pytest.approx(1.0, abs=0.15), "the true vehicle moved too"
            assert after.time_s - before.time_s > 1.0, "telemetry carries sim time"
            assert 2.0 < drone.time_scale < 1.4 * SPEEDUP, "the client measures the sim's speed-up"

            drone.stop_heartbeat()
            t_stop = drone.telemetry().time_s
            rtl = drone.wait_mode("RTL", timeout_s=7.0 / SPEEDUP + 5.0)
            assert rtl.time_s - t_stop <= 7.0, "RTL within ~5 s of sim time after the last heartbeat"
            assert any("GCS Failsafe" in t for t in drone.statustexts())
            assert truth.state()["failsafe"] == "gcs"
        assert proc.stop() == 0, "clean exit on SIGTERM"


def test_client_rejects_bad_setpoints_before_sending():
    cfg = ServeConfig(camera=False, truth=False, mavlink="udpin:127.0.0.1:0", speedup=2.0,
                      fence=Fence(), start_ned=(0.0, 0.0, 0.0))
    with vehicle_process(cfg, timeout_s=60) as (_proc, info), Drone.connect(
        info.connect, timeout_s=10, config=ClientConfig(command_timeout_s=0.5)
    ) as drone:
        with pytest.raises(ConfigError):
            drone.send_velocity_body(math.nan, 0.0, 0.0)
        with pytest.raises(ConfigError):
            drone.takeoff(-1.0)
        with pytest.raises(ConfigError, match="not a mode"):
            drone.set_mode("WARP")
        with pytest.raises(LinkTimeout, match="goto_ned"):
            drone.set_mode("GUIDED")
            drone.goto_ned(np.array([0.0, 0.0, -1.0]), timeout_s=0.5)  # on the ground: ignored


@pytest.mark.parametrize(
    "args, message",
    [
        (["--mavlink", "tcp:127.0.0.1:5760"], "MAVLink URL"),
        (["--wind", "strong"], "--wind"),
        (["--speedup", "-1"], "--speedup"),
        (["--signing-key-file", "/nonexistent/key"], "signing key file"),
    ],
)
def test_serve_bad_input_prints_one_line_and_exits_2(args, message):
    out = subprocess.run(
        [sys.executable, "-m", "rephoto.sim.serve", "--no-camera", *args],
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rephoto: error:") and message in lines[0], out.stderr
    assert "Traceback" not in out.stderr and "READY" not in out.stdout


KEY = bytes(range(32))


@contextlib.contextmanager
def in_process_vehicle(signing_key=None, speedup=4.0):
    server = link.UdpServerLink("udpin:127.0.0.1:0", signing_key=signing_key)
    vehicle = Vehicle(VehicleConfig(), fence=Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0)), seed=2)
    ap = Autopilot(vehicle, server, SimClock(speedup), None, AutopilotConfig())
    with running(ap):
        yield ap, link.peer_url(server.url)


def test_a_signed_client_flies_a_signed_vehicle_and_nothing_else_gets_through(monkeypatch):
    monkeypatch.delenv("REPHOTO_MAVLINK_KEY", raising=False)
    monkeypatch.delenv("REPHOTO_MAVLINK_KEY_FILE", raising=False)
    with in_process_vehicle(signing_key=KEY) as (ap, url):
        with Drone.connect(url, timeout_s=5, signing_key=KEY) as drone:
            drone.set_mode("GUIDED")
            drone.arm()
            up = drone.takeoff(1.0, timeout_s=15)
            assert -up.position_ned[2] == pytest.approx(1.0, abs=0.1)
            drone.land(wait=True, timeout_s=20)
        assert not ap.snapshot().armed and ap.snapshot().landed
        rejected = ap.server.rejected_unsigned
        with pytest.raises(LinkTimeout):  # another key: the vehicle's packets fail its check, and its own ours
            Drone.connect(url, timeout_s=1.5, signing_key=bytes(32))
        assert ap.server.rejected_unsigned > rejected
        rejected = ap.server.rejected_unsigned
        with pytest.raises(LinkTimeout):  # unsigned: refused, so never a peer the vehicle talks to
            Drone.connect(url, timeout_s=1.5)
        assert ap.server.rejected_unsigned > rejected and len(ap.server.peers) == 1, "only the signed client"
        assert not ap.snapshot().armed
    # and a signed client refuses an unsigned vehicle
    with in_process_vehicle() as (ap, url), pytest.raises(LinkTimeout):
        Drone.connect(url, timeout_s=1.5, signing_key=KEY)


def test_listeners_see_every_message_both_ways_and_a_failing_listener_breaks_nothing(caplog):
    seen = {"tx": [], "rx": []}

    def record(direction, msg):
        seen[direction].append(msg.get_type())

    def broken(direction, msg):
        raise RuntimeError("listener bug")

    with in_process_vehicle() as (_ap, url), Drone.connect(url, timeout_s=5) as drone:
        drone.add_listener(record)
        drone.add_listener(broken)
        drone.set_mode("GUIDED")
        drone.arm()
        drone.remove_listener(broken)
        drone.disarm()
    assert {"COMMAND_LONG", "HEARTBEAT"} <= set(seen["tx"])
    assert {"COMMAND_ACK", "HEARTBEAT", "LOCAL_POSITION_NED"} <= set(seen["rx"])
    assert seen["tx"].count("COMMAND_LONG") >= 3 and seen["rx"].count("COMMAND_ACK") >= 3
    assert "listener bug" in caplog.text or "failed on" in caplog.text


def test_serve_takes_its_signing_key_from_a_file(tmp_path, monkeypatch):
    monkeypatch.delenv("REPHOTO_MAVLINK_KEY", raising=False)
    monkeypatch.delenv("REPHOTO_MAVLINK_KEY_FILE", raising=False)
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY.hex())
    cfg = ServeConfig(camera=False, truth=False, mavlink="udpin:127.0.0.1:0", speedup=SPEEDUP,
                      start_ned=(0.0, 0.0, 0.0), fence=Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0)),
                      signing_key_file=str(key_file))
    with vehicle_process(cfg, timeout_s=60) as (_proc, info):
        with pytest.raises(LinkTimeout):
            Drone.connect(info.connect, timeout_s=1.0)  # unsigned: never answered
        with Drone.connect(info.connect, timeout_s=5, signing_key=KEY) as drone:
            drone.set_mode("GUIDED")
            drone.arm()
            assert drone.telemetry().armed
