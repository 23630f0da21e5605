"""H.264 video over RTSP for the RTP reader: a camera that serves ``rtsp://HOST:PORT/PATH``.

Many drone cameras serve their video over RTSP (a Siyi gimbal's ``rtsp://192.168.144.25:8554/main.264``,
a mediamtx path on a companion computer) and announce it as VIDEO_STREAM_TYPE_RTSP. ``RtspStream`` is
``rtp.RtpStream`` with RTSP 1.0 (RFC 2326) as its transport: DESCRIBE (the SDP's H.264 payload type
and control URL), SETUP with **RTP/AVP/TCP interleaved** (RTP on channel 0, RTCP on 1, inside the TCP
connection: no UDP ports to open, through any NAT), PLAY, GET_PARAMETER keep-alives, TEARDOWN on
close. The packets then go through the same reassembly, decoding and RTCP clock mapping as RTP/UDP,
and receiver reports go back on the RTCP channel.

A sender report over TCP can wait behind video in the connection (or, without TCP_NODELAY on the
camera, for an ACK: 40 ms); that only adds to its delay, which the minimum over reports
(``rtp.ClockSync``) discards. Every socket wait is bounded; a stalled or
closed connection is reopened after ``reconnect_delay_s`` while reads time out with a CameraError.
Authentication (401) is not supported: the error says so.
"""

from __future__ import annotations

import contextlib
import logging
import re
import socket
import struct
import threading
import time
from collections.abc import Callable
from urllib.parse import urlsplit

from rephoto.drone.rtp import _POLL_S, ClockSync, RtpStream
from rephoto.errors import CameraError

logger = logging.getLogger(__name__)

_MAX_HEAD = 16 << 10
_MAX_BODY = 64 << 10
_RTSP_PORT = 554
_KEEPALIVE_MAX_S = 25.0
_H264_RE = re.compile(r"^a=rtpmap:(\d+)\s+H264/90000", re.IGNORECASE | re.MULTILINE)


class _RtspFailed(Exception):
    """The session failed (refused, closed, stalled, malformed): reconnect."""


def _address(uri: str) -> tuple[str, int]:
    parts = urlsplit(uri.strip())
    try:
        port = parts.port or _RTSP_PORT
    except ValueError:
        port = -1
    if parts.scheme.lower() != "rtsp" or not parts.hostname or not 0 < port < 65536:
        raise CameraError(f"video stream {uri!r}: not an RTSP URL (rtsp://HOST[:PORT]/PATH)")
    return parts.hostname, port


def _control_url(base: str, sdp: str) -> str:
    """The media's control URL: its ``a=control`` after the ``m=video`` line, resolved against ``base``."""
    media = sdp.split("m=video", 1)[1] if "m=video" in sdp else sdp
    m = re.search(r"^a=control:(\S+)", media, re.MULTILINE)
    control = m.group(1) if m else "*"
    if control == "*":
        return base.rstrip("/")
    if control.lower().startswith("rtsp://"):
        return control
    return base.rstrip("/") + "/" + control.lstrip("/")


class RtspStream(RtpStream):
    """An RTSP camera's H.264 stream, newest frame first (see the module doc and ``RtpStream``)."""

    def __init__(self, uri: str, *, timeout_s: float = 10.0, clock: Callable[[], float] = time.monotonic,
                 sync: ClockSync | None = None, report_interval_s: float = 0.5,
                 reconnect_delay_s: float = 0.5) -> None:
        super().__init__(uri, timeout_s=timeout_s, clock=clock, sync=sync, report_interval_s=report_interval_s)
        self.reconnect_delay_s = float(reconnect_delay_s)
        self._tcp: socket.socket | None = None
        self._tcp_lock = threading.Lock()
        self._cseq = 0
        self._channels = (0, 1)
        self._last_error = "not connected yet"

    # ---- transport ---------------------------------------------------------------------------

    def _open(self) -> None:
        _address(self.uri)  # a bad URL is an error at once; the connection is made by the reader thread

    def _close_transport(self) -> None:
        with self._tcp_lock:
            sock, self._tcp = self._tcp, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()

    def close(self, timeout_s: float | None = None) -> None:
        """TEARDOWN (best effort), stop the reader thread, close the connection."""
        self._stop.set()
        with self._tcp_lock:
            sock = self._tcp
        if sock is not None:  # wake the reader: it is waiting on this socket at most _POLL_S
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RD)
        super().close(timeout_s)

    def _send_rtcp_packet(self, data: bytes, to: tuple[str, int]) -> None:
        self._write(b"$" + bytes((self._channels[1],)) + struct.pack("!H", len(data)) + data)

    def _write(self, data: bytes) -> None:
        with self._tcp_lock:
            sock = self._tcp
            if sock is None:
                return
            try:
                sock.sendall(data)
            except OSError as e:
                logger.debug("rtsp %s: write failed: %s", self.uri, e)

    # ---- the reader thread -------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._session()
            except _RtspFailed as e:
                self._note_error(str(e))
            except CameraError as e:  # not recoverable by reconnecting (authentication)
                self._note_error(str(e))
            finally:
                self._close_transport()
            self._stop.wait(self.reconnect_delay_s)

    def _session(self) -> None:
        host, port = _address(self.uri)
        try:
            sock = socket.create_connection((host, port), timeout=self.timeout_s)
        except OSError as e:
            raise _RtspFailed(f"cannot connect to {host}:{port}: {e}") from e
        with contextlib.suppress(OSError):  # receiver reports and keep-alives go out at once
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._tcp_lock:
            self._tcp = sock
        if self._stop.is_set():
            return
        buf = b""
        head, body, buf = self._request(sock, buf, "DESCRIBE", self.uri, {"Accept": "application/sdp"})
        sdp = body.decode("utf-8", "replace")
        m = _H264_RE.search(sdp)
        if m is None:
            raise _RtspFailed("the SDP offers no H.264/90000 video")
        base = head.get("content-base") or head.get("content-location") or self.uri
        control = _control_url(base, sdp)
        head, _, buf = self._request(sock, buf, "SETUP", control, {"Transport": "RTP/AVP/TCP;unicast;interleaved=0-1"})
        session = head.get("session", "").split(";")[0].strip()
        if not session:
            raise _RtspFailed("SETUP answered without a Session")
        timeout = re.search(r"timeout=(\d+)", head.get("session", ""))
        keepalive = min(_KEEPALIVE_MAX_S, max(1.0, (int(timeout.group(1)) if timeout else 60) / 2.0))
        chans = re.search(r"interleaved=(\d+)-(\d+)", head.get("transport", ""))
        self._channels = (int(chans.group(1)), int(chans.group(2))) if chans else (0, 1)
        _, _, buf = self._request(sock, buf, "PLAY", base.rstrip("/"), {"Session": session, "Range": "npt=0.000-"})
        logger.debug("rtsp %s: playing (session %s)", self.uri, session)
        self._play(sock, buf, session, base.rstrip("/"), keepalive)

    def _play(self, sock: socket.socket, buf: bytes, session: str, base: str, keepalive_s: float) -> None:
        sock.settimeout(_POLL_S)
        buf = self._frames(buf)  # what came with the PLAY answer (its first sender report) is handled now
        last_data = time.monotonic()
        next_rr = next_alive = time.monotonic()
        next_alive += keepalive_s
        try:
            while not self._stop.is_set():
                try:
                    chunk = sock.recv(1 << 16)
                except TimeoutError:
                    chunk = None
                except OSError as e:
                    raise _RtspFailed(f"connection lost: {e}") from e
                now = time.monotonic()
                if chunk == b"":
                    raise _RtspFailed("the camera closed the connection")
                if chunk:
                    last_data = now
                    buf = self._frames(buf + chunk)
                elif now - last_data > self.timeout_s:
                    raise _RtspFailed(f"stream stalled: nothing for {self.timeout_s:.1f} s")
                self._decode(self._assembler.poll(now))
                if now >= next_rr:
                    self._send_receiver_report()
                    next_rr = now + self.report_interval_s
                if now >= next_alive:
                    self._send_request("GET_PARAMETER", base, {"Session": session})
                    next_alive = now + keepalive_s
        finally:
            if self._stop.is_set():
                self._send_request("TEARDOWN", base, {"Session": session})

    def _frames(self, buf: bytes) -> bytes:
        """Handle the interleaved frames (and skip the responses to keep-alives) complete in ``buf``."""
        while buf:
            if buf[:1] == b"$":
                if len(buf) < 4:
                    return buf
                channel, n = buf[1], struct.unpack_from("!H", buf, 2)[0]
                if len(buf) < 4 + n:
                    return buf
                data, buf = buf[4:4 + n], buf[4 + n:]
                if channel == self._channels[0]:
                    self._safely(self._on_rtp, data)
                elif channel == self._channels[1]:
                    self._safely(self._on_rtcp, data)
                continue
            if buf.startswith(b"RTSP/"):
                end = buf.find(b"\r\n\r\n")
                if end < 0:
                    if len(buf) > _MAX_HEAD:
                        raise _RtspFailed("an overlong response")
                    return buf
                length = _content_length(buf[:end].decode("latin-1"))
                if len(buf) < end + 4 + length:
                    return buf
                buf = buf[end + 4 + length:]
                continue
            nxt = buf.find(b"$", 1)  # out of step (a broken frame): resynchronise at the next '$'
            self._garbage_in("resynchronised an out-of-step RTSP connection")
            buf = buf[nxt:] if nxt >= 0 else b""
        return buf

    def _safely(self, handle: Callable[[bytes, tuple[str, int]], None], data: bytes) -> None:
        try:
            handle(data, ("rtsp", 0))
        except Exception:  # one bad packet must never end the reader
            logger.exception("rtsp %s: a packet broke the reader; dropped", self.uri)
            self._garbage_in("a packet the reader could not handle")

    # ---- requests ----------------------------------------------------------------------------

    def _send_request(self, method: str, url: str, headers: dict[str, str]) -> None:
        self._cseq += 1
        lines = [f"{method} {url} RTSP/1.0", f"CSeq: {self._cseq}", "User-Agent: rephoto"]
        lines += [f"{k}: {v}" for k, v in headers.items()]
        self._write(("\r\n".join(lines) + "\r\n\r\n").encode())

    def _request(self, sock: socket.socket, buf: bytes, method: str, url: str,
                 headers: dict[str, str]) -> tuple[dict[str, str], bytes, bytes]:
        """Send a request and read its response: (headers, body, what came after it)."""
        self._send_request(method, url, headers)
        deadline = time.monotonic() + self.timeout_s
        while True:
            while buf[:1] == b"$" and len(buf) >= 4:  # a frame before the response (a PLAY's first packets)
                n = struct.unpack_from("!H", buf, 2)[0]
                if len(buf) < 4 + n:
                    break
                buf = buf[4 + n:]
            end = buf.find(b"\r\n\r\n")
            if end >= 0 and buf.startswith(b"RTSP/"):
                text = buf[:end].decode("latin-1")
                length = _content_length(text)
                if length > _MAX_BODY:
                    raise _RtspFailed(f"{method}: a {length}-byte body")
                if len(buf) >= end + 4 + length:
                    return self._answer(method, text, buf[end + 4:end + 4 + length]) + (buf[end + 4 + length:],)
            if len(buf) > _MAX_HEAD + _MAX_BODY or (len(buf) >= 5 and not buf.startswith((b"RTSP/", b"$"))):
                raise _RtspFailed(f"{method}: not an RTSP response: {buf[:40]!r}")
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._stop.is_set():
                raise _RtspFailed(f"{method}: no answer within {self.timeout_s:.1f} s")
            sock.settimeout(min(remaining, 0.5))
            try:
                chunk = sock.recv(1 << 16)
            except TimeoutError:
                continue
            except OSError as e:
                raise _RtspFailed(f"{method}: connection lost: {e}") from e
            if not chunk:
                raise _RtspFailed(f"{method}: the camera closed the connection")
            buf += chunk

    def _answer(self, method: str, text: str, body: bytes) -> tuple[dict[str, str], bytes]:
        lines = text.split("\r\n")
        status = lines[0].split(" ", 2)
        code = int(status[1]) if len(status) > 1 and status[1].isdigit() else -1
        if code == 401:
            raise CameraError(f"video stream {self.uri}: the camera wants RTSP authentication (not supported)")
        if code != 200:
            raise _RtspFailed(f"{method} refused: {lines[0]}")
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        return headers, body


def _content_length(head: str) -> int:
    m = re.search(r"^content-length:\s*(\d+)", head, re.IGNORECASE | re.MULTILINE)
    return int(m.group(1)) if m else 0


__all__ = ["RtspStream"]
