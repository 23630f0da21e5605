"""Drawing helpers for the procedural textures: float32 RGB images in 0..1, value noise, stains,
streaks, scratches, cracks, pits, strokes and text."""

from __future__ import annotations

import cv2
import numpy as np

RGB = tuple[float, float, float]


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


_WORDS = (
    "PUMP", "VALVE", "LINE", "WATER", "AIR", "GAS", "STEAM", "RETURN", "SUPPLY", "MAIN", "ZONE", "BAY",
    "SECTOR", "DRAIN", "FEED", "COOLANT", "OIL", "BOILER", "UNIT", "PANEL", "DOCK", "STORE", "HALL",
    "NORTH", "SOUTH", "EAST", "WEST", "LEVEL", "SERVICE", "SAFETY", "CHECK", "DAILY", "FILTER",
)  # fmt: skip


def _label(rng: np.random.Generator) -> str:
    return (
        f"{_pick(rng, _WORDS)} {_pick(rng, _WORDS)[:4]}-{int(rng.integers(1, 99)):02d}{chr(65 + int(rng.integers(26)))}"
    )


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
