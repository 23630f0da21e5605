"""The simulated vehicle's MAVLink camera: component 100 (MAV_COMP_ID_CAMERA) beside the autopilot on its link.

It sends its own HEARTBEAT (MAV_TYPE_CAMERA, 1 Hz of sim time), CAMERA_INFORMATION, CAMERA_SETTINGS,
CAMERA_CAPTURE_STATUS, VIDEO_STREAM_INFORMATION (H.264 over RTP/UDP when the camera sends it, else its MJPEG
over HTTP) and CAMERA_IMAGE_CAPTURED, and serves the camera commands
(image capture, zoom, camera mode, the camera REQUEST_* commands). The pixels come from the HTTP camera service
(:class:`Camera`); a capture renders on a worker thread and never blocks the loop. Commands addressed to the
autopilot (component 1) work too: the autopilot hands them here and answers them itself.

The component knows its system only as a :class:`CameraHost`, given at construction: the autopilot
(``rephoto.sim.autopilot``) and the companion computer beside the real firmware (``rephoto.sim.companion``) each
give it one. It imports neither.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from rephoto import geometry
from rephoto.drone import link
from rephoto.geometry import Intrinsics
from rephoto.sim.vehicle import SEVERITY_WARNING, VehicleState

logger = logging.getLogger(__name__)


class Camera(Protocol):
    """What the camera component needs from ``rephoto.sim.camera_service.CameraService``."""

    @property
    def intrinsics(self) -> Intrinsics: ...
    @property
    def stream_url(self) -> str: ...
    def capture_still(self, timeout_s: float | None = None) -> tuple[int, str]: ...
    def set_zoom(self, factor: float) -> None: ...
    # optional: ``video_streams() -> [(kind, uri), ...]``, kind "rtpudp" | "rtsp" | "mjpeg", first announced


class CameraSettings(Protocol):
    """The camera's description and limits the component reads (``rephoto.sim.autopilot.AutopilotConfig`` has them)."""

    @property
    def heartbeat_hz(self) -> float: ...
    @property
    def home_alt_m(self) -> float: ...
    @property
    def sensor_width_mm(self) -> float: ...
    @property
    def camera_vendor(self) -> str: ...
    @property
    def camera_model(self) -> str: ...
    @property
    def zoom_max(self) -> float: ...
    @property
    def zoom_rate_per_s(self) -> float: ...
    @property
    def capture_timeout_s(self) -> float: ...
    @property
    def max_captures(self) -> int: ...


class CameraHost(Protocol):
    """What the camera component needs of the system it is a component of (read when it needs them: the camera
    and the capture executor may come and go)."""

    @property
    def dialect(self) -> Any: ...  # the MAVLink dialect module (``link.mavlink_dialect()``)
    @property
    def config(self) -> CameraSettings: ...
    @property
    def camera(self) -> Camera | None: ...
    @property
    def executor(self) -> Executor | None: ...  # where captures render (None: not running)
    @property
    def time_s(self) -> float: ...  # the vehicle's sim time

    def encoder(self, component_id: int) -> Any: ...  # a MAVLink encoder sending as that component
    def say(self, severity: int, text: str, key: str | None = None) -> None: ...  # by key: rate-limited
    def statustext(self, severity: int, text: str) -> None: ...
    def request(self, msg_id: int) -> int: ...  # send message ``msg_id`` now; its MAV_RESULT
    def latlon_e7(self, p_ned: np.ndarray) -> tuple[int, int]: ...  # a NED point's latitude, longitude (degE7)


_KEEP_SENT = 64  # CAMERA_IMAGE_CAPTURED messages kept for a ground station that asks for one again
_RESENT_WITHIN_S = 10.0  # a capture command with the last one's sequence number within this is a resend


@dataclass
class _Capture:
    future: Future[tuple[int, str]]
    time_boot_ms: int
    state: VehicleState


def encode_camera_information(K: Intrinsics, sensor_width_mm: float) -> tuple[float, float, float]:
    """(focal length mm, sensor width mm, sensor height mm) that encode ``K`` (centred principal point)."""
    pitch_h = sensor_width_mm / K.width
    focal = K.fx * pitch_h
    return focal, sensor_width_mm, K.height * focal / K.fy


def _bytes32(text: str) -> list[int]:
    b = text.encode()[:32]
    return list(b) + [0] * (32 - len(b))


def _wxyz(R: np.ndarray) -> list[float]:
    x, y, z, w = geometry.quaternion_xyzw(R)
    return [float(w), float(x), float(y), float(z)]


class CameraComponent:
    """Component 100 of the host's system. Runs on the host's loop thread."""

    def __init__(self, host: CameraHost) -> None:
        self._host = host
        self._d = host.dialect
        self.mav = host.encoder(link.COMP_CAMERA)
        self._captures: list[_Capture] = []
        self._pending_shots: list[float] = []
        self._image_count = 0
        # IMAGE_START_CAPTURE's sequence number and when it came: the same one again soon after is a resent
        # command (its ACK was lost), and takes no second shot
        self._last_sequence = (0.0, -math.inf)
        self._sent: dict[int, tuple] = {}  # CAMERA_IMAGE_CAPTURED by image index, to send again on request
        self._zoom = 1.0
        self._zoom_rate = 0.0
        self._next_heartbeat_s = 0.0

    @property
    def camera(self) -> Camera | None:
        return self._host.camera

    # ---- the autopilot's hooks ----------------------------------------------------------------

    def commands(self) -> dict[int, Callable[[list[float]], int]]:
        d = self._d
        request = self._host.request
        return {
            d.MAV_CMD_REQUEST_CAMERA_INFORMATION: lambda p: request(d.MAVLINK_MSG_ID_CAMERA_INFORMATION),
            d.MAV_CMD_REQUEST_CAMERA_SETTINGS: lambda p: request(d.MAVLINK_MSG_ID_CAMERA_SETTINGS),
            d.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS: lambda p: request(d.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS),
            d.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION: lambda p: request(
                d.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION
            ),
            d.MAV_CMD_IMAGE_START_CAPTURE: self._cmd_image_start,
            d.MAV_CMD_IMAGE_STOP_CAPTURE: self._cmd_image_stop,
            d.MAV_CMD_SET_CAMERA_ZOOM: self._cmd_zoom,
            d.MAV_CMD_SET_CAMERA_MODE: lambda p: d.MAV_RESULT_ACCEPTED if self.camera else d.MAV_RESULT_UNSUPPORTED,
        }

    def senders(self) -> dict[int, Callable[[VehicleState], None]]:
        d = self._d
        return {
            d.MAVLINK_MSG_ID_CAMERA_INFORMATION: self._send_camera_information,
            d.MAVLINK_MSG_ID_CAMERA_SETTINGS: lambda s: self.mav.camera_settings_send(
                int(s.time_s * 1000), d.CAMERA_MODE_IMAGE,
                100.0 * (self._zoom - 1.0) / max(self._host.config.zoom_max - 1.0, 1e-9), -1.0,
            ),
            d.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS: lambda s: self.mav.camera_capture_status_send(
                int(s.time_s * 1000), 1 if self._captures else 0, 0, 0.0, 0, -1.0, self._image_count
            ),
            d.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION: self._send_video_stream_information,
        }

    def step(self, dt: float) -> None:
        if self._zoom_rate != 0.0:
            z = self._zoom + self._zoom_rate * dt
            if not 1.0 <= z <= self._host.config.zoom_max:
                self._zoom_rate = 0.0
            self._set_zoom(min(self._host.config.zoom_max, max(1.0, z)))

    def service(self, s: VehicleState) -> None:
        if self.camera is not None and s.time_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = s.time_s + 1.0 / self._host.config.heartbeat_hz
            d = self._d
            self.mav.heartbeat_send(d.MAV_TYPE_CAMERA, d.MAV_AUTOPILOT_INVALID, 0, 0, d.MAV_STATE_ACTIVE)
        self._fire_pending_shots(s)
        self._finish_captures()

    # ---- commands -----------------------------------------------------------------------------

    def _cmd_image_start(self, p: list[float]) -> int:
        d = self._d
        if self.camera is None:
            return d.MAV_RESULT_UNSUPPORTED
        interval, count = float(p[1]), int(p[2]) if math.isfinite(p[2]) else 1
        limit = self._host.config.max_captures
        if count == 0 or count > limit or interval < 0:
            self._host.statustext(SEVERITY_WARNING, f"Capture: count 1..{limit} only")
            return d.MAV_RESULT_DENIED
        sequence = float(p[3]) if math.isfinite(p[3]) else 0.0
        t = self._host.time_s
        last, at = self._last_sequence
        if sequence > 0 and sequence == last and t - at < _RESENT_WITHIN_S:
            return d.MAV_RESULT_ACCEPTED
        self._last_sequence = (sequence, t)
        self._pending_shots = [t + i * interval for i in range(count)]
        return d.MAV_RESULT_ACCEPTED

    def answer_request(self, params: list[float], other: Callable[[int], int]) -> int:
        """MAV_CMD_REQUEST_MESSAGE: CAMERA_IMAGE_CAPTURED again here (param 2: its index, -1 the latest), any
        other message by ``other(msg_id)``."""
        if int(params[0]) == self._d.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED:
            return self.resend_captured(int(params[1]) if math.isfinite(params[1]) else -1)
        return other(int(params[0]))

    def resend_captured(self, index: int) -> int:
        """MAV_CMD_REQUEST_MESSAGE for CAMERA_IMAGE_CAPTURED: image ``index`` again (-1: the latest), as the
        camera protocol lets a ground station recover one it missed."""
        d = self._d
        if self.camera is None:
            return d.MAV_RESULT_UNSUPPORTED
        key = max(self._sent, default=None) if index < 0 else index
        if key not in self._sent:
            return d.MAV_RESULT_DENIED
        self.mav.camera_image_captured_send(*self._sent[key])
        return d.MAV_RESULT_ACCEPTED

    def _cmd_image_stop(self, p: list[float]) -> int:
        self._pending_shots = []
        return self._d.MAV_RESULT_ACCEPTED

    def _cmd_zoom(self, p: list[float]) -> int:
        d = self._d
        if self.camera is None:
            return d.MAV_RESULT_UNSUPPORTED
        kind, value = int(p[0]), float(p[1])
        zmax = self._host.config.zoom_max
        if kind == d.ZOOM_TYPE_RANGE:
            if not 0 <= value <= 100:
                self._host.statustext(SEVERITY_WARNING, "Zoom range clamped to 0..100")
            self._set_zoom(1.0 + (zmax - 1.0) * min(100.0, max(0.0, value)) / 100.0)
        elif kind == d.ZOOM_TYPE_CONTINUOUS:
            self._zoom_rate = 0.0 if value == 0 else math.copysign(self._host.config.zoom_rate_per_s, value)
        elif kind == d.ZOOM_TYPE_STEP:
            self._set_zoom(self._zoom + 0.25 * value)
        elif kind == d.ZOOM_TYPE_FOCAL_LENGTH:
            base_f = self._focal_mm(self.camera.intrinsics) / self._zoom
            self._set_zoom(value / base_f)
        else:
            return d.MAV_RESULT_DENIED
        return d.MAV_RESULT_ACCEPTED

    def _set_zoom(self, factor: float) -> None:
        zmax = self._host.config.zoom_max
        if not 1.0 <= factor <= zmax:
            self._host.say(SEVERITY_WARNING, f"Zoom clamped to 1..{zmax:.0f}x", key="zoom-clamp")
        self._zoom = min(zmax, max(1.0, factor))
        if self.camera is not None:
            self.camera.set_zoom(self._zoom)

    def _focal_mm(self, K: Intrinsics) -> float:
        return encode_camera_information(K, self._host.config.sensor_width_mm)[0]

    # ---- captures -----------------------------------------------------------------------------

    def _fire_pending_shots(self, s: VehicleState) -> None:
        while self._pending_shots and self._pending_shots[0] <= s.time_s:
            self._pending_shots.pop(0)
            executor = self._host.executor
            if self.camera is None or executor is None:
                self._host.statustext(SEVERITY_WARNING, "Capture: camera not running")
                continue
            fut = executor.submit(self.camera.capture_still, self._host.config.capture_timeout_s)
            self._captures.append(_Capture(fut, int(s.time_s * 1000), s))

    def _finish_captures(self) -> None:
        keep = []
        for cap in self._captures:
            if not cap.future.done():
                keep.append(cap)
                continue
            try:
                index, url = cap.future.result()
                ok = 1
            except Exception as e:  # a failed render must not stop the vehicle
                logger.warning("still capture failed: %s", e)
                self._host.statustext(SEVERITY_WARNING, f"Capture failed: {e}"[:50])
                index, url, ok = -1, "", 0
            self._image_count += ok
            s = cap.state
            lat, lon = self._host.latlon_e7(s.est_position_ned)
            q = _wxyz(geometry.rot_z(s.est_yaw) @ geometry.rot_y(s.gimbal_pitch))
            fields = (cap.time_boot_ms, int(time.time() * 1e6), 0, lat, lon,
                      int((self._host.config.home_alt_m - s.est_position_ned[2]) * 1000),
                      int(-s.est_position_ned[2] * 1000), q, index, ok, url.encode()[:205])
            self.mav.camera_image_captured_send(*fields)
            if index >= 0:
                self._sent[index] = fields
                self._sent.pop(index - _KEEP_SENT, None)
        self._captures = keep

    # ---- messages -----------------------------------------------------------------------------

    def _send_camera_information(self, s: VehicleState) -> None:
        if self.camera is None:
            return
        d = self._d
        K = self.camera.intrinsics
        c = self._host.config
        focal, width_mm, height_mm = encode_camera_information(K, c.sensor_width_mm)
        flags = d.CAMERA_CAP_FLAGS_CAPTURE_IMAGE | d.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
        flags |= d.CAMERA_CAP_FLAGS_HAS_BASIC_ZOOM
        self.mav.camera_information_send(
            int(s.time_s * 1000), _bytes32(c.camera_vendor), _bytes32(c.camera_model), 1, focal,
            width_mm, height_mm, K.width, K.height, 0, flags, 0, b"", 1, 0,
        )

    def _send_video_stream_information(self, s: VehicleState) -> None:
        """The camera's first stream (H.264 over RTP/UDP when it sends one, else its MJPEG over HTTP), with
        ``count`` saying how many it has: the autopilot answers a request with one message, and a ground
        station that reads the first one (QGroundControl, the drone client) gets the one a real companion
        camera would announce."""
        if self.camera is None:
            return
        d = self._d
        K = self.camera.intrinsics
        streams = _streams(self.camera)
        kind, uri = streams[0]
        stream_type, encoding, name = {
            "rtpudp": (d.VIDEO_STREAM_TYPE_RTPUDP, d.VIDEO_STREAM_ENCODING_H264, b"sim-h264"),
            "rtsp": (d.VIDEO_STREAM_TYPE_RTSP, d.VIDEO_STREAM_ENCODING_H264, b"sim-h264"),
        }.get(kind, (d.VIDEO_STREAM_TYPE_TCP_MPEG, d.VIDEO_STREAM_ENCODING_UNKNOWN, b"sim"))
        fps = float(getattr(getattr(self.camera, "config", None), "fps", 0.0))
        self.mav.video_stream_information_send(
            1, len(streams), stream_type,
            d.VIDEO_STREAM_STATUS_FLAGS_RUNNING, fps, K.width, K.height, 0, 0,
            round(math.degrees(K.hfov)), name, uri.encode()[:160], encoding,
        )


def _streams(camera: Camera) -> list[tuple[str, str]]:
    """(kind, URI) of the camera's video streams, the one to announce first (a camera without
    ``video_streams``: its MJPEG stream)."""
    listed = getattr(camera, "video_streams", None)
    streams = list(listed()) if callable(listed) else []
    return streams or [("mjpeg", camera.stream_url)]
