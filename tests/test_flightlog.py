"""Flight logs: written through the real paths, read back with the plain mcap and mcap-protobuf readers."""

import json
import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from rephoto import geometry
from rephoto.errors import InputFileError, LocalizationFailed
from rephoto.flightlog import FlightLog, format_summary, summarize
from rephoto.flightlog.vehicle import vehicle_pose_enu


class JsonDecoderFactory:
    """mcap's decoder protocol for the ``json`` message encoding."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def read_all(path):
    """[(topic, schema name, decoded message, log time)]: protobuf by mcap-protobuf's decoder, JSON by json."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.append((channel.topic, schema.name, decoded, message.log_time))
    return out


def json_schemas(path):
    """{topic: (schema name, JSON Schema)} of the JSON channels, as stored in the file."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return {c.topic: (summary.schemas[c.schema_id].name, json.loads(summary.schemas[c.schema_id].data))
            for c in summary.channels.values() if c.message_encoding == "json"}


def check_json_messages(path):
    """Every JSON message validates against its channel's schema (a real one); returns the count."""
    from jsonschema import Draft202012Validator

    schemas = json_schemas(path)
    validators = {}
    for topic, (name, schema) in schemas.items():
        Draft202012Validator.check_schema(schema)
        assert schema["type"] == "object" and schema["properties"] and schema["required"], (topic, name)
        validators[topic] = Draft202012Validator(schema)
    n = 0
    for topic, _name, decoded, _t in read_all(path):
        if topic in validators:
            validators[topic].validate(decoded)
            n += 1
    return n


def mav():
    from rephoto.drone.link import mavlink_dialect

    return mavlink_dialect()


# ---- writing and reading -------------------------------------------------------------------------


def test_flight_log_round_trip_with_foxglove_schemas(tmp_path):
    path = tmp_path / "t.mcap"
    rng = np.random.default_rng(0)
    pose = geometry.camera_pose_from_vehicle(np.array([1.0, 2.0, -3.0]), 0.5)
    with FlightLog(path) as log:
        for i in range(3):
            t = 1_000_000_000 * (i + 1)
            log.image_rgb(rng.integers(0, 255, (480, 1280, 3), dtype=np.uint8), t_ns=t)
            log.pose(pose, t_ns=t)
            log.pose(pose, truth=True, t_ns=t)
            log.e_kpa(30.0 / (i + 1), i, "stage2", t_ns=t)
            log.command("velocity_body", t_ns=t, v_body=[0.1, 0.0, 0.0], yaw_rate=0.0, e_kpa=math.nan)
        log.log("done", t_ns=4_000_000_000)
    assert not (tmp_path / "t.mcap.part").exists()

    s = summarize(path)
    assert s["topics"]["/camera/image"]["schema"] == "foxglove.CompressedImage"
    assert s["topics"]["/camera/image"]["messages"] == 3
    assert s["topics"]["/pose/true"]["schema"] == "foxglove.PoseInFrame"
    assert s["topics"]["/tf"]["schema"] == "foxglove.FrameTransform"
    assert s["topics"]["/log"]["messages"] == 1
    assert s["duration_s"] == pytest.approx(3.0)

    msgs = read_all(path)
    poses = [m for topic, _, m, _ in msgs if topic == "/pose/estimated"]
    pos = poses[0].pose.position
    assert (pos.x, pos.y, pos.z) == pytest.approx((2.0, 1.0, 3.0))  # NED (1, 2, -3) in ENU
    assert poses[0].frame_id == "map"
    e = [m for topic, _, m, _ in msgs if topic == "/e_kpa"]
    assert [round(x["e_kpa"]) for x in e] == [30, 15, 10]
    cmd = next(m for topic, _, m, _ in msgs if topic == "/command")
    assert cmd["e_kpa"] is None  # NaN is not JSON: null
    import cv2

    jpeg = next(m for topic, _, m, _ in msgs if topic == "/camera/image")
    img = cv2.imdecode(np.frombuffer(jpeg.data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (240, 640, 3)  # 1280 wide: downscaled to 640
    assert check_json_messages(path) == 6


def test_vehicle_pose_is_base_link_flu_in_local_enu():
    pos, q = vehicle_pose_enu(np.array([1.0, 2.0, -3.0]), 0.0, 0.0, math.pi / 2)  # facing east
    R = geometry.matrix_from_quaternion_xyzw(q)
    assert pos == pytest.approx([2.0, 1.0, 3.0])
    assert R[:, 0] == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)  # forward: east
    assert R[:, 2] == pytest.approx([0.0, 0.0, 1.0], abs=1e-12)  # up: up
    _, q = vehicle_pose_enu(np.zeros(3), 0.2, 0.0, 0.0)  # facing north, rolled right
    R = geometry.matrix_from_quaternion_xyzw(q)
    assert R[:, 1] == pytest.approx([-math.cos(0.2), 0.0, math.sin(0.2)], abs=1e-12)  # left wing: west, and up


# ---- telemetry and MAVLink -----------------------------------------------------------------------


class TelemetryOnly:
    """Flies a circle in wall time; mode and armed as set; no MAVLink listener."""

    def __init__(self):
        self.t0, self.mode, self.armed = time.monotonic(), "GUIDED", True
        self.listeners, self.removed, self.fail = [], [], False

    def telemetry(self):
        if self.fail:
            raise RuntimeError("telemetry broke (fake)")
        t = time.monotonic() - self.t0
        p = np.array([math.cos(t), math.sin(t), -2.0])
        return SimpleNamespace(time_s=t, position_ned=p, velocity_ned=np.array([-math.sin(t), math.cos(t), 0.0]),
                               roll=0.01, pitch=-0.02, yaw=t, gimbal_pitch=-0.3, mode=self.mode, armed=self.armed,
                               landed=False, battery_voltage=15.8, battery_remaining_pct=math.nan,
                               heartbeat_age_s=0.2, received_at=time.monotonic())



class AttachOnly(TelemetryOnly):
    """Calls its listeners on ``emit``; cannot detach them."""

    def add_listener(self, fn):
        self.listeners.append(fn)

    def emit(self, direction, msg):
        for fn in list(self.listeners):
            fn(direction, msg)


class FakeDrone(AttachOnly):
    """The client's listener API: ``add_listener`` and ``remove_listener``."""

    def remove_listener(self, fn):
        self.removed.append(fn)
        self.listeners.remove(fn)


def _traffic(d):
    """A short exchange: a setpoint, a command and its ACK, a refused one, a param echo, a gimbal command,
    a failsafe STATUSTEXT, a position fix; and a stream message the log leaves out."""
    return [
        ("tx", d.MAVLink_set_position_target_local_ned_message(10, 1, 1, d.MAV_FRAME_LOCAL_NED, 0x09F8, 1.0, 2.0,
                                                                -3.0, 0, 0, 0, 0, 0, 0, 0.5, 0)),
        ("tx", d.MAVLink_command_long_message(1, 1, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 5e4, 0, 0, 0, 0, 0)),
        ("rx", d.MAVLink_command_ack_message(d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAV_RESULT_ACCEPTED)),
        ("rx", d.MAVLink_command_ack_message(d.MAV_CMD_COMPONENT_ARM_DISARM, d.MAV_RESULT_DENIED)),
        ("tx", d.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 150.0, d.MAV_PARAM_TYPE_REAL32)),
        ("rx", d.MAVLink_param_value_message(b"WPNAV_SPEED", 150.0, d.MAV_PARAM_TYPE_REAL32, 900, 12)),
        ("tx", d.MAVLink_gimbal_manager_set_pitchyaw_message(1, 1, 0, 0, -0.3, math.nan, math.nan, math.nan)),
        ("rx", d.MAVLink_statustext_message(d.MAV_SEVERITY_CRITICAL, b"Failsafe: radio lost, RTL")),
        ("rx", d.MAVLink_global_position_int_message(1000, -353632610, 1491652300, 586000, 2000, 0, 0, 0, 9000)),
        ("rx", d.MAVLink_attitude_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
    ]


def test_recording_samples_the_telemetry_at_its_rate_and_the_mavlink_traffic(tmp_path):
    d = mav()
    path = tmp_path / "t.mcap"
    drone = FakeDrone()
    with FlightLog(path) as log:
        with log.recording(drone, hz=10) as rec:
            assert len(drone.listeners) == 1
            # the link's threads call the listener while the recorder writes: two at once
            threads = [threading.Thread(target=lambda: [drone.emit(*m) for m in _traffic(d)]) for _ in range(2)]
            for th in threads:
                th.start()
            time.sleep(0.4)
            drone.mode = "RTL"  # a failsafe takes over
            time.sleep(0.5)
            for th in threads:
                th.join(5)
        assert drone.listeners == [] and len(drone.removed) == 1
        assert not rec._thread.is_alive() and rec.errors == 0
    s = summarize(path)
    pose = s["topics"]["/vehicle/pose"]
    assert pose["schema"] == "foxglove.PoseInFrame" and pose["rate_hz"] >= 4.0, pose
    assert pose["messages"] == rec.samples >= 6
    assert s["topics"]["/vehicle/state"]["messages"] == rec.samples
    assert s["topics"]["/mavlink/tx"]["messages"] == 2 * 4 and s["topics"]["/mavlink/rx"]["messages"] == 2 * 3
    assert s["topics"]["/vehicle/fix"]["schema"] == "foxglove.LocationFix"

    msgs = read_all(path)
    poses = [(m, t) for topic, _, m, t in msgs if topic == "/vehicle/pose"]
    assert len({(m.pose.position.x, m.pose.position.y) for m, _ in poses}) == len(poses)  # it moved every sample
    assert all(m.frame_id == "world" and abs(m.pose.position.z - 2.0) < 1e-9 for m, _ in poses)
    tfs = [m for topic, _, m, _ in msgs if topic == "/tf"]
    assert {(m.parent_frame_id, m.child_frame_id) for m in tfs} == {("world", "base_link")}
    states = [m for topic, _, m, _ in msgs if topic == "/vehicle/state"]
    assert states[0]["mode"] == "GUIDED" and states[-1]["mode"] == "RTL" and states[0]["battery_remaining_pct"] is None
    assert states[-1]["vehicle_time_s"] > states[0]["vehicle_time_s"] + 0.5

    tx = [m for topic, _, m, _ in msgs if topic == "/mavlink/tx"]
    assert {m["type"] for m in tx} == {"SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "PARAM_SET",
                                       "GIMBAL_MANAGER_SET_PITCHYAW"}
    sp = next(m for m in tx if m["type"] == "SET_POSITION_TARGET_LOCAL_NED")
    assert (sp["fields"]["x"], sp["fields"]["type_mask"]) == (1.0, 0x09F8)
    assert next(m for m in tx if m["type"] == "COMMAND_LONG")["command"] == "MAV_CMD_SET_MESSAGE_INTERVAL"
    assert next(m for m in tx if m["type"] == "PARAM_SET")["fields"]["param_id"] == "WPNAV_SPEED"
    rx = [m for topic, _, m, _ in msgs if topic == "/mavlink/rx"]
    assert sorted(m["result"] or "" for m in rx if m["type"] == "COMMAND_ACK") == [
        "MAV_RESULT_ACCEPTED", "MAV_RESULT_ACCEPTED", "MAV_RESULT_DENIED", "MAV_RESULT_DENIED"]

    logs = [(m.level, m.name, m.message) for topic, _, m, _ in msgs if topic == "/log"]
    assert logs.count((4, "vehicle", "Failsafe: radio lost, RTL")) == 2  # CRITICAL -> ERROR
    assert (3, "vehicle", "MAV_CMD_COMPONENT_ARM_DISARM refused: MAV_RESULT_DENIED") in logs
    assert (3, "vehicle", "vehicle mode GUIDED -> RTL") in logs
    fix = next(m for topic, _, m, _ in msgs if topic == "/vehicle/fix")
    assert (fix.latitude, fix.longitude, fix.altitude) == pytest.approx((-35.363261, 149.16523, 586.0))
    assert check_json_messages(path) == rec.samples + 8 + 6  # states, /mavlink/tx, /mavlink/rx


def test_recording_never_raises_into_the_flight(tmp_path):
    path = tmp_path / "t.mcap"
    broken = AttachOnly()
    broken.fail = True
    quiet = TelemetryOnly()
    with FlightLog(path) as log:
        with log.recording(broken, hz=50, join_timeout_s=1.0) as rec_broken, log.recording(quiet, hz=20) as rec:
            broken.emit("rx", SimpleNamespace(get_type=lambda: "COMMAND_ACK", to_dict=lambda: 1 / 0))  # garbage
            time.sleep(0.3)
        assert rec_broken.errors >= 3 and rec_broken.samples == 0 and rec.samples >= 3
        assert len(broken.listeners) == 1  # attached, and left there: it cannot detach
        assert not rec_broken._thread.is_alive()
    assert "/mavlink/rx" not in summarize(path)["topics"]
    with pytest.raises(RuntimeError, match="inside"), FlightLog(tmp_path / "u.mcap") as log, log.recording(quiet):
        raise RuntimeError("inside the block")  # the flight's own errors pass through, and the file is closed
    assert (tmp_path / "u.mcap").exists()


# ---- the closed loop -----------------------------------------------------------------------------


def test_every_evaluated_frame_is_logged_with_its_look(tmp_path):
    from fake_drone import KinematicDrone

    from rephoto.rephotograph import RephotoConfig, TargetSpec, rephotograph
    from rephoto.stage1.calibration import calibrate_from_poses
    from rephoto.stage1.coarse import CoarseConfig
    from rephoto.stage2.interleaved import InterleavedConfig

    K = geometry.Intrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
    target_p, yaw = np.array([2.0, 1.0, -1.5]), 0.3
    target_pose = geometry.camera_pose_from_vehicle(target_p, yaw, -0.1)
    drone = KinematicDrone(target_p + np.array([0.35, -0.3, 0.15]), yaw + 0.05, gimbal=-0.05, lag_s=0.2)
    shots = [geometry.camera_pose_from_vehicle(drone.p + geometry.frd_to_ned(np.array(m, float), drone.yaw),
                                               drone.yaw, drone.gimbal)
             for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0])]
    rng = np.random.default_rng(0)
    X = target_pose.center + rng.uniform([-2, -1.5, 3], [2, 1.5, 7], (150, 3)) @ target_pose.R  # before the target
    calls = [0]

    class Localizer:
        def localize(self, rgb, K_):
            calls[0] += 1
            if calls[0] == 2:
                raise LocalizationFailed("only 4 inliers (fake)")
            pose = geometry.camera_pose_from_vehicle(drone.p + np.array([0.05, 0.12, 0.06]), drone.yaw, drone.gimbal)
            return SimpleNamespace(pose=pose, confidence=0.9, num_inliers=300)

    def aligner(target_rgb, current_rgb):  # key flow: the points projected into both cameras
        s = current_rgb.shape[1] / K.width
        uv_t, _ = geometry.project(X, target_pose, K)
        uv_c, _ = geometry.project(X, drone.camera_pose(), K)
        ok = np.all((uv_t >= 0) & (uv_t < (K.width, K.height)) & (uv_c >= 0) & (uv_c < (K.width, K.height)), axis=1)
        kf = (np.c_[uv_t[ok], uv_c[ok]] + 0.5) * s - 0.5
        return SimpleNamespace(keyflow=kf, e_kpa=float(np.linalg.norm(kf[:, 2:] - kf[:, :2], axis=1).mean()))

    def frame():
        return np.zeros((480, 640, 3), np.uint8)

    config = RephotoConfig(coarse=CoarseConfig(poll_wall_s=0.0, max_iterations=30),
                           interleaved=InterleavedConfig(theta_px=3.0), settle_s=0.3)
    target = TargetSpec("gauge_1", np.full((480, 640, 3), 7, np.uint8), target_pose)
    path = tmp_path / "t.mcap"
    with FlightLog(path) as log:
        res = rephotograph(drone, frame, Localizer(), calibrate_from_poses(*shots), target, K, config, log,
                           capture=frame, aligner=aligner)
    assert res.success, res.reason
    assert res.frames_evaluated > res.iterations  # capture on alignment watched frames too
    msgs = read_all(path)
    looks = [(m, t) for topic, _, m, t in msgs if topic == "/stage2/look"]
    assert len(looks) == res.frames_evaluated
    loop = [x for x, _ in looks if x["stage"] == "stage2"]
    assert [x["decision"] for x in loop] == res.decisions and [x["iteration"] for x in loop] == list(
        range(res.iterations))
    assert [x["e_kpa"] for x in loop] == pytest.approx(res.e_kpa_history)
    assert sorted(x["frame"] for x, _ in looks) == list(range(1, res.frames_evaluated + 1))
    assert {x["stage"] for x, _ in looks} >= {"stage2", "capture"} and all(x["key_flows"] > 0 for x, _ in looks)
    image_times = {t for topic, _, _, t in msgs if topic == "/camera/image"}
    assert len(image_times) == res.frames_evaluated and {t for _, t in looks} == image_times  # same timestamps
    locs = [m for topic, _, m, _ in msgs if topic == "/localization"]
    assert [x["success"] for x in locs[:2]] == [True, False] and locs[0]["inliers"] == 300
    assert "LocalizationFailed" in locs[1]["error"]
    assert sum(topic == "/localization/image" for topic, *_ in msgs) == len(locs) == calls[0]
    # Stage 1's, the rotate steps', and the look-alike check of the kept photo, last
    assert {x["stage"] for x in locs} == {"stage1", "lookalike"} | ({"stage2"} if "rotate" in res.decisions else set())
    assert locs[-1]["stage"] == "lookalike" and locs[-1]["success"]
    assert sum(topic == "/pose/estimated" for topic, *_ in msgs) == sum(x["success"] for x in locs)
    (outcome,) = [m for topic, _, m, _ in msgs if topic == "/rephoto/outcome"]
    assert (outcome["success"], outcome["iterations"], outcome["frames_evaluated"]) == (
        True, res.iterations, res.frames_evaluated)
    assert outcome["e_kpa_final"] == pytest.approx(res.e_kpa_final)
    check_json_messages(path)


# ---- summaries -----------------------------------------------------------------------------------


def test_summary_gives_rates_spans_and_the_flight_time(tmp_path):
    path = tmp_path / "t.mcap"
    t0 = 1_700_000_000 * 10**9
    with FlightLog(path) as log:
        for i in range(21):  # 20 intervals of 0.1 s: 10 Hz over 2 s
            log.e_kpa(1.0, i, "stage2", t_ns=t0 + i * 10**8)
        for i in range(3):  # 0.5 Hz over 4 s, starting 1 s in
            log.log(f"m{i}", t_ns=t0 + 10**9 + i * 2 * 10**9)
    s = summarize(path)
    assert s["topics"]["/e_kpa"]["rate_hz"] == pytest.approx(10.0)
    assert s["topics"]["/e_kpa"]["span_s"] == pytest.approx(2.0)
    assert s["topics"]["/log"]["rate_hz"] == pytest.approx(0.5)
    assert s["topics"]["/log"]["start_ns"] == t0 + 10**9
    assert s["duration_s"] == pytest.approx(5.0) and s["messages"] == 24
    assert (s["start_ns"], s["end_ns"]) == (t0, t0 + 5 * 10**9)
    assert s["start_utc"] == "2023-11-14T22:13:20.000+00:00"
    text = format_summary(s)
    assert "5.0 s, 24 messages" in text
    assert any("/e_kpa" in line and "10.00 Hz" in line and " 21 " in line for line in text.splitlines())


def test_summarize_rejects_a_file_that_is_not_mcap(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(InputFileError, match=r"bad\.mcap"):
        summarize(bad)


def test_summarize_reads_a_log_cut_short_by_a_crash(tmp_path):
    path = tmp_path / "t.mcap"
    rng = np.random.default_rng(1)
    with FlightLog(path, chunk_size=8 * 1024) as log:
        for i in range(20):
            log.image_rgb(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), t_ns=10**9 * (i + 1))
    data = path.read_bytes()
    cut = tmp_path / "t.mcap.part"
    cut.write_bytes(data[: len(data) * 2 // 3])
    s = summarize(cut)
    assert s["truncated"] is True
    n = s["topics"]["/camera/image"]["messages"]
    assert 0 < n < 20
    assert s["topics"]["/camera/image"]["rate_hz"] == pytest.approx(1.0) and s["duration_s"] == pytest.approx(n - 1)
    assert "cut short" in format_summary(s)
    assert summarize(path)["truncated"] is False


@pytest.mark.slow
def test_a_closed_loop_flight_in_the_simulator_is_logged_at_its_rates(tmp_path):
    """The real client, link and autopilot (the truth channel stands in for the camera and the map, as in
    test_rephotograph_sim_failures): poses at ≥ 4 Hz, every look, the setpoints and their ACKs."""
    from test_rephotograph_sim_failures import TARGET_P, TARGET_YAW, K, LastPose, TruthAligner, TruthLocalizer

    from rephoto.drone.client import Drone
    from rephoto.rephotograph import RephotoConfig, TargetSpec, rephotograph
    from rephoto.sim.serve import ServeConfig, vehicle_process
    from rephoto.sim.truth import TruthClient
    from rephoto.stage1.calibration import calibrate_from_poses
    from rephoto.stage1.coarse import CoarseConfig
    from rephoto.stage2.capture import CaptureConfig
    from rephoto.stage2.interleaved import InterleavedConfig

    def frame():
        return np.zeros((480, 640, 3), np.uint8)

    start = TARGET_P + np.array([-0.4, 0.2, 0.1])
    target_pose = geometry.camera_pose_from_vehicle(TARGET_P, TARGET_YAW, 0.0)
    calib = calibrate_from_poses(*[geometry.camera_pose_from_vehicle(
        start + geometry.frd_to_ned(np.array(m, float), TARGET_YAW), TARGET_YAW, 0.0)
        for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0])])
    config = RephotoConfig(coarse=CoarseConfig(max_iterations=6, budget_wall_s=20.0), controller="6dof",
                           interleaved=InterleavedConfig(theta_px=3.0), max_iterations=8, budget_wall_s=40.0,
                           settle_s=0.2, capture=CaptureConfig(enabled=False))
    serve = ServeConfig(site="yard", mavlink="udpin:127.0.0.1:0", camera=False, nav_drift_m=0.0, seed=3)
    path = tmp_path / "t.mcap"
    with vehicle_process(serve, timeout_s=120) as (_proc, info), Drone.connect(info.connect, timeout_s=30) as drone:
        truth = TruthClient(info.truth)
        with FlightLog(path) as log, log.recording(drone, hz=5) as rec:
            drone.set_mode("GUIDED")
            drone.arm()
            drone.takeoff(1.5, wait=True, timeout_s=60)
            truth.teleport(start, TARGET_YAW + math.radians(2.0), 0.0)
            drone.hover()
            pose = LastPose(truth)
            aligner = TruthAligner(pose, target_pose)
            res = rephotograph(drone, frame, TruthLocalizer(pose), calib, TargetSpec("t", frame(), target_pose), K,
                               config, log, capture=frame, aligner=aligner, map_points=aligner.X)
    s = summarize(path)
    print(format_summary(s))
    print(f"{res.reason}: {res.iterations} iterations, {res.frames_evaluated} frames")
    assert res.iterations >= 1 and rec.errors == 0
    assert s["topics"]["/vehicle/pose"]["rate_hz"] >= 4.0 and s["topics"]["/vehicle/pose"]["span_s"] > 3.0
    assert s["topics"]["/stage2/look"]["messages"] == res.frames_evaluated == s["topics"]["/camera/image"]["messages"]
    msgs = read_all(path)
    looks = [m for topic, _, m, _ in msgs if topic == "/stage2/look"]
    assert [x["decision"] for x in looks if x["stage"] == "stage2"] == res.decisions
    tx = {m["type"] for topic, _, m, _ in msgs if topic == "/mavlink/tx"}
    rx = [m for topic, _, m, _ in msgs if topic == "/mavlink/rx"]
    print(sorted(tx), sorted({(m["type"], m["command"]) for m in rx}))
    assert {"SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"} <= tx, tx
    assert any(m["type"] == "COMMAND_ACK" and m["command"] == "MAV_CMD_COMPONENT_ARM_DISARM" for m in rx)
    modes = [m["mode"] for topic, _, m, _ in msgs if topic == "/vehicle/state"]
    assert modes[-1] == "GUIDED" and any(m["armed"] for topic, _, m, _ in msgs if topic == "/vehicle/state")
    assert s["topics"]["/rephoto/outcome"]["messages"] == 1
    check_json_messages(path)


def test_a_full_disk_ends_the_log_not_the_flight(tmp_path):
    import errno

    from rephoto.flightlog import FlightLog

    log = FlightLog(tmp_path / "f.mcap", chunk_size=1024)
    log.log("before the disk filled")

    def full(_data):
        raise OSError(errno.ENOSPC, "No space left on device")

    log._file.write = full
    for i in range(200):  # fills chunks: the writer flushes them to the (full) file
        log.log(f"message {i} " + "x" * 64)
    log.close()  # no exception reaches the caller
    assert log._failed and not (tmp_path / "f.mcap").exists() and (tmp_path / "f.mcap.part").exists()
