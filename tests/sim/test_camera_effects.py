"""Motion blur and rolling shutter from the camera's motion, checked against projective geometry."""

import numpy as np
import pytest

from rephoto.errors import ConfigError, RenderError
from rephoto.geometry import Intrinsics, Pose, camera_pose_from_vehicle, project
from rephoto.sim.camera_effects import (
    CameraMotion,
    apply_motion_effects,
    camera_motion,
    image_velocity,
    motion_blur,
    rolling_shutter,
)
from rephoto.sim.vehicle import VehicleState

W, H = 320, 96
K = Intrinsics.from_hfov(W, H, np.deg2rad(70.0))
POSE = camera_pose_from_vehicle(np.array([0.0, 0.0, -2.0]), yaw=0.0)


def _state(velocity_ned=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0, gimbal_pitch=0.0, time_s=12.5) -> VehicleState:
    z = np.zeros(3)
    return VehicleState(
        time_s=time_s, position_ned=np.array([1.0, 2.0, -3.0]), velocity_ned=np.asarray(velocity_ned, float),
        est_position_ned=z, est_velocity_ned=z, roll=0.0, pitch=0.0, yaw=yaw, est_yaw=yaw, roll_rate=0.4,
        pitch_rate=-0.3, yaw_rate=yaw_rate, gimbal_pitch=gimbal_pitch, armed=True, mode="GUIDED", landed=False,
        battery_voltage=16.0, battery_current_a=10.0, battery_remaining_pct=90.0, failsafe="",
    )  # fmt: skip


def _stripes(period: int = 32, lo: int = 40, hi: int = 200) -> np.ndarray:
    row = np.where((np.arange(W) // (period // 2)) % 2 == 0, lo, hi).astype(np.uint8)
    return np.repeat(np.repeat(row[None, :, None], H, axis=0), 3, axis=2)


def _blur_length_px(blurred: np.ndarray, sharp: np.ndarray, rows: slice) -> float:
    """The horizontal box length whose exact blur of the sharp rows best fits the blurred rows."""
    cols = np.arange(64, W - 64)  # away from the replicated border
    got = blurred[rows, cols, 1].astype(float).mean(axis=0)
    row = sharp[H // 2, :, 1].astype(float)
    taus = np.linspace(-0.5, 0.5, 101)
    lengths = np.arange(0.5, 13.0, 0.05)
    err = [np.sum((np.mean([np.interp(cols - L * t, np.arange(W), row) for t in taus], axis=0) - got) ** 2)
           for L in lengths]  # fmt: skip
    return float(lengths[int(np.argmin(err))])


def test_camera_motion_signs_flying_north_with_yaw_zero():
    north = camera_motion(_state(velocity_ned=(5.0, 0.0, 0.0)))
    assert north.time_s == 12.5
    assert np.allclose(north.v_cam, [0.0, 0.0, 5.0])  # forward along the optical axis
    assert np.allclose(north.pose.R, _state().camera_pose().R)
    assert np.allclose(camera_motion(_state(velocity_ned=(0.0, 3.0, 0.0))).v_cam, [3.0, 0.0, 0.0])  # east: right
    assert np.allclose(camera_motion(_state(velocity_ned=(0.0, 0.0, -1.0))).v_cam, [0.0, -1.0, 0.0])  # climb: up
    # Yawing right is a rotation about camera +y (down); body roll/pitch rates are the gimbal's business.
    assert np.allclose(camera_motion(_state(yaw_rate=0.3)).w_cam, [0.0, 0.3, 0.0])
    # Looking straight down, a yaw turns the image about the optical axis.
    assert np.allclose(camera_motion(_state(yaw_rate=0.3, gimbal_pitch=-np.pi / 2)).w_cam, [0.0, 0.0, 0.3])


def test_image_velocity_matches_projection_of_a_moving_camera():
    """Finite differences of projected points against the interaction-matrix formula."""
    rng = np.random.default_rng(3)
    v, w, dt, depth = np.array([0.7, -0.4, 1.1]), np.array([0.2, -0.5, 0.3]), 1e-5, 4.0
    ix, iy = rng.integers(0, W, 20), rng.integers(0, H, 20)
    rays = np.column_stack([(ix - K.cx) / K.fx, (iy - K.cy) / K.fy, np.ones(20)])
    pts = (rays * depth - POSE.t) @ POSE.R  # world points at `depth` along the optical axis
    # In its own frame the camera moves by v dt and turns by w dt: x' = (I - [w dt]x) x - v dt.
    a = -w * dt
    Rd = np.eye(3) + np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    moved = Pose(Rd @ POSE.R, Rd @ POSE.t - v * dt)
    fd = (project(pts, moved, K)[0] - project(pts, POSE, K)[0]) / dt
    du, dv = image_velocity(K, CameraMotion(0.0, POSE, v, w), depth)
    assert np.allclose(du[iy, ix], fd[:, 0], rtol=1e-3, atol=0.05)
    assert np.allclose(dv[iy, ix], fd[:, 1], rtol=1e-3, atol=0.05)
    # A camera translating right makes the scene move left.
    du_right, dv_right = image_velocity(K, CameraMotion(0.0, POSE, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]), depth)
    assert np.all(du_right < 0) and np.allclose(dv_right, 0.0)
    assert du_right[H // 2, W // 2] == pytest.approx(-K.fx / depth, rel=1e-5)


@pytest.mark.parametrize("speed", [2.0, 5.0, 10.0])
def test_blur_length_matches_v_t_f_over_z(speed):
    sharp, depth, exposure = _stripes(), 4.0, 0.02
    motion = CameraMotion(0.0, POSE, [speed, 0.0, 0.0], [0.0, 0.0, 0.0])
    blurred = motion_blur(sharp, K, motion, exposure, depth)
    expected = speed * exposure * K.fx / depth  # 2.3, 5.7 and 11.4 px at W = 320
    got = _blur_length_px(blurred, sharp, slice(None))
    assert got == pytest.approx(expected, rel=0.1)
    assert blurred.dtype == np.uint8 and blurred.shape == sharp.shape
    # Horizontal motion blurs along rows only, and keeps the mean (no brightness change).
    assert np.array_equal(blurred[0], blurred[H - 1])
    assert abs(float(blurred.mean()) - float(sharp.mean())) < 1.0


def test_blur_follows_the_depth_map_and_treats_sky_as_far():
    sharp, exposure = _stripes(), 0.02
    depth = np.full((H, W), 4.0, np.float32)
    depth[H // 3 : 2 * H // 3] = 8.0  # twice as far: half the blur
    depth[2 * H // 3 :] = np.inf  # sky
    depth[2 * H // 3 :, :10] = 0.0  # no depth: also far
    motion = CameraMotion(0.0, POSE, [5.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    blurred = motion_blur(sharp, K, motion, exposure, depth)
    near = _blur_length_px(blurred, sharp, slice(0, H // 3 - 2))
    far = _blur_length_px(blurred, sharp, slice(H // 3 + 2, 2 * H // 3 - 2))
    assert near == pytest.approx(5.0 * exposure * K.fx / 4.0, rel=0.1)
    assert far == pytest.approx(near / 2.0, rel=0.1)
    assert np.abs(blurred[2 * H // 3 :].astype(int) - sharp[2 * H // 3 :]).max() <= 1  # 1 km away: sharp


def test_zero_motion_is_identity():
    rgb = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    still = CameraMotion.at_rest(POSE, 3.0)
    assert motion_blur(rgb, K, still, 0.02, 5.0) is rgb
    assert rolling_shutter(rgb, K, still, 0.03, np.full((H, W), 5.0, np.float32)) is rgb
    assert apply_motion_effects(rgb, K, still, 0.02, 0.03, 5.0) is rgb
    slow = CameraMotion(0.0, POSE, [0.01, 0.0, 0.0], [0.0, 0.0, 0.0])  # 0.005 px in 10 ms
    assert motion_blur(rgb, K, slow, 0.01, 5.0) is rgb
    fast = CameraMotion(0.0, POSE, [3.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert not np.array_equal(motion_blur(rgb, K, fast, 0.01, 5.0), rgb)


def test_rolling_shutter_skews_a_vertical_line_under_pure_yaw():
    rgb = np.full((H, W, 3), 30, np.uint8)
    rgb[:, W // 2 - 1 : W // 2 + 2] = 230
    yaw_rate, readout = 1.5, 0.03
    motion = camera_motion(_state(yaw_rate=yaw_rate))
    out = rolling_shutter(rgb, K, motion, readout, 5.0)

    def column(row: int) -> float:
        prof = out[row, :, 1].astype(float) - 30.0
        return float((prof * np.arange(W)).sum() / prof.sum())

    # The top row is read readout/2 earlier, when the camera still pointed further left: a far point
    # straight ahead then projected right of centre. Check against the geometry, not the formula.
    early = camera_pose_from_vehicle(np.zeros(3), yaw=-yaw_rate * readout / 2)
    x_top = project(np.array([[1000.0, 0.0, 0.0]]), early, K)[0][0, 0]
    shift = x_top - K.cx
    assert shift > 4.0  # fx ω readout / 2 ≈ 5.1 px
    line = W // 2  # the line's centre column in the sharp image
    assert column(0) - line == pytest.approx(shift, abs=0.2)  # top row: to the right
    assert column(H - 1) - line == pytest.approx(-shift, abs=0.2)  # bottom row: to the left
    assert column(0) - column(H - 1) == pytest.approx(K.fx * yaw_rate * readout, rel=0.05)
    assert abs(column(H // 2) - line) < 0.2


def test_effects_check_their_inputs():
    rgb = np.zeros((H, W, 3), np.uint8)
    motion = CameraMotion.at_rest(POSE)
    with pytest.raises(RenderError, match="uint8"):
        motion_blur(rgb.astype(np.float32), K, motion, 0.01, 5.0)
    with pytest.raises(RenderError, match="intrinsics"):
        rolling_shutter(rgb[:, :100], K, motion, 0.03, 5.0)
    with pytest.raises(RenderError, match="depth"):
        motion_blur(rgb, K, motion, 0.01, np.ones((H, W // 2), np.float32))
    with pytest.raises(ConfigError, match="nominal depth"):
        motion_blur(rgb, K, motion, 0.01, 0.0)
    with pytest.raises(ConfigError, match="exposure_s"):
        motion_blur(rgb, K, motion, -0.01, 5.0)
    with pytest.raises(ConfigError, match="v_cam"):
        CameraMotion(0.0, POSE, [1.0, 2.0], [0.0, 0.0, 0.0])
