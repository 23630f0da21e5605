"""MAVFTP (FILE_TRANSFER_PROTOCOL) on the simulated vehicle: it has no files, and says so at once.

Every request gets its reply, so that a ground station's FTP client (MAVProxy's ftp module, MAVSDK) stops
waiting: session resets and terminations are ACKed, opening, listing, reading or creating a file is NAKed with
FileNotFound, and anything else with UnknownCommand. The payload layout is MAVLink's FTP header: seq u16,
session u8, opcode u8, size u8, req_opcode u8, burst_complete u8, padding u8, offset u32, data[239].
"""

from __future__ import annotations

import struct

HEADER = struct.Struct("<HBBBBBBI")
PAYLOAD_LEN = 251

OP_NONE = 0
OP_TERMINATE_SESSION = 1
OP_RESET_SESSIONS = 2
OP_LIST_DIRECTORY = 3
OP_OPEN_FILE_RO = 4
OP_READ_FILE = 5
OP_CREATE_FILE = 6
OP_WRITE_FILE = 7
OP_REMOVE_FILE = 8
OP_CREATE_DIRECTORY = 9
OP_REMOVE_DIRECTORY = 10
OP_OPEN_FILE_WO = 11
OP_TRUNCATE_FILE = 12
OP_RENAME = 13
OP_CALC_FILE_CRC32 = 14
OP_BURST_READ_FILE = 15
OP_ACK = 128
OP_NAK = 129

ERR_FAIL = 1
ERR_UNKNOWN_COMMAND = 7
ERR_FILE_NOT_FOUND = 10

_FILE_OPS = {
    OP_LIST_DIRECTORY, OP_OPEN_FILE_RO, OP_READ_FILE, OP_CREATE_FILE, OP_WRITE_FILE, OP_REMOVE_FILE,
    OP_CREATE_DIRECTORY, OP_REMOVE_DIRECTORY, OP_OPEN_FILE_WO, OP_TRUNCATE_FILE, OP_RENAME, OP_CALC_FILE_CRC32,
    OP_BURST_READ_FILE,
}


def reply(payload: bytes | list[int]) -> list[int] | None:
    """The reply payload (251 bytes) to a request payload; None for a payload that is itself a reply or too short."""
    data = bytes(payload)
    if len(data) < HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, offset = HEADER.unpack_from(data)
    if opcode in (OP_ACK, OP_NAK, OP_NONE):
        return None
    if opcode in (OP_TERMINATE_SESSION, OP_RESET_SESSIONS):
        out, body = OP_ACK, b""
    else:
        out, body = OP_NAK, bytes([ERR_FILE_NOT_FOUND if opcode in _FILE_OPS else ERR_UNKNOWN_COMMAND])
    head = HEADER.pack((seq + 1) & 0xFFFF, session, out, len(body), opcode, 0, 0, offset)
    return list((head + body).ljust(PAYLOAD_LEN, b"\0"))
