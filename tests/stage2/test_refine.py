from __future__ import annotations

import cv2
import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.stage2.keyflow import KeyFlowConfig, select_key_flow
from rephoto.stage2.keypoints import detect_and_describe
from rephoto.stage2.normalize import normalize_gray
from rephoto.stage2.refine import KeypointRefineConfig, refine_ends

TRUE = np.array([3.3, -1.7])  # content moves by this (sub-pixel) between target and current
COARSE = np.array([2.4, 1.1])  # the error of a coarse flow, as KADFP's at 640 px (~2.6 px)


def _pair(photo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    big = cv2.resize(photo, (448, 448))
    M = np.float32([[1, 0, TRUE[0]], [0, 1, TRUE[1]]])
    return big[24:424, 24:424], cv2.warpAffine(big, M, (448, 448), flags=cv2.INTER_CUBIC)[24:424, 24:424]


def test_refine_ends_recovers_a_subpixel_shift_from_a_coarse_guess(photo: np.ndarray) -> None:
    target, current = _pair(photo)
    ga, gb = normalize_gray(target), normalize_gray(current)
    kp, _ = detect_and_describe(target)
    kp = kp[(kp.min(axis=1) > 20) & (kp.max(axis=1) < 380)]
    ends, ok = refine_ends(ga, gb, kp, kp + TRUE + COARSE)
    err = np.linalg.norm(ends[ok] - (kp[ok] + TRUE), axis=1)
    assert len(kp) > 50 and ok.mean() > 0.9
    assert np.median(err) < 0.1, np.median(err)  # from 2.6 px off to sub-pixel
    empty, none = refine_ends(ga, gb, np.zeros((0, 2)), np.zeros((0, 2)))
    assert empty.shape == (0, 2) and none.shape == (0,)


def test_refined_key_flow_survives_where_the_coarse_flow_fails_the_paper_rule(photo: np.ndarray) -> None:
    target, current = _pair(photo)
    ga, gb = normalize_gray(target), normalize_gray(current)
    kp_t, d_t = detect_and_describe(target)
    kp_c, d_c = detect_and_describe(current)
    fw = np.zeros((*target.shape[:2], 2), np.float32)
    fw[...] = TRUE + COARSE
    bw = -fw
    paper = select_key_flow(fw, kp_t, kp_c, KeyFlowConfig(), bw, d_t, d_c)
    cfg = KeyFlowConfig(refine=KeypointRefineConfig())
    refined = select_key_flow(fw, kp_t, kp_c, cfg, bw, d_t, d_c, gray_target=ga, gray_current=gb)
    assert len(refined) > 100 and len(refined) > 5 * max(len(paper), 1), (len(refined), len(paper))
    err = np.linalg.norm(refined[:, 2:] - (refined[:, :2] + TRUE), axis=1)
    assert np.median(err) < 0.3  # the current ends are the matched keypoints, each within r of the truth
    with pytest.raises(ValueError, match="gray_target"):
        select_key_flow(fw, kp_t, kp_c, cfg, bw, d_t, d_c)


def test_refine_config_rejects_an_even_window() -> None:
    with pytest.raises(ConfigError, match="window"):
        KeypointRefineConfig(window=20)


def test_a_keypoint_lk_loses_is_still_judged_on_the_raw_flow(photo: np.ndarray) -> None:
    """The flow is exact, but LK sees a blank current image and loses every track: with the fallback
    the key flows are the raw rule's (within the tighter radius), without it there are almost none."""
    target, current = _pair(photo)
    kp_t, d_t = detect_and_describe(target)
    kp_c, d_c = detect_and_describe(current)
    fw = np.zeros((*target.shape[:2], 2), np.float32)
    fw[...] = TRUE
    bw = -fw
    blank = np.full(target.shape[:2], 128, np.uint8)
    paper = select_key_flow(fw, kp_t, kp_c, KeyFlowConfig(radius=1.5), bw, d_t, d_c)

    def keyflow(fallback: float | None) -> np.ndarray:
        cfg = KeyFlowConfig(refine=KeypointRefineConfig(fallback_radius=fallback))
        return select_key_flow(fw, kp_t, kp_c, cfg, bw, d_t, d_c, gray_target=normalize_gray(target),
                               gray_current=blank)

    assert len(paper) > 100
    assert len(keyflow(1.5)) >= 0.95 * len(paper)
    assert len(keyflow(None)) < 0.2 * len(paper)
