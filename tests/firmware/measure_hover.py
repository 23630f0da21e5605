"""How still each vehicle truly holds a hover, and how it settles a 2 cm step, in our world under a preset.

The firmware's EKF flies on the companion's position estimate (indoors: visual odometry carrying the preset's
wander), ours on its own estimate with the same wander model. Between two looks of Stage 2 (1–3 s) the true
camera should move as little as the estimate allows: this script measures that motion from the truth channel,
for both vehicles in the same run::

    .venv/bin/python tests/firmware/measure_hover.py --site indoor --conditions paper --seconds 40

It prints one JSON object per vehicle (metres, vehicle seconds): the true position's std over the hover, the
median and p90 true displacement over 1 s and 3 s, the std of the estimate's error, and a 2 cm step's true
error 1, 2 and 3 s after it was sent.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from rephoto.drone.client import Drone
from rephoto.sim.serve import ServeConfig, vehicle_process
from rephoto.sim.sites import get_site
from rephoto.sim.truth import TruthClient

ALT_M = 1.5


def _sample(truth: TruthClient, seconds: float, hz: float = 10.0) -> np.ndarray:
    """Rows (vehicle t, true n e d, estimated n e d) for ``seconds`` of vehicle time."""
    rows: list[list[float]] = []
    t_end = None
    while True:
        s = truth.state()
        t = float(s["time_s"])
        t_end = t + seconds if t_end is None else t_end
        rows.append([t, *s["position_ned"], *s["est_position_ned"]])
        if t >= t_end:
            return np.array(rows)
        time.sleep(1.0 / hz)


def _displacement(rows: np.ndarray, lag_s: float) -> tuple[float, float]:
    """Median and p90 of |p(t + lag) − p(t)|, true position."""
    t, p = rows[:, 0], rows[:, 1:4]
    j = np.searchsorted(t, t + lag_s)
    ok = j < len(t)
    d = np.linalg.norm(p[j[ok]] - p[ok], axis=1)
    return float(np.median(d)), float(np.percentile(d, 90))


def _step(drone: Drone, truth: TruthClient, start: np.ndarray) -> dict[str, float]:
    """A 2 cm step east from ``start``: the true error to the true target after 1, 2 and 3 s."""
    true0 = np.asarray(truth.state()["position_ned"], float)
    target_true = true0 + np.array([0.0, 0.02, 0.0])
    drone.send_position_ned(start + np.array([0.0, 0.02, 0.0]), yaw=drone.telemetry().yaw)
    rows = _sample(truth, 3.2, hz=20.0)
    out = {}
    for lag in (1.0, 2.0, 3.0):
        k = min(np.searchsorted(rows[:, 0], rows[0, 0] + lag), len(rows) - 1)
        out[f"step_error_after_{lag:g}s_m"] = float(np.linalg.norm(rows[k, 1:4] - target_true))
    return out


def measure(flight_stack: str, site: str, conditions: str | None, seconds: float, seed: int) -> dict[str, Any]:
    vp = next(iter(get_site(site).viewpoints.values()))
    config = ServeConfig(site=site, lighting="noon", flight_stack=flight_stack, instance=None, camera=False,
                         conditions=conditions, mavlink="udpin:127.0.0.1:0", seed=seed)
    with vehicle_process(config, timeout_s=120.0) as (_proc, info), Drone.connect(info.connect, timeout_s=15) as d:
        truth = TruthClient(info.truth)
        d.wait_ready(90.0)
        d.set_mode("GUIDED")
        d.arm()
        d.takeoff(ALT_M, timeout_s=40.0)
        start = np.array([vp.position_ned[0], vp.position_ned[1], -ALT_M])
        d.goto_ned(start, vp.yaw, timeout_s=60.0, tolerance_m=0.1)
        _sample(truth, 3.0)  # settle
        rows = _sample(truth, seconds)
        err = rows[:, 4:7] - rows[:, 1:4]
        result: dict[str, Any] = {
            "flight_stack": flight_stack, "site": site, "conditions": conditions, "seconds": seconds,
            "true_std_m": rows[:, 1:4].std(axis=0).round(4).tolist(),
            "estimate_error_std_m": err.std(axis=0).round(4).tolist(),
        }
        for lag in (1.0, 3.0):
            med, p90 = _displacement(rows, lag)
            result[f"true_motion_{lag:g}s_median_m"], result[f"true_motion_{lag:g}s_p90_m"] = med, p90
        result.update(_step(d, truth, start))
        d.land()
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--site", default="indoor")
    p.add_argument("--conditions", default="paper")
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stacks", default="ardupilot,rephoto")
    a = p.parse_args()
    for stack in a.stacks.split(","):
        print(json.dumps(measure(stack, a.site, a.conditions or None, a.seconds, a.seed)), flush=True)


if __name__ == "__main__":
    main()
