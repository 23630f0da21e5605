"""How still a vehicle hovers, and whether the capture servo's law brings it to a point: measured on the truth.

    python scripts/hover_probe.py --autopilot ardupilot --conditions paper [--site yard] [--hovers N] [--json OUT]

One vehicle process as ``rephoto bench rephoto`` flies it (``bench.rephoto_flight.airborne``), at 3 m:

1. **Hover** for ``--hover-s``: the median distance the true position moves in 0.2, 0.5, 1 and 3 s, and the same for
   the estimate's error (estimate minus truth: the wander the position controller follows).
2. **Steps** (``--steps``): setpoints 2, 5 and 10 cm north and back; on the vehicle's own estimate (what its
   position controller follows), the time to 50 % and 90 % of each step and what is left of it at 3 s.
3. **Servo on the truth**, once per law: a point 10 cm north and 6 cm east of where the drone is. Every 0.4 s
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

LAGS_S = (0.2, 0.5, 1.0, 3.0)
STEPS_M = (0.02, 0.05, 0.10)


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
    for lag in LAGS_S:
        k = max(1, round(lag / step))
        for name, xs in (("true_move", np.array(true)), ("estimate_error_change", np.array(err))):
            out[f"{name}_{lag:g}s_cm"] = round(100 * float(np.median(np.linalg.norm(xs[k:] - xs[:-k], axis=1))), 2)
    return out


def _steps(drone, truth) -> dict[str, float]:
    """The response to small position setpoints, on the vehicle's own estimate (what its controller follows):
    for steps of 2, 5 and 10 cm north and back, the time to 50 % and 90 % of the step and the part left at 3 s."""
    out = {}
    for size in STEPS_M:
        for sign in (1.0, -1.0):
            start = np.asarray(truth.state()["est_position_ned"])
            goal = start + np.array([sign * size, 0.0, 0.0])
            drone.send_position_ned(goal)
            t0, rows = time.monotonic(), []
            while time.monotonic() < t0 + 3.0:
                rows.append((time.monotonic() - t0, sign * (truth.state()["est_position_ned"][0] - start[0])))
                time.sleep(0.05)
            t, x = np.array(rows).T
            for frac in (0.5, 0.9):
                reached = np.nonzero(x >= frac * size)[0]
                key = f"step_{100 * size:g}cm_t{round(100 * frac)}_s"
                out.setdefault(key, []).append(float(t[reached[0]]) if len(reached) else float("nan"))
            out.setdefault(f"step_{100 * size:g}cm_left_at_3s_cm", []).append(100 * float(size - x[-5:].mean()))
    return {k: round(float(np.nanmean(v)), 3) for k, v in out.items()}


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
    ap.add_argument("--hovers", type=int, default=1, help="vehicle processes, seeds 0..N-1")
    ap.add_argument("--no-servo", action="store_true", help="no servo rows")
    ap.add_argument("--steps", action="store_true", help="also the response to 2, 5 and 10 cm setpoints")
    ap.add_argument("--json")
    a = ap.parse_args()
    results = []
    for k in range(a.hovers):
        cfg = RephotoBenchConfig(autopilot=a.autopilot, conditions=a.conditions, seed=k)
        with airborne(a.site, "noon", cfg, a.conditions) as (drone, truth, _info):
            drone.send_position_ned(np.asarray(drone.telemetry().position_ned) + np.array([0.0, 0.0, -1.8]))
            time.sleep(8.0)
            one = {"seed": k, **_hover(drone, truth, a.hover_s)}
            if a.steps:
                one.update(_steps(drone, truth))
            if not a.no_servo:
                for law in ("from_here", "running"):
                    one[f"servo_{law}_error_cm"] = _servo(drone, truth, law, a.lag_s)
        print(json.dumps(one), flush=True)
        results.append(one)
    result = {"autopilot": a.autopilot, "conditions": a.conditions, "site": a.site, "hovers": results,
              "median": {key: round(float(np.median([r[key] for r in results])), 2)
                         for key in results[0] if key != "seed"}}
    print(json.dumps(result))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
