"""The simulated autopilot's settings (identity, message rates, camera description) and its sim clock."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from rephoto.errors import ConfigError, check_fields


@dataclass(frozen=True, kw_only=True)
class AutopilotConfig:
    """Identity, message rates and the camera description of the simulated autopilot."""

    system_id: int = 1
    component_id: int = 1
    heartbeat_hz: float = 1.0
    # Streams sent without being asked (message name, Hz); SET_MESSAGE_INTERVAL changes them.
    default_streams: tuple[tuple[str, float], ...] = (
        ("SYS_STATUS", 1.0),
        ("LOCAL_POSITION_NED", 4.0),
        ("ATTITUDE", 4.0),
        ("GLOBAL_POSITION_INT", 2.0),
        ("EXTENDED_SYS_STATE", 1.0),
        ("GIMBAL_DEVICE_ATTITUDE_STATUS", 2.0),
        ("GPS_RAW_INT", 2.0),
        ("VFR_HUD", 2.0),
        ("ATTITUDE_QUATERNION", 4.0),
        ("MISSION_CURRENT", 1.0),
        ("HOME_POSITION", 0.5),  # also sent when it changes and on request
    )
    max_stream_hz: float = 100.0
    home_lat_deg: float = -35.363261  # ArduPilot SITL's default home (CMAC); `sim serve` uses the site's geo_origin
    home_lon_deg: float = 149.165230
    home_alt_m: float = 584.0
    sensor_width_mm: float = 6.4  # CAMERA_INFORMATION encodes the intrinsics on this sensor
    camera_vendor: str = "rephoto"
    camera_model: str = "SimCam"
    zoom_max: float = 4.0
    zoom_rate_per_s: float = 1.0  # continuous zoom: focal-length factor per second
    capture_timeout_s: float = 20.0
    max_captures: int = 100  # per IMAGE_START_CAPTURE
    poll_s: float = 0.004  # longest sleep between loop turns (a packet wakes it earlier)
    max_lag_s: float = 1.0  # sim time allowed to lag the paced target before the clock re-anchors

    def __post_init__(self) -> None:
        check_fields(
            self,
            {
                "system_id": 1 <= self.system_id <= 255,
                "component_id": 1 <= self.component_id <= 255,
                "heartbeat_hz": self.heartbeat_hz > 0,
                "max_stream_hz": self.max_stream_hz > 0,
                "poll_s": self.poll_s > 0,
            },
        )


class SimClock:
    """Maps wall time to sim time: ``speedup`` × real time (ArduPilot SITL's --speedup).

    ``lockstep``: the physics steps at its fixed dt and sim time runs as fast as the CPU allows,
    capped at ``speedup`` × real time when ``speedup`` > 0 (0 = uncapped). Without lockstep the
    loop keeps to ``speedup`` × real time. Either way sim time only advances in whole physics steps.
    """

    def __init__(self, speedup: float = 1.0, lockstep: bool = False) -> None:
        if not math.isfinite(speedup) or speedup < 0 or (speedup == 0 and not lockstep):
            raise ConfigError(f"--speedup: must be > 0 (or 0 with --lockstep: uncapped), got {speedup!r}")
        self.speedup = float(speedup)
        self.lockstep = lockstep
        self._wall0 = time.monotonic()
        self._sim0 = 0.0

    def anchor(self, sim_t: float) -> None:
        self._wall0 = time.monotonic()
        self._sim0 = sim_t

    def target(self) -> float:
        """Sim time the loop should have reached now (inf when uncapped)."""
        if self.speedup == 0:
            return math.inf
        return self._sim0 + (time.monotonic() - self._wall0) * self.speedup
