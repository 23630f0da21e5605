"""The drone client: a small ground station over MAVLink 2 (ArduPilot Copter first, PX4 best effort).

``Drone.connect(url)`` opens the link (pymavlink URL syntax, e.g. ``udpout:127.0.0.1:14550``),
sends a HEARTBEAT at once (a ``udpin:`` vehicle learns its peer from the first packet) and waits,
bounded, for the vehicle's HEARTBEAT. A background thread receives telemetry; another sends the
ground station's HEARTBEAT at 1 Hz of *vehicle* time (the rate is scaled by how fast the vehicle's
``time_boot_ms`` runs against the wall clock, so a simulator under ``--speedup`` does not see a
heartbeat loss).

Every command waits for its COMMAND_ACK (retrying with a bumped ``confirmation``) and raises
:class:`~rephoto.errors.LinkTimeout` or :class:`~rephoto.errors.CommandRejected`. Every wait has a
timeout in wall-clock seconds.

Frames: positions and velocities are local NED (metres, m/s) as LOCAL_POSITION_NED reports them;
body offsets are FRD (forward, right, down) relative to the current heading. Angles are radians.

The client is a facade over small plugins, as MAVSDK arranges its own: :class:`~rephoto.drone.core.DroneCore`
(the link, its threads and the received state), :class:`~rephoto.drone.command_long.Commands` (COMMAND_LONG and its
ACK), :class:`~rephoto.drone.telemetry.TelemetryPlugin` (state, waits, readiness),
:class:`~rephoto.drone.params.Params`, :class:`~rephoto.drone.actions.Actions` (modes, arming, take-off,
landing), :class:`~rephoto.drone.offboard.Offboard` (setpoints and moves) and
:class:`~rephoto.drone.camera_client.CameraClient` (camera and gimbal). :class:`Drone`'s methods are theirs.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from typing import Any, TypeVar

from rephoto.drone import link, signing
from rephoto.drone.actions import Actions
from rephoto.drone.camera_client import CameraClient, CameraInfo
from rephoto.drone.client_config import ClientConfig
from rephoto.drone.command_long import Commands
from rephoto.drone.core import NAN, DroneCore
from rephoto.drone.offboard import Offboard
from rephoto.drone.params import Params
from rephoto.drone.telemetry import ModeEvent, Telemetry, TelemetryPlugin
from rephoto.errors import LinkError, LinkTimeout

__all__ = ["NAN", "CameraInfo", "ClientConfig", "Drone", "ModeEvent", "Telemetry"]

logger = logging.getLogger(__name__)

_F = TypeVar("_F", bound=Callable[..., Any])


def _via(plugin: str, method: _F) -> _F:
    """A :class:`Drone` method that calls ``method`` on its plugin ``plugin`` (same signature and docstring)."""

    @functools.wraps(method)
    def call(self: Drone, *args: Any, **kwargs: Any) -> Any:
        return getattr(getattr(self, plugin), method.__name__)(*args, **kwargs)

    return call  # type: ignore[return-value]


class Drone:
    """A connected vehicle. Use :meth:`connect`; close with :meth:`close` or a ``with`` block."""

    def __init__(self, conn: Any, url: str, config: ClientConfig) -> None:
        self._core = DroneCore(conn, url, config)
        self._commands = Commands(self._core)
        self._telemetry = TelemetryPlugin(self._core, self._commands)
        self._params = Params(self._core, self._telemetry)
        self._actions = Actions(self._core, self._commands, self._telemetry)
        self._offboard = Offboard(self._core, self._commands, self._telemetry)
        self._camera = CameraClient(self._core, self._commands, self._telemetry)

    # ---- connection -----------------------------------------------------------------------------

    @classmethod
    def connect(cls, url: str, timeout_s: float = 10.0, config: ClientConfig | None = None,
                signing_key: bytes | None = None) -> Drone:
        """Open ``url`` and wait up to ``timeout_s`` for the vehicle's HEARTBEAT; LinkTimeout if none.

        ``signing_key`` (32 bytes; None: from the environment, see :mod:`rephoto.drone.signing`) turns MAVLink 2
        signing on: every packet is signed and unsigned or wrongly signed packets from the vehicle are dropped.
        """
        config = config or ClientConfig()
        deadline = time.monotonic() + timeout_s
        key = signing_key if signing_key is not None else signing.load_key()
        conn = link.connect(url, config.source_system, config.source_component, timeout_s)
        if key is not None:
            signing.setup_connection(conn, key)
        drone = cls(conn, url, config)
        core = drone._core
        core.start()  # sends the first HEARTBEAT immediately
        try:
            with core.cond:
                if not core.cond.wait_for(lambda: core.hb_msg is not None, max(0.0, deadline - time.monotonic())):
                    raise LinkTimeout(f"no HEARTBEAT from a vehicle at {url} within {timeout_s:g} s")
            drone._after_connect(deadline)
        except BaseException:
            drone.close()
            raise
        return drone

    def _after_connect(self, deadline: float) -> None:
        core = self._core
        d = core.d
        c = core.config
        logger.info("connected to system %d (%s, %s) at %s", core.target_system,
                    link.enum_name("MAV_AUTOPILOT", core.mav_autopilot), link.enum_name("MAV_TYPE", core.mav_type),
                    core.url)
        rates = {
            d.MAVLINK_MSG_ID_LOCAL_POSITION_NED: c.telemetry_hz,
            d.MAVLINK_MSG_ID_ATTITUDE: c.telemetry_hz,
            d.MAVLINK_MSG_ID_SYS_STATUS: c.status_hz,
            d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: c.status_hz,
            d.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: c.status_hz,
        }
        for msg_id, hz in rates.items():
            try:
                self.set_message_interval(msg_id, hz, timeout_s=max(0.2, min(1.0, deadline - time.monotonic())))
            except LinkError as e:  # a vehicle may not stream everything: telemetry shows NaN there
                logger.warning("%s", e)
        try:  # ArduPilot's EKF health, for wait_ready (a vehicle without it: readiness goes by SYS_STATUS)
            self.set_message_interval(d.MAVLINK_MSG_ID_EKF_STATUS_REPORT, c.status_hz,
                                      timeout_s=max(0.2, min(1.0, deadline - time.monotonic())))
            core.ekf_stream = True
        except LinkError as e:
            logger.debug("no EKF_STATUS_REPORT stream: %s", e)
        self._camera.probe_gimbal_limits()
        with core.cond:
            core.cond.wait_for(lambda: core.pos is not None, max(0.0, min(2.0, deadline - time.monotonic())))

    def close(self) -> None:
        """Stop the threads (bounded joins) and close the link."""
        self._core.close()

    def __enter__(self) -> Drone:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stop_heartbeat(self) -> None:
        """Stop sending the ground-station HEARTBEAT (to exercise the vehicle's failsafe)."""
        self._core.stop_heartbeat()

    # ---- what the link knows --------------------------------------------------------------------

    @property
    def url(self) -> str:
        """The pymavlink URL this client opened."""
        return self._core.url

    @property
    def config(self) -> ClientConfig:
        return self._core.config

    @property
    def target_system(self) -> int:
        """The vehicle's system id (0 until its first HEARTBEAT)."""
        return self._core.target_system

    @property
    def target_component(self) -> int:
        """The autopilot's component id (0 until its first HEARTBEAT)."""
        return self._core.target_component

    @property
    def _d(self) -> Any:
        """The pymavlink dialect module (its MAV_* constants)."""
        return self._core.d

    @property
    def mode_changes(self) -> int:
        """How many flight-mode changes the vehicle's HEARTBEATs have shown (GUIDED → LOITER → GUIDED: 2)."""
        return self._core.mode_changes

    @property
    def time_scale(self) -> float:
        """Measured vehicle-time seconds per wall second (1 on a real vehicle, N under --speedup N)."""
        return self._core.time_scale

    @property
    def autopilot(self) -> str:
        """The autopilot its HEARTBEAT names, e.g. ``"MAV_AUTOPILOT_ARDUPILOTMEGA"``."""
        return link.enum_name("MAV_AUTOPILOT", self._core.mav_autopilot)

    @property
    def autopilot_id(self) -> int:
        """The HEARTBEAT's MAV_AUTOPILOT number (3: ArduPilot, 12: PX4)."""
        return int(self._core.mav_autopilot)

    # ---- messages -------------------------------------------------------------------------------

    def add_listener(self, fn: Callable[[str, Any], None]) -> None:
        """Call ``fn(direction, msg)`` for every MAVLink message sent (``"tx"``) and received (``"rx"``).

        It runs on the sending or the receiving thread: keep it short. Its exceptions are logged, never raised.
        """
        self._core.add_listener(fn)

    def remove_listener(self, fn: Callable[[str, Any], None]) -> None:
        self._core.remove_listener(fn)

    def send(self, method: str, *args: Any) -> None:
        """Send one MAVLink message by its pymavlink encoder name, e.g. ``send("mission_count_send", sys, comp,
        n, mission_type)`` (signed when signing is on; the listeners see it). LinkError when the send fails."""
        self._core.send(method, *args)

    _send = send

    # ---- the plugins' methods -------------------------------------------------------------------

    command_long = _via("_commands", Commands.command_long)
    set_message_interval = _via("_commands", Commands.set_message_interval)
    request_message = _via("_commands", Commands.request_message)

    telemetry = _via("_telemetry", TelemetryPlugin.telemetry)
    position_at = _via("_telemetry", TelemetryPlugin.position_at)
    yaw_at = _via("_telemetry", TelemetryPlugin.yaw_at)
    statustexts = _via("_telemetry", TelemetryPlugin.statustexts)
    mode_event = _via("_telemetry", TelemetryPlugin.mode_event)
    wait_for = _via("_telemetry", TelemetryPlugin.wait_for)
    wait_mode = _via("_telemetry", TelemetryPlugin.wait_mode)
    readiness = _via("_telemetry", TelemetryPlugin.readiness)
    prearm_texts = _via("_telemetry", TelemetryPlugin.prearm_texts)
    wait_ready = _via("_telemetry", TelemetryPlugin.wait_ready)

    set_param = _via("_params", Params.set_param)
    get_param = _via("_params", Params.get_param)
    set_link_loss_action = _via("_params", Params.set_link_loss_action)

    set_mode = _via("_actions", Actions.set_mode)
    arm = _via("_actions", Actions.arm)
    disarm = _via("_actions", Actions.disarm)
    takeoff = _via("_actions", Actions.takeoff)
    home_z = _via("_actions", Actions.home_z)
    land = _via("_actions", Actions.land)
    rtl = _via("_actions", Actions.rtl)

    set_speed = _via("_offboard", Offboard.set_speed)
    _setpoint = _via("_offboard", Offboard.send_setpoint)
    send_velocity_body = _via("_offboard", Offboard.send_velocity_body)
    send_velocity_ned = _via("_offboard", Offboard.send_velocity_ned)
    send_position_ned = _via("_offboard", Offboard.send_position_ned)
    hover = _via("_offboard", Offboard.hover)
    goto_ned = _via("_offboard", Offboard.goto_ned)
    move_body = _via("_offboard", Offboard.move_body)

    set_gimbal_pitch = _via("_camera", CameraClient.set_gimbal_pitch)
    camera_info = _via("_camera", CameraClient.camera_info)
    video_stream_uri = _via("_camera", CameraClient.video_stream_uri)
    set_zoom_range = _via("_camera", CameraClient.set_zoom_range)
    capture_still = _via("_camera", CameraClient.capture_still)

    def configure_link_loss(self, action: str, loss_timeout_s: float | None = None,
                            timeout_s: float = 5.0) -> Any:
        """:func:`rephoto.drone.failsafe.configure_link_loss` on this vehicle: the action, the loss timeout and
        (ArduPilot) FS_OPTIONS, each read back. Returns its LinkLossSettings."""
        from rephoto.drone.failsafe import configure_link_loss

        return configure_link_loss(self, action, loss_timeout_s, timeout_s)
