"""MAVLink frames in a byte stream, without decoding them: where one ends and which message it is.

A TCP link (the firmware's telemetry port) carries a stream, not datagrams; the fault proxies impair
whole frames, as a radio loses whole packets. ``Framer().feed(data)`` returns the complete frames
(MAVLink 1: 0xFE, MAVLink 2: 0xFD, signed or not) and keeps a partial one for the next call; bytes
before a start marker are dropped and counted. CRCs are left to the receiver.
"""

from __future__ import annotations

V1, V2 = 0xFE, 0xFD
_V1_OVERHEAD = 8  # STX, len, seq, sys, comp, msgid, 2 CRC
_V2_OVERHEAD = 12  # STX, len, incompat, compat, seq, sys, comp, 3 msgid, 2 CRC
_V2_SIGNATURE = 13
_V2_SIGNED = 0x01
MAX_BUFFER = 1 << 20  # a peer that never sends a start marker cannot grow the buffer past this


def frame_length(buf: bytes | bytearray) -> int | None:
    """The whole frame's length when ``buf`` starts with a frame header, None while the header is short."""
    if not buf:
        return None
    if buf[0] == V1:
        return buf[1] + _V1_OVERHEAD if len(buf) >= 2 else None
    if buf[0] == V2:
        if len(buf) < 3:
            return None
        return buf[1] + _V2_OVERHEAD + (_V2_SIGNATURE if buf[2] & _V2_SIGNED else 0)
    raise ValueError("not at a MAVLink start marker")


def msg_id(frame: bytes | bytearray) -> int | None:
    """The message id of a frame (HEARTBEAT is 0), None when it is too short to say."""
    if len(frame) >= 10 and frame[0] == V2:
        return int.from_bytes(frame[7:10], "little")
    if len(frame) >= 6 and frame[0] == V1:
        return frame[5]
    return None


class Framer:
    """Split one direction's byte stream into frames (see the module doc)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped = 0  # bytes that were not inside a frame

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out: list[bytes] = []
        while self._buf:
            start = _next_start(self._buf)
            if start:
                self.skipped += start
                del self._buf[:start]
            if not self._buf:
                break
            n = frame_length(self._buf)
            if n is None or len(self._buf) < n:
                break
            out.append(bytes(self._buf[:n]))
            del self._buf[:n]
        if len(self._buf) > MAX_BUFFER:
            self.skipped += len(self._buf)
            self._buf.clear()
        return out


def _next_start(buf: bytearray) -> int:
    """Index of the first start marker (len(buf) when there is none)."""
    hits = [i for i in (buf.find(V1), buf.find(V2)) if i >= 0]
    return min(hits) if hits else len(buf)


__all__ = ["Framer", "frame_length", "msg_id"]
