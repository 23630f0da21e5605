"""Photograph a site for its map by flying a user's list of waypoints: ``rephoto map capture``.

``load_waypoints(path)`` reads a YAML (or JSON) file::

    waypoints:                       # local NED metres, degrees; yaw clockwise from north
      - {x: 0.0, y: 0.0, z: -1.5, yaw_deg: 0, pitch_deg: -10}
      - {x: 1.0, y: 0.5, z: -1.5, yaw_deg: 15}

``capture(mission, waypoints, out_dir)`` checks every waypoint against the mission's geofence and
altitude limit before anything takes off, then flies them over the mission's link (the World's vehicle:
a real drone, or the simulator standing in for one) behind the speed cap and fence, and saves a still
at each, written as it arrives, so a flight cut short keeps what it took. Photos taken by hand need
none of this: ``rephoto map build --images`` takes any folder.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from rephoto.errors import ConfigError, InputFileError, check_fields
from rephoto.mission import Mission
from rephoto.stage1.survey import IMAGES_DIR, SurveyConfig, Waypoint, fly_plan
from rephoto.world import VehicleRequest, world_for

logger = logging.getLogger(__name__)

CAPTURE_FILE = "capture.json"
_KEYS = {"x", "y", "z", "yaw_deg", "pitch_deg"}


@dataclass(frozen=True, kw_only=True)
class PhotoFlightConfig:
    """The waypoint photo flight of ``rephoto map capture`` (Stage 2's capture on alignment is
    ``stage2.capture.CaptureConfig``)."""

    takeoff_alt_m: float = 1.5
    goto_timeout_s: float = 60.0
    capture_timeout_s: float = 30.0
    connect_timeout_s: float = 30.0
    position_tolerance_m: float = 0.1

    def __post_init__(self) -> None:
        check_fields(self, {name: getattr(self, name) > 0 for name in (
            "takeoff_alt_m", "goto_timeout_s", "capture_timeout_s", "connect_timeout_s", "position_tolerance_m")})


def _waypoint(entry: object, where: str) -> Waypoint:
    if not isinstance(entry, dict) or not {"x", "y", "z"} <= set(entry) or not set(entry) <= _KEYS:
        raise InputFileError(f"{where}: a waypoint is a mapping with x, y, z and optional yaw_deg, pitch_deg")
    try:
        v = {k: float(entry[k]) for k in entry}
    except (TypeError, ValueError):
        raise InputFileError(f"{where}: waypoint values must be numbers") from None
    if not all(math.isfinite(x) for x in v.values()):
        raise InputFileError(f"{where}: waypoint values must be finite")
    return Waypoint((v["x"], v["y"], v["z"]), math.radians(v.get("yaw_deg", 0.0)),
                    math.radians(v.get("pitch_deg", 0.0)), "capture")


def load_waypoints(path: str | Path) -> list[Waypoint]:
    """The waypoints of a YAML/JSON file (InputFileError naming the file and the entry)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise InputFileError(f"{path}: cannot read the waypoint file ({e})") from None
    items = data.get("waypoints") if isinstance(data, dict) else None
    if not isinstance(items, list) or not items:
        raise InputFileError(f"{path}: expected a 'waypoints:' list with at least one entry")
    return [_waypoint(e, f"{path}: waypoints.{i}") for i, e in enumerate(items)]


def check_waypoints(mission: Mission, waypoints: list[Waypoint]) -> None:
    """Every waypoint inside the geofence and under the altitude limit (ConfigError otherwise)."""
    fence = mission.safety.geofence
    for i, w in enumerate(waypoints):
        p = np.asarray(w.position_ned)
        if -p[2] > mission.safety.max_altitude_m:
            raise ConfigError(f"waypoints.{i}: {-p[2]:.1f} m is above safety.max_altitude_m "
                              f"{mission.safety.max_altitude_m:g}; nothing flew")
        if fence is not None and not (np.all(p >= fence.min_ned) and np.all(p <= fence.max_ned)):
            raise ConfigError(f"waypoints.{i}: {p.round(2).tolist()} lies outside safety.geofence; nothing flew")


def _record(path: Path, mission: str, records: list[dict], flight_s: float) -> None:
    """Add this flight's stills to ``capture.json`` (the flights before stay listed)."""
    flights = json.loads(path.read_text()).get("flights", []) if path.is_file() else []
    flights.append({"mission": mission, "images": records, "flight_s": flight_s})
    path.write_text(json.dumps({"flights": flights, "images": [r for f in flights for r in f["images"]]}, indent=2))


def capture(mission: Mission, waypoints: list[Waypoint], out_dir: str | Path,
            config: PhotoFlightConfig | None = None) -> Path:
    """Fly ``waypoints`` over the mission's link and save a still at each into ``out_dir/images``."""
    from rephoto.drone.client import Drone
    from rephoto.flightsafety import guard, land, take_off

    config = config or PhotoFlightConfig()
    check_waypoints(mission, waypoints)
    out = Path(out_dir)
    flight = SurveyConfig(goto_timeout_s=config.goto_timeout_s, capture_timeout_s=config.capture_timeout_s,
                          position_tolerance_m=config.position_tolerance_m)
    t0 = time.monotonic()
    world = world_for(mission)
    request = VehicleRequest("survey", timeout_s=config.connect_timeout_s)
    with world.vehicle(request) as endpoint, Drone.connect(endpoint.url, timeout_s=config.connect_timeout_s) as link:
        drone = guard(link, mission)
        try:
            take_off(drone, mission, config.takeoff_alt_m, config.goto_timeout_s)
            records = fly_plan(drone, waypoints, out / IMAGES_DIR, flight)
        finally:
            land(drone, config.goto_timeout_s)
    _record(out / CAPTURE_FILE, mission.name, records, time.monotonic() - t0)
    logger.info("capture: %d stills in %.0f s into %s", len(records), time.monotonic() - t0, out / IMAGES_DIR)
    return out


__all__ = ["CAPTURE_FILE", "PhotoFlightConfig", "capture", "check_waypoints", "load_waypoints"]
