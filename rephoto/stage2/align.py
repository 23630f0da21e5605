"""``rephoto align``: flow, key flow and E_kpa between a target photo and a current view.

The two photos may come from different cameras (size, aspect ratio, focal length): the current one is
first brought onto the target's grid (``stage2.regrid``: from both intrinsics when given, else
estimated from SIFT matches; no resampling at all when the sizes match and no intrinsics differ), the
flow and key flow are found there, and mapped back to the current image's own pixels. E_kpa is
measured on the common grid (in target pixels), as the controller steers by it.

``align_images`` works in memory (the Stage 2 controller's entry point); ``align_files`` reads
two image files and writes, into ``out_dir``:
  flow.npy     H×W×2 float32 on the target's full-resolution grid, x_current = x_target + flow
               (current pixels); absent when the pair could not be aligned
  keyflow.csv  x_target,y_target,x_current,y_current, one key flow per row (each in its own image's
               pixels); keyflow_grid.csv beside it, current ends on the target grid, when the grids differ
  result.json  aligned (false: see reason), reason, e_kpa (null when no key flow), n_keyflow, method,
               seconds (flow + key flow), regrid (how the current photo was put on the target's grid),
               keyflow_refine (the LK refinement's settings; null: the raw flow ends),
               dense_fusion (KADFP's fusion with DIS; null: none), ...
  overlay.png  blend on the target grid; target edges red, current edges blue, key flow green
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rephoto.stage2 import regrid
from rephoto.stage2.imageio import check_rgb, read_rgb, write_rgb
from rephoto.stage2.keyflow import KeyFlowConfig, e_kpa, match_ends, trace_ends
from rephoto.stage2.keypoints import describe_normalized
from rephoto.stage2.methods import (
    AlignmentFailed,
    FlowMethod,
    KADFPInferenceConfig,
    KADFPMethod,
    SideQueued,
    make_method,
)
from rephoto.stage2.normalize import normalize_gray
from rephoto.stage2.refine import KeypointRefineConfig
from rephoto.stage2.regrid import Regrid, RegridConfig

log = logging.getLogger(__name__)

# Fewer key flows: the pair is reported as not aligned. One: E_kpa must be defined. A wrong flow can
# still collect a few chance key flows (zero flow keeps ~7 on a 640×480 pair, ``stage2.keyflow``), so
# a caller that steers may ask for more (``align_images(min_keyflow=...)``).
MIN_KEYFLOW = 1


@dataclass(frozen=True)
class KeyFlowResult:
    """flow H×W×2 (target grid, into current pixels), flow_bw H'×W'×2 (current grid, into target
    pixels), keyflow N×4 (x_t, y_t in target pixels; x_c, y_c in current pixels), keypoints N×2 (own
    pixels). ``keyflow_grid`` N×4: the same key flow with the current ends on the measuring grid
    (None: the target's own pixels, it is ``keyflow``); E_kpa is measured on it. ``regrid``: the
    measuring grid (None: the same camera), ``flow_grid`` the grid the flow ran on (None: the current
    image as it is); see ``align_images``. ``aligned`` False: see ``reason``."""

    flow: np.ndarray
    flow_bw: np.ndarray
    keyflow: np.ndarray
    kp_target: np.ndarray
    kp_current: np.ndarray
    e_kpa: float
    method: str
    seconds: float
    keyflow_grid: np.ndarray | None = None
    regrid: Regrid | None = None
    flow_grid: Regrid | None = None
    aligned: bool = True
    reason: str = ""

    @property
    def n_keyflow(self) -> int:
        return len(self.keyflow)

    @property
    def keyflow_on_grid(self) -> np.ndarray:
        """N×4 key flow with both ends in target pixels: what E_kpa and the controller steer by."""
        return self.keyflow if self.keyflow_grid is None else self.keyflow_grid


@dataclass(frozen=True)
class AlignResult:
    """What ``align_files`` wrote; ``flow_path`` None when the pair could not be aligned (``reason``)."""

    out_dir: Path
    e_kpa: float
    n_keyflow: int
    method: str
    seconds: float
    flow_path: Path | None
    keyflow_path: Path
    result_path: Path
    overlay_path: Path
    aligned: bool = True
    reason: str = ""


@dataclass(frozen=True)
class ImageFeatures:
    """What the key-flow rule needs of one image: its contrast-normalised grey image, SIFT
    keypoints N×2 and descriptors N×128 (``image_features``)."""

    gray: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray


def image_features(img: np.ndarray, cfg: KeyFlowConfig) -> ImageFeatures:
    return gray_features(normalize_gray(img, cfg.sift.normalize), cfg)


def gray_features(gray: np.ndarray, cfg: KeyFlowConfig) -> ImageFeatures:
    """``image_features`` of an image already contrast-normalised by ``cfg.sift.normalize``."""
    return ImageFeatures(gray, *describe_normalized(gray, cfg.sift))


def align_images(
    target: np.ndarray,
    current: np.ndarray,
    method: FlowMethod,
    cfg: KeyFlowConfig | None = None,
    target_features: ImageFeatures | None = None,
    *,
    K_target: Any = None,
    K_current: Any = None,
    regrid_cfg: RegridConfig | None = None,
    min_keyflow: int = MIN_KEYFLOW,
) -> KeyFlowResult:
    """Dense flow target->current, key flow and E_kpa for two uint8 RGB images H×W×3, H'×W'×3.

    The images may come from different cameras (``stage2.regrid``). Two grids are involved:

    - the *measuring* grid, on which E_kpa is taken: K_t K_c⁻¹ with both intrinsics (``K_target``,
      ``K_current``: ``geometry.Intrinsics`` or 3×3 K, each in its own image's pixels), the target's
      own pixels when the sizes match and no intrinsics differ, else the fitted one below (which
      absorbs part of any real misalignment: prefer intrinsics when steering);
    - the *flow* grid, on which flow and key flow are found: for photos of different cameras, a
      similarity / homography fitted to SIFT matches (the current view pre-aligned, so each key flow
      ends where LK tracks the target keypoint, ``RegridConfig.track_ends``); where the fit fails,
      the measuring grid (key flow ends at keypoints). Same camera: no resampling at all (the paper's
      path, unless ``RegridConfig.estimate_same_size``).

    Raises AlignmentFailed when no grid is known and none can be fitted; fewer than ``min_keyflow``
    key flows give a result with ``aligned`` False and a ``reason``.

    ``cfg`` None: the method's own key-flow rule (``method.keyflow``). The SIFT keypoints are found
    on a second thread while the flow runs (OpenCV and torch both release the GIL), after the side work
    of a ``SideQueued`` method (KADFP's DIS runs); the key-flow rule's part that needs no current
    keypoint (``keyflow.trace_ends``) runs before the current view's are waited for;
    ``target_features`` (``image_features(target, cfg)``) skips the target's, for a target aligned
    against many views.
    """
    cfg = cfg or method.keyflow
    rcfg = regrid_cfg or RegridConfig()
    target, current = check_rgb(target, "target"), check_rgb(current, "current")
    t0 = time.perf_counter()
    measure = regrid.choose(target.shape[:2], current.shape[:2], K_target, K_current, rcfg)
    fit = measure is None or not measure.identity or rcfg.estimate_same_size  # a grid fitted to the SIFT
    with ThreadPoolExecutor(max_workers=1) as side:
        # a method's own side work (KADFP's DIS runs) goes first: the SIFT keypoints are needed only at the end
        queued = method.queue(target, current, side) if isinstance(method, SideQueued) and not fit else None
        found_t = None if target_features is not None else side.submit(image_features, target, cfg)
        gray_cur = normalize_gray(current, cfg.sift.normalize)  # for its SIFT, and for LK on the same grid
        found_c = side.submit(gray_features, gray_cur, cfg)
        grid = measure
        if fit:
            ft = target_features if found_t is None else found_t.result()
            grid = _fitted_grid(ft, found_c.result(), target.shape[:2], current.shape[:2], rcfg, measure)
        on_grid = grid.warp(current)
        fw, bw = method.flow_pair(target, on_grid) if queued is None else method.finish(queued, side)
        if grid.fitted and rcfg.track_ends:
            cfg = replace(cfg, endpoint="flow", refine=cfg.refine or KeypointRefineConfig())
        ft = target_features if found_t is None else found_t.result()
        # the LK refinement needs no current keypoint: it runs while the second thread ends the SIFT
        gray_c = gray_cur if grid.identity else normalize_gray(on_grid, cfg.sift.normalize)
        traced = trace_ends(fw, ft.keypoints, cfg, bw, ft.gray, gray_c)
        fc = found_c.result()
    fg = fc if grid.identity else _features_on_grid(fc, grid, gray_c)
    kf_grid = match_ends(traced, fg.keypoints, cfg, ft.descriptors, fg.descriptors)
    fw, bw = grid.flows_to_current(fw, bw)
    kf = grid.keyflow_to_current(kf_grid)
    measure = measure or grid
    kf_measured = kf_grid if measure is grid else _keyflow_on(measure, kf)
    err = e_kpa(kf_measured)
    dt = time.perf_counter() - t0
    aligned = len(kf) >= min_keyflow
    reason = "" if aligned else (f"{len(kf)} key flows (need {min_keyflow}): no consistent correspondence "
                                 "between the photos; do they show the same scene?")
    log.info("%s: %d key flows, E_kpa %.2f px, %.3f s (E_kpa on %s grid, flow on %s grid)", method.name, len(kf),
             err, dt, measure.source, grid.source)
    return KeyFlowResult(fw, bw, kf, ft.keypoints, fc.keypoints, err, method.name, dt,
                         keyflow_grid=None if measure.identity else kf_measured,
                         regrid=None if measure.identity else measure, flow_grid=None if grid.identity else grid,
                         aligned=aligned, reason=reason)


def _fitted_grid(ft: ImageFeatures, fc: ImageFeatures, target_hw: tuple[int, int], current_hw: tuple[int, int],
                 cfg: RegridConfig, known: Regrid | None) -> Regrid:
    """The grid fitted to the SIFT matches; where that fails, the ``known`` one (or AlignmentFailed)."""
    try:
        return regrid.estimate(ft.keypoints, ft.descriptors, fc.keypoints, fc.descriptors, target_hw, current_hw, cfg)
    except AlignmentFailed as e:
        if known is None:
            raise
        log.info("flow on the %s grid: %s", known.source, e)
        return known


def _keyflow_on(grid: Regrid, keyflow: np.ndarray) -> np.ndarray:
    """N×4 key flow (current ends in current pixels) with the current ends moved onto ``grid``."""
    kf = np.asarray(keyflow, np.float32).reshape(-1, 4)
    if grid.identity or len(kf) == 0:
        return kf
    return np.concatenate([kf[:, :2], grid.to_grid(kf[:, 2:4]).astype(np.float32)], axis=1)


def _features_on_grid(fc: ImageFeatures, grid: Regrid, gray: np.ndarray) -> ImageFeatures:
    """The current image's SIFT (found in its own pixels, where they are sharpest) moved onto the grid;
    ``gray``, the contrast-normalised image warped onto it, for the LK refinement."""
    pts = grid.to_grid(fc.keypoints)
    H, W = grid.grid_hw
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= W - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= H - 1)
    return ImageFeatures(gray, pts[inside].astype(np.float32), fc.descriptors[inside])


class TargetFeatureCache:
    """``image_features`` of the last ``size`` targets seen, reused while the same target (same pixels)
    comes back: a rephotograph aligns one target photo against every look, and capture on alignment
    alternates between it and its reduced copy."""

    def __init__(self, cfg: KeyFlowConfig, size: int = 2) -> None:
        self.cfg = cfg
        self.size = size
        self._entries: list[tuple[tuple, ImageFeatures]] = []  # most recent last

    def __call__(self, target: np.ndarray) -> ImageFeatures:
        target = np.ascontiguousarray(target)
        key = (target.shape, target.dtype.str, hashlib.blake2b(target.data, digest_size=16).digest())
        for i, (k, features) in enumerate(self._entries):
            if k == key:
                self._entries.append(self._entries.pop(i))
                return features
        features = image_features(target, self.cfg)
        self._entries = [*self._entries, (key, features)][-self.size:]
        return features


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
    *,
    K_target: Any = None,
    K_current: Any = None,
) -> AlignResult:
    """The ``rephoto align`` command (``kadfp``: KADFP's inference settings, default the shipped
    ones; ``K_target`` / ``K_current``: both cameras' intrinsics, see ``align_images``). Raises
    RephotoError subclasses on bad input (exit 2); a pair that cannot be aligned returns a result
    with ``aligned`` False and a ``reason`` (exit 3), written into result.json. The photos are read
    before the model is loaded."""
    target, current = read_rgb(target_path), read_rgb(current_path)
    flow_method = make_method(method, checkpoint, kadfp)
    return align_loaded(flow_method, target, current, out_dir, cfg, paths=(target_path, current_path),
                        checkpoint=checkpoint, K_target=K_target, K_current=K_current)


def align_loaded(
    flow_method: FlowMethod,
    target: np.ndarray,
    current: np.ndarray,
    out_dir: str | Path,
    cfg: KeyFlowConfig | None = None,
    *,
    paths: tuple[str | Path, str | Path],
    checkpoint: str | Path | None = None,
    K_target: Any = None,
    K_current: Any = None,
) -> AlignResult:
    """``align_files`` with the photos read and the method (its model) loaded: the batch mode's step."""
    fuse = flow_method.cfg.fuse if isinstance(flow_method, KADFPMethod) else None
    cfg = cfg or flow_method.keyflow
    target_path, current_path = paths
    res, failure = _try_align(target, current, flow_method, cfg, K_target, K_current)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flow_path, kf_path = out / "flow.npy", out / "keyflow.csv"
    result_path, overlay_path = out / "result.json", out / "overlay.png"
    flow_path.unlink(missing_ok=True)
    (out / "keyflow_grid.csv").unlink(missing_ok=True)
    if res is not None:
        np.save(flow_path, res.flow.astype(np.float32))
        if res.keyflow_grid is not None:
            write_keyflow_csv(out / "keyflow_grid.csv", res.keyflow_grid)
    keyflow = res.keyflow if res is not None else np.zeros((0, 4), np.float32)
    write_keyflow_csv(kf_path, keyflow)
    aligned, reason = (res.aligned, res.reason) if res is not None else (False, failure)
    e = res.e_kpa if res is not None else math.nan
    summary = {
        "aligned": aligned,
        "reason": reason,
        "e_kpa": None if math.isnan(e) else e,
        "n_keyflow": len(keyflow),
        "method": flow_method.name,
        "target": str(target_path),
        "current": str(current_path),
        **_result_details(res, target, current),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "keyflow_refine": None if cfg.refine is None else asdict(cfg.refine),
        "dense_fusion": None if fuse is None else asdict(fuse),
    }
    result_path.write_text(json.dumps(summary, indent=2) + "\n")
    grid = res.regrid if res is not None and res.regrid is not None else None  # the measuring grid
    on_grid = current if grid is None else grid.warp(current)
    kf_overlay = keyflow if res is None else res.keyflow_on_grid
    write_rgb(overlay_path, overlay_image(target, on_grid, kf_overlay))
    if not aligned:
        log.warning("not aligned: %s", reason)
    return AlignResult(out, e, len(keyflow), flow_method.name, summary["seconds"] or 0.0,
                       flow_path if res is not None else None, kf_path, result_path, overlay_path, aligned, reason)


def _try_align(
    target: np.ndarray, current: np.ndarray, method: FlowMethod, cfg: KeyFlowConfig, K_target: Any, K_current: Any
) -> tuple[KeyFlowResult | None, str]:
    """(result, "") or (None, one-line reason) when the pair cannot be aligned."""
    try:
        return align_images(target, current, method, cfg, K_target=K_target, K_current=K_current), ""
    except AlignmentFailed as e:
        return None, str(e)
    except cv2.error as e:  # an image pair OpenCV cannot process: a result, not a traceback
        log.debug("OpenCV failed on the pair", exc_info=True)
        lines = [ln for ln in str(e).splitlines() if ln.strip()]
        return None, f"OpenCV could not process the pair ({lines[-1].strip() if lines else 'cv2.error'})"


def _result_details(res: KeyFlowResult | None, target: np.ndarray, current: np.ndarray) -> dict[str, Any]:
    """result.json's sizes, timing, grids and keypoint counts (None where the pair failed early)."""

    def grid(which: str) -> dict[str, Any] | None:
        return None if res is None else (getattr(res, which) or Regrid.same(target.shape[:2])).summary()

    return {
        "seconds": None if res is None else res.seconds,
        "target_size": [target.shape[1], target.shape[0]],
        "current_size": [current.shape[1], current.shape[0]],
        "regrid": grid("regrid"),  # the grid E_kpa is measured on
        "flow_grid": grid("flow_grid"),  # the grid the flow ran on
        "n_keypoints_target": None if res is None else len(res.kp_target),
        "n_keypoints_current": None if res is None else len(res.kp_current),
    }
