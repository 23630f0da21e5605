"""Change detection on an aligned image pair, robust to illumination.

The current photo is first warped onto the target's grid (``warp_to_target``), so both images share
pixels; the warp's invalid areas are masked. Three cues are compared, each built to ignore the ways
lighting changes an image:

- **structure**: SSIM's contrast × structure term on log-intensity. A change in light multiplies
  radiance, so in log space it adds an offset, which the local mean removal cancels; gain drops out.
- **lightness**: the local log-intensity ratio of the two images minus its large-scale median (the
  illumination field), so only ratios that differ from their surroundings count.
- **colour**: the same residual on log-chromaticity (log R/G, log B/G), which absorbs white balance.

The per-pixel score (0..1) is the largest cue, each divided by its own scale. ``sensitivity``
(a per-target setting, 0..1) sets the threshold; small regions are dropped. The result is a mask,
connected regions with boxes and scores, and an overall score (the changed fraction of valid pixels).

``difference_baseline`` is the plain comparison a benchmark measures against: absolute grey-level
difference with an Otsu threshold.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from rephoto.errors import ConfigError, RephotoError, check_fields

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class ChangeConfig:
    """Change detector settings; scales are in the cue's own units (log-intensity, SSIM)."""

    window_sigma: float = 2.0  # Gaussian window of the local statistics (pixels at 640 px width)
    illumination_scale: float = 0.12  # median window of the illumination field, fraction of the width
    structure_scale: float = 0.6  # 1 - SSIM_cs that counts as fully changed
    lightness_scale: float = 0.7  # log-ratio residual that counts as fully changed
    colour_scale: float = 0.35  # log-chromaticity residual that counts as fully changed
    log_eps: float = 6.0  # added to grey levels (0..255) before the log: tames dark-pixel noise
    ssim_c: float = 0.004  # SSIM constant on log-intensity variances
    residual_px: int = 9  # median window of the illumination-step filter (pixels at 640 px width)
    residual_scale: float = 1.0  # texture residual, relative to the images' texture, that counts fully
    seed_threshold: float = 1.0  # texture-residual seeds need this fraction of the score threshold
    seed_frac: float = 0.05  # a region must hold this fraction of texture-residual evidence
    noise_k: float = 3.0  # noise margin: multiples of the estimated sensor noise
    min_area_frac: float = 0.0015  # regions smaller than this fraction of the image are dropped
    invalid_erode_px: int = 5  # shrink the valid mask by this much (warp borders are unreliable)
    threshold_at_half: float = 0.5  # score threshold at sensitivity 0.5
    max_regions: int = 50
    pre_blur_sigma: float = 0.0  # Gaussian blur of both images first (pixels at 640 px width)
    shift_tolerance_px: int = 1  # a pixel changes only if no shift of up to this many pixels explains it

    def __post_init__(self) -> None:
        check_fields(self, {"window_sigma": self.window_sigma > 0,
                            "illumination_scale": 0 < self.illumination_scale < 1, "log_eps": self.log_eps > 0,
                            "threshold_at_half": 0 < self.threshold_at_half < 1})


CHANGE_PRESETS: dict[str, ChangeConfig] = {
    "default": ChangeConfig(),
    "strict": ChangeConfig(seed_frac=0.2, min_area_frac=0.004),
}


@dataclass(frozen=True)
class Region:
    """A connected changed region: bbox (x, y, w, h) in target pixels, area in pixels, mean score."""

    bbox: tuple[int, int, int, int]
    area: int
    score: float

    def to_dict(self) -> dict:
        return {"bbox": list(self.bbox), "area": self.area, "score": self.score}


@dataclass(frozen=True)
class ChangeResult:
    """mask H×W bool; score_map H×W float32 in 0..1 (0 where invalid); regions largest first;
    score = changed fraction of the valid pixels; threshold used."""

    mask: np.ndarray
    score_map: np.ndarray
    regions: list[Region]
    score: float
    threshold: float


def _check_pair(a: np.ndarray, b: np.ndarray) -> None:
    for name, img in (("target", a), ("aligned", b)):
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ConfigError(f"change detection: {name} image must be uint8 H×W×3, got {img.dtype} {img.shape}")
    if a.shape != b.shape:
        raise ConfigError(f"change detection: target {a.shape} and aligned {b.shape} images differ in size")


def warp_to_target(current_rgb: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The current image resampled on the target's grid, and where that is valid.

    current_rgb: uint8 H'×W'×3; flow: float32 H×W×2 on the target grid, ``x_current = x_target +
    flow[y, x]`` in current pixels. Returns (aligned uint8 H×W×3, valid bool H×W): invalid where the
    flow points outside the current image or is not finite.
    """
    flow = np.asarray(flow, np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ConfigError(f"warp_to_target: flow must be H×W×2, got {flow.shape}")
    if current_rgb.dtype != np.uint8 or current_rgb.ndim != 3 or current_rgb.shape[2] != 3:
        raise ConfigError(f"warp_to_target: current image must be uint8 H×W×3, got {current_rgb.dtype}")
    H, W = flow.shape[:2]
    h, w = current_rgb.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    finite = np.isfinite(flow).all(axis=2)
    fl = np.where(finite[..., None], flow, 0.0)
    mx, my = xx + fl[..., 0], yy + fl[..., 1]
    aligned = cv2.remap(current_rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    valid = finite & (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    return aligned, valid


def _blur(x: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)


def _masked_median(x: np.ndarray, valid: np.ndarray, ksize: int) -> np.ndarray:
    """A large-window median of x over valid pixels (invalid ones filled first), on a downscaled grid."""
    fill = float(np.median(x[valid])) if valid.any() else 0.0
    y = np.where(valid, x, fill).astype(np.float32)
    H, W = y.shape
    s = max(1, ksize // 9)  # downscale so a 9-px median window spans ksize pixels
    small = cv2.resize(y, (max(1, W // s), max(1, H // s)), interpolation=cv2.INTER_AREA)
    # cv2.medianBlur works on float32 only for ksize 3 or 5; quantise to uint8 around the fill value
    lo, hi = np.percentile(small, 1), np.percentile(small, 99)
    span = max(hi - lo, 1e-6)
    q = np.clip((small - lo) / span * 255.0, 0, 255).astype(np.uint8)
    q = cv2.medianBlur(cv2.medianBlur(q, 9), 9)
    med = q.astype(np.float32) / 255.0 * span + lo
    return cv2.resize(med, (W, H), interpolation=cv2.INTER_LINEAR)


def noise_sigma(rgb: np.ndarray) -> float:
    """Sensor noise standard deviation in grey levels (Immerkaer's estimator), from a uint8 H×W×3 image."""
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    r = np.abs(cv2.filter2D(g, -1, k, borderType=cv2.BORDER_REFLECT))[1:-1, 1:-1]
    return float(np.sqrt(np.pi / 2) / 6.0 * r.mean())


def change_score_map(
    target_rgb: np.ndarray, aligned_rgb: np.ndarray, valid: np.ndarray, config: ChangeConfig = ChangeConfig()
) -> np.ndarray:
    """Per-pixel change score, float32 H×W in 0..1 (0 where invalid). Images uint8 H×W×3, same size.

    Every cue is compared against what sensor noise alone would give at that brightness (a dark
    image carries little evidence), so lighting that only darkens a view does not read as change.
    """
    _check_pair(target_rgb, aligned_rgb)
    W = target_rgb.shape[1]
    sig = config.window_sigma * max(1.0, W / 640.0)
    a = target_rgb.astype(np.float32) + config.log_eps
    b = aligned_rgb.astype(np.float32) + config.log_eps
    ga, gb = a.mean(axis=2), b.mean(axis=2)
    la, lb = np.log(ga), np.log(gb)
    # log-domain noise variance per pixel: (sigma_n / I)^2, and of a window mean (area 4 pi sig^2)
    na = (config.noise_k * noise_sigma(target_rgb) / _blur(ga, sig)) ** 2
    nb = (config.noise_k * noise_sigma(aligned_rgb) / _blur(gb, sig)) ** 2
    noise = na + nb
    noise_mean = noise / (4 * np.pi * sig * sig)
    # structure: SSIM contrast*structure on log intensity (gain-invariant)
    ma, mb = _blur(la, sig), _blur(lb, sig)
    va = np.maximum(_blur(la * la, sig) - ma * ma, 0)
    vb = np.maximum(_blur(lb * lb, sig) - mb * mb, 0)
    cab = _blur(la * lb, sig) - ma * mb
    c = config.ssim_c + noise
    ssim_cs = (2 * cab + c) / (va + vb + c)
    structure = np.clip(1.0 - ssim_cs, 0, 2) / config.structure_scale
    # lightness: local log ratio minus the illumination field
    k = max(9, round(config.illumination_scale * W))
    ratio = ma - mb
    light = np.abs(ratio - _masked_median(ratio, valid, k)) / (config.lightness_scale + 3 * np.sqrt(noise_mean))
    # colour: log chromaticity ratio residuals
    colour = np.zeros_like(light)
    for ch in (0, 2):
        ca = _blur(np.log(a[..., ch] / a[..., 1]), sig)
        cb = _blur(np.log(b[..., ch] / b[..., 1]), sig)
        d = ca - cb
        colour = np.maximum(colour, np.abs(d - _masked_median(d, valid, k)))
    colour /= config.colour_scale + 6 * np.sqrt(noise_mean)
    score = np.clip(np.maximum(np.maximum(structure, light), colour), 0, 1).astype(np.float32)
    score[~valid] = 0.0
    return score


def _median(x: np.ndarray, k: int) -> np.ndarray:
    """An edge-preserving median of float32 x spanning about k pixels: repeated 5×5 medians
    (OpenCV runs larger float medians only on uint8)."""
    y = np.ascontiguousarray(x, np.float32)
    for _ in range(max(1, round((k - 1) / 4))):
        y = cv2.medianBlur(y, 5)
    return y


def texture_residual_map(
    target_rgb: np.ndarray, aligned_rgb: np.ndarray, config: ChangeConfig = ChangeConfig()
) -> np.ndarray:
    """Evidence of a different surface, float32 H×W in 0..1.

    The log ratio of the two images minus its edge-preserving median: illumination (smooth, or a
    sharp shadow step) leaves little there; a different surface leaves its texture. Its local RMS,
    beyond what noise explains, relative to the two images' own high-pass texture energy.
    """
    W = target_rgb.shape[1]
    sig = config.window_sigma * max(1.0, W / 640.0)
    ga = target_rgb.astype(np.float32).mean(axis=2) + config.log_eps
    gb = aligned_rgb.astype(np.float32).mean(axis=2) + config.log_eps
    noise = (config.noise_k * noise_sigma(target_rgb) / _blur(ga, sig)) ** 2
    noise += (config.noise_k * noise_sigma(aligned_rgb) / _blur(gb, sig)) ** 2
    rk = max(config.residual_px, round(config.residual_px * W / 640)) | 1
    la, lb = np.log(ga), np.log(gb)
    ha = la - _median(la, rk)
    hb = lb - _median(lb, rk)
    d = lb - la
    res = d - _median(d, rk)
    num = np.maximum(_blur(res * res, sig) - noise, 0)
    den = 0.5 * (_blur(ha * ha, sig) + _blur(hb * hb, sig)) + noise + config.ssim_c
    return np.clip(np.sqrt(num / den) / config.residual_scale, 0, 1).astype(np.float32)


def threshold_for(sensitivity: float, config: ChangeConfig = ChangeConfig()) -> float:
    """Score threshold for a sensitivity in [0, 1]: 0 -> 0.95 (only strong changes), 1 -> 0.05."""
    if not 0.0 <= sensitivity <= 1.0:
        raise ConfigError(f"change sensitivity must be in [0, 1], got {sensitivity}")
    t0 = config.threshold_at_half
    if sensitivity <= 0.5:
        return float(0.95 + (t0 - 0.95) * sensitivity / 0.5)
    return float(t0 + (0.05 - t0) * (sensitivity - 0.5) / 0.5)


def _regions(
    mask: np.ndarray, score: np.ndarray, seeds: np.ndarray | None, seed_frac: float, min_area: int, max_regions: int
) -> tuple[np.ndarray, list[Region]]:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    n_seed = np.bincount(labels[seeds], minlength=n) if seeds is not None else None
    regions = []
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < min_area or (n_seed is not None and n_seed[i] < seed_frac * area):
            continue
        keep[i] = True
        regions.append(Region((x, y, w, h), area, float(score[labels == i].mean())))
    regions.sort(key=lambda r: r.area, reverse=True)
    return keep[labels], regions[:max_regions]


def _clean(mask: np.ndarray, valid: np.ndarray, W: int) -> np.ndarray:
    r = max(1, round(1.5 * W / 640))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel)
    return (m > 0) & valid


def _eroded(valid: np.ndarray, px: int) -> np.ndarray:
    if px <= 0:
        return valid
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * px + 1, 2 * px + 1))
    return cv2.erode(valid.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=1) > 0


def _shift(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """img moved by (dx, dy) pixels, edges replicated."""
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, M, img.shape[1::-1], flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)


def detect_changes(
    target_rgb: np.ndarray,
    aligned_rgb: np.ndarray,
    valid_mask: np.ndarray | None = None,
    config: ChangeConfig = ChangeConfig(),
    sensitivity: float = 0.5,
) -> ChangeResult:
    """Changes between a target photo and the new photo warped onto it (both uint8 H×W×3).

    valid_mask: bool H×W, where the aligned image holds real pixels (None: all). ``sensitivity`` in
    [0, 1] is the per-target setting: higher finds fainter changes.
    """
    _check_pair(target_rgb, aligned_rgb)
    H, W = target_rgb.shape[:2]
    valid = np.ones((H, W), bool) if valid_mask is None else np.asarray(valid_mask, bool)
    if valid.shape != (H, W):
        raise ConfigError(f"change detection: valid mask {valid.shape} does not match the images {(H, W)}")
    valid = _eroded(valid, config.invalid_erode_px)
    thr = threshold_for(sensitivity, config)
    if config.pre_blur_sigma > 0:  # tame sensor noise in both images alike
        s = config.pre_blur_sigma * max(1.0, W / 640.0)
        target_rgb = cv2.GaussianBlur(target_rgb, (0, 0), s)
        aligned_rgb = cv2.GaussianBlur(aligned_rgb, (0, 0), s)
    score = seed_map = None
    r = config.shift_tolerance_px
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if abs(dx) + abs(dy) > r:  # a diamond of shifts: 5 for r = 1
                continue
            # the new photo moved by (dx, dy): a residual misalignment of the warp is not a change
            shifted = aligned_rgb if dx == dy == 0 else _shift(aligned_rgb, dx, dy)
            sc = change_score_map(target_rgb, shifted, valid, config)
            score = sc if score is None else np.minimum(score, sc)
            if config.seed_frac > 0:
                sm = texture_residual_map(target_rgb, shifted, config)
                seed_map = sm if seed_map is None else np.minimum(seed_map, sm)
    mask = _clean(score >= thr, valid, W)
    seeds = seed_map >= config.seed_threshold * thr if seed_map is not None else None
    min_area = max(1, round(config.min_area_frac * H * W))
    mask, regions = _regions(mask, score, seeds, config.seed_frac, min_area, config.max_regions)
    n_valid = int(valid.sum())
    frac = float(mask.sum() / n_valid) if n_valid else 0.0
    log.debug("change: %d regions, %.2f %% of %d valid px, threshold %.2f", len(regions), 100 * frac, n_valid, thr)
    return ChangeResult(mask, score, regions, frac, thr)


def compare_pair(
    target_rgb: np.ndarray,
    current_rgb: np.ndarray,
    flow: np.ndarray,
    config: ChangeConfig = ChangeConfig(),
    sensitivity: float = 0.5,
) -> tuple[np.ndarray, np.ndarray, ChangeResult]:
    """Warp the new photo onto the target with ``flow`` (H×W×2, target grid) and detect changes.

    Returns (aligned uint8 H×W×3, valid bool H×W, ChangeResult): what the archive stores per target.
    """
    aligned, valid = warp_to_target(current_rgb, flow)
    return aligned, valid, detect_changes(target_rgb, aligned, valid, config, sensitivity)


def align_and_compare(target_rgb: np.ndarray, current: np.ndarray, aligner: Any, config: ChangeConfig,
                      sensitivity: float, target_id: str) -> dict[str, Any]:
    """Dense flow target -> new photo (``aligner(target, current)``: anything with ``keyflow`` N×4,
    ``e_kpa`` and ``flow`` H×W×2), the warped pair and the change detection: the patrol's per-target
    analysis, and the reanalysis's. Keys, each only when found: keyflow, e_kpa, flow, aligned, valid,
    change (ChangeResult). An alignment that fails (RephotoError) leaves the plain comparison of
    same-sized photos."""
    out: dict[str, Any] = {}
    try:
        ar = aligner(target_rgb, current)
        flow = getattr(ar, "flow", None)
        out["keyflow"] = np.asarray(ar.keyflow, np.float32).reshape(-1, 4)
        out["e_kpa"] = float(getattr(ar, "e_kpa", np.nan))
    except RephotoError as e:
        log.warning("target %s: no alignment of the new photo (%s)", target_id, e)
        flow = None
    if flow is not None and flow.shape[:2] == target_rgb.shape[:2]:
        aligned, valid, ch = compare_pair(target_rgb, current, flow, config, sensitivity)
        out.update(flow=np.asarray(flow, np.float32), aligned=aligned, valid=valid)
    elif current.shape == target_rgb.shape:
        ch = detect_changes(target_rgb, current, None, config, sensitivity)
        out.update(aligned=current)
    else:
        return out
    out["change"] = ch
    return out


def difference_baseline(
    target_rgb: np.ndarray, aligned_rgb: np.ndarray, valid_mask: np.ndarray | None = None
) -> np.ndarray:
    """Plain differencing: |grey_a - grey_b| thresholded by Otsu over the valid pixels; bool H×W."""
    _check_pair(target_rgb, aligned_rgb)
    valid = np.ones(target_rgb.shape[:2], bool) if valid_mask is None else np.asarray(valid_mask, bool)
    ga = cv2.cvtColor(target_rgb, cv2.COLOR_RGB2GRAY).astype(np.int16)
    gb = cv2.cvtColor(aligned_rgb, cv2.COLOR_RGB2GRAY).astype(np.int16)
    d = np.abs(ga - gb).astype(np.uint8)
    if not valid.any():
        return np.zeros_like(valid)
    t, _ = cv2.threshold(d[valid].reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return (d > t) & valid


def mask_scores(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """precision, recall, IoU and F1 of a predicted bool mask against ground truth (within valid)."""
    v = np.ones(gt.shape, bool) if valid is None else valid
    p, g = pred & v, gt & v
    tp = float((p & g).sum())
    fp = float((p & ~g).sum())
    fn = float((~p & g).sum())
    prec = tp / (tp + fp) if tp + fp else (1.0 if not g.any() else 0.0)
    rec = tp / (tp + fn) if tp + fn else 1.0
    iou = tp / (tp + fp + fn) if tp + fp + fn else 1.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return {"precision": prec, "recall": rec, "iou": iou, "f1": f1}


def heatmap_rgb(target_rgb: np.ndarray, result: ChangeResult, alpha: float = 0.55) -> np.ndarray:
    """uint8 H×W×3: the target dimmed, the score as a heat overlay, region boxes in yellow."""
    heat = cv2.applyColorMap((np.clip(result.score_map, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET)
    heat = cv2.cvtColor(heat, cv2.COLOR_BGR2RGB).astype(np.float32)
    base = target_rgb.astype(np.float32) * 0.6
    w = (alpha * np.clip(result.score_map, 0, 1))[..., None]
    out = np.clip(base * (1 - w) + heat * w, 0, 255).astype(np.uint8)
    for r in result.regions:
        x, y, bw, bh = r.bbox
        cv2.rectangle(out, (x, y), (x + bw - 1, y + bh - 1), (255, 230, 0), 2)
    return out
