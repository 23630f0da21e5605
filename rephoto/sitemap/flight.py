"""Flying for the map: a calibration spot with room for the moves, the drone-frame calibration flight
(take-off, the shots, landing) and the transit routes planned on a site plan."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError
from rephoto.geometry import Intrinsics
from rephoto.mission import Mission, RealSite
from rephoto.sitemap.store import SiteMapConfig
from rephoto.stage1.calibration_plan import CalibrationPlan
from rephoto.world import SitePlan, VehicleRequest, world_for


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
