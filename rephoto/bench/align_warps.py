"""The viewpoint changes of `rephoto bench align`'s ``real_warps`` suite, one class each (issue 27).

Each class is a recipe with exact ground truth, drawn from ``rng``, applied to a real photo:

- ``small``: the ``real_synth`` suite's mild change (±3°, ±7 % scale, a little bending).
- ``rotation``: a roll of 5–15° either way about the image centre, and a shift of up to 2 %.
- ``zoom``: a scale of 0.80–0.91 or 1.10–1.25, a roll of up to 1°.
- ``perspective``: the target's plane seen from a camera 0.5 m to one side at 5 m, re-aimed at the
  point the target looked at (a homography, ~5.7° of keystone), with a horizontal field of view of 65°.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from rephoto.errors import ConfigError
from rephoto.stage2.kadfp.warps import AffineWarp, HomographyWarp, Warp, WarpConfig, random_warp

WARP_CLASSES = ("small", "rotation", "zoom", "perspective")
# A small synthetic viewpoint change: ±3° rotation, ±7 % scale, ±4 % shift, mild bending.
SMALL_VIEW_CHANGE = WarpConfig(
    p_tps=0.5, max_rotation=0.05, scale_range=(0.93, 1.07), max_aniso=0.02, max_shear=0.02, max_shift=0.04,
    tps_grid=3, tps_jitter=0.01,
)
OFFSET_M, DISTANCE_M, HFOV_DEG = 0.5, 5.0, 65.0


def _similarity(h: int, w: int, angle: float, scale: float, shift: np.ndarray) -> AffineWarp:
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    A = scale * np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return AffineWarp(np.c_[A, c + shift * np.array([w, h]) - A @ c])


def _either_side(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.choice([-1.0, 1.0]) * rng.uniform(lo, hi))


def perspective_homography(h: int, w: int, direction: float) -> np.ndarray:
    """Target pixels -> pixels of a camera ``OFFSET_M`` off sideways (``direction``, radians in the image
    plane) at ``DISTANCE_M`` from a fronto-parallel plane, turned to look at the target's centre point."""
    f = (w / 2.0) / math.tan(math.radians(HFOV_DEG) / 2.0)
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    t = OFFSET_M * np.array([math.cos(direction), math.sin(direction), 0.0])
    axis = np.array([0.0, 0.0, DISTANCE_M]) - t  # the new camera's optical axis, towards the centre point
    axis /= np.linalg.norm(axis)
    rotvec = np.cross(axis, [0.0, 0.0, 1.0])  # turns the axis onto +z
    angle = math.asin(min(1.0, float(np.linalg.norm(rotvec))))
    R, _ = cv2.Rodrigues(rotvec / max(np.linalg.norm(rotvec), 1e-12) * angle)
    n = np.array([0.0, 0.0, 1.0])
    H = K @ R @ (np.eye(3) - np.outer(t, n) / DISTANCE_M) @ np.linalg.inv(K)
    return H / H[2, 2]


def view_change(rng: np.random.Generator, h: int, w: int, kind: str) -> Warp:
    """One draw of the warp class ``kind`` (one of ``WARP_CLASSES``) for an h×w photo."""
    if kind == "small":
        return random_warp(rng, h, w, SMALL_VIEW_CHANGE)
    if kind == "rotation":
        return _similarity(h, w, math.radians(_either_side(rng, 5.0, 15.0)), 1.0, rng.uniform(-0.02, 0.02, 2))
    if kind == "zoom":
        scale = math.exp(_either_side(rng, math.log(1.10), math.log(1.25)))
        return _similarity(h, w, math.radians(rng.uniform(-1.0, 1.0)), scale, rng.uniform(-0.01, 0.01, 2))
    if kind == "perspective":
        return HomographyWarp(perspective_homography(h, w, rng.uniform(0.0, 2 * math.pi)))
    raise ConfigError(f"AlignBenchConfig.warp_classes: unknown class {kind!r}; choose from {', '.join(WARP_CLASSES)}")


__all__ = ["SMALL_VIEW_CHANGE", "WARP_CLASSES", "perspective_homography", "view_change"]
