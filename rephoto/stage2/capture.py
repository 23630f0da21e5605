"""Capture on alignment: watch the live stream at the end of Stage 2 and keep the best photo.

Once the control loop is below θ, the drone hovers, but a real drone does not stand still: its
position estimate wanders (GNSS), gusts push it, and the camera's frames arrive late. So instead
of archiving the look that happened to stop the loop, this stage:

1. reads stream frames, each with its capture time, and aligns each on a **fast path** at reduced
   resolution (``fast_scale``; its key flow is scaled back to full-resolution pixels), several
   times a second;
2. hands each fast look to ``servo`` (when given): a small latency-compensated correction that
   steers from what the camera sees rather than from the drifting estimate;
3. **fires a still** when a fast look, **predicted to the still's exposure** (``ShiftPredictor``: the key
   flow's mean shift over the last ``predict_window_s`` of looks, extrapolated from the frame's capture
   time by its age plus ``still_lead_s``; a drone whose estimate wanders a few cm/s moves a pixel or two
   between the frame it decides on and the still it fires), is at or under min(``trigger_frac``·θ,
   ``trigger_px``), or under ``improve_frac`` of the best photo kept so far, the best since the last still
   and better than that best photo, at most every ``min_still_interval_s``, and **confirms** it at full resolution. The
   second rule is for a drone that cannot hold still to a pixel (ArduCopter's GNSS hover wanders 2 cm/s
   under ``paper``): it never reaches the absolute trigger, but passes closer than its best photo;
4. stops once a confirmed still is at or under min(``good_frac``·θ, ``good_px``), after
   ``max_stills`` stills, or when ``window_s`` vehicle seconds are spent.

The photo kept is the best confirmed one among these stills and ``best`` (the best look the control
loop already judged), so the archived photo is never worse than the best look seen.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from rephoto.errors import CameraError, LinkError, RephotoError, check_fields
from rephoto.stage2.latency import LatencyConfig

logger = logging.getLogger(__name__)

# () -> (uint8 RGB H×W×3, capture time in vehicle seconds; NaN when the source has none)
FrameSource = Callable[[], tuple[np.ndarray, float]]
# () -> the live stream opened for one watch: a context manager yielding a FrameSource
LiveStream = Callable[[], AbstractContextManager[FrameSource]]


@dataclass(frozen=True, kw_only=True)
class CaptureConfig:
    """Constants of capture on alignment (vehicle seconds; fractions of θ)."""

    enabled: bool = True
    window_s: float = 20.0  # outdoors a wandering drone passes the viewpoint now and then: time to catch it
    fast_scale: float = 0.5
    # fire a still at or under min(trigger_frac·θ, trigger_px); stop once one is at or under
    # min(good_frac·θ, good_px): outdoors θ is 10 px, but a good photo is a pixel off, not two
    trigger_frac: float = 0.6
    trigger_px: float = 3.0
    improve_frac: float = 0.8  # also fire at a fast look under this fraction of the best photo's E_kpa
    good_frac: float = 0.2
    good_px: float = 1.0
    max_stills: int = 8
    min_still_interval_s: float = 0.6
    servo: bool = True
    servo_gain: float = 0.5  # fraction of the seen position / yaw error corrected per fast look
    # the viewpoint's drift in the drone's frame (its estimate wanders): tracked with this gain, and the
    # setpoint leads by it over the frame's age plus servo_lead_s (stage2.motion.ServoGoal)
    servo_drift_gain: float = 0.1
    servo_lead_s: float = 1.0
    deadband_m: float = 0.004  # smaller corrections are not sent
    max_step_m: float = 0.1
    # judge each fast look as it will be when the still is exposed: its shift extrapolated over the last
    # predict_window_s of looks, still_lead_s past now (the command's trip to the camera and its shutter)
    predict: bool = True
    predict_window_s: float = 0.5
    still_lead_s: float = 0.1
    # a stream whose frames carry no capture time: its latency, given or estimated (stage2.latency)
    latency: LatencyConfig = field(default_factory=LatencyConfig)

    def __post_init__(self) -> None:
        checks = {
            "window_s": self.window_s > 0, "fast_scale": 0.1 <= self.fast_scale <= 1.0,
            "trigger_frac": 0 < self.trigger_frac <= 1.0, "good_frac": 0 <= self.good_frac <= self.trigger_frac,
            "max_stills": self.max_stills >= 1, "min_still_interval_s": self.min_still_interval_s >= 0,
            "servo_gain": 0 < self.servo_gain <= 1.0, "deadband_m": self.deadband_m >= 0,
            "servo_drift_gain": 0 <= self.servo_drift_gain <= 1.0, "servo_lead_s": 0 <= self.servo_lead_s <= 5.0,
            "max_step_m": self.max_step_m > 0, "trigger_px": self.trigger_px > 0,
            "good_px": 0 <= self.good_px <= self.trigger_px, "improve_frac": 0 <= self.improve_frac < 1.0,
            "predict_window_s": 0 < self.predict_window_s <= 5.0, "still_lead_s": 0 <= self.still_lead_s <= 5.0,
        }
        check_fields(self, checks)


@dataclass(frozen=True)
class Photo:
    """A judged still: the image, its key flow N×4 (target -> image), E_kpa and when it was taken."""

    image: np.ndarray
    keyflow: np.ndarray
    e_kpa: float
    taken_s: float  # vehicle seconds


@dataclass(frozen=True)
class ScaledLook:
    """A fast-path alignment in full-resolution pixels: key flow N×4, E_kpa, and the dense flows
    (H×W×2, target grid / current grid) for the 6-DoF pose."""

    keyflow: np.ndarray
    e_kpa: float
    flow: np.ndarray | None
    flow_bw: np.ndarray | None


@dataclass(frozen=True)
class CaptureOutcome:
    best: Photo | None
    frames_evaluated: int
    stills: int
    reason: str


class ShiftPredictor:
    """A look's E_kpa predicted at a later time from how the image moves.

    Each look's key flow has a mean shift d (px, (2,)); over the looks of the last ``window_s`` (by capture
    time) d is fitted by a line, and ``predict`` moves the look's shift along it: E_kpa − |d| + |d + v·Δt|
    (the part of E_kpa the shift does not explain, rotation and scale, is kept). Fewer than three looks, or
    a frame without a capture time, leave E_kpa as it is."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._seen: list[tuple[float, np.ndarray]] = []

    def predict(self, keyflow: np.ndarray, e_kpa: float, t_cap: float, t_at: float) -> float:
        kf = np.asarray(keyflow, np.float64).reshape(-1, 4)
        if not (len(kf) and math.isfinite(t_cap) and math.isfinite(t_at)):
            return e_kpa
        d = np.mean(kf[:, 2:4] - kf[:, :2], axis=0)
        self._seen = [(t, x) for t, x in self._seen if t_cap - self.window_s <= t < t_cap] + [(t_cap, d)]
        if len(self._seen) < 3:
            return e_kpa
        t = np.array([t for t, _ in self._seen])
        x = np.array([x for _, x in self._seen])
        tc = t - t.mean()
        v = (tc[:, None] * (x - x.mean(axis=0))).sum(axis=0) / max(float(tc @ tc), 1e-9)
        ahead = d + v * (t_at - t_cap)
        return max(0.0, e_kpa - float(np.linalg.norm(d)) + float(np.linalg.norm(ahead)))


def better(a: Photo | None, b: Photo | None) -> Photo | None:
    """The lower-E_kpa of two photos (None and NaN lose)."""
    if a is None or not math.isfinite(a.e_kpa):
        return b
    if b is None or not math.isfinite(b.e_kpa):
        return a
    return a if a.e_kpa <= b.e_kpa else b


def _up(flow: Any, scale: float, hw: tuple[int, int]) -> np.ndarray | None:
    if not isinstance(flow, np.ndarray) or flow.ndim != 3:
        return None
    h, w = hw
    return cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR) / scale


def fast_aligner(align: Callable[[np.ndarray, np.ndarray], Any], target: np.ndarray,
                 scale: float) -> Callable[[np.ndarray], ScaledLook | None]:
    """``align`` at ``scale`` of both images, read back in full-resolution pixels (None: no result)."""
    h, w = target.shape[:2]
    size = (max(16, round(w * scale)), max(16, round(h * scale)))
    small_target = cv2.resize(target, size, interpolation=cv2.INTER_AREA)
    sx, sy = size[0] / w, size[1] / h

    def look(current: np.ndarray) -> ScaledLook | None:
        small = cv2.resize(current, size, interpolation=cv2.INTER_AREA)
        try:
            res = align(small_target, small)
        except (LinkError, CameraError):
            raise
        except RephotoError as e:  # the aligner's own failure (too few matches): a look without flow
            logger.debug("capture: fast alignment failed: %s", e)
            return None
        kf = np.asarray(res.keyflow, np.float64).reshape(-1, 4)
        kf = (kf + 0.5) / np.array([sx, sy, sx, sy]) - 0.5  # pixel centres at integers on both grids
        e = float(np.mean(np.linalg.norm(kf[:, 2:4] - kf[:, :2], axis=1))) if len(kf) else math.nan
        return ScaledLook(kf, e, _up(getattr(res, "flow", None), sx, (h, w)),
                          _up(getattr(res, "flow_bw", None), sx, current.shape[:2]))

    return look


def capture_on_alignment(
    vehicle_time: Callable[[], float],
    frames: FrameSource,
    still: Callable[[], Photo | None],
    fast_look: Callable[[np.ndarray], ScaledLook | None],
    theta: float,
    config: CaptureConfig,
    *,
    best: Photo | None = None,
    servo: Callable[[ScaledLook, float], None] | None = None,
    min_points: int = 1,
    on_look: Callable[[np.ndarray, float, int], None] | None = None,
) -> CaptureOutcome:
    """Watch ``frames``, steer with ``servo``, fire ``still`` (-> a confirmed Photo) at the best moments.

    ``vehicle_time()``: the vehicle clock (s); ``on_look(frame, e_kpa, key_flows)``: called for every
    fast look (flight logs; e_kpa NaN when it has too few key flows). Returns the best photo of ``best``
    and the stills, and why watching ended.
    """
    trigger = min(config.trigger_frac * theta, config.trigger_px)
    good = min(config.good_frac * theta, config.good_px)
    t0 = vehicle_time()
    evaluated = stills = 0
    best_since_still = math.inf
    last_still = -math.inf
    predictor = ShiftPredictor(config.predict_window_s) if config.predict else None
    reason = f"watched {config.window_s:g} s"
    while vehicle_time() - t0 < config.window_s:
        rgb, t_cap = frames()
        look = fast_look(rgb)
        evaluated += 1
        ok = look is not None and len(look.keyflow) >= min_points and math.isfinite(look.e_kpa)
        e = look.e_kpa if ok else math.nan
        if on_look is not None:
            on_look(rgb, e, 0 if look is None else len(look.keyflow))
        if not ok:
            continue
        assert look is not None
        if servo is not None:
            servo(look, t_cap)
        now = vehicle_time()
        if predictor is not None:  # as it will be when the still is exposed
            e = predictor.predict(look.keyflow, e, t_cap, now + config.still_lead_s)
        ready = now - last_still >= config.min_still_interval_s
        unknown = best is None or not math.isfinite(best.e_kpa)
        promising = unknown or e < best.e_kpa  # it may beat the best
        closer = not unknown and e <= config.improve_frac * best.e_kpa
        if (e <= trigger or closer) and e <= best_since_still and promising and ready:
            photo = still()
            stills += 1
            last_still, best_since_still = now, math.inf
            best = better(best, photo)
            logger.info("capture: fast look %.2f px -> still %.2f px (best %.2f px)", e,
                        photo.e_kpa if photo else math.nan, best.e_kpa if best else math.nan)
            if best is not None and best.e_kpa <= good:
                reason = f"a still at {best.e_kpa:.2f} px ≤ {good:.2f} px"
                break
            if stills >= config.max_stills:
                reason = f"{stills} stills taken"
                break
        else:
            best_since_still = min(best_since_still, e)
    return CaptureOutcome(best, evaluated, stills, reason)
