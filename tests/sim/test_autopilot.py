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
def autopilot(camera=None, speedup=4.0, lockstep=False, vehicle_config=None, start_ned=(0.0, 0.0, 0.0)):
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    vehicle = Vehicle(vehicle_config or VehicleConfig(), fence=FENCE, seed=1, start_ned=start_ned)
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
        sent = []
        drone.add_listener(lambda way, m: sent.append(m) if m.get_type() == "COMMAND_LONG" else None)
        time.sleep(0.5)  # the camera component's HEARTBEAT (1 Hz of sim time)
        info = drone.camera_info()
        K = info.intrinsics()
        assert (K.width, K.height) == (640, 480)
        assert K.fx == pytest.approx(cam.K.fx, rel=1e-5) and K.fy == pytest.approx(cam.K.fy, rel=1e-5)
        assert info.focal_length_mm > 0 and info.sensor_width_mm == pytest.approx(6.4)
        assert drone.capture_still() == "http://127.0.0.1:9/stills/0.jpg"
        camera_cmds = (drone._d.MAV_CMD_REQUEST_MESSAGE, drone._d.MAV_CMD_IMAGE_START_CAPTURE)
        assert {m.target_component for m in sent if m.command in camera_cmds} == {100}, "to the camera component"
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


def test_a_lost_image_captured_is_asked_for_again_and_a_resent_capture_takes_no_second_shot():
    cam = FakeCamera()
    with autopilot(camera=cam) as (ap, url), Drone.connect(url, timeout_s=5) as drone:
        comp = ap.camera_component
        send, dropped = comp.mav.camera_image_captured_send, []

        def lossy(*fields):  # the link drops the first CAMERA_IMAGE_CAPTURED
            if not dropped:
                dropped.append(fields[8])
                return None
            return send(*fields)

        comp.mav.camera_image_captured_send = lossy
        asked = []
        drone.add_listener(lambda way, m: asked.append(m) if way == "tx" and m.get_type() == "COMMAND_LONG"
                           and m.command == drone._d.MAV_CMD_REQUEST_MESSAGE and m.param1 == 263 else None)
        assert drone.capture_still(timeout_s=8) == "http://127.0.0.1:9/stills/0.jpg"
        assert dropped == [0] and asked and asked[0].param2 == -1  # recovered by asking for the latest again
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        for confirmation in (0, 1):  # the same request twice, as after a lost ACK
            p.mav.command_long_send(1, 100, d.MAV_CMD_IMAGE_START_CAPTURE, confirmation, 0, 0, 1, 777, 0, 0, 0)
        got = p.collect(2.0)
        acks = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_IMAGE_START_CAPTURE]
        assert [a.result for a in acks] == [d.MAV_RESULT_ACCEPTED] * 2
        assert [m.image_index for m in got if m.get_type() == "CAMERA_IMAGE_CAPTURED"] == [1]
        assert cam.stills == 2  # one shot for the capture above, one for the resent request
        p.close()


def test_without_a_camera_capture_is_unsupported_and_rejections_carry_the_reason():
    with autopilot() as (_ap, url), Drone.connect(url, timeout_s=5) as drone:
        sent = []
        drone.add_listener(lambda way, m: sent.append(m) if m.get_type() == "COMMAND_LONG" else None)
        with pytest.raises(CommandRejected, match="UNSUPPORTED"):
            drone.capture_still(timeout_s=3)
        assert {m.target_component for m in sent} == {1}, "no camera heartbeat: camera commands go to the autopilot"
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
    seeds: list[int] = []
    srv = TruthServer(v.state, teleport_fn=lambda p, yaw, pitch: v.teleport(p, yaw, pitch), reseed_fn=seeds.append)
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
        c.reseed(12)
        assert seeds == [12]
        for bad in (-1, 1.5, True, "7"):
            with pytest.raises(LinkError, match="400"):
                c._call("/reseed", {"seed": bad})
        assert seeds == [12]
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


def sys_status_bits(p, d):
    m = p.wait(lambda m: m.get_type() == "SYS_STATUS")
    return {name: bool(m.onboard_control_sensors_health & getattr(d, "MAV_SYS_STATUS_" + name))
            for name in ("GEOFENCE", "AHRS", "PREARM_CHECK", "SENSOR_GPS")}, m


def test_sys_status_health_prearm_and_geofence_bits_and_an_integer_arming_check():
    with autopilot(start_ned=(12.0, 0.0, 0.0)) as (ap, _url):  # outside the ±10 m fence box
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        bits, m = sys_status_bits(p, d)
        assert m.onboard_control_sensors_present & d.MAV_SYS_STATUS_PREARM_CHECK
        assert bits == {"GEOFENCE": False, "AHRS": True, "PREARM_CHECK": False, "SENSOR_GPS": True}
        p.mav.command_long_send(1, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert p.wait(lambda m: m.get_type() == "COMMAND_ACK").result == d.MAV_RESULT_FAILED
        p.mav.param_set_send(1, 1, b"ARMING_CHECK", 0, d.MAV_PARAM_TYPE_INT32)
        echo = p.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "ARMING_CHECK")
        assert (echo.param_type, echo.param_value) == (d.MAV_PARAM_TYPE_INT32, 0.0)
        assert sys_status_bits(p, d)[0]["PREARM_CHECK"], "arming would pass now"
        p.mav.command_long_send(1, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert p.wait(lambda m: m.get_type() == "COMMAND_ACK").result == d.MAV_RESULT_ACCEPTED
        p.mav.param_request_list_send(1, 1)
        values = [m for m in p.collect(0.5) if m.get_type() == "PARAM_VALUE"]
        types = {m.param_id: m.param_type for m in values}
        assert len(types) == values[0].param_count
        assert types["FS_GCS_ENABLE"] == d.MAV_PARAM_TYPE_INT8 and types["WPNAV_SPEED"] == d.MAV_PARAM_TYPE_REAL32
        assert types["RTL_ALT"] == d.MAV_PARAM_TYPE_INT32
        # the firmware's failsafe and fence parameters, typed as ArduCopter 4.7 types them, with its defaults
        # (FENCE_ENABLE: this vehicle starts with its site's fence on; the firmware with 0)
        got = {m.param_id: (m.param_type, m.param_value) for m in values}
        assert {n: got[n] for n in ("FS_OPTIONS", "FS_GCS_TIMEOUT", "GUID_TIMEOUT", "FENCE_TYPE", "FENCE_ALT_MAX",
                                    "FENCE_ENABLE")} == {
            "FS_OPTIONS": (d.MAV_PARAM_TYPE_INT32, 16.0), "FS_GCS_TIMEOUT": (d.MAV_PARAM_TYPE_REAL32, 5.0),
            "GUID_TIMEOUT": (d.MAV_PARAM_TYPE_REAL32, 3.0), "FENCE_TYPE": (d.MAV_PARAM_TYPE_INT8, 7.0),
            "FENCE_ALT_MAX": (d.MAV_PARAM_TYPE_REAL32, 100.0), "FENCE_ENABLE": (d.MAV_PARAM_TYPE_INT8, 1.0)}
        p.mav.param_set_send(1, 1, b"FS_OPTIONS", 8, d.MAV_PARAM_TYPE_INT32)
        echo = p.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "FS_OPTIONS")
        assert echo.param_value == 8.0 and ap.vehicle.config.fs_options == 8
        p.close()
    with autopilot() as (ap, _url):
        p = Peer(ap.server.url)
        p.heartbeat()
        assert sys_status_bits(p, p.d)[0] == {"GEOFENCE": True, "AHRS": True, "PREARM_CHECK": True, "SENSOR_GPS": True}
        p.close()


def test_the_camera_is_component_100_with_its_own_heartbeat_and_acks():
    cam = FakeCamera()
    with autopilot(camera=cam) as (ap, _url):
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        hb = p.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 100)
        assert (hb.type, hb.autopilot) == (d.MAV_TYPE_CAMERA, d.MAV_AUTOPILOT_INVALID)
        p.mav.command_long_send(1, 100, d.MAV_CMD_REQUEST_MESSAGE, 0, d.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                                0, 0, 0, 0, 0, 0)
        got = p.collect(0.5)
        info = [m for m in got if m.get_type() == "CAMERA_INFORMATION"]
        ack = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_REQUEST_MESSAGE]
        assert info and info[0].get_srcComponent() == 100 and info[0].resolution_h == 640
        assert ack and ack[0].get_srcComponent() == 100 and ack[0].result == d.MAV_RESULT_ACCEPTED
        for comp in (100, 1):  # addressed to the camera, or to the autopilot as our client did before
            p.mav.command_long_send(1, comp, d.MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 0, 1, 0, 0, 0, 0)
            got = p.collect(0.5)
            ack = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_IMAGE_START_CAPTURE]
            assert ack[0].get_srcComponent() == comp and ack[0].result == d.MAV_RESULT_ACCEPTED
            shot = [m for m in got if m.get_type() == "CAMERA_IMAGE_CAPTURED"]
            assert shot[0].get_srcComponent() == 100 and shot[0].capture_result == 1
        assert cam.stills == 2
        p.close()


def test_gps_raw_vfr_hud_and_attitude_quaternion_stream_by_default_and_follow_message_interval():
    with autopilot(speedup=4.0) as (ap, _url):
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        msgs = p.collect(1.5)  # ≈ 6 s of sim time
        count = {t: sum(m.get_type() == t for m in msgs) for t in ("GPS_RAW_INT", "VFR_HUD", "ATTITUDE_QUATERNION")}
        assert all(n >= 5 for n in count.values()), count
        gps = next(m for m in msgs if m.get_type() == "GPS_RAW_INT")
        assert gps.fix_type == d.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible > 0
        assert abs(gps.lat - -353632610) <= 15  # the estimate: the origin within its wander (3 cm std)
        q = next(m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION")
        assert math.isclose(q.q1 ** 2 + q.q2 ** 2 + q.q3 ** 2 + q.q4 ** 2, 1.0, rel_tol=1e-5)
        p.mav.command_long_send(1, 1, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, d.MAVLINK_MSG_ID_GPS_RAW_INT, 50000, 0, 0,
                                0, 0, 0)
        p.mav.command_long_send(1, 1, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, d.MAVLINK_MSG_ID_VFR_HUD, -1, 0, 0, 0, 0, 0)
        p.collect(0.3)
        msgs = p.collect(1.0)
        t = np.array([m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"])
        assert len(t) > 3
        t = np.array([m.time_usec for m in msgs if m.get_type() == "GPS_RAW_INT"]) / 1e6
        assert np.median(np.diff(t)) == pytest.approx(0.05, abs=0.01), "20 Hz of sim time"
        assert not [m for m in msgs if m.get_type() == "VFR_HUD"]
        p.close()


def test_mission_protocol_upload_download_clear_in_float_and_int_for_all_three_lists():
    with autopilot() as (ap, _url):
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        lat, lon = -35.3632, 149.1653
        # a rally list in float MISSION_ITEMs: the vehicle asks back in kind (MISSION_REQUEST)
        p.mav.mission_count_send(1, 1, 2, d.MAV_MISSION_TYPE_RALLY)
        for seq in range(2):
            req = p.wait(lambda m: m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT"))
            assert req.seq == seq and req.mission_type == d.MAV_MISSION_TYPE_RALLY
            assert req.get_type() == ("MISSION_REQUEST_INT" if seq == 0 else "MISSION_REQUEST")
            p.mav.mission_item_send(1, 1, seq, d.MAV_FRAME_GLOBAL_RELATIVE_ALT, d.MAV_CMD_NAV_RALLY_POINT, 0, 1,
                                    0, 0, 0, 0, lat + seq * 1e-4, lon, 10.0, d.MAV_MISSION_TYPE_RALLY)
        ack = p.wait(lambda m: m.get_type() == "MISSION_ACK")
        assert (ack.type, ack.mission_type) == (d.MAV_MISSION_ACCEPTED, d.MAV_MISSION_TYPE_RALLY)
        p.mav.mission_request_list_send(1, 1, d.MAV_MISSION_TYPE_RALLY)
        assert p.wait(lambda m: m.get_type() == "MISSION_COUNT").count == 2
        p.mav.mission_request_int_send(1, 1, 1, d.MAV_MISSION_TYPE_RALLY)
        item = p.wait(lambda m: m.get_type() == "MISSION_ITEM_INT")
        f32 = np.float32  # MISSION_ITEM carries float32 degrees (about 1 m): what came in goes out
        want = (1, round(float(f32(lat + 1e-4)) * 1e7), round(float(f32(lon)) * 1e7), 10.0)
        assert (item.seq, item.x, item.y, item.z) == want
        assert len(ap.missions.lists[d.MAV_MISSION_TYPE_MISSION]) == 0, "lists are kept apart"
        # a malformed fence (a 2-vertex polygon) is refused with the firmware's MAV_MISSION_ERROR, and leaves the
        # vehicle's zones alone
        p.mav.mission_count_send(1, 1, 2, d.MAV_MISSION_TYPE_FENCE)
        for seq in range(2):
            p.wait(lambda m, seq=seq: m.get_type() == "MISSION_REQUEST_INT" and m.seq == seq)
            p.mav.mission_item_int_send(1, 1, seq, d.MAV_FRAME_GLOBAL, d.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0,
                                        1, 2, 0, 0, 0, int(lat * 1e7), int((lon + seq * 1e-4) * 1e7), 0,
                                        d.MAV_MISSION_TYPE_FENCE)
        ack = p.wait(lambda m: m.get_type() == "MISSION_ACK")
        assert ack.type == d.MAV_MISSION_ERROR and not ap.vehicle.zones.zones
        p.mav.mission_clear_all_send(1, 1, d.MAV_MISSION_TYPE_ALL)
        assert p.wait(lambda m: m.get_type() == "MISSION_ACK").type == d.MAV_MISSION_ACCEPTED
        p.mav.mission_request_list_send(1, 1, d.MAV_MISSION_TYPE_RALLY)
        assert p.wait(lambda m: m.get_type() == "MISSION_COUNT").count == 0
        p.close()


def test_every_mavftp_request_is_answered_at_once():
    from rephoto.sim import mavftp

    for opcode in range(1, 20):
        req = list(mavftp.HEADER.pack(7, 3, opcode, 0, 0, 0, 0, 0)) + [0] * 239
        rep = mavftp.reply(req)
        seq, session, op, size, req_op = mavftp.HEADER.unpack_from(bytes(rep))[:5]
        assert (seq, session, req_op) == (8, 3, opcode) and op in (mavftp.OP_ACK, mavftp.OP_NAK)
        if op == mavftp.OP_NAK:
            assert size == 1 and rep[mavftp.HEADER.size] in (mavftp.ERR_FILE_NOT_FOUND, mavftp.ERR_UNKNOWN_COMMAND)
    assert mavftp.reply(list(mavftp.HEADER.pack(1, 0, mavftp.OP_NAK, 0, 0, 0, 0, 0))) is None, "never answer a reply"
    with autopilot() as (ap, _url):
        p = Peer(ap.server.url)
        p.heartbeat()
        p.mav.file_transfer_protocol_send(0, 1, 1, list(mavftp.HEADER.pack(1, 0, mavftp.OP_OPEN_FILE_RO, 0, 0, 0, 0, 0))
                                          + [0] * 239)
        m = p.wait(lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL")
        assert m.payload[3] == mavftp.OP_NAK and m.payload[mavftp.HEADER.size] == mavftp.ERR_FILE_NOT_FOUND
        p.close()


def test_global_targets_reposition_and_home_over_mavlink():
    with autopilot(speedup=6.0) as (ap, _url):
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        v = ap.vehicle
        ap.call_in_loop(lambda: (v.set_mode("GUIDED"), v.arm(), v.takeoff(3.0)))
        end = time.monotonic() + 5
        while -ap.snapshot().est_position_ned[2] < 2.9 and time.monotonic() < end:
            p.heartbeat()
            time.sleep(0.1)
        origin = ap.origin
        dn = 1e-7 * (origin.latlon_e7(np.array([1.0, 0.0]))[0] - origin.latlon_e7(np.zeros(2))[0])  # degrees per m

        def arrive(target, what):
            end = time.monotonic() + 6
            while math.dist(ap.snapshot().est_position_ned, target) > 0.3:
                assert time.monotonic() < end, f"{what}: at {ap.snapshot().est_position_ned}"
                p.heartbeat()
                time.sleep(0.1)

        p.mav.set_position_target_global_int_send(
            0, 1, 1, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, link.TYPE_MASK_POSITION,
            round((origin.lat_deg + 4 * dn) * 1e7), round(origin.lon_deg * 1e7), 3.0, 0, 0, 0, 0, 0, 0, 0, 0,
        )
        arrive((4.0, 0.0, -3.0), "SET_POSITION_TARGET_GLOBAL_INT")
        lat, lon = np.float32(origin.lat_deg + 2 * dn), np.float32(origin.lon_deg)  # COMMAND_LONG: float32, AMSL
        p.mav.command_long_send(1, 1, d.MAV_CMD_DO_REPOSITION, 0, -1, 0, 0, math.nan, lat, lon, origin.alt_m + 4.0)
        assert p.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_DO_REPOSITION).result == 0
        arrive((*origin.north_east(float(lat), float(lon)), -4.0), "DO_REPOSITION")
        p.mav.command_int_send(1, 1, d.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, d.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0,
                               math.nan, round(origin.lat_deg * 1e7), round(origin.lon_deg * 1e7), 3.0)
        ack = p.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == d.MAV_CMD_DO_REPOSITION)
        assert ack.result == d.MAV_RESULT_DENIED, "terrain frames are not simulated"
        p.mav.command_long_send(1, 1, d.MAV_CMD_REQUEST_MESSAGE, 0, d.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                                0, 0, 0, 0, 0, 0)
        o = p.wait(lambda m: m.get_type() == "GPS_GLOBAL_ORIGIN")
        assert (o.latitude, o.longitude) == origin.latlon_e7(np.zeros(2))
        p.mav.command_long_send(1, 1, d.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0)
        h = p.wait(lambda m: m.get_type() == "HOME_POSITION")
        assert (h.latitude, h.longitude) == origin.latlon_e7(ap.snapshot().home_ned)
        p.close()


def test_auto_flies_the_uploaded_mission_from_takeoff_to_landing():
    with autopilot(speedup=8.0) as (ap, _url):
        p = Peer(ap.server.url)
        d = p.d
        p.heartbeat()
        o = ap.origin
        lat, lon = o.latlon_e7(np.array([4.0, -3.0]))
        rel = d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        items = [  # home, takeoff to 3 m, a waypoint 4 m N 3 m W at 2 m (1 s hold), an unknown item, land
            (d.MAV_FRAME_GLOBAL_INT, d.MAV_CMD_NAV_WAYPOINT, 0, 0, *o.latlon_e7(np.zeros(2)), 0.0),
            (rel, d.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 3.0),
            (rel, d.MAV_CMD_NAV_WAYPOINT, 1.0, 0.5, lat, lon, 2.0),
            (rel, d.MAV_CMD_DO_SET_RELAY, 0, 0, 0, 0, 0.0),
            (rel, d.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0.0),
        ]
        p.mav.command_long_send(1, 1, d.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
        assert p.wait(lambda m: m.get_type() == "COMMAND_ACK").result == d.MAV_RESULT_FAILED, "no mission yet"
        p.mav.mission_count_send(1, 1, len(items), d.MAV_MISSION_TYPE_MISSION)
        for seq, (frame, cmd, p1, p2, x, y, z) in enumerate(items):
            p.wait(lambda m, seq=seq: m.get_type() == "MISSION_REQUEST_INT" and m.seq == seq)
            p.mav.mission_item_int_send(1, 1, seq, frame, cmd, 0, 1, p1, p2, 0, 0, x, y, z, d.MAV_MISSION_TYPE_MISSION)
        assert p.wait(lambda m: m.get_type() == "MISSION_ACK").type == d.MAV_MISSION_ACCEPTED
        v = ap.vehicle
        assert ap.call_in_loop(lambda: (v.set_mode("GUIDED"), v.arm()))[1].ok
        p.mav.command_long_send(1, 1, d.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
        assert p.wait(lambda m: m.get_type() == "COMMAND_ACK").result == d.MAV_RESULT_ACCEPTED
        assert p.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1).custom_mode == 3  # AUTO
        reached, lowest, at_wp = [], 0.0, []
        end = time.monotonic() + 15
        while ap.snapshot().armed or not reached:
            assert time.monotonic() < end, f"mission not flown: reached {reached}, mode {ap.snapshot().mode}"
            p.heartbeat()
            for m in p.collect(0.1):
                if m.get_type() == "MISSION_ITEM_REACHED":
                    reached.append(m.seq)
                    at_wp.append(ap.snapshot().est_position_ned.copy())
            lowest = min(lowest, float(ap.snapshot().est_position_ned[2]))
        assert reached == [1, 2, 3]
        assert lowest == pytest.approx(-3.0, abs=0.3), "climbed to the takeoff altitude"
        assert np.allclose(at_wp[1], (4.0, -3.0, -2.0), atol=0.5)
        s = ap.snapshot()
        assert s.landed and not s.armed and s.mode == "LAND"
        assert np.allclose(s.est_position_ned[:2], (4.0, -3.0), atol=0.6), "landed where the mission said"
        p.close()
