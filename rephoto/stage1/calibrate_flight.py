"""Drone-frame calibration flight (paper Eq. 1–2): the paper's four shots, localized, solved, stored with the map.

From where the drone hovers it takes the original shot, then flies each of three body-frame moves and
back, shooting at each offset: by default +``step_m`` right, up and forward (the paper's), or the moves a
``CalibrationPlan`` chose from the map (± directions, shorter where room is short). Each move after the first
also gets a shot just before it, where it starts, and is measured from there: the position estimate wanders
(GNSS), and only the move's own seconds of wander then count. The shots are localized in the map and
``calibration.solve_calibration_moves`` solves M = s·R and X_o; the result goes into the map version folder
as ``calibration.json``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.errors import CalibrationShotFailed, ConfigError, LocalizationFailed, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1 import mapstore
from rephoto.stage1.calibration import DroneFrameCalibration, frd_to_ruf, save_calibration, solve_calibration_moves
from rephoto.stage1.coarse import CameraSource, still_source

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class CalibrationFlightConfig:
    step_m: float = 1.0
    tries_per_shot: int = 3  # localization attempts per shot (a fresh frame each)
    move_timeout_s: float = 60.0
    # refuse a calibration whose largest fit residual is larger: outdoors the position estimate wanders
    # (GNSS without RTK) by up to ~0.2 m over one 1 m move, so 0.25 m refused good campus calibrations
    # (0.258 m measured); 0.4 m still refuses a shot that localized wrongly
    max_residual_m: float = 0.4
    # Room for the moves, checked against the map's points: a short probe move right gives the map's
    # scale, then every move's swept tube (``room_clearance_m`` around it, 25 % longer) must hold fewer
    # than ``room_max_points`` map points. None: no check (a map without points is not checked either).
    room_probe_m: float | None = 0.3
    room_clearance_m: float = 0.5
    room_max_points: int = 3

    def __post_init__(self) -> None:
        check_fields(self, {"step_m": self.step_m > 0, "tries_per_shot": self.tries_per_shot >= 1})


def _localized(source: CameraSource, localizer: Any, K: Intrinsics | None, what: str,
               config: CalibrationFlightConfig, where: str = "") -> Pose:
    last: Exception | None = None
    for _ in range(config.tries_per_shot):
        try:
            return localizer.localize(source(), K).pose
        except LocalizationFailed as e:
            last = e
    raise CalibrationShotFailed(
        f"calibration shot '{what}'{where} did not localize in {config.tries_per_shot} tries ({last}): the map has "
        "too few photos of what the camera sees there; photograph that view from a few positions and headings "
        "and rebuild the map, or calibrate in good light with: rephoto map calibrate --mission M")


# the paper's moves, as (name, body FRD unit vector)
MOVES = (("right", (0.0, 1.0, 0.0)), ("up", (0.0, 0.0, -1.0)), ("forward", (1.0, 0.0, 0.0)))
Move = tuple[str, tuple[float, float, float]]  # (name, body FRD metres)
# each body move's direction in the camera's axes (x right, y down, z forward), gimbal pitch ignored:
# the tube's margin covers it
_CAMERA_AXES = {"right": (1.0, 0.0, 0.0), "up": (0.0, -1.0, 0.0), "forward": (0.0, 0.0, 1.0)}


def map_points(map_dir: Path) -> np.ndarray | None:
    """P×3 points of the map's model (map frame), or None when the version has no model."""
    from rephoto.stage1.colmap import pycolmap

    sparse = mapstore.resolve(Path(map_dir)) / "sparse"
    if not (sparse / "points3D.bin").is_file() and not (sparse / "points3D.txt").is_file():
        return None
    rec = pycolmap.Reconstruction(str(sparse))
    return np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)


def blocked_moves(points: np.ndarray, pose0: Pose, scale: float, step_m: float, clearance_m: float,
                  max_points: int) -> dict[str, int]:
    """{move: map points in its way} for the moves with ``max_points`` or more points within
    ``clearance_m`` of the segment it sweeps (25 % longer than ``step_m``); ``scale``: map units per metre."""
    c0 = pose0.center
    out = {}
    for name, axis in _CAMERA_AXES.items():
        seg = pose0.R.T @ np.array(axis) * (1.25 * step_m * scale)
        t = np.clip((points - c0) @ seg / float(seg @ seg), 0.0, 1.0)
        dist = np.linalg.norm(points - (c0 + t[:, None] * seg), axis=1)
        n = int(np.count_nonzero(dist < clearance_m * scale))
        if n >= max_points:
            out[name] = n
    return out


def _check_room(drone: Any, source: CameraSource, localizer: Any, K: Intrinsics | None, map_dir: Path,
                pose0: Pose, config: CalibrationFlightConfig) -> None:
    """The probe move and the room check of ``CalibrationFlightConfig``; ConfigError when a move has no room."""
    points = map_points(map_dir) if config.room_probe_m is not None else None
    if points is None or not len(points):
        return
    probe = float(config.room_probe_m)
    start = np.asarray(drone.telemetry().position_ned, float)
    drone.move_body(0.0, probe, 0.0, timeout_s=config.move_timeout_s)
    try:
        flown = float(np.linalg.norm(np.asarray(drone.telemetry().position_ned, float) - start))
        pose = _localized(source, localizer, K, "probe", config)
    finally:
        drone.move_body(0.0, -probe, 0.0, timeout_s=config.move_timeout_s)
    scale = float(np.linalg.norm(pose.center - pose0.center)) / probe
    if not (0.5 * probe <= flown <= 2.0 * probe) or not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"the calibration's {probe:g} m probe move was not flown as commanded (telemetry "
                          f"{flown:.2f} m, map scale {scale:.3g}): no room check possible, nothing more flew")
    blocked = blocked_moves(points, pose0, scale, config.step_m, config.room_clearance_m, config.room_max_points)
    if blocked:
        what = ", ".join(f"{m} ({n} map points within {config.room_clearance_m:g} m)" for m, n in blocked.items())
        raise ConfigError(f"no room here for the calibration's {config.step_m:g} m moves: {what}; "
                          "take off somewhere with free space around")


def calibrate_in_flight(
    drone: Any,
    localizer: Any,
    K: Intrinsics | None,
    map_dir: Path,
    camera_source: CameraSource | None = None,
    config: CalibrationFlightConfig | None = None,
    moves: tuple[Move, ...] | None = None,
) -> DroneFrameCalibration:
    """Fly the calibration shots (four, and a start shot before the second and third moves), solve Eq. 1 and
    save it into the map's current version.

    ``drone``: a connected, airborne ``Drone`` in GUIDED (needs ``move_body``); ``camera_source``:
    () -> uint8 RGB H×W×3, by default stills through MAVLink; ``moves``: three independent body-frame
    moves (a plan's, whose room was checked on the map: no probe then), by default ``step_m`` along
    ``MOVES``. Raises CalibrationShotFailed if a shot will not localize, ConfigError if the solution is
    degenerate or its residual exceeds ``max_residual_m`` or a move has no room (``room_*``). Returns
    the calibration; the drone ends where it started.
    """
    config = config or CalibrationFlightConfig()
    source = camera_source or still_source(drone)
    poses = {"original": _localized(source, localizer, K, "original", config)}
    if moves is None:
        moves = tuple((name, tuple(config.step_m * x for x in unit)) for name, unit in MOVES)
        _check_room(drone, source, localizer, K, map_dir, poses["original"], config)
    ends = []
    for i, (what, frd) in enumerate(moves):
        # each move is measured from a shot just before it, where it starts: the position estimate wanders
        # (GNSS: decimetres over the half minute of all three moves), and only the move's own seconds count
        start = poses["original"] if i == 0 else _localized(source, localizer, K, f"before {what}", config)
        drone.move_body(*frd, timeout_s=config.move_timeout_s)
        try:
            poses[what] = _localized(source, localizer, K, what, config, f" ({_describe(frd)})")
        finally:
            drone.move_body(*(-x for x in frd), timeout_s=config.move_timeout_s)
        ends.append(poses["original"].center + (poses[what].center - start.center))
    ruf = frd_to_ruf(np.array([m for _, m in moves], dtype=np.float64))
    calib = solve_calibration_moves(poses["original"].center, ends, ruf)
    if calib.max_residual_m > config.max_residual_m:
        raise ConfigError(
            f"drone-frame calibration residual {calib.max_residual_m:.3f} m exceeds {config.max_residual_m} m "
            "(a shot localized badly or the moves were not flown); nothing was saved: fly it again in good light "
            "with: rephoto map calibrate --mission M"
        )
    path = save_calibration(calib, mapstore.resolve(Path(map_dir)))
    logger.info("drone-frame calibration saved to %s (s=%.4f, residual %.3f m)", path, calib.s, calib.residual_m)
    return calib


def _describe(frd: tuple[float, float, float]) -> str:
    """'0.75 m left' for a body FRD move along one axis."""
    names = (("forward", "back"), ("right", "left"), ("down", "up"))
    i = int(np.argmax(np.abs(frd)))
    return f"{abs(frd[i]):.2g} m {names[i][0] if frd[i] > 0 else names[i][1]}"
