"""``rephoto bench localize --real``: localization accuracy on real photos (Strecha scenes, metric GT).

For each scene, a map is built from the even-numbered images and the odd-numbered ones are localized,
as taken and under two synthetic lighting changes. The map is aligned to the ground truth by a
similarity (``geometry.umeyama`` on the mapped cameras' centres) and every query's camera-centre and
rotation error is measured in that frame. The same run does the same with plain COLMAP defaults
(``mapping.colmap_defaults``) and reports the ratio of their median errors.

``rephoto[selfcal]`` is rephoto's map built without the known intrinsics (self-calibrated: one shared
camera, focal length, distortion and principal point refined) and localized with the camera it refined;
its rows give the ratio of its median centre and rotation errors to the known-camera map's
(``ratio_to_rephoto``, ``ratio_deg_to_rephoto``; target ≤ 1.3) and the refined focal length's error
against the ground truth (``focal_err_pct``, ``pp_err_px``).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from rephoto.bench.common import write_results
from rephoto.errors import InputFileError, LocalizationFailed, RephotoError
from rephoto.geometry import Intrinsics, Pose, Similarity, read_strecha_camera, rotation_angle, umeyama
from rephoto.stage1.features import read_image_rgb
from rephoto.stage1.localize import LocalizeConfig, Localizer
from rephoto.stage1.mapping import MapConfig, build_map, colmap_defaults, map_camera

logger = logging.getLogger(__name__)

DEFAULT_ROOT = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "strecha"
SCENES = ("fountain-P11", "Herz-Jesus-P8", "entry-P10")
LIGHTING = ("as_taken", "dark", "evening")
COLUMNS = ("scene", "method", "lighting", "queries", "localized", "median_cm", "max_cm", "median_deg", "max_deg",
           "ratio_to_rephoto", "ratio_deg_to_rephoto", "focal_err_pct", "pp_err_px", "map_align_cm", "s_per_query",
           "build_s", "note")
SELFCAL = "rephoto[selfcal]"
SELFCAL_TARGET = 1.3  # issue 15: self-calibrated / known-camera median errors, centre and rotation


def relight(image_rgb: np.ndarray, kind: str, seed: int = 0) -> np.ndarray:
    """Synthetic lighting change of an H×W×3 uint8 image: "as_taken", "dark" or "evening"."""
    if kind == "as_taken":
        return image_rgb
    x = image_rgb.astype(np.float32) / 255.0
    rng = np.random.default_rng(seed)
    if kind == "dark":  # under-exposed by ~1.5 stops, crushed shadows, sensor noise
        x = 0.35 * x**1.3
        x = x + rng.normal(0.0, 0.01, x.shape).astype(np.float32)
    elif kind == "evening":  # warm low sun: tint, lower contrast, a brightness gradient across the frame
        w = x.shape[1]
        grad = np.linspace(1.15, 0.55, w, dtype=np.float32)[None, :, None]
        x = (0.25 + 0.6 * (x - 0.5) + 0.25) * grad * np.array([1.15, 0.9, 0.65], np.float32)
    else:
        raise ValueError(f"unknown lighting {kind!r}")
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _prepare(scene_dir: Path, work: Path, scale: float) -> tuple[dict, dict, Intrinsics, list[str], list[str]]:
    names = sorted(p.name for p in (scene_dir / "images").iterdir() if p.suffix.lower() in (".jpg", ".png"))
    if len(names) < 6:
        raise InputFileError(f"{scene_dir}: expected at least 6 images")
    gt, imgs = {}, {}
    K = None
    for n in names:
        Kn, pose = read_strecha_camera(scene_dir / "gt_cameras" / f"{n}.txt")
        img = read_image_rgb(scene_dir / "images" / n)
        if scale != 1.0:
            Kn = Kn.scaled(scale)
            img = cv2.resize(img, (Kn.width, Kn.height), interpolation=cv2.INTER_AREA)
        K = K or Kn
        gt[n], imgs[n] = pose, img
    map_names, query_names = names[0::2], names[1::2]
    src = work / "map_images"
    src.mkdir(parents=True)
    for n in map_names:
        cv2.imwrite(str(src / n), cv2.cvtColor(imgs[n], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 97])
    return gt, imgs, K, map_names, query_names


def _alignment(loc: Localizer, gt: dict[str, Pose]) -> tuple[Similarity, float]:
    """Similarity map -> ground truth from the mapped cameras (``umeyama``), and its median residual (m).

    Centres alone leave the rotation about their line poorly fixed when the cameras stand on a line
    or arc (as in these scenes), so after a first fit for the scale each camera also contributes the
    tips of its three axes, L long in the map and L·s in the ground truth.
    """
    src, dst, src_ax, dst_ax = [], [], [], []
    for n, P in zip(loc.names, loc.poses, strict=True):
        R, t = P[:3, :3], P[:3, 3]
        src.append(-R.T @ t)
        dst.append(gt[n].center)
        src_ax.append(R)
        dst_ax.append(gt[n].R)
    src, dst = np.array(src), np.array(dst)
    s0 = umeyama(src, dst).s
    L = float(np.linalg.norm(src - src.mean(0), axis=1).mean()) or 1.0
    src_pts = [src] + [src + L * np.array([R[k] for R in src_ax]) for k in range(3)]
    dst_pts = [dst] + [dst + L * s0 * np.array([R[k] for R in dst_ax]) for k in range(3)]
    sim = umeyama(np.concatenate(src_pts), np.concatenate(dst_pts))
    resid = float(np.median(np.linalg.norm(sim.apply(src) - dst, axis=1)))
    return sim, resid


def _evaluate(method: str, scene: str, map_dir: Path, loc_config: LocalizeConfig, gt, imgs, queries) -> list[dict]:
    loc = Localizer(map_dir, loc_config)
    sim, map_resid = _alignment(loc, gt)
    rows = []
    for light in LIGHTING:
        errs_c, errs_r, times = [], [], []
        for i, n in enumerate(queries):
            img = relight(imgs[n], light, seed=i)
            t0 = time.monotonic()
            try:
                r = loc.localize(img)
            except LocalizationFailed as e:
                logger.warning("%s %s %s %s: %s", method, scene, light, n, e)
                continue
            times.append(time.monotonic() - t0)
            est = sim.apply_pose(r.pose)
            errs_c.append(float(np.linalg.norm(est.center - gt[n].center)))
            errs_r.append(float(np.degrees(rotation_angle(est.R, gt[n].R))))
        ok = len(errs_c)
        rows.append({
            "scene": scene, "method": method, "lighting": light,
            "queries": len(queries), "localized": ok,
            "median_cm": float(np.median(errs_c) * 100) if ok else float("nan"),
            "max_cm": float(np.max(errs_c) * 100) if ok else float("nan"),
            "median_deg": float(np.median(errs_r)) if ok else float("nan"),
            "max_deg": float(np.max(errs_r)) if ok else float("nan"),
            "map_align_cm": map_resid * 100,
            "s_per_query": float(np.mean(times)) if times else float("nan"),
        })
    return rows


def run_real(
    out_dir: Path,
    scenes: Sequence[str] | None = None,
    *,
    root: Path | None = None,
    scale: float = 1.0,
    map_config: MapConfig | None = None,
    with_baseline: bool = True,
    write: bool = True,
    localize_config: LocalizeConfig | None = None,
    ablation: bool = True,
    extra_localizers: dict[str, LocalizeConfig] | None = None,
    selfcal: bool = True,
) -> list[dict]:
    """Benchmark on Strecha scenes; returns the rows (and writes localize_real.json/.md unless write=False).

    ``scale`` < 1 resizes images and intrinsics (for quick tests). ``ablation`` adds COLMAP defaults
    with the known intrinsics held fixed, to show how much of the baseline's error the camera model makes.
    ``extra_localizers`` (name -> config): more localizers on rephoto's own map, as methods "rephoto[name]".
    ``selfcal``: also rephoto's map without the known intrinsics (method "rephoto[selfcal]").
    """
    root = Path(root) if root else DEFAULT_ROOT
    if not root.is_dir():
        raise InputFileError(f"{root}: Strecha data not found")
    rows: list[dict] = []
    for scene in scenes or SCENES:
        scene_dir = root / scene
        work = Path(tempfile.mkdtemp(prefix=f"bench-{scene}-"))
        try:
            gt, imgs, K, map_names, queries = _prepare(scene_dir, work, scale)
            logger.info("%s: map from %d images, %d queries", scene, len(map_names), len(queries))
            cfg = map_config or MapConfig()
            cfg = replace(cfg, intrinsics=K)
            methods = [("rephoto", cfg, localize_config or LocalizeConfig())]
            if selfcal:
                methods.append((SELFCAL, replace(cfg, intrinsics=None), localize_config or LocalizeConfig()))
            if with_baseline:
                loose = LocalizeConfig(ransac_max_error_px=12.0, min_inlier_ratio=0.1)
                methods.append(("colmap_defaults", colmap_defaults(), loose))
                if ablation:  # COLMAP defaults but the known intrinsics, fixed: isolates the camera model
                    methods.append(("colmap_defaults+known_K", replace(colmap_defaults(), intrinsics=K), loose))
            for method, mc, lc in methods:
                t0 = time.monotonic()
                try:
                    map_dir = build_map(work / "map_images", work / f"map_{method}", mc)
                except RephotoError as e:
                    logger.warning("%s %s: map build failed: %s", method, scene, e)
                    rows.append({"scene": scene, "method": method, "lighting": "-", "queries": len(queries),
                                 "localized": 0, "note": f"map failed: {e}"})
                    continue
                build_s = time.monotonic() - t0
                runs = [(method, lc)]
                if method == "rephoto":
                    runs += [(f"rephoto[{k}]", c) for k, c in (extra_localizers or {}).items()]
                cam = _camera_errors(map_dir, K) if method == SELFCAL else {}
                for name, c in runs:
                    for r in _evaluate(name, scene, map_dir, c, gt, imgs, queries):
                        rows.append({**r, **cam, "build_s": build_s})
        finally:
            shutil.rmtree(work, ignore_errors=True)
    _add_ratios(rows)
    if write:
        ours = [r for r in rows if r["method"] == "rephoto" and "median_cm" in r]
        extra = {
            "target": "median centre error ≤ 5 cm and ≤ 0.3°, every query localized",
            "scale": scale,
            "all_localized": all(r["localized"] == r["queries"] for r in ours),
            "worst_median_cm": max((r["median_cm"] for r in ours), default=float("nan")),
            "worst_median_deg": max((r["median_deg"] for r in ours), default=float("nan")),
            **(_selfcal_summary(rows) if selfcal else {}),
        }
        write_results("localize_real", "rephoto bench localize --real", rows, Path(out_dir), columns=COLUMNS,
                      extra=extra)
    return rows


def _camera_errors(map_dir: Path, K: Intrinsics) -> dict:
    """The self-calibrated camera against the ground truth: focal length (%), principal point (px)."""
    k = map_camera(map_dir).intrinsics
    f, f_gt = 0.5 * (k.fx + k.fy), 0.5 * (K.fx + K.fy)
    return {"focal_err_pct": 100.0 * (f / f_gt - 1.0), "pp_err_px": float(np.hypot(k.cx - K.cx, k.cy - K.cy)),
            "focal_px": f, "focal_gt_px": f_gt}


def _selfcal_summary(rows: list[dict]) -> dict:
    sc = [r for r in rows if r["method"] == SELFCAL]
    rc = [r.get("ratio_to_rephoto", float("nan")) for r in sc]
    rd = [r.get("ratio_deg_to_rephoto", float("nan")) for r in sc]
    ok = bool(sc) and all(np.isfinite(rc + rd)) and max(rc + rd) <= SELFCAL_TARGET
    return {
        "selfcal_target": f"self-calibrated / known camera ≤ {SELFCAL_TARGET}× on the median centre and rotation "
                          "errors, every scene and lighting",
        "selfcal_worst_ratio_cm": max(rc, default=float("nan")),
        "selfcal_worst_ratio_deg": max(rd, default=float("nan")),
        "selfcal_meets_target": ok and all(r["localized"] == r["queries"] for r in sc),
        "selfcal_focal_err_pct": {r["scene"]: r.get("focal_err_pct") for r in sc},
    }


def _add_ratios(rows: list[dict]) -> None:
    """On each other row: its median centre and rotation errors divided by rephoto's, same scene and lighting."""
    ours = {(r["scene"], r["lighting"]): r for r in rows if r["method"] == "rephoto" and "median_cm" in r}
    for r in rows:
        o = ours.get((r["scene"], r["lighting"]))
        if r["method"] == "rephoto" or not o or "median_cm" not in r:
            continue
        if o["median_cm"] > 0:
            r["ratio_to_rephoto"] = r["median_cm"] / o["median_cm"]
        if o["median_deg"] > 0:
            r["ratio_deg_to_rephoto"] = r["median_deg"] / o["median_deg"]
