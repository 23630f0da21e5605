"""ArduCopter's kinematic shaping of a GUIDED position target, horizontally.

ArduCopter does not hand a new position target to its position P loop as it is. ``AC_PosControl`` moves a
*desired* point toward it along a jerk-limited path (``shape_pos_vel_accel_xy`` in AP_Math/control.cpp), and
the P loop follows that point with its velocity fed forward. The path: a square-root velocity command of gain
k_v = jerk / accel toward the target (less the rate that command is already changing at), an acceleration
toward it at k_v, and the acceleration's change limited by the jerk. Near the target that is critically damped
at k_v: 2 /s with PSC_JERK_XY 5 m/s³ and WPNAV_ACCEL 2.5 m/s², so a 5 cm step is half done after 0.84 s. A bare
P loop of 1 /s behind our 0.2 s velocity reference is half done after 0.62 s, and it asked the hover to answer
every small retarget of the capture servo sooner than the firmware does.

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


def _limit(x: float, y: float, length: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    return (x * length / n, y * length / n) if n > length > 0.0 else (x, y)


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
            # less the rate at which that command already changes, as velocity (sqrt_controller_accel / k_v)
            linear = self.accel / (self.k_v * self.k_v)
            rate = self.k_v if d <= linear else self.accel / max(cmd, 1e-9)
            closing = vx * ux + vy * uy
            cx, cy = cx - rate * closing * ux / self.k_v, cy - rate * closing * uy / self.k_v
            cx, cy = cx - (vx - closing * ux), cy - (vy - closing * uy)  # and the cross-track velocity
        cx, cy = _limit(cx, cy, speed)
        tx, ty = _limit((cx - vx) * self.k_v, (cy - vy) * self.k_v, self.accel)
        jx, jy = _limit(tx - ax, ty - ay, self.jerk * dt)
        ax, ay = ax + jx, ay + jy
        self.p = (px + vx * dt + 0.5 * ax * dt * dt, py + vy * dt + 0.5 * ay * dt * dt)
        self.v = (vx + ax * dt, vy + ay * dt)
        self.a = (ax, ay)
