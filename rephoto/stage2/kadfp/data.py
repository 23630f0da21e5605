"""Training data for KADFP.

Sources, each a ``torch.utils.data.Dataset`` yielding the same nested sample dict:
  (a) ``PosedPairDataset``: posed pairs ``PosedPair(img_a, img_b, K_a, K_b, pose_a, pose_b)``, the
      hook for simulator pairs; also fed by ``megadepth_pairs`` and ``strecha_pairs``. A posed
      pair gives SED (a<->b) *and* a synthetic warp of b for BiT/KP, as in LIFE / the paper.
  (b) ``PhotoWarpDataset``: any folder of photos, synthetic warps only (BiT and KP).
  (c) ``megadepth_pairs``: the scene_info ``.npz`` layout LoFTR/LIFE use.

Sample layout (after default collation, B leading):
  ``warp``: img1, img2 (3×H×W float32 in [0, 1]), flow_fw, flow_bw (2×H×W), valid_fw, valid_bw
            (H×W float32), kp_src, kp_dst (N×2), kp_valid (N)
  ``pose``: img1, img2 (3×H×W), F (3×3, x_2^T F x_1 = 0 in crop pixels), K1, K2 (3×3 crop
            intrinsics), valid (scalar float32)
Every sample is a pure function of (seed, index), so training resumes on exactly the same data.

Lighting changes: ``photometric`` (augment.py) by default; with ``DataConfig.sensor`` set, the
camera model of sensor.py *instead* (not after it: both darken, tint and add noise, and stacked
they would compound), drawn independently for each image of a pair, as ``photometric`` is.
``DataConfig.hold_out`` names Strecha-style scenes that never train (see ``train.build_datasets``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from rephoto import geometry
from rephoto.errors import ConfigError, InputFileError, check_fields
from rephoto.stage2.imageio import read_rgb
from rephoto.stage2.kadfp.augment import PhotometricConfig, photometric
from rephoto.stage2.kadfp.sensor import SensorConfig, sensor_relight
from rephoto.stage2.kadfp.warps import WarpConfig, dense_flows, random_warp, warp_image
from rephoto.stage2.keypoints import SiftConfig, detect_keypoints

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True, kw_only=True)
class DataConfig:
    crop_hw: tuple[int, int] = (256, 320)
    max_keypoints: int = 256
    scale_jitter: tuple[float, float] = (1.0, 1.5)  # resize so the crop covers 1/s of the image
    warp: WarpConfig = field(default_factory=WarpConfig)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)
    sift: SiftConfig = field(default_factory=lambda: SiftConfig(max_keypoints=512))
    min_baseline: float = 1e-6  # posed pairs closer than this (in pose units) give no SED
    sensor: SensorConfig | None = None  # the camera model, in place of ``photometric``; None: photometric
    hold_out: tuple[str, ...] = ()  # Strecha-style scene folder names that never train ("Herz-Jesus-P8")

    def __post_init__(self) -> None:
        lo, hi = self.scale_jitter
        check_fields(self, {"crop_hw": len(self.crop_hw) == 2 and min(self.crop_hw) >= 8,
                            "max_keypoints": self.max_keypoints >= 1, "scale_jitter": 0 < lo <= hi,
                            "min_baseline": self.min_baseline >= 0})


@dataclass(frozen=True)
class PosedPair:
    """Two images of a static scene with intrinsics and world-to-camera poses.

    Images are paths or uint8 RGB arrays; ``K_*`` refer to the images as given (full size).
    """

    img_a: str | Path | np.ndarray
    img_b: str | Path | np.ndarray
    K_a: geometry.Intrinsics
    K_b: geometry.Intrinsics
    pose_a: geometry.Pose
    pose_b: geometry.Pose


def list_images(dirs: Sequence[str | Path]) -> list[Path]:
    """All image files under the given folders (recursive, sorted)."""
    out: list[Path] = []
    for d in dirs:
        p = Path(d)
        if not p.is_dir():
            raise InputFileError(f"training data folder {p} does not exist")
        out += sorted(f for f in p.rglob("*") if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
    return out


def _to_chw(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32) / 255.0


def _random_crop(
    img: np.ndarray,
    K: geometry.Intrinsics | None,
    hw: tuple[int, int],
    rng: np.random.Generator,
    jitter: tuple[float, float],
) -> tuple[np.ndarray, geometry.Intrinsics | None]:
    """Resize so the crop covers 1/s of the image (s ~ jitter), then crop hw; intrinsics follow."""
    h, w = hw
    H, W = img.shape[:2]
    s = max(h / H, w / W) * rng.uniform(*jitter)
    nw, nh = max(w, round(W * s)), max(h, round(H * s))
    sx, sy = nw / W, nh / H
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    x0 = int(rng.integers(0, nw - w + 1))
    y0 = int(rng.integers(0, nh - h + 1))
    img = np.ascontiguousarray(img[y0 : y0 + h, x0 : x0 + w])
    if K is not None:
        Ks = K.scaled(sx, sy)
        K = geometry.Intrinsics(Ks.fx, Ks.fy, Ks.cx - x0, Ks.cy - y0, w, h)
    return img, K


def relight(img: np.ndarray, rng: np.random.Generator, cfg: DataConfig) -> np.ndarray:
    """The lighting change of one image: the camera model if ``cfg.sensor`` is set, else ``photometric``."""
    if cfg.sensor is not None:
        return sensor_relight(img, rng, cfg.sensor)
    return photometric(img, rng, cfg.photometric)


def warp_sample(img_b: np.ndarray, rng: np.random.Generator, cfg: DataConfig) -> dict[str, np.ndarray]:
    """The synthetic pair <B, B'> of a crop B (uint8 h×w×3): images, both GT flows, keypoints."""
    h, w = img_b.shape[:2]
    T = random_warp(rng, h, w, cfg.warp)
    img_bp, _ = warp_image(img_b, T, (h, w))
    fw, vfw, bw, vbw = dense_flows(T, (h, w), (h, w))
    n = cfg.max_keypoints
    kp_src = np.zeros((n, 2), np.float32)
    kp_dst = np.zeros((n, 2), np.float32)
    kp_valid = np.zeros(n, np.float32)
    kps = detect_keypoints(img_b, cfg.sift).astype(np.float64)
    if len(kps):
        dst = T.forward(kps)
        ok = (dst[:, 0] >= 0) & (dst[:, 0] <= w - 1) & (dst[:, 1] >= 0) & (dst[:, 1] <= h - 1)
        kps, dst = kps[ok], dst[ok]
        if len(kps) > n:
            sel = rng.choice(len(kps), n, replace=False)
            kps, dst = kps[sel], dst[sel]
        m = len(kps)
        kp_src[:m], kp_dst[:m], kp_valid[:m] = kps, dst, 1.0
    return {
        "img1": _to_chw(relight(img_b, rng, cfg)),
        "img2": _to_chw(relight(img_bp, rng, cfg)),
        "flow_fw": np.ascontiguousarray(fw.transpose(2, 0, 1)),
        "valid_fw": vfw.astype(np.float32),
        "flow_bw": np.ascontiguousarray(bw.transpose(2, 0, 1)),
        "valid_bw": vbw.astype(np.float32),
        "kp_src": kp_src,
        "kp_dst": kp_dst,
        "kp_valid": kp_valid,
    }


def _empty_pose(hw: tuple[int, int]) -> dict[str, np.ndarray]:
    z = np.zeros((3, *hw), np.float32)
    K = np.zeros((3, 3), np.float32)
    return {"img1": z, "img2": z.copy(), "F": K, "K1": K, "K2": K, "valid": np.float32(0.0)}


def _load(img: str | Path | np.ndarray) -> np.ndarray:
    return read_rgb(img) if isinstance(img, str | Path) else np.asarray(img)


class PhotoWarpDataset(Dataset):
    """(b) Synthetic warps of a list of photos (BiT + KP only). ``len`` = number of photos."""

    def __init__(self, paths: Sequence[str | Path], cfg: DataConfig = DataConfig(), seed: int = 0) -> None:
        if not paths:
            raise ConfigError("PhotoWarpDataset: no photos given")
        self.paths, self.cfg, self.seed = list(paths), cfg, seed
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.paths)

    def _image(self, i: int) -> np.ndarray:
        if i not in self._cache:
            img = read_rgb(self.paths[i])
            # Keep memory and resize cost bounded: photos are cut to crops far smaller than this.
            lim = 2 * max(self.cfg.crop_hw)
            s = lim / max(img.shape[:2])
            if s < 1:
                img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            self._cache[i] = img
        return self._cache[i]

    def __getitem__(self, idx: int) -> dict[str, Any]:
        rng = np.random.default_rng([self.seed, 1, idx])
        img, _ = _random_crop(self._image(idx % len(self)), None, self.cfg.crop_hw, rng, self.cfg.scale_jitter)
        return {"warp": warp_sample(img, rng, self.cfg), "pose": _empty_pose(self.cfg.crop_hw)}


class PosedPairDataset(Dataset):
    """(a) Posed pairs (simulator, MegaDepth, Strecha): SED on <A, B> plus BiT/KP on <B, T(B)>."""

    def __init__(self, pairs: Sequence[PosedPair | tuple], cfg: DataConfig = DataConfig(), seed: int = 0) -> None:
        """``pairs``: PosedPair or plain (img_a, img_b, K_a, K_b, pose_a, pose_b) tuples."""
        if not pairs:
            raise ConfigError("PosedPairDataset: no pairs given")
        self.pairs = [p if isinstance(p, PosedPair) else PosedPair(*p) for p in pairs]
        self.cfg, self.seed = cfg, seed

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        rng = np.random.default_rng([self.seed, 2, idx])
        pair = self.pairs[idx % len(self)]
        img_a, img_b = _load(pair.img_a), _load(pair.img_b)
        for img, K, name in ((img_a, pair.K_a, "img_a"), (img_b, pair.K_b, "img_b")):
            if img.shape[:2] != (K.height, K.width):
                raise InputFileError(f"posed pair {idx}: {name} is {img.shape[:2]} but K says {(K.height, K.width)}")
        hw = self.cfg.crop_hw
        a, K_a = _random_crop(img_a, pair.K_a, hw, rng, self.cfg.scale_jitter)
        b, K_b = _random_crop(img_b, pair.K_b, hw, rng, self.cfg.scale_jitter)
        assert K_a is not None and K_b is not None
        baseline = np.linalg.norm(pair.pose_a.center - pair.pose_b.center)
        F = np.zeros((3, 3))
        if baseline > self.cfg.min_baseline:
            F = geometry.fundamental_from_poses(K_a, pair.pose_a, K_b, pair.pose_b)
        ok = baseline > self.cfg.min_baseline and bool(np.all(np.isfinite(F)))
        pose = {
            "img1": _to_chw(relight(a, rng, self.cfg)),
            "img2": _to_chw(relight(b, rng, self.cfg)),
            "F": (F if ok else np.zeros((3, 3))).astype(np.float32),
            "K1": K_a.K.astype(np.float32),
            "K2": K_b.K.astype(np.float32),
            "valid": np.float32(1.0 if ok else 0.0),
        }
        return {"warp": warp_sample(b, rng, self.cfg), "pose": pose}


def megadepth_pairs(
    root: str | Path, npz_path: str | Path, min_overlap: float = 0.1, max_overlap: float = 1.0
) -> list[PosedPair]:
    """(c) Posed pairs from a MegaDepth scene_info ``.npz`` (LoFTR / LIFE layout).

    Keys used: ``image_paths`` (N, relative to ``root``, None for unused), ``intrinsics`` (N×3×3),
    ``poses`` (N×4×4 world-to-camera), ``pair_infos`` (M entries ``((i, j), overlap, ...)``).
    Image sizes are read from the files. The file holds Python objects, so only load trusted files.
    """
    root, npz_path = Path(root), Path(npz_path)
    if not npz_path.is_file():
        raise InputFileError(f"MegaDepth scene info {npz_path} does not exist")
    try:
        info = np.load(npz_path, allow_pickle=True)
        image_paths, Ks, poses, pair_infos = (info[k] for k in ("image_paths", "intrinsics", "poses", "pair_infos"))
    except (OSError, ValueError, KeyError) as e:
        raise InputFileError(f"MegaDepth scene info {npz_path} is not a scene_info .npz: {e}") from e
    sizes: dict[int, tuple[int, int]] = {}

    def size(i: int) -> tuple[int, int]:
        if i not in sizes:
            p = root / str(image_paths[i])
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputFileError(f"MegaDepth image {p} (index {i} of {npz_path}) is missing or unreadable")
            sizes[i] = img.shape[:2]
        return sizes[i]

    out = []
    for entry in pair_infos:
        (i, j), overlap = entry[0], float(entry[1])
        if not (min_overlap <= overlap <= max_overlap) or image_paths[i] is None or image_paths[j] is None:
            continue
        (ha, wa), (hb, wb) = size(int(i)), size(int(j))
        out.append(
            PosedPair(
                root / str(image_paths[i]),
                root / str(image_paths[j]),
                geometry.Intrinsics.from_matrix(Ks[i], wa, ha),
                geometry.Intrinsics.from_matrix(Ks[j], wb, hb),
                geometry.Pose.from_matrix(poses[i]),
                geometry.Pose.from_matrix(poses[j]),
            )
        )
    log.info("MegaDepth %s: %d pairs with overlap in [%g, %g]", npz_path.name, len(out), min_overlap, max_overlap)
    return out


def strecha_pairs(scene_dir: str | Path, max_gap: int = 2) -> list[PosedPair]:
    """Posed pairs from a Strecha-style scene: ``images/NNNN.jpg`` + ``gt_cameras/NNNN.jpg.txt``.

    Each camera file: ``width height``, K (9 numbers), R (9), t (3) world-to-camera, '#' comments.
    Pairs are images at most ``max_gap`` apart in name order.
    """
    scene = Path(scene_dir)
    imgs = sorted((scene / "images").glob("*.jpg"))
    cams = [(p, scene / "gt_cameras" / f"{p.name}.txt") for p in imgs]
    cams = [(p, c) for p, c in cams if c.is_file()]
    parsed = [(p, *geometry.read_strecha_camera(c)) for p, c in cams]
    return [
        PosedPair(pa, pb, Ka, Kb, Ta, Tb)
        for i, (pa, Ka, Ta) in enumerate(parsed)
        for (pb, Kb, Tb) in parsed[i + 1 : i + 1 + max_gap]
    ]


def to_tensors(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """Move a collated (nested) batch to ``device``."""
    return {k: to_tensors(v, device) if isinstance(v, dict) else v.to(device) for k, v in batch.items()}
