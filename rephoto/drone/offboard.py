"""Offboard control: position and velocity setpoints (SET_POSITION_TARGET_LOCAL_NED), the speeds of
position-controlled moves, and the moves that wait until they have arrived (local NED; body offsets FRD)."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from rephoto import geometry
from rephoto.drone import link
from rephoto.drone.command_long import Commands
from rephoto.drone.core import DroneCore
from rephoto.drone.telemetry import Telemetry, TelemetryPlugin
from rephoto.errors import CommandRejected, ConfigError, LinkError, LinkTimeout, ModeChanged

logger = logging.getLogger(__name__)


class Offboard:
    """Setpoints and moves over the link of ``core``."""

    def __init__(self, core: DroneCore, commands: Commands, telemetry: TelemetryPlugin) -> None:
        self._core = core
        self._cmd = commands
        self._tel = telemetry
        # The speeds last set with set_speed: ArduPilot restarts its position controller, with its default speeds,
        # at the first position target after a take-off, a velocity target or a mode change (the core's
        # position_control turns False then), so that the first one is followed by these speeds again.
        self._speeds: tuple[float, float | None, float | None] | None = None

    def set_speed(self, ground_m_s: float, climb_m_s: float | None = None, descent_m_s: float | None = None,
                  timeout_s: float | None = None) -> bool:
        """MAV_CMD_DO_CHANGE_SPEED: the autopilot's speed for position-controlled moves (GUIDED targets): ground
        speed, and climb / descent speed where given. Climb and descent go first (firmware that ignores the
        speed type then still ends at the ground speed); a vehicle that refuses them is logged, not an error.
        ArduPilot resets these to its defaults when GUIDED is entered again, and when its position controller
        restarts at the first position target after a take-off or velocity targets: the client sends them again
        after that first target (see :meth:`send_position_ned`). Returns whether the vertical speeds given were
        accepted; CommandRejected / LinkTimeout when the ground speed is not."""
        for v in (ground_m_s, climb_m_s, descent_m_s):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(f"set_speed: speeds must be positive numbers of m/s, got {v!r}")
        d = self._core.d
        vertical_ok = True
        for kind, v in ((2, climb_m_s), (3, descent_m_s)):  # SPEED_TYPE_CLIMB_SPEED, SPEED_TYPE_DESCENT_SPEED
            if v is None:
                continue
            try:
                self._cmd.command_long(d.MAV_CMD_DO_CHANGE_SPEED, (kind, v, -1, 0), timeout_s)
            except CommandRejected as e:
                vertical_ok = False
                logger.warning("set_speed: vertical speed not set (%s)", e)
        self._cmd.command_long(d.MAV_CMD_DO_CHANGE_SPEED, (1, ground_m_s, -1, 0), timeout_s)  # SPEED_TYPE_GROUNDSPEED
        self._speeds = (ground_m_s, climb_m_s, descent_m_s)
        return vertical_ok

    def send_setpoint(self, frame: int, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float],
                  yaw: float, yaw_rate: float) -> None:
        values = [*pos, *vel, yaw, yaw_rate]
        if not all(math.isfinite(x) for x in values):
            raise ConfigError(f"setpoint: values must be finite, got {values}")
        if mask & link.IGNORE_POSITION:
            self._core.position_control = False
        core = self._core
        boot_ms = int(max(0.0, self._tel.telemetry().time_s if core.pos is not None else 0.0) * 1000) & 0xFFFFFFFF
        core.send(
            "set_position_target_local_ned_send", boot_ms, core.target_system, core.target_component, frame, mask,
            *pos, *vel, 0.0, 0.0, 0.0, yaw, yaw_rate,
        )

    def send_velocity_body(self, vx: float, vy: float, vz: float, yaw_rate: float = 0.0) -> None:
        """Velocity in the body frame (forward, right, down; m/s) and yaw rate (rad/s, positive
        clockwise seen from above). Lapses after 3 s on ArduPilot: keep sending."""
        self.send_setpoint(self._core.d.MAV_FRAME_BODY_OFFSET_NED, link.TYPE_MASK_VELOCITY_YAW_RATE, (0.0, 0.0, 0.0),
                       (vx, vy, vz), 0.0, yaw_rate)

    def send_velocity_ned(self, vn: float, ve: float, vd: float, yaw_rate: float = 0.0) -> None:
        """Velocity in local NED (m/s) and yaw rate (rad/s)."""
        self.send_setpoint(self._core.d.MAV_FRAME_LOCAL_NED, link.TYPE_MASK_VELOCITY_YAW_RATE, (0.0, 0.0, 0.0),
                       (vn, ve, vd), 0.0, yaw_rate)

    def send_position_ned(self, position: np.ndarray, yaw: float | None = None) -> None:
        """One position setpoint (shape (3,), local NED). With ``yaw`` None, the heading is kept. The first one
        after a take-off, a velocity setpoint or a mode change is followed by the speeds of :meth:`set_speed`
        again (ArduPilot has just reset them), waiting for its COMMAND_ACK."""
        p = np.asarray(position, dtype=float).reshape(3)
        if yaw is None:
            yaw = self._tel.telemetry().yaw
            yaw = 0.0 if math.isnan(yaw) else yaw
        self.send_setpoint(self._core.d.MAV_FRAME_LOCAL_NED, link.TYPE_MASK_POSITION_YAW, (p[0], p[1], p[2]),
                       (0.0, 0.0, 0.0), geometry.wrap_angle(yaw), 0.0)
        if not self._core.position_control:
            self._core.position_control = True
            if self._speeds is not None:  # after the target, which restarted ArduPilot's position controller
                self.set_speed(*self._speeds)

    def hover(self) -> None:
        """Stop: zero velocity, zero yaw rate."""
        self.send_velocity_ned(0.0, 0.0, 0.0, 0.0)

    def goto_ned(
        self, position: np.ndarray, yaw: float | None = None, timeout_s: float = 30.0,
        tolerance_m: float | None = None,
    ) -> Telemetry:
        """Fly to ``position`` (shape (3,), local NED) facing ``yaw`` (None: keep the heading) and
        wait until within tolerance and settled. Re-sends the setpoint (idempotent) while waiting.

        ModeChanged (a LinkError) at once if the vehicle is not in GUIDED (ArduPilot ignores position targets
        in any other mode) or leaves the mode it started in (a failsafe, the fence, a pilot); LinkTimeout after
        ``timeout_s``.
        """
        c = self._core.config
        target = np.asarray(position, dtype=float).reshape(3)
        if not np.all(np.isfinite(target)):
            raise ConfigError(f"goto_ned: position must be 3 finite numbers, got {position!r}")
        if yaw is None:
            yaw = self._tel.telemetry().yaw
            yaw = 0.0 if math.isnan(yaw) else yaw
        yaw = float(geometry.wrap_angle(yaw))
        tol = c.position_tolerance_m if tolerance_m is None else tolerance_m
        deadline = time.monotonic() + timeout_s
        self._tel.check_mode("goto_ned")
        start_mode = self._tel.telemetry().mode
        if self._core.mav_autopilot == self._core.d.MAV_AUTOPILOT_ARDUPILOTMEGA and start_mode != "GUIDED":
            raise ModeChanged(f"goto_ned: the vehicle is in {start_mode}, not GUIDED, where it ignores position "
                              "targets: set GUIDED first")
        next_send = 0.0
        while True:
            now = time.monotonic()
            if now >= next_send:
                self.send_position_ned(target, yaw)
                next_send = now + c.setpoint_resend_s / self._core.time_scale
            tel = self._tel.telemetry()
            self._tel.check_heartbeat(tel, "goto_ned")
            self._tel.check_mode("goto_ned")
            if tel.mode != start_mode:
                raise ModeChanged(f"goto_ned: vehicle left {start_mode} (now {tel.mode}) before arriving")
            dist = float(np.linalg.norm(tel.position_ned - target))
            yaw_err = abs(float(geometry.wrap_angle(tel.yaw - yaw)))
            if dist < tol and yaw_err < c.yaw_tolerance_rad and np.linalg.norm(tel.velocity_ned) < c.settle_speed_mps:
                return tel
            if now >= deadline:
                raise LinkTimeout(
                    f"goto_ned: {dist:.2f} m and {math.degrees(yaw_err):.1f}° from the target after {timeout_s:g} s"
                )
            with self._core.cond:
                self._core.cond.wait(min(0.05, max(0.0, deadline - now)))

    def move_body(
        self, dx: float, dy: float, dz: float, dyaw: float = 0.0, timeout_s: float = 30.0,
        tolerance_m: float | None = None,
    ) -> Telemetry:
        """Move by (forward, right, down) metres relative to the current position and heading, and
        turn by ``dyaw``; position-controlled, waits until reached (see :meth:`goto_ned`)."""
        tel = self._tel.telemetry()
        if np.any(np.isnan(tel.position_ned)) or math.isnan(tel.yaw):
            raise LinkError(f"move_body: no position/attitude telemetry from {self._core.url} yet")
        target = tel.position_ned + geometry.frd_to_ned(np.array([dx, dy, dz], dtype=float), tel.yaw)
        return self.goto_ned(target, tel.yaw + dyaw, timeout_s, tolerance_m)
