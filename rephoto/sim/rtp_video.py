"""The simulated camera's H.264 video over RTP/UDP, as a companion camera on a real drone sends it.

A companion camera (ArduPilot / PX4 with a camera manager on the companion computer) pushes H.264 over
RTP to where the ground station listens (QGroundControl: UDP 5600) and announces it in
VIDEO_STREAM_INFORMATION (VIDEO_STREAM_TYPE_RTPUDP). ``RtpVideoSender`` does the same for the
camera service:

- **H.264** from PyAV's libx264 (``ultrafast``, ``zerolatency``: no B-frames, one frame in, one out),
  an IDR with SPS/PPS every ``keyframe_interval_s`` and whenever a receiver starts listening;
- **RTP** (RFC 3550, RFC 6184 packetization mode 1: single NAL units, FU-A beyond ``mtu``), payload
  type ``payload_type``, to ``destination``; a frame's **RTP timestamp is its exposure time** on the
  camera's clock at 90 kHz (mid-exposure, what the camera service stamps it with), from a random base;
- **RTCP sender reports** to the destination's port + 1, every ``report_interval_s`` of wall time,
  compound with an SDES CNAME: each pairs the camera clock *now* as an NTP timestamp with the RTP
  timestamp of the same instant, so a receiver maps RTP time to the camera's clock. They are sent when
  written, never held by the video's latency (a real camera's RTCP runs beside its encoder), so a
  receiver can also measure the camera clock's offset to its own from their arrival.

The camera's clock is ``clock()`` (the vehicle clock in the simulator: the camera runs on the
vehicle's time, which under ``--speedup`` runs faster than the wall); its NTP timestamps read
``time.time()`` when the sender started plus the camera clock's progress since, so the camera's
wall clock is an unsynchronised clock of its own, as on a companion computer.

``add_tap`` hands every packet to another way out as well: the RTSP server (``rephoto.sim.rtsp_server``)
interleaves them on its sessions' TCP connections; ``destination`` may then be ``""`` (no UDP push).

With ``on_demand`` (the default) video is sent only while a receiver sends RTCP receiver reports
(every RFC 3550 receiver does) or an RTSP session plays: a software renderer would otherwise hold a
CPU core for nobody. Sender reports go out either way. A receiver that sends no RTCP (QGroundControl's plain ``udpsrc``
pipeline) needs ``on_demand`` off or the camera's ``render_idle`` on.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Protocol
from urllib.parse import urlsplit

import numpy as np

from rephoto.errors import CameraError, ConfigError, check_fields

logger = logging.getLogger(__name__)

RTP_CLOCK_HZ = 90_000  # the video clock of RFC 6184
NTP_UNIX_OFFSET_S = 2_208_988_800  # 1900-01-01 to 1970-01-01
_RTCP_SR, _RTCP_RR, _RTCP_SDES, _RTCP_BYE = 200, 201, 202, 203
_NAL_FU_A = 28
_NAL_AUD = 9


@dataclass(frozen=True, kw_only=True)
class RtpConfig:
    """Where and how the camera sends its H.264 RTP stream."""

    # udp://HOST:PORT where the ground station listens (QGroundControl's default: 5600); RTCP to PORT + 1.
    # Announced as is in VIDEO_STREAM_INFORMATION (VIDEO_STREAM_TYPE_RTPUDP). "": no UDP push.
    destination: str = "udp://127.0.0.1:5600"
    # An RTSP server (rephoto.sim.rtsp_server, RTP/RTCP interleaved on its TCP connection) on the camera's
    # host at rtsp_port (0: any free port), announced as VIDEO_STREAM_TYPE_RTSP after the UDP stream.
    rtsp: bool = False
    rtsp_port: int = 0
    on_demand: bool = True  # video only while RTCP receiver reports come (sender reports always)
    receiver_timeout_s: float = 3.0  # no receiver report this long (wall s): the receiver is gone
    report_interval_s: float = 0.5  # RTCP sender reports, wall seconds (RFC 3550's reduced minimum at ~1 Mb/s)
    keyframe_interval_s: float = 1.0  # an IDR (with SPS/PPS) at least this often, camera seconds
    mtu: int = 1200  # RTP payload bytes per packet; a larger NAL unit goes in FU-A fragments
    crf: int = 23  # x264 constant rate factor
    payload_type: int = 96  # dynamic (RFC 3551)

    def __post_init__(self) -> None:
        checks = {
            "receiver_timeout_s": math.isfinite(self.receiver_timeout_s) and self.receiver_timeout_s > 0,
            "report_interval_s": 0.05 <= self.report_interval_s <= 10.0,
            "keyframe_interval_s": 0.1 <= self.keyframe_interval_s <= 60.0,
            "mtu": 200 <= self.mtu <= 65000,
            "crf": 0 <= self.crf <= 51,
            "payload_type": 96 <= self.payload_type <= 127,
            "rtsp_port": 0 <= self.rtsp_port <= 65535,
        }
        check_fields(self, checks, "has a bad value")
        if self.destination:
            parse_destination(self.destination)
        elif not self.rtsp:
            raise ConfigError("RtpConfig: neither a destination nor rtsp: the video would go nowhere")

    @property
    def address(self) -> tuple[str, int]:
        return parse_destination(self.destination)


def parse_destination(uri: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` (or ``rtp://``) -> (host, port). ConfigError naming the URI otherwise."""
    parts = urlsplit(uri)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme not in ("udp", "rtp") or not parts.hostname or port is None or not 0 < port < 65535:
        raise ConfigError(f"RTP destination: expected udp://HOST:PORT (PORT < 65535), got {uri!r}")
    return parts.hostname, port


@dataclass(frozen=True)
class EncodedFrame:
    """One frame ready to send: its RTP timestamp, the camera-clock capture time and its packets."""

    rtp_timestamp: int
    capture_s: float
    nal_units: tuple[bytes, ...]
    keyframe: bool


def split_annexb(data: bytes) -> list[bytes]:
    """An H.264 Annex-B byte stream -> its NAL units (start codes removed)."""
    out: list[bytes] = []
    i, n = data.find(b"\x00\x00\x01"), len(data)
    while 0 <= i < n:
        start = i + 3
        j = data.find(b"\x00\x00\x01", start)
        end = n if j < 0 else j
        nal = data[start:end]
        if j >= 0 and nal.endswith(b"\x00"):  # a 4-byte start code's leading zero belongs to the next
            nal = nal[:-1]
        if nal:
            out.append(nal)
        i = j
    return out


def packetize(nal: bytes, mtu: int) -> list[bytes]:
    """One NAL unit -> RTP payloads: itself when it fits ``mtu``, else FU-A fragments (RFC 6184 5.8)."""
    if len(nal) <= mtu:
        return [nal]
    header = nal[0]
    indicator = (header & 0xE0) | _NAL_FU_A
    body = nal[1:]
    step = mtu - 2
    out = []
    for k in range(0, len(body), step):
        start, end = k == 0, k + step >= len(body)
        fu = (0x80 if start else 0) | (0x40 if end else 0) | (header & 0x1F)
        out.append(bytes((indicator, fu)) + body[k:k + step])
    return out


def ntp_timestamp(seconds: float) -> int:
    """NTP seconds (since 1900) -> the 64-bit fixed-point timestamp of RFC 3550."""
    whole = math.floor(seconds)
    return (int(whole) & 0xFFFFFFFF) << 32 | min(0xFFFFFFFF, int((seconds - whole) * 2**32))


class VideoTap(Protocol):
    """Another way out for the stream's packets (the RTSP server's sessions)."""

    def wants_video(self) -> bool: ...
    def deliver(self, channel: int, data: bytes) -> None: ...  # channel 0: RTP, 1: RTCP


class RtpVideoSender:
    """Encodes frames to H.264 and sends them as RTP; sends RTCP sender reports; hears receiver reports.

    ``clock()`` gives the camera's clock in seconds (thread-safe, cheap). ``encode`` runs on one thread
    (the render thread), ``send`` on one (the delivery thread, after the frame's latency); the RTCP
    thread is the sender's own. ``request_keyframe()`` asks the next ``encode`` for an IDR; ``add_tap``
    sends every RTP and RTCP packet through a :class:`VideoTap` as well (with or without a UDP
    ``destination``).
    """

    def __init__(self, config: RtpConfig, clock: Callable[[], float], *, fps: float, seed: int = 0) -> None:
        self.config = config
        self._clock = clock
        self._fps = float(fps)
        rng = np.random.default_rng([seed, 0x52545000])
        self._ssrc = int(rng.integers(1, 2**32 - 1))
        self._seq = int(rng.integers(0, 2**16))
        self._ts_base = int(rng.integers(0, 2**32))
        self._lock = threading.Lock()
        self._packets = 0
        self._octets = 0
        self._frames_sent = 0
        self._last_rr = -math.inf  # time.monotonic() of the latest receiver report
        self._receiver: tuple[str, int] | None = None
        self._force_key = True
        self._since_key = 0
        self._encoder: Any = None
        self._size: tuple[int, int] | None = None
        self._rtp_sock: socket.socket | None = None
        self._rtcp_sock: socket.socket | None = None
        self._ntp0 = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cname = f"rephoto-simcam-{self._ssrc:08x}@{socket.gethostname()}".encode()[:255]
        self._taps: list[VideoTap] = []
        self._dest: tuple[str, int] | None = None

    def add_tap(self, tap: VideoTap) -> None:
        self._taps.append(tap)

    def request_keyframe(self) -> None:
        with self._lock:
            self._force_key = True

    @property
    def seq_and_timestamp(self) -> tuple[int, int]:
        """The next RTP sequence number and the RTP time now (an RTSP PLAY's RTP-Info)."""
        with self._lock:
            seq = self._seq
        return seq, self.timestamp(float(self._clock()))

    # ---- life cycle --------------------------------------------------------------------------

    @property
    def ssrc(self) -> int:
        return self._ssrc

    @property
    def uri(self) -> str:
        """What VIDEO_STREAM_INFORMATION announces: where the ground station listens."""
        return self.config.destination

    def start(self) -> None:
        """Open the sockets and start the RTCP thread. CameraError if a socket cannot be opened."""
        if self._thread is not None:
            return
        if self.config.destination:
            self._open_udp()
        self._ntp0 = time.time() + NTP_UNIX_OFFSET_S - float(self._clock())
        self._stop.clear()
        self._thread = threading.Thread(target=self._rtcp_loop, name="camera-rtcp", daemon=True)
        self._thread.start()

    def _open_udp(self) -> None:
        host, port = self.config.address
        local = "127.0.0.1" if host in ("127.0.0.1", "localhost") else "0.0.0.0"
        try:
            self._rtp_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._rtp_sock.bind((local, 0))
            self._rtcp_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._rtcp_sock.bind((local, 0))
            self._rtcp_sock.setblocking(False)
            self._dest = (socket.gethostbyname(host), port)
        except OSError as e:
            self._close_sockets()
            raise CameraError(f"camera RTP: cannot open a socket towards {self.config.destination}: {e}") from e
        logger.info("camera RTP: H.264 to %s (RTCP to port %d), SSRC %08x", self.config.destination, port + 1,
                    self._ssrc)

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("camera RTP: RTCP thread did not stop within %.1f s", timeout_s)
        self._thread = None
        try:
            self._send_rtcp(self._bye())
        except Exception:  # a clock that fails at shutdown: the receiver times out instead
            logger.debug("camera RTCP: no BYE", exc_info=True)
        self._close_sockets()

    def _close_sockets(self) -> None:
        for s in (self._rtp_sock, self._rtcp_sock):
            if s is not None:
                s.close()
        self._rtp_sock = self._rtcp_sock = None

    @property
    def active(self) -> bool:
        """Whether video should flow: always without ``on_demand``, else while a receiver reports."""
        if not self.config.on_demand or any(tap.wants_video() for tap in self._taps):
            return True
        with self._lock:
            return time.monotonic() - self._last_rr < self.config.receiver_timeout_s

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"rtp_frames": self._frames_sent, "rtp_packets": self._packets, "rtp_octets": self._octets}

    # ---- video -----------------------------------------------------------------------------

    def timestamp(self, camera_s: float) -> int:
        """The RTP timestamp of camera-clock time ``camera_s``."""
        return (self._ts_base + round(camera_s * RTP_CLOCK_HZ)) & 0xFFFFFFFF

    def encode(self, rgb: np.ndarray, capture_s: float) -> EncodedFrame | None:
        """H.264 of one uint8 H×W×3 RGB frame captured at camera time ``capture_s`` (NaN: now).

        None when the encoder gave nothing (it should not with zerolatency). CameraError for a frame
        the encoder cannot take (an odd size).
        """
        import av

        h, w = rgb.shape[:2]
        if self._encoder is None or self._size != (w, h):
            self._open_encoder(w, h)
        if not math.isfinite(capture_s):
            capture_s = float(self._clock())
        ts = self.timestamp(capture_s)
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = round(capture_s * RTP_CLOCK_HZ)
        key_every = max(1, round(self.config.keyframe_interval_s * self._fps))
        with self._lock:
            key = self._force_key or self._since_key + 1 >= key_every
            self._force_key = False
        if key:
            frame.pict_type = av.video.frame.PictureType.I
        packets = self._encoder.encode(frame)
        data = b"".join(bytes(p) for p in packets)
        if not data:
            return None
        nals = tuple(n for n in split_annexb(data) if n[0] & 0x1F != _NAL_AUD)
        is_key = any(n[0] & 0x1F == 5 for n in nals)
        self._since_key = 0 if is_key else self._since_key + 1
        return EncodedFrame(ts, capture_s, nals, is_key)

    def _open_encoder(self, w: int, h: int) -> None:
        import av

        if w % 2 or h % 2:
            raise CameraError(f"camera RTP: H.264 needs an even frame size, got {w}x{h}")
        enc = av.CodecContext.create("libx264", "w")
        enc.width, enc.height = w, h
        enc.pix_fmt = "yuv420p"
        enc.time_base = Fraction(1, RTP_CLOCK_HZ)
        enc.framerate = Fraction(self._fps).limit_denominator(1001)
        enc.max_b_frames = 0
        enc.thread_count = 1  # one core: the renderer and the pipeline share the machine
        key = max(1, round(self.config.keyframe_interval_s * self._fps))
        enc.options = {"preset": "ultrafast", "tune": "zerolatency", "crf": str(self.config.crf),
                       "x264-params": f"repeat-headers=1:keyint={key}:min-keyint={key}:scenecut=0:bframes=0"}
        enc.open()
        self._encoder, self._size = enc, (w, h)
        self._force_key = True

    def send(self, frame: EncodedFrame) -> None:
        """Send one encoded frame's packets now (the marker bit on its last)."""
        sock, dest = self._rtp_sock, self._dest
        payloads = [p for nal in frame.nal_units for p in packetize(nal, self.config.mtu)]
        with self._lock:
            seq0 = self._seq
            self._seq = (self._seq + len(payloads)) & 0xFFFF
        for k, payload in enumerate(payloads):
            marker = 0x80 if k == len(payloads) - 1 else 0
            header = struct.pack("!BBHII", 0x80, marker | self.config.payload_type, (seq0 + k) & 0xFFFF,
                                 frame.rtp_timestamp, self._ssrc)
            for tap in self._taps:
                tap.deliver(0, header + payload)
            if sock is not None and dest is not None:
                try:
                    sock.sendto(header + payload, dest)
                except OSError as e:  # nobody listening (ICMP unreachable), or the buffer is full: lost
                    logger.debug("camera RTP: send failed: %s", e)
                    continue
            with self._lock:
                self._packets += 1
                self._octets += len(payload)
        with self._lock:
            self._frames_sent += 1

    # ---- RTCP --------------------------------------------------------------------------------

    def sender_report(self) -> bytes:
        """SR + SDES CNAME (a compound RTCP packet), stamped with the camera clock now."""
        return self._sr() + self._sdes()

    def _sr(self) -> bytes:
        now = float(self._clock())
        ntp = ntp_timestamp(self._ntp0 + now)
        with self._lock:
            packets, octets = self._packets, self._octets
        return struct.pack("!BBHIIIIII", 0x80, _RTCP_SR, 6, self._ssrc, ntp >> 32, ntp & 0xFFFFFFFF,
                           self.timestamp(now), packets & 0xFFFFFFFF, octets & 0xFFFFFFFF)

    def _sdes(self) -> bytes:
        item = bytes((1, len(self._cname))) + self._cname
        chunk = struct.pack("!I", self._ssrc) + item + b"\x00"
        chunk += b"\x00" * (-len(chunk) % 4)
        return struct.pack("!BBH", 0x81, _RTCP_SDES, len(chunk) // 4) + chunk

    def _bye(self) -> bytes:
        return self._sr() + struct.pack("!BBHI", 0x81, _RTCP_BYE, 1, self._ssrc)

    def _send_rtcp(self, data: bytes) -> None:
        for tap in self._taps:
            tap.deliver(1, data)
        sock, dest = self._rtcp_sock, self._dest
        if sock is None or dest is None:
            return
        try:
            sock.sendto(data, (dest[0], dest[1] + 1))
        except OSError as e:
            logger.debug("camera RTCP: send failed: %s", e)

    def _rtcp_loop(self) -> None:
        next_sr = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_sr:
                try:
                    self._send_rtcp(self.sender_report())
                except Exception:  # a failing clock must not end the reports for good
                    logger.exception("camera RTCP: sender report failed")
                next_sr = now + self.config.report_interval_s
            wait = max(0.0, min(0.1, next_sr - time.monotonic()))
            sock = self._rtcp_sock
            if sock is None:  # no UDP: sender reports for the taps only
                self._stop.wait(wait)
                continue
            try:
                ready, _, _ = select.select([sock], [], [], wait)
            except (OSError, ValueError):
                return
            if ready:
                self._drain_reports(sock)

    def _drain_reports(self, sock: socket.socket) -> None:
        for _ in range(64):
            try:
                data, addr = sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # ICMP port unreachable from a receiver that went away
                logger.debug("camera RTCP: recv: %s", e)
                continue
            if self._is_receiver_report(data):
                with self._lock:
                    fresh = time.monotonic() - self._last_rr >= self.config.receiver_timeout_s
                    self._last_rr = time.monotonic()
                    self._receiver = addr
                    if fresh:
                        self._force_key = True  # a new receiver starts at an IDR
                if fresh:
                    logger.info("camera RTP: a receiver at %s:%d reports", *addr)
                    self._send_rtcp(self.sender_report())  # its clock mapping at once

    def _is_receiver_report(self, data: bytes) -> bool:
        """A compound RTCP packet that starts with an RR (or an SR) naming this stream in a report block
        (or with no report block: a receiver before its first packet)."""
        if len(data) < 8 or data[0] >> 6 != 2 or data[1] not in (_RTCP_RR, _RTCP_SR):
            return False
        count = data[0] & 0x1F
        first = 8 if data[1] == _RTCP_RR else 28
        if count == 0:
            return True
        for k in range(count):
            at = first + 24 * k
            if len(data) >= at + 4 and struct.unpack_from("!I", data, at)[0] == self._ssrc:
                return True
        return False
