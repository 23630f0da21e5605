"""A mission's ``safety`` section applied to a connected drone, for every flight that the pipeline flies.

``guard(drone, mission)`` wraps the drone in ``drone.safety.GuardedDrone`` with the mission's speed cap
and geofence, so that transit, the calibration moves, a capture flight and Stages 1–2 all go through
the same limits. ``take_off(drone, mission, altitude_m)`` sets the link-loss action on the vehicle, the
GUIDED, the speed cap, arms and climbs (refusing an altitude above ``max_altitude_m``). Nothing here
retries: a refused command raises, and the caller lands or lets the vehicle's failsafe act.
"""

from __future__ import annotations

import logging
from typing import Any

from rephoto.drone.safety import GuardedDrone, SafetyLimits
from rephoto.errors import ConfigError
from rephoto.mission import Mission

logger = logging.getLogger(__name__)


def limits_for(mission: Mission, base: SafetyLimits | None = None) -> SafetyLimits:
    """``base`` (default limits) capped by the mission's speed and geofence."""
    from dataclasses import replace

    base = base or SafetyLimits()
    fence = mission.safety.geofence
    box = {} if fence is None else {"fence_min_ned": tuple(fence.min_ned), "fence_max_ned": tuple(fence.max_ned)}
    return replace(base, max_speed_m_s=min(base.max_speed_m_s, mission.safety.max_speed_m_s), **box)


def guard(drone: Any, mission: Mission, base: SafetyLimits | None = None) -> GuardedDrone:
    """The drone behind the mission's limits (an already guarded drone is re-wrapped around its inner one)."""
    inner = drone.inner if isinstance(drone, GuardedDrone) else drone
    return GuardedDrone(inner, limits_for(mission, base))


def configure_vehicle(drone: Any, mission: Mission, timeout_s: float = 10.0) -> None:
    """Tell the vehicle the mission's link-loss action (ArduPilot FS_GCS_ENABLE, PX4 NAV_DLL_ACT)."""
    inner = drone.inner if isinstance(drone, GuardedDrone) else drone
    set_action = getattr(inner, "set_link_loss_action", None)
    if set_action is not None:
        set_action(mission.safety.link_loss_action, timeout_s=timeout_s)


def take_off(drone: Any, mission: Mission, altitude_m: float, timeout_s: float) -> None:
    """Link-loss action on the vehicle, GUIDED, the speed cap (after GUIDED, which resets it; it caps the
    climb too), arm, climb to ``altitude_m``."""
    if altitude_m > mission.safety.max_altitude_m:
        raise ConfigError(f"take-off altitude {altitude_m:g} m is above safety.max_altitude_m "
                          f"{mission.safety.max_altitude_m:g}")
    configure_vehicle(drone, mission)
    drone.set_mode("GUIDED")
    inner = drone.inner if isinstance(drone, GuardedDrone) else drone
    set_speed = getattr(inner, "set_speed", None)
    if set_speed is not None:
        cap = mission.safety.max_speed_m_s
        set_speed(cap, climb_m_s=cap, descent_m_s=cap)
    drone.arm()
    drone.takeoff(altitude_m, wait=True, timeout_s=timeout_s)


__all__ = ["configure_vehicle", "guard", "limits_for", "take_off"]
