"""The one image reader: every photo the pipeline reads goes through ``read_image_rgb``.

One EXIF policy everywhere: the EXIF Orientation tag is applied (PIL ``ImageOps.exif_transpose``), so
a photo written rotated with a tag reads upright, as a viewer shows it. A file that cannot serve as a
photo raises ``InputFileError`` with one line naming it: missing, empty, undecodable (truncated or
corrupt), smaller than ``MIN_SIDE`` px, or essentially black (the ``DARK_PERCENTILE`` th percentile of
its luminance below ``DARK_LEVEL``; the simulator's night frames sit at 58–134 there, a lens-cap
frame at 0–3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from rephoto.errors import InputFileError

MIN_SIDE = 16  # px: smaller images carry no usable SIFT / flow
DARK_PERCENTILE = 99.0
DARK_LEVEL = 8.0  # luminance (0–255) that the brightest 1 % of pixels must reach
_DECODE_ERRORS = (UnidentifiedImageError, OSError, SyntaxError, ValueError, TypeError, KeyError)


def _decode(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        im.load()  # a truncated file fails here, not later
        upright = ImageOps.exif_transpose(im)
        return np.asarray(upright.convert("RGB"))


def luminance_level(img: np.ndarray, percentile: float = DARK_PERCENTILE) -> float:
    """The ``percentile`` th percentile of the Rec. 601 luminance of a uint8 RGB H×W×3 image (0–255)."""
    sub = img[:: max(1, img.shape[0] // 256), :: max(1, img.shape[1] // 256)].astype(np.float32)
    y = 0.299 * sub[..., 0] + 0.587 * sub[..., 1] + 0.114 * sub[..., 2]
    return float(np.percentile(y, percentile))


def read_image_rgb(path: str | Path) -> np.ndarray:
    """Read an image file fully as uint8 RGB H×W×3, EXIF orientation applied (C-contiguous).

    Raises InputFileError naming the file when it is missing, empty, undecodable, smaller than
    ``MIN_SIDE`` px on a side, or essentially black (``luminance_level`` < ``DARK_LEVEL``).
    """
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"image {p} does not exist or is not a file")
    if p.stat().st_size == 0:
        raise InputFileError(f"image {p} is empty (0 bytes)")
    try:
        arr = _decode(p)
    except _DECODE_ERRORS as e:
        raise InputFileError(f"image {p} could not be decoded as an image ({type(e).__name__}: {e})") from e
    if arr.ndim != 3 or min(arr.shape[:2]) < MIN_SIDE:
        raise InputFileError(f"image {p} is too small: {arr.shape[1]}×{arr.shape[0]} px, need ≥ {MIN_SIDE} px a side")
    level = luminance_level(arr)
    if level < DARK_LEVEL:
        raise InputFileError(
            f"image {p} is too dark to use: its brightest 1 % of pixels reach luminance {level:.1f} of 255 "
            f"(need ≥ {DARK_LEVEL:g}); lens cap or black frame?"
        )
    return np.ascontiguousarray(arr)


def exif_orientation(path: str | Path) -> int:
    """The EXIF Orientation tag of an image file (1, upright, when absent or unreadable)."""
    try:
        with Image.open(path) as im:
            return int(im.getexif().get(0x0112, 1) or 1)
    except _DECODE_ERRORS:
        return 1


def write_upright(src: str | Path, dst: str | Path) -> None:
    """Write ``src``'s pixels rotated upright, as ``read_image_rgb`` sees them, to ``dst`` (for tools that
    read files raw and ignore EXIF, such as COLMAP's importer). Same format; JPEG at quality 95."""
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with Image.open(src) as im:
        upright = ImageOps.exif_transpose(im).convert("RGB")
    options = {"quality": 95} if dst.suffix.lower() in (".jpg", ".jpeg") else {}
    upright.save(dst, **options)
