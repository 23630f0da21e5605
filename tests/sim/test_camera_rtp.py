"""The simulated camera's H.264 over RTP/UDP, read by ``rephoto.drone.video``, on real loopback sockets.

Small frames (160×120), a synthetic render whose bright bar follows the vehicle clock, fixed seeds,
bounded waits. Frame capture times are checked against the camera's ground-truth channel
(``truth_for_rtp``), never against anything the stream carries.
"""

import contextlib
import math
import socket
import time

import numpy as np
import pytest

from rephoto.drone.video import RtpStream, stamped_stream
from rephoto.errors import CameraError
from rephoto.netem.udp_proxy import Impairment, UdpProxy
from rephoto.sim.camera_service import CameraConfig, CameraService
from rephoto.sim.conditions import CameraEffects
from rephoto.sim.rtp_video import RtpConfig
from tests.sim.video_fixtures import BAR_PX_PER_S, FPS, H, TimeBar, VehicleClock, W, bar_centre, port_pair


@contextlib.contextmanager
def camera(port: int, *, latency_s: float = 0.0, report_interval_s: float = 0.5, keyframe_s: float = 1.0,
           receiver_timeout_s: float = 3.0):
    clock = VehicleClock()
    rtp = RtpConfig(destination=f"udp://127.0.0.1:{port}", report_interval_s=report_interval_s,
                    keyframe_interval_s=keyframe_s, receiver_timeout_s=receiver_timeout_s)
    cfg = CameraConfig(site="s", lighting="l", width=W, height=H, fps=FPS, seed=5, rtp=rtp)
    effects = CameraEffects(latency_s=latency_s) if latency_s > 0 else None
    with CameraService(cfg, lambda: clock.pose, render_fn=TimeBar(clock), effects=effects,
                       motion_fn=clock.motion) as svc:  # fmt: skip
        yield svc, clock


@contextlib.contextmanager
def jittery(to_port: int, jitter_s: float, seed: int):
    """Two proxies (RTP, RTCP) on ports P, P + 1 that delay each camera packet by U(0, jitter_s)."""
    impair = Impairment(jitter_s=jitter_s, directions=("up",))
    for _ in range(50):
        front = UdpProxy(("127.0.0.1", to_port), impair, seed=seed)
        try:
            back = UdpProxy(("127.0.0.1", to_port + 1), impair, seed=seed + 1,
                            listen=("127.0.0.1", front.port + 1))  # fmt: skip
        except OSError:
            front.stop()
            continue
        with front, back:
            yield front.port
        return
    raise RuntimeError("no free proxy port pair")


def test_frames_decode_and_rtp_timestamps_are_monotonic_at_90khz():
    port = port_pair()
    with camera(port) as (svc, _clock), RtpStream(f"udp://127.0.0.1:{port}", timeout_s=5.0) as stream:
        assert svc.video_streams()[0] == ("rtpudp", f"udp://127.0.0.1:{port}")
        frames = []
        for _ in range(12):
            frames.append(stream.read_stamped(timeout_s=2.0, newer_than=time.monotonic()))
        stats = stream.stats()
    ts = np.array([f.rtp_timestamp for f in frames], dtype=np.int64)
    steps = (np.diff(ts) + 2**31) % 2**32 - 2**31  # wrapped differences
    assert np.all(steps > 0), f"RTP timestamps not increasing: {steps}"
    truths = [svc.truth_for_rtp(f.rtp_timestamp) for f in frames]
    assert np.allclose(steps / 90_000.0, np.diff(truths), atol=1.5 / 90_000), "90 kHz ticks of the capture time"
    assert np.median(steps) == pytest.approx(90_000 / FPS, rel=0.3)
    for f, t in zip(frames, truths, strict=True):
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        assert TimeBar.distance(bar_centre(f.rgb), TimeBar.column(t)) <= 1, "the decoded frame is the one captured then"
    assert stats["garbage"] == 0 and stats["decode_errors"] == 0


def test_capture_time_within_20ms_under_165ms_latency_and_network_jitter():
    """The paper preset's 165 ms camera latency, every packet (RTP and RTCP) delayed by U(0, 40 ms):
    frame times from RTP + RTCP with the min-delay offset stay within 20 ms of the truth, and so does
    the latency (clock at receipt − capture); taking receipt for capture would be ~185 ms off."""
    port = port_pair()
    with (jittery(port, 0.04, seed=11) as cam_port, camera(cam_port, latency_s=0.165, report_interval_s=0.2)
          as (svc, clock), RtpStream(f"udp://127.0.0.1:{port}", timeout_s=5.0, clock=clock) as stream):
        time.sleep(3.0)  # sender reports come every 0.2 s: ~15 before the measurement
        errors, latency_errors, latencies = [], [], []
        for _ in range(20):
            f = stream.read_stamped(timeout_s=2.0, newer_than=time.monotonic())
            now_true = clock()  # the test's clock is the vehicle's: true and estimated 'now' agree
            truth = svc.truth_for_rtp(f.rtp_timestamp)
            errors.append(f.capture_time_s - truth)
            latencies.append(now_true - truth)
            latency_errors.append((now_true - f.capture_time_s) - (now_true - truth))
        assert stream.sync.reports >= 10
    errors_ms = np.abs(errors) * 1000
    assert np.all(errors_ms < 20.0), f"capture-time errors {np.round(errors_ms, 1)} ms"
    assert np.all(np.abs(latency_errors) * 1000 < 20.0)
    assert 0.165 <= np.median(latencies) < 0.165 + 0.08, "the latency is there to be found"


def test_a_stream_that_stops_times_out_with_a_camera_error():
    port = port_pair()
    with camera(port) as (svc, _):
        stream = RtpStream(f"udp://127.0.0.1:{port}", timeout_s=5.0)
        stream.start()
        try:
            stream.read_stamped(timeout_s=2.0, newer_than=time.monotonic())
            svc.stop()
            time.sleep(0.2)
            t0 = time.monotonic()
            with pytest.raises(CameraError, match=r"no new frame within 0\.5 s"):
                stream.read_stamped(timeout_s=0.5, newer_than=time.monotonic())
            assert time.monotonic() - t0 < 1.5
        finally:
            stream.close()
    t0 = time.monotonic()
    with pytest.raises(CameraError, match=str(port)):  # nothing sends at all: start() gives up in time
        RtpStream(f"udp://127.0.0.1:{port}", timeout_s=0.5).start()
    assert time.monotonic() - t0 < 2.0


def test_garbage_packets_do_not_crash_the_reader():
    port = port_pair()
    rng = np.random.default_rng(3)
    with camera(port, keyframe_s=0.5) as (_svc, _), RtpStream(f"udp://127.0.0.1:{port}", timeout_s=5.0) as stream:
        first = stream.read_stamped(timeout_s=2.0, newer_than=time.monotonic())
        ssrc = None
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for k in range(200):
                kind = k % 5
                if kind == 0:
                    data = rng.bytes(int(rng.integers(0, 1500)))  # noise
                elif kind == 1:
                    data = b"\x80"  # too short
                elif kind == 2:  # RTP header of another source with a random payload
                    data = bytes([0x80, 0x60]) + rng.bytes(10) + rng.bytes(200)
                elif kind == 3:  # the stream's own SSRC (learned from the stream) with a broken payload
                    ssrc = ssrc or stream._ssrc
                    data = bytes([0x80, 0xE0]) + rng.bytes(6) + int(ssrc).to_bytes(4, "big") + rng.bytes(300)
                else:  # RTCP port: not RTCP, and an SR with a lying length
                    s.sendto(rng.bytes(40), ("127.0.0.1", port + 1))
                    data = bytes([0x80, 200, 0xFF, 0xFF]) + rng.bytes(24)
                    s.sendto(data, ("127.0.0.1", port + 1))
                    continue
                s.sendto(data, ("127.0.0.1", port))
        t0 = time.monotonic()
        later = stream.read_stamped(timeout_s=3.0, newer_than=time.monotonic())  # still decoding after an IDR
        assert time.monotonic() - t0 < 3.0
        assert later.index > first.index and later.rgb.shape == (H, W, 3)
        assert stream.packets_dropped >= 80
        assert TimeBar.distance(bar_centre(later.rgb), TimeBar.column(_svc.truth_for_rtp(later.rtp_timestamp))) <= 1


def test_an_on_demand_camera_renders_only_while_a_receiver_reports():
    port = port_pair()
    with camera(port, receiver_timeout_s=1.0) as (svc, _):
        time.sleep(0.5)
        idle = svc.stats()["frames"]
        assert idle <= 2, "nobody listens: no rendering"
        with stamped_stream(f"udp://127.0.0.1:{port}", timeout_s=5.0) as read:
            rgb, t = read()
            assert rgb.shape == (H, W, 3) and math.isfinite(t)
        watched = svc.stats()["frames"]
        assert watched > idle
        time.sleep(1.6)  # the receiver timeout (1 s) after the last receiver report
        stopped = svc.stats()["frames"]
        time.sleep(0.5)
        assert svc.stats()["frames"] == stopped


def test_rtp_frames_keep_the_mjpeg_path_working():
    """RTP on does not change the MJPEG stream; both give capture times on the vehicle clock."""
    from rephoto.drone.camera import MjpegStream

    port = port_pair()
    with camera(port) as (svc, clock):
        with MjpegStream(svc.stream_url, timeout_s=5.0) as mj, RtpStream(f"udp://127.0.0.1:{port}", timeout_s=5.0,
                                                                          clock=clock) as rtp:  # fmt: skip
            f = mj.read_stamped(timeout_s=2.0, newer_than=time.monotonic())
            g = rtp.read_stamped(timeout_s=2.0, newer_than=time.monotonic())
        assert f.rgb.shape == g.rgb.shape == (H, W, 3)
        assert abs(f.capture_time_s - g.capture_time_s) < 0.5
        assert abs(g.capture_time_s - svc.truth_for_rtp(g.rtp_timestamp)) < 0.02


def _shown_time(rgb: np.ndarray, near_s: float) -> float:
    """The vehicle time the bar in ``rgb`` was drawn at, the one nearest ``near_s`` (the bar wraps)."""
    period_px = W - 16
    d = (bar_centre(rgb) - TimeBar.column(near_s) + period_px / 2) % period_px - period_px / 2
    return near_s + d / BAR_PX_PER_S


def test_the_patrol_reads_the_announced_rtp_stream_on_the_vehicle_clock():
    """End to end as a patrol flies: the camera component announces the RTP stream (RTPUDP, H.264) in
    VIDEO_STREAM_INFORMATION, ``patrol.vehicle._live_stream`` opens it by its scheme, and each frame's time on
    the vehicle clock (known from telemetry only) is within 20 ms of the time its pixels show, as is
    the latency, under the paper preset's 165 ms."""
    from dataclasses import replace

    from rephoto.drone import link
    from rephoto.drone.client import Drone
    from rephoto.drone.video import vehicle_clock
    from rephoto.patrol import PatrolConfig
    from rephoto.patrol.vehicle import _live_stream
    from rephoto.rephotograph import RephotoConfig
    from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
    from rephoto.sim.camera_effects import camera_motion
    from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

    port = port_pair()
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    vehicle = Vehicle(VehicleConfig(), fence=Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0)), seed=1,
                      start_ned=(0.0, 0.0, 0.0))  # fmt: skip
    ap = Autopilot(vehicle, server, SimClock(1.0, False), None, AutopilotConfig())

    def true_time() -> float:
        return ap.snapshot().time_s

    cfg = CameraConfig(site="s", lighting="l", width=W, height=H, fps=FPS, seed=5,
                       rtp=RtpConfig(destination=f"udp://127.0.0.1:{port}", report_interval_s=0.25))
    cam = CameraService(cfg, lambda: ap.snapshot().camera_pose(), render_fn=TimeBar(true_time),
                        effects=CameraEffects(latency_s=0.165), motion_fn=lambda: camera_motion(ap.snapshot()))
    errors, latency_errors, latencies = [], [], []
    with cam, running(ap):
        ap.camera = cam
        with Drone.connect(link.peer_url(server.url), timeout_s=5) as drone:
            info = drone.request_message("VIDEO_STREAM_INFORMATION", 3.0, 100)
            assert link.text_field(info.uri) == f"udp://127.0.0.1:{port}" == drone.video_stream_uri()
            assert info.type == drone._d.VIDEO_STREAM_TYPE_RTPUDP and info.count == 2
            assert info.encoding == drone._d.VIDEO_STREAM_ENCODING_H264
            live = _live_stream(drone, replace(PatrolConfig(), camera_timeout_s=5.0, rephoto=RephotoConfig()))
            assert live is not None
            clock = vehicle_clock(drone)
            with live() as read:
                time.sleep(1.5)
                for _ in range(15):
                    rgb, t_cap = read()
                    now_est, now_true = clock(), true_time()
                    shown = _shown_time(rgb, t_cap)
                    errors.append(t_cap - shown)
                    latencies.append(now_true - shown)
                    latency_errors.append((now_est - t_cap) - (now_true - shown))
    errors_ms, latency_errors_ms = np.abs(errors) * 1000, np.abs(latency_errors) * 1000
    assert np.all(errors_ms < 20.0), f"capture-time errors {np.round(errors_ms, 1)} ms"
    assert np.all(latency_errors_ms < 20.0), f"latency errors {np.round(latency_errors_ms, 1)} ms"
    assert 0.165 <= np.median(latencies) < 0.165 + 0.08
