"""Change detection: warping, illumination robustness, thresholds, masking, and a rendered scene."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rephoto.change import (
    ChangeConfig,
    compare_pair,
    detect_changes,
    difference_baseline,
    mask_scores,
    threshold_for,
    warp_to_target,
)
from rephoto.errors import ConfigError


def _texture(seed: int, shape=(160, 200)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 1.5)
    base = (base - base.min()) / (base.max() - base.min())
    rgb = np.dstack([0.55 + 0.35 * base, 0.45 + 0.35 * base, 0.35 + 0.3 * base])
    return (255 * np.clip(rgb, 0, 1)).astype(np.uint8)


def _relit(img: np.ndarray, gain: float, gamma: float, seed: int, tint=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Another lighting: global gain and gamma, a smooth illumination ramp, a colour tint, noise."""
    W = img.shape[1]
    ramp = np.linspace(0.7, 1.2, W, dtype=np.float32)[None, :, None]
    x = (img.astype(np.float32) / 255.0) ** gamma * gain * ramp * np.asarray(tint, np.float32)
    x += np.random.default_rng(seed).normal(0, 0.01, x.shape)
    return (255 * np.clip(x, 0, 1)).astype(np.uint8)


def _changed_pair(seed: int = 0):
    target = _texture(seed)
    current = target.copy()
    gt = np.zeros(target.shape[:2], bool)
    # a new object about as bright as what it hides, with its own texture and planks
    crate = _texture(seed + 100)[50:100, 60:120].astype(np.float32) * (1.0, 0.95, 0.9)
    crate[::6] *= 0.6
    current[50:100, 60:120] = crate.astype(np.uint8)
    gt[50:100, 60:120] = True
    return target, _relit(current, 0.55, 1.3, seed, tint=(1.1, 1.0, 0.85)), gt


def test_warp_to_target_shift_and_validity():
    rng = np.random.default_rng(0)
    cur = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    flow = np.zeros((40, 50, 2), np.float32)
    flow[..., 0] = 3.0  # x_current = x_target + 3
    flow[5, 5] = np.nan
    aligned, valid = warp_to_target(cur, flow)
    np.testing.assert_array_equal(aligned[:, :47][valid[:, :47]], cur[:, 3:][valid[:, :47]])
    assert not valid[:, 47:].any() and valid[:, :47].sum() == 40 * 47 - 1 and not valid[5, 5]
    with pytest.raises(ConfigError, match="H×W×2"):
        warp_to_target(cur, flow[..., 0])


def test_detects_object_under_lighting_change_better_than_differencing():
    target, current, gt = _changed_pair()
    res = detect_changes(target, current)
    ours = mask_scores(res.mask, gt)
    base = mask_scores(difference_baseline(target, current), gt)
    assert ours["iou"] > 0.6, ours
    assert ours["iou"] > base["iou"] + 0.2, (ours, base)
    assert res.regions, "no region reported"
    x, y, w, h = res.regions[0].bbox
    assert abs(x - 60) < 10 and abs(y - 50) < 10 and abs(w - 60) < 15 and abs(h - 50) < 15
    assert 0 < res.regions[0].score <= 1 and res.score == pytest.approx(res.mask.mean(), abs=0.02)


def test_lighting_alone_is_not_change():
    target = _texture(3)
    current = _relit(target, 0.5, 1.4, 3, tint=(0.9, 1.0, 1.2))
    res = detect_changes(target, current)
    assert res.score < 0.01 and not res.regions
    assert difference_baseline(target, current).mean() > 0.1  # plain differencing is fooled


def test_sensitivity_and_invalid_mask():
    target, current, gt = _changed_pair(1)
    areas = [detect_changes(target, current, sensitivity=s).mask.sum() for s in (0.1, 0.5, 0.9)]
    assert areas[0] <= areas[1] <= areas[2] and areas[2] > 0
    assert threshold_for(0.0) > threshold_for(0.5) > threshold_for(1.0)
    valid = np.ones(gt.shape, bool)
    valid[:, 40:140] = False  # the warp did not cover the changed area
    res = detect_changes(target, current, valid)
    assert not (res.mask & ~valid).any() and not res.regions
    with pytest.raises(ConfigError, match="sensitivity"):
        detect_changes(target, current, sensitivity=1.5)
    with pytest.raises(ConfigError, match="differ in size"):
        detect_changes(target, current[:-1])
    with pytest.raises(ConfigError, match="uint8"):
        detect_changes(target.astype(np.float32), current)
    with pytest.raises(ConfigError, match="window_sigma"):
        ChangeConfig(window_sigma=0)


@pytest.mark.slow
def test_rendered_scene_change_against_ground_truth():
    pytest.importorskip("moderngl")
    from rephoto.bench.change import scene_changes
    from rephoto.geometry import Intrinsics
    from rephoto.sim.groundtruth import change_mask
    from rephoto.sim.lighting import get_lighting
    from rephoto.sim.render import Renderer
    from rephoto.sim.sites import get_site

    site = get_site("yard")
    K = Intrinsics.from_hfov(240, 180, np.radians(70))
    pose = site.viewpoints["door_1"].camera_pose()
    with Renderer(site, get_lighting("noon")) as r:
        chs = scene_changes(site, pose, K, 0, r)
        target = r.render(pose, K, noise_seed=1).rgb
    assert chs
    gt = change_mask(site, chs, pose, K)
    with Renderer(site, get_lighting("overcast"), chs) as r:
        current = r.render(pose, K, noise_seed=2).rgb
    ours = mask_scores(detect_changes(target, current).mask, gt)
    base = mask_scores(difference_baseline(target, current), gt)
    assert ours["iou"] > 0.4 and ours["recall"] > 0.7, ours
    assert ours["iou"] > base["iou"], (ours, base)


@pytest.mark.slow
def test_bench_change_smoke(tmp_path):
    pytest.importorskip("moderngl")
    import json

    from rephoto.bench.change import BenchChangeConfig, run

    cfg = BenchChangeConfig(sites=("yard",), viewpoints_per_site=1, lightings=("morning",), width=160, height=120)
    rows = run(tmp_path, config=cfg)
    data = json.loads((tmp_path / "change.json").read_text())
    assert (tmp_path / "change.md").is_file() and len(data["rows"]) == len(rows)
    keys = {(r["site"], r["alignment"], r["method"]) for r in rows}
    assert ("all", "dis", "ours") in keys and ("yard", "same_pose", "absdiff_otsu") in keys
    for r in rows:
        assert 0 <= r["precision"] <= 1 and 0 <= r["recall"] <= 1 and 0 <= r["iou"] <= 1
    ours = next(r for r in rows if r["site"] == "all" and r["alignment"] == "same_pose" and r["method"] == "ours")
    base = next(r for r in rows if r["site"] == "all" and r["alignment"] == "same_pose" and r["method"] != "ours")
    assert ours["iou"] > base["iou"]


def test_compare_pair_warps_then_detects():
    target, current, gt = _changed_pair(2)
    moved = np.roll(current, 4, axis=1)  # the new photo sits 4 px to the right
    flow = np.zeros((*target.shape[:2], 2), np.float32)
    flow[..., 0] = 4.0
    aligned, valid, res = compare_pair(target, moved, flow)
    np.testing.assert_array_equal(aligned[:, :-4], current[:, :-4])
    assert not valid[:, -4:].any() and valid[:, :-4].all()
    assert mask_scores(res.mask, gt, valid)["iou"] > 0.6
