"""Malformed MAVLink and HTTP input for the simulated vehicle and its camera, in bursts.

``mavlink_bursts(rnd)`` yields (kind, list of datagrams): random bytes, truncated and corrupted v1/v2
frames, frames with a valid CRC but absurd fields (NaN, inf, huge, negative, unknown command ids,
wrong target ids, parameter names that are not UTF-8), and floods. ``http_bursts(rnd)`` yields (kind,
raw request bytes): bad request lines, huge headers, bad ranges and queries, unknown paths.
``slowloris(host, port, n, hold_s)`` holds half-sent requests open, bounded in time. After each burst
the caller checks the vehicle still answers (``vehicle_answers``) and the camera still serves a frame
(``camera_serves``).
"""

from __future__ import annotations

import contextlib
import math
import random
import socket
import time
import urllib.request
from collections.abc import Iterator
from typing import Any

from rephoto.drone import link

MAVLINK_KINDS = ("random_bytes", "truncated", "corrupted", "absurd_values", "unknown_command", "wrong_target",
                 "bad_param_name", "any_message", "flood")
HTTP_KINDS = ("bad_request_line", "huge_header", "bad_range", "bad_query", "unknown_path", "binary_path",
              "many_headers", "bad_method")
ABSURD = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, -0.0)


class _Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def _encoder(system: int, mavlink1: bool = False) -> tuple[Any, _Sink]:
    d = link.mavlink_dialect()
    sink = _Sink()
    mav = d.MAVLink(sink, srcSystem=system, srcComponent=190)
    if mavlink1:
        mav.WIRE_PROTOCOL_VERSION = "1.0"
        mav.protocol_marker, mav.mavlink20 = 0xFE, False
    return mav, sink


def _valid_frames(rnd: random.Random, mavlink1: bool) -> list[bytes]:
    d = link.mavlink_dialect()
    mav, sink = _encoder(rnd.randrange(1, 255), mavlink1)
    mav.heartbeat_send(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 4)
    mav.command_long_send(1, 1, d.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
    mav.set_position_target_local_ned_send(0, 1, 1, d.MAV_FRAME_LOCAL_NED, link.TYPE_MASK_POSITION,
                                           1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0)
    mav.param_set_send(1, 1, b"WPNAV_SPEED", 100.0, d.MAV_PARAM_TYPE_REAL32)
    return sink.frames


def _absurd(rnd: random.Random, kind: str) -> list[bytes]:
    """Frames a parser accepts (valid CRC) with fields no vehicle should act on."""
    d = link.mavlink_dialect()
    mav, sink = _encoder(rnd.randrange(1, 255))
    x = lambda: rnd.choice(ABSURD)  # noqa: E731
    target = (rnd.choice([0, 2, 77, 255]), rnd.choice([0, 2, 255])) if kind == "wrong_target" else (1, 1)
    if kind in ("absurd_values", "wrong_target"):
        mav.command_long_send(*target, rnd.choice([d.MAV_CMD_DO_CHANGE_SPEED, d.MAV_CMD_CONDITION_YAW,
                                                   d.MAV_CMD_NAV_TAKEOFF, d.MAV_CMD_DO_REPOSITION,
                                                   d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAV_CMD_REQUEST_MESSAGE]),
                              rnd.randrange(256), x(), x(), x(), x(), x(), x(), x())
        mav.set_position_target_local_ned_send(0, *target, rnd.choice([0, 1, 7, 255]), rnd.randrange(65536),
                                               x(), x(), x(), x(), x(), x(), x(), x(), x(), x(), x())
        mav.set_position_target_global_int_send(0, *target, rnd.choice([0, 5, 6, 11]), rnd.randrange(65536),
                                                rnd.choice([-2**31, 2**31 - 1, 0]), rnd.choice([-2**31, 2**31 - 1]),
                                                x(), x(), x(), x(), x(), x(), x(), x(), x(), x())
        mav.command_int_send(*target, rnd.randrange(256), rnd.randrange(65536), 0, 0, x(), x(), x(), x(),
                             rnd.choice([-2**31, 2**31 - 1]), rnd.choice([-2**31, 2**31 - 1]), x())
        mav.param_request_read_send(*target, b"", rnd.choice([-1, -32768, 32767]))
        mav.message_interval_send(rnd.randrange(65536), rnd.choice([-1, -2**31, 2**31 - 1]))
        mav.request_data_stream_send(*target, rnd.randrange(256), rnd.randrange(65536), rnd.randrange(2))
        mav.mission_count_send(*target, rnd.choice([0, 65535]), rnd.randrange(256))
        mav.mission_request_int_send(*target, rnd.choice([0, 65535]), rnd.randrange(256))
        mav.set_mode_send(target[0], rnd.randrange(256), rnd.randrange(2**32))
    elif kind == "unknown_command":
        for _ in range(8):
            mav.command_long_send(1, 1, rnd.choice([0, 1, 999, 31000, 42424, 65535]), 0,
                                  x(), x(), x(), x(), x(), x(), x())
    elif kind == "bad_param_name":
        for _ in range(6):
            name = bytes(rnd.choice([0x80, 0xFF, 0xC0, 0x00, 0x41]) for _ in range(rnd.randrange(1, 17)))
            mav.param_set_send(1, 1, name, x(), rnd.randrange(256))
            mav.param_request_read_send(1, 1, name, -1)
    return sink.frames


_INT_RANGES = {f"{u}int{n}_t": ((0, 2**n - 1) if u else (-(2 ** (n - 1)), 2 ** (n - 1) - 1))
               for u in ("", "u") for n in (8, 16, 32, 64)}


def _field_value(rnd: random.Random, ftype: str, length: int) -> Any:
    """A value of MAVLink type ``ftype`` (an array of ``length`` when > 0), extremes more often than not."""
    if ftype == "char":
        pool = [0x00, 0x41, 0x80, 0xC3, 0xFF, rnd.randrange(256)]  # NUL, ASCII, never-UTF-8 bytes
        return bytes(rnd.choice(pool) for _ in range(rnd.randrange(length + 1)))

    def one() -> Any:
        if ftype in ("float", "double"):
            return rnd.choice([*ABSURD, rnd.uniform(-1e3, 1e3)])
        lo, hi = _INT_RANGES[ftype]
        return rnd.choice([lo, hi, 0, lo + 1, hi - 1, rnd.randint(lo, hi)])
    return [one() for _ in range(length)] if length else one()


def _any_message(rnd: random.Random, n: int) -> list[bytes]:
    """``n`` frames of message types drawn from the whole dialect, every field random or extreme, aimed
    at the vehicle (system 1) most of the time."""
    d = link.mavlink_dialect()
    mav, sink = _encoder(rnd.randrange(1, 255))
    classes = [d.mavlink_map[k] for k in sorted(d.mavlink_map)]
    for _ in range(n):
        cls = rnd.choice(classes)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        values = {f: _field_value(rnd, t, lengths[f]) for f, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)}
        for f in ("target_system", "target_component"):
            if f in values and rnd.random() < 0.8:
                values[f] = 1
        with contextlib.suppress(Exception):  # a value pymavlink cannot pack is no frame to send
            mav.send(cls(**values))
    return sink.frames


def mavlink_bursts(rnd: random.Random, flood: int = 2000) -> Iterator[tuple[str, list[bytes]]]:
    """One burst of each kind in MAVLINK_KINDS, drawn from ``rnd``."""
    yield "random_bytes", [rnd.choice([b"\xfd", b"\xfe", b""]) + rnd.randbytes(rnd.randrange(0, 300))
                           for _ in range(200)]
    frames = _valid_frames(rnd, False) + _valid_frames(rnd, True)
    yield "truncated", [f[: rnd.randrange(1, len(f))] for f in frames for _ in range(10)]
    corrupted = []
    for f in frames * 10:
        b = bytearray(f)
        for _ in range(rnd.randrange(1, 4)):
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
        corrupted.append(bytes(b))
    corrupted.append(b"".join(frames) * 50)  # many frames in one datagram
    yield "corrupted", corrupted
    for kind in ("absurd_values", "unknown_command", "wrong_target", "bad_param_name"):
        yield kind, [f for _ in range(5) for f in _absurd(rnd, kind)]
    yield "any_message", _any_message(rnd, 400)
    yield "flood", [frames[i % len(frames)] for i in range(flood)]


def send_burst(addr: tuple[str, int], datagrams: list[bytes]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i, g in enumerate(datagrams):
            with contextlib.suppress(OSError):  # e.g. a datagram over 65507 bytes
                s.sendto(g, addr)
            if i % 200 == 199:
                time.sleep(0.002)  # a flood, not a socket-buffer overflow test


def vehicle_answers(addr: tuple[str, int], timeout_s: float = 5.0) -> bool:
    """A fresh peer gets a HEARTBEAT and a COMMAND_ACK to a harmless command within ``timeout_s``."""
    d = link.mavlink_dialect()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.1)
        mav, sink = _encoder(254)
        parser = d.MAVLink(None)
        parser.robust_parsing = True
        seen: set[str] = set()
        end = time.monotonic() + timeout_s
        next_ask = 0.0
        while time.monotonic() < end and not {"HEARTBEAT", "COMMAND_ACK"} <= seen:
            if time.monotonic() >= next_ask:  # ask again every 0.25 s (a lost datagram is no failure)
                next_ask = time.monotonic() + 0.25
                mav.heartbeat_send(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 4)
                mav.command_long_send(1, 1, d.MAV_CMD_REQUEST_MESSAGE, 0, d.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                      0, 0, 0, 0, 0, 0)
                for f in sink.frames:
                    s.sendto(f, addr)
                sink.frames.clear()
            with contextlib.suppress(TimeoutError, OSError):
                data = s.recv(65535)
                seen |= {m.get_type() for m in parser.parse_buffer(data) or []}
        return {"HEARTBEAT", "COMMAND_ACK"} <= seen


# ---- HTTP ---------------------------------------------------------------------------------------


def http_bursts(rnd: random.Random) -> Iterator[tuple[str, list[bytes]]]:
    """Raw requests, a few of each kind in HTTP_KINDS."""
    def junk(n: int) -> bytes:
        return rnd.randbytes(n)

    yield "bad_request_line", [b"\r\n", b"GET\r\n\r\n", b"GET / HTTP/9.9\r\n\r\n", b"GARBAGE" + junk(40) + b"\r\n\r\n",
                               b"GET " + b"/" * 70000 + b" HTTP/1.1\r\n\r\n", b"GET /info HTTP/1.1 extra\r\n\r\n"]
    yield "huge_header", [b"GET /info HTTP/1.1\r\nX-Big: " + b"a" * 70000 + b"\r\n\r\n",
                          b"GET /info HTTP/1.1\r\nHost: " + junk(2000).replace(b"\n", b"") + b"\r\n\r\n"]
    yield "many_headers", [b"GET /info HTTP/1.1\r\n" + b"".join(b"X-%d: 1\r\n" % i for i in range(200)) + b"\r\n"]
    yield "bad_range", [b"GET /snapshot.jpg HTTP/1.1\r\nRange: " + r + b"\r\n\r\n"
                        for r in (b"bytes=abc", b"bytes=-1-2", b"bytes=99999999999999999999-", b"\xff\xfe")]
    yield "bad_query", [b"GET " + p + b" HTTP/1.1\r\n\r\n" for p in (
        b"/info?%ff%00=%zz", b"/snapshot.jpg?" + b"a=" * 5000, b"/stills/0.jpg?x=\x01",
        b"/info?fps=-1&fps=nan", b"/stills/99999999999999999999999.jpg", b"/stills/" + b"9" * 5000 + b".jpg",
        b"/stills/-1.jpg")]
    yield "unknown_path", [b"GET " + p + b" HTTP/1.1\r\n\r\n" for p in (
        b"/nope", b"/../../etc/passwd", b"//", b"/stills/", b"/stills/abc.jpg", b"*", b"http://x/info")]
    yield "binary_path", [b"GET /" + junk(30).replace(b" ", b"").replace(b"\n", b"") + b" HTTP/1.1\r\n\r\n"
                          for _ in range(4)]
    yield "bad_method", [m + b" /info HTTP/1.1\r\nContent-Length: 5\r\n\r\nhello" for m in (
        b"POST", b"DELETE", b"PUT", b"\x00\x01", b"X" * 300)]


def send_raw(host: str, port: int, request: bytes, timeout_s: float = 3.0) -> bytes:
    """Send one raw request, read what comes back (bounded in time and size)."""
    out = b""
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=timeout_s) as s:
        s.sendall(request)
        s.shutdown(socket.SHUT_WR)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and len(out) < 1 << 20:
            chunk = s.recv(65536)
            if not chunk:
                break
            out += chunk
    return out


@contextlib.contextmanager
def slowloris(host: str, port: int, n: int = 20) -> Iterator[list[socket.socket]]:
    """``n`` connections that sent half a request and wait; closed on exit."""
    socks: list[socket.socket] = []
    try:
        for i in range(n):
            s = socket.create_connection((host, port), timeout=2.0)
            s.sendall(b"GET /snapshot.jpg HTTP/1.1\r\nHost: x\r\nX-Slow-%d: " % i)
            socks.append(s)
        yield socks
    finally:
        for s in socks:
            s.close()


@contextlib.contextmanager
def stalled_streams(host: str, port: int, n: int = 5) -> Iterator[list[socket.socket]]:
    """``n`` MJPEG stream clients that never read (their socket buffers fill); closed on exit."""
    socks: list[socket.socket] = []
    try:
        for _ in range(n):
            s = socket.create_connection((host, port), timeout=2.0)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.sendall(b"GET /stream.mjpg HTTP/1.1\r\nHost: x\r\n\r\n")
            socks.append(s)
        yield socks
    finally:
        for s in socks:
            s.close()


def camera_serves(base_url: str, timeout_s: float = 5.0) -> bool:
    """The camera answers /snapshot.jpg with a JPEG within ``timeout_s``."""
    try:
        with urllib.request.urlopen(base_url + "/snapshot.jpg", timeout=timeout_s) as r:
            return r.status == 200 and r.read().startswith(b"\xff\xd8")
    except OSError:
        return False
