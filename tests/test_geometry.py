import numpy as np
import pytest

from rephoto import geometry as g


def random_pose(rng: np.random.Generator) -> g.Pose:
    from scipy.spatial.transform import Rotation

    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    return g.Pose(R, rng.normal(size=3))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_pose_inverse_and_compose_round_trip(rng):
    a, b = random_pose(rng), random_pose(rng)
    X = rng.normal(size=(10, 3))
    assert np.allclose(a.inverse().transform(a.transform(X)), X)
    assert np.allclose(a.compose(b).transform(X), a.transform(b.transform(X)))
    assert np.allclose(g.Pose.from_center(a.R, a.center).t, a.t)
    assert np.allclose(g.Pose.from_matrix(a.matrix).R, a.R)


def test_project_backproject_round_trip(rng):
    K = g.Intrinsics.from_hfov(640, 480, np.deg2rad(70))
    pose = random_pose(rng)
    uv = rng.uniform([0, 0], [639, 479], size=(50, 2))
    depth = rng.uniform(0.5, 20, size=50)
    X = g.backproject(uv, depth, pose, K)
    uv2, z = g.project(X, pose, K)
    assert np.allclose(uv2, uv, atol=1e-9)
    assert np.allclose(z, depth)


def test_intrinsics_hfov_zoom_and_scaling():
    K = g.Intrinsics.from_hfov(640, 480, np.deg2rad(60))
    assert np.isclose(K.hfov, np.deg2rad(60))
    assert K.zoomed(2).fx == pytest.approx(2 * K.fx)
    half = K.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    # The image centre keeps its meaning after resizing: pixel (cx, cy) maps to the new centre.
    assert half.cx == pytest.approx((K.cx + 0.5) * 0.5 - 0.5)
    assert np.allclose(g.Intrinsics.from_matrix(K.K, 640, 480).K, K.K)


def test_fundamental_matrix_satisfies_epipolar_constraint(rng):
    K_a = g.Intrinsics.from_hfov(640, 480, np.deg2rad(70))
    K_b = g.Intrinsics.from_hfov(800, 600, np.deg2rad(50))
    pa = g.Pose.from_center(np.eye(3), [0, 0, -5])
    pb = g.Pose.from_center(g.rot_y(0.2) @ g.rot_x(0.05), [1.0, 0.2, -5])
    X = rng.uniform([-2, -2, 2], [2, 2, 6], size=(40, 3))
    ua, _ = g.project(X, pa, K_a)
    ub, _ = g.project(X, pb, K_b)
    F = g.fundamental_from_poses(K_a, pa, K_b, pb)
    assert np.max(g.sampson_error(F, ua, ub)) < 1e-6
    # A point moved off its epipolar line by 3 px along y has a clearly non-zero error.
    assert np.median(g.sampson_error(F, ua, ub + [0, 3])) > 0.5


def test_frd_optical_axes_and_vehicle_pose_round_trip():
    # Yaw 0 (facing north), gimbal level: optical z is north, optical x is east, optical y is down.
    pose = g.camera_pose_from_vehicle(np.array([1.0, 2.0, -3.0]), yaw=0.0)
    assert np.allclose(pose.R @ [1, 0, 0], [0, 0, 1])  # north -> forward
    assert np.allclose(pose.R @ [0, 1, 0], [1, 0, 0])  # east -> right
    assert np.allclose(pose.R @ [0, 0, 1], [0, 1, 0])  # down -> image down
    assert np.allclose(pose.center, [1, 2, -3])
    # Yaw +90° (facing east): a point to the east is straight ahead.
    K = g.Intrinsics.from_hfov(640, 480, np.deg2rad(70))
    east = g.camera_pose_from_vehicle(np.zeros(3), yaw=np.pi / 2)
    uv, z = g.project(np.array([[0.0, 5.0, 0.0]]), east, K)
    assert np.allclose(uv[0], [K.cx, K.cy]) and z[0] == pytest.approx(5.0)
    # Gimbal pitch positive is up: a point above the horizon moves toward the image centre.
    up = g.camera_pose_from_vehicle(np.zeros(3), yaw=0.0, gimbal_pitch=np.deg2rad(20))
    uv, _ = g.project(np.array([[5.0, 0.0, -5 * np.tan(np.deg2rad(20))]]), up, K)
    assert np.allclose(uv[0], [K.cx, K.cy])
    for yaw, gp in [(0.3, -0.4), (-2.5, 0.1), (3.0, -1.2)]:
        p = g.camera_pose_from_vehicle(np.array([4.0, -1.0, -2.0]), yaw, gp)
        c, y2, gp2 = g.vehicle_from_camera_pose(p)
        assert np.allclose(c, [4, -1, -2]) and y2 == pytest.approx(yaw) and gp2 == pytest.approx(gp)


def test_frame_conversions_round_trip(rng):
    v = rng.normal(size=(5, 3))
    assert np.allclose(g.enu_to_ned(g.ned_to_enu(v)), v)
    assert np.allclose(g.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.allclose(g.ned_to_frd(g.frd_to_ned(v, 0.7, 0.1, -0.2), 0.7, 0.1, -0.2), v)
    # Body forward at yaw 90° is east.
    assert np.allclose(g.frd_to_ned([1.0, 0, 0], np.pi / 2), [0, 1, 0])
    roll, pitch, yaw = g.euler_from_ned_frd(g.ned_from_frd(0.1, -0.2, 2.0))
    assert np.allclose([roll, pitch, yaw], [0.1, -0.2, 2.0])
    R = g.ned_from_frd(0.1, 0.2, 0.3)
    assert np.allclose(g.matrix_from_quaternion_xyzw(g.quaternion_xyzw(R)), R)


def test_enu_camera_pose_for_foxglove():
    pose = g.camera_pose_from_vehicle(np.array([1.0, 2.0, -3.0]), yaw=0.0)
    pos, q = g.enu_pose_of_camera(pose)
    assert np.allclose(pos, [2.0, 1.0, 3.0])
    R = g.matrix_from_quaternion_xyzw(q)
    assert np.allclose(R @ [0, 0, 1], [0, 1, 0])  # optical forward = north = ENU +y


def test_flow_from_depth_matches_projection():
    K = g.Intrinsics.from_hfov(64, 48, np.deg2rad(60))
    pa = g.Pose.identity()
    pb = g.Pose.from_center(np.eye(3), [0.1, 0.0, 0.0])
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    depth[0, 0] = np.inf
    flow, valid = g.flow_from_depth(depth, pa, K, pb, K)
    # Camera moved right by 0.1 m at 2 m depth: every point shifts left by f * 0.1 / 2.
    assert np.allclose(flow[valid][:, 0], -K.fx * 0.05, atol=1e-4)
    assert np.allclose(flow[valid][:, 1], 0, atol=1e-4)
    assert not valid[0, 0] and valid.sum() == 48 * 64 - 1


def test_umeyama_recovers_similarity(rng):
    src = rng.normal(size=(20, 3))
    R = g.ned_from_frd(0.3, -0.5, 1.2)
    dst = 2.5 * src @ R.T + [1, 2, 3]
    sim = g.umeyama(src, dst)
    assert sim.s == pytest.approx(2.5) and np.allclose(sim.R, R) and np.allclose(sim.apply(src), dst)
    pose = random_pose(rng)
    moved = sim.apply_pose(pose)
    X = rng.normal(size=(4, 3))
    assert np.allclose(g.project(sim.apply(X), moved, g.Intrinsics(1, 1, 0, 0, 1, 1))[0],
                       g.project(X, pose, g.Intrinsics(1, 1, 0, 0, 1, 1))[0])


def test_nearest_rotation_and_wrap():
    M = 3.0 * g.rot_z(0.4) + 0.01
    R = g.nearest_rotation(M)
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert g.rotation_angle(R, g.rot_z(0.4)) < 0.01
    assert g.wrap_angle(3 * np.pi) == pytest.approx(-np.pi)
    assert np.allclose(g.wrap_angle(np.array([0.5, 2 * np.pi + 0.5])), [0.5, 0.5])


def test_ray_triangles_first_hit_and_miss():
    # Two parallel squares (2 triangles each) at x = 2 and x = 5, facing the ray.
    def square(x):
        a, b, c, d = [x, -1, -1], [x, 1, -1], [x, 1, 1], [x, -1, 1]
        return [[a, b, c], [a, c, d]]

    tris = np.array(square(5.0) + square(2.0))
    t, i = g.ray_triangles(np.zeros(3), np.array([1.0, 0.1, 0.0]), tris)
    assert t == pytest.approx(2.0) and i in (2, 3)
    t, i = g.ray_triangles(np.zeros(3), np.array([-1.0, 0.0, 0.0]), tris)
    assert np.isinf(t) and i == -1
