"""``rephoto bench rephoto``'s trial flight: the vehicle airborne under a conditions preset, a trial's
start (teleported on our vehicle, flown to on the firmware), the stills and the live video the loop
reads, the drone-frame calibration, the localizer in flight, and where the kept photo was truly taken."""

from __future__ import annotations

import contextlib
import logging
import time
import zlib
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.bench.flight import climb, sim_vehicle
from rephoto.bench.rephoto_config import RephotoBenchConfig
from rephoto.bench.rephoto_setup import start_pose
from rephoto.errors import ConfigError
from rephoto.geometry import Intrinsics, Pose

logger = logging.getLogger(__name__)


def run_settings(config: RephotoBenchConfig, seed: int) -> dict[str, Any]:
    """What changes the world of a row besides its mode, recorded in it (the commit is added by ``run``)."""
    return {"calibration_conditions": config.calibration_conditions or config.conditions, "bench_seed": config.seed,
            "vehicle_seed": seed, "speedup": config.speedup, "start": config.start}


def place(drone: Any, truth: Any, start: tuple[np.ndarray, float, float], config: RephotoBenchConfig,
           settle_s: float = 0.3, clear: Any = None, seed: int | None = None) -> None:
    """Put the drone at a trial's start: flown there in GUIDED on the firmware, by its own estimate, as a
    patrol's transit arrives; on our vehicle teleported (set-up, not flight) to where such a flight ends.
    ``seed``: the trial's own noise (``trial_seed``), drawn first, so that the estimate's error at the start
    is the trial's.

    With ``config.start`` "transit" that is where the estimate puts ``start`` (the viewpoint), truly off by the
    estimate's error; with "near", ``start`` itself on our vehicle. ``clear(p)``: whether a true position is
    free of the site's geometry (a transit end inside it is pulled toward the viewpoint)."""
    p, yaw, pitch = start
    if seed is not None:
        truth.reseed(seed)
    if config.autopilot == "ardupilot":
        drone.goto_ned(np.asarray(p, float), yaw, timeout_s=60.0, tolerance_m=0.1)
        drone.set_gimbal_pitch(pitch, wait=True, timeout_s=10.0)
    elif config.start == "transit":
        truth.teleport(*transit_end(truth, start, clear))
    else:
        truth.teleport(p, yaw, pitch)
    drone.hover()
    time.sleep(settle_s)


Start = tuple[np.ndarray, float, float]  # (position NED, yaw, gimbal pitch)


def transit_end(truth: Any, start: Start, clear: Any = None) -> Start:
    """The true pose where a flight to ``start`` by the vehicle's own estimate ends: the position less the
    estimate's error now, the heading less the heading's error (the gimbal's pitch is its own)."""
    p, yaw, pitch = start
    s = truth.state()
    err = np.asarray(s["est_position_ned"], float) - np.asarray(s["position_ned"], float)
    for _ in range(8):
        if clear is None or clear(np.asarray(p, float) - err):
            break
        err = err * 0.7
    return np.asarray(p, float) - err, float(yaw) - (float(s["est_yaw"]) - float(s["yaw"])), float(pitch)


def live_video(drone: Any, info: Any, config: RephotoBenchConfig) -> Any:
    """() -> a stamped stream for capture on alignment: the announced RTP stream (one clock estimate for the
    flight) or the MJPEG one; None without a stream."""
    from rephoto.drone.camera import stamped_stream

    if config.video in ("mjpeg", "unstamped"):
        return (lambda: stamped_stream(info.stream)) if info.stream else None
    from rephoto.drone import video

    uri = drone.video_stream_uri()
    if not video.is_video_uri(uri):
        raise ConfigError(f"bench rephoto --video rtp: the camera announces {uri!r}, not an RTP or RTSP stream")
    clock, sync = video.vehicle_clock(drone), video.ClockSync()
    return lambda: video.stamped_stream(uri, clock=clock, sync=sync)


def vehicle_seed(config: RephotoBenchConfig, site: str, lighting: str, conditions: str) -> int:
    """The seed of one vehicle process: its own for each site, lighting and conditions (the noise of one
    flight is no rerun of another's), from the bench seed; recorded in every row it flies."""
    return config.seed + 5 + zlib.crc32(f"{site}/{lighting}/{conditions}".encode()) % 100_000


def trial_seed(config: RephotoBenchConfig, *key: object) -> int:
    """The seed of one trial's noise (wander, heading error, gusts), from the bench seed and the trial's
    ``key`` (site, lighting, trial, mode...): each trial an independent sample, recorded in its row."""
    return config.seed + zlib.crc32("/".join(map(str, key)).encode()) % 1_000_000_007


@contextlib.contextmanager
def airborne(site: str, lighting: str, config: RephotoBenchConfig, conditions: str) -> Iterator[tuple[Any, Any, Any]]:
    """A vehicle process under ``conditions``, connected, armed and hovering: (drone, truth, ready info)."""
    from rephoto.sim.serve import ServeConfig

    seed = vehicle_seed(config, site, lighting, conditions)
    rtp = ""
    if config.video == "rtp":
        from rephoto.bench.video import port_pair

        rtp = f"udp://127.0.0.1:{port_pair()}"
    serve = ServeConfig(site=site, lighting=lighting, mavlink="udpin:127.0.0.1:0", speedup=config.speedup,
                        seed=seed, conditions=conditions, flight_stack=config.autopilot, instance=None,
                        camera_rtp=rtp, camera_stamps=config.video != "unstamped")
    with sim_vehicle(serve) as (drone, truth, info):
        climb(drone, config.takeoff_m, ready_timeout_s=90.0)
        yield drone, truth, info
        drone.land()


def kept_photo_truth(shots: list[tuple[np.ndarray, int]], res: Any, truth: Any,
                     K: Intrinsics) -> tuple[Pose, Intrinsics]:
    """Where the kept photo was truly taken (its still's true pose and intrinsics), else where the drone is."""
    index = next((i for rgb, i in shots if rgb is res.final_image), None)
    return truth.still_truth(index) if index is not None else (truth.camera_pose(), K)


def recorded_stills(drone: Any, shots: list[tuple[np.ndarray, int]]) -> Any:
    """Stills over MAVLink, each recorded in ``shots`` with its index (for its true pose)."""
    from rephoto.drone.camera import fetch_still

    def source() -> np.ndarray:
        url = drone.capture_still(timeout_s=30.0)
        rgb = fetch_still(url, timeout_s=30.0)
        shots.append((rgb, int(url.rstrip("/").rsplit("/", 1)[-1].split(".")[0])))
        return rgb

    return source


def calibration_flight(site: Any, lighting: str, viewpoint: str, loc: Any, version: Path, K: Intrinsics,
                        tris: np.ndarray, survey_cfg: Any, rng: np.random.Generator, config: RephotoBenchConfig) -> Any:
    """The drone-frame calibration flown under ``config.calibration_conditions`` (calm air, as a user
    calibrates once and reuses the calibration), for flights under other conditions."""
    with airborne(site.name, lighting, config, config.calibration_conditions or config.conditions) as (
            drone, truth, _info):
        return calibrate(drone, truth, recorded_stills(drone, []), site, viewpoint, rng, config, survey_cfg, tris,
                          loc, K, version)


def calibrate(drone: Any, truth: Any, source: Any, site: Any, viewpoint: str, rng: np.random.Generator,
               config: RephotoBenchConfig, survey_cfg: Any, tris: np.ndarray, loc: Any, K: Intrinsics,
               version: Path) -> Any:
    """The calibration flight from a start near ``viewpoint`` with room for its moves on the site plan (so no
    probe against the map's points, as a simulator site's map build flies it)."""
    from rephoto.stage1.calibrate_flight import CalibrationFlightConfig, calibrate_in_flight

    place(drone, truth, start_pose(site, viewpoint, rng, config, survey_cfg, tris, True), replace(config, start="near"),
          settle_s=0.5)
    calib = calibrate_in_flight(drone, loc, K, version, camera_source=source,
                                config=CalibrationFlightConfig(room_probe_m=None))
    logger.info("bench rephoto %s: calibration s=%.3f, residual %.1f cm", site.name, calib.s, calib.residual_m * 100)
    return calib


def flight_localizer(version: Path, preset: Any, loc: Any) -> Any:
    """In flight the localizer runs in a worker process when there is one (the client's threads keep
    their heartbeat while SIFT holds the GIL); else the in-process one."""
    from contextlib import nullcontext

    try:
        from rephoto.stage1.localize_worker import LocalizerProcess
    except ImportError:
        return nullcontext(loc)
    return LocalizerProcess(version, preset)


__all__ = ["airborne", "calibrate", "calibration_flight", "flight_localizer", "kept_photo_truth", "live_video",
           "place", "recorded_stills", "run_settings", "transit_end", "trial_seed", "vehicle_seed"]
