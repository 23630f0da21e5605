"""The position estimate's wander starts stationary: a receiver's error does not start at zero at take-off."""

import numpy as np
import pytest

from rephoto.sim.vehicle.wander import EstimateWander


def _first_seconds(settled: bool, seeds: int = 60, dt: float = 0.05, seconds: float = 10.0):
    """Per seed: |err| at the start, and the median 1 s change of the wander over its first ``seconds``."""
    starts, rates = [], []
    for seed in range(seeds):
        w = EstimateWander(0.75, 0.25, 60.0, order=2)
        if settled:
            w.settle(np.random.default_rng([seed, 2]))
        rng = np.random.default_rng(seed)
        starts.append(float(np.hypot(*w.err[:2])))
        xs = np.array([w.step(dt, rng.standard_normal(3))[:2].copy() for _ in range(int(seconds / dt))])
        k = round(1.0 / dt)
        rates.append(float(np.median(np.hypot(*(xs[k:] - xs[:-k]).T))))
    return np.array(starts), np.array(rates)


def test_a_settled_wander_starts_at_its_stationary_size_and_rate():
    starts, rates = _first_seconds(settled=True)
    zero_starts, zero_rates = _first_seconds(settled=False)
    # stationary: |err| of a 2-D Gaussian with a 0.75 m std per axis has a median of 0.75·sqrt(2 ln 2) = 0.88 m
    assert 0.6 < float(np.median(starts)) < 1.2 and float(np.max(zero_starts)) < 0.05
    # its rate (about 1.45 cm in 1 s once stationary) from the first second on; from zero it is far slower
    assert 0.010 < float(np.median(rates)) < 0.020
    assert float(np.median(zero_rates)) < 0.5 * float(np.median(rates))


def test_settling_is_seeded():
    a, b = EstimateWander(0.3, 0.1, 30.0, 2), EstimateWander(0.3, 0.1, 30.0, 2)
    assert np.array_equal(a.settle(np.random.default_rng(5)), b.settle(np.random.default_rng(5)))


def _median_speed(w: EstimateWander, seed: int, seconds: float = 30.0, dt: float = 0.01) -> float:
    rng = np.random.default_rng(seed)
    w.settle(rng)
    xs = np.array([w.step(dt, rng.standard_normal(3), rng.standard_normal(3))[:2].copy()
                   for _ in range(int(seconds / dt))])
    return float(np.median(np.hypot(*(np.diff(xs, axis=0) / dt).T)))


def test_the_fast_part_moves_the_estimate_at_the_receivers_velocity_accuracy():
    """GNSS under ``paper``: a 4 cm, 1 s fast part on the 0.75 m, 60 s wander: a median 3.5–7 cm/s horizontally
    (the u-blox class's 0.05 m/s), where the slow wander alone moves about 2 cm/s."""
    fast = np.median([_median_speed(EstimateWander(0.75, 0.25, 60.0, 2, 0.04, 0.013, 1.0), s) for s in range(6)])
    slow = np.median([_median_speed(EstimateWander(0.75, 0.25, 60.0, 2), s) for s in range(6)])
    assert 0.035 < fast < 0.07 and slow < 0.025 and fast > 2 * slow


def test_the_fast_part_keeps_its_std_and_needs_its_normals():
    w = EstimateWander(0.0, 0.0, 60.0, 2, 0.04, 0.013, 1.0)
    rng = np.random.default_rng(4)
    errs = np.array([w.step(0.05, rng.standard_normal(3), rng.standard_normal(3)).copy() for _ in range(40_000)])
    assert 0.03 < errs[:, 0].std() < 0.05 and 0.009 < errs[:, 2].std() < 0.017
    with pytest.raises(ValueError, match="n_fast"):
        w.step(0.05, rng.standard_normal(3))
    held = w.err
    w.step(0.05, rng.standard_normal(3), rng.standard_normal(3))
    assert held is w.err, "err is updated in place: the vehicle keeps a reference to it"
