"""The firmware's clock as the companion reads it: a busy loop reads a backlog at once, never early."""

import numpy as np
import pytest

from rephoto.sim.firmware_clock import FirmwareClock


def _read_with_stalls(clock: FirmwareClock, rate: float, seconds: float, seed: int) -> list[float]:
    """A firmware at ``rate`` sending every 40 ms (its clock from 100 s), read by a loop that stalls for
    0.2–1.5 s at random and then reads the whole backlog; returns the clock's error after each read."""
    rng = np.random.default_rng(seed)
    sent = np.arange(0.0, seconds + 5.0, 0.04)  # monotonic send times
    checks, t, i = [], 0.0, 0
    while t < seconds:
        t += rng.uniform(0.2, 1.5) if rng.random() < 0.3 else 0.01
        while i < len(sent) and sent[i] <= t:
            clock.note(100.0 + rate * sent[i], t)
            i += 1
        checks.append(clock.now(t) - (100.0 + rate * t))
    return checks


@pytest.mark.parametrize("rate", [1.0, 0.7, 10.0])
def test_a_backlog_does_not_make_the_clock_lag(rate):
    clock = FirmwareClock(rate=1.0)
    errors = _read_with_stalls(clock, rate, 30.0, seed=3)
    errors = errors[len(errors) // 3:]  # once the rate has settled
    assert max(abs(e) for e in errors) < 0.05 * rate + 0.01
    assert clock.rate == pytest.approx(rate, rel=0.05)


def test_a_backlog_read_at_once_is_dated_by_its_newest_message():
    """Anchored to the first message of a backlog, the clock would be late by the whole stall (here 1 s)."""
    clock = FirmwareClock()
    for k in range(25):  # 1 s of readings, all read at once after a 1 s stall
        clock.note(100.0 + 0.04 * k, 2.0)
    assert clock.now(2.0) == pytest.approx(100.96, abs=1e-9)  # the newest: 40 ms behind the truth (101.0)


def test_a_restarted_firmware_starts_the_clock_again():
    clock = FirmwareClock()
    for k in range(100):
        clock.note(500.0 + 0.04 * k, 0.04 * k)
    clock.note(0.5, 4.0)
    assert clock.now(4.1) == pytest.approx(0.6, abs=1e-6)


def test_a_speedup_change_takes_the_rate_asked_and_the_clock_goes_on_from_where_it_was():
    clock = FirmwareClock()
    for k in range(100):
        clock.note(0.04 * k, 0.04 * k)
    clock.restart(10.0)
    assert clock.now(3.96) == pytest.approx(3.96) and clock.latest_boot_s == pytest.approx(3.96)  # not 0
    clock.note(4.0, 4.0)
    assert clock.now(4.1) == pytest.approx(5.0, abs=1e-6)  # the newest reading at the rate asked


def test_the_clock_never_goes_back_between_readings():
    clock = FirmwareClock()
    rng = np.random.default_rng(5)
    last, t = 0.0, 0.0
    for k in range(2000):  # 40 ms messages, read 0–300 ms late
        t = max(t, 0.04 * k + rng.uniform(0.0, 0.3))
        clock.note(100.0 + 0.04 * k, t)
        now = clock.now(t)
        assert now >= last
        last = now
