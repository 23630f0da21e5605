"""PID controller maths for Stage 1 coarse flight (no MAVLink here).

One ``PID`` per axis: derivative on measurement (no kick when the setpoint jumps), a first-order
filter on the derivative, output clamping, and anti-windup by conditional integration plus a clamp
on the integral term. Angular axes wrap their error with ``geometry.wrap_angle``.

``PoseController`` runs x, y, z (metres, drone frame), yaw and optionally gimbal pitch (radians) and
tells when every axis is within its tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rephoto.errors import ConfigError, check_fields
from rephoto.geometry import wrap_angle


@dataclass(frozen=True, kw_only=True)
class PIDConfig:
    kp: float = 0.8
    ki: float = 0.05
    kd: float = 0.1
    output_limit: float = 1.0  # |output| ≤ this (e.g. m/s or rad/s)
    integral_limit: float = 0.5  # |ki · integral| ≤ this
    derivative_tau: float = 0.1  # seconds; low-pass time constant on the derivative (0 = none)
    angular: bool = False  # wrap errors and measurement differences to [-pi, pi)

    def __post_init__(self) -> None:
        check_fields(self, {name: getattr(self, name) >= 0 for name in ("output_limit", "integral_limit",
                                                                        "derivative_tau")})


class PID:
    """Single-axis PID. ``update(setpoint, measurement, dt) -> command``."""

    def __init__(self, config: PIDConfig | None = None) -> None:
        self.config = config or PIDConfig()
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self._prev_measurement: float | None = None
        self._d_filtered = 0.0

    def _diff(self, a: float, b: float) -> float:
        d = a - b
        return float(wrap_angle(d)) if self.config.angular else d

    def error(self, setpoint: float, measurement: float) -> float:
        return self._diff(setpoint, measurement)

    def update(self, setpoint: float, measurement: float, dt: float) -> float:
        c = self.config
        if not dt > 0:
            raise ConfigError(f"PID dt must be positive, got {dt}")
        e = self._diff(setpoint, measurement)
        # derivative on measurement, filtered
        prev = self._prev_measurement
        d_raw = 0.0 if prev is None else -self._diff(measurement, prev) / dt
        alpha = dt / (c.derivative_tau + dt) if c.derivative_tau > 0 else 1.0
        self._d_filtered += alpha * (d_raw - self._d_filtered)
        self._prev_measurement = measurement

        p = c.kp * e
        d = c.kd * self._d_filtered
        # conditional integration: do not integrate further into saturation
        candidate = self.integral + e * dt
        i_term = c.ki * candidate
        if c.ki > 0:
            i_lim = c.integral_limit
            i_term = float(np.clip(i_term, -i_lim, i_lim))
            candidate = i_term / c.ki
        unclamped = p + i_term + d
        saturated = abs(unclamped) > c.output_limit
        if not (saturated and np.sign(unclamped) == np.sign(e)):
            self.integral = candidate
        out = p + c.ki * self.integral + d
        return float(np.clip(out, -c.output_limit, c.output_limit))


AXES = ("x", "y", "z", "yaw", "pitch")


@dataclass(frozen=True, kw_only=True)
class PoseControllerConfig:
    """Gains and tolerances for x, y, z (drone frame, metres) and yaw / gimbal pitch (radians)."""

    xyz: PIDConfig = field(default_factory=lambda: PIDConfig(kp=0.8, ki=0.05, kd=0.15, output_limit=1.0))
    yaw: PIDConfig = field(default_factory=lambda: PIDConfig(kp=1.0, ki=0.0, kd=0.05, output_limit=0.6, angular=True))
    pitch: PIDConfig = field(
        default_factory=lambda: PIDConfig(kp=1.0, ki=0.0, kd=0.0, output_limit=0.6, angular=True)
    )
    tol_xyz_m: float = 0.10
    tol_angle: float = math.radians(2.0)
    control_pitch: bool = True

    def __post_init__(self) -> None:
        check_fields(self, {"tol_xyz_m": self.tol_xyz_m > 0, "tol_angle": self.tol_angle > 0})


class PoseController:
    """x, y, z, yaw (and pitch) PIDs. States and targets are dicts keyed by ``AXES``."""

    def __init__(self, config: PoseControllerConfig | None = None) -> None:
        self.config = config or PoseControllerConfig()
        c = self.config
        self.pids = {"x": PID(c.xyz), "y": PID(c.xyz), "z": PID(c.xyz), "yaw": PID(c.yaw)}
        if c.control_pitch:
            self.pids["pitch"] = PID(c.pitch)

    def reset(self) -> None:
        for p in self.pids.values():
            p.reset()

    def step(self, target: dict[str, float], current: dict[str, float], dt: float) -> dict[str, float]:
        """Rate commands (m/s, rad/s) per controlled axis."""
        return {k: pid.update(target[k], current[k], dt) for k, pid in self.pids.items()}

    def errors(self, target: dict[str, float], current: dict[str, float]) -> dict[str, float]:
        return {k: pid.error(target[k], current[k]) for k, pid in self.pids.items()}

    def within_tolerance(self, target: dict[str, float], current: dict[str, float]) -> bool:
        e = self.errors(target, current)
        c = self.config
        pos = math.sqrt(e["x"] ** 2 + e["y"] ** 2 + e["z"] ** 2) <= c.tol_xyz_m
        ang = all(abs(e[k]) <= c.tol_angle for k in e if k in ("yaw", "pitch"))
        return pos and ang
