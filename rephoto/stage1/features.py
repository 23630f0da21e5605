"""Contrast normalization and SIFT features (pycolmap, CPU); ``read_image_rgb`` is re-exported from
``rephoto.imageio`` (the one reader, EXIF orientation applied).

Map images and queries go through the same ``extract`` so their descriptors are comparable. Lighting
robustness comes from CLAHE on the grey image before SIFT (local contrast normalization).

Keypoints follow COLMAP's convention: the top-left pixel's centre is (0.5, 0.5). ``geometry.Intrinsics``
puts pixel centres at integers; ``colmap_camera`` adds the half pixel.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rephoto.errors import InputFileError, check_fields
from rephoto.geometry import Intrinsics
from rephoto.imageio import read_image_rgb as read_image_rgb  # re-exported: the one reader
from rephoto.stage1.colmap import pycolmap

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


@dataclass(frozen=True, kw_only=True)
class FeatureConfig:
    max_num_features: int = 8192
    max_image_size: int = 0  # longest side in pixels for extraction; 0 = full resolution
    estimate_affine_shape: bool = False
    domain_size_pooling: bool = False
    peak_threshold: float = 0.0066667
    first_octave: int = -1
    clahe_clip: float = 2.0  # 0 disables contrast normalization
    clahe_tiles: int = 8
    num_threads: int = 2

    def __post_init__(self) -> None:
        check_fields(self, {"max_num_features": self.max_num_features >= 1, "max_image_size": self.max_image_size >= 0,
                            "peak_threshold": self.peak_threshold >= 0, "clahe_clip": self.clahe_clip >= 0,
                            "clahe_tiles": self.clahe_tiles >= 1})


@dataclass(frozen=True)
class Features:
    """keypoints: N×4 float32 (x, y, scale, orientation), COLMAP pixel convention, full-resolution
    coordinates; descriptors: N×128 uint8 (COLMAP's L1-root SIFT, scaled to bytes)."""

    keypoints: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.keypoints)


def list_images(images_dir: Path) -> list[str]:
    """Sorted image file names directly inside ``images_dir``."""
    d = Path(images_dir)
    if not d.is_dir():
        raise InputFileError(f"{d}: not a folder of images")
    return sorted(p.name for p in d.iterdir() if p.is_file() and p.suffix in IMAGE_SUFFIXES)


def to_gray(image_rgb: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """H×W×3 uint8 RGB -> H×W uint8 grey, contrast-normalized with CLAHE unless disabled."""
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValueError(f"image must be H×W×3 uint8 RGB, got {image_rgb.shape} {image_rgb.dtype}")
    gray = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)
    if config.clahe_clip > 0:
        clahe = cv2.createCLAHE(clipLimit=config.clahe_clip, tileGridSize=(config.clahe_tiles, config.clahe_tiles))
        gray = clahe.apply(gray)
    return gray


_EXTRACTORS: dict[FeatureConfig, pycolmap.FeatureExtractor] = {}
_LOCK = threading.Lock()


def _extractor(config: FeatureConfig) -> pycolmap.FeatureExtractor:
    with _LOCK:
        ex = _EXTRACTORS.get(config)
        if ex is None:
            o = pycolmap.FeatureExtractionOptions()
            o.num_threads = config.num_threads
            o.max_image_size = -1
            o.sift.max_num_features = config.max_num_features
            o.sift.estimate_affine_shape = config.estimate_affine_shape
            o.sift.domain_size_pooling = config.domain_size_pooling
            o.sift.peak_threshold = config.peak_threshold
            o.sift.first_octave = config.first_octave
            ex = pycolmap.FeatureExtractor.create(o, pycolmap.Device.cpu)
            _EXTRACTORS[config] = ex
        return ex


def extract(image_rgb: np.ndarray, config: FeatureConfig | None = None) -> Features:
    """SIFT on an H×W×3 uint8 RGB image (same preprocessing for map and query images)."""
    config = config or FeatureConfig()
    gray = to_gray(image_rgb, config)
    h, w = gray.shape
    scale = 1.0
    if config.max_image_size > 0 and max(h, w) > config.max_image_size:
        scale = config.max_image_size / max(h, w)
        gray = cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    kps, desc = _extractor(config).extract_from_uint8_array(np.ascontiguousarray(gray))
    kp = np.asarray(pycolmap.keypoints_to_matrix(kps), dtype=np.float32).reshape(-1, 4)
    d = np.asarray(desc.data, dtype=np.uint8).reshape(-1, 128)
    if scale != 1.0:
        sx, sy = w / gray.shape[1], h / gray.shape[0]
        kp[:, 0] *= sx
        kp[:, 1] *= sy
        kp[:, 2] *= 0.5 * (sx + sy)
    return Features(np.ascontiguousarray(kp), np.ascontiguousarray(d))


def colmap_camera(K: Intrinsics, camera_id: int = 1) -> pycolmap.Camera:
    """A fixed PINHOLE pycolmap camera from OpenCV-convention intrinsics (adds the half pixel)."""
    return pycolmap.Camera(
        model="PINHOLE",
        width=int(K.width),
        height=int(K.height),
        params=[K.fx, K.fy, K.cx + 0.5, K.cy + 0.5],
        camera_id=camera_id,
    )


def intrinsics_from_colmap(camera: pycolmap.Camera) -> Intrinsics:
    """OpenCV-convention pinhole intrinsics of a pycolmap camera (distortion, if any, ignored)."""
    K = np.asarray(camera.calibration_matrix())
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) - 0.5, float(K[1, 2]) - 0.5,
                      int(camera.width), int(camera.height))


def unit_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """N×128 uint8 COLMAP descriptors -> N×128 float32 unit vectors (already L1-root in COLMAP)."""
    d = descriptors.astype(np.float32)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(n, 1e-6)


def set_colmap_verbosity(verbose: bool) -> None:
    """COLMAP logs every step at INFO on stderr; keep warnings and errors unless ``verbose``."""
    from rephoto.stage1.colmap import pycolmap

    pycolmap.logging.minloglevel = pycolmap.logging.INFO if verbose else pycolmap.logging.WARNING
