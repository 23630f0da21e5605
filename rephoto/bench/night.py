"""``rephoto bench night``: is the simulator's dark as hard on DIS as a real one? (issue 27, deliver 3)

The yardstick is DIS's key-flow **survival**: key flows under a lighting ÷ key flows at noon (``none``), on
the same pairs, the median over pairs.

- **Simulator.** Per site, ``viewpoints`` × ``pairs`` pose pairs: the target a still at noon, shot as the
  patrol's target photos are (``PosedCamera``); the current a video frame of the closed loop's camera
  (``CameraService`` with the conditions preset's exposure, blur, rolling shutter, gain noise and JPEG) at a
  pose 0.1–0.3 m and up to 3° off, drifting at the preset's fast-wander rate, under each lighting.
- **Real photos.** The align benchmark's ``real_synth`` recipe on held-out Strecha photos (the same pairs
  relit), and the real day and night photos of ``sacre_coeur/day_night`` (counts only: that pair has no
  noon twin).

Target (issue 27): the simulator's survival within 2× of the real photos', per lighting. Writes
``night.json`` (every pair) and ``night.md``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.bench.common import git_commit, median, write_results
from rephoto.errors import CameraError

log = logging.getLogger(__name__)

LIGHTINGS = ("dusk", "night")  # scored against noon (the simulator) and ``none`` (the real recipe)
SIM_NOON, REAL_NOON = "noon", "none"
WITHIN = 2.0  # the target: the simulator's survival within this factor of the real photos'
FRAME_WAIT_S = 30.0  # the longest wait for one video frame (a loaded machine's slow renderer)
SETTLE_FRAMES = 4  # frames let pass after each pose change: the stream's latency, the exposure's settle
COLUMNS = ("source", "site", "lighting", "method", "pairs", "kf_noon", "kf_lit", "survival", "real_survival",
           "sim_over_real", "met")


@dataclass(frozen=True, kw_only=True)
class NightBenchConfig:
    sites: tuple[str, ...] = ("indoor", "yard", "campus")
    viewpoints: int = 2  # per site, the first in name order
    pairs: int = 3  # current poses per viewpoint
    conditions: str = "paper"
    methods: tuple[str, ...] = ("dis", "kadfp")
    real_photos: int = 13
    seed: int = 0
    offset_m: tuple[float, float] = (0.1, 0.3)
    max_angle_deg: float = 3.0


QUICK = NightBenchConfig(sites=("indoor", "campus"), viewpoints=1, pairs=2, real_photos=4)


# ---- the simulator ------------------------------------------------------------------------------


def current_poses(site: Any, cfg: NightBenchConfig, rng: np.random.Generator) -> list[tuple[str, Any, Any]]:
    """(viewpoint, target pose, current pose) per pair: the current 0.1–0.3 m off in a random direction,
    its yaw and gimbal pitch up to ``max_angle_deg`` off."""
    from rephoto import geometry

    out = []
    for name in sorted(site.viewpoints)[: cfg.viewpoints]:
        vp = site.viewpoints[name]
        for _ in range(cfg.pairs):
            d = rng.normal(size=3)
            pos = np.array(vp.position_ned) + d / np.linalg.norm(d) * rng.uniform(*cfg.offset_m)
            yaw, pitch = (a + math.radians(rng.uniform(-cfg.max_angle_deg, cfg.max_angle_deg))
                          for a in (vp.yaw, vp.gimbal_pitch))
            out.append((name, vp.camera_pose(), geometry.camera_pose_from_vehicle(pos, yaw, pitch)))
    return out


def hover_motion(pose: Any, rate_mps: float, rng: np.random.Generator, t0: float) -> Callable[[], Any]:
    """A ``motion_fn`` for the camera service: at ``pose``, drifting at ``rate_mps`` per horizontal camera axis."""
    from rephoto.sim.camera_effects import CameraMotion

    v = np.array([rng.choice([-1.0, 1.0]) * rate_mps, 0.0, rng.choice([-1.0, 1.0]) * rate_mps])
    return lambda: CameraMotion(time.monotonic() - t0, pose, v, np.zeros(3))


def sim_frames(site: str, lighting: str, poses: Sequence[Any], cfg: NightBenchConfig) -> list[np.ndarray]:
    """One video frame per pose from the closed loop's camera under ``lighting`` and ``cfg.conditions``."""
    from rephoto.sim.camera_config import CameraConfig
    from rephoto.sim.camera_model import decode_jpeg
    from rephoto.sim.camera_service import CameraService
    from rephoto.sim.conditions import conditions
    from rephoto.sim.sites import get_site

    preset = conditions(cfg.conditions)
    wander = preset.position(get_site(site).indoor)
    rate = wander.fast_m / wander.fast_tau_s if wander.fast_tau_s > 0 else 0.0
    rng = np.random.default_rng([cfg.seed, 17])
    holder = {"motion": hover_motion(poses[0], rate, rng, time.monotonic())}
    cam_cfg = CameraConfig(site=site, lighting=lighting, seed=cfg.seed, render_idle=True, start_timeout_s=400.0)
    frames = []
    with CameraService(cam_cfg, lambda: holder["motion"]().pose, effects=preset.camera,
                       motion_fn=lambda: holder["motion"]()) as cam:
        for pose in poses:
            holder["motion"] = hover_motion(pose, rate, rng, time.monotonic())
            frames.append(decode_jpeg(_settled_frame(cam).jpeg))
    return frames


def _settled_frame(cam: Any) -> Any:
    """The frame ``SETTLE_FRAMES`` frames after now (each wait bounded)."""
    latest = cam.latest_frame()
    index = latest.index if latest is not None else -1
    for _ in range(SETTLE_FRAMES):
        frame = cam.wait_frame(index, FRAME_WAIT_S)
        if frame is None:
            raise CameraError(f"bench night: no video frame within {FRAME_WAIT_S:.0f} s")
        index = frame.index
    return frame


def sim_pairs(cfg: NightBenchConfig) -> list[dict[str, Any]]:
    """Per site: the targets at noon and each pair's current frame per lighting (noon first)."""
    from rephoto.sim.posed_camera import PosedCamera
    from rephoto.sim.sites import get_site

    out = []
    for s, site_name in enumerate(cfg.sites):
        site = get_site(site_name)
        pairs = current_poses(site, cfg, np.random.default_rng([cfg.seed, 19, s]))
        shooter = PosedCamera(site_name, SIM_NOON, cfg.seed, start_timeout_s=400.0, capture_timeout_s=300.0)
        try:
            targets = [shooter.shoot(t)[0] for _, t, _ in pairs]
        finally:
            shooter.close()
        lit = {light: sim_frames(site_name, light, [c for *_, c in pairs], cfg) for light in (SIM_NOON, *LIGHTINGS)}
        for i, (vp, _, _) in enumerate(pairs):
            out.append({"source": "sim", "site": site_name, "viewpoint": vp, "target": targets[i],
                        "current": {k: v[i] for k, v in lit.items()}})
    return out


# ---- real photos --------------------------------------------------------------------------------


def real_pairs(cfg: NightBenchConfig, real_dir: Path) -> list[dict[str, Any]]:
    """The ``real_synth`` recipe's pairs (held-out photos, each relit ``none``, dusk, night)."""
    from rephoto.bench import align

    bench = replace(align.AlignBenchConfig(), real_photos=cfg.real_photos, real_lightings=(REAL_NOON, *LIGHTINGS))
    cases = align.real_synth_cases(real_dir, bench, _trained_sites())
    out: dict[int, dict[str, Any]] = {}
    for i, (light, target, current, *_rest) in enumerate(cases):
        pair = out.setdefault(i // (1 + len(LIGHTINGS)), {"source": "real", "site": "strecha", "target": target,
                                                          "current": {}})
        pair["current"][light] = current
    return list(out.values())


def _trained_sites() -> set[str]:
    """The Strecha sites the shipped KADFP trained on: kept out, as ``bench align`` keeps them."""
    from rephoto.bench.align_methods import trained_sites_of

    return trained_sites_of({}, ["kadfp"])


def day_night_counts(real_dir: Path, methods: dict[str, Any]) -> list[dict[str, Any]]:
    """Key flows on the real day→night pair of ``sacre_coeur/day_night`` (no noon twin: counts only)."""
    from rephoto.stage2.align import align_images
    from rephoto.stage2.imageio import read_rgb
    from rephoto.stage2.methods import AlignmentFailed

    d = real_dir / "sacre_coeur" / "day_night"
    if not (d / "day.jpg").is_file() or not (d / "night.jpg").is_file():
        return []
    day, night = read_rgb(d / "day.jpg"), read_rgb(d / "night.jpg")
    rows = []
    for name, m in methods.items():
        try:
            n = align_images(day, night, m).n_keyflow
        except AlignmentFailed:
            n = 0
        rows.append({"source": "real day/night", "site": "sacre_coeur", "lighting": "night", "method": name,
                     "pairs": 1, "kf_noon": math.nan, "kf_lit": n, "survival": math.nan})
    return rows


# ---- scoring ------------------------------------------------------------------------------------


def count_keyflows(pairs: list[dict[str, Any]], methods: dict[str, Any], noon: str) -> list[dict[str, Any]]:
    """One record per pair, lighting and method: key flows, and the survival against ``noon``."""
    from rephoto.stage2.align import align_images
    from rephoto.stage2.methods import AlignmentFailed

    records = []
    for p in pairs:
        for name, m in methods.items():
            counts = {}
            for light, current in p["current"].items():
                try:
                    counts[light] = align_images(p["target"], current, m).n_keyflow
                except AlignmentFailed:
                    counts[light] = 0
            for light in LIGHTINGS:
                base = counts[noon]
                records.append({"source": p["source"], "site": p["site"], "viewpoint": p.get("viewpoint", ""),
                                "lighting": light, "method": name, "kf_noon": base, "kf_lit": counts[light],
                                "survival": counts[light] / base if base else math.nan})
    return records


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows per source, site (and all sites) and lighting; the simulator's against the real photos'."""
    rows = []
    keys = dict.fromkeys((r["source"], r["site"], r["lighting"], r["method"]) for r in records)
    sim_all = dict.fromkeys(("sim", "all", r["lighting"], r["method"]) for r in records if r["source"] == "sim")
    for source, site, light, method in [*keys, *sim_all]:
        sel = [r for r in records if (r["source"], r["lighting"], r["method"]) == (source, light, method)
               and site in ("all", r["site"])]
        rows.append({"source": source, "site": site, "lighting": light, "method": method, "pairs": len(sel),
                     "kf_noon": median([r["kf_noon"] for r in sel]), "kf_lit": median([r["kf_lit"] for r in sel]),
                     "survival": median([r["survival"] for r in sel if math.isfinite(r["survival"])])})
    real = {(r["lighting"], r["method"]): r["survival"] for r in rows if r["source"] == "real"}
    for r in rows:
        ref = real.get((r["lighting"], r["method"]), math.nan)
        ratio = r["survival"] / ref if r["source"] == "sim" and ref else math.nan
        r.update(real_survival=ref if r["source"] == "sim" else math.nan, sim_over_real=ratio,
                 met=(1 / WITHIN <= ratio <= WITHIN) if math.isfinite(ratio) and r["method"] == "dis" else None)
    return rows


def run(out_dir: Path, cfg: NightBenchConfig, real_dir: Path | None, command: str) -> list[dict[str, Any]]:
    from rephoto.stage2.methods import make_method

    commit = git_commit()
    methods = {name: make_method(name) for name in cfg.methods}
    records = count_keyflows(sim_pairs(cfg), methods, SIM_NOON)
    day_night: list[dict[str, Any]] = []
    if real_dir is not None and (real_dir / "strecha").is_dir():
        records += count_keyflows(real_pairs(cfg, real_dir), methods, REAL_NOON)
        day_night = day_night_counts(real_dir, methods)
    else:
        log.warning("real photos not found at %s: the simulator's survival is not compared", real_dir)
    rows = summarize(records) + day_night
    write_results("night", command, rows, out_dir, columns=COLUMNS, commit=commit,
                  extra={"pairs": records, "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}})
    return rows


def cmd_bench_night(args: argparse.Namespace) -> int:
    from rephoto.bench.align import REAL_DIR
    from rephoto.sim.conditions import conditions

    conditions(args.conditions, "--conditions")
    cfg = replace(QUICK if args.quick else NightBenchConfig(), conditions=args.conditions,
                  methods=tuple(args.methods.split(",")))
    if args.sites:
        cfg = replace(cfg, sites=tuple(args.sites))
    real = None if args.no_real else Path(args.real_dir or REAL_DIR)
    run(Path(args.out), cfg, real, "rephoto " + " ".join(sys.argv[1:]))
    print((Path(args.out) / "night.md").read_text())
    return 0


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--quick", action="store_true", help="2 sites, 2 pairs each, 4 real photos")
    p.add_argument("--sites", nargs="*", default=None, help="simulator sites (default: indoor yard campus)")
    p.add_argument("--conditions", default="paper", help="the camera's conditions preset (default: paper)")
    p.add_argument("--methods", default="dis,kadfp", help="flow methods, comma-separated (DIS is the yardstick)")
    p.add_argument("--real-dir", default=None, help="the real photos (default: ../shared/data/real)")
    p.add_argument("--no-real", action="store_true", help="the simulator only")
    p.add_argument("--out", default="reports/bench/night")
    return p


def add_parser(bench_subparsers: Any, add: Callable[..., Any]) -> Any:
    return add_arguments(add(bench_subparsers, "night", cmd_bench_night,
                             "DIS's key-flow survival at dusk and night: the simulator's camera against real photos"))


__all__ = ["COLUMNS", "NightBenchConfig", "add_parser", "count_keyflows", "run", "summarize"]
