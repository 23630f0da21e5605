"""Synthetic geometric warps with exact correspondences, for the BiT and keypoint losses.

A warp ``T`` maps pixel coordinates of image B to image B' (N×2, x then y, pixel centres at
integers). ``T.inverse`` is exact for affine warps and solved to < 1e-3 px by fixed-point
iteration for thin-plate splines. ``warp_image`` renders B' by sampling B at ``T⁻¹(y)``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from rephoto.errors import check_fields


class Warp:
    """Interface: ``forward(pts)`` = T, ``inverse(pts)`` = T⁻¹, both N×2 float64 -> N×2."""

    def forward(self, pts: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def inverse(self, pts: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def inverse_grid(self, h: int, w: int) -> np.ndarray:
        """``inverse(grid_points(h, w))``, solved once per grid size (a TPS inverse iterates, and a
        training sample asks for the same grid twice: to render B' and for the backward flow)."""
        cache = self.__dict__.setdefault("_inverse_grids", {})
        if (h, w) not in cache:
            cache[(h, w)] = self.inverse(grid_points(h, w))
        return cache[(h, w)]


@dataclass(frozen=True)
class AffineWarp(Warp):
    """x' = A x + b with A 2×2 (stored as the 2×3 matrix ``M = [A | b]``)."""

    M: np.ndarray

    def forward(self, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        return pts @ self.M[:, :2].T + self.M[:, 2]

    def inverse(self, pts: np.ndarray) -> np.ndarray:
        A_inv = np.linalg.inv(self.M[:, :2])
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        return (pts - self.M[:, 2]) @ A_inv.T


@dataclass(frozen=True)
class HomographyWarp(Warp):
    """x' ~ H x (3×3, homogeneous): a plane seen from another camera; its inverse is exact."""

    H: np.ndarray

    @staticmethod
    def _apply(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        q = pts @ H[:, :2].T + H[:, 2]
        return q[:, :2] / q[:, 2:3]

    def forward(self, pts: np.ndarray) -> np.ndarray:
        return self._apply(self.H, pts)

    def inverse(self, pts: np.ndarray) -> np.ndarray:
        return self._apply(np.linalg.inv(self.H), pts)


def _tps_kernel(r2: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r2 > 0, 0.5 * r2 * np.log(r2), 0.0)


@dataclass(frozen=True)
class TPSWarp(Warp):
    """Thin-plate spline through control points: T(src[i]) = dst[i] (each C×2)."""

    src: np.ndarray
    dst: np.ndarray
    iterations: int = 60

    @functools.cached_property
    def _coeffs(self) -> np.ndarray:
        c = self.src
        n = len(c)
        K = _tps_kernel(((c[:, None] - c[None]) ** 2).sum(-1))
        P = np.c_[np.ones(n), c]
        L = np.zeros((n + 3, n + 3))
        L[:n, :n], L[:n, n:], L[n:, :n] = K, P, P.T
        rhs = np.zeros((n + 3, 2))
        rhs[:n] = self.dst
        return np.linalg.solve(L, rhs)

    def forward(self, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        W = self._coeffs
        n = len(self.src)
        U = _tps_kernel(((pts[:, None] - self.src[None]) ** 2).sum(-1))
        return U @ W[:n] + W[n] + pts @ W[n + 1 :]

    def inverse(self, pts: np.ndarray) -> np.ndarray:
        y = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        n = len(self.src)
        A_inv = np.linalg.inv(self._coeffs[n + 1 :].T)  # the spline's affine part
        x = (y - self._coeffs[n]) @ A_inv.T
        for _ in range(self.iterations):  # x <- x - A⁻¹ (T(x) - y): fast for mild bending
            r = self.forward(x) - y
            x = x - r @ A_inv.T
            if np.abs(r).max(initial=0.0) < 1e-6:
                break
        return x


@dataclass(frozen=True, kw_only=True)
class WarpConfig:
    """Ranges of the random warps (applied about the image centre)."""

    p_tps: float = 0.5
    max_rotation: float = 0.25  # radians
    scale_range: tuple[float, float] = (0.8, 1.25)
    max_aniso: float = 0.1  # relative x/y scale difference
    max_shear: float = 0.1
    max_shift: float = 0.12  # fraction of the image size
    tps_grid: int = 3
    tps_jitter: float = 0.06  # fraction of the image size

    def __post_init__(self) -> None:
        lo, hi = self.scale_range
        check_fields(self, {
            "p_tps": 0 <= self.p_tps <= 1, "max_rotation": self.max_rotation >= 0, "scale_range": 0 < lo <= hi,
            "max_aniso": self.max_aniso >= 0, "max_shear": self.max_shear >= 0, "max_shift": self.max_shift >= 0,
            "tps_grid": self.tps_grid >= 2, "tps_jitter": self.tps_jitter >= 0,
        })


def random_warp(rng: np.random.Generator, h: int, w: int, cfg: WarpConfig = WarpConfig()) -> Warp:
    """A random affine warp, or (with probability ``p_tps``) a TPS on top of a random affine."""
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    a = rng.uniform(-cfg.max_rotation, cfg.max_rotation)
    s = np.exp(rng.uniform(np.log(cfg.scale_range[0]), np.log(cfg.scale_range[1])))
    an = rng.uniform(-cfg.max_aniso, cfg.max_aniso)
    sh = rng.uniform(-cfg.max_shear, cfg.max_shear)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    A = R @ np.array([[s * (1 + an), sh * s], [0.0, s * (1 - an)]])
    shift = rng.uniform(-cfg.max_shift, cfg.max_shift, size=2) * np.array([w, h])
    b = c + shift - A @ c
    M = np.c_[A, b]
    if rng.random() >= cfg.p_tps:
        return AffineWarp(M)
    g = np.linspace(0.0, 1.0, cfg.tps_grid)
    gx, gy = np.meshgrid(g * (w - 1), g * (h - 1))
    src = np.stack([gx.ravel(), gy.ravel()], axis=1)
    dst = AffineWarp(M).forward(src) + rng.uniform(-cfg.tps_jitter, cfg.tps_jitter, size=src.shape) * [w, h]
    return TPSWarp(src, dst)


def grid_points(h: int, w: int) -> np.ndarray:
    """(h·w)×2 pixel coordinates in row-major order."""
    ys, xs = np.mgrid[0:h, 0:w]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)


def warp_image(img: np.ndarray, warp: Warp, out_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Render B' (out_hw) from B (H×W×C uint8): B'(y) = B(T⁻¹(y)). Returns (image, valid H'×W' bool)."""
    h, w = out_hw
    src = warp.inverse_grid(h, w).reshape(h, w, 2).astype(np.float32)
    out = cv2.remap(img, src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    H, W = img.shape[:2]
    valid = (src[..., 0] >= 0) & (src[..., 0] <= W - 1) & (src[..., 1] >= 0) & (src[..., 1] <= H - 1)
    return out, valid


def dense_flows(warp: Warp, hw_b: tuple[int, int], hw_bp: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """Ground-truth flows of a warp pair (BiT targets).

    Returns (flow B->B' on B's grid h×w×2, valid on B, flow B'->B on B''s grid, valid on B'),
    float32 flows and bool masks; valid where the other end lands inside the other image.
    """
    (h, w), (hp, wp) = hw_b, hw_bp
    p = grid_points(h, w)
    q = warp.forward(p)
    fw = (q - p).reshape(h, w, 2).astype(np.float32)
    vfw = ((q[:, 0] >= 0) & (q[:, 0] <= wp - 1) & (q[:, 1] >= 0) & (q[:, 1] <= hp - 1)).reshape(h, w)
    p2 = grid_points(hp, wp)
    q2 = warp.inverse_grid(hp, wp)
    bw = (q2 - p2).reshape(hp, wp, 2).astype(np.float32)
    vbw = ((q2[:, 0] >= 0) & (q2[:, 0] <= w - 1) & (q2[:, 1] >= 0) & (q2[:, 1] <= h - 1)).reshape(hp, wp)
    return fw, vfw, bw, vbw
