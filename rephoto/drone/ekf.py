"""ArduPilot's EKF_STATUS_REPORT flags: whether the estimate is good enough to fly GUIDED, and their names."""

from __future__ import annotations

from typing import Any


def ekf_healthy(d: Any, flags: int) -> bool:
    """EKF_STATUS_REPORT flags a GUIDED flight needs: attitude, velocity, a vertical and a horizontal position
    (absolute or relative), and none of constant-position mode, uninitialised, GPS glitching."""
    need = d.EKF_ATTITUDE | d.EKF_VELOCITY_HORIZ | d.EKF_VELOCITY_VERT | d.EKF_POS_VERT_ABS
    bad = d.EKF_CONST_POS_MODE | d.EKF_UNINITIALIZED | d.EKF_GPS_GLITCHING
    return flags & need == need and bool(flags & (d.EKF_POS_HORIZ_ABS | d.EKF_POS_HORIZ_REL)) and not flags & bad


def ekf_flag_names(d: Any, flags: int) -> str:
    """EKF_STATUS_REPORT flags as names without the ``EKF_`` prefix, e.g. ``ATTITUDE|VELOCITY_HORIZ``."""
    names = [e.name.removeprefix("EKF_") for v, e in sorted(d.enums["EKF_STATUS_FLAGS"].items())
             if v and v & flags == v and e.name != "EKF_STATUS_FLAGS_ENUM_END"]
    return "|".join(names) or f"0x{flags:x}"
