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


def align_images(
    target: np.ndarray, current: np.ndarray, method: FlowMethod, cfg: KeyFlowConfig | None = None
) -> KeyFlowResult:
    """Dense flow target->current, key flow and E_kpa for two uint8 RGB images (sizes may differ).

    ``cfg`` None: the method's own key-flow rule (``method.keyflow``). The SIFT keypoints are found
    on a second thread while the flow runs (OpenCV and torch both release the GIL).
    """
    cfg = cfg or method.keyflow
    target, current = check_rgb(target, "target"), check_rgb(current, "current")
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=1) as pool:
        found = pool.submit(lambda: [_keypoints(img, cfg) for img in (target, current)])
        fw, bw = method.flow_pair(target, current)
        (gray_t, kp_t, desc_t), (gray_c, kp_c, desc_c) = found.result()
    kf = select_key_flow(fw, kp_t, kp_c, cfg, flow_bw=bw, desc_target=desc_t, desc_current=desc_c,
                         gray_target=gray_t, gray_current=gray_c)
    err = e_kpa(kf)
    dt = time.perf_counter() - t0
    log.info("%s: %d key flows, E_kpa %.2f px, %.3f s", method.name, len(kf), err, dt)
    return KeyFlowResult(fw, bw, kf, kp_t, kp_c, err, method.name, dt)


def _keypoints(img: np.ndarray, cfg: KeyFlowConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(contrast-normalised grey, SIFT keypoints N×2, descriptors N×128)."""
    gray = normalize_gray(img, cfg.sift.normalize)
    return (gray, *describe_normalized(gray, cfg.sift))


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
