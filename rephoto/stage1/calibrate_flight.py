"""Drone-frame calibration flight (paper Eq. 1–2): four shots, localized, solved, stored with the map.

From where the drone hovers it takes the original shot, then flies +``step_m`` right, back; +``step_m``
up, back; +``step_m`` forward, back (body-frame position moves through the MAVLink client), shooting
at each offset. The four shots are localized in the map and ``calibration.calibrate_from_poses``
solves M = s·R and X_o; the result goes into the map version folder as ``calibration.json``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rephoto.errors import ConfigError, LocalizationFailed
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1 import mapstore
from rephoto.stage1.calibration import DroneFrameCalibration, calibrate_from_poses, save_calibration
from rephoto.stage1.coarse import CameraSource, still_source

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CalibrationFlightConfig:
    step_m: float = 1.0
    tries_per_shot: int = 3  # localization attempts per shot (a fresh frame each)
    move_timeout_s: float = 60.0
    # refuse a calibration whose largest fit residual is larger: outdoors the position estimate wanders
    # (GNSS without RTK, 0.3 m std in the simulator) by ~0.2 m over one 1 m move, so 0.25 m refused good
    # campus calibrations (0.258 m measured); 0.4 m still refuses a shot that localized wrongly
    max_residual_m: float = 0.4

    def __post_init__(self) -> None:
        if self.step_m <= 0 or self.tries_per_shot < 1:
            raise ConfigError(f"CalibrationFlightConfig: step_m > 0 and tries_per_shot ≥ 1, got "
                              f"{self.step_m}, {self.tries_per_shot}")


def _localized(source: CameraSource, localizer: Any, K: Intrinsics | None, what: str,
               config: CalibrationFlightConfig) -> Pose:
    last: Exception | None = None
    for _ in range(config.tries_per_shot):
        try:
            return localizer.localize(source(), K).pose
        except LocalizationFailed as e:
            last = e
    raise LocalizationFailed(f"calibration shot '{what}' did not localize in {config.tries_per_shot} tries: {last}")


def calibrate_in_flight(
    drone: Any,
    localizer: Any,
    K: Intrinsics | None,
    map_dir: Path,
    camera_source: CameraSource | None = None,
    config: CalibrationFlightConfig | None = None,
) -> DroneFrameCalibration:
    """Fly the four calibration shots, solve Eq. 1 and save it into the map's current version.

    ``drone``: a connected, airborne ``Drone`` in GUIDED (needs ``move_body``); ``camera_source``:
    () -> uint8 RGB H×W×3, by default stills through MAVLink. Raises LocalizationFailed if a shot
    will not localize, ConfigError if the solution is degenerate or its residual exceeds
    ``max_residual_m``. Returns the calibration; the drone ends where it started.
    """
    config = config or CalibrationFlightConfig()
    source = camera_source or still_source(drone)
    d = config.step_m
    poses = {"original": _localized(source, localizer, K, "original", config)}
    for what, frd in (("right", (0.0, d, 0.0)), ("up", (0.0, 0.0, -d)), ("forward", (d, 0.0, 0.0))):
        drone.move_body(*frd, timeout_s=config.move_timeout_s)
        try:
            poses[what] = _localized(source, localizer, K, what, config)
        finally:
            drone.move_body(*(-x for x in frd), timeout_s=config.move_timeout_s)
    calib = calibrate_from_poses(poses["original"], poses["right"], poses["up"], poses["forward"], d)
    if calib.max_residual_m > config.max_residual_m:
        raise ConfigError(
            f"drone-frame calibration residual {calib.max_residual_m:.3f} m exceeds {config.max_residual_m} m "
            "(a shot localized badly or the moves were not flown)"
        )
    path = save_calibration(calib, mapstore.resolve(Path(map_dir)))
    logger.info("drone-frame calibration saved to %s (s=%.4f, residual %.3f m)", path, calib.s, calib.residual_m)
    return calib
