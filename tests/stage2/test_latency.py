"""The latency of a stream without capture times, found from the heading: the image's sideways shift follows
the reported heading by the latency."""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.stage2.latency import LatencyConfig, estimate_latency, probe_latency, with_capture_times

F = 530.0  # px


class _World:
    """A drone turning as commanded (first order, 0.15 s), seen by a camera whose frames arrive ``latency_s``
    after their exposure at 10 Hz; the image shifts by −f·Δyaw plus a slow wander and flow noise."""

    def __init__(self, latency_s: float, seed: int = 0) -> None:
        self.t, self.latency_s = 10.0, latency_s
        self.rng = np.random.default_rng(seed)
        self.want, self.yaw = 0.0, 0.0
        self.history = [(self.t, 0.0)]

    def clock(self) -> float:
        return self.t

    def turn_to(self, offset: float) -> None:
        self.want = offset

    def _advance(self, dt: float) -> None:
        for _ in range(round(dt / 0.01)):
            self.t += 0.01
            self.yaw += (self.want - self.yaw) * (0.01 / 0.15)
            self.history.append((self.t, self.yaw))

    def yaw_at(self, t):
        h = np.array(self.history)
        t = np.asarray(t, float)
        out = np.where((t >= h[0, 0]) & (t <= h[-1, 0]), np.interp(t, h[:, 0], h[:, 1]), math.nan)
        return float(out) if out.ndim == 0 else out

    def frames(self) -> tuple[np.ndarray, float]:
        self._advance(0.1)
        seen = self.yaw_at(self.t - self.latency_s)
        return np.array([-F * seen + 0.3 * math.sin(self.t / 3.0) + self.rng.normal(0, 0.15)]), math.nan

    @staticmethod
    def shift(rgb: np.ndarray) -> float:
        return float(rgb[0])


@pytest.mark.parametrize("latency", [0.05, 0.17, 0.32])
def test_a_heading_probe_finds_the_latency_within_two_hundredths(latency):
    w = _World(latency)
    found = probe_latency(w.clock, w.frames, w.shift, w.turn_to, w.yaw_at, F, LatencyConfig())
    assert found == pytest.approx(latency, abs=0.02)


def test_the_fit_reads_the_slope_as_the_focal_length_and_a_still_drone_falls_back_to_the_prior():
    w = _World(0.2)
    for k in range(40):
        w.turn_to(math.radians(1.0) if (k // 6) % 2 else -math.radians(1.0))
        w.frames()
    t = np.arange(11.0, 13.8, 0.1)
    dx = np.array([-F * w.yaw_at(ti - 0.2) for ti in t])
    fit = estimate_latency(t, dx, w.yaw_at, 0.8)
    assert fit is not None and fit.latency_s == pytest.approx(0.2, abs=0.01)
    assert fit.slope_px == pytest.approx(-F, rel=0.05) and fit.plausible(F, 0.6, 0.8)
    still = _World(0.2)
    still.turn_to = lambda offset: None  # the drone does not turn: nothing to read the latency from
    cfg = LatencyConfig(prior_s=0.25)
    assert probe_latency(still.clock, still.frames, still.shift, still.turn_to, still.yaw_at, F, cfg) == 0.25


def test_stamped_frames_pass_unchanged_and_unstamped_ones_take_the_given_latency():
    w = _World(0.2)
    stamped = lambda: (np.zeros(1), 7.5)  # noqa: E731
    frames, latency = with_capture_times(stamped, SimpleNamespace(), w.shift, F, LatencyConfig(), w.clock)
    assert frames is stamped and math.isnan(latency)
    frames, latency = with_capture_times(w.frames, SimpleNamespace(), w.shift, F, LatencyConfig(latency_s=0.3),
                                         w.clock)
    _, t_cap = frames()
    assert latency == 0.3 and t_cap == pytest.approx(w.t - 0.3)
    # a drone that cannot take a position target or keeps no heading history: the prior
    frames, latency = with_capture_times(w.frames, SimpleNamespace(), w.shift, F, LatencyConfig(prior_s=0.15), w.clock)
    assert latency == 0.15


def test_latency_settings_are_checked_and_reach_the_mission():
    with pytest.raises(ConfigError, match="latency_s"):
        LatencyConfig(latency_s=5.0)
    with pytest.raises(ConfigError, match="probe_deg"):
        LatencyConfig(probe_deg=0.0)
    from rephoto.mission import Rephotography
    from rephoto.settings import rephoto_config

    rc = rephoto_config(Rephotography(video_latency_s=0.21), indoor=True)
    assert rc.capture.latency.latency_s == 0.21
    assert rephoto_config(Rephotography(), indoor=True).capture.latency.latency_s is None


def test_a_gusts_push_is_fitted_away_and_a_wrong_way_or_absent_response_is_refused():
    """The image also moves with the drone's position (a gust pushes it): given the reported positions the fit
    still finds the lag; a slope of the wrong sign (a scene moving right on a right turn) is no answer."""
    w = _World(0.15, seed=2)
    rng = np.random.default_rng(5)
    push = np.cumsum(rng.normal(0, 0.01, 400))  # m east, a random walk at the 0.01 s steps below
    t_grid = 10.0 + 0.01 * np.arange(400)
    for k in range(36):
        w.turn_to(math.radians(1.5) if (k // 6) % 2 else -math.radians(1.5))
        w.frames()
    east_at = lambda t: np.interp(t, t_grid, push)  # noqa: E731
    t = np.arange(10.9, 13.5, 0.1)
    dx = np.array([-F * w.yaw_at(ti - 0.15) - 150.0 * east_at(ti - 0.15) for ti in t])
    positions = lambda ts: np.c_[np.zeros(len(ts)), east_at(np.asarray(ts)), np.zeros(len(ts))]  # noqa: E731
    fit = estimate_latency(t, dx, w.yaw_at, 0.8, position_at=positions)
    assert fit is not None and fit.latency_s == pytest.approx(0.15, abs=0.01) and fit.r2 > 0.99
    # a scene moving right on a right turn is no camera's: refused at every lag short of the probe's half period
    assert estimate_latency(t, -dx, w.yaw_at, 0.5, position_at=positions, slope_range=(-2 * F, -0.5 * F)) is None
    noise = np.random.default_rng(1).normal(0, 3.0, len(t))
    fit = estimate_latency(t, noise, w.yaw_at, 0.6, position_at=positions)
    assert fit is None or not fit.plausible(F, 0.6, 0.6)  # nothing in the image followed the turn


def test_the_latency_bench_summarizes_each_site_and_counts_the_probes_that_fitted():
    from rephoto.bench.latency import summarize

    trials = [{"autopilot": "rephoto", "conditions": "paper", "site": "yard", "estimated_s": e, "true_s": 0.1,
               "err_ms": (e - 0.1) * 1000.0, "probe_wall_s": 3.5} for e in (0.11, 0.08, math.nan)]
    (row,) = summarize(trials)
    assert row["probes"] == 3 and row["fitted"] == 2
    assert row["median_abs_err_ms"] == pytest.approx(15.0) and row["max_abs_err_ms"] == pytest.approx(20.0)
    assert row["err_vs_receipt"] == pytest.approx(0.15) and row["err_vs_prior"] == pytest.approx(15.0 / 100.0)


def test_after_the_probe_the_watch_waits_for_the_heading_but_not_forever():
    from rephoto.stage2.latency import _settle_heading

    w = _World(0.2)
    w.yaw = math.radians(1.5)  # the probe's last turn, not yet undone
    drone = SimpleNamespace(telemetry=lambda: SimpleNamespace(yaw=w.yaw))
    t0 = w.t
    _settle_heading(drone, 0.0, w.clock, w.frames)
    assert abs(w.yaw) <= math.radians(0.1) and w.t - t0 < 1.0  # back within 0.1°, a few frames later
    stuck = SimpleNamespace(telemetry=lambda: SimpleNamespace(yaw=0.3))  # a heading that never comes back
    t0 = w.t
    _settle_heading(stuck, 0.0, w.clock, w.frames)
    assert 1.5 <= w.t - t0 < 1.7


def test_a_stopped_vehicle_clock_does_not_hold_the_probe(monkeypatch):
    import rephoto.stage2.latency as lat

    monkeypatch.setattr(lat, "_WALL_SLACK_S", 0.2)
    w = _World(0.2)
    frozen = lambda: 10.0  # noqa: E731  (telemetry stopped, the stream goes on)
    t0 = time.monotonic()
    cfg = LatencyConfig(prior_s=0.25, probe_period_s=0.4, probe_cycles=1, max_s=0.15)
    got = probe_latency(frozen, w.frames, w.shift, w.turn_to, w.yaw_at, F, cfg)
    assert got == 0.25 and time.monotonic() - t0 < 0.4 + 0.15 + 0.2 + 0.5
