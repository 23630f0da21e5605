"""rephotograph() failure behaviour against the real vehicle process (MAVLink, autopilot, physics).

The camera and the map are replaced by the truth channel (test set-up only): the localizer returns
the true camera pose plus a bias, and the key flow comes from projecting fixed 3D points into the
target and the true current camera. What is real: the link, the autopilot, wind, the fence, the
vehicle's clock. Checked: the client-side fence and speed cap hold in flight, wind ends the loop
within its budget with a reason, and a vehicle that stops talking ends it as "link lost".

The vehicles run on a ``SPEEDUP``× clock (the flight code keeps to vehicle time, as ``rephoto map survey`` and
the capture flights do): the test's own waits and the truth polling are scaled to it, so they cover the same
vehicle time as in real time; the wall-time limits (the loop's budget, the asserted bounds) are as before.
"""

import math
import os
import signal
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from rephoto import geometry as g
from rephoto.errors import LinkError

pytestmark = pytest.mark.slow

SPEEDUP = 4.0  # vehicle seconds per wall second
K = g.Intrinsics.from_hfov(640, 480, math.radians(70.0))
TARGET_P = np.array([1.0, 0.0, -2.0])
TARGET_YAW = 0.0


class LastPose:
    """The true camera pose; the last one seen when the (frozen) vehicle's truth channel is silent, so
    that only the MAVLink side can notice a dead vehicle."""

    def __init__(self, truth):
        self.truth, self.last = truth, None

    def __call__(self):
        from rephoto.errors import LinkError

        try:
            self.last = self.truth.camera_pose()
        except LinkError:
            if self.last is None:
                raise
        return self.last


class TruthLocalizer:
    def __init__(self, pose, bias=(0.04, 0.08, 0.03)):
        self.pose, self.bias = pose, np.array(bias)

    def localize(self, rgb, K):
        p = self.pose()
        return SimpleNamespace(pose=g.Pose.from_center(p.R, p.center + self.bias), confidence=0.9, num_inliers=300)


class TruthAligner:
    def __init__(self, pose, target_pose, seed=0, on_call=None):
        rng = np.random.default_rng(seed)
        n = 200
        depth = rng.uniform(3.0, 6.0, n)
        ray = np.c_[rng.uniform(-0.5, 0.5, n), rng.uniform(-0.35, 0.35, n), np.ones(n)]
        self.X = g.backproject(np.c_[ray[:, 0] * K.fx + K.cx, ray[:, 1] * K.fy + K.cy], depth, target_pose, K)
        self.pose, self.target, self.rng, self.on_call, self.calls = pose, target_pose, rng, on_call, 0

    def __call__(self, target_rgb, current_rgb):
        self.calls += 1
        if self.on_call is not None:
            self.on_call(self.calls)
        uv_t, _ = g.project(self.X, self.target, K)
        uv_c, z = g.project(self.X, self.pose(), K)
        ok = (z > 0.1) & (uv_c[:, 0] >= 0) & (uv_c[:, 0] < K.width) & (uv_c[:, 1] >= 0) & (uv_c[:, 1] < K.height)
        kf = np.c_[uv_t[ok], uv_c[ok] + self.rng.normal(0, 0.3, (ok.sum(), 2))]
        return SimpleNamespace(keyflow=kf, e_kpa=float(np.linalg.norm(kf[:, 2:] - kf[:, :2], axis=1).mean()))


class Recorder(threading.Thread):
    """True positions and speeds, polled from the truth channel while the loop flies."""

    def __init__(self, truth):
        super().__init__(daemon=True)
        self.truth, self.stop, self.p, self.v = truth, threading.Event(), [], []

    def run(self):
        while not self.stop.is_set():
            try:
                s = self.truth.state()
            except LinkError:  # the vehicle may be stopped on purpose
                time.sleep(0.05)
                continue
            self.p.append(np.array(s["position_ned"]))
            self.v.append(np.array(s["velocity_ned"]))
            time.sleep(0.05 / SPEEDUP)  # every 0.05 s of vehicle time, as in real time


def _frame():
    return np.zeros((480, 640, 3), np.uint8)


def _calibration(start, yaw):
    from rephoto.stage1.calibration import calibrate_from_poses

    shots = [g.camera_pose_from_vehicle(start + g.frd_to_ned(np.array(m, float), yaw), yaw, 0.0)
             for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0])]
    return calibrate_from_poses(*shots)


def _fly(info, start, config, controller, on_call=None):
    """Takeoff, teleport to ``start``, rephotograph the target; returns (result, recorder, wall s)."""
    from rephoto.drone.client import Drone
    from rephoto.rephotograph import TargetSpec, rephotograph
    from rephoto.sim.truth import TruthClient

    truth = TruthClient(info.truth)
    target_pose = g.camera_pose_from_vehicle(TARGET_P, TARGET_YAW, 0.0)
    with Drone.connect(info.connect, timeout_s=30) as drone:
        if not drone.telemetry().armed:
            drone.set_mode("GUIDED")
            drone.arm()
            drone.takeoff(1.5, wait=True, timeout_s=60)
        truth.teleport(start, TARGET_YAW + math.radians(2.0), 0.0)
        drone.hover()
        time.sleep(0.5 / SPEEDUP)
        pose = LastPose(truth)
        aligner = TruthAligner(pose, target_pose, on_call=on_call)
        rec = Recorder(truth)
        rec.start()
        t0 = time.monotonic()
        try:
            res = rephotograph(drone, _frame, TruthLocalizer(pose), _calibration(start, TARGET_YAW),
                               TargetSpec("t", _frame(), target_pose), K, config, capture=_frame, aligner=aligner,
                               map_points=aligner.X if controller == "6dof" else None)
        finally:
            rec.stop.set()
            rec.join(2.0)
        return res, rec, time.monotonic() - t0


def _config(controller, **kw):
    from rephoto.rephotograph import RephotoConfig
    from rephoto.stage1.coarse import CoarseConfig
    from rephoto.stage2.interleaved import InterleavedConfig

    base = dict(coarse=CoarseConfig(max_iterations=10, budget_wall_s=40.0), controller=controller,
                interleaved=InterleavedConfig(theta_px=3.0), max_iterations=20, budget_wall_s=60.0, settle_s=0.2)
    base.update(kw)
    return RephotoConfig(**base)


def _serve(**kw):
    from rephoto.sim.serve import ServeConfig

    return ServeConfig(site="yard", mavlink="udpin:127.0.0.1:0", camera=False, nav_drift_m=0.0, seed=3,
                       speedup=SPEEDUP, **kw)


def test_fence_and_speed_cap_hold_in_flight_then_a_silent_vehicle_is_link_lost():
    from rephoto.drone.limits import SafetyLimits
    from rephoto.sim.serve import vehicle_process
    from rephoto.sim.truth import TruthClient

    start = TARGET_P + np.array([-0.6, 0.3, 0.1])
    # the client fence's north face (minus its margin) at 0.7 m: the target, at 1.0 m, is out of reach
    limits = SafetyLimits(max_speed_m_s=0.25, fence_min_ned=(-5.0, -5.0, -5.0), fence_max_ned=(0.85, 5.0, 0.0),
                          margin_m=0.15, lookahead_s=1.0)
    with vehicle_process(_serve(), timeout_s=180) as (proc, info):
        res, rec, wall = _fly(info, start, _config("6dof", safety=limits), "6dof")
        assert not res.success and res.iterations <= 20 and wall < 100, (res.reason, wall)
        north = max(p[0] for p in rec.p)
        speed = max(np.linalg.norm(v) for v in rec.v)
        print(f"fence: {res.reason}; max north {north:.3f} m, max speed {speed:.3f} m/s, clamps {res.safety_clamps}")
        assert north <= 0.7 + 0.08, north
        assert speed <= 0.25 + 0.08, speed
        assert res.safety_clamps.get("fence", 0) > 0
        time.sleep(1.0 / SPEEDUP)  # it failed: 1 s (vehicle time) later it must be hovering
        assert np.linalg.norm(TruthClient(info.truth).state()["velocity_ned"]) < 0.1

        # the vehicle stops talking (SIGSTOP) once Stage 2 has started
        stopped = {}

        def freeze(calls):
            if calls == 2 and not stopped:
                os.kill(proc.proc.pid, signal.SIGSTOP)
                stopped["at"] = time.monotonic()

        try:
            res, _rec, _ = _fly(info, start, _config("interleaved"), "interleaved", on_call=freeze)
        finally:
            os.kill(proc.proc.pid, signal.SIGCONT)
        print(f"link: {res.reason}")
        assert stopped and not res.success and res.reason.startswith("link lost"), res.reason
        assert "no telemetry" in res.reason  # noticed on the MAVLink side, by the vehicle clock standing still
        assert time.monotonic() - stopped["at"] < 40.0


def test_wind_gusts_end_the_loop_within_its_budget_with_a_reason():
    from rephoto.drone.limits import SafetyLimits
    from rephoto.sim.serve import vehicle_process
    from rephoto.sim.vehicle import WindConfig

    start = TARGET_P + np.array([-0.5, 0.3, 0.1])
    limits = SafetyLimits(max_speed_m_s=0.5, fence_min_ned=(-3.0, -3.0, -4.0), fence_max_ned=(3.0, 3.0, 0.0))
    with vehicle_process(_serve(wind=WindConfig(speed_mps=6.0, from_deg=90.0, gust_mps=3.0, gust_tau_s=1.0)),
                         timeout_s=180) as (_proc, info):
        res, rec, wall = _fly(info, start, _config("interleaved", safety=limits, max_iterations=15), "interleaved")
    print(f"wind: {res.reason} after {res.iterations} iterations, {wall:.0f} s; E_kpa "
          f"{[round(e, 1) for e in res.e_kpa_history]}")
    assert res.iterations <= 15 and wall < 90
    assert res.reason and (res.success or res.reason.startswith(
        ("pushed off", "iteration budget", "stuck", "time budget", "no key flow", "look-alike view")))
    lo, hi = limits.box
    assert all(np.all(p >= lo - 0.3) and np.all(p <= hi + 0.3) for p in rec.p)
