"""``rephoto bench night``: the survival ratios and the 2× verdict, on counts made up here, and a tiny run."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from skimage import data

from rephoto.bench import night


def _record(source: str, site: str, light: str, noon: int, lit: int, method: str = "dis") -> dict:
    return {"source": source, "site": site, "viewpoint": "", "lighting": light, "method": method, "kf_noon": noon,
            "kf_lit": lit, "survival": lit / noon}


def test_the_simulator_is_judged_within_2x_of_the_real_photos_per_lighting() -> None:
    records = [_record("real", "strecha", "night", 1000, 300), _record("real", "strecha", "night", 1000, 320),
               _record("sim", "indoor", "night", 1000, 900), _record("sim", "campus", "night", 1000, 250),
               _record("real", "strecha", "dusk", 1000, 600), _record("sim", "campus", "dusk", 1000, 500)]
    rows = {(r["source"], r["site"], r["lighting"]): r for r in night.summarize(records)}
    assert rows[("real", "strecha", "night")]["survival"] == pytest.approx(0.31)
    indoor, campus = rows[("sim", "indoor", "night")], rows[("sim", "campus", "night")]
    assert indoor["sim_over_real"] == pytest.approx(0.9 / 0.31) and indoor["met"] is False  # too kind
    assert campus["met"] is True
    both = rows[("sim", "all", "night")]
    assert both["pairs"] == 2 and both["survival"] == pytest.approx(0.575) and both["met"] is True
    assert rows[("sim", "campus", "dusk")]["met"] is True
    assert math.isnan(rows[("real", "strecha", "night")]["sim_over_real"])


def test_counts_per_pair_against_its_own_noon() -> None:
    """A method that keeps key flows on the clean pair and loses them under heavy noise."""
    from rephoto.stage2.methods import DISMethod

    img = cv2.resize(data.astronaut(), (320, 320))
    shifted = np.roll(img, (2, 3), axis=(0, 1))
    noisy = np.clip(shifted * 0.1 + np.random.default_rng(0).normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    pairs = [{"source": "real", "site": "x", "target": img, "current": {"none": shifted, "dusk": shifted,
                                                                         "night": noisy}}]
    recs = night.count_keyflows(pairs, {"dis": DISMethod()}, "none")
    by = {r["lighting"]: r for r in recs}
    assert by["dusk"]["survival"] == 1.0 and by["dusk"]["kf_noon"] > 100
    assert by["night"]["survival"] < 0.8


def test_the_loop_s_camera_makes_the_simulator_s_night_noisier(monkeypatch: pytest.MonkeyPatch) -> None:
    """One campus pair through the real renderer and camera service: the night frame is the noisier one
    after contrast normalisation, and more so for the sensor gain its EV asks (fewer photons)."""
    from dataclasses import replace

    from rephoto.sim.conditions import CameraEffects
    from rephoto.sim.sites import get_site
    from rephoto.stage2.fusion import noise_level
    from rephoto.stage2.normalize import normalize_gray

    cfg = replace(night.QUICK, sites=("campus",), pairs=1, methods=("dis",))
    (pair,) = night.sim_pairs(cfg)
    assert pair["target"].shape == (480, 640, 3) and set(pair["current"]) == {"noon", "dusk", "night"}
    level = {k: noise_level(normalize_gray(v)) for k, v in pair["current"].items()}
    assert level["night"] > 3 * level["noon"], level
    pose = night.current_poses(get_site("campus"), cfg, np.random.default_rng([cfg.seed, 19, 0]))[0][2]
    monkeypatch.setattr(CameraEffects, "iso_gain", lambda self, ev100, still: 1.0)
    (as_before,) = night.sim_frames("campus", "night", [pose], cfg)
    assert level["night"] > 1.5 * noise_level(normalize_gray(as_before)), level
