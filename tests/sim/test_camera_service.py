"""The camera service over real loopback HTTP, with a synthetic pose-dependent render_fn."""

import json
import socket
import threading
import time
import urllib.request
from dataclasses import replace

import cv2
import numpy as np
import pytest

from rephoto.drone.camera import MjpegStream, fetch_camera_info, fetch_still
from rephoto.errors import CameraError, RenderError
from rephoto.geometry import Intrinsics, Pose, camera_pose_from_vehicle
from rephoto.sim.camera_effects import CameraMotion
from rephoto.sim.camera_service import CameraConfig, CameraService
from rephoto.sim.conditions import CameraEffects

W, H = 160, 120


class PoseBox:
    """What the vehicle process would hand the camera: the true pose, thread-safe."""

    def __init__(self, east: float = 0.0) -> None:
        self._lock = threading.Lock()
        self.set(east)

    def set(self, east: float) -> None:
        with self._lock:
            self._pose = camera_pose_from_vehicle(np.array([0.0, east, -10.0]), yaw=0.0)

    def __call__(self) -> Pose:
        with self._lock:
            return self._pose


class BarRenderer:
    """A grey textured image with a white bar whose column follows the camera's east position."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.base = rng.integers(60, 110, size=(H, W, 3)).astype(np.uint8)
        self.calls: list[tuple[int, Intrinsics]] = []
        self.thread_ids: set[int] = set()

    def __call__(self, pose: Pose, K: Intrinsics, frame_index: int) -> np.ndarray:
        self.calls.append((frame_index, K))
        self.thread_ids.add(threading.get_ident())
        img = self.base.copy()
        x = round(W / 2 + 10.0 * pose.center[1])
        img[:, max(0, x - 4) : x + 4] = 250
        return img


def bar_column(rgb: np.ndarray) -> int:
    return int(np.argmax(rgb.astype(float).mean(axis=(0, 2))))


@pytest.fixture
def service():
    pose = PoseBox(0.0)
    render = BarRenderer()
    cfg = CameraConfig(site="synthetic", lighting="none", width=W, height=H, fps=20.0, seed=1)
    svc = CameraService(cfg, pose, render_fn=render)
    svc.start()
    try:
        yield svc, pose, render
    finally:
        svc.stop()


def test_opencv_reads_stream_and_frames_follow_pose(service):
    svc, pose, _ = service
    assert svc.stream_url == svc.url + "/stream.mjpg"
    cap = cv2.VideoCapture(
        svc.stream_url, cv2.CAP_FFMPEG, [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 5000, cv2.CAP_PROP_READ_TIMEOUT_MSEC, 5000]
    )
    try:
        assert cap.isOpened()
        ok, frame = cap.read()
        assert ok and frame.shape == (H, W, 3)
        assert abs(bar_column(frame) - W // 2) <= 4
        pose.set(4.0)  # 4 m east -> bar moves 40 px right
        deadline = time.monotonic() + 5.0
        col = bar_column(frame)
        while time.monotonic() < deadline and abs(col - (W // 2 + 40)) > 4:
            ok, frame = cap.read()
            assert ok
            col = bar_column(frame)
        assert abs(col - (W // 2 + 40)) <= 4
    finally:
        cap.release()


def test_mjpeg_stream_client_and_newer_than(service):
    svc, pose, render = service
    with MjpegStream(svc.stream_url, timeout_s=5.0) as cam:
        frame, t0 = cam.read(timeout_s=5.0)
        assert frame.shape == (H, W, 3) and frame.dtype == np.uint8
        pose.set(-3.0)
        # The frame after the pose change is rendered at the new pose within a couple of frames.
        deadline = time.monotonic() + 5.0
        t = t0
        while time.monotonic() < deadline:
            frame, t = cam.read(timeout_s=2.0, newer_than=t)
            if abs(bar_column(frame) - (W // 2 - 30)) <= 4:
                break
        assert abs(bar_column(frame) - (W // 2 - 30)) <= 4
        assert t > t0
        assert cam.frames_received >= 2
    # One render thread does all rendering (EGL contexts are thread-bound).
    assert len(render.thread_ids) == 1


def test_snapshot_and_info_and_zoom(service):
    svc, _, render = service
    with urllib.request.urlopen(svc.url + "/snapshot.jpg", timeout=5) as r:
        assert r.headers["Content-Type"] == "image/jpeg"
        assert cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR).shape == (H, W, 3)
    K = fetch_camera_info(svc.url, timeout_s=5.0)
    assert svc.intrinsics == K
    assert K.hfov == pytest.approx(np.deg2rad(70.0))
    with urllib.request.urlopen(svc.url + "/info", timeout=5) as r:
        info = json.loads(r.read())
    assert info["zoom"] == 1.0 and "pose" not in info and "R" not in info
    svc.set_zoom(2.5)
    K2 = fetch_camera_info(svc.url, timeout_s=5.0)
    assert K2.fx == pytest.approx(2.5 * K.fx) and K2.cx == K.cx
    n = len(render.calls)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and not any(k.fx == K2.fx for _, k in render.calls[n:]):
        time.sleep(0.05)
    assert any(k.fx == pytest.approx(K2.fx) for _, k in render.calls[n:])  # rendered with the zoom
    svc.set_zoom(10.0)
    assert svc.zoom == 4.0
    svc.set_zoom(0.1)
    assert svc.zoom == 1.0


def test_capture_still_and_fetch(service):
    svc, pose, _ = service
    pose.set(2.0)
    index, url = svc.capture_still()
    assert url == f"{svc.url}/stills/{index}.jpg"
    img = fetch_still(url, timeout_s=5.0)
    assert img.shape == (H, W, 3)
    assert abs(bar_column(img) - (W // 2 + 20)) <= 4
    truth = svc.truth_for_still(index)
    assert np.allclose(truth.pose.center, [0.0, 2.0, -10.0])
    index2, _ = svc.capture_still()
    assert index2 == index + 1
    with pytest.raises(CameraError, match="404"):
        fetch_still(f"{svc.url}/stills/9999.jpg", timeout_s=5.0)


def test_stop_frees_port_and_joins_threads():
    cfg = CameraConfig(site="s", lighting="l", width=W, height=H, fps=30.0)
    svc = CameraService(cfg, PoseBox(), render_fn=BarRenderer())
    svc.start()
    port = int(svc.url.rsplit(":", 1)[1])
    with MjpegStream(svc.stream_url, timeout_s=5.0) as cam:
        cam.read(timeout_s=5.0)
        t = time.monotonic()
        svc.stop()
        assert time.monotonic() - t < 3.0
    assert not any(th.name.startswith("camera-") for th in threading.enumerate())
    with socket.socket() as s:  # free again (connections may linger in TIME_WAIT, as on any server)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()
    again = CameraService(replace(cfg, port=port), PoseBox(), render_fn=BarRenderer())
    with again:
        assert again.url.endswith(f":{port}")
    with pytest.raises(CameraError):
        svc.capture_still()


def test_renderer_failure_at_start_is_a_render_error():
    def broken(pose, K, i):
        raise RuntimeError("no GL")

    cfg = CameraConfig(site="s", lighting="l", width=W, height=H)
    with pytest.raises(RenderError, match="no GL"):
        CameraService(cfg, PoseBox(), render_fn=broken).start()


def test_wrong_render_output_is_reported():
    cfg = CameraConfig(site="s", lighting="l", width=W, height=H)
    svc = CameraService(cfg, PoseBox(), render_fn=lambda p, K, i: np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(RenderError, match="expected uint8"):
        svc.start()


# ---- with the real renderer (a tiny site, so it stays fast) ---------------------------------


def _tiny_site():
    from rephoto.sim.scene import Material, Site, Viewpoint, box, quad

    wall = box("wall", (6.0, 0.0, -1.5), (0.5, 6.0, 3.0), Material("brick", tile_m=1.0))
    ground = quad(
        "ground",
        np.array([[-5.0, -8.0, 0.0], [-5.0, 8.0, 0.0], [12.0, 8.0, 0.0], [12.0, -8.0, 0.0]]),
        Material("brick", tile_m=2.0),
    )
    vp = Viewpoint("wall", "the wall", (0.0, 0.0, -1.5), 0.0, 0.0)
    return Site("tiny", "a wall on a floor", (wall, ground), {"wall": vp}, {}, (), (-5, -8, -5), (12, 8, 0), False)


def test_real_renderer_night_is_brightened_and_still_has_depth(monkeypatch):
    pytest.importorskip("moderngl")
    import rephoto.sim.sites as sites

    site = _tiny_site()
    monkeypatch.setattr(sites, "get_site", lambda name: site)
    pose = site.viewpoints["wall"].camera_pose()
    cfg = CameraConfig(site="tiny", lighting="night", width=W, height=H, fps=5.0)
    try:
        svc = CameraService(cfg, lambda: pose)
        svc.start()
    except RenderError as e:
        if "EGL" not in str(e):
            raise
        pytest.skip(f"no headless GL on this machine: {e}")
    try:
        index, url = svc.capture_still()
        img = fetch_still(url, timeout_s=10.0)
        truth = svc.truth_for_still(index)
        with MjpegStream(svc.stream_url, timeout_s=10.0) as cam:
            frame, _ = cam.read(timeout_s=10.0)
    finally:
        svc.stop()
    luma = float((img.astype(float) @ [0.299, 0.587, 0.114]).mean() / 255.0)
    # The moonlit render is about 0.08 mean luma at base exposure; auto-exposure raises the gain until
    # the still reaches the target brightness or the gain hits its limit.
    assert truth.gain > 4.0
    assert luma > 0.2
    if truth.gain < cfg.model.gain_max:
        assert abs(luma - cfg.model.target_mean) < 0.05
    assert frame.shape == (H, W, 3)
    assert truth.depth is not None and truth.depth.shape == (H, W)
    centre_depth = float(truth.depth[H // 2, W // 2])
    assert centre_depth == pytest.approx(5.75, abs=0.05)  # wall face at 6 - 0.25 m


def test_unknown_site_is_a_config_error():
    from rephoto.errors import ConfigError

    cfg = CameraConfig(site="no_such_site", lighting="noon", width=W, height=H)
    with pytest.raises(ConfigError, match="no_such_site"):
        CameraService(cfg, Pose.identity).start()


def test_port_in_use_is_a_camera_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        cfg = CameraConfig(site="s", lighting="l", width=W, height=H, port=port)
        svc = CameraService(cfg, PoseBox(), render_fn=BarRenderer())
        with pytest.raises(CameraError, match=str(port)):
            svc.start()
        assert not any(th.name == "camera-render" for th in threading.enumerate())


def test_renders_only_when_watched_unless_render_idle():
    pose, render = PoseBox(0.0), BarRenderer()
    cfg = CameraConfig(site="s", lighting="l", width=W, height=H, fps=20.0)
    with CameraService(cfg, pose, render_fn=render) as svc:
        n0 = len(render.calls)
        time.sleep(0.4)
        assert len(render.calls) == n0  # nobody watches: no video frames
        pose.set(3.0)
        with urllib.request.urlopen(svc.url + "/snapshot.jpg", timeout=5) as r:
            snap = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
        assert abs(bar_column(snap) - (W // 2 + 30)) <= 4  # fresh, not the stale start-up frame
        with MjpegStream(svc.stream_url, timeout_s=5.0) as cam:
            _, t = cam.read(timeout_s=5.0)
            cam.read(timeout_s=5.0, newer_than=t)
            cam.read(timeout_s=5.0, newer_than=time.monotonic())
        assert len(render.calls) >= n0 + 3
    idle = CameraService(replace(cfg, render_idle=True), pose, render_fn=BarRenderer())
    with idle:
        time.sleep(0.4)
        assert idle.stats()["frames"] >= 4  # a real camera keeps streaming


# ---- camera effects: latency, capture times, motion blur, exposure lag ---------------------


class MotionBox:
    """A fake ``motion_fn``: the camera's motion at a vehicle clock the test sets, thread-safe."""

    def __init__(self, time_s: float, east: float = 0.0, v_cam=(0.0, 0.0, 0.0)) -> None:
        self._lock = threading.Lock()
        self.time_s = time_s
        self.pose = camera_pose_from_vehicle(np.array([0.0, east, -10.0]), yaw=0.0)
        self.v_cam = np.asarray(v_cam, float)

    def set_time(self, time_s: float) -> None:
        with self._lock:
            self.time_s = time_s

    def __call__(self) -> CameraMotion:
        with self._lock:
            return CameraMotion(self.time_s, self.pose, self.v_cam, np.zeros(3))


def _cfg(**kw) -> CameraConfig:
    return CameraConfig(site="s", lighting="l", width=W, height=H, fps=20.0, seed=3, **kw)


def _wait_for(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_ideal_effects_give_identical_bytes():
    """No effects, ideal effects with a motion_fn: the same frame and still bytes (seeded noise)."""
    outputs = []
    for kw in ({}, {"effects": CameraEffects()}, {"effects": CameraEffects(), "motion_fn": MotionBox(7.0, 2.0)}):
        with CameraService(_cfg(), PoseBox(2.0), render_fn=BarRenderer(), **kw) as svc:
            frame = svc.latest_frame()
            index, url = svc.capture_still()
            outputs.append((frame.jpeg, fetch_still(url, timeout_s=5.0).tobytes(), svc.truth_for_still(index)))
    assert outputs[0][0] == outputs[1][0] == outputs[2][0]
    assert outputs[0][1] == outputs[1][1] == outputs[2][1]
    assert np.isnan(outputs[0][2].capture_time_s) and outputs[2][2].capture_time_s == 7.0
    assert outputs[0][2].gain == outputs[2][2].gain


def test_frame_not_published_before_capture_plus_latency():
    clock = MotionBox(10.0)
    effects = CameraEffects(latency_s=0.5)
    with CameraService(_cfg(render_idle=True), PoseBox(), render_fn=BarRenderer(), effects=effects,
                       motion_fn=clock) as svc:  # fmt: skip
        time.sleep(0.3)
        assert svc.latest_frame() is None  # frames captured at 10.0 wait for the clock to reach 10.5
        clock.set_time(10.49)
        time.sleep(0.1)
        assert svc.latest_frame() is None
        clock.set_time(10.5)
        assert _wait_for(lambda: svc.latest_frame() is not None, 0.5)
        assert svc.latest_frame().capture_time_s == 10.0
        t = 10.5
        for _ in range(30):  # vehicle time at 2x wall time: every visible frame is latency old
            t += 0.02
            clock.set_time(t)
            time.sleep(0.01)
            frame = svc.latest_frame()
            assert frame.capture_time_s + 0.5 <= t + 1e-9
        assert frame.capture_time_s > 10.0  # and frames keep coming
        stats = svc.stats()
    assert stats["frames"] >= 5 and "effects_ms" in stats


def test_stream_parts_carry_capture_time(service):
    plain, _, _ = service
    effects = CameraEffects(exposure_s=0.001)  # not ideal, but nothing moves
    with CameraService(_cfg(), PoseBox(), render_fn=BarRenderer(), effects=effects,
                       motion_fn=MotionBox(12.345678)) as svc:  # fmt: skip
        with urllib.request.urlopen(svc.stream_url, timeout=5) as r:
            assert r.readline().strip() == b"--rephotoframe"
            headers = {}
            while (line := r.readline().strip()) != b"":
                k, v = line.decode().split(":", 1)
                headers[k] = v.strip()
        assert headers["X-Capture-Time"] == "12.345678"
        assert int(headers["X-Frame-Index"]) >= 0 and float(headers["X-Timestamp"]) > 0
        with MjpegStream(svc.stream_url, timeout_s=5.0) as cam:
            frame = cam.read_stamped(timeout_s=5.0)
        assert frame.capture_time_s == pytest.approx(12.345678, abs=1e-9) and frame.index >= 0
        with urllib.request.urlopen(svc.url + "/snapshot.jpg", timeout=5) as r:
            assert r.headers["X-Capture-Time"] == "12.345678"
    with MjpegStream(plain.stream_url, timeout_s=5.0) as cam:  # no motion_fn: no capture time
        frame = cam.read_stamped(timeout_s=5.0)
    assert np.isnan(frame.capture_time_s) and frame.index >= 0 and frame.rgb.shape == (H, W, 3)
    # a camera that does not stamp its frames (most MJPEG servers): none, though it knows the clock
    with CameraService(_cfg(capture_stamps=False), PoseBox(), render_fn=BarRenderer(), effects=effects,
                       motion_fn=MotionBox(12.345678)) as svc:  # fmt: skip
        with MjpegStream(svc.stream_url, timeout_s=5.0) as cam:
            frame = cam.read_stamped(timeout_s=5.0)
        assert np.isnan(frame.capture_time_s) and frame.index >= 0
        with urllib.request.urlopen(svc.url + "/snapshot.jpg", timeout=5) as r:
            assert "X-Capture-Time" not in r.headers


def test_still_waits_for_its_latency():
    clock = MotionBox(5.0, east=1.5)
    effects = CameraEffects(latency_s=0.3)
    with CameraService(_cfg(), PoseBox(), render_fn=BarRenderer(), effects=effects, motion_fn=clock) as svc:
        result: list = []
        t0 = time.monotonic()
        worker = threading.Thread(target=lambda: result.append(svc.capture_still(timeout_s=5.0)))
        worker.start()
        time.sleep(0.25)
        assert not result  # rendered, but the vehicle clock has not passed 5.3
        clock.set_time(5.31)
        worker.join(1.0)
        assert result and time.monotonic() - t0 < 1.0
        truth = svc.truth_for_still(result[0][0])
        assert truth.capture_time_s == 5.0
        assert np.allclose(truth.pose.center, [0.0, 1.5, -10.0])  # rendered at the motion's pose
        # A stopped clock holds a still no longer than latency + 2 s of wall time.
        t0 = time.monotonic()
        svc.capture_still(timeout_s=5.0)
        assert 0.3 <= time.monotonic() - t0 < 2.3 + 1.0


def test_a_still_arrives_after_its_download_while_the_video_goes_on():
    """A still completes at capture + latency + its JPEG's bytes over the still link; the video is not held."""
    clock = MotionBox(5.0)
    effects = CameraEffects(latency_s=0.1, still_link_mbps=0.01)  # 10 kbit/s: a few kB take seconds
    with CameraService(_cfg(render_idle=True), PoseBox(), render_fn=BarRenderer(), effects=effects,
                       motion_fn=clock) as svc:  # fmt: skip
        result: list = []
        worker = threading.Thread(target=lambda: result.append(svc.capture_still(timeout_s=10.0)))
        worker.start()
        assert _wait_for(lambda: svc.still_jpeg(0) is not None, 5.0)
        download = effects.still_download_s(len(svc.still_jpeg(0)))
        assert download > 1.0
        clock.set_time(5.0 + 0.1 + 0.5 * download)
        time.sleep(0.3)
        assert not result  # exposed and past its latency, still downloading
        before = svc.stats()["frames"]
        assert _wait_for(lambda: svc.stats()["frames"] > before + 2, 3.0)  # the video is not held
        clock.set_time(5.0 + 0.1 + download + 0.01)
        worker.join(2.0)
        assert result and result[0][0] == 0


def _bar_width(rgb: np.ndarray) -> float:
    """Width of the bright bar in px: its area over its peak, above the textured background."""
    prof = rgb.astype(float).mean(axis=(0, 2))
    prof -= np.median(prof)
    return float(prof.sum() / prof.max())


def test_motion_blur_reaches_stills_with_nominal_depth():
    """10 m/s right at a nominal 5 m for 50 ms: an 8 px bar smears to v T f / Z ≈ 11.4 px."""
    widths = {}
    for name, effects in (("sharp", None), ("blurred", CameraEffects(exposure_s=0.05))):
        motion = MotionBox(1.0, v_cam=(10.0, 0.0, 0.0))
        with CameraService(_cfg(), PoseBox(), render_fn=BarRenderer(), effects=effects, motion_fn=motion) as svc:
            _, url = svc.capture_still()
            widths[name] = _bar_width(fetch_still(url, timeout_s=5.0))
            fx = svc.intrinsics.fx
    assert widths["sharp"] == pytest.approx(8.0, abs=1.0)
    assert widths["blurred"] == pytest.approx(10.0 * 0.05 * fx / 5.0, rel=0.15)


class DimmingRenderer(BarRenderer):
    """The BarRenderer's scene, dark until ``bright`` is set (the lights come on)."""

    bright = False

    def __call__(self, pose, K, frame_index):
        img = super().__call__(pose, K, frame_index)
        return img if self.bright else (img // 6).astype(np.uint8)


def test_still_exposure_lags_a_lighting_change():
    gains = {}
    for rounds in (0, 1):
        render = DimmingRenderer()
        effects = CameraEffects(still_exposure_rounds=rounds) if rounds else None
        with CameraService(_cfg(), PoseBox(), render_fn=render, effects=effects) as svc:
            dark_gain = svc.capture_still()[0]
            render.bright = True
            index, _ = svc.capture_still()
            gains[rounds] = (svc.truth_for_still(dark_gain).gain, svc.truth_for_still(index).gain)
    # Converged on its own image, the still after the change drops its gain a lot; one metering
    # round from the (dark-adapted) running exposure moves at most max_step_stops (0.5 stops).
    assert gains[0][1] < gains[0][0] / 3.0
    assert gains[1][1] < gains[1][0] * 1.0001
    assert gains[1][1] == pytest.approx(gains[0][0] * 2.0**-0.5, rel=0.02)
