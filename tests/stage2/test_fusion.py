from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from rephoto.errors import ConfigError
from rephoto.stage2.fusion import (
    DenseFusionConfig,
    NoiseAwareConfig,
    VariationalConfig,
    census,
    census_cost,
    dis_flow,
    fuse_flows,
    fuse_with_dis,
    noise_level,
    residual_flow,
    select_flows,
    variational_refine,
    warp_by_flow,
)
from rephoto.stage2.kadfp.config import MODEL_PRESETS
from rephoto.stage2.kadfp.model import KADFP
from rephoto.stage2.kadfp.warps import AffineWarp, warp_image
from rephoto.stage2.methods import KADFPInferenceConfig, KADFPMethod
from rephoto.stage2.normalize import normalize_gray

SHIFT = (3.0, -2.0)  # current = target shifted by this: x_current = x_target + SHIFT


def _pair(photo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised grey target and current (target shifted by SHIFT), and the true flow."""
    T = AffineWarp(np.array([[1.0, 0.0, SHIFT[0]], [0.0, 1.0, SHIFT[1]]]))
    current, _ = warp_image(photo, T, photo.shape[:2])
    true = np.broadcast_to(np.array(SHIFT, np.float32), (*photo.shape[:2], 2)).copy()
    return normalize_gray(photo), normalize_gray(current), true


def test_census_ignores_a_monotonic_brightness_change() -> None:
    rng = np.random.default_rng(0)
    g = rng.integers(0, 200, (40, 50)).astype(np.uint8)
    brighter = (g.astype(np.int32) * 5 // 4 + 3).astype(np.uint8)  # strictly increasing on 0..199
    np.testing.assert_array_equal(census(g), census(brighter))
    assert census(255 - g).any() and not np.array_equal(census(g), census(255 - g))  # an inversion is not ignored


def test_census_cost_is_lowest_at_the_true_flow(photo: np.ndarray) -> None:
    a, b, true = _pair(photo)
    ca = census(a)
    inner = (slice(20, -20), slice(20, -20))
    right = census_cost(ca, b, true, 15)[inner].mean()
    for off in ((1.0, 0.0), (0.0, 2.0), (-3.0, -3.0)):
        assert census_cost(ca, b, true + np.array(off, np.float32), 15)[inner].mean() > 1.3 * right


def test_fuse_flows_keeps_the_right_candidate_in_each_half(photo: np.ndarray) -> None:
    a, b, true = _pair(photo)
    wrong = true + np.array((2.5, 1.5), np.float32)
    left = np.zeros(a.shape, bool)
    left[:, : a.shape[1] // 2] = True
    right_on_left = np.where(left[..., None], true, wrong)
    right_on_right = np.where(left[..., None], wrong, true)
    fused, choice = fuse_flows(a, b, [right_on_left, right_on_right], DenseFusionConfig(window=15))
    err = np.linalg.norm(fused - true, axis=-1)[10:-10, 10:-10]
    assert (err < 1e-6).mean() > 0.9
    assert (choice[:, :100] == 0).mean() > 0.9 and (choice[:, -100:] == 1).mean() > 0.9


def test_select_flows_keeps_the_least_cost_candidate_per_pixel_and_the_earlier_on_ties() -> None:
    rng = np.random.default_rng(3)
    flows = [rng.normal(size=(5, 7, 2)).astype(np.float32) for _ in range(3)]
    costs = [rng.integers(0, 4, (5, 7)).astype(np.float32) for _ in range(3)]  # many ties
    costs[2][0, 0] = np.inf
    fused, choice = select_flows(flows, costs)
    want = np.argmin(np.stack(costs), axis=0)  # the first of equal minima
    np.testing.assert_array_equal(choice, want)
    np.testing.assert_array_equal(fused, np.take_along_axis(np.stack(flows), want[None, ..., None], axis=0)[0])
    assert fused.dtype == np.float32 and choice[0, 0] != 2


def test_residual_flow_corrects_an_offset_flow(photo: np.ndarray) -> None:
    a, b, true = _pair(photo)
    off = true + np.array((1.6, -1.2), np.float32)
    fixed = residual_flow(a, b, off, "medium")
    inner = (slice(16, -16), slice(16, -16))
    assert np.median(np.linalg.norm(fixed - true, axis=-1)[inner]) < 0.3
    # the warp the residual is measured on: b sampled at x + true flow is a, away from the borders
    assert np.abs(warp_by_flow(b, true).astype(int) - a.astype(int))[inner].mean() < 4


def test_kadfp_fusion_recovers_a_shift_a_random_network_misses(photo: np.ndarray) -> None:
    torch.manual_seed(0)
    model = KADFP(MODEL_PRESETS["tiny"])
    T = AffineWarp(np.array([[1.0, 0.0, SHIFT[0]], [0.0, 1.0, SHIFT[1]]]))
    current, _ = warp_image(photo, T, photo.shape[:2])
    inner = (slice(16, -16), slice(16, -16))

    def epe(cfg: KADFPInferenceConfig) -> tuple[float, float]:
        fw, bw = KADFPMethod(model, cfg).flow_pair(photo, current)
        assert fw.shape == bw.shape == (*photo.shape[:2], 2)
        shift = np.array(SHIFT)
        errors = (np.linalg.norm(f - s, axis=-1)[inner].mean() for f, s in ((fw, shift), (bw, -shift)))
        return tuple(map(float, errors))

    assert min(epe(KADFPInferenceConfig(fuse=None))) > 1.5  # an untrained network's flows are far off
    assert max(epe(KADFPInferenceConfig())) < 0.5  # the fused flows, both ways, are not
    # the backward flow without DIS alone as a candidate: the network's DIS residual still fixes it
    with_dis_backward = KADFPInferenceConfig(fuse=DenseFusionConfig(dis_backward=True))
    assert max(epe(with_dis_backward)) < 0.5


@pytest.mark.parametrize(
    "kw", [{"window": 4}, {"long_side": 8}, {"dis_preset": "slow"}, {"residual_preset": ""}, {"dis_gate": 0}]
)
def test_fusion_config_rejects_bad_values(kw: dict) -> None:
    with pytest.raises(ConfigError, match="DenseFusionConfig"):
        DenseFusionConfig(**kw)


def test_dis_far_from_a_grossly_wrong_network_is_kept_where_it_matches_clearly(photo: np.ndarray) -> None:
    """The failure the margin mends: where the network is 30 px off, DIS (right) lies beyond the gate;
    the gate alone would keep the network's or the residual's wrong flow there."""
    a, b, true = _pair(photo)
    network = true.copy()
    network[:, : a.shape[1] // 3] += np.array((30.0, 0.0), np.float32)  # grossly wrong on the left third
    cfg = DenseFusionConfig(window=15, variational=None)
    gated_only = fuse_with_dis(a, b, network, true, DenseFusionConfig(window=15, variational=None, dis_margin=0.0))
    fused = fuse_with_dis(a, b, network, true, cfg)
    left = (slice(20, -20), slice(20, a.shape[1] // 3 - 20))
    err = np.linalg.norm(fused - true, axis=-1)[left]
    assert np.median(err) < 0.05
    assert np.median(np.linalg.norm(gated_only - true, axis=-1)[left]) > 5 * max(np.median(err), 0.05)


def test_variational_refinement_smooths_out_a_noisy_flow(photo: np.ndarray) -> None:
    """What it mends in the fusion: sub-pixel, locally varying error (patch seams, noise)."""
    a, b, true = _pair(photo)
    noise = np.random.default_rng(0).normal(0.0, 1.0, true.shape).astype(np.float32)
    noisy = true + cv2.GaussianBlur(noise, (0, 0), 3)
    refined = variational_refine(a, b, noisy, VariationalConfig())
    inner = (slice(20, -20), slice(20, -20))
    before = np.linalg.norm(noisy - true, axis=-1)[inner].mean()
    after = np.linalg.norm(refined - true, axis=-1)[inner].mean()
    assert after < 0.5 * before, (before, after)


def test_fusion_config_refuses_a_margin_outside_0_1() -> None:
    with pytest.raises(ConfigError, match="dis_margin"):
        DenseFusionConfig(dis_margin=1.5)


def test_noise_level_reads_added_gaussian_noise(photo: np.ndarray) -> None:
    grey = cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY)
    noisy = np.clip(grey + np.random.default_rng(0).normal(0.0, 16.0, grey.shape), 0, 255).astype(np.uint8)
    assert noise_level(grey) < 4.0
    assert abs(noise_level(noisy) - 16.0) < 2.5


def test_under_noise_the_fusion_leans_on_the_network(photo: np.ndarray) -> None:
    """A dark, noisy current photo (contrast-stretched, as normalisation does): DIS fits the noise and
    still wins plain census costs; discounting the noise keeps more of the network's (better) flow."""
    T = AffineWarp(np.array([[1.0, 0.0, SHIFT[0]], [0.0, 1.0, SHIFT[1]]]))
    current, _ = warp_image(photo, T, photo.shape[:2])
    rng = np.random.default_rng(0)
    dark = np.clip(current * 0.05 + rng.normal(0.0, 2.0, current.shape), 0, 255).astype(np.uint8)
    a, b = normalize_gray(photo), normalize_gray(dark)
    true = np.broadcast_to(np.array(SHIFT, np.float32), (*photo.shape[:2], 2))
    network = true + cv2.GaussianBlur(rng.normal(0.0, 3.0, true.shape).astype(np.float32), (0, 0), 8)
    dis = dis_flow(a, b, "medium")
    cfg = DenseFusionConfig(window=15, variational=None)
    inner = (slice(20, -20), slice(20, -20))

    def err(flow: np.ndarray) -> float:
        return float(np.linalg.norm(flow - true, axis=-1)[inner].mean())

    assert noise_level(b) > 10.0
    aware = err(fuse_with_dis(a, b, network, dis, cfg))
    plain = err(fuse_with_dis(a, b, network, dis, replace(cfg, noise=None)))
    assert aware < 0.75 * plain, (aware, plain)
    assert err(network) < err(dis)  # the premise: here the network is the better candidate


def test_noise_config_refuses_bad_values() -> None:
    with pytest.raises(ConfigError, match="NoiseAwareConfig"):
        NoiseAwareConfig(network_preference=2.0)
    with pytest.raises(ConfigError, match="NoiseAwareConfig"):
        NoiseAwareConfig(min_blur_px=2.0, max_blur_px=1.0)
