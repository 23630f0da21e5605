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
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.drone import link, signing
from rephoto.errors import (
    CameraError,
    CommandRejected,
    ConfigError,
    LinkError,
    LinkTimeout,
    ModeChanged,
    UnknownParameter,
    VehicleNotReady,
)
from rephoto.geometry import Intrinsics

logger = logging.getLogger(__name__)

NAN = float("nan")


_MODE_FLAGS = 0x7F  # HEARTBEAT.base_mode without MAV_MODE_FLAG_SAFETY_ARMED
_UNSET = ""  # the mode this client wants before the first HEARTBEAT names the one it starts in


def _ekf_healthy(d: Any, flags: int) -> bool:
    """EKF_STATUS_REPORT flags a GUIDED flight needs: attitude, velocity, a vertical and a horizontal position
    (absolute or relative), and none of constant-position mode, uninitialised, GPS glitching."""
    need = d.EKF_ATTITUDE | d.EKF_VELOCITY_HORIZ | d.EKF_VELOCITY_VERT | d.EKF_POS_VERT_ABS
    bad = d.EKF_CONST_POS_MODE | d.EKF_UNINITIALIZED | d.EKF_GPS_GLITCHING
    return flags & need == need and bool(flags & (d.EKF_POS_HORIZ_ABS | d.EKF_POS_HORIZ_REL)) and not flags & bad


def _ekf_flag_names(d: Any, flags: int) -> str:
    """EKF_STATUS_REPORT flags as names without the ``EKF_`` prefix, e.g. ``ATTITUDE|VELOCITY_HORIZ``."""
    names = [e.name.removeprefix("EKF_") for v, e in sorted(d.enums["EKF_STATUS_FLAGS"].items())
             if v and v & flags == v and e.name != "EKF_STATUS_FLAGS_ENUM_END"]
    return "|".join(names) or f"0x{flags:x}"


def _same_value(a: float, b: float) -> bool:
    """Parameter values equal as a REAL32 carries them."""
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6)


@dataclass(frozen=True)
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
        for name in ("heartbeat_hz", "command_timeout_s", "telemetry_hz", "status_hz", "position_tolerance_m",
                     "yaw_tolerance_rad", "settle_speed_mps", "setpoint_resend_s", "max_time_scale",
                     "capture_recheck_s", "request_recheck_s", "link_lost_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ClientConfig.{name}: must be a positive number, got {v!r}")
        if self.command_attempts < 1:
            raise ConfigError(f"ClientConfig.command_attempts: must be ≥ 1, got {self.command_attempts}")


@dataclass(frozen=True)
class Telemetry:
    """The vehicle as its telemetry reports it. Arrays are shape (3,) float64; NaN where unknown."""

    time_s: float  # vehicle time (time_boot_ms of the last LOCAL_POSITION_NED), seconds
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    roll: float
    pitch: float
    yaw: float
    gimbal_pitch: float  # positive up
    armed: bool
    mode: str
    landed: bool | None  # from EXTENDED_SYS_STATE; None when the vehicle does not send it
    battery_voltage: float
    battery_remaining_pct: float  # −1 when unknown
    heartbeat_age_s: float  # wall seconds since the vehicle's last HEARTBEAT
    received_at: float  # time.monotonic() of the last position update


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


@dataclass(frozen=True, kw_only=True)
class ModeEvent:
    """A flight-mode change the vehicle made on its own (a failsafe, the fence, a pilot), with what it said."""

    from_mode: str
    to_mode: str
    wanted: str | None  # the mode this client had asked for
    texts: tuple[str, ...] = ()  # the vehicle's STATUSTEXTs from around the switch (its reason: "GCS Failsafe")

    def reason(self) -> str:
        """One line naming the mode, e.g. ``the vehicle switched to RTL on its own (GCS Failsafe)``."""
        said = f" ({'; '.join(self.texts[-3:])})" if self.texts else ""
        return f"the vehicle switched to {self.to_mode} on its own{said}"


class Drone:
    """A connected vehicle. Use :meth:`connect`; close with :meth:`close` or a ``with`` block."""

    def __init__(self, conn: Any, url: str, config: ClientConfig) -> None:
        self._conn = conn
        self.url = url
        self.config = config
        self._d = link.mavlink_dialect()
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._hb_stop = threading.Event()
        self.target_system = 0
        self.target_component = 0
        self._camera_component: int | None = None
        self._autopilot = self._d.MAV_AUTOPILOT_GENERIC
        self._mav_type = self._d.MAV_TYPE_QUADROTOR
        self._hb_msg: Any = None
        self._hb_time = -math.inf
        self._pos: Any = None
        self._pos_time = -math.inf
        self._att: Any = None
        self._gimbal = NAN
        self._sys: Any = None
        self._landed_state: int | None = None
        self._acks: list[tuple[int, int, int]] = []  # (serial, command, result)
        self._ack_serial = 0
        # COMMAND_ACK names only the command: acks still owed to earlier sends of it (retries answered twice, or
        # answered late), and until when they may come; they must not answer the next send of that command
        self._owed_acks: dict[int, tuple[int, float]] = {}
        self._captured: list[tuple[int, Any]] = []  # (serial, CAMERA_IMAGE_CAPTURED), the last 64
        self._capture_serial = 0
        self._latest: dict[str, tuple[int, Any]] = {}  # message type -> (serial, message)
        self._params: dict[str, tuple[int, Any]] = {}  # param id -> (serial, PARAM_VALUE)
        self._param_serial = 0
        self._mode_changes = 0  # flight-mode changes seen in HEARTBEATs
        # The mode this client last asked for (the one it found at connect until then; None: any, e.g. during
        # a PX4 take-off, whose modes follow on their own), and the latest change it did not ask for:
        # (from, to, wall time). Every wait ends with ModeChanged while one stands (see _check_mode).
        self._wanted_mode: str | None = _UNSET
        self._mode_now: str | None = None
        self._mode_event: tuple[str, str, float] | None = None
        # The speeds last set with set_speed, and whether the vehicle is under position control since then:
        # ArduPilot restarts its position controller, with its default speeds, at the first position target after
        # a take-off, a velocity target or a mode change, so that the first one is followed by the speeds again.
        self._speeds: tuple[float, float | None, float | None] | None = None
        self._position_control = False
        self._ekf_stream = False  # the vehicle accepted EKF_STATUS_REPORT: readiness needs a healthy one
        self._ekf_good_serial: int | None = None  # message serial when the EKF last turned healthy
        self._msg_serial = 0
        self._statustexts: collections.deque[tuple[float, int, str]] = collections.deque(
            maxlen=config.statustext_keep
        )
        self._scale_ref: tuple[float, float] | None = None  # (wall, vehicle s) at the window start
        self._time_scale = 1.0
        self._scale_known = False
        self._gimbal_limits = (math.radians(-90.0), math.radians(30.0))
        # IMAGE_START_CAPTURE's sequence number (the camera drops a resent one): a random start, so that a
        # new client's first capture is not taken for a resend of the last client's
        self._capture_seq = random.randrange(1, 1 << 20)
        self._listeners: list[Callable[[str, Any], None]] = []
        self._listener_failed: set[int] = set()
        self._rx = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._hb = threading.Thread(target=self._hb_loop, name="mavlink-heartbeat", daemon=True)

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
        drone._rx.start()
        drone._hb.start()  # sends the first HEARTBEAT immediately
        try:
            with drone._cond:
                if not drone._cond.wait_for(lambda: drone._hb_msg is not None, max(0.0, deadline - time.monotonic())):
                    raise LinkTimeout(f"no HEARTBEAT from a vehicle at {url} within {timeout_s:g} s")
            drone._after_connect(deadline)
        except BaseException:
            drone.close()
            raise
        return drone

    def _after_connect(self, deadline: float) -> None:
        d = self._d
        c = self.config
        logger.info("connected to system %d (%s, %s) at %s", self.target_system,
                    link.enum_name("MAV_AUTOPILOT", self._autopilot), link.enum_name("MAV_TYPE", self._mav_type),
                    self.url)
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
            self._ekf_stream = True
        except LinkError as e:
            logger.debug("no EKF_STATUS_REPORT stream: %s", e)
        try:
            info = self.request_message(d.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION, timeout_s=0.5)
            self._gimbal_limits = (float(info.pitch_min), float(info.pitch_max))
        except LinkError:
            logger.debug("no GIMBAL_MANAGER_INFORMATION: assuming pitch limits −90°..+30°")
        with self._cond:
            self._cond.wait_for(lambda: self._pos is not None, max(0.0, min(2.0, deadline - time.monotonic())))

    def close(self) -> None:
        """Stop the threads (bounded joins) and close the link."""
        self._stop.set()
        self._hb_stop.set()
        for t in (self._hb, self._rx):
            if t.is_alive() and t is not threading.current_thread():
                t.join(2.0)
        try:
            self._conn.close()
        except OSError as e:
            logger.debug("close: %s", e)

    def __enter__(self) -> Drone:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stop_heartbeat(self) -> None:
        """Stop sending the ground-station HEARTBEAT (to exercise the vehicle's failsafe)."""
        self._hb_stop.set()

    @property
    def mode_changes(self) -> int:
        """How many flight-mode changes the vehicle's HEARTBEATs have shown (GUIDED → LOITER → GUIDED: 2)."""
        return self._mode_changes

    @property
    def time_scale(self) -> float:
        """Measured vehicle-time seconds per wall second (1 on a real vehicle, N under --speedup N)."""
        return self._time_scale

    # ---- threads --------------------------------------------------------------------------------

    def add_listener(self, fn: Callable[[str, Any], None]) -> None:
        """Call ``fn(direction, msg)`` for every MAVLink message sent (``"tx"``) and received (``"rx"``).

        It runs on the sending or the receiving thread: keep it short. Its exceptions are logged, never raised.
        """
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[str, Any], None]) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(fn)

    def _notify(self, direction: str, msg: Any) -> None:
        for fn in list(self._listeners):
            try:
                fn(direction, msg)
            except Exception:  # a listener must never break the link; its first failure is logged in full
                first = id(fn) not in self._listener_failed
                self._listener_failed.add(id(fn))
                logger.log(logging.ERROR if first else logging.DEBUG, "MAVLink listener %r failed on %s %s", fn,
                           direction, msg.get_type(), exc_info=first)

    def send(self, method: str, *args: Any) -> None:
        """Send one MAVLink message by its pymavlink encoder name, e.g. ``send("mission_count_send", sys, comp,
        n, mission_type)`` (signed when signing is on; the listeners see it). LinkError when the send fails."""
        self._send(method, *args)

    def _send(self, method: str, *args: Any) -> None:
        """``mav.<name>_send(*args)``: encode, send (signed when signing is on), tell the listeners."""
        mav = self._conn.mav
        with self._send_lock:
            try:
                msg = getattr(mav, method.removesuffix("_send") + "_encode")(*args)
                mav.send(msg)
            except OSError as e:
                raise LinkError(f"send {method} to {self.url} failed: {e}") from e
        self._notify("tx", msg)

    def _hb_loop(self) -> None:
        d = self._d
        last = -math.inf
        while not self._hb_stop.is_set():
            # period in wall seconds: 1/hz of vehicle time; 4 Hz until the vehicle's clock rate is known
            period = 0.25 if self._scale_ref is None or not self._scale_known else (
                1.0 / (self.config.heartbeat_hz * self._time_scale)
            )
            now = time.monotonic()
            if now - last >= period:
                last = now
                try:  # nothing a send can raise stops the heartbeat: it runs until close / stop_heartbeat
                    self._send("heartbeat_send", d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, d.MAV_STATE_ACTIVE)
                except (LinkError, OSError, ValueError, AttributeError) as e:
                    logger.debug("heartbeat: %s", e)
            self._hb_stop.wait(min(0.05, period))

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            if link.peer_closed(self._conn):  # nothing more will come; waits end on _check_heartbeat
                with self._cond:
                    self._cond.notify_all()
                self._stop.wait(0.1)
                continue
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError) as e:
                if self._stop.is_set():
                    return
                logger.debug("recv: %s", e)
                self._stop.wait(0.05)
                continue
            if msg is None:
                continue
            self._notify("rx", msg)
            try:
                self._on_message(msg)
            except (AttributeError, TypeError, ValueError, IndexError) as e:
                logger.debug("ignored malformed %s: %s", msg.get_type(), e)

    def _on_message(self, msg: Any) -> None:
        d = self._d
        t = msg.get_type()
        if t == "BAD_DATA":
            return
        src = msg.get_srcSystem()
        if t == "HEARTBEAT":
            if msg.type == d.MAV_TYPE_GCS or msg.autopilot == d.MAV_AUTOPILOT_INVALID:
                if msg.type == d.MAV_TYPE_CAMERA and (self.target_system in (0, src)):
                    self._camera_component = msg.get_srcComponent()
                return
            if self.target_system == 0:
                self.target_system, self.target_component = src, msg.get_srcComponent()
        if self.target_system == 0 or src != self.target_system:
            return
        now = time.monotonic()
        with self._cond:
            self._msg_serial += 1
            self._latest[t] = (self._msg_serial, msg)
            if t == "HEARTBEAT" and msg.get_srcComponent() == self.target_component:
                old = self._hb_msg
                if old is not None and (old.custom_mode, old.base_mode & _MODE_FLAGS) != (
                    msg.custom_mode, msg.base_mode & _MODE_FLAGS
                ):
                    self._mode_changes += 1
                self._hb_msg, self._hb_time = msg, now
                self._autopilot, self._mav_type = msg.autopilot, msg.type
                self._on_mode(link.mode_string(msg), now)
            elif t == "LOCAL_POSITION_NED":
                self._pos, self._pos_time = msg, now
                self._update_time_scale(now, msg.time_boot_ms / 1000.0)
            elif t == "ATTITUDE":
                self._att = msg
                if self._pos is None:  # no position yet (ArduPilot before its EKF origin): the clock from here
                    self._update_time_scale(now, msg.time_boot_ms / 1000.0)
            elif t == "EKF_STATUS_REPORT":
                if not _ekf_healthy(self._d, int(msg.flags)):
                    self._ekf_good_serial = None
                elif self._ekf_good_serial is None:
                    self._ekf_good_serial = self._msg_serial
            elif t == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                w, x, y, z = msg.q
                self._gimbal = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
            elif t == "MOUNT_STATUS" and math.isnan(self._gimbal):
                self._gimbal = math.radians(msg.pointing_a / 100.0)
            elif t == "SYS_STATUS":
                self._sys = msg
            elif t == "EXTENDED_SYS_STATE":
                self._landed_state = msg.landed_state
            elif t == "COMMAND_ACK":
                self._ack_serial += 1
                self._acks.append((self._ack_serial, msg.command, msg.result))
                del self._acks[:-64]
            elif t == "PARAM_VALUE":
                self._param_serial += 1
                self._params[link.text_field(msg.param_id)] = (self._param_serial, msg)
            elif t == "CAMERA_IMAGE_CAPTURED":
                self._capture_serial += 1
                self._captured.append((self._capture_serial, msg))
                del self._captured[:-64]
            elif t == "STATUSTEXT":
                text = link.text_field(msg.text)
                self._statustexts.append((now, msg.severity, text))
                logger.info("vehicle says: %s", text)
            elif t == "CAMERA_INFORMATION" and self._camera_component is None:
                self._camera_component = msg.get_srcComponent()
            self._cond.notify_all()

    def _on_mode(self, mode: str, now: float) -> None:
        """A HEARTBEAT's mode (under ``_cond``): a change into a mode this client did not ask for is kept as
        ``_mode_event`` (it ends every wait); back in the wanted mode, it is forgotten."""
        old, self._mode_now = self._mode_now, mode
        if self._wanted_mode == _UNSET:
            self._wanted_mode = mode  # the mode it starts in is the one it is expected to keep
        if old is None or mode == old:
            return
        self._position_control = False  # a new mode starts its own controller
        if self._wanted_mode is None:
            return
        if mode == self._wanted_mode:
            self._mode_event = None
        else:
            self._mode_event = (old, mode, now)
            logger.warning("the vehicle switched from %s to %s on its own (this client asked for %s)", old, mode,
                           self._wanted_mode)

    def _want_mode(self, mode: str | None) -> str | None:
        """Expect ``mode`` from now on (None: any), forgetting an earlier unasked change; returns the previous."""
        with self._cond:
            previous, self._wanted_mode, self._mode_event = self._wanted_mode, mode, None
            self._position_control = False
        return previous

    def _update_time_scale(self, wall: float, vehicle_s: float) -> None:
        ref = self._scale_ref
        if ref is None or vehicle_s < ref[1]:  # first sample, or the vehicle rebooted
            self._scale_ref = (wall, vehicle_s)
            return
        dw = wall - ref[0]
        if dw >= 0.3:
            scale = max(1.0, min(self.config.max_time_scale, (vehicle_s - ref[1]) / dw))
            self._time_scale = 0.7 * self._time_scale + 0.3 * scale if self._scale_known else scale
            self._scale_known = True
            self._scale_ref = (wall, vehicle_s)

    # ---- telemetry ------------------------------------------------------------------------------

    def telemetry(self) -> Telemetry:
        """The latest telemetry (never blocks)."""
        d = self._d
        with self._cond:
            pos, att, hb, sys = self._pos, self._att, self._hb_msg, self._sys
            landed_state, gimbal, pos_time, hb_time = self._landed_state, self._gimbal, self._pos_time, self._hb_time
        p = np.array([pos.x, pos.y, pos.z]) if pos is not None else np.full(3, NAN)
        v = np.array([pos.vx, pos.vy, pos.vz]) if pos is not None else np.full(3, NAN)
        landed = None
        if landed_state is not None and landed_state != d.MAV_LANDED_STATE_UNDEFINED:
            landed = landed_state == d.MAV_LANDED_STATE_ON_GROUND
        volts = sys.voltage_battery / 1000.0 if sys is not None and sys.voltage_battery != 65535 else NAN
        return Telemetry(
            time_s=pos.time_boot_ms / 1000.0 if pos is not None else NAN,
            position_ned=p,
            velocity_ned=v,
            roll=float(att.roll) if att is not None else NAN,
            pitch=float(att.pitch) if att is not None else NAN,
            yaw=float(att.yaw) if att is not None else NAN,
            gimbal_pitch=gimbal,
            armed=bool(hb is not None and hb.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED),
            mode=link.mode_string(hb) if hb is not None else "UNKNOWN",
            landed=landed,
            battery_voltage=volts,
            battery_remaining_pct=float(sys.battery_remaining) if sys is not None else -1.0,
            heartbeat_age_s=time.monotonic() - hb_time,
            received_at=pos_time,
        )

    def statustexts(self) -> list[str]:
        """Every STATUSTEXT received so far (oldest first, the last ``statustext_keep``)."""
        with self._cond:
            return [text for _, _, text in self._statustexts]

    def _check_heartbeat(self, tel: Telemetry, what: str) -> None:
        """LinkError when the vehicle, once heard, has sent no HEARTBEAT for ``link_lost_s`` or has closed the
        connection: a dead vehicle ends a wait at once instead of at its timeout."""
        if link.peer_closed(self._conn):
            raise LinkError(f"{what}: {self.url} closed the connection (link lost)")
        if math.isfinite(tel.heartbeat_age_s) and tel.heartbeat_age_s > self.config.link_lost_s:
            raise LinkError(f"{what}: no HEARTBEAT from {self.url} for {tel.heartbeat_age_s:.0f} s (link lost)")

    def _check_mode(self, what: str) -> None:
        """ModeChanged, naming the mode, once the vehicle has switched mode on its own (a failsafe, the fence, a
        pilot) since this client last asked for one; with the vehicle's STATUSTEXTs from around the switch. The
        exception's ``event`` is the :class:`ModeEvent`."""
        event = self.mode_event(wait_reason_s=0.3)
        if event is None:
            return
        said = f" ({'; '.join(event.texts)})" if event.texts else ""
        err = ModeChanged(f"{what}: the vehicle switched from {event.from_mode} to {event.to_mode} on its own (this "
                          f"client asked for {event.wanted}){said}")
        err.event = event  # type: ignore[attr-defined]
        raise err

    def mode_event(self, wait_reason_s: float = 0.0) -> ModeEvent | None:
        """The flight-mode change the vehicle made on its own since this client last asked for a mode (None:
        none stands). Its reason ("GCS Failsafe") may follow the HEARTBEAT that shows the mode: up to
        ``wait_reason_s`` after the switch is waited for a STATUSTEXT."""
        with self._cond:
            event, wanted = self._mode_event, self._wanted_mode
            if event is None:
                return None

            # what it said about the switch: from a HEARTBEAT period before the HEARTBEAT that showed it (the text
            # may come first) to just after
            period = 1.0 / self._time_scale
            first, last = event[2] - max(0.2, 1.2 * period), event[2] + max(0.5, period)

            def said() -> list[str]:
                return [text for t, _, text in self._statustexts if first <= t <= last]

            self._cond.wait_for(lambda: bool(said()), max(0.0, event[2] + wait_reason_s - time.monotonic()))
            texts = said()
        return ModeEvent(from_mode=event[0], to_mode=event[1], wanted=wanted,
                         texts=tuple(dict.fromkeys(texts[-3:])))

    def wait_for(self, predicate: Callable[[Telemetry], bool], timeout_s: float, what: str) -> Telemetry:
        """Wait until ``predicate(telemetry)``; LinkTimeout naming ``what`` after ``timeout_s``. Ends at once with
        ModeChanged when the vehicle changes mode on its own, and with LinkError when the link is lost."""
        deadline = time.monotonic() + timeout_s
        while True:
            tel = self.telemetry()
            if predicate(tel):
                return tel
            self._check_heartbeat(tel, what)
            self._check_mode(what)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LinkTimeout(f"{what}: not reached within {timeout_s:g} s ({self.url})")
            with self._cond:
                self._cond.wait(min(remaining, 0.1))

    def wait_mode(self, mode: str, timeout_s: float = 10.0) -> Telemetry:
        """Wait until the vehicle is in ``mode``, and expect it from then on: a mode it switched to on its own
        (a failsafe's RTL) no longer ends the waits that follow."""
        mode = mode.upper()
        tel = self.wait_for(lambda t: t.mode == mode, timeout_s, f"mode {mode}")
        with self._cond:
            if self._mode_now == mode:
                self._wanted_mode, self._mode_event = mode, None
        return tel

    def readiness(self) -> tuple[bool, str]:
        """(ready to arm, what is missing): a position estimate (LOCAL_POSITION_NED), a healthy EKF (where the
        vehicle streams EKF_STATUS_REPORT) and the pre-arm checks passing (SYS_STATUS's PREARM_CHECK bit, where
        it reports one, in a report sent after the EKF turned healthy: the bit reads healthy before the first
        check has run)."""
        d = self._d
        with self._cond:
            pos, sys_entry, ekf_entry = self._pos, self._latest.get("SYS_STATUS"), self._latest.get("EKF_STATUS_REPORT")
            ekf_good = 0 if not self._ekf_stream else self._ekf_good_serial
        if self._ekf_stream:
            if ekf_entry is None:
                return False, "no EKF_STATUS_REPORT yet"
            if ekf_good is None:
                return False, f"EKF not healthy (flags {_ekf_flag_names(d, int(ekf_entry[1].flags))})"
        if pos is None:
            return False, "no position estimate (LOCAL_POSITION_NED) yet"
        bit = int(d.MAV_SYS_STATUS_PREARM_CHECK)
        if sys_entry is None:
            return False, "no SYS_STATUS yet"
        serial, sys = sys_entry
        if sys.onboard_control_sensors_present & bit:
            if serial <= ekf_good:
                return False, "pre-arm checks not yet run with a healthy EKF"
            if not sys.onboard_control_sensors_health & bit:
                return False, "pre-arm checks failing"
        return True, ""

    def prearm_texts(self, keep: int = 3) -> list[str]:
        """The vehicle's latest distinct ``PreArm: ...`` STATUSTEXTs (oldest first), at most ``keep``."""
        with self._cond:
            texts = [text for _, _, text in self._statustexts if text.lower().startswith("prearm")]
        return list(dict.fromkeys(reversed(texts)))[:keep][::-1]

    def wait_ready(self, timeout_s: float = 90.0, prearm_patience_s: float = 15.0) -> Telemetry:
        """Wait (``timeout_s`` wall seconds) until the vehicle could arm (see :meth:`readiness`): ArduPilot
        SITL needs about 37 s of simulated time from a cold start. VehicleNotReady on timeout, or once the
        pre-arm checks have kept failing with a healthy EKF for ``prearm_patience_s`` of vehicle time (a low
        battery, a spot outside the fence: waiting will not help), with what was missing and the vehicle's own
        latest pre-arm STATUSTEXTs (asked for with MAV_CMD_RUN_PREARM_CHECKS when none came); LinkError when
        the link is lost."""
        deadline = time.monotonic() + timeout_s
        failing_since = math.nan  # vehicle time the pre-arm checks were first seen failing with a healthy EKF
        waited = f"within {timeout_s:g} s"
        while True:
            ok, missing = self.readiness()
            if ok:
                return self.telemetry()
            tel = self.telemetry()
            self._check_heartbeat(tel, "wait_ready")
            if missing != "pre-arm checks failing":
                failing_since = math.nan
            elif math.isnan(failing_since):
                failing_since = tel.time_s
            elif tel.time_s - failing_since > prearm_patience_s:
                waited = f"(its pre-arm checks kept failing for {prearm_patience_s:g} s with a healthy EKF)"
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            with self._cond:
                self._cond.wait(min(remaining, 0.1))
        if not self.prearm_texts():  # the firmware repeats them only every 30 s: ask for them once, bounded
            with contextlib.suppress(LinkError):
                self.command_long(self._d.MAV_CMD_RUN_PREARM_CHECKS, (), 1.0)
                with self._cond:
                    self._cond.wait_for(lambda: bool(self.prearm_texts()), 1.0)
        said = self.prearm_texts()
        says = f"; it says: {'; '.join(said)}" if said else "; it sent no PreArm message"
        raise VehicleNotReady(f"the vehicle at {self.url} was not ready to arm {waited}: {missing}{says}")

    # ---- commands -------------------------------------------------------------------------------

    def command_long(
        self, command: int, params: tuple[float, ...] = (), timeout_s: float | None = None,
        target_component: int | None = None,
    ) -> None:
        """Send COMMAND_LONG and wait for an accepting COMMAND_ACK (IN_PROGRESS keeps waiting)."""
        c = self.config
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ConfigError(f"command_long: at most 7 parameters, got {len(params)}")
        name = link.enum_name("MAV_CMD", command)
        total = c.command_timeout_s * c.command_attempts if timeout_s is None else timeout_s
        per_try = total / c.command_attempts
        comp = self.target_component if target_component is None else target_component
        deadline = time.monotonic() + total
        attempt = 0
        in_progress = False
        with self._cond:
            texts_mark = len(self._statustexts)
        while True:
            with self._cond:
                mark = self._ack_serial
            if not in_progress:
                self._send("command_long_send", self.target_system, comp, command, min(attempt, 255), *p)
                attempt += 1
            try_end = deadline if in_progress else min(deadline, time.monotonic() + per_try)
            answer = self._wait_ack(command, mark, try_end)
            if answer is not None:
                serial, result = answer
                if result != self._d.MAV_RESULT_IN_PROGRESS:
                    self._owe_acks(command, attempt - 1, per_try, answered=serial)
                if result == self._d.MAV_RESULT_ACCEPTED:
                    return
                if result == self._d.MAV_RESULT_IN_PROGRESS:
                    in_progress = True
                    continue
                with self._cond:
                    said = [t for _, _, t in list(self._statustexts)[texts_mark:]]
                reason = f" ({'; '.join(said[-2:])})" if said else ""
                raise CommandRejected(
                    f"{name} rejected by {self.url}: {link.enum_name('MAV_RESULT', result)}{reason}"
                )
            if time.monotonic() >= deadline:
                self._owe_acks(command, attempt, per_try, answered=self._ack_serial)
                raise LinkTimeout(f"no COMMAND_ACK for {name} from {self.url} within {total:g} s")

    def _owe_acks(self, command: int, sends: int, per_try: float, answered: int) -> None:
        """``sends`` sends of ``command`` may still be answered, within a few seconds, less the answers to it
        already in after ack ``answered``."""
        with self._cond:
            sends -= sum(1 for serial, cmd, _ in self._acks if serial > answered and cmd == command)
            if sends <= 0:
                return
            owed, until = self._owed_acks.get(command, (0, 0.0))
            owed = owed if until > time.monotonic() else 0
            self._owed_acks[command] = (owed + sends, time.monotonic() + min(3.0, 2.0 * per_try + 0.5))

    def _wait_ack(self, command: int, mark: int, until: float) -> tuple[int, int] | None:
        """(serial, result) of the first answer to ``command`` after ack ``mark``, or None at ``until``."""
        with self._cond:
            while True:
                for serial, cmd, result in self._acks:
                    if serial > mark and cmd == command:
                        owed, owed_until = self._owed_acks.get(cmd, (0, 0.0))
                        if owed > 0 and owed_until > time.monotonic():  # an earlier send's answer: skip it
                            self._owed_acks[cmd] = (owed - 1, owed_until)
                            mark = serial
                            continue
                        return serial, int(result)
                remaining = until - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(min(remaining, 0.1))

    def set_message_interval(self, msg_id: int | str, hz: float, timeout_s: float | None = None) -> None:
        """Ask for ``msg_id`` (number or name) at ``hz`` (≤ 0: stop it)."""
        if isinstance(msg_id, str):
            msg_id = int(getattr(self._d, f"MAVLINK_MSG_ID_{msg_id.upper()}"))
        interval = -1.0 if hz <= 0 else 1e6 / hz
        self.command_long(self._d.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval), timeout_s)

    def request_message(self, msg_id: int | str, timeout_s: float = 3.0, target_component: int | None = None) -> Any:
        """MAV_CMD_REQUEST_MESSAGE: the next such message after the request (pymavlink object)."""
        d = self._d
        if isinstance(msg_id, str):
            msg_id = int(getattr(d, f"MAVLINK_MSG_ID_{msg_id.upper()}"))
        name = d.mavlink_map[msg_id].msgname if msg_id in d.mavlink_map else str(msg_id)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            mark = self._latest.get(name, (0, None))[0]
        self.command_long(d.MAV_CMD_REQUEST_MESSAGE, (msg_id,), timeout_s, target_component)
        comp = self.target_component if target_component is None else target_component
        while True:  # on a lossy link the message (not the ACK) may be what was lost: ask again
            wait = min(self.config.request_recheck_s, deadline - time.monotonic())
            with self._cond:
                if self._cond.wait_for(lambda: self._latest.get(name, (0, None))[0] > mark, max(0.0, wait)):
                    return self._latest[name][1]
            if time.monotonic() >= deadline:
                raise LinkTimeout(f"{name} requested but not received from {self.url} within {timeout_s:g} s")
            self._send("command_long_send", self.target_system, comp, d.MAV_CMD_REQUEST_MESSAGE, 0,
                       float(msg_id), 0, 0, 0, 0, 0, 0)

    @property
    def autopilot(self) -> str:
        """The autopilot its HEARTBEAT names, e.g. ``"MAV_AUTOPILOT_ARDUPILOTMEGA"``."""
        return link.enum_name("MAV_AUTOPILOT", self._autopilot)

    @property
    def autopilot_id(self) -> int:
        """The HEARTBEAT's MAV_AUTOPILOT number (3: ArduPilot, 12: PX4)."""
        return int(self._autopilot)

    def _param_echo(self, name: str, mark: int, until: float, want: float | None) -> tuple[Any, float] | None:
        """The first PARAM_VALUE of ``name`` after ``mark`` (the first equal to ``want`` when one comes before
        ``until``, else the last one seen), with its decoded value; None if none came."""
        seen = None
        with self._cond:
            while True:
                serial, msg = self._params.get(name, (0, None))
                if serial > mark:
                    mark = serial
                    seen = (msg, link.param_decode(self._autopilot, float(msg.param_value), int(msg.param_type)))
                    if want is None or _same_value(seen[1], want):
                        return seen
                remaining = until - time.monotonic()
                if remaining <= 0:
                    return seen
                self._cond.wait(min(remaining, 0.1))

    def set_param(self, name: str, value: float, param_type: int | None = None, timeout_s: float = 5.0) -> float:
        """PARAM_SET ``name`` = ``value`` and wait for the vehicle's PARAM_VALUE echo (re-sent on each of
        ``command_attempts`` tries). Returns the echoed value. UnknownParameter when no echo comes while the
        vehicle is heard (ArduPilot ignores a PARAM_SET for a name it does not have); LinkError when the link is
        lost meanwhile; CommandRejected when the echo carries another value (the vehicle refused or clamped it)."""
        d = self._d
        if len(name.encode()) > 16 or not name:
            raise ConfigError(f"parameter name must be 1–16 characters, got {name!r}")
        if not math.isfinite(value):
            raise ConfigError(f"parameter {name}: value must be finite, got {value!r}")
        ptype = int(d.MAV_PARAM_TYPE_REAL32 if param_type is None else param_type)
        raw = link.param_encode(self._autopilot, value, ptype)
        deadline = time.monotonic() + timeout_s
        per_try = timeout_s / self.config.command_attempts
        seen = None
        for _ in range(self.config.command_attempts):
            with self._cond:
                mark = self._params.get(name, (0, None))[0]
            self._send("param_set_send", self.target_system, self.target_component, name.encode(), raw, ptype)
            seen = self._param_echo(name, mark, min(deadline, time.monotonic() + per_try), value) or seen
            if seen is not None and _same_value(seen[1], value):
                return seen[1]
        if seen is None:
            self._check_heartbeat(self.telemetry(), f"parameter {name}")
            raise UnknownParameter(f"parameter {name}: {self.url} has no such parameter (no PARAM_VALUE echo to "
                                   f"{self.config.command_attempts} PARAM_SETs in {timeout_s:g} s)")
        raise CommandRejected(f"parameter {name}: set to {value:g} but {self.url} reports {seen[1]:g}")

    def get_param(self, name: str, timeout_s: float = 3.0) -> float:
        """PARAM_REQUEST_READ ``name``: its value. UnknownParameter when the vehicle, still heard, does not
        answer any of ``command_attempts`` requests; LinkError when the link is lost meanwhile."""
        if len(name.encode()) > 16 or not name:
            raise ConfigError(f"parameter name must be 1–16 characters, got {name!r}")
        deadline = time.monotonic() + timeout_s
        per_try = timeout_s / self.config.command_attempts
        for _ in range(self.config.command_attempts):  # the request or its answer may be lost: ask again
            with self._cond:
                mark = self._params.get(name, (0, None))[0]
            self._send("param_request_read_send", self.target_system, self.target_component, name.encode(), -1)
            seen = self._param_echo(name, mark, min(deadline, time.monotonic() + per_try), None)
            if seen is not None:
                return seen[1]
        self._check_heartbeat(self.telemetry(), f"parameter {name}")
        raise UnknownParameter(f"parameter {name}: {self.url} has no such parameter (no PARAM_VALUE for "
                               f"{self.config.command_attempts} requests in {timeout_s:g} s)")

    def set_link_loss_action(self, action: str, timeout_s: float = 5.0) -> None:
        """What the vehicle does on its own when this ground station's HEARTBEAT stops: ``RTL``, ``LAND`` or
        ``HOLD``. Sets the autopilot's standard parameter (its type from the HEARTBEAT) and confirms it by the
        echo: ArduPilot Copter ``FS_GCS_ENABLE`` (RTL 1, LAND 5, HOLD 7 "brake or land": BRAKE holds
        position); PX4 ``NAV_DLL_ACT`` (Hold 1, Return 2, Land 3). The loss timeout stays the vehicle's
        (FS_GCS_TIMEOUT, default 5 s; PX4 COM_DL_LOSS_T). ConfigError for another action, LinkError for
        another autopilot, LinkTimeout / CommandRejected when the vehicle does not confirm it."""
        name, value, ptype = link.link_loss_param(self._autopilot, action)
        self.set_param(name, value, ptype, timeout_s)
        logger.info("link-loss action %s: %s = %d on %s", action.upper(), name, value, self.url)

    def configure_link_loss(self, action: str, loss_timeout_s: float | None = None,
                            timeout_s: float = 5.0) -> Any:
        """:func:`rephoto.drone.failsafe.configure_link_loss` on this vehicle: the action, the loss timeout and
        (ArduPilot) FS_OPTIONS, each read back. Returns its LinkLossSettings."""
        from rephoto.drone.failsafe import configure_link_loss

        return configure_link_loss(self, action, loss_timeout_s, timeout_s)

    def set_speed(self, ground_m_s: float, climb_m_s: float | None = None, descent_m_s: float | None = None,
                  timeout_s: float | None = None) -> bool:
        """MAV_CMD_DO_CHANGE_SPEED: the autopilot's speed for position-controlled moves (GUIDED targets): ground
        speed, and climb / descent speed where given. Climb and descent go first (firmware that ignores the
        speed type then still ends at the ground speed); a vehicle that refuses them is logged, not an error.
        ArduPilot resets these to its defaults when GUIDED is entered again, and when its position controller
        restarts at the first position target after a take-off or velocity targets: the client sends them again
        after that first target (see :meth:`send_position_ned`). Returns whether the vertical speeds given were
        accepted; CommandRejected / LinkTimeout when the ground speed is not."""
        for v in (ground_m_s, climb_m_s, descent_m_s):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(f"set_speed: speeds must be positive numbers of m/s, got {v!r}")
        d = self._d
        vertical_ok = True
        for kind, v in ((2, climb_m_s), (3, descent_m_s)):  # SPEED_TYPE_CLIMB_SPEED, SPEED_TYPE_DESCENT_SPEED
            if v is None:
                continue
            try:
                self.command_long(d.MAV_CMD_DO_CHANGE_SPEED, (kind, v, -1, 0), timeout_s)
            except CommandRejected as e:
                vertical_ok = False
                logger.warning("set_speed: vertical speed not set (%s)", e)
        self.command_long(d.MAV_CMD_DO_CHANGE_SPEED, (1, ground_m_s, -1, 0), timeout_s)  # SPEED_TYPE_GROUNDSPEED
        self._speeds = (ground_m_s, climb_m_s, descent_m_s)
        return vertical_ok

    def set_mode(self, mode: str, timeout_s: float = 5.0) -> None:
        """Switch flight mode (ArduPilot names: GUIDED, LOITER, RTL, LAND, ...) and wait for it."""
        params, expected = link.mode_request(self._autopilot, self._mav_type, mode)
        deadline = time.monotonic() + timeout_s
        previous = self._want_mode(expected)
        try:
            self.command_long(self._d.MAV_CMD_DO_SET_MODE, params, timeout_s)
        except LinkError:
            self._want_mode(previous)
            raise
        self.wait_for(lambda t: t.mode == expected, max(0.1, deadline - time.monotonic()), f"mode {expected}")

    def arm(self, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        self.command_long(self._d.MAV_CMD_COMPONENT_ARM_DISARM, (1,), timeout_s)
        self.wait_for(lambda t: t.armed, max(0.1, deadline - time.monotonic()), "armed")

    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        self.command_long(self._d.MAV_CMD_COMPONENT_ARM_DISARM, (0, 21196 if force else 0), timeout_s)
        self.wait_for(lambda t: not t.armed, max(0.1, deadline - time.monotonic()), "disarmed")

    def takeoff(self, alt_m: float, wait: bool = True, timeout_s: float = 30.0) -> Telemetry:
        """MAV_CMD_NAV_TAKEOFF to ``alt_m`` above home (GUIDED, armed); waits until there if ``wait``.

        (PX4 reads param7 as an altitude above mean sea level: not verified here.)
        """
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ConfigError(f"takeoff: altitude must be a positive number of metres, got {alt_m!r}")
        deadline = time.monotonic() + timeout_s
        if self._autopilot == self._d.MAV_AUTOPILOT_PX4:  # PX4 goes TAKEOFF, then HOLD on its own
            self._want_mode(None)
        self._position_control = False
        home_z = self.home_z(min(timeout_s, 2.0))
        self.command_long(self._d.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, NAN, NAN, NAN, alt_m), min(timeout_s, 5.0))
        if not wait:
            return self.telemetry()
        tol = max(self.config.position_tolerance_m, 0.03 * alt_m)
        return self.wait_for(
            lambda t: abs(home_z - t.position_ned[2] - alt_m) < tol
            and abs(t.velocity_ned[2]) < self.config.settle_speed_mps,
            max(0.1, deadline - time.monotonic()),
            f"takeoff to {alt_m:g} m",
        )

    def home_z(self, timeout_s: float = 2.0) -> float:
        """The home's local-NED z (HOME_POSITION): NAV_TAKEOFF's altitude is above home, and home need not be
        the EKF origin (ArduPilot sets it where the vehicle arms, or a visual-odometry companion sets it).
        0 when the vehicle sends no HOME_POSITION."""
        try:
            z = float(self.request_message("HOME_POSITION", timeout_s).z)
        except LinkError as e:
            logger.debug("no HOME_POSITION (%s): take-off altitude above the local origin", e)
            return 0.0
        return z if math.isfinite(z) else 0.0

    def land(self, wait: bool = False, timeout_s: float = 120.0) -> None:
        """Land where it is (LAND mode); with ``wait``, until it has disarmed on the ground."""
        deadline = time.monotonic() + timeout_s
        self._want_mode("LAND")
        self.command_long(self._d.MAV_CMD_NAV_LAND, (0, 0, 0, NAN, NAN, NAN, NAN), min(timeout_s, 5.0))
        # accepted is not yet shown: wait (bounded) for the HEARTBEAT that says LAND, so what follows reads it
        with contextlib.suppress(LinkTimeout):
            self.wait_for(lambda t: t.mode == "LAND" or not t.armed, min(timeout_s, 3.0), "mode LAND")
        if wait:
            self.wait_for(lambda t: not t.armed, max(0.1, deadline - time.monotonic()), "landed and disarmed")

    def rtl(self) -> None:
        """Return to launch (RTL mode)."""
        self._want_mode("RTL")
        self.command_long(self._d.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    # ---- setpoints ------------------------------------------------------------------------------

    def _setpoint(self, frame: int, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float],
                  yaw: float, yaw_rate: float) -> None:
        values = [*pos, *vel, yaw, yaw_rate]
        if not all(math.isfinite(x) for x in values):
            raise ConfigError(f"setpoint: values must be finite, got {values}")
        if mask & link.IGNORE_POSITION:
            self._position_control = False
        boot_ms = int(max(0.0, self.telemetry().time_s if self._pos is not None else 0.0) * 1000) & 0xFFFFFFFF
        self._send(
            "set_position_target_local_ned_send", boot_ms, self.target_system, self.target_component, frame, mask,
            *pos, *vel, 0.0, 0.0, 0.0, yaw, yaw_rate,
        )

    def send_velocity_body(self, vx: float, vy: float, vz: float, yaw_rate: float = 0.0) -> None:
        """Velocity in the body frame (forward, right, down; m/s) and yaw rate (rad/s, positive
        clockwise seen from above). Lapses after 3 s on ArduPilot: keep sending."""
        self._setpoint(self._d.MAV_FRAME_BODY_OFFSET_NED, link.TYPE_MASK_VELOCITY_YAW_RATE, (0.0, 0.0, 0.0),
                       (vx, vy, vz), 0.0, yaw_rate)

    def send_velocity_ned(self, vn: float, ve: float, vd: float, yaw_rate: float = 0.0) -> None:
        """Velocity in local NED (m/s) and yaw rate (rad/s)."""
        self._setpoint(self._d.MAV_FRAME_LOCAL_NED, link.TYPE_MASK_VELOCITY_YAW_RATE, (0.0, 0.0, 0.0),
                       (vn, ve, vd), 0.0, yaw_rate)

    def send_position_ned(self, position: np.ndarray, yaw: float | None = None) -> None:
        """One position setpoint (shape (3,), local NED). With ``yaw`` None, the heading is kept. The first one
        after a take-off, a velocity setpoint or a mode change is followed by the speeds of :meth:`set_speed`
        again (ArduPilot has just reset them), waiting for its COMMAND_ACK."""
        p = np.asarray(position, dtype=float).reshape(3)
        if yaw is None:
            yaw = self.telemetry().yaw
            yaw = 0.0 if math.isnan(yaw) else yaw
        self._setpoint(self._d.MAV_FRAME_LOCAL_NED, link.TYPE_MASK_POSITION_YAW, (p[0], p[1], p[2]),
                       (0.0, 0.0, 0.0), geometry.wrap_angle(yaw), 0.0)
        if not self._position_control:
            self._position_control = True
            if self._speeds is not None:  # after the target, which restarted ArduPilot's position controller
                self.set_speed(*self._speeds)

    def hover(self) -> None:
        """Stop: zero velocity, zero yaw rate."""
        self.send_velocity_ned(0.0, 0.0, 0.0, 0.0)

    def goto_ned(
        self, position: np.ndarray, yaw: float | None = None, timeout_s: float = 30.0,
        tolerance_m: float | None = None,
    ) -> Telemetry:
        """Fly to ``position`` (shape (3,), local NED) facing ``yaw`` (None: keep the heading) and
        wait until within tolerance and settled. Re-sends the setpoint (idempotent) while waiting.

        ModeChanged (a LinkError) at once if the vehicle is not in GUIDED (ArduPilot ignores position targets
        in any other mode) or leaves the mode it started in (a failsafe, the fence, a pilot); LinkTimeout after
        ``timeout_s``.
        """
        c = self.config
        target = np.asarray(position, dtype=float).reshape(3)
        if not np.all(np.isfinite(target)):
            raise ConfigError(f"goto_ned: position must be 3 finite numbers, got {position!r}")
        if yaw is None:
            yaw = self.telemetry().yaw
            yaw = 0.0 if math.isnan(yaw) else yaw
        yaw = float(geometry.wrap_angle(yaw))
        tol = c.position_tolerance_m if tolerance_m is None else tolerance_m
        deadline = time.monotonic() + timeout_s
        self._check_mode("goto_ned")
        start_mode = self.telemetry().mode
        if self._autopilot == self._d.MAV_AUTOPILOT_ARDUPILOTMEGA and start_mode != "GUIDED":
            raise ModeChanged(f"goto_ned: the vehicle is in {start_mode}, not GUIDED, where it ignores position "
                              "targets: set GUIDED first")
        next_send = 0.0
        while True:
            now = time.monotonic()
            if now >= next_send:
                self.send_position_ned(target, yaw)
                next_send = now + c.setpoint_resend_s / self._time_scale
            tel = self.telemetry()
            self._check_heartbeat(tel, "goto_ned")
            self._check_mode("goto_ned")
            if tel.mode != start_mode:
                raise ModeChanged(f"goto_ned: vehicle left {start_mode} (now {tel.mode}) before arriving")
            dist = float(np.linalg.norm(tel.position_ned - target))
            yaw_err = abs(float(geometry.wrap_angle(tel.yaw - yaw)))
            if dist < tol and yaw_err < c.yaw_tolerance_rad and np.linalg.norm(tel.velocity_ned) < c.settle_speed_mps:
                return tel
            if now >= deadline:
                raise LinkTimeout(
                    f"goto_ned: {dist:.2f} m and {math.degrees(yaw_err):.1f}° from the target after {timeout_s:g} s"
                )
            with self._cond:
                self._cond.wait(min(0.05, max(0.0, deadline - now)))

    def move_body(
        self, dx: float, dy: float, dz: float, dyaw: float = 0.0, timeout_s: float = 30.0,
        tolerance_m: float | None = None,
    ) -> Telemetry:
        """Move by (forward, right, down) metres relative to the current position and heading, and
        turn by ``dyaw``; position-controlled, waits until reached (see :meth:`goto_ned`)."""
        tel = self.telemetry()
        if np.any(np.isnan(tel.position_ned)) or math.isnan(tel.yaw):
            raise LinkError(f"move_body: no position/attitude telemetry from {self.url} yet")
        target = tel.position_ned + geometry.frd_to_ned(np.array([dx, dy, dz], dtype=float), tel.yaw)
        return self.goto_ned(target, tel.yaw + dyaw, timeout_s, tolerance_m)

    # ---- gimbal and camera ----------------------------------------------------------------------

    def set_gimbal_pitch(self, pitch_rad: float, wait: bool = True, timeout_s: float = 5.0) -> None:
        """MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (gimbal manager v2): pitch (positive up), yaw ahead.

        With ``wait``, until the reported gimbal attitude is within 1° (of the clamped target).
        """
        if not math.isfinite(pitch_rad):
            raise ConfigError(f"gimbal pitch: must be finite, got {pitch_rad!r}")
        d = self._d
        deadline = time.monotonic() + timeout_s
        flags = d.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | d.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
        self.command_long(d.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
                          (math.degrees(pitch_rad), 0.0, NAN, NAN, flags, 0, 0), min(timeout_s, 3.0))
        if wait:
            lo, hi = self._gimbal_limits
            goal = min(hi, max(lo, pitch_rad))
            self.wait_for(lambda t: abs(t.gimbal_pitch - goal) < math.radians(1.0),
                          max(0.1, deadline - time.monotonic()), f"gimbal pitch {math.degrees(goal):.1f}°")

    def _camera_target(self, wait_s: float = 3.0) -> int:
        """The camera's component: the one whose HEARTBEAT says MAV_TYPE_CAMERA. A camera on a companion
        computer is reached only through the autopilot's routing, so a command sent to the autopilot before
        the camera's first heartbeat is never answered: wait for one (bounded), then fall back to the
        autopilot (a vehicle that answers for its camera itself)."""
        deadline = time.monotonic() + wait_s
        with self._cond:
            while self._camera_component is None and time.monotonic() < deadline:
                self._cond.wait(max(0.0, min(0.1, deadline - time.monotonic())))
        return self._camera_component if self._camera_component is not None else self.target_component

    def camera_info(self, timeout_s: float = 5.0) -> CameraInfo:
        """CAMERA_INFORMATION (asked with MAV_CMD_REQUEST_MESSAGE)."""
        m = self.request_message(self._d.MAVLINK_MSG_ID_CAMERA_INFORMATION, timeout_s, self._camera_target())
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
        m = self.request_message(self._d.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION, timeout_s, self._camera_target())
        return link.text_field(m.uri)

    def set_zoom_range(self, percent: float) -> None:
        """MAV_CMD_SET_CAMERA_ZOOM, ZOOM_TYPE_RANGE: 0 = widest, 100 = longest focal length."""
        self.command_long(self._d.MAV_CMD_SET_CAMERA_ZOOM, (self._d.ZOOM_TYPE_RANGE, percent),
                          target_component=self._camera_target())

    def _await_captured(self, fresh: Callable[[], Any], deadline: float, timeout_s: float,
                        stale: Callable[[], str] = lambda: "") -> Any:
        """The CAMERA_IMAGE_CAPTURED ``fresh`` picks; every ``capture_recheck_s`` without it, the latest one is
        asked for again (MAV_CMD_REQUEST_MESSAGE, image -1), as on a lossy link it may have been dropped.
        On timeout, ``stale()`` says what arrived but was not taken."""
        d = self._d
        while True:
            wait = min(self.config.capture_recheck_s, deadline - time.monotonic())
            with self._cond:
                if self._cond.wait_for(lambda: fresh() is not None, max(0.0, wait)):
                    return fresh()
            if time.monotonic() >= deadline:
                raise LinkTimeout(f"no CAMERA_IMAGE_CAPTURED from {self.url} within {timeout_s:g} s{stale()}")
            self._send("command_long_send", self.target_system, self._camera_target(), d.MAV_CMD_REQUEST_MESSAGE,
                       0, float(d.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED), -1.0, 0, 0, 0, 0, 0)

    def capture_still(self, timeout_s: float = 10.0) -> str:
        """MAV_CMD_IMAGE_START_CAPTURE (one image); waits for CAMERA_IMAGE_CAPTURED, returns file_url."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            mark = self._capture_serial
        # A capture that timed out earlier may still answer late: only take one shot after this request.
        sent_ms = 1000.0 * (self.telemetry().time_s - 0.5)

        def fresh() -> Any:
            return next((m for n, m in self._captured if n > mark and not m.time_boot_ms < sent_ms), None)

        def stale() -> str:  # what came but was stamped before the request: an earlier capture's answer
            old = [m for n, m in self._captured if n > mark and m.time_boot_ms < sent_ms]
            if not old:
                return ""
            ago = (sent_ms + 500.0 - old[-1].time_boot_ms) / 1000.0
            return (f"; {len(old)} arrived stamped too early to be this one's (the latest image {old[-1].image_index}"
                    f" {ago:.2f} s before the request by the vehicle's clock)")

        self._capture_seq += 1
        self.command_long(self._d.MAV_CMD_IMAGE_START_CAPTURE, (0, 0, 1, self._capture_seq),
                          min(timeout_s, 5.0), self._camera_target())
        msg = self._await_captured(fresh, deadline, timeout_s, stale)
        if msg.capture_result != 1:
            raise CameraError(f"capture failed on the vehicle (image {msg.image_index}); see its STATUSTEXT")
        url = link.text_field(msg.file_url)
        if not url:
            raise CameraError(f"CAMERA_IMAGE_CAPTURED {msg.image_index} carries no file_url")
        return url
