"""Offline photographic and procedural textures, by key. Textures are uint8 RGB H×W×3, cached.

Two kinds of key:

- a fixed key (``"brick"``, ``"grass"``, ``"gravel"``, or one added with ``register``);
- a procedural key ``"family:seed"`` or ``"family:seed@size"`` (``"concrete:12"``, ``"gauge:3@256"``):
  the family's generator drawn with that integer seed (at size×size pixels, else the family's
  default). Every seed gives a different, deterministic image, so each object (or each panel of a
  long wall) gets its own non-repeating surface; such keys need no registration, so a renderer in a
  spawned process resolves them too.

Photographic sources are the images scikit-image bundles (no download). Image row 0 is the top of
the texture as it should appear on an upright surface (v = 0 at the top edge).

The modules: ``keys`` (lookup and caches), ``draw`` (drawing helpers), ``photos``, and the families by
kind: ``materials`` (building materials), ``ground`` (ground and plants), ``signs`` (printed faces, fittings).
"""

from __future__ import annotations

from rephoto.sim.textures.draw import RGB, noise
from rephoto.sim.textures.ground import asphalt, bark, foliage, grass, gravel, manhole, paint, paving
from rephoto.sim.textures.keys import (
    _procedural,
    cache_dir,
    get_texture,
    key,
    register,
    texture_families,
    texture_keys,
)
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
from rephoto.sim.textures.signs import door, gauge, hazard, notice, panel, poster, sign, window

__all__ = [
    "RGB",
    "_procedural",
    "asphalt",
    "bark",
    "bricks",
    "cache_dir",
    "cardboard",
    "concrete",
    "deck",
    "door",
    "foliage",
    "gauge",
    "get_texture",
    "grass",
    "gravel",
    "hazard",
    "key",
    "manhole",
    "metal",
    "noise",
    "notice",
    "paint",
    "panel",
    "paving",
    "plaster",
    "poster",
    "register",
    "roof",
    "rust",
    "sign",
    "steel",
    "texture_families",
    "texture_keys",
    "tiles",
    "window",
    "wood",
]
