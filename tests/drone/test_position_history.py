"""Where the drone reported itself at a given vehicle time (the position history of LOCAL_POSITION_NED)."""

import collections
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from rephoto.drone.core import DroneCore
from rephoto.drone.telemetry import TelemetryPlugin


def _core_with(times):
    core = SimpleNamespace(cond=threading.Condition(), pos_history=collections.deque(maxlen=500))
    for t in times:
        DroneCore._record_position(core, SimpleNamespace(time_boot_ms=int(t * 1000), x=2.0 * t, y=-t, z=-1.0))
    return core


def test_a_time_between_two_reports_is_interpolated_and_outside_them_is_nan():
    plugin = TelemetryPlugin(_core_with([1.0, 1.02, 1.04, 1.06]), commands=None)
    assert plugin.position_at(1.03) == pytest.approx([2.06, -1.03, -1.0])
    assert np.isnan(plugin.position_at(0.9)).all()
    assert np.isnan(plugin.position_at(1.2)).all()
    assert np.isnan(plugin.position_at(float("nan"))).all()
    many = plugin.position_at(np.array([1.03, 0.9, 1.05]))  # the heading probe asks for every lag at once
    assert many.shape == (3, 3) and many[0] == pytest.approx([2.06, -1.03, -1.0]) and np.isnan(many[1]).all()
    assert many[2] == pytest.approx([2.1, -1.05, -1.0])


def test_a_vehicle_clock_that_goes_back_forgets_the_old_reports():
    core = _core_with([5.0, 5.02, 0.1, 0.12])  # a reboot between the second and the third
    assert [t for t, *_ in core.pos_history] == [0.1, 0.12]


def test_a_late_or_repeated_report_is_dropped_not_taken_for_a_reboot():
    core = _core_with([5.0, 5.02, 5.04, 5.02, 5.06])
    assert [t for t, *_ in core.pos_history] == [5.0, 5.02, 5.04, 5.06]


def test_the_heading_history_interpolates_across_pi_and_takes_arrays():
    core = SimpleNamespace(cond=threading.Condition(), yaw_history=collections.deque(maxlen=500))
    from rephoto.drone.core import _record

    for t, yaw in ((1.0, 3.10), (1.05, -3.10), (1.10, -3.05)):  # through +π to −π: a small turn right
        _record(core.yaw_history, t, (yaw,))
    plugin = TelemetryPlugin(core, commands=None)
    mid = plugin.yaw_at(1.025)
    assert mid == pytest.approx(np.pi, abs=0.01), "not the way round through 0"
    got = plugin.yaw_at(np.array([0.5, 1.0, 1.2]))
    assert np.isnan(got[0]) and got[1] == pytest.approx(3.10) and np.isnan(got[2])
    assert np.isnan(plugin.yaw_at(float("nan")))
