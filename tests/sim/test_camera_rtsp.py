"""The simulated camera's RTSP server read by ``rephoto.drone.rtsp`` (RTP/RTCP interleaved over TCP)."""

import socket
import time

import numpy as np
import pytest

from rephoto.drone.rtsp import RtspStream
from rephoto.drone.video import open_stream
from rephoto.errors import CameraError
from rephoto.sim.camera_service import CameraConfig, CameraService
from rephoto.sim.conditions import CameraEffects
from rephoto.sim.rtp_video import RtpConfig
from tests.sim.video_fixtures import FPS, H, TimeBar, VehicleClock, W, bar_centre


def _camera(latency_s: float = 0.0) -> tuple[CameraService, VehicleClock]:
    clock = VehicleClock()
    cfg = CameraConfig(site="s", lighting="l", width=W, height=H, fps=FPS, seed=6,
                       rtp=RtpConfig(destination="", rtsp=True, report_interval_s=0.25))
    effects = CameraEffects(latency_s=latency_s) if latency_s else None
    return CameraService(cfg, lambda: clock.pose, render_fn=TimeBar(clock), effects=effects,
                         motion_fn=clock.motion), clock  # fmt: skip


def _ask(url: str, request: str) -> str:
    host, port = url.split("//")[1].split("/")[0].split(":")
    with socket.create_connection((host, int(port)), timeout=3) as s:
        s.sendall(request.encode())
        s.settimeout(3)
        return s.recv(4096).decode("latin-1")


def test_rtsp_frames_and_capture_times_under_latency():
    cam, clock = _camera(latency_s=0.165)
    with cam:
        kind, url = cam.video_streams()[0]
        assert kind == "rtsp" and url.startswith("rtsp://127.0.0.1:") and url.endswith("/video")
        with open_stream(url, timeout_s=5.0, clock=clock) as stream:
            assert isinstance(stream, RtspStream)
            time.sleep(1.0)
            errors = []
            for _ in range(10):
                f = stream.read_stamped(timeout_s=2.0, newer_than=time.monotonic())
                truth = cam.truth_for_rtp(f.rtp_timestamp)
                errors.append(f.capture_time_s - truth)
                assert TimeBar.distance(bar_centre(f.rgb), TimeBar.column(truth)) <= 1.5
                assert clock() - f.capture_time_s >= 0.165 - 0.02, "the latency is seen"
            assert stream.stats()["garbage"] == 0
        time.sleep(0.3)
        assert not cam._rtsp.wants_video(), "TEARDOWN / close ends the session"
    assert np.all(np.abs(errors) < 0.02), f"capture-time errors {np.round(np.array(errors) * 1000, 1)} ms"


def test_rtsp_server_refuses_what_it_does_not_serve_and_a_stopped_camera_times_out():
    cam, _ = _camera()
    with cam:
        url = cam.rtsp_url
        other = url.rsplit("/", 1)[0] + "/other"
        assert "404" in _ask(url, f"DESCRIBE {other} RTSP/1.0\r\nCSeq: 1\r\n\r\n").split("\r\n")[0]
        udp = _ask(url, f"SETUP {url}/trackID=0 RTSP/1.0\r\nCSeq: 2\r\nTransport: RTP/AVP;unicast;client_port=5000-5001"
                        "\r\n\r\n")  # fmt: skip
        assert "461" in udp.split("\r\n")[0]
        assert "400" in _ask(url, "garbage\r\n\r\n").split("\r\n")[0]
        sdp = _ask(url, f"DESCRIBE {url} RTSP/1.0\r\nCSeq: 3\r\n\r\n")
        assert "a=rtpmap:96 H264/90000" in sdp and "packetization-mode=1" in sdp
        stream = RtspStream(url, timeout_s=1.0, reconnect_delay_s=0.2)
        stream.start()
        try:
            stream.read_stamped(timeout_s=2.0, newer_than=time.monotonic())
            cam.stop()
            t0 = time.monotonic()
            with pytest.raises(CameraError, match="no new frame"):
                stream.read_stamped(timeout_s=0.5, newer_than=time.monotonic())
            assert time.monotonic() - t0 < 1.5
        finally:
            stream.close()
    with pytest.raises(CameraError, match="cannot connect"):
        RtspStream(url, timeout_s=0.5).start()
