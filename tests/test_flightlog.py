import json

import numpy as np
import pytest

from rephoto import geometry
from rephoto.errors import InputFileError
from rephoto.flightlog import FlightLog, summarize


def test_flight_log_round_trip_with_foxglove_schemas(tmp_path):
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from mcap.reader import make_reader

    path = tmp_path / "t.mcap"
    rng = np.random.default_rng(0)
    pose = geometry.camera_pose_from_vehicle(np.array([1.0, 2.0, -3.0]), 0.5)
    with FlightLog(path) as log:
        for i in range(3):
            t = 1_000_000_000 * (i + 1)
            log.image_rgb(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), t_ns=t)
            log.pose(pose, t_ns=t)
            log.pose(pose, truth=True, t_ns=t)
            log.e_kpa(30.0 / (i + 1), i, "stage2", t_ns=t)
            log.command("velocity_body", t_ns=t, vx=0.1, vy=0.0, vz=0.0, yaw_rate=0.0)
        log.log("done", t_ns=4_000_000_000)
    assert not (tmp_path / "t.mcap.part").exists()

    s = summarize(path)
    assert s["topics"]["/camera/image"] == {"schema": "foxglove.CompressedImage", "messages": 3}
    assert s["topics"]["/pose/true"]["schema"] == "foxglove.PoseInFrame"
    assert s["topics"]["/tf"]["schema"] == "foxglove.FrameTransform"
    assert s["topics"]["/log"]["messages"] == 1
    assert s["duration_s"] == pytest.approx(3.0)

    with open(path, "rb") as f:
        msgs = list(make_reader(f).iter_messages(topics=["/pose/estimated", "/e_kpa"]))
    poses = [PoseInFrame.FromString(m.data) for _, c, m in msgs if c.topic == "/pose/estimated"]
    pos = poses[0].pose.position
    assert (pos.x, pos.y, pos.z) == pytest.approx((2.0, 1.0, 3.0))  # NED (1, 2, -3) in ENU
    e = [json.loads(m.data) for _, c, m in msgs if c.topic == "/e_kpa"]
    assert [round(x["e_kpa"]) for x in e] == [30, 15, 10]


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
    assert 0 < s["topics"]["/camera/image"]["messages"] < 20
    assert summarize(path)["truncated"] is False
