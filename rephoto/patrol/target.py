"""One target of a patrol: the transit to its calibrated spot, ``rephotograph`` under its flight log, and
the change analysis of the final photo, as one TargetRecord for the archive."""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.archive import TargetRecord
from rephoto.change import align_and_compare
from rephoto.drone.failsafe import took_over
from rephoto.drone.limits import GuardedDrone
from rephoto.errors import CameraError, ConfigError, LinkError, ModeChanged, TargetNotStarted
from rephoto.mission import Mission, Target
from rephoto.patrol.config import PatrolConfig
from rephoto.patrol.vehicle import Vehicle
from rephoto.rephotograph import RephotoResult, TargetSpec
from rephoto.sitemap import SiteMap

logger = logging.getLogger(__name__)


def _read_rgb(path: Path) -> np.ndarray:
    from rephoto.stage1.features import read_image_rgb

    return read_image_rgb(Path(path))


def _transit(veh: Vehicle, site_map: SiteMap, t: Target, mission: Mission, config: PatrolConfig) -> str | None:
    """Fly to the target's calibrated spot; returns a reason when the target must not be flown."""
    where = site_map.target_ned(t.id)
    if where is None:
        return None  # no anchor (real site calibrated in place): Stage 1 flies from where it is
    p_map, yaw, pitch = where
    offset = np.zeros(3) if veh.map_offset is None else veh.map_offset  # the route is planned in the map's frame
    p = p_map + offset  # and flown in the drone's own
    if -p[2] > mission.safety.max_altitude_m:
        return f"target at {-p[2]:.1f} m is above safety.max_altitude_m {mission.safety.max_altitude_m:g}"
    fence = mission.safety.geofence
    if fence is not None and not (np.all(p >= fence.min_ned) and np.all(p <= fence.max_ned)):
        return f"target position {np.round(p, 2).tolist()} lies outside the geofence"
    try:
        here = np.asarray(veh.drone.telemetry().position_ned, float)
    except LinkError as e:
        raise TargetNotStarted(f"not started: no telemetry before the transit to {t.id} ({e})") from None
    points = veh.route(here - offset, p_map) if veh.route is not None else [p_map]  # nothing has moved up to here
    for q in points:
        veh.drone.goto_ned(np.asarray(q) + offset, yaw, timeout_s=config.transit_timeout_s)
    veh.drone.set_gimbal_pitch(pitch, wait=True, timeout_s=10.0)
    return None


MAX_MAP_OFFSET_M = 5.0  # a larger difference is not wander: the drone is not where the map says


def _reanchor(veh: Vehicle, site_map: SiteMap, t: Target, res: RephotoResult) -> None:
    """After a rephotograph that succeeded, the camera is at the target's viewpoint: where the drone's estimate
    then says it is, against the map's position of that viewpoint, is the offset the next transit takes out."""
    where = site_map.target_ned(t.id) if res.success else None
    if where is None:
        return
    try:
        offset = np.asarray(veh.drone.telemetry().position_ned, float) - where[0]
    except LinkError:
        return
    if np.linalg.norm(offset) > MAX_MAP_OFFSET_M:
        logger.warning("patrol: at %s the drone's estimate is %.1f m from the map's viewpoint; not used for the "
                       "next transit", t.id, np.linalg.norm(offset))
        return
    logger.info("patrol: at %s the drone's estimate is %s m off the map (wander): taken out of the next transit",
                t.id, np.round(offset, 2).tolist())
    veh.map_offset = offset


def _history(res: RephotoResult) -> list[dict[str, Any]]:
    out = []
    for i, e in enumerate(res.e_kpa_history):
        out.append({"stage": "stage1" if i == 0 else "stage2", "iteration": i,
                    "e_kpa": float(e) if math.isfinite(e) else None,
                    "decision": res.decisions[i - 1] if 0 < i <= len(res.decisions) else ""})
    if math.isfinite(res.e_kpa_final):
        out.append({"stage": "final", "iteration": len(out), "e_kpa": float(res.e_kpa_final), "decision": "capture"})
    return out


def _open_log(log_path: Path | None, extra: dict[str, Any]) -> Any:
    """The target's MCAP flight log (None without a path); its path goes into the record."""
    if log_path is None:
        return None
    from rephoto.flightlog import FlightLog

    log_path.parent.mkdir(parents=True, exist_ok=True)
    extra["flight_log"] = str(log_path)
    return FlightLog(log_path)


def _transit_and_rephotograph(veh: Vehicle, site_map: SiteMap, localizer: Any, t: Target, mission: Mission,
                              config: PatrolConfig, rephotograph_fn: Callable[..., RephotoResult], aligner: Any,
                              flog: Any, target_rgb: np.ndarray) -> RephotoResult | str:
    """The target's flight: its result, or why the transit failed."""
    try:
        why = _transit(veh, site_map, t, mission, config)
    except ModeChanged as e:  # a failsafe, the fence or a pilot took the vehicle during the transit
        why = f"transit stopped: {took_over(veh.drone, e) or e}"
    except (LinkError, ConfigError) as e:
        why = f"transit failed: {e}"
    if why is not None:
        if flog is not None:
            flog.log(f"{t.id}: {why}", level="error", name="patrol")
        return why
    if isinstance(veh.drone, GuardedDrone):
        veh.drone.clamps.clear()  # the safety clamps counted are this target's
    entry = site_map.targets[t.id]
    spec = TargetSpec(t.id, target_rgb, entry.pose, t.theta_px, entry.K)
    live = {"live": veh.live} if veh.live is not None else {}
    return rephotograph_fn(veh.drone, veh.camera_source, localizer, site_map.calibration, spec, site_map.K,
                           config.rephoto, flog, capture=veh.capture, aligner=aligner, **live)


def fly_target(veh: Vehicle, site_map: SiteMap, localizer: Any, t: Target, mission: Mission, config: PatrolConfig,
               rephotograph_fn: Callable[..., RephotoResult], aligner: Any, log_path: Path | None) -> TargetRecord:
    """Transit, rephotograph, analyse one target; never raises for a flight failure (a failed record).
    TargetNotStarted: a link error before the first motion of this target (the caller may retry)."""
    entry = site_map.targets[t.id]
    target_rgb = _read_rgb(entry.photo)
    base = {"target_id": t.id, "name": t.name, "target_rgb": target_rgb}
    extra: dict[str, Any] = {"theta_px": t.theta_px or config.rephoto.interleaved.theta,
                             "map_version": site_map.version.name, "photo": str(entry.photo), "notes": t.notes}
    t0 = time.monotonic()
    flog = _open_log(log_path, extra)
    try:  # the log records the whole target: transit, Stage 1, Stage 2, with the vehicle's telemetry beside
        with flog.recording(veh.drone, hz=5.0) if flog is not None else contextlib.nullcontext():
            res = _transit_and_rephotograph(veh, site_map, localizer, t, mission, config, rephotograph_fn,
                                            aligner, flog, target_rgb)
    finally:
        if flog is not None:
            flog.close()
    if isinstance(res, str):
        return TargetRecord(**base, status="failed", message=res, poses={"target": entry.pose}, extra=extra)
    _reanchor(veh, site_map, t, res)
    current = res.final_image
    if current is None:  # a failed flight: what the drone sees where it gave up
        with contextlib.suppress(LinkError, CameraError):
            current = veh.capture()
    poses = {"target": entry.pose, **{label: p for label, p in res.poses}}
    extra.update(success=res.success, reason=res.reason, iterations=res.iterations, flight_s=res.flight_s,
                 timings=res.timings, decisions=res.decisions, wall_s=time.monotonic() - t0,
                 localized=None if res.coarse is None else res.coarse.final_pose is not None)
    analysis = (align_and_compare(target_rgb, current, aligner, config.change, t.change_sensitivity, t.id)
                if current is not None else {})
    ch = analysis.get("change")
    keyflow = res.final_key_flow if len(res.final_key_flow) else analysis.get("keyflow")
    return TargetRecord(
        **base, status="ok" if res.success else "failed", message=res.reason, current_rgb=current,
        aligned_rgb=analysis.get("aligned"), valid_mask=analysis.get("valid"), flow=analysis.get("flow"),
        keyflow=keyflow, e_kpa_history=_history(res),
        e_kpa_stage1=res.e_kpa_stage1, e_kpa_final=res.e_kpa_final, poses=poses,
        change_mask=None if ch is None else ch.mask, change_score_map=None if ch is None else ch.score_map,
        change_score=None if ch is None else ch.score, regions=[] if ch is None else [r.to_dict() for r in ch.regions],
        extra=extra,
    )
