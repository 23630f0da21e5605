"""``rephoto bench batch``: seconds per 640×480 pair of ``rephoto align --pairs``, KADFP against DIS and SIFT.

The pairs: ``pairs`` photos of the Strecha scenes held out of training (fountain-P11, entry-P10, in
``../shared/data/real``), cut to 640×480, each against itself warped by a small known homography
(every corner moved by up to 3 % of the image size); without those photos, seeded synthetic
textures. They go to the work folder with ``pairs.csv`` and ``homographies.json``.

Each method then aligns the whole file in its own ``rephoto align --pairs`` process, one method
after the other. Per method: ``median_pair_s``, the median per-pair wall time in batch mode (the
model in memory; from the run's ``batch.json``), ``median_align_s`` (the same without reading the
images and writing the outputs), ``model_load_s``, ``mean_pair_s_all_in``, the process
wall time (start-up and model load included) over the pairs, and each median as a ratio to DIS's and
SIFT's. Issue 27's target: KADFP ≤ 0.25 s per pair in batch mode. Writes ``batch.{json,md}``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rephoto.bench.common import git_commit, write_results
from rephoto.errors import ConfigError, RephotoError, check_fields

log = logging.getLogger(__name__)

COMMAND = "rephoto bench batch"
METHODS = ("kadfp", "dis", "sift")
SCENES = ("fountain-P11", "entry-P10")  # Strecha scenes the shipped weights never saw
REAL_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
TARGET_PAIR_S = 0.25  # issue 27 (issue 4 asked for 0.5)
COLUMNS = ("method", "pairs", "aligned", "median_pair_s", "median_align_s", "model_load_s", "mean_pair_s_all_in",
           "wall_s", "ratio_to_dis", "ratio_to_sift", "meets_target")


@dataclass(frozen=True, kw_only=True)
class BatchBenchConfig:
    pairs: int = 24
    width: int = 640
    height: int = 480
    methods: tuple[str, ...] = METHODS
    corner_shift: float = 0.03  # homography: each corner moved by up to this fraction of the size
    checkpoint: str | None = None  # KADFP weights (None: the shipped ones)
    timeout_s: float = 1800.0  # per method's process
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"pairs": self.pairs >= 1, "width": self.width >= 32, "height": self.height >= 32,
                            "corner_shift": 0.0 <= self.corner_shift < 0.2, "timeout_s": self.timeout_s > 0})
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ConfigError(f"bench batch: methods must be some of {', '.join(METHODS)}, got {self.methods}")


QUICK = BatchBenchConfig(pairs=6)


# ---- pairs ---------------------------------------------------------------------------------------


def source_photos(real_dir: Path | None) -> list[Path]:
    """The held-out Strecha photos, the scenes taken in turn; [] when they are not there."""
    if real_dir is None:
        return []
    scenes = [sorted((Path(real_dir) / "strecha" / s / "images").glob("*.jpg")) for s in SCENES]
    return [ps[i] for i in range(max(map(len, scenes), default=0)) for ps in scenes if i < len(ps)]


def _cover(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """Resize to cover w×h, then cut the centre."""
    s = max(w / img.shape[1], h / img.shape[0])
    big = cv2.resize(img, (max(w, round(img.shape[1] * s)), max(h, round(img.shape[0] * s))),
                     interpolation=cv2.INTER_AREA)
    y, x = (big.shape[0] - h) // 2, (big.shape[1] - w) // 2
    return big[y : y + h, x : x + w]


def synthetic_photo(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A textured RGB image: smoothed noise at three scales plus random rectangles."""
    img = np.zeros((h, w, 3), np.float32)
    for sigma, weight in ((24.0, 0.5), (6.0, 0.3), (1.5, 0.2)):
        noise = cv2.GaussianBlur(rng.random((h, w, 3), dtype=np.float32), (0, 0), sigma)
        img += weight * (noise - noise.mean()) / (noise.std() + 1e-6)
    img = np.clip(128 + 40 * img, 0, 255).astype(np.uint8)
    for _ in range(12):
        x0, y0 = int(rng.integers(0, w - 8)), int(rng.integers(0, h - 8))
        x1, y1 = x0 + int(rng.integers(8, w // 4 + 9)), y0 + int(rng.integers(8, h // 4 + 9))
        cv2.rectangle(img, (x0, y0), (x1, y1), [int(c) for c in rng.integers(0, 256, 3)], -1)
    return img


def small_homography(rng: np.random.Generator, w: int, h: int, shift: float) -> np.ndarray:
    """3×3 homography (target pixels -> current) moving each image corner by up to ``shift``·size."""
    src = np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    dst = src + (rng.uniform(-shift, shift, (4, 2)) * [w, h]).astype(np.float32)
    return cv2.getPerspectiveTransform(src, dst)


def make_pairs(work: Path, cfg: BatchBenchConfig, real_dir: Path | None) -> tuple[Path, str]:
    """Write the pair images, ``pairs.csv`` and ``homographies.json`` into ``work``; (csv, source)."""
    photos = source_photos(real_dir)
    source = f"strecha {', '.join(SCENES)}" if photos else "synthetic"
    work.mkdir(parents=True, exist_ok=True)
    lines, truth = ["name,target,current"], {}
    for i in range(cfg.pairs):
        rng = np.random.default_rng([cfg.seed, i])
        if photos:
            bgr = cv2.imread(str(photos[i % len(photos)]), cv2.IMREAD_COLOR)
            target = _cover(bgr, cfg.width, cfg.height)
        else:
            target = synthetic_photo(rng, cfg.width, cfg.height)
        H = small_homography(rng, cfg.width, cfg.height, cfg.corner_shift)
        current = cv2.warpPerspective(target, H, (cfg.width, cfg.height), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REFLECT)
        name = f"pair_{i:02d}"
        cv2.imwrite(str(work / f"{name}_target.png"), target)
        cv2.imwrite(str(work / f"{name}_current.png"), current)
        lines.append(f"{name},{name}_target.png,{name}_current.png")
        truth[name] = {"photo": str(photos[i % len(photos)]) if photos else "synthetic", "H": H.tolist()}
    (work / "homographies.json").write_text(json.dumps(truth, indent=1) + "\n")
    csv_path = work / "pairs.csv"
    csv_path.write_text("\n".join(lines) + "\n")
    return csv_path, source


# ---- runs ----------------------------------------------------------------------------------------


def align_command(pairs_csv: Path, method: str, out: Path, checkpoint: str | None) -> list[str]:
    cmd = [sys.executable, "-m", "rephoto.cli", "align", "--pairs", str(pairs_csv), "--method", method,
           "--out", str(out)]
    return cmd + (["--checkpoint", checkpoint] if checkpoint and method == "kadfp" else [])


def run_method(pairs_csv: Path, method: str, out: Path, cfg: BatchBenchConfig) -> dict[str, Any]:
    """One ``rephoto align --pairs`` process; its ``batch.json`` plus ``wall_s``."""
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(align_command(pairs_csv, method, out, cfg.checkpoint), capture_output=True,
                              text=True, timeout=cfg.timeout_s)
    except subprocess.TimeoutExpired:
        raise RephotoError(f"bench batch: {method} ran past {cfg.timeout_s:.0f} s") from None
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 3):  # 3: some pair did not align, still a timing
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise RephotoError(f"bench batch: `rephoto align --pairs` with {method} exited {proc.returncode}: {last}")
    summary = json.loads((out / "batch.json").read_text())
    return {**summary, "wall_s": wall, "median_align_s": _median_align_s(out, summary["rows"])}


def _median_align_s(out: Path, rows: Sequence[dict[str, Any]]) -> float | None:
    """Median of the pairs' own ``seconds`` (flow and key flow only, no reading or writing files)."""
    secs = [json.loads((out / r["name"] / "result.json").read_text()).get("seconds") for r in rows]
    secs = [float(v) for v in secs if v is not None]
    return round(statistics.median(secs), 4) if secs else None


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 2) if a and b else None


def rows_of(summaries: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per method, its median per-pair time also as a ratio to DIS's and SIFT's."""
    med = {m: s["median_pair_s"] for m, s in summaries.items()}
    rows = []
    for m, s in summaries.items():
        rows.append({"method": m, "pairs": s["pairs"], "aligned": s["aligned"], "median_pair_s": med[m],
                     "median_align_s": s["median_align_s"], "model_load_s": s["model_load_s"],
                     "mean_pair_s_all_in": round(s["wall_s"] / s["pairs"], 4), "wall_s": round(s["wall_s"], 2),
                     "ratio_to_dis": _ratio(med[m], med.get("dis")), "ratio_to_sift": _ratio(med[m], med.get("sift")),
                     "meets_target": "yes" if med[m] is not None and med[m] <= TARGET_PAIR_S else "no"})
    return rows


def target_line(rows: Sequence[dict[str, Any]]) -> str:
    k = next((r for r in rows if r["method"] == "kadfp"), None)
    if k is None:
        return f"Target (KADFP ≤ {TARGET_PAIR_S} s per pair in batch mode): not measured (kadfp not run)."
    ratios = ", ".join(f"{k[f'ratio_to_{b}']}× {b.upper()}" for b in ("dis", "sift") if k[f"ratio_to_{b}"])
    met = "met" if k["meets_target"] == "yes" else "NOT met"
    return (f"Target (KADFP ≤ {TARGET_PAIR_S} s per pair in batch mode): {met}, median {k['median_pair_s']} s"
            + (f" ({ratios})." if ratios else "."))


def _command(cfg: BatchBenchConfig, quick: bool) -> str:
    base = QUICK if quick else BatchBenchConfig()
    cmd = COMMAND + (" --quick" if quick else "")
    if cfg.pairs != base.pairs:
        cmd += f" --pairs {cfg.pairs}"
    if cfg.methods != METHODS:
        cmd += " --methods " + ",".join(cfg.methods)
    return cmd + (f" --checkpoint {cfg.checkpoint}" if cfg.checkpoint else "")


def run(out_dir: Path, *, quick: bool = False, config: BatchBenchConfig | None = None,
        work_dir: Path | None = None, real_dir: Path | None = REAL_DIR) -> list[dict[str, Any]]:
    """Make the pairs, time each method's batch process, write ``batch.{json,md}`` into ``out_dir``.

    ``work_dir``: kept (pairs and each method's output); default a temporary folder, removed.
    ``real_dir``: the real photos (None or absent: synthetic pairs)."""
    cfg = config or (QUICK if quick else BatchBenchConfig())
    commit = git_commit()
    work = Path(tempfile.mkdtemp(prefix="rephoto-bench-batch-")) if work_dir is None else Path(work_dir)
    try:
        pairs_csv, source = make_pairs(work / "pairs", cfg, real_dir if real_dir and Path(real_dir).is_dir()
                                       else None)
        summaries = {}
        for m in cfg.methods:
            log.info("bench batch: %s on %d pairs", m, cfg.pairs)
            summaries[m] = run_method(pairs_csv, m, work / m, cfg)
    finally:
        if work_dir is None:
            shutil.rmtree(work, ignore_errors=True)
    rows = rows_of(summaries)
    line = target_line(rows)
    extra = {"source": source, "size": f"{cfg.width}x{cfg.height}", "target_pair_s": TARGET_PAIR_S,
             "target": line, "cpus": os.cpu_count()}
    _, md = write_results("batch", _command(cfg, quick), rows, Path(out_dir), columns=COLUMNS, extra=extra,
                          commit=commit)
    with md.open("a") as f:
        f.write(f"\n{cfg.pairs} pairs of {cfg.width}×{cfg.height} ({source}), one process per method. {line}\n")
    return rows


def config_from(quick: bool, pairs: int | None, methods: str | None, checkpoint: str | None) -> BatchBenchConfig:
    """The CLI's options over the preset."""
    cfg = QUICK if quick else BatchBenchConfig()
    if pairs is not None:
        cfg = replace(cfg, pairs=pairs)
    if methods:
        cfg = replace(cfg, methods=tuple(m.strip() for m in methods.split(",") if m.strip()))
    return replace(cfg, checkpoint=checkpoint) if checkpoint else cfg

