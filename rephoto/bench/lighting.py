"""Fixed synthetic lighting changes for the real-photo suites of `rephoto bench align`.

Each kind is one deterministic recipe (only its noise, shadow edge and lamp position are drawn from
``rng``), so a row of the table always means the same change. They are deliberately not the
training augmentations (``stage2.kadfp.augment``, ``sensor``): those are random mixtures.

- ``none``: the photo itself.
- ``exposure``: darker by a stop and a half with gamma 1.5 and a warm cast.
- ``overcast``: diffuse light: low contrast, lifted shadows, a cool cast.
- ``shadow``: a cast shadow over part of the view (a soft-edged half-plane, 40 % light, bluish).
- ``white_balance``: the camera balanced for daylight under 3200 K light (red up, blue down).
- ``dusk``: dim (about 30 % of the light), warm, with more sensor noise.
- ``night``: dark, tinted, lit by one local lamp, heavy noise.

At other strengths (``STRENGTHS``, the ``real_warps`` suite): ``shadow_soft`` and ``shadow_deep`` (60 % and
20 % of the light in the shadow), ``white_balance_4000k`` and ``white_balance_2500k`` (a daylight balance
under milder and warmer light than ``white_balance``'s 3200 K).
"""

from __future__ import annotations

import numpy as np

from rephoto.errors import ConfigError

LIGHTINGS = ("none", "exposure", "overcast", "shadow", "white_balance", "dusk", "night")
STRENGTHS = ("shadow_soft", "shadow_deep", "white_balance_4000k", "white_balance_2500k")
SHADOW_LIGHT = {"shadow_soft": 0.6, "shadow": 0.4, "shadow_deep": 0.2}  # light left in the shadow
# Channel gains of a daylight white balance under warmer light (red, green, blue), 0.95 overall.
WHITE_BALANCE_GAINS = {"white_balance_4000k": (1.12, 1.0, 0.82), "white_balance": (1.25, 1.0, 0.68),
                       "white_balance_2500k": (1.42, 1.0, 0.52)}


def _shadow_mask(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """1 in the lit part, 0 in the shadow: a half-plane through a random point, a 3 % soft edge."""
    angle = rng.uniform(0.0, 2 * np.pi)
    cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    d = (xs - cx) * np.cos(angle) + (ys - cy) * np.sin(angle)
    return np.clip(0.5 + d / (0.06 * max(h, w)), 0.0, 1.0)


def _lamp(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    cx, cy = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return 1.0 / (1.0 + ((xs - cx) ** 2 + (ys - cy) ** 2) / (0.3 * max(h, w)) ** 2)


def _apply(x: np.ndarray, kind: str, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """The relit float image in [0, 1] and the std of the sensor noise to add."""
    h, w = x.shape[:2]
    if kind == "exposure":
        return (x**1.5) * 0.65 * np.array([1.1, 1.0, 0.85], np.float32), 0.01
    if kind == "overcast":
        return (0.18 + 0.55 * x**0.9) * np.array([0.95, 1.0, 1.08], np.float32), 0.008
    if kind in SHADOW_LIGHT:
        lit = _shadow_mask(h, w, rng)[..., None]
        shade = SHADOW_LIGHT[kind] * np.array([0.85, 0.95, 1.15], np.float32)
        return x * (lit + (1.0 - lit) * shade), 0.01
    if kind in WHITE_BALANCE_GAINS:
        return x * 0.95 * np.array(WHITE_BALANCE_GAINS[kind], np.float32), 0.008
    if kind == "dusk":
        return (x**1.2) * 0.3 * np.array([1.15, 0.95, 0.75], np.float32) + 0.01, 0.015
    if kind == "night":
        lamp = _lamp(h, w, rng)
        return (x**1.4) * (0.06 + 0.3 * lamp)[..., None] * np.array([1.2, 0.95, 0.7], np.float32) + 0.015, 0.02
    raise ConfigError(f"AlignBenchConfig.real_lightings: unknown kind {kind!r}; choose from "
                      f"{LIGHTINGS + STRENGTHS}")


def relight(img: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """``img`` (uint8 H×W×3) under the lighting ``kind`` (one of ``LIGHTINGS``), uint8 H×W×3."""
    if kind == "none":
        return img.copy()
    x, noise = _apply(img.astype(np.float32) / 255.0, kind, rng)
    x = x + rng.normal(0.0, noise, x.shape).astype(np.float32)
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
