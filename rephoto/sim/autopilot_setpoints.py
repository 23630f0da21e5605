"""The autopilot's position targets: SET_POSITION_TARGET_LOCAL_NED and _GLOBAL_INT, and DO_REPOSITION.

A mixin of :class:`~rephoto.sim.autopilot.Autopilot`, like :mod:`rephoto.sim.telemetry_messages`: it uses the
autopilot's dialect ``_d``, vehicle, snapshot, local origin, ``_for_us``, ``_ack`` and ``_result``. Body
frames are heading-relative, as in ArduPilot.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.drone import link
from rephoto.errors import ConfigError
from rephoto.sim.vehicle import SEVERITY_WARNING, Ack


class SetpointHandlers:
    """Position-target handlers of the autopilot (a mixin: the state lives on the Autopilot)."""

    def _on_set_position_target_local_ned(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        d = self._d
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        s = self._snapshot
        body = frame in (d.MAV_FRAME_BODY_NED, d.MAV_FRAME_BODY_OFFSET_NED)
        offset = frame in (d.MAV_FRAME_LOCAL_OFFSET_NED, d.MAV_FRAME_BODY_NED, d.MAV_FRAME_BODY_OFFSET_NED)
        if frame not in (d.MAV_FRAME_LOCAL_NED, d.MAV_FRAME_LOCAL_OFFSET_NED) and not body:
            self.vehicle.say(SEVERITY_WARNING, f"Setpoint frame {frame} not supported", key="frame")
            return
        use_pos = not mask & link.IGNORE_POSITION
        use_vel = not mask & link.IGNORE_VELOCITY
        use_yaw = not mask & link.IGNORE_YAW
        use_rate = not mask & link.IGNORE_YAW_RATE
        if not mask & link.IGNORE_ACCEL and not use_pos and not use_vel:
            self.vehicle.say(SEVERITY_WARNING, "Acceleration setpoints not supported", key="accel")
            return
        values = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.yaw, msg.yaw_rate]
        if not all(math.isfinite(v) for v in values):
            self.vehicle.say(SEVERITY_WARNING, "Setpoint rejected: value not finite", key="nan")
            return
        pos = vel = None
        if use_pos:
            pos = np.array([msg.x, msg.y, msg.z], dtype=float)
            if body:
                pos = geometry.frd_to_ned(pos, s.est_yaw)
            if offset:
                pos = pos + s.est_position_ned
        if use_vel:
            vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            if body:
                vel = geometry.frd_to_ned(vel, s.est_yaw)
        yaw = None
        if use_yaw:
            yaw = float(msg.yaw) + (s.est_yaw if body else 0.0)
        rate = float(msg.yaw_rate) if use_rate and not use_yaw else None
        self.vehicle.set_position_target(pos, vel, yaw, rate)

    # ---- global-frame targets ----------------------------------------------------------------

    def _global_to_ned(self, frame: int, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """NED estimate-frame point of a global position: MAV_FRAME_GLOBAL(_INT) altitudes are AMSL,
        GLOBAL_RELATIVE_ALT(_INT) ones above home. ConfigError for another frame or a bad coordinate."""
        d = self._d
        n, e = self.origin.north_east(lat_deg, lon_deg)
        if frame in (d.MAV_FRAME_GLOBAL, d.MAV_FRAME_GLOBAL_INT):
            down = self.origin.alt_m - alt_m
        elif frame in (d.MAV_FRAME_GLOBAL_RELATIVE_ALT, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            down = float(self._snapshot.home_ned[2]) - alt_m
        else:
            raise ConfigError(f"frame {link.enum_name('MAV_FRAME', frame)} not supported")
        if not math.isfinite(alt_m):
            raise ConfigError(f"altitude not finite: {alt_m!r}")
        return np.array([n, e, down])

    def _reposition(self, frame: int, p: list[float], lat_deg: float, lon_deg: float, sender: tuple[int, int]) -> int:
        """MAV_CMD_DO_REPOSITION: fly to a global position in GUIDED (entered first when param2 asks it with
        MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), at ground speed param1 (−1 or 0: the default), facing param4°
        (NaN: keep the heading)."""
        d = self._d
        cmd = d.MAV_CMD_DO_REPOSITION
        try:
            target = self._global_to_ned(frame, lat_deg, lon_deg, float(p[6]))
        except ConfigError as e:
            self.statustext(SEVERITY_WARNING, f"Reposition: {e}"[:50])
            self._ack(cmd, d.MAV_RESULT_DENIED, sender)
            return d.MAV_RESULT_DENIED
        flags = int(p[1]) if math.isfinite(p[1]) else 0
        ack = Ack("accepted")
        if self.vehicle.mode != "GUIDED" and flags & d.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
            ack = self.vehicle.set_mode("GUIDED")
        if ack.ok:
            yaw = math.radians(p[3]) if math.isfinite(p[3]) else None
            ack = self.vehicle.set_position_target(target, yaw=yaw, refuse_outside_fence=False)
        if ack.ok and math.isfinite(p[0]) and p[0] > 0:  # after the target, which restarts position control
            ack = self.vehicle.set_speed(float(p[0]), "xy")
        for severity, text in self.vehicle.pop_messages():
            self.statustext(severity, text)
        result = self._result(ack)
        self._ack(cmd, result, sender)
        return result

    def _on_set_position_target_global_int(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        try:
            pos = None
            if not mask & link.IGNORE_POSITION:
                pos = self._global_to_ned(int(msg.coordinate_frame), msg.lat_int * 1e-7, msg.lon_int * 1e-7, msg.alt)
            vel = None if mask & link.IGNORE_VELOCITY else np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        except ConfigError as e:
            self.vehicle.say(SEVERITY_WARNING, f"Setpoint rejected: {e}"[:50], key="global-frame")
            return
        yaw = None if mask & link.IGNORE_YAW else float(msg.yaw)
        rate = None if mask & link.IGNORE_YAW_RATE or yaw is not None else float(msg.yaw_rate)
        self.vehicle.set_position_target(pos, vel, yaw, rate)
