"""The firmware airframe's true position below SIM_STATE's 1e-7° integers."""

import math

import numpy as np
import pytest

from rephoto.sim.local_origin import LocalOrigin
from rephoto.sim.sim_state_position import DequantizedPosition


def _truncated_e7(deg: float) -> int:
    return int(deg * 1e7)  # what the C cast in SITL's sim_state_send does: towards zero


@pytest.mark.parametrize("lat, lon", [(50.1, 8.6), (-35.36, -149.16)])
def test_the_integrated_velocity_stays_within_a_millimetre_where_the_integers_jump_a_centimetre(lat, lon):
    origin = LocalOrigin(lat, lon, 100.0)
    dq = DequantizedPosition(origin)
    rng = np.random.default_rng(3)
    raw_err, err = [], []
    for k in range(25 * 20):  # 20 s at 25 Hz of a slow hover wander
        t = k / 25.0
        n, e = 0.04 * math.sin(0.3 * t) + 0.002 * t, 0.03 * math.cos(0.2 * t)
        vn, ve = 0.012 * math.cos(0.3 * t) + 0.002, -0.006 * math.sin(0.2 * t)
        dlat, dlon = origin.offset_deg(n, e)
        q_lat, q_lon = _truncated_e7(lat + dlat), _truncated_e7(lon + dlon)
        qn, qe = origin.north_east(q_lat / 1e7, q_lon / 1e7)
        t_seen = t + rng.uniform(-0.01, 0.01)  # the companion's clock: the latest ATTITUDE, not SIM_STATE's own
        got = dq.update(q_lat, q_lon, vn, ve, t_seen)
        if k > 75:  # after the first crossings of a cell edge have pinned the start
            raw_err.append(max(abs(qn - n), abs(qe - e)))
            err.append(max(abs(got[0] - n), abs(got[1] - e)))
    assert max(raw_err) > 0.006  # the integers alone are off by most of a quantum
    assert max(err) < 0.0015, max(err)


def test_a_long_gap_starts_again_from_the_cell_of_the_latest_integers():
    origin = LocalOrigin(50.0, 8.0, 0.0)
    dq = DequantizedPosition(origin)
    lat0, lon0 = _truncated_e7(50.0) + 5, _truncated_e7(8.0) + 5
    dq.update(lat0, lon0, 1.0, 0.0, 0.0)
    n, e = dq.update(lat0 + 900, lon0, 1.0, 0.0, 5.0)  # 10 m north, 5 s later: the velocity is not integrated
    cn, ce = origin.north_east((lat0 + 900.5) / 1e7, (lon0 + 0.5) / 1e7)
    assert (n, e) == pytest.approx((cn, ce), abs=1e-6)
