"""Simulated multicopter: flight-controller logic and dynamics, steppable, no network.

Modelled on ArduPilot Copter in GUIDED use, with its default parameters where they exist
(WPNAV_SPEED 5 m/s, WPNAV_SPEED_UP 2.5 m/s, WPNAV_SPEED_DN 1.5 m/s, LAND_SPEED 0.5 m/s, RTL_ALT 15 m,
RTL_LOIT_TIME 5 s, GUIDED velocity timeout 3 s, FS_GCS_TIMEOUT 5 s, DISARM_DELAY 10 s, ANGLE_MAX 30°).

World frame: local NED, origin at the site's home on the ground (z = 0 is the ground, up is −z).
State is held in the true frame; the flight controller acts on an *estimate* that wanders from the
truth by a slow random walk (``nav_drift_m``), as an EKF does. Telemetry reports the estimate; the
camera sees the truth (see :meth:`VehicleState.camera_pose`).

Control: guidance gives a desired velocity (sqrt controller on position error, speed limits, fence
avoidance), a first-order shaping with acceleration limits gives the reference velocity, and a PI
velocity loop with a tilt limit produces the commanded acceleration; wind (mean + seeded gusts) acts
through linear drag and a small turbulence keeps a hovering vehicle from sitting perfectly still.
Roll and pitch follow from the commanded horizontal acceleration; the gimbal stabilises them away.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError

logger = logging.getLogger(__name__)

G = 9.80665

# MAV_SEVERITY values (kept here so this module needs no MAVLink).
SEVERITY_CRITICAL = 2
SEVERITY_ERROR = 3
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6

# Flight modes this vehicle flies, by ArduPilot Copter name.
MODES = ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "RTL", "LAND", "BRAKE")
ARMABLE_MODES = ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "BRAKE")
HOLD_MODES = ("STABILIZE", "ALT_HOLD", "LOITER", "BRAKE")  # no pilot here: they hold position
# FS_GCS_ENABLE value -> the mode entered when the GCS heartbeat is lost (ArduPilot Copter 4.x numbering):
# 0 off, 1 RTL, 2 RTL (its "continue in AUTO" is FS_OPTIONS now), 3 SmartRTL or RTL, 4 SmartRTL or Land, 5 Land,
# 6 DO_LAND_START or RTL, 7 Brake or Land. There is no SmartRTL path or mission here, so 3, 4 and 6 take their
# fallbacks, as Copter does when the first choice is unavailable.
GCS_FAILSAFE_MODES: dict[int, str] = {0: "", 1: "RTL", 2: "RTL", 3: "RTL", 4: "LAND", 5: "LAND", 6: "RTL", 7: "BRAKE"}


@dataclass(frozen=True)
class WindConfig:
    """Mean wind (blowing *from* ``from_deg``, clockwise from north) plus Gauss-Markov gusts."""

    speed_mps: float = 0.0
    from_deg: float = 0.0
    gust_mps: float = 0.0  # standard deviation of each horizontal gust component
    gust_tau_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("speed_mps", "from_deg", "gust_mps", "gust_tau_s"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ConfigError(f"wind: {name} must be finite, got {v!r}")
        if self.speed_mps < 0 or self.gust_mps < 0 or self.gust_tau_s <= 0:
            raise ConfigError(f"wind: speeds must be ≥ 0 and gust_tau_s > 0, got {self}")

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


@dataclass(frozen=True)
class Fence:
    """An NED box the vehicle is kept inside (ArduPilot's fence + avoidance, simplified).

    The vehicle stops ``margin_m`` inside each face; position targets outside are clamped. The
    bottom face is the ground and is handled by ground contact, not by the fence.
    """

    min_ned: tuple[float, float, float] = (-50.0, -50.0, -30.0)
    max_ned: tuple[float, float, float] = (50.0, 50.0, 0.0)
    margin_m: float = 0.5
    enabled: bool = True

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.min_ned, float), np.asarray(self.max_ned, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ConfigError(f"fence: bounds must be 3 finite numbers, got {self.min_ned} / {self.max_ned}")
        if np.any(hi - lo <= 2 * self.margin_m):
            raise ConfigError(f"fence: box {self.min_ned}..{self.max_ned} too small for margin {self.margin_m} m")

    @property
    def ceiling_alt_m(self) -> float:
        """Highest altitude (metres above the ground) the vehicle may fly."""
        return -self.min_ned[2] - self.margin_m

    def clamp(self, p_ned: np.ndarray) -> np.ndarray:
        """Shape (3,): ``p_ned`` moved inside the box shrunk by the margin (z only from above)."""
        lo = np.asarray(self.min_ned, float) + self.margin_m
        hi = np.asarray(self.max_ned, float) - self.margin_m
        hi[2] = max(self.max_ned[2], 0.0)  # down to the ground is allowed
        return np.minimum(np.maximum(p_ned, lo), hi)

    def contains(self, p_ned: np.ndarray) -> bool:
        """Inside the box; below the bottom face counts as inside (that is the ground's business)."""
        lo, hi = self.min_ned, self.max_ned
        return bool(
            lo[0] <= p_ned[0] <= hi[0] and lo[1] <= p_ned[1] <= hi[1] and p_ned[2] >= lo[2]
        )


@dataclass(frozen=True)
class VehicleConfig:
    """Dynamics and flight-controller parameters (ArduPilot-like defaults)."""

    dt_s: float = 1.0 / 400.0  # physics step
    speed_xy_mps: float = 5.0  # WPNAV_SPEED
    speed_up_mps: float = 2.5  # WPNAV_SPEED_UP
    speed_down_mps: float = 1.5  # WPNAV_SPEED_DN
    accel_xy_mps2: float = 2.5  # WPNAV_ACCEL
    accel_z_mps2: float = 1.5
    velocity_tau_s: float = 0.2  # first-order response of the velocity reference
    pos_kp_xy: float = 1.0  # PSC_POSXY_P
    pos_kp_z: float = 1.0  # PSC_POSZ_P
    vel_kp: float = 3.0
    vel_ki: float = 1.0
    angle_max_deg: float = 30.0  # ANGLE_MAX
    attitude_tau_s: float = 0.15  # ATC_INPUT_TC: how fast roll and pitch follow the commanded tilt
    yaw_rate_max_dps: float = 90.0
    yaw_accel_dps2: float = 180.0
    yaw_kp: float = 2.0
    drag_per_s: float = 0.3  # linear drag: acceleration per m/s of airspeed
    turbulence_mps2: float = 0.05  # hover drift: std of a slow random acceleration
    nav_drift_m: float = 0.03  # std of the position-estimate error (Gauss-Markov, per horizontal axis)
    nav_drift_tau_s: float = 30.0
    nav_drift_vertical_m: float | None = None  # vertical std; None: 0.3 × nav_drift_m
    nav_drift_per_m: float = 0.0  # odometry drift: error grown by this fraction of the distance flown
    # 1: a first-order Gauss-Markov wander (rough at short lags); 2: the same passed through a second
    # first-order stage of the same time constant (smooth: its rate is bounded, about nav_drift_m / tau
    # per second, as a GNSS fix's is by its Doppler velocity), with the same stationary std
    nav_drift_order: int = 1
    # what the gimbal leaves in the image: vibration (std, bandwidth) and a lag on body roll/pitch rates
    camera_jitter_deg: float = 0.0
    camera_jitter_hz: float = 8.0
    gimbal_lag_s: float = 0.0
    yaw_drift_deg: float = 0.5  # std of the heading-estimate error (compass), Gauss-Markov
    yaw_drift_tau_s: float = 60.0
    land_speed_mps: float = 0.5  # LAND_SPEED
    land_alt_low_m: float = 10.0  # LAND_ALT_LOW: faster descent above it
    rtl_alt_m: float = 15.0  # RTL_ALT (clamped under the fence ceiling)
    rtl_loiter_s: float = 5.0  # RTL_LOIT_TIME
    velocity_timeout_s: float = 3.0  # GUIDED: stop when no velocity setpoint for this long
    gcs_failsafe: int = 1  # FS_GCS_ENABLE (see GCS_FAILSAFE_MODES; True/False read as 1/0)
    gcs_failsafe_timeout_s: float = 5.0  # FS_GCS_TIMEOUT
    disarm_delay_s: float = 10.0  # DISARM_DELAY: armed on the ground this long -> disarm
    gimbal_pitch_min_deg: float = -90.0
    gimbal_pitch_max_deg: float = 30.0
    gimbal_rate_dps: float = 90.0
    battery_capacity_mah: float = 10000.0
    battery_cells: int = 4
    hover_current_a: float = 18.0
    battery_low_pct: float = 20.0  # warning
    battery_failsafe_pct: float = 0.0  # > 0: RTL below this (BATT_FS_LOW_ACT), 0: off as in ArduPilot
    initial_yaw: float = 0.0

    def __post_init__(self) -> None:
        positive = (
            "dt_s",
            "speed_xy_mps",
            "speed_up_mps",
            "speed_down_mps",
            "accel_xy_mps2",
            "accel_z_mps2",
            "velocity_tau_s",
            "yaw_rate_max_dps",
            "yaw_accel_dps2",
            "land_speed_mps",
            "velocity_timeout_s",
            "gcs_failsafe_timeout_s",
            "gimbal_rate_dps",
            "battery_capacity_mah",
            "nav_drift_tau_s",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"VehicleConfig.{name}: must be a positive number, got {v!r}")
        non_negative = (
            "nav_drift_m", "yaw_drift_deg", "turbulence_mps2", "drag_per_s", "vel_ki", "disarm_delay_s", "rtl_loiter_s",
            "nav_drift_per_m", "camera_jitter_deg", "camera_jitter_hz", "gimbal_lag_s", "attitude_tau_s",
        )
        for name in non_negative:
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"VehicleConfig.{name}: must be a number ≥ 0, got {v!r}")
        if self.nav_drift_order not in (1, 2):
            raise ConfigError(f"VehicleConfig.nav_drift_order: 1 or 2, got {self.nav_drift_order!r}")
        vd = self.nav_drift_vertical_m
        if vd is not None and not (math.isfinite(vd) and vd >= 0):
            raise ConfigError(f"VehicleConfig.nav_drift_vertical_m: must be a number ≥ 0 or None, got {vd!r}")
        if self.dt_s > 0.05:
            raise ConfigError(f"VehicleConfig.dt_s: physics step {self.dt_s} s is too coarse (≤ 0.05 s)")
        fs = self.gcs_failsafe
        if not (isinstance(fs, int | float) and math.isfinite(fs) and float(fs).is_integer()
                and int(fs) in GCS_FAILSAFE_MODES):
            raise ConfigError(f"VehicleConfig.gcs_failsafe (FS_GCS_ENABLE): one of {sorted(GCS_FAILSAFE_MODES)}, "
                              f"got {fs!r}")
        object.__setattr__(self, "gcs_failsafe", int(fs))


@dataclass(frozen=True)
class Ack:
    """Outcome of a command: ``result`` is accepted / denied / failed / temporarily_rejected."""

    result: str
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.result == "accepted"


ACCEPTED = Ack("accepted")


@dataclass(frozen=True)
class VehicleState:
    """A snapshot. Arrays are shape (3,) float64, NED metres and m/s; angles in radians."""

    time_s: float
    position_ned: np.ndarray  # truth
    velocity_ned: np.ndarray  # truth
    est_position_ned: np.ndarray  # what the flight controller believes and reports
    est_velocity_ned: np.ndarray
    roll: float
    pitch: float
    yaw: float  # truth
    est_yaw: float  # what the flight controller believes and reports
    roll_rate: float
    pitch_rate: float
    yaw_rate: float
    gimbal_pitch: float
    armed: bool
    mode: str
    landed: bool
    battery_voltage: float
    battery_current_a: float
    battery_remaining_pct: float
    failsafe: str  # "" or the active failsafe ("gcs", "battery")
    home_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # what the gimbal does not remove (radians): vibration and the lag on body rates, as (roll, pitch, yaw)
    camera_residual: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def camera_pose(self) -> geometry.Pose:
        """True world-to-camera pose (the gimbal stabilises roll and pitch, up to its residual)."""
        r, p, y = self.camera_residual
        return geometry.camera_pose_from_vehicle(self.position_ned, self.yaw + y, self.gimbal_pitch, roll=r, pitch=p)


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


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class Vehicle:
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
        self._nav_err = np.zeros(3)
        self._nav_raw = np.zeros(3)  # nav_drift_order 2: the stage that drives the smooth wander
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
        self._yaw_mode = "hold"  # hold | angle | rate
        self._yaw_target = self._est_yaw()
        self._yaw_rate_target = 0.0
        self._speed_xy, self._speed_up, self._speed_down = c.speed_xy_mps, c.speed_up_mps, c.speed_down_mps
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
        return _wrap(self._yaw + self._yaw_err)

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
        if mode == "GUIDED":  # as Copter: entering GUIDED starts from the default speeds (DO_CHANGE_SPEED is undone)
            self._default_speeds()
        self._yaw_mode = "hold"
        self._yaw_target = self._est_yaw()
        if mode == "RTL":
            self._rtl_phase = "climb"
            alt = max(-self._est_p()[2], min(self.config.rtl_alt_m, self.fence.ceiling_alt_m))
            self._rtl_alt = min(alt, self.fence.ceiling_alt_m) if self.fence.enabled else alt
            self._pos_target = np.array([*self._est_p()[:2], -self._rtl_alt])
        elif mode == "LAND":
            self._pos_target = self._stopping_point()
        else:
            self._hold_here()
        self.say(SEVERITY_INFO, f"Mode {mode}")

    def arm(self, force: bool = False) -> Ack:
        if self._armed:
            return ACCEPTED
        if not force:
            if self._mode not in ARMABLE_MODES:
                return self._reject(f"Arm: mode {self._mode} not armable")
            if not self._landed:
                return self._reject("Arm: not on the ground")
            if self.fence.enabled and not self.fence.contains(self._est_p()):
                return self._reject("Arm: outside the fence")
            c = self.config
            if c.battery_failsafe_pct > 0 and 100 * self._soc() <= c.battery_failsafe_pct:
                return self._reject("Arm: battery low")
        self._armed = True
        self._home = self._est_p()
        self._landed_since = self._t
        self._hold_here()
        self.say(SEVERITY_INFO, "Arming motors")
        return ACCEPTED

    def disarm(self, force: bool = False) -> Ack:
        if not self._armed:
            return ACCEPTED
        if not self._landed and not force:
            return self._reject("Disarm: vehicle is flying")
        self._armed = False
        self.say(SEVERITY_INFO, "Disarming motors")
        return ACCEPTED

    def takeoff(self, alt_m: float) -> Ack:
        """Climb to ``alt_m`` above home (GUIDED, armed, on the ground)."""
        if not math.isfinite(alt_m) or alt_m <= 0:
            return self._reject(f"Takeoff: bad altitude {alt_m!r}", "denied")
        if self._mode != "GUIDED":
            return self._reject(f"Takeoff: mode {self._mode}, need GUIDED", "failed")
        if not self._armed:
            return self._reject("Takeoff: not armed", "failed")
        if not self._landed:
            return self._reject("Takeoff: already flying", "failed")
        if self.fence.enabled and alt_m > self.fence.ceiling_alt_m:
            self.say(SEVERITY_WARNING, f"Takeoff alt clamped to fence {self.fence.ceiling_alt_m:.1f} m")
            alt_m = self.fence.ceiling_alt_m
        self._landed = False
        self._sub = "takeoff"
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

    def _guided_ok(self, what: str) -> bool:
        if self._mode != "GUIDED":
            self.say(SEVERITY_WARNING, f"{what} ignored: mode {self._mode}", key="ignored-mode")
            return False
        if not self._armed or self._landed:
            self.say(SEVERITY_WARNING, f"{what} ignored: not flying, take off first", key="ignored-ground")
            return False
        return True

    def set_position_target(
        self,
        position_ned: np.ndarray | None,
        velocity_ned: np.ndarray | None = None,
        yaw: float | None = None,
        yaw_rate: float | None = None,
    ) -> Ack:
        """GUIDED position target (shape (3,), estimate frame) with optional velocity feed-forward.

        Without a position, this is a velocity target. Out-of-range values are clamped and reported.
        """
        if position_ned is None:
            if velocity_ned is None:
                return self.set_yaw_only(yaw, yaw_rate)
            return self.set_velocity_target(velocity_ned, yaw, yaw_rate)
        p = np.asarray(position_ned, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            self.say(SEVERITY_WARNING, "Setpoint rejected: position not finite", key="nan-pos")
            return self._reject("position not finite", "denied", say=False)
        if not self._guided_ok("Position target"):
            return Ack("temporarily_rejected", "not flying in GUIDED")
        if self.fence.enabled:
            q = self.fence.clamp(p)
            if np.any(np.abs(q - p) > 1e-6):
                self.say(SEVERITY_WARNING, "Fence: target clamped to " + _fmt(q), key="fence-target", period_s=1.0)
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
            self._yaw_target = _wrap(yaw)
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
            self.say(SEVERITY_WARNING, "Velocity clamped to " + _fmt(v), key="vel-clamp")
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
            self._yaw = _wrap(float(yaw))
        if gimbal_pitch is not None:
            self._gimbal = self._gimbal_target = float(gimbal_pitch)
        self._landed = bool(self._p[2] >= -1e-6)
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
        # position-estimate error: Gauss-Markov with std nav_drift_m horizontally, nav_drift_vertical_m vertically
        e = self._nav_err
        k = dt / c.nav_drift_tau_s
        q = c.nav_drift_m * math.sqrt(2 * k)
        vertical = 0.3 * c.nav_drift_m if c.nav_drift_vertical_m is None else c.nav_drift_vertical_m
        qz = vertical * math.sqrt(2 * k)
        if c.nav_drift_order == 2:  # the driving stage, scaled so that the smoothed output keeps the std
            r = self._nav_raw
            q2, qz2 = q * math.sqrt(2.0), qz * math.sqrt(2.0)
            r[0], r[1], r[2] = r[0] * (1 - k) + q2 * n[0], r[1] * (1 - k) + q2 * n[1], r[2] * (1 - k) + qz2 * n[2]
            e += (r - e) * k
        else:
            e[0], e[1], e[2] = e[0] * (1 - k) + q * n[0], e[1] * (1 - k) + q * n[1], e[2] * (1 - k) + qz * n[2]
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
            g[0], g[1], g[2] = g[0] * (1 - k) + q * n[3], g[1] * (1 - k) + q * n[4], g[2] * (1 - k) + 0.3 * q * n[5]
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
            r_des = sqrt_controller(_wrap(self._yaw_target - self._est_yaw()), c.yaw_kp, acc, dt)
            r_des = max(-rmax, min(rmax, r_des))
        self._r += max(-acc * dt, min(acc * dt, r_des - self._r))
        self._yaw = _wrap(self._yaw + self._r * dt)

    # ---- guidance -------------------------------------------------------------------------------

    def _guidance(self, dt: float) -> np.ndarray:
        """Desired velocity (3,) NED for this step, from the mode and its targets."""
        c = self.config
        mode = self._mode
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
        else:
            limits = (c.speed_xy_mps, c.speed_up_mps, c.speed_down_mps)
        return self._position_velocity(self._pos_target, limits, dt) + self._vel_ff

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
            room_lo = p[i] - (f.min_ned[i] + f.margin_m) - lag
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
        if limited and math.dist(out, v_des.tolist()) > 0.05:
            self.say(SEVERITY_WARNING, f"Fence: stopping at the {limited} limit", key="fence-" + limited)
        inside = f.contains(self._p)
        if not inside and not self._fence_breached:
            self.say(SEVERITY_CRITICAL, "Fence breached at " + _fmt(self._p))
        self._fence_breached = not inside
        return np.array(out)

    # ---- failsafes and battery -----------------------------------------------------------------

    def _update_failsafes(self) -> None:
        c = self.config
        if (
            c.gcs_failsafe
            and self._gcs_seen
            and self._armed
            and self._failsafe != "gcs"
            and self._t - self._gcs_last > c.gcs_failsafe_timeout_s
        ):
            self._gcs_failsafe()
        pct = 100.0 * self._soc()
        if not self._battery_warned and pct < c.battery_low_pct:
            self._battery_warned = True
            self.say(SEVERITY_WARNING, f"Battery low: {pct:.0f}%")
        if (
            c.battery_failsafe_pct > 0
            and pct < c.battery_failsafe_pct
            and self._failsafe != "battery"
            and self._armed
            and not self._landed
        ):
            self._failsafe = "battery"
            self.say(SEVERITY_CRITICAL, "Battery Failsafe: RTL")
            if self._mode not in ("RTL", "LAND"):
                self._enter_mode("RTL")

    def _gcs_failsafe(self) -> None:
        """The GCS heartbeat is lost: disarm on the ground, else take the FS_GCS_ENABLE action (a landing goes on)."""
        self._failsafe = "gcs"
        mode = GCS_FAILSAFE_MODES[self.config.gcs_failsafe]
        if self._landed:
            self.say(SEVERITY_CRITICAL, "GCS Failsafe: disarming")
            self._armed = False
        elif self._mode not in (mode, "LAND"):
            self.say(SEVERITY_CRITICAL, f"GCS Failsafe: {mode}")
            self._enter_mode(mode)

    def _soc(self) -> float:
        return max(0.0, 1.0 - self._consumed_mah / self.config.battery_capacity_mah)

    def _update_battery(self, dt: float) -> None:
        c = self.config
        if not self._armed:
            self._current = 0.3
        elif self._landed:
            self._current = 1.5
        else:
            a, v = self._a_cmd, self._v
            load = 1.0 + 0.5 * math.hypot(a[0], a[1], a[2]) / G + 0.02 * float(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
            self._current = c.hover_current_a * load
        self._consumed_mah += self._current * dt / 3.6


def _fmt(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.1f}" for x in np.asarray(v).reshape(-1)) + ")"


def with_overrides(config: VehicleConfig, **changes: object) -> VehicleConfig:
    """``dataclasses.replace`` that reports unknown fields as a ConfigError."""
    try:
        return replace(config, **changes)  # type: ignore[arg-type]
    except TypeError as e:
        raise ConfigError(f"VehicleConfig: {e}") from e
