"""``rephoto align``: flow, key flow and E_kpa between a target photo and a current view.

``align_images`` works in memory (the Stage 2 controller's entry point); ``align_files`` reads
two image files and writes, into ``out_dir``:
  flow.npy     H×W×2 float32 on the target's full-resolution grid, x_current = x_target + flow
  keyflow.csv  x_target,y_target,x_current,y_current, one key flow per row
  result.json  e_kpa (null when no key flow), n_keyflow, method, seconds (flow + key flow),
               keyflow_refine (the LK refinement's settings; null: the raw flow ends),
               dense_fusion (KADFP's fusion with DIS; null: none), ...
  overlay.png  blend; target edges red, current edges blue, key flow green
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from rephoto.stage2.imageio import check_rgb, read_rgb, write_rgb
from rephoto.stage2.keyflow import KeyFlowConfig, e_kpa, select_key_flow
from rephoto.stage2.keypoints import describe_normalized
from rephoto.stage2.methods import FlowMethod, KADFPInferenceConfig, KADFPMethod, make_method
from rephoto.stage2.normalize import normalize_gray

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KeyFlowResult:
    """flow H×W×2 (target grid), flow_bw H'×W'×2 (current grid), keyflow N×4, keypoints N×2."""

    flow: np.ndarray
    flow_bw: np.ndarray
    keyflow: np.ndarray
    kp_target: np.ndarray
    kp_current: np.ndarray
    e_kpa: float
    method: str
    seconds: float

    @property
    def n_keyflow(self) -> int:
        return len(self.keyflow)


@dataclass(frozen=True)
class AlignResult:
    out_dir: Path
    e_kpa: float
    n_keyflow: int
    method: str
    seconds: float
    flow_path: Path
    keyflow_path: Path
    result_path: Path
    overlay_path: Path


@dataclass(frozen=True)
class ImageFeatures:
    """What the key-flow rule needs of one image: its contrast-normalised grey image, SIFT
    keypoints N×2 and descriptors N×128 (``image_features``)."""

    gray: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray


def image_features(img: np.ndarray, cfg: KeyFlowConfig) -> ImageFeatures:
    gray = normalize_gray(img, cfg.sift.normalize)
    return ImageFeatures(gray, *describe_normalized(gray, cfg.sift))


def align_images(
    target: np.ndarray,
    current: np.ndarray,
    method: FlowMethod,
    cfg: KeyFlowConfig | None = None,
    target_features: ImageFeatures | None = None,
) -> KeyFlowResult:
    """Dense flow target->current, key flow and E_kpa for two uint8 RGB images (sizes may differ).

    ``cfg`` None: the method's own key-flow rule (``method.keyflow``). The SIFT keypoints are found
    on a second thread while the flow runs (OpenCV and torch both release the GIL);
    ``target_features`` (``image_features(target, cfg)``) skips the target's, for a target aligned
    against many views.
    """
    cfg = cfg or method.keyflow
    target, current = check_rgb(target, "target"), check_rgb(current, "current")
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=1) as pool:
        found_t = None if target_features is not None else pool.submit(image_features, target, cfg)
        found_c = pool.submit(image_features, current, cfg)
        fw, bw = method.flow_pair(target, current)
        ft = target_features if found_t is None else found_t.result()
        fc = found_c.result()
    kf = select_key_flow(fw, ft.keypoints, fc.keypoints, cfg, flow_bw=bw, desc_target=ft.descriptors,
                         desc_current=fc.descriptors, gray_target=ft.gray, gray_current=fc.gray)
    err = e_kpa(kf)
    dt = time.perf_counter() - t0
    log.info("%s: %d key flows, E_kpa %.2f px, %.3f s", method.name, len(kf), err, dt)
    return KeyFlowResult(fw, bw, kf, ft.keypoints, fc.keypoints, err, method.name, dt)


class TargetFeatureCache:
    """``image_features`` of the last target seen, reused while the same target (same pixels)
    comes back: a rephotograph aligns one target photo against every look."""

    def __init__(self, cfg: KeyFlowConfig) -> None:
        self.cfg = cfg
        self._key: tuple | None = None
        self._features: ImageFeatures | None = None

    def __call__(self, target: np.ndarray) -> ImageFeatures:
        target = np.ascontiguousarray(target)
        key = (target.shape, target.dtype.str, hashlib.blake2b(target.data, digest_size=16).digest())
        if key != self._key or self._features is None:
            self._key, self._features = key, image_features(target, self.cfg)
        return self._features


def _edges(img: np.ndarray) -> np.ndarray:
    # Smoothing scaled to the image keeps the main structure, not every texture detail.
    sigma = max(1.5, max(img.shape[:2]) / 400.0)
    g = cv2.GaussianBlur(normalize_gray(img), (0, 0), sigma)
    return cv2.Canny(g, 50, 130) > 0


def overlay_image(target: np.ndarray, current: np.ndarray, keyflow: np.ndarray) -> np.ndarray:
    """uint8 H×W×3 on the target's grid: 50/50 blend (current resized to the target's size),
    target edges red, current edges blue, key-flow lines green (current ends rescaled to match)."""
    H, W = target.shape[:2]
    h2, w2 = current.shape[:2]
    cur = current if (h2, w2) == (H, W) else cv2.resize(current, (W, H), interpolation=cv2.INTER_AREA)
    out = (0.5 * target.astype(np.float32) + 0.5 * cur.astype(np.float32)).astype(np.uint8)
    out[_edges(target)] = (255, 0, 0)
    out[_edges(cur)] = (0, 0, 255)
    sx, sy = W / w2, H / h2
    for xt, yt, xc, yc in np.asarray(keyflow, np.float64).reshape(-1, 4):
        p0 = (round(xt), round(yt))
        p1 = (round((xc + 0.5) * sx - 0.5), round((yc + 0.5) * sy - 0.5))
        cv2.line(out, p0, p1, (0, 255, 0), 1, cv2.LINE_8)
        cv2.circle(out, p1, 2, (0, 255, 0), -1, cv2.LINE_AA)
    return out


def write_keyflow_csv(path: Path, keyflow: np.ndarray) -> None:
    lines = ["x_target,y_target,x_current,y_current"]
    lines += [",".join(f"{v:.3f}" for v in row) for row in np.asarray(keyflow).reshape(-1, 4)]
    path.write_text("\n".join(lines) + "\n")


def read_keyflow_csv(path: str | Path) -> np.ndarray:
    """Inverse of the keyflow.csv writer: N×4 float32."""
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float32)
    return data.reshape(-1, 4)


def align_files(
    target_path: str | Path,
    current_path: str | Path,
    out_dir: str | Path,
    method: str = "kadfp",
    checkpoint: str | Path | None = None,
    cfg: KeyFlowConfig | None = None,
    kadfp: KADFPInferenceConfig | None = None,
) -> AlignResult:
    """The ``rephoto align`` command (``kadfp``: KADFP's inference settings, default the shipped
    ones). Raises RephotoError subclasses on bad input (exit 2)."""
    flow_method = make_method(method, checkpoint, kadfp)  # fail fast on a bad method / checkpoint
    fuse = flow_method.cfg.fuse if isinstance(flow_method, KADFPMethod) else None
    cfg = cfg or flow_method.keyflow
    target, current = read_rgb(target_path), read_rgb(current_path)
    res = align_images(target, current, flow_method, cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flow_path, kf_path = out / "flow.npy", out / "keyflow.csv"
    result_path, overlay_path = out / "result.json", out / "overlay.png"
    np.save(flow_path, res.flow.astype(np.float32))
    write_keyflow_csv(kf_path, res.keyflow)
    summary = {
        "e_kpa": None if math.isnan(res.e_kpa) else res.e_kpa,
        "n_keyflow": res.n_keyflow,
        "method": res.method,
        "seconds": res.seconds,
        "target": str(target_path),
        "current": str(current_path),
        "target_size": [target.shape[1], target.shape[0]],
        "current_size": [current.shape[1], current.shape[0]],
        "n_keypoints_target": len(res.kp_target),
        "n_keypoints_current": len(res.kp_current),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "keyflow_refine": None if cfg.refine is None else asdict(cfg.refine),
        "dense_fusion": None if fuse is None else asdict(fuse),
    }
    result_path.write_text(json.dumps(summary, indent=2) + "\n")
    write_rgb(overlay_path, overlay_image(target, current, res.keyflow))
    return AlignResult(
        out, res.e_kpa, res.n_keyflow, res.method, res.seconds, flow_path, kf_path, result_path, overlay_path
    )
