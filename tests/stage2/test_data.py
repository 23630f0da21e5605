from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from rephoto import geometry
from rephoto.errors import InputFileError
from rephoto.stage2.flowops import sample_flow
from rephoto.stage2.kadfp.augment import PhotometricConfig
from rephoto.stage2.kadfp.data import (
    DataConfig,
    PhotoWarpDataset,
    PosedPair,
    PosedPairDataset,
    _random_crop,
    list_images,
    megadepth_pairs,
    strecha_pairs,
)
from rephoto.stage2.kadfp.losses import sed_loss

NO_LIGHT = PhotometricConfig(p_apply=0.0)


def test_photo_warp_sample_is_consistent(photo_dir: Path) -> None:
    cfg = DataConfig(crop_hw=(64, 96), max_keypoints=32, photometric=NO_LIGHT)
    ds = PhotoWarpDataset(list_images([photo_dir]), cfg, seed=0)
    s = ds[1]
    w = s["warp"]
    assert w["img1"].shape == (3, 64, 96) and w["flow_fw"].shape == (2, 64, 96)
    assert s["pose"]["valid"] == 0.0
    assert w["kp_valid"].sum() >= 5
    # img2 sampled at x + flow_fw reproduces img1 where valid (no photometric change here)
    fw = w["flow_fw"].transpose(1, 2, 0)
    ys, xs = np.mgrid[0:64, 0:96].astype(np.float32)
    img2 = w["img2"].transpose(1, 2, 0)
    pulled = cv2.remap(img2, xs + fw[..., 0], ys + fw[..., 1], cv2.INTER_LINEAR)
    v = w["valid_fw"] > 0
    v = cv2.erode(v.astype(np.uint8), np.ones((3, 3))) > 0
    err = np.abs(pulled - w["img1"].transpose(1, 2, 0))[v].mean()
    assert err < 0.05
    # keypoint targets are the warp of the sources
    m = w["kp_valid"] > 0
    kp_end = w["kp_src"][m] + sample_flow(fw, w["kp_src"][m])
    assert np.abs(kp_end - w["kp_dst"][m]).max() < 0.05
    # a pure function of (seed, index); another index gives another warp
    np.testing.assert_array_equal(ds[1]["warp"]["flow_fw"], w["flow_fw"])
    assert not np.array_equal(ds[4]["warp"]["flow_fw"], w["flow_fw"])  # same photo, next epoch
    batch = default_collate([ds[0], ds[2]])
    assert batch["warp"]["img1"].shape == (2, 3, 64, 96) and batch["pose"]["F"].shape == (2, 3, 3)


def test_random_crop_keeps_intrinsics_consistent() -> None:
    """A dot projected with the original K is found where the cropped K projects it."""
    K = geometry.Intrinsics(300.0, 310.0, 159.5, 119.5, 320, 240)
    pose = geometry.Pose.identity()
    X = np.array([[0.2, -0.1, 3.0]])
    uv, _ = geometry.project(X, pose, K)
    img = np.zeros((240, 320, 3), np.uint8)
    cv2.circle(img, (round(uv[0, 0]), round(uv[0, 1])), 3, (255, 255, 255), -1)
    rng = np.random.default_rng(0)
    crop, Kc = _random_crop(img, K, (96, 128), rng, (1.2, 1.2))
    assert crop.shape == (96, 128, 3) and (Kc.height, Kc.width) == (96, 128)
    uvc, _ = geometry.project(X, pose, Kc)
    ys, xs = np.nonzero(crop[..., 0] > 128)
    assert np.hypot(xs.mean() - uvc[0, 0], ys.mean() - uvc[0, 1]) < 0.6


def _scene(tmp_path: Path) -> tuple[list[Path], list[geometry.Intrinsics], list[geometry.Pose]]:
    rng = np.random.default_rng(0)
    paths, Ks, poses = [], [], []
    for i in range(3):
        img = rng.integers(0, 255, size=(60 + 10 * i, 80, 3), dtype=np.uint8)
        p = tmp_path / "imgs" / f"{i}.jpg"
        p.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(p), img)
        paths.append(p)
        Ks.append(geometry.Intrinsics(70.0 + i, 70.0 + i, 39.5, 29.5 + 5 * i, 80, 60 + 10 * i))
        poses.append(geometry.Pose(geometry.rot_y(0.1 * i), np.array([0.5 * i, 0.0, 0.1])))
    return paths, Ks, poses


def test_megadepth_loader_on_fabricated_scene_info(tmp_path: Path) -> None:
    paths, Ks, poses = _scene(tmp_path)
    image_paths = np.array([f"imgs/{p.name}" for p in paths] + [None], dtype=object)
    pair_infos = np.empty(3, dtype=object)
    pair_infos[:] = [((0, 1), 0.5, np.zeros(2)), ((1, 2), 0.05, np.zeros(2)), ((0, 2), 0.3, np.zeros(2))]
    npz = tmp_path / "scene_info" / "0001.npz"
    npz.parent.mkdir()
    np.savez(
        npz,
        image_paths=image_paths,
        depth_paths=image_paths,
        intrinsics=np.stack([K.K for K in Ks] + [np.eye(3)]),
        poses=np.stack([P.matrix for P in poses] + [np.eye(4)]),
        pair_infos=pair_infos,
    )
    pairs = megadepth_pairs(tmp_path, npz, min_overlap=0.1)
    assert len(pairs) == 2  # the 0.05-overlap pair is filtered out
    p = pairs[1]
    assert Path(p.img_a).name == "0.jpg" and Path(p.img_b).name == "2.jpg"
    assert (p.K_b.width, p.K_b.height) == (80, 80) and p.K_b.cy == pytest.approx(39.5)
    np.testing.assert_allclose(p.pose_b.t, poses[2].t)
    with pytest.raises(InputFileError, match=r"missing\.npz"):
        megadepth_pairs(tmp_path, tmp_path / "missing.npz")


def test_posed_pair_dataset_F_fits_true_correspondences() -> None:
    """The dataset's F (after random crops) gives ~0 SED for the true flow of a plane computed
    with the crops' intrinsics, and rejects a wrong flow."""
    K = geometry.Intrinsics.from_hfov(160, 120, np.deg2rad(60))
    pa = geometry.Pose.identity()
    pb = geometry.Pose(geometry.rot_y(0.04), np.array([-0.4, 0.05, 0.0]))
    img = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    cfg = DataConfig(crop_hw=(64, 96), max_keypoints=16, photometric=NO_LIGHT)
    ds = PosedPairDataset([PosedPair(img, img, K, K, pa, pb)], cfg, seed=0)
    s = ds[0]["pose"]
    assert s["valid"] == 1.0 and s["img1"].shape == (3, 64, 96)
    K1 = geometry.Intrinsics.from_matrix(s["K1"], 96, 64)
    K2 = geometry.Intrinsics.from_matrix(s["K2"], 96, 64)
    assert K1.fx > K.fx * 0.6  # crops are resized up, never below the cover scale
    depth = np.full((64, 96), 5.0, np.float32)
    flow, _ = geometry.flow_from_depth(depth, pa, K1, pb, K2)
    F = torch.from_numpy(s["F"])[None]
    true = torch.from_numpy(flow).permute(2, 0, 1)[None]
    assert sed_loss(true, F).item() < 1e-2
    assert sed_loss(true + torch.tensor([0.0, 2.0]).view(1, 2, 1, 1), F).item() > 1.0
    # Zero baseline -> no SED for that pair
    ds0 = PosedPairDataset([PosedPair(img, img, K, K, pa, pa)], cfg, seed=0)
    assert ds0[0]["pose"]["valid"] == 0.0


def test_strecha_loader(tmp_path: Path) -> None:
    paths, Ks, poses = _scene(tmp_path)
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    (scene / "gt_cameras").mkdir()
    for i, (p, K, T) in enumerate(zip(paths, Ks, poses, strict=True)):
        name = f"{i:04d}.jpg"
        (scene / "images" / name).write_bytes(p.read_bytes())
        txt = f"# w h\n{K.width} {K.height}\n# K\n{' '.join(map(str, K.K.ravel()))}\n"
        txt += f"{' '.join(map(str, T.R.ravel()))}\n{' '.join(map(str, T.t))}\n"
        (scene / "gt_cameras" / f"{name}.txt").write_text(txt)
    pairs = strecha_pairs(scene, max_gap=1)
    assert len(pairs) == 2
    np.testing.assert_allclose(pairs[1].pose_b.R, poses[2].R)
    assert pairs[0].K_a.fx == pytest.approx(70.0)


def test_real_strecha_pairs_load(real_dir: Path) -> None:
    scene = real_dir / "strecha" / "fountain-P11"
    pairs = strecha_pairs(scene, max_gap=1)
    assert len(pairs) == 10
    ds = PosedPairDataset(pairs, DataConfig(crop_hw=(96, 128), max_keypoints=16), seed=0)
    s = ds[0]
    assert s["pose"]["valid"] == 1.0 and s["warp"]["kp_valid"].sum() > 0
