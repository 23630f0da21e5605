"""The simulator's camera service in-process, posed by hand: stills exactly as the vehicle takes them.

For target photos and benchmarks (the renderer, exposure, noise and JPEG of the real camera path,
without a vehicle). ``shoot(pose)`` -> (uint8 RGB H×W×3, the pose it was rendered at).
"""

from __future__ import annotations

import logging

import numpy as np

from rephoto.errors import CameraError, RephotoError
from rephoto.geometry import Intrinsics, Pose

logger = logging.getLogger(__name__)


class PosedCamera:
    """``start_attempts`` > 1 retries a camera that did not start (a loaded machine's slow renderer)."""

    def __init__(self, site: str, lighting: str, seed: int, *, start_timeout_s: float = 120.0,
                 start_attempts: int = 1, capture_timeout_s: float = 60.0) -> None:
        from rephoto.sim.camera_service import CameraConfig, CameraService

        self._pose = Pose.identity()
        self.capture_timeout_s = capture_timeout_s
        cfg = CameraConfig(site=site, lighting=lighting, seed=seed, start_timeout_s=start_timeout_s)
        for attempt in range(1, start_attempts + 1):
            self.service = CameraService(cfg, lambda: self._pose)
            try:
                self.service.start()
                break
            except RephotoError as e:
                if attempt == start_attempts:
                    raise
                logger.warning("camera for %s/%s did not start (%s); once more", site, lighting, e)

    @property
    def K(self) -> Intrinsics:
        return self.service.intrinsics

    def shoot(self, pose: Pose) -> tuple[np.ndarray, Pose]:
        from rephoto.sim.camera_model import decode_jpeg

        self._pose = pose
        index, _ = self.service.capture_still(timeout_s=self.capture_timeout_s)
        jpeg = self.service.still_jpeg(index)
        if jpeg is None:
            raise CameraError(f"the simulator camera returned no still for capture {index}")
        return decode_jpeg(jpeg), self.service.truth_for_still(index).pose

    def close(self, timeout_s: float = 30.0) -> None:
        self.service.stop(timeout_s=timeout_s)
