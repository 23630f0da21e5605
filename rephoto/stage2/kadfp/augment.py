"""Photometric augmentation: lighting changes the model must be invariant to.

Gamma, exposure, per-channel colour gain, blur, sensor noise, and a night-like mode (strong
darkening, a blue/orange cast, lifted black level, heavy noise). Images are uint8 RGB H×W×3.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rephoto.errors import check_fields


@dataclass(frozen=True, kw_only=True)
class PhotometricConfig:
    p_apply: float = 0.9
    gamma_range: tuple[float, float] = (0.6, 1.6)
    exposure_range: tuple[float, float] = (0.5, 1.6)
    colour_gain: float = 0.15  # ± per channel
    noise_std: tuple[float, float] = (0.0, 0.03)  # fraction of full scale
    p_blur: float = 0.15
    p_night: float = 0.25
    night_exposure: tuple[float, float] = (0.08, 0.3)

    def __post_init__(self) -> None:
        def span(lo: float, hi: float, least: float = 0.0) -> bool:
            return least <= lo <= hi

        check_fields(self, {
            "p_apply": 0 <= self.p_apply <= 1, "p_blur": 0 <= self.p_blur <= 1, "p_night": 0 <= self.p_night <= 1,
            "gamma_range": span(*self.gamma_range) and self.gamma_range[0] > 0,
            "exposure_range": span(*self.exposure_range) and self.exposure_range[0] > 0,
            "colour_gain": 0 <= self.colour_gain < 1, "noise_std": span(*self.noise_std),
            "night_exposure": span(*self.night_exposure) and self.night_exposure[0] > 0,
        })


def photometric(img: np.ndarray, rng: np.random.Generator, cfg: PhotometricConfig = PhotometricConfig()) -> np.ndarray:
    """A randomly relit copy of ``img`` (uint8 H×W×3 -> uint8 H×W×3)."""
    if rng.random() >= cfg.p_apply:
        return img.copy()
    x = img.astype(np.float32) / 255.0
    if rng.random() < cfg.p_blur:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.5))
    x = x ** rng.uniform(*cfg.gamma_range)
    gain = 1.0 + rng.uniform(-cfg.colour_gain, cfg.colour_gain, size=3)
    x = x * gain * rng.uniform(*cfg.exposure_range)
    noise = rng.uniform(*cfg.noise_std)
    if rng.random() < cfg.p_night:
        tint = np.array([0.8, 0.9, 1.2]) if rng.random() < 0.5 else np.array([1.2, 0.95, 0.7])
        x = x**1.3 * rng.uniform(*cfg.night_exposure) * tint + rng.uniform(0.0, 0.03)
        noise = max(noise, rng.uniform(0.01, 0.04))
    if noise > 0:
        x = x + rng.normal(0.0, noise, size=x.shape)
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
