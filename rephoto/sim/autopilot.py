"""The ArduPilot-Copter-like MAVLink endpoint of the simulated vehicle (UDP, MAVLink 2).

It owns the :class:`~rephoto.sim.vehicle.Vehicle`, steps it on a :class:`SimClock` and speaks the
subset of ArduPilot's MAVLink interface that rephoto uses:

- HEARTBEAT at 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, Copter mode numbers);
- SET_MODE (acknowledged with a COMMAND_ACK for command 11, as ArduPilot does) and MAV_CMD_DO_SET_MODE;
- COMMAND_LONG / COMMAND_INT: arm/disarm, takeoff, land, RTL, change speed, condition yaw,
  SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, GET_HOME_POSITION, gimbal manager v2 pitch/yaw, mount control,
  DO_REPOSITION (global frames, AMSL or above home), MISSION_START; every command answers a COMMAND_ACK;
- SET_POSITION_TARGET_LOCAL_NED in LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED
  (body frames: heading-relative velocity, position offset and yaw, as in ArduPilot), and
  SET_POSITION_TARGET_GLOBAL_INT;
- streams (LOCAL_POSITION_NED, ATTITUDE, ATTITUDE_QUATERNION, SYS_STATUS with its health bits, GPS_RAW_INT,
  VFR_HUD, HOME_POSITION, MISSION_CURRENT, ...) at the rates SET_MESSAGE_INTERVAL asks (see
  :mod:`rephoto.sim.telemetry_messages`); HOME_POSITION and GPS_GLOBAL_ORIGIN also when home changes;
- the mission protocol for the mission, fence and rally lists (:mod:`rephoto.sim.mission_protocol`): the
  fence's polygons and circles are enforced by the vehicle, the mission flies in AUTO
  (:mod:`rephoto.sim.mission_runner`);
- the camera as its own component 100 (:mod:`rephoto.sim.camera_component`);
- parameters (PARAM_REQUEST_LIST / READ / SET, integers typed as ArduPilot types them, cast to float),
  TIMESYNC, and a MAVFTP that answers every request with an ACK or NAK (:mod:`rephoto.sim.mavftp`);
- MAVLink 2 signing when the link has a key (:mod:`rephoto.drone.signing`).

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
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.drone import link
from rephoto.errors import ConfigError, LinkError
from rephoto.sim import mavftp
from rephoto.sim.camera_component import Camera, CameraComponent, encode_camera_information
from rephoto.sim.local_origin import EARTH_RADIUS_M, LocalOrigin, zones_from_fence_items
from rephoto.sim.mission_protocol import MissionItem, MissionServer
from rephoto.sim.mission_runner import MissionRunner
from rephoto.sim.telemetry_messages import TelemetryMessages
from rephoto.sim.vehicle import SEVERITY_WARNING, Ack, Vehicle, VehicleState

logger = logging.getLogger(__name__)

__all__ = ["EARTH_RADIUS_M", "Autopilot", "AutopilotConfig", "Camera", "SimClock", "encode_camera_information",
           "running"]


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
class _Stream:
    period_s: float
    next_s: float = 0.0


@dataclass(frozen=True)
class _Param:
    field: str | None  # VehicleConfig field it maps to (None: fixed value)
    scale: float = 1.0  # param = field × scale
    value: float = 0.0
    type: str = "REAL32"  # MAV_PARAM_TYPE_<type>, as ArduPilot declares it; integers travel cast to float


PARAMS: dict[str, _Param] = {
    "SYSID_THISMAV": _Param(None, value=1.0, type="INT16"),
    "FS_GCS_ENABLE": _Param("gcs_failsafe", type="INT8"),
    "FS_GCS_TIMEOUT": _Param("gcs_failsafe_timeout_s"),
    "WPNAV_SPEED": _Param("speed_xy_mps", 100.0),
    "WPNAV_SPEED_UP": _Param("speed_up_mps", 100.0),
    "WPNAV_SPEED_DN": _Param("speed_down_mps", 100.0),
    "WPNAV_ACCEL": _Param("accel_xy_mps2", 100.0),
    "LAND_SPEED": _Param("land_speed_mps", 100.0, type="INT16"),
    "RTL_ALT": _Param("rtl_alt_m", 100.0, type="INT32"),
    "RTL_LOIT_TIME": _Param("rtl_loiter_s", 1000.0, type="INT32"),
    "ANGLE_MAX": _Param("angle_max_deg", 100.0, type="INT16"),
    "DISARM_DELAY": _Param("disarm_delay_s", type="INT8"),
    "FS_OPTIONS": _Param("fs_options", type="INT32"),
    "GUID_TIMEOUT": _Param("velocity_timeout_s"),
    "FENCE_ENABLE": _Param("fence_enable", type="INT8"),
    "FENCE_TYPE": _Param("fence_type", type="INT8"),
    "FENCE_ACTION": _Param("fence_action", type="INT8"),
    "FENCE_ALT_MAX": _Param("fence_alt_max_m"),
    "ARMING_CHECK": _Param("arming_check", type="INT32"),
}


class Autopilot(TelemetryMessages):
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
        self.camera_component = CameraComponent(_CameraHost(self))
        self.missions = MissionServer(self._mav, self._d, self._on_mission_upload)
        self.mission_runner = MissionRunner(vehicle, self.missions, self._mav, self._d, self._global_to_ned)
        self._senders: dict[int, Callable[[VehicleState], None]] = {
            **self._make_senders(), **self.camera_component.senders()
        }
        self._snapshot = vehicle.state()
        self._calls: queue.Queue[tuple[Callable[[], Any], Future[Any]]] = queue.Queue()
        self._executor: ThreadPoolExecutor | None = None
        self._gimbal_flags = 0
        self._home_sent: tuple[float, ...] | None = None
        self.origin = LocalOrigin(self.config.home_lat_deg, self.config.home_lon_deg, self.config.home_alt_m)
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
            self.camera_component.step(dt)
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
        home = tuple(float(x) for x in s.home_ned)
        if home != self._home_sent and self.server.peers:  # HOME_POSITION on change (arming sets home)
            self._home_sent = home
            self._send_home(s)
            self._send_message(self._d.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, s)
        self.camera_component.service(s)
        self.missions.tick()
        self.mission_runner.tick(s)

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
        if handler is None and t.startswith("MISSION_"):
            handler = self._on_mission_message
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
        if name == "AUTO" and self.vehicle.mode != "AUTO":
            ack = self.mission_runner.start(self.missions.current_seq)
        else:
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
            self._ack(int(msg.command), self._recent_acks[key], sender, msg.target_component)
            return
        if int(msg.command) == self._d.MAV_CMD_DO_REPOSITION:  # COMMAND_LONG carries degrees, AMSL altitude
            result = self._reposition(self._d.MAV_FRAME_GLOBAL, p, p[4], p[5], sender)
        else:
            result = self._command(int(msg.command), p, sender, msg.target_component)
        self._recent_acks[key] = result
        if len(self._recent_acks) > 32:
            self._recent_acks.pop(next(iter(self._recent_acks)))

    def _on_command_int(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if int(msg.command) == self._d.MAV_CMD_DO_REPOSITION:
            self._reposition(int(msg.frame), p, msg.x * 1e-7, msg.y * 1e-7, sender)
            return
        self._command(int(msg.command), p, sender, msg.target_component)

    def _command(self, cmd: int, p: list[float], sender: tuple[int, int], target_component: int = 1) -> int:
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
            d.MAV_CMD_GET_HOME_POSITION: lambda p: self._request(d.MAVLINK_MSG_ID_HOME_POSITION),
            d.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: self._cmd_gimbal_pitchyaw,
            d.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: lambda p: d.MAV_RESULT_ACCEPTED,
            d.MAV_CMD_DO_MOUNT_CONTROL: self._cmd_mount_control,
            d.MAV_CMD_MISSION_START: lambda p: self._result(
                self.mission_runner.start(int(p[0]) if math.isfinite(p[0]) else 0)
            ),
            **self.camera_component.commands(),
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
        self._ack(cmd, result, sender, target_component)
        return result

    def _ack(self, command: int, result: int, sender: tuple[int, int], target_component: int = 1) -> None:
        """COMMAND_ACK from the component the command was addressed to (the camera answers its own)."""
        mav = self.camera_component.mav if target_component == link.COMP_CAMERA and self.camera else self._mav
        mav.command_ack_send(command, result, 0, 0, sender[0], sender[1])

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
        return self.camera_component.answer_request(p, self._request)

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

    # ---- global-frame targets ----------------------------------------------------------------

    def _global_to_ned(self, frame: int, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """NED estimate-frame point of a global position: MAV_FRAME_GLOBAL(_INT) altitudes are AMSL,
        GLOBAL_RELATIVE_ALT(_INT) ones above home. ConfigError for another frame or a bad coordinate."""
        d = self._d
        n, e = self.origin.north_east(lat_deg, lon_deg)
        if frame in (d.MAV_FRAME_GLOBAL, d.MAV_FRAME_GLOBAL_INT):
            down = self.origin.alt_m - alt_m
        elif frame in (d.MAV_FRAME_GLOBAL_RELATIVE_ALT, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            down = float(self._snapshot.home_ned[2]) - alt_m
        else:
            raise ConfigError(f"frame {link.enum_name('MAV_FRAME', frame)} not supported")
        if not math.isfinite(alt_m):
            raise ConfigError(f"altitude not finite: {alt_m!r}")
        return np.array([n, e, down])

    def _reposition(self, frame: int, p: list[float], lat_deg: float, lon_deg: float, sender: tuple[int, int]) -> int:
        """MAV_CMD_DO_REPOSITION: fly to a global position in GUIDED (entered first when param2 asks it with
        MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), at ground speed param1 (−1 or 0: the default), facing param4°
        (NaN: keep the heading)."""
        d = self._d
        cmd = d.MAV_CMD_DO_REPOSITION
        try:
            target = self._global_to_ned(frame, lat_deg, lon_deg, float(p[6]))
        except ConfigError as e:
            self.statustext(SEVERITY_WARNING, f"Reposition: {e}"[:50])
            self._ack(cmd, d.MAV_RESULT_DENIED, sender)
            return d.MAV_RESULT_DENIED
        flags = int(p[1]) if math.isfinite(p[1]) else 0
        ack = Ack("accepted")
        if self.vehicle.mode != "GUIDED" and flags & d.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
            ack = self.vehicle.set_mode("GUIDED")
        if ack.ok:
            yaw = math.radians(p[3]) if math.isfinite(p[3]) else None
            ack = self.vehicle.set_position_target(target, yaw=yaw, refuse_outside_fence=False)
        if ack.ok and math.isfinite(p[0]) and p[0] > 0:  # after the target, which restarts position control
            ack = self.vehicle.set_speed(float(p[0]), "xy")
        for severity, text in self.vehicle.pop_messages():
            self.statustext(severity, text)
        result = self._result(ack)
        self._ack(cmd, result, sender)
        return result

    def _on_set_position_target_global_int(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        try:
            pos = None
            if not mask & link.IGNORE_POSITION:
                pos = self._global_to_ned(int(msg.coordinate_frame), msg.lat_int * 1e-7, msg.lon_int * 1e-7, msg.alt)
            vel = None if mask & link.IGNORE_VELOCITY else np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        except ConfigError as e:
            self.vehicle.say(SEVERITY_WARNING, f"Setpoint rejected: {e}"[:50], key="global-frame")
            return
        yaw = None if mask & link.IGNORE_YAW else float(msg.yaw)
        rate = None if mask & link.IGNORE_YAW_RATE or yaw is not None else float(msg.yaw_rate)
        self.vehicle.set_position_target(pos, vel, yaw, rate)

    # ---- missions, fence, rally ---------------------------------------------------------------

    def _on_mission_message(self, msg: Any) -> None:
        if self._for_us(getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)):
            self.missions.handle(msg)

    def _on_mission_upload(self, mission_type: int, items: list[MissionItem]) -> int:
        """Check (and for a fence, apply) an uploaded list; its MAV_MISSION_RESULT."""
        d = self._d
        if mission_type != d.MAV_MISSION_TYPE_FENCE:
            return d.MAV_MISSION_ACCEPTED
        try:
            zones = zones_from_fence_items(items, self.origin, d)
        except ConfigError as e:
            self.statustext(SEVERITY_WARNING, "Fence validation failed")  # as the firmware says and answers
            logger.info("fence upload refused: %s", e)
            return d.MAV_MISSION_ERROR
        self.vehicle.set_zones(zones)
        return d.MAV_MISSION_ACCEPTED

    # ---- MAVFTP -------------------------------------------------------------------------------

    def _on_file_transfer_protocol(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        payload = mavftp.reply(msg.payload)
        if payload is not None:
            self._mav.file_transfer_protocol_send(0, msg.get_srcSystem(), msg.get_srcComponent(), payload)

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
            elif isinstance(current, int) and float(value).is_integer():
                value = int(value)
            try:
                if par.type != "REAL32" and not float(msg.param_value).is_integer():
                    raise ConfigError(f"{msg.param_value:g} is not an integer")
                self.vehicle.config = replace(self.vehicle.config, **{par.field: value})
            except ConfigError as e:
                self.statustext(SEVERITY_WARNING, f"{name}: {e}"[:50])
        self._send_param(name, list(PARAMS).index(name))

    def _send_param(self, name: str, index: int) -> None:
        par = PARAMS[name]
        value = par.value if par.field is None else float(getattr(self.vehicle.config, par.field)) * par.scale
        if par.type != "REAL32":
            value = float(round(value))
        ptype = getattr(self._d, "MAV_PARAM_TYPE_" + par.type)
        self._mav.param_value_send(name.encode(), value, ptype, len(PARAMS), index)

    def _on_timesync(self, msg: Any) -> None:
        if msg.tc1 == 0:
            self._mav.timesync_send(int(self.vehicle.time_s * 1e9), msg.ts1)

    # ---- sending ------------------------------------------------------------------------------

    def _latlon(self, p_ned: np.ndarray) -> tuple[int, int]:
        return self.origin.latlon_e7(p_ned)


class _CameraHost:
    """The autopilot as its camera component's :class:`~rephoto.sim.camera_component.CameraHost`: the camera
    and the capture executor are read when the component needs them (``run`` makes the executor, and
    ``sim serve`` sets ``camera`` after construction)."""

    def __init__(self, autopilot: Autopilot) -> None:
        self._ap = autopilot

    @property
    def dialect(self) -> Any:
        return self._ap._d

    @property
    def config(self) -> AutopilotConfig:
        return self._ap.config

    @property
    def camera(self) -> Camera | None:
        return self._ap.camera

    @property
    def executor(self) -> Executor | None:
        return self._ap._executor

    @property
    def time_s(self) -> float:
        return self._ap.vehicle.time_s

    def encoder(self, component_id: int) -> Any:
        return self._ap.server.encoder(component_id)

    def say(self, severity: int, text: str, key: str | None = None) -> None:
        self._ap.vehicle.say(severity, text, key=key)

    def statustext(self, severity: int, text: str) -> None:
        self._ap.statustext(severity, text)

    def request(self, msg_id: int) -> int:
        return self._ap._request(msg_id)

    def latlon_e7(self, p_ned: np.ndarray) -> tuple[int, int]:
        return self._ap._latlon(p_ned)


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
