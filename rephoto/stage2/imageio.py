"""Reading and writing images as uint8 RGB H×W×3, with a clear error naming the file.

``read_rgb`` is the one reader, ``rephoto.imageio.read_image_rgb`` (EXIF orientation applied; missing,
undecodable, tiny or black files raise InputFileError).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rephoto.errors import InputFileError
from rephoto.imageio import read_image_rgb


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as uint8 RGB H×W×3 (``rephoto.imageio.read_image_rgb``)."""
    return read_image_rgb(path)


def write_rgb(path: str | Path, img: np.ndarray) -> None:
    """Write a uint8 RGB H×W×3 image (format from the suffix)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(np.asarray(img), cv2.COLOR_RGB2BGR)):
        raise InputFileError(f"could not write image {path}")


def check_rgb(img: np.ndarray, name: str) -> np.ndarray:
    """Validate an in-memory image: uint8 H×W×3 with H, W ≥ 8."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 8:
        raise InputFileError(f"{name}: expected a uint8 H×W×3 image of at least 8×8, got {img.dtype} {img.shape}")
    return img
