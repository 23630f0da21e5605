"""Capture on alignment: the fast path's scaling, when stills fire, and that the best photo is kept."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.stage2.capture import CaptureConfig, Photo, ScaledLook, better, capture_on_alignment, fast_aligner


class Clock:
    def __init__(self, step_s: float) -> None:
        self.t, self.step = 0.0, step_s

    def now(self) -> float:
        return self.t

    def frame(self) -> tuple[np.ndarray, float]:
        self.t += self.step
        return np.zeros((8, 8, 3), np.uint8), self.t - 0.15  # 150 ms old when it arrives


def _scripted(errors: list[float], clock: Clock):
    """fast looks and stills that read the same scripted E_kpa for the moment they are taken."""
    seen: list[float] = []

    def truth() -> float:
        return errors[min(round(clock.t / clock.step) - 1, len(errors) - 1)]

    def fast(_rgb: np.ndarray) -> ScaledLook:
        e = truth()
        seen.append(e)
        return ScaledLook(np.array([[0.0, 0.0, e, 0.0]] * 20), e, None, None)

    def still() -> Photo:
        return Photo(np.full((8, 8, 3), len(seen), np.uint8), np.zeros((20, 4), np.float32), truth(), clock.t)

    return fast, still, seen


def test_the_best_still_is_kept_and_watching_stops_once_one_is_good():
    clock = Clock(0.25)
    fast, still, _ = _scripted([4.0, 2.9, 2.0, 1.4, 3.5, 0.8, 0.7, 2.0], clock)
    cfg = CaptureConfig(enabled=True, trigger_frac=0.6, good_frac=0.2, min_still_interval_s=0.0, window_s=10)
    out = capture_on_alignment(clock.now, clock.frame, still, fast, 5.0, cfg)
    assert out.best is not None and out.best.e_kpa == pytest.approx(0.8)  # 0.8 ≤ 0.2·5: stop there
    assert out.frames_evaluated == 6 and out.stills == 4  # 2.9, 2.0, 1.4 and 0.8 fired (≤ 3 px, a new best)
    assert "≤ 1.00 px" in out.reason


def test_a_photo_is_never_worse_than_the_best_look_already_seen():
    clock = Clock(0.25)
    fast, still, _ = _scripted([2.5, 2.8, 2.6], clock)
    seen_before = Photo(np.zeros((8, 8, 3), np.uint8), np.zeros((20, 4), np.float32), 1.1, 0.0)
    cfg = CaptureConfig(enabled=True, window_s=1.0, min_still_interval_s=0.0)
    out = capture_on_alignment(clock.now, clock.frame, still, fast, 5.0, cfg, best=seen_before)
    assert out.stills == 0  # no frame promised to beat the earlier look, so no still was spent
    assert out.best is seen_before and out.frames_evaluated == 4


def test_a_worse_still_never_replaces_the_best_photo():
    clock = Clock(0.25)
    fast, _, _ = _scripted([2.0, 1.5, 1.2], clock)
    stills = iter([2.4, 1.3, 3.0])  # what the confirmed stills read: the second is the best

    def photo() -> Photo:
        return Photo(np.zeros((8, 8, 3), np.uint8), np.zeros((20, 4), np.float32), next(stills), clock.t)

    cfg = CaptureConfig(enabled=True, window_s=0.75, min_still_interval_s=0.0)
    out = capture_on_alignment(clock.now, clock.frame, photo, fast, 5.0, cfg)
    assert out.stills == 3 and out.best is not None and out.best.e_kpa == pytest.approx(1.3)


def test_a_drone_that_never_reaches_the_trigger_still_fires_where_it_passes_closer_than_its_best():
    clock = Clock(0.25)
    fast, still, _ = _scripted([5.2, 4.9, 4.0, 4.6, 3.1, 5.0], clock)  # never ≤ 3 px, the outdoor trigger
    seen_before = Photo(np.zeros((8, 8, 3), np.uint8), np.zeros((20, 4), np.float32), 5.5, 0.0)
    cfg = CaptureConfig(enabled=True, window_s=1.5, min_still_interval_s=0.0, improve_frac=0.8)
    out = capture_on_alignment(clock.now, clock.frame, still, fast, 10.0, cfg, best=seen_before)
    assert out.stills == 2 and out.best is not None and out.best.e_kpa == pytest.approx(3.1)  # 4.0 ≤ 0.8·5.5,
    # then 3.1 ≤ 0.8·4.0; 4.9 and 4.6 were not under 0.8 of the best
    never = CaptureConfig(enabled=True, window_s=1.5, min_still_interval_s=0.0, improve_frac=0.0)
    clock = Clock(0.25)
    fast, still, _ = _scripted([5.2, 4.9, 4.0, 4.6, 3.1, 5.0], clock)
    assert capture_on_alignment(clock.now, clock.frame, still, fast, 10.0, never, best=seen_before).stills == 0


def test_no_still_fires_above_the_trigger_and_the_window_is_bounded():
    clock = Clock(0.5)
    fast, still, seen = _scripted([4.5] * 100, clock)
    cfg = CaptureConfig(enabled=True, window_s=5.0, trigger_frac=0.6)
    out = capture_on_alignment(clock.now, clock.frame, still, fast, 5.0, cfg)
    assert out.best is None and out.stills == 0
    assert out.frames_evaluated == len(seen) == 10  # 5 s of vehicle time at 2 frames a second


def test_servo_gets_every_fast_look_with_its_capture_time():
    clock = Clock(0.25)
    fast, still, _ = _scripted([4.0] * 8, clock)
    got: list[float] = []
    capture_on_alignment(clock.now, clock.frame, still, fast, 5.0, CaptureConfig(enabled=True, window_s=1.0),
                         servo=lambda look, t: got.append(t))
    assert got == pytest.approx([0.1, 0.35, 0.6, 0.85])


def test_fast_aligner_reads_key_flow_back_in_full_resolution_pixels():
    target = np.zeros((480, 640, 3), np.uint8)
    shapes = []

    def align(t: np.ndarray, c: np.ndarray) -> SimpleNamespace:
        shapes.append((t.shape, c.shape))
        kf = np.array([[100.0, 50.0, 103.0, 50.0], [10.0, 20.0, 13.0, 20.0]])  # 3 px right at half size
        return SimpleNamespace(keyflow=kf, e_kpa=3.0, flow=np.full((240, 320, 2), (3.0, 0.0), np.float32),
                               flow_bw=None)

    look = fast_aligner(align, target, 0.5)(np.zeros((480, 640, 3), np.uint8))
    assert shapes == [((240, 320, 3), (240, 320, 3))]
    assert look is not None and look.e_kpa == pytest.approx(6.0)
    assert look.keyflow[0] == pytest.approx([200.5, 100.5, 206.5, 100.5])  # pixel centres at integers
    assert look.flow is not None and look.flow.shape == (480, 640, 2) and look.flow[5, 5, 0] == pytest.approx(6.0)


def test_better_prefers_the_lower_finite_error():
    a = Photo(np.zeros(1), np.zeros((0, 4)), 2.0, 0.0)
    b = Photo(np.zeros(1), np.zeros((0, 4)), math.nan, 0.0)
    assert better(a, b) is a and better(b, a) is a and better(None, a) is a and better(None, None) is None


def test_outdoors_the_pixel_ceilings_hold_where_θ_is_loose():
    clock = Clock(0.25)
    fast, still, _ = _scripted([5.0, 2.5, 1.8, 0.9, 0.5], clock)
    out = capture_on_alignment(clock.now, clock.frame, still, fast, 10.0,
                               CaptureConfig(enabled=True, min_still_interval_s=0.0, window_s=10))
    assert out.stills == 3 and out.best is not None and out.best.e_kpa == pytest.approx(0.9)  # 5 px never fired


def test_capture_config_names_a_bad_field():
    with pytest.raises(ConfigError, match="good_frac"):
        CaptureConfig(good_frac=0.9, trigger_frac=0.5)


def test_the_shift_predictor_extrapolates_the_image_motion_and_keeps_the_rest():
    from rephoto.stage2.capture import ShiftPredictor

    p = ShiftPredictor(window_s=0.5)
    for k in range(5):  # the image moving 10 px/s along x, a 1 px rotation residual on top
        x = 2.0 + 1.0 * k
        e = p.predict(np.array([[0.0, 0.0, x, 0.0]] * 10), x + 1.0, 0.1 * k, 0.1 * k + 0.3)
    assert e == pytest.approx(6.0 + 3.0 + 1.0)
    assert ShiftPredictor(0.5).predict(np.array([[0, 0, 4.0, 0]]), 4.0, math.nan, 1.0) == 4.0  # no capture time


def _passing(predict: bool) -> float:
    """A drone sweeping through the viewpoint at 20 px/s; frames 0.2 s old, stills exposed 0.1 s after firing:
    the E_kpa of the one still fired."""
    t = [0.0]
    shift = lambda s: 6.0 - 20.0 * s  # noqa: E731

    def frame():
        t[0] += 0.1
        return np.zeros((8, 8, 3), np.uint8), t[0] - 0.2

    def fast(_rgb):
        x = shift(t[0] - 0.2)
        return ScaledLook(np.array([[0.0, 0.0, x, 0.0]] * 20), abs(x), None, None)

    def still():
        return Photo(np.zeros((8, 8, 3), np.uint8), np.zeros((20, 4), np.float32), abs(shift(t[0] + 0.1)), t[0])

    cfg = CaptureConfig(window_s=2.0, max_stills=1, min_still_interval_s=0.0, predict=predict, still_lead_s=0.1)
    out = capture_on_alignment(lambda: t[0], frame, still, fast, 5.0, cfg)
    return out.best.e_kpa


def test_a_still_fired_on_the_predicted_look_is_closer_than_one_fired_on_the_late_frame():
    assert _passing(predict=True) == pytest.approx(2.0) and _passing(predict=False) == pytest.approx(4.0)
