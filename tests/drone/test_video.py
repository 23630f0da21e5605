"""The RTP reader's parts without a network: packet parsing, H.264 reassembly, the clock offset."""

import math
import struct

import numpy as np
import pytest

from rephoto.drone.rtp import (
    ClockSync,
    RtpPacket,
    _annexb,
    _Assembler,
    is_rtp_uri,
    listen_address,
    parse_rtcp,
    parse_rtp,
)
from rephoto.drone.video import VehicleClock
from rephoto.errors import CameraError


def _rtp(seq: int, ts: int, payload: bytes, marker: bool = False, ssrc: int = 7, pt: int = 96) -> bytes:
    return struct.pack("!BBHII", 0x80, (0x80 if marker else 0) | pt, seq & 0xFFFF, ts & 0xFFFFFFFF, ssrc) + payload


def test_uris():
    assert is_rtp_uri("udp://127.0.0.1:5600") and is_rtp_uri("rtp://0.0.0.0:5600") and is_rtp_uri("5600")
    assert not is_rtp_uri("http://127.0.0.1:8554/stream.mjpg") and not is_rtp_uri("rtsp://cam/live")
    assert listen_address("udp://127.0.0.1:5600") == ("127.0.0.1", 5600)
    assert listen_address("5600") == ("0.0.0.0", 5600)
    assert listen_address("udp://:5602") == ("0.0.0.0", 5602)
    for bad in ("udp://127.0.0.1", "udp://host:99999", "udp://h:65535", "http://x:1"):
        with pytest.raises(CameraError):
            listen_address(bad)


def test_parse_rtp_takes_rtp_and_nothing_else():
    p = parse_rtp(_rtp(65535, 2**32 - 1, b"\x65abc", marker=True))
    assert p == RtpPacket(65535, 2**32 - 1, True, 96, 7, b"\x65abc")
    rng = np.random.default_rng(0)
    assert parse_rtp(b"") is None and parse_rtp(b"\x80" * 11) is None
    assert parse_rtp(b"\x40" + bytes(20)) is None  # version 1
    assert parse_rtp(_rtp(1, 1, b"")) is None  # no payload
    assert parse_rtp(bytes([0xA0]) + _rtp(1, 1, b"xy\x09")[1:]) is None  # padding longer than the payload
    assert parse_rtp(bytes([0x90]) + _rtp(1, 1, b"\x00\x01\xff\xff")[1:]) is None  # extension past the end
    assert parse_rtp(_rtp(1, 1, b"abc", pt=72)) is None  # RTCP (SR) on the RTP port
    for _ in range(500):  # random bytes: a packet or None, never an exception
        parse_rtp(rng.bytes(int(rng.integers(0, 64))))
        parse_rtcp(rng.bytes(int(rng.integers(0, 64))))


def test_parse_rtcp_sender_report_and_bye():
    ntp_hi, ntp_lo = 3_900_000_000, 2**31  # .5 s
    sr = struct.pack("!BBHIIIIII", 0x80, 200, 6, 42, ntp_hi, ntp_lo, 12345, 10, 1000)
    bye = struct.pack("!BBHI", 0x81, 203, 1, 42)
    reports, byes = parse_rtcp(sr + bye)
    assert len(reports) == 1 and byes == [42]
    r = reports[0]
    assert r.ssrc == 42 and r.rtp_timestamp == 12345 and r.ntp_s == pytest.approx(ntp_hi + 0.5)
    assert r.ntp_mid == ((ntp_hi & 0xFFFF) << 16 | ntp_lo >> 16)
    assert parse_rtcp(sr[:-4]) == ([], [])  # a length that lies
    assert parse_rtcp(b"\x80\xc8\xff\xff" + bytes(24)) == ([], [])


def _fu_a(nal: bytes, size: int) -> list[bytes]:
    body, out = nal[1:], []
    for k in range(0, len(body), size):
        fu = (0x80 if k == 0 else 0) | (0x40 if k + size >= len(body) else 0) | (nal[0] & 0x1F)
        out.append(bytes(((nal[0] & 0xE0) | 28, fu)) + body[k:k + size])
    return out


def _packets(first_seq: int, ts: int, payloads: list[bytes]) -> list[RtpPacket]:
    return [parse_rtp(_rtp(first_seq + k, ts, p, marker=k == len(payloads) - 1)) for k, p in enumerate(payloads)]


def test_assembler_reorders_fu_a_fragments_and_flags_losses():
    sps, idr, p1, p2 = b"\x67" + b"S" * 5, b"\x65" + bytes(range(200)), b"\x41" + b"P" * 50, b"\x41" + b"Q" * 50
    frame0 = _packets(100, 9000, [sps, *_fu_a(idr, 60)])
    s1 = frame0[-1].seq + 1
    frame1, frame2, frame3 = (_packets(s1 + k, 9000 * (k + 2), [p]) for k, p in enumerate((p1, p2, p1)))
    a = _Assembler(max_wait_s=0.1)
    order = [frame0[2], frame0[0], frame0[4], frame0[1], frame0[3]]  # shuffled
    outs = [a.push(p, now=0.0) for p in order]
    assert outs[:-1] == [[]] * 4
    (au,) = outs[-1]
    assert au.timestamp == 9000 and au.idr and not au.after_gap
    assert au.annexb == b"\x00\x00\x00\x01" + sps + b"\x00\x00\x00\x01" + idr
    assert a.push(frame0[0], now=0.0) == []  # a duplicate of a frame handed out
    assert a.push(frame1[0], now=0.0)[0].annexb == b"\x00\x00\x00\x01" + p1
    # frame 3 comes, frame 2 does not (yet): frame 3 waits for its missing predecessor's packets ...
    assert a.push(frame3[0], now=1.0) == [] and a.poll(1.05) == []
    # ... up to max_wait_s, then goes out marked after a gap (the decoder resumes at an IDR)
    (au3,) = a.poll(1.11)
    assert au3.timestamp == frame3[0].timestamp and au3.after_gap and not au3.idr
    assert a.push(frame2[0], now=1.2) == []  # too late now
    # a frame whose first fragment is lost for good is dropped; the next one is whole again
    frame4 = _packets(frame3[0].seq + 1, 45000, _fu_a(idr, 60))
    frame5 = _packets(frame4[-1].seq + 1, 54000, [p2])
    for p in frame4[1:]:
        assert a.push(p, now=2.0) == []
    (au5,) = a.push(frame5[0], now=2.2)
    assert au5.timestamp == 54000 and au5.after_gap and a.frames_lost == 1


def test_annexb_rejects_broken_fragments():
    idr = b"\x65" + bytes(100)
    frags = _fu_a(idr, 30)
    pk = [parse_rtp(_rtp(k, 0, f)) for k, f in enumerate(frags)]
    with pytest.raises(ValueError, match="without its start"):
        _annexb(pk[1:])
    with pytest.raises(ValueError, match="without their end"):
        _annexb(pk[:-1])
    with pytest.raises(ValueError, match="NAL unit type 29"):
        _annexb([parse_rtp(_rtp(0, 0, b"\x1d\x80abc"))])
    stap = b"\x18" + struct.pack("!H", 3) + b"\x67ab" + struct.pack("!H", 2) + b"\x68c"
    data, idr_flag = _annexb([parse_rtp(_rtp(0, 0, stap))])
    assert data == b"\x00\x00\x00\x01\x67ab\x00\x00\x00\x01\x68c" and not idr_flag
    with pytest.raises(ValueError, match="STAP-A"):
        _annexb([parse_rtp(_rtp(0, 0, b"\x18\x00\x09ab"))])


def test_clock_sync_takes_the_least_delayed_report_and_restarts_on_a_step():
    rng = np.random.default_rng(4)
    sync = ClockSync(window_s=60.0)
    assert math.isnan(sync.capture_time(1, 0))
    true_offset = 1234.5  # receiver clock − camera NTP
    for k in range(40):
        ntp = 3_900_000_000.0 + 0.5 * k
        delay = 0.002 + rng.exponential(0.02)  # queueing: one-sided
        sync.add_report(1, ntp, (1000 + 45_000 * k) & 0xFFFFFFFF, ntp + true_offset + delay)
    assert sync.offset_s == pytest.approx(true_offset + 0.002, abs=0.003)
    # an RTP timestamp 1 s after the last report, across a wrap: NTP + 1 s + the offset
    ts = (1000 + 45_000 * 39 + 90_000) & 0xFFFFFFFF
    assert sync.capture_time(1, ts) == pytest.approx(3_900_000_000.0 + 19.5 + 1.0 + true_offset + 0.002, abs=0.003)
    assert math.isnan(sync.capture_time(2, ts))  # another source
    sync.add_report(1, 3_900_000_020.0, 0, 3_900_000_020.0 + true_offset + 5.0)  # one report held 5 s
    assert sync.offset_s == pytest.approx(true_offset + 0.002, abs=0.003)
    for k in range(3):  # the camera's clock stepped back 10 s: three reports in a row say so
        ntp = 3_900_000_010.0 + 0.5 * k
        sync.add_report(1, ntp, 0, ntp + true_offset + 10.0 + 0.001)
    assert sync.offset_s == pytest.approx(true_offset + 10.001, abs=1e-6)
    sync.add_report(9, 3_900_000_000.0, 0, 3_900_000_000.0 + 2.0)  # a new source starts afresh
    assert sync.offset_s == pytest.approx(2.0)


class _Msg:
    def __init__(self, boot_ms: int, comp: int = 1) -> None:
        self.time_boot_ms, self._comp = boot_ms, comp

    def get_srcSystem(self) -> int:
        return 1

    def get_srcComponent(self) -> int:
        return self._comp


class _FakeDrone:
    target_system, target_component, time_scale = 1, 1, 1.0

    def __init__(self) -> None:
        self.listeners = []

    def add_listener(self, fn) -> None:
        self.listeners.append(fn)

    def remove_listener(self, fn) -> None:
        self.listeners.remove(fn)

    def hear(self, msg) -> None:
        for fn in self.listeners:
            fn("rx", msg)


def test_vehicle_clock_follows_the_least_delayed_telemetry():
    """A reading that arrives late (queueing, a busy receiving thread) does not pull the clock back;
    readings of another component (the camera's, stamped at capture) are ignored."""
    import time

    drone = _FakeDrone()
    clock = VehicleClock(drone, window_s=0.5)
    offset = 100.0 - time.monotonic()  # vehicle time = monotonic + offset, at rate 1
    drone.hear(_Msg(int((time.monotonic() + offset) * 1000)))
    time.sleep(0.02)
    drone.hear(_Msg(int((time.monotonic() + offset - 0.015) * 1000)))  # 15 ms late
    drone.hear(_Msg(int((time.monotonic() + offset + 5.0) * 1000), comp=100))  # not the autopilot
    err = clock() - (time.monotonic() + offset)
    assert -0.003 < err < 0.002, f"clock off by {err * 1000:.1f} ms"
    clock.close()
    assert drone.listeners == []
