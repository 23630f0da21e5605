"""Outdoors the companion moves the firmware's simulated GNSS by the preset's wander (SIM_GPS1_GLTCH_*):
what it sends converts back to the wander itself, and indoors (visual odometry) it sends nothing."""

import types

import numpy as np
import pytest

from rephoto.sim.companion import Companion, CompanionConfig
from rephoto.sim.local_origin import LocalOrigin

ORIGIN = LocalOrigin(51.339695, 12.373075, 113.0)


class ParamSink:
    """Stands in for the link's encoder: keeps the latest PARAM_SET value of each name."""

    def __init__(self) -> None:
        self.values: dict[str, float] = {}
        self.sends = 0

    def param_set_send(self, system, component, name: bytes, value: float, kind) -> None:
        self.values[name.decode()] = value
        self.sends += 1


def _companion(**kw) -> tuple[Companion, ParamSink]:
    c = Companion(CompanionConfig(url="tcp:127.0.0.1:9", origin=ORIGIN, wander_std_m=0.3, wander_vertical_m=0.1,
                                  wander_tau_s=5.0, seed=4, **kw))
    sink = ParamSink()
    c._conn = types.SimpleNamespace(mav=sink)
    c._snapshot = object()  # connected: the wander runs
    return c, sink


def test_the_gnss_offset_sent_is_the_wander_in_degrees_and_metres():
    c, sink = _companion(gnss_wander=True)
    for _ in range(200):  # 40 s of simulated time at 5 Hz
        c._gnss_wander()
    err = c._wander.err
    assert np.linalg.norm(err[:2]) > 0.02, "it wandered"
    n, e = ORIGIN.north_east(ORIGIN.lat_deg + sink.values["SIM_GPS1_GLTCH_X"],
                             ORIGIN.lon_deg + sink.values["SIM_GPS1_GLTCH_Y"])
    assert (n, e, -sink.values["SIM_GPS1_GLTCH_Z"]) == pytest.approx(tuple(err), abs=1.5e-3)
    assert sink.sends < 3 * 200, "only where it moved by a millimetre"


def test_indoors_or_without_it_nothing_is_sent():
    for kw in ({"gnss_wander": True, "vision": True}, {"gnss_wander": False}):
        c, sink = _companion(**kw)
        for _ in range(20):
            c._gnss_wander()
        assert sink.sends == 0, kw


def test_a_reseed_gives_the_next_trial_noise_of_its_own_without_moving_the_fix():
    a, _ = _companion(gnss_wander=True)
    b, _ = _companion(gnss_wander=True)
    for _ in range(30):
        a._gnss_wander()
        b._gnss_wander()
    before = a._wander.err.copy()
    a.reseed(9)
    assert a._reseed == 9  # applied at the next wander step, not from the caller's thread
    a._gnss_wander()
    b._gnss_wander()
    assert a._reseed is None and np.linalg.norm(a._wander.err - before) < 0.05, "no jump the EKF would reject"
    for _ in range(200):  # from there on its own noise
        a._gnss_wander()
        b._gnss_wander()
    assert np.linalg.norm(a._wander.err - b._wander.err) > 0.01
