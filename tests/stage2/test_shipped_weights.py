"""The KADFP weights this checkout ships: present, small, recorded, and better than doing nothing."""

from __future__ import annotations

import numpy as np
import pytest

from rephoto.stage2.align import align_images
from rephoto.stage2.kadfp.checkpoint import SHIPPED, read_checkpoint
from rephoto.stage2.kadfp.warps import AffineWarp, warp_image
from rephoto.stage2.methods import KADFPInferenceConfig, KADFPMethod, make_method


def test_weights_are_shipped_with_their_record() -> None:
    assert SHIPPED.is_file(), f"{SHIPPED} is missing: train and export it (scripts/train_kadfp_cpu.sh)"
    assert SHIPPED.stat().st_size <= 25e6
    blob = read_checkpoint(SHIPPED)
    assert blob["optimizer"] is None
    rec = blob["extra"]["training"]
    assert "rephoto train kadfp" in rec["command"] and rec["data"] and rec["loss"]["steps"] == blob["step"] > 0
    md = (SHIPPED.parent / "TRAINING.md").read_text()
    assert rec["command"] in md and f"**Steps:** {blob['step']}" in md


@pytest.mark.parametrize("shift", [(4.2, -2.7), (-6.5, 3.1)])
@pytest.mark.parametrize("fused", [False, True])
def test_default_kadfp_recovers_a_small_warp_on_cpu(photo: np.ndarray, shift: tuple[float, float], fused: bool) -> None:
    # no checkpoint given: the shipped one; the network's own flow, and the shipped fused flow
    method = make_method("kadfp", kadfp=None if fused else KADFPInferenceConfig(fuse=None))
    assert isinstance(method, KADFPMethod)
    a = 0.02
    T = AffineWarp(np.array([[np.cos(a), -np.sin(a), shift[0]], [np.sin(a), np.cos(a), shift[1]]]))
    current, _ = warp_image(photo, T, photo.shape[:2])
    res = align_images(photo, current, method)
    ys, xs = np.mgrid[0 : photo.shape[0], 0 : photo.shape[1]]
    pts = np.stack([xs, ys], -1).reshape(-1, 2).astype(np.float64)
    truth = (T.forward(pts) - pts).reshape(*photo.shape[:2], 2)
    inner = np.zeros(photo.shape[:2], bool)
    inner[24:-24, 24:-24] = True
    epe = np.linalg.norm(res.flow - truth, axis=-1)[inner]
    zero = np.linalg.norm(truth, axis=-1)[inner]
    assert np.median(epe) < (0.1 if fused else 0.5) * np.median(zero), (np.median(epe), np.median(zero))


def test_default_kadfp_sees_no_motion_between_identical_photos(photo: np.ndarray) -> None:
    method = make_method("kadfp", kadfp=KADFPInferenceConfig(fuse=None))  # the network alone
    fw, _ = method.flow_pair(photo, photo)
    # measured 0.24 px (the 1,400-step weights shipped at first: 0.63)
    assert np.median(np.linalg.norm(fw, axis=-1)) < 0.4
    res = align_images(photo, photo, method)
    assert res.n_keyflow >= 450 and res.e_kpa < 0.1  # measured 631 key flows (the first weights: 423)
