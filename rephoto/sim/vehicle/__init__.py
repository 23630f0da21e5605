"""Simulated multicopter: flight-controller logic and dynamics, steppable, no network.

Modelled on ArduPilot Copter in GUIDED use, with its default parameters where they exist
(WPNAV_SPEED 5 m/s, WPNAV_SPEED_UP 2.5 m/s, WPNAV_SPEED_DN 1.5 m/s, LAND_SPEED 0.5 m/s, RTL_ALT 15 m,
RTL_LOIT_TIME 5 s, GUIDED velocity timeout 3 s, FS_GCS_TIMEOUT 5 s, DISARM_DELAY 10 s, ANGLE_MAX 30°).

World frame: local NED, origin at the site's home on the ground (z = 0 is the ground, up is −z).
State is held in the true frame; the flight controller acts on an *estimate* that wanders from the
truth by a slow random walk (``nav_drift_m``), as an EKF does. Telemetry reports the estimate; the
camera sees the truth (see :meth:`VehicleState.camera_pose`).

Control: guidance gives a desired velocity (sqrt controller on position error, speed limits, fence
avoidance), a first-order shaping with acceleration limits gives the reference velocity, and a PI
velocity loop with a tilt limit produces the commanded acceleration; wind (mean + seeded gusts) acts
through linear drag and a small turbulence keeps a hovering vehicle from sitting perfectly still.
Roll and pitch follow from the commanded horizontal acceleration; the gimbal stabilises them away.

The package, one module per concept: :mod:`.config` (parameters, state, Ack), :mod:`.commands` (the
:class:`Vehicle` and its command API), :mod:`.dynamics` (physics and wind), :mod:`.guidance`
(guidance, RTL, fence avoidance), :mod:`.fence` (the fence shapes), :mod:`.failsafes` (failsafes, battery).
"""

from rephoto.sim.vehicle.commands import Vehicle
from rephoto.sim.vehicle.config import (
    ACCEPTED,
    ARMABLE_MODES,
    FENCE_ACTION_MODES,
    GCS_FAILSAFE_MODES,
    HOLD_MODES,
    MODES,
    SEVERITY_CRITICAL,
    SEVERITY_ERROR,
    SEVERITY_INFO,
    SEVERITY_NOTICE,
    SEVERITY_WARNING,
    Ack,
    G,
    VehicleConfig,
    VehicleState,
    with_overrides,
)
from rephoto.sim.vehicle.dynamics import WindConfig
from rephoto.sim.vehicle.fence import Fence, Zone, Zones
from rephoto.sim.vehicle.shaping import sqrt_controller

__all__ = [
    "ACCEPTED", "ARMABLE_MODES", "FENCE_ACTION_MODES", "GCS_FAILSAFE_MODES", "HOLD_MODES", "MODES",
    "SEVERITY_CRITICAL", "SEVERITY_ERROR", "SEVERITY_INFO", "SEVERITY_NOTICE", "SEVERITY_WARNING", "Ack", "Fence",
    "G", "Vehicle", "VehicleConfig", "VehicleState", "WindConfig", "Zone", "Zones", "sqrt_controller",
    "with_overrides",
]
