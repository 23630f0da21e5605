from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rephoto.errors import RephotoError
from rephoto.stage2.align import align_images
from rephoto.stage2.flowops import resize_flow, sample_flow
from rephoto.stage2.kadfp.checkpoint import CheckpointError, load_model, save_checkpoint
from rephoto.stage2.kadfp.config import MODEL_PRESETS
from rephoto.stage2.kadfp.model import KADFP
from rephoto.stage2.kadfp.warps import AffineWarp, warp_image
from rephoto.stage2.methods import (
    AlignmentFailed,
    DISMethod,
    KADFPInferenceConfig,
    KADFPMethod,
    SIFTMethod,
    make_method,
)

WARPS = {
    "translation": np.array([[1.0, 0.0, 6.3], [0.0, 1.0, -4.7]]),
    "affine": np.array([[1.02 * np.cos(0.04), -np.sin(0.04), 5.2], [np.sin(0.04), 1.02 * np.cos(0.04), -3.1]]),
}


@pytest.mark.parametrize("warp", sorted(WARPS))
@pytest.mark.parametrize("method", [DISMethod, SIFTMethod])
def test_baselines_recover_known_warp(photo: np.ndarray, warp: str, method: type) -> None:
    T = AffineWarp(WARPS[warp])
    current, _ = warp_image(photo, T, photo.shape[:2])
    res = align_images(photo, current, method())
    kf = res.keyflow
    assert len(kf) > 100
    err = np.linalg.norm(kf[:, 2:] - T.forward(kf[:, :2]), axis=1)
    assert np.median(err) < 0.5
    true_e = np.linalg.norm(T.forward(kf[:, :2]) - kf[:, :2], axis=1).mean()
    assert res.e_kpa == pytest.approx(true_e, abs=0.5)
    assert res.flow.shape == (*photo.shape[:2], 2) and res.flow.dtype == np.float32


def test_dis_handles_different_image_sizes(photo: np.ndarray) -> None:
    """Current is the target shifted and downscaled 0.75×: flow lands in the current's pixels."""
    T = AffineWarp(np.array([[1.0, 0.0, 4.0], [0.0, 1.0, 2.0]]))
    shifted, _ = warp_image(photo, T, photo.shape[:2])
    current = cv2.resize(shifted, (192, 192), interpolation=cv2.INTER_AREA)
    fw, bw = DISMethod().flow_pair(photo, current)
    assert fw.shape == (256, 256, 2) and bw.shape == (192, 192, 2)
    pts = np.array([[128.0, 128.0], [80.0, 150.0], [170.0, 90.0]])
    expect = (T.forward(pts) + 0.5) * 0.75 - 0.5
    np.testing.assert_allclose(pts + sample_flow(fw, pts), expect, atol=0.6)


def test_resize_flow_identity_and_scale() -> None:
    f = np.zeros((20, 30, 2), np.float32)
    np.testing.assert_allclose(resize_flow(f, (40, 60), (20, 30), (40, 60)), 0.0, atol=1e-5)
    # same-size images, flow computed at half resolution: a 2 px small shift is 4 px full
    f[...] = (2.0, -1.0)
    full = resize_flow(f, (40, 60), (20, 30), (40, 60))
    np.testing.assert_allclose(full[10, 10], (4.0, -2.0), atol=1e-4)


def test_sift_fails_cleanly_on_blank_images() -> None:
    blank = np.full((64, 64, 3), 128, np.uint8)
    with pytest.raises(AlignmentFailed, match="sift"):
        SIFTMethod().flow_pair(blank, blank)
    assert issubclass(AlignmentFailed, RephotoError)


def test_kadfp_method_with_tiny_random_model(photo: np.ndarray) -> None:
    torch.manual_seed(0)
    m = KADFPMethod(KADFP(MODEL_PRESETS["tiny"]))
    small = cv2.resize(photo, (100, 90))
    fw, bw = m.flow_pair(photo, small)
    assert fw.shape == (256, 256, 2) and bw.shape == (90, 100, 2)
    assert np.isfinite(fw).all() and np.isfinite(bw).all()
    assert m.keyflow.refine is not None  # KADFP's key flow is LK-refined by default...
    assert KADFPMethod(m.model, KADFPInferenceConfig(refine=None)).keyflow.refine is None  # ...or the paper's rule
    assert DISMethod.keyflow.refine is None and SIFTMethod.keyflow.refine is None


def test_kadfp_backward_flow_skips_the_variational_refinement(photo: np.ndarray) -> None:
    """The backward flow (read only at keypoints, LK-refined there) is not refined variationally by default:
    the forward flow is the same with or without it, the backward one is not."""
    torch.manual_seed(0)
    model = KADFP(MODEL_PRESETS["tiny"])
    shifted = np.roll(photo, (3, -4), axis=(0, 1))
    shipped = KADFPMethod(model)
    fuse = shipped.cfg.fuse
    assert fuse is not None and not fuse.backward_variational
    both = KADFPMethod(model, KADFPInferenceConfig(fuse=dataclasses.replace(fuse, backward_variational=True)))
    fw, bw = shipped.flow_pair(photo, shifted)
    fw2, bw2 = both.flow_pair(photo, shifted)
    np.testing.assert_array_equal(fw, fw2)
    assert np.abs(bw - bw2).max() > 1e-3


def test_kadfp_queued_beside_other_work_gives_the_same_flows(photo: np.ndarray) -> None:
    """``queue`` + ``finish`` on a lane shared with other work (as ``align_images`` runs it) equals
    ``flow_pair``, and the pair's DIS runs are queued ahead of work queued after them."""
    torch.manual_seed(0)
    m = KADFPMethod(KADFP(MODEL_PRESETS["tiny"]))
    shifted = np.roll(photo, (2, 5), axis=(0, 1))
    order: list[str] = []
    with ThreadPoolExecutor(max_workers=1) as side:
        q = m.queue(photo, shifted, side)
        side.submit(order.append, "other").result()
        assert q.dis_fw is not None and q.dis_fw.done() and q.dis_bw is not None and q.dis_bw.done()
        fw, bw = m.finish(q, side)
    ref_fw, ref_bw = m.flow_pair(photo, shifted)
    np.testing.assert_array_equal(fw, ref_fw)
    np.testing.assert_array_equal(bw, ref_bw)
    assert order == ["other"]


def test_kadfp_without_checkpoint_names_training_command(tmp_path: Path, monkeypatch) -> None:
    from rephoto.stage2.kadfp import checkpoint

    monkeypatch.setattr(checkpoint, "SHIPPED", tmp_path / "none" / "kadfp.pt")  # a checkout without weights
    with pytest.raises(CheckpointError, match="rephoto train kadfp"):
        make_method("kadfp", None)
    with pytest.raises(CheckpointError, match=r"missing\.pt.*rephoto train kadfp"):
        make_method("kadfp", tmp_path / "missing.pt")
    with pytest.raises(RephotoError, match="unknown alignment method"):
        make_method("orb")


def test_corrupt_or_mismatched_checkpoint(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"bad\.pt is corrupt"):
        load_model(bad)
    good = tmp_path / "good.pt"
    save_checkpoint(good, KADFP(MODEL_PRESETS["tiny"]), MODEL_PRESETS["tiny"], step=3)
    model, blob = load_model(good)
    assert blob["step"] == 3 and not model.training
    with pytest.raises(CheckpointError, match="different model config"):
        load_model(good, MODEL_PRESETS["small"])
    # weights that do not fit the stored config
    blob = torch.load(good, weights_only=True)
    blob["model_config"] = MODEL_PRESETS["small"].to_dict()
    torch.save(blob, tmp_path / "mixed.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(tmp_path / "mixed.pt")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a KADFP checkpoint"):
        load_model(tmp_path / "other.pt")


@pytest.mark.parametrize("method", [DISMethod, SIFTMethod])
def test_baselines_survive_a_night_view(photo: np.ndarray, method: type) -> None:
    """Current view shifted and darkened to a noisy night image (mean ~13/255): contrast
    normalisation still yields key flow close to the true shift."""
    T = AffineWarp(WARPS["translation"])
    cur, _ = warp_image(photo, T, photo.shape[:2])
    x = (cur / 255.0) ** 1.3 * 0.15 * np.array([0.8, 0.9, 1.2])
    x = x + np.random.default_rng(0).normal(0.0, 0.01, cur.shape)
    night = (np.clip(x, 0, 1) * 255).astype(np.uint8)
    assert night.mean() < 20
    res = align_images(photo, night, method())
    assert res.n_keyflow > 50
    err = np.linalg.norm(res.keyflow[:, 2:] - T.forward(res.keyflow[:, :2]), axis=1)
    assert np.median(err) < 1.0
    assert res.e_kpa == pytest.approx(np.hypot(6.3, 4.7), abs=0.5)


def test_kadfp_and_its_bench_variants_queue_their_side_work_and_dis_does_not(photo: np.ndarray) -> None:
    from rephoto.bench.align_methods import with_keyflow
    from rephoto.stage2.methods import DISMethod, SideQueued

    m = KADFPMethod(KADFP(MODEL_PRESETS["tiny"]))
    assert isinstance(m, SideQueued) and isinstance(with_keyflow(m, "v", m.keyflow), SideQueued)
    assert not isinstance(DISMethod(), SideQueued) and not isinstance(with_keyflow(DISMethod(), "v", m.keyflow),
                                                                       SideQueued)
