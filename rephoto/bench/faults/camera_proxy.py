"""An HTTP proxy in front of a drone's camera that stalls its MJPEG stream and corrupts its JPEGs.

``CameraProxy("http://127.0.0.1:8554", CameraFault(corrupt=0.3, stall_at_s=5, stall_s=8), seed=0)``
serves ``proxy.url`` and forwards every GET to the camera. On the way:

- **stalls** (``stall_at_s``, ``stall_s``, ``stalls``, ``stall_every_s``): from ``stall_at_s`` after
  the proxy starts, the MJPEG stream sends nothing for ``stall_s`` (the connection stays open and the
  camera's parts are read and discarded, so the picture freezes and then jumps to the present);
- **corrupt JPEGs** (``corrupt``: probability per still and per stream part): either ``flip_bytes``
  bytes flipped inside the entropy-coded data (the JPEG markers stay, so a decoder may accept it) or
  the JPEG truncated at a random fraction (Content-Length adjusted, so the framing stays intact).

The camera's other answers (``/info``, ``/stills/<i>.jpg`` headers) pass unchanged. Seeded RNG;
counts in ``stats``. Every upstream wait is bounded by ``timeout_s``.
"""

from __future__ import annotations

import contextlib
import http.client
import logging
import random
import threading
import time
import urllib.parse
from dataclasses import asdict, dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from rephoto.errors import ConfigError

logger = logging.getLogger(__name__)

_CHUNK = 1 << 16
_MAX_LINE = 8192


@dataclass(frozen=True)
class CameraFault:
    corrupt: float = 0.0
    flip_bytes: int = 16
    stall_at_s: float | None = None
    stall_s: float = 0.0
    stalls: int = 1
    stall_every_s: float = 20.0
    stall_stills: bool = True  # stills asked for during a stall are answered when it ends
    # the first ``stalls`` streams opened also freeze ``stall_s``, from this long after they open (a
    # patrol opens the stream only while it watches for alignment)
    stream_stall_after_open_s: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.corrupt <= 1.0:
            raise ConfigError(f"CameraFault.corrupt: a probability in [0, 1], got {self.corrupt}")
        if self.stall_s < 0 or self.stalls < 0 or self.flip_bytes < 1:
            raise ConfigError("CameraFault: stall_s, stalls ≥ 0 and flip_bytes ≥ 1")

    def stall_windows(self) -> list[tuple[float, float]]:
        """(start, end) seconds after the proxy starts."""
        if self.stall_at_s is None or self.stall_s <= 0:
            return []
        return [(self.stall_at_s + i * self.stall_every_s, self.stall_at_s + i * self.stall_every_s + self.stall_s)
                for i in range(self.stalls)]


@dataclass
class CameraStats:
    stills: int = 0
    stills_flipped: int = 0
    stills_truncated: int = 0
    parts: int = 0
    parts_flipped: int = 0
    parts_truncated: int = 0
    stills_stalled: int = 0
    parts_withheld: int = 0  # read from the camera during a stall and not passed on
    streams_opened: int = 0
    other_requests: int = 0
    upstream_errors: int = 0
    stall_windows: list[tuple[float, float]] = field(default_factory=list)
    stream_stalls: list[tuple[float, float]] = field(default_factory=list)  # per stream opened, s after begin()

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def corrupt_jpeg(data: bytes, rng: random.Random, flip_bytes: int = 16) -> tuple[bytes, str]:
    """(the corrupted JPEG, "flip" | "truncate"): bytes flipped between the header and the EOI marker,
    or cut at 20–80 % of its length."""
    if len(data) < 64 or rng.random() < 0.5:
        cut = max(2, int(len(data) * rng.uniform(0.2, 0.8)))
        return data[:cut], "truncate"
    out = bytearray(data)
    lo, hi = min(len(data) // 4, len(data) - 3), len(data) - 3
    for _ in range(flip_bytes):
        i = rng.randint(lo, hi)
        out[i] ^= 0xFF
    return bytes(out), "flip"


class CameraProxy:
    """See the module doc. Use as a context manager, or ``start()`` / ``stop()``."""

    def __init__(self, upstream: str, fault: CameraFault | None = None, *, seed: int = 0,
                 host: str = "127.0.0.1", port: int = 0, timeout_s: float = 10.0) -> None:
        u = urllib.parse.urlsplit(upstream)
        if u.scheme != "http" or not u.hostname:
            raise ConfigError(f"camera proxy: upstream must be http://HOST:PORT, got {upstream!r}")
        self.upstream = upstream.rstrip("/")
        self._up = (u.hostname, u.port or 80)
        self.fault = fault or CameraFault()
        self.timeout_s = timeout_s
        self.stats = CameraStats(stall_windows=self.fault.stall_windows())
        self._rng = random.Random(f"{seed}:camera")
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._server = ThreadingHTTPServer((host, port), self._handler())
        self._server.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    def start(self) -> CameraProxy:
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="camera-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        if self._thread is not None:
            self._thread.join(2.0)

    def __enter__(self) -> CameraProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- decisions (under the lock: handler threads share the RNG) ------------------------------

    def begin(self) -> None:
        """Count the stall windows from now."""
        self._t0 = time.monotonic()

    def stall_left_s(self) -> float:
        """Seconds left of the stall under way (0 when none)."""
        t = time.monotonic() - self._t0
        return max([b - t for a, b in self.stats.stall_windows if a <= t < b], default=0.0)

    def stalled(self) -> bool:
        return self.stall_left_s() > 0

    def _maybe_corrupt(self, data: bytes, kind: str) -> bytes:
        with self._lock:
            setattr(self.stats, kind, getattr(self.stats, kind) + 1)
            if self._rng.random() >= self.fault.corrupt:
                return data
            out, how = corrupt_jpeg(data, self._rng, self.fault.flip_bytes)
            name = f"{kind}_{'flipped' if how == 'flip' else 'truncated'}"
            setattr(self.stats, name, getattr(self.stats, name) + 1)
            return out

    def _stream_window(self) -> tuple[float, float]:
        """The stall (monotonic start, end) of a stream opened now; empty when none."""
        f = self.fault
        with self._lock:
            n = self.stats.streams_opened
        if f.stream_stall_after_open_s is None or f.stall_s <= 0 or n > f.stalls:
            return (0.0, 0.0)
        start = time.monotonic() + f.stream_stall_after_open_s
        with self._lock:
            self.stats.stream_stalls.append((round(start - self._t0, 2), round(start - self._t0 + f.stall_s, 2)))
        return (start, start + f.stall_s)

    def _count(self, name: str) -> None:
        with self._lock:
            setattr(self.stats, name, getattr(self.stats, name) + 1)

    # ---- the handler ----------------------------------------------------------------------------

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"

            def log_message(self, fmt: str, *args: Any) -> None:
                logger.debug("camera proxy: " + fmt, *args)

            def do_GET(self) -> None:
                conn = http.client.HTTPConnection(*proxy._up, timeout=proxy.timeout_s)
                try:
                    conn.request("GET", self.path)
                    resp = conn.getresponse()
                    ctype = resp.getheader("Content-Type", "")
                    if ctype.startswith("multipart/"):
                        proxy._count("streams_opened")
                        self._stream(resp, ctype)
                    else:
                        self._whole(resp, ctype)
                except (OSError, http.client.HTTPException) as e:
                    proxy._count("upstream_errors")
                    logger.debug("camera proxy: %s: %s", self.path, e)
                    with contextlib.suppress(OSError):
                        self.send_error(HTTPStatus.BAD_GATEWAY, f"camera unreachable: {e}")
                finally:
                    conn.close()

            def _whole(self, resp: http.client.HTTPResponse, ctype: str) -> None:
                body = resp.read()
                if proxy.fault.stall_stills and ctype.startswith("image/jpeg") and proxy.stalled():
                    proxy._count("stills_stalled")
                    time.sleep(proxy.stall_left_s())
                if resp.status == 200 and ctype.startswith("image/jpeg"):
                    body = proxy._maybe_corrupt(body, "stills")
                elif resp.status == 200:
                    proxy._count("other_requests")
                self.send_response(resp.status)
                self.send_header("Content-Type", ctype or "application/octet-stream")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def _stream(self, resp: http.client.HTTPResponse, ctype: str) -> None:
                boundary = ctype.split("boundary=", 1)[1].strip().strip('"').encode()
                self.send_response(resp.status)
                self.send_header("Content-Type", ctype)
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                window = proxy._stream_window()
                while True:
                    headers = _next_part_headers(resp, boundary)
                    if headers is None:
                        return
                    body = _read_exact(resp, int(headers.get("content-length", "-1")))
                    if proxy.stalled() or window[0] <= time.monotonic() < window[1]:
                        proxy._count("parts_withheld")
                        continue
                    body = proxy._maybe_corrupt(body, "parts")
                    head = [f"--{boundary.decode()}"]
                    head += [f"{k}: {v}" for k, v in headers.items() if k != "content-length"]
                    head.append(f"Content-Length: {len(body)}")
                    self.wfile.write(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + body + b"\r\n")
                    self.wfile.flush()

        return Handler


def _next_part_headers(resp: http.client.HTTPResponse, boundary: bytes) -> dict[str, str] | None:
    """Skip to the next boundary line and read the part's headers; None when the stream ends."""
    marker = b"--" + boundary
    while True:
        line = resp.readline(_MAX_LINE)
        if not line:
            return None
        if line.strip() == marker + b"--":
            return None
        if line.strip() == marker:
            break
    headers: dict[str, str] = {}
    while True:
        line = resp.readline(_MAX_LINE).rstrip(b"\r\n")
        if not line:
            return headers
        name, _, value = line.decode("latin-1").partition(":")
        headers[name.strip().lower()] = value.strip()


def _read_exact(resp: http.client.HTTPResponse, n: int) -> bytes:
    if n < 0:
        raise http.client.HTTPException("camera proxy: a stream part without Content-Length")
    chunks, got = [], 0
    while got < n:
        chunk = resp.read(min(_CHUNK, n - got))
        if not chunk:
            raise http.client.HTTPException("camera stream ended inside a part")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


__all__ = ["CameraFault", "CameraProxy", "CameraStats", "corrupt_jpeg"]
