import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rephoto import geometry as g
from rephoto.errors import ConfigError, InputFileError
from rephoto.stage1.calibration import (
    calibrate_from_poses,
    frd_to_ruf,
    load_calibration,
    ruf_to_frd,
    save_calibration,
    solve_calibration,
)


def _world(seed: int):
    """A random SfM frame: x_sfm = s · Q · x_ned + T (Q a rotation), and a drone yaw."""
    rng = np.random.default_rng(seed)
    s = float(rng.uniform(0.2, 5.0))
    Q = Rotation.random(random_state=seed).as_matrix()
    T = rng.normal(size=3) * 3
    return s, Q, T, float(rng.uniform(-np.pi, np.pi))


def _shots(s, Q, T, yaw, noise=0.0, rng=None):
    pos0 = np.array([1.0, 2.0, -3.0])
    """Camera poses in SfM of the original view and +1 m right/up/forward moves (level drone)."""
    moves_frd = {"o": [0, 0, 0], "r": [0, 1, 0], "u": [0, 0, -1], "f": [1, 0, 0]}
    out = {}
    for k, m in moves_frd.items():
        c_ned = pos0 + g.frd_to_ned(np.array(m, float), yaw)
        pose_ned = g.camera_pose_from_vehicle(c_ned, yaw, 0.1)
        c_sfm = s * Q @ pose_ned.center + T
        if noise and k != "o":
            c_sfm = c_sfm + rng.normal(0, noise * s, 3)
        out[k] = g.Pose.from_center(pose_ned.R @ Q.T, c_sfm)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_scale_rotation_and_origin_exactly(seed):
    s, Q, T, yaw = _world(seed)
    p = _shots(s, Q, T, yaw)
    cal = calibrate_from_poses(p["o"], p["r"], p["u"], p["f"])
    assert cal.s == pytest.approx(s, rel=1e-9)
    assert np.allclose(cal.X_o, p["o"].center)
    assert cal.residual_m < 1e-9
    assert np.allclose(cal.R.T @ cal.R, np.eye(3), atol=1e-9)
    assert np.linalg.det(cal.R) == pytest.approx(-1.0)  # RUF is left-handed
    # expected R: columns are SfM directions of right, up, forward
    R_ned_body = g.ned_from_frd(0, 0, yaw)
    ruf_ned = np.stack([R_ned_body @ [0, 1, 0], R_ned_body @ [0, 0, -1], R_ned_body @ [1, 0, 0]], axis=1)
    assert np.allclose(cal.R, Q @ ruf_ned, atol=1e-9)
    # Eq. 2: a point 2 m right, 0.5 m down, 3 m forward of the original shot
    c_ned = np.array([1.0, 2.0, -3.0]) + R_ned_body @ np.array([3.0, 2.0, 0.5])
    X_old = s * Q @ c_ned + T
    assert np.allclose(cal.to_drone(X_old), [2.0, -0.5, 3.0], atol=1e-9)
    assert np.allclose(cal.from_drone(cal.to_drone(X_old)), X_old)
    assert np.allclose(ruf_to_frd(cal.to_drone(X_old)), [3.0, 2.0, 0.5], atol=1e-9)
    # the original camera in its own drone frame: at the origin, yaw 0, pitch = gimbal pitch
    centre, yaw_d, pitch_d = cal.camera_in_drone_frame(p["o"])
    assert np.allclose(centre, 0, atol=1e-9) and yaw_d == pytest.approx(0, abs=1e-9)
    assert pitch_d == pytest.approx(0.1)


def test_residual_reported_under_noise():
    s, Q, T, yaw = _world(5)
    rng = np.random.default_rng(0)
    p = _shots(s, Q, T, yaw, noise=0.03, rng=rng)
    cal = calibrate_from_poses(p["o"], p["r"], p["u"], p["f"])
    assert 0.003 < cal.residual_m < 0.1
    assert cal.max_residual_m >= cal.residual_m
    assert cal.s == pytest.approx(s, rel=0.06)


def test_degenerate_shots_raise():
    with pytest.raises(ConfigError, match="degenerate"):
        solve_calibration(np.zeros(3), [1, 0, 0], [0, 1, 0], [1, 1, 0])


def test_frame_conversions_are_inverse():
    v = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(frd_to_ruf(ruf_to_frd(v)), v)
    assert np.allclose(ruf_to_frd([1.0, 0, 0]), [0, 1, 0])  # right -> FRD y
    assert np.allclose(ruf_to_frd([0, 1.0, 0]), [0, 0, -1])  # up -> -down


def test_storage_round_trip(tmp_path):
    cal = solve_calibration(np.zeros(3), [0, 2, 0], [0, 0, 2], [2, 0, 0])
    save_calibration(cal, tmp_path)
    back = load_calibration(tmp_path)
    assert back.s == pytest.approx(2.0) and np.allclose(back.R, cal.R)
    (tmp_path / "calibration.json").write_text("{not json")
    with pytest.raises(InputFileError, match=r"calibration\.json"):
        load_calibration(tmp_path)
