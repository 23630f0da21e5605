"""Per-pixel fusion of candidate dense flows by an illumination-robust matching cost.

KADFP's network runs at 224 px (its speed budget), so its dense flow is a pixel or two off at 640 px even
where it has the right displacement; DIS is sub-pixel where it converges but fails under strong
lighting change. ``fuse_flows`` keeps, at each pixel, the candidate whose warp makes the current
image look most like the target there: the Hamming distance between census transforms
(unaffected by any monotonic brightness change), summed over a ``window`` × ``window`` box. The
candidates are the network's flow, the network's flow plus a DIS residual (DIS between the target
and the current image warped by the network's flow), and DIS alone (``fuse_with_dis``). Far from the
network's flow (the gate), DIS is kept only where its census cost beats the other two clearly (the
margin): where DIS fails under large motion it is tens of px off yet can still win the census in
flat areas, but where the network is the one that is grossly wrong, DIS must stay a candidate, or
the fusion ends worse than DIS. A variational refinement of the fused flow (OpenCV's, the one DIS
ends with) then brings it to sub-pixel where the candidates were a fraction of a pixel off.

Sensor noise (a dark photo, contrast-stretched) misleads the census: its bits flip at random, and DIS,
which fits the noise, wins costs it should lose. So the pair's noise is estimated (Immerkær's
Laplacian estimator), the census is taken on images smoothed in proportion to it, and the network's
flow, the candidate least moved by noise, is preferred by a margin in proportion to it
(``NoiseAwareConfig``). On the real_warps night pairs this ended 2 of 32 pairs worse than the better
candidate before and none after (``rephoto bench align --suites real_warps``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from rephoto.errors import ConfigError, check_fields
from rephoto.stage2.flowops import pixel_grid

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
# Immerkær's noise-estimation mask: the difference of two Laplacians, blind to planes and ramps.
_NOISE_MASK = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
# A sparse census: the 8 neighbours 2 px away (as good as the full 5×5 here, and a third of the work).
_CENSUS_OFFSETS = ((-2, -2), (-2, 0), (-2, 2), (0, -2), (0, 2), (2, -2), (2, 0), (2, 2))


def dis_flow(a: np.ndarray, b: np.ndarray, preset: str) -> np.ndarray:
    """OpenCV DIS flow a->b between two same-size uint8 grey images (H×W×2 float32)."""
    if preset not in DIS_PRESETS:
        raise ConfigError(f"DIS preset: unknown preset {preset!r}; choose one of {sorted(DIS_PRESETS)}")
    return cv2.DISOpticalFlow_create(DIS_PRESETS[preset]).calc(a, b, None)


@dataclass(frozen=True, kw_only=True)
class VariationalConfig:
    """OpenCV's variational refinement (the last step of DIS): a data term of brightness and gradient
    constancy on the contrast-normalised images, and a smoothness term."""

    fixed_point_iterations: int = 5
    sor_iterations: int = 5
    alpha: float = 20.0  # smoothness weight
    gamma: float = 10.0  # gradient-constancy weight
    delta: float = 5.0  # brightness-constancy weight

    def __post_init__(self) -> None:
        check_fields(self, {"fixed_point_iterations": self.fixed_point_iterations >= 1,
                            "sor_iterations": self.sor_iterations >= 1}, "must be >= 1")
        check_fields(self, {"alpha": self.alpha >= 0, "gamma": self.gamma >= 0, "delta": self.delta >= 0},
                     "must be >= 0")


def variational_refine(a: np.ndarray, b: np.ndarray, flow: np.ndarray, cfg: VariationalConfig) -> np.ndarray:
    """``flow`` (a->b, H×W×2 on a's grid) refined variationally between the uint8 grey images a and b."""
    vr = cv2.VariationalRefinement_create()
    vr.setFixedPointIterations(cfg.fixed_point_iterations)
    vr.setSorIterations(cfg.sor_iterations)
    vr.setAlpha(cfg.alpha)
    vr.setGamma(cfg.gamma)
    vr.setDelta(cfg.delta)
    return vr.calc(a, b, np.array(flow, np.float32, order="C"))


@dataclass(frozen=True, kw_only=True)
class NoiseAwareConfig:
    """How the fusion discounts sensor noise, both in proportion to the pair's noise level (grey levels
    RMS on the contrast-normalised images, the noisier of the two; ``noise_level``) over
    ``reference_level``, the level of the benchmark's night recipe (15–17; 2–4 by day)."""

    reference_level: float = 16.0
    blur_px: float = 1.0  # Gaussian σ the census images are smoothed by at the reference level
    max_blur_px: float = 1.5
    min_blur_px: float = 0.3  # below this σ, no smoothing (daylight)
    # The residual's and DIS's census costs × (1 + this) at the reference level: the network wins ties.
    network_preference: float = 0.06

    def __post_init__(self) -> None:
        check_fields(self, {"reference_level": self.reference_level > 0, "blur_px": self.blur_px >= 0,
                            "max_blur_px": self.max_blur_px >= self.min_blur_px >= 0,
                            "network_preference": 0 <= self.network_preference <= 1},
                     "is out of range (reference_level > 0, blur_px >= 0, max_blur_px >= min_blur_px >= 0, "
                     "network_preference in [0, 1])")

    def blur(self, level: float) -> float:
        """The census images' Gaussian σ (px) at noise ``level``; 0: none."""
        sigma = min(self.blur_px * level / self.reference_level, self.max_blur_px)
        return sigma if sigma >= self.min_blur_px else 0.0

    def preference(self, level: float) -> float:
        return self.network_preference * level / self.reference_level


def noise_level(gray: np.ndarray) -> float:
    """A uint8 grey image's noise, grey levels RMS (Immerkær 1996, "Fast noise variance estimation")."""
    if min(gray.shape) < 3:
        return 0.0
    r = cv2.filter2D(gray.astype(np.float32), -1, _NOISE_MASK)[1:-1, 1:-1]
    return float(math.sqrt(math.pi / 2.0) * np.abs(r).mean() / 6.0)


@dataclass(frozen=True, kw_only=True)
class DenseFusionConfig:
    long_side: int = 640  # fusion (and its DIS) work resolution, long side px
    window: int = 31  # box (px, odd) over which the census cost is summed
    dis_preset: str = "medium"  # DIS alone, a candidate
    residual_preset: str = "fast"  # DIS on the residual after warping by the network's flow
    # DIS is a candidate only within this of the network's flow (px at ``long_side``): where DIS
    # fails (large motion) its flow is tens of px off, and would still win the census in flat areas.
    dis_gate: float = 16.0
    # ...unless its census cost is below this fraction of the better of the other two there (0: never).
    dis_margin: float = 0.7
    # DIS alone is a candidate in the backward flow too (a second DIS run, beside the network). The
    # backward flow is what the forward-backward check reads: with DIS in it, the key flows per real
    # photo pair rose from 968 to 978 (none), 743 to 771 (shadow), 344 to 348 (night; bench align's
    # ``kadfp_nodisbw`` ablation).
    dis_backward: bool = True
    # The variational refinement of the fused flow; None: the fused flow as chosen.
    variational: VariationalConfig | None = field(default_factory=lambda: VariationalConfig())
    # ...of the backward flow too. The backward flow is read only by forward-backward checks: the key
    # flow's (whose ends LK refines, ``stage2.keyflow``) and the 6-DoF controller's at its map points.
    # Without it the key flows per real pair stay within 1.5 % and the points passing the 6-DoF check
    # within 1.4 points, at ~70 ms less per look (docs/BENCHMARKS.md, "KADFP fast enough to fly").
    backward_variational: bool = False
    # Sensor noise discounted in the census (None: the census as it is).
    noise: NoiseAwareConfig | None = field(default_factory=lambda: NoiseAwareConfig())

    def __post_init__(self) -> None:
        check_fields(self, {"window": self.window >= 1 and self.window % 2 == 1}, "must be odd and >= 1")
        check_fields(self, {"dis_margin": 0 <= self.dis_margin <= 1}, "must be in [0, 1] (0: never beyond the gate)")
        check_fields(self, {"dis_gate": self.dis_gate > 0, "long_side": self.long_side >= 16},
                     "is out of range (dis_gate > 0, long_side >= 16)")
        check_fields(self, {"dis_preset": self.dis_preset in DIS_PRESETS,
                            "residual_preset": self.residual_preset in DIS_PRESETS},
                     f"is not a DIS preset (one of {sorted(DIS_PRESETS)})")


def warp_by_flow(img: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``img`` (an image, or a flow field) sampled at x + flow(x) on the flow's grid; borders replicated."""
    xs, ys = pixel_grid(flow.shape[:2])
    return cv2.remap(img, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def residual_flow(a: np.ndarray, b: np.ndarray, flow: np.ndarray, preset: str) -> np.ndarray:
    """``flow`` (a->b) corrected by DIS between a and b warped by it: f'(x) = r(x) + f(x + r(x))."""
    r = dis_flow(a, warp_by_flow(b, flow), preset)
    return r + warp_by_flow(flow, r)


def census(gray: np.ndarray) -> np.ndarray:
    """The sparse census transform of a uint8 grey image: H×W uint8, bit i set where neighbour i
    (``_CENSUS_OFFSETS``) is brighter than the centre."""
    h, w = gray.shape
    p = cv2.copyMakeBorder(gray, 2, 2, 2, 2, cv2.BORDER_REPLICATE)
    code = np.zeros((h, w), np.uint8)
    for i, (dy, dx) in enumerate(_CENSUS_OFFSETS):
        code |= (p[2 + dy : 2 + dy + h, 2 + dx : 2 + dx + w] > gray).view(np.uint8) << np.uint8(i)
    return code


def census_cost(census_a: np.ndarray, b: np.ndarray, flow: np.ndarray, window: int) -> np.ndarray:
    """Per-pixel census Hamming distance between a and b warped by ``flow``, box-summed (H×W)."""
    bits = np.bitwise_count(census_a ^ census(warp_by_flow(b, flow)))
    return cv2.boxFilter(bits, cv2.CV_32F, (window, window), normalize=False)


def select_flows(candidates: list[np.ndarray], costs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(flow H×W×2, index H×W uint8): at each pixel the candidate of least cost (ties keep the earlier)."""
    if not candidates or len(candidates) != len(costs):
        raise ValueError("select_flows: need one cost per candidate, and at least one candidate")
    fused = np.array(candidates[0], np.float32, order="C")
    best = np.array(costs[0], np.float32)
    choice = np.zeros(best.shape, np.uint8)
    as_pixels = _flow_pixels(fused)  # each pixel's (dx, dy) as one 8-byte word: one copy per pixel, not two
    for i, (flow, cost) in enumerate(zip(candidates[1:], costs[1:], strict=True), start=1):
        better = cost < best
        np.copyto(as_pixels, _flow_pixels(np.ascontiguousarray(flow, np.float32)), where=better)
        np.copyto(choice, np.uint8(i), where=better)
        np.minimum(best, cost, out=best)
    return fused, choice


def _flow_pixels(flow: np.ndarray) -> np.ndarray:
    """A C-contiguous float32 H×W×2 flow viewed as H×W 8-byte words (writes go through to ``flow``)."""
    return flow.view(np.int64)[..., 0]


def fuse_flows(
    a: np.ndarray, b: np.ndarray, candidates: list[np.ndarray], cfg: DenseFusionConfig = DenseFusionConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """(fused flow H×W×2, index of the candidate kept per pixel H×W uint8) for flows a->b on a's grid.

    ``a``, ``b`` are same-size contrast-normalised uint8 grey images; ties keep the earlier candidate.
    """
    if not candidates:
        raise ValueError("fuse_flows: no candidate flow")
    census_a = census(a)
    return select_flows(candidates, [census_cost(census_a, b, f, cfg.window) for f in candidates])


def _noise_discount(
    a: np.ndarray, b: np.ndarray, noise: NoiseAwareConfig | None
) -> tuple[np.ndarray, np.ndarray, float]:
    """The images the census reads (smoothed under noise) and the network's preference at the pair's noise."""
    if noise is None:
        return a, b, 0.0
    level = max(noise_level(a), noise_level(b))
    sigma = noise.blur(level)
    if sigma > 0:
        a, b = (cv2.GaussianBlur(g, (0, 0), sigma) for g in (a, b))
    return a, b, noise.preference(level)


def fuse_with_dis(
    a: np.ndarray,
    b: np.ndarray,
    network: np.ndarray,
    dis: np.ndarray | None,
    cfg: DenseFusionConfig = DenseFusionConfig(),
) -> np.ndarray:
    """The fused flow a->b from the network's flow and DIS's (both on a's grid, a and b same size):
    candidates the network, the network plus a DIS residual, and DIS (``None``: not a candidate),
    which counts beyond ``cfg.dis_gate`` px of the network only where its cost is under
    ``cfg.dis_margin`` of the others' (ties keep the earlier); then refined (``cfg.variational``).
    Under noise the census is taken on smoothed images and the network preferred (``cfg.noise``)."""
    ca, cb, prefer = _noise_discount(a, b, cfg.noise)
    census_a = census(ca)
    candidates = [network, residual_flow(a, b, network, cfg.residual_preset)]
    costs = [census_cost(census_a, cb, f, cfg.window) for f in candidates]
    if dis is not None:
        d = dis - network
        far = d[..., 0] ** 2 + d[..., 1] ** 2 > cfg.dis_gate**2
        cost = census_cost(census_a, cb, dis, cfg.window)
        doubtful = far & ~(cost < cfg.dis_margin * np.minimum(costs[0], costs[1]))
        candidates.append(dis)
        costs.append(np.where(doubtful, np.inf, cost).astype(np.float32))
    costs[1:] = [c * np.float32(1.0 + prefer) for c in costs[1:]]
    fused = select_flows(candidates, costs)[0]
    if cfg.variational is None:
        return fused
    return variational_refine(a, b, fused, cfg.variational)
