"""The 6-DoF fine controller's maths: target structure, correspondences, PnP, the all-axes command."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from rephoto import geometry as g
from rephoto.errors import ConfigError, LocalizationFailed
from rephoto.stage1.calibration import calibrate_from_poses
from rephoto.stage2.pose_control import (
    PoseControlConfig,
    correspondences,
    estimate_pose,
    pose_command,
    target_structure,
)

K = g.Intrinsics(400.0, 400.0, 319.5, 239.5, 640, 480)


def _scene(seed=0, n=300):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 7, n)]


def test_target_structure_hides_points_behind_a_wall():
    pose = g.Pose.identity()
    xy = np.stack(np.meshgrid(np.linspace(-1, 1, 30), np.linspace(-0.8, 0.8, 24)), -1).reshape(-1, 2)
    wall = np.c_[xy, np.full(len(xy), 3.0)]
    behind = np.c_[xy * 2.0 + 0.01, np.full(len(xy), 6.0)]  # the same rays, farther away
    s = target_structure(np.r_[wall, behind], pose, K, PoseControlConfig(cell_px=16))
    assert len(s) >= 0.9 * len(wall)
    assert np.sum(s.X[:, 2] > 5) < 0.05 * len(behind)
    uv, _ = g.project(s.X, pose, K)
    np.testing.assert_allclose(uv, s.uv)


def test_pnp_recovers_the_current_pose_through_outliers():
    X = _scene()
    target = g.Pose.identity()
    current = g.Pose(g.rot_y(math.radians(2.0)) @ g.rot_x(math.radians(-1.0)), np.array([0.15, -0.05, 0.1]))
    uv, _ = g.project(X, current, K)
    rng = np.random.default_rng(1)
    uv = uv + rng.normal(0, 0.3, uv.shape)
    bad = rng.choice(len(uv), 60, replace=False)
    uv[bad] += rng.uniform(-40, 40, (60, 2))
    est = estimate_pose(uv, X, K, target)
    d, a = g.pose_error(est.pose, current)
    assert d < 0.01 and a < math.radians(0.1), (d, math.degrees(a))
    assert est.n_inliers >= 230 and est.reprojection_px < 1.0


def test_pnp_refuses_too_few_or_inconsistent_correspondences():
    X = _scene(n=8)
    uv, _ = g.project(X, g.Pose.identity(), K)
    with pytest.raises(LocalizationFailed, match="correspondences"):
        estimate_pose(uv, X, K)
    X = _scene(n=80)
    rng = np.random.default_rng(2)
    with pytest.raises(LocalizationFailed):
        estimate_pose(rng.uniform(0, 640, (80, 2)), X, K)


def test_correspondences_follow_the_dense_flow_and_drop_inconsistent_ones():
    X = _scene()
    s = target_structure(X, g.Pose.identity(), K)
    flow = np.zeros((480, 640, 2), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, -2.0
    bw = -flow.copy()
    bw[:, 320:] += 10.0  # the right half of the current image maps back elsewhere
    uv_c, Xc = correspondences(s, SimpleNamespace(flow=flow, flow_bw=bw, keyflow=np.zeros((0, 4))))
    assert 0 < len(uv_c) < len(s)
    np.testing.assert_allclose(uv_c - g.project(Xc, g.Pose.identity(), K)[0], [[3.0, -2.0]] * len(uv_c), atol=1e-3)
    assert np.all(uv_c[:, 0] < 320)


def test_correspondences_from_key_flow_take_the_nearest_map_point():
    X = _scene()
    s = target_structure(X, g.Pose.identity(), K)
    kf = np.c_[s.uv[:50] + 0.5, s.uv[:50] + [5.0, 1.0]]
    far = np.array([[5.0, 5.0, 10.0, 10.0]])  # no map point near this target keypoint (most likely)
    uv_c, Xc = correspondences(s, SimpleNamespace(keyflow=np.r_[kf, far]), PoseControlConfig(match_px=1.0))
    assert len(uv_c) == 50
    np.testing.assert_allclose(Xc, s.X[:50])


def _calib(p, yaw):
    shots = [g.camera_pose_from_vehicle(p + g.frd_to_ned(np.array(m, float), yaw), yaw, 0.0)
             for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0])]
    return calibrate_from_poses(*shots)


def test_pose_command_flies_towards_the_target_on_every_axis():
    yaw = 0.4
    p_t = np.array([1.0, 2.0, -1.5])
    calib = _calib(p_t + [0.3, -0.2, 0.1], yaw)
    target = g.camera_pose_from_vehicle(p_t, yaw, -0.05)
    # current: 20 cm to the right (body), 10 cm high, yawed 2° right, gimbal 1° too low
    cur_p = p_t + g.frd_to_ned(np.array([0.0, 0.2, -0.1]), yaw)
    current = g.camera_pose_from_vehicle(cur_p, yaw + math.radians(2.0), -0.05 - math.radians(1.0))
    cfg = PoseControlConfig(gain=1.0, step_s=1.0, max_speed_m_s=1.0)
    cmd = pose_command(calib, target, current, cfg)
    assert cmd.error_m == pytest.approx(math.hypot(0.2, 0.1), abs=1e-6)
    v = cmd.v_body
    assert v[1] < -0.18 and v[2] > 0.08 and abs(v[0]) < 0.02, v  # left and down, in the current body frame
    assert cmd.yaw_rate < 0 and cmd.e_pitch == pytest.approx(math.radians(1.0), abs=1e-6)
    slow = pose_command(calib, target, current, PoseControlConfig(max_speed_m_s=0.05, max_yaw_rate=0.01))
    assert np.linalg.norm(slow.v_body) == pytest.approx(0.05) and abs(slow.yaw_rate) == pytest.approx(0.01)
    same = pose_command(calib, target, target, cfg)
    assert same.converged(cfg) and np.allclose(same.v_body, 0)


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="gain"):
        PoseControlConfig(gain=0.0)
    with pytest.raises(ConfigError, match="min_correspondences"):
        PoseControlConfig(min_correspondences=3)
