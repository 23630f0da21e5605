"""The ground station's identity, rates and tolerances (:class:`ClientConfig`, re-exported by ``drone.client``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rephoto.drone import link
from rephoto.errors import check_fields

_POSITIVE = ("heartbeat_hz", "command_timeout_s", "telemetry_hz", "status_hz", "position_tolerance_m",
             "yaw_tolerance_rad", "settle_speed_mps", "setpoint_resend_s", "max_time_scale",
             "capture_recheck_s", "request_recheck_s", "link_lost_s")


@dataclass(frozen=True, kw_only=True)
class ClientConfig:
    """Identity, rates and tolerances of the ground station."""

    source_system: int = 255
    source_component: int = link.COMP_MISSIONPLANNER
    heartbeat_hz: float = 1.0  # in vehicle time
    command_timeout_s: float = 1.0  # one attempt
    command_attempts: int = 5  # each lost to 10 % loss either way 19 % of the time: 5 tries fail 1 in 4,000
    telemetry_hz: float = 20.0  # LOCAL_POSITION_NED and ATTITUDE
    status_hz: float = 2.0  # SYS_STATUS, EXTENDED_SYS_STATE, gimbal attitude
    position_tolerance_m: float = 0.05
    yaw_tolerance_rad: float = math.radians(2.0)
    settle_speed_mps: float = 0.1
    setpoint_resend_s: float = 0.2  # position setpoints are re-sent this often (vehicle time; PX4 needs > 2 Hz)
    max_time_scale: float = 200.0  # cap on the measured vehicle-time / wall-time ratio
    statustext_keep: int = 1000
    capture_recheck_s: float = 1.5  # no CAMERA_IMAGE_CAPTURED this long (wall s) after a capture: ask for it again
    request_recheck_s: float = 1.0  # a requested message not here after this long (wall s): request it again
    link_lost_s: float = 8.0  # no HEARTBEAT for this long (wall s): waits for motion end with LinkError

    def __post_init__(self) -> None:
        check_fields(self, {name: math.isfinite(getattr(self, name)) and getattr(self, name) > 0
                            for name in _POSITIVE}, "must be a positive number")
        check_fields(self, {"command_attempts": self.command_attempts >= 1}, "must be ≥ 1")
