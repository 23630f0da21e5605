"""Photographic sources: the images scikit-image bundles (no download), whole or as crops."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import cv2
import numpy as np

from rephoto.sim.textures.draw import RGB, _pick


def _gray_to_rgb(g: np.ndarray, tint: RGB) -> np.ndarray:
    g = g.astype(np.float32)
    return np.clip(g[..., None] * np.asarray(tint, dtype=np.float32), 0, 255).astype(np.uint8)


@cache
def _photo(name: str) -> np.ndarray:
    """A scikit-image bundled photo as uint8 RGB (grey ones replicated)."""
    import skimage.data

    img = getattr(skimage.data, name)()
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img[..., :3], dtype=np.uint8)


def _skimage(name: str, tint: RGB = (1.0, 1.0, 1.0)) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        img = _photo(name)
        if tint != (1.0, 1.0, 1.0):
            return _gray_to_rgb(img[..., 0], tint)
        return img

    return load


# Photos usable as poster/sign/window content (all bundled with scikit-image).
_POSTER_PHOTOS = (
    "astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
    "camera", "coins", "moon", "clock", "retina", "cell",
)  # fmt: skip


def _photo_crop(rng: np.random.Generator, h: int, w: int, names: tuple[str, ...] = _POSTER_PHOTOS) -> np.ndarray:
    """A random crop of a bundled photo resized to H×W, float 0..1."""
    src = _photo(str(_pick(rng, names)))
    sh, sw = src.shape[:2]
    aspect = w / h
    ch = int(sh * rng.uniform(0.55, 1.0))
    cw = min(sw, int(ch * aspect))
    ch = min(ch, int(cw / aspect))
    y0, x0 = int(rng.integers(0, sh - ch + 1)), int(rng.integers(0, sw - cw + 1))
    crop = src[y0 : y0 + ch, x0 : x0 + cw]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    return cv2.resize(np.ascontiguousarray(crop), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
