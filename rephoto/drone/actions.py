"""Actions: flight modes, arming, take-off, landing and return to launch, each confirmed by its COMMAND_ACK and
waited for (bounded) in the telemetry."""

from __future__ import annotations

import contextlib
import logging
import math
import time

from rephoto.drone import link
from rephoto.drone.command_long import Commands
from rephoto.drone.core import DroneCore
from rephoto.drone.telemetry import Telemetry, TelemetryPlugin
from rephoto.errors import ConfigError, LinkError, LinkTimeout

logger = logging.getLogger(__name__)

NAN = float("nan")


class Actions:
    """What the vehicle is told to do as a whole, over the link of ``core``."""

    def __init__(self, core: DroneCore, commands: Commands, telemetry: TelemetryPlugin) -> None:
        self._core = core
        self._cmd = commands
        self._tel = telemetry

    def set_mode(self, mode: str, timeout_s: float = 5.0) -> None:
        """Switch flight mode (ArduPilot names: GUIDED, LOITER, RTL, LAND, ...) and wait for it."""
        params, expected = link.mode_request(self._core.mav_autopilot, self._core.mav_type, mode)
        deadline = time.monotonic() + timeout_s
        previous = self._core.want_mode(expected)
        try:
            self._cmd.command_long(self._core.d.MAV_CMD_DO_SET_MODE, params, timeout_s)
        except LinkError:
            self._core.want_mode(previous)
            raise
        self._tel.wait_for(lambda t: t.mode == expected, max(0.1, deadline - time.monotonic()), f"mode {expected}")

    def arm(self, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        self._cmd.command_long(self._core.d.MAV_CMD_COMPONENT_ARM_DISARM, (1,), timeout_s)
        self._tel.wait_for(lambda t: t.armed, max(0.1, deadline - time.monotonic()), "armed")

    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        self._cmd.command_long(self._core.d.MAV_CMD_COMPONENT_ARM_DISARM, (0, 21196 if force else 0), timeout_s)
        self._tel.wait_for(lambda t: not t.armed, max(0.1, deadline - time.monotonic()), "disarmed")

    def takeoff(self, alt_m: float, wait: bool = True, timeout_s: float = 30.0) -> Telemetry:
        """MAV_CMD_NAV_TAKEOFF to ``alt_m`` above home (GUIDED, armed); waits until there if ``wait``.

        (PX4 reads param7 as an altitude above mean sea level: not verified here.)
        """
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ConfigError(f"takeoff: altitude must be a positive number of metres, got {alt_m!r}")
        deadline = time.monotonic() + timeout_s
        if self._core.mav_autopilot == self._core.d.MAV_AUTOPILOT_PX4:  # PX4 goes TAKEOFF, then HOLD on its own
            self._core.want_mode(None)
        self._core.position_control = False
        home_z = self.home_z(min(timeout_s, 2.0))
        self._cmd.command_long(self._core.d.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, NAN, NAN, NAN, alt_m), min(timeout_s, 5.0))
        if not wait:
            return self._tel.telemetry()
        tol = max(self._core.config.position_tolerance_m, 0.03 * alt_m)
        return self._tel.wait_for(
            lambda t: abs(home_z - t.position_ned[2] - alt_m) < tol
            and abs(t.velocity_ned[2]) < self._core.config.settle_speed_mps,
            max(0.1, deadline - time.monotonic()),
            f"takeoff to {alt_m:g} m",
        )

    def home_z(self, timeout_s: float = 2.0) -> float:
        """The home's local-NED z (HOME_POSITION): NAV_TAKEOFF's altitude is above home, and home need not be
        the EKF origin (ArduPilot sets it where the vehicle arms, or a visual-odometry companion sets it).
        0 when the vehicle sends no HOME_POSITION."""
        try:
            z = float(self._cmd.request_message("HOME_POSITION", timeout_s).z)
        except LinkError as e:
            logger.debug("no HOME_POSITION (%s): take-off altitude above the local origin", e)
            return 0.0
        return z if math.isfinite(z) else 0.0

    def land(self, wait: bool = False, timeout_s: float = 120.0) -> None:
        """Land where it is (LAND mode); with ``wait``, until it has disarmed on the ground."""
        deadline = time.monotonic() + timeout_s
        self._core.want_mode("LAND")
        self._cmd.command_long(self._core.d.MAV_CMD_NAV_LAND, (0, 0, 0, NAN, NAN, NAN, NAN), min(timeout_s, 5.0))
        # accepted is not yet shown: wait (bounded) for the HEARTBEAT that says LAND, so what follows reads it
        with contextlib.suppress(LinkTimeout):
            self._tel.wait_for(lambda t: t.mode == "LAND" or not t.armed, min(timeout_s, 3.0), "mode LAND")
        if wait:
            self._tel.wait_for(lambda t: not t.armed, max(0.1, deadline - time.monotonic()), "landed and disarmed")

    def rtl(self) -> None:
        """Return to launch (RTL mode)."""
        self._core.want_mode("RTL")
        self._cmd.command_long(self._core.d.MAV_CMD_NAV_RETURN_TO_LAUNCH)
