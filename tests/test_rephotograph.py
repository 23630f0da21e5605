"""rephotograph() against a kinematic fake drone whose key flow comes from projecting 3D points."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from fake_drone import DT, KinematicDrone

from rephoto import geometry as g
from rephoto.errors import ConfigError, LocalizationFailed
from rephoto.rephotograph import RephotoConfig, RephotoResult, TargetSpec, rephotograph
from rephoto.stage1.calibration import calibrate_from_poses
from rephoto.stage1.coarse import CoarseConfig
from rephoto.stage2.capture import CaptureConfig
from rephoto.stage2.interleaved import InterleavedConfig

BIAS = (0.05, 0.12, 0.06)  # m, NED: a localization bias that Stage 1 cannot see
K = g.Intrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)


class FakeDrone(KinematicDrone):
    def __init__(self, p, yaw, gimbal=0.0, lag_s=0.2):
        super().__init__(p, yaw, gimbal, lag_s)


class FakeLocalizer:
    """Map frame = NED; ``yaw_bias`` turns every estimate; ``fail()`` decides per call to fail."""

    def __init__(self, drone, yaw_bias=0.0, bias_m=(0.0, 0.0, 0.0), fail=lambda: False):
        self.drone, self.yaw_bias, self.fail, self.calls = drone, yaw_bias, fail, 0
        self.bias = np.array(bias_m, float)

    def localize(self, rgb, K):
        self.calls += 1
        if self.fail():
            raise LocalizationFailed("only 4 inliers (fake)")
        d = self.drone
        pose = g.camera_pose_from_vehicle(d.p + self.bias, d.yaw + self.yaw_bias, d.gimbal)
        return SimpleNamespace(pose=pose, confidence=0.9, num_inliers=300)


class PointAligner:
    """Key flow from projecting fixed 3D points into the target and the drone's current camera."""

    def __init__(self, drone, target_pose, seed=0, noise_px=0.3, empty=lambda: False):
        rng = np.random.default_rng(seed)
        c = target_pose.center
        fwd = target_pose.R.T @ np.array([0.0, 0.0, 1.0])
        right = target_pose.R.T @ np.array([1.0, 0.0, 0.0])
        down = target_pose.R.T @ np.array([0.0, 1.0, 0.0])
        n = 150
        depth = rng.uniform(3.0, 7.0, n)
        self.X = (c + depth[:, None] * fwd + rng.uniform(-0.6, 0.6, (n, 1)) * depth[:, None] * right
                  + rng.uniform(-0.45, 0.45, (n, 1)) * depth[:, None] * down)
        self.drone, self.target, self.rng, self.noise, self.empty = drone, target_pose, rng, noise_px, empty
        self.calls = 0

    def __call__(self, target_rgb, current_rgb):
        self.calls += 1
        if self.empty():
            return SimpleNamespace(keyflow=np.zeros((0, 4), np.float32), e_kpa=math.nan)
        uv_t, z_t = g.project(self.X, self.target, K)
        uv_c, z_c = g.project(self.X, self.seen_from(), K)
        ok = (z_t > 0.1) & (z_c > 0.1)
        for uv in (uv_t, uv_c):
            ok &= (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
        cur = uv_c[ok] + self.rng.normal(0, self.noise, (ok.sum(), 2))
        kf = np.c_[uv_t[ok], cur].astype(np.float32)
        err = float(np.linalg.norm(kf[:, 2:] - kf[:, :2], axis=1).mean()) if len(kf) else math.nan
        return SimpleNamespace(keyflow=kf, e_kpa=err)


    def seen_from(self):
        return self.drone.camera_pose()


class LookalikeAligner(PointAligner):
    """The target's points repeat ``shift_ned`` away, as windows along a façade: from nearer that copy the
    key flow matches the copy's points, so Stage 2 alone converges there."""

    def __init__(self, drone, target_pose, shift_ned, **kw):
        super().__init__(drone, target_pose, **kw)
        self.shift = np.asarray(shift_ned, float)

    def seen_from(self):
        d, c = self.drone, self.target.center
        if np.linalg.norm(d.p - (c + self.shift)) < np.linalg.norm(d.p - c):
            return g.camera_pose_from_vehicle(d.p - self.shift, d.yaw, d.gimbal)
        return d.camera_pose()


def frame():
    return np.zeros((480, 640, 3), np.uint8)


def _calibration(drone):
    shots = []
    for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0]):
        c = drone.p + g.frd_to_ned(np.array(m, float), drone.yaw)
        shots.append(g.camera_pose_from_vehicle(c, drone.yaw, drone.gimbal))
    return calibrate_from_poses(*shots)


def _config(**kw):
    # the control loop alone: capture on alignment (on by default) has its own tests below and in
    # tests/stage2/test_capture.py
    base = dict(coarse=CoarseConfig(poll_wall_s=0.0, max_iterations=30),
                interleaved=InterleavedConfig(theta_px=3.0), settle_s=0.3, capture=CaptureConfig(enabled=False))
    base.update(kw)
    return RephotoConfig(**base)


def _setup(offset=(0.35, -0.3, 0.15), dyaw=0.08, seed=0, drone_cls=None, **loc_kw):
    target_p = np.array([2.0, 1.0, -1.5])
    target_pose = g.camera_pose_from_vehicle(target_p, 0.3, -0.1)
    drone = (drone_cls or FakeDrone)(target_p + np.array(offset), 0.3 + dyaw, gimbal=-0.05)
    calib = _calibration(drone)
    loc = FakeLocalizer(drone, **loc_kw)
    aligner = PointAligner(drone, target_pose, seed=seed)
    target = TargetSpec("gauge_1", np.full((480, 640, 3), 7, np.uint8), target_pose)
    return drone, loc, calib, aligner, target


def run(drone, loc, calib, aligner, target, config=None, **kw):
    return rephotograph(drone, frame, loc, calib, target, K, config or _config(), capture=frame, aligner=aligner, **kw)


@pytest.mark.parametrize("seed", [0, 1])
def test_converges_below_theta_after_stage1(seed):
    # the localizer is biased by 12 cm, so Stage 1 alone stops pixels off and Stage 2 must finish
    drone, loc, calib, aligner, target = _setup(seed=seed, bias_m=BIAS)
    res = run(drone, loc, calib, aligner, target)
    assert isinstance(res, RephotoResult)
    assert res.success, res.reason
    assert res.decisions[-1] == "done" and res.iterations == len(res.decisions) == len(res.e_kpa_history)
    assert res.e_kpa_history[-1] < 3.0 <= res.e_kpa_stage1
    assert res.e_kpa_final < 3.0 + 1.0 and res.final_key_flow.shape[1] == 4 and len(res.final_key_flow) > 20
    assert res.final_image is not None and res.target_image is target.image
    assert res.poses and res.poses[0][0] == "stage1"
    assert res.coarse is not None and res.coarse.iterations >= 1
    assert res.flight_s > 0 and len(res.compute_s_per_iter) == res.iterations
    assert set(res.timings) == {"stage1_s", "stage2_s", "total_s"}
    dist, ang = g.pose_error(drone.camera_pose(), target.pose)
    # Stage 1 leaves the 14 cm bias; Stage 2 trades some of it for the leftover yaw (the paper's Fig. 11)
    assert dist < 0.12 and ang < math.radians(1.0), (dist, math.degrees(ang))
    assert "translate" in res.decisions and res.e_kpa_history[-1] < 0.6 * res.e_kpa_stage1


def test_no_key_flow_fails_with_the_reason_and_hovers():
    drone, loc, calib, aligner, target = _setup()
    aligner.empty = lambda: True
    res = run(drone, loc, calib, aligner, target, _config(max_no_flow=3, max_relocks=0))
    assert not res.success and res.reason.startswith("no key flow") and res.relocks == 0
    assert res.decisions == ["no_flow"] * 3 and all(math.isnan(e) for e in res.e_kpa_history)
    again = run(drone, loc, calib, aligner, target, _config(max_no_flow=3))  # lost: Stage 1 once more, in vain
    assert not again.success and again.reason.startswith("no key flow") and again.relocks == 1
    assert again.decisions == ["no_flow"] * 6
    assert math.isnan(res.e_kpa_stage1) and res.final_image is None
    assert drone.hovers > 0 and np.linalg.norm(drone.v_ned) < 0.05


def test_link_error_fails_cleanly_and_tries_to_hover():
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)

    def aligner_then_drop(t, c):
        drone.fail_link = True  # the link drops once Stage 2 starts
        return aligner(t, c)

    res = run(drone, loc, calib, aligner_then_drop, target)
    assert not res.success and res.reason.startswith("link lost") and "fake" in res.reason
    assert drone.hover_attempts > drone.hovers  # a hover was attempted after the link dropped
    assert res.iterations == 1 and res.coarse is not None


def test_iteration_budget_is_reported():
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    res = run(drone, loc, calib, aligner, target, _config(max_iterations=2))
    assert not res.success and "iteration budget of 2 spent" in res.reason
    assert res.iterations == 2 and len(res.e_kpa_history) == 2


def test_time_budget_is_reported():
    drone, loc, calib, aligner, target = _setup()
    res = run(drone, loc, calib, aligner, target, _config(budget_wall_s=1e-6))
    assert not res.success and "time budget" in res.reason
    assert drone.hovers > 0


def test_localization_lost_during_rotation_steps():
    # a biased localizer leaves a yaw offset that the key flow reads as a rotation; then it stops localizing
    drone, loc, calib, aligner, target = _setup(yaw_bias=math.radians(3.0))
    stage2 = {"on": False}
    loc.fail = lambda: stage2["on"]

    def aligner_mark(t, c):
        stage2["on"] = True
        return aligner(t, c)

    cfg = _config(coarse=CoarseConfig(poll_wall_s=0.0, max_iterations=30,
                                      controller=CoarseConfig().controller))
    res = run(drone, loc, calib, aligner_mark, target, cfg)
    assert not res.success and res.reason.startswith("localization lost"), res.reason
    assert "rotate" in res.decisions


def test_strong_wind_ends_the_loop_with_a_reason():
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)

    def windy(t, c):
        drone.wind = np.array([0.0, 0.8, 0.0])  # gusts once Stage 2 starts
        return aligner(t, c)

    res = run(drone, loc, calib, windy, target, _config(max_iterations=25))
    assert not res.success
    assert res.reason.startswith(("pushed off", "iteration budget", "no key flow", "stuck")), res.reason
    assert res.iterations <= 25


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="method"):
        RephotoConfig(method="raft")
    with pytest.raises(ConfigError, match="max_iterations"):
        RephotoConfig(max_iterations=0)


def test_rotate_steps_fix_a_yaw_offset_that_stage1_left():
    # a loose Stage 1 (5° tolerance) leaves a pure yaw error; the key flow's rotation check turns it away
    from dataclasses import replace

    drone, loc, calib, aligner, target = _setup(offset=(0.0, 0.0, 0.0), dyaw=math.radians(4.0))
    ctrl = replace(CoarseConfig().controller, tol_angle=math.radians(5.0))
    cfg = _config(coarse=CoarseConfig(poll_wall_s=0.0, controller=ctrl))
    res = run(drone, loc, calib, aligner, target, cfg)
    assert res.success, res.reason
    assert res.decisions[0] == "rotate" and res.e_kpa_stage1 > 20.0
    assert any(label.startswith("rotate@") for label, _ in res.poses)
    assert abs(g.wrap_angle(drone.yaw - 0.3)) < math.radians(1.2)  # from 4°
    assert res.decisions.count("rotate") <= 3 and res.iterations <= 10


def test_writes_the_flight_log(tmp_path):
    from rephoto.flightlog import FlightLog, summarize

    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    with FlightLog(tmp_path / "t.mcap") as log:
        res = run(drone, loc, calib, aligner, target, log=log)
    assert res.success, res.reason
    topics = summarize(tmp_path / "t.mcap")["topics"]
    assert topics["/e_kpa"]["messages"] == res.iterations + 1  # every look, and the final photo's
    assert topics["/camera/image"]["messages"] == res.iterations  # the final photo is the last look
    assert topics["/command"]["messages"] >= res.decisions.count("translate")
    assert "/pose/estimated" in topics and "/log" in topics


def test_kadfp_without_a_checkpoint_fails_before_flying(tmp_path, monkeypatch):
    from rephoto.errors import RephotoError
    from rephoto.stage2.kadfp import checkpoint

    monkeypatch.setattr(checkpoint, "SHIPPED", tmp_path / "none" / "kadfp.pt")  # a checkout without weights

    drone, loc, calib, _aligner, target = _setup()
    with pytest.raises(RephotoError, match="checkpoint"):
        rephotograph(drone, frame, loc, calib, target, K, _config(method="kadfp"), capture=frame)
    assert drone.setpoints == 0 and loc.calls == 0


# ---- the 6-DoF controller, zoom, safety limits ---------------------------------------------------


def test_6dof_controller_converges_and_removes_the_localization_bias():
    results = {}
    for controller in ("interleaved", "6dof"):
        drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
        res = run(drone, loc, calib, aligner, target, _config(controller=controller), map_points=aligner.X)
        assert res.success, (controller, res.reason)
        results[controller] = (res, g.pose_error(drone.camera_pose(), target.pose))
    res, (dist, ang) = results["6dof"]
    assert res.controller == "6dof" and "move" in res.decisions and res.decisions[-1] == "done"
    assert any(label.startswith("pnp@") for label, _ in res.poses)
    # PnP on the key flow sees the image, not the biased localizer: centimetre-level, below the interleaved
    assert dist < 0.03 and ang < math.radians(0.3), (dist, math.degrees(ang))
    assert dist < results["interleaved"][1][0]
    assert res.e_kpa_history[-1] < 0.4 * 3.0
    assert res.iterations <= 8


def test_6dof_needs_map_points_before_flying():
    drone, loc, calib, aligner, target = _setup()
    with pytest.raises(ConfigError, match="6dof"):
        run(drone, loc, calib, aligner, target, _config(controller="6dof"))
    assert drone.setpoints == 0 and loc.calls == 0


def test_6dof_falls_back_on_the_interleaved_step_without_structure():
    # map points far from anything the key flow sees: no PnP pose, each look takes the paper's step
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    res = run(drone, loc, calib, aligner, target, _config(controller="6dof", max_pnp_failures=50),
              map_points=aligner.X[:5])
    assert res.success, res.reason
    assert "move" not in res.decisions and not any(label.startswith("pnp@") for label, _ in res.poses)


def test_frames_are_resampled_onto_the_target_intrinsics():
    from rephoto.rephotograph import _resampler

    K_t = K.zoomed(1.5)
    img = np.zeros((480, 640, 3), np.uint8)
    img[300:304, 420:424] = 255  # a dot at (421.5, 301.5) in the drone camera
    warp = _resampler(K, K_t)
    out = warp(img)
    ys, xs = np.nonzero(out[..., 0] > 128)
    ray = (np.array([421.5, 301.5]) - [K.cx, K.cy]) / K.fx
    expect = ray * K_t.fx + [K_t.cx, K_t.cy]
    assert abs(xs.mean() - expect[0]) < 1.0 and abs(ys.mean() - expect[1]) < 1.0
    assert _resampler(K, K)(img) is img


def test_zoomed_target_photo_is_reached_through_the_resampled_frames():
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    K_t = K.zoomed(1.3)
    seen = []

    def aligner_on_target_grid(t, c):
        seen.append(c.shape)
        res = aligner(t, c)  # key flow as if both were at K: map it onto the zoomed grid
        kf = np.asarray(res.keyflow, np.float64).copy()
        for cols in ((0, 1), (2, 3)):
            kf[:, cols[0]] = (kf[:, cols[0]] - K.cx) * 1.3 + K_t.cx
            kf[:, cols[1]] = (kf[:, cols[1]] - K.cy) * 1.3 + K_t.cy
        inside = (kf[:, [0, 2]].min(1) >= 0) & (kf[:, [0, 2]].max(1) < 640) & (kf[:, [1, 3]].min(1) >= 0) & (
            kf[:, [1, 3]].max(1) < 480)
        kf = kf[inside]
        return SimpleNamespace(keyflow=kf, e_kpa=float(np.linalg.norm(kf[:, 2:] - kf[:, :2], axis=1).mean()))

    zoomed = TargetSpec(target.id, target.image, target.pose, K=K_t)
    res = run(drone, loc, calib, aligner_on_target_grid, zoomed)
    assert res.success, res.reason
    assert seen and all(s == (480, 640, 3) for s in seen)


class RecordingDrone(FakeDrone):
    """Records every velocity setpoint actually sent and every position it flew through."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sent, self.track = [], []

    def send_velocity_body(self, vx, vy, vz, yaw_rate=0.0):
        self.sent.append((np.array([vx, vy, vz]), yaw_rate))
        super().send_velocity_body(vx, vy, vz, yaw_rate)

    def send_velocity_ned(self, vn, ve, vd, yaw_rate=0.0):
        self.sent.append((g.ned_to_frd(np.array([vn, ve, vd]), self.yaw), yaw_rate))
        self.cmd_body, self.cmd_rate = g.ned_to_frd(np.array([vn, ve, vd]), self.yaw), yaw_rate

    def _advance(self):
        super()._advance()
        self.track.append(self.p.copy())


@pytest.mark.parametrize("controller", ["interleaved", "6dof"])
def test_speed_cap_and_fence_hold_in_both_stages(controller):
    from rephoto.drone.limits import SafetyLimits

    target_p = np.array([2.0, 1.0, -1.5])
    target_pose = g.camera_pose_from_vehicle(target_p, 0.3, -0.1)
    drone = RecordingDrone(target_p + np.array([-0.35, -0.3, 0.15]), 0.38, gimbal=-0.05)
    calib, loc = _calibration(drone), FakeLocalizer(drone, bias_m=BIAS)
    aligner = PointAligner(drone, target_pose)
    target = TargetSpec("gauge_1", np.full((480, 640, 3), 7, np.uint8), target_pose)
    # the fence's north face (with its margin) lies between the start and the target; speeds capped
    lo, hi = (-10.0, -10.0, -5.0), (1.9, 10.0, 0.0)
    limits = SafetyLimits(max_speed_m_s=0.15, max_yaw_rate=0.2, fence_min_ned=lo, fence_max_ned=hi, margin_m=0.1)
    res = run(drone, loc, calib, aligner, target, _config(controller=controller, safety=limits, max_iterations=15),
              map_points=aligner.X)
    speeds = [np.linalg.norm(v) for v, _ in drone.sent]
    assert drone.sent and max(speeds) <= 0.15 + 1e-9 and max(abs(r) for _, r in drone.sent) <= 0.2 + 1e-9
    north = max(p[0] for p in drone.track)
    assert north <= hi[0] - 0.1 + 0.03, north  # the lag lets it coast a little into the margin, no further
    assert not res.success and res.iterations <= 15  # the target is out of reach: it ends with a reason
    assert res.safety_clamps.get("fence", 0) > 0 and res.safety_clamps.get("speed", 0) > 0


def test_auto_controller_takes_6dof_only_with_map_points():
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    assert run(drone, loc, calib, aligner, target).controller == "interleaved"  # the fake localizer has no points
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    loc.points = aligner.X
    res = run(drone, loc, calib, aligner, target)
    assert res.success and res.controller == "6dof" and "move" in res.decisions


def test_telemetry_that_stops_ends_the_loop_as_link_lost():
    import time

    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    frozen = {"on": False}
    advance = drone._advance

    def maybe_advance():
        if not frozen["on"]:
            advance()

    drone._advance = maybe_advance

    def aligner_then_silence(t, c):
        frozen["on"] = True  # the vehicle stops sending once Stage 2 starts: its clock stands still
        return aligner(t, c)

    cfg = _config(coarse=CoarseConfig(poll_wall_s=0.001, max_iterations=30, link_timeout_s=0.3))
    t0 = time.monotonic()
    res = run(drone, loc, calib, aligner_then_silence, target, cfg)
    assert not res.success and res.reason.startswith("link lost") and "no telemetry" in res.reason
    assert time.monotonic() - t0 < 5.0 and drone.hover_attempts > 0


def test_stage2_settles_with_a_position_hold_when_the_drone_has_one():
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    holds = []

    def send_position_ned(position, yaw=None):
        holds.append((np.asarray(position, float).copy(), yaw))
        drone.cmd_body, drone.cmd_rate = np.zeros(3), 0.0  # the fake brakes and stays

    drone.send_position_ned = send_position_ned
    res = run(drone, loc, calib, aligner, target)
    assert res.success, res.reason
    n_steps = sum(d in ("translate", "rotate", "move", "no_flow") for d in res.decisions)
    assert len(holds) == n_steps > 0
    assert all(np.linalg.norm(p - drone.p) < 0.5 for p, _ in holds)
    drone2, loc2, calib2, aligner2, target2 = _setup(bias_m=BIAS)
    drone2.send_position_ned = send_position_ned
    n = len(holds)
    assert run(drone2, loc2, calib2, aligner2, target2, _config(hold_position=False)).success
    assert len(holds) == n  # off: zero-velocity hover as before


class PositionDrone(FakeDrone):
    """FakeDrone that also flies position setpoints (first order towards the target, heading too)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.goal, self.goal_yaw, self.goals = None, None, 0

    def send_position_ned(self, position, yaw=None):
        self.goal, self.goal_yaw = np.asarray(position, float).copy(), yaw
        self.goals += 1

    def send_velocity_body(self, vx, vy, vz, yaw_rate=0.0):
        self.goal = None
        super().send_velocity_body(vx, vy, vz, yaw_rate)

    def send_velocity_ned(self, vn, ve, vd, yaw_rate=0.0):
        self.goal = None
        self.cmd_body, self.cmd_rate = g.ned_to_frd(np.array([vn, ve, vd]), self.yaw), yaw_rate

    def hover(self):
        self.goal = None
        super().hover()

    def _advance(self):
        if self.goal is None:
            return super()._advance()
        self.p += (self.goal - self.p) * min(1.0, DT / 0.25)
        if self.goal_yaw is not None:
            self.yaw = float(g.wrap_angle(self.yaw + g.wrap_angle(self.goal_yaw - self.yaw) * min(1.0, DT / 0.25)))
        self.t += DT


def test_6dof_flies_position_steps_when_the_drone_takes_them():
    target_p = np.array([2.0, 1.0, -1.5])
    target_pose = g.camera_pose_from_vehicle(target_p, 0.3, -0.1)
    drone = PositionDrone(target_p + np.array([0.35, -0.3, 0.15]), 0.38, gimbal=-0.05)
    calib, loc = _calibration(drone), FakeLocalizer(drone, bias_m=BIAS)
    aligner = PointAligner(drone, target_pose)
    target = TargetSpec("gauge_1", np.full((480, 640, 3), 7, np.uint8), target_pose)
    res = run(drone, loc, calib, aligner, target, _config(controller="6dof"), map_points=aligner.X)
    assert res.success and "move" in res.decisions, res.reason
    dist, ang = g.pose_error(drone.camera_pose(), target.pose)
    assert dist < 0.04 and ang < math.radians(0.3), (dist, math.degrees(ang))  # from 49 cm, 4.6°
    assert res.e_kpa_history[-1] <= 0.4 * 3.0 + 1e-9  # below fine_frac·θ
    assert drone.goals >= res.decisions.count("move") and res.iterations <= 6


def test_a_final_photo_off_target_is_not_a_success():
    """The drone drifts between the last look and the shot: the loop goes on and captures again."""
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    shots = []

    def drifting_capture():
        if not shots:
            drone.p = drone.p + np.array([0.0, 0.2, 0.0])  # a gust during the first shot only
        shots.append(drone.p.copy())
        return frame()

    res = rephotograph(drone, frame, loc, calib, target, K, _config(look_is_final=False), capture=drifting_capture,
                       aligner=aligner)
    assert res.success, res.reason
    assert len(shots) == 2 and "recapture" in res.decisions and res.decisions[-1] == "done"
    assert res.e_kpa_final < 3.0

    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)

    def always_drifting():
        drone.p = drone.p + np.array([0.0, 0.2, 0.0])
        return frame()

    res = rephotograph(drone, frame, loc, calib, target, K, _config(max_recaptures=1, look_is_final=False),
                       capture=always_drifting,
                       aligner=aligner)
    assert not res.success and res.reason.startswith("final photo not aligned")
    assert res.decisions.count("recapture") == 1 and res.final_image is not None  # the last shot is kept


class CoastingDrone(FakeDrone):
    """Reports its velocity, which decays with the lag after a hover."""

    def telemetry(self):
        tel = super().telemetry()
        tel.velocity_ned = self.v_ned.copy()
        return tel


def test_looks_and_the_final_still_wait_for_the_drone_to_come_to_rest():
    from rephoto.stage2.motion import wait_still

    cfg = RephotoConfig(still_speed_m_s=0.02, still_timeout_s=2.0)

    def _wait_still(d, c):
        return wait_still(d, c.still_speed_m_s, c.still_timeout_s, c.coarse)

    drone = CoastingDrone((0, 0, -2), 0.0, lag_s=0.2)
    drone.v_ned[:] = (0.3, 0.0, 0.0)
    t0 = drone.t
    assert _wait_still(drone, cfg)
    assert np.linalg.norm(drone.v_ned) < 0.02 and 0.3 < drone.t - t0 < 2.0  # it waited, but not for the cap

    slow = CoastingDrone((0, 0, -2), 0.0, lag_s=50.0)  # still coasting when the wait ends
    slow.v_ned[:] = (0.3, 0.0, 0.0)
    t0 = slow.t
    assert not _wait_still(slow, cfg)
    assert 2.0 <= slow.t - t0 < 2.5


def test_the_final_photo_is_taken_at_rest():
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS, drone_cls=CoastingDrone)
    speeds = []

    def capture():
        speeds.append(float(np.linalg.norm(drone.v_ned)))
        return frame()

    res = rephotograph(drone, frame, loc, calib, target, K, _config(look_is_final=False), capture=capture,
                       aligner=aligner)
    assert res.success, res.reason
    assert speeds and max(speeds) < RephotoConfig().still_speed_m_s


def test_the_look_that_stops_the_loop_is_the_final_photo():
    drone, loc, calib, aligner, target = _setup(bias_m=BIAS)
    looks = []

    def look():
        looks.append(np.full((480, 640, 3), len(looks), np.uint8))  # each still tells which it was
        return looks[-1]

    def never():
        raise AssertionError("no second capture when the look is the final photo")

    res = rephotograph(drone, look, loc, calib, target, K, _config(), capture=never, aligner=aligner)
    assert res.success, res.reason
    assert res.final_image is looks[-1]
    assert res.e_kpa_final == res.e_kpa_history[-1] and len(res.final_key_flow) > 0


def test_capture_on_alignment_keeps_a_photo_no_worse_than_any_look():
    drone, loc, calib, aligner, target = _setup(seed=3, bias_m=BIAS)
    cfg = _config(capture=CaptureConfig(enabled=True, fast_scale=1.0, window_s=3.0, min_still_interval_s=0.0))
    res = run(drone, loc, calib, aligner, target, cfg)
    assert res.success, res.reason
    assert res.frames_evaluated > res.iterations  # the stream was watched after the loop said done
    looks = [e for e in res.e_kpa_history if math.isfinite(e)]
    assert res.e_kpa_final <= min(looks) + 1e-9
    assert 0 < res.time_to_capture_s < res.flight_s


def test_the_kept_look_is_the_best_one_seen():
    drone, loc, calib, aligner, target = _setup(seed=0, bias_m=BIAS)
    res = run(drone, loc, calib, aligner, target)
    assert res.success
    assert res.e_kpa_final == pytest.approx(min(e for e in res.e_kpa_history if math.isfinite(e)))


def test_without_stage1_stage2_starts_where_the_drone_is():
    # a small offset (Stage 2's basin): no localize-and-fly first, and Stage 2 alone reaches θ
    drone, loc, calib, aligner, target = _setup(offset=(0.12, -0.1, 0.05), dyaw=0.02)
    res = run(drone, loc, calib, aligner, target, _config(stage1=False))
    assert res.success, res.reason
    assert res.coarse is None and res.timings["stage1_s"] == 0.0
    assert all(stage != "stage1" for stage, _ in res.poses)  # no Stage 1 pose: it never localized to fly
    assert res.decisions[-1] == "done" and res.e_kpa_history[-1] < 3.0


def _near_a_lookalike(**config):
    drone, loc, calib, _, target = _setup()
    shift = g.frd_to_ned(np.array([0.0, 1.2, 0.0]), 0.3)  # the next window, 1.2 m to the right
    drone.p = target.pose.center + shift + np.array([0.1, -0.08, 0.05])
    aligner = LookalikeAligner(drone, target.pose, shift)
    res = run(drone, loc, calib, aligner, target, _config(stage1=False, **config))
    return res, g.pose_error(drone.camera_pose(), target.pose)[0], loc


def test_without_the_map_check_stage2_takes_a_lookalike_view_for_the_target():
    res, off_m, _ = _near_a_lookalike(lookalike_m=None)
    assert res.success and res.e_kpa_final < 3.0 and off_m > 1.0  # "aligned", 1.2 m from the viewpoint


def test_a_lookalike_view_is_not_kept_stage1_flies_back_and_stage2_finds_the_target():
    res, off_m, loc = _near_a_lookalike()
    assert res.success, res.reason
    assert off_m < 0.15 and res.coarse is not None and res.coarse.iterations >= 1  # Stage 1 flew back
    assert res.e_kpa_final < 3.0 and loc.calls >= 3  # the check localized both kept photos


def test_a_lookalike_view_with_no_relock_left_ends_in_a_clean_failure():
    res, off_m, _ = _near_a_lookalike(max_relocks=0)
    assert not res.success and res.reason.startswith("look-alike view: ") and " m and " in res.reason
    assert res.final_image is None and off_m > 1.0  # nothing kept; the drone hovers where it was
