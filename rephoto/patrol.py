"""One patrol of a mission: validate, map if stale, then per target rephotograph -> archive -> change; report.

``run_patrol(mission_path, root=..., resume=...) -> PatrolResult``:

1. **Validate** the mission (``mission.load_mission``: schema, names, files). Nothing flies on an
   invalid mission.
2. **Lock** the drone: one patrol per drone at a time (an ``fcntl`` lock under ``<root>/locks``; the
   kernel drops it when the process dies, so a crash never leaves a stale lock).
3. **Map**: ``sitemap.update_map`` (skipped when fresh).
4. **Vehicle and pre-flight**: the vehicle of the site's World (``rephoto.world``: the simulator
   starts one with the mission's ``sim`` conditions; a real site names ``link.mavlink`` and
   ``link.camera``), or a running one (``vehicle_url``). The camera URL, the HEARTBEAT,
   CAMERA_INFORMATION and one still must answer, and the vehicle must accept the link-loss action,
   else a clear error and nothing takes off. Every motion from here on goes through the mission's
   speed cap and geofence (``flightsafety.guard``).
5. **Targets**, in mission order: fly to the target's calibrated position (clear legs on simulator
   sites), ``rephotograph`` (Stage 1, Stage 2, capture; an MCAP flight log per target), dense flow of
   the final photo -> warped pair -> ``change.detect_changes`` with the target's sensitivity, then one
   atomic ``Archive.save_target``. A failed target is archived as failed and the patrol goes on; a
   battery below the floor, a lost link or a mode the vehicle switched to on its own (a failsafe's RTL, the
   fence, a pilot: the target's reason names it) skips the rest (archived as ``skipped``).
6. **Land**, finish the patrol record, write the HTML/CSV report and the index.

``PatrolSession`` holds these steps (open -> ``fly_one`` per target -> close -> result), so the CLI and
the Prefect flow (one task run per target) fly the same code.

Resume (``resume=PATROL_ID``) re-flies only the targets with no archived entry (or a ``skipped``
one); whatever was archived before the crash stays as it is.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.archive import Archive, TargetRecord
from rephoto.change import ChangeConfig, align_and_compare
from rephoto.drone.failsafe import took_over
from rephoto.drone.safety import GuardedDrone
from rephoto.errors import (
    CameraError,
    ConfigError,
    InputFileError,
    LinkError,
    ModeChanged,
    PatrolBusy,
    PreflightError,
    RephotoError,
    TargetNotStarted,
)
from rephoto.flightsafety import land, take_off
from rephoto.locks import exclusive_lock
from rephoto.mission import Mission, RealSite, Target, load_mission
from rephoto.rephotograph import RephotoConfig, RephotoResult, TargetSpec
from rephoto.sitemap import SiteMap, SiteMapConfig, data_root
from rephoto.world import VehicleEndpoint, VehicleRequest, world_for

logger = logging.getLogger(__name__)

ENV_REPORTS = "REPHOTO_REPORTS"
_SLUG = re.compile(r"[^A-Za-z0-9_.-]+")


@dataclass(frozen=True)
class PatrolConfig:
    """Budgets and parts of a patrol. ``rephoto``, the per-target flight settings: None, the mission's
    ``rephotography:`` section (``patrol_config``); a RephotoConfig given here is flown as it is."""

    rephoto: RephotoConfig | None = None
    sitemap: SiteMapConfig = field(default_factory=SiteMapConfig)
    change: ChangeConfig = field(default_factory=ChangeConfig)
    localize_preset: str = "fast"
    takeoff_alt_m: float = 1.5
    connect_timeout_s: float = 30.0
    vehicle_timeout_s: float = 180.0
    camera_timeout_s: float = 60.0  # a still on a loaded machine's software renderer can take long
    transit_timeout_s: float = 90.0
    land_timeout_s: float = 90.0
    lock_timeout_s: float = 2.0
    # the simulated vehicle's GCS failsafe (RTL when no heartbeat): longer than its 5 s default, since
    # a loaded 2-core machine can starve the heartbeat thread for seconds
    sim_gcs_failsafe_s: float = 20.0
    flight_logs: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if min(self.connect_timeout_s, self.vehicle_timeout_s, self.camera_timeout_s, self.transit_timeout_s,
               self.land_timeout_s) <= 0 or self.lock_timeout_s < 0 or self.takeoff_alt_m <= 0:
            raise ConfigError("PatrolConfig: timeouts and takeoff_alt_m must be positive")


@dataclass(frozen=True)
class PatrolResult:
    patrol_id: str
    status: str  # complete | partial
    archive_root: Path
    report: Path | None
    index: Path | None
    rows: list[dict[str, Any]]
    flown: list[str]  # target ids flown in this run (resume: only the missing ones)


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


@dataclass(frozen=True)
class PatrolDeps:
    """The parts a patrol calls (tests put fakes here): the map, the vehicle, one target's flight."""

    site_map: Callable[[Mission, Path, SiteMapConfig], SiteMap] | None = None
    vehicle: Callable[[Mission, str | None, PatrolConfig], Any] | None = None  # -> context manager of Vehicle
    rephotograph: Callable[..., RephotoResult] | None = None
    localizer: Callable[[SiteMap, str], Any] | None = None
    aligner: Callable[[np.ndarray, np.ndarray], Any] | None = None


# ---- paths and the drone lock ----------------------------------------------------------------------


def archive_root(root: str | Path | None = None) -> Path:
    return data_root(root) / "archive"


def reports_root(root: str | Path | None = None, reports: str | Path | None = None) -> Path:
    """``reports``, else ``$REPHOTO_REPORTS``, else ``<data root>/reports``."""
    if reports is not None:
        return Path(reports)
    env = os.environ.get(ENV_REPORTS)
    return Path(env) if env else data_root(root) / "reports"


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


# ---- the vehicle -------------------------------------------------------------------------------------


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


# ---- one target --------------------------------------------------------------------------------------


def _read_rgb(path: Path) -> np.ndarray:
    from rephoto.stage1.features import read_image_rgb

    return read_image_rgb(Path(path))


def _transit(veh: Vehicle, site_map: SiteMap, t: Target, mission: Mission, config: PatrolConfig) -> str | None:
    """Fly to the target's calibrated spot; returns a reason when the target must not be flown."""
    where = site_map.target_ned(t.id)
    if where is None:
        return None  # no anchor (real site calibrated in place): Stage 1 flies from where it is
    p, yaw, pitch = where
    if -p[2] > mission.safety.max_altitude_m:
        return f"target at {-p[2]:.1f} m is above safety.max_altitude_m {mission.safety.max_altitude_m:g}"
    fence = mission.safety.geofence
    if fence is not None and not (np.all(p >= fence.min_ned) and np.all(p <= fence.max_ned)):
        return f"target position {np.round(p, 2).tolist()} lies outside the geofence"
    try:
        here = np.asarray(veh.drone.telemetry().position_ned, float)
    except LinkError as e:
        raise TargetNotStarted(f"not started: no telemetry before the transit to {t.id} ({e})") from None
    points = veh.route(here, p) if veh.route is not None else [p]  # nothing has moved up to here
    for q in points:
        veh.drone.goto_ned(np.asarray(q), yaw, timeout_s=config.transit_timeout_s)
    veh.drone.set_gimbal_pitch(pitch, wait=True, timeout_s=10.0)
    return None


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


# ---- the patrol --------------------------------------------------------------------------------------


def patrol_config(mission: Mission, config: PatrolConfig | None = None) -> PatrolConfig:
    """What a patrol of ``mission`` flies: ``config`` (default PatrolConfig()) with the mission's
    rephotography settings where it gives none, its still timeout, and the mission's safety caps."""
    from rephoto.settings import rephoto_config, site_indoor

    config = config or PatrolConfig()
    if config.rephoto is None:
        rc = rephoto_config(mission.rephotography, indoor=site_indoor(mission))
        config = replace(config, rephoto=replace(rc, capture_timeout_s=config.camera_timeout_s))
    return with_safety(config, mission)


def with_safety(config: PatrolConfig, mission: Mission) -> PatrolConfig:
    """The flight settings capped by the mission's ``safety.max_speed_m_s`` (Stage 1 PID and Stage 2 steps)."""
    v = mission.safety.max_speed_m_s
    rc = config.rephoto
    if rc is None:
        raise ConfigError("with_safety: the config has no rephoto settings yet (patrol_config gives them)")
    ctrl = rc.coarse.controller
    xyz = replace(ctrl.xyz, output_limit=min(ctrl.xyz.output_limit, v))
    coarse = replace(rc.coarse, controller=replace(ctrl, xyz=xyz))
    inter = replace(rc.interleaved, max_speed_m_s=min(rc.interleaved.max_speed_m_s, v))
    changes: dict[str, Any] = {"coarse": coarse, "interleaved": inter}
    limits = getattr(rc, "safety", None)  # client-side limits (drone.safety.SafetyLimits) where they exist
    if limits is not None:
        fence = mission.safety.geofence
        box = {} if fence is None else {"fence_min_ned": tuple(fence.min_ned), "fence_max_ned": tuple(fence.max_ned)}
        changes["safety"] = replace(limits, max_speed_m_s=min(limits.max_speed_m_s, v), **box)
    return replace(config, rephoto=replace(rc, **changes))


def _todo(archive: Archive, patrol_id: str, mission: Mission) -> list[Target]:
    done = archive.archived_targets(patrol_id)
    keep = []
    for t in mission.targets:
        if t.id in done and archive.load_meta(patrol_id, t.id).get("status") != "skipped":
            continue
        keep.append(t)
    return keep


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


class PatrolSession:
    """One patrol, step by step, for the CLI (``run_patrol``) and the Prefect flow alike:

    ``PatrolSession.open(...)`` validates, takes the drone's lock, makes the map current, opens the vehicle
    (pre-flight) and takes off; ``fly_one(t)`` flies (or skips) each target of ``todo`` in order and
    archives it at once; ``close()`` lands, stops the vehicle, records the patrol's status and releases the
    lock; ``result()`` writes the report. As a context manager it closes on a clean exit; on an exception
    it lands and lets go, but leaves the patrol ``running`` for a resume.
    """

    def __init__(self, mission: Mission, mission_path: Path, config: PatrolConfig, root: Path, key: str,
                 on_target: Callable[[str, TargetRecord], None] | None = None) -> None:
        self.mission, self.mission_path, self.config, self.root, self.key = mission, mission_path, config, root, key
        self.archive = Archive(archive_root(root))
        self.on_target = on_target
        self.patrol_id: str | None = None
        self.todo: list[Target] = []
        self.flown: list[str] = []  # target ids flown in this run
        self.archived: list[str] = []  # target ids archived in this run (flown, failed or skipped)
        self.status: str | None = None  # complete | partial, once closed
        # why the rest is skipped: battery, link lost, or the vehicle's own mode change (a failsafe, the fence, a
        # pilot: "skipped: the vehicle switched to RTL on its own (GCS Failsafe) at t1")
        self.stop_reason: str | None = None
        self._localized: list[bool] = []  # per target where Stage 1 ran: did it localize?
        self._outer = contextlib.ExitStack()  # the lock and the localizer
        self._inner = contextlib.ExitStack()  # the vehicle, and landing it
        self._closed = False

    # ---- start -----------------------------------------------------------------------------------

    @classmethod
    def open(cls, mission_path: str | Path, *, root: str | Path | None = None, resume: str | None = None,
             vehicle_url: str | None = None, config: PatrolConfig | None = None, deps: PatrolDeps | None = None,
             on_target: Callable[[str, TargetRecord], None] | None = None,
             only: list[str] | None = None) -> PatrolSession:
        """Everything up to the take-off; see ``run_patrol`` for the arguments. Raises MissionError,
        PatrolBusy or PreflightError before anything flies (and then holds nothing)."""
        mission = load_mission(mission_path)
        if only:
            mission = mission.model_copy(update={"targets": tuple(mission.target(i) for i in only)})
        config = patrol_config(mission, config)
        if isinstance(mission.site, RealSite) and mission.link.camera and vehicle_url is None:
            _check_camera_url(mission.link.camera, mission.link.timeout_s)  # before the calibration flight too
        session = cls(mission, Path(mission_path), config, data_root(root), drone_key(mission, vehicle_url), on_target)
        try:
            session._start(resume, vehicle_url, deps or PatrolDeps())
        except BaseException:
            session._abort()
            raise
        return session

    def _start(self, resume: str | None, vehicle_url: str | None, deps: PatrolDeps) -> None:
        from rephoto import sitemap
        from rephoto.rephotograph import make_aligner, rephotograph

        mission, config = self.mission, self.config
        self._outer.enter_context(drone_lock(self.root, self.key, config.lock_timeout_s,
                                             note=f"mission {mission.name}"))
        if resume is not None:
            info = self.archive.patrol_info(resume)
            if info.get("mission") != mission.name:
                raise ConfigError(f"patrol {resume!r} belongs to mission {info.get('mission')!r}, not {mission.name!r}")
            self.archive.cleanup()
        self.site_map = (deps.site_map or sitemap.update_map)(mission, self.root, config.sitemap)
        self.localizer = (deps.localizer or (lambda sm, preset: sm.localizer(preset)))(self.site_map,
                                                                                       config.localize_preset)
        self._outer.callback(getattr(self.localizer, "close", lambda: None))
        self.aligner = deps.aligner or make_aligner(config.rephoto)
        self._rephotograph = deps.rephotograph or rephotograph
        self.vehicle = self._inner.enter_context((deps.vehicle or open_vehicle)(mission, vehicle_url, config))
        self.patrol_id = self._begin_record(resume)
        self.todo = _todo(self.archive, self.patrol_id, mission)
        logger.info("patrol %s: %d targets to fly (%s)", self.patrol_id, len(self.todo),
                    ", ".join(t.id for t in self.todo))
        self._inner.callback(land, self.vehicle.drone, config.land_timeout_s)
        if self.todo:
            take_off(self.vehicle.drone, mission, config.takeoff_alt_m, config.transit_timeout_s)

    def _begin_record(self, resume: str | None) -> str:
        """A new patrol in the archive, or the resumed one marked running again."""
        if resume is None:
            meta = {"map_version": self.site_map.version.name, "mission_file": str(self.mission_path.resolve()),
                    "drone": self.key, **world_for(self.mission).conditions()}
            summary = self.site_map.calibration_summary()
            if summary is not None:
                meta["calibration"] = summary
            return self.archive.new_patrol(self.mission.name, site=self.mission.site.name,
                                           targets=[t.id for t in self.mission.targets], meta=meta)
        info = self.archive.patrol_info(resume)
        now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        self.archive.finish_patrol(resume, "running", resumed_utc=[*info.get("resumed_utc", []), now])
        return resume

    # ---- one target ------------------------------------------------------------------------------

    def target(self, target_id: str) -> Target:
        return self.mission.target(target_id)

    def fly_one(self, t: Target, *, retry_ok: bool = False) -> TargetRecord:
        """Fly (or skip) target ``t`` and archive it; never raises for a flight failure (a failed record).

        A transient link error before anything of this target moved raises TargetNotStarted when
        ``retry_ok`` (nothing archived: the caller may try again, e.g. Prefect's bounded retries);
        otherwise it is archived as failed. A target that started is never handed back for a retry."""
        try:
            rec = self._fly_or_skip(t)
        except TargetNotStarted as e:
            if retry_ok:
                raise
            rec = TargetRecord(t.id, name=t.name, status="failed", message=str(e))
            if not _link_alive(self.vehicle.drone):
                self.stop_reason = f"skipped after the link was lost at {t.id}"
        self.record(rec)
        return rec

    def fail(self, t: Target, why: str) -> TargetRecord:
        """Archive ``t`` as failed (a caller gave up on it, e.g. after its retries)."""
        rec = TargetRecord(t.id, name=t.name, status="failed", message=why)
        self.record(rec)
        return rec

    def record(self, rec: TargetRecord) -> None:
        assert self.patrol_id is not None, "record() before open()"
        self.archive.save_target(self.patrol_id, rec)
        self.archived.append(rec.target_id)
        logger.info("patrol %s: %s %s (%s)", self.patrol_id, rec.target_id, rec.status, rec.message)
        if self.on_target is not None:
            self.on_target(self.patrol_id, rec)

    def _fly_or_skip(self, t: Target) -> TargetRecord:
        drone = self.vehicle.drone
        if self.stop_reason is None:
            try:
                self.stop_reason = _not_ready(drone, self.mission.safety.battery_floor_pct)
            except LinkError as e:
                raise TargetNotStarted(f"not started: no telemetry before {t.id} ({e})") from None
        if self.stop_reason is not None:
            return TargetRecord(t.id, name=t.name, status="skipped", message=self.stop_reason)
        assert self.patrol_id is not None
        log_path = (self.archive.patrol_dir(self.patrol_id) / "logs" / f"{t.id}.mcap"
                    if self.config.flight_logs else None)
        try:
            rec = fly_target(self.vehicle, self.site_map, self.localizer, t, self.mission, self.config,
                             self._rephotograph, self.aligner, log_path)
        except TargetNotStarted:
            raise
        except Exception as e:  # one target's failure must not end the patrol
            logger.exception("patrol %s: target %s raised", self.patrol_id, t.id)
            rec = TargetRecord(t.id, name=t.name, status="failed", message=f"{type(e).__name__}: {e}")
        self.flown.append(t.id)
        if rec.extra.get("localized") is not None:
            self._localized.append(bool(rec.extra["localized"]))
        if rec.status == "failed" and not _link_alive(drone):  # whatever its failure said: the rest waits for a resume
            self.stop_reason = f"skipped after the link was lost at {t.id}"
        elif rec.status == "failed" and (mode := took_over(drone)) is not None:  # a failsafe, the fence, a pilot
            self.stop_reason = f"skipped: {mode} at {t.id}"
        return rec

    # ---- finish ----------------------------------------------------------------------------------

    def close(self) -> str:
        """Land, stop the vehicle, record the patrol as complete or partial, release the drone; the status."""
        if self._closed:
            return self.status or "running"
        self._closed = True
        try:
            self._inner.close()  # land, then the vehicle
            self.status = self._finish_record()
        finally:
            self._outer.close()
        return self.status

    def _abort(self) -> None:
        """Land and let go after an error; the patrol stays ``running`` (resume re-flies what is missing)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._inner.close()
        finally:
            self._outer.close()

    def _finish_record(self) -> str:
        assert self.patrol_id is not None
        if self._localized:
            from rephoto import sitemap

            sitemap.record_health(self.mission, self.site_map.version, sum(self._localized) / len(self._localized),
                                  self.root)
        pid, archive = self.patrol_id, self.archive
        done = archive.archived_targets(pid)
        statuses = [archive.load_meta(pid, t.id).get("status") for t in self.mission.targets if t.id in done]
        complete = len(done) >= len(self.mission.targets) and all(s != "skipped" for s in statuses)
        return archive.finish_patrol(pid, "complete" if complete else "partial")["status"]

    def result(self, *, report: bool = True, reports: str | Path | None = None) -> PatrolResult:
        """The patrol's result (after ``close``), with its HTML/CSV report when ``report``."""
        from rephoto.report.csv import summary_rows

        assert self.patrol_id is not None and self._closed, "result() before close()"
        report_path = index_path = None
        if report:
            report_path, index_path = write_report(self.archive.root, self.patrol_id, reports_root(self.root, reports))
        status = self.status or self.archive.patrol_info(self.patrol_id).get("status", "running")
        return PatrolResult(self.patrol_id, status, self.archive.root, report_path, index_path,
                            summary_rows(self.archive, self.patrol_id), list(self.flown))

    def __enter__(self) -> PatrolSession:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abort()


def run_patrol(
    mission_path: str | Path,
    *,
    root: str | Path | None = None,
    reports: str | Path | None = None,
    resume: str | None = None,
    vehicle_url: str | None = None,
    config: PatrolConfig | None = None,
    deps: PatrolDeps | None = None,
    report: bool = True,
    on_target: Callable[[str, TargetRecord], None] | None = None,
    only: list[str] | None = None,
) -> PatrolResult:
    """Run (or resume) a patrol of the mission at ``mission_path``; see the module doc.

    ``root``: data folder (maps, archive, locks; default ``$REPHOTO_DATA`` or ``data/``);
    ``reports``: where the HTML/CSV go; ``vehicle_url``: fly a running vehicle instead of starting the
    mission's own simulator; ``only``: fly just these target ids (``rephoto fly``). Raises
    MissionError, PatrolBusy or PreflightError before anything flies.
    """
    with PatrolSession.open(mission_path, root=root, resume=resume, vehicle_url=vehicle_url, config=config,
                            deps=deps, on_target=on_target, only=only) as session:
        for t in session.todo:
            session.fly_one(t)
    return session.result(report=report, reports=reports)


def running_vehicle(url: str, timeout_s: float = 3.0) -> bool:
    """Whether a vehicle answers at ``url`` (a HEARTBEAT within ``timeout_s``)."""
    from rephoto.drone.client import Drone

    try:
        Drone.connect(url, timeout_s=timeout_s).close()
    except (LinkError, OSError):
        return False
    return True


def write_report(archive_dir: str | Path, patrol_id: str, out_dir: str | Path) -> tuple[Path, Path]:
    """The patrol's HTML + CSV report and the index across patrols: (report.html, index.html)."""
    from rephoto.report.html import build_index, build_report

    page = build_report(archive_dir, patrol_id, out_dir)
    return page, build_index(archive_dir, out_dir)


def resolve_patrol(root: str | Path | None, patrol_id: str) -> str:
    """``latest`` -> the newest patrol id of the archive; other ids are checked."""
    archive = Archive(archive_root(root))
    pids = archive.patrols()
    if patrol_id == "latest":
        if not pids:
            raise ConfigError(f"no patrols in {archive.root}")
        return pids[-1]
    if patrol_id not in pids:
        raise ConfigError(f"no patrol {patrol_id!r} in {archive.root}; latest: {', '.join(pids[-3:]) or '(none)'}")
    return patrol_id


def unfinished_patrol(root: str | Path | None, mission_name: str) -> str | None:
    """The newest patrol of ``mission_name`` that never finished (a crash left it ``running``), or None.

    What an automatic resume picks up: in an archive that several docks share, the newest patrol of the
    archive may be another mission's, and a patrol that ended (complete, partial) has nothing to resume."""
    archive = Archive(archive_root(root))
    for pid in reversed(archive.patrols()):
        info = archive.patrol_info(pid)
        if info.get("mission") == mission_name:
            return pid if info.get("status") == "running" else None
    return None


__all__ = [
    "PatrolBusy",
    "PatrolConfig",
    "PatrolDeps",
    "PatrolResult",
    "PatrolSession",
    "PreflightError",
    "TargetNotStarted",
    "Vehicle",
    "archive_root",
    "drone_key",
    "drone_lock",
    "fly_target",
    "open_vehicle",
    "patrol_config",
    "reports_root",
    "resolve_patrol",
    "run_patrol",
    "running_vehicle",
    "unfinished_patrol",
    "with_safety",
    "write_report",
]
