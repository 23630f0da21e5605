"""Flight conditions: named presets of what makes a real flight hard, each figure traced to a source.

``conditions("paper")`` -> :class:`FlightConditions`: the position estimate's wander (indoors and
outdoors), the wind, and the camera's latency, blur, rolling shutter, exposure lag and vibration.
``rephoto sim serve --conditions NAME``, ``sim.conditions`` in a mission and ``--conditions`` in the
benchmarks pick one. Every stochastic part is seeded by the vehicle process's seed.

Sources of the figures (± read as 2σ):

- **Hover accuracy.** DJI Mavic Pro (the paper's drone) and Mavic 3 specifications: vertical ±0.1 m
  with vision positioning, ±0.5 m with GNSS; horizontal ±0.3 m with vision positioning, ±1.5 m with
  GNSS. RTK (DJI Matrice 300 RTK, D-RTK 2): 1 cm + 1 ppm horizontal, 1.5 cm + 1 ppm vertical.
- **GNSS error correlation.** Single-frequency receivers' horizontal error autocorrelation bends
  near one minute (D. L. Wilson, "GPS errors: correlation"; Sensors 20(21):6050, 2020, fits an
  Ornstein–Uhlenbeck process): a Gauss–Markov wander with a 60 s time constant, smoothed by a
  second stage of the same constant so that its rate stays near σ/τ (about 1 cm/s), as a fix's
  is bounded by its Doppler velocity (u-blox M8 class: 0.05 m/s), not rough like a random walk.
- **Visual-inertial drift indoors.** VIO odometry drifts by a fraction of the distance flown,
  0.5–1 % being typical of published EuRoC-class results; hovering, the downward vision
  positioning holds ±0.3 m / ±0.1 m (DJI, above).
- **Wind.** Beaufort scale: 2 = 1.6–3.3 m/s, 5 = 8.0–10.7 m/s (the Mavic Pro's rated wind
  resistance is 10 m/s). Gust time constant L/U with the low-altitude Dryden length scale
  L ≈ 67 m at 10 m height (MIL-F-8785C).
- **Latency.** DJI OcuSync 1.0 (Mavic Pro) 160–170 ms, OcuSync 2.0 120–130 ms glass to glass.
- **Rolling shutter.** Consumer drone CMOS sensors read out top to bottom in tens of milliseconds
  (Pix4D's rolling-shutter correction targets DJI/GoPro cameras); 30 ms is used.
- **Vibration.** DJI gimbal angular vibration range ±0.02° (Mavic Pro class), ±0.007° (Mavic 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from rephoto.errors import ConfigError
from rephoto.sim.vehicle import WindConfig


def _check(owner: str, values: dict[str, float]) -> None:
    for name, v in values.items():
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise ConfigError(f"conditions: {owner}.{name} must be a number ≥ 0, got {v!r}")


@dataclass(frozen=True)
class PositionEstimate:
    """How the flight controller's position estimate wanders from the truth.

    ``horizontal_m`` per-axis std of a Gauss–Markov wander with ``tau_s``; vertically
    ``vertical_m``; ``drift_per_m``: a further error grown by this fraction of the distance flown
    (visual-inertial odometry), along a slowly turning direction.
    """

    horizontal_m: float
    vertical_m: float
    tau_s: float = 30.0
    drift_per_m: float = 0.0
    smooth: bool = True  # a second-order wander: smooth at short lags (see VehicleConfig.nav_drift_order)

    def __post_init__(self) -> None:
        _check("position", {f.name: getattr(self, f.name) for f in fields(self) if f.name != "smooth"})
        if self.tau_s <= 0:
            raise ConfigError(f"conditions: position.tau_s must be > 0, got {self.tau_s!r}")


@dataclass(frozen=True)
class CameraEffects:
    """What the camera adds between the scene and the frame the pipeline gets.

    ``latency_s``: exposure to delivery (frames carry their capture time); ``exposure_s``: motion
    blur integrates the image motion over it; ``readout_s``: rolling shutter, top row to bottom row;
    ``jitter_deg`` / ``jitter_hz``: vibration the gimbal does not remove (std, bandwidth);
    ``gimbal_lag_s``: the gimbal's residual of body roll and pitch rates (gusts show in the image);
    ``still_exposure_rounds``: metering rounds a still gets from the running auto-exposure
    (0: converged on its own image, the ideal camera; 1: the exposure lags a lighting change).
    """

    latency_s: float = 0.0
    exposure_s: float = 0.0
    readout_s: float = 0.0
    jitter_deg: float = 0.0
    jitter_hz: float = 8.0
    gimbal_lag_s: float = 0.0
    still_exposure_rounds: int = 0

    def __post_init__(self) -> None:
        _check("camera", {f.name: getattr(self, f.name) for f in fields(self)})
        if self.latency_s > 2.0 or self.exposure_s > 0.25 or self.readout_s > 0.25:
            raise ConfigError(f"conditions: camera latency ≤ 2 s, exposure and readout ≤ 0.25 s, got {self}")

    @property
    def ideal(self) -> bool:
        return self == CameraEffects()


@dataclass(frozen=True)
class FlightConditions:
    """One named preset: position estimate indoors and outdoors, wind outdoors, camera."""

    name: str
    indoor: PositionEstimate
    outdoor: PositionEstimate
    wind: WindConfig = field(default_factory=WindConfig)
    camera: CameraEffects = field(default_factory=CameraEffects)
    note: str = ""

    def position(self, indoor: bool) -> PositionEstimate:
        return self.indoor if indoor else self.outdoor

    def wind_at(self, indoor: bool) -> WindConfig:
        return WindConfig() if indoor else self.wind


_RTK = PositionEstimate(horizontal_m=0.05, vertical_m=0.017, tau_s=30.0, smooth=False)
_VISION = PositionEstimate(horizontal_m=0.15, vertical_m=0.05, tau_s=20.0, drift_per_m=0.005)
_VISION_VIO = PositionEstimate(horizontal_m=0.15, vertical_m=0.05, tau_s=20.0, drift_per_m=0.01)
_GNSS = PositionEstimate(horizontal_m=0.75, vertical_m=0.25, tau_s=60.0)
_OCUSYNC1 = CameraEffects(latency_s=0.165, exposure_s=0.01, readout_s=0.03, jitter_deg=0.01, gimbal_lag_s=0.005,
                          still_exposure_rounds=1)
_OCUSYNC2 = CameraEffects(latency_s=0.125, exposure_s=0.005, readout_s=0.03, jitter_deg=0.005, gimbal_lag_s=0.005,
                          still_exposure_rounds=1)
_DRYDEN_L_M = 67.0  # low-altitude longitudinal length scale at ~10 m (MIL-F-8785C)

PRESETS: dict[str, FlightConditions] = {
    "calm": FlightConditions(
        "calm", indoor=PositionEstimate(0.05, 0.017, smooth=False), outdoor=_RTK,
        note="RTK-grade outdoors, beacons indoors, no wind, an ideal camera: the benchmarks' old world"),
    "gnss": FlightConditions(
        "gnss", indoor=_VISION, outdoor=_GNSS, camera=_OCUSYNC2,
        note="GNSS hover (±1.5 m / ±0.5 m), vision positioning indoors, no wind, a real camera pipeline"),
    "windy": FlightConditions(
        "windy", indoor=_VISION, outdoor=_GNSS,
        wind=WindConfig(speed_mps=8.0, from_deg=270.0, gust_mps=3.0, gust_tau_s=_DRYDEN_L_M / 8.0),
        camera=CameraEffects(
            latency_s=0.2, exposure_s=0.005, readout_s=0.03, jitter_deg=0.01, gimbal_lag_s=0.01,
            still_exposure_rounds=1),
        note="Beaufort 5: 8 m/s from the west with 3 m/s gusts, GNSS hover, 200 ms latency"),
    "paper": FlightConditions(
        "paper", indoor=_VISION_VIO, outdoor=_GNSS,
        wind=WindConfig(speed_mps=2.5, from_deg=270.0, gust_mps=0.8, gust_tau_s=_DRYDEN_L_M / 2.5),
        camera=_OCUSYNC1,
        note="the paper's Mavic Pro: GNSS outdoors, VIO indoors, Beaufort 2 light wind, OcuSync 1.0 latency"),
}


def conditions(name: str, field_name: str = "conditions") -> FlightConditions:
    """The preset called ``name``; ConfigError naming ``field_name`` and the known presets otherwise."""
    key = (name or "").strip().lower()
    if key not in PRESETS:
        raise ConfigError(f"{field_name}: unknown conditions preset {name!r} (known: {', '.join(PRESETS)})")
    return PRESETS[key]
