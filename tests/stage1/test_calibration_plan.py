"""The calibration planned from the map: a synthetic site photographed only around one wall, in an
arbitrary SfM frame, and the take-off spot nobody photographed."""

from types import SimpleNamespace

import numpy as np
import pytest
from fake_drone import KinematicDrone as FakeDrone
from scipy.spatial.transform import Rotation

from rephoto import geometry as g
from rephoto.errors import InputFileError, LocalizationFailed
from rephoto.stage1.calibrate_flight import CalibrationShotFailed, calibrate_in_flight
from rephoto.stage1.calibration import solve_calibration_moves
from rephoto.stage1.calibration_plan import (
    CalibrationPlanConfig,
    MapView,
    NoCalibrationSpot,
    fit_map_frame,
    plan_calibration,
)

K = g.Intrinsics(320.0, 320.0, 319.5, 239.5, 640, 480)
SFM = g.Similarity(0.37, Rotation.random(random_state=3).as_matrix(), np.array([2.0, -1.0, 0.5]))  # NED → SfM


def _wall(rng: np.random.Generator) -> np.ndarray:
    """Textured wall 4 m north of the origin (NED), 8 m wide, floor to 3.5 m."""
    n = 4000
    return np.column_stack([np.full(n, 4.0) + rng.normal(0, 0.02, n), rng.uniform(-4, 4, n), rng.uniform(-3.5, 0, n)])


def _view(positions_ned: list[np.ndarray], noise_m: float = 0.03, seed: int = 0) -> MapView:
    """The map a user's photos (all facing the wall, north) would give: poses and points in the SfM frame."""
    rng = np.random.default_rng(seed)
    pts = _wall(rng)
    poses = [g.camera_pose_from_vehicle(p, 0.0, 0.0) for p in positions_ned]
    seen = np.zeros_like(pts)
    for pose in poses:
        uv, z = g.project(pts, pose, K)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
        d = pose.center - pts[ok]
        seen[ok] += d / np.linalg.norm(d, axis=1, keepdims=True)
    keep = np.linalg.norm(seen, axis=1) > 0
    seen = seen[keep] / np.linalg.norm(seen[keep], axis=1, keepdims=True)
    names = tuple(f"{i:04d}.jpg" for i in range(len(poses)))
    return MapView(names, tuple(SFM.apply_pose(p) for p in poses), SFM.apply(pts[keep]), seen @ SFM.R.T, K,
                   {n: p + rng.normal(0, noise_m, 3) for n, p in zip(names, positions_ned, strict=True)})


def _photos_around(x: float = 2.0, heights=(1.4, 1.9)) -> list[np.ndarray]:
    return [np.array([x + dx, y, -h]) for dx in (0.0, -0.5) for y in (-1.0, -0.5, 0.0, 0.5, 1.0) for h in heights]


def _mission(lo=(-6.0, -6.0, -4.0), hi=(6.0, 6.0, 0.5), max_alt=4.5):
    return SimpleNamespace(safety=SimpleNamespace(geofence=SimpleNamespace(min_ned=lo, max_ned=hi),
                                                  max_altitude_m=max_alt))


def test_the_map_frame_is_fitted_from_the_recorded_photo_positions():
    view = _view(_photos_around())
    frame = fit_map_frame(view)
    assert frame is not None and frame.rms_m < 0.1
    assert frame.s == pytest.approx(1 / SFM.s, rel=0.02)
    wall_ned = frame.to_ned(view.points)
    assert np.median(np.abs(wall_ned[:, 0] - 4.0)) < 0.1


def test_the_map_frame_gives_the_vehicle_position_yaw_and_pitch_that_take_a_map_pose():
    view = _view(_photos_around(), noise_m=0.0)
    frame = fit_map_frame(view)
    for p, yaw, pitch in ((np.array([1.0, 0.5, -1.6]), 0.4, -0.2), (np.array([-2.0, 3.0, -2.5]), -2.8, 0.1)):
        pose = SFM.apply_pose(g.camera_pose_from_vehicle(p, yaw, pitch))
        got_p, got_yaw, got_pitch = frame.vehicle_at(pose)
        assert np.allclose(got_p, p, atol=1e-6)
        assert got_yaw == pytest.approx(yaw, abs=1e-6) and got_pitch == pytest.approx(pitch, abs=1e-6)


def test_a_survey_flight_record_gives_the_photos_positions(tmp_path):
    import json

    from rephoto.stage1.mapping import capture_positions

    (tmp_path / "images").mkdir()
    (tmp_path / "survey.json").write_text(json.dumps({"images": [
        {"image": "0000.jpg", "telemetry_ned": [1.0, 2.0, -1.5]}, {"image": "0001.jpg", "telemetry_ned": [0, 0, -2]}]}))
    assert capture_positions(tmp_path / "images", {"0000.jpg"}) == {"0000.jpg": [1.0, 2.0, -1.5]}
    (tmp_path / "survey.json").write_text("{not json")
    with pytest.raises(InputFileError, match=r"survey\.json"):
        capture_positions(tmp_path / "images", {"0000.jpg"})


def test_photos_without_positions_give_no_frame():
    view = _view(_photos_around())
    assert fit_map_frame(MapView(view.names, view.poses, view.points, view.seen_from, K, {})) is None


def test_the_plan_puts_the_spot_and_every_move_inside_the_limits_with_the_map_in_view():
    view = _view(_photos_around())
    mission = _mission()
    plan = plan_calibration(view, fit_map_frame(view), mission, start_ned=np.array([-5.0, -5.0, -1.5]))
    assert len(plan.moves) == 3
    axes = {np.argmax(np.abs(v)) for _, v in plan.moves}
    assert axes == {0, 1, 2}  # one move per body axis: independent
    spot = np.array(plan.spot_ned)
    for _, v in plan.moves:
        end = spot + g.frd_to_ned(np.array(v), plan.yaw)
        assert 0.6 <= -end[2] <= 4.5 - 0.6 and end[0] < 4.0 - 0.5  # above the floor, clear of the wall
    assert abs(plan.yaw) < 0.05 and plan.visible_points >= 150


def test_a_low_ceiling_turns_the_up_move_into_a_down_move():
    view = _view(_photos_around())
    plan = plan_calibration(view, fit_map_frame(view), _mission(max_alt=2.2))
    names = dict(plan.moves)
    assert "up" not in names and "down" in names
    assert -plan.spot_ned[2] <= 2.2 - 0.6 + 1e-9


def test_no_room_in_the_fence_is_refused_naming_what_to_photograph():
    view = _view(_photos_around())
    with pytest.raises(NoCalibrationSpot, match=r"lacks a move right/left.*photograph .* high.*rebuild the map"):
        plan_calibration(view, fit_map_frame(view), _mission(lo=(-6.0, -0.9, -4.0), hi=(6.0, 0.9, 0.5)))


def test_a_take_off_behind_the_wall_is_refused():
    view = _view(_photos_around())
    with pytest.raises(NoCalibrationSpot, match="straight line from the take-off"):
        plan_calibration(view, fit_map_frame(view), _mission(), start_ned=np.array([5.5, 0.0, -1.5]))


def test_a_view_the_map_never_saw_is_not_used():
    view = _view(_photos_around())
    strict = CalibrationPlanConfig(min_visible_points=100_000)
    with pytest.raises(NoCalibrationSpot, match="no map photo pose"):
        plan_calibration(view, fit_map_frame(view), _mission(), config=strict)


def test_any_three_independent_moves_solve_eq1():
    Q = Rotation.random(random_state=5).as_matrix() @ np.diag([1.0, 1.0, -1.0])  # RUF is left-handed
    s, X_o = 2.5, np.array([0.3, -1.0, 4.0])
    moves = np.array([[-0.5, 0.0, 0.0], [0.0, -0.75, 0.0], [0.0, 0.0, 1.0]])  # left, down, forward
    ends = [X_o + s * Q @ m for m in moves]
    cal = solve_calibration_moves(X_o, ends, moves)
    assert cal.s == pytest.approx(s) and np.allclose(cal.R, Q) and cal.residual_m < 1e-9
    with pytest.raises(Exception, match="not independent"):
        solve_calibration_moves(X_o, ends, np.array([[1.0, 0, 0], [0.5, 0, 0], [0, 0, 1.0]]))


class _Localizer:
    def __init__(self, drone, fail_at=None):
        self.drone, self.fail_at, self.calls = drone, fail_at, 0

    def localize(self, rgb, K):
        self.calls += 1
        if self.fail_at is not None and self.calls >= self.fail_at:
            raise LocalizationFailed("only 6 inliers (< 30) of 39 matches")
        return SimpleNamespace(pose=SFM.apply_pose(self.drone.camera_pose()))


def _map_dir(tmp_path):
    version = tmp_path / "map"
    version.mkdir()
    (version / "manifest.json").write_text("{}")
    return version


def test_the_calibration_flies_the_planned_moves_and_recovers_the_frame(tmp_path):
    drone = FakeDrone([1.0, 2.0, -1.5], yaw=0.4)
    moves = (("back", (-0.75, 0.0, 0.0)), ("left", (0.0, -1.0, 0.0)), ("down", (0.0, 0.0, 0.5)))
    frame = np.zeros((8, 8, 3), np.uint8)
    cal = calibrate_in_flight(drone, _Localizer(drone), None, _map_dir(tmp_path), lambda: frame, moves=moves)
    assert cal.s == pytest.approx(SFM.s) and cal.residual_m < 1e-6
    assert drone.moves[::2] == [m for _, m in moves]
    assert np.allclose(drone.p, [1.0, 2.0, -1.5])


def test_a_shot_that_does_not_localize_says_what_to_do(tmp_path):
    drone = FakeDrone([1.0, 2.0, -1.5], yaw=0.4)
    moves = (("right", (0.0, 1.0, 0.0)), ("up", (0.0, 0.0, -1.0)), ("forward", (1.0, 0.0, 0.0)))
    # calls: the original, right, the shot before up, up
    with pytest.raises(CalibrationShotFailed, match=r"shot 'up' \(1 m up\).*6 inliers.*photograph that view.*"
                                                    r"rephoto map calibrate"):
        calibrate_in_flight(drone, _Localizer(drone, fail_at=4), None, _map_dir(tmp_path),
                            lambda: np.zeros((8, 8, 3), np.uint8), moves=moves)
    assert np.allclose(drone.p, [1.0, 2.0, -1.5])  # came back from the failed shot
