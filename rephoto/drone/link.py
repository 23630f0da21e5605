"""The MAVLink link: the only module that imports pymavlink.

pymavlink is imported lazily, inside :func:`mavutil` / :func:`mavlink_dialect`, after setting
``MAVLINK20=1`` (MAVLink 2, ardupilotmega dialect). Importing this module has no side effects.

Two kinds of endpoint live here:
- :func:`connect` wraps ``mavutil.mavlink_connection`` for a ground station (the drone client); it
  works with any pymavlink URL (``udpout:``, ``udpin:``, ``tcp:``, serial devices).
- :class:`UdpServerLink` is the vehicle side of a ``udpin:`` URL (the simulated autopilot): it keeps
  one parser per peer, so garbage from one sender cannot corrupt another's stream, and it sends to
  every peer that has sent at least one valid MAVLink packet (as a ``udpin:`` end learns its peer
  from the first packet it receives, the ground station sends first).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from rephoto.errors import ConfigError, LinkError

logger = logging.getLogger(__name__)

# SET_POSITION_TARGET_LOCAL_NED type masks (POSITION_TARGET_TYPEMASK bits set = field ignored).
TYPE_MASK_VELOCITY = 0x0DC7  # vx, vy, vz only
TYPE_MASK_VELOCITY_YAW_RATE = 0x05C7  # vx, vy, vz + yaw rate
TYPE_MASK_POSITION = 0x0DF8  # x, y, z only
TYPE_MASK_POSITION_YAW = 0x09F8  # x, y, z + yaw
# Individual ignore bits.
IGNORE_POSITION = 0x0007
IGNORE_VELOCITY = 0x0038
IGNORE_ACCEL = 0x01C0
FORCE_SET = 0x0200
IGNORE_YAW = 0x0400
IGNORE_YAW_RATE = 0x0800

# ArduPilot Copter flight-mode numbers (HEARTBEAT.custom_mode).
COPTER_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "BRAKE": 17,
}
COPTER_MODE_NAMES: dict[int, str] = {v: k for k, v in COPTER_MODES.items()}

# What the vehicle does when the ground station's HEARTBEAT stops (the link-loss failsafe), per autopilot.
LINK_LOSS_ACTIONS = ("RTL", "LAND", "HOLD")
# ArduPilot Copter FS_GCS_ENABLE: 0 off, 1 RTL, 3 SmartRTL or RTL, 4 SmartRTL or Land, 5 Land, 6 DO_LAND_START or
# RTL, 7 Brake or Land. Copter has no plain "hold" action: 7 enters BRAKE (stops and holds position until a mode
# change) and lands only where BRAKE is unavailable (no position estimate). Copter's default is 0 (off).
ARDUPILOT_FS_GCS_ENABLE: dict[str, int] = {"RTL": 1, "LAND": 5, "HOLD": 7}
# PX4 NAV_DLL_ACT: 0 off, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Lockdown.
PX4_NAV_DLL_ACT: dict[str, int] = {"HOLD": 1, "RTL": 2, "LAND": 3}

# Component ids used here (MAV_COMPONENT).
COMP_AUTOPILOT = 1
COMP_CAMERA = 100
COMP_GIMBAL = 154
COMP_MISSIONPLANNER = 190

UDP_MAX_PACKET = 65535


@contextlib.contextmanager
def _mavlink2_env() -> Iterator[None]:
    """Select MAVLink 2 + ardupilotmega for pymavlink's import, then restore the environment.

    pymavlink reads ``MAVLINK20`` / ``MAVLINK_DIALECT`` when ``mavutil`` is first imported (and sets
    ``MAVLINK_DIALECT`` itself); restoring them afterwards keeps the process environment, and so
    child processes, unchanged.
    """
    saved = {k: os.environ.get(k) for k in ("MAVLINK20", "MAVLINK_DIALECT")}
    os.environ["MAVLINK20"] = "1"
    os.environ["MAVLINK_DIALECT"] = "ardupilotmega"
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def mavutil() -> ModuleType:
    """The ``pymavlink.mavutil`` module, imported with MAVLink 2 and the ardupilotmega dialect."""
    with _mavlink2_env():
        from pymavlink import mavutil as _mavutil

    if _mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported elsewhere before, as MAVLink 1
        with _mavlink2_env():
            _mavutil.set_dialect("ardupilotmega")
    return _mavutil


def mavlink_dialect() -> ModuleType:
    """The MAVLink 2 ardupilotmega dialect module (message classes and enum constants)."""
    with _mavlink2_env():
        from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


@dataclass(frozen=True)
class UdpUrl:
    """A parsed ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` URL."""

    mode: str  # "udpin" or "udpout"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_udp_url(url: str) -> UdpUrl:
    """Parse ``udpin:``/``udpout:``/``udp:`` (= udpin, as in pymavlink) URLs; ConfigError otherwise."""
    scheme, _, rest = url.partition(":")
    host, _, port_text = rest.rpartition(":")
    if scheme not in ("udpin", "udpout", "udp") or not host or not port_text.isdigit():
        raise ConfigError(f"MAVLink URL: expected udpin:HOST:PORT or udpout:HOST:PORT, got {url!r}")
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise ConfigError(f"MAVLink URL: port out of range in {url!r}")
    return UdpUrl("udpin" if scheme in ("udp", "udpin") else "udpout", host, port)


def peer_url(url: str) -> str:
    """The URL the other end uses: ``udpin:H:P`` <-> ``udpout:H:P`` (0.0.0.0 becomes 127.0.0.1)."""
    u = parse_udp_url(url)
    host = "127.0.0.1" if u.host in ("0.0.0.0", "") else u.host
    return f"{'udpout' if u.mode == 'udpin' else 'udpin'}:{host}:{u.port}"


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago (bind to 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def connect(
    url: str, source_system: int = 255, source_component: int = COMP_MISSIONPLANNER, timeout_s: float = 10.0
) -> Any:
    """Open a ground-station connection (``mavutil.mavlink_connection``); LinkError if it cannot open.

    Opening does not wait for the vehicle: the caller sends a HEARTBEAT first (needed for a
    ``udpout:`` end to be learnt by the vehicle's ``udpin:`` end) and waits for one back.
    ``timeout_s`` bounds TCP connection attempts.
    """
    mu = mavutil()
    kwargs: dict[str, Any] = {
        "source_system": source_system,
        "source_component": source_component,
        "robust_parsing": True,
        "autoreconnect": False,
    }
    if url.startswith("tcp:"):
        kwargs["retries"] = max(1, int(timeout_s))
    try:
        conn = mu.mavlink_connection(url, **kwargs)
    except (OSError, ValueError, TypeError) as e:
        raise LinkError(f"cannot open MAVLink URL {url!r}: {e}") from e
    if url.startswith("tcp:"):
        _note_tcp_close(conn)
    return conn


def _note_tcp_close(conn: Any) -> None:
    """A TCP connection whose peer closes sets ``conn.peer_closed`` instead of pymavlink's print on every
    read after it (and, without autoreconnect, nothing else): the client ends its waits with a LinkError."""
    conn.peer_closed = False

    def closed() -> None:
        if not conn.peer_closed:
            logger.warning("the vehicle closed the TCP connection %s", getattr(conn, "address", ""))
        conn.peer_closed = True

    conn.handle_eof = closed
    conn.handle_disconnect = closed


def peer_closed(conn: Any) -> bool:
    """Whether the vehicle closed this connection (TCP only; a datagram link cannot tell)."""
    return bool(getattr(conn, "peer_closed", False))


def mode_string(heartbeat: Any) -> str:
    """Flight-mode name from a HEARTBEAT (ArduPilot or PX4), e.g. ``"GUIDED"``."""
    return str(mavutil().mode_string_v10(heartbeat))


def mode_request(autopilot: int, mav_type: int, name: str) -> tuple[tuple[float, float, float], str]:
    """MAV_CMD_DO_SET_MODE (param1, param2, param3) selecting mode ``name``, and the mode's name as
    :func:`mode_string` will report it once active.

    ArduPilot: (CUSTOM_MODE_ENABLED, mode number, 0). PX4: (base mode, main mode, sub mode); the
    ArduPilot names GUIDED and BRAKE map to PX4 OFFBOARD and LOITER. ConfigError for an unknown name.
    """
    mu = mavutil()
    d = mavlink_dialect()
    name = name.upper()
    if autopilot == d.MAV_AUTOPILOT_PX4:
        px4 = dict(mu.px4_map)
        px4_name = {"GUIDED": "OFFBOARD", "BRAKE": "LOITER"}.get(name, name)
        if px4_name not in px4:
            raise ConfigError(f"flight mode: {name!r} is not a PX4 mode ({', '.join(sorted(px4))})")
        base, main, sub = px4[px4_name]
        return (float(base), float(main), float(sub)), px4_name
    mapping = mu.mode_mapping_byname(mav_type) or COPTER_MODES
    if name not in mapping:
        raise ConfigError(f"flight mode: {name!r} is not a mode of this vehicle ({', '.join(sorted(mapping))})")
    return (float(d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(mapping[name]), 0.0), name


def link_loss_param(autopilot: int, action: str) -> tuple[str, int, int]:
    """(parameter name, value, MAV_PARAM_TYPE) that makes ``autopilot`` take ``action`` (RTL | LAND | HOLD)
    when the ground station's HEARTBEAT is lost. ConfigError for another action; LinkError for an autopilot
    that is neither ArduPilot nor PX4 (its failsafe must be set by hand)."""
    d = mavlink_dialect()
    name = str(action).upper()
    if name not in LINK_LOSS_ACTIONS:
        raise ConfigError(f"link-loss action: expected one of {', '.join(LINK_LOSS_ACTIONS)}, got {action!r}")
    if autopilot == d.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "FS_GCS_ENABLE", ARDUPILOT_FS_GCS_ENABLE[name], int(d.MAV_PARAM_TYPE_INT8)
    if autopilot == d.MAV_AUTOPILOT_PX4:
        return "NAV_DLL_ACT", PX4_NAV_DLL_ACT[name], int(d.MAV_PARAM_TYPE_INT32)
    raise LinkError(f"link-loss action: the vehicle's autopilot is {enum_name('MAV_AUTOPILOT', autopilot)}, not "
                    "ArduPilot or PX4; set its GCS-loss failsafe by hand")


def _int_format(param_type: int) -> str | None:
    d = mavlink_dialect()
    signed = (d.MAV_PARAM_TYPE_INT8, d.MAV_PARAM_TYPE_INT16, d.MAV_PARAM_TYPE_INT32)
    unsigned = (d.MAV_PARAM_TYPE_UINT8, d.MAV_PARAM_TYPE_UINT16, d.MAV_PARAM_TYPE_UINT32)
    return "<i" if param_type in signed else ("<I" if param_type in unsigned else None)


def param_encode(autopilot: int, value: float, param_type: int) -> float:
    """PARAM_SET's ``param_value`` for ``value``: ArduPilot casts integers to float; PX4 copies an integer's
    bytes into the float field (MAVLink's "bytewise" parameter encoding)."""
    fmt = _int_format(param_type)
    if autopilot == mavlink_dialect().MAV_AUTOPILOT_PX4 and fmt is not None:
        return float(struct.unpack("<f", struct.pack(fmt, int(value)))[0])
    return float(value)


def param_decode(autopilot: int, raw: float, param_type: int) -> float:
    """The value a PARAM_VALUE carries (the inverse of :func:`param_encode`)."""
    fmt = _int_format(param_type)
    if autopilot == mavlink_dialect().MAV_AUTOPILOT_PX4 and fmt is not None:
        return float(struct.unpack(fmt, struct.pack("<f", raw))[0])
    return float(raw)


def enum_name(enum: str, value: int) -> str:
    """Symbolic name of an enum value, e.g. ``enum_name("MAV_RESULT", 4) == "MAV_RESULT_FAILED"``."""
    entry = mavlink_dialect().enums.get(enum, {}).get(int(value))
    return entry.name if entry is not None else f"{enum}({value})"


def text_field(value: Any) -> str:
    """A MAVLink char[] or uint8[] field as a Python string (NULs stripped)."""
    if isinstance(value, bytes | bytearray):
        value = value.decode("utf-8", "replace")
    elif isinstance(value, list | tuple):
        value = bytes(int(v) & 0xFF for v in value).decode("utf-8", "replace")
    return str(value).split("\x00", 1)[0]


class _PeerSink:
    """File-like target of the server's MAVLink encoder: writes each packet to every known peer."""

    def __init__(self, server: UdpServerLink) -> None:
        self._server = server

    def write(self, buf: bytes) -> None:
        self._server._send_raw(bytes(buf))


class UdpServerLink:
    """Vehicle end of a ``udpin:HOST:PORT`` URL: bound UDP socket, per-peer parsing, send to all peers.

    ``mav`` is a pymavlink encoder: ``link.mav.heartbeat_send(...)`` sends to every peer. Not
    thread-safe: use it from one thread.
    """

    def __init__(self, url: str, system_id: int = 1, component_id: int = COMP_AUTOPILOT, max_peers: int = 8,
                 signing_key: bytes | None = None):
        u = parse_udp_url(url)
        if u.mode != "udpin":
            raise ConfigError(f"vehicle MAVLink URL must be udpin:HOST:PORT, got {url!r}")
        d = mavlink_dialect()
        self._d = d
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with contextlib.suppress(OSError):  # room for bursts (the kernel caps it at rmem_max)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            self._sock.bind((u.host, u.port))
        except OSError as e:
            self._sock.close()
            raise LinkError(f"cannot listen on {url}: {e}") from e
        self._sock.setblocking(False)
        host, port = self._sock.getsockname()[:2]
        self.url = f"udpin:{host}:{port}"
        self._system_id = system_id
        self._signing_key = signing_key
        self.mav = self.encoder(component_id)
        self._parsers: dict[tuple[str, int], Any] = {}
        self._peers: list[tuple[str, int]] = []
        self._max_peers = max_peers
        self.bad_packets = 0
        self.packets_in = 0
        self._rejected = 0

    def encoder(self, component_id: int) -> Any:
        """A pymavlink encoder that sends as ``component_id`` of this system to every peer (signed when the
        link signs), e.g. a camera component beside the autopilot on the same socket."""
        mav = self._d.MAVLink(_PeerSink(self), srcSystem=self._system_id, srcComponent=component_id)
        if self._signing_key is not None:
            from rephoto.drone import signing

            signing.sign(mav, self._signing_key)
        return mav

    @property
    def rejected_unsigned(self) -> int:
        """Packets dropped because signing is on and they were unsigned or wrongly signed."""
        return self._rejected

    @property
    def peers(self) -> list[tuple[str, int]]:
        return list(self._peers)

    def _parser(self, addr: tuple[str, int]) -> Any:
        p = self._parsers.get(addr)
        if p is None:
            if len(self._parsers) >= 4 * self._max_peers:  # bound memory against spoofed senders
                self._parsers.pop(next(iter(self._parsers)))
            p = self._d.MAVLink(None, srcSystem=0, srcComponent=0)
            p.robust_parsing = True
            if self._signing_key is not None:
                from rephoto.drone import signing

                signing.verify(p, self._signing_key)
            self._parsers[addr] = p
        return p

    def recv(self, timeout_s: float = 0.0) -> list[tuple[Any, tuple[str, int]]]:
        """Every message that arrives within ``timeout_s`` (0: only what is queued), with its sender.

        Malformed bytes never raise: they are counted in ``bad_packets`` and dropped.
        """
        out: list[tuple[Any, tuple[str, int]]] = []
        try:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return out
        if not ready:
            return out
        for _ in range(256):  # drain what is queued, bounded
            try:
                data, addr = self._sock.recvfrom(UDP_MAX_PACKET)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:  # e.g. ICMP port unreachable reported on the next recvfrom
                logger.debug("udp recv: %s", e)
                continue
            self.packets_in += 1
            out.extend((m, addr) for m in self._parse(data, addr))
        return out

    def _parse(self, data: bytes, addr: tuple[str, int]) -> list[Any]:
        parser = self._parser(addr)
        try:
            msgs = parser.parse_buffer(data) or []
        except (self._d.MAVError, ValueError, TypeError, IndexError, KeyError, OverflowError) as e:
            self.bad_packets += 1
            logger.debug("dropped malformed packet from %s: %s", addr, e)
            self._parsers.pop(addr, None)
            return []
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN_"):  # unknown ids: no CRC check
                self.bad_packets += 1
                if "signature" in str(getattr(m, "reason", "")).lower():
                    self._rejected += 1
                continue
            good.append(m)
        if good and addr not in self._peers:
            if len(self._peers) >= self._max_peers:
                self._peers.pop(0)
            self._peers.append(addr)
            logger.info("MAVLink peer %s:%d", *addr)
        return good

    def _send_raw(self, buf: bytes) -> None:
        for addr in self._peers:
            try:
                self._sock.sendto(buf, addr)
            except OSError as e:  # peer gone (ECONNREFUSED) or buffer full: drop, as UDP does
                logger.debug("udp send to %s: %s", addr, e)

    def close(self) -> None:
        self._sock.close()
