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
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.bench.common import git_commit, markdown_table, skipped_site, work_folder, write_results
from rephoto.errors import ConfigError, LocalizationFailed, RephotoError
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.posed_camera import PosedCamera

logger = logging.getLogger(__name__)

SITES = ("indoor", "yard", "campus")
MODES = ("stage1", "full", "cnn_encoder", "no_kp_loss", "no_interleave", "6dof", "capture")
FLYING = tuple(m for m in MODES if m != "stage1")
CHECKPOINT_MODES = {"cnn_encoder": "kadfp_cnn", "no_kp_loss": "kadfp_nokp"}  # mode -> checkpoint name
PAPER_TRIALS = {"indoor": 12, "yard": 7, "campus": 5}
TABLE_COLUMNS = ("autopilot", "conditions", "site", "mode", "trials", "mean_e_kpa_true", "median_e_kpa_true",
                 "success_true_pct", "mean_e_kpa", "median_e_kpa", "mean_e_kpa_ref", "success_pct", "median_pos_cm",
                 "median_rot_deg", "median_iterations", "median_frames", "median_to_capture_s", "median_flight_s",
                 "compute_s_per_iter", "method", "controller", "note")
TRIAL_FIELDS = ("site", "mode", "trial", "viewpoint", "lighting_target", "lighting_current", "e_kpa_stage1",
                "e_kpa_final", "e_kpa_ref", "e_kpa_true", "e_kpa_stage1_true", "success_true", "success", "reason",
                "pos_err_m", "rot_err_deg", "iterations", "flight_s", "compute_s_per_iter", "method", "controller",
                "target_image", "final_image", "conditions", "frames_evaluated", "time_to_capture_s")


@dataclass(frozen=True)
class RephotoBenchConfig:
    trials: dict[str, int] = field(default_factory=lambda: dict(PAPER_TRIALS))
    modes: tuple[str, ...] = ("stage1", "full", "no_interleave", "6dof", "capture", "cnn_encoder", "no_kp_loss")
    viewpoints: dict[str, tuple[str, ...]] = field(default_factory=lambda: {
        "indoor": ("gauge_1", "panel_1"), "yard": ("door_1", "meter_1"), "campus": ("door_main", "sign_1")})
    map_lighting: str = "noon"
    target_lightings: tuple[str, ...] = ("noon", "morning", "overcast")
    current_lightings: dict[str, tuple[str, ...]] = field(default_factory=lambda: {
        "indoor": ("dusk", "night"), "yard": ("dusk", "night"), "campus": ("dusk", "night")})
    method: str = "dis"  # the flow method of ``full`` / ``no_interleave`` / ``6dof`` without a KADFP checkpoint
    reference_method: str = "dis"  # scores every mode's final photo (``e_kpa_ref``)
    checkpoints: dict[str, str] = field(default_factory=dict)  # kadfp | kadfp_cnn | kadfp_nokp -> path
    start_offset_m: tuple[float, float] = (0.3, 0.7)
    start_yaw_deg: float = 8.0
    start_pitch_deg: float = 4.0
    takeoff_m: float = 1.2
    # the flight-conditions preset of the vehicle (sim.conditions): calm (RTK-grade outdoors, an ideal
    # camera: the bench's world before issue 16), gnss, windy or paper
    conditions: str = "calm"
    # the preset the drone-frame calibration is flown under (None: ``conditions``); a user calibrates
    # in calm air once and reuses it, and in Beaufort 5 gusts its 1 m moves never settle within 5 cm
    calibration_conditions: str | None = None
    speedup: float = 1.0  # see localize_sim.SimBenchConfig.flight_speedup
    # who flies: "rephoto" (our vehicle emulation) or "ardupilot" (the real flight firmware, ArduCopter SITL,
    # with our world around it: rephoto.sim.firmware_vehicle); the firmware cannot be teleported, so each
    # start is flown to in GUIDED
    autopilot: str = "rephoto"
    # the live video that capture on alignment watches: "mjpeg" (HTTP, each part stamped by the camera) or
    # "rtp" (H.264 over RTP/UDP, frame times from RTP/RTCP and an estimated clock offset, as real drones send it)
    video: str = "mjpeg"
    max_map_images: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        bad = [m for m in self.modes if m not in MODES]
        if bad:
            raise ConfigError(f"bench rephoto: unknown modes {bad} (known: {', '.join(MODES)})")
        if any(n < 1 for n in self.trials.values()):
            raise ConfigError(f"bench rephoto: trials per site must be ≥ 1, got {self.trials}")
        from rephoto.sim.conditions import conditions

        conditions(self.conditions, "--conditions")
        if self.calibration_conditions is not None:
            conditions(self.calibration_conditions, "--calibration-conditions")
        if self.video not in ("mjpeg", "rtp"):
            raise ConfigError(f"bench rephoto: --video is mjpeg or rtp, got {self.video!r}")
        if self.autopilot not in ("rephoto", "ardupilot"):
            raise ConfigError(f"bench rephoto: --autopilot is rephoto or ardupilot, got {self.autopilot!r}")


QUICK = RephotoBenchConfig(
    trials={"indoor": 3, "yard": 3, "campus": 3},
    modes=("stage1", "full"),
    viewpoints={"indoor": ("gauge_1",), "yard": ("door_1",), "campus": ("door_main",)},
    target_lightings=("noon", "overcast"),
    current_lightings={"indoor": ("night",), "yard": ("dusk",), "campus": ("dusk",)},
)


# ---- set-up --------------------------------------------------------------------------------------


def _survey_config(viewpoints: Sequence[str]) -> Any:
    from rephoto.stage1.survey import SURVEY_PRESETS

    return replace(SURVEY_PRESETS["default"], viewpoints=tuple(viewpoints), max_viewpoints=len(viewpoints))


def _start_pose(site: Any, viewpoint: str, rng: np.random.Generator, config: RephotoBenchConfig, survey_cfg: Any,
                tris: np.ndarray, room_for_calibration: bool = False) -> tuple[np.ndarray, float, float]:
    """A clear (position NED, yaw, gimbal pitch) near the viewpoint."""
    from rephoto.stage1.survey import positions_ok

    vp = site.viewpoints[viewpoint]
    c = np.asarray(vp.position_ned, float)
    lo, hi = config.start_offset_m
    for _ in range(300):
        off = rng.normal(size=3) * np.array([1.0, 1.0, 0.5])
        p = c + off / np.linalg.norm(off) * rng.uniform(lo, hi)
        yaw = vp.yaw + math.radians(rng.uniform(-1, 1) * config.start_yaw_deg)
        pitch = vp.gimbal_pitch + math.radians(rng.uniform(-1, 1) * config.start_pitch_deg)
        pts = [p]
        if room_for_calibration:
            pts += [p + geometry.frd_to_ned(np.array(m, float), yaw) for m in ([0, 1, 0], [0, 0, -1], [1, 0, 0])]
        if np.all(positions_ok(np.array(pts), site, tris, survey_cfg)):
            return p, yaw, pitch
    raise RephotoError(f"bench rephoto: no clear start near {site.name}/{viewpoint}")


def patrol_rephoto_config(site: str) -> Any:
    """The RephotoConfig ``rephoto patrol`` flies on ``site`` with a mission's default rephotography and
    safety sections (``patrol.patrol_config``): every mode starts from it."""
    from rephoto.mission import Mission
    from rephoto.patrol import patrol_config

    mission = Mission.model_validate({"schema_version": 1, "name": "bench", "site": {"kind": "sim", "name": site},
                                      "targets": [{"id": "t", "sim_pose": {"x": 0, "y": 0, "z": -1}}]})
    return patrol_config(mission).rephoto


def _mode_config(mode: str, site: str, config: RephotoBenchConfig) -> tuple[Any, str] | None:
    """(RephotoConfig, method) for a flying mode (the patrol's, with the mode's controller, flow method
    and capture), or None when it needs a checkpoint not given."""
    if mode in CHECKPOINT_MODES:
        ckpt = config.checkpoints.get(CHECKPOINT_MODES[mode])
        if ckpt is None:
            return None
        method, checkpoint = "kadfp", ckpt
    elif "kadfp" in config.checkpoints:
        method, checkpoint = "kadfp", config.checkpoints["kadfp"]
    else:
        method, checkpoint = config.method, None
    rc = patrol_rephoto_config(site)
    rc = replace(rc, method=method, checkpoint=checkpoint,
                 controller="6dof" if mode in ("6dof", "capture") else "interleaved",
                 interleaved=replace(rc.interleaved, interleave=mode != "no_interleave"),
                 capture=replace(rc.capture, enabled=mode == "capture"))
    return rc, method


def _save(rgb: np.ndarray, path: Path) -> str:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path, quality=92)
    return str(path)


def _reference_e_kpa(align: Any, target_rgb: np.ndarray, final_rgb: np.ndarray | None) -> float:
    """The final photo's E_kpa by the reference method; NaN without a photo or key flow."""
    if final_rgb is None:
        return math.nan
    try:
        res = align(target_rgb, final_rgb)
    except RephotoError:
        return math.nan
    return float(res.e_kpa) if len(res.keyflow) else math.nan


class _TrueScore:
    """The true E_kpa (``groundtruth.keypoint_alignment_error``) of photos against one site's targets: their
    SIFT keypoints (the detector the key flow uses), the true poses, the site's geometry. The loop's own
    reading plays no part in it."""

    def __init__(self, site: Any) -> None:
        from rephoto.sim.lighting import get_lighting
        from rephoto.sim.render import Renderer

        self._renderer = Renderer(site, get_lighting("noon"))  # depth only: the lighting does not matter
        self._keypoints: dict[int, np.ndarray] = {}

    def __call__(self, target: _Target, K_target: Intrinsics, pose: Pose, K: Intrinsics) -> float:
        from rephoto.sim.groundtruth import keypoint_alignment_error
        from rephoto.stage2.keypoints import detect_keypoints

        if target.trial not in self._keypoints:
            self._keypoints[target.trial] = detect_keypoints(target.rgb)
        e, _n = keypoint_alignment_error(self._renderer, target.true_pose, K_target, pose, K,
                                         self._keypoints[target.trial])
        return e

    def close(self) -> None:
        self._renderer.close()


def _last_finite(values: Sequence[float]) -> float:
    for v in reversed(values):
        if math.isfinite(v):
            return float(v)
    return math.nan


# ---- one site ------------------------------------------------------------------------------------


@dataclass
class _Target:
    trial: int
    viewpoint: str
    lighting: str
    rgb: np.ndarray
    true_pose: Pose
    map_pose: Pose
    image_path: str


def _cached_map(site_work: Path, key: str) -> tuple[Path, dict[str, Pose]] | None:
    from rephoto.sim.truth import pose_from_json
    from rephoto.stage1 import mapstore

    record = site_work / "map_shots.json"
    try:
        d = json.loads(record.read_text())
        if d.get("key") != key:
            return None
        version = mapstore.resolve(site_work / "map")
    except (OSError, ValueError, RephotoError):
        return None
    logger.info("bench rephoto: reusing the map in %s", version)
    return version, {n: pose_from_json(v) for n, v in d["truth"].items()}


def _store_map(site_work: Path, key: str, truth: dict[str, Pose]) -> None:
    from rephoto.sim.truth import pose_to_json

    (site_work / "map_shots.json").write_text(json.dumps({"key": key, "truth": {n: pose_to_json(p)
                                                                              for n, p in truth.items()}}))


def _shooter(site: str, lighting: str, seed: int) -> PosedCamera:
    """The posed camera with a start-up timeout that survives a loaded machine, and one retry."""
    return PosedCamera(site, lighting, seed, start_timeout_s=400.0, start_attempts=2, capture_timeout_s=300.0)


def _shoot_targets(shooter: PosedCamera, site: Any, idx: list[int], viewpoints: Sequence[str], lighting: str,
                   loc: Any, K: Intrinsics, out_dir: Path) -> list[_Target]:
    out = []
    for i in idx:
        vp_name = viewpoints[i % len(viewpoints)]
        rgb, true_pose = shooter.shoot(site.viewpoints[vp_name].camera_pose())
        try:
            map_pose = loc.localize(rgb, K).pose
        except LocalizationFailed as e:
            logger.warning("bench rephoto %s: target %d did not register: %s", site.name, i, e)
            continue
        path = _save(rgb, out_dir / "images" / site.name / f"{i:02d}_target.jpg")
        out.append(_Target(i, vp_name, lighting, rgb, true_pose, map_pose, path))
    return out


@dataclass
class SiteSetup:
    """One site made ready to fly: its map, the localizer, the target photos registered in it."""

    site: Any
    version: Path
    preset: Any
    loc: Any
    K: Intrinsics
    targets: list[_Target]
    tris: np.ndarray
    survey_cfg: Any
    rng: np.random.Generator


def prepare_site(site_name: str, work: Path, out_dir: Path, config: RephotoBenchConfig) -> SiteSetup:
    """The map (reused from ``work`` when an earlier run built it with the same settings) and the target
    photos, one per trial, under the target lightings."""
    from rephoto.bench.localize_sim import _align
    from rephoto.sim.sites import get_site
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer
    from rephoto.stage1.survey import site_triangles

    site = get_site(site_name)
    rng = np.random.default_rng(config.seed + sum(map(ord, site_name)))
    viewpoints = config.viewpoints.get(site_name) or tuple(sorted(site.viewpoints))[:1]
    survey_cfg = _survey_config(viewpoints)
    by_lighting: dict[str, list[int]] = {}
    for i in range(config.trials.get(site_name, 1)):
        by_lighting.setdefault(config.target_lightings[i % len(config.target_lightings)], []).append(i)
    t0 = time.monotonic()
    # the map stills (and the target photos under the map's lighting) from one camera
    shooter = _shooter(site_name, config.map_lighting, config.seed)
    try:
        K = shooter.K
        version, truth = _site_map(shooter, site, survey_cfg, work / site_name, config)
        preset = LOCALIZE_PRESETS.get("fast", next(iter(LOCALIZE_PRESETS.values())))
        loc = Localizer(version, preset)
        _sim, align_rms = _align(loc, truth)  # (logged: a bad map explains bad trials)
        logger.info("bench rephoto %s: map of %d images in %.0f s, alignment %.1f cm", site_name, len(truth),
                    time.monotonic() - t0, align_rms * 100)
        targets = _shoot_targets(shooter, site, by_lighting.pop(config.map_lighting, []), viewpoints,
                                 config.map_lighting, loc, K, out_dir)
    finally:
        shooter.close()
    for lighting, idx in by_lighting.items():  # target photos under the other lightings
        shooter = _shooter(site_name, lighting, config.seed + 11)
        try:
            targets += _shoot_targets(shooter, site, idx, viewpoints, lighting, loc, K, out_dir)
        finally:
            shooter.close()
    targets.sort(key=lambda t: t.trial)
    return SiteSetup(site, version, preset, loc, K, targets, site_triangles(site), survey_cfg, rng)


def _site_map(shooter: PosedCamera, site: Any, survey_cfg: Any, site_work: Path,
              config: RephotoBenchConfig) -> tuple[Path, dict[str, Pose]]:
    """(map version, true pose of each map image): built, or reused when its key matches."""
    from rephoto.bench.localize_sim import _thin
    from rephoto.stage1.features import FeatureConfig
    from rephoto.stage1.mapping import MapConfig, QualityGate, build_map
    from rephoto.stage1.survey import plan_waypoints

    key = repr((survey_cfg.viewpoints, config.map_lighting, config.max_map_images, config.seed, shooter.K))
    cached = _cached_map(site_work, key)
    if cached is not None:
        return cached
    plan = _thin(plan_waypoints(site, survey_cfg), config.max_map_images)
    images = site_work / "images"
    images.mkdir(parents=True, exist_ok=True)
    truth = {}
    for k, wp in enumerate(plan):
        rgb, pose = shooter.shoot(wp.camera_pose())
        _save(rgb, images / f"{k:04d}.jpg")
        truth[f"{k:04d}.jpg"] = pose
    version = build_map(images, site_work / "map",
                        MapConfig(intrinsics=shooter.K, features=FeatureConfig(max_num_features=2048, first_octave=0),
                                  gate=replace(QualityGate(), min_registered_ratio=0.5)))
    _store_map(site_work, key, truth)
    return version, truth


def bench_site(site_name: str, work: Path, out_dir: Path, config: RephotoBenchConfig) -> list[dict[str, Any]]:
    """All trials of one site: one dict per (trial, mode)."""
    t0 = time.monotonic()
    s = prepare_site(site_name, work, out_dir, config)
    lightings = config.current_lightings.get(site_name, ("dusk",))
    rows: list[dict[str, Any]] = []
    calib = None
    with _flight_localizer(s.version, s.preset, s.loc) as floc:
        if config.calibration_conditions not in (None, config.conditions) and s.targets:
            calib = _calibration_flight(s.site, lightings[0], s.targets[0].viewpoint, floc, s.version, s.K, s.tris,
                                        s.survey_cfg, s.rng, config)
        for k, lighting in enumerate(lightings):
            mine = [t for j, t in enumerate(s.targets) if j % len(lightings) == k]
            if not mine:
                continue
            r, calib = _fly_trials(s.site, lighting, mine, floc, s.version, s.K, calib, s.tris, s.survey_cfg, s.rng,
                                   out_dir, config)
            rows += r
    logger.info("bench rephoto %s: %d rows in %.0f s", site_name, len(rows), time.monotonic() - t0)
    return rows


def _flight_localizer(version: Path, preset: Any, loc: Any) -> Any:
    """In flight the localizer runs in a worker process when there is one (the client's threads keep
    their heartbeat while SIFT holds the GIL); else the in-process one."""
    from contextlib import nullcontext

    try:
        from rephoto.stage1.localize_worker import LocalizerProcess
    except ImportError:
        return nullcontext(loc)
    return LocalizerProcess(version, preset)


def _fly_trials(site: Any, lighting: str, targets: list[_Target], loc: Any, version: Path, K: Intrinsics,
                calib: Any, tris: np.ndarray, survey_cfg: Any, rng: np.random.Generator, out_dir: Path,
                config: RephotoBenchConfig) -> tuple[list[dict[str, Any]], Any]:
    from rephoto.rephotograph import RephotoConfig, TargetSpec, make_aligner, rephotograph

    modes = [m for m in config.modes if m != "stage1"] or ["full"]
    plans = {m: _mode_config(m, site.name, config) for m in modes}
    aligners = {m: make_aligner(p[0]) for m, p in plans.items() if p is not None}
    reference = make_aligner(RephotoConfig(method=config.reference_method))
    rows: list[dict[str, Any]] = []
    score = _TrueScore(site)
    with contextlib.closing(score), _airborne(site.name, lighting, config, config.conditions) as (drone, truth, info):
        firmware = firmware_version(drone)
        recorded = run_settings(config, vehicle_seed(config, site.name, lighting, config.conditions))
        watch = _live_video(drone, info, config)
        shots: list[tuple[np.ndarray, int]] = []
        source = _still_source(drone, shots)


        if calib is None:
            calib = _calibrate(drone, truth, source, site, targets[0].viewpoint, rng, config, survey_cfg, tris,
                               loc, K, version)
        for tg in targets:
            start = _start_pose(site, tg.viewpoint, rng, config, survey_cfg, tris)
            spec = TargetSpec(tg.viewpoint, tg.rgb, tg.map_pose)
            stage1_row: dict[str, Any] | None = None
            for mode in modes:
                base = {"site": site.name, "mode": mode, "trial": tg.trial, "viewpoint": tg.viewpoint,
                        "lighting_target": tg.lighting, "lighting_current": lighting, "target_image": tg.image_path}
                plan = plans[mode]
                if plan is None:
                    rows.append({**base, "skipped": True,
                                 "reason": f"needs --checkpoint {CHECKPOINT_MODES[mode]}=PATH"})
                    continue
                rc, method = plan
                _place(drone, truth, start, config)
                handover: dict[str, Any] = {}
                t_veh0 = drone.telemetry().time_s

                def at_handover(coarse: Any, _h: dict[str, Any] = handover, _t0: float = t_veh0) -> None:
                    _h["pose"] = truth.camera_pose()
                    _h["flight_s"] = drone.telemetry().time_s - _t0
                    _h["coarse"] = coarse

                shots.clear()
                live = watch if mode == "capture" else None
                res = rephotograph(drone, source, loc, calib, spec, K, rc, aligner=aligners[mode],
                                   on_stage1=at_handover, capture=source, live=live)
                final_true, final_K = kept_photo_truth(shots, res, truth, K)
                d, a = geometry.pose_error(final_true, tg.true_pose)
                e_true = score(tg, K, final_true, final_K)
                e1_true = score(tg, K, handover["pose"], K) if "pose" in handover else math.nan
                e_final = res.e_kpa_final if math.isfinite(res.e_kpa_final) else _last_finite(res.e_kpa_history)
                final_path = ""
                if res.final_image is not None:
                    final_path = _save(res.final_image, out_dir / "images" / site.name / f"{tg.trial:02d}_{mode}.jpg")
                # the reference's reading; a mode that flew on the reference method has it already
                e_ref = (res.e_kpa_final if method == config.reference_method and res.final_image is not None
                         else _reference_e_kpa(reference, tg.rgb, res.final_image))
                rows.append({**base, "e_kpa_stage1": res.e_kpa_stage1, "e_kpa_final": e_final, "e_kpa_ref": e_ref,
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
                             "firmware": firmware, "video": config.video, **recorded})
                logger.info("bench rephoto %s/%d %s: %s, E_kpa %.2f -> %.2f, %.1f cm %.2f°, %d it", site.name,
                            tg.trial, mode, res.reason, res.e_kpa_stage1, e_final, d * 100, math.degrees(a),
                            res.iterations)
                if stage1_row is None and "pose" in handover and (mode == "full" or "full" not in modes):
                    d1, a1 = geometry.pose_error(handover["pose"], tg.true_pose)
                    coarse = handover["coarse"]
                    theta = rc.interleaved.theta
                    stage1_row = {**base, "mode": "stage1", "e_kpa_stage1": res.e_kpa_stage1,
                                  "e_kpa_final": res.e_kpa_stage1, "e_kpa_true": e1_true,
                                  "success_true": bool(e1_true < theta),
                                  "e_kpa_ref": res.e_kpa_stage1 if method == config.reference_method else math.nan,
                                  "success": bool(math.isfinite(res.e_kpa_stage1) and res.e_kpa_stage1 < theta),
                                  "reason": coarse.reason, "pos_err_m": d1, "rot_err_deg": math.degrees(a1),
                                  "iterations": coarse.iterations, "flight_s": handover["flight_s"],
                                  "compute_s_per_iter": coarse.elapsed_s / max(coarse.iterations, 1),
                                  "method": "sfm", "controller": "pid", "final_image": "",
                                  "conditions": config.conditions, "autopilot": config.autopilot,
                                  "firmware": firmware, "note": f"scored at the handover of the {mode} flight",
                                  **recorded}
            if "stage1" in config.modes and stage1_row is not None:
                rows.append(stage1_row)
    return rows, calib


def run_settings(config: RephotoBenchConfig, seed: int) -> dict[str, Any]:
    """What changes the world of a row besides its mode, recorded in it (the commit is added by ``run``)."""
    return {"calibration_conditions": config.calibration_conditions or config.conditions, "bench_seed": config.seed,
            "vehicle_seed": seed, "speedup": config.speedup}


def _place(drone: Any, truth: Any, start: tuple[np.ndarray, float, float], config: RephotoBenchConfig,
           settle_s: float = 0.3) -> None:
    """Put the drone at a trial's start: teleported on our vehicle (set-up, not flight), flown there in
    GUIDED on the firmware (by its own estimate, as a patrol arrives from transit)."""
    p, yaw, pitch = start
    if config.autopilot == "ardupilot":
        drone.goto_ned(np.asarray(p, float), yaw, timeout_s=60.0, tolerance_m=0.1)
        drone.set_gimbal_pitch(pitch, wait=True, timeout_s=10.0)
    else:
        truth.teleport(p, yaw, pitch)
    drone.hover()
    time.sleep(settle_s)


def _live_video(drone: Any, info: Any, config: RephotoBenchConfig) -> Any:
    """() -> a stamped stream for capture on alignment: the announced RTP stream (one clock estimate for the
    flight) or the MJPEG one; None without a stream."""
    from rephoto.drone.camera import stamped_stream

    if config.video == "mjpeg":
        return (lambda: stamped_stream(info.stream)) if info.stream else None
    from rephoto.drone import video

    uri = drone.video_stream_uri()
    if not video.is_video_uri(uri):
        raise ConfigError(f"bench rephoto --video rtp: the camera announces {uri!r}, not an RTP or RTSP stream")
    clock, sync = video.vehicle_clock(drone), video.ClockSync()
    return lambda: video.stamped_stream(uri, clock=clock, sync=sync)


def firmware_version(drone: Any) -> str:
    """The flight code's version from AUTOPILOT_VERSION (major.minor.patch and its type), '' without one."""
    from rephoto.errors import LinkError

    try:
        m = drone.request_message("AUTOPILOT_VERSION", 3.0)
    except (LinkError, AttributeError):
        return ""
    v = int(m.flight_sw_version)
    kind = {0: "-dev", 64: "-alpha", 128: "-beta", 192: "-rc", 255: ""}.get(v & 0xFF, f"-type{v & 0xFF}")
    commit = bytes(m.flight_custom_version).rstrip(b"\0").decode("ascii", "replace")
    return f"{v >> 24}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}{kind}" + (f" ({commit})" if commit else "")


def vehicle_seed(config: RephotoBenchConfig, site: str, lighting: str, conditions: str) -> int:
    """The seed of one vehicle process: its own for each site, lighting and conditions (the noise of one
    flight is no rerun of another's), from the bench seed; recorded in every row it flies."""
    return config.seed + 5 + zlib.crc32(f"{site}/{lighting}/{conditions}".encode()) % 100_000


@contextlib.contextmanager
def _airborne(site: str, lighting: str, config: RephotoBenchConfig, conditions: str) -> Iterator[tuple[Any, Any, Any]]:
    """A vehicle process under ``conditions``, connected, armed and hovering: (drone, truth, ready info)."""
    from rephoto.drone.client import Drone
    from rephoto.sim.serve import ServeConfig, vehicle_process
    from rephoto.sim.truth import TruthClient

    seed = vehicle_seed(config, site, lighting, conditions)
    rtp = ""
    if config.video == "rtp":
        from rephoto.bench.video import port_pair

        rtp = f"udp://127.0.0.1:{port_pair()}"
    serve = ServeConfig(site=site, lighting=lighting, mavlink="udpin:127.0.0.1:0", speedup=config.speedup,
                        seed=seed, conditions=conditions, flight_stack=config.autopilot, instance=None,
                        camera_rtp=rtp)
    with vehicle_process(serve, timeout_s=180) as (_proc, info), Drone.connect(info.connect, timeout_s=30) as drone:
        drone.wait_ready(90.0)
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(config.takeoff_m, wait=True, timeout_s=60)
        yield drone, TruthClient(info.truth), info
        drone.land()


def kept_photo_truth(shots: list[tuple[np.ndarray, int]], res: Any, truth: Any,
                     K: Intrinsics) -> tuple[Pose, Intrinsics]:
    """Where the kept photo was truly taken (its still's true pose and intrinsics), else where the drone is."""
    index = next((i for rgb, i in shots if rgb is res.final_image), None)
    return truth.still_truth(index) if index is not None else (truth.camera_pose(), K)


def _still_source(drone: Any, shots: list[tuple[np.ndarray, int]]) -> Any:
    """Stills over MAVLink, each recorded in ``shots`` with its index (for its true pose)."""
    from rephoto.drone.camera import fetch_still

    def source() -> np.ndarray:
        url = drone.capture_still(timeout_s=30.0)
        rgb = fetch_still(url, timeout_s=30.0)
        shots.append((rgb, int(url.rstrip("/").rsplit("/", 1)[-1].split(".")[0])))
        return rgb

    return source


def _calibration_flight(site: Any, lighting: str, viewpoint: str, loc: Any, version: Path, K: Intrinsics,
                        tris: np.ndarray, survey_cfg: Any, rng: np.random.Generator, config: RephotoBenchConfig) -> Any:
    """The drone-frame calibration flown under ``config.calibration_conditions`` (calm air, as a user
    calibrates once and reuses the calibration), for flights under other conditions."""
    with _airborne(site.name, lighting, config, config.calibration_conditions or config.conditions) as (
            drone, truth, _info):
        return _calibrate(drone, truth, _still_source(drone, []), site, viewpoint, rng, config, survey_cfg, tris,
                          loc, K, version)


def _calibrate(drone: Any, truth: Any, source: Any, site: Any, viewpoint: str, rng: np.random.Generator,
               config: RephotoBenchConfig, survey_cfg: Any, tris: np.ndarray, loc: Any, K: Intrinsics,
               version: Path) -> Any:
    """The calibration flight from a start near ``viewpoint`` with room for its moves on the site plan (so no
    probe against the map's points, as a simulator site's map build flies it)."""
    from rephoto.stage1.calibrate_flight import CalibrationFlightConfig, calibrate_in_flight

    _place(drone, truth, _start_pose(site, viewpoint, rng, config, survey_cfg, tris, True), config, settle_s=0.5)
    calib = calibrate_in_flight(drone, loc, K, version, camera_source=source,
                                config=CalibrationFlightConfig(room_probe_m=None))
    logger.info("bench rephoto %s: calibration s=%.3f, residual %.1f cm", site.name, calib.s, calib.residual_m * 100)
    return calib


# ---- tables --------------------------------------------------------------------------------------


def _median(values: Sequence[float]) -> float:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.median(v)) if v else math.nan


def _mean(values: Sequence[float]) -> float:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else math.nan


def summarize(trials: Sequence[dict[str, Any]], site: str | None, mode: str) -> dict[str, Any]:
    """One table row over the trials of ``site`` (None: all sites) and ``mode``."""
    rows = [t for t in trials if t["mode"] == mode and (site is None or t["site"] == site)]
    flown = [t for t in rows if not t.get("skipped")]
    out: dict[str, Any] = {"autopilot": _flown_by(rows), "conditions": rows[0].get("conditions", "") if rows else "",
                           "site": site or "all", "mode": mode, "trials": len(flown)}
    if not flown:
        out["note"] = rows[0]["reason"] if rows else "not run"
        return out
    out.update(
        mean_e_kpa_true=_mean([t.get("e_kpa_true", math.nan) for t in flown]),
        median_e_kpa_true=_median([t.get("e_kpa_true", math.nan) for t in flown]),
        success_true_pct=100.0 * sum(bool(t.get("success_true")) for t in flown) / len(flown),
        mean_e_kpa=_mean([t["e_kpa_final"] for t in flown]),
        median_e_kpa=_median([t["e_kpa_final"] for t in flown]),
        mean_e_kpa_ref=_mean([t.get("e_kpa_ref", math.nan) for t in flown]),
        success_pct=100.0 * sum(bool(t["success"]) for t in flown) / len(flown),
        median_pos_cm=100.0 * _median([t["pos_err_m"] for t in flown]),
        median_rot_deg=_median([t["rot_err_deg"] for t in flown]),
        median_iterations=_median([t["iterations"] for t in flown]),
        median_frames=_median([t.get("frames_evaluated", math.nan) for t in flown]),
        median_to_capture_s=_median([t.get("time_to_capture_s", math.nan) for t in flown]),
        median_flight_s=_median([t["flight_s"] for t in flown]),
        compute_s_per_iter=_median([t["compute_s_per_iter"] for t in flown]),
        method=",".join(sorted({str(t["method"]) for t in flown})),
        controller=",".join(sorted({str(t["controller"]) for t in flown})),
        note="at the Stage 1 handover of the same flight" if mode == "stage1" else "",
    )
    return out


def _flown_by(rows: Sequence[dict[str, Any]]) -> str:
    """Who flew the rows: "rephoto", or the firmware's name and version."""
    names = sorted({f"ArduCopter {r.get('firmware') or 'SITL'}" if r.get("autopilot") == "ardupilot"
                    else "rephoto" for r in rows if not r.get("skipped")})
    return ", ".join(names)


def tables(trials: Sequence[dict[str, Any]], sites: Sequence[str], modes: Sequence[str]) -> dict[str, list[dict]]:
    """Table I (stage1 vs full per site), Table II (every mode per site and over all sites)."""
    table1 = [summarize(trials, s, m) for s in sites for m in ("stage1", "full") if m in modes]
    table2 = [summarize(trials, s, m) for m in modes for s in (*sites, None) if m != "stage1"]
    return {"table1": table1, "table2": table2}


TARGETS = {
    "calm": "targets (calm): the default controller ≤ 1.0 px indoor, ≤ 1.5 px outdoor",
    "paper": "targets (paper): full ≤ the paper's 4.72 / 9.43 / 9.62 px; the default controller ≤ 2 px indoor, "
             "≤ 3 px outdoor, ≥ 95% success, median ≤ 3 cm and ≤ 0.3°, median ≤ 30 s from the handover to capture",
    "windy": "targets (windy): ≥ 90% success and ≤ 4 px, or a clean abort with the reason",
    "gnss": "targets (gnss): none of its own; compare with calm and paper",
}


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
                  + f"\n{targets}. Total {total:.0f} s.\n")
    if json_out is not None:
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2, default=_json_default))
    return result


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
