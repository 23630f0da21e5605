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
from rephoto.sim.camera_service import CameraConfig, CameraService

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
