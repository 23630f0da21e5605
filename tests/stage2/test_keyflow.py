from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.stage2.imageio import read_rgb
from rephoto.stage2.keyflow import KeyFlowConfig, e_kpa, select_key_flow
from rephoto.stage2.keypoints import SiftConfig, detect_keypoints
from rephoto.stage2.normalize import normalize_gray

SHIFT = np.array([4.0, -3.0])


def _flow(h: int = 50, w: int = 60, shift: np.ndarray = SHIFT) -> np.ndarray:
    f = np.zeros((h, w, 2), np.float32)
    f[...] = shift
    return f


def test_rule_on_known_shift() -> None:
    kp_t = np.array([[10.0, 10.0], [20.0, 30.0], [40.0, 20.0], [70.0, 5.0]])  # last one off-grid
    kp_c = np.array([[14.5, 7.0], [24.0, 27.0], [46.0, 17.0]])  # 0.5 px, 0 px, 2 px off
    cfg = KeyFlowConfig(radius=1.0, fb_threshold=0.0)
    kf = select_key_flow(_flow(), kp_t, kp_c, cfg)
    np.testing.assert_allclose(kf, [[10, 10, 14.5, 7], [20, 30, 24, 27]])
    kf_flow_end = select_key_flow(_flow(), kp_t, kp_c, KeyFlowConfig(radius=1.0, fb_threshold=0.0, endpoint="flow"))
    np.testing.assert_allclose(kf_flow_end[:, 2:], kp_t[:2] + SHIFT)
    # a wider radius admits the 2 px one
    assert len(select_key_flow(_flow(), kp_t, kp_c, KeyFlowConfig(radius=2.5, fb_threshold=0.0))) == 3


def test_forward_backward_check_rejects_inconsistent_flow() -> None:
    kp_t = np.array([[10.0, 10.0], [30.0, 30.0]])
    kp_c = kp_t + SHIFT
    bw = _flow(shift=-SHIFT)
    bw[20:35, 30:40] += 5.0  # the backward flow disagrees around the second point's end
    cfg = KeyFlowConfig(radius=1.0, fb_threshold=1.0)
    kf = select_key_flow(_flow(), kp_t, kp_c, cfg, flow_bw=bw)
    np.testing.assert_allclose(kf[:, :2], kp_t[:1])
    assert len(select_key_flow(_flow(), kp_t, kp_c, cfg, flow_bw=_flow(shift=-SHIFT))) == 2


def test_one_target_per_current_keypoint() -> None:
    kp_t = np.array([[10.0, 10.0], [10.5, 10.0]])
    kp_c = np.array([[14.4, 7.0]])
    kf = select_key_flow(_flow(), kp_t, kp_c, KeyFlowConfig(radius=1.0, fb_threshold=0.0))
    np.testing.assert_allclose(kf, [[10.5, 10.0, 14.4, 7.0]])


def test_e_kpa_known_numbers() -> None:
    kf = np.array([[0, 0, 3, 4], [10, 10, 10, 11], [5, 5, 5, 5]], np.float32)
    assert e_kpa(kf) == pytest.approx((5 + 1 + 0) / 3)
    assert math.isnan(e_kpa(np.zeros((0, 4))))
    assert e_kpa(select_key_flow(_flow(shift=np.zeros(2)), [[5, 5], [9, 9]], [[5, 5], [9, 9]])) == 0.0


def test_contrast_normalisation_recovers_keypoints_at_night(photo: np.ndarray) -> None:
    night = (photo.astype(np.float32) * 0.08).astype(np.uint8)
    g = normalize_gray(night)
    assert g.std() > 4 * night.std()
    cfg = SiftConfig()
    sift = cv2.SIFT_create(contrastThreshold=cfg.contrast_threshold)
    raw = len(sift.detect(cv2.cvtColor(night, cv2.COLOR_RGB2GRAY), None))
    n_norm = len(detect_keypoints(night, cfg))
    assert n_norm > 100 and n_norm > 2 * raw


def test_real_night_view_yields_keypoints(real_dir: Path) -> None:
    night = read_rgb(real_dir / "sacre_coeur" / "day_night" / "night.jpg")
    assert len(detect_keypoints(night)) > 200


def test_descriptor_check_drops_flow_ends_on_unlike_keypoints() -> None:
    kp_t = np.array([[10.0, 10.0], [20.0, 30.0]])
    kp_c = kp_t + SHIFT
    rng = np.random.default_rng(0)
    desc_t = (rng.exponential(20, (2, 128)) * (rng.random((2, 128)) < 0.3)).astype(np.float32)  # sparse, SIFT-like
    desc_c = desc_t.copy()
    desc_c[1] = np.roll(desc_t[1], 17)  # the second landing keypoint is some other feature
    cfg = KeyFlowConfig(radius=1.0, fb_threshold=0.0)
    kf = select_key_flow(_flow(), kp_t, kp_c, cfg, desc_target=desc_t, desc_current=desc_c)
    np.testing.assert_allclose(kf[:, :2], kp_t[:1])
    paper = KeyFlowConfig(radius=1.0, fb_threshold=0.0, max_descriptor_distance=None)
    assert len(select_key_flow(_flow(), kp_t, kp_c, paper, desc_target=desc_t, desc_current=desc_c)) == 2
    with pytest.raises(ConfigError, match="max_descriptor_distance"):
        KeyFlowConfig(max_descriptor_distance=3.0)


def test_wrong_flow_gets_no_false_alignment(photo: np.ndarray) -> None:
    """Zero flow on a pair shifted by 9 px: the paper's rule still finds 'key flows' with a small E_kpa."""
    from rephoto.stage2.keypoints import detect_and_describe

    big = cv2.resize(photo, (512, 512))
    target, current = big[40:440, 40:440], big[46:446, 33:433]  # content moves by (+7, -6) px
    kp_t, d_t = detect_and_describe(target)
    kp_c, d_c = detect_and_describe(current)
    zero = np.zeros((*target.shape[:2], 2), np.float32)
    paper = select_key_flow(zero, kp_t, kp_c, KeyFlowConfig(max_descriptor_distance=None), zero, d_t, d_c)
    checked = select_key_flow(zero, kp_t, kp_c, KeyFlowConfig(), zero, d_t, d_c)
    true = np.zeros_like(zero)
    true[...] = (7.0, -6.0)
    right = select_key_flow(true, kp_t, kp_c, KeyFlowConfig(), -true, d_t, d_c)
    assert len(paper) > 20 and e_kpa(paper) < 2.5  # the false "aligned"
    assert len(checked) < 0.25 * len(paper)
    assert len(right) > 3 * len(checked) and e_kpa(right) > 8.0


def test_traced_ends_need_no_current_keypoint_and_match_as_the_whole_rule() -> None:
    """``trace_ends`` (run before the current SIFT is known) then ``match_ends`` is ``select_key_flow``."""
    from rephoto.stage2.keyflow import match_ends, trace_ends

    kp_t = np.array([[10.0, 10.0], [20.0, 30.0], [40.0, 20.0], [70.0, 5.0]])  # last one off-grid
    bw = _flow(shift=-SHIFT)
    bw[12:22, 40:50] += 3.0  # the round trip of the third (its end at 44, 17) fails
    cfg = KeyFlowConfig(radius=1.0, fb_threshold=1.0)
    traced = trace_ends(_flow(), kp_t, cfg, flow_bw=bw)
    assert traced.inside.tolist() == [True, True, True, False]
    assert traced.back.tolist() == [True, True, False]
    kp_c = np.array([[14.5, 7.0], [24.0, 27.0], [44.0, 17.0]])
    np.testing.assert_array_equal(match_ends(traced, kp_c, cfg), select_key_flow(_flow(), kp_t, kp_c, cfg, flow_bw=bw))
    np.testing.assert_allclose(match_ends(traced, kp_c, cfg)[:, :2], kp_t[:2])
    assert len(match_ends(traced, kp_c[:1], cfg)) == 1 and len(match_ends(traced, np.zeros((0, 2)), cfg)) == 0
