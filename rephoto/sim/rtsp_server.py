"""An RTSP server for the simulated camera's H.264 stream, as IP cameras on drones offer one.

Many companion and gimbal cameras serve their video as RTSP (``rtsp://192.168.144.25:8554/main.264``
on a Siyi, a mediamtx path on a companion computer) and announce it as VIDEO_STREAM_TYPE_RTSP.
``RtspServer(sender, host, port)`` serves the packets of an ``RtpVideoSender`` (the same frames, RTP
timestamps and RTCP sender reports as its UDP stream) to every session that has PLAYed:

- RTSP 1.0 (RFC 2326): OPTIONS, DESCRIBE (an SDP: H.264/90000, packetization-mode=1, in-band
  SPS/PPS), SETUP, PLAY, TEARDOWN, GET_PARAMETER / SET_PARAMETER (keep-alive);
- transport **RTP/AVP/TCP interleaved** only (RTP on channel 0, RTCP on 1, inside the TCP
  connection: what works through every firewall and NAT); a SETUP for UDP is answered 461;
- a new session starts at an IDR; one whose writes stall for ``write_timeout_s`` is closed (a slow
  client must not hold the camera); at most ``max_sessions``.

Every socket wait is bounded. Malformed requests get 400 and the connection is closed.
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import socket
import struct
import threading
from urllib.parse import urlsplit

from rephoto.errors import CameraError
from rephoto.sim.rtp_video import RTP_CLOCK_HZ, RtpVideoSender

logger = logging.getLogger(__name__)

_MAX_REQUEST = 16 << 10
_SESSION_TIMEOUT_S = 60


class _Session:
    """One RTSP connection: its socket (writes under a lock) and whether it plays."""

    def __init__(self, conn: socket.socket, addr: tuple[str, int], write_timeout_s: float) -> None:
        self.conn, self.addr = conn, addr
        self.id = secrets.token_hex(8)
        self.lock = threading.Lock()
        self.playing = False
        self.set_up = False
        self.closed = False
        conn.settimeout(write_timeout_s)
        with contextlib.suppress(OSError):  # small writes (a sender report) go out now, not after an ACK
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def send(self, data: bytes) -> bool:
        with self.lock:
            if self.closed:
                return False
            try:
                self.conn.sendall(data)
                return True
            except OSError as e:  # gone, or stalled past the write timeout
                logger.info("rtsp: session %s (%s:%d) closed: %s", self.id, *self.addr, e)
                self.close_locked()
                return False

    def close_locked(self) -> None:
        self.closed, self.playing = True, False
        with contextlib.suppress(OSError):
            self.conn.shutdown(socket.SHUT_RDWR)
        self.conn.close()


class RtspServer:
    """See the module doc. ``url`` once started; ``sender.add_tap(server)`` is done by ``start``."""

    def __init__(self, sender: RtpVideoSender, host: str = "127.0.0.1", port: int = 0, *, path: str = "/video",
                 fps: float = 10.0, size: tuple[int, int] = (640, 480), max_sessions: int = 8,
                 write_timeout_s: float = 1.0) -> None:
        self.sender = sender
        self.host, self.port, self.path = host, port, "/" + path.strip("/")
        self.fps, self.size = fps, size
        self.max_sessions = max_sessions
        self.write_timeout_s = write_timeout_s
        self._listen: socket.socket | None = None
        self._sessions: list[_Session] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    @property
    def url(self) -> str:
        if self._listen is None:
            raise CameraError("rtsp server: not started, no URL yet")
        host, port = self._listen.getsockname()[:2]
        return f"rtsp://{host}:{port}{self.path}"

    def start(self) -> None:
        """Listen; CameraError if the port cannot be bound."""
        if self._listen is not None:
            return
        try:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((self.host, self.port))
            s.listen(16)
            s.settimeout(0.2)
        except OSError as e:
            raise CameraError(f"rtsp server: cannot listen on {self.host}:{self.port}: {e}") from e
        self._listen = s
        self._stop.clear()
        self.sender.add_tap(self)
        t = threading.Thread(target=self._accept_loop, name="rtsp-accept", daemon=True)
        t.start()
        self._threads.append(t)
        logger.info("camera RTSP at %s", self.url)

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._listen is not None:
            self._listen.close()
        with self._lock:
            sessions, self._sessions = self._sessions, []
        for s in sessions:
            with s.lock:
                if not s.closed:
                    s.close_locked()
        for t in self._threads:
            t.join(timeout_s)
            if t.is_alive():
                logger.warning("rtsp server: thread %s did not stop within %.1f s", t.name, timeout_s)
        self._threads = []
        self._listen = None

    # ---- the tap -----------------------------------------------------------------------------

    def wants_video(self) -> bool:
        with self._lock:
            return any(s.playing for s in self._sessions)

    def deliver(self, channel: int, data: bytes) -> None:
        with self._lock:
            playing = [s for s in self._sessions if s.playing]
        frame = b"$" + bytes((channel,)) + struct.pack("!H", len(data)) + data
        for s in playing:
            s.send(frame)

    # ---- connections -------------------------------------------------------------------------

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            listen = self._listen
            if listen is None:
                return
            try:
                conn, addr = listen.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self._threads = [t for t in self._threads if t.is_alive()]
                full = len(self._sessions) >= self.max_sessions
            if full:
                with contextlib.suppress(OSError):
                    conn.sendall(b"RTSP/1.0 453 Not Enough Bandwidth\r\nCSeq: 0\r\n\r\n")
                conn.close()
                continue
            session = _Session(conn, addr, self.write_timeout_s)
            with self._lock:
                self._sessions.append(session)
            t = threading.Thread(target=self._serve, args=(session,), name=f"rtsp-{addr[1]}", daemon=True)
            t.start()
            self._threads.append(t)

    def _serve(self, s: _Session) -> None:
        buf = b""
        try:
            while not self._stop.is_set() and not s.closed:
                try:
                    chunk = s.conn.recv(65536)
                except TimeoutError:  # an idle control connection is fine while it plays
                    continue
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                buf = self._consume(s, buf)
                if buf is None or len(buf) > _MAX_REQUEST:
                    s.send(b"RTSP/1.0 400 Bad Request\r\nCSeq: 0\r\n\r\n")
                    return
        finally:
            with s.lock:
                if not s.closed:
                    s.close_locked()
            with self._lock:
                if s in self._sessions:
                    self._sessions.remove(s)

    def _consume(self, s: _Session, buf: bytes) -> bytes | None:
        """Handle what is complete in ``buf``: interleaved frames from the client (its RTCP receiver
        reports) and requests; the rest is returned (None: malformed)."""
        while buf:
            if buf[:1] == b"$":
                if len(buf) < 4:
                    return buf
                n = struct.unpack_from("!H", buf, 2)[0]
                if len(buf) < 4 + n:
                    return buf
                buf = buf[4 + n:]  # a receiver report: the TCP connection itself says the client is there
                continue
            end = buf.find(b"\r\n\r\n")
            if end < 0:
                return buf
            head = buf[:end].decode("latin-1")
            lines = head.split("\r\n")
            headers = {}
            for line in lines[1:]:
                name, sep, value = line.partition(":")
                if not sep:
                    return None
                headers[name.strip().lower()] = value.strip()
            try:
                length = int(headers.get("content-length", "0"))
            except ValueError:
                return None
            if length < 0 or len(buf) < end + 4 + length:
                return buf if length >= 0 else None
            buf = buf[end + 4 + length:]
            parts = lines[0].split(" ")
            if len(parts) != 3 or not parts[2].startswith("RTSP/"):
                return None
            self._answer(s, parts[0].upper(), parts[1], headers)
        return buf

    def _answer(self, s: _Session, method: str, url: str, headers: dict[str, str]) -> None:
        cseq = headers.get("cseq", "0")
        extra: dict[str, str] = {}
        body = b""
        status = "200 OK"
        path = urlsplit(url).path.rstrip("/") if url != "*" else "*"
        ours = path in ("*", self.path) or path.startswith(self.path + "/")
        if method == "OPTIONS":
            extra["Public"] = "OPTIONS, DESCRIBE, SETUP, PLAY, TEARDOWN, GET_PARAMETER, SET_PARAMETER"
        elif not ours:
            status = "404 Not Found"
        elif method == "DESCRIBE":
            body = self._sdp().encode()
            extra.update({"Content-Type": "application/sdp", "Content-Base": f"{self.url}/"})
        elif method == "SETUP":
            transport = headers.get("transport", "")
            if "RTP/AVP/TCP" not in transport.upper():
                status = "461 Unsupported Transport"
            else:
                s.set_up = True
                extra["Transport"] = f"RTP/AVP/TCP;unicast;interleaved=0-1;ssrc={self.sender.ssrc:08X}"
                extra["Session"] = f"{s.id};timeout={_SESSION_TIMEOUT_S}"
        elif method == "PLAY":
            if not s.set_up or headers.get("session", "").split(";")[0] != s.id:
                status = "454 Session Not Found"
            else:
                seq, rtptime = self.sender.seq_and_timestamp
                extra.update({"Session": s.id, "Range": "npt=0.000-",
                              "RTP-Info": f"url={self.url}/trackID=0;seq={seq};rtptime={rtptime}"})
        elif method in ("GET_PARAMETER", "SET_PARAMETER", "TEARDOWN"):
            extra["Session"] = s.id
        else:
            status = "501 Not Implemented"
        head = f"RTSP/1.0 {status}\r\nCSeq: {cseq}\r\nServer: rephoto-simcam\r\n"
        head += "".join(f"{k}: {v}\r\n" for k, v in extra.items())
        head += f"Content-Length: {len(body)}\r\n\r\n"
        s.send(head.encode() + body)
        if method == "PLAY" and status.startswith("200"):
            self.sender.request_keyframe()
            with self._lock:
                s.playing = True
            report = self.sender.sender_report()  # the clock mapping at once, before the first frame
            s.send(b"$\x01" + struct.pack("!H", len(report)) + report)
            logger.info("rtsp: session %s (%s:%d) plays", s.id, *s.addr)
        elif method == "TEARDOWN":
            with s.lock:
                s.close_locked()

    def _sdp(self) -> str:
        w, h = self.size
        pt = self.sender.config.payload_type
        host = self.url.split("//", 1)[1].split(":", 1)[0]
        return "\r\n".join([
            "v=0", f"o=- {self.sender.ssrc} 1 IN IP4 {host}", "s=rephoto simulated camera", "c=IN IP4 0.0.0.0",
            "t=0 0", "a=control:*", f"m=video 0 RTP/AVP {pt}", f"a=rtpmap:{pt} H264/{RTP_CLOCK_HZ}",
            f"a=fmtp:{pt} packetization-mode=1", f"a=framerate:{self.fps:g}", f"a=x-dimensions:{w},{h}",
            "a=control:trackID=0", "",
        ])
