"""AUTO mode: the vehicle flies the uploaded mission, item by item, as Copter does.

Item 0 is home (ArduPilot's convention), so a mission starts at item 1. NAV_TAKEOFF climbs (from the ground
too) to its altitude above home; NAV_WAYPOINT flies to its position (reached within its acceptance radius,
param2, or 1 m) and waits its hold time (param1, seconds); NAV_LAND and NAV_RETURN_TO_LAUNCH hand over to the
LAND and RTL modes (Copter lands inside AUTO; here the mode change shows in the HEARTBEAT); other items are
skipped. Each reached item is reported with MISSION_ITEM_REACHED and MISSION_CURRENT. At the end of the list
the vehicle holds where it is. Every target goes through the vehicle, so the speed limits and the fence hold.

The runner gets what it needs of the autopilot at construction (the vehicle, the mission server, the link's
encoder, the global-to-NED conversion): it does not import ``rephoto.sim.autopilot``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from rephoto.drone import link
from rephoto.errors import ConfigError
from rephoto.sim.mission_protocol import MissionItem, MissionServer
from rephoto.sim.vehicle import SEVERITY_INFO, SEVERITY_WARNING, Ack, Vehicle, VehicleState

# (MAV_FRAME, latitude °, longitude °, altitude m) -> NED point; ConfigError for a frame or value it refuses
GlobalToNed = Callable[[int, float, float, float], np.ndarray]

logger = logging.getLogger(__name__)


class MissionRunner:
    """Runs on the autopilot's loop thread; :meth:`tick` once per loop turn.

    ``mav``: the autopilot's MAVLink encoder (MISSION_ITEM_REACHED goes out on it); ``dialect``: the MAVLink
    dialect module; ``global_to_ned``: the autopilot's conversion of a waypoint's global position.
    """

    def __init__(self, vehicle: Vehicle, missions: MissionServer, mav: Any, dialect: Any,
                 global_to_ned: GlobalToNed) -> None:
        self._vehicle = vehicle
        self._missions = missions
        self._mav = mav
        self._d = dialect
        self._global_to_ned = global_to_ned
        self._active: int | None = None  # the item being flown
        self._target: np.ndarray | None = None
        self._hold_until: float | None = None

    @property
    def _items(self) -> list[MissionItem]:
        return self._missions.lists[self._d.MAV_MISSION_TYPE_MISSION]

    def start(self, first: int = 0) -> Ack:
        """Enter AUTO at item ``first`` (0: the first after home); refused when there is no mission to fly."""
        if len(self._items) < 2:
            return Ack("failed", "AUTO: no mission")
        self._missions.current_seq = min(max(1, first), len(self._items) - 1)
        self._active = None
        return self._vehicle.set_mode("AUTO")

    def tick(self, s: VehicleState) -> None:
        v = self._vehicle
        if v.mode != "AUTO":
            self._active = None
            return
        missions = self._missions
        seq = max(1, missions.current_seq)
        if seq >= len(self._items):
            return  # done: holding
        if self._active != seq:
            self._begin(seq, s)
        elif self._reached(s):
            self._mav.mission_item_reached_send(seq)
            v.say(SEVERITY_INFO, f"Reached command #{seq}")
            missions.current_seq = seq + 1
            missions.send_current()

    def _begin(self, seq: int, s: VehicleState) -> None:
        d = self._d
        v = self._vehicle
        it = self._items[seq]
        self._active, self._target, self._hold_until = seq, None, None
        try:
            if it.command == d.MAV_CMD_NAV_TAKEOFF:
                alt = max(it.z, 1.0)
                self._target = np.array([*s.est_position_ned[:2], float(s.home_ned[2]) - alt])
                ok = v.takeoff(alt, mode="AUTO") if s.landed else v.set_position_target(self._target, mode="AUTO")
            elif it.command == d.MAV_CMD_NAV_WAYPOINT:
                self._target = self._global_to_ned(it.frame, it.x, it.y, it.z)
                ok = v.set_position_target(self._target, mode="AUTO")
            elif it.command == d.MAV_CMD_NAV_LAND:
                ok = v.set_mode("LAND")
            elif it.command == d.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                ok = v.set_mode("RTL")
            else:
                v.say(SEVERITY_WARNING, f"Mission item {seq}: command {it.command} skipped")
                self._target = s.est_position_ned.copy()
                return
        except ConfigError as e:
            v.say(SEVERITY_WARNING, f"Mission item {seq}: {e}"[:50])
            self._target = s.est_position_ned.copy()
            return
        if not ok.ok:
            v.say(SEVERITY_WARNING, f"Mission item {seq}: {ok.reason}"[:50])
        v.say(SEVERITY_INFO, f"Mission: {seq} {link.enum_name('MAV_CMD', it.command).removeprefix('MAV_CMD_')}")

    def _reached(self, s: VehicleState) -> bool:
        if self._target is None:
            return False
        it = self._items[self._active or 0]
        if it.command == self._d.MAV_CMD_NAV_TAKEOFF:
            radius = 0.15  # the takeoff altitude itself
        else:
            radius = it.params[1] if it.command == self._d.MAV_CMD_NAV_WAYPOINT and it.params[1] > 0 else 1.0
        clamped = self._vehicle.fence.clamp(self._target)  # a target past the fence is reached at the fence
        close = math.dist(s.est_position_ned, clamped) < radius and float(np.linalg.norm(s.velocity_ned)) < 0.5
        if not close:
            return False
        if self._hold_until is None:
            hold = it.params[0] if it.command == self._d.MAV_CMD_NAV_WAYPOINT and it.params[0] > 0 else 0.0
            self._hold_until = s.time_s + hold
        return s.time_s >= self._hold_until
