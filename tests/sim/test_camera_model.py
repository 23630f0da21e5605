"""The simulated sensor: auto-exposure adaptation, gain-dependent noise, determinism, JPEG."""

import itertools

import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.sim.camera_model import CameraModel, CameraModelConfig, decode_jpeg, encode_jpeg


def _scene(level: float, shape=(96, 128), seed: int = 0) -> np.ndarray:
    """A textured uint8 RGB image with mean around ``level`` (0..255)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.5, 1.5, size=(*shape, 3)) * level
    return np.clip(base, 0, 255).astype(np.uint8)


def _luma(rgb: np.ndarray) -> float:
    return float((rgb.astype(np.float64) @ [0.299, 0.587, 0.114]).mean() / 255.0)


def test_auto_exposure_brightens_dark_scene_within_n_frames():
    cfg = CameraModelConfig(vignetting=0.0)
    model = CameraModel(cfg)
    dark = _scene(12.0)
    first = model.process(dark, (0, 0))
    gains = [model.gain]
    for i in range(1, 20):
        out = model.process(dark, (0, i))
        gains.append(model.gain)
    # Gain rises monotonically, limited per frame, and stays within its range.
    assert all(b >= a for a, b in itertools.pairwise(gains))
    steps = np.diff(np.log2([cfg.initial_gain, *gains]))
    assert steps.max() <= cfg.max_step_stops + 1e-9
    assert gains[-1] <= cfg.gain_max
    # A night scene this dark needs more than the gain range: it ends at gain_max, and brighter.
    assert gains[-1] == pytest.approx(cfg.gain_max)
    assert _luma(out) > 3 * _luma(first)
    assert abs(_luma(out) - cfg.target_mean) < abs(_luma(first) - cfg.target_mean)


def test_auto_exposure_converges_to_target_when_in_range():
    cfg = CameraModelConfig(vignetting=0.0)
    model = CameraModel(cfg)
    scene = _scene(40.0)
    means = [_luma(model.process(scene, (1, i))) for i in range(15)]
    assert abs(means[-1] - cfg.target_mean) < 0.03
    assert abs(means[0] - cfg.target_mean) > 0.1
    # Not instantaneous: the second frame is still visibly off target (limited adaptation speed).
    assert abs(means[1] - cfg.target_mean) > 0.05
    # And converged within N=10 frames.
    assert all(abs(m - cfg.target_mean) < 0.04 for m in means[10:])


def test_bright_scene_is_darkened():
    model = CameraModel(CameraModelConfig(vignetting=0.0))
    bright = _scene(230.0)
    for i in range(15):
        out = model.process(bright, (2, i))
    assert model.gain < 1.0
    assert _luma(out) < 0.6


def test_noise_grows_with_gain():
    model = CameraModel(CameraModelConfig(vignetting=0.0))
    flat = np.full((64, 64, 3), 50, np.uint8)
    linear = model.linearize(flat)
    stds = []
    for gain in (1.0, 4.0, 16.0):
        # Scale the input so the output mean stays comparable: compare noise, not brightness.
        out = model.expose(linear / gain, gain, seed=3).astype(np.float64)
        stds.append(out.std())
    assert stds[0] < stds[1] < stds[2]
    assert stds[2] > 2 * stds[0]


def test_deterministic_for_a_seed():
    img = _scene(80.0)
    a = CameraModel().process(img, (7, 3))
    b = CameraModel().process(img, (7, 3))
    c = CameraModel().process(img, (7, 4))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_still_uses_converged_exposure():
    cfg = CameraModelConfig(vignetting=0.0)
    model = CameraModel(cfg)
    scene = _scene(40.0)
    still, gain = model.still(scene, seed=0)
    assert model.gain == cfg.initial_gain  # video AE state untouched
    assert gain > 1.5
    assert abs(_luma(still) - cfg.target_mean) < 0.03


def test_vignetting_darkens_corners():
    model = CameraModel(CameraModelConfig(vignetting=0.3, read_noise_e=0.0, full_well_e=1e9))
    flat = np.full((60, 80, 3), 128, np.uint8)
    out = model.expose(model.linearize(flat), 1.0, seed=0).astype(float)
    assert out[25:35, 35:45].mean() > out[:5, :5].mean() + 10


def test_jpeg_round_trip_lossy_but_close():
    img = _scene(100.0, shape=(120, 160))
    img = (0.5 * img + 0.5 * np.linspace(0, 255, 160)[None, :, None]).astype(np.uint8)
    data = encode_jpeg(img, 90)
    back = decode_jpeg(data)
    assert back.shape == img.shape and back.dtype == np.uint8
    err = np.abs(back.astype(int) - img.astype(int))
    assert err.mean() > 0.1  # lossy
    assert err.mean() < 12.0  # but close
    low = decode_jpeg(encode_jpeg(img, 20))
    assert np.abs(low.astype(int) - img.astype(int)).mean() > err.mean()
    assert len(data) < img.nbytes


def test_bad_config_and_input_raise():
    with pytest.raises(ConfigError, match="gain_max"):
        CameraModelConfig(gain_max=0.5)
    with pytest.raises(ConfigError, match="jpeg_quality"):
        encode_jpeg(np.zeros((8, 8, 3), np.uint8), 0)
    with pytest.raises(ValueError, match="uint8"):
        CameraModel().process(np.zeros((8, 8, 3), np.float32), 0)


def test_gain_applied_by_renderer_matches_digital_gain():
    """A renderer that exposes the HDR image itself gives the same sensor output as digital gain."""
    model = CameraModel(CameraModelConfig(vignetting=0.0))
    linear = np.random.default_rng(5).uniform(0.001, 0.05, size=(40, 50, 3)).astype(np.float32)
    for gain in (0.5, 8.0):
        digital = model.expose(linear, gain, seed=9).astype(int)
        analog = model.expose(np.clip(linear * gain, 0, 1), gain, seed=9, applied_gain=gain).astype(int)
        assert np.abs(digital - analog).max() <= 1


def test_short_shutter_keeps_noise_low_on_bright_scenes():
    """Below gain 1 exposure is shutter time: a bright scene darkened to the target is not noisier."""
    model = CameraModel(CameraModelConfig(vignetting=0.0))
    flat = np.full((64, 64, 3), 0.2, np.float32)
    at_base = model.expose(flat, 1.0, seed=1).astype(float).std()
    bright = model.expose(flat * 4.0, 0.25, seed=1).astype(float)  # 4x the light, 1/4 the shutter
    assert bright.mean() == pytest.approx(model.expose(flat, 1.0, seed=2).astype(float).mean(), abs=1.0)
    assert bright.std() == pytest.approx(at_base, rel=0.25)


def test_a_dark_scene_s_sensor_gain_makes_the_same_image_from_fewer_photons():
    model = CameraModel(CameraModelConfig(vignetting=0.0))
    linear = model.linearize(np.full((64, 64, 3), 120, np.uint8))
    base, dark = (model.expose(linear, 1.0, seed=3, iso_gain=g).astype(np.float64) for g in (1.0, 4.5))
    assert abs(base.mean() - dark.mean()) < 2.0  # the same brightness ...
    assert dark.std() > 1.8 * base.std()  # ... from 4.5 times fewer photons: about √4.5 the shot noise
