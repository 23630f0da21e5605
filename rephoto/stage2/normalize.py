"""Contrast normalisation so dark or low-contrast (night) views still yield keypoints and flow.

``normalize_gray``: grey level, auto-gamma towards a mid-grey mean, then CLAHE. Images are uint8.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rephoto.errors import check_fields


@dataclass(frozen=True, kw_only=True)
class NormalizeConfig:
    clip_limit: float = 3.0
    tiles: int = 8
    target_mean: float = 0.45  # auto-gamma brings a dark image's mean brightness up to this
    dark_mean: float = 0.3  # ...when its mean is below this

    def __post_init__(self) -> None:
        check_fields(self, {"clip_limit": self.clip_limit > 0, "tiles": self.tiles >= 1,
                            "target_mean": 0 < self.target_mean < 1, "dark_mean": 0 <= self.dark_mean <= 1})


def _gray(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    raise ValueError(f"expected H×W or H×W×3 uint8, got shape {img.shape}")


def normalize_gray(img: np.ndarray, cfg: NormalizeConfig = NormalizeConfig()) -> np.ndarray:
    """uint8 RGB H×W×3 (or grey H×W) -> contrast-normalised uint8 grey H×W."""
    g = _gray(img)
    if g.dtype != np.uint8:
        raise ValueError(f"expected uint8 image, got {g.dtype}")
    mean = float(g.mean()) / 255.0
    if 0.0 < mean < cfg.dark_mean:
        gamma = np.log(cfg.target_mean) / np.log(max(mean, 1e-3))
        lut = (np.clip((np.arange(256) / 255.0) ** gamma, 0, 1) * 255 + 0.5).astype(np.uint8)
        g = cv2.LUT(g, lut)
    clahe = cv2.createCLAHE(clipLimit=cfg.clip_limit, tileGridSize=(cfg.tiles, cfg.tiles))
    return clahe.apply(g)
