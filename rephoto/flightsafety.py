"""A mission's ``safety`` section applied to a connected drone, for every flight that the pipeline flies.

``guard(drone, mission)`` wraps the drone in ``drone.limits.GuardedDrone`` with the mission's speed cap,
geofence and altitude limit, so that transit, the calibration moves, a capture flight and Stages 1–2
all go through the same limits. ``take_off(drone, mission, altitude_m)`` checks the climb against the
altitude limit and the fence, sets the link-loss failsafe and the geofence on the vehicle
(``configure_vehicle``), GUIDED, the speed cap, arms and climbs. Nothing here retries: a refused command raises,
and the caller lands (``land``) or lets the vehicle's failsafe act.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from rephoto.drone.failsafe import LinkLossSettings
from rephoto.drone.fence import FenceSettings, mission_fence
from rephoto.drone.limits import GuardedDrone, SafetyLimits
from rephoto.errors import ConfigError, RephotoError
from rephoto.mission import Mission

logger = logging.getLogger(__name__)


# where a mission gives no geofence (simulator sites: the vehicle keeps the site's box), the client's box
# still caps the altitude; horizontally and downwards it reaches this far
_OPEN_M = 1.0e4


def limits_for(mission: Mission, base: SafetyLimits | None = None) -> SafetyLimits:
    """``base`` (default limits) capped by the mission's speed, its geofence and ``max_altitude_m`` (the
    box's top face is the lower of the fence's top and the altitude limit)."""
    from dataclasses import replace

    base = base or SafetyLimits()
    fence = mission.safety.geofence
    lo = np.array(fence.min_ned if fence is not None else (-_OPEN_M, -_OPEN_M, -_OPEN_M), float)
    hi = np.array(fence.max_ned if fence is not None else (_OPEN_M, _OPEN_M, _OPEN_M), float)
    lo[2] = max(lo[2], -mission.safety.max_altitude_m)
    return replace(base, max_speed_m_s=min(base.max_speed_m_s, mission.safety.max_speed_m_s),
                   fence_min_ned=tuple(float(x) for x in lo), fence_max_ned=tuple(float(x) for x in hi))


def guard(drone: Any, mission: Mission, base: SafetyLimits | None = None) -> GuardedDrone:
    """The drone behind the mission's limits (an already guarded drone is re-wrapped around its inner one)."""
    if mission.site.kind == "real" and mission.safety.geofence is None:
        raise ConfigError("safety.geofence: a real site needs a geofence; nothing flew")
    inner = drone.inner if isinstance(drone, GuardedDrone) else drone
    return GuardedDrone(inner, limits_for(mission, base))


@dataclass(frozen=True, kw_only=True)
class VehicleSafety:
    """What :func:`configure_vehicle` set on the vehicle and read back."""

    link_loss: LinkLossSettings
    fence: FenceSettings | None  # None: a vehicle that takes no fence here (PX4: not yet)


def configure_vehicle(drone: Any, mission: Mission, *, loss_timeout_s: float | None = None,
                      timeout_s: float = 10.0) -> VehicleSafety | None:
    """Tell the vehicle the mission's safety settings and confirm each by reading it back, before anything flies:

    - the link-loss failsafe (:func:`rephoto.drone.failsafe.configure_link_loss`): ArduPilot FS_GCS_ENABLE from
      ``safety.link_loss_action``, FS_GCS_TIMEOUT (``loss_timeout_s``; None: the mission's
      ``safety.link_loss_timeout_s`` where it has one, else the vehicle's own, e.g. a simulator's longer one) and
      FS_OPTIONS; PX4 NAV_DLL_ACT / COM_DL_LOSS_T;
    - on ArduPilot, the geofence (:func:`rephoto.drone.fence.mission_fence`): ``safety.geofence`` as an
      inclusion polygon about the vehicle's EKF origin, FENCE_ALT_MAX from the fence's top and
      ``max_altitude_m``, FENCE_TYPE, FENCE_ACTION, FENCE_ENABLE.

    A refusal raises (UnknownParameter, CommandRejected, FenceRejected, LinkTimeout: all LinkErrors). A stand-in
    drone whose class has no ``configure_link_loss`` (a test's recorder) gets ``set_link_loss_action`` only, and
    None is returned."""
    inner = drone.inner if isinstance(drone, GuardedDrone) else drone
    safety = mission.safety
    if not callable(getattr(type(inner), "configure_link_loss", None)):
        set_action = getattr(inner, "set_link_loss_action", None)
        if set_action is not None:
            set_action(safety.link_loss_action, timeout_s=timeout_s)
        return None
    if loss_timeout_s is None:
        loss_timeout_s = getattr(safety, "link_loss_timeout_s", None)
    link_loss = inner.configure_link_loss(safety.link_loss_action, loss_timeout_s=loss_timeout_s, timeout_s=timeout_s)
    fence = None
    if inner.autopilot == "MAV_AUTOPILOT_ARDUPILOTMEGA":
        fence = mission_fence(inner, safety, timeout_s=timeout_s)
    else:
        logger.warning("the vehicle is %s: the geofence stays client-side (the guard), not uploaded", inner.autopilot)
    return VehicleSafety(link_loss=link_loss, fence=fence)


def _check_take_off(drone: Any, mission: Mission, altitude_m: float) -> None:
    """The climb must end under the altitude limit and inside the geofence, from a spot inside it."""
    if altitude_m > mission.safety.max_altitude_m:
        raise ConfigError(f"take-off altitude {altitude_m:g} m is above safety.max_altitude_m "
                          f"{mission.safety.max_altitude_m:g}; nothing flew")
    fence = mission.safety.geofence
    if fence is None:
        return
    if -altitude_m < fence.min_ned[2]:
        raise ConfigError(f"take-off altitude {altitude_m:g} m is above the geofence's top ({-fence.min_ned[2]:g} m); "
                          "nothing flew")
    here = np.asarray(drone.telemetry().position_ned, float)
    if not (np.all(here[:2] >= fence.min_ned[:2]) and np.all(here[:2] <= fence.max_ned[:2])):
        raise ConfigError(f"the drone at {np.round(here, 2).tolist()} (NED) is outside safety.geofence; nothing flew")


def _wait_ready(drone: Any, timeout_s: float) -> None:
    """The client's bounded wait for the vehicle to be ready to arm (EKF, pre-arm checks: ArduPilot needs about
    37 s of simulated time after a cold start), where its class has one (rephoto's Drone); a stand-in without
    one goes straight to arming."""
    if callable(getattr(type(drone), "wait_ready", None)):
        drone.wait_ready(timeout_s=timeout_s)


def take_off(drone: Any, mission: Mission, altitude_m: float, timeout_s: float, ready_timeout_s: float = 90.0,
             loss_timeout_s: float | None = None) -> None:
    """The mission's safety settings on the vehicle (:func:`configure_vehicle`: link-loss failsafe, geofence),
    GUIDED, the speed cap (after GUIDED, which resets it; it caps the
    climb too), the vehicle ready to arm (``ready_timeout_s``; VehicleNotReady carries the firmware's own
    pre-arm reasons), arm, climb to ``altitude_m``. Refuses, before anything flies, a climb above the
    altitude limit or the fence, or from outside the fence. Callers land in a ``finally`` around it.

    A vehicle already in the air (a resume while its link-loss RTL is still flying) is taken over in
    GUIDED where it is, instead of a NAV_TAKEOFF it would refuse."""
    _check_take_off(drone, mission, altitude_m)
    configure_vehicle(drone, mission, loss_timeout_s=loss_timeout_s)
    tel = drone.telemetry()
    airborne = bool(getattr(tel, "armed", False)) and getattr(tel, "landed", None) is False
    drone.set_mode("GUIDED")
    inner = drone.inner if isinstance(drone, GuardedDrone) else drone
    set_speed = getattr(inner, "set_speed", None)
    if set_speed is not None:  # the guard's cap where there is one (it may be lower than the mission's)
        cap = drone.limits.max_speed_m_s if isinstance(drone, GuardedDrone) else mission.safety.max_speed_m_s
        set_speed(cap, climb_m_s=cap, descent_m_s=cap)
    if airborne:
        logger.info("the vehicle is already in the air: taken over in GUIDED at %.1f m", -tel.position_ned[2])
        drone.hover()
        return
    _wait_ready(inner, ready_timeout_s)
    drone.arm()
    drone.takeoff(altitude_m, wait=True, timeout_s=timeout_s)


def land(drone: Any, timeout_s: float) -> None:
    """Land and wait (bounded) unless already disarmed; a failure is logged, and the vehicle's own
    failsafe takes over."""
    try:
        if getattr(drone.telemetry(), "armed", True):
            drone.land(wait=True, timeout_s=timeout_s)
    except RephotoError as e:
        logger.warning("landing failed (%s): the vehicle's link-loss action takes over", e)


__all__ = ["VehicleSafety", "configure_vehicle", "guard", "land", "limits_for", "take_off"]
