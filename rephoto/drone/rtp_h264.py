"""H.264 over RTP (RFC 6184): the packets of one stream into complete access units in timestamp
order (:class:`Assembler`), their NAL units as an Annex-B byte stream (:func:`to_annexb`), and PyAV decoding
(:class:`Decoder`). Used by ``drone.rtp``."""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass

import numpy as np

from rephoto.drone.rtp_packets import RTP_CLOCK_HZ, RtpPacket, signed16, signed32

logger = logging.getLogger(__name__)

_NAL_IDR, _NAL_SPS, _NAL_STAP_A, _NAL_FU_A = 5, 7, 24, 28
_MAX_HELD_FRAMES = 8  # incomplete frames kept for late (reordered) packets
_MAX_FRAME_BYTES = 16 << 20
_RESTART_TICKS = 5 * RTP_CLOCK_HZ  # timestamps this far back: the camera restarted its stream
_MAX_NEWER = 3  # newer frames with their markers in: the oldest held will not complete


@dataclass(frozen=True)
class AccessUnit:
    """One frame's NAL units as an Annex-B byte stream, its RTP timestamp and what it holds."""

    timestamp: int
    annexb: bytes
    idr: bool
    after_gap: bool  # packets or frames before it were lost: decode only from an IDR


class Assembler:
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
        if self._last_ts is not None and signed32(pkt.timestamp - self._last_ts) < -_RESTART_TICKS:
            logger.info("rtp: timestamps went back %.1f s: the camera restarted its stream",
                        -signed32(pkt.timestamp - self._last_ts) / RTP_CLOCK_HZ)
            self._frames.clear()
            self._arrived.clear()
            self._last_ts = self._last_marker_seq = None
            self._lost_since = True
        if self._last_ts is not None and signed32(pkt.timestamp - self._last_ts) <= 0:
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
        return sorted(self._frames, key=lambda t: signed32(t - ref))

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
            first = min(frame, key=lambda q: signed16(q - marker.seq))
        n = signed16(marker.seq - first) + 1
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
            annexb, idr = to_annexb(packets)
        except ValueError as e:
            logger.debug("rtp: dropped a frame: %s", e)
            self.unsupported += 1
            self.frames_lost += 1
            self._lost_since = True
            return None
        return AccessUnit(ts, annexb, idr, gap)


def to_annexb(packets: list[RtpPacket]) -> tuple[bytes, bool]:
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


class Decoder:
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
