"""How still a vehicle hovers, and whether the capture servo's law brings it to a point: measured on the truth.

    python scripts/hover_probe.py --autopilot ardupilot --conditions paper [--site yard] [--json OUT]

One vehicle process as ``rephoto bench rephoto`` flies it (``bench.rephoto_flight.airborne``), at 3 m:

1. **Hover** for ``--hover-s``: the median distance the true position moves in 1 s and 3 s, and the same for
   the estimate's error (estimate minus truth: the wander the position controller follows).
2. **Servo on the truth**, once per law: a point 10 cm north and 6 cm east of where the drone is. Every 0.4 s
   the law gets the error the camera would have seen ``--lag-s`` ago (target minus the true position then)
   and sends a position setpoint: ``from_here`` is the old law (half the error from where the drone reports
   itself now, less velocity × lag), ``running`` is ``stage2.motion.ServoGoal`` (its setpoint moves half the
   way to where the drone was then plus the error, and leads by the drift it tracks). The mean true error
   of the last 8 s of 15.
"""

from __future__ import annotations

import argparse
import collections
import json
import time

import numpy as np

from rephoto.bench.rephoto_config import RephotoBenchConfig
from rephoto.bench.rephoto_flight import airborne
from rephoto.stage2.motion import ServoGoal, compensated_goal


def _hover(drone, truth, seconds: float) -> dict[str, float]:
    t, true, err = [], [], []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s = truth.state()
        t.append(drone.telemetry().time_s)
        true.append(s["position_ned"][:2])
        err.append(np.subtract(s["est_position_ned"], s["position_ned"])[:2])
        time.sleep(0.1)
    out = {}
    step = float(np.median(np.diff(t)))
    for lag in (1, 3):
        k = max(1, round(lag / step))
        for name, xs in (("true_move", np.array(true)), ("estimate_error_change", np.array(err))):
            out[f"{name}_{lag}s_cm"] = round(100 * float(np.median(np.linalg.norm(xs[k:] - xs[:-k], axis=1))), 2)
    return out


def _servo(drone, truth, law: str, lag_s: float) -> float:
    target = np.asarray(truth.state()["position_ned"]) + np.array([0.10, 0.06, 0.0])
    seen_at: collections.deque = collections.deque()
    goal = ServoGoal(gain=0.5, max_step_m=0.1, deadband_m=0.004)
    errors = []
    end = time.monotonic() + 15.0
    while time.monotonic() < end:
        now, true = time.monotonic(), np.asarray(truth.state()["position_ned"])
        tel = drone.telemetry()
        seen_at.append((now, true, np.asarray(tel.position_ned), tel.time_s))
        while len(seen_at) > 1 and seen_at[1][0] <= now - lag_s:
            seen_at.popleft()
        _, true_then, reported_then, t_then = seen_at[0]
        error = target - true_then
        error[2] = 0.0
        p, v = np.asarray(tel.position_ned), np.asarray(tel.velocity_ned)
        if law == "from_here":
            setpoint = compensated_goal(p, v, lag_s, 0.5 * error, 0.0)
        else:
            setpoint = goal.update(reported_then, error, t_then, tel.time_s)
            setpoint = goal.goal if setpoint is None else setpoint
        drone.send_position_ned(setpoint)
        errors.append(float(np.linalg.norm((target - true)[:2])))
        time.sleep(0.4)
    return round(100 * float(np.mean(errors[-20:])), 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("rephoto", "ardupilot"), default="ardupilot")
    ap.add_argument("--conditions", default="paper")
    ap.add_argument("--site", default="yard")
    ap.add_argument("--hover-s", type=float, default=20.0)
    ap.add_argument("--lag-s", type=float, default=0.6)
    ap.add_argument("--json")
    a = ap.parse_args()
    cfg = RephotoBenchConfig(autopilot=a.autopilot, conditions=a.conditions)
    with airborne(a.site, "noon", cfg, a.conditions) as (drone, truth, _info):
        drone.send_position_ned(np.asarray(drone.telemetry().position_ned) + np.array([0.0, 0.0, -1.8]))
        time.sleep(8.0)
        result = {"autopilot": a.autopilot, "conditions": a.conditions, "site": a.site,
                  **_hover(drone, truth, a.hover_s)}
        for law in ("from_here", "running"):
            result[f"servo_{law}_error_cm"] = _servo(drone, truth, law, a.lag_s)
    print(json.dumps(result))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
