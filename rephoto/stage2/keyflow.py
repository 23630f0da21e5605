"""Key flow and the keypoints-alignment error E_kpa (paper Eq. 3).

A dense flow target->current is trusted at a target SIFT keypoint p when its end p + f(p) lies
within ``radius`` px of a current SIFT keypoint c and, if a backward flow is given, the backward
flow at p + f(p) leads back to within ``fb_threshold`` px of p. Beyond the paper, when SIFT
descriptors are given, the target keypoint and the current keypoint it lands on must also look alike
(RootSIFT distance ≤ ``max_descriptor_distance``): without it a flow that is simply wrong (even zero
flow) still collects ~100 "key flows" per 640×480 pair, ends that happen to land within r px of some
keypoint, and their E_kpa is ~1.4 px, a false "aligned". With it, zero flow keeps ~7 per pair and DIS
keeps 80 % of its key flows (simulator dusk pairs). ``None`` is the paper's rule. The key flow
row is (x_target, y_target, x_current, y_current) with the current end the matched keypoint c
(``endpoint="keypoint"``, the paper's definition) or the flow end p + f(p) (``"flow"``). Each
current keypoint is used at most once (the nearest flow end wins). With ``refine`` (and the two
contrast-normalised grey images), each flow end, and each backward end of the round trip, is first
refined by Lucas–Kanade from where the dense flow put it (``stage2.refine``), and a keypoint whose
refined ends fail the rule is still judged on the raw flow's (LK that loses its track, or lands on
another keypoint, need not cost a key flow; ``refine.fallback_radius``); ``None`` is the paper's rule
on the raw flow.
E_kpa = mean ‖X_current − X_target‖ over the key flow: 0 when the two views are aligned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from rephoto.errors import check_fields
from rephoto.stage2.flowops import check_flow, sample_flow
from rephoto.stage2.keypoints import SiftConfig, root_sift
from rephoto.stage2.refine import KeypointRefineConfig, refine_ends


@dataclass(frozen=True, kw_only=True)
class KeyFlowConfig:
    radius: float = 2.0  # r: flow end within r px of a current keypoint
    fb_threshold: float = 1.5  # forward-backward round trip error allowed (px); None-like if <= 0
    endpoint: str = "keypoint"  # "keypoint" (paper) or "flow"
    # RootSIFT L2 distance allowed between the two keypoints of a key flow (0..√2); None: no check
    max_descriptor_distance: float | None = 0.6
    sift: SiftConfig = field(default_factory=SiftConfig)
    refine: KeypointRefineConfig | None = None  # LK refinement of the flow ends; None: the raw flow

    def __post_init__(self) -> None:
        check_fields(self, {"endpoint": self.endpoint in ("keypoint", "flow")}, "must be 'keypoint' or 'flow'")
        d = self.max_descriptor_distance
        check_fields(self, {"max_descriptor_distance": d is None or 0 < d <= 2}, "must be in (0, 2] or None")


def select_key_flow(
    flow_fw: np.ndarray,
    kp_target: np.ndarray,
    kp_current: np.ndarray,
    cfg: KeyFlowConfig = KeyFlowConfig(),
    flow_bw: np.ndarray | None = None,
    desc_target: np.ndarray | None = None,
    desc_current: np.ndarray | None = None,
    gray_target: np.ndarray | None = None,
    gray_current: np.ndarray | None = None,
) -> np.ndarray:
    """The key flow: N×4 float32 (x_target, y_target, x_current, y_current).

    ``flow_fw`` H×W×2 on the target grid; ``flow_bw`` H'×W'×2 on the current grid (optional);
    keypoints N×2 (x, y) in each image's own pixels; ``desc_*`` their N×128 SIFT descriptors
    (optional; both or neither: the descriptor check); ``gray_*`` the contrast-normalised uint8
    grey images, needed when ``cfg.refine`` is set. Target keypoints outside the flow grid and flow
    ends outside the current image are dropped. ``trace_ends`` then ``match_ends``, in two steps.
    """
    traced = trace_ends(flow_fw, kp_target, cfg, flow_bw, gray_target, gray_current)
    return match_ends(traced, kp_current, cfg, desc_target, desc_current)


@dataclass(frozen=True)
class TracedEnds:
    """The part of the key-flow rule that needs no current keypoint (``trace_ends``): where the flow takes
    each target keypoint inside its grid, and whether the round trip brings it back, for the raw flow
    ends and, with ``cfg.refine``, the LK-refined ones. A caller still waiting for the current image's
    SIFT runs it first (``align_images``)."""

    inside: np.ndarray  # bool, over the target keypoints given: those on the flow grid (``kp_target``)
    kp_target: np.ndarray  # N×2
    ends: np.ndarray  # N×2 raw flow ends (current pixels)
    back: np.ndarray  # N bool: the raw end's round trip passes (all True without a backward check)
    refined: np.ndarray | None = None  # N×2 LK-refined ends; None: no refinement
    refined_back: np.ndarray | None = None  # N bool: tracked, and the refined end's round trip passes


def trace_ends(
    flow_fw: np.ndarray,
    kp_target: np.ndarray,
    cfg: KeyFlowConfig = KeyFlowConfig(),
    flow_bw: np.ndarray | None = None,
    gray_target: np.ndarray | None = None,
    gray_current: np.ndarray | None = None,
) -> TracedEnds:
    """``select_key_flow``'s first step (its arguments)."""
    flow_fw = check_flow(flow_fw, "flow_fw")
    kp_t = np.asarray(kp_target, np.float64).reshape(-1, 2)
    H, W = flow_fw.shape[:2]
    inside = (kp_t[:, 0] >= 0) & (kp_t[:, 0] <= W - 1) & (kp_t[:, 1] >= 0) & (kp_t[:, 1] <= H - 1)
    kp_t = kp_t[inside]
    refine = cfg.refine
    if refine is not None and (gray_target is None or gray_current is None):
        raise ValueError("select_key_flow: KeyFlowConfig.refine needs gray_target and gray_current")
    # checked once, for both the raw and the refined ends; None: no backward check
    flow_bw = check_flow(flow_bw, "flow_bw") if flow_bw is not None and cfg.fb_threshold > 0 else None
    ends = kp_t + sample_flow(flow_fw, kp_t)
    traced = TracedEnds(inside, kp_t, ends, _round_trip(ends, None, kp_t, cfg, flow_bw))
    if refine is None or len(kp_t) == 0:
        return traced
    refined, tracked = refine_ends(gray_target, gray_current, kp_t, ends, refine)
    lk = (gray_target, gray_current, refine)
    return replace(traced, refined=refined, refined_back=tracked & _round_trip(refined, lk, kp_t, cfg, flow_bw))


def match_ends(
    traced: TracedEnds,
    kp_current: np.ndarray,
    cfg: KeyFlowConfig = KeyFlowConfig(),
    desc_target: np.ndarray | None = None,
    desc_current: np.ndarray | None = None,
) -> np.ndarray:
    """``select_key_flow``'s second step: the traced ends (``trace_ends``, under the same ``cfg``) matched
    to the current keypoints (N×2) and, with both descriptor sets, checked by RootSIFT."""
    kp_t, kp_c = traced.kp_target, np.asarray(kp_current, np.float64).reshape(-1, 2)
    empty = np.zeros((0, 4), np.float32)
    if len(kp_t) == 0 or len(kp_c) == 0:
        return empty
    use_desc = desc_target is not None and desc_current is not None and cfg.max_descriptor_distance is not None
    if use_desc:
        d_t = root_sift(np.asarray(desc_target).reshape(-1, 128)[traced.inside])
        d_c = root_sift(np.asarray(desc_current).reshape(-1, 128))
        if len(d_t) != len(kp_t) or len(d_c) != len(kp_c):
            raise ValueError("select_key_flow: one descriptor per keypoint expected")
    refine = cfg.refine
    # with refinement, a raw end is judged only where its refined end fails, within the fallback radius
    radius = cfg.radius if refine is None else (-1.0 if refine.fallback_radius is None else refine.fallback_radius)
    dist, nn = nearest_within(kp_c, traced.ends, radius)
    ok = traced.back & (dist <= radius)
    ends = traced.ends
    if traced.refined is not None and traced.refined_back is not None:  # LK-refined ends where they pass
        dist_r, nn_r = nearest_within(kp_c, traced.refined, cfg.radius)
        ok_r = traced.refined_back & (dist_r <= cfg.radius)
        ends = np.where(ok_r[:, None], traced.refined, ends)
        dist, nn, ok = np.where(ok_r, dist_r, dist), np.where(ok_r, nn_r, nn), ok | ok_r
    if use_desc:
        ok &= np.linalg.norm(d_t - d_c[nn], axis=1) <= cfg.max_descriptor_distance
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return empty
    # One target keypoint per current keypoint: keep the nearest flow end.
    order = idx[np.argsort(dist[idx], kind="stable")]
    _, first = np.unique(nn[order], return_index=True)
    idx = np.sort(order[first])
    cur = kp_c[nn[idx]] if cfg.endpoint == "keypoint" else ends[idx]
    return np.concatenate([kp_t[idx], cur], axis=1).astype(np.float32)


def nearest_within(points: np.ndarray, queries: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """(distance, index) of the nearest of ``points`` (N×2) to each of ``queries`` (M×2) among those
    within ``bound`` px; ``inf`` and index 0 where there is none. Exact: points are bucketed into
    cells of ``bound`` px and each query looks in its 3×3 cells (no scipy import, ~1 ms a 640×480 pair)."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    queries = np.asarray(queries, np.float64).reshape(-1, 2)
    dist = np.full(len(queries), np.inf)
    idx = np.zeros(len(queries), np.intp)
    if not (bound > 0) or len(points) == 0 or len(queries) == 0:
        return dist, idx
    cp = np.floor(points / bound).astype(np.int64)
    cq = np.floor(np.nan_to_num(queries, nan=-1e12) / bound).clip(-(2**40), 2**40).astype(np.int64)
    lo = min(cp[:, 1].min(), cq[:, 1].min()) - 1
    span = max(cp[:, 1].max(), cq[:, 1].max()) - lo + 2
    key = (cp[:, 0] * span) + (cp[:, 1] - lo)
    order = np.argsort(key, kind="stable")
    keys = key[order]
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            qk = (cq[:, 0] + dx) * span + (cq[:, 1] + dy - lo)
            start = np.searchsorted(keys, qk, "left")
            count = np.searchsorted(keys, qk, "right") - start
            for k in range(int(count.max(initial=0))):
                has = np.flatnonzero(count > k)
                j = order[start[has] + k]
                d = np.hypot(queries[has, 0] - points[j, 0], queries[has, 1] - points[j, 1])
                better = (d < dist[has]) | ((d == dist[has]) & (j < idx[has]))
                dist[has[better]], idx[has[better]] = d[better], j[better]
    far = dist > bound
    dist[far], idx[far] = np.inf, 0
    return dist, idx


def _round_trip(
    ends: np.ndarray,
    lk: tuple[np.ndarray, np.ndarray, KeypointRefineConfig] | None,
    kp_t: np.ndarray,
    cfg: KeyFlowConfig,
    flow_bw: np.ndarray | None,
) -> np.ndarray:
    """Per flow end, whether the backward flow (already checked; None: no check, all pass) leads back to
    within ``cfg.fb_threshold`` of its start, the backward end refined by LK too when ``lk`` = (grey target,
    grey current, config)."""
    if flow_bw is None or len(ends) == 0:
        return np.ones(len(ends), bool)
    h2, w2 = flow_bw.shape[:2]
    in_cur = (ends[:, 0] >= 0) & (ends[:, 0] <= w2 - 1) & (ends[:, 1] >= 0) & (ends[:, 1] <= h2 - 1)
    back = ends + sample_flow(flow_bw, ends)
    ok = in_cur
    if lk is not None:
        back, back_tracked = refine_ends(lk[1], lk[0], ends, back, lk[2])
        ok = ok & back_tracked
    return ok & (np.linalg.norm(back - kp_t, axis=1) <= cfg.fb_threshold)


def e_kpa(keyflow: np.ndarray) -> float:
    """Eq. 3: mean distance between the two ends of each key flow (N×4). NaN when N = 0."""
    kf = np.asarray(keyflow, np.float64).reshape(-1, 4)
    if len(kf) == 0:
        return math.nan
    return float(np.linalg.norm(kf[:, 2:4] - kf[:, 0:2], axis=1).mean())
