"""Dynamics and wind: the seeded noise, the position-estimate wander, the velocity loop, ground contact, yaw."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rephoto.errors import ConfigError, check_fields
from rephoto.sim.vehicle.config import SEVERITY_CRITICAL, SEVERITY_INFO, G
from rephoto.sim.vehicle.guidance import wrap
from rephoto.sim.vehicle.shaping import sqrt_controller


@dataclass(frozen=True, kw_only=True)
class WindConfig:
    """Mean wind (blowing *from* ``from_deg``, clockwise from north) plus Gauss-Markov gusts."""

    speed_mps: float = 0.0
    from_deg: float = 0.0
    gust_mps: float = 0.0  # standard deviation of each horizontal gust component
    gust_tau_s: float = 2.0
    # the vertical gust's std and time constant (None: 0.3 × gust_mps, gust_tau_s); see conditions.dryden_at
    gust_vertical_mps: float | None = None
    gust_vertical_tau_s: float | None = None

    def __post_init__(self) -> None:
        names = ("speed_mps", "from_deg", "gust_mps", "gust_tau_s")
        check_fields(self, {name: math.isfinite(getattr(self, name)) for name in names}, "must be finite")
        check_fields(
            self,
            {"speed_mps": self.speed_mps >= 0, "gust_mps": self.gust_mps >= 0, "gust_tau_s": self.gust_tau_s > 0,
             "gust_vertical_mps": self.gust_vertical_mps is None or 0 <= self.gust_vertical_mps < math.inf,
             "gust_vertical_tau_s": self.gust_vertical_tau_s is None or 0 < self.gust_vertical_tau_s < math.inf},
            "must be ≥ 0 (gust_tau_s > 0)",
        )

    @property
    def vertical(self) -> tuple[float, float]:
        """(std, time constant) of the vertical gust."""
        std = 0.3 * self.gust_mps if self.gust_vertical_mps is None else self.gust_vertical_mps
        return std, self.gust_tau_s if self.gust_vertical_tau_s is None else self.gust_vertical_tau_s

    @classmethod
    def parse(cls, spec: str | None) -> WindConfig:
        """``"SPEED[@FROM_DEG][~GUST]"``, e.g. ``"3@270~1"`` (3 m/s from the west, 1 m/s gusts).

        ``""``, ``"none"`` and ``"calm"`` mean no wind.
        """
        text = (spec or "").strip().lower()
        if text in ("", "none", "calm", "0"):
            return cls()
        try:
            rest, _, gust = text.partition("~")
            speed, _, direction = rest.partition("@")
            return cls(
                speed_mps=float(speed),
                from_deg=float(direction) if direction else 0.0,
                gust_mps=float(gust) if gust else 0.0,
            )
        except ValueError as e:
            raise ConfigError(f"--wind: expected SPEED[@FROM_DEG][~GUST] in m/s and degrees, got {spec!r}") from e

    def mean_ned(self) -> np.ndarray:
        """Mean air velocity (3,) in NED: the air moves *toward* from_deg + 180°."""
        a = math.radians(self.from_deg)
        return np.array([-self.speed_mps * math.cos(a), -self.speed_mps * math.sin(a), 0.0])


class DynamicsMixin:
    """The physics half of :class:`~rephoto.sim.vehicle.Vehicle` (its state lives on the vehicle)."""

    def _normals(self) -> list[float]:
        """Ten standard normals, drawn from the seeded generator in blocks (cheaper per step)."""
        if self._noise_i >= len(self._noise):
            self._noise = self._rng.standard_normal((1024, 10)).tolist()
            self._noise_i = 0
        self._noise_i += 1
        return self._noise[self._noise_i - 1]

    def _more_normals(self) -> list[float]:
        """Six more standard normals from a second seeded stream (the conditions' extras), so that
        turning them on leaves the base stream, and every seeded flight without them, unchanged."""
        if self._extra_i >= len(self._extra):
            self._extra = self._extra_rng.standard_normal((1024, 6)).tolist()
            self._extra_i = 0
        self._extra_i += 1
        return self._extra[self._extra_i - 1]

    def _update_noise(self, dt: float) -> None:
        c = self.config
        n = self._normals()
        # the position-estimate error (vehicle.wander); its fast part from the extras' stream
        self._nav.step(dt, n, self._more_normals() if self._nav.fast is not None else None)
        if c.nav_drift_per_m > 0:
            self._update_odometry_drift(dt, self._more_normals())
        if c.camera_jitter_deg > 0:
            kj = min(1.0, 2 * math.pi * c.camera_jitter_hz * dt)
            qj = math.radians(c.camera_jitter_deg) * math.sqrt(2 * kj)
            jt = self._jitter
            m = self._more_normals()
            jt[0], jt[1], jt[2] = (jt[0] * (1 - kj) + qj * m[0], jt[1] * (1 - kj) + qj * m[1],
                                   jt[2] * (1 - kj) + qj * m[2])
        if c.yaw_drift_deg > 0:
            k = dt / c.yaw_drift_tau_s
            self._yaw_err = self._yaw_err * (1 - k) + math.radians(c.yaw_drift_deg) * math.sqrt(2 * k) * n[9]
        if self.wind.gust_mps > 0:
            g = self._gust
            k = dt / self.wind.gust_tau_s
            q = self.wind.gust_mps * math.sqrt(2 * k)
            sz, tz = self.wind.vertical
            kz = min(1.0, dt / tz)
            g[0], g[1] = g[0] * (1 - k) + q * n[3], g[1] * (1 - k) + q * n[4]
            g[2] = g[2] * (1 - kz) + sz * math.sqrt(2 * kz) * n[5]
        if c.turbulence_mps2 > 0:
            t = self._turb
            k = dt / 1.0
            q = c.turbulence_mps2 * math.sqrt(2 * k)
            t[0], t[1], t[2] = t[0] * (1 - k) + q * n[6], t[1] * (1 - k) + q * n[7], t[2] * (1 - k) + q * n[8]

    def _update_odometry_drift(self, dt: float, n: list[float]) -> None:
        """Visual-inertial drift: the error grows by nav_drift_per_m of each metre flown, along a
        direction that turns slowly (a 60 s Gauss-Markov), as scale and heading errors accumulate."""
        d = self._odo_dir
        k = dt / 60.0
        q = math.sqrt(2 * k)
        d[0], d[1], d[2] = d[0] * (1 - k) + q * n[3], d[1] * (1 - k) + q * n[4], d[2] * (1 - k) + 0.3 * q * n[5]
        norm = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        if norm < 1e-9 or self._landed:
            return
        step = self.config.nav_drift_per_m * math.sqrt(float(self._v @ self._v)) * dt / norm
        self._odo_err += step * d

    def _update_gimbal(self, dt: float) -> None:
        step = math.radians(self.config.gimbal_rate_dps) * dt
        self._gimbal += max(-step, min(step, self._gimbal_target - self._gimbal))

    def _unpowered(self, dt: float) -> None:
        if self._landed:
            self._v[:] = 0.0
            self._r = 0.0
            self._roll = self._pitch = 0.0
            return
        air = self._wind_mean + self._gust
        a = np.array([0.0, 0.0, G]) + self.config.drag_per_s * (air - self._v)
        self._integrate(a, dt)

    def _on_ground(self) -> None:
        self._v[:] = 0.0
        self._v_ref[:] = 0.0
        self._i_v[:] = 0.0
        self._r = 0.0
        self._roll = self._pitch = 0.0
        self._p[2] = 0.0
        if self._t - self._landed_since > self.config.disarm_delay_s:
            self._armed = False
            self.say(SEVERITY_INFO, "Disarming motors (auto)")

    def _fly(self, dt: float) -> None:
        # Scalar arithmetic: this runs at the physics rate, where numpy's per-call overhead dominates.
        c = self.config
        dx, dy, dz = self._fence_limit(self._guidance(dt), dt).tolist()
        rx, ry, rz = self._v_ref.tolist()
        vx, vy, vz = self._v.tolist()
        # first-order shaping of the reference velocity, acceleration limited
        k = dt / max(c.velocity_tau_s, dt)
        ax, ay, az = (dx - rx) * k, (dy - ry) * k, (dz - rz) * k
        h = math.hypot(ax, ay)
        lim = c.accel_xy_mps2 * dt
        if h > lim:
            ax, ay = ax * lim / h, ay * lim / h
        lim = c.accel_z_mps2 * dt
        az = max(-lim, min(lim, az))
        rx, ry, rz = rx + ax, ry + ay, rz + az
        self._v_ref[0], self._v_ref[1], self._v_ref[2] = rx, ry, rz
        # PI velocity loop (feed-forward of the reference's change) with tilt and thrust limits
        ex, ey, ez = rx - vx, ry - vy, rz - vz
        ix, iy, iz = self._i_v.tolist()
        ix, iy, iz = (max(-3.0, min(3.0, ix + ex * dt)), max(-3.0, min(3.0, iy + ey * dt)),
                      max(-3.0, min(3.0, iz + ez * dt)))
        self._i_v[0], self._i_v[1], self._i_v[2] = ix, iy, iz
        cx = ax / dt + c.vel_kp * ex + c.vel_ki * ix
        cy = ay / dt + c.vel_kp * ey + c.vel_ki * iy
        cz = az / dt + c.vel_kp * ez + c.vel_ki * iz
        a_max = G * math.tan(math.radians(c.angle_max_deg))
        h = math.hypot(cx, cy)
        if h > a_max:
            cx, cy = cx * a_max / h, cy * a_max / h
        cz = max(-G, min(0.8 * G, cz))
        self._a_cmd[0], self._a_cmd[1], self._a_cmd[2] = cx, cy, cz
        wx, wy, wz = self._wind_mean.tolist()
        gx, gy, gz = self._gust.tolist()
        tx, ty, tz = self._turb.tolist()
        kd = c.drag_per_s
        vx += (cx + kd * (wx + gx - vx) + tx) * dt
        vy += (cy + kd * (wy + gy - vy) + ty) * dt
        vz += (cz + kd * (wz + gz - vz) + tz) * dt
        self._move(vx, vy, vz, dt)
        # tilt from the commanded horizontal acceleration, in the body frame
        cyaw, syaw = math.cos(self._yaw), math.sin(self._yaw)
        pitch = math.atan2(-(cyaw * cx + syaw * cy), G)
        roll = math.atan2((-syaw * cx + cyaw * cy) * math.cos(pitch), G)
        # the attitude follows the commanded tilt with ATC_INPUT_TC, so its rates (which the gimbal's
        # lag leaves in the image) are those of a real airframe, not of a setpoint's step
        k = dt / max(c.attitude_tau_s, dt)
        roll, pitch = self._roll + (roll - self._roll) * k, self._pitch + (pitch - self._pitch) * k
        self._roll_rate = (roll - self._roll) / dt
        self._pitch_rate = (pitch - self._pitch) / dt
        self._roll, self._pitch = roll, pitch
        self._update_yaw(dt)

    def _integrate(self, a: np.ndarray, dt: float) -> None:
        vx, vy, vz = (self._v + a * dt).tolist()
        self._move(vx, vy, vz, dt)

    def _move(self, vx: float, vy: float, vz: float, dt: float) -> None:
        p = self._p
        p[0] += vx * dt
        p[1] += vy * dt
        z = float(p[2]) + vz * dt
        if z >= 0.0:  # ground contact
            p[2] = 0.0
            if vz > 0.0:
                self._v[:] = 0.0
                self._touchdown(vz)
                return
        else:
            p[2] = z
        self._v[0], self._v[1], self._v[2] = vx, vy, vz

    def _touchdown(self, speed: float) -> None:
        if self._landed:
            return
        self._landed = True
        self._landed_since = self._t
        self._v_ref[:] = 0.0
        self._i_v[:] = 0.0
        if speed > 3.0:
            self.say(SEVERITY_CRITICAL, f"Crash: hit the ground at {speed:.1f} m/s")
        else:
            self.say(SEVERITY_INFO, "Landed")
        if self._mode in ("LAND", "RTL") and self._armed:
            self._armed = False
            self.say(SEVERITY_INFO, "Disarming motors")
        self._sub = "hold"
        self._pos_target = self._est_p()

    def _update_yaw(self, dt: float) -> None:
        c = self.config
        rmax = math.radians(c.yaw_rate_max_dps)
        acc = math.radians(c.yaw_accel_dps2)
        if self._yaw_mode == "rate":
            r_des = self._yaw_rate_target
        else:
            r_des = sqrt_controller(wrap(self._yaw_target - self._est_yaw()), c.yaw_kp, acc, dt)
            r_des = max(-rmax, min(rmax, r_des))
        self._r += max(-acc * dt, min(acc * dt, r_des - self._r))
        self._yaw = wrap(self._yaw + self._r * dt)
