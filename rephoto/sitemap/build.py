"""Making a mission's map current: the target photos from its World, a simulator build (survey, SfM,
registration, calibration flight, adopted only when all pass), a real site's registration and
calibration, and ``calibrate_map``."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

from rephoto.errors import InputFileError
from rephoto.mission import Mission, RealSite
from rephoto.sitemap.flight import _calibration_flight, _calibration_spot, plan_route
from rephoto.sitemap.store import (
    SITEMAP_FILE,
    MapStatus,
    SiteMap,
    SiteMapConfig,
    _file_lock,
    _intrinsics_of,
    _json_hash,
    _localizer_for,
    _read_json,
    _register_targets,
    _write_sitemap,
    load_site_map,
    make_localizer,
    map_inputs,
    map_root,
    map_status,
    site_dir,
    survey_viewpoints,
)
from rephoto.stage1 import mapstore
from rephoto.world import VehicleRequest, world_for

logger = logging.getLogger(__name__)


def target_photos(mission: Mission, root: str | Path | None = None) -> dict[str, Path]:
    """Each target's photo, from the site's World: the mission's file, or (simulator) a still rendered
    at the target's viewpoint, cached under the site's data folder."""
    return world_for(mission).target_photos(site_dir(mission, root) / "targets")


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
