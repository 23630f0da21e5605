"""Guidance and fence: the desired velocity from the mode and its targets, RTL's phases, fence avoidance."""

from __future__ import annotations

import logging
import math

import numpy as np

from rephoto.sim.vehicle.config import FENCE_ACTION_MODES, SEVERITY_CRITICAL
from rephoto.sim.vehicle.shaping import leash_length, limit_length, sqrt_controller

logger = logging.getLogger("rephoto.sim.vehicle")

# the shaped point cruises below the speed limit, leaving the position loop room to catch up without the
# limit's clip kinking the velocity (a jerk of 18 m/s³ at the end of a 60 m move with it at the limit); the
# firmware cruised at 9.0 m/s under its WPNAV_SPEED of 10 (docs/FIRMWARE.md)
SHAPED_SPEED_FRAC = 0.9


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def fmt(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.1f}" for x in np.asarray(v).reshape(-1)) + ")"


class GuidanceMixin:
    """The guidance half of :class:`~rephoto.sim.vehicle.Vehicle` (its state lives on the vehicle)."""

    def _guidance(self, dt: float) -> np.ndarray:
        """Desired velocity (3,) NED for this step, from the mode and its targets."""
        c = self.config
        mode = self._mode
        shaped = c.shape_position_targets and mode == "GUIDED" and self._sub == "position"
        if not shaped:
            self._shaping = False  # the next position target starts the shaper afresh, where the vehicle is
        if mode == "GUIDED" and self._sub == "velocity":
            if self._t - self._vel_time > c.velocity_timeout_s:
                logger.debug("velocity setpoint timed out after %.1f s: stopping", c.velocity_timeout_s)
                self._hold_here()
            else:
                return self._vel_target.copy()
        if mode == "LAND" or (mode == "RTL" and self._rtl_phase == "land"):
            return self._land_velocity(dt)
        if mode == "RTL":
            self._rtl_update()
            if self._rtl_phase == "land":
                return self._land_velocity(dt)
        if mode == "GUIDED":
            limits = (self._speed_xy, self._speed_up, self._speed_down)
            if shaped:
                return self._shaped_velocity(limits, dt) + self._vel_ff
        else:
            limits = (c.speed_xy_mps, c.speed_up_mps, c.speed_down_mps)
        return self._position_velocity(self._pos_target, limits, dt) + self._vel_ff

    def _shaped_velocity(self, limits: tuple[float, float, float], dt: float) -> np.ndarray:
        """GUIDED position control as Copter's: the P loop follows the shaped desired point, its velocity fed
        forward (vehicle.shaping). The shaper starts where the vehicle is, moving as its reference moves, and its
        point is kept within the position loop's leash of the vehicle (held by the fence, say, it waits)."""
        c, sh = self.config, self._shaper
        p = self._est_p()
        if not self._shaping:
            sh.reset((float(p[0]), float(p[1])), (float(self._v_ref[0]), float(self._v_ref[1])))
            self._shaping = True
        sh.step((float(self._pos_target[0]), float(self._pos_target[1])), SHAPED_SPEED_FRAC * limits[0], dt)
        sh.leash((float(p[0]), float(p[1])), leash_length(limits[0], c.pos_kp_xy, c.accel_xy_mps2))
        desired = np.array([sh.p[0], sh.p[1], self._pos_target[2]])
        v = self._position_velocity(desired, limits, dt)
        v[0], v[1] = limit_length(v[0] + sh.v[0], v[1] + sh.v[1], limits[0])
        return v

    def _position_velocity(self, target: np.ndarray, limits: tuple[float, float, float], dt: float) -> np.ndarray:
        """Desired velocity toward ``target`` under (horizontal, climb, descent) speed ``limits``."""
        c = self.config
        speed_xy, speed_up, speed_down = limits
        ex, ey, ez = (target - self._est_p()).tolist()
        d = math.hypot(ex, ey)
        vx = vy = 0.0
        if d > 1e-9:
            s = min(speed_xy, sqrt_controller(d, c.pos_kp_xy, c.accel_xy_mps2, dt))
            vx, vy = ex / d * s, ey / d * s
        vz = max(-speed_up, min(speed_down, sqrt_controller(ez, c.pos_kp_z, c.accel_z_mps2, dt)))
        return np.array((vx, vy, vz))

    def _land_velocity(self, dt: float) -> np.ndarray:
        c = self.config
        v = self._position_velocity(self._pos_target, (c.speed_xy_mps, c.speed_up_mps, c.speed_down_mps), dt)
        alt = -self._p[2]  # a real copter uses its rangefinder or baro near the ground
        v[2] = c.speed_down_mps if alt > c.land_alt_low_m else c.land_speed_mps
        return v

    def _rtl_update(self) -> None:
        c = self.config
        p = self._est_p()
        if self._rtl_phase == "climb":
            if abs(p[2] + self._rtl_alt) < 0.2:
                self._rtl_phase = "return"
                self._pos_target = np.array([self._home[0], self._home[1], -self._rtl_alt])
        elif self._rtl_phase == "return":
            if math.hypot(*(p[:2] - self._home[:2])) < 0.3 and np.linalg.norm(self._v) < 0.3:
                self._rtl_phase = "loiter"
                self._rtl_loiter_until = self._t + c.rtl_loiter_s
        elif self._rtl_phase == "loiter" and self._t >= self._rtl_loiter_until:
            self._rtl_phase = "land"
            self._pos_target = np.array([self._home[0], self._home[1], 0.0])

    def _fence_limit(self, v_des: np.ndarray, dt: float) -> np.ndarray:
        """Limit the desired velocity so the vehicle can stop ``margin`` inside every fence face
        (horizontal faces and the ceiling; the floor is the ground)."""
        f = self.fence
        if not f.enabled:
            return v_des
        c = self.config
        p = self._est_p().tolist()
        v = self._v.tolist()
        out = v_des.tolist()
        limited = ""
        for i in range(3):
            acc = c.accel_xy_mps2 if i < 2 else c.accel_z_mps2
            kp = c.pos_kp_xy if i < 2 else c.pos_kp_z
            lag = abs(v[i]) * (c.velocity_tau_s + 1.0 / c.vel_kp)  # distance the loops lag by
            room_hi = f.max_ned[i] - f.margin_m - p[i] - lag if i < 2 else math.inf
            low = f.min_ned[i] if i < 2 else max(f.min_ned[2], float(self._home[2]) - self._alt_max())
            room_lo = p[i] - (low + f.margin_m) - lag
            speed = abs(out[i])
            if speed * speed / (2 * acc) + speed / kp < min(room_hi, room_lo) - 0.1:
                continue  # far from both faces at this speed: nothing to limit
            if out[i] > 0:
                lim = sqrt_controller(max(room_hi, 0.0), kp, acc, dt)
                if out[i] > lim + 1e-9:
                    out[i] = lim
                    limited = limited or ("north", "east", "down")[i]
            elif out[i] < 0:
                lim = sqrt_controller(max(room_lo, 0.0), kp, acc, dt)
                if -out[i] > lim + 1e-9:
                    out[i] = -lim
                    limited = limited or ("south", "west", "ceiling")[i]
        if self.active_zones().zones:
            limited = self._zone_limit(out, p, v, dt) or limited
        if limited and math.dist(out, v_des.tolist()) > 0.05:  # the firmware's avoidance says nothing either
            logger.debug("fence: stopping at the %s limit", limited)
        inside = not self.fence_breached()
        if not inside and not self._fence_breached:
            self.say(SEVERITY_CRITICAL, "Fence breached at " + fmt(self._p))
            self._fence_breach_action()
        self._fence_breached = not inside
        return np.array(out)

    def _zone_limit(self, out: list[float], p: list[float], v: list[float], dt: float) -> str:
        """Limit the horizontal part of ``out`` (in place) so the vehicle stops ``margin`` short of the uploaded
        fence zones along its direction of travel; returns "zone" when it did."""
        c = self.config
        h = math.hypot(out[0], out[1])
        if h < 1e-9:
            return ""
        u = (out[0] / h, out[1] / h)
        lag = math.hypot(v[0], v[1]) * (c.velocity_tau_s + 1.0 / c.vel_kp)
        room = self.active_zones().room(np.asarray(p), u) - self.fence.margin_m - lag
        lim = sqrt_controller(max(room, 0.0), c.pos_kp_xy, c.accel_xy_mps2, dt)
        if h <= lim + 1e-9:
            return ""
        out[0], out[1] = u[0] * lim, u[1] * lim
        return "zone"

    def _fence_breach_action(self) -> None:
        """FENCE_ACTION: leave for RTL or LAND on a breach in flight (a landing or return already going on stays)."""
        mode = FENCE_ACTION_MODES[self.config.fence_action]
        if mode and self._armed and not self._landed and self._mode not in ("RTL", "LAND"):
            self.say(SEVERITY_CRITICAL, f"Fence Breach: {mode}")
            self._enter_mode(mode)
