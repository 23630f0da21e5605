"""The simulated autopilot over real UDP loopback, in-process (raw MAVLink peer and the Drone client)."""

import contextlib
import math
import socket
import time

import numpy as np
import pytest

from rephoto.drone import link
from rephoto.drone.client import Drone
from rephoto.errors import CameraError, CommandRejected, LinkError
from rephoto.geometry import Intrinsics
from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
from rephoto.sim.truth import TruthClient, TruthServer
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

FENCE = Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0))


@contextlib.contextmanager
def autopilot(camera=None, speedup=4.0, lockstep=False, vehicle_config=None):
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    vehicle = Vehicle(vehicle_config or VehicleConfig(), fence=FENCE, seed=1)
    ap = Autopilot(vehicle, server, SimClock(speedup, lockstep), camera, AutopilotConfig())
    with running(ap):
        yield ap, link.peer_url(server.url)


class Peer:
    """A bare MAVLink 2 peer on its own UDP socket."""

    def __init__(self, server_url: str, system: int = 255):
        u = link.parse_udp_url(server_url)
        self.addr = (u.host, u.port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.05)
        self.d = link.mavlink_dialect()
        self.mav = self.d.MAVLink(self, srcSystem=system, srcComponent=190)
        self.parser = self.d.MAVLink(None)
        self.parser.robust_parsing = True

    def write(self, buf):
        self.sock.sendto(bytes(buf), self.addr)

    def raw(self, data: bytes):
        self.sock.sendto(data, self.addr)

    def heartbeat(self):
        self.mav.heartbeat_send(self.d.MAV_TYPE_GCS, self.d.MAV_AUTOPILOT_INVALID, 0, 0, 4)

    def collect(self, duration_s: float):
        out, end = [], time.monotonic() + duration_s
        while time.monotonic() < end:
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            out += [m for m in (self.parser.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
        return out

    def wait(self, pred, timeout_s: float = 5.0):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for m in self.collect(0.05):
                if pred(m):
                    return m
        raise AssertionError("message not received")

    def close(self):
        self.sock.close()


def test_heartbeat_identity_and_set_mode_ack():
    with autopilot() as (ap, _url):
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        hb = p.wait(lambda m: m.get_type() == "HEARTBEAT")
        assert (hb.type, hb.autopilot, hb.custom_mode) == (d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
        assert hb.get_msgbuf()[0] == 0xFD, "MAVLink 2 framing"
        p.mav.set_mode_send(1, d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        ack = p.wait(lambda m: m.get_type() == "COMMAND_ACK")
        assert (ack.command, ack.result) == (d.MAVLINK_MSG_ID_SET_MODE, d.MAV_RESULT_ACCEPTED)
        hb = p.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 4)
        assert hb.base_mode & d.MAV_MODE_FLAG_GUIDED_ENABLED
        p.mav.set_mode_send(1, d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
        ack = p.wait(lambda m: m.get_type() == "COMMAND_ACK")
        assert ack.result == d.MAV_RESULT_DENIED
        p.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)  # not a command it knows
        ack = p.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 31999)
        assert ack.result == d.MAV_RESULT_UNSUPPORTED
        p.close()


def test_garbage_and_out_of_range_setpoints_never_stop_the_vehicle():
    rng = np.random.default_rng(7)
    with autopilot(speedup=4.0) as (ap, url), Drone.connect(url, timeout_s=5) as drone:
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(1.5, timeout_s=20)
        bad = Peer(ap.server.url)
        d = bad.d
        good = bad.d.MAVLink(None, srcSystem=200, srcComponent=1).command_long_encode(
            1, 1, d.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0
        )
        packet = good.pack(bad.d.MAVLink(None, srcSystem=200, srcComponent=1))
        for i in range(300):
            n = int(rng.integers(0, 300))
            junk = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            if i % 3 == 0:
                junk = b"\xfd" + junk  # looks like a MAVLink 2 start
            bad.raw(junk)
            if i % 50 == 0:
                time.sleep(0.01)
        bad.raw(packet[: len(packet) // 2])  # truncated LAND
        bad.raw(packet[:-1] + bytes([packet[-1] ^ 0xFF]))  # LAND with a broken CRC
        # decodable but absurd: NaN and huge setpoints, NaN command parameters
        drone._send("set_position_target_local_ned_send", 0, 1, 1, d.MAV_FRAME_LOCAL_NED,
                    link.TYPE_MASK_POSITION, math.nan, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0)
        drone.send_velocity_ned(1e6, 0.0, 0.0)
        with pytest.raises(CommandRejected):
            drone.command_long(d.MAV_CMD_DO_CHANGE_SPEED, (1, math.inf, -1))
        time.sleep(0.5)
        tel = drone.telemetry()
        assert tel.mode == "GUIDED" and tel.armed, "the broken LAND packets were not obeyed"
        assert tel.heartbeat_age_s < 1.5
        texts = " | ".join(drone.statustexts())
        assert "not finite" in texts and "Velocity clamped" in texts
        assert ap.server.bad_packets > 10
        assert bad.sock.getsockname()[1] not in [a[1] for a in ap.server.peers], "garbage is no peer"
        drone.hover()
        bad.close()


def test_message_interval_sets_rates_in_sim_time():
    with autopilot(speedup=0.0, lockstep=True) as (ap, _url):  # uncapped: sim time runs ahead
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        p.mav.command_long_send(1, 1, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                d.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000, 0, 0, 0, 0, 0)
        p.mav.command_long_send(1, 1, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, d.MAVLINK_MSG_ID_ATTITUDE, -1, 0, 0, 0, 0, 0)
        p.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_SET_MESSAGE_INTERVAL)
        p.collect(0.2)
        msgs = p.collect(1.0)
        t = np.array([m.time_boot_ms for m in msgs if m.get_type() == "LOCAL_POSITION_NED"])
        assert len(t) > 20
        assert np.median(np.diff(t)) == pytest.approx(20, abs=1.5), "50 Hz of sim time"
        assert (t[-1] - t[0]) / 1000.0 > 1.5, "lockstep uncapped runs faster than real time"
        assert not [m for m in msgs if m.get_type() == "ATTITUDE"], "interval -1 stops the stream"
        p.close()


def test_body_frame_velocity_and_moves_follow_the_heading():
    with autopilot(speedup=4.0) as (_ap, url), Drone.connect(url, timeout_s=5) as drone:
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(1.5, timeout_s=20)
        start = drone.goto_ned(drone.telemetry().position_ned, yaw=math.pi / 2, timeout_s=20)  # face east
        tel = drone.move_body(1.0, 0.0, 0.0, timeout_s=20)  # 1 m forward = east
        assert tel.position_ned[1] - start.position_ned[1] == pytest.approx(1.0, abs=0.06)
        assert abs(tel.position_ned[0] - start.position_ned[0]) < 0.06
        d = link.mavlink_dialect()  # a raw BODY_OFFSET_NED position offset: 1 m right of east is south
        drone._setpoint(d.MAV_FRAME_BODY_OFFSET_NED, link.TYPE_MASK_POSITION_YAW, (0.0, 1.0, 0.0), (0, 0, 0), 0.0, 0)
        tel = drone.wait_for(lambda t: t.position_ned[0] < tel.position_ned[0] - 0.95, 10, "1 m south")
        assert tel.yaw == pytest.approx(math.pi / 2, abs=0.05), "yaw 0 in a body frame keeps the heading"
        t0 = drone.telemetry()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # 4 s of sim time at 1 m/s forward-right...
            drone.send_velocity_body(0.0, 1.0, 0.0)  # ...right of east is south
            time.sleep(0.1)
        drone.hover()
        t1 = drone.telemetry()
        assert t1.position_ned[0] - t0.position_ned[0] < -1.5
        assert abs(t1.position_ned[1] - t0.position_ned[1]) < 0.3
        assert 1.5 < drone.time_scale < 6.5, "the client measures the sim's speed-up"


class FakeCamera:
    def __init__(self, fail=False):
        self.K = Intrinsics.from_hfov(640, 480, math.radians(70))
        self.zoom = 1.0
        self.fail = fail
        self.stills = 0

    @property
    def intrinsics(self):
        return self.K.zoomed(self.zoom)

    @property
    def stream_url(self):
        return "http://127.0.0.1:9/stream.mjpg"

    def capture_still(self, timeout_s=None):
        if self.fail:
            raise CameraError("renderer gone")
        self.stills += 1
        return self.stills - 1, f"http://127.0.0.1:9/stills/{self.stills - 1}.jpg"

    def set_zoom(self, factor):
        self.zoom = factor


def test_camera_information_capture_zoom_and_gimbal():
    cam = FakeCamera()
    with autopilot(camera=cam) as (_ap, url), Drone.connect(url, timeout_s=5) as drone:
        info = drone.camera_info()
        K = info.intrinsics()
        assert (K.width, K.height) == (640, 480)
        assert K.fx == pytest.approx(cam.K.fx, rel=1e-5) and K.fy == pytest.approx(cam.K.fy, rel=1e-5)
        assert info.focal_length_mm > 0 and info.sensor_width_mm == pytest.approx(6.4)
        assert drone.capture_still() == "http://127.0.0.1:9/stills/0.jpg"
        assert drone.capture_still() == "http://127.0.0.1:9/stills/1.jpg"
        drone.set_zoom_range(100)
        assert cam.zoom == pytest.approx(4.0)
        assert drone.camera_info().intrinsics().fx == pytest.approx(4 * cam.K.fx, rel=1e-5)
        assert drone.video_stream_uri() == cam.stream_url
        drone.set_gimbal_pitch(math.radians(-30))
        assert drone.telemetry().gimbal_pitch == pytest.approx(math.radians(-30), abs=math.radians(1))
        drone.set_gimbal_pitch(math.radians(-120))  # clamped to the gimbal's −90°
        assert drone.telemetry().gimbal_pitch == pytest.approx(math.radians(-90), abs=math.radians(1))
        cam.fail = True
        with pytest.raises(CameraError):
            drone.capture_still()


def test_without_a_camera_capture_is_unsupported_and_rejections_carry_the_reason():
    with autopilot() as (_ap, url), Drone.connect(url, timeout_s=5) as drone:
        with pytest.raises(CommandRejected, match="UNSUPPORTED"):
            drone.capture_still(timeout_s=3)
        drone.set_mode("GUIDED")
        with pytest.raises(CommandRejected, match="not armed"):
            drone.takeoff(2.0)
        drone.set_mode("LAND")
        with pytest.raises(CommandRejected, match="not armable"):
            drone.arm()


def test_parameters_read_and_set():
    with autopilot() as (ap, _url):
        p = Peer(ap.server.url)
        p.heartbeat()
        p.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
        v = p.wait(lambda m: m.get_type() == "PARAM_VALUE")
        assert v.param_value == pytest.approx(5.0)
        p.mav.param_set_send(1, 1, b"FS_GCS_TIMEOUT", 3.0, p.d.MAV_PARAM_TYPE_REAL32)
        v = p.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_value != 5.0)
        assert v.param_value == pytest.approx(3.0)
        assert ap.vehicle.config.gcs_failsafe_timeout_s == pytest.approx(3.0)
        p.close()


def test_truth_channel_serves_the_true_state_and_pose_and_teleports():
    v = Vehicle(VehicleConfig(nav_drift_m=0.2), fence=FENCE, seed=0)
    v.run(5.0)
    srv = TruthServer(v.state, teleport_fn=lambda p, yaw, pitch: v.teleport(p, yaw, pitch))
    srv.start()
    url = srv.url
    try:
        c = TruthClient(url)
        st = c.state()
        assert st["landed"] is True and st["mode"] == "STABILIZE"
        assert st["position_ned"] != st["est_position_ned"], "truth, not the estimate"
        assert np.allclose(c.camera_pose().R, v.state().camera_pose().R)
        c.teleport([1.0, 2.0, -3.0], yaw=math.pi / 2, gimbal_pitch=-0.5)
        st = c.state()
        assert np.allclose(st["position_ned"], [1.0, 2.0, -3.0]) and st["yaw"] == pytest.approx(math.pi / 2)
        assert np.allclose(c.camera_pose().center, [1.0, 2.0, -3.0])
        with pytest.raises(LinkError, match="404"):
            c._call("/nope")
    finally:
        srv.stop()
    with pytest.raises(LinkError, match="did not answer"):
        TruthClient(url, timeout_s=1.0).state()


def test_a_retried_command_is_acknowledged_again_not_executed_twice():
    with autopilot() as (ap, _url):
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        p.mav.command_long_send(1, 1, d.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        p.mav.command_long_send(1, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        for confirmation in (0, 1):  # the retry of a takeoff must not fail as "already flying"
            p.mav.command_long_send(1, 1, d.MAV_CMD_NAV_TAKEOFF, confirmation, 0, 0, 0, math.nan, 0, 0, 2.0)
        acks = [m for m in p.collect(1.0) if m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_NAV_TAKEOFF]
        assert [a.result for a in acks] == [d.MAV_RESULT_ACCEPTED] * 2
        p.mav.command_long_send(1, 1, d.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, math.nan, 0, 0, 2.0)  # a new one
        ack = p.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_NAV_TAKEOFF)
        assert ack.result == d.MAV_RESULT_FAILED
        p.close()


def test_change_speed_types_and_fs_gcs_enable_reach_the_vehicle():
    with autopilot() as (ap, _url):
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        results = {}
        for speed_type, speed in ((1, 0.7), (2, 0.4), (3, 0.3), (7, 1.0), (1, 0.0), (0, -2)):
            p.mav.command_long_send(1, 1, d.MAV_CMD_DO_CHANGE_SPEED, 0, speed_type, speed, -1, 0, 0, 0, 0)
            ack = p.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_DO_CHANGE_SPEED)
            results[(speed_type, speed)] = ack.result
        v = ap.vehicle
        assert results[(7, 1.0)] == d.MAV_RESULT_DENIED, "an unknown speed type"
        assert all(r == d.MAV_RESULT_ACCEPTED for k, r in results.items() if k != (7, 1.0))
        assert (v._speed_up, v._speed_down) == pytest.approx((0.4, 0.3))
        assert v._speed_xy == v.config.speed_xy_mps, "ground speed 0: no change; -2: back to the default"
        p.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 5.0, d.MAV_PARAM_TYPE_INT8)
        echo = p.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "FS_GCS_ENABLE")
        assert echo.param_value == 5.0 and v.config.gcs_failsafe == 5
        p.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 2.5, d.MAV_PARAM_TYPE_INT8)  # no such value: refused
        echo = p.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "FS_GCS_ENABLE")
        assert echo.param_value == 5.0 and v.config.gcs_failsafe == 5
        p.close()
