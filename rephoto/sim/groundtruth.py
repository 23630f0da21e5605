"""Simulator ground truth: dense flow between two views (with an occlusion check), the true E_kpa of a photo,
and the pixels that scene changes alter in a view (``change_mask``, ``changed_pixels``).

For scoring and benchmarks only: the pipeline never sees simulator ground truth.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rephoto import geometry
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.lighting import PRESETS
from rephoto.sim.render import RenderConfig, Renderer
from rephoto.sim.scene import Site
from rephoto.sim.scene_changes import Change

# A point counts as visible in b when the depth b sees at its pixel agrees within this tolerance.
REL_TOL = 0.01
ABS_TOL_M = 0.02


def _slope_slack(depth: np.ndarray) -> np.ndarray:
    """Depth change over half a pixel on slanted surfaces, capped so jumps at silhouettes don't count."""
    d = np.where(np.isfinite(depth), depth, 0.0).astype(np.float64)
    gy, gx = np.gradient(d)
    g = np.maximum(np.abs(gx), np.abs(gy))
    return np.where(np.isfinite(depth), 0.6 * np.minimum(g, 0.1 * d), 0.0)


def gt_flow(
    renderer: Renderer, pose_a: Pose, K_a: Intrinsics, pose_b: Pose, K_b: Intrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Flow from view a to view b on a's grid: ``x_b = x_a + flow[y, x]``.

    Returns (flow float32 H_a×W_a×2, valid bool H_a×W_a). A pixel is valid where a sees a surface,
    the point lands inside image b in front of camera b, and b sees that same point: b's rendered
    depth at the nearest pixel centre matches the point's depth within 1 % + 2 cm + the surface's
    depth change over half a pixel. Points hidden in b are invalid.
    """
    depth_a, _ = renderer.render_geometry(pose_a, K_a)
    depth_b, _ = renderer.render_geometry(pose_b, K_b)
    flow, valid = geometry.flow_from_depth(depth_a, pose_a, K_a, pose_b, K_b)
    h, w = depth_a.shape
    ys, xs = np.nonzero(valid)
    uv_b = np.stack([xs, ys], axis=1) + flow[ys, xs].astype(np.float64)
    X = geometry.backproject(np.stack([xs, ys], axis=1).astype(np.float64), depth_a[ys, xs], pose_a, K_a)
    z_b = pose_b.transform(X)[:, 2]
    u, v = uv_b[:, 0], uv_b[:, 1]
    inside = (u > -0.5) & (u < K_b.width - 0.5) & (v > -0.5) & (v < K_b.height - 0.5)
    xb = np.clip(np.rint(uv_b[:, 0]).astype(np.int64), 0, K_b.width - 1)
    yb = np.clip(np.rint(uv_b[:, 1]).astype(np.int64), 0, K_b.height - 1)
    d_b = depth_b[yb, xb]
    tol = REL_TOL * z_b + ABS_TOL_M + _slope_slack(depth_b)[yb, xb]
    seen = np.abs(d_b - z_b) <= tol  # inf depth never matches
    ok = np.zeros((h, w), dtype=bool)
    ok[ys, xs] = inside & seen
    flow[~ok] = 0.0
    return flow, ok


def keypoint_alignment_error(renderer: Renderer, pose_target: Pose, K_target: Intrinsics, pose: Pose,
                             K: Intrinsics, keypoints_xy: np.ndarray) -> tuple[float, int]:
    """The true E_kpa of a photo taken at ``pose`` against a target photo taken at ``pose_target``: the mean
    distance (px) between where each target keypoint (N×2, x y on the target's grid) is and where the same
    surface point truly lands in the photo (ground-truth flow), over the keypoints that the photo sees too;
    and how many those are. (NaN, 0) when none is. No estimated flow enters it: the loop cannot choose it."""
    flow, valid = gt_flow(renderer, pose_target, K_target, pose, K)
    kp = np.asarray(keypoints_xy, dtype=np.float64).reshape(-1, 2)
    x = np.clip(np.rint(kp[:, 0]).astype(np.int64), 0, K_target.width - 1)
    y = np.clip(np.rint(kp[:, 1]).astype(np.int64), 0, K_target.height - 1)
    seen = valid[y, x]
    if not seen.any():
        return float("nan"), 0
    d = flow[y[seen], x[seen]].astype(np.float64)
    return float(np.linalg.norm(d, axis=1).mean()), int(seen.sum())


def changed_pixels(before: Renderer, after: Renderer, pose: Pose, K: Intrinsics) -> np.ndarray:
    """H×W bool: the pixels whose visible surface differs between two renderers (two states of a scene) in a view.

    A pixel is changed where the visible object differs (by name) or its depth moves by more than 1 cm + 0.5 %.
    """
    d0, i0 = before.render_geometry(pose, K)
    d1, i1 = after.render_geometry(pose, K)
    vocab: dict[str, int] = {}
    n0 = np.array([vocab.setdefault(n, len(vocab)) for n in before.object_names] + [-1], np.int64)
    n1 = np.array([vocab.setdefault(n, len(vocab)) for n in after.object_names] + [-1], np.int64)
    differs = n0[i0] != n1[i1]  # id -1 indexes the trailing -1 (empty)
    both = np.isfinite(d0) & np.isfinite(d1)
    moved = np.zeros_like(differs)
    moved[both] = np.abs(d0[both] - d1[both]) > 0.01 + 0.005 * np.minimum(d0[both], d1[both])
    return differs | moved


def change_mask(site: Site, changes: Sequence[Change], pose: Pose, K: Intrinsics) -> np.ndarray:
    """Ground-truth H×W bool mask of the pixels whose visible surface the changes alter in this view.

    Renders object ids and depth of the site with and without the changes (``changed_pixels``). This covers
    added, removed and moved objects with the background they reveal, and the visible decal pixels.
    """
    cfg = RenderConfig(msaa=0, shadows=False)
    with Renderer(site, PRESETS["noon"], (), cfg) as before, Renderer(site, PRESETS["noon"], changes, cfg) as after:
        return changed_pixels(before, after, pose, K)
