"""The live video's latency where its frames carry no capture time, estimated from the stream itself.

A camera that stamps its frames (RTP timestamps with RTCP sender reports; a companion's MJPEG parts on the
vehicle's clock) needs nothing here. A stream without stamps (most MJPEG servers, an HDMI capture) arrives
some unknown tenths of a second after its exposure (encoding, the link, decoding), and the capture servo
and the still's prediction would then steer by where the drone was, not where it is.

The heading gives the latency away. Turning the camera by Δψ moves every image point sideways by about
f·Δψ pixels whatever the scene's depth, and the vehicle reports its heading (ATTITUDE, on its own clock,
20 Hz) with an error that changes only over tens of seconds. So while watching, the drone turns 1.5°
either way (``probe_latency``), and the latency is the lag L at which the image's horizontal shift, measured
by the key flow at each frame's arrival, best follows the reported heading at arrival − L
(``estimate_latency``): a line fitted per lag on a grid, the lag of the least residual. It is accepted when
the slope is the camera's focal length within a factor of 2 and the fit explains most of the motion.
Kalibr estimates a camera–IMU time offset the same way, from rotation, with the gyro in place of the heading.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rephoto.errors import check_fields

logger = logging.getLogger(__name__)

_WALL_SLACK_S = 10.0  # a probe ends this long after its vehicle-time length in wall time, whatever the clock does


@dataclass(frozen=True)
class LatencyConfig:
    """How the latency of a stream without capture times is found (vehicle seconds, degrees).

    ``latency_s``: the stream's latency when the user knows it (None: estimated by a probe); ``prior_s``:
    what is assumed when a probe does not fit; the probe turns ±``probe_deg`` in a square wave of
    ``probe_period_s`` for ``probe_cycles`` cycles; lags are searched up to ``max_s``."""

    latency_s: float | None = None
    prior_s: float = 0.2
    probe_deg: float = 1.5
    probe_period_s: float = 1.6
    probe_cycles: int = 2
    max_s: float = 0.6  # under half the probe's period: a lag of half a period would read the turn reversed
    step_s: float = 0.005
    min_r2: float = 0.6

    def __post_init__(self) -> None:
        check_fields(self, {
            "latency_s": self.latency_s is None or 0.0 <= self.latency_s <= 2.0,
            "prior_s": 0.0 <= self.prior_s <= 2.0, "probe_deg": 0.1 <= self.probe_deg <= 5.0,
            "probe_period_s": 0.2 <= self.probe_period_s <= 10.0, "probe_cycles": 1 <= self.probe_cycles <= 10,
            "max_s": 0.05 <= self.max_s < 0.5 * self.probe_period_s, "step_s": 0.001 <= self.step_s <= 0.1,
            "min_r2": 0.0 <= self.min_r2 < 1.0})


@dataclass(frozen=True)
class LatencyFit:
    """The lag of the best fit (s), its slope (px per radian of heading), R² and the looks it used."""

    latency_s: float
    slope_px: float
    r2: float
    looks: int

    def plausible(self, focal_px: float, min_r2: float, max_s: float) -> bool:
        """A turn to the right moves the scene left by about f per radian (the slope −f, within a factor of
        2; ``estimate_latency``'s ``slope_range``), the fit explains most of the motion, and the lag is not the
        end of the search."""
        return (-2.0 * focal_px <= self.slope_px <= -0.5 * focal_px and self.r2 >= min_r2
                and self.latency_s < 0.95 * max_s)


def estimate_latency(arrivals: np.ndarray, shifts: np.ndarray, yaw_at: Callable[[np.ndarray], np.ndarray],
                     max_s: float, step_s: float = 0.005,
                     position_at: Callable[[np.ndarray], np.ndarray] | None = None,
                     slope_range: tuple[float, float] = (-math.inf, math.inf)) -> LatencyFit | None:
    """The lag L (s) at which ``shifts`` (px, horizontal image shift at each arrival) best follow
    ``yaw_at(arrivals − L)`` (vectorized; NaN outside its history) by a line with an offset and a trend (the
    position's slow wander), and with ``position_at`` (N×3, NED) the reported position at the same lag (a gust's
    push shows in the image too). Only fits whose heading slope (px/rad) is within ``slope_range`` count; None
    when none does, or with fewer than eight looks at every lag."""
    t = np.asarray(arrivals, np.float64)
    dx = np.asarray(shifts, np.float64)
    fits = [_fit_at(float(lag), t, dx, yaw_at, position_at) for lag in np.arange(0.0, max_s + 1e-9, step_s)]
    fits = [f for f in fits if f is not None and slope_range[0] <= f[1].slope_px <= slope_range[1]]
    return min(fits, key=lambda f: f[0])[1] if fits else None


def _fit_at(lag: float, t: np.ndarray, dx: np.ndarray, yaw_at: Callable[[np.ndarray], np.ndarray],
            position_at: Callable[[np.ndarray], np.ndarray] | None) -> tuple[float, LatencyFit] | None:
    """(rms residual, fit) of the shifts against the heading (and position) ``lag`` before each arrival."""
    cols = [np.asarray(yaw_at(t - lag), np.float64).reshape(len(t), 1)]
    if position_at is not None:
        cols.append(np.asarray(position_at(t - lag), np.float64).reshape(len(t), 3))
    X = np.hstack(cols)
    ok = np.all(np.isfinite(X), axis=1) & np.isfinite(dx)
    if ok.sum() < 8:
        return None
    tt, x, d = t[ok], X[ok], dx[ok]
    A = np.c_[x - x.mean(axis=0), np.ones(len(tt)), tt - tt.mean()]
    coef, *_ = np.linalg.lstsq(A, d, rcond=None)
    rms = float(np.sqrt(np.mean((d - A @ coef) ** 2)))
    var = float(np.var(d))
    return rms, LatencyFit(lag, float(coef[0]), 1.0 - rms**2 / var if var > 0 else 0.0, int(ok.sum()))


def probe_latency(vehicle_time: Callable[[], float], frames: Callable[[], tuple[np.ndarray, float]],
                  horizontal_shift: Callable[[np.ndarray], float | None], turn_to: Callable[[float], None],
                  yaw_at: Callable[[np.ndarray], np.ndarray], focal_px: float, config: LatencyConfig,
                  position_at: Callable[[np.ndarray], np.ndarray] | None = None) -> float:
    """Turn ±``probe_deg`` (``turn_to(offset_rad)``, from the heading held) while watching ``frames``, and
    return the stream's latency: the fit's (``estimate_latency``) when it is plausible, else ``config.prior_s``
    (logged)."""
    amp = math.radians(config.probe_deg)
    duration = config.probe_period_s * config.probe_cycles
    t0, wall_end = vehicle_time(), time.monotonic() + duration + config.max_s + _WALL_SLACK_S
    arrivals: list[float] = []
    shifts: list[float] = []
    offset = math.nan
    while (now := vehicle_time()) - t0 < duration + config.max_s and time.monotonic() < wall_end:
        phase = ((now - t0) / config.probe_period_s) % 1.0
        want = 0.0 if now - t0 >= duration else (amp if phase < 0.5 else -amp)
        if want != offset:
            turn_to(want)
            offset = want
        rgb, _ = frames()
        arrived = vehicle_time()
        dx = horizontal_shift(rgb)
        if dx is not None and math.isfinite(dx):
            arrivals.append(arrived)
            shifts.append(dx)
    fit = estimate_latency(np.array(arrivals), np.array(shifts), yaw_at, config.max_s, config.step_s, position_at,
                           slope_range=(-2.0 * focal_px, -0.5 * focal_px))
    if fit is None or not fit.plausible(focal_px, config.min_r2, config.max_s):
        logger.warning("stage 2: the video's latency did not show in a heading probe (%s); assuming %.2f s",
                       fit, config.prior_s)
        return config.prior_s
    logger.info("stage 2: the video's latency is %.3f s (heading probe: %d looks, R² %.2f, %.0f px/rad)",
                fit.latency_s, fit.looks, fit.r2, fit.slope_px)
    return fit.latency_s


def restamped(frames: Callable[[], tuple[np.ndarray, float]], vehicle_time: Callable[[], float],
              latency_s: float) -> Callable[[], tuple[np.ndarray, float]]:
    """``frames`` with each frame's capture time, where the stream sent none, taken as its arrival less
    ``latency_s`` (a stamped frame keeps its own)."""

    def read() -> tuple[np.ndarray, float]:
        rgb, t_cap = frames()
        return rgb, (t_cap if math.isfinite(t_cap) else vehicle_time() - latency_s)

    return read


def horizontal_shift(fast_look: Callable[[np.ndarray], Any], min_points: int) -> Callable[[np.ndarray], float | None]:
    """A frame's mean horizontal key-flow shift (px, current − target) by ``fast_look``; None with fewer than
    ``min_points`` key flows."""

    def shift(rgb: np.ndarray) -> float | None:
        look = fast_look(rgb)
        if look is None or len(look.keyflow) < max(min_points, 1):
            return None
        kf = np.asarray(look.keyflow, np.float64)
        return float(np.mean(kf[:, 2] - kf[:, 0]))

    return shift


def with_capture_times(frames: Callable[[], tuple[np.ndarray, float]], drone: Any,
                       shift: Callable[[np.ndarray], float | None], focal_px: float, config: LatencyConfig,
                       vehicle_time: Callable[[], float]) -> tuple[Callable[[], tuple[np.ndarray, float]], float]:
    """(``frames`` with capture times, the latency taken): the frames as they are when they carry their
    capture time (latency NaN: none taken); else restamped by ``config.latency_s``, or by a heading probe
    holding the drone's position (the prior where it cannot turn or reports no heading history)."""
    _, t_cap = frames()
    if math.isfinite(t_cap):
        return frames, math.nan
    latency = config.latency_s
    if latency is None:
        latency = _probe(frames, drone, shift, focal_px, config, vehicle_time)
    return restamped(frames, vehicle_time, latency), latency


def _probe(frames: Callable[[], tuple[np.ndarray, float]], drone: Any, shift: Callable[[np.ndarray], float | None],
           focal_px: float, config: LatencyConfig, vehicle_time: Callable[[], float]) -> float:
    from rephoto.stage2 import motion

    here = motion.reported_pose(drone) if motion.takes_positions(drone) else None
    yaw_at = getattr(drone, "yaw_at", None)
    if here is None or yaw_at is None:
        logger.warning("stage 2: the drone cannot hold a heading probe; the video's latency is taken as %.2f s",
                       config.prior_s)
        return config.prior_s
    p, yaw = here

    def turn_to(offset: float) -> None:
        drone.send_position_ned(p, float(yaw + offset))

    try:  # the reported positions, for every lag tried at once (S×3 for S times)
        return probe_latency(vehicle_time, frames, shift, turn_to, yaw_at, focal_px, config,
                             getattr(drone, "position_at", None))
    finally:
        turn_to(0.0)
        _settle_heading(drone, yaw, vehicle_time, frames)


def _settle_heading(drone: Any, yaw: float, vehicle_time: Callable[[], float],
                    frames: Callable[[], tuple[np.ndarray, float]], tolerance_rad: float = math.radians(0.1),
                    timeout_s: float = 1.5) -> None:
    """Watch (frames read and dropped) until the reported heading is back within ``tolerance_rad`` of ``yaw``,
    at most ``timeout_s`` vehicle seconds: the watch that follows starts from a held heading."""
    t0, wall_end = vehicle_time(), time.monotonic() + timeout_s + _WALL_SLACK_S
    while vehicle_time() - t0 < timeout_s and time.monotonic() < wall_end:
        here = float(getattr(drone.telemetry(), "yaw", math.nan))
        if math.isfinite(here) and abs(math.remainder(here - yaw, math.tau)) <= tolerance_rad:
            return
        frames()


__all__ = ["LatencyConfig", "LatencyFit", "estimate_latency", "horizontal_shift", "probe_latency", "restamped",
           "with_capture_times"]
