"""Client frame sources: bounded failures against unreachable or misbehaving cameras."""

import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from rephoto.drone.camera import MjpegStream, fetch_camera_info, fetch_still
from rephoto.errors import CameraError


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Bad(BaseHTTPRequestHandler):
    """A camera that answers nonsense: text for images, broken JSON for /info, and stalls."""

    def log_message(self, *args):
        pass

    def do_GET(self):
        if self.path == "/slow.jpg":
            time.sleep(3.0)
        body = b'{"fx": 1' if self.path == "/info" else b"not a jpeg"
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture
def bad_server():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Bad)
    server.daemon_threads = True
    t = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        t.join(5)


def test_unreachable_stream_raises_within_timeout():
    url = f"http://127.0.0.1:{_free_port()}/stream.mjpg"
    cam = MjpegStream(url, timeout_s=1.0)
    t = time.monotonic()
    with pytest.raises(CameraError, match=url.replace(".", r"\.")):
        cam.start()
    assert time.monotonic() - t < 4.0


def test_read_before_start_is_an_error():
    with pytest.raises(CameraError, match="before start"):
        MjpegStream("http://127.0.0.1:1/stream.mjpg").read(timeout_s=0.1)


def test_unreachable_still_and_info_raise_naming_url():
    base = f"http://127.0.0.1:{_free_port()}"
    t = time.monotonic()
    with pytest.raises(CameraError, match=f"{base}/stills/0.jpg"):
        fetch_still(f"{base}/stills/0.jpg", timeout_s=1.0)
    with pytest.raises(CameraError, match=f"{base}/info"):
        fetch_camera_info(base, timeout_s=1.0)
    assert time.monotonic() - t < 3.0


def test_garbage_answers_are_camera_errors(bad_server):
    with pytest.raises(CameraError, match="not a decodable image"):
        fetch_still(bad_server + "/x.jpg", timeout_s=2.0)
    with pytest.raises(CameraError, match="malformed camera info"):
        fetch_camera_info(bad_server, timeout_s=2.0)
    t = time.monotonic()
    with pytest.raises(CameraError, match=r"slow\.jpg"):
        fetch_still(bad_server + "/slow.jpg", timeout_s=0.5)
    assert time.monotonic() - t < 2.5


def test_stream_reconnects_after_camera_restart():
    from rephoto.geometry import Pose
    from rephoto.sim.camera_service import CameraConfig, CameraService

    port = _free_port()
    cfg = CameraConfig(site="s", lighting="l", width=96, height=64, fps=20.0, port=port)
    img = np.full((64, 96, 3), 120, np.uint8)
    render = lambda pose, K, i: img  # noqa: E731

    first = CameraService(cfg, Pose.identity, render_fn=render)
    first.start()
    cam = MjpegStream(first.stream_url, timeout_s=2.0, reconnect_delay_s=0.1)
    try:
        cam.start()
        _, t0 = cam.read(timeout_s=2.0)
        first.stop()
        with pytest.raises(CameraError, match="no new frame"):
            cam.read(timeout_s=0.5, newer_than=time.monotonic())
        with CameraService(cfg, Pose.identity, render_fn=render):
            frame, t1 = cam.read(timeout_s=5.0, newer_than=time.monotonic())
        assert t1 > t0 and frame.shape == (64, 96, 3)
    finally:
        cam.close()
        first.stop()


def _jpeg(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


class _Parts(BaseHTTPRequestHandler):
    """A multipart MJPEG camera sending whatever parts the test queues (``server.parts``)."""

    def log_message(self, *args):
        pass

    def do_GET(self):
        self.send_response(200)
        self.send_header("Content-Type", 'multipart/x-mixed-replace; boundary="cam"')
        self.end_headers()
        while True:
            part = self.server.parts.get(timeout=10)
            if part is None:
                return
            self.wfile.write(part)
            self.wfile.flush()


def _part(body: bytes, headers: dict[str, str], length: bool = True) -> bytes:
    head = {"Content-Type": "image/jpeg", **({"Content-Length": str(len(body))} if length else {}), **headers}
    return b"--cam\r\n" + "".join(f"{k}: {v}\r\n" for k, v in head.items()).encode() + b"\r\n" + body + b"\r\n"


@pytest.fixture
def parts_server():
    import queue

    server = ThreadingHTTPServer(("127.0.0.1", 0), _Parts)
    server.daemon_threads = True
    server.parts = queue.Queue()
    t = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/stream.mjpg", server.parts
    finally:
        server.parts.put(None)
        server.shutdown()
        server.server_close()
        t.join(5)


def test_read_stamped_parses_headers_and_skips_corrupt_parts(parts_server):
    url, parts = parts_server
    red = np.zeros((24, 32, 3), np.uint8)
    red[..., 0] = 220
    blue = np.zeros((24, 32, 3), np.uint8)
    blue[..., 2] = 220
    parts.put(_part(_jpeg(red), {"X-Frame-Index": "7", "X-Capture-Time": "123.456789"}))
    with MjpegStream(url, timeout_s=3.0) as cam:
        first = cam.read_stamped(timeout_s=3.0)
        assert first.index == 7 and first.capture_time_s == pytest.approx(123.456789, abs=1e-9)
        assert first.rgb.shape == (24, 32, 3) and first.rgb[..., 0].mean() > 180  # RGB, not BGR
        rgb, received = cam.read(timeout_s=1.0)
        assert received == first.received_s and np.array_equal(rgb, first.rgb)
        parts.put(_part(b"\xff\xd8 not a jpeg at all", {"X-Frame-Index": "8"}))  # corrupt
        parts.put(_part(_jpeg(blue)[:-200], {"X-Frame-Index": "9"}))  # truncated
        parts.put(_part(b"\xff\xd8\xff\xe0 garbage \xff\xd9", {"X-Frame-Index": "9"}))  # framed, undecodable
        parts.put(_part(_jpeg(blue), {"X-Frame-Index": "10", "X-Capture-Time": "124.5"}))
        nxt = cam.read_stamped(timeout_s=3.0, newer_than=first.received_s)
        assert nxt.index == 10 and nxt.capture_time_s == 124.5 and nxt.rgb[..., 2].mean() > 180
        assert cam.frames_corrupt == 3 and cam.frames_received == 2
        # A part without Content-Length (delimited by the next boundary) and without capture time.
        parts.put(_part(_jpeg(red), {}, length=False))
        parts.put(b"--cam\r\n")  # the boundary that ends it
        last = cam.read_stamped(timeout_s=3.0, newer_than=nxt.received_s)
        assert np.isnan(last.capture_time_s) and last.index == -1 and last.rgb[..., 0].mean() > 180
        with pytest.raises(CameraError, match="no new frame"):
            cam.read_stamped(timeout_s=0.2, newer_than=time.monotonic())


def test_close_is_prompt_while_the_stream_is_silent(parts_server):
    url, parts = parts_server
    parts.put(_part(_jpeg(np.full((8, 8, 3), 90, np.uint8)), {}))
    cam = MjpegStream(url, timeout_s=5.0)
    cam.start()
    t = time.monotonic()
    cam.close()  # the reader is blocked on a silent socket with a 5 s timeout
    assert time.monotonic() - t < 1.0
