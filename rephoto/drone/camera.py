"""Camera frame sources for the pipeline: an IP camera's MJPEG stream, its stills and its calibration.

These talk to the drone's camera over the network exactly as to a real IP camera; the simulator's
camera service speaks the same protocol. Nothing here reads simulator state.

- ``MjpegStream(url)``: ``cv2.VideoCapture`` on a background thread keeping only the latest frame,
  reconnecting if the stream drops.
- ``fetch_still(url)``: download one JPEG.
- ``fetch_camera_info(base_url)``: the camera's intrinsics at its current zoom from ``/info``.

Receive times are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import urllib.error
import urllib.request
from typing import Any

import cv2
import numpy as np

from rephoto.errors import CameraError
from rephoto.geometry import Intrinsics

logger = logging.getLogger(__name__)

_CHUNK = 1 << 16


class MjpegStream:
    """An IP camera reader that always hands out the newest frame.

    ``start()`` connects and waits (up to ``timeout_s``) for the first frame; ``read()`` returns the
    latest RGB frame and its receive time. If the stream drops, the reader reconnects in the
    background until ``close()``; ``read`` meanwhile times out with a ``CameraError``.
    """

    def __init__(self, url: str, *, timeout_s: float = 10.0, reconnect_delay_s: float = 0.5) -> None:
        self.url = url
        self.timeout_s = float(timeout_s)
        self.reconnect_delay_s = float(reconnect_delay_s)
        self._cond = threading.Condition()
        self._frame: np.ndarray | None = None
        self._stamp = -np.inf
        self._count = 0
        self._last_error = "no frame received yet"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def frames_received(self) -> int:
        with self._cond:
            return self._count

    def start(self) -> None:
        """Connect and wait for the first frame. CameraError naming the URL if none comes in time."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"mjpeg-{self.url}", daemon=True)
        self._thread.start()
        try:
            self.read(timeout_s=self.timeout_s)
        except CameraError:
            self.close()
            raise

    def close(self, timeout_s: float | None = None) -> None:
        """Stop the reader thread (bounded join)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(self.timeout_s if timeout_s is None else timeout_s)
            if self._thread.is_alive():
                logger.warning("camera reader for %s did not stop in time", self.url)
        self._thread = None

    def __enter__(self) -> MjpegStream:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read(self, *, timeout_s: float = 5.0, newer_than: float | None = None) -> tuple[np.ndarray, float]:
        """The latest frame: (uint8 H×W×3 RGB, receive time in ``time.monotonic()`` seconds).

        With ``newer_than``, waits for a frame received after that time. CameraError on timeout.
        """
        if self._thread is None:
            raise CameraError(f"camera stream {self.url}: read() before start()")
        threshold = -np.inf if newer_than is None else float(newer_than)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not (self._frame is not None and self._stamp > threshold):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    raise CameraError(
                        f"camera stream {self.url}: no {'new ' if newer_than is not None else ''}frame "
                        f"within {timeout_s:.1f} s ({self._last_error})"
                    )
                self._cond.wait(remaining)
            return self._frame.copy(), self._stamp

    # ---- reader thread ---------------------------------------------------------------------

    def _open(self) -> cv2.VideoCapture | None:
        ms = max(1, int(self.timeout_s * 1000))
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        cap = cv2.VideoCapture(self.url, cv2.CAP_FFMPEG, params)
        if not cap.isOpened():
            cap.release()
            return None
        return cap

    def _run(self) -> None:
        while not self._stop.is_set():
            cap = self._open()
            if cap is None:
                self._note_error("cannot open the stream")
                self._stop.wait(self.reconnect_delay_s)
                continue
            logger.debug("camera stream %s connected", self.url)
            try:
                while not self._stop.is_set():
                    ok, bgr = cap.read()
                    if not ok or bgr is None:
                        self._note_error("stream ended or stalled")
                        break
                    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                    with self._cond:
                        self._frame = rgb
                        self._stamp = time.monotonic()
                        self._count += 1
                        self._cond.notify_all()
            finally:
                cap.release()
            self._stop.wait(self.reconnect_delay_s)

    def _note_error(self, message: str) -> None:
        with self._cond:
            if message != self._last_error:
                logger.debug("camera stream %s: %s", self.url, message)
            self._last_error = message


def _http_get(url: str, timeout_s: float) -> bytes:
    """GET ``url`` with an overall deadline. CameraError naming the URL on any failure."""
    deadline = time.monotonic() + timeout_s
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp:
            chunks = []
            while True:
                if time.monotonic() > deadline:
                    raise CameraError(f"camera: download of {url} took longer than {timeout_s:.1f} s")
                chunk = resp.read(_CHUNK)
                if not chunk:
                    break
                chunks.append(chunk)
            return b"".join(chunks)
    except urllib.error.HTTPError as e:
        raise CameraError(f"camera: GET {url} failed: HTTP {e.code} {e.reason}") from e
    except urllib.error.URLError as e:
        raise CameraError(f"camera: GET {url} failed: {e.reason}") from e
    except (TimeoutError, OSError) as e:
        raise CameraError(f"camera: GET {url} failed: {e}") from e


def fetch_still(url: str, *, timeout_s: float = 10.0) -> np.ndarray:
    """Download a JPEG still: uint8 H×W×3 RGB. CameraError naming the URL on failure."""
    data = _http_get(url, timeout_s)
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise CameraError(f"camera: {url} is not a decodable image ({len(data)} bytes)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def fetch_camera_info(base_url: str, timeout_s: float = 5.0) -> Intrinsics:
    """Intrinsics at the camera's current zoom, from ``base_url + "/info"``."""
    url = base_url.rstrip("/") + "/info"
    data = _http_get(url, timeout_s)
    try:
        info: dict[str, Any] = json.loads(data)
        K = Intrinsics(
            fx=float(info["fx"]),
            fy=float(info["fy"]),
            cx=float(info["cx"]),
            cy=float(info["cy"]),
            width=int(info["width"]),
            height=int(info["height"]),
        )
    except (ValueError, KeyError, TypeError) as e:
        raise CameraError(f"camera: {url} returned malformed camera info: {e}") from e
    if not (K.fx > 0 and K.fy > 0 and K.width > 0 and K.height > 0):
        raise CameraError(f"camera: {url} returned implausible intrinsics {K}")
    return K
