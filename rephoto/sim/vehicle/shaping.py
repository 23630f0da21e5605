"""ArduCopter's kinematic shaping of a GUIDED position target, horizontally.

ArduCopter does not hand a new position target to its position P loop as it is. ``AC_PosControl`` moves a
*desired* point toward it along a jerk-limited path (``shape_pos_vel_accel_xy`` in AP_Math/control.cpp), and
the P loop follows that point with its velocity fed forward. The path: a square-root velocity command of gain
k_v = jerk / accel along the error (less, while closing, the rate at which that command already falls), an
acceleration toward it at k_v, and the acceleration's change limited by the jerk. Near the target that is
critically damped at k_v: 2 /s with PSC_JERK_XY 5 m/s³ and WPNAV_ACCEL 2.5 m/s², so the desired point is half
way through a 5 cm step after 0.84 s, and our vehicle following it after 1.0 s (``tests/sim/test_vehicle_shaping``;
the firmware, hovering under ``paper``: 0.8–1.4 s). Our bare loop (P 1/s behind a 0.2 s velocity reference) was
half way after 0.84 s, and its jerk in a long move 2–3 times the firmware's (docs/FIRMWARE.md).

Two simplifications: the acceleration is limited by its length, not braking first (``limit_accel_corner_xy``),
and the point's leash to the vehicle is applied after the step rather than inside the P loop.
Scalars, not numpy: this runs at the physics rate.
"""

from __future__ import annotations

import math


def sqrt_controller(error: float, p: float, accel: float, dt: float) -> float:
    """ArduPilot's sqrt_controller: linear near zero, constant-deceleration profile far away."""
    if accel <= 0:
        out = error * p
    else:
        linear = accel / (p * p)
        a = abs(error)
        out = math.copysign(math.sqrt(2.0 * accel * (a - linear / 2.0)), error) if a > linear else error * p
    # never ask for more than closes the error in one step
    return max(-abs(error) / dt, min(abs(error) / dt, out))


def limit_length(x: float, y: float, length: float) -> tuple[float, float]:
    """(x, y) shortened to at most ``length``."""
    n = math.hypot(x, y)
    return (x * length / n, y * length / n) if n > length > 0.0 else (x, y)


def leash_length(speed: float, p: float, accel: float) -> float:
    """The position error at which ``sqrt_controller`` asks for ``speed`` (ArduPilot's inv_sqrt_controller)."""
    if speed <= accel / p:
        return speed / p
    return 0.5 * accel / (p * p) + speed * speed / (2.0 * accel)


class HorizontalShaper:
    """The desired point (position, velocity, acceleration; north and east) on its way to the target."""

    def __init__(self, accel_mps2: float, jerk_mps3: float) -> None:
        self.accel = float(accel_mps2)
        self.jerk = float(jerk_mps3)
        self.k_v = self.jerk / self.accel
        self.p = (0.0, 0.0)
        self.v = (0.0, 0.0)
        self.a = (0.0, 0.0)

    def reset(self, position: tuple[float, float], velocity: tuple[float, float]) -> None:
        """Start from where the vehicle is, moving as it moves (entering position control)."""
        self.p, self.v, self.a = tuple(position), tuple(velocity), (0.0, 0.0)

    def step(self, target: tuple[float, float], speed: float, dt: float) -> None:
        (px, py), (vx, vy), (ax, ay) = self.p, self.v, self.a
        ex, ey = target[0] - px, target[1] - py
        d = math.hypot(ex, ey)
        cx = cy = 0.0
        if d > 1e-9:
            ux, uy = ex / d, ey / d
            cmd = sqrt_controller(d, self.k_v, self.accel, dt)
            cx, cy = ux * cmd, uy * cmd
            closing = vx * ux + vy * uy
            if closing > 0.0:  # less the rate at which that command falls, as velocity (sqrt_controller_accel / k_v)
                linear = self.accel / (self.k_v * self.k_v)
                rate = self.k_v if d <= linear else self.accel / max(cmd, 1e-9)
                cx, cy = cx - rate * closing * ux / self.k_v, cy - rate * closing * uy / self.k_v
        cx, cy = limit_length(cx, cy, speed)
        tx, ty = limit_length((cx - vx) * self.k_v, (cy - vy) * self.k_v, self.accel)
        jx, jy = limit_length(tx - ax, ty - ay, self.jerk * dt)
        ax, ay = ax + jx, ay + jy
        self.p = (px + vx * dt + 0.5 * ax * dt * dt, py + vy * dt + 0.5 * ay * dt * dt)
        self.v = (vx + ax * dt, vy + ay * dt)
        self.a = (ax, ay)

    def leash(self, vehicle: tuple[float, float], length: float) -> None:
        """Keep the desired point within ``length`` of the vehicle."""
        dx, dy = limit_length(self.p[0] - vehicle[0], self.p[1] - vehicle[1], length)
        self.p = (vehicle[0] + dx, vehicle[1] + dy)
