"""Procedural printed faces and fittings: posters, signs, gauges, panels, windows, doors, hazard
stripes and notice boards."""

from __future__ import annotations

import cv2
import numpy as np

from rephoto.sim.textures.draw import (
    _WORDS,
    _blend,
    _jitter,
    _label,
    _mul,
    _pick,
    _rgb,
    _scratches,
    _stains,
    _text,
    _text_fit,
    _to_u8,
    noise,
)
from rephoto.sim.textures.materials import _PAINTS, metal
from rephoto.sim.textures.photos import _photo_crop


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
