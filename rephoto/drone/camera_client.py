"""The camera and gimbal over MAVLink: the camera component, CAMERA_INFORMATION (:class:`CameraInfo`), the
video stream's URI, zoom, still captures confirmed by CAMERA_IMAGE_CAPTURED, and the gimbal's pitch
(gimbal manager v2). The stream itself is read by ``drone.video``; an IP camera's HTTP side by
``drone.camera``."""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rephoto.drone import link
from rephoto.drone.command_long import Commands
from rephoto.drone.core import DroneCore
from rephoto.drone.telemetry import TelemetryPlugin
from rephoto.errors import CameraError, ConfigError, LinkError, LinkTimeout
from rephoto.geometry import Intrinsics

logger = logging.getLogger(__name__)

NAN = float("nan")


@dataclass(frozen=True)
class CameraInfo:
    """CAMERA_INFORMATION: the lens and sensor, from which the pinhole intrinsics follow."""

    vendor: str
    model: str
    focal_length_mm: float
    sensor_width_mm: float
    sensor_height_mm: float
    width: int
    height: int
    flags: int

    def intrinsics(self) -> Intrinsics:
        """Pinhole intrinsics, principal point at the image centre (as a real camera reports it)."""
        if not (self.focal_length_mm > 0 and self.sensor_width_mm > 0 and self.sensor_height_mm > 0):
            raise CameraError(f"CAMERA_INFORMATION without focal length / sensor size: {self}")
        fx = self.focal_length_mm / self.sensor_width_mm * self.width
        fy = self.focal_length_mm / self.sensor_height_mm * self.height
        return Intrinsics(fx, fy, (self.width - 1) / 2.0, (self.height - 1) / 2.0, self.width, self.height)



class CameraClient:
    """The vehicle's camera and gimbal over the link of ``core``."""

    def __init__(self, core: DroneCore, commands: Commands, telemetry: TelemetryPlugin) -> None:
        self._core = core
        self._cmd = commands
        self._tel = telemetry
        self.gimbal_limits = (math.radians(-90.0), math.radians(30.0))
        # IMAGE_START_CAPTURE's sequence number (the camera drops a resent one): a random start, so that a
        # new client's first capture is not taken for a resend of the last client's
        self._capture_seq = random.randrange(1, 1 << 20)

    def probe_gimbal_limits(self) -> None:
        """The gimbal's pitch limits from GIMBAL_MANAGER_INFORMATION (kept at −90°..+30° when none comes)."""
        try:
            info = self._cmd.request_message(self._core.d.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION, timeout_s=0.5)
            self.gimbal_limits = (float(info.pitch_min), float(info.pitch_max))
        except LinkError:
            logger.debug("no GIMBAL_MANAGER_INFORMATION: assuming pitch limits −90°..+30°")

    def set_gimbal_pitch(self, pitch_rad: float, wait: bool = True, timeout_s: float = 5.0) -> None:
        """MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (gimbal manager v2): pitch (positive up), yaw ahead.

        With ``wait``, until the reported gimbal attitude is within 1° (of the clamped target).
        """
        if not math.isfinite(pitch_rad):
            raise ConfigError(f"gimbal pitch: must be finite, got {pitch_rad!r}")
        d = self._core.d
        deadline = time.monotonic() + timeout_s
        flags = d.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | d.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
        self._cmd.command_long(d.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
                               (math.degrees(pitch_rad), 0.0, NAN, NAN, flags, 0, 0), min(timeout_s, 3.0))
        if wait:
            lo, hi = self.gimbal_limits
            goal = min(hi, max(lo, pitch_rad))
            self._tel.wait_for(lambda t: abs(t.gimbal_pitch - goal) < math.radians(1.0),
                               max(0.1, deadline - time.monotonic()), f"gimbal pitch {math.degrees(goal):.1f}°")

    def _camera_target(self, wait_s: float = 3.0) -> int:
        """The camera's component: the one whose HEARTBEAT says MAV_TYPE_CAMERA. A camera on a companion
        computer is reached only through the autopilot's routing, so a command sent to the autopilot before
        the camera's first heartbeat is never answered: wait for one (bounded), then fall back to the
        autopilot (a vehicle that answers for its camera itself)."""
        deadline = time.monotonic() + wait_s
        with self._core.cond:
            while self._core.camera_component is None and time.monotonic() < deadline:
                self._core.cond.wait(max(0.0, min(0.1, deadline - time.monotonic())))
        return self._core.camera_component if self._core.camera_component is not None else self._core.target_component

    def camera_info(self, timeout_s: float = 5.0) -> CameraInfo:
        """CAMERA_INFORMATION (asked with MAV_CMD_REQUEST_MESSAGE)."""
        m = self._cmd.request_message(self._core.d.MAVLINK_MSG_ID_CAMERA_INFORMATION, timeout_s, self._camera_target())
        return CameraInfo(
            vendor=link.text_field(m.vendor_name),
            model=link.text_field(m.model_name),
            focal_length_mm=float(m.focal_length),
            sensor_width_mm=float(m.sensor_size_h),
            sensor_height_mm=float(m.sensor_size_v),
            width=int(m.resolution_h),
            height=int(m.resolution_v),
            flags=int(m.flags),
        )

    def video_stream_uri(self, timeout_s: float = 5.0) -> str:
        """The camera's video stream URI from VIDEO_STREAM_INFORMATION."""
        m = self._cmd.request_message(self._core.d.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION, timeout_s,
                                      self._camera_target())
        return link.text_field(m.uri)

    def set_zoom_range(self, percent: float) -> None:
        """MAV_CMD_SET_CAMERA_ZOOM, ZOOM_TYPE_RANGE: 0 = widest, 100 = longest focal length."""
        self._cmd.command_long(self._core.d.MAV_CMD_SET_CAMERA_ZOOM, (self._core.d.ZOOM_TYPE_RANGE, percent),
                               target_component=self._camera_target())

    def _await_captured(self, fresh: Callable[[], Any], deadline: float, timeout_s: float,
                        stale: Callable[[], str] = lambda: "") -> Any:
        """The CAMERA_IMAGE_CAPTURED ``fresh`` picks; every ``capture_recheck_s`` without it, the latest one is
        asked for again (MAV_CMD_REQUEST_MESSAGE, image -1), as on a lossy link it may have been dropped.
        On timeout, ``stale()`` says what arrived but was not taken."""
        d = self._core.d
        while True:
            wait = min(self._core.config.capture_recheck_s, deadline - time.monotonic())
            with self._core.cond:
                if self._core.cond.wait_for(lambda: fresh() is not None, max(0.0, wait)):
                    return fresh()
            if time.monotonic() >= deadline:
                raise LinkTimeout(f"no CAMERA_IMAGE_CAPTURED from {self._core.url} within {timeout_s:g} s{stale()}")
            self._core.send("command_long_send", self._core.target_system, self._camera_target(),
                            d.MAV_CMD_REQUEST_MESSAGE, 0, float(d.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED), -1.0,
                            0, 0, 0, 0, 0)

    def capture_still(self, timeout_s: float = 10.0) -> str:
        """MAV_CMD_IMAGE_START_CAPTURE (one image); waits for CAMERA_IMAGE_CAPTURED, returns file_url."""
        deadline = time.monotonic() + timeout_s
        with self._core.cond:
            mark = self._core.capture_serial
        # A capture that timed out earlier may still answer late: only take one shot after this request.
        sent_ms = 1000.0 * (self._tel.telemetry().time_s - 0.5)

        def fresh() -> Any:
            return next((m for n, m in self._core.captured if n > mark and not m.time_boot_ms < sent_ms), None)

        def stale() -> str:  # what came but was stamped before the request: an earlier capture's answer
            old = [m for n, m in self._core.captured if n > mark and m.time_boot_ms < sent_ms]
            if not old:
                return ""
            ago = (sent_ms + 500.0 - old[-1].time_boot_ms) / 1000.0
            return (f"; {len(old)} arrived stamped too early to be this one's (the latest image {old[-1].image_index}"
                    f" {ago:.2f} s before the request by the vehicle's clock)")

        self._capture_seq += 1
        self._cmd.command_long(self._core.d.MAV_CMD_IMAGE_START_CAPTURE, (0, 0, 1, self._capture_seq),
                               min(timeout_s, 5.0), self._camera_target())
        msg = self._await_captured(fresh, deadline, timeout_s, stale)
        if msg.capture_result != 1:
            raise CameraError(f"capture failed on the vehicle (image {msg.image_index}); see its STATUSTEXT")
        url = link.text_field(msg.file_url)
        if not url:
            raise CameraError(f"CAMERA_IMAGE_CAPTURED {msg.image_index} carries no file_url")
        return url
