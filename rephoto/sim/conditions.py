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
- **GNSS fast part.** That fit's one-stage process moves about 14 cm in a second; the slow wander
  above, about 1.3 cm. A fix's multipath and receiver noise change within seconds, and the EKF passes
  them on at the rate its velocity fusion allows: a fast smooth part of 4 cm per axis with a 1 s time
  constant moves the estimate at a median 4.9 cm/s horizontally, the receiver's 0.05 m/s velocity
  accuracy (vertically a third, as DJI's hover figures are). Indoors, visual-inertial odometry's
  short-term error: 1 cm with a 1 s time constant (EuRoC-class relative errors of 1–2 cm a second).
- **Visual-inertial drift indoors.** VIO odometry drifts by a fraction of the distance flown,
  0.5–1 % being typical of published EuRoC-class results; hovering, the downward vision
  positioning holds ±0.3 m / ±0.1 m (DJI, above).
- **Wind.** Beaufort scale: 2 = 1.6–3.3 m/s, 5 = 8.0–10.7 m/s (the Mavic Pro's rated wind
  resistance is 10 m/s). Gusts at the flight height h = 3 m of the sites' targets, after the
  low-altitude Dryden model of MIL-F-8785C (h in feet): horizontal length scale
  L_u = h / (0.177 + 0.000823 h)^1.2 ≈ 23 m, vertical L_w = h; time constants L/U; vertical std
  σ_w = σ_u (0.177 + 0.000823 h)^0.4 ≈ 0.51 σ_u (:func:`dryden_at`).
- **Latency.** DJI OcuSync 1.0 (Mavic Pro) 160–170 ms, OcuSync 2.0 120–130 ms glass to glass: the
  band is each frame's jitter, drawn per frame, frames kept in order. ``windy`` keeps its 200 ms centre with
  a ±40 ms band (assumed: a link in Beaufort 5 at range, under interference).
- **Exposure.** The auto-exposure's shutter for the scene's exposure value (``Lighting.ev100``, the
  standard EV table), N²/2^EV at ISO 100 with the Mavic Pro's f/2.2 (Mavic 2 Pro f/2.8), then the gain:
  0.15 ms at noon, 4.7 ms at dusk, 27 ms in a lit hall, and the longest shutter at night: 1/30 s on
  video (its frame period at 30 fps) and 1/15 s on stills (assumed: the auto program's slowest before it
  raises ISO). Beyond it the sensor gain rises (ISO 450 on video at EV 5, f/2.2), and the image is made
  of that many times fewer photons: the sensor model's shot noise grows with it (``iso_gain``). Blur and
  rolling shutter are computed on every frame from the camera's motion.
- **Command and telemetry delay.** A telemetry radio's one-way latency is tens of milliseconds
  (SiK / RFD900-class radios at their air rates; DJI does not publish its control link's): 40 ms
  + U(0, 20 ms) each way is assumed for every preset but ``calm``.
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
    (visual-inertial odometry), along a slowly turning direction. ``fast_m`` / ``fast_vertical_m`` /
    ``fast_tau_s``: a fast smooth part on top (a second of lag), its rate near ``fast_m / fast_tau_s``
    per axis (``rephoto.sim.vehicle.wander``).
    """

    horizontal_m: float
    vertical_m: float
    tau_s: float = 30.0
    drift_per_m: float = 0.0
    smooth: bool = True  # a second-order wander: smooth at short lags (see VehicleConfig.nav_drift_order)
    fast_m: float = 0.0
    fast_vertical_m: float = 0.0
    fast_tau_s: float = 1.0

    def __post_init__(self) -> None:
        _check("position", {f.name: getattr(self, f.name) for f in fields(self) if f.name != "smooth"})
        if self.tau_s <= 0 or self.fast_tau_s <= 0:
            raise ConfigError(f"conditions: position.tau_s and fast_tau_s must be > 0, got {self.tau_s!r}, "
                              f"{self.fast_tau_s!r}")
        if self.horizontal_m > 10 or self.vertical_m > 10 or self.fast_m > 1 or self.fast_vertical_m > 1:
            raise ConfigError(f"conditions: a position wander ≤ 10 m (its fast part ≤ 1 m), got {self}")


@dataclass(frozen=True)
class CameraEffects:
    """What the camera adds between the scene and the frame the pipeline gets.

    ``latency_s``: exposure to delivery (frames carry their capture time); ``exposure_s``: motion
    blur integrates the image motion over it, a fixed shutter unless ``f_number`` is set: then the
    auto-exposure's shutter for the scene (:meth:`exposure_for`), at most ``max_video_exposure_s`` on
    video frames and ``max_still_exposure_s`` on stills; ``readout_s``: rolling shutter, top row to bottom row;
    ``jitter_deg`` / ``jitter_hz``: vibration the gimbal does not remove (std, bandwidth);
    ``gimbal_lag_s``: the gimbal's residual of body roll and pitch rates (gusts show in the image);
    ``still_exposure_rounds``: metering rounds a still gets from the running auto-exposure
    (0: converged on its own image, the ideal camera; 1: the exposure lags a lighting change);
    ``still_link_mbps``: the rate a still downloads at over the link once exposed (0: at once), so that a
    still arrives its latency plus its JPEG's size over this rate after its exposure.
    """

    latency_s: float = 0.0
    latency_jitter_s: float = 0.0  # each frame's latency: latency_s + U(0, this), in order (camera_delivery)
    exposure_s: float = 0.0
    readout_s: float = 0.0
    jitter_deg: float = 0.0
    jitter_hz: float = 8.0
    gimbal_lag_s: float = 0.0
    still_exposure_rounds: int = 0
    f_number: float = 0.0  # the lens's aperture for the auto-exposure (0: the fixed ``exposure_s``)
    max_video_exposure_s: float = 1.0 / 30.0
    max_still_exposure_s: float = 1.0 / 15.0
    still_link_mbps: float = 0.0

    def __post_init__(self) -> None:
        _check("camera", {f.name: getattr(self, f.name) for f in fields(self)})
        longest = max(self.exposure_s, self.max_video_exposure_s, self.max_still_exposure_s)
        if self.latency_s > 2.0 or longest > 0.25 or self.readout_s > 0.25 or self.f_number > 32:
            raise ConfigError(f"conditions: camera latency ≤ 2 s, exposure and readout ≤ 0.25 s, f-number ≤ 32, "
                              f"got {self}")

    def exposure_for(self, ev100: float, still: bool) -> float:
        """The shutter time (s) of a frame of a scene at ``ev100``: N²/2^EV, the auto-exposure holding
        ISO 100 until it reaches its longest shutter, then raising the gain (the sensor model's)."""
        if self.f_number == 0:
            return self.exposure_s
        longest = self.max_still_exposure_s if still else self.max_video_exposure_s
        return float(min(max(self.f_number**2 / 2.0**ev100, 1.0 / 8000.0), longest))

    def iso_gain(self, ev100: float, still: bool) -> float:
        """The sensor gain (ISO / 100) the auto-exposure adds once the shutter is at its longest: the
        exposure N²/2^EV needs over the shutter it gets; 1 with the fixed ``exposure_s`` or an unknown EV."""
        if self.f_number == 0 or not math.isfinite(ev100):
            return 1.0
        return max(1.0, self.f_number**2 / 2.0**ev100 / self.exposure_for(ev100, still))

    def still_download_s(self, size_bytes: int) -> float:
        """The time a still of ``size_bytes`` takes over the still link (0 without one)."""
        return 8.0 * size_bytes / (self.still_link_mbps * 1e6) if self.still_link_mbps > 0 else 0.0

    @property
    def ideal(self) -> bool:
        return self == CameraEffects()


@dataclass(frozen=True)
class FlightConditions:
    """One named preset: position estimate indoors and outdoors, wind outdoors, camera, and the radio's
    one-way delay (+ a uniform jitter) on every MAVLink packet, commands and telemetry (``rephoto.sim.radio``)."""

    name: str
    indoor: PositionEstimate
    outdoor: PositionEstimate
    wind: WindConfig = field(default_factory=WindConfig)
    camera: CameraEffects = field(default_factory=CameraEffects)
    note: str = ""
    link_delay_s: float = 0.0
    link_jitter_s: float = 0.0

    def __post_init__(self) -> None:
        _check("link", {"link_delay_s": self.link_delay_s, "link_jitter_s": self.link_jitter_s})
        if self.link_delay_s + self.link_jitter_s > 1.0:
            raise ConfigError(f"conditions: link delay + jitter ≤ 1 s, got {self.link_delay_s} + {self.link_jitter_s}")

    def position(self, indoor: bool) -> PositionEstimate:
        return self.indoor if indoor else self.outdoor

    def wind_at(self, indoor: bool) -> WindConfig:
        return WindConfig() if indoor else self.wind


_RTK = PositionEstimate(horizontal_m=0.05, vertical_m=0.017, tau_s=30.0, smooth=False)
_VIO_FAST = {"fast_m": 0.01, "fast_vertical_m": 0.01, "fast_tau_s": 1.0}
_VISION = PositionEstimate(horizontal_m=0.15, vertical_m=0.05, tau_s=20.0, drift_per_m=0.005, **_VIO_FAST)
_VISION_VIO = PositionEstimate(horizontal_m=0.15, vertical_m=0.05, tau_s=20.0, drift_per_m=0.01, **_VIO_FAST)
_GNSS = PositionEstimate(horizontal_m=0.75, vertical_m=0.25, tau_s=60.0, fast_m=0.04, fast_vertical_m=0.013,
                         fast_tau_s=1.0)
# A still's download: assumed, not measured: the share of the video link left beside the live video, 4 Mbit/s
# on OcuSync 1.0 and 8 on OcuSync 2.0 (a 640×480 JPEG still of ~150 kB then takes ~0.3 s and ~0.15 s).
_OCUSYNC1 = CameraEffects(latency_s=0.16, latency_jitter_s=0.01, f_number=2.2, readout_s=0.03, jitter_deg=0.01,
                          gimbal_lag_s=0.005, still_exposure_rounds=1, still_link_mbps=4.0)  # the Mavic Pro: f/2.2
_OCUSYNC2 = CameraEffects(latency_s=0.12, latency_jitter_s=0.01, f_number=2.8, readout_s=0.03, jitter_deg=0.005,
                          gimbal_lag_s=0.005, still_exposure_rounds=1, still_link_mbps=8.0)  # the Mavic 2 Pro: f/2.8
_RADIO = {"link_delay_s": 0.04, "link_jitter_s": 0.02}
FLIGHT_HEIGHT_M = 3.0  # the height the gusts are taken at: the sites' targets fly 1–5 m up
_FT = 0.3048


def dryden_at(speed_mps: float, from_deg: float, gust_mps: float, height_m: float = FLIGHT_HEIGHT_M) -> WindConfig:
    """Mean wind and gusts of horizontal std ``gust_mps`` at ``height_m`` after MIL-F-8785C's low-altitude
    Dryden model: L_u = h/(0.177 + 0.000823 h)^1.2, L_w = h (feet), τ = L/U, σ_w = σ_u (0.177 + 0.000823 h)^0.4."""
    h_ft = max(height_m, 0.3) / _FT
    base = 0.177 + 0.000823 * h_ft
    l_u, l_w = h_ft / base**1.2 * _FT, h_ft * _FT
    u = max(speed_mps, 0.5)
    return WindConfig(speed_mps=speed_mps, from_deg=from_deg, gust_mps=gust_mps, gust_tau_s=l_u / u,
                      gust_vertical_mps=gust_mps * base**0.4, gust_vertical_tau_s=l_w / u)


PRESETS: dict[str, FlightConditions] = {
    "calm": FlightConditions(
        "calm", indoor=PositionEstimate(0.05, 0.017, smooth=False), outdoor=_RTK,
        note="RTK-grade outdoors, beacons indoors, no wind, an ideal camera: the benchmarks' old world"),
    "gnss": FlightConditions(
        "gnss", indoor=_VISION, outdoor=_GNSS, camera=_OCUSYNC2,
        note="GNSS hover (±1.5 m / ±0.5 m), vision positioning indoors, no wind, a real camera pipeline",
        **_RADIO),
    "windy": FlightConditions(
        "windy", indoor=_VISION, outdoor=_GNSS,
        wind=dryden_at(8.0, 270.0, 3.0),
        camera=CameraEffects(
            latency_s=0.16, latency_jitter_s=0.08, f_number=2.2, readout_s=0.03, jitter_deg=0.01, gimbal_lag_s=0.01,
            still_exposure_rounds=1, still_link_mbps=4.0),
        note="Beaufort 5: 8 m/s from the west with 3 m/s gusts, GNSS hover, 200 ms latency", **_RADIO),
    "paper": FlightConditions(
        "paper", indoor=_VISION_VIO, outdoor=_GNSS,
        wind=dryden_at(2.5, 270.0, 0.8),
        camera=_OCUSYNC1,
        note="the paper's Mavic Pro: GNSS outdoors, VIO indoors, Beaufort 2 light wind, OcuSync 1.0 latency",
        **_RADIO),
}


def conditions(name: str, field_name: str = "conditions") -> FlightConditions:
    """The preset called ``name``; ConfigError naming ``field_name`` and the known presets otherwise."""
    key = (name or "").strip().lower()
    if key not in PRESETS:
        raise ConfigError(f"{field_name}: unknown conditions preset {name!r} (known: {', '.join(PRESETS)})")
    return PRESETS[key]
