"""The mission's geofence on the vehicle, through the MAVLink fence protocol and the FENCE_* parameters.

``configure_fence(drone, min_ned=..., max_ned=..., alt_max_m=..., action="RTL")`` on ArduPilot Copter (and on
rephoto's simulated vehicle, which speaks the same protocol):

1. asks for the EKF origin (GPS_GLOBAL_ORIGIN, with MAV_CMD_REQUEST_MESSAGE, again until it comes: the
   firmware sets it some 15 s of simulated time after a cold start), since LOCAL_POSITION_NED is about it;
2. turns the NED box's four corners into latitude/longitude about that origin and uploads them as one
   inclusion polygon (MISSION_COUNT, MISSION_REQUEST_INT, MISSION_ITEM_INT with mission type FENCE,
   MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, MISSION_ACK); no box: an empty fence list;
3. downloads the list again (MISSION_REQUEST_LIST, MISSION_COUNT, MISSION_REQUEST_INT) and compares it;
4. sets and reads back ``FENCE_ALT_MAX`` (metres above home), ``FENCE_TYPE`` (1 altitude maximum, + 4 the
   polygon), ``FENCE_ACTION`` (from the mission's action: RTL 1 "RTL or land", LAND 2, HOLD 4 "brake or land")
   and, last, ``FENCE_ENABLE`` 1.

A MISSION_ACK with an error, a read-back that differs, or a FENCE_* parameter the vehicle does not have or
take is a :class:`~rephoto.errors.FenceRejected` with one line; LinkTimeout when the vehicle does not answer in
time. Every exchange is bounded. The firmware refuses, on its own, a GUIDED target outside the enabled fence
(docs/FIRMWARE.md).
"""

from __future__ import annotations

import logging
import math
import queue
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from rephoto.drone import link
from rephoto.errors import CommandRejected, ConfigError, FenceRejected, LinkTimeout

logger = logging.getLogger(__name__)

# ArduPilot's Location::offset scaling (LATLON_TO_M): metres per degree of latitude is this × 1e7
_EARTH_RADIUS_M = 6378100.0
FENCE_TYPE_ALT_MAX = 1
FENCE_TYPE_CIRCLE = 2
FENCE_TYPE_POLYGON = 4
# the mission's action on a breach -> FENCE_ACTION (Copter: 1 RTL or land, 2 always land, 4 brake or land)
FENCE_ACTIONS: dict[str, int] = {"RTL": 1, "LAND": 2, "HOLD": 4}


@dataclass(frozen=True, kw_only=True)
class GeoOrigin:
    """The vehicle's EKF origin: degrees and metres above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def latlon(self, north_m: float, east_m: float) -> tuple[float, float]:
        """(lat, lon) in degrees of the point ``north_m``, ``east_m`` from the origin (ArduPilot's offset)."""
        lat = self.lat_deg + math.degrees(north_m / _EARTH_RADIUS_M)
        scale = math.cos(math.radians((self.lat_deg + lat) / 2.0))
        return lat, self.lon_deg + math.degrees(east_m / (_EARTH_RADIUS_M * scale))


@dataclass(frozen=True, kw_only=True)
class FenceItem:
    """One fence list item as MISSION_ITEM_INT carries it (x/y: degrees × 1e7)."""

    seq: int
    command: int
    param1: float  # a polygon vertex: the polygon's vertex count
    x: int
    y: int


@dataclass(frozen=True, kw_only=True)
class FenceSettings:
    """The fence as read back from the vehicle after :func:`configure_fence`."""

    origin: GeoOrigin
    polygon: tuple[tuple[float, float], ...]  # the inclusion polygon's vertices, (lat, lon) degrees; () none
    alt_max_m: float
    fence_type: int
    action: int
    enabled: bool


def box_polygon(min_ned: Sequence[float], max_ned: Sequence[float], origin: GeoOrigin) -> list[tuple[float, float]]:
    """The horizontal NED box's corners (clockwise from south-west, seen from above) as (lat, lon) degrees."""
    n0, e0, n1, e1 = float(min_ned[0]), float(min_ned[1]), float(max_ned[0]), float(max_ned[1])
    if not all(math.isfinite(v) for v in (n0, e0, n1, e1)) or n0 >= n1 or e0 >= e1:
        raise ConfigError(f"fence box: min_ned {list(min_ned)} must be below max_ned {list(max_ned)}, finite")
    return [origin.latlon(n, e) for n, e in ((n0, e0), (n1, e0), (n1, e1), (n0, e1))]


def ekf_origin(drone: Any, timeout_s: float = 30.0) -> GeoOrigin:
    """GPS_GLOBAL_ORIGIN, asked for with MAV_CMD_REQUEST_MESSAGE again (every 2 s) until it comes or ``timeout_s``
    (wall) ends: LinkTimeout naming what is missing."""
    d = link.mavlink_dialect()
    deadline = time.monotonic() + timeout_s
    last: Exception | None = None
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise LinkTimeout(f"the vehicle at {drone.url} sent no GPS_GLOBAL_ORIGIN within {timeout_s:g} s (no EKF "
                              f"origin yet: no GPS fix?){f': {last}' if last else ''}")
        try:
            m = drone.request_message(d.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, timeout_s=min(2.0, remaining))
        except (LinkTimeout, CommandRejected) as e:  # not set yet: the firmware refuses or stays silent
            last = e
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
            continue
        return GeoOrigin(lat_deg=m.latitude * 1e-7, lon_deg=m.longitude * 1e-7, alt_m=m.altitude / 1000.0)


class _Inbox:
    """The MISSION_* messages of one mission type from the drone's vehicle, queued off its receive thread."""

    def __init__(self, drone: Any, mission_type: int) -> None:
        self.drone, self.mission_type = drone, mission_type
        self.q: queue.Queue[Any] = queue.Queue()

    def __call__(self, direction: str, msg: Any) -> None:
        if (direction == "rx" and msg.get_type().startswith("MISSION_")
                and msg.get_srcSystem() == self.drone.target_system
                and int(getattr(msg, "mission_type", 0)) == self.mission_type):
            self.q.put(msg)

    def __enter__(self) -> _Inbox:
        self.drone.add_listener(self)
        return self

    def __exit__(self, *exc: object) -> None:
        self.drone.remove_listener(self)

    def get(self, until: float) -> Any:
        try:
            return self.q.get(timeout=max(0.0, until - time.monotonic()))
        except queue.Empty:
            return None


def _result_name(result: int) -> str:
    return link.enum_name("MAV_MISSION_RESULT", result)


def upload_fence(drone: Any, items: Sequence[FenceItem], timeout_s: float = 10.0, resend_s: float = 1.0) -> None:
    """Upload ``items`` as the vehicle's fence list and wait for its MISSION_ACK (the count is sent again every
    ``resend_s`` until the vehicle asks for an item). FenceRejected when the ACK carries an error; LinkTimeout."""
    d = link.mavlink_dialect()
    ftype = int(d.MAV_MISSION_TYPE_FENCE)
    sysid, comp = drone.target_system, drone.target_component
    deadline = time.monotonic() + timeout_s
    asked = False
    with _Inbox(drone, ftype) as inbox:
        drone.send("mission_count_send", sysid, comp, len(items), ftype)
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise LinkTimeout(f"fence upload to {drone.url}: no MISSION_ACK within {timeout_s:g} s")
            msg = inbox.get(min(deadline, now + resend_s))
            if msg is None:
                if not asked:
                    drone.send("mission_count_send", sysid, comp, len(items), ftype)
                continue
            t = msg.get_type()
            if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                asked = True
                if not 0 <= msg.seq < len(items):
                    continue
                it = items[msg.seq]
                drone.send("mission_item_int_send", sysid, comp, it.seq, d.MAV_FRAME_GLOBAL, it.command, 0, 1,
                           it.param1, 0, 0, 0, it.x, it.y, 0.0, ftype)
            elif t == "MISSION_ACK":
                if msg.type != d.MAV_MISSION_ACCEPTED:
                    raise FenceRejected(f"the vehicle at {drone.url} refused the fence: MISSION_ACK "
                                        f"{_result_name(int(msg.type))}; nothing flew")
                if asked or not items:
                    return


def download_fence(drone: Any, timeout_s: float = 10.0, resend_s: float = 1.0) -> list[FenceItem]:
    """The vehicle's fence list (MISSION_REQUEST_LIST, then each item by MISSION_REQUEST_INT, asked again every
    ``resend_s``); LinkTimeout when it does not come within ``timeout_s``."""
    d = link.mavlink_dialect()
    ftype = int(d.MAV_MISSION_TYPE_FENCE)
    sysid, comp = drone.target_system, drone.target_component
    deadline = time.monotonic() + timeout_s
    count: int | None = None
    got: dict[int, FenceItem] = {}
    with _Inbox(drone, ftype) as inbox:
        while True:
            if count is not None and len(got) == count:
                drone.send("mission_ack_send", sysid, comp, d.MAV_MISSION_ACCEPTED, ftype)
                return [got[i] for i in range(count)]
            if time.monotonic() >= deadline:
                raise LinkTimeout(f"fence download from {drone.url}: incomplete after {timeout_s:g} s "
                                  f"({len(got)} of {count if count is not None else '?'} items)")
            if count is None:
                drone.send("mission_request_list_send", sysid, comp, ftype)
            else:
                drone.send("mission_request_int_send", sysid, comp, len(got), ftype)
            until = min(deadline, time.monotonic() + resend_s)
            while (msg := inbox.get(until)) is not None:
                t = msg.get_type()
                if t == "MISSION_COUNT" and count is None:
                    count = int(msg.count)
                    break
                if t == "MISSION_ITEM_INT" and count is not None and msg.seq == len(got):
                    got[msg.seq] = FenceItem(seq=int(msg.seq), command=int(msg.command), param1=float(msg.param1),
                                             x=int(msg.x), y=int(msg.y))
                    break
                if t == "MISSION_ACK" and msg.type != d.MAV_MISSION_ACCEPTED:
                    raise FenceRejected(f"fence download from {drone.url}: MISSION_ACK {_result_name(int(msg.type))}")


def polygon_items(polygon: Sequence[tuple[float, float]]) -> list[FenceItem]:
    """One inclusion polygon (vertices (lat, lon) degrees) as fence list items."""
    d = link.mavlink_dialect()
    cmd = int(d.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION)
    return [FenceItem(seq=i, command=cmd, param1=float(len(polygon)), x=round(lat * 1e7), y=round(lon * 1e7))
            for i, (lat, lon) in enumerate(polygon)]


def _set_confirmed(drone: Any, name: str, value: float, ptype: int, timeout_s: float) -> float:
    """Set ``name`` (echo-confirmed) and read it back; FenceRejected when the vehicle lacks or refuses it."""
    try:
        drone.set_param(name, value, ptype, timeout_s)
        got = float(drone.get_param(name, timeout_s))
    except CommandRejected as e:  # UnknownParameter too
        raise FenceRejected(f"fence: {e}; nothing flew") from None
    if not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-3):
        raise FenceRejected(f"fence: {name} set to {value:g} but reads back {got:g}; nothing flew")
    return got


def configure_fence(drone: Any, *, min_ned: Sequence[float] | None, max_ned: Sequence[float] | None,
                    alt_max_m: float, action: str = "RTL", timeout_s: float = 10.0,
                    origin_timeout_s: float = 30.0) -> FenceSettings:
    """Upload the NED box (``min_ned``/``max_ned``, None: no polygon) as an inclusion polygon about the vehicle's
    EKF origin, set the altitude limit ``alt_max_m`` (above home) and the breach ``action`` (RTL | LAND | HOLD),
    enable the fence and confirm all of it by reading it back (see the module's text)."""
    if not (math.isfinite(alt_max_m) and alt_max_m > 0):
        raise ConfigError(f"fence: the altitude limit must be a positive number of metres, got {alt_max_m!r}")
    act = FENCE_ACTIONS.get(str(action).upper())
    if act is None:
        raise ConfigError(f"fence: action must be one of {', '.join(FENCE_ACTIONS)}, got {action!r}")
    if (min_ned is None) != (max_ned is None):
        raise ConfigError("fence: give both min_ned and max_ned, or neither")
    d = link.mavlink_dialect()
    origin = ekf_origin(drone, origin_timeout_s)
    polygon = box_polygon(min_ned, max_ned, origin) if min_ned is not None and max_ned is not None else []
    items = polygon_items(polygon)
    upload_fence(drone, items, timeout_s)
    back = download_fence(drone, timeout_s)
    if [(i.command, int(i.param1), i.x, i.y) for i in back] != [(i.command, int(i.param1), i.x, i.y) for i in items]:
        raise FenceRejected(f"fence: the vehicle at {drone.url} reads back {len(back)} items that differ from the "
                            f"{len(items)} uploaded; nothing flew")
    real32, int8 = int(d.MAV_PARAM_TYPE_REAL32), int(d.MAV_PARAM_TYPE_INT8)
    ftype = FENCE_TYPE_ALT_MAX | (FENCE_TYPE_POLYGON if polygon else 0)
    alt = _set_confirmed(drone, "FENCE_ALT_MAX", float(alt_max_m), real32, timeout_s)
    _set_confirmed(drone, "FENCE_TYPE", ftype, int8, timeout_s)
    _set_confirmed(drone, "FENCE_ACTION", act, int8, timeout_s)
    _set_confirmed(drone, "FENCE_ENABLE", 1, int8, timeout_s)  # last: on only once the rest is in place
    settings = FenceSettings(origin=origin, polygon=tuple(polygon), alt_max_m=alt, fence_type=ftype, action=act,
                             enabled=True)
    logger.info("fence on %s: %d-vertex polygon, %.1f m ceiling, FENCE_ACTION %d", drone.url, len(polygon), alt, act)
    return settings


def mission_fence(drone: Any, safety: Any, timeout_s: float = 10.0) -> FenceSettings:
    """:func:`configure_fence` from a mission's ``safety`` section: its geofence box (None: no polygon), the
    lower of the box's top and ``max_altitude_m``, and its ``link_loss_action`` as the breach action."""
    fence = safety.geofence
    top = float(safety.max_altitude_m)
    if fence is not None:
        top = min(top, -float(fence.min_ned[2]))
    return configure_fence(drone, min_ned=None if fence is None else tuple(fence.min_ned),
                           max_ned=None if fence is None else tuple(fence.max_ned), alt_max_m=top,
                           action=safety.link_loss_action, timeout_s=timeout_s)


__all__ = ["FENCE_ACTIONS", "FenceItem", "FenceSettings", "GeoOrigin", "box_polygon", "configure_fence",
           "download_fence", "ekf_origin", "mission_fence", "polygon_items", "upload_fence"]
