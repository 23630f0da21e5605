"""`rephoto bench cameras`: align a target photo against a live view from another camera.

Old inspection targets often come from another drone or zoom (the paper's Fig. 8). Two suites, each
with a target photo at ``long_side`` px and the current photo resampled to another camera:

- ``strecha``: real neighbouring pairs with ground-truth poses (fountain-P11, Herz-Jesus-P8,
  entry-P10), scored by the Sampson error of each key flow under the true F (as ``bench align``'s
  strecha suite). Sampson error is 1D: it does not see an error along the epipolar line;
- ``warped``: real photos against a copy bent by a known smooth warp (affine + thin-plate, so no
  homography explains it; ``BENT_VIEW_CHANGE``), scored by the 2D distance of each key flow's
  current end from the exact flow's (``bench align.keyflow_errors``).

Variants of the current photo:

- ``same``: at the target's size (the reference row of each method);
- ``scale0.5`` … ``scale1.5``: resized (from the full-resolution photo, for strecha) to 0.5×, 0.75×,
  1.25×, 1.5× the target's size (another resolution / focal length in pixels);
- ``crop4:3``: the middle 4:3 of the 3:2 photo (another aspect ratio, principal point moved);
- ``exif_rot90``: stored rotated 90° with an EXIF Orientation tag (6), which the reader must undo.

Every variant is written as a JPEG (quality ``jpeg_quality``, the ``same`` one too) and read back
through ``rephoto.imageio.read_image_rgb``, then aligned (``stage2.align.align_images``):

- ``regrid=same``: ``same`` and ``exif_rot90``: no regrid (the paper's path, no resampling);
- ``regrid=intrinsics``: both cameras' K given (warped: the exact resampling as K). E_kpa is
  measured on the K_t K_c⁻¹ grid; the flow runs on the current view pre-aligned by a homography /
  similarity fitted to SIFT matches, key-flow ends tracked by LK (what ``align`` does for two cameras);
- ``regrid=matches``: no intrinsics: the fitted grid is also the measuring grid. For ``same`` this
  row forces the fit on the same-size pair (``RegridConfig.estimate_same_size``), which ``align``
  does not do by default: it shows what the pre-alignment alone is worth.

Scores, per suite × variant × regrid × method: ``aligned`` the fraction of pairs that ``align``
reports aligned (a failure adds no key flow), ``kf_count`` the median key flows per pair,
``error_px`` the suite's median key-flow error with the current ends mapped back into the ``same``
photo's pixels (so every variant is scored in the same units), ``ratio`` that over the ``same`` /
``same`` row's of the method in this run, ``sampson_own_px`` (strecha) the median Sampson error with
the current ends in the variant's own pixels (F from its own K: at 0.5× a pixel spans twice the
scene), ``e_kpa_px`` the median E_kpa (with intrinsics it should match ``same``'s, the views' real
misalignment; with matches it is smaller, the fit absorbing part of it), ``grid`` the grids the flow
ran on, and ``seconds`` the median ``align_images`` time.
Targets from the issue: every variant aligned on every pair, ratio ≤ ``TARGET_RATIO``.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from collections import Counter, defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from rephoto import geometry
from rephoto.bench.align import REAL_DIR, SMALL_VIEW_CHANGE, Tally, build_method, real_photo_paths, resize_long
from rephoto.bench.common import markdown_table, write_results
from rephoto.errors import check_fields
from rephoto.imageio import read_image_rgb
from rephoto.stage2.align import KeyFlowResult, TargetFeatureCache, align_images
from rephoto.stage2.kadfp.data import strecha_pairs
from rephoto.stage2.kadfp.warps import dense_flows, random_warp, warp_image
from rephoto.stage2.methods import AlignmentFailed, FlowMethod
from rephoto.stage2.regrid import RegridConfig

log = logging.getLogger(__name__)

COMMAND = "rephoto bench cameras"
SCENES = ("fountain-P11", "Herz-Jesus-P8", "entry-P10")
SCALES = (0.5, 0.75, 1.25, 1.5)
VARIANTS = ("same", *(f"scale{s:g}" for s in SCALES), "crop4:3", "exif_rot90")
SAME_GRID = ("same", "exif_rot90")  # variants at the target's size and camera: no regrid
DEFAULT_METHODS = ("kadfp", "dis")  # ``rephoto align``'s default, and DIS
COLUMNS = ("suite", "variant", "regrid", "method", "current_size", "pairs", "aligned", "kf_count", "error_px",
           "ratio", "sampson_own_px", "e_kpa_px", "grid", "seconds", "note")
SUITES = {"strecha": "sampson_median_px", "warped": "kf_median_px"}  # suite -> its error_px
# A bending view change (always a thin-plate part), so no homography explains it
BENT_VIEW_CHANGE = replace(SMALL_VIEW_CHANGE, p_tps=1.0, tps_jitter=0.03)
TARGET_RATIO = 1.2
EXIF_ROTATE_CW = 6  # EXIF Orientation: "rotate 90° clockwise to display"


@dataclass(frozen=True, kw_only=True)
class CamerasBenchConfig:
    scenes: tuple[str, ...] = SCENES
    pairs_per_scene: int = 4  # neighbouring pairs per scene
    long_side: int = 640  # the target photo's (and the ``same`` current photo's) long side, px
    warped_photos: int = 6  # real photos against a bent copy (exact flow; 0: skip the suite)
    methods: tuple[str, ...] = DEFAULT_METHODS
    jpeg_quality: int = 95
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"pairs_per_scene": self.pairs_per_scene >= 1, "long_side": self.long_side >= 64})


BENCH_PRESETS: dict[str, CamerasBenchConfig] = {
    "full": CamerasBenchConfig(),  # about 6 minutes on 2 shared CPU cores
    # under a minute: one Strecha pair and one warped photo at 480 px
    "quick": CamerasBenchConfig(scenes=("fountain-P11",), pairs_per_scene=1, warped_photos=1, long_side=480),
}


@dataclass(frozen=True)
class Variant:
    """A current photo as another camera took it: ``image`` as read back from its JPEG (uint8 RGB
    H'×W'×3, upright), ``K`` its intrinsics, ``A`` 3×3 mapping the ``same`` photo's pixels to its own."""

    name: str
    image: np.ndarray
    K: geometry.Intrinsics
    A: np.ndarray = field(default_factory=lambda: np.eye(3))


def _pixel_scale(sx: float, sy: float) -> np.ndarray:
    """3×3: pixels of an image -> pixels of it resized by (sx, sy) (pixel centres at integers)."""
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def _write_read(path: Path, img: np.ndarray, quality: int, orientation: int | None = None) -> np.ndarray:
    """Write ``img`` as a JPEG (with an EXIF Orientation tag when given) and read it back."""
    exif = Image.Exif()
    if orientation is not None:
        exif[0x0112] = orientation
    Image.fromarray(img).save(path, quality=quality, exif=exif.tobytes())
    return read_image_rgb(path)


def make_variants(full: np.ndarray, K_full: geometry.Intrinsics, long_side: int, quality: int,
                  work: Path) -> list[Variant]:
    """The ``VARIANTS`` of one current photo (full resolution, ``K_full`` its intrinsics)."""
    h_o, w_o = full.shape[:2]
    base = resize_long(full, long_side)
    h_b, w_b = base.shape[:2]
    S_b = _pixel_scale(w_b / w_o, h_b / h_o)
    K_b = K_full.scaled(w_b / w_o, h_b / h_o)
    out = [Variant("same", _write_read(work / "same.jpg", base, quality), K_b)]
    for s in SCALES:
        w, h = round(w_b * s), round(h_b * s)
        interp = cv2.INTER_AREA if w < w_o else cv2.INTER_LINEAR
        img = cv2.resize(full, (w, h), interpolation=interp)
        A = _pixel_scale(w / w_o, h / h_o) @ np.linalg.inv(S_b)
        out.append(Variant(f"scale{s:g}", _write_read(work / f"scale{s:g}.jpg", img, quality),
                           K_full.scaled(w / w_o, h / h_o), A))
    w_c = min(w_b, round(h_b * 4 / 3))
    x0 = (w_b - w_c) // 2
    K_c = replace(K_b, cx=K_b.cx - x0, width=w_c)
    A_c = np.array([[1.0, 0.0, -x0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    out.append(Variant("crop4:3", _write_read(work / "crop.jpg", np.ascontiguousarray(base[:, x0:x0 + w_c]),
                                              quality), K_c, A_c))
    stored = np.ascontiguousarray(np.rot90(base, k=1))  # 90° counter-clockwise: tag 6 turns it back
    upright = _write_read(work / "exif_rot90.jpg", stored, quality, EXIF_ROTATE_CW)
    if upright.shape != base.shape:
        raise AssertionError(f"EXIF orientation not applied: read {upright.shape}, expected {base.shape}")
    out.append(Variant("exif_rot90", upright, K_b))
    return out


def _to_same_pixels(res: KeyFlowResult, A: np.ndarray) -> KeyFlowResult:
    """The result with its key flow's current ends mapped from the variant's pixels into the
    ``same`` photo's (``A`` maps those to the variant's)."""
    kf = np.asarray(res.keyflow, np.float64).reshape(-1, 4)
    if len(kf):
        q = np.c_[kf[:, 2:4], np.ones(len(kf))] @ np.linalg.inv(A).T
        kf = np.c_[kf[:, :2], q[:, :2] / q[:, 2:3]]
    return replace(res, keyflow=kf.astype(np.float32))


@dataclass
class _Cell:
    tally: Tally = field(default_factory=Tally)
    e_kpa: list[float] = field(default_factory=list)
    own: list[np.ndarray] = field(default_factory=list)  # Sampson errors in the variant's own pixels
    grids: Counter = field(default_factory=Counter)
    sizes: set = field(default_factory=set)


@dataclass(frozen=True)
class Case:
    """One target photo and the variants of its current photo; scored by ``poses`` (strecha: the
    true F) or by ``gt`` (warped: the exact flow H×W×2 into the ``same`` photo, and its valid mask)."""

    suite: str
    target: np.ndarray
    K_target: geometry.Intrinsics
    variants: list[Variant]
    poses: tuple[geometry.Pose, geometry.Pose] | None = None
    gt: tuple[np.ndarray, np.ndarray] | None = None


def _align_one(method: FlowMethod, target: np.ndarray, cache: TargetFeatureCache, v: Variant,
               mode: str, K_target: geometry.Intrinsics) -> tuple[KeyFlowResult | None, float, str]:
    """(result, or None when not aligned; seconds; the grid the flow ran on, or "failed")."""
    t0 = time.perf_counter()
    Ks = {"K_target": K_target, "K_current": v.K} if mode == "intrinsics" else {}
    rcfg = RegridConfig(estimate_same_size=True) if mode == "matches" else None  # the same-size pair too
    try:
        res = align_images(target, v.image, method, target_features=cache(target), regrid_cfg=rcfg, **Ks)
    except AlignmentFailed as e:
        log.info("%s on %s: not aligned (%s)", method.name, v.name, e)
        return None, time.perf_counter() - t0, "failed"
    if not res.aligned:
        log.info("%s on %s: not aligned (%s)", method.name, v.name, res.reason)
        return None, res.seconds, "failed"
    return res, res.seconds, res.flow_grid.source if res.flow_grid is not None else "same"


def _modes(variant: str) -> tuple[str, ...]:
    if variant == "same":
        return ("same", "matches")
    return ("same",) if variant in SAME_GRID else ("intrinsics", "matches")


def _score_case(cells: dict, methods: dict[str, FlowMethod], case: Case) -> None:
    p = case.poses
    F = None if p is None else geometry.fundamental_from_poses(case.K_target, p[0], case.variants[0].K, p[1])
    gt, valid = case.gt or (None, None)
    for name, m in methods.items():
        cache = TargetFeatureCache(m.keyflow)
        for v in case.variants:
            for mode in _modes(v.name):
                res, secs, grid = _align_one(m, case.target, cache, v, mode, case.K_target)
                cell = cells[(case.suite, v.name, mode, name)]
                cell.tally.add((None if res is None else _to_same_pixels(res, v.A), secs), gt, valid, F)
                cell.grids[grid] += 1
                cell.sizes.add(f"{v.image.shape[1]}×{v.image.shape[0]}")
                if res is not None and res.n_keyflow:
                    cell.e_kpa.append(res.e_kpa)
                    if p is not None:
                        F_own = geometry.fundamental_from_poses(case.K_target, p[0], v.K, p[1])
                        cell.own.append(geometry.sampson_error(F_own, res.keyflow[:, :2], res.keyflow[:, 2:4]))


def _rows(cells: dict, methods: Sequence[str]) -> list[dict[str, Any]]:
    rows = []
    for suite, metric in SUITES.items():
        for name in methods:
            ref = math.nan
            for v in VARIANTS:
                for mode in _modes(v):
                    c = cells.get((suite, v, mode, name))
                    if c is None:
                        continue
                    t = c.tally.row(suite, v, name)
                    err = t[metric]
                    ref = err if (v, mode) == ("same", "same") else ref
                    rows.append({
                        "suite": suite, "variant": v, "regrid": mode, "method": name,
                        "current_size": ",".join(sorted(c.sizes)), "pairs": t["pairs"],
                        "aligned": 1.0 - t["failed"] / max(t["pairs"], 1), "kf_count": t["kf_count"],
                        "error_px": err, "ratio": err / ref if ref > 0 else math.nan,
                        "sampson_own_px": float(np.median(np.concatenate(c.own))) if c.own else math.nan,
                        "e_kpa_px": float(np.median(c.e_kpa)) if c.e_kpa else math.nan,
                        "grid": " ".join(f"{k}×{n}" for k, n in sorted(c.grids.items())),
                        "seconds": t["seconds"], "note": "",
                    })
    return rows


def check_targets(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per method: align succeeds on every variant and pair; the worst key-flow error ratio to the
    same-size pair ≤ ``TARGET_RATIO`` (over the variants other than ``same``)."""
    out = []
    for suite, m in dict.fromkeys((r["suite"], r["method"]) for r in rows if not r["note"]):
        mine = [r for r in rows if (r["suite"], r["method"]) == (suite, m) and not r["note"]]
        worst_ok = min(mine, key=lambda r: r["aligned"])
        out.append({"target": f"{suite}: align succeeds on every variant and pair", "method": m,
                    "value": f"lowest {worst_ok['aligned']:.3g} ({worst_ok['variant']}, {worst_ok['regrid']})",
                    "met": all(r["aligned"] == 1.0 for r in mine)})
        ratios = [r for r in mine if r["variant"] != "same"]
        worst = max(ratios, key=lambda r: -1 if math.isnan(r["ratio"]) else r["ratio"]) if ratios else None
        nan = any(math.isnan(r["ratio"]) for r in ratios)
        what = "Sampson" if SUITES[suite] == "sampson_median_px" else "2D"
        out.append({"target": f"{suite}: key-flow {what} error median <= {TARGET_RATIO}× the same-size pair's",
                    "method": m,
                    "value": "-" if worst is None else f"worst {worst['ratio']:.3g} ({worst['variant']}, "
                    f"{worst['regrid']})", "met": None if worst is None else (not nan and all(
                        r["ratio"] <= TARGET_RATIO for r in ratios))})
    return out


def _strecha_cases(strecha: Path, cfg: CamerasBenchConfig, tmp: Path) -> Iterator[Case]:
    for scene in cfg.scenes:
        if not (strecha / scene / "gt_cameras").is_dir():
            continue
        for i, pair in enumerate(strecha_pairs(strecha / scene, max_gap=1)[: cfg.pairs_per_scene]):
            log.info("bench cameras: %s pair %d (%s, %s)", scene, i, Path(pair.img_a).name, Path(pair.img_b).name)
            full_a = read_image_rgb(pair.img_a)
            target = resize_long(full_a, cfg.long_side)
            K_t = pair.K_a.scaled(target.shape[1] / full_a.shape[1], target.shape[0] / full_a.shape[0])
            work = tmp / f"{scene}_{i}"
            work.mkdir()
            variants = make_variants(read_image_rgb(pair.img_b), pair.K_b, cfg.long_side, cfg.jpeg_quality, work)
            yield Case("strecha", target, K_t, variants, poses=(pair.pose_a, pair.pose_b))


def _warped_cases(strecha: Path, cfg: CamerasBenchConfig, tmp: Path) -> Iterator[Case]:
    """Real photos against a copy bent by a known smooth warp (exact flow): the 2D check."""
    for i, p in enumerate(real_photo_paths(strecha.parent, cfg.warped_photos)):
        img = resize_long(read_image_rgb(p), cfg.long_side)
        h, w = img.shape[:2]
        T = random_warp(np.random.default_rng([cfg.seed, 15, i]), h, w, BENT_VIEW_CHANGE)
        current, _ = warp_image(img, T, (h, w))
        gt, valid, _, _ = dense_flows(T, (h, w), (h, w))
        K = geometry.Intrinsics(1.0, 1.0, 0.0, 0.0, w, h)  # both in the target's pixels: K_c = A
        work = tmp / f"warped_{i}"
        work.mkdir()
        yield Case("warped", img, K, make_variants(current, K, cfg.long_side, cfg.jpeg_quality, work), gt=(gt, valid))


def _cases(strecha: Path, cfg: CamerasBenchConfig, tmp: Path) -> Iterator[Case]:
    if strecha.is_dir():
        yield from _strecha_cases(strecha, cfg, tmp)
        yield from _warped_cases(strecha, cfg, tmp)


def run(out_dir: str | Path, *, quick: bool = False, config: CamerasBenchConfig | None = None,
        real_dir: str | Path | None = REAL_DIR) -> list[dict[str, Any]]:
    """Run the benchmark; writes ``cameras.json`` and ``cameras.md`` into ``out_dir``, returns the rows.

    ``config`` overrides the ``quick`` / full preset; without the Strecha photos under
    ``real_dir/strecha`` it writes one "skipped" row."""
    t_start = time.perf_counter()
    cfg = config or BENCH_PRESETS["quick" if quick else "full"]
    strecha = Path(real_dir or "") / "strecha"
    methods: dict[str, FlowMethod] = {}
    rows: list[dict[str, Any]] = []
    for n in cfg.methods:
        m = build_method(n, {})
        if isinstance(m, str):
            rows.append({"suite": "-", "variant": "-", "regrid": "-", "method": n, "pairs": 0, "note": m})
        else:
            methods[n] = m
    cells: dict[tuple[str, str, str, str], _Cell] = defaultdict(_Cell)
    counts: Counter = Counter()
    if not strecha.is_dir():
        rows.append({"suite": "-", "variant": "-", "regrid": "-", "method": "-", "pairs": 0,
                     "note": f"skipped: no Strecha photos at {strecha}"})
    with tempfile.TemporaryDirectory(prefix="rephoto-cameras-") as tmp:
        for case in _cases(strecha, cfg, Path(tmp)):
            counts[case.suite] += 1
            _score_case(cells, methods, case)
    rows = _rows(cells, list(methods)) + rows
    targets = check_targets(rows)
    command = COMMAND + (" --quick" if quick else "")
    extra = {"targets": targets, "seconds_total": round(time.perf_counter() - t_start, 1), "pairs": dict(counts),
             "config": {"scenes": list(cfg.scenes), "pairs_per_scene": cfg.pairs_per_scene,
                        "warped_photos": cfg.warped_photos, "long_side": cfg.long_side, "methods": list(cfg.methods),
                        "jpeg_quality": cfg.jpeg_quality}}
    _, md = write_results("cameras", command, rows, Path(out_dir), columns=COLUMNS, extra=extra)
    with md.open("a") as f:
        pairs = ", ".join(f"{n} {k} pairs" for k, n in counts.items()) or "no pairs"
        f.write(f"\n{pairs}, {extra['seconds_total']:.0f} s.\n\n#### Targets\n\n"
                + markdown_table(targets, ("target", "method", "value", "met")))
    log.info("bench cameras done in %.0f s: %s", extra["seconds_total"], md)
    return rows
