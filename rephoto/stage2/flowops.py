"""Small numpy operations on dense flow fields (H×W×2 float32, x_dst = x_src + flow[y, x])."""

from __future__ import annotations

import functools

import cv2
import numpy as np


@functools.lru_cache(maxsize=8)
def pixel_grid(hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(xs, ys): the H×W float32 pixel coordinates, read-only and cached (every warp needs them)."""
    ys, xs = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float32)
    xs.flags.writeable = ys.flags.writeable = False
    return xs, ys


def check_flow(flow: np.ndarray, name: str = "flow") -> np.ndarray:
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"{name} must be H×W×2, got shape {flow.shape}")
    return flow.astype(np.float32, copy=False)


def sample_flow(flow: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear flow at N×2 sub-pixel points (x, y); borders replicated. Returns N×2 float32."""
    flow = check_flow(flow)
    pts = np.asarray(pts, dtype=np.float32).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2), np.float32)
    mx = np.ascontiguousarray(pts[:, :1])
    my = np.ascontiguousarray(pts[:, 1:])
    out = cv2.remap(flow, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 2)


def resize_flow(
    flow_small: np.ndarray, src_hw: tuple[int, int], dst_small_hw: tuple[int, int], dst_hw: tuple[int, int]
) -> np.ndarray:
    """Lift a flow computed between resized images to the full-resolution images.

    ``flow_small`` (h×w×2) maps the resized source (h, w) to a resized destination ``dst_small_hw``.
    Returns the flow on the source's full grid ``src_hw`` into the destination's own full-size
    pixel coordinates ``dst_hw`` (pixel centres at integers: x_small = (x + 0.5)·s − 0.5).
    """
    flow_small = check_flow(flow_small, "flow_small")
    h, w = flow_small.shape[:2]
    H, W = src_hw
    if (h, w) == (H, W) and tuple(dst_small_hw) == tuple(dst_hw):
        return flow_small.copy()  # nothing was resized
    sx, sy = w / W, h / H
    f = cv2.resize(flow_small, (W, H), interpolation=cv2.INTER_LINEAR)  # samples at (x+0.5)s-0.5
    xs, ys = pixel_grid((H, W))
    x_small = (xs + 0.5) * sx - 0.5 + f[..., 0]
    y_small = (ys + 0.5) * sy - 0.5 + f[..., 1]
    dsx = dst_small_hw[1] / dst_hw[1]
    dsy = dst_small_hw[0] / dst_hw[0]
    x_dst = (x_small + 0.5) / dsx - 0.5
    y_dst = (y_small + 0.5) / dsy - 0.5
    return np.stack([x_dst - xs, y_dst - ys], axis=-1).astype(np.float32)
