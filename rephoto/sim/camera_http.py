"""The camera service's HTTP endpoints (what an IP camera on a real drone offers; no pose, no depth).

- ``GET /stream.mjpg``: ``multipart/x-mixed-replace`` MJPEG at ``fps`` (``cv2.VideoCapture`` reads it);
  each part carries ``X-Frame-Index``, ``X-Timestamp`` (wall clock when sent) and, when the camera
  knows the vehicle clock, ``X-Capture-Time`` (vehicle seconds at mid-exposure)
- ``GET /snapshot.jpg``: the latest video frame (a fresh one when idle rendering is off)
- ``GET /stills/<i>.jpg``: still number ``i`` (full quality)
- ``GET /info``: JSON ``width, height, fx, fy, cx, cy, zoom``: datasheet and calibration values
"""

from __future__ import annotations

import json
import logging
import math
import re
from contextlib import AbstractContextManager
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler
from typing import Protocol

from rephoto.sim.camera_frames import VideoFrame
from rephoto.sim.http_server import SimHttpServer

logger = logging.getLogger(__name__)

BOUNDARY = "rephotoframe"
_STILL_RE = re.compile(r"^/stills/(\d{1,9})\.jpg$")  # bounded: int() of 5000 digits raises
_SNAPSHOT_WAIT_S = 10.0  # a snapshot may have to wait for a fresh render


class FrameServer(Protocol):
    """What the HTTP handlers read from the camera service."""

    @property
    def stopping(self) -> bool: ...

    def watching(self) -> AbstractContextManager[int]: ...

    def wait_frame(self, after_index: int, timeout_s: float) -> VideoFrame | None: ...

    def still_jpeg(self, index: int) -> bytes | None: ...

    def info(self) -> dict[str, float | int]: ...

    @property
    def capture_stamps(self) -> bool: ...


def capture_header(frame: VideoFrame, stamps: bool = True) -> dict[str, str]:
    """``X-Capture-Time`` (vehicle seconds, 6 decimals) when the frame has one and the camera sends them."""
    t = frame.capture_time_s
    return {"X-Capture-Time": f"{t:.6f}"} if stamps and math.isfinite(t) else {}


class CameraHttpServer(SimHttpServer):
    what = "camera service"


def make_handler(service: FrameServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "rephoto-simcam/1.0"
        timeout = 10.0  # socket timeout for reading the request and for each write
        # a request line without a version is answered as HTTP/1.0, with a status line: never a bare
        # HTTP/0.9 body (what http.server does by default)
        default_request_version = "HTTP/1.0"

        def log_message(self, format: str, *args: object) -> None:
            logger.debug("http %s: " + format, self.address_string(), *args)

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            try:
                if path == "/stream.mjpg":
                    self._stream()
                elif path == "/snapshot.jpg":
                    with service.watching() as after:
                        frame = service.wait_frame(after, _SNAPSHOT_WAIT_S)
                    if frame is None:
                        self._error(HTTPStatus.SERVICE_UNAVAILABLE, "no frame yet")
                    else:
                        self._send(
                            frame.jpeg, "image/jpeg",
                            {"X-Frame-Index": str(frame.index), **capture_header(frame, service.capture_stamps)}
                        )
                elif path == "/info":
                    self._send(json.dumps(service.info()).encode(), "application/json")
                elif (m := _STILL_RE.match(path)) is not None:
                    data = service.still_jpeg(int(m.group(1)))
                    if data is None:
                        self._error(HTTPStatus.NOT_FOUND, f"no still {m.group(1)}")
                    else:
                        self._send(data, "image/jpeg")
                else:
                    self._error(HTTPStatus.NOT_FOUND, f"unknown path {path}")
            except OSError:  # the client went away or stalled (broken pipe, reset, timeout)
                logger.debug("http client %s went away", self.address_string())
                self.close_connection = True

        def _send(self, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            for k, v in (extra or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def _error(self, status: HTTPStatus, message: str) -> None:
            self.send_response(status)
            body = (message + "\n").encode()
            self.send_header("Content-Type", "text/plain")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def _stream(self) -> None:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            with service.watching() as last:
                while not service.stopping:
                    frame = service.wait_frame(last, 1.0)
                    if frame is None:
                        continue
                    last, stamp, jpeg = frame.index, frame.stamp, frame.jpeg
                    extra = "".join(f"{k}: {v}\r\n" for k, v in capture_header(frame, service.capture_stamps).items())
                    head = (
                        f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n"
                        f"X-Frame-Index: {last}\r\nX-Timestamp: {stamp:.6f}\r\n{extra}\r\n"
                    )
                    self.wfile.write(head.encode() + jpeg + b"\r\n")
                    self.wfile.flush()
            self.close_connection = True

    return Handler
