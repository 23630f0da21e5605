"""RTP and RTCP on the wire (RFC 3550): RTP packets, RTCP sender reports and BYEs, the receiver report block,
and the wrapped sequence-number and timestamp arithmetic they share. Used by ``drone.rtp``."""

from __future__ import annotations

import struct
from dataclasses import dataclass

RTP_CLOCK_HZ = 90_000
NTP_UNIX_OFFSET_S = 2_208_988_800
RTCP_SR, RTCP_RR, RTCP_SDES, RTCP_BYE = 200, 201, 202, 203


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
        if pt == RTCP_SR and size >= 28:
            ssrc, hi, lo, rtp_ts = struct.unpack_from("!IIII", data, at + 4)
            reports.append(SenderReport(ssrc, hi + lo / 2**32, (hi & 0xFFFF) << 16 | lo >> 16, rtp_ts))
        elif pt == RTCP_BYE:
            byes += [struct.unpack_from("!I", data, at + 4 + 4 * k)[0] for k in range(b0 & 0x1F) if 8 + 4 * k <= size]
        at += size
    return reports, byes


def signed32(x: int) -> int:
    """A 32-bit wrapped difference as a signed integer."""
    x &= 0xFFFFFFFF
    return x - (1 << 32) if x >= 1 << 31 else x


def signed16(x: int) -> int:
    x &= 0xFFFF
    return x - (1 << 16) if x >= 1 << 15 else x



class ReceiverStats:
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
        delta = signed16(seq - self.max_seq)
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

