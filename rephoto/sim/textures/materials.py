"""Procedural building materials: concrete, plaster, metal, steel, rust, wood, tiles, bricks, roof,
deck and cardboard."""

from __future__ import annotations

import cv2
import numpy as np

from rephoto.sim.textures.draw import (
    RGB,
    _blend,
    _cracks,
    _jitter,
    _label,
    _mul,
    _pick,
    _pits,
    _rgb,
    _scratches,
    _stains,
    _streaks,
    _text,
    _to_u8,
    noise,
)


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
