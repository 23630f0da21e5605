"""`rephoto bench align`: dense flow and key flow accuracy of the Stage 2 methods, and their speed.

Suites (one table row per suite × condition × method; ``align.json`` / ``align.md``):

- ``sim``: simulator pairs (``sim.pairs.benchmark_config``: noon targets, every lighting preset as the
  current view, poses ±0.5 m / ±5°, random scene changes) scored against the simulator's
  ground-truth flow (occlusions and changed regions excluded). Dense: EPE and the fraction of
  pixels with error > 1 / 3 / 5 px. Key flow: error = distance between the key flow's current end
  and the ground-truth flow's end at its target start; median and mean over all key flows of the
  condition, the median key-flow count per pair (``kf_count``) and the median count per pair within
  1 px of the ground truth (``kf_good``: random flows also land near keypoints, so the raw count
  alone says little).
- ``real_synth``: real photos (``../shared/data/real``) with a small synthetic viewpoint change (a
  mild random affine / thin-plate warp, exact ground-truth flow) and a synthetic lighting change
  (``bench.lighting``: ``none``, ``exposure``, ``overcast``, ``shadow``, ``white_balance``, ``dusk``,
  ``night``). ``epe_px`` is the mean over pairs of each pair's mean error, ``epe_median_px`` their median;
  ``worse_pairs`` (the shipped ``kadfp`` only, when ``dis`` and ``kadfp_raw`` run too) counts the pairs
  whose error is over 2 % above the better of the fusion's two candidates on that pair.
- ``strecha``: real pairs with ground-truth poses (Strecha fountain-P11, Herz-Jesus-P8, entry-P10,
  neighbouring images): Sampson error of the key flow under the true F. The current view is also relit
  (``strecha_lightings``: conditions ``neighbours/dusk``, ``neighbours/night``; ``neighbours`` as taken).
- ``curve``: accuracy against time over the work resolution (DIS, KADFP) and GRU iterations
  (KADFP) on the simulator's dusk and night pairs.

Methods: ``zero`` (identity flow) and ``gt`` (the ground-truth flow under the paper's key-flow rule,
without the forward-backward check: the floor that keypoint-ended key flow sets, on the suites with
ground truth), two references; ``dis``, ``sift``, and KADFP checkpoints:
``kadfp`` (the shipped configuration), ``kadfp_cnn`` (CNN feature encoder), ``kadfp_nokp`` (trained
without the keypoint loss). A KADFP method without a checkpoint is reported as one "skipped" row.
Each method is scored with its own key-flow rule (``method.keyflow``): the KADFP methods refine
their flow ends at keypoints by Lucas–Kanade (``stage2.refine``), DIS and SIFT use the paper's rule.
The ablations of that refinement (``REFINE_VARIANTS``): ``kadfp_raw`` (the shipped weights, the
paper's rule on the raw flow), ``dis_lk`` and ``sift_lk`` (the baselines with the same refinement).
The fusion's ablations (``FUSION_VARIANTS``): the shipped KADFP with one of its parts taken out,
``kadfp_prev`` with the four of issue 18, and ``kadfp_bwvr`` with the backward flow's variational
refinement put back.
``seconds`` is the median wall-clock time of ``align_images`` per pair (flow both ways, SIFT
keypoints in both images, key-flow selection). A method that raises ``AlignmentFailed`` on a pair
counts in ``failed`` and adds no dense error and zero key flows for that pair.
``keyflow_radius`` (``--keyflow-radius``) scores every method, the references included, with one
key-flow radius instead of its rule's own 2 px.
"""

from __future__ import annotations

import logging
import math
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rephoto import geometry
from rephoto.bench.align_methods import (
    FUSION_VARIANTS,
    KADFP_METHODS,
    KADFP_VARIANTS,
    REFERENCE_METHODS,
    REFINE_VARIANTS,
    GroundTruthFlow,
    WithKeyFlow,
    ZeroFlow,
    build_method,
    fusion_variant,
    trained_sites_of,
    with_radius,
)
from rephoto.bench.align_targets import (
    DARK_RATIO,
    GOOD_KF_PX,
    TARGET_KF_COUNT,
    TARGET_KF_MEDIAN_PX,
    TARGET_SECONDS,
    check_targets,
    real_photo_targets,
    verdict_le,
)
from rephoto.bench.align_warps import SMALL_VIEW_CHANGE, WARP_CLASSES, view_change
from rephoto.bench.common import markdown_table, write_results
from rephoto.bench.lighting import LIGHTINGS, relight
from rephoto.errors import check_fields
from rephoto.sim.pairs import SimPairConfig, benchmark_config, generate_sim_pairs
from rephoto.stage2.align import KeyFlowResult, align_images
from rephoto.stage2.flowops import sample_flow
from rephoto.stage2.imageio import read_rgb
from rephoto.stage2.kadfp.data import strecha_pairs
from rephoto.stage2.kadfp.scenes import site_of
from rephoto.stage2.kadfp.simpairs import load_gt_flow, load_sim_pairs
from rephoto.stage2.kadfp.warps import Warp, WarpConfig, dense_flows, random_warp, warp_image
from rephoto.stage2.keyflow import KeyFlowConfig
from rephoto.stage2.methods import AlignmentFailed, DISConfig, DISMethod, FlowMethod, KADFPInferenceConfig

log = logging.getLogger(__name__)

COMMAND = "rephoto bench align"
REAL_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
WORSE_TOLERANCE = 0.02  # worse_pairs: a pair is worse than its best candidate by more than this fraction
DEFAULT_METHODS = ("dis", "sift", "kadfp", "kadfp_cnn", "kadfp_nokp", *REFINE_VARIANTS)
COLUMNS = (
    "suite", "condition", "method", "config", "pairs", "failed", "epe_px", "epe_median_px", "out1", "out3", "out5",
    "kf_median_px", "kf_mean_px", "kf_count", "kf_good", "sampson_median_px", "seconds", "worse_pairs", "note",
)
REAL_LIGHTINGS = LIGHTINGS
SUITES = ("sim", "real_synth", "real_warps", "strecha", "curve")
WARP_LIGHTINGS = ("none", "overcast", "shadow_soft", "shadow", "shadow_deep", "white_balance_4000k", "white_balance",
                  "white_balance_2500k", "dusk", "night")


@dataclass(frozen=True, kw_only=True)
class AlignBenchConfig:
    sim: SimPairConfig = field(default_factory=lambda: benchmark_config(quick=False))
    real_photos: int = 13  # real photos for the synthetic suite (0: skip the suite)
    real_long_side: int = 640
    real_lightings: tuple[str, ...] = REAL_LIGHTINGS
    real_warp: WarpConfig = field(default_factory=lambda: SMALL_VIEW_CHANGE)
    # ``real_warps``: larger viewpoint changes (``bench.align_warps``) × lightings at several strengths
    warp_photos: int = 8  # real photos (0: skip the suite)
    warp_classes: tuple[str, ...] = WARP_CLASSES
    warp_lightings: tuple[str, ...] = WARP_LIGHTINGS
    suites: tuple[str, ...] = SUITES  # which suites run (``--suites``)
    strecha_pairs_per_scene: int = 9  # neighbouring pairs per Strecha scene (0: skip the suite)
    strecha_long_side: int = 640
    strecha_lightings: tuple[str, ...] = ("none", "dusk", "night")  # the current view relit (``bench.lighting``)
    curve_long_sides: tuple[int, ...] = (160, 224, 320, 480)
    curve_iters: tuple[int, ...] = (4, 8, 12)  # KADFP GRU iterations for the curve
    keyflow: KeyFlowConfig | None = None  # None: each method's own rule (``method.keyflow``)
    keyflow_radius: float | None = None  # every rule's radius r instead of its own (px); None: own
    # Strecha sites not scored besides those a benched checkpoint trained on (``--skip-sites``): to
    # score two checkpoints on the same scenes when only one of them trained on a site.
    skip_sites: tuple[str, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"keyflow_radius": self.keyflow_radius is None or self.keyflow_radius > 0},
                     "(--keyflow-radius) must be > 0 px")
        unknown = sorted(set(self.suites) - set(SUITES))
        check_fields(self, {"suites": not unknown}, f"(--suites): unknown {', '.join(unknown)}; choose from "
                     f"{', '.join(SUITES)}")


BENCH_PRESETS: dict[str, AlignBenchConfig] = {
    "full": AlignBenchConfig(),
    # about 3 minutes on 2 shared CPU cores (first run; the simulator pairs are cached after it)
    "quick": AlignBenchConfig(
        sim=benchmark_config(quick=True),
        real_photos=4,
        real_long_side=480,
        warp_photos=2,
        strecha_pairs_per_scene=1,
        strecha_long_side=512,
        curve_long_sides=(160, 224),
        curve_iters=(4, 8),
    ),
}


# ---- scoring ----------------------------------------------------------------------------------


def dense_errors(flow: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """EPE and 1/3/5 px outlier fractions of ``flow`` (H×W×2) against ``gt`` over ``valid`` (H×W)."""
    e = np.linalg.norm(flow[valid].astype(np.float64) - gt[valid], axis=1)
    if len(e) == 0:
        return {"epe_px": math.nan, "out1": math.nan, "out3": math.nan, "out5": math.nan}
    return {"epe_px": float(e.mean()), "out1": float((e > 1).mean()), "out3": float((e > 3).mean()),
            "out5": float((e > 5).mean())}


def keyflow_errors(keyflow: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per key flow (N×4): ‖current end − (target start + GT flow at the start)‖, for the key flows
    whose four neighbouring GT pixels are all valid (bilinear GT). Returns M ≤ N errors (px)."""
    kf = np.asarray(keyflow, np.float64).reshape(-1, 4)
    if len(kf) == 0:
        return np.zeros(0)
    h, w = valid.shape
    x0 = np.clip(np.floor(kf[:, 0]).astype(int), 0, w - 1)
    y0 = np.clip(np.floor(kf[:, 1]).astype(int), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ok = valid[y0, x0] & valid[y0, x1] & valid[y1, x0] & valid[y1, x1]
    ends = kf[ok, :2] + sample_flow(gt, kf[ok, :2])
    return np.linalg.norm(kf[ok, 2:4] - ends, axis=1)


def _align(
    method: FlowMethod, target: np.ndarray, current: np.ndarray, cfg: KeyFlowConfig
) -> tuple[KeyFlowResult | None, float]:
    """(result or None on AlignmentFailed, wall-clock seconds either way)."""
    t0 = time.perf_counter()
    try:
        res = align_images(target, current, method, cfg)
    except AlignmentFailed as e:
        log.debug("%s failed on a pair: %s", method.name, e)
        return None, time.perf_counter() - t0
    return res, res.seconds


@dataclass
class Tally:
    """Accumulates one row: each pair's dense and key-flow errors, counts and seconds."""

    dense: list[dict[str, float]] = field(default_factory=list)
    kf_err: list[np.ndarray] = field(default_factory=list)
    sampson: list[np.ndarray] = field(default_factory=list)
    counts: list[int] = field(default_factory=list)
    good: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    pair_epe: list[float] = field(default_factory=list)  # each pair's EPE in case order (NaN: failed)
    failed: int = 0

    def add(self, result: tuple[KeyFlowResult | None, float], gt: np.ndarray | None = None,
            valid: np.ndarray | None = None, F: np.ndarray | None = None) -> None:
        res, seconds = result
        self.seconds.append(seconds)
        has_gt = gt is not None and valid is not None
        if res is None:
            self.failed += 1
            self.counts.append(0)
            if has_gt:
                self.good.append(0)
                self.pair_epe.append(math.nan)
            return
        self.counts.append(res.n_keyflow)
        if has_gt:
            self.dense.append(dense_errors(res.flow, gt, valid))
            self.pair_epe.append(self.dense[-1]["epe_px"])
            self.kf_err.append(keyflow_errors(res.keyflow, gt, valid))
            self.good.append(int((self.kf_err[-1] <= GOOD_KF_PX).sum()))
        if F is not None and res.n_keyflow:
            self.sampson.append(geometry.sampson_error(F, res.keyflow[:, :2], res.keyflow[:, 2:4]))

    def row(self, suite: str, condition: str, method: str, config: str = "") -> dict[str, Any]:
        def mean(k: str) -> float:
            v = [d[k] for d in self.dense if np.isfinite(d[k])]
            return float(np.mean(v)) if v else math.nan

        kf = np.concatenate(self.kf_err) if self.kf_err else np.zeros(0)
        sa = np.concatenate(self.sampson) if self.sampson else np.zeros(0)
        return {
            "suite": suite,
            "condition": condition,
            "method": method,
            "config": config,
            "pairs": len(self.counts),
            "failed": self.failed,
            **{k: mean(k) for k in ("epe_px", "out1", "out3", "out5")},
            "epe_median_px": float(np.nanmedian(self.pair_epe)) if np.isfinite(self.pair_epe).any() else math.nan,
            "worse_pairs": math.nan,
            "kf_median_px": float(np.median(kf)) if len(kf) else math.nan,
            "kf_mean_px": float(np.mean(kf)) if len(kf) else math.nan,
            "kf_count": float(np.median(self.counts)) if self.counts else math.nan,
            "kf_good": float(np.median(self.good)) if self.good else math.nan,
            "sampson_median_px": float(np.median(sa)) if len(sa) else math.nan,
            "seconds": float(np.median(self.seconds)) if self.seconds else math.nan,
            "note": "",
        }


# ---- suites -----------------------------------------------------------------------------------

Case = tuple[str, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]
# (condition, target, current, gt flow, gt valid, F)


def sim_cases(sim_dir: Path) -> list[Case]:
    """Simulator pairs (condition = current lighting) with their evaluation-only GT flow."""
    cases: list[Case] = []
    for r in load_sim_pairs(sim_dir):
        gt, valid = load_gt_flow(r)
        cases.append((r.lighting_current, read_rgb(r.target), read_rgb(r.current), gt, valid, None))
    return cases


def resize_long(img: np.ndarray, long_side: int) -> np.ndarray:
    """``img`` shrunk (never enlarged) so that its longer side is ``long_side``."""
    s = long_side / max(img.shape[:2])
    if s >= 1:
        return img
    return cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)


def held_out_scenes(real_dir: Path, skip_sites: set[str] = frozenset()) -> list[Path]:
    """The Strecha scene folders whose site no benched checkpoint trained on (``scenes.trained_sites``)."""
    return [s for s in sorted((real_dir / "strecha").glob("*")) if site_of(s.name) not in skip_sites]


def real_photo_paths(real_dir: Path, n: int, skip_sites: set[str] = frozenset()) -> list[Path]:
    """Up to ``n`` real photos kept out of training: the held-out Strecha scenes' images, taking the
    scenes in turn (first image of each, then the next, ...); the Sacré-Cœur photos (which the shipped
    weights were trained on) only when Strecha has too few."""
    scenes = [sorted((s / "images").glob("*.jpg")) for s in held_out_scenes(real_dir, skip_sites)]
    turns = [ps[i] for i in range(max(map(len, scenes), default=0)) for ps in scenes if i < len(ps)]
    return (turns + sorted((real_dir / "sacre_coeur" / "mapping").glob("*.jpg")))[:n]


def _warped_cases(img: np.ndarray, T: Warp, lightings: Sequence[str], rng: np.random.Generator,
                  label: Callable[[str], str] = str) -> list[Case]:
    """``img`` as the target against its warp by ``T`` under each lighting, with the exact flow."""
    h, w = img.shape[:2]
    warped, _ = warp_image(img, T, (h, w))
    fw, vfw, _, _ = dense_flows(T, (h, w), (h, w))
    return [(label(kind), img, relight(warped, kind, rng), fw, vfw, None) for kind in lightings]


def real_synth_cases(real_dir: Path, cfg: AlignBenchConfig, skip_sites: set[str] = frozenset()) -> list[Case]:
    cases: list[Case] = []
    for i, p in enumerate(real_photo_paths(real_dir, cfg.real_photos, skip_sites)):
        img = resize_long(read_rgb(p), cfg.real_long_side)
        rng = np.random.default_rng([cfg.seed, 11, i])
        cases += _warped_cases(img, random_warp(rng, *img.shape[:2], cfg.real_warp), cfg.real_lightings, rng)
    return cases


def real_warp_cases(real_dir: Path, cfg: AlignBenchConfig, skip_sites: set[str] = frozenset()) -> list[Case]:
    """Each of ``warp_photos`` held-out photos under each warp class and lighting; condition ``class/lighting``."""
    cases: list[Case] = []
    for i, p in enumerate(real_photo_paths(real_dir, cfg.warp_photos, skip_sites)):
        img = resize_long(read_rgb(p), cfg.real_long_side)
        for j, kind in enumerate(cfg.warp_classes):
            rng = np.random.default_rng([cfg.seed, 13, i, j])
            T = view_change(rng, *img.shape[:2], kind)
            cases += _warped_cases(img, T, cfg.warp_lightings, rng, lambda light, k=kind: f"{k}/{light}")
    return cases


def strecha_cases(real_dir: Path, cfg: AlignBenchConfig, skip_sites: set[str] = frozenset()) -> list[Case]:
    cases: list[Case] = []
    for scene in held_out_scenes(real_dir, skip_sites):
        if not (scene / "gt_cameras").is_dir():
            continue
        for pair in strecha_pairs(scene, max_gap=1)[: cfg.strecha_pairs_per_scene]:
            a, b = read_rgb(pair.img_a), read_rgb(pair.img_b)
            sa = cfg.strecha_long_side / max(a.shape[:2])
            sb = cfg.strecha_long_side / max(b.shape[:2])
            a, b = resize_long(a, cfg.strecha_long_side), resize_long(b, cfg.strecha_long_side)
            Ka, Kb = pair.K_a.scaled(min(sa, 1.0)), pair.K_b.scaled(min(sb, 1.0))
            F = geometry.fundamental_from_poses(Ka, pair.pose_a, Kb, pair.pose_b)
            rng = np.random.default_rng([cfg.seed, 29, len(cases)])
            cases += [("neighbours" if light == "none" else f"neighbours/{light}", a, relight(b, light, rng), None,
                       None, F) for light in cfg.strecha_lightings]
    return cases


def _score(
    suite: str, cases: Sequence[Case], methods: dict[str, FlowMethod], kcfg: KeyFlowConfig | None,
    config: str = "", labels: Callable[[str], Sequence[str]] = lambda c: (c,),
) -> list[dict[str, Any]]:
    """One row per label × method; each case counts in every row ``labels`` gives its condition."""
    tallies: dict[tuple[str, str], Tally] = defaultdict(Tally)
    for name, m in methods.items():
        for cond, target, current, gt, valid, F in cases:
            if isinstance(m, GroundTruthFlow):
                if gt is None:
                    continue
                m.set_truth(gt, valid)
            result = _align(m, target, current, kcfg)
            for label in labels(cond):
                tallies[(label, name)].add(result, gt, valid, F)
    order = list(dict.fromkeys(label for c in cases for label in labels(c[0])))
    rows = [tallies[(c, name)].row(suite, c, name, config) for c in order for name in methods if (c, name) in tallies]
    for r in rows:
        if r["method"] == "kadfp":
            r["worse_pairs"] = worse_than_candidates(tallies, r["condition"])
    return rows


def warp_labels(cond: str) -> tuple[str, str, str]:
    """A ``real_warps`` case counts in its own row, its warp class's (``rotation/*``) and its lighting's
    (``*/night``)."""
    kind, light = cond.split("/", 1)
    return cond, f"{kind}/*", f"*/{light}"


def worse_than_candidates(tallies: dict[tuple[str, str], Tally], cond: str) -> float:
    """Pairs where the shipped KADFP's dense error exceeds by over ``WORSE_TOLERANCE`` the better of its
    two candidates, DIS and the network alone (``kadfp_raw``), on the same pair; a failed pair counts
    as worse. NaN unless all three were scored."""
    runs = [tallies.get((cond, m)) for m in ("kadfp", "dis", "kadfp_raw")]
    if any(t is None or not t.pair_epe for t in runs):
        return math.nan
    fused, dis, raw = (np.array(t.pair_epe) for t in runs)  # type: ignore[union-attr]
    best = np.fmin(dis, raw)
    return float(np.sum(~(fused <= best * (1 + WORSE_TOLERANCE))))


def _real_suites(real: Path | None, cfg: AlignBenchConfig, skip: set[str],
                 built: dict[str, FlowMethod]) -> list[dict[str, Any]]:
    """The suites on real photos that ``cfg.suites`` names; one "skipped" row when there are none."""
    wanted = {"real_synth": cfg.real_photos, "real_warps": cfg.warp_photos, "strecha": cfg.strecha_pairs_per_scene}
    wanted = {k: n for k, n in wanted.items() if k in cfg.suites and n > 0}
    if not wanted:
        return []
    if real is None or not real.is_dir():
        log.warning("real photos not found at %s: the suites %s skipped", real, ", ".join(wanted))
        return [{**Tally().row("real", "-", "-"), "pairs": 0, "note": f"skipped: no real photos at {real}"}]
    rows = []
    if "real_synth" in wanted:
        rows += _score("real_synth", real_synth_cases(real, cfg, skip), built, cfg.keyflow)
    if "real_warps" in wanted:
        rows += _score("real_warps", real_warp_cases(real, cfg, skip), built, cfg.keyflow, labels=warp_labels)
    if "strecha" in wanted:
        rows += _score("strecha", strecha_cases(real, cfg, skip), built, cfg.keyflow)
    return rows


def _curve(
    cases: Sequence[Case], cfg: AlignBenchConfig, checkpoints: dict[str, Path], names: Sequence[str]
) -> list[dict[str, Any]]:
    hard = [c for c in cases if c[0] in ("dusk", "night")]
    if not hard:
        return []
    rows = []
    for L in cfg.curve_long_sides:
        if "dis" in names:
            dis = with_radius(DISMethod(DISConfig(long_side=L)), cfg.keyflow_radius)
            rows += _score("curve", hard, {"dis": dis}, cfg.keyflow,
                           f"long_side={L}", lambda _: ("sim dusk+night",))
        for v in (n for n in names if n in KADFP_VARIANTS):
            for it in cfg.curve_iters:
                m = build_method(v, checkpoints, KADFPInferenceConfig(long_side=L, iters=it))
                if isinstance(m, str):
                    break
                rows += _score("curve", hard, {v: with_radius(m, cfg.keyflow_radius)}, cfg.keyflow,
                               f"long_side={L} iters={it}", lambda _: ("sim dusk+night",))
    return rows


# ---- entry point ------------------------------------------------------------------------------


def run(
    out_dir: str | Path,
    *,
    methods: Sequence[str] = DEFAULT_METHODS,
    checkpoints: dict[str, Path] | None = None,
    quick: bool = False,
    config: AlignBenchConfig | None = None,
    real_dir: str | Path | None = REAL_DIR,
    reference: bool = True,
) -> list[dict[str, Any]]:
    """Run the benchmark; writes ``align.json`` and ``align.md`` into ``out_dir`` and returns the rows.

    ``checkpoints`` maps KADFP method names (``kadfp``, ``kadfp_cnn``, ``kadfp_nokp``) to checkpoint
    files; ``config`` overrides the ``quick`` / full preset; ``real_dir`` None (or missing) skips
    the real-photo suites; ``reference`` adds the zero-flow and ground-truth-flow rows. Simulator
    pairs are rendered into ``out_dir/simpairs_<quick|full>`` once and reused.
    """
    t_start = time.perf_counter()
    cfg = config or BENCH_PRESETS["quick" if quick else "full"]
    out = Path(out_dir)
    ckpts = {k: Path(v) for k, v in (checkpoints or {}).items()}
    refs = list(REFERENCE_METHODS) if reference else []
    names = refs + [m for m in dict.fromkeys(methods) if m not in refs]
    built: dict[str, FlowMethod] = {}
    rows: list[dict[str, Any]] = []
    for n in names:
        m = build_method(n, ckpts)
        if isinstance(m, str):
            rows.append({**Tally().row("all", "-", n), "pairs": 0, "note": m})
        else:
            built[n] = with_radius(m, cfg.keyflow_radius)
    log.info("bench align: methods %s; skipped %s", list(built), [r["method"] for r in rows])

    sim: list[Case] = []
    if {"sim", "curve"} & set(cfg.suites):
        sim = sim_cases(generate_sim_pairs(out / f"simpairs_{'quick' if quick else 'full'}", cfg.sim))
    if "sim" in cfg.suites:
        rows += _score("sim", sim, built, cfg.keyflow)
    real = Path(real_dir) if real_dir is not None else None
    skip = trained_sites_of(ckpts, built) | set(cfg.skip_sites)
    rows += _real_suites(real, cfg, skip, built)
    if "curve" in cfg.suites:
        rows += _curve(sim, cfg, ckpts, list(built))
    targets = check_targets(rows, (cfg.sim.width, cfg.sim.height))
    command = COMMAND + (" --quick" if quick else "")
    if tuple(methods) != DEFAULT_METHODS:
        command += " --methods " + ",".join(methods)
    command += "".join(f" --checkpoint {k}={v}" for k, v in sorted(ckpts.items()))
    if cfg.keyflow_radius is not None:
        command += f" --keyflow-radius {cfg.keyflow_radius:g}"
    if cfg.skip_sites:
        command += " --skip-sites " + ",".join(cfg.skip_sites)
    if cfg.suites != SUITES:
        command += " --suites " + ",".join(cfg.suites)
    held = [p.name for p in held_out_scenes(real, skip)] if real is not None and real.is_dir() else []
    extra = {"targets": targets, "strecha_scenes_scored": held, "sites_trained_on": sorted(skip),
             "seconds_total": round(time.perf_counter() - t_start, 1),
             "sim_pairs": len(sim), "kadfp_variants": KADFP_VARIANTS, "refine_variants": REFINE_VARIANTS,
             "fusion_variants": FUSION_VARIANTS}
    _, md = write_results("align", command, rows, out, columns=COLUMNS, extra=extra)
    with md.open("a") as f:
        f.write(f"\nStrecha scenes scored: {', '.join(held) or 'none'} (sites the KADFP checkpoints trained on, "
                f"and --skip-sites, skipped: {', '.join(sorted(skip)) or 'none'}).\n")
        f.write("\n#### Targets\n\n" + markdown_table(targets, ("target", "method", "value", "met")))
    log.info("bench align done in %.0f s: %s", extra["seconds_total"], md)
    return rows


def tiny_config(sim: SimPairConfig | None = None) -> AlignBenchConfig:
    """A seconds-long configuration for tests: a few small simulator pairs, no real photos."""
    return replace(
        BENCH_PRESETS["quick"],
        sim=sim or replace(benchmark_config(quick=True), sites=("yard",), max_viewpoints=1, width=160, height=120),
        real_photos=0,
        warp_photos=0,
        strecha_pairs_per_scene=0,
        curve_long_sides=(160,),
    )


__all__ = ["BENCH_PRESETS", "COLUMNS", "COMMAND", "DARK_RATIO", "DEFAULT_METHODS", "FUSION_VARIANTS", "GOOD_KF_PX",
           "KADFP_METHODS", "KADFP_VARIANTS", "REAL_DIR", "REAL_LIGHTINGS", "REFERENCE_METHODS", "REFINE_VARIANTS",
           "SMALL_VIEW_CHANGE", "SUITES", "TARGET_KF_COUNT", "TARGET_KF_MEDIAN_PX", "TARGET_SECONDS",
           "WARP_LIGHTINGS", "WORSE_TOLERANCE", "AlignBenchConfig", "Case", "GroundTruthFlow",
           "KADFPInferenceConfig", "Tally", "WithKeyFlow", "ZeroFlow", "build_method", "check_targets",
           "dense_errors", "fusion_variant", "held_out_scenes", "keyflow_errors", "real_photo_paths",
           "real_photo_targets", "real_synth_cases", "real_warp_cases", "resize_long", "run", "sim_cases",
           "strecha_cases", "tiny_config", "trained_sites_of", "verdict_le", "warp_labels", "with_radius",
           "worse_than_candidates"]
