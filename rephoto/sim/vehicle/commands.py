"""The command API: the :class:`Vehicle` itself (modes, arm, takeoff, setpoints, gimbal, the step)."""

from __future__ import annotations

import logging
import math

import numpy as np

from rephoto.errors import ConfigError
from rephoto.sim.vehicle.config import (
    ACCEPTED,
    ARMABLE_MODES,
    FENCE_TYPE_ALT_MAX,
    FENCE_TYPE_POLYGON,
    MODES,
    SEVERITY_INFO,
    SEVERITY_WARNING,
    Ack,
    VehicleConfig,
    VehicleState,
)
from rephoto.sim.vehicle.dynamics import DynamicsMixin, WindConfig
from rephoto.sim.vehicle.failsafes import FailsafeMixin
from rephoto.sim.vehicle.fence import Fence, Zones
from rephoto.sim.vehicle.guidance import GuidanceMixin, fmt, wrap
from rephoto.sim.vehicle.shaping import HorizontalShaper
from rephoto.sim.vehicle.wander import EstimateWander

logger = logging.getLogger("rephoto.sim.vehicle")


class Vehicle(DynamicsMixin, GuidanceMixin, FailsafeMixin):
    """The simulated copter. Call :meth:`step` at ``config.dt_s``; commands return an :class:`Ack`.

    Not thread-safe: one thread steps it and calls its commands (the autopilot loop).
    """

    def __init__(
        self,
        config: VehicleConfig | None = None,
        fence: Fence | None = None,
        wind: WindConfig | None = None,
        seed: int = 0,
        start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.config = config or VehicleConfig()
        self.fence = fence or Fence()
        self.wind = wind or WindConfig()
        c = self.config
        self._rng = np.random.default_rng(seed)
        self._noise: list[list[float]] = []
        self._noise_i = 0
        self._extra_rng = np.random.default_rng([seed, 1])
        self._extra: list[list[float]] = []
        self._extra_i = 0
        self._t = 0.0
        self._p = np.array(start_ned, dtype=float)
        self._p[2] = min(self._p[2], 0.0)
        self._v = np.zeros(3)
        self._yaw = float(c.initial_yaw)
        self._yaw_err = 0.0  # heading-estimate error (compass), radians
        self._r = 0.0
        self._roll = self._pitch = 0.0
        self._roll_rate = self._pitch_rate = 0.0
        self._nav = EstimateWander(c.nav_drift_m, 0.3 * c.nav_drift_m if c.nav_drift_vertical_m is None
                                   else c.nav_drift_vertical_m, c.nav_drift_tau_s, c.nav_drift_order,
                                   c.nav_fast_m, c.nav_fast_vertical_m, c.nav_fast_tau_s)
        self._nav.settle(np.random.default_rng([seed, 2]))  # the receiver was on before take-off
        self._nav_err = self._nav.err
        self._odo_err = np.zeros(3)  # odometry drift (nav_drift_per_m), along _odo_dir
        self._odo_dir = np.zeros(3)
        self._jitter = np.zeros(3)  # camera vibration (roll, pitch, yaw), radians
        self._gust = np.zeros(3)
        self._wind_mean = self.wind.mean_ned()
        self._turb = np.zeros(3)
        self._v_ref = np.zeros(3)
        self._a_ff = np.zeros(3)
        self._i_v = np.zeros(3)
        self._a_cmd = np.zeros(3)
        self._armed = False
        self._landed = bool(self._p[2] >= -1e-6)
        self._mode = "STABILIZE"
        self._home = self._p.copy()
        self._landed_since = 0.0
        # guidance
        self._sub = "hold"  # hold | position | velocity | takeoff
        self._pos_target = self._est_p()
        self._vel_target = np.zeros(3)
        self._vel_ff = np.zeros(3)
        self._vel_time = 0.0
        self._shaper = HorizontalShaper(c.accel_xy_mps2, c.jerk_xy_mps3)
        self._shaping = False  # the shaper's desired point is the one the position loop follows
        self._yaw_mode = "hold"  # hold | angle | rate
        self._yaw_target = self._est_yaw()
        self._yaw_rate_target = 0.0
        self._speed_xy, self._speed_up, self._speed_down = c.speed_xy_mps, c.speed_up_mps, c.speed_down_mps
        # GUIDED position control running since the last take-off, velocity target or mode change: as Copter's
        # pos_control_start, the first position target after those starts from the default speeds
        self._pos_control = False
        self._rtl_phase = ""
        self._rtl_alt = 0.0
        self._rtl_loiter_until = 0.0
        # gimbal
        self._gimbal = 0.0
        self._gimbal_target = 0.0
        # failsafes and battery
        self._gcs_seen = False
        self._gcs_last = 0.0
        self._failsafe = ""
        self._consumed_mah = 0.0
        self._current = 0.0
        self._battery_warned = False
        self._fence_breached = False
        self.zones = Zones()  # polygon and circle fence zones uploaded over MAVLink
        self._messages: list[tuple[int, str]] = []
        self._last_said: dict[str, float] = {}

    # ---- reading ------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def landed(self) -> bool:
        return self._landed

    def _est_p(self) -> np.ndarray:
        return self._p + self._nav_err + self._odo_err

    def _camera_residual(self) -> tuple[float, float, float]:
        lag = self.config.gimbal_lag_s
        j = self._jitter
        return (float(j[0] + lag * self._roll_rate), float(j[1] + lag * self._pitch_rate), float(j[2]))

    def _est_yaw(self) -> float:
        return wrap(self._yaw + self._yaw_err)

    def state(self) -> VehicleState:
        c = self.config
        soc = self._soc()
        volts = c.battery_cells * (3.5 + 0.7 * soc) - 0.01 * c.battery_cells * self._current
        return VehicleState(
            time_s=self._t,
            position_ned=self._p.copy(),
            velocity_ned=self._v.copy(),
            est_position_ned=self._est_p(),
            est_velocity_ned=self._v.copy(),
            roll=self._roll,
            pitch=self._pitch,
            yaw=self._yaw,
            est_yaw=self._est_yaw(),
            roll_rate=self._roll_rate,
            pitch_rate=self._pitch_rate,
            yaw_rate=self._r,
            gimbal_pitch=self._gimbal,
            armed=self._armed,
            mode=self._mode,
            landed=self._landed,
            battery_voltage=volts,
            battery_current_a=self._current,
            battery_remaining_pct=100.0 * soc,
            failsafe=self._failsafe,
            home_ned=self._home.copy(),
            camera_residual=self._camera_residual(),
        )

    def pop_messages(self) -> list[tuple[int, str]]:
        """STATUSTEXT-style (severity, text) messages since the last call."""
        out, self._messages = self._messages, []
        return out

    def say(self, severity: int, text: str, key: str | None = None, period_s: float = 5.0) -> None:
        """Queue a message; with ``key``, at most one per ``period_s`` of sim time."""
        if key is not None:
            last = self._last_said.get(key)
            if last is not None and self._t - last < period_s:
                return
            self._last_said[key] = self._t
        logger.info("vehicle: %s", text)
        self._messages.append((severity, text))

    # ---- commands -----------------------------------------------------------------------------

    def gcs_heartbeat(self) -> None:
        """A ground-station HEARTBEAT arrived."""
        self._gcs_seen = True
        self._gcs_last = self._t
        if self._failsafe == "gcs":
            self._failsafe = ""
            self.say(SEVERITY_INFO, "GCS Failsafe Cleared")

    def set_mode(self, mode: str) -> Ack:
        mode = mode.upper()
        if mode not in MODES:
            return Ack("denied", f"mode {mode} not supported")
        if mode == self._mode:
            return ACCEPTED
        self._enter_mode(mode)
        return ACCEPTED

    def _enter_mode(self, mode: str) -> None:
        self._mode = mode
        self._pos_control = False
        if mode == "GUIDED":  # as Copter: entering GUIDED starts from the default speeds (DO_CHANGE_SPEED is undone)
            self._default_speeds()
        self._yaw_mode = "hold"
        self._yaw_target = self._est_yaw()
        if mode == "RTL":
            self._rtl_phase = "climb"
            ceiling = self.ceiling_alt_m()
            alt = max(-self._est_p()[2], min(self.config.rtl_alt_m, ceiling))
            self._rtl_alt = min(alt, ceiling)
            self._pos_target = np.array([*self._est_p()[:2], -self._rtl_alt])
        elif mode == "LAND":
            self._pos_target = self._stopping_point()
        else:
            self._hold_here()
        logger.info("vehicle: mode %s", mode)  # no STATUSTEXT: the firmware's HEARTBEAT alone says it

    def arm(self, force: bool = False) -> Ack:
        if self._armed:
            return ACCEPTED
        if not force:  # the mode and being on the ground are Copter's arm checks; then the pre-arm checks
            if self._mode not in ARMABLE_MODES:
                return self._reject(f"Arm: mode {self._mode} not armable")
            if not self._landed:
                return self._reject("Arm: not on the ground")
            reason = self.prearm_failure()
            if reason:
                return self._reject("Arm: " + reason)
        self._armed = True
        self._home = self._est_p()
        self._landed_since = self._t
        self._hold_here()
        self.say(SEVERITY_INFO, "Arming motors")
        return ACCEPTED

    def prearm_failure(self) -> str:
        """Why the pre-arm checks (SYS_STATUS's PREARM_CHECK bit) fail now, "" when they pass: the fence and the
        battery; ARMING_CHECK 0 skips them. As the firmware, the mode is not one of them (:meth:`arm` checks it, and
        being on the ground), and armed it is "": its SYS_STATUS keeps the result of the checks before arming."""
        if self._armed:
            return ""
        c = self.config
        if c.arming_check == 0:
            return ""
        p = self._est_p()
        if self.fence_breached(p):
            return "outside the fence"
        if c.battery_failsafe_pct > 0 and 100 * self._soc() <= c.battery_failsafe_pct:
            return "battery low"
        return ""

    def fence_breached(self, p_ned: np.ndarray | None = None) -> bool:
        """``p_ned`` (default: the true position) is outside the fence box, an uploaded zone or above FENCE_ALT_MAX
        (each where enabled)."""
        p = self._p if p_ned is None else p_ned
        box = self.fence.enabled and not self.fence.contains(p)
        return box or not self.active_zones().allows(p) or float(self._home[2]) - float(p[2]) > self._alt_max()

    def active_zones(self) -> Zones:
        """The uploaded zones where FENCE_ENABLE and FENCE_TYPE's polygon bit turn them on (else none)."""
        c = self.config
        return self.zones if c.fence_enable and c.fence_type & FENCE_TYPE_POLYGON else Zones()

    def _alt_max(self) -> float:
        """FENCE_ALT_MAX above home where FENCE_ENABLE and FENCE_TYPE's altitude bit turn it on (else inf)."""
        c = self.config
        return c.fence_alt_max_m if c.fence_enable and c.fence_type & FENCE_TYPE_ALT_MAX else math.inf

    def ceiling_alt_m(self) -> float:
        """The highest altitude above the ground it may fly: the box's ceiling and FENCE_ALT_MAX, less the margin."""
        box = self.fence.ceiling_alt_m if self.fence.enabled else math.inf
        return min(box, self._alt_max() - float(self._home[2]) - self.fence.margin_m)

    def _target_outside_fence(self, p: np.ndarray) -> bool:
        """As Copter's check_destination_within_fence: a GUIDED target outside an enabled zone or above
        FENCE_ALT_MAX (the site's box clamps instead, see :meth:`set_position_target`)."""
        return not self.active_zones().allows(p) or float(self._home[2]) - float(p[2]) > self._alt_max()

    def set_zones(self, zones: Zones) -> Ack:
        """Replace the uploaded fence zones (an empty :class:`Zones` clears them)."""
        self.zones = zones
        self.say(SEVERITY_INFO, f"Fence: {len(zones.zones)} zones loaded")
        return ACCEPTED

    def disarm(self, force: bool = False) -> Ack:
        if not self._armed:
            return ACCEPTED
        if not self._landed and not force:
            return self._reject("Disarm: vehicle is flying")
        self._armed = False
        self.say(SEVERITY_INFO, "Disarming motors")
        return ACCEPTED

    def takeoff(self, alt_m: float, mode: str = "GUIDED") -> Ack:
        """Climb to ``alt_m`` above home (in ``mode``: GUIDED, or AUTO for a mission's takeoff item; armed, on the
        ground)."""
        if not math.isfinite(alt_m) or alt_m <= 0:
            return self._reject(f"Takeoff: bad altitude {alt_m!r}", "denied")
        if self._mode != mode:
            return self._reject(f"Takeoff: mode {self._mode}, need {mode}", "failed")
        if not self._armed:
            return self._reject("Takeoff: not armed", "failed")
        if not self._landed:
            return self._reject("Takeoff: already flying", "failed")
        ceiling = self.ceiling_alt_m()
        if alt_m > ceiling:
            self.say(SEVERITY_WARNING, f"Takeoff alt clamped to fence {ceiling:.1f} m")
            alt_m = ceiling
        self._landed = False
        self._sub = "takeoff"
        self._pos_control = False
        p = self._est_p()
        self._pos_target = np.array([p[0], p[1], self._home[2] - alt_m])
        self._vel_ff = np.zeros(3)
        self.say(SEVERITY_INFO, f"Takeoff to {alt_m:.1f} m")
        return ACCEPTED

    def land(self) -> Ack:
        return self.set_mode("LAND")

    def rtl(self) -> Ack:
        return self.set_mode("RTL")

    def set_speed(self, speed_mps: float | None, axis: str = "xy") -> Ack:
        """DO_CHANGE_SPEED: the GUIDED speed limit for position targets on ``axis`` ("xy" horizontal, "up"
        climb, "down" descent), at most the configured maximum; None: back to the default."""
        c = self.config
        top = {"xy": c.speed_xy_mps, "up": c.speed_up_mps, "down": c.speed_down_mps}.get(axis)
        if top is None:
            return self._reject(f"Speed: unknown axis {axis!r}", "denied")
        if speed_mps is None:
            speed_mps = top
        if not math.isfinite(speed_mps) or speed_mps <= 0:
            return self._reject(f"Speed: bad value {speed_mps!r}", "denied")
        value = min(speed_mps, top)
        setattr(self, f"_speed_{axis}", value)
        if speed_mps > top:
            self.say(SEVERITY_WARNING, f"Speed {axis} clamped to {value:.1f} m/s")
        return ACCEPTED

    def _default_speeds(self) -> None:
        c = self.config
        self._speed_xy, self._speed_up, self._speed_down = c.speed_xy_mps, c.speed_up_mps, c.speed_down_mps

    def _guided_ok(self, what: str, mode: str = "GUIDED") -> bool:
        """Whether a target may be followed now; as the firmware, an ignored one is not announced (no STATUSTEXT:
        a client must watch the mode, see docs/FIRMWARE.md), only logged."""
        if self._mode != mode:
            logger.debug("%s ignored: mode %s", what, self._mode)
            return False
        if not self._armed or self._landed:
            logger.debug("%s ignored: not flying, take off first", what)
            return False
        return True

    def set_position_target(
        self,
        position_ned: np.ndarray | None,
        velocity_ned: np.ndarray | None = None,
        yaw: float | None = None,
        yaw_rate: float | None = None,
        mode: str = "GUIDED",
        refuse_outside_fence: bool = True,
    ) -> Ack:
        """GUIDED position target (shape (3,), estimate frame) with optional velocity feed-forward.

        Without a position, this is a velocity target. Out-of-range values are clamped and reported.
        ``mode="AUTO"``: a mission's waypoint (position only). A GUIDED target outside the uploaded fence or
        above FENCE_ALT_MAX is ignored, as the firmware does; ``refuse_outside_fence=False`` (DO_REPOSITION, still
        kinder than the firmware: docs/FIRMWARE.md) flies toward it and stops at the fence instead.
        """
        if position_ned is None:
            if velocity_ned is None:
                return self.set_yaw_only(yaw, yaw_rate)
            return self.set_velocity_target(velocity_ned, yaw, yaw_rate)
        p = np.asarray(position_ned, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            self.say(SEVERITY_WARNING, "Setpoint rejected: position not finite", key="nan-pos")
            return self._reject("position not finite", "denied", say=False)
        if not self._guided_ok("Position target", mode):
            return Ack("temporarily_rejected", f"not flying in {mode}")
        if mode == "GUIDED" and refuse_outside_fence and self._target_outside_fence(p):  # the firmware ignores it
            logger.debug("position target %s outside the fence: ignored", fmt(p))
            return Ack("denied", "target outside the fence")
        if mode == "GUIDED" and not self._pos_control:  # position control restarts at its default speeds
            self._default_speeds()
            self._pos_control = True
        if self.fence.enabled:
            q = self.fence.clamp(p)
            if np.any(np.abs(q - p) > 1e-6):
                self.say(SEVERITY_WARNING, "Fence: target clamped to " + fmt(q), key="fence-target", period_s=1.0)
            p = q
        self._sub = "position"
        self._pos_target = p
        self._vel_ff = self._clamp_velocity(velocity_ned) if velocity_ned is not None else np.zeros(3)
        self._set_yaw_mode(yaw, yaw_rate)
        return ACCEPTED

    def set_velocity_target(
        self, velocity_ned: np.ndarray, yaw: float | None = None, yaw_rate: float | None = None
    ) -> Ack:
        """GUIDED velocity target (shape (3,), NED m/s); it lapses after ``velocity_timeout_s``."""
        v = np.asarray(velocity_ned, dtype=float).reshape(3)
        if not np.all(np.isfinite(v)):
            self.say(SEVERITY_WARNING, "Setpoint rejected: velocity not finite", key="nan-vel")
            return Ack("denied", "velocity not finite")
        if not self._guided_ok("Velocity target"):
            return Ack("temporarily_rejected", "not flying in GUIDED")
        self._sub = "velocity"
        self._pos_control = False
        self._vel_target = self._clamp_velocity(v)
        self._vel_time = self._t
        self._set_yaw_mode(yaw, yaw_rate)
        return ACCEPTED

    def set_yaw_only(self, yaw: float | None, yaw_rate: float | None) -> Ack:
        if not self._guided_ok("Yaw target"):
            return Ack("temporarily_rejected", "not flying in GUIDED")
        self._set_yaw_mode(yaw, yaw_rate)
        if yaw_rate is not None and yaw is None:
            self._vel_time = self._t
        return ACCEPTED

    def set_yaw(self, yaw: float, relative: bool = False, direction: int = 0) -> Ack:
        """CONDITION_YAW: turn to ``yaw`` (or by ``yaw`` when relative; direction −1 ccw, 1 cw)."""
        if not math.isfinite(yaw):
            return Ack("denied", "yaw not finite")
        if not self._guided_ok("Yaw"):
            return Ack("temporarily_rejected", "not flying in GUIDED")
        if relative:
            yaw = self._est_yaw() + (abs(yaw) * direction if direction else yaw)
        self._set_yaw_mode(yaw, None)
        return ACCEPTED

    def _set_yaw_mode(self, yaw: float | None, yaw_rate: float | None) -> None:
        rmax = math.radians(self.config.yaw_rate_max_dps)
        if yaw is not None and math.isfinite(yaw):
            self._yaw_mode = "angle"
            self._yaw_target = wrap(yaw)
        elif yaw_rate is not None and math.isfinite(yaw_rate):
            if abs(yaw_rate) > rmax:
                self.say(SEVERITY_WARNING, f"Yaw rate clamped to {math.degrees(rmax):.0f} deg/s", key="yaw-clamp")
            self._yaw_mode = "rate"
            self._yaw_rate_target = max(-rmax, min(rmax, yaw_rate))
        elif self._yaw_mode == "rate":
            self._yaw_mode = "hold"
            self._yaw_target = self._est_yaw()

    def _clamp_velocity(self, v: np.ndarray) -> np.ndarray:
        c = self.config
        v = np.asarray(v, dtype=float).reshape(3).copy()
        clamped = False
        h = math.hypot(v[0], v[1])
        if h > c.speed_xy_mps:
            v[:2] *= c.speed_xy_mps / h
            clamped = True
        if v[2] < -c.speed_up_mps or v[2] > c.speed_down_mps:
            v[2] = max(-c.speed_up_mps, min(c.speed_down_mps, v[2]))
            clamped = True
        if clamped:
            self.say(SEVERITY_WARNING, "Velocity clamped to " + fmt(v), key="vel-clamp")
        return v

    def set_gimbal_pitch(self, pitch: float) -> Ack:
        """Gimbal pitch target in radians, positive up, clamped to the gimbal's range."""
        if not math.isfinite(pitch):
            return Ack("denied", "gimbal pitch not finite")
        c = self.config
        lo, hi = math.radians(c.gimbal_pitch_min_deg), math.radians(c.gimbal_pitch_max_deg)
        if not lo <= pitch <= hi:
            self.say(SEVERITY_WARNING, f"Gimbal pitch clamped to {math.degrees(max(lo, min(hi, pitch))):.0f} deg")
        self._gimbal_target = max(lo, min(hi, pitch))
        return ACCEPTED

    def teleport(self, position_ned: np.ndarray, yaw: float | None = None, gimbal_pitch: float | None = None) -> None:
        """Simulator control (benchmarks): put the vehicle somewhere, at rest, holding there."""
        p = np.asarray(position_ned, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ConfigError(f"teleport: position must be finite, got {p}")
        self._p = p.copy()
        self._p[2] = min(self._p[2], 0.0)
        self._v[:] = 0.0
        self._v_ref[:] = 0.0
        self._i_v[:] = 0.0
        self._r = 0.0
        if yaw is not None:
            self._yaw = wrap(float(yaw))
        if gimbal_pitch is not None:
            self._gimbal = self._gimbal_target = float(gimbal_pitch)
        self._landed = bool(self._p[2] >= -1e-6)
        self._hold_here()

    def reseed(self, seed: int) -> None:
        """Simulator control (benchmarks): a fresh noise stream from ``seed`` for the next trial, the
        position estimate's wander and the heading's error drawn anew from their stationary states (a
        trial is then an independent sample, not the continuation of the one before)."""
        self._rng = np.random.default_rng(seed)
        self._extra_rng = np.random.default_rng([seed, 1])
        self._noise, self._noise_i, self._extra, self._extra_i = [], 0, [], 0
        self._nav.settle(np.random.default_rng([seed, 2]))
        c = self.config
        self._yaw_err = math.radians(c.yaw_drift_deg) * float(np.random.default_rng([seed, 3]).standard_normal())
        if not self._landed:
            self._hold_here()

    def _reject(self, text: str, result: str = "failed", say: bool = True) -> Ack:
        if say:
            self.say(SEVERITY_WARNING, text)
        return Ack(result, text)

    def _stopping_point(self) -> np.ndarray:
        a = self.config.accel_xy_mps2
        p = self._est_p()
        return p + self._v * np.abs(self._v) / (2.0 * a)

    def _hold_here(self) -> None:
        self._sub = "hold"
        self._pos_target = self._stopping_point() if not self._landed else self._est_p()
        self._vel_ff = np.zeros(3)
        if self._yaw_mode == "rate":
            self._yaw_mode = "hold"
            self._yaw_target = self._est_yaw()

    # ---- the step -----------------------------------------------------------------------------

    def run(self, duration_s: float) -> None:
        """Step for ``duration_s`` of sim time at ``config.dt_s``."""
        for _ in range(max(0, round(duration_s / self.config.dt_s))):
            self.step()

    def step(self, dt: float | None = None) -> None:
        c = self.config
        dt = c.dt_s if dt is None else dt
        self._t += dt
        self._update_failsafes()
        self._update_noise(dt)
        self._update_gimbal(dt)
        if not self._armed:
            self._unpowered(dt)
        elif self._landed:
            self._on_ground()
        else:
            self._fly(dt)
        self._update_battery(dt)
