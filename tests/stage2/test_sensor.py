from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.stage2.kadfp.sensor import SensorConfig, kelvin_rgb, sensor_relight, white_balance_gains

# Every effect off: only the sRGB round trip and 8-bit quantisation remain.
OFF = SensorConfig(p_apply=1.0, p_blur=0.0, p_colour_temp=0.0, p_exposure=0.0, p_low_light=0.0, p_lamps=0.0,
                   p_vignette=0.0, p_noise=0.0, p_srgb=1.0, contrast_range=(0.0, 0.0), p_jpeg=0.0)


def _on(**kw: object) -> SensorConfig:
    return dataclasses.replace(OFF, **kw)


def _texture(h: int = 144, w: int = 192) -> np.ndarray:
    rng = np.random.default_rng(0)
    small = rng.integers(0, 255, (h // 7, w // 7, 3), dtype=np.uint8)  # features not on the 8×8 grid
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _grey(level: int = 128, h: int = 96, w: int = 128) -> np.ndarray:
    return np.full((h, w, 3), level, np.uint8)


def test_deterministic_per_seed_and_keeps_shape() -> None:
    img = _texture()
    cfg = SensorConfig(p_apply=1.0, p_blur=1.0, p_colour_temp=1.0, p_low_light=1.0, p_lamps=1.0, p_vignette=1.0,
                       p_noise=1.0, p_jpeg=1.0)
    for c in (SensorConfig(), cfg):
        a = sensor_relight(img, np.random.default_rng(5), c)
        assert a.shape == img.shape and a.dtype == np.uint8
        np.testing.assert_array_equal(a, sensor_relight(img, np.random.default_rng(5), c))
        assert not np.array_equal(a, sensor_relight(img, np.random.default_rng(6), c))
    assert np.abs(sensor_relight(img, np.random.default_rng(0), OFF).astype(int) - img).max() <= 1
    assert np.array_equal(sensor_relight(img, np.random.default_rng(0), _on(p_apply=0.0)), img)


def test_low_light_is_noisier_relative_to_signal() -> None:
    def rel_noise(ev: float) -> float:
        cfg = _on(p_low_light=1.0, low_light_ev=(ev, ev), iso_recovery=(1.0, 1.0), p_noise=1.0,
                  full_well=(4000.0, 4000.0), read_noise=(4.0, 4.0))
        out = sensor_relight(_grey(), np.random.default_rng(1), cfg).astype(np.float64)
        return out.std() / out.mean()

    bright, dark = rel_noise(0.0), rel_noise(-5.0)
    assert dark > 3 * bright


def test_vignetting_darkens_the_corners() -> None:
    out = sensor_relight(_grey(160), np.random.default_rng(2), _on(p_vignette=1.0, vignette_strength=(0.5, 0.5)))
    centre = out[40:56, 56:72].mean()
    corners = np.mean([out[:6, :6].mean(), out[:6, -6:].mean(), out[-6:, :6].mean(), out[-6:, -6:].mean()])
    assert corners < 0.85 * centre
    assert abs(centre - 160) <= 2


def _block_edge_ratio(img: np.ndarray) -> float:
    """Mean |step| across 8×8 block borders over that inside the blocks (JPEG's blocking artefact)."""
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float64)
    d = np.abs(np.diff(g, axis=1))  # d[:, j] is the step between columns j and j + 1
    border = d[:, 7::8].mean()
    inside = np.delete(d, np.s_[7::8], axis=1).mean()
    return border / inside


def test_jpeg_leaves_8x8_block_statistics() -> None:
    img = _texture()
    plain = sensor_relight(img, np.random.default_rng(3), OFF)
    jpeg = sensor_relight(img, np.random.default_rng(3), _on(p_jpeg=1.0, jpeg_quality=(20, 20)))
    assert not np.array_equal(plain, jpeg)
    assert _block_edge_ratio(jpeg) > _block_edge_ratio(plain) + 0.2


def test_colour_temperature_below_6500k_is_warm() -> None:
    warm = sensor_relight(_grey(), np.random.default_rng(4), _on(p_colour_temp=1.0, kelvin_range=(3000.0, 3000.0)))
    cool = sensor_relight(_grey(), np.random.default_rng(4), _on(p_colour_temp=1.0, kelvin_range=(9000.0, 9000.0)))
    r, g, b = warm.reshape(-1, 3).mean(0)
    assert r > g > b and r > b + 40
    r, g, b = cool.reshape(-1, 3).mean(0)
    assert b > r + 10
    np.testing.assert_allclose(white_balance_gains(6500.0), 1.0, atol=1e-9)
    assert kelvin_rgb(2000.0)[0] > kelvin_rgb(2000.0)[2]


def test_low_light_lamps_light_part_of_the_scene() -> None:
    cfg = _on(p_low_light=1.0, low_light_ev=(-5.0, -5.0), iso_recovery=(0.0, 0.0), p_lamps=1.0, max_lamps=1,
              lamp_height=(0.1, 0.1), lamp_power=(8.0, 8.0))
    out = sensor_relight(_grey(200), np.random.default_rng(7), cfg).max(axis=2).astype(np.float64)
    assert out.max() > 3 * np.median(out)  # a bright pool of light in a dark scene


def test_fast_enough_and_checked() -> None:
    img = _texture()
    rng = np.random.default_rng(0)
    sensor_relight(img, rng)
    t0 = time.perf_counter()
    for _ in range(20):
        sensor_relight(img, rng)
    assert (time.perf_counter() - t0) / 20 < 0.02  # ~1 ms on an idle core; slack for a loaded CPU
    with pytest.raises(ConfigError, match="p_jpeg"):
        SensorConfig(p_jpeg=1.5)
