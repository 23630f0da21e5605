"""The patrol's vehicle: which drone it flies and its lock, connecting with the pre-flight checks, the
live stream, and the checks between targets (link alive, mode, battery)."""

from __future__ import annotations

import contextlib
import logging
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.errors import CameraError, InputFileError, LinkError, PatrolBusy, PreflightError, RephotoError
from rephoto.locks import exclusive_lock
from rephoto.mission import Mission, RealSite
from rephoto.patrol.config import PatrolConfig
from rephoto.sitemap import data_root
from rephoto.world import VehicleEndpoint, VehicleRequest, world_for

logger = logging.getLogger(__name__)

_SLUG = re.compile(r"[^A-Za-z0-9_.-]+")


@dataclass
class Vehicle:
    """What a patrol flies with: a connected drone (``drone.client.Drone`` or a fake with its methods),
    a camera source for the control loop, the capture of the final photo, and (simulator sites) a
    route planner ``(a, b) -> [points]`` for the transit between targets."""

    drone: Any
    camera_source: Callable[[], np.ndarray]
    capture: Callable[[], np.ndarray]
    route: Callable[[np.ndarray, np.ndarray], list[np.ndarray]] | None = None
    own_process: bool = False
    # opens the live stream for capture on alignment (``stage2.capture.LiveStream``; None: off)
    live: Callable[[], Any] | None = None
    # the drone's position estimate minus where the map puts it, at the last target it rephotographed (the
    # camera was then at the target's viewpoint): the GNSS or odometry wander since the map was made, which
    # the transit to the next target takes out (None: not known yet)
    map_offset: np.ndarray | None = None


def drone_key(mission: Mission, vehicle_url: str | None = None) -> str:
    """Which drone a patrol flies: the simulator site for a mission's own vehicle, else the link URL."""
    if vehicle_url is None and not isinstance(mission.site, RealSite):
        return _SLUG.sub("-", f"sim-{mission.site.name}")
    return _SLUG.sub("-", vehicle_url or mission.link.mavlink).strip("-")


@contextlib.contextmanager
def drone_lock(root: str | Path | None, key: str, timeout_s: float = 2.0, note: str = "") -> Iterator[Path]:
    """Hold the patrol lock of drone ``key``; PatrolBusy when another process holds it."""
    path = data_root(root) / "locks" / f"{key}.lock"

    def busy(f: Any) -> PatrolBusy:
        f.seek(0)
        holder = f.read().strip() or "another process"
        return PatrolBusy(f"drone {key!r} is flying another patrol ({holder}); one patrol per drone at a time")

    with exclusive_lock(path, timeout_s, busy) as f:
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} {note}".strip())
        f.flush()
        try:
            yield path
        finally:
            f.seek(0)
            f.truncate()


def _preflight(drone: Any, config: PatrolConfig) -> Callable[[], np.ndarray]:
    """CAMERA_INFORMATION and one still must come back; returns the still source."""
    from rephoto.stage1.coarse import still_source

    try:
        drone.camera_info(timeout_s=config.camera_timeout_s)
    except LinkError as e:
        raise PreflightError(f"pre-flight: the camera did not answer CAMERA_INFORMATION ({e}); nothing flew") from None
    source = still_source(drone, config.camera_timeout_s)
    try:
        rgb = source()
    except (LinkError, CameraError) as e:
        raise PreflightError(f"pre-flight: the camera did not deliver a still ({e}); nothing flew") from None
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise PreflightError(f"pre-flight: the camera's still has shape {rgb.shape}, not H×W×3")
    return source


def _connect(url: str, timeout_s: float) -> Any:
    from rephoto.drone.client import Drone

    try:
        return Drone.connect(url, timeout_s=timeout_s)
    except LinkError as e:
        raise PreflightError(f"pre-flight: the drone at {url} did not answer ({e}); nothing flew") from None


def _check_camera_url(url: str, timeout_s: float) -> None:
    """The mission's camera URL must answer (its camera.json) before anything takes off."""
    from rephoto.drone.camera import fetch_camera_info

    try:
        fetch_camera_info(url, timeout_s=timeout_s)
    except (CameraError, InputFileError) as e:
        raise PreflightError(f"pre-flight: link.camera {url} did not answer ({e}); nothing flew") from None


@contextlib.contextmanager
def open_vehicle(mission: Mission, vehicle_url: str | None, config: PatrolConfig) -> Iterator[Vehicle]:
    """The vehicle from the site's World (the simulator starts one; a real site names it), or the running
    one at ``vehicle_url``; connected, behind the mission's safety limits, with the pre-flight checks
    passed. Transit is planned on the World's site plan where it has one."""
    from rephoto.flightsafety import configure_vehicle, guard
    from rephoto.sitemap import plan_route

    world = world_for(mission)
    request = VehicleRequest("patrol", timeout_s=config.vehicle_timeout_s, gcs_failsafe_s=config.sim_gcs_failsafe_s,
                             capture_timeout_s=config.camera_timeout_s, seed=config.seed + 17)
    with contextlib.ExitStack() as stack:
        if vehicle_url is not None:
            endpoint = VehicleEndpoint(vehicle_url, mission.link.camera)
        else:
            endpoint = stack.enter_context(world.vehicle(request))
        if endpoint.camera_url and not endpoint.own_process:
            _check_camera_url(endpoint.camera_url, mission.link.timeout_s)
        timeout = config.connect_timeout_s if endpoint.own_process else mission.link.timeout_s
        drone = guard(stack.enter_context(_connect(endpoint.url, timeout)), mission, config.rephoto.safety)
        source = _preflight(drone, config)
        try:
            configure_vehicle(drone, mission)
        except LinkError as e:
            raise PreflightError(f"pre-flight: the vehicle refused the mission's safety settings ({e}); "
                                 "nothing flew") from None
        plan = world.plan()
        route = plan_route(plan, config.sitemap) if plan is not None else None
        yield Vehicle(drone, source, source, route, endpoint.own_process, _live_stream(drone, config))


def _live_stream(drone: Any, config: PatrolConfig) -> Any:
    """Opens the camera's video stream (VIDEO_STREAM_INFORMATION) for capture on alignment, when it is
    on, by the URI's scheme: H.264 over RTP/UDP (``udp://``, ``rtp://`` or a port: what a companion
    camera sends) or RTSP (``rtsp://``), frame times from RTP/RTCP on the vehicle's clock with the clock
    offset kept across watches; else MJPEG over HTTP; None when it is off or the stream is none of these
    (capture watches stills then)."""
    from rephoto.drone import video
    from rephoto.drone.camera import stamped_stream

    if not config.rephoto.capture.enabled:
        return None
    try:
        uri = drone.video_stream_uri(timeout_s=config.camera_timeout_s)
    except (LinkError, AttributeError) as e:
        logger.info("patrol: no video stream (%s): capture on alignment watches stills", e)
        return None
    if video.is_video_uri(uri):
        clock, sync = video.vehicle_clock(drone), video.ClockSync()
        return lambda: video.stamped_stream(uri, clock=clock, sync=sync, timeout_s=config.camera_timeout_s)
    if uri.startswith("http"):
        return lambda: stamped_stream(uri, timeout_s=config.camera_timeout_s)
    logger.info("patrol: video stream %r is not RTP/UDP, RTSP or MJPEG over HTTP: capture on alignment watches "
                "stills", uri)
    return None


def running_vehicle(url: str, timeout_s: float = 3.0) -> bool:
    """Whether a vehicle answers at ``url`` (a HEARTBEAT within ``timeout_s``)."""
    from rephoto.drone.client import Drone

    try:
        Drone.connect(url, timeout_s=timeout_s).close()
    except (LinkError, OSError):
        return False
    return True


def _link_alive(drone: Any, max_age_s: float = 5.0) -> bool:
    try:
        return float(getattr(drone.telemetry(), "heartbeat_age_s", 0.0)) < max_age_s
    except RephotoError:
        return False


def _not_ready(drone: Any, floor_pct: float) -> str | None:
    """Why the next target must not be flown (a failsafe took over, the battery is low), or None."""
    tel = drone.telemetry()
    mode = getattr(tel, "mode", "GUIDED")
    if mode != "GUIDED":
        return f"vehicle in {mode}, not GUIDED (a failsafe or the pilot took over)"
    pct = float(getattr(tel, "battery_remaining_pct", -1.0))
    if 0 <= pct < floor_pct:
        return f"battery at {pct:.0f} % is below the floor of {floor_pct:g} %"
    return None
