"""Bring the current photo onto the target photo's pixel grid before dense flow.

A target photo and a live frame may come from different cameras: another size, aspect ratio, focal
length or orientation. Dense flow and the key-flow rule work between two images on one grid, so the
current image (H'×W'×3) is resampled onto the target's grid (H×W×3, the target's size) by a 3×3 map
``G`` with ``x_grid ~ G x_current`` (pixel centres at integers). ``source`` says where G came from:

- ``same``: sizes match and no intrinsics say otherwise: G = I and no resampling at all (the
  same-camera path stays byte-identical).
- ``intrinsics``: both cameras' K known: G = K_t K_c⁻¹, the exact change of camera at one pose. A
  perfectly rephotographed view from another zoom lands on the target pixel for pixel, and E_kpa on
  this grid is ~0; any E_kpa left is real misalignment. The grid to steer by.
- ``similarity`` / ``homography``: G fitted to SIFT matches (Lowe ratio test, RANSAC
  ``estimateAffinePartial2D``; a MAGSAC homography instead when it keeps clearly more inliers). The
  fit also absorbs part of the real misalignment (a shift, roll or zoom of the view looks like a
  change of camera), so E_kpa on such a grid understates how far the view is off: it scores what the
  fit cannot explain (parallax, lens), not the pose error.

``align_images`` measures E_kpa on the ``intrinsics`` grid where it has one, but runs the flow on the
fitted grid whenever the cameras differ: that grid pre-aligns the current view, so the key flow's
current end can be where Lucas–Kanade tracks the target keypoint into the warped view
(``RegridConfig.track_ends``) rather than at a current keypoint found at another scale.

``Regrid`` maps points and flows between the grid and the current image's own pixels, so results
are reported in the caller's images: flow on the target grid into current pixels, key flow
(x_target, y_target, x_current, y_current) in each image's own pixels.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from rephoto.errors import check_fields
from rephoto.stage2.flowops import check_flow, pixel_grid
from rephoto.stage2.methods import AlignmentFailed

log = logging.getLogger(__name__)

SOURCES = ("same", "intrinsics", "similarity", "homography")


@dataclass(frozen=True, kw_only=True)
class RegridConfig:
    ratio: float = 0.8  # Lowe's ratio test on SIFT matches (current -> target)
    ransac_threshold: float = 3.0  # px on the target grid
    min_inliers: int = 15  # fewer agreeing matches: the pair cannot be brought onto one grid
    homography_gain: float = 1.25  # a homography must keep this many times the similarity's inliers ...
    homography_extra: int = 20  # ... and at least this many more
    max_zoom: float = 8.0  # a scale beyond [1/max_zoom, max_zoom] between the photos is rejected
    identity_tol_px: float = 0.01  # intrinsics whose G moves no grid corner more than this: no resampling
    # On a fitted grid, end each key flow where Lucas–Kanade tracks the target keypoint into the
    # pre-aligned current view (KeyFlowConfig endpoint="flow", refinement on) instead of at the current
    # keypoint: found at another scale, a keypoint sits a fraction of its feature's size off the
    # target's (Strecha fountain at 0.5×: 0.23 px Sampson error with keypoint ends, 0.08 px tracked,
    # 0.087 px at the same size). Tracking without the pre-alignment is worse than keypoint ends under
    # perspective (1.45× on 12 Strecha pairs), hence only on a fitted grid. The key-flow rule (radius,
    # round trip, descriptors) still selects which key flows there are.
    track_ends: bool = True
    # Also fit a grid to photos of the same size and camera (flow on the pre-aligned view, E_kpa still
    # in the target's pixels). Off by default: the same-camera path stays the paper's, byte for byte.
    estimate_same_size: bool = False

    def __post_init__(self) -> None:
        check_fields(self, {"ratio": 0 < self.ratio < 1, "ransac_threshold": self.ransac_threshold > 0,
                            "min_inliers": self.min_inliers >= 4}, "is out of range (ratio in (0, 1), "
                     "ransac_threshold > 0, min_inliers >= 4)")


def _apply(G: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    q = np.c_[p, np.ones(len(p))] @ G.T
    return q[:, :2] / q[:, 2:3]


def _scale(G: np.ndarray, hw: tuple[int, int]) -> float:
    """Linear scale of G (grid px per current px) at the centre of a current image of size ``hw``."""
    c = np.array([[(hw[1] - 1) / 2, (hw[0] - 1) / 2]])
    J = np.stack([(_apply(G, c + d) - _apply(G, c - d))[0] / 2 for d in np.eye(2)], axis=1)
    return float(np.sqrt(abs(np.linalg.det(J))))


@dataclass(frozen=True)
class Regrid:
    """``G`` 3×3 float64 maps current pixels onto the target grid (``grid_hw`` = target (H, W));
    ``current_hw`` the current image's (H', W'); ``source`` one of ``SOURCES``; ``inliers`` the
    matches that agree with an estimated G (0 otherwise)."""

    G: np.ndarray
    grid_hw: tuple[int, int]
    current_hw: tuple[int, int]
    source: str
    inliers: int = 0

    @classmethod
    def same(cls, hw: tuple[int, int]) -> Regrid:
        return cls(np.eye(3), tuple(hw), tuple(hw), "same")

    @property
    def identity(self) -> bool:
        return self.source == "same"

    @property
    def fitted(self) -> bool:
        """Estimated from matches (``similarity`` / ``homography``)."""
        return self.source in ("similarity", "homography")

    @property
    def scale(self) -> float:
        """Grid pixels per current pixel at the current image's centre (1 for ``same``)."""
        return 1.0 if self.identity else _scale(self.G, self.current_hw)

    def to_grid(self, pts_current: np.ndarray) -> np.ndarray:
        """N×2 current pixels -> N×2 float64 grid (target) pixels."""
        return np.asarray(pts_current, np.float64).reshape(-1, 2) if self.identity else _apply(self.G, pts_current)

    def to_current(self, pts_grid: np.ndarray) -> np.ndarray:
        """N×2 grid (target) pixels -> N×2 float64 current pixels."""
        pts = np.asarray(pts_grid, np.float64).reshape(-1, 2)
        return pts if self.identity else _apply(np.linalg.inv(self.G), pts)

    def warp(self, current: np.ndarray) -> np.ndarray:
        """The current image H'×W'×3 resampled onto the grid: H×W×3 uint8 (the same array for ``same``).

        Borders replicate the current image's edge; a large reduction is pre-filtered (INTER_AREA)."""
        if self.identity:
            return current
        assert current.shape[:2] == self.current_hw, (current.shape, self.current_hw)
        G, img = self.G, current
        s = self.scale
        if s < 0.9:  # shrink first with area averaging (no aliasing), then warp the rest
            h, w = current.shape[:2]
            ws, hs = max(8, round(w * s)), max(8, round(h * s))
            img = cv2.resize(current, (ws, hs), interpolation=cv2.INTER_AREA)
            sx, sy = ws / w, hs / h
            S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
            G = G @ np.linalg.inv(S)
        H, W = self.grid_hw
        return cv2.warpPerspective(img, G, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def flows_to_current(self, fw: np.ndarray, bw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flows between target and the warped current (both H×W×2) -> (fw H×W×2 on the target grid
        into current pixels, bw H'×W'×2 on the current grid into target pixels); unchanged for ``same``."""
        if self.identity:
            return fw, bw
        fw, bw = check_flow(fw, "flow_fw"), check_flow(bw, "flow_bw")
        xs, ys = pixel_grid(self.grid_hw)
        ends = self.to_current(np.stack([xs + fw[..., 0], ys + fw[..., 1]], -1).reshape(-1, 2))
        fw_c = (ends.reshape(*self.grid_hw, 2) - np.stack([xs, ys], -1)).astype(np.float32)
        xc, yc = pixel_grid(self.current_hw)
        on_grid = self.to_grid(np.stack([xc, yc], -1).reshape(-1, 2)).reshape(*self.current_hw, 2).astype(np.float32)
        back = cv2.remap(bw, on_grid[..., 0], on_grid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        bw_c = (on_grid + back - np.stack([xc, yc], -1)).astype(np.float32)
        return fw_c, bw_c

    def keyflow_to_current(self, keyflow_grid: np.ndarray) -> np.ndarray:
        """N×4 key flow with current ends on the grid -> current ends in current pixels (float32)."""
        kf = np.asarray(keyflow_grid, np.float32).reshape(-1, 4)
        if self.identity or len(kf) == 0:
            return kf
        return np.concatenate([kf[:, :2], self.to_current(kf[:, 2:4]).astype(np.float32)], axis=1)

    def summary(self) -> dict[str, Any]:
        """For result.json: source, G (row-major, current px -> target px), scale, inliers."""
        return {"source": self.source, "G": np.round(self.G, 8).tolist(), "scale": round(self.scale, 6),
                "inliers": self.inliers, "grid_size": [self.grid_hw[1], self.grid_hw[0]],
                "current_size": [self.current_hw[1], self.current_hw[0]]}


def _K(K: Any) -> np.ndarray:
    """A 3×3 K from a ``geometry.Intrinsics`` or a 3×3 array."""
    M = np.asarray(getattr(K, "K", K), np.float64)
    if M.shape != (3, 3) or not np.all(np.isfinite(M)) or abs(np.linalg.det(M)) < 1e-12:
        raise ValueError(f"intrinsics must be an Intrinsics or an invertible 3×3 K, got {M!r}")
    return M


def from_intrinsics(
    K_target: Any, K_current: Any, grid_hw: tuple[int, int], current_hw: tuple[int, int],
    cfg: RegridConfig = RegridConfig(),
) -> Regrid:
    """G = K_t K_c⁻¹ (``Intrinsics`` or 3×3 K for each, in its own image's pixels); ``same`` when the
    sizes match and G moves no grid corner more than ``cfg.identity_tol_px``."""
    G = _K(K_target) @ np.linalg.inv(_K(K_current))
    G = G / G[2, 2]
    H, W = grid_hw
    corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], np.float64)
    if tuple(grid_hw) == tuple(current_hw) and np.abs(_apply(G, corners) - corners).max() <= cfg.identity_tol_px:
        return Regrid.same(tuple(grid_hw))
    return Regrid(G, tuple(grid_hw), tuple(current_hw), "intrinsics")


def _match(desc_c: np.ndarray, desc_t: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (current, target) of the matches passing Lowe's ratio test."""
    if len(desc_c) < 2 or len(desc_t) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(np.float32(desc_c), np.float32(desc_t), k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    return np.array([m.queryIdx for m in good], int), np.array([m.trainIdx for m in good], int)


def _inliers(G: np.ndarray | None, src: np.ndarray, dst: np.ndarray, thr: float) -> np.ndarray:
    if G is None:
        return np.zeros(len(src), bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(_apply(G, src) - dst, axis=1)
    return np.nan_to_num(err, nan=np.inf) <= thr


def _fit(src: np.ndarray, dst: np.ndarray, cfg: RegridConfig) -> tuple[np.ndarray, str, int]:
    """The similarity, or the homography when clearly better: (G, source, inliers)."""
    A, _ = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=cfg.ransac_threshold,
                                       maxIters=5000, confidence=0.999, refineIters=10)
    S = None if A is None else np.vstack([A, [0.0, 0.0, 1.0]])
    n_s = int(_inliers(S, src, dst, cfg.ransac_threshold).sum())
    n_h, Hm = 0, None
    if len(src) >= 8:
        method = getattr(cv2, "USAC_MAGSAC", cv2.RANSAC)
        Hm, _ = cv2.findHomography(src, dst, method, cfg.ransac_threshold, maxIters=5000)
        n_h = int(_inliers(Hm, src, dst, cfg.ransac_threshold).sum())
    if Hm is not None and n_h >= cfg.homography_gain * n_s and n_h >= n_s + cfg.homography_extra:
        return Hm / Hm[2, 2], "homography", n_h
    return (np.eye(3) if S is None else S), "similarity", n_s


def estimate(
    kp_target: np.ndarray, desc_target: np.ndarray, kp_current: np.ndarray, desc_current: np.ndarray,
    grid_hw: tuple[int, int], current_hw: tuple[int, int], cfg: RegridConfig = RegridConfig(),
) -> Regrid:
    """G from SIFT keypoints N×2 and descriptors N×128 of each image (own pixels).

    Raises AlignmentFailed with a one-line reason when too few matches agree or the fit is implausible.
    """
    ic, it = _match(desc_current, desc_target, cfg.ratio)
    if len(ic) < cfg.min_inliers:
        raise AlignmentFailed(f"the photos could not be brought onto one grid: only {len(ic)} SIFT matches pass "
                              f"the ratio test (need {cfg.min_inliers}); do they show the same scene?")
    src = np.asarray(kp_current, np.float64)[ic]
    dst = np.asarray(kp_target, np.float64)[it]
    G, source, n = _fit(src, dst, cfg)
    if n < cfg.min_inliers:
        raise AlignmentFailed(f"the photos could not be brought onto one grid: only {n} of {len(ic)} SIFT matches "
                              f"agree on a {source} (need {cfg.min_inliers}); do they show the same scene?")
    s = _scale(G, current_hw)
    if not 1 / cfg.max_zoom <= s <= cfg.max_zoom or (source == "homography" and not _keeps_orientation(G, grid_hw)):
        raise AlignmentFailed(f"the photos could not be brought onto one grid: the {source} fitted to {n} matches "
                              f"is implausible (scale {s:.3g})")
    log.info("regrid: %s from %d/%d matches, scale %.3f", source, n, len(ic), s)
    return Regrid(G, tuple(grid_hw), tuple(current_hw), source, n)


def _keeps_orientation(G: np.ndarray, grid_hw: tuple[int, int]) -> bool:
    """The grid's corners all map to one side of the current camera's horizon (one sign of w under
    G⁻¹, no fold-over) and G does not mirror."""
    H, W = grid_hw
    w = (np.array([[0, 0, 1], [W - 1, 0, 1], [W - 1, H - 1, 1], [0, H - 1, 1]], np.float64) @ np.linalg.inv(G).T)[:, 2]
    return bool((np.all(w > 0) or np.all(w < 0)) and np.linalg.det(G[:2, :2]) / G[2, 2] ** 2 > 0)


def choose(
    grid_hw: tuple[int, int], current_hw: tuple[int, int], K_target: Any = None, K_current: Any = None,
    cfg: RegridConfig = RegridConfig(),
) -> Regrid | None:
    """The grid when it is known without matches: from both intrinsics when both are given, ``same``
    when the sizes match; None: estimate it from matches (``estimate``)."""
    if K_target is not None and K_current is not None:
        return from_intrinsics(K_target, K_current, grid_hw, current_hw, cfg)
    if tuple(grid_hw) == tuple(current_hw):
        return Regrid.same(tuple(grid_hw))
    return None
