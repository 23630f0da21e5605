"""Sub-pixel refinement of flow ends at keypoints: pyramidal Lucas–Kanade seeded by a dense flow.

KADFP's network runs at 224 px (its speed budget), so at 640×480 its flow ends are a few pixels off; at the
keypoints the key-flow rule looks at, a short Lucas–Kanade track on the contrast-normalised images,
started from the network's end, brings them to sub-pixel. The network still does what LK cannot:
the large, lighting-changed displacement that puts each start inside LK's basin.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rephoto.errors import check_fields


@dataclass(frozen=True, kw_only=True)
class KeypointRefineConfig:
    window: int = 21  # LK window side (px, odd)
    pyramid_levels: int = 1  # extra pyramid levels above full resolution
    max_iterations: int = 20
    epsilon: float = 0.01  # stop when an update moves less than this (px)
    # A keypoint whose refined ends fail the key-flow rule is judged on the raw flow's ends, within
    # this radius (px; tighter than the rule's 2: an untracked end is less sure); None: LK's ends only.
    fallback_radius: float | None = 1.5

    def __post_init__(self) -> None:
        check_fields(self, {"window": self.window >= 3 and self.window % 2 == 1}, "must be odd and >= 3")
        check_fields(self, {"pyramid_levels": self.pyramid_levels >= 0, "max_iterations": self.max_iterations >= 1})
        check_fields(self, {"fallback_radius": self.fallback_radius is None or self.fallback_radius > 0},
                     "must be > 0 or None")


def refine_ends(
    src_gray: np.ndarray,
    dst_gray: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    cfg: KeypointRefineConfig = KeypointRefineConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Track each start (N×2, src pixels) into dst from its flow end (N×2, dst pixels).

    Returns (refined ends N×2 float64, tracked N bool). Grey images are uint8; sizes may differ.
    """
    starts = np.asarray(starts, np.float32).reshape(-1, 1, 2)
    if len(starts) == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    guess = np.ascontiguousarray(np.asarray(ends, np.float32).reshape(-1, 1, 2))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.max_iterations, cfg.epsilon)
    refined, status, _ = cv2.calcOpticalFlowPyrLK(
        src_gray,
        dst_gray,
        starts,
        guess,
        winSize=(cfg.window, cfg.window),
        maxLevel=cfg.pyramid_levels,
        criteria=criteria,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    return refined.reshape(-1, 2).astype(np.float64), status.reshape(-1).astype(bool)
