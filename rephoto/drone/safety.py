"""Client-side limits on what the pipeline commands: a speed cap and a geofence box.

``GuardedDrone(drone, SafetyLimits(...))`` wraps a ``Drone`` (or anything with its methods) and
passes every call through, except the setpoints, which it limits *before* they are sent:

- ``send_velocity_body`` / ``send_velocity_ned``: the speed is scaled down to ``max_speed_m_s`` and
  the yaw rate clipped to ``max_yaw_rate``; with a fence, the velocity component that points out of
  the box is removed when the position ``lookahead_s`` ahead (from telemetry) would be closer than
  ``margin_m`` to a face (the component back inwards is kept);
- ``send_position_ned`` / ``goto_ned`` / ``move_body``: targets outside the shrunk box are clipped
  onto it (``refuse_outside=True`` raises ``FenceViolation`` instead).

The autopilot keeps its own fence; this one holds even when the vehicle's is off or different. Every
limit applied is counted in ``clamps`` (by kind) and logged at debug level.
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError, RephotoError

logger = logging.getLogger(__name__)


class FenceViolation(RephotoError):
    """A position setpoint outside the geofence, refused."""


@dataclass(frozen=True)
class SafetyLimits:
    """Speed cap (m/s, horizontal and vertical together), yaw-rate cap (rad/s), optional NED fence box."""

    max_speed_m_s: float = 1.0
    max_yaw_rate: float = 0.6
    fence_min_ned: tuple[float, float, float] | None = None
    fence_max_ned: tuple[float, float, float] | None = None
    margin_m: float = 0.3
    lookahead_s: float = 1.0
    refuse_outside: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_speed_m_s) and self.max_speed_m_s > 0):
            raise ConfigError(f"SafetyLimits.max_speed_m_s must be > 0, got {self.max_speed_m_s!r}")
        if not (math.isfinite(self.max_yaw_rate) and self.max_yaw_rate > 0):
            raise ConfigError(f"SafetyLimits.max_yaw_rate must be > 0, got {self.max_yaw_rate!r}")
        if self.margin_m < 0 or self.lookahead_s < 0:
            raise ConfigError(f"SafetyLimits: margin_m and lookahead_s ≥ 0, got {self.margin_m}, {self.lookahead_s}")
        if (self.fence_min_ned is None) != (self.fence_max_ned is None):
            raise ConfigError("SafetyLimits: give both fence_min_ned and fence_max_ned, or neither")
        if self.fence_min_ned is not None:
            lo, hi = self.box
            if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(np.r_[lo, hi])) or np.any(hi <= lo):
                raise ConfigError(f"SafetyLimits: fence box {self.fence_min_ned}..{self.fence_max_ned} is empty "
                                  f"after the {self.margin_m} m margin")

    @property
    def has_fence(self) -> bool:
        return self.fence_min_ned is not None

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The fence box shrunk by the margin: (min NED, max NED), each (3,)."""
        assert self.fence_min_ned is not None and self.fence_max_ned is not None
        m = self.margin_m
        return np.asarray(self.fence_min_ned, float) + m, np.asarray(self.fence_max_ned, float) - m

    def inside(self, p_ned: np.ndarray) -> bool:
        if not self.has_fence:
            return True
        lo, hi = self.box
        p = np.asarray(p_ned, float).reshape(3)
        return bool(np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9))

    def clip_position(self, p_ned: np.ndarray) -> np.ndarray:
        p = np.asarray(p_ned, float).reshape(3)
        if not self.has_fence:
            return p
        lo, hi = self.box
        return np.clip(p, lo, hi)

    def limit_velocity_ned(self, v_ned: np.ndarray, p_ned: np.ndarray | None) -> tuple[np.ndarray, list[str]]:
        """The velocity (3,) NED after the fence and speed limits, and what was limited."""
        v = np.asarray(v_ned, float).reshape(3).copy()
        why: list[str] = []
        if self.has_fence and p_ned is not None and np.all(np.isfinite(p_ned)):
            lo, hi = self.box
            ahead = np.asarray(p_ned, float) + v * self.lookahead_s
            out = ((ahead < lo) & (v < 0)) | ((ahead > hi) & (v > 0))
            if np.any(out):
                v[out] = 0.0
                why.append("fence")
        speed = float(np.linalg.norm(v))
        if speed > self.max_speed_m_s:
            v *= self.max_speed_m_s / speed
            why.append("speed")
        return v, why


class GuardedDrone:
    """A drone whose setpoints go through ``SafetyLimits`` first; everything else passes through."""

    def __init__(self, drone: Any, limits: SafetyLimits) -> None:
        self._drone = drone
        self.limits = limits
        self.clamps: collections.Counter[str] = collections.Counter()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._drone, name)

    @property
    def inner(self) -> Any:
        return self._drone

    def _note(self, why: list[str]) -> None:
        for w in why:
            self.clamps[w] += 1
        if why:
            logger.debug("safety: setpoint limited (%s)", ", ".join(why))

    def _rate(self, yaw_rate: float) -> float:
        r = float(np.clip(yaw_rate, -self.limits.max_yaw_rate, self.limits.max_yaw_rate))
        if r != yaw_rate:
            self._note(["yaw_rate"])
        return r

    def send_velocity_body(self, vx: float, vy: float, vz: float, yaw_rate: float = 0.0) -> None:
        tel = self._drone.telemetry()
        yaw = float(getattr(tel, "yaw", math.nan))
        v_body = np.array([vx, vy, vz], float)
        if math.isfinite(yaw):
            v_ned, why = self.limits.limit_velocity_ned(geometry.frd_to_ned(v_body, yaw), tel.position_ned)
            v_body = geometry.ned_to_frd(v_ned, yaw)
        else:  # no attitude: the fence cannot be checked; stop unless there is no fence
            v_body, why = self.limits.limit_velocity_ned(v_body, None)
            if self.limits.has_fence and np.any(v_body != 0):
                v_body, why = np.zeros(3), [*why, "fence"]
        self._note(why)
        self._drone.send_velocity_body(float(v_body[0]), float(v_body[1]), float(v_body[2]), self._rate(yaw_rate))

    def send_velocity_ned(self, vn: float, ve: float, vd: float, yaw_rate: float = 0.0) -> None:
        v = np.array([vn, ve, vd], float)
        if np.any(v != 0):
            v, why = self.limits.limit_velocity_ned(v, self._drone.telemetry().position_ned)
            self._note(why)
        self._drone.send_velocity_ned(float(v[0]), float(v[1]), float(v[2]), self._rate(yaw_rate))

    def _target(self, p_ned: np.ndarray) -> np.ndarray:
        p = np.asarray(p_ned, float).reshape(3)
        if self.limits.inside(p):
            return p
        if self.limits.refuse_outside:
            self._note(["fence_refused"])
            lo, hi = self.limits.box
            raise FenceViolation(f"setpoint {np.round(p, 2).tolist()} is outside the fence box "
                                 f"{np.round(lo, 2).tolist()}..{np.round(hi, 2).tolist()}")
        self._note(["fence"])
        return self.limits.clip_position(p)

    def send_position_ned(self, position: np.ndarray, yaw: float | None = None) -> None:
        self._drone.send_position_ned(self._target(position), yaw)

    def goto_ned(self, position: np.ndarray, yaw: float | None = None, timeout_s: float = 30.0,
                 tolerance_m: float | None = None) -> Any:
        return self._drone.goto_ned(self._target(position), yaw, timeout_s, tolerance_m)

    def move_body(self, dx: float, dy: float, dz: float, dyaw: float = 0.0, timeout_s: float = 30.0,
                  tolerance_m: float | None = None) -> Any:
        tel = self._drone.telemetry()
        p, yaw = np.asarray(tel.position_ned, float), float(tel.yaw)
        if not (np.all(np.isfinite(p)) and math.isfinite(yaw)):
            return self._drone.move_body(dx, dy, dz, dyaw, timeout_s=timeout_s)
        target = self._target(p + geometry.frd_to_ned(np.array([dx, dy, dz], float), yaw))
        d = geometry.ned_to_frd(target - p, yaw)
        return self._drone.move_body(float(d[0]), float(d[1]), float(d[2]), dyaw, timeout_s=timeout_s)
