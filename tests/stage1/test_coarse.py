"""Coarse flight and calibration flight logic against a fake drone (kinematic) and a fake localizer."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from fake_drone import KinematicDrone as FakeDrone
from scipy.spatial.transform import Rotation

from rephoto import geometry as g
from rephoto.errors import ConfigError, LocalizationFailed
from rephoto.stage1.calibrate_flight import calibrate_in_flight
from rephoto.stage1.calibration import calibrate_from_poses, load_calibration
from rephoto.stage1.coarse import CoarseConfig, body_velocity, drone_state, fly_coarse


class FakeLocalizer:
    """Poses in an arbitrary SfM frame x_sfm = s Q x_ned + T; ``fail`` decides per call to fail."""

    def __init__(self, drone, seed=0, noise_m=0.0, fail=lambda k: False):
        rng = np.random.default_rng(seed)
        self.s = float(rng.uniform(0.3, 3.0))
        self.Q = Rotation.random(random_state=seed).as_matrix()
        self.T = rng.normal(size=3) * 2
        self.drone, self.noise, self.fail, self.calls = drone, noise_m, fail, 0
        self.rng = rng

    def to_sfm(self, pose_ned):
        c = self.s * self.Q @ pose_ned.center + self.T
        return g.Pose.from_center(pose_ned.R @ self.Q.T, c)

    def localize(self, rgb, K):
        self.calls += 1
        if self.fail(self.calls):
            raise LocalizationFailed("only 3 inliers (fake)")
        pose = self.drone.camera_pose()
        if self.noise:
            pose = g.Pose.from_center(pose.R, pose.center + self.rng.normal(0, self.noise, 3))
        return SimpleNamespace(pose=self.to_sfm(pose), confidence=0.9, num_inliers=200)


def frame():
    return np.zeros((8, 8, 3), np.uint8)


def _calibration(loc, drone):
    """Exact Eq. 1 calibration at the drone's current pose (four shots)."""
    shots = []
    for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0]):
        c = drone.p + g.frd_to_ned(np.array(m, float), drone.yaw)
        shots.append(loc.to_sfm(g.camera_pose_from_vehicle(c, drone.yaw, drone.gimbal)))
    return calibrate_from_poses(*shots)


def fly(drone, loc, calib, target_ned, **kw):
    return fly_coarse(drone, frame, loc, calib, loc.to_sfm(target_ned), None, CoarseConfig(**kw))


def _setup(seed=0, **loc_kw):
    drone = FakeDrone([2.0, -1.0, -2.0], yaw=0.4, gimbal=-0.05)
    loc = FakeLocalizer(drone, seed=seed, **loc_kw)
    calib = _calibration(loc, drone)
    target_ned = g.camera_pose_from_vehicle(np.array([3.2, -2.1, -1.4]), 0.75, -0.15)
    return drone, loc, calib, target_ned


def test_body_velocity_turns_frame_velocity_into_the_body():
    v = body_velocity(np.array([1.0, 0.0, 0.0]), math.pi / 2)  # frame forward; body faces frame right
    assert np.allclose(v, [0.0, -1.0, 0.0], atol=1e-12)  # forward in the frame is to the body's left


def test_drone_state_of_the_calibration_origin_is_zero():
    drone, loc, calib, _ = _setup()
    s = drone_state(calib, loc.to_sfm(drone.camera_pose()))
    assert max(abs(s["x"]), abs(s["y"]), abs(s["z"]), abs(s["yaw"])) < 1e-9
    assert s["pitch"] == pytest.approx(-0.05, abs=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_converges_to_the_target_on_a_kinematic_model(seed):
    drone, loc, calib, target_ned = _setup(seed, noise_m=0.01)
    res = fly(drone, loc, calib, target_ned, max_iterations=40, poll_wall_s=0)
    assert res.success, res.reason
    assert "within tolerance" in res.reason
    dist, ang = g.pose_error(drone.camera_pose(), target_ned)
    assert dist < 0.15 and ang < math.radians(2.5), (dist, math.degrees(ang))
    assert res.iterations < 40 and len(res.history) == res.iterations
    assert drone.setpoints > 0 and drone.hovers > 0
    errs = [h["error_m"] for h in res.history]
    assert errs[-1] < 0.25 * errs[0]


def test_converges_against_a_steady_wind_with_the_integral_term():
    drone, loc, calib, target_ned = _setup(2)
    drone.wind = np.array([0.15, -0.1, 0.0])
    res = fly(drone, loc, calib, target_ned, max_iterations=60, poll_wall_s=0)
    assert res.success, res.reason


def test_gives_up_after_the_iteration_budget_with_a_reason():
    drone, loc, calib, target_ned = _setup(3)
    res = fly(drone, loc, calib, target_ned, max_iterations=2, poll_wall_s=0)
    assert not res.success
    assert "iteration budget" in res.reason and res.iterations == 2
    assert res.error_m > 0.1 and res.final_pose is not None


def test_holds_and_retries_from_a_nudged_view_on_localization_failure():
    drone, loc, calib, target_ned = _setup(4, fail=lambda k: k in (1, 2))
    res = fly(drone, loc, calib, target_ned, poll_wall_s=0)
    assert res.success, res.reason
    assert [h["localized"] for h in res.history[:3]] == [False, False, True]
    assert len(drone.moves) == 2 and drone.moves[0] != drone.moves[1]  # two different nudges
    assert np.linalg.norm(drone.moves[0]) == pytest.approx(CoarseConfig().nudge_m)


def test_gives_up_cleanly_when_localization_keeps_failing():
    drone, loc, calib, target_ned = _setup(5, fail=lambda k: True)
    p0 = drone.p.copy()
    res = fly(drone, loc, calib, target_ned, max_failures=3, poll_wall_s=0)
    assert not res.success
    assert "localization failed 3 times" in res.reason and "fake" in res.reason
    assert res.final_pose is None and math.isnan(res.error_m)
    assert drone.setpoints == 0  # never flew blind toward the target
    assert np.linalg.norm(drone.p - p0) < 1.0  # only small nudges


def test_stops_when_the_vehicle_leaves_guided():
    drone, loc, calib, target_ned = _setup(6)
    drone.rtl_at = 2.5  # vehicle seconds: a GCS failsafe mid-flight
    res = fly(drone, loc, calib, target_ned, poll_wall_s=0)
    assert not res.success and "left GUIDED (now RTL)" in res.reason
    assert 1 <= res.iterations <= 3


def test_calibration_flight_recovers_the_frame_and_saves_it(tmp_path):
    drone = FakeDrone([1.0, 2.0, -3.0], yaw=-1.1, gimbal=0.1)
    loc = FakeLocalizer(drone, seed=7)
    version = tmp_path / "map"
    version.mkdir()
    (version / "manifest.json").write_text("{}")
    p0 = drone.p.copy()
    calib = calibrate_in_flight(drone, loc, None, version, camera_source=frame)
    assert calib.s == pytest.approx(loc.s, rel=1e-6)
    assert calib.residual_m < 1e-6
    assert np.allclose(drone.p, p0, atol=1e-9)  # back where it started
    assert [m for m in drone.moves[::2]] == [(0.0, 1.0, 0.0), (0.0, 0.0, -1.0), (1.0, 0.0, 0.0)]
    assert load_calibration(version).s == pytest.approx(calib.s)


def test_calibration_flight_refuses_a_bad_fit(tmp_path):
    drone = FakeDrone([1.0, 2.0, -3.0], yaw=0.3)
    loc = FakeLocalizer(drone, seed=8, noise_m=0.3)  # decimetres off at every shot
    version = tmp_path / "map"
    version.mkdir()
    (version / "manifest.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"residual|degenerate"):
        calibrate_in_flight(drone, loc, None, version, camera_source=frame)
    assert not (version / "calibration.json").exists()


def test_calibration_room_check_finds_map_points_in_the_way_of_a_move():
    from rephoto.geometry import Pose
    from rephoto.stage1.calibrate_flight import blocked_moves

    pose0 = Pose(np.eye(3), np.zeros(3))  # camera at the origin looking along +z, x right, y down
    scale = 2.0  # map units per metre
    wall_ahead = np.column_stack([np.linspace(-0.8, 0.8, 20), np.zeros(20), np.full(20, 1.2 * scale)])
    assert blocked_moves(wall_ahead, pose0, scale, 1.0, 0.5, 3) == {"forward": 20}
    far = wall_ahead + np.array([0.0, 0.0, 3.0 * scale])
    assert blocked_moves(far, pose0, scale, 1.0, 0.5, 3) == {}
    ceiling = np.column_stack([np.linspace(-0.5, 0.5, 5), np.full(5, -1.1 * scale), np.zeros(5)])
    assert blocked_moves(ceiling, pose0, scale, 1.0, 0.5, 3) == {"up": 5}
    assert blocked_moves(ceiling[:2], pose0, scale, 1.0, 0.5, 3) == {}  # a stray point or two is noise


def test_calibration_flight_refuses_moves_without_room_after_its_probe(tmp_path, monkeypatch):
    from rephoto.stage1 import calibrate_flight

    drone = FakeDrone([1.0, 2.0, -3.0], yaw=0.3)
    loc = FakeLocalizer(drone, seed=9)
    version = tmp_path / "map"
    version.mkdir()
    (version / "manifest.json").write_text("{}")
    # a wall 1.2 m ahead of the camera, in the map's frame (scale loc.s)
    cam = drone.camera_pose()
    ahead = [cam.center + cam.R.T @ np.array([x, y, 1.2]) for x in (-0.3, 0.0, 0.3) for y in (-0.3, 0.0, 0.3)]
    wall = np.array([loc.s * loc.Q @ p + loc.T for p in ahead])
    monkeypatch.setattr(calibrate_flight, "map_points", lambda _map: wall)
    p0 = drone.p.copy()
    with pytest.raises(ConfigError, match=r"no room here .* forward \(9 map points"):
        calibrate_in_flight(drone, loc, None, version, camera_source=frame)
    assert drone.moves == [(0.0, 0.3, 0.0), (0.0, -0.3, 0.0)]  # only the probe flew, and came back
    assert np.allclose(drone.p, p0, atol=1e-9)
    monkeypatch.setattr(calibrate_flight, "map_points", lambda _map: wall + 50 * loc.s)  # far away: room
    assert calibrate_in_flight(drone, loc, None, version, camera_source=frame).residual_m < 1e-6


def test_a_corrupt_still_is_taken_once_more_then_the_error_stands(monkeypatch):
    from rephoto.drone import camera
    from rephoto.errors import CameraError
    from rephoto.stage1.coarse import still_source

    shots, outcomes = [], []

    class Drone:
        def capture_still(self, timeout_s):
            shots.append(timeout_s)
            return f"http://cam/stills/{len(shots)}.jpg"

    def fetch(url, timeout_s):
        ok = outcomes.pop(0)
        if not ok:
            raise CameraError(f"{url}: not a JPEG")
        return np.zeros((4, 4, 3), np.uint8)

    monkeypatch.setattr(camera, "fetch_still", fetch)
    outcomes[:] = [False, True]
    assert still_source(Drone(), timeout_s=1.0)().shape == (4, 4, 3) and len(shots) == 2
    outcomes[:] = [False, False]
    with pytest.raises(CameraError, match=r"stills/4\.jpg"):
        still_source(Drone(), timeout_s=1.0)()
    assert len(shots) == 4  # two attempts each, never more
