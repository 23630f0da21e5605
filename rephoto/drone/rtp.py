"""H.264 over RTP/UDP (RFC 3550, RFC 6184) read as a drone's companion camera sends it: packets, RTCP
sender reports, the clock offset (:class:`ClockSync`), access units, PyAV decoding and
:class:`RtpStream`, the reader that keeps the newest frame with its exposure time. ``drone.video`` is
the facade the pipeline opens streams through (see its docstring for how exposure times are found).

The parts live beside it and are re-exported here: the wire formats in ``drone.rtp_packets``, the clock
offset in ``drone.rtp_clock``, access units and decoding in ``drone.rtp_h264``."""

from __future__ import annotations

import contextlib
import logging
import math
import random
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from urllib.parse import urlsplit

from rephoto.drone.camera import LatestFrameReader, StampedFrame
from rephoto.drone.rtp_clock import ClockSync
from rephoto.drone.rtp_h264 import AccessUnit, Assembler, Decoder, to_annexb
from rephoto.drone.rtp_packets import (
    NTP_UNIX_OFFSET_S,
    RTCP_RR,
    RTCP_SDES,
    RTP_CLOCK_HZ,
    ReceiverStats,
    RtpPacket,
    SenderReport,
    parse_rtcp,
    parse_rtp,
)
from rephoto.errors import CameraError

__all__ = [
    "NTP_UNIX_OFFSET_S", "RTP_CLOCK_HZ", "RTP_SCHEMES", "AccessUnit", "ClockSync", "RtpPacket", "RtpStream",
    "SenderReport", "is_rtp_uri", "listen_address", "parse_rtcp", "parse_rtp",
]

logger = logging.getLogger(__name__)

RTP_SCHEMES = ("udp", "rtp")
_MAX_DATAGRAM = 65535
_POLL_S = 0.05
_SOURCE_GONE_S = 2.0  # nothing from the stream's SSRC this long (wall s): another source may take over
_Assembler, _annexb = Assembler, to_annexb  # their names before they moved to drone.rtp_h264


def is_rtp_uri(uri: str) -> bool:
    """Whether ``uri`` names an RTP/UDP stream this module reads (``udp://``, ``rtp://`` or a bare port)."""
    uri = uri.strip()
    return uri.isdigit() or urlsplit(uri).scheme.lower() in RTP_SCHEMES


def listen_address(uri: str) -> tuple[str, int]:
    """(host, port) to listen on for an RTP URI: ``udp://HOST:PORT``, ``rtp://HOST:PORT`` or ``PORT``
    (any address). CameraError for anything else."""
    uri = uri.strip()
    if uri.isdigit():
        host, port = "0.0.0.0", int(uri)
    else:
        parts = urlsplit(uri)
        try:
            port = parts.port
        except ValueError:
            port = None
        if parts.scheme.lower() not in RTP_SCHEMES or port is None:
            raise CameraError(f"video stream {uri!r}: not an RTP/UDP URI (udp://HOST:PORT, rtp://HOST:PORT or PORT)")
        host = parts.hostname or "0.0.0.0"
    if not 0 < port < 65535:
        raise CameraError(f"video stream {uri!r}: port {port} out of range (RTCP uses the port + 1)")
    return host, port


# ---- the reader ---------------------------------------------------------------------------------


class RtpStream(LatestFrameReader):
    """A reader of an H.264 RTP/UDP stream that always hands out the newest frame (see the module doc).

    ``uri``: where to listen (``udp://HOST:PORT``, ``rtp://HOST:PORT`` or ``PORT``; RTCP on PORT + 1).
    ``clock``: the timebase of capture times (default ``time.monotonic``; the pipeline passes
    :func:`vehicle_clock`). ``sync``: a :class:`ClockSync` to keep the offset across streams.
    ``start()`` waits up to ``timeout_s`` for the first decoded frame (and the first sender report);
    ``read`` / ``read_stamped`` as ``MjpegStream``'s (receive times are ``time.monotonic()``).
    CameraError on timeouts.
    """

    def __init__(self, uri: str, *, timeout_s: float = 10.0, clock: Callable[[], float] = time.monotonic,
                 sync: ClockSync | None = None, report_interval_s: float = 0.5) -> None:
        self.uri = uri
        self.timeout_s = float(timeout_s)
        self.report_interval_s = float(report_interval_s)
        self.clock = clock
        self.sync = sync if sync is not None else ClockSync()
        self._cond = threading.Condition()
        self._frame: StampedFrame | None = None
        self._count = 0
        self._garbage = 0
        self._last_error = "no RTP packet received yet"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rtp: socket.socket | None = None
        self._rtcp: socket.socket | None = None
        self._ssrc: int | None = None
        self._ssrc_seen = -math.inf
        self._sender: tuple[str, int] | None = None  # where sender reports come from: receiver reports go there
        self._last_sr: tuple[int, float] | None = None  # (LSR, time.monotonic() when it came)
        self._own_ssrc = random.getrandbits(32) or 1
        self._assembler = Assembler()
        self._stats = ReceiverStats()
        self._decoder: Decoder | None = None

    # ---- counters ----------------------------------------------------------------------------

    @property
    def frames_received(self) -> int:
        with self._cond:
            return self._count

    @property
    def packets_dropped(self) -> int:
        """Datagrams dropped as not belonging to the stream (not RTP, another SSRC, a bad payload)."""
        with self._cond:
            return self._garbage

    def stats(self) -> dict[str, int]:
        dec = self._decoder
        with self._cond:
            return {"frames": self._count, "garbage": self._garbage, "frames_lost": self._assembler.frames_lost,
                    "decode_errors": dec.errors if dec else 0, "skipped_to_idr": dec.skipped if dec else 0,
                    "sender_reports": self.sync.reports}

    # ---- life cycle --------------------------------------------------------------------------

    def start(self) -> None:
        """Listen and wait for the first frame. CameraError naming the URI if none comes in time."""
        if self._thread is not None:
            return
        self._open()
        self._decoder = Decoder()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"rtp-{self.uri}", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.timeout_s
        try:
            self.read(timeout_s=self.timeout_s)
        except CameraError:
            self.close()
            raise
        while self.sync.reports == 0 and time.monotonic() < deadline and not self._stop.is_set():
            time.sleep(0.01)  # the first sender report: until then frames carry no capture time
        if self.sync.reports == 0:
            logger.warning("video stream %s: no RTCP sender report within %.1f s: frames carry no capture time",
                           self.uri, self.timeout_s)

    def _open(self) -> None:
        host, port = listen_address(self.uri)
        socks = []
        try:
            for p in (port, port + 1):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                with contextlib.suppress(OSError):
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # an IDR arrives in a burst
                try:
                    s.bind((host, p))
                except OSError as e:
                    if e.errno != 99:  # EADDRNOTAVAIL: the URI names the ground station's address elsewhere
                        raise
                    s.bind(("0.0.0.0", p))
                s.setblocking(False)
        except OSError as e:
            for s in socks:
                s.close()
            raise CameraError(f"video stream {self.uri}: cannot listen on UDP {host}:{port}/{port + 1}: {e}") from e
        self._rtp, self._rtcp = socks

    def close(self, timeout_s: float | None = None) -> None:
        """Stop the reader thread (bounded join) and free the ports."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(self.timeout_s if timeout_s is None else timeout_s)
            if self._thread.is_alive():
                logger.warning("video reader for %s did not stop in time", self.uri)
        self._thread = None
        self._close_transport()

    def _close_transport(self) -> None:
        for s in (self._rtp, self._rtcp):
            if s is not None:
                s.close()
        self._rtp = self._rtcp = None

    @property
    def _source(self) -> str:
        return f"video stream {self.uri}"

    # ---- reader thread -----------------------------------------------------------------------

    def _run(self) -> None:
        next_rr = time.monotonic()
        while not self._stop.is_set():
            rtp, rtcp = self._rtp, self._rtcp
            if rtp is None or rtcp is None:
                return
            try:
                ready, _, _ = select.select([rtcp, rtp], [], [], _POLL_S)
            except (OSError, ValueError):  # closed under us
                return
            if rtcp in ready:  # first: a sender report's arrival time is the measurement
                self._drain(rtcp, self._on_rtcp)
            if rtp in ready:
                self._drain(rtp, self._on_rtp)
            self._decode(self._assembler.poll(time.monotonic()))  # frames whose late packets waited long enough
            if time.monotonic() >= next_rr:
                self._send_receiver_report()
                next_rr = time.monotonic() + self.report_interval_s

    def _drain(self, sock: socket.socket, handle: Callable[[bytes, tuple[str, int]], None]) -> None:
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # ICMP unreachable after a receiver report to a camera that went away
                logger.debug("video stream %s: recv: %s", self.uri, e)
                return
            try:
                handle(data, addr)
            except Exception:  # one bad datagram must never end the reader
                logger.exception("video stream %s: a datagram broke the reader; dropped", self.uri)
                self._garbage_in("a datagram the reader could not handle")

    def _garbage_in(self, why: str) -> None:
        with self._cond:
            self._garbage += 1
        self._note_error(why)

    def _ours(self, ssrc: int) -> bool:
        """Whether ``ssrc`` is the stream's source: the first one heard, or a new one once it is gone
        (a camera that restarted picks a new SSRC)."""
        now = time.monotonic()
        if ssrc != self._ssrc:
            if self._ssrc is not None and now - self._ssrc_seen < _SOURCE_GONE_S:
                return False
            if self._ssrc is not None:
                logger.info("video stream %s: source %08x gone, now %08x", self.uri, self._ssrc, ssrc)
            self._ssrc, self._sender, self._last_sr = ssrc, None, None
            self._assembler, self._stats = Assembler(), ReceiverStats()
            if self._decoder is not None:
                self._decoder.restart()
        self._ssrc_seen = now
        return True

    def _on_rtcp(self, data: bytes, addr: tuple[str, int]) -> None:
        local = float(self.clock())
        reports, byes = parse_rtcp(data)
        if not reports and not byes:
            self._garbage_in("dropped a datagram that is not RTCP")
            return
        for sr in reports:
            if not self._ours(sr.ssrc):
                continue
            first = self._sender is None
            self._sender = addr
            self._last_sr = (sr.ntp_mid, time.monotonic())
            self.sync.add_report(sr.ssrc, sr.ntp_s, sr.rtp_timestamp, local)
            if first:  # tell an on-demand camera at once that someone listens
                self._send_receiver_report()
        if self._ssrc in byes:
            self._note_error("the camera said BYE")

    def _on_rtp(self, data: bytes, addr: tuple[str, int]) -> None:
        pkt = parse_rtp(data)
        if pkt is None or not 96 <= pkt.payload_type <= 127:
            self._garbage_in("dropped a datagram that is not H.264 RTP")
            return
        if not self._ours(pkt.ssrc):
            self._garbage_in(f"dropped a packet of another source (SSRC {pkt.ssrc:08x})")
            return
        self._stats.update(pkt.seq)
        self._decode(self._assembler.push(pkt, time.monotonic()))

    def _decode(self, units: list[AccessUnit]) -> None:
        """Decode and publish complete frames (receive time: when the frame became whole)."""
        received = time.monotonic()
        assert self._decoder is not None
        for au in units:
            frames = self._decoder.decode(au)
            if not frames:
                self._note_error("waiting for a decodable key frame")
                continue
            capture = self.sync.capture_time(self._ssrc or 0, au.timestamp)
            with self._cond:
                for rgb in frames:
                    self._frame = StampedFrame(rgb, received, capture, self._count, au.timestamp)
                    self._count += 1
                self._cond.notify_all()

    def _send_receiver_report(self) -> None:
        sender, ssrc = self._sender, self._ssrc
        if sender is None or ssrc is None:
            return
        lsr, dlsr = 0, 0
        if self._last_sr is not None:
            lsr = self._last_sr[0]
            dlsr = min(0xFFFFFFFF, int((time.monotonic() - self._last_sr[1]) * 65536))
        block = self._stats.block(ssrc, lsr, dlsr)
        rr = struct.pack("!BBHI", 0x80 | (1 if block else 0), RTCP_RR, 1 + len(block) // 4, self._own_ssrc) + block
        cname = f"rephoto@{socket.gethostname()}".encode()[:255]
        chunk = struct.pack("!I", self._own_ssrc) + bytes((1, len(cname))) + cname + b"\x00"
        chunk += b"\x00" * (-len(chunk) % 4)
        sdes = struct.pack("!BBH", 0x81, RTCP_SDES, len(chunk) // 4) + chunk
        self._send_rtcp_packet(rr + sdes, sender)

    def _send_rtcp_packet(self, data: bytes, to: tuple[str, int]) -> None:
        """RTCP back to the camera: over UDP to where its sender reports come from."""
        sock = self._rtcp
        if sock is None:
            return
        try:
            sock.sendto(data, to)
        except OSError as e:
            logger.debug("video stream %s: receiver report: %s", self.uri, e)

    def _note_error(self, message: str) -> None:
        with self._cond:
            if message != self._last_error:
                logger.debug("video stream %s: %s", self.uri, message)
            self._last_error = message
