"""The autopilot's telemetry: the MAVLink messages it streams or sends on request, built from a vehicle state.

A mixin of :class:`~rephoto.sim.autopilot.Autopilot` (it uses the autopilot's encoder ``_mav``, dialect ``_d``,
vehicle, configuration and local origin). :meth:`TelemetryMessages._make_senders` maps each message id to its
sender; SET_MESSAGE_INTERVAL and REQUEST_MESSAGE pick from it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from rephoto.drone import link
from rephoto.sim.vehicle import VehicleState

# SYS_STATUS sensors (MAV_SYS_STATUS_<name>): all present, enabled and healthy unless said otherwise.
_SYS_STATUS_BITS = (
    "SENSOR_3D_GYRO", "SENSOR_3D_ACCEL", "SENSOR_3D_MAG", "SENSOR_ABSOLUTE_PRESSURE", "SENSOR_GPS",
    "SENSOR_ANGULAR_RATE_CONTROL", "SENSOR_ATTITUDE_STABILIZATION", "SENSOR_YAW_POSITION",
    "SENSOR_Z_ALTITUDE_CONTROL", "SENSOR_XY_POSITION_CONTROL", "SENSOR_MOTOR_OUTPUTS", "SENSOR_BATTERY",
    "GEOFENCE", "AHRS", "PREARM_CHECK",
)


def _quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the ZYX Euler angles (ATTITUDE_QUATERNION's q1..q4)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


class TelemetryMessages:
    """Message senders of the autopilot (a mixin: the state lives on the Autopilot)."""

    def _make_senders(self) -> dict[int, Callable[[VehicleState], None]]:
        d = self._d
        return {
            d.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            d.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            d.MAVLINK_MSG_ID_SYSTEM_TIME: lambda s: self._mav.system_time_send(
                int(time.time() * 1e6), int(s.time_s * 1000)
            ),
            d.MAVLINK_MSG_ID_ATTITUDE: lambda s: self._mav.attitude_send(
                int(s.time_s * 1000), s.roll, s.pitch, s.est_yaw, s.roll_rate, s.pitch_rate, s.yaw_rate
            ),
            d.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lambda s: self._mav.local_position_ned_send(
                int(s.time_s * 1000), *map(float, s.est_position_ned), *map(float, s.est_velocity_ned)
            ),
            d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._send_global_position,
            d.MAVLINK_MSG_ID_GPS_RAW_INT: self._send_gps_raw,
            d.MAVLINK_MSG_ID_VFR_HUD: self._send_vfr_hud,
            d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: lambda s: self._mav.attitude_quaternion_send(
                int(s.time_s * 1000), *_quaternion(s.roll, s.pitch, s.est_yaw), s.roll_rate, s.pitch_rate, s.yaw_rate,
            ),
            d.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: lambda s: self._mav.gps_global_origin_send(
                *self.origin.latlon_e7(np.zeros(3)), int(self.origin.alt_m * 1000), int(time.time() * 1e6)
            ),
            d.MAVLINK_MSG_ID_MISSION_CURRENT: lambda s: self.missions.send_current(),
            d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_sys_state,
            d.MAVLINK_MSG_ID_BATTERY_STATUS: self._send_battery_status,
            d.MAVLINK_MSG_ID_HOME_POSITION: self._send_home,
            d.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
            d.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: self._send_gimbal_attitude,
            d.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION: self._send_gimbal_manager_information,
            d.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: lambda s: self._mav.gimbal_manager_status_send(
                int(s.time_s * 1000), self._gimbal_flags, 1, self._last_sender[0], self._last_sender[1], 0, 0
            ),
        }

    def _send_heartbeat(self, s: VehicleState) -> None:
        d = self._d
        base = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_STABILIZE_ENABLED
        if s.mode in ("GUIDED", "RTL", "LAND"):
            base |= d.MAV_MODE_FLAG_GUIDED_ENABLED
        elif s.mode == "AUTO":
            base |= d.MAV_MODE_FLAG_AUTO_ENABLED
        if s.armed:
            base |= d.MAV_MODE_FLAG_SAFETY_ARMED
        status = d.MAV_STATE_CRITICAL if s.failsafe else (d.MAV_STATE_ACTIVE if s.armed else d.MAV_STATE_STANDBY)
        self._mav.heartbeat_send(
            d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA, base, link.COPTER_MODES[s.mode], status, 3
        )

    def _send_sys_status(self, s: VehicleState) -> None:
        """Sensors present, enabled and healthy. Names are looked up without defaults: a name pymavlink lacks
        fails loudly (KeyError at the first SYS_STATUS) instead of leaving a bit silently clear."""
        d = self._d
        bits = 0
        for n in _SYS_STATUS_BITS:
            bits |= int(vars(d)["MAV_SYS_STATUS_" + n])
        health = bits
        if self.vehicle.fence_breached():
            health &= ~int(d.MAV_SYS_STATUS_GEOFENCE)
        if self.vehicle.prearm_failure():
            health &= ~int(d.MAV_SYS_STATUS_PREARM_CHECK)
        enabled = bits if self.vehicle.fence.enabled else bits & ~int(d.MAV_SYS_STATUS_GEOFENCE)
        self._mav.sys_status_send(
            bits, enabled, health, 200, int(s.battery_voltage * 1000), int(s.battery_current_a * 100),
            round(s.battery_remaining_pct), 0, 0, 0, 0, 0, 0,
        )

    def _send_gps_raw(self, s: VehicleState) -> None:
        p, v = s.est_position_ned, s.est_velocity_ned
        lat, lon = self._latlon(p)
        speed = math.hypot(v[0], v[1])
        cog = round(math.degrees(math.atan2(v[1], v[0])) * 100) % 36000 if speed > 0.2 else 65535
        self._mav.gps_raw_int_send(
            int(s.time_s * 1e6), self._d.GPS_FIX_TYPE_3D_FIX, lat, lon, int((self.origin.alt_m - p[2]) * 1000),
            70, 120, int(speed * 100), cog, 16,
        )

    def _send_vfr_hud(self, s: VehicleState) -> None:
        v = s.est_velocity_ned
        speed = math.hypot(v[0], v[1])
        heading = round(math.degrees(s.est_yaw)) % 360
        throttle = 0 if not s.armed else (15 if s.landed else 50)
        self._mav.vfr_hud_send(speed, speed, heading, throttle, self.origin.alt_m - s.est_position_ned[2], -v[2])

    def _send_global_position(self, s: VehicleState) -> None:
        p, v = s.est_position_ned, s.est_velocity_ned
        lat, lon = self._latlon(p)
        hdg = round(math.degrees(s.est_yaw) * 100) % 36000
        self._mav.global_position_int_send(
            int(s.time_s * 1000), lat, lon, int((self.config.home_alt_m - p[2]) * 1000), int(-p[2] * 1000),
            int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), hdg,
        )

    def _send_extended_sys_state(self, s: VehicleState) -> None:
        d = self._d
        if s.landed:
            state = d.MAV_LANDED_STATE_ON_GROUND
        elif s.mode == "LAND" or (s.mode == "RTL" and s.velocity_ned[2] > 0.2):
            state = d.MAV_LANDED_STATE_LANDING
        elif s.velocity_ned[2] < -0.2 and -s.position_ned[2] < 1.0:
            state = d.MAV_LANDED_STATE_TAKEOFF
        else:
            state = d.MAV_LANDED_STATE_IN_AIR
        self._mav.extended_sys_state_send(d.MAV_VTOL_STATE_MC, state)

    def _send_battery_status(self, s: VehicleState) -> None:
        d = self._d
        volts = [int(s.battery_voltage * 1000)] + [65535] * 9
        consumed = int((1.0 - s.battery_remaining_pct / 100.0) * self.vehicle.config.battery_capacity_mah)
        self._mav.battery_status_send(
            0, d.MAV_BATTERY_FUNCTION_ALL, d.MAV_BATTERY_TYPE_LIPO, 32767, volts, int(s.battery_current_a * 100),
            consumed, -1, round(s.battery_remaining_pct),
        )

    def _send_home(self, s: VehicleState) -> None:
        lat, lon = self._latlon(s.home_ned)
        h = s.home_ned
        self._mav.home_position_send(
            lat, lon, int((self.config.home_alt_m - h[2]) * 1000), float(h[0]), float(h[1]), float(h[2]),
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(s.time_s * 1e6),
        )

    def _send_autopilot_version(self, s: VehicleState) -> None:
        d = self._d
        caps = 0
        for n in ("MAVLINK2", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "COMMAND_INT",
                  "PARAM_FLOAT", "PARAM_ENCODE_C_CAST", "MISSION_INT", "MISSION_FLOAT", "MISSION_FENCE",
                  "MISSION_RALLY", "FTP"):
            caps |= int(vars(d)["MAV_PROTOCOL_CAPABILITY_" + n])
        version = (4 << 24) | (5 << 16) | (7 << 8) | 255  # "4.5.7 official", what SITL reports today
        self._mav.autopilot_version_send(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    def _send_gimbal_attitude(self, s: VehicleState) -> None:
        d = self._d
        flags = d.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | d.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
        flags |= d.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
        half = 0.5 * s.gimbal_pitch
        q = [math.cos(half), 0.0, math.sin(half), 0.0]  # (w, x, y, z): pitch about the body's right axis
        nan = float("nan")
        self._mav.gimbal_device_attitude_status_send(
            0, 0, int(s.time_s * 1000), flags, q, nan, nan, nan, 0, s.est_yaw, nan, 1
        )

    def _send_gimbal_manager_information(self, s: VehicleState) -> None:
        d = self._d
        caps = d.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS | d.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_LOCK
        vc = self.vehicle.config
        self._mav.gimbal_manager_information_send(
            int(s.time_s * 1000), caps, 1, 0.0, 0.0,
            math.radians(vc.gimbal_pitch_min_deg), math.radians(vc.gimbal_pitch_max_deg), 0.0, 0.0,
        )
