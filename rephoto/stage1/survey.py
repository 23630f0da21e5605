"""Automatic survey flight: plan viewpoints on a site plan around the site's targets, fly, save stills.

``plan_waypoints(site, config)`` is pure planning from the site plan (its meshes and bounds, as a real
survey is planned from a site plan): around each inspection viewpoint it places camera positions at
several lateral offsets, heights and stand-off distances, all aimed at the viewpoint's subject (the
first surface on its optical axis), so the headings and gimbal pitches vary with the position. Every
position lies inside the fence box by a margin and keeps a clearance from every triangle of the site;
the straight legs between consecutive waypoints are checked too (a blocked leg gets a climb-over
detour, or the waypoint is dropped).

``survey(world, out_dir, config) -> Path`` plans on ``world.plan()`` (a ``rephoto.world.SitePlan``:
today only the simulator's World has one; a real site is photographed with ``stage1.photo_flight``), takes
the World's vehicle, flies the plan through the MAVLink client (GUIDED, ``goto_ned``, gimbal),
captures a still at each waypoint and writes::

    out_dir/images/NNNN.jpg   the stills, as the camera delivered them
    out_dir/camera.json       intrinsics from CAMERA_INFORMATION
    out_dir/survey.json       site, waypoints (planned and as flown, from telemetry)

It reads no ground truth. ``out_dir/images`` is what ``mapping.build_map`` takes; any folder of
photos serves as well.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from rephoto import geometry
from rephoto.errors import ConfigError, LinkError, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.world import SitePlan, VehicleRequest, World

logger = logging.getLogger(__name__)

CAMERA_FILE = "camera.json"
SURVEY_FILE = "survey.json"
IMAGES_DIR = "images"


@dataclass(frozen=True, kw_only=True)
class SurveyConfig:
    """The survey pattern and the flight.

    Offsets are fractions of each viewpoint's subject distance ``d`` (so an indoor gauge 1.5 m away
    and a façade 6 m away get proportionate baselines): lateral along the viewpoint's right axis,
    height up, stand-off backwards along its optical axis.
    """

    viewpoints: tuple[str, ...] | None = None  # None: all of the site's (sorted by name)
    max_viewpoints: int | None = None  # keep only the first this many
    lateral_frac: tuple[float, ...] = (-0.45, -0.15, 0.15, 0.45)
    height_frac: tuple[float, ...] = (-0.25, 0.1)
    standoff_frac: tuple[float, ...] = (0.0, 0.5)
    extra_yaw: tuple[float, ...] = (0.0,)  # radians added to the aimed heading (wider coverage)
    min_subject_m: float = 1.0  # subject distance used when the axis hits nothing nearer
    max_subject_m: float = 15.0
    clearance_m: float = 0.5
    fence_margin_m: float = 0.8  # the vehicle itself stops 0.5 m inside the fence
    min_altitude_m: float = 0.5
    leg_step_m: float = 0.25  # sampling of the straight legs for the clearance check
    # overlapping link shots along the transit between two viewpoints' shots, this far apart (None:
    # none). Without them distant viewpoints' shots share no views, and SfM may join them wrongly
    # through repeated structure (identical windows, doors) or not at all.
    link_spacing_m: float | None = 1.5
    speedup: float = 8.0
    takeoff_alt_m: float = 1.5
    goto_timeout_s: float = 60.0
    position_tolerance_m: float = 0.1
    capture_timeout_s: float = 30.0
    vehicle_timeout_s: float = 180.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {name: bool(getattr(self, name)) for name in (
            "lateral_frac", "height_frac", "standoff_frac", "extra_yaw")}, how="must not be empty")
        check_fields(self, {"clearance_m": self.clearance_m >= 0, "fence_margin_m": self.fence_margin_m >= 0,
                            "leg_step_m": self.leg_step_m > 0, "speedup": self.speedup > 0})


SURVEY_PRESETS: dict[str, SurveyConfig] = {
    # one viewpoint, 4 × 2 × 2 = 16 stills (tests)
    "tiny": SurveyConfig(max_viewpoints=1),
    # every viewpoint, 4 × 3 × 2 = 24 shots each: ~150–190 stills after the clearance checks
    "default": SurveyConfig(height_frac=(-0.3, 0.0, 0.3), standoff_frac=(0.0, 0.6)),
    # 6 × 3 × 2 = 36 shots each: ~1.5× the default (the ~300-image maps of the localization timing target)
    "dense": SurveyConfig(lateral_frac=(-0.45, -0.27, -0.09, 0.09, 0.27, 0.45), height_frac=(-0.3, 0.0, 0.3),
                          standoff_frac=(0.0, 0.6)),
}


def survey_preset(name: str) -> SurveyConfig:
    """A named survey plan; ConfigError listing the names for an unknown one."""
    try:
        return SURVEY_PRESETS[name]
    except KeyError as e:
        raise ConfigError(f"unknown survey preset {name!r}; choose one of {sorted(SURVEY_PRESETS)}") from e


@dataclass(frozen=True)
class Waypoint:
    """One planned shot: vehicle position (NED, m), heading and gimbal pitch (rad, positive up).

    ``capture`` False marks a transit point (a climb-over detour), flown through but not photographed.
    """

    position_ned: tuple[float, float, float]
    yaw: float
    gimbal_pitch: float
    viewpoint: str
    capture: bool = True

    def camera_pose(self) -> Pose:
        return geometry.camera_pose_from_vehicle(np.array(self.position_ned), self.yaw, self.gimbal_pitch)


# ---- geometry of the site plan ---------------------------------------------------------------


def site_triangles(site: SitePlan) -> np.ndarray:
    """Every triangle of the site plan: T×3×3 float64 (corner, xyz) in NED."""
    return np.asarray(site.triangles, dtype=np.float64).reshape(-1, 3, 3)


def ray_distance(origin: np.ndarray, direction: np.ndarray, tris: np.ndarray) -> float:
    """Distance along a ray (origin (3,), unit direction (3,)) to the nearest of T×3×3 triangles; inf if none."""
    return geometry.ray_triangles(origin, direction, tris)[0]


def _closest_on_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances P×T from points P×1×3 to segments a, b (T×3)."""
    ab = b - a
    den = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    w = np.clip(np.einsum("ptj,tj->pt", p - a, ab) / den, 0.0, 1.0)
    return np.linalg.norm(a + w[..., None] * ab - p, axis=2)


def points_clearance(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Smallest distance (m) from each of P×3 points to T×3×3 triangles: (P,) float64 (inf: no triangles)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(tris) == 0:
        return np.full(len(P), math.inf)
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    good = nn > 1e-12
    n = n / np.where(good, nn, 1.0)[:, None]
    p = P[:, None, :]
    dist_plane = np.einsum("ptj,tj->pt", p - a, n)
    proj = p - dist_plane[..., None] * n
    inside = np.broadcast_to(good, dist_plane.shape).copy()
    for x, y in ((a, b), (b, c), (c, a)):  # inside: on the inner side of all three edges
        inside &= np.einsum("ptj,tj->pt", np.cross(y - x, proj - x), n) >= 0
    edge = np.minimum(np.minimum(_closest_on_segments(p, a, b), _closest_on_segments(p, b, c)),
                      _closest_on_segments(p, c, a))
    return np.min(np.where(inside, np.abs(dist_plane), edge), axis=1)


def _near(tris: np.ndarray, lo: np.ndarray, hi: np.ndarray, margin: float) -> np.ndarray:
    """The triangles whose bounding boxes come within ``margin`` of the box lo..hi."""
    tlo, thi = tris.min(axis=1), tris.max(axis=1)
    keep = np.all(tlo <= hi + margin, axis=1) & np.all(thi >= lo - margin, axis=1)
    return tris[keep]


def point_clearance(point: np.ndarray, tris: np.ndarray) -> float:
    """Smallest distance (m) from a point (3,) to T×3×3 triangles (inf when there are none)."""
    return float(points_clearance(np.asarray(point, dtype=np.float64).reshape(1, 3), tris)[0])


def _inside_fence(p: np.ndarray, site: SitePlan, config: SurveyConfig) -> bool:
    lo = np.asarray(site.bounds_min, dtype=np.float64) + config.fence_margin_m
    hi = np.asarray(site.bounds_max, dtype=np.float64) - config.fence_margin_m
    hi[2] = min(hi[2], -config.min_altitude_m)  # z down: at least min_altitude above the ground
    return bool(np.all(p >= lo) and np.all(p <= hi))


def positions_ok(points: np.ndarray, site: SitePlan, tris: np.ndarray, config: SurveyConfig) -> np.ndarray:
    """(P,) bool for P×3 points: inside the fence (margin, minimum altitude) and clear of every triangle."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ok = np.array([_inside_fence(p, site, config) for p in P], dtype=bool)
    if ok.any() and len(tris):
        near = _near(tris, P[ok].min(0), P[ok].max(0), config.clearance_m)
        ok[ok] = points_clearance(P[ok], near) >= config.clearance_m
    return ok


def position_ok(p: np.ndarray, site: SitePlan, tris: np.ndarray, config: SurveyConfig) -> bool:
    """Inside the fence (with margin, above the minimum altitude) and clear of every triangle."""
    return bool(positions_ok(p, site, tris, config)[0])


def leg_clear(a: np.ndarray, b: np.ndarray, site: SitePlan, tris: np.ndarray, config: SurveyConfig) -> bool:
    """Whether the straight flight leg a→b keeps the clearance (sampled every ``leg_step_m``)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n = max(2, math.ceil(np.linalg.norm(b - a) / config.leg_step_m) + 1)
    s = np.linspace(0.0, 1.0, n)[:, None]
    return bool(np.all(positions_ok(a + (b - a) * s, site, tris, config)))


def subject_point(vp_position: np.ndarray, vp_pose: Pose, tris: np.ndarray, config: SurveyConfig) -> np.ndarray:
    """Where the viewpoint's optical axis meets the site (clamped to [min, max]_subject_m)."""
    axis = vp_pose.R.T @ np.array([0.0, 0.0, 1.0])
    d = ray_distance(vp_position, axis, tris)
    d = min(max(d, config.min_subject_m), config.max_subject_m)
    return vp_pose.center + d * axis


def aim(position: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """(yaw, gimbal pitch positive up) that point the optical axis from ``position`` at ``target``."""
    v = np.asarray(target, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    return float(math.atan2(v[1], v[0])), float(math.atan2(-v[2], math.hypot(v[0], v[1])))


def _gimbal_clamp(pitch: float) -> float:
    return float(np.clip(pitch, math.radians(-89.0), math.radians(29.0)))


def plan_viewpoint(site: SitePlan, name: str, tris: np.ndarray, config: SurveyConfig) -> list[Waypoint]:
    """The shots around one viewpoint, in a serpentine order (stand-off, then height, then lateral)."""
    vp = site.viewpoints[name]
    pose = vp.camera_pose()
    centre = np.asarray(vp.position_ned, dtype=np.float64)
    target = subject_point(centre, pose, tris, config)
    dist = float(np.linalg.norm(target - centre))
    fwd_h = np.array([math.cos(vp.yaw), math.sin(vp.yaw), 0.0])
    right = np.array([-math.sin(vp.yaw), math.cos(vp.yaw), 0.0])
    up = np.array([0.0, 0.0, -1.0])
    out: list[Waypoint] = []
    flip = False
    for back in config.standoff_frac:
        for h in config.height_frac:
            lats = config.lateral_frac[::-1] if flip else config.lateral_frac
            flip = not flip
            for lat in lats:
                p = centre + dist * (lat * right + h * up - back * fwd_h)
                if not position_ok(p, site, tris, config):
                    continue
                yaw0, pitch = aim(p, target)
                for dy in config.extra_yaw:
                    out.append(Waypoint(tuple(float(x) for x in p), float(geometry.wrap_angle(yaw0 + dy)),
                                        _gimbal_clamp(pitch), name))
    return out


def _climb(a: np.ndarray, b: np.ndarray, site: SitePlan, tris: np.ndarray,
           config: SurveyConfig) -> list[np.ndarray] | None:
    """Transit points for a blocked leg a→b: climb, cross, descend (highest allowed altitudes first)."""
    top = float(site.bounds_min[2]) + config.fence_margin_m
    for z in np.linspace(top, min(a[2], b[2]), 6):
        pa, pb = np.array([a[0], a[1], z]), np.array([b[0], b[1], z])
        if all(leg_clear(x, y, site, tris, config) for x, y in ((a, pa), (pa, pb), (pb, b))):
            return [pa, pb]
    return None


def _route(a: np.ndarray, b: np.ndarray, hub: np.ndarray, site: SitePlan, tris: np.ndarray,
           config: SurveyConfig) -> list[np.ndarray] | None:
    """Transit points from a to b: none (direct), a climb-over, or via ``hub`` (the viewpoint itself)."""
    if np.linalg.norm(b - a) < 1e-9 or leg_clear(a, b, site, tris, config):
        return []
    via = _climb(a, b, site, tris, config)
    if via is not None:
        return via
    if leg_clear(hub, b, site, tris, config) and np.linalg.norm(hub - a) > 1e-9:
        first = [] if leg_clear(a, hub, site, tris, config) else _climb(a, hub, site, tris, config)
        if first is not None:
            return [*first, hub]
    return None


def transit_route(a: np.ndarray, b: np.ndarray, site: SitePlan, config: SurveyConfig,
                  hub: np.ndarray | None = None) -> list[np.ndarray] | None:
    """Points to fly through from a to b (b included) keeping the clearance; None when none is found.

    Tries the straight leg, a climb-over, then a detour through ``hub`` (default: b itself, i.e. none).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    via = _route(a, b, b if hub is None else np.asarray(hub, dtype=np.float64), site, site_triangles(site), config)
    return None if via is None else [*via, b]


def _links(a: Waypoint, b: Waypoint, site: SitePlan, tris: np.ndarray, config: SurveyConfig) -> list[Waypoint]:
    """Shots every ``link_spacing_m`` on the straight leg a→b, heading and pitch interpolated."""
    pa, pb = np.asarray(a.position_ned), np.asarray(b.position_ned)
    n = int(np.linalg.norm(pb - pa) // config.link_spacing_m)
    out = []
    dyaw = float(geometry.wrap_angle(b.yaw - a.yaw))
    for f in np.arange(1, n + 1) / (n + 1):
        p = pa + f * (pb - pa)
        if positions_ok(p, site, tris, config)[0]:
            out.append(Waypoint(tuple(float(x) for x in p), float(geometry.wrap_angle(a.yaw + f * dyaw)),
                                float(a.gimbal_pitch + f * (b.gimbal_pitch - a.gimbal_pitch)),
                                f"link:{a.viewpoint}>{b.viewpoint}"))
    return out


def plan_waypoints(site: SitePlan, config: SurveyConfig, start_ned: np.ndarray | None = None) -> list[Waypoint]:
    """The whole survey: every viewpoint's shots, with transit detours where a straight leg is blocked.

    ``start_ned``: where the vehicle is when the plan starts (default: above home at the takeoff
    altitude). Shots that cannot be reached by a clear leg are dropped (logged).
    """
    names = list(config.viewpoints) if config.viewpoints is not None else sorted(site.viewpoints)
    if config.max_viewpoints is not None:
        names = names[: config.max_viewpoints]
    unknown = [n for n in names if n not in site.viewpoints]
    if unknown:
        raise ConfigError(f"site {site.name!r} has no viewpoint(s) {unknown}; known: {sorted(site.viewpoints)}")
    tris = site_triangles(site)
    here = (np.asarray(start_ned, dtype=np.float64) if start_ned is not None
            else np.asarray(site.home_ned, dtype=np.float64) + np.array([0.0, 0.0, -config.takeoff_alt_m]))
    plan: list[Waypoint] = []
    dropped = 0
    for name in names:
        shots = plan_viewpoint(site, name, tris, config)
        last = next((w for w in reversed(plan) if w.capture), None)
        if shots and last is not None and config.link_spacing_m:
            shots = _links(last, shots[0], site, tris, config) + shots
        for wp in shots:
            p = np.asarray(wp.position_ned)
            hub = np.asarray(site.viewpoints[name].position_ned, dtype=np.float64)
            via = _route(here, p, hub, site, tris, config)
            if via is None:
                dropped += 1
                continue
            plan += [Waypoint(tuple(float(x) for x in q), wp.yaw, wp.gimbal_pitch, name, capture=False) for q in via]
            plan.append(wp)
            here = p
    if dropped:
        logger.warning("survey plan: %d shots dropped (no clear leg to them)", dropped)
    if not any(w.capture for w in plan):
        raise ConfigError(f"survey plan for {site.name!r}: no reachable shot with clearance {config.clearance_m} m")
    return plan


# ---- flight -----------------------------------------------------------------------------------


def _save_jpeg(rgb: np.ndarray, path: Path) -> None:
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise ConfigError(f"{path}: JPEG encoding failed")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(buf.tobytes())
    tmp.replace(path)


def write_camera_json(K: Intrinsics, path: Path) -> Path:
    path.write_text(json.dumps(asdict(K), indent=2))
    return path


def read_camera_json(path: Path) -> Intrinsics:
    """Intrinsics saved by ``survey`` (``camera.json``)."""
    from rephoto.errors import InputFileError

    try:
        return Intrinsics(**json.loads(Path(path).read_text()))
    except (OSError, ValueError, TypeError) as e:
        raise InputFileError(f"{path}: not a camera.json with fx, fy, cx, cy, width, height ({e})") from e


def fly_plan(drone, plan: list[Waypoint], images_dir: Path, config: SurveyConfig,
             on_still: Callable[[str, str], None] | None = None) -> list[dict]:
    """Fly ``plan`` with a connected, airborne ``drone`` (GUIDED); capture and save a still at each shot.

    Returns one record per saved image: planned waypoint and the telemetry at capture. Images are
    numbered after those already in ``images_dir``, so flying into a folder again never overwrites one.
    ``on_still(still_url, image_name)`` is called after each save (benchmarks record truth with it).
    """
    from rephoto.drone.camera import fetch_still

    images_dir.mkdir(parents=True, exist_ok=True)
    records: list[dict] = []
    k = 1 + max((int(p.stem) for p in images_dir.glob("*.jpg") if p.stem.isdigit()), default=-1)
    for wp in tqdm(plan, desc="survey", unit="wp", leave=False):
        try:
            drone.goto_ned(np.array(wp.position_ned), wp.yaw, timeout_s=config.goto_timeout_s,
                           tolerance_m=config.position_tolerance_m)
        except LinkError as e:
            if "left" in str(e):  # a mode change (failsafe) ends the survey
                raise
            logger.warning("survey: waypoint %s not reached (%s); shooting from where it is", wp.position_ned, e)
        if not wp.capture:
            continue
        drone.set_gimbal_pitch(wp.gimbal_pitch, wait=True, timeout_s=10.0)
        url = drone.capture_still(timeout_s=config.capture_timeout_s)
        rgb = fetch_still(url, timeout_s=config.capture_timeout_s)
        name = f"{k:04d}.jpg"
        _save_jpeg(rgb, images_dir / name)
        if on_still is not None:
            on_still(url, name)
        tel = drone.telemetry()
        records.append({
            "image": name, "viewpoint": wp.viewpoint, "planned_ned": list(wp.position_ned), "planned_yaw": wp.yaw,
            "planned_gimbal_pitch": wp.gimbal_pitch, "telemetry_ned": tel.position_ned.tolist(),
            "telemetry_yaw": tel.yaw, "telemetry_gimbal_pitch": tel.gimbal_pitch, "time_s": tel.time_s,
        })
        k += 1
    return records


def survey(world: World, out_dir: Path, config: SurveyConfig | None = None,
           on_vehicle: Callable[[Any], Callable[[str, str], None] | None] | None = None) -> Path:
    """Plan a survey on the world's site plan, fly it over MAVLink and save stills; returns ``out_dir``.

    The vehicle comes from ``world.vehicle`` (the simulator starts one). ``on_vehicle(endpoint)``
    (benchmarks and scoring only) may return an ``on_still(still_url, image_name)`` callback, e.g. to
    record the simulator's true poses through the endpoint's truth channel; the flight never reads it.
    """
    from rephoto.drone.client import Drone

    config = config or SurveyConfig()
    site = world.plan()
    if site is None:
        raise ConfigError(f"site {world.name!r} has no site plan to survey from; fly a waypoint file with "
                          "rephoto map capture instead")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = np.asarray(site.home_ned, dtype=np.float64) + np.array([0.0, 0.0, -config.takeoff_alt_m])
    plan = plan_waypoints(site, config, start)
    logger.info("survey of %s: %d waypoints, %d shots", world.name, len(plan), sum(w.capture for w in plan))
    request = VehicleRequest("survey", timeout_s=config.vehicle_timeout_s, speedup=config.speedup, seed=config.seed,
                             truth=on_vehicle is not None)
    t0 = time.monotonic()
    with world.vehicle(request) as endpoint, Drone.connect(endpoint.url, timeout_s=30.0) as drone:
        K = drone.camera_info(timeout_s=10.0).intrinsics()
        drone.wait_ready(timeout_s=90.0)  # EKF and pre-arm checks (the firmware's own, on ArduPilot)
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(config.takeoff_alt_m, wait=True, timeout_s=config.goto_timeout_s)
        on_still = on_vehicle(endpoint) if on_vehicle is not None else None
        records = fly_plan(drone, plan, out_dir / IMAGES_DIR, config, on_still)
        try:
            drone.land(wait=False)
        except LinkError as e:
            logger.warning("survey: land command failed (%s)", e)
    write_camera_json(K, out_dir / CAMERA_FILE)
    (out_dir / SURVEY_FILE).write_text(json.dumps({
        "site": world.name,
        "config": asdict(config),
        "waypoints": [asdict(w) for w in plan],
        "images": records,
        "flight_s": time.monotonic() - t0,
    }, indent=2))
    logger.info("survey of %s: %d images in %.0f s", world.name, len(records), time.monotonic() - t0)
    return out_dir


__all__ = [
    "SURVEY_PRESETS", "SurveyConfig", "Waypoint", "aim", "fly_plan", "leg_clear", "plan_viewpoint", "plan_waypoints",
    "point_clearance", "position_ok", "ray_distance", "read_camera_json", "site_triangles", "subject_point", "survey",
    "survey_preset", "transit_route", "write_camera_json",
]
