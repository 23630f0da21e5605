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
"""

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

RGB = tuple[float, float, float]
log = logging.getLogger(__name__)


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


_REGISTRY: dict[str, Callable[[], np.ndarray]] = {
    "brick": _skimage("brick", (1.0, 0.72, 0.6)),
    "grass": _skimage("grass", (0.55, 0.85, 0.45)),
    "gravel": _skimage("gravel", (0.9, 0.88, 0.82)),
}

# Photos usable as poster/sign/window content (all bundled with scikit-image).
_POSTER_PHOTOS = (
    "astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
    "camera", "coins", "moon", "clock", "retina", "cell",
)  # fmt: skip


# ---- drawing helpers (float32 images in 0..1) ---------------------------------------------------


def noise(rng: np.random.Generator, h: int, w: int, cell_px: float, octaves: int = 4, gain: float = 0.5) -> np.ndarray:
    """Fractal value noise H×W float32, zero mean, unit std; ``cell_px`` is the coarsest feature size."""
    out = np.zeros((h, w), np.float32)
    amp = 1.0
    for o in range(octaves):
        cell = max(cell_px / 2**o, 1.0)
        gh, gw = int(np.ceil(h / cell)) + 1, int(np.ceil(w / cell)) + 1
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        # bicubic upsampling straight to h×w: one grid cell spans about ``cell`` pixels
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        amp *= gain
    out -= out.mean()
    return out / (out.std() + 1e-6)


def _rgb(h: int, w: int, color: RGB) -> np.ndarray:
    return np.broadcast_to(np.asarray(color, np.float32), (h, w, 3)).copy()


def _mul(img: np.ndarray, m: np.ndarray) -> np.ndarray:
    return img * m[..., None]


def _blend(img: np.ndarray, color: RGB | np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``img`` moved toward ``color`` by ``alpha`` (H×W, clipped to 0..1); updates ``img`` in place."""
    d = np.asarray(color, np.float32) - img
    d *= np.clip(alpha, 0, 1)[..., None]
    img += d
    return img


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8))


def _jitter(rng: np.random.Generator, color: RGB, amount: float = 0.06) -> RGB:
    c = np.clip(np.asarray(color) * (1 + rng.uniform(-amount, amount)) + rng.uniform(-amount, amount, 3) * 0.5, 0, 1)
    return tuple(float(x) for x in c)


def _pick(rng: np.random.Generator, options: tuple | list):
    return options[int(rng.integers(len(options)))]


def _stains(rng: np.random.Generator, h: int, w: int, n: int, max_r: float) -> np.ndarray:
    """Soft irregular blotches, H×W in 0..1."""
    m = np.zeros((h, w), np.float32)
    for _ in range(n):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        r = rng.uniform(0.2, 1.0) * max_r
        cv2.ellipse(
            m,
            (int(cx), int(cy)),
            (int(r), int(r * rng.uniform(0.4, 1.0))),
            float(rng.uniform(0, 180)),
            0,
            360,
            float(rng.uniform(0.3, 1.0)),
            -1,
        )
    k = int(max_r / 2) * 2 + 1
    m = cv2.GaussianBlur(m, (k, k), 0)
    return np.clip(m * (0.6 + 0.4 * noise(rng, h, w, max_r / 2, 3)), 0, 1)


def _streaks(rng: np.random.Generator, h: int, w: int, n: int) -> np.ndarray:
    """Vertical drip streaks running down from the top part, H×W in 0..1."""
    m = np.zeros((h, w), np.float32)
    for _ in range(n):
        x = int(rng.uniform(0, w))
        y0 = int(rng.uniform(0, h * 0.5))
        y1 = int(y0 + rng.uniform(0.1, 0.6) * h)
        cv2.line(m, (x, y0), (x + int(rng.normal(0, 4)), y1), float(rng.uniform(0.2, 0.7)), int(rng.integers(1, 6)))
    return cv2.GaussianBlur(m, (0, 0), 2.0)


def _scratches(img: np.ndarray, rng: np.random.Generator, n: int, color: RGB, max_len: float) -> np.ndarray:
    h, w = img.shape[:2]
    m = np.zeros((h, w), np.float32)
    for _ in range(n):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        a = rng.uniform(0, np.pi)
        length = rng.uniform(0.1, 1.0) * max_len
        pts = [(int(x), int(y))]
        for _ in range(3):
            a += rng.normal(0, 0.15)
            x, y = x + np.cos(a) * length / 3, y + np.sin(a) * length / 3
            pts.append((int(x), int(y)))
        cv2.polylines(m, [np.array(pts, np.int32)], False, float(rng.uniform(0.4, 1.0)), 1)
    return _blend(img, color, m)


def _cracks(rng: np.random.Generator, h: int, w: int, n: int, step: float) -> np.ndarray:
    """Branching dark crack lines, H×W in 0..1."""
    m = np.zeros((h, w), np.float32)
    for _ in range(n):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        a = rng.uniform(0, 2 * np.pi)
        stack = [(x, y, a, int(rng.integers(15, 50)))]
        while stack:
            x, y, a, k = stack.pop()
            for _ in range(k):
                a += rng.normal(0, 0.35)
                nx, ny = x + np.cos(a) * step, y + np.sin(a) * step
                cv2.line(m, (int(x), int(y)), (int(nx), int(ny)), 1.0, int(rng.integers(1, 3)))
                x, y = nx, ny
                if rng.random() < 0.04 and len(stack) < 6:
                    stack.append((x, y, a + rng.choice([-1, 1]) * rng.uniform(0.5, 1.2), k // 2))
    return m


def _text(
    img: np.ndarray,
    text: str,
    org: tuple[int, int],
    scale: float,
    color: RGB,
    thick: int = 2,
    font: int = cv2.FONT_HERSHEY_SIMPLEX,
) -> None:
    """Anti-aliased text on a float image, in place (OpenCV draws text on uint8 only)."""
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    h, w = img.shape[:2]
    x0, y0 = max(org[0] - thick, 0), max(org[1] - th - thick, 0)
    x1, y1 = min(org[0] + tw + thick, w), min(org[1] + base + thick, h)
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.putText(mask, text, (org[0] - x0, org[1] - y0), font, scale, 255, thick, cv2.LINE_AA)
    img[y0:y1, x0:x1] = _blend(img[y0:y1, x0:x1], color, mask.astype(np.float32) / 255.0)


def _text_fit(
    img: np.ndarray,
    text: str,
    box: tuple[int, int, int, int],
    color: RGB,
    thick: int = 2,
    font: int = cv2.FONT_HERSHEY_SIMPLEX,
) -> None:
    """Write ``text`` centred in box (x0, y0, x1, y1), as large as fits."""
    x0, y0, x1, y1 = box
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, thick)
    scale = min((x1 - x0) / max(tw, 1), (y1 - y0) / max(th, 1)) * 0.9
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    _text(img, text, (int((x0 + x1 - tw) / 2), int((y0 + y1 + th) / 2)), scale, color, thick, font)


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


_WORDS = (
    "PUMP", "VALVE", "LINE", "WATER", "AIR", "GAS", "STEAM", "RETURN", "SUPPLY", "MAIN", "ZONE", "BAY",
    "SECTOR", "DRAIN", "FEED", "COOLANT", "OIL", "BOILER", "UNIT", "PANEL", "DOCK", "STORE", "HALL",
    "NORTH", "SOUTH", "EAST", "WEST", "LEVEL", "SERVICE", "SAFETY", "CHECK", "DAILY", "FILTER",
)  # fmt: skip


def _label(rng: np.random.Generator) -> str:
    return (
        f"{_pick(rng, _WORDS)} {_pick(rng, _WORDS)[:4]}-{int(rng.integers(1, 99)):02d}{chr(65 + int(rng.integers(26)))}"
    )


# ---- procedural families --------------------------------------------------------------------------


def _pits(img: np.ndarray, rng: np.random.Generator, n: int, r_px: tuple[int, int], depth: float = 0.5) -> np.ndarray:
    """Small dark pits (bug holes, pores) with a light lower rim, n of radius r_px[0]..r_px[1]."""
    h, w = img.shape[:2]
    m = np.zeros((h, w), np.float32)
    rim = np.zeros((h, w), np.float32)
    xs, ys = rng.integers(0, w, n), rng.integers(0, h, n)
    rs = rng.integers(r_px[0], r_px[1] + 1, n)
    for x, y, r in zip(xs, ys, rs, strict=True):
        cv2.circle(rim, (int(x), int(y) + 1), int(r), 1.0, -1)
        cv2.circle(m, (int(x), int(y)), int(r), float(rng.uniform(0.5, 1.0)), -1)
    m = cv2.GaussianBlur(m, (0, 0), 0.8)
    rim = cv2.GaussianBlur(np.clip(rim - m, 0, 1), (0, 0), 0.8)
    return _mul(img, (1 - depth * m) * (1 + 0.25 * rim))


def concrete(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Cast concrete: mottling, aggregate, bug holes, stains, drips and formwork tie holes."""
    h = w = size
    base = rng.uniform(0.5, 0.66)
    tone = _jitter(rng, (base, base * 0.98, base * 0.94), 0.04)
    img = _rgb(h, w, tone)
    img = _mul(img, 1 + 0.12 * noise(rng, h, w, size / 3, 6, 0.6))
    img = _mul(img, 1 + 0.10 * noise(rng, h, w, 24, 3, 0.7))
    img = _mul(img, 1 + 0.07 * noise(rng, h, w, 3, 1))
    img = _pits(img, rng, size * size // 1000, (1, 3), 0.6)
    img = _blend(img, (0.32, 0.3, 0.27), 0.55 * _stains(rng, h, w, int(rng.integers(3, 9)), size / 8))
    img = _blend(img, (0.28, 0.27, 0.25), 0.6 * _streaks(rng, h, w, int(rng.integers(10, 40))))
    if rng.random() < 0.7:  # formwork tie holes and panel seams
        pitch = int(size / rng.integers(3, 6))
        off = int(rng.integers(pitch // 4, pitch // 2))
        for y in range(off, h, pitch):
            cv2.line(img, (0, y + pitch // 2), (w, y + pitch // 2), (0.4, 0.39, 0.37), 2)
            for x in range(off, w, pitch):
                cv2.circle(img, (x, y), int(size / 120) + 2, (0.22, 0.21, 0.2), -1, cv2.LINE_AA)
    img = _blend(img, (0.18, 0.17, 0.16), 0.8 * _cracks(rng, h, w, int(rng.integers(0, 3)), size / 100))
    return _to_u8(img)


_PAINTS = (
    (0.72, 0.7, 0.62), (0.6, 0.64, 0.68), (0.74, 0.66, 0.5), (0.5, 0.6, 0.52), (0.78, 0.76, 0.72),
    (0.64, 0.54, 0.45), (0.45, 0.52, 0.62),
)  # fmt: skip


def plaster(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A painted rendered wall (neutral off-white: colour it with the material tint): orange-peel finish,
    repaint patches, scuffs, dirt near the bottom, fixings, hairline cracks."""
    h = w = size
    img = _rgb(h, w, _jitter(rng, (0.76, 0.75, 0.72), 0.03))
    img = _mul(img, 1 + 0.06 * noise(rng, h, w, size / 4, 6, 0.65))
    img = _mul(img, 1 + 0.09 * noise(rng, h, w, 12, 3, 0.6))
    img = _pits(img, rng, size * size // 1500, (1, 3), 0.35)
    for _ in range(int(rng.integers(4, 12))):  # repaint patches
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        pw, ph = rng.integers(size // 20, size // 5, 2)
        c = _jitter(rng, tuple(img[min(y0, h - 1), min(x0, w - 1)]), 0.08)
        cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + pw), int(y0 + ph)), c, -1)
    grime = np.linspace(0, 1, h, dtype=np.float32)[:, None] ** 4 * np.ones((1, w), np.float32)
    img = _blend(img, (0.3, 0.28, 0.25), 0.4 * grime * (0.7 + 0.3 * noise(rng, h, w, size / 10, 3)))
    img = _blend(img, (0.35, 0.33, 0.3), 0.5 * _stains(rng, h, w, int(rng.integers(3, 8)), size / 10))
    img = _scratches(img, rng, int(rng.integers(80, 200)), (0.35, 0.33, 0.3), size / 15)
    for _ in range(int(rng.integers(10, 40))):  # screw holes, plugs, small marks
        cv2.circle(img, (int(rng.integers(w)), int(rng.integers(h))), int(rng.integers(2, 6)), (0.3, 0.3, 0.3), -1)
    img = _blend(img, (0.25, 0.24, 0.22), 0.7 * _cracks(rng, h, w, int(rng.integers(1, 4)), size / 120))
    return _to_u8(img)


_METAL_COLORS = (
    (0.2, 0.42, 0.25), (0.16, 0.3, 0.55), (0.55, 0.56, 0.57), (0.85, 0.65, 0.1), (0.7, 0.15, 0.12),
    (0.9, 0.45, 0.1), (0.3, 0.32, 0.35), (0.8, 0.8, 0.76),
)  # fmt: skip


def metal(rng: np.random.Generator, size: int = 256, color: RGB | None = None) -> np.ndarray:
    """Painted steel: brushed finish, scratches, chipped paint with rust, grime, bolts and seams."""
    h = w = size
    img = _rgb(h, w, _jitter(rng, color or _pick(rng, _METAL_COLORS)))
    brushed = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigmaX=12, sigmaY=0.6)
    img = _mul(img, 1 + 0.4 * brushed + 0.07 * noise(rng, h, w, size / 4, 5))
    chips = np.clip(noise(rng, h, w, size / 10, 4) - 1.8, 0, 1) * 3
    img = _blend(img, (0.45, 0.25, 0.12), chips * (0.8 + 0.2 * noise(rng, h, w, 4, 2)))
    img = _scratches(img, rng, int(rng.integers(60, 200)), (0.75, 0.75, 0.72), size / 6)
    img = _blend(img, (0.2, 0.18, 0.15), 0.5 * _stains(rng, h, w, int(rng.integers(2, 6)), size / 8))
    img = _blend(img, (0.35, 0.2, 0.1), 0.6 * _streaks(rng, h, w, int(rng.integers(5, 20))))
    if rng.random() < 0.6:  # seams with bolt rows
        for _ in range(int(rng.integers(1, 3))):
            horizontal = rng.random() < 0.5
            p = int(rng.integers(size // 8, size - size // 8))
            a, b = ((0, p), (w, p)) if horizontal else ((p, 0), (p, h))
            cv2.line(img, a, b, (0.15, 0.15, 0.15), 2)
            for q in np.cumsum(rng.integers(25, 70, size // 25)):
                if q >= size:
                    break
                c = (int(q), p + 8) if horizontal else (p + 8, int(q))
                cv2.circle(img, c, 4, (0.6, 0.6, 0.6), -1, cv2.LINE_AA)
                cv2.circle(img, c, 4, (0.1, 0.1, 0.1), 1, cv2.LINE_AA)
    return _to_u8(img)


def steel(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Neutral light-grey painted steel (colour it with the material tint); otherwise like ``metal``."""
    return metal(rng, size, color=(0.72, 0.72, 0.7))


def rust(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    h = w = size
    n = noise(rng, h, w, size / 6, 6, 0.6)
    img = _rgb(h, w, (0.45, 0.24, 0.1))
    img = _blend(img, (0.7, 0.38, 0.14), np.clip(n * 0.5 + 0.5, 0, 1))
    img = _blend(img, (0.2, 0.12, 0.07), np.clip(noise(rng, h, w, 8, 3) - 1.0, 0, 1))
    img = _mul(img, 1 + 0.15 * noise(rng, h, w, 2, 2))
    return _to_u8(img)


def asphalt(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Asphalt: aggregate speckle, cracks, patch repairs and oil stains."""
    h = w = size
    img = _rgb(h, w, _jitter(rng, (0.25, 0.25, 0.26), 0.04))
    img = _mul(img, 1 + 0.12 * noise(rng, h, w, size / 4, 5))
    speck = rng.random((h, w)).astype(np.float32)
    img = _mul(img, 1 + 0.6 * (speck > 0.93) - 0.35 * (speck < 0.05))
    img = _mul(img, 1 + 0.12 * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 1.2))
    n = size * size // 250  # exposed aggregate: stones of varied size and tone
    stones = np.zeros((h, w), np.float32)
    for x, y, r, v in zip(
        rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(1, 4, n), rng.uniform(-1, 1, n), strict=True
    ):
        cv2.ellipse(stones, (int(x), int(y)), (int(r), max(1, int(r) - 1)), float(x % 180), 0, 360, float(v), -1)
    img = _mul(img, 1 + 0.45 * stones)
    for _ in range(int(rng.integers(1, 4))):  # patch repairs
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        pw, ph = rng.integers(size // 10, size // 3, 2)
        patch = np.zeros((h, w), np.float32)
        cv2.rectangle(patch, (int(x0), int(y0)), (int(x0 + pw), int(y0 + ph)), 1.0, -1)
        img = _mul(img, 1 - 0.3 * patch)
        cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + pw), int(y0 + ph)), (0.12, 0.12, 0.12), 2)
    img = _blend(img, (0.08, 0.08, 0.09), 0.6 * _stains(rng, h, w, int(rng.integers(2, 7)), size / 12))
    img = _blend(img, (0.06, 0.06, 0.06), 0.9 * _cracks(rng, h, w, int(rng.integers(2, 6)), size / 80))
    return _to_u8(img)


def wood(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Planks with grain, knots and joints (planks run along u)."""
    h = w = size
    img = np.zeros((h, w, 3), np.float32)
    y = 0
    while y < h:
        ph = int(rng.integers(size // 10, size // 5))
        yy = np.mgrid[0:ph, 0:w][0].astype(np.float32)
        warp = 6 * noise(rng, ph, w, size / 3, 3)
        grain = np.sin((yy + warp) * rng.uniform(0.5, 1.2) + noise(rng, ph, w, 40, 2))
        base = _jitter(rng, (0.6, 0.42, 0.25), 0.12)
        plank = _rgb(ph, w, base) * (1 + 0.12 * grain[..., None])
        for _ in range(int(rng.integers(0, 3))):  # knots
            cv2.ellipse(
                plank,
                (int(rng.integers(w)), int(rng.integers(ph))),
                (int(rng.integers(5, 14)), 4),
                0,
                0,
                360,
                (0.3, 0.2, 0.1),
                -1,
                cv2.LINE_AA,
            )
        img[y : y + ph] = plank[: h - y]
        y += ph
        if y < h:
            img[y : y + 2] = 0.15
            y += 2
    img = _blend(img, (0.2, 0.15, 0.1), 0.4 * _stains(rng, h, w, 4, size / 8))
    return _to_u8(img)


def tiles(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Floor tiles with grout, per-tile colour, wear and dirt."""
    h = w = size
    n = int(rng.integers(6, 12))
    pitch = size / n
    base = _jitter(rng, _pick(rng, ((0.75, 0.74, 0.7), (0.6, 0.55, 0.5), (0.55, 0.6, 0.62))), 0.05)
    img = _rgb(h, w, (0.4, 0.39, 0.37))
    for i in range(n):
        for j in range(n):
            c = _jitter(rng, base, 0.05)
            cv2.rectangle(
                img,
                (int(j * pitch + 2), int(i * pitch + 2)),
                (int((j + 1) * pitch - 3), int((i + 1) * pitch - 3)),
                c,
                -1,
            )
    img = _mul(img, 1 + 0.08 * noise(rng, h, w, pitch, 5))
    img = _blend(img, (0.3, 0.28, 0.25), 0.5 * _stains(rng, h, w, 8, size / 10))
    img = _scratches(img, rng, 150, (0.45, 0.44, 0.42), size / 10)
    img = _blend(img, (0.2, 0.2, 0.2), 0.8 * _cracks(rng, h, w, 1, size / 100))
    return _to_u8(img)


def _strokes(
    img: np.ndarray, xs: np.ndarray, ys: np.ndarray, ang: np.ndarray, length: np.ndarray, colors: np.ndarray
) -> None:
    """Draw N one-pixel strokes (blades, twigs) in place, vectorised: start points, angles, lengths, N×3 colours."""
    h, w = img.shape[:2]
    steps = int(np.ceil(length.max()))
    dx, dy = np.cos(ang), np.sin(ang)
    for k in range(steps):
        keep = k <= length
        x = (xs[keep] + k * dx[keep]).astype(np.int64) % w
        y = (ys[keep] + k * dy[keep]).astype(np.int64) % h
        img[y, x] = colors[keep] * (0.75 + 0.35 * k / steps)  # blades lighten toward the tip


def grass(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Lawn seen from above: soil, blades of varied green (denser where lush), clover, small flowers."""
    h = w = size
    img = _rgb(h, w, (0.28, 0.24, 0.14))
    img = _mul(img, 1 + 0.2 * noise(rng, h, w, size / 8, 4))
    lush = 0.5 + 0.5 * np.clip(noise(rng, h, w, size / 3, 3), -1, 1)
    n = size * size // 8
    xs, ys = rng.uniform(0, w, n), rng.uniform(0, h, n)
    keep = rng.random(n) < 0.35 + 0.65 * lush[ys.astype(int), xs.astype(int)]
    xs, ys = xs[keep], ys[keep]
    m = len(xs)
    greens = np.stack([rng.uniform(0.15, 0.45, m), rng.uniform(0.35, 0.65, m), rng.uniform(0.08, 0.22, m)], 1)
    greens *= rng.uniform(0.75, 1.25, (m, 1))
    _strokes(img, xs, ys, rng.uniform(0, 2 * np.pi, m), rng.uniform(3, 9, m), greens.astype(np.float32))
    for _ in range(int(rng.integers(20, 60))):  # clover and weeds
        cv2.circle(
            img,
            (int(rng.integers(w)), int(rng.integers(h))),
            int(rng.integers(2, 6)),
            _jitter(rng, (0.25, 0.5, 0.18), 0.1),
            -1,
            cv2.LINE_AA,
        )
    for _ in range(int(rng.integers(5, 20))):  # small flowers
        cv2.circle(
            img, (int(rng.integers(w)), int(rng.integers(h))), 2, _pick(rng, ((0.95, 0.95, 0.9), (0.95, 0.85, 0.2))), -1
        )
    return _to_u8(img)


def gravel(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Loose gravel: many pebbles of varied grey/beige tones with shading."""
    h = w = size
    img = _rgb(h, w, (0.35, 0.33, 0.3))
    n = size * size // 60
    for _ in range(n):
        c = _jitter(rng, _pick(rng, ((0.62, 0.6, 0.56), (0.5, 0.48, 0.45), (0.7, 0.66, 0.58), (0.42, 0.4, 0.4))), 0.1)
        x, y = int(rng.integers(w)), int(rng.integers(h))
        a, b = int(rng.integers(2, 7)), int(rng.integers(2, 6))
        ang = float(rng.uniform(0, 180))
        cv2.ellipse(img, (x, y), (a + 1, b + 1), ang, 0, 360, (0.15, 0.14, 0.13), -1, cv2.LINE_AA)
        cv2.ellipse(img, (x, y), (a, b), ang, 0, 360, c, -1, cv2.LINE_AA)
        cv2.circle(img, (x - a // 3, y - b // 3), max(1, b // 3), tuple(min(1.0, v * 1.25) for v in c), -1)
    return _to_u8(img)


def paving(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Concrete block paving in running bond, per-block tone, moss in joints, stains."""
    h = w = size
    bw, bh = int(rng.integers(size // 12, size // 8)), int(rng.integers(size // 24, size // 16))
    base = _jitter(rng, _pick(rng, ((0.62, 0.58, 0.52), (0.55, 0.4, 0.33), (0.58, 0.58, 0.58))), 0.05)
    img = _rgb(h, w, (0.25, 0.27, 0.2))
    for r, y in enumerate(range(0, h, bh)):
        off = (r % 2) * bw // 2
        for x in range(-off, w, bw):
            c = _jitter(rng, base, 0.04)
            cv2.rectangle(img, (x + 2, y + 2), (x + bw - 2, y + bh - 2), c, -1)
    img = _mul(img, 1 + 0.1 * noise(rng, h, w, bw / 2, 5))
    img = _blend(img, (0.2, 0.2, 0.18), 0.5 * _stains(rng, h, w, 10, size / 14))
    return _to_u8(img)


def bricks(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Brickwork: per-brick colour and grain, mortar joints, pits, efflorescence and streaks."""
    h = w = size
    bw = int(rng.integers(size // 10, size // 7))
    bh = bw // 3
    grain = noise(rng, h, w, 6, 2, 0.6)
    base = _jitter(rng, _pick(rng, ((0.62, 0.3, 0.22), (0.55, 0.35, 0.28), (0.7, 0.5, 0.35), (0.45, 0.25, 0.2))), 0.04)
    img = _rgb(h, w, _jitter(rng, (0.68, 0.65, 0.6), 0.05))
    for r, y in enumerate(range(0, h, bh)):
        off = (r % 2) * bw // 2
        for x in range(-off, w, bw):
            cv2.rectangle(img, (x + 3, y + 3), (x + bw - 3, y + bh - 3), _jitter(rng, base, 0.12), -1)
    img = _mul(img, 1 + 0.1 * grain + 0.08 * noise(rng, h, w, size / 6, 4))
    img = _pits(img, rng, size * size // 2500, (1, 2), 0.4)
    img = _blend(img, (0.85, 0.85, 0.8), 0.4 * _stains(rng, h, w, 5, size / 10))
    img = _blend(img, (0.2, 0.18, 0.16), 0.5 * _streaks(rng, h, w, 20))
    return _to_u8(img)


def foliage(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Hedge or tree crown: dense overlapping leaves with dark gaps (vectorised leaf stamps)."""
    h = w = size
    img = _rgb(h, w, (0.06, 0.1, 0.04))
    hue = np.asarray(_jitter(rng, (0.22, 0.42, 0.14), 0.15), np.float32)
    yy, xx = np.mgrid[-4:5, -4:5]
    for _ in range(6):  # leaf orientations
        a = rng.uniform(0, np.pi)
        u, v = xx * np.cos(a) + yy * np.sin(a), -xx * np.sin(a) + yy * np.cos(a)
        oy, ox = np.nonzero((u / 4.0) ** 2 + (v / 2.0) ** 2 <= 1.0)
        n = size * size // 150
        cx, cy = rng.integers(0, w, n), rng.integers(0, h, n)
        cols = hue * rng.uniform(0.5, 1.5, (n, 1)).astype(np.float32)
        shade = 1.0 + 0.25 * (yy[oy, ox] / 4.0)  # leaves darker at their lower edge
        for dy, dx, sh in zip(oy - 4, ox - 4, shade, strict=True):
            img[(cy + dy) % h, (cx + dx) % w] = cols * sh
    img = _mul(img, 1 + 0.25 * noise(rng, h, w, size / 6, 3))
    return _to_u8(img)


def bark(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    h = w = size
    n = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigmaX=1.5, sigmaY=10)
    img = _mul(_rgb(h, w, _jitter(rng, (0.35, 0.28, 0.2))), 1 + 0.5 * n / (n.std() + 1e-6) * 0.5)
    return _to_u8(img)


def roof(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Flat roof membrane with seams, patches and puddle stains."""
    h = w = size
    img = _rgb(h, w, _jitter(rng, (0.4, 0.4, 0.42)))
    img = _mul(img, 1 + 0.1 * noise(rng, h, w, size / 4, 5) + 0.06 * noise(rng, h, w, 3, 2))
    for y in range(int(rng.integers(10, 60)), h, int(rng.integers(80, 140))):
        cv2.line(img, (0, y), (w, y), (0.3, 0.3, 0.32), 3)
    img = _blend(img, (0.22, 0.22, 0.24), 0.5 * _stains(rng, h, w, 6, size / 8))
    ballast = np.clip(noise(rng, h, w, size / 5, 4) - 0.3, 0, 1)
    stones = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 1.0) * 2.0
    img = _blend(img, (0.55, 0.53, 0.5), ballast)
    img = _mul(img, 1 + 0.25 * ballast * stones)
    img = _blend(img, (0.45, 0.5, 0.25), 0.6 * _stains(rng, h, w, 8, size / 30))
    img = _pits(img, rng, size * size // 2000, (1, 3), 0.4)
    return _to_u8(img)


def deck(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Ceiling: corrugated steel deck (ribs along u) with joists' shadows and grime."""
    h = w = size
    y = np.arange(h, dtype=np.float32)[:, None]
    ribs = 0.85 + 0.15 * np.sign(np.sin(y * 2 * np.pi / rng.uniform(20, 40)))
    img = _mul(_rgb(h, w, _jitter(rng, (0.7, 0.72, 0.72))), ribs * np.ones((1, w), np.float32))
    img = _mul(img, 1 + 0.08 * noise(rng, h, w, size / 4, 5))
    img = _blend(img, (0.35, 0.33, 0.3), 0.5 * _stains(rng, h, w, 8, size / 8))
    return _to_u8(img)


def cardboard(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A shipping box side: kraft board, tape, printed label and arrows."""
    h = w = size
    img = _rgb(h, w, _jitter(rng, (0.66, 0.5, 0.32), 0.08))
    img = _mul(img, 1 + 0.06 * noise(rng, h, w, size / 4, 5))
    ty = int(rng.integers(h // 3, 2 * h // 3))
    cv2.rectangle(img, (0, ty - 12), (w, ty + 12), _jitter(rng, (0.75, 0.62, 0.42)), -1)
    x0, y0 = int(rng.integers(10, w // 2)), int(rng.integers(10, h // 3))
    cv2.rectangle(img, (x0, y0), (x0 + w // 2 - 10, y0 + h // 5), (0.95, 0.95, 0.92), -1)
    _text(img, _label(rng), (x0 + 4, y0 + h // 10), 0.32, (0.1, 0.1, 0.1), 1)
    for k in range(12):  # barcode
        xb = x0 + 6 + k * 8 + int(rng.integers(0, 3))
        cv2.line(img, (xb, y0 + h // 8), (xb, y0 + h // 5 - 4), (0.05, 0.05, 0.05), int(rng.integers(1, 4)))
    ax, ay = int(rng.integers(w // 2, w - 40)), int(rng.integers(2 * h // 3, h - 30))
    cv2.arrowedLine(img, (ax, ay + 25), (ax, ay), (0.15, 0.1, 0.08), 4, tipLength=0.4)
    cv2.arrowedLine(img, (ax + 20, ay + 25), (ax + 20, ay), (0.15, 0.1, 0.08), 4, tipLength=0.4)
    _text(img, f"{int(rng.integers(1000, 99999))}", (10, h - 12), 0.7, (0.15, 0.1, 0.08), 2)
    return _to_u8(img)


def poster(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A wall poster (portrait 3:4 mapped onto a square texture): a photo, a headline, small print."""
    h = w = size
    paper = _jitter(rng, (0.95, 0.94, 0.9), 0.03)
    img = _rgb(h, w, paper)
    m = size // 16
    ph = int(h * 0.58)
    img[m : m + ph, m : w - m] = _photo_crop(rng, ph, w - 2 * m)
    color = _jitter(rng, _pick(rng, ((0.7, 0.1, 0.1), (0.1, 0.2, 0.6), (0.1, 0.45, 0.2), (0.1, 0.1, 0.1))))
    head = " ".join(str(_pick(rng, _WORDS)) for _ in range(2))
    _text_fit(img, head, (m, m + ph + 8, w - m, m + ph + size // 8), color, 3)
    for k in range(6):
        y = m + ph + size // 8 + 18 + k * (size // 28)
        if y > h - m:
            break
        _text(img, " ".join(str(_pick(rng, _WORDS)).lower() for _ in range(5)), (m, y), size / 1400, (0.2, 0.2, 0.2), 1)
    img = _blend(img, (0.5, 0.45, 0.35), 0.25 * _stains(rng, h, w, 2, size / 8))
    return _to_u8(img)


_SIGNS = (
    ("DANGER", "HIGH VOLTAGE", (0.8, 0.1, 0.1)), ("CAUTION", "HOT SURFACE", (0.95, 0.75, 0.05)),
    ("WARNING", "FORKLIFTS", (0.95, 0.75, 0.05)), ("NOTICE", "AUTHORISED ONLY", (0.1, 0.3, 0.7)),
    ("SAFETY", "EAR PROTECTION", (0.1, 0.5, 0.25)), ("FIRE", "EXTINGUISHER", (0.8, 0.1, 0.1)),
    ("EXIT", "KEEP CLEAR", (0.1, 0.55, 0.25)), ("NO", "PARKING", (0.8, 0.1, 0.1)),
    ("LOADING", "BAY 2", (0.1, 0.3, 0.7)), ("MAIN", "ENTRANCE", (0.15, 0.15, 0.2)),
)  # fmt: skip


def sign(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A safety/notice sign: coloured header, pictogram, text (landscape 2:1 content, square texture)."""
    h = w = size
    title, sub, color = _pick(rng, _SIGNS)
    img = _rgb(h, w, (0.96, 0.96, 0.94))
    cv2.rectangle(img, (0, 0), (w, h // 3), color, -1)
    _text_fit(img, title, (8, 4, w - 8, h // 3 - 4), (1.0, 1.0, 1.0) if color[0] + color[1] < 1.5 else (0, 0, 0), 3)
    cx, cy, r = w // 5, int(h * 0.66), h // 6
    tri = np.array([[cx, cy - r], [cx - r, cy + r - 6], [cx + r, cy + r - 6]], np.int32)
    cv2.fillPoly(img, [tri], (0.95, 0.75, 0.05))
    cv2.polylines(img, [tri], True, (0, 0, 0), 3)
    _text(img, "!", (cx - 6, cy + r // 2), 1.0, (0, 0, 0), 3)
    _text_fit(img, sub, (w // 5 + r + 4, h // 3 + 10, w - 8, h - 10), (0.05, 0.05, 0.05), 2)
    cv2.rectangle(img, (1, 1), (w - 2, h - 2), (0.1, 0.1, 0.1), 3)
    img = _scratches(img, rng, 15, (0.7, 0.7, 0.7), size / 4)
    return _to_u8(img)


def gauge(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A pressure gauge face: bezel, numbered scale, coloured band, needle at a seeded reading, text."""
    h = w = size
    img = _rgb(h, w, (0.25, 0.25, 0.27))
    c, r = (w // 2, h // 2), int(size * 0.47)
    cv2.circle(img, c, r, (0.75, 0.75, 0.73), -1, cv2.LINE_AA)  # bezel
    cv2.circle(img, c, int(r * 0.9), (0.97, 0.97, 0.95), -1, cv2.LINE_AA)
    full = int(_pick(rng, (4, 6, 10, 16, 25, 40, 100)))
    unit = str(_pick(rng, ("bar", "psi", "kPa", "MPa")))
    a0, a1 = np.deg2rad(225), np.deg2rad(-45)
    red = rng.uniform(0.7, 0.85)
    pts = [
        (c[0] + int(r * 0.8 * np.cos(a)), c[1] - int(r * 0.8 * np.sin(a)))
        for a in np.linspace(a0 + (a1 - a0) * red, a1, 20)
    ]
    cv2.polylines(img, [np.array(pts, np.int32)], False, (0.85, 0.1, 0.1), int(size * 0.03))
    for k in range(41):
        a = a0 + (a1 - a0) * k / 40
        major = k % 5 == 0
        r0 = r * (0.7 if major else 0.76)
        p0 = (c[0] + int(r0 * np.cos(a)), c[1] - int(r0 * np.sin(a)))
        p1 = (c[0] + int(r * 0.84 * np.cos(a)), c[1] - int(r * 0.84 * np.sin(a)))
        cv2.line(img, p0, p1, (0.05, 0.05, 0.05), 3 if major else 1, cv2.LINE_AA)
        if k % 10 == 0:
            txt = f"{full * k / 40:g}"
            (tw, th), _ = cv2.getTextSize(txt, cv2.FONT_HERSHEY_SIMPLEX, size / 600, 2)
            q = (c[0] + int(r * 0.56 * np.cos(a)) - tw // 2, c[1] - int(r * 0.56 * np.sin(a)) + th // 2)
            _text(img, txt, q, size / 600, (0.05, 0.05, 0.05), 2)
    _text_fit(img, unit, (c[0] - r // 4, c[1] + r // 4, c[0] + r // 4, c[1] + r // 2), (0.1, 0.1, 0.1), 2)
    _text(
        img,
        f"EN 837-1  No.{int(rng.integers(1000, 9999))}",
        (c[0] - int(r * 0.45), c[1] + int(r * 0.66)),
        size / 1500,
        (0.2, 0.2, 0.2),
        1,
    )
    a = a0 + (a1 - a0) * rng.uniform(0.2, 0.75)
    tip = (c[0] + int(r * 0.78 * np.cos(a)), c[1] - int(r * 0.78 * np.sin(a)))
    tail = (c[0] - int(r * 0.15 * np.cos(a)), c[1] + int(r * 0.15 * np.sin(a)))
    cv2.line(img, tail, tip, (0.05, 0.05, 0.05), int(size * 0.015), cv2.LINE_AA)
    cv2.circle(img, c, int(size * 0.035), (0.1, 0.1, 0.1), -1, cv2.LINE_AA)
    return _to_u8(img)


def panel(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """An electrical cabinet front: labelled breakers, indicator lamps, a meter, warning sticker."""
    h = w = size
    img = _rgb(h, w, _jitter(rng, _pick(rng, ((0.78, 0.78, 0.74), (0.6, 0.62, 0.6), (0.85, 0.55, 0.2)))))
    img = _mul(img, 1 + 0.04 * noise(rng, h, w, size / 4, 5))
    cv2.rectangle(img, (12, 12), (w - 12, h - 12), (0.3, 0.3, 0.3), 2)
    rows = int(rng.integers(2, 4))
    for i in range(rows):  # DIN rails of breakers: varied widths, handle colours and positions, labels
        y = 60 + i * (h // 2 - 40) // rows
        cv2.rectangle(img, (40, y - 8), (w - 40, y + 44), (0.18, 0.18, 0.2), -1)
        x = 46 + int(rng.integers(0, 12))
        while x < w - 70:
            bw = int(_pick(rng, (18, 18, 36, 54)))
            if rng.random() < 0.12:  # blank cover
                cv2.rectangle(img, (x, y - 2), (x + bw, y + 38), (0.55, 0.55, 0.55), -1)
                x += bw + 3
                continue
            cv2.rectangle(img, (x, y - 2), (x + bw, y + 38), _jitter(rng, (0.9, 0.9, 0.88), 0.04), -1)
            handle = _pick(rng, ((0.1, 0.1, 0.1), (0.1, 0.1, 0.1), (0.8, 0.15, 0.1), (0.15, 0.3, 0.8)))
            up = rng.random() < 0.75
            hx = x + int(rng.integers(3, max(4, bw - 12)))
            cv2.rectangle(img, (hx, y + (4 if up else 20)), (hx + 9, y + (18 if up else 34)), handle, -1)
            _text(img, f"{int(rng.integers(1, 64))}", (x + 1, y - 10), 0.3, (0.95, 0.95, 0.95), 1)
            x += bw + int(rng.integers(2, 6))
    y = h // 2 + 30
    xs = 50 + np.cumsum(rng.integers(45, 75, int(rng.integers(3, 6))))
    for j, xl in enumerate(xs):  # indicator lamps of varied size, colour and label
        r = int(rng.integers(10, 19))
        cv2.circle(
            img,
            (int(xl), y),
            r,
            _pick(rng, ((0.9, 0.1, 0.1), (0.1, 0.8, 0.2), (0.95, 0.8, 0.1), (0.9, 0.9, 0.9))),
            -1,
            cv2.LINE_AA,
        )
        cv2.circle(img, (int(xl), y), r, (0.15, 0.15, 0.15), 2, cv2.LINE_AA)
        _text(
            img,
            str(_pick(rng, ("L1", "L2", "L3", "ON", "RUN", "FLT", "N"))) + str(j),
            (int(xl) - 14, y + r + 20),
            0.45,
            (0.1, 0.1, 0.1),
            1,
        )
    mx, my = w - 170, h // 2 + 50
    cv2.rectangle(img, (mx, my), (mx + 130, my + 80), (0.1, 0.1, 0.1), -1)
    _text(img, f"{rng.uniform(200, 420):.1f}V", (mx + 8, my + 52), 0.9, (0.2, 1.0, 0.3), 2)
    lx, ly = 40, h - 130
    cv2.rectangle(img, (lx, ly), (lx + w // 2, ly + 90), (0.97, 0.97, 0.95), -1)
    _text(img, _label(rng), (lx + 8, ly + 30), 0.55, (0.05, 0.05, 0.05), 1)
    _text(img, f"400V 3~ {int(rng.integers(16, 250))}A", (lx + 8, ly + 65), 0.6, (0.05, 0.05, 0.05), 1)
    tri = np.array([[w - 90, h - 115], [w - 135, h - 35], [w - 45, h - 35]], np.int32)
    cv2.fillPoly(img, [tri], (0.95, 0.8, 0.05))
    cv2.polylines(img, [tri], True, (0, 0, 0), 3)
    img = _scratches(img, rng, 40, (0.45, 0.45, 0.45), size / 6)
    return _to_u8(img)


def window(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A window: frame, mullions, glass showing a darkened reflection and blinds or curtains."""
    h = w = size
    glass = _photo_crop(rng, h, w) * 0.6 + np.asarray((0.08, 0.12, 0.2), np.float32)
    glass = cv2.GaussianBlur(glass, (0, 0), 0.7)
    if rng.random() < 0.5:  # blinds, partly down, slats of uneven shade and tilt
        y, bottom = 0.0, h * rng.uniform(0.2, 0.8)
        tilt = rng.normal(0, 0.02)
        while y < bottom:
            c = _jitter(rng, (0.7, 0.7, 0.65), 0.12)
            cv2.line(glass, (0, int(y)), (w, int(y + tilt * w + rng.normal(0, 1.0))), c, max(1, size // 60))
            y += size / 40 * rng.uniform(0.8, 1.3)
    else:
        cv2.rectangle(glass, (0, 0), (int(w * rng.uniform(0.1, 0.35)), h), _jitter(rng, _pick(rng, _PAINTS)), -1)
    frame = _jitter(rng, _pick(rng, ((0.9, 0.9, 0.88), (0.2, 0.2, 0.22), (0.45, 0.3, 0.2))))
    img = glass
    t = max(2, size // 18)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), frame, t)
    if rng.random() < 0.7:
        cv2.line(img, (w // 2, 0), (w // 2, h), frame, max(2, t * 2 // 3))
    if rng.random() < 0.5:
        cv2.line(img, (0, h // 3), (w, h // 3), frame, max(2, t * 2 // 3))
    if rng.random() < 0.3:  # a plant on the sill
        cv2.circle(img, (int(rng.integers(w // 8, w - w // 8)), h - h // 8), max(2, size // 16), (0.2, 0.45, 0.15), -1)
    return _to_u8(img)


def door(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A steel door leaf (1:2 aspect mapped onto a square): panels, kick plate, handle, number, sign."""
    h = w = size
    img = np.asarray(metal(rng, size), np.float32) / 255.0
    cv2.rectangle(img, (w // 10, h // 20), (w - w // 10, h // 2 - 10), (0.0, 0.0, 0.0), 2)
    cv2.rectangle(img, (w // 10, h // 2 + 10), (w - w // 10, h - h // 6), (0.0, 0.0, 0.0), 2)
    cv2.rectangle(img, (0, h - h // 8), (w, h), (0.6, 0.6, 0.6), -1)  # kick plate
    cv2.rectangle(img, (w - w // 5, h // 2 - 14), (w - 30, h // 2 + 14), (0.7, 0.7, 0.7), -1)  # handle
    cv2.circle(img, (w - w // 7, h // 2 + 40), 10, (0.2, 0.2, 0.2), -1)  # lock
    _text_fit(
        img,
        f"{chr(65 + int(rng.integers(8)))}{int(rng.integers(1, 40)):02d}",
        (w // 3, h // 10, 2 * w // 3, h // 5),
        (0.95, 0.95, 0.95),
        3,
    )
    q = max(8, size // 4)
    s = sign(rng, q).astype(np.float32) / 255.0
    y0 = h // 4
    img[y0 : y0 + q, w // 2 - q // 2 : w // 2 - q // 2 + q] = s
    return _to_u8(img)


def hazard(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Worn yellow/black hazard stripes."""
    h = w = size
    yy, xx = np.mgrid[0:h, 0:w]
    stripe = ((xx + yy) // int(rng.integers(24, 40))) % 2 == 0
    img = np.where(stripe[..., None], np.float32([0.95, 0.78, 0.05]), np.float32([0.08, 0.08, 0.08]))
    wear = np.clip(noise(rng, h, w, 20, 4) - 0.8, 0, 1)
    img = _blend(img, (0.5, 0.48, 0.45), wear)
    return _to_u8(img)


def paint(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Worn road paint (white or yellow) for markings."""
    h = w = size
    img = _rgb(h, w, _pick(rng, ((0.92, 0.92, 0.9), (0.95, 0.8, 0.15))))
    wear = np.clip(noise(rng, h, w, size / 8, 5) - 0.6, 0, 1)
    img = _blend(img, (0.28, 0.28, 0.29), wear * 1.5)
    img = _mul(img, 1 + 0.08 * noise(rng, h, w, 3, 2))
    return _to_u8(img)


def manhole(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A cast-iron manhole cover on its frame, with a grid pattern and lettering."""
    h = w = size
    img = np.asarray(asphalt(rng, size), np.float32) / 255.0
    c, r = (w // 2, h // 2), int(size * 0.45)
    cv2.circle(img, c, r, (0.2, 0.19, 0.18), -1, cv2.LINE_AA)
    cover = np.zeros((h, w), np.float32)
    cv2.circle(cover, c, r - 8, 1.0, -1)
    yy, xx = np.mgrid[0:h, 0:w]
    grid = (((xx // 12) + (yy // 12)) % 2 == 0) & (cover > 0)
    img[grid] *= 1.4
    cv2.circle(img, c, r - 8, (0.1, 0.1, 0.1), 3, cv2.LINE_AA)
    cv2.rectangle(img, (c[0] - 60, c[1] - 16), (c[0] + 60, c[1] + 16), (0.25, 0.24, 0.22), -1)
    _text_fit(
        img,
        str(_pick(rng, ("SEWER", "WATER", "TELECOM", "DRAIN"))),
        (c[0] - 58, c[1] - 14, c[0] + 58, c[1] + 14),
        (0.45, 0.43, 0.4),
        2,
    )
    img = _blend(img, (0.4, 0.22, 0.1), 0.5 * np.clip(noise(rng, h, w, 16, 3) - 1, 0, 1))
    return _to_u8(img)


def notice(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A notice board: cork with pinned printed pages (bundled text/page images), photos and notes."""
    h = w = size
    img = _rgb(h, w, (0.62, 0.45, 0.3))
    img = _mul(img, 1 + 0.15 * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 1.0))
    for _ in range(int(rng.integers(5, 9))):
        pw, ph = int(rng.integers(size // 5, size // 2.5)), int(rng.integers(size // 5, size // 2.5))
        x0, y0 = int(rng.integers(0, w - pw)), int(rng.integers(0, h - ph))
        kind = rng.random()
        if kind < 0.5:
            sheet = _photo_crop(rng, ph, pw, ("text", "page"))
        elif kind < 0.75:
            sheet = _photo_crop(rng, ph, pw)
        else:
            sheet = _rgb(ph, pw, _pick(rng, ((0.98, 0.9, 0.4), (0.6, 0.9, 0.95), (0.98, 0.7, 0.8))))
            _text(sheet, _label(rng), (6, ph // 2), 0.45, (0.1, 0.1, 0.3), 1)
        img[y0 : y0 + ph, x0 : x0 + pw] = sheet
        cv2.circle(img, (x0 + pw // 2, y0 + 6), 5, _pick(rng, ((0.9, 0.1, 0.1), (0.1, 0.3, 0.9))), -1, cv2.LINE_AA)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (0.35, 0.25, 0.15), 16)
    return _to_u8(img)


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
    ``~/.cache/rephoto``), in a folder named after this module's contents so a change to any
    generator invalidates it. ``REPHOTO_CACHE_DIR=off`` disables the disk cache."""
    root = os.environ.get("REPHOTO_CACHE_DIR", "")
    if root.lower() == "off":
        return None
    base = Path(root) if root else Path.home() / ".cache" / "rephoto"
    return base / "textures" / _generator_version()


@cache
def _generator_version() -> str:
    return f"{zlib.crc32(Path(__file__).read_bytes()):08x}"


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
