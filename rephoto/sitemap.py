"""A mission's patrol map: survey -> SfM -> drone-frame calibration flight -> target photos registered.

One stage in the hloc sense: ``update_map(mission, root)`` writes one artifact (a map version under
``<root>/sites/<site>/map``), returns it as a ``SiteMap`` and skips the work when the current map is
fresh. Layout under the data root (``REPHOTO_DATA``, default ``data/``)::

    sites/<kind>-<site>/targets/<id>-<hash>.png   simulator target photos ("the earlier photo")
    sites/<kind>-<site>/map/                      mapstore root: CURRENT, versions/vNNNN/
    sites/<kind>-<site>/work/                     a build in progress (removed afterwards)
    sites/<kind>-<site>/health.json               what the last patrol measured (localized ratio)

A version is usable by a patrol when it holds ``calibration.json``, ``targets.json`` and
``sitemap.json`` (the hash of the inputs it was built from and where the calibration was flown).
A simulator build happens in a candidate map root beside ``map/`` and is adopted (atomic switch of
CURRENT) only after the survey, SfM, quality gate, target registration and calibration flight all
passed, so a failed build never replaces the last good map.

The map is stale when there is none, when its inputs (site, lighting of the target photos, survey,
features, the targets' viewpoints) changed, when it is older than ``map_policy.max_age_h`` or when
the last patrol localized fewer than ``map_policy.min_localized_ratio`` of the targets. New or changed
target photos alone are registered into the current version (no rebuild).

The site is reached only through its World (``rephoto.world``): the target photos, the site plan
(simulator: survey, calibration spot and transit are planned on it), and the vehicle for the survey
and the calibration flight. Real sites use the mission's map folder (``rephoto map build``, whole,
known or self-calibrated camera), register the target photos of any camera into it, and fly the
calibration where the drone hovers, behind the mission's limits, when it is missing or stale by
``map_policy`` (its age, or the last patrol's localized ratio).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError, InputFileError, LocalizationFailed
from rephoto.geometry import Intrinsics, Pose
from rephoto.locks import exclusive_lock
from rephoto.mission import Mission, RealSite
from rephoto.stage1 import mapstore
from rephoto.stage1.calibrate_flight import CalibrationFlightConfig
from rephoto.stage1.calibration import CALIBRATION_FILE, DroneFrameCalibration, load_calibration
from rephoto.stage1.calibration_plan import CalibrationPlan, CalibrationPlanConfig
from rephoto.stage1.features import FeatureConfig
from rephoto.stage1.survey import SURVEY_PRESETS, SurveyConfig
from rephoto.world import SitePlan, VehicleRequest, world_for

logger = logging.getLogger(__name__)

ENV_DATA = "REPHOTO_DATA"
SITEMAP_FILE = "sitemap.json"
TARGETS_FILE = "targets.json"
HEALTH_FILE = "health.json"
_SLUG = re.compile(r"[^A-Za-z0-9_.-]+")


def data_root(root: str | Path | None = None) -> Path:
    """The runtime data folder: ``root``, else ``$REPHOTO_DATA``, else ``data/``."""
    return Path(root if root is not None else os.environ.get(ENV_DATA) or "data")


def site_dir(mission: Mission, root: str | Path | None = None) -> Path:
    return data_root(root) / "sites" / _SLUG.sub("-", f"{mission.site.kind}-{mission.site.name}")


def map_root(mission: Mission, root: str | Path | None = None) -> Path:
    if isinstance(mission.site, RealSite):
        return mission.site.map_dir
    return site_dir(mission, root) / "map"


@dataclass(frozen=True)
class SiteMapConfig:
    """How a simulator site's patrol map is built (small and quick by default: a few minutes)."""

    # 4 lateral × 2 heights × 2 stand-offs around each target's viewpoint
    survey: SurveyConfig = field(default_factory=lambda: replace(SURVEY_PRESETS["tiny"], max_viewpoints=None))
    features: FeatureConfig = field(default_factory=lambda: FeatureConfig(max_num_features=2048, first_octave=0))
    min_points: int = 200
    localize_preset: str = "fast"
    calibration: CalibrationFlightConfig = field(default_factory=CalibrationFlightConfig)
    calibration_plan: CalibrationPlanConfig = field(default_factory=CalibrationPlanConfig)  # real sites
    takeoff_alt_m: float = 1.5
    vehicle_timeout_s: float = 180.0
    connect_timeout_s: float = 30.0
    goto_timeout_s: float = 60.0
    lock_timeout_s: float = 1800.0  # wait this long for another build of the same site
    sim_gcs_failsafe_s: float = 20.0  # the calibration vehicle's GCS failsafe (see PatrolConfig)
    transit_fence_margin_m: float = 0.45  # the vehicle itself stops 0.5 m inside the fence
    transit_clearance_m: float = 0.35
    seed: int = 0

    def __post_init__(self) -> None:
        if self.min_points < 10 or self.takeoff_alt_m <= 0 or self.lock_timeout_s <= 0:
            raise ConfigError(f"SiteMapConfig: min_points ≥ 10, takeoff_alt_m > 0, lock_timeout_s > 0; got "
                              f"{self.min_points}, {self.takeoff_alt_m}, {self.lock_timeout_s}")


@dataclass(frozen=True)
class TargetEntry:
    """A target as a map knows it: its photo and its registered pose (world→camera, map frame)."""

    id: str
    photo: Path
    pose: Pose
    photo_sha: str
    K: Intrinsics | None = None  # the photo's own camera where it is not the map's (another size or focal)


@dataclass(frozen=True)
class SiteMap:
    """A usable patrol map: version folder, camera, calibration, where the calibration was flown
    (``anchor``: vehicle NED position, yaw, gimbal pitch; None when unknown) and the targets."""

    version: Path
    K: Intrinsics
    calibration: DroneFrameCalibration
    anchor: dict[str, Any] | None
    targets: dict[str, TargetEntry]
    info: dict[str, Any]

    def calibration_summary(self) -> dict[str, Any] | None:
        """Where the calibration was flown, its moves and residual, for the patrol record and report;
        None when unknown (a map calibrated before this was recorded)."""
        a = self.anchor
        if not a or "moves" not in a:
            return None
        return {"planned": "plan" in a, "position_ned": [float(x) for x in a["position_ned"]],
                "yaw_deg": math.degrees(float(a["yaw"])), "residual_m": float(a.get("residual_m", math.nan)),
                "max_residual_m": float(a.get("max_residual_m", a.get("residual_m", math.nan))),
                "moves": [{"name": m["name"], "length_m": float(np.linalg.norm(m["frd_m"]))} for m in a["moves"]],
                **({"photo": a["plan"]["photo"]} if "plan" in a else {})}

    def localizer(self, preset: str = "fast") -> Any:
        """A Localizer on this version (the worker-process variant where one exists)."""
        return make_localizer(self.version, preset)

    def target_ned(self, target_id: str) -> tuple[np.ndarray, float, float] | None:
        """The target's vehicle position (local NED), yaw and gimbal pitch, through the calibration and
        its anchor; None without an anchor. Used to fly to a target before Stage 1 takes over."""
        if self.anchor is None:
            return None
        from rephoto.stage1.coarse import drone_state

        st = drone_state(self.calibration, self.targets[target_id].pose)
        yaw0 = float(self.anchor["yaw"])
        p = np.asarray(self.anchor["position_ned"], float) + geometry.frd_to_ned(
            np.array([st["x"], st["y"], st["z"]]), yaw0)
        return p, float(geometry.wrap_angle(yaw0 + st["yaw"])), float(st["pitch"])


@dataclass(frozen=True)
class MapStatus:
    fresh: bool
    reason: str
    version: Path | None


# ---- small helpers -------------------------------------------------------------------------------


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _json_hash(obj: Any) -> str:
    return _sha(json.dumps(obj, sort_keys=True, default=str).encode())[:16]


def _file_lock(path: Path, timeout_s: float, what: str) -> contextlib.AbstractContextManager:
    def busy(_f: object) -> ConfigError:
        return ConfigError(f"{what}: still locked by another process after {timeout_s:g} s ({path})")

    return exclusive_lock(path, timeout_s, busy, poll_s=0.2)


def survey_viewpoints(mission: Mission) -> tuple[str, ...]:
    """The site-plan viewpoints of the mission's simulator targets, in mission order."""
    return tuple(dict.fromkeys(t.viewpoint_name for t in mission.targets if t.viewpoint_name is not None))


# ---- target photos -------------------------------------------------------------------------------


def target_photos(mission: Mission, root: str | Path | None = None) -> dict[str, Path]:
    """Each target's photo, from the site's World: the mission's file, or (simulator) a still rendered
    at the target's viewpoint, cached under the site's data folder."""
    return world_for(mission).target_photos(site_dir(mission, root) / "targets")


# ---- status --------------------------------------------------------------------------------------


def map_inputs(mission: Mission, config: SiteMapConfig) -> dict[str, Any]:
    """What a map is built from (a simulator map's cache key hashes this)."""
    inputs = world_for(mission).map_inputs()
    if isinstance(mission.site, RealSite):
        return inputs
    survey = {k: v for k, v in asdict(config.survey).items() if k not in ("speedup", "vehicle_timeout_s")}
    return {**inputs, "survey": survey, "features": asdict(config.features), "min_points": config.min_points,
            "min_registered_ratio": mission.map_policy.min_registered_ratio, "seed": config.seed}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputFileError(f"{path}: unreadable JSON ({e})") from None


def map_status(mission: Mission, root: str | Path | None = None, config: SiteMapConfig | None = None) -> MapStatus:
    """Whether the mission's current map can be used as it is, and why not.

    Simulator maps are rebuilt when stale; on a real site the map is the user's, and what goes stale
    (``map_policy``) is its drone-frame calibration, which is then flown again.
    """
    config = config or SiteMapConfig()
    mroot = map_root(mission, root)
    try:
        version = mapstore.resolve(mroot)
    except InputFileError:
        return MapStatus(False, f"no map in {mroot}", None)
    sm = version / SITEMAP_FILE
    if not sm.is_file() or not (version / CALIBRATION_FILE).is_file():
        what = "no drone-frame calibration" if isinstance(mission.site, RealSite) else "not built for a patrol"
        return MapStatus(False, f"map {version.name}: {what} (no {SITEMAP_FILE} or {CALIBRATION_FILE})", version)
    info = _read_json(sm)
    if not isinstance(mission.site, RealSite) and info.get("key") != _json_hash(map_inputs(mission, config)):
        return MapStatus(False, "the map's inputs changed (site, lighting, viewpoints or settings)", version)
    return _policy_status(mission, root, version, info)


def _policy_status(mission: Mission, root: str | Path | None, version: Path, info: dict[str, Any]) -> MapStatus:
    """``map_policy``: the map (its calibration, on a real site) is stale when older than ``max_age_h``
    or when the last patrol localized fewer than ``min_localized_ratio`` of the targets."""
    policy = mission.map_policy
    age_h = (time.time() - float(info.get("built_unix", 0))) / 3600.0
    if age_h > policy.max_age_h:
        return MapStatus(False, f"map is {age_h:.1f} h old (max_age_h {policy.max_age_h:g})", version)
    health = site_dir(mission, root) / HEALTH_FILE
    if health.is_file():
        h = _read_json(health)
        if h.get("version") == version.name and h.get("localized_ratio", 1.0) < policy.min_localized_ratio:
            return MapStatus(False, f"the last patrol localized {h['localized_ratio']:.0%} of the targets "
                                    f"(min_localized_ratio {policy.min_localized_ratio:.0%})", version)
    return MapStatus(True, f"map {version.name} is fresh ({age_h:.1f} h old)", version)


def record_health(mission: Mission, version: Path, localized_ratio: float, root: str | Path | None = None) -> None:
    """A patrol reports how many targets Stage 1 localized; a low ratio makes the map stale."""
    path = site_dir(mission, root) / HEALTH_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    mapstore.write_json(path, {"version": Path(version).name, "localized_ratio": float(localized_ratio),
                               "recorded_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})


# ---- loading -------------------------------------------------------------------------------------


def load_site_map(mission: Mission, root: str | Path | None = None) -> SiteMap:
    """The current map of the mission, with every target registered (InputFileError otherwise)."""
    version = mapstore.resolve(map_root(mission, root))
    K = _intrinsics_of(version)
    calib = load_calibration(version)
    tpath = version / TARGETS_FILE
    known = _read_json(tpath) if tpath.is_file() else {}
    targets = {}
    missing = []
    for t in mission.targets:
        e = known.get(t.id)
        if e is None or "R" not in e:
            missing.append(t.id)
            continue
        targets[t.id] = TargetEntry(t.id, Path(e["image"]), Pose(np.array(e["R"]), np.array(e["t"])),
                                    e.get("photo_sha", ""), _photo_camera(e))
    if missing:
        raise InputFileError(f"{version}: targets not registered in the map: {', '.join(missing)} "
                             "(run: rephoto map update --mission M)")
    info = _read_json(version / SITEMAP_FILE) if (version / SITEMAP_FILE).is_file() else {}
    return SiteMap(version, K, calib, info.get("anchor"), targets, info)


def _photo_camera(entry: dict[str, Any]) -> Intrinsics | None:
    """A target photo's own pinhole camera when it was not taken with the map's: its size and the focal
    length its registration estimated (principal point at the centre). None: the map camera's."""
    w, h = entry.get("width"), entry.get("height")
    if entry.get("camera_source") != "estimated" or w is None or not math.isfinite(entry.get("focal_px", math.nan)):
        return None
    f = float(entry["focal_px"])
    return Intrinsics(f, f, (int(w) - 1) / 2.0, (int(h) - 1) / 2.0, int(w), int(h))


def _register_targets(version: Path, photos: dict[str, Path], localizer: Any,
                      min_ratio: float) -> tuple[int, list[str]]:
    """Localize the target photos whose entry is missing or whose photo changed; write targets.json.

    ``localizer``: a Localizer, or a () -> Localizer made only when a photo needs registering.
    Returns (how many are registered now, the ids that did not localize). Raises LocalizationFailed
    when fewer than ``min_ratio`` of all targets are registered.
    """
    from rephoto.stage1.features import read_image_rgb

    path = version / TARGETS_FILE
    known = _read_json(path) if path.is_file() else {}
    failed = []
    changed = False
    for tid, photo in photos.items():
        sha = _sha(Path(photo).read_bytes())
        if known.get(tid, {}).get("photo_sha") == sha:
            continue
        rgb = read_image_rgb(Path(photo))
        if not hasattr(localizer, "localize"):
            localizer = localizer()
        try:
            res = localizer.localize(rgb, None)  # the map's camera (with its distortion), else an estimated one
        except LocalizationFailed as e:
            logger.warning("target %s: photo %s does not localize in %s: %s", tid, photo, version.name, e)
            failed.append(tid)
            known.pop(tid, None)
            changed = True
            continue
        known[tid] = {**res.to_json(), "image": str(photo), "photo_sha": sha, "width": int(rgb.shape[1]),
                      "height": int(rgb.shape[0])}
        changed = True
    if changed:
        mapstore.write_json(path, known)
    n_ok = sum(1 for tid in photos if tid in known)
    if n_ok < min_ratio * len(photos) or n_ok == 0:
        which = ", ".join(f"{tid} ({photos[tid]})" for tid in failed)
        raise LocalizationFailed(f"map {version}: only {n_ok} of {len(photos)} target photos localize "
                                 f"(failed: {which}); min_localized_ratio {min_ratio:.0%}")
    return n_ok, failed


# ---- building ------------------------------------------------------------------------------------


def _calibration_spot(plan: SitePlan, viewpoints: tuple[str, ...],
                      config: SiteMapConfig) -> tuple[np.ndarray, float, float]:
    """A hover spot near a target viewpoint with room for the +1 m right / up / forward moves."""
    from rephoto.stage1.survey import positions_ok, site_triangles

    tris = site_triangles(plan)
    d = config.calibration.step_m
    for name in viewpoints:
        vp = plan.viewpoints[name]
        c = np.asarray(vp.position_ned, float)
        for back in (0.0, 0.5, 1.0, 1.5):
            for side in (0.0, -0.5, 0.5):
                p = c + geometry.frd_to_ned(np.array([-back, side, 0.0]), vp.yaw)
                moves = [p + geometry.frd_to_ned(np.array(m, float), vp.yaw) for m in ([0, d, 0], [0, 0, -d],
                                                                                     [d, 0, 0])]
                if np.all(positions_ok(np.array([p, *moves]), plan, tris, config.survey)):
                    return p, vp.yaw, vp.gimbal_pitch
    raise ConfigError(f"no spot near the targets' viewpoints has room for the calibration moves ({d:g} m)")


def fly_calibration(drone: Any, localizer: Any, K: Intrinsics, version: Path, config: SiteMapConfig,
                    spot: tuple[np.ndarray, float, float] | None, route: Any = None,
                    plan: CalibrationPlan | None = None) -> dict[str, Any]:
    """Fly to ``spot`` (None: where it hovers) or to ``plan``'s spot, fly the four calibration shots
    (``plan``'s moves, else the paper's) and save them into ``version``. Returns the anchor (vehicle NED
    position, yaw, gimbal pitch at the original shot), with the plan, the moves and the residual."""
    from rephoto.stage1.calibrate_flight import MOVES, calibrate_in_flight
    from rephoto.stage1.coarse import still_source

    if plan is not None:
        spot = (np.asarray(plan.spot_ned, float), plan.yaw, plan.gimbal_pitch)
    if spot is not None:
        p, yaw, pitch = spot
        for q in route(drone.telemetry().position_ned, p) if route is not None else [p]:
            drone.goto_ned(np.asarray(q), yaw, timeout_s=config.goto_timeout_s)
        drone.set_gimbal_pitch(pitch, wait=True, timeout_s=10.0)
    tel = drone.telemetry()
    anchor = {"position_ned": [float(x) for x in tel.position_ned], "yaw": float(tel.yaw),
              "gimbal_pitch": float(tel.gimbal_pitch)}
    moves = plan.moves if plan is not None else None
    flight = replace(config.calibration, room_probe_m=None) if plan is not None else config.calibration
    calib = calibrate_in_flight(drone, localizer, K, version, camera_source=still_source(drone),
                                config=flight, moves=moves)
    anchor["residual_m"] = calib.residual_m
    anchor["max_residual_m"] = calib.max_residual_m
    anchor["moves"] = [{"name": n, "frd_m": list(v)} for n, v in
                       (moves or [(n, tuple(config.calibration.step_m * x for x in u)) for n, u in MOVES])]
    if plan is not None:
        anchor["plan"] = plan.to_json()
    return anchor


def plan_route(plan: SitePlan, config: SiteMapConfig) -> Any:
    """(a, b) -> points to fly through on a site with a plan: the straight leg or a climb-over, else through
    one of the plan's viewpoints or above home. Transit keeps a smaller margin than the survey (a target
    may sit closer to a wall than survey shots do; the vehicle's own fence still holds)."""
    from rephoto.stage1.survey import transit_route

    cfg = replace(config.survey, fence_margin_m=config.transit_fence_margin_m, clearance_m=config.transit_clearance_m)
    home = np.asarray(plan.home_ned, float) + np.array([0.0, 0.0, -config.takeoff_alt_m])
    hubs = [np.asarray(v.position_ned, float) for v in plan.viewpoints.values()] + [home]

    def route(a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
        a, b = np.asarray(a, float), np.asarray(b, float)
        pts = transit_route(a, b, plan, cfg)
        if pts is not None:
            return pts
        for hub in sorted(hubs, key=lambda h: float(np.linalg.norm(h - a) + np.linalg.norm(h - b))):
            first = transit_route(a, hub, plan, cfg)
            second = transit_route(hub, b, plan, cfg) if first is not None else None
            if second is not None:
                return [*first, *second]
        raise ConfigError(f"no clear flight path from {np.round(a, 2).tolist()} to {np.round(b, 2).tolist()}")

    return route


def _calibration_flight(mission: Mission, request: VehicleRequest, localizer: Any, K: Intrinsics, version: Path,
                        config: SiteMapConfig, spot: tuple[np.ndarray, float, float] | None,
                        route: Any = None, mapped: tuple[Any, Any] | None = None) -> dict[str, Any]:
    """Take off from the world's vehicle, fly the calibration behind the mission's limits, land.

    ``mapped`` (a real site's map view and NED frame, ``calibration_plan.map_frame``): the spot and moves
    are planned from the map once the drone's position is known, before it takes off."""
    from rephoto.drone.client import Drone
    from rephoto.flightsafety import guard, land, take_off
    from rephoto.stage1.calibration_plan import plan_calibration

    world = world_for(mission)
    timeout = mission.link.timeout_s if isinstance(mission.site, RealSite) else config.connect_timeout_s
    with world.vehicle(request) as endpoint, Drone.connect(endpoint.url, timeout_s=timeout) as link:
        drone = guard(link, mission)
        plan = None
        if mapped is not None:
            hover = np.asarray(drone.telemetry().position_ned, float) - np.array([0.0, 0.0, config.takeoff_alt_m])
            plan = plan_calibration(*mapped, mission, hover, config.calibration_plan)
        try:
            take_off(drone, mission, config.takeoff_alt_m, config.goto_timeout_s)
            return fly_calibration(drone, localizer, K, version, config, spot, route, plan)
        finally:
            land(drone, config.goto_timeout_s)


def _build_sim(mission: Mission, root: Path | None, config: SiteMapConfig, photos: dict[str, Path]) -> Path:
    """Survey, SfM, target registration and calibration flight into a candidate; adopt it when all pass."""
    from rephoto.stage1.mapping import MapConfig, QualityGate, build_map
    from rephoto.stage1.survey import read_camera_json, survey

    t0 = time.monotonic()
    world = world_for(mission)
    plan = world.plan()
    viewpoints = survey_viewpoints(mission)
    inputs = map_inputs(mission, config)
    work = site_dir(mission, root) / "work" / f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{os.getpid()}"
    work.mkdir(parents=True)
    try:
        scfg = replace(config.survey, viewpoints=viewpoints, max_viewpoints=None, seed=config.seed,
                       takeoff_alt_m=config.takeoff_alt_m)
        logger.info("map %s: surveying %d viewpoints", mission.site.name, len(viewpoints))
        out = survey(world, work / "survey", scfg)
        K = read_camera_json(out / "camera.json")
        gate = replace(QualityGate(), min_registered_ratio=mission.map_policy.min_registered_ratio,
                       min_points=config.min_points)
        t_survey = time.monotonic() - t0
        version = build_map(out / "images", work / "candidate",
                            MapConfig(intrinsics=K, features=config.features, gate=gate, seed=config.seed))
        t_sfm = time.monotonic() - t0 - t_survey
        loc = _localizer_for(version, config)
        n_ok, failed = _register_targets(version, photos, loc, mission.map_policy.min_localized_ratio)
        spot = _calibration_spot(plan, viewpoints, config)
        request = VehicleRequest("calibration", timeout_s=config.vehicle_timeout_s,
                                 gcs_failsafe_s=config.sim_gcs_failsafe_s, seed=config.seed + 3)
        with contextlib.closing(make_localizer(version, config.localize_preset)) as flying_loc:
            # the spot was chosen with room on the site plan: no probe against the map's points
            planned = replace(config, calibration=replace(config.calibration, room_probe_m=None))
            anchor = _calibration_flight(mission, request, flying_loc, K, version, planned, spot,
                                         plan_route(plan, config))
        _write_sitemap(version, mission, anchor, key=_json_hash(inputs), inputs=inputs, targets_registered=n_ok,
                       targets_failed=failed, timings_s={"survey": t_survey, "sfm": t_sfm,
                                                         "total": time.monotonic() - t0})
        dest = mapstore.adopt(map_root(mission, root), version)
        logger.info("map %s: %s built in %.0f s (survey %.0f s, SfM %.0f s)", mission.site.name, dest.name,
                    time.monotonic() - t0, t_survey, t_sfm)
        return dest
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _write_sitemap(version: Path, mission: Mission, anchor: dict[str, Any], **info: Any) -> None:
    mapstore.write_json(version / SITEMAP_FILE, {
        **info, "mission": mission.name, "anchor": anchor,
        "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "built_unix": time.time()})


def update_map(mission: Mission, root: str | Path | None = None, config: SiteMapConfig | None = None,
               *, force: bool = False) -> SiteMap:
    """Make the mission's map current and return it (skips the build when the map is fresh).

    Simulator sites: rebuild when stale (see the module doc). Real sites: the map folder must hold a
    whole map (``rephoto map build``); the calibration is flown over ``mission.link`` where the drone
    hovers when there is none, or when ``map_policy`` finds it stale (``force``: always).
    Target photos are registered into the current version when new or changed.
    """
    config = config or SiteMapConfig()
    sdir = site_dir(mission, root)
    with _file_lock(sdir / ".map.lock", config.lock_timeout_s, f"map of {mission.site.name}"):
        status = map_status(mission, root, config)
        photos = target_photos(mission, root)
        if isinstance(mission.site, RealSite):
            return _update_real(mission, status, photos, config, root, force)
        if force or not status.fresh:
            logger.info("map %s: building (%s)", mission.site.name, "forced" if force else status.reason)
            _build_sim(mission, Path(root) if root is not None else None, config, photos)
        else:
            logger.info("map %s: %s", mission.site.name, status.reason)
            version = mapstore.resolve(map_root(mission, root))
            _register_targets(version, photos, lambda: _localizer_for(version, config),
                              mission.map_policy.min_localized_ratio)
        return load_site_map(mission, root)


def _intrinsics_of(version: Path) -> Intrinsics:
    """The map camera's pinhole intrinsics (known at build time, or self-calibrated)."""
    from rephoto.stage1.mapping import map_camera

    return map_camera(version).intrinsics


def _localizer_for(version: Path, config: SiteMapConfig) -> Any:
    """The localizer that registers target photos: a photo from another camera gets its focal estimated."""
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer

    return Localizer(version, replace(LOCALIZE_PRESETS[config.localize_preset], other_camera="estimate"))


def make_localizer(version: Path, preset: str = "fast") -> Any:
    """A localizer for flying: in a worker process where ``stage1.localize_worker`` exists (pycolmap then
    cannot starve the drone client's heartbeat thread), else in-process. Close it with ``.close()``."""
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer

    if preset not in LOCALIZE_PRESETS:
        raise ConfigError(f"unknown localize preset {preset!r}; known: {sorted(LOCALIZE_PRESETS)}")
    try:
        from rephoto.stage1.localize_worker import LocalizerProcess
    except ImportError:
        return Localizer(version, LOCALIZE_PRESETS[preset])
    return LocalizerProcess(version, LOCALIZE_PRESETS[preset], call_timeout_s=120.0)


def _update_real(mission: Mission, status: MapStatus, photos: dict[str, Path], config: SiteMapConfig,
                 root: str | Path | None, force: bool) -> SiteMap:
    """Register the target photos into the user's map; fly the calibration where the drone hovers when
    it is missing or stale. The map itself is the user's (``rephoto map build``), never rebuilt here."""
    from rephoto.realworld import check_map_folder

    version = check_map_folder(mission.site.map_dir, "site.map_dir")
    K = _intrinsics_of(version)
    _register_targets(version, photos, lambda: _localizer_for(version, config),
                      mission.map_policy.min_localized_ratio)
    if force or not status.fresh:
        from rephoto.stage1.calibration_plan import map_frame, plan_calibration

        mapped = map_frame(version, config.calibration_plan)
        if mapped is not None:  # refused here, before anything connects, when the map offers no spot
            plan_calibration(*mapped, mission, None, config.calibration_plan)
        logger.info("map %s: flying the drone-frame calibration over %s (%s)", version, mission.link.mavlink,
                    "forced" if force else status.reason)
        request = VehicleRequest("calibration", timeout_s=mission.link.timeout_s)
        with contextlib.closing(make_localizer(version, config.localize_preset)) as loc:
            anchor = _calibration_flight(mission, request, loc, K, version, config, None, mapped=mapped)
        _write_sitemap(version, mission, anchor, inputs=map_inputs(mission, config))
    return load_site_map(mission, root)


def calibrate_map(mission: Mission, root: str | Path | None = None, config: SiteMapConfig | None = None) -> SiteMap:
    """Fly the drone-frame calibration now and store it with the current map (``rephoto map calibrate``):
    calibrate once in good light, and patrols reuse it under ``map_policy``. A real site plans the spot
    from its map; a simulator site needs its map built (``rephoto map update``)."""
    config = config or SiteMapConfig()
    with _file_lock(site_dir(mission, root) / ".map.lock", config.lock_timeout_s, f"map of {mission.site.name}"):
        photos = target_photos(mission, root)
        if isinstance(mission.site, RealSite):
            return _update_real(mission, map_status(mission, root, config), photos, config, root, True)
        version = mapstore.resolve(map_root(mission, root))
        if not (version / SITEMAP_FILE).is_file():
            raise InputFileError(f"{version}: not a patrol map yet; build it with: rephoto map update --mission M")
        plan = world_for(mission).plan()
        spot = _calibration_spot(plan, survey_viewpoints(mission), config)
        request = VehicleRequest("calibration", timeout_s=config.vehicle_timeout_s,
                                 gcs_failsafe_s=config.sim_gcs_failsafe_s, seed=config.seed + 3)
        with contextlib.closing(make_localizer(version, config.localize_preset)) as loc:
            anchor = _calibration_flight(mission, request, loc, _intrinsics_of(version), version,
                                         replace(config, calibration=replace(config.calibration, room_probe_m=None)),
                                         spot, plan_route(plan, config))
        info = {k: v for k, v in _read_json(version / SITEMAP_FILE).items()
                if k not in ("anchor", "mission", "built_utc", "built_unix")}
        _write_sitemap(version, mission, anchor, **info)
        return load_site_map(mission, root)
