"""The simulated camera's settings: what it looks at, its sensor, its network endpoint and streams."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rephoto.errors import check_fields
from rephoto.geometry import Intrinsics
from rephoto.sim.camera_model import CameraModelConfig
from rephoto.sim.rtp_video import RtpConfig


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    """The simulated camera: what it looks at, its sensor and its network endpoint."""

    site: str
    lighting: str
    changes: tuple[str, ...] = ()
    width: int = 640
    height: int = 480
    hfov_deg: float = 70.0
    fps: float = 10.0
    jpeg_quality: int = 90  # video stream
    host: str = "127.0.0.1"
    port: int = 0  # 0: any free port
    seed: int = 0
    # Render video frames while no one watches the stream (what a real camera does). Off: render only
    # while a stream client is connected or a snapshot is asked for, which saves a CPU core on a
    # software renderer. Stills are rendered on request either way.
    render_idle: bool = False
    still_jpeg_quality: int = 97
    model: CameraModelConfig = field(default_factory=CameraModelConfig)
    start_timeout_s: float = 120.0  # renderer start-up (site build, GL context)
    still_timeout_s: float = 20.0  # one still render
    max_stills: int = 1000  # oldest stills are dropped beyond this
    nominal_depth_m: float = 5.0  # scene depth for motion effects when the renderer gives no depth map
    # H.264 over RTP/UDP beside the MJPEG stream (None: off), e.g. RtpConfig(destination="udp://127.0.0.1:5600")
    rtp: RtpConfig | None = None
    # the scene's exposure value at ISO 100 for the auto-exposure's shutter (None: the site's under the
    # lighting preset, ``Lighting.ev100``); for a camera whose frames come from a test's render function
    ev100: float | None = None
    # send each MJPEG part's capture time (``X-Capture-Time``, vehicle seconds): a companion that stamps its
    # frames; off, a camera that does not (most MJPEG servers), whose latency the pipeline estimates itself
    capture_stamps: bool = True

    def __post_init__(self) -> None:
        checks = {
            "width": self.width >= 16,
            "height": self.height >= 16,
            "hfov_deg": 1.0 <= self.hfov_deg <= 170.0,
            "fps": 0.1 <= self.fps <= 120.0,
            "jpeg_quality": 1 <= self.jpeg_quality <= 100,
            "still_jpeg_quality": 1 <= self.still_jpeg_quality <= 100,
            "port": 0 <= self.port <= 65535,
            "max_stills": self.max_stills >= 1,
            "nominal_depth_m": math.isfinite(self.nominal_depth_m) and self.nominal_depth_m > 0,
        }
        check_fields(self, checks, "has a bad value")

    @property
    def base_intrinsics(self) -> Intrinsics:
        return Intrinsics.from_hfov(self.width, self.height, np.deg2rad(self.hfov_deg))
