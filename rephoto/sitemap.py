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
target photos alone are registered into the current version (no rebuild). Real sites use the map
folder of the mission (``rephoto map build``) and fly the calibration over the mission's link.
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
from rephoto.errors import CameraError, ConfigError, InputFileError, LocalizationFailed
from rephoto.geometry import Intrinsics, Pose
from rephoto.locks import exclusive_lock
from rephoto.mission import Mission, RealSite, SimConditions, Target
from rephoto.stage1 import mapstore
from rephoto.stage1.calibrate_flight import CalibrationFlightConfig
from rephoto.stage1.calibration import CALIBRATION_FILE, DroneFrameCalibration, load_calibration
from rephoto.stage1.features import FeatureConfig
from rephoto.stage1.survey import SURVEY_PRESETS, SurveyConfig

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


def _sim(mission: Mission) -> SimConditions:
    return mission.sim or SimConditions()


def _target_camera_pose(site: Any, t: Target) -> Pose:
    if t.viewpoint is not None:
        return site.viewpoints[t.viewpoint].camera_pose()
    assert t.sim_pose is not None
    p = t.sim_pose
    return geometry.camera_pose_from_vehicle(np.array([p.x, p.y, p.z]), math.radians(p.yaw_deg),
                                             math.radians(p.pitch_deg))


def _survey_site(mission: Mission) -> tuple[Any, tuple[str, ...]]:
    """The named site with the mission's sim_pose targets added as viewpoints; the survey's viewpoints."""
    from rephoto.sim.scene import Viewpoint
    from rephoto.sim.sites import get_site

    site = get_site(mission.site.name)
    extra = {}
    names = []
    for t in mission.targets:
        if t.viewpoint is not None:
            names.append(t.viewpoint)
        elif t.sim_pose is not None:
            p = t.sim_pose
            extra[f"target:{t.id}"] = Viewpoint(f"target:{t.id}", t.name, (p.x, p.y, p.z), math.radians(p.yaw_deg),
                                                math.radians(p.pitch_deg))
            names.append(f"target:{t.id}")
    if extra:
        site = replace(site, viewpoints={**site.viewpoints, **extra})
    return site, tuple(dict.fromkeys(names))


# ---- target photos -------------------------------------------------------------------------------


def target_photos(mission: Mission, root: str | Path | None = None, seed: int = 11) -> dict[str, Path]:
    """Each target's photo: the mission's file, or (simulator) a still rendered at the target's viewpoint
    under ``sim.target_lighting`` with no scene changes, cached under the site's data folder."""
    out: dict[str, Path] = {}
    todo: list[tuple[Target, Pose, Path]] = []
    sim = _sim(mission)
    for t in mission.targets:
        if t.photo is not None:
            if not t.photo.is_file():
                raise InputFileError(f"target {t.id!r}: target photo not found: {t.photo}")
            out[t.id] = t.photo
            continue
        from rephoto.sim.sites import get_site

        pose = _target_camera_pose(get_site(mission.site.name), t)
        key = _json_hash({"site": mission.site.name, "lighting": sim.target_lighting, "R": pose.R.round(9).tolist(),
                          "t": pose.t.round(9).tolist(), "seed": seed})
        path = site_dir(mission, root) / "targets" / f"{t.id}-{key[:10]}.png"
        out[t.id] = path
        if not path.is_file():
            todo.append((t, pose, path))
    if todo:
        _render_stills(mission.site.name, sim.target_lighting, todo, seed)
    return out


def _render_stills(site: str, lighting: str, todo: list[tuple[Target, Pose, Path]], seed: int) -> None:
    """Shoot stills with the simulator's camera (renderer, exposure, noise, JPEG) posed by hand."""
    import cv2

    from rephoto.sim.posed_camera import PosedCamera

    camera = PosedCamera(site, lighting, seed)
    try:
        for t, pose, path in todo:
            try:
                rgb, _ = camera.shoot(pose)
            except CameraError as e:
                raise InputFileError(f"target {t.id!r}: {e}") from e
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.tmp.png")
            cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            tmp.replace(path)
            logger.info("target photo %s: rendered at %s under %s", t.id, t.viewpoint or "its sim_pose", lighting)
    finally:
        camera.close()


# ---- status --------------------------------------------------------------------------------------


def map_inputs(mission: Mission, config: SiteMapConfig) -> dict[str, Any]:
    """What a simulator map is built from (its cache key hashes this)."""
    if isinstance(mission.site, RealSite):
        return {"site": "real", "map_dir": str(mission.site.map_dir)}
    site, viewpoints = _survey_site(mission)
    vps = {n: [list(site.viewpoints[n].position_ned), site.viewpoints[n].yaw, site.viewpoints[n].gimbal_pitch]
           for n in viewpoints}
    survey = {k: v for k, v in asdict(config.survey).items() if k not in ("speedup", "vehicle_timeout_s")}
    return {
        "site": mission.site.name,
        "lighting": _sim(mission).target_lighting,
        "viewpoints": vps,
        "survey": survey,
        "features": asdict(config.features),
        "min_points": config.min_points,
        "min_registered_ratio": mission.map_policy.min_registered_ratio,
        "seed": config.seed,
    }


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputFileError(f"{path}: unreadable JSON ({e})") from None


def map_status(mission: Mission, root: str | Path | None = None, config: SiteMapConfig | None = None) -> MapStatus:
    """Whether the mission's current map can be used as it is, and why not."""
    config = config or SiteMapConfig()
    mroot = map_root(mission, root)
    try:
        version = mapstore.resolve(mroot)
    except InputFileError:
        return MapStatus(False, f"no map in {mroot}", None)
    if isinstance(mission.site, RealSite):
        if not (version / CALIBRATION_FILE).is_file():
            return MapStatus(False, "no drone-frame calibration in the map", version)
        return MapStatus(True, "real-site map", version)
    sm = version / SITEMAP_FILE
    if not sm.is_file() or not (version / CALIBRATION_FILE).is_file():
        return MapStatus(False, f"map {version.name} was not built for a patrol (no {SITEMAP_FILE})", version)
    info = _read_json(sm)
    if info.get("key") != _json_hash(map_inputs(mission, config)):
        return MapStatus(False, "the map's inputs changed (site, lighting, viewpoints or settings)", version)
    age_h = (time.time() - float(info.get("built_unix", 0))) / 3600.0
    if age_h > mission.map_policy.max_age_h:
        return MapStatus(False, f"map is {age_h:.1f} h old (max_age_h {mission.map_policy.max_age_h:g})", version)
    health = site_dir(mission, root) / HEALTH_FILE
    if health.is_file():
        h = _read_json(health)
        if h.get("version") == version.name and h.get("localized_ratio", 1.0) < mission.map_policy.min_localized_ratio:
            return MapStatus(False, f"the last patrol localized {h['localized_ratio']:.0%} of the targets "
                                    f"(min_localized_ratio {mission.map_policy.min_localized_ratio:.0%})", version)
    return MapStatus(True, f"map {version.name} is fresh ({age_h:.1f} h old)", version)


def record_health(mission: Mission, version: Path, localized_ratio: float, root: str | Path | None = None) -> None:
    """A patrol reports how many targets Stage 1 localized; a low ratio makes the map stale."""
    if isinstance(mission.site, RealSite):
        return
    path = site_dir(mission, root) / HEALTH_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    mapstore.write_json(path, {"version": Path(version).name, "localized_ratio": float(localized_ratio),
                               "recorded_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})


# ---- loading -------------------------------------------------------------------------------------


def load_site_map(mission: Mission, root: str | Path | None = None) -> SiteMap:
    """The current map of the mission, with every target registered (InputFileError otherwise)."""
    from rephoto.stage1.mapping import load_config_intrinsics

    version = mapstore.resolve(map_root(mission, root))
    manifest = mapstore.read_manifest(version)
    K = load_config_intrinsics(manifest)
    if K is None:
        raise InputFileError(f"{version}: the map has no fixed camera intrinsics (build it with known intrinsics)")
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
                                    e.get("photo_sha", ""))
    if missing:
        raise InputFileError(f"{version}: targets not registered in the map: {', '.join(missing)} "
                             "(run: rephoto map update --mission M)")
    info = _read_json(version / SITEMAP_FILE) if (version / SITEMAP_FILE).is_file() else {}
    return SiteMap(version, K, calib, info.get("anchor"), targets, info)


def _register_targets(version: Path, photos: dict[str, Path], localizer: Any, K: Intrinsics,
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
            res = localizer.localize(rgb, K if (rgb.shape[1], rgb.shape[0]) == (K.width, K.height) else None)
        except LocalizationFailed as e:
            logger.warning("target %s: photo %s does not localize in %s: %s", tid, photo, version.name, e)
            failed.append(tid)
            known.pop(tid, None)
            changed = True
            continue
        known[tid] = {**res.to_json(), "image": str(photo), "photo_sha": sha}
        changed = True
    if changed:
        mapstore.write_json(path, known)
    n_ok = sum(1 for tid in photos if tid in known)
    if n_ok < min_ratio * len(photos) or n_ok == 0:
        raise LocalizationFailed(f"map {version}: only {n_ok} of {len(photos)} target photos localize "
                                 f"(failed: {', '.join(failed)}); min_localized_ratio {min_ratio:.0%}")
    return n_ok, failed


# ---- building ------------------------------------------------------------------------------------


def _calibration_spot(site: Any, viewpoints: tuple[str, ...], config: SiteMapConfig) -> tuple[np.ndarray, float, float]:
    """A hover spot near a target viewpoint with room for the +1 m right / up / forward moves."""
    from rephoto.stage1.survey import positions_ok, site_triangles

    tris = site_triangles(site)
    d = config.calibration.step_m
    for name in viewpoints:
        vp = site.viewpoints[name]
        c = np.asarray(vp.position_ned, float)
        for back in (0.0, 0.5, 1.0, 1.5):
            for side in (0.0, -0.5, 0.5):
                p = c + geometry.frd_to_ned(np.array([-back, side, 0.0]), vp.yaw)
                moves = [p + geometry.frd_to_ned(np.array(m, float), vp.yaw) for m in ([0, d, 0], [0, 0, -d],
                                                                                     [d, 0, 0])]
                if np.all(positions_ok(np.array([p, *moves]), site, tris, config.survey)):
                    return p, vp.yaw, vp.gimbal_pitch
    raise ConfigError(f"no spot near the targets' viewpoints has room for the calibration moves ({d:g} m)")


def fly_calibration(drone: Any, localizer: Any, K: Intrinsics, version: Path, config: SiteMapConfig,
                    spot: tuple[np.ndarray, float, float] | None, route: Any = None) -> dict[str, Any]:
    """Fly to ``spot`` (None: where it hovers), fly the four calibration shots and save them into
    ``version``. Returns the anchor (vehicle NED position, yaw, gimbal pitch at the original shot)."""
    from rephoto.stage1.calibrate_flight import calibrate_in_flight
    from rephoto.stage1.coarse import still_source

    if spot is not None:
        p, yaw, pitch = spot
        for q in route(drone.telemetry().position_ned, p) if route is not None else [p]:
            drone.goto_ned(np.asarray(q), yaw, timeout_s=config.goto_timeout_s)
        drone.set_gimbal_pitch(pitch, wait=True, timeout_s=10.0)
    tel = drone.telemetry()
    anchor = {"position_ned": [float(x) for x in tel.position_ned], "yaw": float(tel.yaw),
              "gimbal_pitch": float(tel.gimbal_pitch)}
    calib = calibrate_in_flight(drone, localizer, K, version, camera_source=still_source(drone),
                                config=config.calibration)
    anchor["residual_m"] = calib.residual_m
    return anchor


def _sim_route(site: Any, config: SiteMapConfig) -> Any:
    """(a, b) -> points to fly through on a simulator site: the straight leg or a climb-over, else through
    one of the site's viewpoints or above home. Transit keeps a smaller margin than the survey (a target
    may sit closer to a wall than survey shots do; the vehicle's own fence still holds)."""
    from rephoto.stage1.survey import transit_route

    cfg = replace(config.survey, fence_margin_m=config.transit_fence_margin_m, clearance_m=config.transit_clearance_m)
    home = np.asarray(site.home_ned, float) + np.array([0.0, 0.0, -config.takeoff_alt_m])
    hubs = [np.asarray(v.position_ned, float) for v in site.viewpoints.values()] + [home]

    def route(a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
        a, b = np.asarray(a, float), np.asarray(b, float)
        pts = transit_route(a, b, site, cfg)
        if pts is not None:
            return pts
        for hub in sorted(hubs, key=lambda h: float(np.linalg.norm(h - a) + np.linalg.norm(h - b))):
            first = transit_route(a, hub, site, cfg)
            second = transit_route(hub, b, site, cfg) if first is not None else None
            if second is not None:
                return [*first, *second]
        raise ConfigError(f"no clear flight path from {np.round(a, 2).tolist()} to {np.round(b, 2).tolist()}")

    return route


def _build_sim(mission: Mission, root: Path | None, config: SiteMapConfig, photos: dict[str, Path]) -> Path:
    """Survey, SfM, target registration and calibration flight into a candidate; adopt it when all pass."""
    from rephoto.drone.client import Drone
    from rephoto.sim.serve import ServeConfig, vehicle_process
    from rephoto.sim.vehicle import VehicleConfig
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer
    from rephoto.stage1.mapping import MapConfig, QualityGate, build_map
    from rephoto.stage1.survey import read_camera_json, survey

    t0 = time.monotonic()
    sim = _sim(mission)
    site, viewpoints = _survey_site(mission)
    inputs = map_inputs(mission, config)
    work = site_dir(mission, root) / "work" / f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{os.getpid()}"
    work.mkdir(parents=True)
    try:
        scfg = replace(config.survey, viewpoints=viewpoints, max_viewpoints=None, lighting=sim.target_lighting,
                       seed=config.seed, takeoff_alt_m=config.takeoff_alt_m)
        logger.info("map %s: surveying %d viewpoints under %s", mission.site.name, len(viewpoints), sim.target_lighting)
        out = survey(mission.site.name, work / "survey", scfg, site=site)
        K = read_camera_json(out / "camera.json")
        gate = replace(QualityGate(), min_registered_ratio=mission.map_policy.min_registered_ratio,
                       min_points=config.min_points)
        t_survey = time.monotonic() - t0
        version = build_map(out / "images", work / "candidate",
                            MapConfig(intrinsics=K, features=config.features, gate=gate, seed=config.seed))
        t_sfm = time.monotonic() - t0 - t_survey
        loc = Localizer(version, LOCALIZE_PRESETS[config.localize_preset])
        n_ok, failed = _register_targets(version, photos, loc, K, mission.map_policy.min_localized_ratio)
        spot = _calibration_spot(site, viewpoints, config)
        serve = ServeConfig(site=mission.site.name, lighting=sim.target_lighting, mavlink="udpin:127.0.0.1:0",
                            truth=False, seed=config.seed + 3,
                            vehicle=VehicleConfig(gcs_failsafe_timeout_s=config.sim_gcs_failsafe_s))
        with vehicle_process(serve, timeout_s=config.vehicle_timeout_s) as (_proc, info), \
                Drone.connect(info.connect, timeout_s=config.connect_timeout_s) as drone:
            drone.set_mode("GUIDED")
            drone.arm()
            drone.takeoff(config.takeoff_alt_m, wait=True, timeout_s=config.goto_timeout_s)
            with contextlib.closing(make_localizer(version, config.localize_preset)) as flying_loc:
                anchor = fly_calibration(drone, flying_loc, K, version, config, spot, _sim_route(site, config))
            with contextlib.suppress(Exception):
                drone.land(wait=False)
        mapstore.write_json(version / SITEMAP_FILE, {
            "key": _json_hash(inputs), "inputs": inputs, "mission": mission.name,
            "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "built_unix": time.time(),
            "anchor": anchor, "targets_registered": n_ok, "targets_failed": failed,
            "timings_s": {"survey": t_survey, "sfm": t_sfm, "total": time.monotonic() - t0},
        })
        dest = mapstore.adopt(map_root(mission, root), version)
        logger.info("map %s: %s built in %.0f s (survey %.0f s, SfM %.0f s)", mission.site.name, dest.name,
                    time.monotonic() - t0, t_survey, t_sfm)
        return dest
    finally:
        shutil.rmtree(work, ignore_errors=True)


def update_map(mission: Mission, root: str | Path | None = None, config: SiteMapConfig | None = None,
               *, force: bool = False) -> SiteMap:
    """Make the mission's map current and return it (skips the build when the map is fresh).

    Simulator sites: rebuild when stale (see the module doc). Real sites: the map folder must exist;
    a missing calibration is flown over ``mission.link`` where the drone hovers after take-off.
    Target photos are registered into the current version when new or changed.
    """
    config = config or SiteMapConfig()
    sdir = site_dir(mission, root)
    with _file_lock(sdir / ".map.lock", config.lock_timeout_s, f"map of {mission.site.name}"):
        status = map_status(mission, root, config)
        photos = target_photos(mission, root)
        if isinstance(mission.site, RealSite):
            return _update_real(mission, status, photos, config)
        if force or not status.fresh:
            logger.info("map %s: building (%s)", mission.site.name, "forced" if force else status.reason)
            _build_sim(mission, Path(root) if root is not None else None, config, photos)
        else:
            logger.info("map %s: %s", mission.site.name, status.reason)
            version = mapstore.resolve(map_root(mission, root))
            _register_targets(version, photos, lambda: _localizer_for(version, config), _intrinsics_of(version),
                              mission.map_policy.min_localized_ratio)
        return load_site_map(mission, root)


def _intrinsics_of(version: Path) -> Intrinsics:
    from rephoto.stage1.mapping import load_config_intrinsics

    K = load_config_intrinsics(mapstore.read_manifest(version))
    if K is None:
        raise InputFileError(f"{version}: the map has no fixed camera intrinsics")
    return K


def _localizer_for(version: Path, config: SiteMapConfig) -> Any:
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer

    return Localizer(version, LOCALIZE_PRESETS[config.localize_preset])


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


def _update_real(mission: Mission, status: MapStatus, photos: dict[str, Path], config: SiteMapConfig) -> SiteMap:
    if status.version is None:
        raise InputFileError(f"{status.reason}: build it first (rephoto map build --images DIR --out MAP)")
    version = status.version
    K = _intrinsics_of(version)
    loc = _localizer_for(version, config)
    _register_targets(version, photos, loc, K, mission.map_policy.min_localized_ratio)
    if not (version / CALIBRATION_FILE).is_file():
        from rephoto.drone.client import Drone

        logger.info("map %s: flying the drone-frame calibration over %s", version, mission.link.mavlink)
        with Drone.connect(mission.link.mavlink, timeout_s=mission.link.timeout_s) as drone:
            drone.set_mode("GUIDED")
            drone.arm()
            drone.takeoff(config.takeoff_alt_m, wait=True, timeout_s=config.goto_timeout_s)
            anchor = fly_calibration(drone, loc, K, version, config, None)
            drone.land(wait=True, timeout_s=120.0)
        mapstore.write_json(version / SITEMAP_FILE, {"anchor": anchor, "mission": mission.name,
                                                     "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                                     "built_unix": time.time()})
    return load_site_map(mission)
