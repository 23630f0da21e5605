"""The real_warps suite's viewpoint changes and lighting strengths (bench.align_warps, bench.lighting)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data

from rephoto.bench import align as bench
from rephoto.bench.align_targets import warp_targets
from rephoto.bench.align_warps import WARP_CLASSES, perspective_homography, view_change
from rephoto.bench.lighting import relight
from rephoto.errors import ConfigError
from rephoto.stage2.kadfp.warps import AffineWarp, HomographyWarp


def test_perspective_looks_at_the_same_point_with_a_keystone() -> None:
    h, w = 480, 640
    H = perspective_homography(h, w, direction=0.0)
    warp = HomographyWarp(H)
    centre = np.array([[(w - 1) / 2, (h - 1) / 2]])
    np.testing.assert_allclose(warp.forward(centre), centre, atol=1e-6)  # re-aimed at the centre point
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    np.testing.assert_allclose(warp.inverse(warp.forward(corners)), corners, atol=1e-6)
    moved = warp.forward(corners) - corners
    assert abs(H[2, 0]) > 1e-5  # projective, not affine
    assert np.linalg.norm(moved, axis=1).max() > 10  # a 0.5 m offset at 5 m moves the corners visibly
    left, right = np.linalg.norm(moved[[0, 2]], axis=1).mean(), np.linalg.norm(moved[[1, 3]], axis=1).mean()
    assert abs(left - right) > 2  # one side nearer than the other


@pytest.mark.parametrize("seed", range(5))
def test_rotation_and_zoom_classes_are_in_their_ranges(seed: int) -> None:
    rot = view_change(np.random.default_rng(seed), 480, 640, "rotation")
    zoom = view_change(np.random.default_rng(seed), 480, 640, "zoom")
    assert isinstance(rot, AffineWarp) and isinstance(zoom, AffineWarp)
    angle = math.degrees(math.atan2(rot.M[1, 0], rot.M[0, 0]))
    assert 5.0 <= abs(angle) <= 15.0
    scale = math.sqrt(abs(np.linalg.det(zoom.M[:, :2])))
    assert 0.8 <= scale <= 0.91 or 1.1 <= scale <= 1.25


def test_unknown_warp_class_names_the_field() -> None:
    with pytest.raises(ConfigError, match="warp_classes"):
        view_change(np.random.default_rng(0), 10, 10, "spin")
    with pytest.raises(ConfigError, match="suites"):
        bench.AlignBenchConfig(suites=("sim", "nope"))


def test_shadow_and_white_balance_strengths_are_ordered() -> None:
    img = np.full((64, 64, 3), 200, np.uint8)
    dark = {k: relight(img, k, np.random.default_rng(1)).astype(float).min(axis=(0, 1)).mean()
            for k in ("shadow_soft", "shadow", "shadow_deep")}
    assert dark["shadow_soft"] > dark["shadow"] > dark["shadow_deep"]  # the same edge, less light in it
    cast = {k: np.subtract(*relight(img, k, np.random.default_rng(1)).reshape(-1, 3).mean(0)[[0, 2]])
            for k in ("white_balance_4000k", "white_balance", "white_balance_2500k")}
    assert 0 < cast["white_balance_4000k"] < cast["white_balance"] < cast["white_balance_2500k"]


def test_real_warp_cases_label_every_class_and_lighting_with_exact_gt(tmp_path: Path) -> None:
    real = tmp_path / "real"
    (real / "sacre_coeur" / "mapping").mkdir(parents=True)
    cv2.imwrite(str(real / "sacre_coeur" / "mapping" / "x.jpg"), cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR))
    cfg = replace(bench.tiny_config(), warp_photos=1, real_long_side=256, warp_lightings=("none", "night"))
    cases = bench.real_warp_cases(real, cfg)
    assert [c[0] for c in cases] == [f"{k}/{light}" for k in WARP_CLASSES for light in ("none", "night")]
    ys, xs = np.mgrid[0:256, 0:256].astype(np.float32)
    for cond, target, current, gt, valid, _ in cases[::2]:  # the "none" lighting: geometry only
        back = cv2.remap(current, xs + gt[..., 0], ys + gt[..., 1], cv2.INTER_LINEAR).astype(float)
        m = valid.copy()
        m[:8], m[-8:], m[:, :8], m[:, -8:] = False, False, False, False
        err_gt = np.abs(back[m] - target[m]).mean()
        err_zero = np.abs(current[m].astype(float) - target[m]).mean()
        assert err_gt < 0.3 * err_zero, cond
    assert bench.warp_labels("zoom/night") == ("zoom/night", "zoom/*", "*/night")


def _warp_row(cond: str, method: str, epe: float, worse: float = float("nan")) -> dict:
    return {"suite": "real_warps", "condition": cond, "method": method, "config": "", "note": "",
            "epe_median_px": epe, "worse_pairs": worse}


def test_warp_targets_per_class_and_lighting() -> None:
    rows = [_warp_row("rotation/*", "dis", 0.40), _warp_row("rotation/*", "kadfp", 0.42, 0),
            _warp_row("*/night", "dis", 1.0), _warp_row("*/night", "kadfp", 0.7, 1),
            _warp_row("rotation/night", "kadfp", 0.1, 0)]
    get = {(r["condition"], r["method"], k): r[k] for r in rows for k in ("epe_median_px", "worse_pairs")}
    t = {x["target"]: x["met"] for x in warp_targets(rows, lambda _s, c, m, k: get.get((c, m, k), float("nan")))}
    assert t == {"real warps, rotation/*: median dense error <= 1× DIS's": False,
                 "real warps, rotation/*: no pair worse than its best candidate (DIS, network)": True,
                 "real warps, */night: median dense error <= 0.8× DIS's": True,
                 "real warps, */night: no pair worse than its best candidate (DIS, network)": False}
