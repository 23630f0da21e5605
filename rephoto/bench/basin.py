"""``rephoto bench basin``: how far from the answer Stage 2 still brings the drone home.

Per site, the map and a target photo as ``rephoto bench rephoto`` makes them (``prepare_site``), one
vehicle process under the conditions preset, and the drone-frame calibration flown once. Then, for each
level of true E_kpa (10, 25, 50, 100 and 200 px by default) and each trial, a start whose **true** E_kpa
against the target photo is that level (within ``tolerance``): the viewpoint moved along a random
direction of position *and* rotation (yaw, gimbal pitch), its size found by bisection on the ground-truth
score, inside the fence and clear of the site. Every start of every site is placed before anything flies;
a level that cannot be placed is one line and exit 2.

The drone is put at the start (teleported on our vehicle, flown there in GUIDED on the firmware), and
Stage 2 runs from there (``RephotoConfig.stage1 = False``) with the patrol's configuration per mode:
``capture`` (the default controller, as a patrol flies it) and ``full`` (the paper's interleaved one).
Where Stage 2 loses the target or keeps a look-alike view, the patrol's loop flies Stage 1 again by the
map and retries (``max_relocks``): ``relocks`` counts those, and ``relocked`` the trials that needed one.
Scored by ground truth only: the true E_kpa where the start truly was and where the kept photo was truly
taken; ``success`` is that last one under θ. Steps are Stage 2's control steps, time its vehicle seconds.

Writes ``basin.{json,md}`` into the output folder; ``--json OUT`` writes ``{"trials": [...]}``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.bench import rephoto as br
from rephoto.bench.common import git_commit, json_default, median, skipped_site, work_folder, write_results
from rephoto.errors import ConfigError, RephotoError, check_fields

logger = logging.getLogger(__name__)

LEVELS_PX = (10.0, 25.0, 50.0, 100.0, 200.0)
MODES = ("capture", "full")  # the patrol's default, the paper's controller
MAX_LEVEL_PX = 400.0
POS_UNIT_M = 1.0  # a start at scale s is s·(1-r) m and s·r·ROT_UNIT_RAD off, r the rotation share
ROT_UNIT_RAD = 0.2
COLUMNS = ("autopilot", "conditions", "site", "mode", "level_px", "trials", "success_pct", "median_start_e_kpa_true",
           "median_e_kpa_true", "median_steps", "relocked", "median_time_s", "median_pos_cm", "median_rot_deg")


@dataclass(frozen=True, kw_only=True)
class BasinConfig:
    sites: tuple[str, ...] = br.SITES
    levels_px: tuple[float, ...] = LEVELS_PX
    trials: int = 3  # per site, mode and level
    modes: tuple[str, ...] = MODES
    tolerance: float = 0.15  # a start's true E_kpa within ±15 % of its level
    # start "near": each start is put where it was placed (its level), not where a transit would end
    bench: br.RephotoBenchConfig = field(default_factory=lambda: replace(
        br.QUICK, trials={s: 1 for s in br.SITES}, target_lightings=("noon",), start="near"))

    def __post_init__(self) -> None:
        bad = [lv for lv in self.levels_px if not (math.isfinite(lv) and 0 < lv <= MAX_LEVEL_PX)]
        if bad:
            raise ConfigError(f"bench basin: --levels must be in (0, {MAX_LEVEL_PX:g}] px, got {bad}")
        unknown = [m for m in self.modes if m not in br.FLYING or m in br.CHECKPOINT_MODES]
        if unknown or not self.modes:
            raise ConfigError(f"bench basin: --modes of capture, full, no_interleave, 6dof; got {unknown}")
        wrong = [s for s in self.sites if s not in br.SITES]
        if wrong:
            raise ConfigError(f"bench basin: unknown sites {wrong} (known: {', '.join(br.SITES)})")
        check_fields(self, {"trials": self.trials >= 1, "tolerance": 0 < self.tolerance < 1})


QUICK = BasinConfig(sites=("indoor",), levels_px=(10.0, 50.0, 100.0), trials=1, modes=("capture",))


# ---- the starts ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Start:
    level_px: float
    position: np.ndarray
    yaw: float
    pitch: float
    e_kpa_true: float  # as placed (the drone's true start is scored again once it is there)


def place_start(score: Callable[[geometry.Pose], float], viewpoint: Any, level_px: float, rng: np.random.Generator,
                clear: Callable[[np.ndarray], bool], tolerance: float, attempts: int = 12) -> Start | None:
    """A start whose true E_kpa (``score`` of its camera pose) is ``level_px`` within ``tolerance``, along a
    random direction of position and rotation from ``viewpoint``, where ``clear(position)``; None if none."""
    c = np.asarray(viewpoint.position_ned, float)
    for _ in range(attempts):
        u = rng.normal(size=3) * np.array([1.0, 1.0, 0.5])
        u /= np.linalg.norm(u)
        w = rng.normal(size=2)
        w /= np.linalg.norm(w)
        r = rng.uniform(0.2, 0.8)

        def at(s: float, u: np.ndarray = u, w: np.ndarray = w, r: float = r) -> tuple[np.ndarray, float, float]:
            return (c + s * (1 - r) * POS_UNIT_M * u, viewpoint.yaw + s * r * ROT_UNIT_RAD * w[0],
                    viewpoint.gimbal_pitch + s * r * ROT_UNIT_RAD * w[1])

        def e(s: float) -> float:
            p, yaw, pitch = at(s)
            v = score(geometry.camera_pose_from_vehicle(p, yaw, pitch))
            return v if math.isfinite(v) else math.inf  # the target out of view: too far

        s = _scale_for(e, level_px, tolerance)
        if s is not None and clear(at(s)[0]):
            p, yaw, pitch = at(s)
            return Start(level_px, p, yaw, pitch, e(s))
    return None


def _scale_for(e: Callable[[float], float], level: float, tolerance: float, s_max: float = 8.0) -> float | None:
    """The scale where ``e`` crosses ``level`` (within ``tolerance``): doubling, then bisection."""
    lo, hi = 0.0, 0.02
    while e(hi) < level:
        lo, hi = hi, hi * 2
        if hi > s_max:
            return None
    for _ in range(24):
        mid = 0.5 * (lo + hi)
        v = e(mid)
        if abs(v - level) <= tolerance * level:
            return mid
        lo, hi = (mid, hi) if v < level else (lo, mid)
    return None


def site_starts(setup: br.SiteSetup, score: br.TrueScore, target: Any, config: BasinConfig) -> list[Start]:
    """Every start of one site, each level ``trials`` times; ConfigError naming the level that cannot be placed."""
    from rephoto.stage1.survey import positions_ok

    site, vp = setup.site, setup.site.viewpoints[target.viewpoint]

    def clear(p: np.ndarray) -> bool:
        return bool(positions_ok(np.array([p]), site, setup.tris, setup.survey_cfg)[0])

    def true_e(pose: geometry.Pose) -> float:
        return score(target, setup.K, pose, setup.K)

    starts = []
    for level in config.levels_px:
        for _ in range(config.trials):
            s = place_start(true_e, vp, level, setup.rng, clear, config.tolerance)
            if s is None:
                raise ConfigError(f"bench basin: level {level:g} px cannot be placed inside the fence and clear of "
                                  f"the site near {site.name}/{target.viewpoint}")
            starts.append(s)
    return starts


# ---- the flights ---------------------------------------------------------------------------------


def ready_site(site_name: str, work: Path, out_dir: Path, config: BasinConfig) -> tuple[Any, Any, list[Start]]:
    """(site setup, target, every start of the site), the starts placed before anything flies."""
    setup = br.prepare_site(site_name, work, out_dir, config.bench)
    if not setup.targets:
        raise RephotoError(f"bench basin {site_name}: the target photo did not register in the map")
    target = setup.targets[0]
    score = br.TrueScore(setup.site)
    with contextlib.closing(score):
        return setup, target, site_starts(setup, score, target, config)


def bench_site(setup: br.SiteSetup, target: Any, starts: list[Start], config: BasinConfig) -> list[dict[str, Any]]:
    """Every trial of one site: one row per (level, trial, mode)."""
    bcfg = config.bench
    site_name = setup.site.name
    score = br.TrueScore(setup.site)
    lighting = bcfg.current_lightings.get(site_name, ("dusk",))[0]
    with contextlib.closing(score), br.flight_localizer(setup.version, setup.preset, setup.loc) as floc, \
            br.airborne(site_name, lighting, bcfg, bcfg.conditions) as (drone, truth, info):
        return _fly(setup, target, starts, score, floc, lighting, drone, truth, info, config)


def _fly(setup: br.SiteSetup, target: Any, starts: list[Start], score: Any, loc: Any, lighting: str, drone: Any,
         truth: Any, info: Any, config: BasinConfig) -> list[dict[str, Any]]:
    from rephoto.rephotograph import TargetSpec, make_aligner, rephotograph

    bcfg = config.bench
    plans = {m: br.mode_config(m, setup.site.name, bcfg) for m in config.modes}
    aligners = {m: make_aligner(p[0]) for m, p in plans.items() if p is not None}
    shots: list[tuple[np.ndarray, int]] = []
    source = br.recorded_stills(drone, shots)
    calib = br.calibrate(drone, truth, source, setup.site, target.viewpoint, setup.rng, bcfg, setup.survey_cfg,
                          setup.tris, loc, setup.K, setup.version)
    watch = br.live_video(drone, info, bcfg)
    recorded = {**br.run_settings(bcfg, br.vehicle_seed(bcfg, setup.site.name, lighting, bcfg.conditions)),
                "autopilot": bcfg.autopilot, "firmware": br.firmware_version(drone), "conditions": bcfg.conditions,
                "lighting_current": lighting}
    spec = TargetSpec(target.viewpoint, target.rgb, target.map_pose)
    rows = []
    for k, start in enumerate(starts):
        for mode in config.modes:
            rc, method = plans[mode]  # type: ignore[misc]  (basin modes need no checkpoint)
            rc = replace(rc, stage1=False)
            seed = br.trial_seed(bcfg, setup.site.name, lighting, bcfg.conditions, start.level_px, k, mode)
            br.place(drone, truth, (start.position, start.yaw, start.pitch), bcfg, seed=seed)
            e0 = score(target, setup.K, truth.camera_pose(), setup.K)
            shots.clear()
            res = rephotograph(drone, source, loc, calib, spec, setup.K, rc, aligner=aligners[mode], capture=source,
                               live=watch if rc.capture.enabled else None)
            kept, kept_K = br.kept_photo_truth(shots, res, truth, setup.K)
            e1 = score(target, setup.K, kept, kept_K)
            d, a = geometry.pose_error(kept, target.true_pose)
            theta = rc.interleaved.theta
            rows.append({"site": setup.site.name, "mode": mode, "level_px": start.level_px, "trial": k,
                         "viewpoint": target.viewpoint, "start_e_kpa_true": e0, "placed_e_kpa_true": start.e_kpa_true,
                         "e_kpa_true": e1, "success": bool(math.isfinite(e1) and e1 < theta), "theta_px": theta,
                         "loop_success": bool(res.success), "reason": res.reason, "e_kpa_loop": res.e_kpa_final,
                         "steps": res.iterations, "relocks": res.relocks, "time_s": res.flight_s, "pos_err_m": d,
                         "rot_err_deg": math.degrees(a), "method": method, "controller": res.controller,
                         "trial_seed": seed, **recorded})
            logger.info("bench basin %s %s %.0f px (start %.1f): %s, true E_kpa %.2f, %d steps, %.0f s",
                        setup.site.name, mode, start.level_px, e0, res.reason, e1, res.iterations, res.flight_s)
    return rows


# ---- tables --------------------------------------------------------------------------------------


def summarize(trials: Sequence[dict[str, Any]], site: str | None, mode: str, level: float) -> dict[str, Any]:
    rows = [t for t in trials if not t.get("skipped") and t["mode"] == mode and t["level_px"] == level
            and (site is None or t["site"] == site)]
    out: dict[str, Any] = {"autopilot": rows[0]["autopilot"] if rows else "", "site": site or "all",
                           "conditions": rows[0]["conditions"] if rows else "", "mode": mode, "level_px": level,
                           "trials": len(rows)}
    if rows:
        out.update(success_pct=100.0 * sum(t["success"] for t in rows) / len(rows),
                   median_start_e_kpa_true=median([t["start_e_kpa_true"] for t in rows]),
                   median_e_kpa_true=median([t["e_kpa_true"] for t in rows]),
                   median_steps=median([t["steps"] for t in rows]),
                   relocked=sum(t.get("relocks", 0) > 0 for t in rows),
                   median_time_s=median([t["time_s"] for t in rows]),
                   median_pos_cm=100.0 * median([t["pos_err_m"] for t in rows]),
                   median_rot_deg=median([t["rot_err_deg"] for t in rows]))
    return out


def table(trials: Sequence[dict[str, Any]], config: BasinConfig) -> list[dict[str, Any]]:
    """One row per site, mode and level, then over all sites."""
    sites = [*config.sites, None] if len(config.sites) > 1 else list(config.sites)
    return [summarize(trials, s, m, lv) for s in sites for m in config.modes for lv in config.levels_px]


TARGETS = "targets: ≥ 95 % success from 50 px, ≥ 80 % from 100 px (default mode, every site)"


def run(out_dir: Path, config: BasinConfig, *, json_out: Path | None = None, work_dir: Path | None = None,
        command: str = "rephoto bench basin") -> dict[str, Any]:
    out_dir = Path(out_dir)
    started_at = git_commit()
    trials: list[dict[str, Any]] = []
    t0 = time.monotonic()
    with work_folder(work_dir, "rephoto-bench-basin-") as work:
        ready: dict[str, tuple[Any, Any, list[Start]]] = {}
        for s in config.sites:  # every map and start first: a level that cannot be placed stops before any flight
            try:
                ready[s] = ready_site(s, work, out_dir, config)
            except ConfigError:
                raise
            except RephotoError as e:
                logger.warning("bench basin %s: %s", s, e, exc_info=True)
                trials.append(skipped_site(s, e))
        for s, (setup, target, starts) in ready.items():
            try:
                trials += bench_site(setup, target, starts, config)
            except RephotoError as e:
                logger.warning("bench basin %s: %s", s, e, exc_info=True)
                trials.append(skipped_site(s, e))
    for t in trials:
        t.setdefault("commit", started_at)
    rows = table(trials, config)
    total = time.monotonic() - t0
    write_results("basin", command, rows, out_dir, columns=COLUMNS,
                  extra={"trials": trials, "total_s": total, "targets": TARGETS}, commit=started_at)
    md = out_dir / "basin.md"
    title = (f"### basin: Stage 2 from a true E_kpa level (Stage 1 again only where it lost the target), "
             f"conditions {config.bench.conditions}\n")
    md.write_text(md.read_text().replace("### basin\n", title, 1)
                  + f"\n{TARGETS}. Total {total:.0f} s.\n")
    result = {"trials": trials, "table": rows, "total_s": total}
    if json_out is not None:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps({"trials": trials}, indent=2, default=json_default))
    return result


# ---- command line --------------------------------------------------------------------------------


def config_from_args(args: argparse.Namespace) -> BasinConfig:
    from rephoto.cli._common import parse_floats
    from rephoto.sim.conditions import conditions

    base = QUICK if args.quick else BasinConfig()
    conditions(args.conditions, "--conditions")
    bench = replace(base.bench, conditions=args.conditions, autopilot=args.autopilot, seed=args.seed)
    changes: dict[str, Any] = {"bench": bench}
    if args.levels:
        changes["levels_px"] = tuple(parse_floats(args.levels, tuple(range(1, 11)), "--levels"))
    if args.modes:
        changes["modes"] = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    if args.sites:
        changes["sites"] = tuple(args.sites)
    if args.trials is not None:
        changes["trials"] = args.trials
    return replace(base, **changes)


def cmd_bench_basin(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if config.bench.autopilot == "ardupilot":
        from rephoto.sim.firmware import check_binary

        check_binary(None)  # a missing or wrong binary: one line, before any map is built
    import sys

    run(Path(args.out), config, json_out=Path(args.json) if args.json else None,
        work_dir=Path(args.work) if args.work else None, command="rephoto " + " ".join(sys.argv[1:]))
    print((Path(args.out) / "basin.md").read_text())
    return 0


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--quick", action="store_true", help="indoor, capture, 10/50/100 px, 1 trial each")
    p.add_argument("--sites", nargs="*", default=None)
    p.add_argument("--levels", default=None, help="comma-separated true E_kpa levels in px (default 10,25,50,100,200)")
    p.add_argument("--modes", default=None, help="comma-separated (default capture,full)")
    p.add_argument("--trials", type=int, default=None, help="per site, mode and level (default 3; --quick 1)")
    p.add_argument("--conditions", default="calm", help="flight conditions preset: calm | gnss | windy | paper")
    p.add_argument("--autopilot", default="rephoto", choices=("rephoto", "ardupilot"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write {trials: [...]} here")
    p.add_argument("--out", default="reports/bench/basin")
    p.add_argument("--work", default=None, help="keep maps here and reuse them (default: a temporary folder)")
    return p


def add_parser(bench_subparsers: Any, add: Callable[..., Any]) -> Any:
    """``rephoto bench basin``: in cli.py, ``basin.add_parser(bench, add)`` with cli's ``add`` helper."""
    return add_arguments(add(bench_subparsers, "basin", cmd_bench_basin,
                             "Stage 2 alone from starts at a true E_kpa of 10-200 px: success, true E_kpa, steps"))


__all__ = ["LEVELS_PX", "QUICK", "BasinConfig", "Start", "add_parser", "place_start", "run", "site_starts", "table"]
