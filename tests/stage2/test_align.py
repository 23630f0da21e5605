from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rephoto.errors import InputFileError
from rephoto.stage2.align import (
    TargetFeatureCache,
    align_files,
    align_images,
    image_features,
    overlay_image,
    read_keyflow_csv,
)
from rephoto.stage2.fusion import DenseFusionConfig
from rephoto.stage2.kadfp.checkpoint import CheckpointError
from rephoto.stage2.kadfp.warps import AffineWarp, warp_image
from rephoto.stage2.keyflow import KeyFlowConfig
from rephoto.stage2.refine import KeypointRefineConfig


def _write(path: Path, img: np.ndarray) -> Path:
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return path


def test_align_files_writes_outputs(tmp_path: Path, photo: np.ndarray) -> None:
    T = AffineWarp(np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 2.0]]))
    cur, _ = warp_image(photo, T, photo.shape[:2])
    t = _write(tmp_path / "target.png", photo)
    c = _write(tmp_path / "current.png", cur)
    res = align_files(t, c, tmp_path / "out", method="dis")
    flow = np.load(res.flow_path)
    assert flow.shape == (256, 256, 2) and flow.dtype == np.float32
    np.testing.assert_allclose(np.median(flow.reshape(-1, 2), axis=0), (3.0, 2.0), atol=0.3)
    assert res.keyflow_path.read_text().splitlines()[0] == "x_target,y_target,x_current,y_current"
    kf = read_keyflow_csv(res.keyflow_path)
    assert len(kf) == res.n_keyflow > 50
    summary = json.loads(res.result_path.read_text())
    assert summary["method"] == "dis" and summary["n_keyflow"] == res.n_keyflow
    assert summary["e_kpa"] == pytest.approx(np.hypot(3.0, 2.0), abs=0.3)
    assert summary["seconds"] > 0
    ov = cv2.imread(str(res.overlay_path))
    assert ov.shape == (256, 256, 3)


def test_overlay_colours(photo: np.ndarray) -> None:
    kf = np.array([[20.0, 20.0, 60.25, 9.75]])  # current end at (121, 20) on the target grid
    ov = overlay_image(photo, photo[::2, ::2].copy(), kf)  # current at half size
    assert ov.shape == photo.shape
    assert (ov == (255, 0, 0)).all(-1).sum() > 100  # target edges, red
    assert (ov == (0, 0, 255)).all(-1).sum() > 100  # current edges, blue
    assert (ov[20, 21:120] == (0, 255, 0)).all()
    assert not (ov[20, 130:140] == (0, 255, 0)).all()


def test_bad_inputs(tmp_path: Path, photo: np.ndarray, monkeypatch) -> None:
    from rephoto.stage2.kadfp import checkpoint

    monkeypatch.setattr(checkpoint, "SHIPPED", tmp_path / "none" / "kadfp.pt")  # a checkout without weights
    t = _write(tmp_path / "t.png", photo)
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "junk.png").write_bytes(b"this is not an image")
    with pytest.raises(InputFileError, match=r"empty\.png is empty"):
        align_files(t, tmp_path / "empty.png", tmp_path / "o", method="dis")
    with pytest.raises(InputFileError, match=r"junk\.png could not be decoded"):
        align_files(tmp_path / "junk.png", t, tmp_path / "o", method="dis")
    with pytest.raises(InputFileError, match=r"nope\.png does not exist"):
        align_files(t, tmp_path / "nope.png", tmp_path / "o", method="sift")
    with pytest.raises(CheckpointError, match="rephoto train kadfp"):
        align_files(t, t, tmp_path / "o")  # default method kadfp, no checkpoint


class _CoarseShift:
    """A flow method that knows the shift only to ~2.6 px (as KADFP's 320 px flow at 640 px)."""

    name = "coarse"

    def __init__(self, shift: tuple[float, float], keyflow: KeyFlowConfig) -> None:
        self.shift, self.keyflow = np.array(shift, np.float32), keyflow

    def flow_pair(self, target: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fw = np.zeros((*target.shape[:2], 2), np.float32)
        fw[...] = self.shift + (2.4, 1.0)
        return fw, -fw


def test_align_images_uses_the_methods_own_key_flow_rule(photo: np.ndarray) -> None:
    T = AffineWarp(np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 2.0]]))
    cur, _ = warp_image(photo, T, photo.shape[:2])
    paper = align_images(photo, cur, _CoarseShift((3.0, 2.0), KeyFlowConfig()))
    refined = align_images(photo, cur, _CoarseShift((3.0, 2.0), KeyFlowConfig(refine=KeypointRefineConfig())))
    assert refined.n_keyflow > 50 and refined.n_keyflow > 4 * max(paper.n_keyflow, 1)
    assert refined.e_kpa == pytest.approx(np.hypot(3.0, 2.0), abs=0.3)
    # an explicit rule overrides the method's
    explicit = KeyFlowConfig(refine=KeypointRefineConfig())
    assert align_images(photo, cur, _CoarseShift((3.0, 2.0), KeyFlowConfig()), explicit).n_keyflow == refined.n_keyflow


def test_cached_target_features_give_the_same_key_flow(photo: np.ndarray) -> None:
    T = AffineWarp(np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 2.0]]))
    cur, _ = warp_image(photo, T, photo.shape[:2])
    method = _CoarseShift((3.0, 2.0), KeyFlowConfig(refine=KeypointRefineConfig()))
    cache = TargetFeatureCache(method.keyflow)
    first = cache(photo)
    assert cache(photo.copy()) is first  # same pixels: reused
    assert cache(cur) is not first  # another target: recomputed
    fresh = align_images(photo, cur, method)
    cached = align_images(photo, cur, method, target_features=cache(photo))
    assert cached.n_keyflow == fresh.n_keyflow > 50
    np.testing.assert_array_equal(cached.keyflow, fresh.keyflow)
    np.testing.assert_array_equal(image_features(photo, method.keyflow).keypoints, cached.kp_target)


def test_align_cli_records_the_key_flow_rule(tmp_path: Path, photo: np.ndarray) -> None:
    import torch

    from rephoto.cli import main
    from rephoto.stage2.kadfp.checkpoint import save_checkpoint
    from rephoto.stage2.kadfp.config import MODEL_PRESETS
    from rephoto.stage2.kadfp.model import KADFP

    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "ckpt.pt", KADFP(MODEL_PRESETS["tiny"]), MODEL_PRESETS["tiny"], step=0)
    t, c = _write(tmp_path / "t.png", photo), _write(tmp_path / "c.png", photo)
    runs = {"refined": [], "raw": ["--no-refine", "--no-fuse"]}
    for name, extra in runs.items():
        argv = ["align", str(t), str(c), "--out", str(tmp_path / name), "--checkpoint", str(ckpt), *extra]
        assert main(argv) == 0
    refined = json.loads((tmp_path / "refined" / "result.json").read_text())
    raw = json.loads((tmp_path / "raw" / "result.json").read_text())
    assert refined["keyflow_refine"]["window"] == KeypointRefineConfig().window and raw["keyflow_refine"] is None
    assert refined["dense_fusion"]["window"] == DenseFusionConfig().window and raw["dense_fusion"] is None


def test_the_target_feature_cache_keeps_the_full_and_the_reduced_target(monkeypatch):
    from rephoto.stage2 import align as align_mod

    calls = []
    monkeypatch.setattr(align_mod, "image_features", lambda img, cfg: calls.append(img.shape) or img.shape)
    cache = align_mod.TargetFeatureCache(cfg=None)
    full, small = np.zeros((48, 64, 3), np.uint8), np.zeros((24, 32, 3), np.uint8)
    for img in (full, small, full, small, full):
        assert cache(img) == img.shape
    assert calls == [(48, 64, 3), (24, 32, 3)]  # each computed once while they alternate
    cache(np.ones((12, 16, 3), np.uint8))  # a third target pushes out the least recent (small)
    cache(full)
    assert len(calls) == 3
    cache(small)
    assert calls[-1] == (24, 32, 3) and len(calls) == 4
