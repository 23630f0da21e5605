"""H.264 over RTP/UDP (RFC 3550, RFC 6184) read as a drone's companion camera sends it: packets, RTCP
sender reports, the clock offset (:class:`ClockSync`), access units, PyAV decoding and
:class:`RtpStream`, the reader that keeps the newest frame with its exposure time. ``drone.video`` is
the facade the pipeline opens streams through (see its docstring for how exposure times are found)."""

from __future__ import annotations

import collections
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
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from rephoto.drone.camera import LatestFrameReader, StampedFrame
from rephoto.errors import CameraError

logger = logging.getLogger(__name__)

RTP_CLOCK_HZ = 90_000
NTP_UNIX_OFFSET_S = 2_208_988_800
RTP_SCHEMES = ("udp", "rtp")
_RTCP_SR, _RTCP_RR, _RTCP_SDES, _RTCP_BYE = 200, 201, 202, 203
_NAL_IDR, _NAL_SPS, _NAL_STAP_A, _NAL_FU_A = 5, 7, 24, 28
_MAX_DATAGRAM = 65535
_MAX_HELD_FRAMES = 8  # incomplete frames kept for late (reordered) packets
_MAX_FRAME_BYTES = 16 << 20
_POLL_S = 0.05
_RESTART_TICKS = 5 * RTP_CLOCK_HZ  # timestamps this far back: the camera restarted its stream
_MAX_NEWER = 3  # newer frames with their markers in: the oldest held will not complete
_SOURCE_GONE_S = 2.0  # nothing from the stream's SSRC this long (wall s): another source may take over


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


# ---- RTP and RTCP -------------------------------------------------------------------------------


@dataclass(frozen=True)
class RtpPacket:
    seq: int
    timestamp: int
    marker: bool
    payload_type: int
    ssrc: int
    payload: bytes


def parse_rtp(data: bytes) -> RtpPacket | None:
    """An RTP packet (RFC 3550 5.1) or None when ``data`` is not one."""
    if len(data) < 12 or data[0] >> 6 != 2:
        return None
    b0, b1, seq, ts, ssrc = struct.unpack_from("!BBHII", data)
    off, end = 12 + 4 * (b0 & 0x0F), len(data)
    if b0 & 0x10:  # header extension
        if end < off + 4:
            return None
        off += 4 + 4 * struct.unpack_from("!H", data, off + 2)[0]
    if b0 & 0x20:  # padding
        pad = data[-1]
        if pad == 0 or pad > end - off:
            return None
        end -= pad
    pt = b1 & 0x7F
    if off >= end or 72 <= pt <= 76:  # empty, or RTCP multiplexed on the RTP port
        return None
    return RtpPacket(seq, ts, bool(b1 & 0x80), pt, ssrc, bytes(data[off:end]))


@dataclass(frozen=True)
class SenderReport:
    ssrc: int
    ntp_s: float  # the sender's wall clock, NTP seconds (since 1900)
    ntp_mid: int  # the middle 32 bits of its NTP timestamp (LSR of a receiver report)
    rtp_timestamp: int


def parse_rtcp(data: bytes) -> tuple[list[SenderReport], list[int]]:
    """The sender reports and BYE'd SSRCs in a compound RTCP packet; ([], []) for anything malformed."""
    reports: list[SenderReport] = []
    byes: list[int] = []
    at = 0
    while at + 4 <= len(data):
        b0, pt, words = struct.unpack_from("!BBH", data, at)
        size = 4 * (words + 1)
        if b0 >> 6 != 2 or at + size > len(data):
            return [], []
        if pt == _RTCP_SR and size >= 28:
            ssrc, hi, lo, rtp_ts = struct.unpack_from("!IIII", data, at + 4)
            reports.append(SenderReport(ssrc, hi + lo / 2**32, (hi & 0xFFFF) << 16 | lo >> 16, rtp_ts))
        elif pt == _RTCP_BYE:
            byes += [struct.unpack_from("!I", data, at + 4 + 4 * k)[0] for k in range(b0 & 0x1F) if 8 + 4 * k <= size]
        at += size
    return reports, byes


def _int32(x: int) -> int:
    """A 32-bit wrapped difference as a signed integer."""
    x &= 0xFFFFFFFF
    return x - (1 << 32) if x >= 1 << 31 else x


def _int16(x: int) -> int:
    x &= 0xFFFF
    return x - (1 << 16) if x >= 1 << 15 else x


class ClockSync:
    """RTP timestamps -> a receiver clock, from RTCP sender reports (see the module doc).

    ``add_report(ssrc, ntp_s, rtp_ts, local_s)`` with ``local_s`` the receiver clock when the report
    arrived; ``capture_time(ssrc, rtp_ts)`` the receiver-clock time of an RTP timestamp (NaN before
    the first report). The offset is the minimum of (local − NTP) over reports of the last
    ``window_s`` (receiver clock): clocks drift (50 ppm is 3 ms a minute), so old reports age out. A
    new SSRC, or ``jump_reports`` reports in a row more than ``max_jump_s`` off the minimum (the
    camera's clock was stepped), starts afresh. Thread-safe; one may outlive a stream (pass it to
    the next ``RtpStream``) so that a later watch starts with a settled offset.
    """

    def __init__(self, *, window_s: float = 60.0, max_jump_s: float = 1.0, jump_reports: int = 3) -> None:
        self.window_s = float(window_s)
        self.max_jump_s = float(max_jump_s)
        self.jump_reports = int(jump_reports)
        self._lock = threading.Lock()
        self._ssrc: int | None = None
        self._samples: collections.deque[tuple[float, float]] = collections.deque()  # (local, local − ntp)
        self._latest: tuple[float, int] | None = None  # (ntp, rtp) of the newest report
        self._outliers = 0
        self.reports = 0

    def add_report(self, ssrc: int, ntp_s: float, rtp_ts: int, local_s: float) -> None:
        if not (math.isfinite(ntp_s) and math.isfinite(local_s)):
            return
        offset = local_s - ntp_s
        with self._lock:
            if ssrc != self._ssrc:
                self._reset(ssrc)
            best = min((o for _, o in self._samples), default=offset)
            if offset - best > self.max_jump_s or offset < best - self.max_jump_s:
                self._outliers += 1
                if offset > best and self._outliers < self.jump_reports:
                    return  # one report held up for a second is not a clock step
                logger.info("video clock: the camera's clock stepped by %.3f s; offset estimate restarted",
                            best - offset)
                self._reset(ssrc)
            else:
                self._outliers = 0
            self._samples.append((local_s, offset))
            while self._samples and self._samples[0][0] < local_s - self.window_s:
                self._samples.popleft()
            self._latest = (ntp_s, rtp_ts)
            self.reports += 1

    def _reset(self, ssrc: int) -> None:
        self._ssrc = ssrc
        self._samples.clear()
        self._latest = None
        self._outliers = 0

    @property
    def offset_s(self) -> float:
        """Receiver clock minus the camera's NTP clock (NaN before the first report)."""
        with self._lock:
            return min((o for _, o in self._samples), default=math.nan)

    def camera_time(self, ssrc: int, rtp_ts: int) -> float:
        """The camera's NTP time of an RTP timestamp (from the latest report; NaN before one)."""
        with self._lock:
            if ssrc != self._ssrc or self._latest is None:
                return math.nan
            ntp, rtp = self._latest
        return ntp + _int32(rtp_ts - rtp) / RTP_CLOCK_HZ

    def capture_time(self, ssrc: int, rtp_ts: int) -> float:
        return self.camera_time(ssrc, rtp_ts) + self.offset_s


# ---- H.264 over RTP -----------------------------------------------------------------------------


@dataclass(frozen=True)
class AccessUnit:
    """One frame's NAL units as an Annex-B byte stream, its RTP timestamp and what it holds."""

    timestamp: int
    annexb: bytes
    idr: bool
    after_gap: bool  # packets or frames before it were lost: decode only from an IDR


class _Assembler:
    """RTP packets of one stream -> complete access units, in timestamp order.

    A frame is complete once its marker packet has come and every sequence number from the one after
    the previous frame's marker to its own. Packets may come out of order: the oldest frame held is
    waited for up to ``max_wait_s`` after its first packet came (or until ``_MAX_NEWER`` newer frames
    have their markers); then, if what came is whole from its lowest sequence number (a lost frame
    before it, say), it is handed out marked ``after_gap``; else it is lost. A packet for a frame
    already handed out or given up is dropped.
    """

    def __init__(self, max_wait_s: float = 0.1) -> None:
        self.max_wait_s = max_wait_s
        self._frames: dict[int, dict[int, RtpPacket]] = {}  # timestamp -> seq -> packet
        self._arrived: dict[int, float] = {}  # timestamp -> when its first packet came
        self._last_ts: int | None = None
        self._last_marker_seq: int | None = None
        self._lost_since = False
        self.frames_lost = 0
        self.unsupported = 0

    def push(self, pkt: RtpPacket, now: float) -> list[AccessUnit]:
        if self._last_ts is not None and _int32(pkt.timestamp - self._last_ts) < -_RESTART_TICKS:
            logger.info("rtp: timestamps went back %.1f s: the camera restarted its stream",
                        -_int32(pkt.timestamp - self._last_ts) / RTP_CLOCK_HZ)
            self._frames.clear()
            self._arrived.clear()
            self._last_ts = self._last_marker_seq = None
            self._lost_since = True
        if self._last_ts is not None and _int32(pkt.timestamp - self._last_ts) <= 0:
            return []  # late: that frame was handed out or given up
        self._frames.setdefault(pkt.timestamp, {})[pkt.seq] = pkt
        self._arrived.setdefault(pkt.timestamp, now)
        while len(self._frames) > _MAX_HELD_FRAMES:
            self._drop(self._order()[0])
        return self.poll(now)

    def poll(self, now: float) -> list[AccessUnit]:
        """The frames that can be handed out now, oldest first."""
        out: list[AccessUnit] = []
        while self._frames:
            order = self._order()
            ts = order[0]
            run = self._run(ts, strict=True)
            if run is None:
                newer = sum(1 for t in order[1:] if any(p.marker for p in self._frames[t].values()))
                if now - self._arrived[ts] < self.max_wait_s and newer < _MAX_NEWER:
                    break  # wait for late packets
                run = self._run(ts, strict=False)
                if run is None:
                    self._drop(ts)
                    continue
            au = self._emit(ts, run)
            if au is not None:
                out.append(au)
        return out

    def _order(self) -> list[int]:
        ref = next(iter(self._frames))
        return sorted(self._frames, key=lambda t: _int32(t - ref))

    def _run(self, ts: int, *, strict: bool) -> list[RtpPacket] | None:
        """The frame's packets in order if it is whole: from the one after the previous marker (strict,
        when that one is known), else from its lowest sequence number, to its marker."""
        frame = self._frames[ts]
        marker = next((p for p in frame.values() if p.marker), None)
        if marker is None:
            return None
        if strict and self._last_marker_seq is not None:
            first = (self._last_marker_seq + 1) & 0xFFFF
        else:
            first = min(frame, key=lambda q: _int16(q - marker.seq))
        n = _int16(marker.seq - first) + 1
        if n <= 0 or any(((first + k) & 0xFFFF) not in frame for k in range(n)):
            return None
        return [frame[(first + k) & 0xFFFF] for k in range(n)]

    def _drop(self, ts: int) -> None:
        self._frames.pop(ts, None)
        self._arrived.pop(ts, None)
        self._last_ts = ts
        self._last_marker_seq = None  # the next frame starts wherever its packets start
        self.frames_lost += 1
        self._lost_since = True

    def _emit(self, ts: int, packets: list[RtpPacket]) -> AccessUnit | None:
        del self._frames[ts]
        del self._arrived[ts]
        first = packets[0].seq
        gap = self._lost_since or (self._last_marker_seq is not None and first != (self._last_marker_seq + 1) & 0xFFFF)
        self._lost_since = False
        self._last_ts, self._last_marker_seq = ts, packets[-1].seq
        try:
            annexb, idr = _annexb(packets)
        except ValueError as e:
            logger.debug("rtp: dropped a frame: %s", e)
            self.unsupported += 1
            self.frames_lost += 1
            self._lost_since = True
            return None
        return AccessUnit(ts, annexb, idr, gap)


def _annexb(packets: list[RtpPacket]) -> tuple[bytes, bool]:
    """RFC 6184 payloads (mode 1) -> (Annex-B stream, holds an IDR). ValueError for a broken frame."""
    out: list[bytes] = []
    idr = False
    in_fu = False
    size = 0
    for p in packets:
        data = p.payload
        kind = data[0] & 0x1F
        if data[0] & 0x80:
            raise ValueError("forbidden_zero_bit set")
        if 1 <= kind <= 23:
            nals = [data]
        elif kind == _NAL_STAP_A:
            nals, at = [], 1
            while at + 2 <= len(data):
                n = struct.unpack_from("!H", data, at)[0]
                if n == 0 or at + 2 + n > len(data):
                    raise ValueError("broken STAP-A")
                nals.append(data[at + 2:at + 2 + n])
                at += 2 + n
        elif kind == _NAL_FU_A:
            if len(data) < 3:
                raise ValueError("short FU-A")
            fu = data[1]
            if fu & 0x80:
                out.append(b"\x00\x00\x00\x01" + bytes(((data[0] & 0xE0) | (fu & 0x1F),)))
                idr |= fu & 0x1F == _NAL_IDR
                in_fu = True
            elif not in_fu:
                raise ValueError("FU-A fragment without its start")
            out.append(data[2:])
            size += len(data)
            in_fu = not fu & 0x40
            continue
        else:
            raise ValueError(f"NAL unit type {kind} (packetization mode 1 has 1-23, 24, 28)")
        if in_fu:
            raise ValueError("FU-A fragments without their end")
        for nal in nals:
            idr |= nal[0] & 0x1F == _NAL_IDR
            out.append(b"\x00\x00\x00\x01" + nal)
            size += len(nal)
        if size > _MAX_FRAME_BYTES:
            raise ValueError("frame too large")
    if in_fu:
        raise ValueError("FU-A fragments without their end")
    return b"".join(out), idr


class _Decoder:
    """H.264 access units -> uint8 H×W×3 RGB, with PyAV; from an IDR after a gap or an error."""

    def __init__(self) -> None:
        import av

        self._av = av
        self._ctx = av.CodecContext.create("h264", "r")
        self._ctx.thread_count = 1  # frame threading would hold frames back
        self._need_key = True
        self.errors = 0
        self.skipped = 0

    def restart(self) -> None:
        """A new source: its stream starts at its next IDR."""
        self._need_key = True

    def decode(self, au: AccessUnit) -> list[np.ndarray]:
        if au.after_gap:
            self._need_key = True
        if self._need_key and not au.idr:
            self.skipped += 1
            return []
        try:
            frames = self._ctx.decode(self._av.Packet(au.annexb))
            out = [f.to_ndarray(format="rgb24") for f in frames]
        except (self._av.FFmpegError, ValueError) as e:
            self.errors += 1
            self._need_key = True
            logger.debug("rtp: undecodable frame %d: %s", au.timestamp, e)
            return []
        self._need_key = False
        return out


# ---- the reader ---------------------------------------------------------------------------------


class _ReceiverStats:
    """What a receiver report says about one source (RFC 3550 6.4.1, A.3)."""

    def __init__(self) -> None:
        self.received = 0
        self.base: int | None = None
        self.max_seq = 0
        self.cycles = 0
        self._expected_prior = 0
        self._received_prior = 0

    def update(self, seq: int) -> None:
        self.received += 1
        if self.base is None:
            self.base, self.max_seq = seq, seq
            return
        delta = _int16(seq - self.max_seq)
        if delta > 0:
            if seq < self.max_seq:
                self.cycles += 1 << 16
            self.max_seq = seq

    def block(self, ssrc: int, lsr: int, dlsr: int) -> bytes:
        if self.base is None:
            return b""
        ext = self.cycles + self.max_seq
        expected = ext - self.base + 1
        lost = max(0, min(expected - self.received, 0x7FFFFF))
        exp_i, rec_i = expected - self._expected_prior, self.received - self._received_prior
        self._expected_prior, self._received_prior = expected, self.received
        fraction = 0 if exp_i <= 0 or exp_i <= rec_i else min(255, ((exp_i - rec_i) << 8) // exp_i)
        return struct.pack("!IIIIII", ssrc, fraction << 24 | lost, ext & 0xFFFFFFFF, 0, lsr, dlsr)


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
        self._assembler = _Assembler()
        self._stats = _ReceiverStats()
        self._decoder: _Decoder | None = None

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
        self._decoder = _Decoder()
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
            self._assembler, self._stats = _Assembler(), _ReceiverStats()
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
        rr = struct.pack("!BBHI", 0x80 | (1 if block else 0), _RTCP_RR, 1 + len(block) // 4, self._own_ssrc) + block
        cname = f"rephoto@{socket.gethostname()}".encode()[:255]
        chunk = struct.pack("!I", self._own_ssrc) + bytes((1, len(cname))) + cname + b"\x00"
        chunk += b"\x00" * (-len(chunk) % 4)
        sdes = struct.pack("!BBH", 0x81, _RTCP_SDES, len(chunk) // 4) + chunk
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
