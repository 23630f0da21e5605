"""The drone client's core: the MAVLink link, its two threads and what the vehicle last said.

:class:`DroneCore` owns the connection, receives every message on a background thread (keeping the latest
of each kind, the COMMAND_ACKs, PARAM_VALUEs, captures and STATUSTEXTs, under one condition variable that
every wait in the plugins sleeps on), sends the ground station's HEARTBEAT on another at 1 Hz of *vehicle*
time, tracks the flight mode this client asked for and measures how fast the vehicle's clock runs. The
plugins (:mod:`~rephoto.drone.telemetry`, :mod:`~rephoto.drone.command_long`, ...) read and send through it;
:class:`~rephoto.drone.client.Drone` is the facade over them all.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from rephoto.drone import link
from rephoto.drone.client_config import ClientConfig
from rephoto.drone.ekf import ekf_healthy
from rephoto.errors import LinkError

POSITION_HISTORY_LEN = 500  # 10 s of LOCAL_POSITION_NED at 50 Hz

logger = logging.getLogger(__name__)

NAN = float("nan")

_MODE_FLAGS = 0x7F  # HEARTBEAT.base_mode without MAV_MODE_FLAG_SAFETY_ARMED
_UNSET = ""  # the mode this client wants before the first HEARTBEAT names the one it starts in


def _record(history: collections.deque[Any], t: float, values: tuple[float, ...]) -> None:
    """Append a report at vehicle time ``t`` to a time-ordered history."""
    if history and t < history[-1][0]:
        if t > history[-1][0] - 1.0:
            return  # a late or repeated message (UDP, a second link): the history keeps its order
        history.clear()  # the vehicle rebooted: its old times mean nothing
    history.append((t, *values))


class DroneCore:
    """The link to one vehicle and its received state (read under :attr:`cond`), shared by the plugins."""

    def __init__(self, conn: Any, url: str, config: ClientConfig) -> None:
        self.conn = conn
        self.url = url
        self.config = config
        self.d = link.mavlink_dialect()
        self._send_lock = threading.Lock()
        self.cond = threading.Condition()
        self._stop = threading.Event()
        self._hb_stop = threading.Event()
        self.target_system = 0
        self.target_component = 0
        self.camera_component: int | None = None
        self.mav_autopilot = self.d.MAV_AUTOPILOT_GENERIC
        self.mav_type = self.d.MAV_TYPE_QUADROTOR
        self.hb_msg: Any = None
        self.hb_time = -math.inf
        self.pos: Any = None
        self.pos_time = -math.inf
        # (vehicle seconds, x, y, z) of recent LOCAL_POSITION_NEDs: where the drone said it was when a camera
        # frame was taken (TelemetryPlugin.position_at)
        self.pos_history: collections.deque[tuple[float, float, float, float]] = collections.deque(
            maxlen=POSITION_HISTORY_LEN)
        # (vehicle seconds, yaw) of recent ATTITUDEs: the heading when a frame was taken (``yaw_at``; the video's
        # latency is estimated from it where frames carry no capture time: stage2.latency)
        self.yaw_history: collections.deque[tuple[float, float]] = collections.deque(maxlen=POSITION_HISTORY_LEN)
        self.att: Any = None
        self.gimbal = NAN
        self.sys: Any = None
        self.landed_state: int | None = None
        self.acks: list[tuple[int, int, int]] = []  # (serial, command, result)
        self.ack_serial = 0
        # COMMAND_ACK names only the command: acks still owed to earlier sends of it (retries answered twice, or
        # answered late), and until when they may come; they must not answer the next send of that command
        self.owed_acks: dict[int, tuple[int, float]] = {}
        self.captured: list[tuple[int, Any]] = []  # (serial, CAMERA_IMAGE_CAPTURED), the last 64
        self.capture_serial = 0
        self.latest: dict[str, tuple[int, Any]] = {}  # message type -> (serial, message)
        self.params: dict[str, tuple[int, Any]] = {}  # param id -> (serial, PARAM_VALUE)
        self.param_serial = 0
        self.mode_changes = 0  # flight-mode changes seen in HEARTBEATs
        # The mode this client last asked for (the one it found at connect until then; None: any, e.g. during
        # a PX4 take-off, whose modes follow on their own), and the latest change it did not ask for:
        # (from, to, wall time). Every wait ends with ModeChanged while one stands (see Telemetry.check_mode).
        self.wanted_mode: str | None = _UNSET
        self.mode_now: str | None = None
        self.mode_switch: tuple[str, str, float] | None = None
        # Whether the vehicle is under position control since the last set_speed (see Offboard.set_speed):
        # ArduPilot restarts its position controller, with its default speeds, at the first position target after
        # a take-off, a velocity target or a mode change, so that the first one is followed by the speeds again.
        self.position_control = False
        self.ekf_stream = False  # the vehicle accepted EKF_STATUS_REPORT: readiness needs a healthy one
        self.ekf_good_serial: int | None = None  # message serial when the EKF last turned healthy
        self.msg_serial = 0
        self.statustext_log: collections.deque[tuple[float, int, str]] = collections.deque(
            maxlen=config.statustext_keep
        )
        self.scale_ref: tuple[float, float] | None = None  # (wall, vehicle s) at the window start
        self.time_scale = 1.0
        self.scale_known = False
        self._listeners: list[Callable[[str, Any], None]] = []
        self._listener_failed: set[int] = set()
        self._rx = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._hb = threading.Thread(target=self._hb_loop, name="mavlink-heartbeat", daemon=True)


    def start(self) -> None:
        """Start receiving, and sending the HEARTBEAT (the first one at once)."""
        self._rx.start()
        self._hb.start()

    def close(self) -> None:
        """Stop the threads (bounded joins) and close the link."""
        self._stop.set()
        self._hb_stop.set()
        for t in (self._hb, self._rx):
            if t.is_alive() and t is not threading.current_thread():
                t.join(2.0)
        try:
            self.conn.close()
        except OSError as e:
            logger.debug("close: %s", e)

    def stop_heartbeat(self) -> None:
        """Stop sending the ground-station HEARTBEAT (to exercise the vehicle's failsafe)."""
        self._hb_stop.set()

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
        """``mav.<name>_send(*args)``: encode, send (signed when signing is on), tell the listeners."""
        mav = self.conn.mav
        with self._send_lock:
            try:
                msg = getattr(mav, method.removesuffix("_send") + "_encode")(*args)
                mav.send(msg)
            except OSError as e:
                raise LinkError(f"send {method} to {self.url} failed: {e}") from e
        self._notify("tx", msg)

    def _hb_loop(self) -> None:
        d = self.d
        last = -math.inf
        while not self._hb_stop.is_set():
            # period in wall seconds: 1/hz of vehicle time; 4 Hz until the vehicle's clock rate is known
            period = 0.25 if self.scale_ref is None or not self.scale_known else (
                1.0 / (self.config.heartbeat_hz * self.time_scale)
            )
            now = time.monotonic()
            if now - last >= period:
                last = now
                try:  # nothing a send can raise stops the heartbeat: it runs until close / stop_heartbeat
                    self.send("heartbeat_send", d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, d.MAV_STATE_ACTIVE)
                except (LinkError, OSError, ValueError, AttributeError) as e:
                    logger.debug("heartbeat: %s", e)
            self._hb_stop.wait(min(0.05, period))

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            if link.peer_closed(self.conn):  # nothing more will come; waits end on check_heartbeat
                with self.cond:
                    self.cond.notify_all()
                self._stop.wait(0.1)
                continue
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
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
        d = self.d
        t = msg.get_type()
        if t == "BAD_DATA":
            return
        src = msg.get_srcSystem()
        if t == "HEARTBEAT":
            if msg.type == d.MAV_TYPE_GCS or msg.autopilot == d.MAV_AUTOPILOT_INVALID:
                if msg.type == d.MAV_TYPE_CAMERA and (self.target_system in (0, src)):
                    self.camera_component = msg.get_srcComponent()
                return
            if self.target_system == 0:
                self.target_system, self.target_component = src, msg.get_srcComponent()
        if self.target_system == 0 or src != self.target_system:
            return
        now = time.monotonic()
        with self.cond:
            self.msg_serial += 1
            self.latest[t] = (self.msg_serial, msg)
            if t == "HEARTBEAT" and msg.get_srcComponent() == self.target_component:
                old = self.hb_msg
                if old is not None and (old.custom_mode, old.base_mode & _MODE_FLAGS) != (
                    msg.custom_mode, msg.base_mode & _MODE_FLAGS
                ):
                    self.mode_changes += 1
                self.hb_msg, self.hb_time = msg, now
                self.mav_autopilot, self.mav_type = msg.autopilot, msg.type
                self._on_mode(link.mode_string(msg), now)
            elif t == "LOCAL_POSITION_NED":
                self.pos, self.pos_time = msg, now
                self._record_position(msg)
                self._update_time_scale(now, msg.time_boot_ms / 1000.0)
            elif t == "ATTITUDE":
                self.att = msg
                _record(self.yaw_history, msg.time_boot_ms / 1000.0, (float(msg.yaw),))
                if self.pos is None:  # no position yet (ArduPilot before its EKF origin): the clock from here
                    self._update_time_scale(now, msg.time_boot_ms / 1000.0)
            elif t == "EKF_STATUS_REPORT":
                if not ekf_healthy(self.d, int(msg.flags)):
                    self.ekf_good_serial = None
                elif self.ekf_good_serial is None:
                    self.ekf_good_serial = self.msg_serial
            elif t == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                w, x, y, z = msg.q
                self.gimbal = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
            elif t == "MOUNT_STATUS" and math.isnan(self.gimbal):
                self.gimbal = math.radians(msg.pointing_a / 100.0)
            elif t == "SYS_STATUS":
                self.sys = msg
            elif t == "EXTENDED_SYS_STATE":
                self.landed_state = msg.landed_state
            elif t == "COMMAND_ACK":
                self.ack_serial += 1
                self.acks.append((self.ack_serial, msg.command, msg.result))
                del self.acks[:-64]
            elif t == "PARAM_VALUE":
                self.param_serial += 1
                self.params[link.text_field(msg.param_id)] = (self.param_serial, msg)
            elif t == "CAMERA_IMAGE_CAPTURED":
                self.capture_serial += 1
                self.captured.append((self.capture_serial, msg))
                del self.captured[:-64]
            elif t == "STATUSTEXT":
                text = link.text_field(msg.text)
                self.statustext_log.append((now, msg.severity, text))
                logger.info("vehicle says: %s", text)
            elif t == "CAMERA_INFORMATION" and self.camera_component is None:
                self.camera_component = msg.get_srcComponent()
            self.cond.notify_all()

    def _on_mode(self, mode: str, now: float) -> None:
        """A HEARTBEAT's mode (under ``_cond``): a change into a mode this client did not ask for is kept as
        ``_mode_event`` (it ends every wait); back in the wanted mode, it is forgotten."""
        old, self.mode_now = self.mode_now, mode
        if self.wanted_mode == _UNSET:
            self.wanted_mode = mode  # the mode it starts in is the one it is expected to keep
        if old is None or mode == old:
            return
        self.position_control = False  # a new mode starts its own controller
        if self.wanted_mode is None:
            return
        if mode == self.wanted_mode:
            self.mode_switch = None
        else:
            self.mode_switch = (old, mode, now)
            logger.warning("the vehicle switched from %s to %s on its own (this client asked for %s)", old, mode,
                           self.wanted_mode)

    def want_mode(self, mode: str | None) -> str | None:
        """Expect ``mode`` from now on (None: any), forgetting an earlier unasked change; returns the previous."""
        with self.cond:
            previous, self.wanted_mode, self.mode_switch = self.wanted_mode, mode, None
            self.position_control = False
        return previous

    def _record_position(self, msg: Any) -> None:
        _record(self.pos_history, msg.time_boot_ms / 1000.0, (float(msg.x), float(msg.y), float(msg.z)))

    def _update_time_scale(self, wall: float, vehicle_s: float) -> None:
        ref = self.scale_ref
        if ref is None or vehicle_s < ref[1]:  # first sample, or the vehicle rebooted
            self.scale_ref = (wall, vehicle_s)
            return
        dw = wall - ref[0]
        if dw >= 0.3:
            scale = max(1.0, min(self.config.max_time_scale, (vehicle_s - ref[1]) / dw))
            self.time_scale = 0.7 * self.time_scale + 0.3 * scale if self.scale_known else scale
            self.scale_known = True
            self.scale_ref = (wall, vehicle_s)
