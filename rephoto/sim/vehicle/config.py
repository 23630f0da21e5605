"""Vehicle constants, the flight-controller parameters, command outcomes and the state snapshot."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError, check_fields

G = 9.80665

# MAV_SEVERITY values (kept here so this module needs no MAVLink).
SEVERITY_CRITICAL = 2
SEVERITY_ERROR = 3
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6

# Flight modes this vehicle flies, by ArduPilot Copter name (AUTO flies the mission: rephoto.sim.mission_runner).
MODES = ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "RTL", "LAND", "BRAKE", "AUTO")
ARMABLE_MODES = ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "BRAKE")
HOLD_MODES = ("STABILIZE", "ALT_HOLD", "LOITER", "BRAKE")  # no pilot here: they hold position
# FS_GCS_ENABLE value -> the mode entered when the GCS heartbeat is lost (ArduPilot Copter 4.x numbering):
# 0 off, 1 RTL, 2 RTL (its "continue in AUTO" is FS_OPTIONS now), 3 SmartRTL or RTL, 4 SmartRTL or Land, 5 Land,
# 6 DO_LAND_START or RTL, 7 Brake or Land. There is no SmartRTL path or mission here, so 3, 4 and 6 take their
# fallbacks, as Copter does when the first choice is unavailable.
# FENCE_ACTION value -> the mode entered on a fence breach in flight ("": report it only), Copter's numbering:
# 1 RTL or land, 2 always land, 3 SmartRTL or RTL, 4 brake or land, 5 SmartRTL or land (no SmartRTL here: its
# fallback).
FENCE_ACTION_MODES: dict[int, str] = {0: "", 1: "RTL", 2: "LAND", 3: "RTL", 4: "BRAKE", 5: "LAND"}
# FS_OPTIONS bits (Copter::FailsafeOption) the GCS failsafe reads
FS_OPT_GCS_CONTINUE_IF_AUTO = 1 << 1
FS_OPT_CONTINUE_IF_LANDING = 1 << 3
FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL = 1 << 4
# FENCE_TYPE bits
FENCE_TYPE_ALT_MAX = 1
FENCE_TYPE_POLYGON = 4
GCS_FAILSAFE_MODES: dict[int, str] = {0: "", 1: "RTL", 2: "RTL", 3: "RTL", 4: "LAND", 5: "LAND", 6: "RTL", 7: "BRAKE"}


_POSITIVE = (  # VehicleConfig fields that must be finite and > 0
    "dt_s", "speed_xy_mps", "speed_up_mps", "speed_down_mps", "accel_xy_mps2", "jerk_xy_mps3", "accel_z_mps2",
    "velocity_tau_s",
    "yaw_rate_max_dps", "yaw_accel_dps2", "land_speed_mps", "velocity_timeout_s", "gcs_failsafe_timeout_s",
    "fence_alt_max_m", "gimbal_rate_dps", "battery_capacity_mah", "nav_drift_tau_s", "nav_fast_tau_s",
)  # fmt: skip
_NON_NEGATIVE = (  # ... finite and ≥ 0
    "nav_drift_m", "yaw_drift_deg", "turbulence_mps2", "drag_per_s", "vel_ki", "disarm_delay_s", "rtl_loiter_s",
    "nav_drift_per_m", "camera_jitter_deg", "camera_jitter_hz", "gimbal_lag_s", "attitude_tau_s",
    "nav_fast_m", "nav_fast_vertical_m",
)  # fmt: skip


def _is_int(v: object) -> bool:
    """An int, not a bool (a parameter's integer value)."""
    return isinstance(v, int) and not isinstance(v, bool)


@dataclass(frozen=True, kw_only=True)
class VehicleConfig:
    """Dynamics and flight-controller parameters (ArduPilot-like defaults)."""

    dt_s: float = 1.0 / 400.0  # physics step
    speed_xy_mps: float = 5.0  # WPNAV_SPEED
    speed_up_mps: float = 2.5  # WPNAV_SPEED_UP
    speed_down_mps: float = 1.5  # WPNAV_SPEED_DN
    accel_xy_mps2: float = 2.5  # WPNAV_ACCEL
    jerk_xy_mps3: float = 5.0  # PSC_JERK_XY: GUIDED position targets are shaped as Copter's (vehicle.shaping)
    shape_position_targets: bool = True  # False: the bare P loop (the vehicle before that shaping)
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
    # the wander's fast smooth part (per-axis std horizontally / vertically, time constant): see vehicle.wander
    nav_fast_m: float = 0.0
    nav_fast_vertical_m: float = 0.0
    nav_fast_tau_s: float = 1.0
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
    arming_check: int = 1  # ARMING_CHECK: 0 skips the pre-arm checks (fence, battery), as the bitmask's 0 does
    fence_action: int = 0  # FENCE_ACTION on a breach in flight: 0 report only, 1 RTL, 2 LAND (Copter's default is 1)
    # FENCE_ENABLE: the uploaded zones and the altitude limit (FENCE_TYPE) on (1) or off (0); the site's box (Fence)
    # stays either way. The firmware starts with 0 (and no fence); this vehicle starts with its site's box on.
    fence_enable: int = 1
    fence_type: int = 7  # FENCE_TYPE bits: 1 altitude maximum (FENCE_ALT_MAX), 2 circle (not simulated), 4 polygons
    fence_alt_max_m: float = 100.0  # FENCE_ALT_MAX, metres above home
    # FS_OPTIONS bits the GCS failsafe reads (Copter's default 16): 2 continue in AUTO, 8 continue a landing,
    # 16 continue in a pilot-controlled mode (STABILIZE, ALT_HOLD, LOITER, BRAKE); other bits are kept, unread
    fs_options: int = 16

    def __post_init__(self) -> None:
        positive = {n: math.isfinite(v := getattr(self, n)) and v > 0 for n in _POSITIVE}
        check_fields(self, positive, "must be a positive number")
        non_negative = {n: math.isfinite(v := getattr(self, n)) and v >= 0 for n in _NON_NEGATIVE}
        check_fields(self, non_negative, "must be a number ≥ 0")
        check_fields(
            self,
            {"fence_action": self.fence_action in FENCE_ACTION_MODES},
            f"(FENCE_ACTION): one of {sorted(FENCE_ACTION_MODES)}",
        )
        for name, ok in (
            ("fence_enable", self.fence_enable in (0, 1)),
            ("fence_type", 0 <= self.fence_type <= 15),
            ("fs_options", 0 <= self.fs_options < 2**31),
        ):
            value = getattr(self, name)
            check_fields(self, {name: _is_int(value) and ok}, f"({name.upper()}) is out of range")
        check_fields(self, {"nav_drift_order": self.nav_drift_order in (1, 2)}, "must be 1 or 2")
        vd = self.nav_drift_vertical_m
        vd_ok = vd is None or (math.isfinite(vd) and vd >= 0)
        check_fields(self, {"nav_drift_vertical_m": vd_ok}, "must be a number ≥ 0 or None")
        check_fields(self, {"dt_s": self.dt_s <= 0.05}, "is too coarse a physics step (≤ 0.05 s)")
        fs = self.gcs_failsafe
        fs_ok = isinstance(fs, int | float) and math.isfinite(fs) and float(fs).is_integer()
        fs_ok = fs_ok and int(fs) in GCS_FAILSAFE_MODES
        check_fields(self, {"gcs_failsafe": fs_ok}, f"(FS_GCS_ENABLE): one of {sorted(GCS_FAILSAFE_MODES)}")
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


def with_overrides(config: VehicleConfig, **changes: object) -> VehicleConfig:
    """``dataclasses.replace`` that reports unknown fields as a ConfigError."""
    try:
        return replace(config, **changes)  # type: ignore[arg-type]
    except TypeError as e:
        raise ConfigError(f"VehicleConfig: {e}") from e
