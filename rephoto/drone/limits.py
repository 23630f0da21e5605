"""Client-side limits on what the pipeline commands: a speed cap and a geofence box.

``GuardedDrone(drone, SafetyLimits(...))`` wraps a ``Drone`` (or anything with its methods) and
passes every call through, except the setpoints, which it limits *before* they are sent:

- ``send_velocity_body`` / ``send_velocity_ned``: the speed is scaled down to ``max_speed_m_s`` and
  the yaw rate clipped to ``max_yaw_rate``; with a fence, the velocity component that points out of
  the box is removed when the position ``lookahead_s`` ahead (from telemetry) would be closer than
  ``margin_m`` to a face (the component back inwards is kept);
- ``send_position_ned`` / ``goto_ned`` / ``move_body``: targets outside the shrunk box are clipped
  onto it (``refuse_outside=True`` raises ``FenceViolation`` instead, and nothing is sent);
- ``goto_ned`` / ``move_body`` / ``send_position_ned``: before a position move the autopilot is told the
  cap with ``drone.set_speed`` (MAV_CMD_DO_CHANGE_SPEED: ground, climb and descent speed), as the
  autopilot, not this wrapper, flies a position move. An autopilot limits horizontal and vertical speed
  separately, so the cap is split along the move's direction (neither part below about a quarter of
  the cap), with horizontal² + vertical² ≤ cap². It is sent again only when that split, the cap
  (``limits`` may be replaced) or the flight mode changes, or after velocity setpoints (ArduPilot goes
  back to its default speeds when GUIDED is entered, and may when it leaves velocity control).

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
from rephoto.errors import ConfigError, FenceViolation, check_fields

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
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
        check_fields(self, {
            "max_speed_m_s": math.isfinite(self.max_speed_m_s) and self.max_speed_m_s > 0,
            "max_yaw_rate": math.isfinite(self.max_yaw_rate) and self.max_yaw_rate > 0,
        }, "must be > 0")
        check_fields(self, {"margin_m": self.margin_m >= 0, "lookahead_s": self.lookahead_s >= 0}, "must be ≥ 0")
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
        self._speed_sent: tuple[float, float, float, str] | None = None  # (cap, horizontal, vertical, mode)
        self._warned_no_speed = False
        self.speed_sets = 0  # DO_CHANGE_SPEED rounds sent (each: climb, descent, ground)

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

    def speed_split(self, delta_ned: np.ndarray) -> tuple[float, float]:
        """(horizontal, vertical) speed limits for a move by ``delta_ned`` (3,): the cap split along it."""
        d = np.asarray(delta_ned, float).reshape(3)
        h, v = math.hypot(d[0], d[1]), abs(float(d[2]))
        n = math.hypot(h, v)
        a, b = (1.0, 1.0) if not (math.isfinite(n) and n > 1e-9) else (h / n, v / n)
        a, b = max(a, 0.25), max(b, 0.25)
        k = self.limits.max_speed_m_s / math.hypot(a, b)
        return math.floor(a * k * 1000) / 1000, math.floor(b * k * 1000) / 1000

    def _ensure_speed(self, delta_ned: np.ndarray, keep: bool = False) -> None:
        """Tell the autopilot the cap for a move by ``delta_ned`` unless it already has it (``keep``: any split
        already sent will do, for streams of setpoints)."""
        setter = getattr(self._drone, "set_speed", None)
        if setter is None:
            if not self._warned_no_speed:
                self._warned_no_speed = True
                logger.warning("safety: %s has no set_speed: position moves are not speed-capped",
                               type(self._drone).__name__)
            return
        mode = f"{getattr(self._drone.telemetry(), 'mode', '')}#{getattr(self._drone, 'mode_changes', 0)}"
        cap = self.limits.max_speed_m_s
        sent = self._speed_sent
        if keep and sent is not None and sent[0] == cap and sent[3] == mode:
            return
        xy, z = self.speed_split(delta_ned)
        if sent == (cap, xy, z, mode):
            return
        self._speed_sent = None  # unknown until the vehicle accepts it
        if setter(xy, z, z) is False:
            logger.warning("safety: the vehicle refused the vertical speed limit: climbs and descents are not capped")
        self._speed_sent = (cap, xy, z, mode)
        self.speed_sets += 1
        logger.debug("safety: speed limits %.2f m/s horizontal, %.2f m/s vertical (cap %.2f, %s)", xy, z, cap, mode)

    def send_velocity_body(self, vx: float, vy: float, vz: float, yaw_rate: float = 0.0) -> None:
        self._speed_sent = None  # velocity control may leave the autopilot's position speeds at their defaults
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
        self._speed_sent = None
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

    def _here(self) -> np.ndarray:
        return np.asarray(self._drone.telemetry().position_ned, float).reshape(3)

    def send_position_ned(self, position: np.ndarray, yaw: float | None = None) -> None:
        target = self._target(position)
        self._ensure_speed(target - self._here(), keep=True)
        self._drone.send_position_ned(target, yaw)

    def goto_ned(self, position: np.ndarray, yaw: float | None = None, timeout_s: float = 30.0,
                 tolerance_m: float | None = None) -> Any:
        target = self._target(position)
        self._ensure_speed(target - self._here())
        return self._drone.goto_ned(target, yaw, timeout_s, tolerance_m)

    def move_body(self, dx: float, dy: float, dz: float, dyaw: float = 0.0, timeout_s: float = 30.0,
                  tolerance_m: float | None = None) -> Any:
        tel = self._drone.telemetry()
        p, yaw = np.asarray(tel.position_ned, float), float(tel.yaw)
        if not (np.all(np.isfinite(p)) and math.isfinite(yaw)):
            self._ensure_speed(np.array([dx, dy, dz], float))  # the split only needs the move's shape
            return self._drone.move_body(dx, dy, dz, dyaw, timeout_s=timeout_s, tolerance_m=tolerance_m)
        target = self._target(p + geometry.frd_to_ned(np.array([dx, dy, dz], float), yaw))
        self._ensure_speed(target - p)
        d = geometry.ned_to_frd(target - p, yaw)
        return self._drone.move_body(float(d[0]), float(d[1]), float(d[2]), dyaw, timeout_s=timeout_s,
                                     tolerance_m=tolerance_m)
