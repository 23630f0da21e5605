"""Reading images as uint8 RGB H×W×3, with a clear error naming the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rephoto.errors import InputFileError


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as uint8 RGB H×W×3. Raises InputFileError if missing, unreadable or empty."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"image {p} does not exist or is not a file")
    if p.stat().st_size == 0:
        raise InputFileError(f"image {p} is empty (0 bytes)")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise InputFileError(f"image {p} could not be decoded as an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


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
