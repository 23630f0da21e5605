"""Offline photographic and procedural textures, by key. Textures are uint8 RGB H×W×3, cached.

Photographic sources are the images scikit-image bundles (no download).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import numpy as np

from rephoto.errors import ConfigError


def _gray_to_rgb(g: np.ndarray, tint: tuple[float, float, float]) -> np.ndarray:
    g = g.astype(np.float32)
    return np.clip(g[..., None] * np.asarray(tint, dtype=np.float32), 0, 255).astype(np.uint8)


def _skimage(name: str, tint: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        import skimage.data

        img = getattr(skimage.data, name)()
        if img.ndim == 2:
            return _gray_to_rgb(img, tint)
        return np.ascontiguousarray(img[..., :3])

    return load


_REGISTRY: dict[str, Callable[[], np.ndarray]] = {
    "brick": _skimage("brick", (1.0, 0.72, 0.6)),
    "grass": _skimage("grass", (0.55, 0.85, 0.45)),
    "gravel": _skimage("gravel", (0.9, 0.88, 0.82)),
}


def register(key: str, loader: Callable[[], np.ndarray]) -> None:
    """Add a texture loader under ``key`` (sites may add their own)."""
    _REGISTRY[key] = loader


def texture_keys() -> list[str]:
    return sorted(_REGISTRY)


@cache
def get_texture(key: str) -> np.ndarray:
    """The texture under ``key`` as uint8 RGB H×W×3."""
    try:
        loader = _REGISTRY[key]
    except KeyError:
        raise ConfigError(f"unknown texture {key!r}; known: {', '.join(texture_keys())}") from None
    img = np.ascontiguousarray(loader(), dtype=np.uint8)
    assert img.ndim == 3 and img.shape[2] == 3, key
    return img
