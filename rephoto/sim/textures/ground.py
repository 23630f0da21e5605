"""Procedural ground and plants: asphalt, grass, gravel, paving, foliage, bark, road paint and manholes."""

from __future__ import annotations

import cv2
import numpy as np

from rephoto.sim.textures.draw import (
    _blend,
    _cracks,
    _jitter,
    _mul,
    _pick,
    _rgb,
    _stains,
    _strokes,
    _text_fit,
    _to_u8,
    noise,
)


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
