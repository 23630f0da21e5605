"""The ArduPilot-Copter-like MAVLink endpoint of the simulated vehicle (UDP, MAVLink 2).

It owns the :class:`~rephoto.sim.vehicle.Vehicle`, steps it on a :class:`SimClock` and speaks the
subset of ArduPilot's MAVLink interface that rephoto uses:

- HEARTBEAT at 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, Copter mode numbers);
- SET_MODE (acknowledged with a COMMAND_ACK for command 11, as ArduPilot does) and MAV_CMD_DO_SET_MODE;
- COMMAND_LONG / COMMAND_INT: arm/disarm, takeoff, land, RTL, change speed, condition yaw,
  SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, gimbal manager v2 pitch/yaw, mount control, image capture,
  camera zoom; every command answers a COMMAND_ACK;
- SET_POSITION_TARGET_LOCAL_NED in LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED
  (body frames: heading-relative velocity, position offset and yaw, as in ArduPilot);
- streams (LOCAL_POSITION_NED, ATTITUDE, SYS_STATUS, ...) at the rates SET_MESSAGE_INTERVAL asks;
- CAMERA_INFORMATION, VIDEO_STREAM_INFORMATION, CAMERA_IMAGE_CAPTURED for the camera service;
- a handful of parameters (PARAM_REQUEST_LIST / READ / SET) and TIMESYNC.

All times are sim time: ``time_boot_ms`` is the vehicle's clock, so a client measures simulated
flight time. Malformed packets and out-of-range values never stop the loop: they are dropped or
clamped and reported in STATUSTEXT.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from rephoto import geometry
from rephoto.drone import link
from rephoto.errors import ConfigError, LinkError
from rephoto.geometry import Intrinsics
from rephoto.sim.vehicle import SEVERITY_WARNING, Ack, Vehicle, VehicleState

logger = logging.getLogger(__name__)

EARTH_RADIUS_M = 6378137.0


class Camera(Protocol):
    """What the autopilot needs from ``rephoto.sim.camera_service.CameraService``."""

    @property
    def intrinsics(self) -> Intrinsics: ...
    @property
    def stream_url(self) -> str: ...
    def capture_still(self, timeout_s: float | None = None) -> tuple[int, str]: ...
    def set_zoom(self, factor: float) -> None: ...


@dataclass(frozen=True)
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
    )
    max_stream_hz: float = 100.0
    home_lat_deg: float = -35.363261  # ArduPilot SITL's default home (CMAC)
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
        if not (1 <= self.system_id <= 255 and 1 <= self.component_id <= 255):
            raise ConfigError(f"AutopilotConfig: bad ids {self.system_id}/{self.component_id}")
        if not (self.heartbeat_hz > 0 and self.max_stream_hz > 0 and self.poll_s > 0):
            raise ConfigError("AutopilotConfig: heartbeat_hz, max_stream_hz and poll_s must be > 0")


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


@dataclass
class _Capture:
    future: Future[tuple[int, str]]
    time_boot_ms: int
    state: VehicleState
    sender: tuple[int, int]


@dataclass
class _Stream:
    period_s: float
    next_s: float = 0.0


@dataclass(frozen=True)
class _Param:
    field: str | None  # VehicleConfig field it maps to (None: fixed value)
    scale: float = 1.0  # param = field × scale
    value: float = 0.0


PARAMS: dict[str, _Param] = {
    "SYSID_THISMAV": _Param(None, value=1.0),
    "FS_GCS_ENABLE": _Param("gcs_failsafe"),
    "FS_GCS_TIMEOUT": _Param("gcs_failsafe_timeout_s"),
    "WPNAV_SPEED": _Param("speed_xy_mps", 100.0),
    "WPNAV_SPEED_UP": _Param("speed_up_mps", 100.0),
    "WPNAV_SPEED_DN": _Param("speed_down_mps", 100.0),
    "WPNAV_ACCEL": _Param("accel_xy_mps2", 100.0),
    "LAND_SPEED": _Param("land_speed_mps", 100.0),
    "RTL_ALT": _Param("rtl_alt_m", 100.0),
    "RTL_LOIT_TIME": _Param("rtl_loiter_s", 1000.0),
    "ANGLE_MAX": _Param("angle_max_deg", 100.0),
    "DISARM_DELAY": _Param("disarm_delay_s"),
    "FENCE_ENABLE": _Param(None, value=1.0),
}


class Autopilot:
    """MAVLink front end of a :class:`Vehicle` on a :class:`link.UdpServerLink`.

    Everything runs on the thread that calls :meth:`run` (or :meth:`spin_once` in tests); other
    threads read :meth:`snapshot` and hand work in with :meth:`call_in_loop`.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        server: link.UdpServerLink,
        clock: SimClock | None = None,
        camera: Camera | None = None,
        config: AutopilotConfig | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.server = server
        self.clock = clock or SimClock()
        self.camera = camera
        self.config = config or AutopilotConfig()
        self._d = link.mavlink_dialect()
        self._mav = server.mav
        self._streams: dict[int, _Stream] = {}
        self._default_streams: dict[int, float] = {}
        for name, hz in self.config.default_streams:
            msg_id = self._msg_id(name)
            self._default_streams[msg_id] = hz
            self._streams[msg_id] = _Stream(1.0 / hz)
        self._streams[self._d.MAVLINK_MSG_ID_HEARTBEAT] = _Stream(1.0 / self.config.heartbeat_hz)
        self._senders: dict[int, Callable[[VehicleState], None]] = self._make_senders()
        self._snapshot = vehicle.state()
        self._calls: queue.Queue[tuple[Callable[[], Any], Future[Any]]] = queue.Queue()
        self._executor: ThreadPoolExecutor | None = None
        self._captures: list[_Capture] = []
        self._pending_shots: list[tuple[float, tuple[int, int]]] = []
        self._image_count = 0
        self._zoom = 1.0
        self._zoom_rate = 0.0
        self._gimbal_flags = 0
        self._last_sender: tuple[int, int] = (255, 0)
        self.handled = 0
        self._recent_acks: dict[tuple[Any, ...], int] = {}
        self._max_batch = max(1, round(0.05 / vehicle.config.dt_s))  # ≤ 50 ms of sim time per turn

    # ---- public -----------------------------------------------------------------------------

    def snapshot(self) -> VehicleState:
        """The latest vehicle state (thread-safe: an immutable object replaced each loop turn)."""
        return self._snapshot

    def call_in_loop(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        """Run ``fn`` on the loop thread between physics steps and return its result."""
        fut: Future[Any] = Future()
        self._calls.put((fn, fut))
        try:
            return fut.result(timeout=timeout_s)
        except TimeoutError as e:
            raise LinkError(f"autopilot loop did not run a request within {timeout_s} s") from e

    def run(self, stop_event: threading.Event) -> None:
        """Serve until ``stop_event`` is set."""
        self.clock.anchor(self.vehicle.time_s)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="capture")
        try:
            while not stop_event.is_set():
                self.spin_once()
        finally:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None

    def spin_once(self, max_steps: int | None = None) -> int:
        """One loop turn: take packets, step the physics up to the clock, send what is due.

        Returns the number of physics steps taken.
        """
        c = self.config
        dt = self.vehicle.config.dt_s
        uncapped = self.clock.speedup == 0
        wait = 0.0 if uncapped else c.poll_s
        if not uncapped and self.clock.target() - self.vehicle.time_s >= dt:
            wait = 0.0
        for msg, _addr in self.server.recv(wait):
            self._handle(msg)
        self._run_calls()
        if uncapped:
            n = max(1, round(0.005 / dt))  # 5 ms of sim time per turn (streams up to 200 Hz), then the network
        else:
            lag = self.clock.target() - self.vehicle.time_s
            if lag > c.max_lag_s:
                logger.warning("sim is %.2f s behind %.1f× real time: re-anchoring the clock", lag,
                               self.clock.speedup)
                self.clock.anchor(self.vehicle.time_s)
                lag = 0.0
            n = min(int(lag / dt), self._max_batch)  # catch up over several turns, serving the network
        if max_steps is not None:
            n = min(n, max_steps)
        for _ in range(n):
            self.vehicle.step()
            self._update_zoom(dt)
        self._snapshot = self.vehicle.state()
        self._service(self._snapshot)
        return n

    # ---- loop internals -----------------------------------------------------------------------

    def _run_calls(self) -> None:
        while True:
            try:
                fn, fut = self._calls.get_nowait()
            except queue.Empty:
                return
            try:
                fut.set_result(fn())
            except Exception as e:  # handed back to the caller's thread
                fut.set_exception(e)

    def _service(self, s: VehicleState) -> None:
        for severity, text in self.vehicle.pop_messages():
            self.statustext(severity, text)
        t = s.time_s
        for msg_id, st in self._streams.items():
            if t >= st.next_s:
                st.next_s = max(st.next_s + st.period_s, t) if st.next_s > 0 else t + st.period_s
                self._send_message(msg_id, s)
        self._fire_pending_shots(s)
        self._finish_captures()

    def _send_message(self, msg_id: int, s: VehicleState) -> bool:
        sender = self._senders.get(msg_id)
        if sender is None:
            return False
        sender(s)
        return True

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT (≤ 50 characters, as MAVLink's field)."""
        self._mav.statustext_send(severity, text.encode("utf-8", "replace")[:50])

    def _msg_id(self, name: str) -> int:
        msg_id = getattr(self._d, f"MAVLINK_MSG_ID_{name}", None)
        if msg_id is None:
            raise ConfigError(f"AutopilotConfig.default_streams: unknown message {name!r}")
        return int(msg_id)

    # ---- receiving ----------------------------------------------------------------------------

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        handler = getattr(self, "_on_" + t.lower(), None)
        if handler is None:
            return
        self.handled += 1
        try:
            handler(msg)
        except Exception as e:  # robustness boundary: no packet may stop the vehicle
            logger.warning("error handling %s: %s", t, e, exc_info=logger.isEnabledFor(logging.DEBUG))
            self.statustext(SEVERITY_WARNING, f"Bad {t}: {e}"[:50])

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        c = self.config
        if target_system not in (0, c.system_id):
            return False
        return target_component is None or target_component in (
            0, c.component_id, link.COMP_CAMERA, link.COMP_GIMBAL
        )

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.type == self._d.MAV_TYPE_GCS:
            self.vehicle.gcs_heartbeat()

    def _on_set_mode(self, msg: Any) -> None:
        if not self._for_us(msg.target_system):
            return
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if not msg.base_mode & self._d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._ack(self._d.MAVLINK_MSG_ID_SET_MODE, self._d.MAV_RESULT_DENIED, sender)
            return
        ack = self._set_mode_number(int(msg.custom_mode))
        self._ack(self._d.MAVLINK_MSG_ID_SET_MODE, self._result(ack), sender)

    def _set_mode_number(self, number: int) -> Ack:
        name = link.COPTER_MODE_NAMES.get(number)
        if name is None:
            self.statustext(SEVERITY_WARNING, f"Unknown mode {number}")
            return Ack("denied", f"unknown mode {number}")
        ack = self.vehicle.set_mode(name)
        if not ack.ok:
            self.statustext(SEVERITY_WARNING, f"Mode change to {name} failed: {ack.reason}"[:50])
        return ack

    def _on_command_long(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        key = (sender, int(msg.command), tuple(None if math.isnan(x) else x for x in p))
        if msg.confirmation > 0 and key in self._recent_acks:  # a retry whose ACK was lost: don't redo it
            self._ack(int(msg.command), self._recent_acks[key], sender)
            return
        result = self._command(int(msg.command), p, sender)
        self._recent_acks[key] = result
        if len(self._recent_acks) > 32:
            self._recent_acks.pop(next(iter(self._recent_acks)))

    def _on_command_int(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(int(msg.command), p, (msg.get_srcSystem(), msg.get_srcComponent()))

    def _command(self, cmd: int, p: list[float], sender: tuple[int, int]) -> int:
        self._last_sender = sender
        d = self._d
        handlers: dict[int, Callable[[list[float]], int]] = {
            d.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            d.MAV_CMD_NAV_TAKEOFF: lambda p: self._result(self.vehicle.takeoff(float(p[6]))),
            d.MAV_CMD_NAV_LAND: lambda p: self._result(self.vehicle.land()),
            d.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p: self._result(self.vehicle.rtl()),
            d.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            d.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            d.MAV_CMD_CONDITION_YAW: self._cmd_condition_yaw,
            d.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_message_interval,
            d.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            d.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p: self._request(d.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
            d.MAV_CMD_REQUEST_CAMERA_INFORMATION: lambda p: self._request(d.MAVLINK_MSG_ID_CAMERA_INFORMATION),
            d.MAV_CMD_REQUEST_CAMERA_SETTINGS: lambda p: self._request(d.MAVLINK_MSG_ID_CAMERA_SETTINGS),
            d.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS: lambda p: self._request(
                d.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS
            ),
            d.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: self._cmd_gimbal_pitchyaw,
            d.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: lambda p: d.MAV_RESULT_ACCEPTED,
            d.MAV_CMD_DO_MOUNT_CONTROL: self._cmd_mount_control,
            d.MAV_CMD_IMAGE_START_CAPTURE: self._cmd_image_start,
            d.MAV_CMD_IMAGE_STOP_CAPTURE: self._cmd_image_stop,
            d.MAV_CMD_SET_CAMERA_ZOOM: self._cmd_zoom,
            d.MAV_CMD_SET_CAMERA_MODE: lambda p: d.MAV_RESULT_ACCEPTED if self.camera else d.MAV_RESULT_UNSUPPORTED,
        }
        fn = handlers.get(cmd)
        if fn is None:
            result = d.MAV_RESULT_UNSUPPORTED
        elif not all(math.isfinite(x) or math.isnan(x) for x in p):
            self.statustext(SEVERITY_WARNING, f"Command {cmd}: parameter out of range")
            result = d.MAV_RESULT_DENIED
        else:
            result = fn(p)
        for severity, text in self.vehicle.pop_messages():  # the reason goes out before the ACK
            self.statustext(severity, text)
        self._ack(cmd, result, sender)
        return result

    def _ack(self, command: int, result: int, sender: tuple[int, int]) -> None:
        self._mav.command_ack_send(command, result, 0, 0, sender[0], sender[1])

    def _result(self, ack: Ack) -> int:
        d = self._d
        return {
            "accepted": d.MAV_RESULT_ACCEPTED,
            "denied": d.MAV_RESULT_DENIED,
            "failed": d.MAV_RESULT_FAILED,
            "temporarily_rejected": d.MAV_RESULT_TEMPORARILY_REJECTED,
            "unsupported": d.MAV_RESULT_UNSUPPORTED,
        }[ack.result]

    def _cmd_arm(self, p: list[float]) -> int:
        if p[0] == 1:
            return self._result(self.vehicle.arm(force=p[1] == 2989))
        if p[0] == 0:
            return self._result(self.vehicle.disarm(force=p[1] == 21196))
        return self._d.MAV_RESULT_DENIED

    def _cmd_set_mode(self, p: list[float]) -> int:
        if not int(p[0]) & self._d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._d.MAV_RESULT_DENIED
        return self._result(self._set_mode_number(int(p[1])))

    def _cmd_change_speed(self, p: list[float]) -> int:
        """param1 speed type (0 air, 1 ground: horizontal; 2 climb; 3 descent), param2 m/s (-2: the default;
        otherwise ≤ 0: no change), as Copter handles it in GUIDED."""
        axis = {0.0: "xy", 1.0: "xy", 2.0: "up", 3.0: "down"}.get(p[0])
        if axis is None:
            return self._d.MAV_RESULT_DENIED
        if p[1] == -2:
            return self._result(self.vehicle.set_speed(None, axis))
        if p[1] > 0:
            return self._result(self.vehicle.set_speed(float(p[1]), axis))
        return self._d.MAV_RESULT_ACCEPTED  # -1: no change

    def _cmd_condition_yaw(self, p: list[float]) -> int:
        direction = 0 if p[2] == 0 else (1 if p[2] > 0 else -1)
        return self._result(self.vehicle.set_yaw(math.radians(p[0]), relative=p[3] != 0, direction=direction))

    def _cmd_message_interval(self, p: list[float]) -> int:
        d = self._d
        msg_id, interval_us = int(p[0]), p[1]
        if msg_id not in self._senders:
            return d.MAV_RESULT_DENIED
        if interval_us < 0:
            self._streams.pop(msg_id, None)
            return d.MAV_RESULT_ACCEPTED
        if interval_us == 0:
            default = self._default_streams.get(msg_id)
            if msg_id == d.MAVLINK_MSG_ID_HEARTBEAT:
                default = self.config.heartbeat_hz
            if default is None:
                self._streams.pop(msg_id, None)
            else:
                self._streams[msg_id] = _Stream(1.0 / default)
            return d.MAV_RESULT_ACCEPTED
        period = interval_us / 1e6
        if period < 1.0 / self.config.max_stream_hz:
            self.statustext(SEVERITY_WARNING, f"Msg {msg_id} rate clamped to {self.config.max_stream_hz:.0f} Hz")
            period = 1.0 / self.config.max_stream_hz
        self._streams[msg_id] = _Stream(period)
        return d.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float]) -> int:
        return self._request(int(p[0]))

    def _request(self, msg_id: int) -> int:
        d = self._d
        camera_msgs = (
            d.MAVLINK_MSG_ID_CAMERA_INFORMATION,
            d.MAVLINK_MSG_ID_CAMERA_SETTINGS,
            d.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS,
            d.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
        )
        if msg_id in camera_msgs and self.camera is None:
            return d.MAV_RESULT_UNSUPPORTED
        if not self._send_message(msg_id, self._snapshot):
            return d.MAV_RESULT_DENIED
        return d.MAV_RESULT_ACCEPTED

    def _cmd_gimbal_pitchyaw(self, p: list[float]) -> int:
        return self._gimbal_pitch_deg(p[0], p[1], p[2], int(p[4]) if math.isfinite(p[4]) else 0)

    def _gimbal_pitch_deg(self, pitch_deg: float, yaw_deg: float, pitch_rate_dps: float, flags: int) -> int:
        d = self._d
        if math.isnan(pitch_deg):
            if not math.isnan(pitch_rate_dps):
                return d.MAV_RESULT_UNSUPPORTED  # rate control: not simulated
            return d.MAV_RESULT_ACCEPTED
        if not math.isnan(yaw_deg) and abs(yaw_deg) > 0.5:
            self.vehicle.say(SEVERITY_WARNING, "Gimbal: no yaw axis, yaw ignored", key="gimbal-yaw")
        self._gimbal_flags = flags
        return self._result(self.vehicle.set_gimbal_pitch(math.radians(pitch_deg)))

    def _on_gimbal_manager_set_pitchyaw(self, msg: Any) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._gimbal_pitch_deg(math.degrees(msg.pitch), math.degrees(msg.yaw), msg.pitch_rate, msg.flags)

    def _cmd_mount_control(self, p: list[float]) -> int:
        return self._gimbal_pitch_deg(p[0], p[2], math.nan, 0)

    def _cmd_image_start(self, p: list[float]) -> int:
        d = self._d
        if self.camera is None:
            return d.MAV_RESULT_UNSUPPORTED
        interval, count = float(p[1]), int(p[2]) if math.isfinite(p[2]) else 1
        if count == 0 or count > self.config.max_captures or interval < 0:
            self.statustext(SEVERITY_WARNING, f"Capture: count 1..{self.config.max_captures} only")
            return d.MAV_RESULT_DENIED
        t = self.vehicle.time_s
        self._pending_shots = [(t + i * interval, self._last_sender) for i in range(count)]
        return d.MAV_RESULT_ACCEPTED

    def _cmd_image_stop(self, p: list[float]) -> int:
        self._pending_shots = []
        return self._d.MAV_RESULT_ACCEPTED

    def _cmd_zoom(self, p: list[float]) -> int:
        d = self._d
        if self.camera is None:
            return d.MAV_RESULT_UNSUPPORTED
        kind, value = int(p[0]), float(p[1])
        zmax = self.config.zoom_max
        if kind == d.ZOOM_TYPE_RANGE:
            if not 0 <= value <= 100:
                self.statustext(SEVERITY_WARNING, "Zoom range clamped to 0..100")
            self._set_zoom(1.0 + (zmax - 1.0) * min(100.0, max(0.0, value)) / 100.0)
        elif kind == d.ZOOM_TYPE_CONTINUOUS:
            self._zoom_rate = 0.0 if value == 0 else math.copysign(self.config.zoom_rate_per_s, value)
        elif kind == d.ZOOM_TYPE_STEP:
            self._set_zoom(self._zoom + 0.25 * value)
        elif kind == d.ZOOM_TYPE_FOCAL_LENGTH:
            base_f = self._focal_mm(self.camera.intrinsics) / self._zoom
            self._set_zoom(value / base_f)
        else:
            return d.MAV_RESULT_DENIED
        return d.MAV_RESULT_ACCEPTED

    def _set_zoom(self, factor: float) -> None:
        zmax = self.config.zoom_max
        if not 1.0 <= factor <= zmax:
            self.vehicle.say(SEVERITY_WARNING, f"Zoom clamped to 1..{zmax:.0f}x", key="zoom-clamp")
        self._zoom = min(zmax, max(1.0, factor))
        if self.camera is not None:
            self.camera.set_zoom(self._zoom)

    def _update_zoom(self, dt: float) -> None:
        if self._zoom_rate != 0.0:
            z = self._zoom + self._zoom_rate * dt
            if not 1.0 <= z <= self.config.zoom_max:
                self._zoom_rate = 0.0
            self._set_zoom(min(self.config.zoom_max, max(1.0, z)))

    def _on_set_position_target_local_ned(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        d = self._d
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        s = self._snapshot
        body = frame in (d.MAV_FRAME_BODY_NED, d.MAV_FRAME_BODY_OFFSET_NED)
        offset = frame in (d.MAV_FRAME_LOCAL_OFFSET_NED, d.MAV_FRAME_BODY_NED, d.MAV_FRAME_BODY_OFFSET_NED)
        if frame not in (d.MAV_FRAME_LOCAL_NED, d.MAV_FRAME_LOCAL_OFFSET_NED) and not body:
            self.vehicle.say(SEVERITY_WARNING, f"Setpoint frame {frame} not supported", key="frame")
            return
        use_pos = not mask & link.IGNORE_POSITION
        use_vel = not mask & link.IGNORE_VELOCITY
        use_yaw = not mask & link.IGNORE_YAW
        use_rate = not mask & link.IGNORE_YAW_RATE
        if not mask & link.IGNORE_ACCEL and not use_pos and not use_vel:
            self.vehicle.say(SEVERITY_WARNING, "Acceleration setpoints not supported", key="accel")
            return
        values = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.yaw, msg.yaw_rate]
        if not all(math.isfinite(v) for v in values):
            self.vehicle.say(SEVERITY_WARNING, "Setpoint rejected: value not finite", key="nan")
            return
        pos = vel = None
        if use_pos:
            pos = np.array([msg.x, msg.y, msg.z], dtype=float)
            if body:
                pos = geometry.frd_to_ned(pos, s.est_yaw)
            if offset:
                pos = pos + s.est_position_ned
        if use_vel:
            vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            if body:
                vel = geometry.frd_to_ned(vel, s.est_yaw)
        yaw = None
        if use_yaw:
            yaw = float(msg.yaw) + (s.est_yaw if body else 0.0)
        rate = float(msg.yaw_rate) if use_rate and not use_yaw else None
        self.vehicle.set_position_target(pos, vel, yaw, rate)

    def _on_request_data_stream(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        d = self._d
        groups = {
            d.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "EXTENDED_SYS_STATE"),
            d.MAV_DATA_STREAM_POSITION: ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"),
            d.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
        }
        ids = [i for names in groups.values() for i in names] if msg.req_stream_id == d.MAV_DATA_STREAM_ALL \
            else list(groups.get(msg.req_stream_id, ()))
        for name in ids:
            msg_id = self._msg_id(name)
            if not msg.start_stop or msg.req_message_rate == 0:
                self._streams.pop(msg_id, None)
            else:
                hz = min(float(msg.req_message_rate), self.config.max_stream_hz)
                self._streams[msg_id] = _Stream(1.0 / hz)

    def _on_param_request_list(self, msg: Any) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            for i, name in enumerate(PARAMS):
                self._send_param(name, i)

    def _on_param_request_read(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        names = list(PARAMS)
        name = link.text_field(msg.param_id)
        if name in PARAMS:
            self._send_param(name, names.index(name))
        elif 0 <= msg.param_index < len(names):
            self._send_param(names[msg.param_index], msg.param_index)

    def _on_param_set(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = link.text_field(msg.param_id)
        par = PARAMS.get(name)
        if par is None:
            return  # as ArduPilot: unknown names are ignored
        if par.field is not None and math.isfinite(msg.param_value):
            current = getattr(self.vehicle.config, par.field)
            value: Any = msg.param_value / par.scale
            if isinstance(current, bool):
                value = bool(round(value))
            try:
                self.vehicle.config = replace(self.vehicle.config, **{par.field: value})
            except ConfigError as e:
                self.statustext(SEVERITY_WARNING, f"{name}: {e}"[:50])
        self._send_param(name, list(PARAMS).index(name))

    def _send_param(self, name: str, index: int) -> None:
        par = PARAMS[name]
        value = par.value if par.field is None else float(getattr(self.vehicle.config, par.field)) * par.scale
        self._mav.param_value_send(name.encode(), value, self._d.MAV_PARAM_TYPE_REAL32, len(PARAMS), index)

    def _on_timesync(self, msg: Any) -> None:
        if msg.tc1 == 0:
            self._mav.timesync_send(int(self.vehicle.time_s * 1e9), msg.ts1)

    # ---- camera -------------------------------------------------------------------------------

    def _fire_pending_shots(self, s: VehicleState) -> None:
        while self._pending_shots and self._pending_shots[0][0] <= s.time_s:
            _, sender = self._pending_shots.pop(0)
            if self.camera is None or self._executor is None:
                self.statustext(SEVERITY_WARNING, "Capture: camera not running")
                continue
            fut = self._executor.submit(self.camera.capture_still, self.config.capture_timeout_s)
            self._captures.append(_Capture(fut, int(s.time_s * 1000), s, sender))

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
                self.statustext(SEVERITY_WARNING, f"Capture failed: {e}"[:50])
                index, url, ok = -1, "", 0
            self._image_count += ok
            s = cap.state
            lat, lon = self._latlon(s.est_position_ned)
            q = _wxyz(geometry.rot_z(s.est_yaw) @ geometry.rot_y(s.gimbal_pitch))
            self._mav.camera_image_captured_send(
                cap.time_boot_ms, int(time.time() * 1e6), 0, lat, lon,
                int((self.config.home_alt_m - s.est_position_ned[2]) * 1000), int(-s.est_position_ned[2] * 1000),
                q, index, ok, url.encode()[:205],
            )
        self._captures = keep

    def _focal_mm(self, K: Intrinsics) -> float:
        return encode_camera_information(K, self.config.sensor_width_mm)[0]

    # ---- sending ------------------------------------------------------------------------------

    def _latlon(self, p_ned: np.ndarray) -> tuple[int, int]:
        c = self.config
        lat = c.home_lat_deg + math.degrees(p_ned[0] / EARTH_RADIUS_M)
        lon = c.home_lon_deg + math.degrees(p_ned[1] / (EARTH_RADIUS_M * math.cos(math.radians(c.home_lat_deg))))
        return round(lat * 1e7), round(lon * 1e7)

    def _make_senders(self) -> dict[int, Callable[[VehicleState], None]]:
        d = self._d
        return {
            d.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            d.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            d.MAVLINK_MSG_ID_SYSTEM_TIME: lambda s: self._mav.system_time_send(
                int(time.time() * 1e6), int(s.time_s * 1000)
            ),
            d.MAVLINK_MSG_ID_ATTITUDE: lambda s: self._mav.attitude_send(
                int(s.time_s * 1000), s.roll, s.pitch, s.est_yaw, s.roll_rate, s.pitch_rate, s.yaw_rate
            ),
            d.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lambda s: self._mav.local_position_ned_send(
                int(s.time_s * 1000), *map(float, s.est_position_ned), *map(float, s.est_velocity_ned)
            ),
            d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._send_global_position,
            d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_sys_state,
            d.MAVLINK_MSG_ID_BATTERY_STATUS: self._send_battery_status,
            d.MAVLINK_MSG_ID_HOME_POSITION: self._send_home,
            d.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
            d.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: self._send_gimbal_attitude,
            d.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION: self._send_gimbal_manager_information,
            d.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: lambda s: self._mav.gimbal_manager_status_send(
                int(s.time_s * 1000), self._gimbal_flags, 1, self._last_sender[0], self._last_sender[1], 0, 0
            ),
            d.MAVLINK_MSG_ID_CAMERA_INFORMATION: self._send_camera_information,
            d.MAVLINK_MSG_ID_CAMERA_SETTINGS: lambda s: self._mav.camera_settings_send(
                int(s.time_s * 1000), d.CAMERA_MODE_IMAGE,
                100.0 * (self._zoom - 1.0) / max(self.config.zoom_max - 1.0, 1e-9), -1.0,
            ),
            d.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS: lambda s: self._mav.camera_capture_status_send(
                int(s.time_s * 1000), 1 if self._captures else 0, 0, 0.0, 0, -1.0, self._image_count
            ),
            d.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION: self._send_video_stream_information,
        }

    def _send_heartbeat(self, s: VehicleState) -> None:
        d = self._d
        base = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_STABILIZE_ENABLED
        if s.mode in ("GUIDED", "RTL", "LAND"):
            base |= d.MAV_MODE_FLAG_GUIDED_ENABLED
        if s.armed:
            base |= d.MAV_MODE_FLAG_SAFETY_ARMED
        status = d.MAV_STATE_CRITICAL if s.failsafe else (d.MAV_STATE_ACTIVE if s.armed else d.MAV_STATE_STANDBY)
        self._mav.heartbeat_send(
            d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA, base, link.COPTER_MODES[s.mode], status, 3
        )

    def _send_sys_status(self, s: VehicleState) -> None:
        d = self._d
        names = (
            "3D_GYRO", "3D_ACCEL", "3D_MAG", "ABSOLUTE_PRESSURE", "GPS", "ANGULAR_RATE_CONTROL",
            "ATTITUDE_STABILIZATION", "YAW_POSITION", "Z_ALTITUDE_CONTROL", "XY_POSITION_CONTROL",
            "MOTOR_OUTPUTS", "GEOFENCE", "AHRS", "BATTERY",
        )
        bits = 0
        for n in names:
            bits |= int(getattr(d, "MAV_SYS_STATUS_SENSOR_" + n, 0))
        health = bits
        if not self.vehicle.fence.contains(s.position_ned):
            health &= ~int(d.MAV_SYS_STATUS_GEOFENCE)
        self._mav.sys_status_send(
            bits, bits, health, 200, int(s.battery_voltage * 1000), int(s.battery_current_a * 100),
            round(s.battery_remaining_pct), 0, 0, 0, 0, 0, 0,
        )

    def _send_global_position(self, s: VehicleState) -> None:
        p, v = s.est_position_ned, s.est_velocity_ned
        lat, lon = self._latlon(p)
        hdg = round(math.degrees(s.est_yaw) * 100) % 36000
        self._mav.global_position_int_send(
            int(s.time_s * 1000), lat, lon, int((self.config.home_alt_m - p[2]) * 1000), int(-p[2] * 1000),
            int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), hdg,
        )

    def _send_extended_sys_state(self, s: VehicleState) -> None:
        d = self._d
        if s.landed:
            state = d.MAV_LANDED_STATE_ON_GROUND
        elif s.mode == "LAND" or (s.mode == "RTL" and s.velocity_ned[2] > 0.2):
            state = d.MAV_LANDED_STATE_LANDING
        elif s.velocity_ned[2] < -0.2 and -s.position_ned[2] < 1.0:
            state = d.MAV_LANDED_STATE_TAKEOFF
        else:
            state = d.MAV_LANDED_STATE_IN_AIR
        self._mav.extended_sys_state_send(d.MAV_VTOL_STATE_MC, state)

    def _send_battery_status(self, s: VehicleState) -> None:
        d = self._d
        volts = [int(s.battery_voltage * 1000)] + [65535] * 9
        consumed = int((1.0 - s.battery_remaining_pct / 100.0) * self.vehicle.config.battery_capacity_mah)
        self._mav.battery_status_send(
            0, d.MAV_BATTERY_FUNCTION_ALL, d.MAV_BATTERY_TYPE_LIPO, 32767, volts, int(s.battery_current_a * 100),
            consumed, -1, round(s.battery_remaining_pct),
        )

    def _send_home(self, s: VehicleState) -> None:
        lat, lon = self._latlon(s.home_ned)
        h = s.home_ned
        self._mav.home_position_send(
            lat, lon, int((self.config.home_alt_m - h[2]) * 1000), float(h[0]), float(h[1]), float(h[2]),
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(s.time_s * 1e6),
        )

    def _send_autopilot_version(self, s: VehicleState) -> None:
        d = self._d
        caps = 0
        for n in ("MAVLINK2", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT", "PARAM_FLOAT"):
            caps |= int(getattr(d, "MAV_PROTOCOL_CAPABILITY_" + n, 0))
        version = (4 << 24) | (5 << 16) | (7 << 8) | 255  # "4.5.7 official", what SITL reports today
        self._mav.autopilot_version_send(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    def _send_gimbal_attitude(self, s: VehicleState) -> None:
        d = self._d
        flags = d.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | d.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
        flags |= getattr(d, "GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME", 0)
        half = 0.5 * s.gimbal_pitch
        q = [math.cos(half), 0.0, math.sin(half), 0.0]  # (w, x, y, z): pitch about the body's right axis
        nan = float("nan")
        self._mav.gimbal_device_attitude_status_send(
            0, 0, int(s.time_s * 1000), flags, q, nan, nan, nan, 0, s.est_yaw, nan, 1
        )

    def _send_gimbal_manager_information(self, s: VehicleState) -> None:
        d = self._d
        caps = d.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS | d.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_LOCK
        vc = self.vehicle.config
        self._mav.gimbal_manager_information_send(
            int(s.time_s * 1000), caps, 1, 0.0, 0.0,
            math.radians(vc.gimbal_pitch_min_deg), math.radians(vc.gimbal_pitch_max_deg), 0.0, 0.0,
        )

    def _send_camera_information(self, s: VehicleState) -> None:
        if self.camera is None:
            return
        d = self._d
        K = self.camera.intrinsics
        c = self.config
        focal, width_mm, height_mm = encode_camera_information(K, c.sensor_width_mm)
        flags = d.CAMERA_CAP_FLAGS_CAPTURE_IMAGE | d.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
        flags |= getattr(d, "CAMERA_CAP_FLAGS_HAS_BASIC_ZOOM", 0)
        self._mav.camera_information_send(
            int(s.time_s * 1000), _bytes32(c.camera_vendor), _bytes32(c.camera_model), 1, focal,
            width_mm, height_mm, K.width, K.height, 0, flags, 0, b"", 1, 0,
        )

    def _send_video_stream_information(self, s: VehicleState) -> None:
        if self.camera is None:
            return
        d = self._d
        K = self.camera.intrinsics
        self._mav.video_stream_information_send(
            1, 1, d.VIDEO_STREAM_TYPE_TCP_MPEG,
            d.VIDEO_STREAM_STATUS_FLAGS_RUNNING, 0.0, K.width, K.height, 0, 0,
            round(math.degrees(K.hfov)), b"sim", self.camera.stream_url.encode()[:160],
        )


def _bytes32(text: str) -> list[int]:
    b = text.encode()[:32]
    return list(b) + [0] * (32 - len(b))


def _wxyz(R: np.ndarray) -> list[float]:
    x, y, z, w = geometry.quaternion_xyzw(R)
    return [float(w), float(x), float(y), float(z)]


def encode_camera_information(K: Intrinsics, sensor_width_mm: float) -> tuple[float, float, float]:
    """(focal length mm, sensor width mm, sensor height mm) that encode ``K`` (centred principal point)."""
    pitch_h = sensor_width_mm / K.width
    focal = K.fx * pitch_h
    return focal, sensor_width_mm, K.height * focal / K.fy



@contextlib.contextmanager
def running(autopilot: Autopilot, join_timeout_s: float = 5.0) -> Iterator[Autopilot]:
    """Run ``autopilot`` on a background thread for the ``with`` block; stops it and closes its link."""
    stop = threading.Event()
    thread = threading.Thread(target=autopilot.run, args=(stop,), name="autopilot", daemon=True)
    thread.start()
    try:
        yield autopilot
    finally:
        stop.set()
        thread.join(join_timeout_s)
        if thread.is_alive():
            logger.warning("autopilot thread did not stop within %.1f s", join_timeout_s)
        autopilot.server.close()
