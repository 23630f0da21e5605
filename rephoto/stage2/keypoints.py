"""SIFT keypoints on contrast-normalised images (so night views still yield keypoints)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from rephoto.errors import check_fields
from rephoto.stage2.normalize import NormalizeConfig, normalize_gray


@dataclass(frozen=True, kw_only=True)
class SiftConfig:
    max_keypoints: int = 2000
    contrast_threshold: float = 0.02  # lower than OpenCV's 0.04: normalised night images are flat
    edge_threshold: float = 10.0
    sigma: float = 1.6
    normalize: NormalizeConfig = field(default_factory=NormalizeConfig)

    def __post_init__(self) -> None:
        check_fields(self, {"max_keypoints": self.max_keypoints >= 1, "contrast_threshold": self.contrast_threshold > 0,
                            "edge_threshold": self.edge_threshold > 0, "sigma": self.sigma > 0})


def _sift(cfg: SiftConfig) -> cv2.SIFT:
    return cv2.SIFT_create(
        nfeatures=cfg.max_keypoints,
        contrastThreshold=cfg.contrast_threshold,
        edgeThreshold=cfg.edge_threshold,
        sigma=cfg.sigma,
    )


def detect_and_describe(img: np.ndarray, cfg: SiftConfig = SiftConfig()) -> tuple[np.ndarray, np.ndarray]:
    """uint8 RGB H×W×3 (or grey) -> (N×2 float32 keypoints x, y; N×128 float32 descriptors).

    Keypoints at the same location with different orientations are merged (first kept).
    """
    return describe_normalized(normalize_gray(img, cfg.normalize), cfg)


def describe_normalized(gray: np.ndarray, cfg: SiftConfig = SiftConfig()) -> tuple[np.ndarray, np.ndarray]:
    """``detect_and_describe`` on an image already contrast-normalised (``normalize_gray``)."""
    kps, desc = _sift(cfg).detectAndCompute(gray, None)
    if not kps:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
    pts = np.array([k.pt for k in kps], dtype=np.float32)
    _, keep = np.unique(np.round(pts * 100).astype(np.int64), axis=0, return_index=True)
    keep = np.sort(keep)
    return pts[keep], desc[keep].astype(np.float32)


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """N×128 OpenCV SIFT descriptors -> RootSIFT (L1-normalised, square-rooted: unit L2 norm)."""
    d = np.maximum(np.asarray(descriptors, np.float32), 0)
    return np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-6))


def detect_keypoints(img: np.ndarray, cfg: SiftConfig = SiftConfig()) -> np.ndarray:
    """uint8 RGB H×W×3 (or grey) -> N×2 float32 SIFT keypoint positions (x, y)."""
    gray = normalize_gray(img, cfg.normalize)
    kps = _sift(cfg).detect(gray, None)
    if not kps:
        return np.zeros((0, 2), np.float32)
    pts = np.array([k.pt for k in kps], dtype=np.float32)
    return np.unique(pts, axis=0)
