"""``rephoto bench localize --sim``: Stage 1 localization and Stage-1-only rephotography in the simulator.

Per site:

1. **Map.** The survey plan (``stage1.survey.plan_waypoints``) is shot under the map lighting by the
   simulator's camera service in-process (the same renderer, auto-exposure, sensor noise and JPEG as
   the vehicle's stills) at the planned survey poses: the MAVLink flight itself is skipped for speed,
   and each still's true pose comes from the camera's truth record. ``build_map`` makes the SfM map.
2. **Alignment** (scoring only): the SfM frame is mapped to the simulator's NED world by a similarity
   (``geometry.umeyama``) on the map images' camera centres against their true centres.
3. **Queries.** Random camera poses near the site's viewpoints (offset laterally, in height and
   backwards by fractions of the subject distance, aimed at the subject with a heading/pitch jitter)
   are shot under every query lighting and localized; camera-centre error (cm) and rotation error
   (degrees) against the truth, fraction localized and seconds per query are reported per lighting.
   Night is its own line; "changed" pools the non-map lightings except night.
4. **Stage-1-only rephotography** (``flights`` > 0): a vehicle process under a changed lighting,
   the drone flown over MAVLink near a viewpoint, the four-shot drone-frame calibration, a target
   photo from the viewpoint localized as the target pose, then ``fly_coarse`` from an offset start.
   Scored with the truth channel: final position / orientation error to the viewpoint and the
   median pixel displacement of the target's map points between the target and the final camera.
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
import time
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.bench.common import write_results
from rephoto.errors import ConfigError, LocalizationFailed, RephotoError, check_fields
from rephoto.geometry import Intrinsics, Pose, Similarity
from rephoto.sim.posed_camera import PosedCamera
from rephoto.stage1.features import FeatureConfig
from rephoto.stage1.localize import LOCALIZE_PRESETS, LocalizeConfig, Localizer
from rephoto.stage1.mapping import MapConfig, QualityGate, build_map
from rephoto.stage1.survey import (
    SURVEY_PRESETS,
    SurveyConfig,
    Waypoint,
    aim,
    plan_waypoints,
    positions_ok,
    site_triangles,
    subject_point,
)

logger = logging.getLogger(__name__)

COLUMNS = ("site", "lighting", "queries", "localized_pct", "median_cm", "p90_cm", "median_deg", "p90_deg",
           "s_per_query", "map_images", "map_registered", "map_viewpoints", "map_align_cm", "map_build_s", "note")
FLIGHT_COLUMNS = ("site", "viewpoint", "lighting", "success", "reason", "iterations", "final_cm", "final_deg",
                  "target_points_px", "calib_residual_cm", "flight_s")
SITES = ("indoor", "yard", "campus")
_SOURCES = {"render": "camera-service stills rendered in-process at the survey plan's poses (no MAVLink flight)",
            "survey": "survey flown over MAVLink (stage1.survey), true poses from the truth channel"}


@dataclass(frozen=True, kw_only=True)
class SimBenchConfig:
    """What ``bench localize --sim`` does per site: the map, the queries and the Stage-1-only flights."""

    map_lighting: str = "noon"
    # "render": the camera service shoots the survey plan in-process (fast); "survey": a real survey
    # flight over MAVLink (``stage1.survey.survey``), true poses from the truth channel
    map_source: str = "render"
    query_lightings: tuple[str, ...] = ("noon", "morning", "overcast", "dusk", "night")
    survey: SurveyConfig = field(default_factory=lambda: SURVEY_PRESETS["default"])
    max_map_images: int | None = None  # keep every k-th planned shot to stay under this
    # the map may fall apart into pieces between distant viewpoints: the largest is kept if it holds
    # this fraction of the images, and queries go only near the viewpoints it covers
    min_registered_ratio: float = 0.5
    queries_per_lighting: int = 40
    query_lateral_frac: float = 0.3
    query_height_frac: float = 0.2
    query_back_frac: tuple[float, float] = (0.0, 0.5)
    query_yaw_jitter: float = math.radians(4.0)
    query_pitch_jitter: float = math.radians(3.0)
    # SIFT from the first octave (no 2× upsampling), 2048 at most, and ~10 match pairs per image: on 2
    # CPU cores a 4096-feature, 20-pair map of 165 images took > 2 h to match on a loaded machine
    map_features: FeatureConfig = field(default_factory=lambda: FeatureConfig(max_num_features=2048, first_octave=0))
    map_sequential_overlap: int = 5
    map_retrieval_pairs: int = 5
    localize: LocalizeConfig = field(default_factory=lambda: LOCALIZE_PRESETS["default"])
    flights: int = 1  # Stage-1-only rephotography flights per site
    flight_lighting: str = "overcast"
    # pycolmap holds the GIL while it extracts SIFT, which delays the client's heartbeat thread: at a
    # high speedup that trips the vehicle's 5 s (vehicle time) GCS failsafe. Flights therefore localize
    # in a worker process (``flight_worker``); in-process, only real time is safe.
    flight_speedup: float = 1.0
    flight_worker: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        lo, hi = self.query_back_frac
        check_fields(self, {
            "max_map_images": self.max_map_images is None or self.max_map_images >= 1,
            "min_registered_ratio": 0.0 < self.min_registered_ratio <= 1.0,
            "queries_per_lighting": self.queries_per_lighting >= 0,
            "query_lateral_frac": self.query_lateral_frac >= 0.0, "query_height_frac": self.query_height_frac >= 0.0,
            "query_back_frac": 0.0 <= lo <= hi, "query_yaw_jitter": self.query_yaw_jitter >= 0.0,
            "query_pitch_jitter": self.query_pitch_jitter >= 0.0,
            "map_sequential_overlap": self.map_sequential_overlap >= 0,
            "map_retrieval_pairs": self.map_retrieval_pairs >= 0, "flights": self.flights >= 0,
            "flight_speedup": self.flight_speedup > 0.0})


QUICK = SimBenchConfig(
    survey=replace(SURVEY_PRESETS["default"], viewpoints=None, max_viewpoints=4),
    max_map_images=60,
    queries_per_lighting=20,
    localize=LOCALIZE_PRESETS["default"],
    flights=1,
)


# ---- shooting with the simulator's camera ------------------------------------------------------


_Shooter = PosedCamera  # (the name other benchmarks and tests import)


def _save_rgb(rgb: np.ndarray, path: Path) -> None:
    from PIL import Image

    Image.fromarray(rgb).save(path, quality=95)


# ---- poses -------------------------------------------------------------------------------------


def query_poses(site_name: str, n: int, config: SimBenchConfig, rng: np.random.Generator,
                viewpoints: Sequence[str] | None = None) -> list[tuple[str, Pose]]:
    """``n`` random (viewpoint name, camera pose) near the viewpoints, clear of the site's meshes."""
    from rephoto.sim.sites import get_site

    site = get_site(site_name)
    tris = site_triangles(site)
    names = list(viewpoints) if viewpoints else sorted(site.viewpoints)
    out: list[tuple[str, Pose]] = []
    for _ in range(50 * n):
        if len(out) == n:
            break
        name = names[int(rng.integers(len(names)))]
        vp = site.viewpoints[name]
        c = np.asarray(vp.position_ned, dtype=np.float64)
        target = subject_point(c, vp.camera_pose(), tris, config.survey)
        d = float(np.linalg.norm(target - c))
        right = np.array([-math.sin(vp.yaw), math.cos(vp.yaw), 0.0])
        fwd = np.array([math.cos(vp.yaw), math.sin(vp.yaw), 0.0])
        p = c + d * (rng.uniform(-1, 1) * config.query_lateral_frac * right
                     + rng.uniform(-1, 1) * config.query_height_frac * np.array([0.0, 0.0, -1.0])
                     - rng.uniform(*config.query_back_frac) * fwd)
        if not positions_ok(p, site, tris, config.survey)[0]:
            continue
        yaw, pitch = aim(p, target)
        yaw += rng.uniform(-1, 1) * config.query_yaw_jitter
        pitch += rng.uniform(-1, 1) * config.query_pitch_jitter
        out.append((name, geometry.camera_pose_from_vehicle(p, yaw, pitch)))
    return out


def thin_shots(plan: list[Waypoint], limit: int | None) -> list[Waypoint]:
    """The survey plan's shots (its capture waypoints), every k-th kept to stay within ``limit``."""
    shots = [w for w in plan if w.capture]
    if limit is None or len(shots) <= limit:
        return shots
    keep = np.unique(np.linspace(0, len(shots) - 1, limit).round().astype(int))
    return [shots[i] for i in keep]


def align_to_truth(loc: Localizer, truth: dict[str, Pose]) -> tuple[Similarity, float]:
    """Similarity SfM -> NED from the map images' centres, and its RMS residual (m)."""
    names = [n for n in loc.names if n in truth]
    sfm = np.array([-P[:3, :3].T @ P[:3, 3] for n, P in zip(loc.names, loc.poses, strict=True) if n in truth])
    ned = np.array([truth[n].center for n in names])
    sim = geometry.umeyama(sfm, ned)
    rms = float(np.sqrt(np.mean(np.sum((sim.apply(sfm) - ned) ** 2, axis=1))))
    return sim, rms


def _errors(est: Pose, true: Pose, sim: Similarity) -> tuple[float, float]:
    """(centre error m, rotation error rad) of a map-frame estimate against a NED truth."""
    return geometry.pose_error(sim.apply_pose(est), true)


def _summary(site: str, lighting: str, errs: list[tuple[float, float] | None], times: list[float],
             extra: dict[str, Any], note: str = "") -> dict[str, Any]:
    ok = np.array([e for e in errs if e is not None]).reshape(-1, 2)
    row: dict[str, Any] = {"site": site, "lighting": lighting, "queries": len(errs),
                           "localized_pct": 100.0 * len(ok) / max(len(errs), 1)}
    if len(ok):
        row.update(median_cm=float(np.median(ok[:, 0]) * 100), p90_cm=float(np.percentile(ok[:, 0], 90) * 100),
                   median_deg=float(np.degrees(np.median(ok[:, 1]))),
                   p90_deg=float(np.degrees(np.percentile(ok[:, 1], 90))))
    else:
        row.update(median_cm=math.nan, p90_cm=math.nan, median_deg=math.nan, p90_deg=math.nan)
    row["s_per_query"] = float(np.mean(times)) if times else math.nan
    row.update(extra)
    row["note"] = note
    return row


# ---- one site ------------------------------------------------------------------------------------


def _rendered(site: Any, work: Path, config: SimBenchConfig) -> tuple[Path, Intrinsics, dict[str, Pose], list]:
    plan = thin_shots(plan_waypoints(site, config.survey), config.max_map_images)
    images = work / site.name / "images"
    images.mkdir(parents=True, exist_ok=True)
    truth: dict[str, Pose] = {}
    shooter = _Shooter(site.name, config.map_lighting, config.seed)
    try:
        K = shooter.K
        for k, wp in enumerate(plan):
            rgb, pose = shooter.shoot(wp.camera_pose())
            name = f"{k:04d}.jpg"
            _save_rgb(rgb, images / name)
            truth[name] = pose
    finally:
        shooter.close()
    return images, K, truth, plan


def _surveyed(site_name: str, work: Path, config: SimBenchConfig) -> tuple[Path, Intrinsics, dict[str, Pose], list]:
    import json

    from rephoto.sim.simworld import SimWorld, truth_recorder
    from rephoto.sim.truth import pose_from_json
    from rephoto.stage1.survey import read_camera_json, survey

    out = work / site_name / "survey"
    poses: dict[str, Any] = {}
    survey(SimWorld.for_site(site_name, config.map_lighting), out, replace(config.survey, seed=config.seed),
           on_vehicle=truth_recorder(poses))
    (out / "truth.json").write_text(json.dumps(poses, indent=2))
    truth = {k: pose_from_json(v) for k, v in poses.items()}
    plan = [SimpleWaypoint(r["viewpoint"]) for r in json.loads((out / "survey.json").read_text())["images"]]
    return out / "images", read_camera_json(out / "camera.json"), truth, plan


@dataclass(frozen=True)
class SimpleWaypoint:
    """What the rest of the benchmark needs of a flown shot: its viewpoint."""

    viewpoint: str


def _map_key(config: SimBenchConfig) -> str:
    """What a site's map depends on: a cached map is reused only when this is unchanged."""
    return repr((config.map_lighting, config.map_source, config.survey, config.max_map_images,
                 config.min_registered_ratio, config.map_features, config.map_sequential_overlap,
                 config.map_retrieval_pairs, config.seed))


def _site_map(site: Any, work: Path, config: SimBenchConfig) -> tuple[Path, Intrinsics, dict[str, Pose], list[str],
                                                                      float]:
    """Shoot and build the site's map in ``work``, or reuse the one a previous run left there with the same
    map settings: (map version, intrinsics, map stills' true poses, each still's viewpoint, build seconds)."""
    import json

    from rephoto.sim.truth import pose_from_json, pose_to_json
    from rephoto.stage1 import mapstore

    record = work / site.name / "map_shots.json"
    map_root = work / site.name / "map"
    if record.is_file() and mapstore.current_name(map_root) is not None:
        d = json.loads(record.read_text())
        if d.get("key") == _map_key(config):
            logger.info("bench %s: reusing the map in %s", site.name, map_root)
            truth = {n: pose_from_json(v) for n, v in d["truth"].items()}
            return mapstore.resolve(map_root), Intrinsics(**d["K"]), truth, d["viewpoints"], d["build_s"]
    t0 = time.monotonic()
    if config.map_source == "survey":
        images, K, truth, plan = _surveyed(site.name, work, config)
    elif config.map_source == "render":
        images, K, truth, plan = _rendered(site, work, config)
    else:
        raise ConfigError(f"SimBenchConfig.map_source: 'render' or 'survey', got {config.map_source!r}")
    logger.info("bench %s: %d map stills in %.0f s", site.name, len(plan), time.monotonic() - t0)
    t0 = time.monotonic()
    gate = replace(QualityGate(), min_registered_ratio=config.min_registered_ratio)
    version = build_map(images, map_root, MapConfig(
        intrinsics=K, features=config.map_features, gate=gate, sequential_overlap=config.map_sequential_overlap,
        retrieval_pairs=config.map_retrieval_pairs))
    build_s = time.monotonic() - t0
    viewpoints = [w.viewpoint for w in plan]
    record.write_text(json.dumps({"key": _map_key(config), "K": asdict(K), "viewpoints": viewpoints,
                                  "build_s": build_s, "truth": {n: pose_to_json(p) for n, p in truth.items()}}))
    return version, K, truth, viewpoints, build_s


def bench_site(site_name: str, work: Path, config: SimBenchConfig) -> tuple[list[dict], list[dict]]:
    """Map, queries and flights for one site: (localization rows, flight rows)."""
    # (the map stills' true poses are used for the alignment only)
    from rephoto.sim.sites import get_site

    site = get_site(site_name)
    rng = np.random.default_rng(config.seed)
    version, K, truth, shot_vp, build_s = _site_map(site, work, config)
    loc = Localizer(version, config.localize)
    sim, align_rms = align_to_truth(loc, truth)
    map_info = {"map_images": len(shot_vp), "map_registered": len(loc.names), "map_align_cm": align_rms * 100,
                "map_build_s": build_s}
    logger.info("bench %s: map built in %.0f s, %d/%d registered, alignment %.1f cm", site_name, build_s,
                len(loc.names), len(shot_vp), align_rms * 100)
    # query only around viewpoints the map covers (most of their survey shots registered)
    registered = set(loc.names)
    viewpoints = sorted(v for v in set(shot_vp) & set(site.viewpoints) if sum(
        f"{k:04d}.jpg" in registered for k, sv in enumerate(shot_vp) if sv == v) >= 0.5 * shot_vp.count(v))
    map_info["map_viewpoints"] = f"{len(viewpoints)}/{len(set(shot_vp) & set(site.viewpoints))}"
    bad_map = align_rms > 0.10  # pieces joined wrongly (repeated structure): every error below is that
    queries = query_poses(site_name, config.queries_per_lighting, config, rng, viewpoints)
    rows: list[dict] = []
    pooled: list[tuple[float, float] | None] = []
    pooled_t: list[float] = []
    for lighting in config.query_lightings:
        errs: list[tuple[float, float] | None] = []
        times: list[float] = []
        shooter = _Shooter(site_name, lighting, config.seed + 1)
        try:
            for _vp, pose in queries:
                rgb, true_pose = shooter.shoot(pose)
                t = time.monotonic()
                try:
                    res = loc.localize(rgb, K)
                    errs.append(_errors(res.pose, true_pose, sim))
                except LocalizationFailed as e:
                    logger.debug("query failed: %s", e)
                    errs.append(None)
                times.append(time.monotonic() - t)
        finally:
            shooter.close()
        note = "map lighting" if lighting == config.map_lighting else ""
        if bad_map:
            note = (note + "; " if note else "") + f"map misaligned ({align_rms:.2f} m rms): SfM joined parts wrongly"
        rows.append(_summary(site_name, lighting, errs, times, map_info, note))
        logger.info("bench %s/%s: %s", site_name, lighting, rows[-1])
        if lighting not in (config.map_lighting, "night"):
            pooled += errs
            pooled_t += times
    if pooled:
        rows.append(_summary(site_name, "changed (no night)", pooled, pooled_t, map_info,
                             "target: ≥95% localized, ≤5 cm, ≤0.5°"))
    flights: list[dict] = []
    if config.flights > 0:
        from rephoto.stage1.localize_worker import LocalizerProcess

        # in flight the localizer runs in a worker process: the drone client's threads keep running
        with LocalizerProcess(version, config.localize) if config.flight_worker else nullcontext(loc) as fl:
            flights = [fly_one(site_name, version, fl, sim, K, viewpoints[i % len(viewpoints)], config, rng)
                       for i in range(config.flights)]
    return rows, flights


# ---- Stage-1-only rephotography ------------------------------------------------------------------


def _target_points_px(loc: Localizer, sim: Similarity, target: Pose, final: Pose, K: Intrinsics) -> float:
    """Median pixel displacement of the map points seen in the target view, target -> final camera."""
    pts = sim.apply(loc.points)
    uv_t, z_t = geometry.project(pts, target, K)
    inside = (z_t > 0.1) & (uv_t[:, 0] >= 0) & (uv_t[:, 0] < K.width) & (uv_t[:, 1] >= 0) & (uv_t[:, 1] < K.height)
    # (every map point in the target's frustum, occluded ones included: a slight overcount of far points)
    if not inside.any():
        return math.nan
    uv_f, z_f = geometry.project(pts[inside], final, K)
    d = np.linalg.norm(uv_f - uv_t[inside], axis=1)
    return float(np.median(d[z_f > 0.1])) if np.any(z_f > 0.1) else math.nan


def fly_one(site_name: str, version: Path, loc: Any, sim: Similarity, K: Intrinsics, viewpoint: str,
            config: SimBenchConfig, rng: np.random.Generator) -> dict[str, Any]:
    """One Stage-1-only rephotography flight over MAVLink; scored with the truth channel."""
    from rephoto.bench.flight import climb, sim_vehicle
    from rephoto.sim.serve import ServeConfig
    from rephoto.sim.sites import get_site
    from rephoto.stage1.calibrate_flight import calibrate_in_flight
    from rephoto.stage1.coarse import CoarseConfig, fly_coarse, still_source

    site = get_site(site_name)
    tris = site_triangles(site)
    vp = site.viewpoints[viewpoint]
    vp_pos = np.asarray(vp.position_ned, dtype=np.float64)
    row: dict[str, Any] = {"site": site_name, "viewpoint": viewpoint, "lighting": config.flight_lighting}
    # a start 0.5–0.9 m off the viewpoint, turned by up to 12°, with room for the calibration moves
    start = vp_pos
    for _ in range(200):
        off = rng.normal(size=3) * np.array([1.0, 1.0, 0.4])
        cand = vp_pos + off / np.linalg.norm(off) * rng.uniform(0.5, 0.9)
        yaw0 = vp.yaw + rng.uniform(-1, 1) * math.radians(12)
        moves = [cand + geometry.frd_to_ned(np.array(m, float), yaw0) for m in ([0, 1, 0], [0, 0, -1], [1, 0, 0])]
        if np.all(positions_ok(np.array([cand, *moves]), site, tris, config.survey)):
            start = cand
            break
    else:
        row.update(success=False, reason="no clear start near the viewpoint")
        return row
    t0 = time.monotonic()
    cfg = ServeConfig(site=site_name, lighting=config.flight_lighting, mavlink="udpin:127.0.0.1:0",
                      speedup=config.flight_speedup, seed=config.seed + 7)
    try:
        with sim_vehicle(cfg) as (drone, truth, _info):
            try:
                climb(drone, 1.5)
                source = still_source(drone)
                # the target photo, taken at the viewpoint (as the original inspection photo was)
                drone.goto_ned(vp_pos, vp.yaw, timeout_s=60)
                drone.set_gimbal_pitch(vp.gimbal_pitch)
                target_true = truth.camera_pose()
                target_map = loc.localize(source(), K).pose
                drone.goto_ned(start, yaw0, timeout_s=60)
                drone.set_gimbal_pitch(vp.gimbal_pitch + rng.uniform(-1, 1) * math.radians(5))
                calib = calibrate_in_flight(drone, loc, K, version, camera_source=source)
                res = fly_coarse(drone, source, loc, calib, target_map, K, CoarseConfig(budget_wall_s=240))
                final = truth.camera_pose()
                drone.land()
            except RephotoError as e:
                said = "; ".join(drone.statustexts()[-2:])
                raise type(e)(f"{e} [mode {drone.telemetry().mode}; vehicle said: {said}]") from e
    except RephotoError as e:
        row.update(success=False, reason=f"{type(e).__name__}: {e}", flight_s=time.monotonic() - t0)
        logger.warning("bench flight %s/%s failed: %s", site_name, viewpoint, row["reason"])
        return row
    dist, ang = geometry.pose_error(final, target_true)
    row.update(success=res.success, reason=res.reason, iterations=res.iterations, final_cm=dist * 100,
               final_deg=math.degrees(ang), target_points_px=_target_points_px(loc, sim, target_true, final, K),
               calib_residual_cm=calib.residual_m * 100, flight_s=time.monotonic() - t0)
    logger.info("bench flight %s/%s: %s", site_name, viewpoint, row)
    return row


# ---- entry point ---------------------------------------------------------------------------------


def run_sim(out_dir: Path, sites: Sequence[str] | None = None, *, quick: bool = False,
            config: SimBenchConfig | None = None, work_dir: Path | None = None) -> list[dict]:
    """Run the simulator half of ``bench localize``; write ``localize_sim.{json,md}`` into ``out_dir``.

    ``quick``: one site (indoor unless ``sites`` names one), ~60-image map, 20 queries per lighting,
    one flight. Returns the localization rows (flight rows are in the JSON's ``flights``).
    """
    config = config or (QUICK if quick else SimBenchConfig())
    sites = list(sites) if sites else (["indoor"] if quick else list(SITES))
    if quick:
        sites = sites[:1]
    tmp = Path(tempfile.mkdtemp(prefix="rephoto-bench-sim-")) if work_dir is None else Path(work_dir)
    rows: list[dict] = []
    flights: list[dict] = []
    t0 = time.monotonic()
    try:
        for s in sites:
            r, f = bench_site(s, tmp, config)
            rows += r
            flights += f
    finally:
        if work_dir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    command = "rephoto bench localize --sim" + (" --quick" if quick else "") + " --sites " + " ".join(sites)
    base = QUICK if quick else SimBenchConfig()
    if config.queries_per_lighting != base.queries_per_lighting:
        command += f" --queries {config.queries_per_lighting}"
    if config.flight_speedup != base.flight_speedup:
        command += f" --flight-speedup {config.flight_speedup:g}"
    for name, plan in SURVEY_PRESETS.items():
        if name != "default" and replace(plan, viewpoints=base.survey.viewpoints,
                                         max_viewpoints=base.survey.max_viewpoints) == config.survey:
            command += f" --survey {name}"
    write_results("localize_sim", command, rows, out_dir, columns=COLUMNS,
                  extra={"flights": flights, "total_s": time.monotonic() - t0,
                         "map_source": _SOURCES[config.map_source]})
    if flights:
        from rephoto.bench.common import markdown_table

        md = Path(out_dir) / "localize_sim.md"
        table = markdown_table(flights, FLIGHT_COLUMNS)
        md.write_text(md.read_text() + "\n#### Stage-1-only rephotography\n\n" + table)
    return rows
