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

The handlers are mixins, one module each: commands (:mod:`rephoto.sim.autopilot_commands`), position
targets (:mod:`rephoto.sim.autopilot_setpoints`), parameters (:mod:`rephoto.sim.autopilot_params`) and
telemetry (:mod:`rephoto.sim.telemetry_messages`); the settings and the clock are in
:mod:`rephoto.sim.autopilot_config`.

All times are sim time: ``time_boot_ms`` is the vehicle's clock, so a client measures simulated
flight time. Malformed packets and out-of-range values never stop the loop: they are dropped or
clamped and reported in STATUSTEXT.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from rephoto.drone import link
from rephoto.errors import ConfigError, LinkError
from rephoto.sim import mavftp
from rephoto.sim.autopilot_commands import CommandHandlers, Stream
from rephoto.sim.autopilot_config import AutopilotConfig, SimClock
from rephoto.sim.autopilot_params import PARAMS, ParameterProtocol
from rephoto.sim.autopilot_setpoints import SetpointHandlers
from rephoto.sim.camera_component import Camera, CameraComponent, encode_camera_information
from rephoto.sim.local_origin import EARTH_RADIUS_M, LocalOrigin, zones_from_fence_items
from rephoto.sim.mission_protocol import MissionItem, MissionServer
from rephoto.sim.mission_runner import MissionRunner
from rephoto.sim.telemetry_messages import TelemetryMessages
from rephoto.sim.vehicle import SEVERITY_WARNING, Vehicle, VehicleState

logger = logging.getLogger(__name__)

__all__ = [
    "EARTH_RADIUS_M",
    "PARAMS",
    "Autopilot",
    "AutopilotConfig",
    "Camera",
    "SimClock",
    "encode_camera_information",
    "running",
]


class Autopilot(CommandHandlers, SetpointHandlers, ParameterProtocol, TelemetryMessages):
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
        self._streams: dict[int, Stream] = {}
        self._default_streams: dict[int, float] = {}
        for name, hz in self.config.default_streams:
            msg_id = self._msg_id(name)
            self._default_streams[msg_id] = hz
            self._streams[msg_id] = Stream(1.0 / hz)
        self._streams[self._d.MAVLINK_MSG_ID_HEARTBEAT] = Stream(1.0 / self.config.heartbeat_hz)
        self.camera_component = CameraComponent(_CameraHost(self))
        self.missions = MissionServer(self._mav, self._d, self._on_mission_upload)
        self.mission_runner = MissionRunner(vehicle, self.missions, self._mav, self._d, self._global_to_ned)
        self._senders: dict[int, Callable[[VehicleState], None]] = {
            **self._make_senders(),
            **self.camera_component.senders(),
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
                logger.warning("sim is %.2f s behind %.1f× real time: re-anchoring the clock", lag, self.clock.speedup)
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
        return target_component is None or target_component in (0, c.component_id, link.COMP_CAMERA, link.COMP_GIMBAL)

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.type == self._d.MAV_TYPE_GCS:
            self.vehicle.gcs_heartbeat()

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
        ids = (
            [i for names in groups.values() for i in names]
            if msg.req_stream_id == d.MAV_DATA_STREAM_ALL
            else list(groups.get(msg.req_stream_id, ()))
        )
        for name in ids:
            msg_id = self._msg_id(name)
            if not msg.start_stop or msg.req_message_rate == 0:
                self._streams.pop(msg_id, None)
            else:
                hz = min(float(msg.req_message_rate), self.config.max_stream_hz)
                self._streams[msg_id] = Stream(1.0 / hz)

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
