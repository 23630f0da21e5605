"""Camera frame sources for the pipeline: an IP camera's MJPEG stream, its stills and its calibration
(H.264 over RTP, what a companion camera sends, is ``rephoto.drone.video``).

These talk to the drone's camera over the network exactly as to a real IP camera; the simulator's
camera service speaks the same protocol. Nothing here reads simulator state.

- ``MjpegStream(url)``: reads a ``multipart/x-mixed-replace`` MJPEG stream over HTTP on a background
  thread, keeping only the latest frame and its part headers (``X-Capture-Time``: the camera's
  capture time; ``X-Frame-Index``), reconnecting if the stream drops. Corrupt parts are skipped.
- ``fetch_still(url)``: download one JPEG.
- ``fetch_camera_info(base_url)``: the camera's intrinsics at its current zoom from ``/info``.

Receive times are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import http.client
import json
import logging
import math
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from rephoto.errors import CameraError
from rephoto.geometry import Intrinsics

logger = logging.getLogger(__name__)

_CHUNK = 1 << 16
_MAX_LINE = 8192  # longest boundary or header line accepted in a stream
_MAX_HEADERS = 64
_MAX_PART = 64 << 20  # largest JPEG part accepted


class _StreamEnded(Exception):
    """The stream closed, stalled or broke its framing: reconnect."""


@dataclass(frozen=True)
class StampedFrame:
    """One received video frame: uint8 H×W×3 RGB, receive time (``time.monotonic()`` seconds), the
    camera's capture time (MJPEG: ``X-Capture-Time``, the camera's clock in seconds; RTP
    (``drone.video``): from the RTP timestamp, on the reader's clock; NaN when unknown), frame index
    (``X-Frame-Index``, or the RTP reader's count; -1 when absent) and RTP timestamp (-1 for MJPEG)."""

    rgb: np.ndarray
    received_s: float
    capture_time_s: float = math.nan
    index: int = -1
    rtp_timestamp: int = -1


class LatestFrameReader:
    """What every live-video reader shares: a reader thread keeps the newest ``StampedFrame`` under
    ``_cond``; reads hand it out, waiting (bounded) for one newer than a given time. A subclass sets
    ``_cond``, ``_frame``, ``_stop``, ``_thread`` and ``_last_error`` and names its source in ``_source``."""

    _cond: threading.Condition
    _frame: StampedFrame | None
    _stop: threading.Event
    _thread: threading.Thread | None
    _last_error: str

    @property
    def _source(self) -> str:
        raise NotImplementedError

    def start(self) -> None:
        raise NotImplementedError

    def close(self, timeout_s: float | None = None) -> None:
        raise NotImplementedError

    def __enter__(self) -> LatestFrameReader:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read(self, *, timeout_s: float = 5.0, newer_than: float | None = None) -> tuple[np.ndarray, float]:
        """The latest frame: (uint8 H×W×3 RGB, receive time in ``time.monotonic()`` seconds).

        With ``newer_than``, waits for a frame received after that time. CameraError on timeout.
        """
        frame = self.read_stamped(timeout_s=timeout_s, newer_than=newer_than)
        return frame.rgb, frame.received_s

    def read_stamped(self, *, timeout_s: float = 5.0, newer_than: float | None = None) -> StampedFrame:
        """The latest frame with its receive time, capture time and index (RGB is a copy).

        With ``newer_than``, waits for a frame received after that ``time.monotonic()`` time.
        CameraError on timeout.
        """
        if self._thread is None:
            raise CameraError(f"{self._source}: read() before start()")
        threshold = -math.inf if newer_than is None else float(newer_than)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not (self._frame is not None and self._frame.received_s > threshold):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    raise CameraError(
                        f"{self._source}: no {'new ' if newer_than is not None else ''}frame "
                        f"within {timeout_s:.1f} s ({self._last_error})"
                    )
                self._cond.wait(remaining)
            frame = self._frame
        return dataclasses.replace(frame, rgb=frame.rgb.copy())


class MjpegStream(LatestFrameReader):
    """An IP camera reader that always hands out the newest frame.

    ``start()`` connects and waits (up to ``timeout_s``) for the first frame; ``read()`` returns the
    latest RGB frame and its receive time, ``read_stamped()`` also its capture time and index. If the
    stream drops, the reader reconnects in the background until ``close()``; reads meanwhile time out
    with a ``CameraError``. Every socket wait is bounded by ``timeout_s``.
    """

    def __init__(self, url: str, *, timeout_s: float = 10.0, reconnect_delay_s: float = 0.5) -> None:
        self.url = url
        self.timeout_s = float(timeout_s)
        self.reconnect_delay_s = float(reconnect_delay_s)
        self._cond = threading.Condition()
        self._frame: StampedFrame | None = None
        self._count = 0
        self._corrupt = 0
        self._sock: socket.socket | None = None
        self._last_error = "no frame received yet"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def frames_received(self) -> int:
        with self._cond:
            return self._count

    @property
    def frames_corrupt(self) -> int:
        """Parts skipped because they were not a complete, decodable JPEG."""
        with self._cond:
            return self._corrupt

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
            sock = self._sock
        if sock is not None:  # wake a reader blocked on the socket
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        if self._thread is not None:
            self._thread.join(self.timeout_s if timeout_s is None else timeout_s)
            if self._thread.is_alive():
                logger.warning("camera reader for %s did not stop in time", self.url)
        self._thread = None

    @property
    def _source(self) -> str:
        return f"camera stream {self.url}"

    # ---- reader thread ---------------------------------------------------------------------

    def _open(self) -> tuple[http.client.HTTPConnection, http.client.HTTPResponse, bytes]:
        """Connect and check the answer: (connection, response, boundary line). _StreamEnded otherwise."""
        parts = urllib.parse.urlsplit(self.url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise _StreamEnded(f"not an http(s) URL: {self.url}")
        cls = http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
        conn = cls(parts.hostname, parts.port, timeout=self.timeout_s)
        path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        try:
            conn.request("GET", path, headers={"Accept": "multipart/x-mixed-replace, image/jpeg"})
            with self._cond:
                self._sock = conn.sock
            if self._stop.is_set():
                raise _StreamEnded("closing")
            resp = conn.getresponse()
            ctype = resp.getheader("Content-Type", "")
            if resp.status != 200 or not ctype.lower().startswith("multipart/"):
                raise _StreamEnded(f"cannot open the stream: HTTP {resp.status} {ctype!r}")
            return conn, resp, b"--" + _boundary(ctype).encode("latin-1")
        except (OSError, http.client.HTTPException, _StreamEnded) as e:
            self._hang_up(conn)
            if isinstance(e, _StreamEnded):
                raise
            raise _StreamEnded(f"cannot open the stream: {e}") from e

    def _hang_up(self, conn: http.client.HTTPConnection, resp: http.client.HTTPResponse | None = None) -> None:
        with self._cond:
            self._sock = None
        if resp is not None:
            resp.close()
        conn.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, resp, boundary = self._open()
            except _StreamEnded as e:
                self._note_error(str(e))
                self._stop.wait(self.reconnect_delay_s)
                continue
            logger.debug("camera stream %s connected", self.url)
            try:
                self._read_parts(resp, boundary)
            except _StreamEnded as e:
                self._note_error(str(e))
            finally:
                self._hang_up(conn, resp)
            self._stop.wait(self.reconnect_delay_s)

    def _read_parts(self, resp: http.client.HTTPResponse, boundary: bytes) -> None:
        at_boundary = False
        while not self._stop.is_set():
            if not at_boundary:
                _skip_to_boundary(resp, boundary)
            headers = _read_part_headers(resp)
            data, at_boundary = _read_part_body(resp, boundary, headers, self.timeout_s)
            rgb = _decode_jpeg(data)
            if rgb is None:
                with self._cond:
                    self._corrupt += 1
                self._note_error("skipped a corrupt JPEG part")
                continue
            frame = StampedFrame(rgb, time.monotonic(), _float_header(headers, "x-capture-time"),
                                 _int_header(headers, "x-frame-index"))  # fmt: skip
            with self._cond:
                self._frame = frame
                self._count += 1
                self._cond.notify_all()

    def _note_error(self, message: str) -> None:
        with self._cond:
            if message != self._last_error:
                logger.debug("camera stream %s: %s", self.url, message)
            self._last_error = message


def _boundary(content_type: str) -> str:
    """The ``boundary`` parameter of a multipart Content-Type, without quotes."""
    for param in content_type.split(";")[1:]:
        key, _, value = param.strip().partition("=")
        if key.strip().lower() == "boundary" and value.strip():
            return value.strip().strip('"')
    raise _StreamEnded(f"multipart stream without a boundary: {content_type!r}")


def _readline(resp: http.client.HTTPResponse) -> bytes:
    try:
        line = resp.readline(_MAX_LINE + 1)
    except (OSError, http.client.HTTPException) as e:  # socket timeout included
        raise _StreamEnded(f"stream ended or stalled: {e}") from e
    if not line:
        raise _StreamEnded("stream ended")
    if len(line) > _MAX_LINE:
        raise _StreamEnded("stream framing broken: overlong line")
    return line


def _skip_to_boundary(resp: http.client.HTTPResponse, boundary: bytes) -> None:
    """Read up to and including the next boundary line; _StreamEnded at the closing one."""
    while True:
        line = _readline(resp).rstrip()
        if line.startswith(boundary):
            if line == boundary + b"--":
                raise _StreamEnded("stream ended (closing boundary)")
            return


def _read_part_headers(resp: http.client.HTTPResponse) -> dict[str, str]:
    """A part's headers, after its boundary line (names in lower case)."""
    headers: dict[str, str] = {}
    for _ in range(_MAX_HEADERS):
        line = _readline(resp).rstrip(b"\r\n")
        if not line:
            return headers
        name, _, value = line.decode("latin-1").partition(":")
        headers[name.strip().lower()] = value.strip()
    raise _StreamEnded("stream framing broken: too many part headers")


def _read_part_body(
    resp: http.client.HTTPResponse, boundary: bytes, headers: dict[str, str], timeout_s: float
) -> tuple[bytes, bool]:
    """(the part's body, whether the next boundary line was read with it).

    Content-Length bytes when the part says how many; otherwise everything up to the next boundary.
    The whole part must arrive within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    length = _int_header(headers, "content-length")
    if length > _MAX_PART:
        raise _StreamEnded(f"stream framing broken: part of {length} bytes")
    if length < 0:
        lines: list[bytes] = []
        size = 0
        while size <= _MAX_PART:
            _check_deadline(deadline, timeout_s)
            line = _readline(resp)
            if line.rstrip().startswith(boundary):
                if line.rstrip() == boundary + b"--":
                    raise _StreamEnded("stream ended (closing boundary)")
                body = b"".join(lines)
                return body[:-2] if body.endswith(b"\r\n") else body, True  # the CRLF is the delimiter's
            lines.append(line)
            size += len(line)
        raise _StreamEnded("stream framing broken: part too large")
    chunks, got = [], 0
    while got < length:
        _check_deadline(deadline, timeout_s)
        try:
            chunk = resp.read(min(_CHUNK, length - got))
        except (OSError, http.client.HTTPException) as e:
            raise _StreamEnded(f"stream ended or stalled: {e}") from e
        if not chunk:
            raise _StreamEnded("stream ended inside a part")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks), False


def _check_deadline(deadline: float, timeout_s: float) -> None:
    if time.monotonic() > deadline:
        raise _StreamEnded(f"stream stalled: a part took longer than {timeout_s:.1f} s")


def _decode_jpeg(data: bytes) -> np.ndarray | None:
    """A complete JPEG (SOI ... EOI) -> uint8 H×W×3 RGB; None for anything else (a truncated JPEG
    would otherwise decode to a partly grey image)."""
    body = data.rstrip(b"\r\n")
    if not (body.startswith(b"\xff\xd8") and body.endswith(b"\xff\xd9")):
        return None
    bgr = cv2.imdecode(np.frombuffer(body, dtype=np.uint8), cv2.IMREAD_COLOR)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _float_header(headers: dict[str, str], name: str) -> float:
    try:
        value = float(headers[name])
    except (KeyError, ValueError):
        return math.nan
    return value if math.isfinite(value) else math.nan


def _int_header(headers: dict[str, str], name: str) -> int:
    try:
        return int(headers[name])
    except (KeyError, ValueError):
        return -1


@contextlib.contextmanager
def stamped_stream(url: str, timeout_s: float = 10.0) -> Iterator[Callable[[], tuple[np.ndarray, float]]]:
    """The MJPEG stream at ``url`` opened for one watch: yields ``read() -> (rgb, capture time)``, the
    first frame received after each call (capture time in the camera's clock, NaN when it sends none),
    and closes the connection on exit, so that a camera rendering on demand stops."""
    with MjpegStream(url, timeout_s=timeout_s) as stream:

        def read() -> tuple[np.ndarray, float]:
            f = stream.read_stamped(timeout_s=timeout_s, newer_than=time.monotonic())
            return f.rgb, f.capture_time_s

        yield read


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
