"""Texture keys: the fixed registry, the procedural families, and the memory and disk caches."""

from __future__ import annotations

import logging
import os
import re
import zlib
from collections.abc import Callable
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from rephoto.errors import ConfigError
from rephoto.sim.textures.ground import asphalt, bark, foliage, grass, gravel, manhole, paint, paving
from rephoto.sim.textures.materials import (
    bricks,
    cardboard,
    concrete,
    deck,
    metal,
    plaster,
    roof,
    rust,
    steel,
    tiles,
    wood,
)
from rephoto.sim.textures.photos import _skimage
from rephoto.sim.textures.signs import door, gauge, hazard, notice, panel, poster, sign, window

log = logging.getLogger(__name__)


_REGISTRY: dict[str, Callable[[], np.ndarray]] = {
    "brick": _skimage("brick", (1.0, 0.72, 0.6)),
    "grass": _skimage("grass", (0.55, 0.85, 0.45)),
    "gravel": _skimage("gravel", (0.9, 0.88, 0.82)),
}


_FAMILIES: dict[str, Callable[[np.random.Generator], np.ndarray]] = {
    f.__name__: f
    for f in (
        concrete, plaster, metal, steel, rust, asphalt, wood, tiles, grass, gravel, paving, bricks, foliage, bark, roof,
        deck, cardboard, poster, sign, gauge, panel, window, door, hazard, paint, manhole, notice,
    )
}  # fmt: skip


def register(key: str, loader: Callable[[], np.ndarray]) -> None:
    """Add a texture loader under ``key`` (sites may add their own)."""
    _REGISTRY[key] = loader


def texture_keys() -> list[str]:
    """The fixed keys (procedural keys ``family:seed`` come on top, see ``texture_families``)."""
    return sorted(_REGISTRY)


def texture_families() -> list[str]:
    """Families usable as ``f"{family}:{seed}"`` keys."""
    return sorted(_FAMILIES)


def key(family: str, seed: int, size: int | None = None) -> str:
    """The procedural texture key for ``family`` drawn with ``seed`` (optionally at size×size pixels)."""
    if family not in _FAMILIES:
        raise ConfigError(f"unknown texture family {family!r}; known: {', '.join(texture_families())}")
    return f"{family}:{int(seed)}" + (f"@{int(size)}" if size else "")


def _procedural(key_: str) -> np.ndarray:
    spec, _, size_s = key_.partition("@")
    family, _, seed_s = spec.partition(":")
    try:
        gen = _FAMILIES[family]
        seed = int(seed_s)
        size = int(size_s) if size_s else None
    except (KeyError, ValueError):
        raise ConfigError(
            f"unknown texture {key_!r}; known: {', '.join(texture_keys())} or family:seed[@size] with family in "
            f"{', '.join(texture_families())}"
        ) from None
    if size is not None and not 32 <= size <= 2048:
        raise ConfigError(f"texture {key_!r}: size {size} outside 32..2048")
    # zlib.crc32 keeps seeds stable across processes (str hash is salted).
    rng = np.random.default_rng([zlib.crc32(family.encode()), seed])
    return gen(rng) if size is None else gen(rng, size)


def cache_dir() -> Path | None:
    """Where generated textures are kept between processes (``$REPHOTO_CACHE_DIR``, else
    ``~/.cache/rephoto``), in a folder named after this package's contents so a change to any
    generator invalidates it. ``REPHOTO_CACHE_DIR=off`` disables the disk cache."""
    root = os.environ.get("REPHOTO_CACHE_DIR", "")
    if root.lower() == "off":
        return None
    base = Path(root) if root else Path.home() / ".cache" / "rephoto"
    return base / "textures" / _generator_version()


@cache
def _generator_version() -> str:
    """A checksum of this package's modules: a change to any generator names a new cache folder."""
    modules = sorted(Path(__file__).parent.glob("*.py"))
    return f"{zlib.crc32(b''.join(p.read_bytes() for p in modules)):08x}"


def _cached_procedural(key: str) -> np.ndarray:
    """A procedural texture, from the disk cache when present (lossless PNG, so bit-identical)."""
    folder = cache_dir()
    safe = re.fullmatch(r"[a-z]+:\d+(@\d+)?", key) is not None
    path = folder / (key.replace(":", "_").replace("@", "_") + ".png") if folder and safe else None
    if path is not None and path.is_file():
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is not None:
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    img = np.ascontiguousarray(_procedural(key), dtype=np.uint8)
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.png")
            if cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                tmp.replace(path)
        except OSError as e:  # a read-only home is fine: generate every time
            log.debug("texture cache not writable (%s): %s", path, e)
    return img


@cache
def get_texture(key: str) -> np.ndarray:
    """The texture under ``key`` as uint8 RGB H×W×3 (a fixed key or ``"family:seed"``)."""
    loader = _REGISTRY.get(key)
    img = loader() if loader is not None else _cached_procedural(key)
    img = np.ascontiguousarray(img, dtype=np.uint8)
    assert img.ndim == 3 and img.shape[2] == 3, key
    img.setflags(write=False)
    return img
