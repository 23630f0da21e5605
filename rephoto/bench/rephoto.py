"""``rephoto bench rephoto``: the paper's Tables I and II in closed loop on the simulator, plus ground truth.

Per site (``indoor``, ``yard``, ``campus``):

1. **Map**: the survey plan around the chosen viewpoints, shot in-process under the map lighting
   (``bench.localize_sim._rendered``), SfM (``build_map``), and a similarity SfM -> NED from the map
   images' true centres, for scoring only.
2. **Target photos**: for each trial, a still at a viewpoint under a *target* lighting, shot by the
   camera service in-process, and registered in the map (its localized pose is the target pose).
3. **Flights**: one vehicle process per *current* lighting (e.g. ``dusk``, ``night``); the drone-frame
   calibration is flown once per site (four MAVLink moves, ``calibrate_in_flight``). Each trial starts
   from a random pose near its viewpoint (put there with the truth channel's teleport; that is set-up,
   not pipeline) and runs ``rephotograph()`` once per flying mode from the same start.
4. **Scoring** with the truth channel: the true camera pose at the Stage 1 -> Stage 2 handover
   (``on_stage1``) and where the final photo was taken (the true pose read as each still arrives),
   against the target still's true pose.

Modes: ``stage1`` (Stage 1 alone: the numbers at the handover of the ``full`` flight, or of the first
flying mode run; E_kpa is the first Stage 2 look, taken there), ``full`` (the paper's method: the
interleaved controller on the key flow of the configured flow method, KADFP when a checkpoint is
given), ``no_interleave`` (translation only), ``6dof`` (the metric 6-DoF controller), ``cnn_encoder``
and ``no_kp_loss`` (KADFP ablations: need their checkpoints, else skipped).

``e_kpa_final``: the final still's E_kpa when the run captured one, else the last look's (a run that
failed is scored where it stopped), by the mode's own flow method. ``e_kpa_ref``: that photo's E_kpa by
one fixed reference method (``reference_method``, DIS) for every mode, since a weak flow model's own key
flow can report a small E_kpa for a photo that is far off. ``success``: the run reached θ (Stage 1
alone: its first look is below θ). Writes ``rephoto.{json,md}`` into the output folder and, with ``json_out``,
``{"trials": [...], "tables": {...}}``; target and final images under ``<out>/images``.

``e_kpa_true`` (the headline): the kept photo's E_kpa from ground truth, not from any flow the loop or
the benchmark estimates: the mean distance between the target photo's SIFT keypoints and where the same
surface points truly appear in the kept photo, from the two true poses and the site's geometry
(``sim.groundtruth.keypoint_alignment_error``); ``e_kpa_stage1_true`` the same at the handover, and
``success_true`` whether ``e_kpa_true`` is under θ. The loop keeps the photo it reads lowest; it never sees
this score, so it cannot choose it.

The pieces: ``rephoto_config`` (the configuration and each mode's RephotoConfig), ``rephoto_setup`` (the
map and the target photos), ``rephoto_flight`` (the vehicle, a trial's start, the calibration),
``rephoto_score`` (the true score and the tables); this module flies the trials and writes the results,
and its names are importable from here as before.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.bench.common import git_commit, json_default, markdown_table, skipped_site, work_folder, write_results
from rephoto.bench.flight import firmware_version
from rephoto.bench.rephoto_config import (
    CHECKPOINT_MODES,
    FLYING,
    MODES,
    PAPER_TRIALS,
    QUICK,
    SITES,
    TRIAL_FIELDS,
    RephotoBenchConfig,
    mode_config,
    patrol_rephoto_config,
)
from rephoto.bench.rephoto_flight import (
    airborne,
    calibrate,
    calibration_flight,
    flight_localizer,
    kept_photo_truth,
    live_video,
    place,
    recorded_stills,
    run_settings,
    trial_seed,
    vehicle_seed,
)
from rephoto.bench.rephoto_score import (
    LIGHTING_COLUMNS,
    TABLE_COLUMNS,
    TARGETS,
    TrueScore,
    last_finite,
    reference_e_kpa,
    summarize,
    tables,
)
from rephoto.bench.rephoto_setup import SiteSetup, Target, clear_of, prepare_site, save_image, start_pose
from rephoto.errors import ConfigError, RephotoError
from rephoto.geometry import Intrinsics

logger = logging.getLogger(__name__)


# ---- one site ------------------------------------------------------------------------------------


def bench_site(site_name: str, work: Path, out_dir: Path, config: RephotoBenchConfig) -> list[dict[str, Any]]:
    """All trials of one site: one dict per (trial, mode)."""
    t0 = time.monotonic()
    s = prepare_site(site_name, work, out_dir, config)
    lightings = config.current_lightings.get(site_name, ("dusk",))
    rows: list[dict[str, Any]] = []
    calib = None
    with flight_localizer(s.version, s.preset, s.loc) as floc:
        if config.calibration_conditions not in (None, config.conditions) and s.targets:
            calib = calibration_flight(s.site, lightings[0], s.targets[0].viewpoint, floc, s.version, s.K, s.tris,
                                        s.survey_cfg, s.rng, config)
        for k, lighting in enumerate(lightings):
            mine = [t for j, t in enumerate(s.targets) if j % len(lightings) == k]
            if not mine:
                continue
            r, calib = fly_trials(s.site, lighting, mine, floc, s.version, s.K, calib, s.tris, s.survey_cfg, s.rng,
                                  out_dir, config)
            rows += r
    logger.info("bench rephoto %s: %d rows in %.0f s", site_name, len(rows), time.monotonic() - t0)
    return rows


@dataclass(frozen=True, kw_only=True)
class _Flight:
    """One vehicle process flying one lighting's trials: what each of its trials reads."""

    site: Any
    lighting: str
    drone: Any
    truth: Any
    source: Any  # stills over MAVLink, each recorded in ``shots``
    shots: list[tuple[np.ndarray, int]]
    watch: Any  # the live video for capture on alignment
    loc: Any
    calib: Any
    K: Intrinsics
    score: TrueScore
    reference: Any  # the reference method's aligner
    plans: dict[str, tuple[Any, str] | None]
    aligners: dict[str, Any]
    modes: list[str]
    clear: Any  # (true position) -> whether the drone fits there
    recorded: dict[str, Any]
    firmware: str
    out_dir: Path
    config: RephotoBenchConfig


def fly_trials(site: Any, lighting: str, targets: list[Target], loc: Any, version: Path, K: Intrinsics,
               calib: Any, tris: np.ndarray, survey_cfg: Any, rng: np.random.Generator, out_dir: Path,
               config: RephotoBenchConfig) -> tuple[list[dict[str, Any]], Any]:
    """The trials of one current lighting on one vehicle process (the calibration flown first when there is
    none yet): (one row per trial and mode, the calibration)."""
    from rephoto.rephotograph import RephotoConfig, make_aligner

    modes = [m for m in config.modes if m != "stage1"] or ["full"]
    plans = {m: mode_config(m, site.name, config) for m in modes}
    aligners = {m: make_aligner(p[0]) for m, p in plans.items() if p is not None}
    reference = make_aligner(RephotoConfig(method=config.reference_method))
    rows: list[dict[str, Any]] = []
    score = TrueScore(site)
    with contextlib.closing(score), airborne(site.name, lighting, config, config.conditions) as (drone, truth, info):
        firmware = firmware_version(drone)
        recorded = run_settings(config, vehicle_seed(config, site.name, lighting, config.conditions))
        watch = live_video(drone, info, config)
        shots: list[tuple[np.ndarray, int]] = []
        source = recorded_stills(drone, shots)
        if calib is None:
            calib = calibrate(drone, truth, source, site, targets[0].viewpoint, rng, config, survey_cfg, tris,
                              loc, K, version)
        flight = _Flight(site=site, lighting=lighting, drone=drone, truth=truth, source=source, shots=shots,
                         watch=watch, loc=loc, calib=calib, K=K, score=score, reference=reference, plans=plans,
                         aligners=aligners, modes=modes, clear=clear_of(site, tris, survey_cfg), recorded=recorded,
                         firmware=firmware, out_dir=out_dir,
                         config=config)
        for tg in targets:
            rows += _fly_target(flight, tg, start_pose(site, tg.viewpoint, rng, config, survey_cfg, tris))
    return rows, calib


def _fly_target(fl: _Flight, tg: Target, start: tuple[np.ndarray, float, float]) -> list[dict[str, Any]]:
    """Every flying mode from the same start against one target photo, then its Stage 1 row (scored at the
    handover of the ``full`` flight, or of the first mode flown)."""
    from rephoto.rephotograph import TargetSpec

    spec = TargetSpec(tg.viewpoint, tg.rgb, tg.map_pose)
    rows: list[dict[str, Any]] = []
    stage1_row: dict[str, Any] | None = None
    for mode in fl.modes:
        base = {"site": fl.site.name, "mode": mode, "trial": tg.trial, "viewpoint": tg.viewpoint,
                "lighting_target": tg.lighting, "lighting_current": fl.lighting, "target_image": tg.image_path}
        plan = fl.plans[mode]
        if plan is None:
            rows.append({**base, "skipped": True,
                         "reason": f"needs --checkpoint {CHECKPOINT_MODES[mode]}=PATH"})
            continue
        row, res, handover, e1_true = _fly_mode(fl, tg, spec, start, mode, plan, base)
        rows.append(row)
        if stage1_row is None and "pose" in handover and (mode == "full" or "full" not in fl.modes):
            stage1_row = _stage1_row(fl, tg, base, mode, plan, res, handover, e1_true)
    if "stage1" in fl.config.modes and stage1_row is not None:
        rows.append(stage1_row)
    return rows


def _fly_mode(fl: _Flight, tg: Target, spec: Any, start: tuple[np.ndarray, float, float], mode: str,
              plan: tuple[Any, str], base: dict[str, Any]) -> tuple[dict[str, Any], Any, dict[str, Any], float]:
    """One ``rephotograph()`` run from ``start``, scored: (its row, the result, the handover, the true E_kpa
    at the handover)."""
    from rephoto.rephotograph import rephotograph

    rc, method = plan
    drone, truth, K, config = fl.drone, fl.truth, fl.K, fl.config
    seed = trial_seed(config, fl.site.name, fl.lighting, config.conditions, tg.trial, tg.viewpoint, mode)
    place(drone, truth, start, config, clear=fl.clear, seed=seed)
    handover: dict[str, Any] = {}
    t_veh0 = drone.telemetry().time_s

    def at_handover(coarse: Any, _h: dict[str, Any] = handover, _t0: float = t_veh0) -> None:
        _h["pose"] = truth.camera_pose()
        _h["flight_s"] = drone.telemetry().time_s - _t0
        _h["coarse"] = coarse

    fl.shots.clear()
    live = fl.watch if mode == "capture" else None
    res = rephotograph(drone, fl.source, fl.loc, fl.calib, spec, K, rc, aligner=fl.aligners[mode],
                       on_stage1=at_handover, capture=fl.source, live=live)
    final_true, final_K = kept_photo_truth(fl.shots, res, truth, K)
    d, a = geometry.pose_error(final_true, tg.true_pose)
    e_true = fl.score(tg, K, final_true, final_K)
    e1_true = fl.score(tg, K, handover["pose"], K) if "pose" in handover else math.nan
    e_final = res.e_kpa_final if math.isfinite(res.e_kpa_final) else last_finite(res.e_kpa_history)
    final_path = ""
    if res.final_image is not None:
        final_path = save_image(res.final_image, fl.out_dir / "images" / fl.site.name / f"{tg.trial:02d}_{mode}.jpg")
    # the reference's reading; a mode that flew on the reference method has it already
    e_ref = (res.e_kpa_final if method == config.reference_method and res.final_image is not None
             else reference_e_kpa(fl.reference, tg.rgb, res.final_image))
    row = {**base, "e_kpa_stage1": res.e_kpa_stage1, "e_kpa_final": e_final, "e_kpa_ref": e_ref,
           "e_kpa_true": e_true, "e_kpa_stage1_true": e1_true,
           "success_true": bool(e_true < rc.interleaved.theta),
           "success": bool(res.success), "reason": res.reason, "pos_err_m": d,
           "rot_err_deg": math.degrees(a), "iterations": res.iterations, "flight_s": res.flight_s,
           "compute_s_per_iter": float(np.mean(res.compute_s_per_iter))
           if res.compute_s_per_iter else math.nan,
           "method": method, "controller": res.controller, "final_image": final_path,
           "stage1_iterations": res.coarse.iterations if res.coarse else 0,
           "conditions": config.conditions, "frames_evaluated": res.frames_evaluated,
           "time_to_capture_s": res.time_to_capture_s, "relocks": res.relocks,
           "safety_clamps": res.safety_clamps, "autopilot": config.autopilot,
           "firmware": fl.firmware, "video": config.video, "video_latency_s": res.video_latency_s,
           "trial_seed": seed, **fl.recorded}
    logger.info("bench rephoto %s/%d %s: %s, E_kpa %.2f -> %.2f, %.1f cm %.2f°, %d it", fl.site.name,
                tg.trial, mode, res.reason, res.e_kpa_stage1, e_final, d * 100, math.degrees(a),
                res.iterations)
    return row, res, handover, e1_true


def _stage1_row(fl: _Flight, tg: Target, base: dict[str, Any], mode: str, plan: tuple[Any, str], res: Any,
                handover: dict[str, Any], e1_true: float) -> dict[str, Any]:
    """The Stage 1 row of a trial: the numbers at the handover of the ``mode`` flight."""
    rc, method = plan
    config = fl.config
    d1, a1 = geometry.pose_error(handover["pose"], tg.true_pose)
    coarse = handover["coarse"]
    theta = rc.interleaved.theta
    return {**base, "mode": "stage1", "e_kpa_stage1": res.e_kpa_stage1,
            "e_kpa_final": res.e_kpa_stage1, "e_kpa_true": e1_true,
            "success_true": bool(e1_true < theta),
            "e_kpa_ref": res.e_kpa_stage1 if method == config.reference_method else math.nan,
            "success": bool(math.isfinite(res.e_kpa_stage1) and res.e_kpa_stage1 < theta),
            "reason": coarse.reason, "pos_err_m": d1, "rot_err_deg": math.degrees(a1),
            "iterations": coarse.iterations, "flight_s": handover["flight_s"],
            "compute_s_per_iter": coarse.elapsed_s / max(coarse.iterations, 1),
            "method": "sfm", "controller": "pid", "final_image": "",
            "conditions": config.conditions, "autopilot": config.autopilot,
            "firmware": fl.firmware, "note": f"scored at the handover of the {mode} flight",
            **fl.recorded}


# ---- the whole benchmark -------------------------------------------------------------------------


def run(out_dir: Path, sites: Sequence[str] | None = None, *, quick: bool = False,
        config: RephotoBenchConfig | None = None, json_out: Path | None = None,
        work_dir: Path | None = None, command: str | None = None) -> dict[str, Any]:
    """Run the benchmark; write ``rephoto.{json,md}`` into ``out_dir`` (and ``json_out``); return the result.

    ``command``: the command line recorded with the tables (default: the plain bench command).
    """
    config = config or (QUICK if quick else RephotoBenchConfig())
    sites = list(sites) if sites else list(SITES)
    bad = [s for s in sites if s not in SITES]
    if bad:
        raise ConfigError(f"bench rephoto: unknown sites {bad} (known: {', '.join(SITES)})")
    from rephoto.stage2.kadfp.variants import check_variant_checkpoints  # torch: only when a bench runs

    check_variant_checkpoints(config.checkpoints)  # a wrong file or encoder fails here, before any flight
    out_dir = Path(out_dir)
    started_at = git_commit()
    trials: list[dict[str, Any]] = []
    t0 = time.monotonic()
    with work_folder(work_dir, "rephoto-bench-rephoto-") as work:
        for s in sites:
            try:
                trials += bench_site(s, work, out_dir, config)
            except RephotoError as e:
                logger.warning("bench rephoto %s: %s", s, e, exc_info=True)
                trials.append(skipped_site(s, e, mode="full"))
    for t in trials:
        t.setdefault("commit", started_at)
    tabs = tables(trials, sites, config.modes)
    total = time.monotonic() - t0
    command = command or ("rephoto bench rephoto" + (" --quick" if quick else ""))
    targets = TARGETS.get(config.conditions, "")
    result = {"trials": trials, "tables": tabs, "total_s": total, "targets": targets,
              "conditions": config.conditions, "autopilot": config.autopilot}
    write_results("rephoto", command, tabs["table1"], out_dir, columns=TABLE_COLUMNS,
                  extra={"trials": trials, "tables": tabs, "total_s": total, "targets": targets,
                         "conditions": config.conditions}, commit=started_at)
    md = out_dir / "rephoto.md"
    md.write_text(md.read_text().replace("### rephoto\n", f"### rephoto: Table I (Stage 1 alone vs full), "
                                                        f"conditions {config.conditions}\n", 1)
                  + "\n#### Table II (modes)\n\n" + markdown_table(tabs["table2"], TABLE_COLUMNS)
                  + ("\n#### By patrol lighting (all sites)\n\n" + markdown_table(tabs["lightings"], LIGHTING_COLUMNS)
                     if tabs["lightings"] else "")
                  + f"\n{targets}. Total {total:.0f} s.\n")
    if json_out is not None:
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2, default=json_default))
    return result


__all__ = [
    "CHECKPOINT_MODES",
    "FLYING",
    "MODES",
    "PAPER_TRIALS",
    "QUICK",
    "SITES",
    "TABLE_COLUMNS",
    "TARGETS",
    "TRIAL_FIELDS",
    "RephotoBenchConfig",
    "SiteSetup",
    "Target",
    "TrueScore",
    "airborne",
    "bench_site",
    "calibrate",
    "calibration_flight",
    "firmware_version",
    "flight_localizer",
    "fly_trials",
    "kept_photo_truth",
    "last_finite",
    "live_video",
    "mode_config",
    "patrol_rephoto_config",
    "place",
    "prepare_site",
    "recorded_stills",
    "reference_e_kpa",
    "run",
    "run_settings",
    "save_image",
    "start_pose",
    "summarize",
    "tables",
    "trial_seed",
    "vehicle_seed",
]
