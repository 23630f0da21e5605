"""The companion computer of a drone flown by the real flight firmware (ArduPilot SITL): our world around it.

On a real ArduPilot drone the camera, the gimbal and the visual odometry are MAVLink components on a
companion computer, wired to one of the flight controller's serial ports; ArduPilot routes between its
ports, so a ground station on another port reaches them. ``Companion`` is that, on the firmware's
SERIAL0 TCP port:

- **Truth.** The firmware's simulated airframe sends its true state (SIM_STATE: attitude quaternion,
  latitude/longitude as integers, read below their 1.1 cm quantum by ``DequantizedPosition``, altitude,
  velocity); with the firmware's estimate (LOCAL_POSITION_NED,
  ATTITUDE) it becomes a ``VehicleState``, the same snapshot our own vehicle gives, so the camera and
  the ground-truth channel work unchanged.
- **Camera, component 100.** Our ``CameraComponent`` (heartbeat, CAMERA_INFORMATION, captures) with the
  HTTP camera service rendering at the true pose, the preset's latency and blur included.
- **Gimbal device, component 154.** The firmware's MAVLink gimbal driver (``MNT1_TYPE`` 6) is the gimbal
  manager: it takes the ground station's DO_GIMBAL_MANAGER_PITCHYAW and sends GIMBAL_DEVICE_SET_ATTITUDE
  here; the gimbal slews at ``gimbal_rate_deg_s`` and reports GIMBAL_DEVICE_ATTITUDE_STATUS.
- **Visual odometry (indoors).** No GNSS reaches an indoor drone: VISION_POSITION_ESTIMATE at
  ``vision_hz`` with the preset's position wander (``EstimateWander``, the model our own vehicle's
  estimate wanders by: std, vertical std, correlation time and order of ``PositionEstimate``; its
  per-metre odometry drift is not modelled here), and SET_GPS_GLOBAL_ORIGIN so that the EKF's local frame
  is the site's.
- **GNSS wander (outdoors).** The same wander, as the offset of the firmware's simulated GNSS
  (PARAM_SET of ``SIM_GPS1_GLTCH_X/Y/Z`` at ``gnss_wander_hz``, where it moved by a millimetre): a
  simulator-only channel, so a ground station also sees these PARAM_VALUEs.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.drone import link
from rephoto.errors import LinkError, LinkTimeout, check_fields
from rephoto.sim.autopilot import AutopilotConfig
from rephoto.sim.camera_component import CameraComponent
from rephoto.sim.firmware_clock import FirmwareClock
from rephoto.sim.local_origin import LocalOrigin
from rephoto.sim.sim_state_position import DequantizedPosition
from rephoto.sim.vehicle import VehicleState
from rephoto.sim.vehicle.wander import EstimateWander

logger = logging.getLogger(__name__)

COMP_VIO = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY


@dataclass(frozen=True, kw_only=True)
class CompanionConfig:
    url: str  # the firmware's port, e.g. tcp:127.0.0.1:5760
    system_id: int = 1
    origin: LocalOrigin  # the site's NED origin
    vision: bool = False  # indoors: external navigation instead of GNSS
    vision_hz: float = 20.0
    # The preset's position wander (rephoto.sim.vehicle.wander), as our vehicle's estimate has it: indoors in
    # the visual odometry, outdoors (``gnss_wander``) in the firmware's simulated GNSS (SIM_GPS1_GLTCH_*)
    wander_std_m: float = 0.05
    wander_vertical_m: float = 0.015
    wander_tau_s: float = 30.0
    wander_order: int = 2
    wander_fast: tuple[float, float, float] = (0.0, 0.0, 1.0)  # its fast part: std, vertical std, τ (s)
    gnss_wander: bool = False
    gnss_wander_hz: float = 5.0  # the firmware's GNSS rate (GPS1_RATE_MS 200)
    gimbal_rate_deg_s: float = 60.0
    gimbal_limits_deg: tuple[float, float] = (-90.0, 30.0)
    state_hz: float = 25.0  # simulated Hz: at a speedup of 10 this is 250 messages a second of each
    seed: int = 0
    camera: AutopilotConfig = field(default_factory=AutopilotConfig)  # the camera's description
    connect_timeout_s: float = 20.0

    def __post_init__(self) -> None:
        lo, hi = self.gimbal_limits_deg
        check_fields(self, {
            "system_id": 1 <= self.system_id <= 255, "vision_hz": self.vision_hz > 0,
            "wander_std_m": self.wander_std_m >= 0, "wander_vertical_m": self.wander_vertical_m >= 0,
            "wander_tau_s": self.wander_tau_s > 0, "wander_order": self.wander_order in (1, 2),
            "wander_fast": min(self.wander_fast) >= 0 and self.wander_fast[2] > 0,
            "gnss_wander_hz": self.gnss_wander_hz > 0, "gimbal_rate_deg_s": self.gimbal_rate_deg_s > 0,
            "gimbal_limits_deg": lo < hi, "state_hz": self.state_hz > 0,
            "connect_timeout_s": self.connect_timeout_s > 0,
        })


class _Gimbal:
    """A pitch gimbal that slews toward its set point at a bounded rate (roll and yaw locked)."""

    def __init__(self, rate_rad_s: float, limits: tuple[float, float]) -> None:
        self.pitch = 0.0
        self.target = 0.0
        self._rate = rate_rad_s
        self._lo, self._hi = limits

    def set(self, pitch: float) -> None:
        self.target = min(self._hi, max(self._lo, pitch))

    def step(self, dt: float) -> None:
        err = self.target - self.pitch
        self.pitch += math.copysign(min(abs(err), self._rate * dt), err)


class _CameraHost:
    """The companion as its ``CameraComponent``'s ``CameraHost``: the dialect, an encoder, the camera, the clock."""

    def __init__(self, companion: Companion, config: AutopilotConfig) -> None:
        self._c = companion
        self.dialect = link.mavlink_dialect()
        self.config = config
        self.camera: Any = None
        self.executor: ThreadPoolExecutor | None = None

    def encoder(self, component_id: int) -> Any:
        return self._c.encoder(component_id)

    @property
    def time_s(self) -> float:
        return self._c.snapshot().time_s

    def say(self, severity: int, text: str, key: str | None = None) -> None:
        self.statustext(severity, text)

    def statustext(self, severity: int, text: str) -> None:
        self._c.encoder(link.COMP_CAMERA).statustext_send(severity, text.encode("utf-8", "replace")[:50])

    def request(self, msg_id: int) -> int:
        component = self._c.camera_component
        sender = component.senders().get(msg_id) if component is not None else None
        if sender is None:
            return self.dialect.MAV_RESULT_UNSUPPORTED
        sender(self._c.snapshot())
        return self.dialect.MAV_RESULT_ACCEPTED

    def latlon_e7(self, p_ned: np.ndarray) -> tuple[int, int]:
        return self._c.config.origin.latlon_e7(p_ned)


class Companion:
    """Camera, gimbal and visual odometry beside the firmware; ``snapshot()`` is the true state."""

    def __init__(self, config: CompanionConfig) -> None:
        self.config = config
        self._d = link.mavlink_dialect()
        self._conn: Any = None
        self._encoders: dict[int, Any] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._gimbal = _Gimbal(math.radians(config.gimbal_rate_deg_s),
                               tuple(math.radians(x) for x in config.gimbal_limits_deg))
        self._wander = EstimateWander(config.wander_std_m, config.wander_vertical_m, config.wander_tau_s,
                                      config.wander_order, *config.wander_fast)
        self._wander.settle(np.random.default_rng([config.seed, 198]))  # as our vehicle's: already stationary
        self._glitch_sent = np.zeros(3)
        self._rng = np.random.default_rng([config.seed, 197])
        self._reseed: int | None = None  # a trial's fresh seed (``reseed``), for the companion's thread
        self._sim: Any = None
        self._true_ne = DequantizedPosition(config.origin)
        self._sim_ne = (0.0, 0.0)
        self._est: Any = None
        self._att: Any = None
        self._hb: Any = None
        self._clock = FirmwareClock()
        self._ekf_ok = False
        self._origin_set = False
        self._snapshot: VehicleState | None = None
        self.host = _CameraHost(self, replace(config.camera, system_id=config.system_id,
                                              home_alt_m=config.origin.alt_m))
        self.camera_component: CameraComponent | None = None  # made once connected

    # ---- life --------------------------------------------------------------------------------

    def start(self, camera: Any = None) -> None:
        """Connect to the firmware (this starts its simulation), ask for the true state, start the loop."""
        self._conn = link.connect(self.config.url, self.config.system_id, link.COMP_CAMERA,
                                  self.config.connect_timeout_s)
        self.camera_component = CameraComponent(self.host)
        self.host.camera = camera
        self.host.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="capture")
        self._heartbeats()
        if self._conn.wait_heartbeat(timeout=self.config.connect_timeout_s) is None:
            raise LinkTimeout(f"companion: no heartbeat from the firmware at {self.config.url}")
        for msg_id in (self._d.MAVLINK_MSG_ID_SIM_STATE, self._d.MAVLINK_MSG_ID_ATTITUDE,
                       self._d.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self._d.MAVLINK_MSG_ID_EKF_STATUS_REPORT):
            self._conn.mav.command_long_send(self.config.system_id, link.COMP_AUTOPILOT,
                                             self._d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                             1e6 / self.config.state_hz, 0, 0, 0, 0, 0)
        self._thread = threading.Thread(target=self._run, name="companion", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self.host.executor is not None:
            self.host.executor.shutdown(wait=False, cancel_futures=True)
        if self._conn is not None:
            self._conn.close()

    def encoder(self, component_id: int) -> Any:
        """A MAVLink encoder sending as ``component_id`` of the drone's system over the firmware's port."""
        with self._lock:
            if component_id not in self._encoders:
                self._encoders[component_id] = self._d.MAVLink(self._conn, srcSystem=self.config.system_id,
                                                               srcComponent=component_id)
            return self._encoders[component_id]

    def wait_state(self, timeout_s: float) -> None:
        """Bounded wait for the first true state (SIM_STATE) from the firmware."""
        deadline = time.monotonic() + timeout_s
        while self._snapshot is None:
            self._check_alive()
            if time.monotonic() > deadline:
                raise LinkTimeout(f"companion: no SIM_STATE from the firmware within {timeout_s:g} s")
            time.sleep(0.02)

    def wait_ekf(self, timeout_s: float) -> None:
        """Bounded wait until the firmware's EKF reports a healthy position estimate."""
        deadline = time.monotonic() + timeout_s
        while not (self._ekf_ok and (self._origin_set or not self.config.vision)):
            self._check_alive()
            if time.monotonic() > deadline:
                raise LinkTimeout(f"companion: the firmware's EKF was not healthy within {timeout_s:g} s")
            time.sleep(0.05)

    def set_home_here(self) -> None:
        """Indoors the firmware has no GNSS fix to take its home from: the companion sets it where the
        drone stands (SET_HOME_POSITION), as a visual-odometry companion does with the EKF origin."""
        s = self.snapshot()
        lat, lon = self.config.origin.latlon_e7(s.est_position_ned)
        alt_mm = round((self.config.origin.alt_m - s.est_position_ned[2]) * 1000)
        p = s.est_position_ned
        self.encoder(COMP_VIO).set_home_position_send(self.config.system_id, lat, lon, alt_mm, float(p[0]),
                                                      float(p[1]), float(p[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _check_alive(self) -> None:
        if self._thread is not None and not self._thread.is_alive():
            raise LinkError("companion: its loop stopped (see the log)")

    def set_speedup(self, speedup: float) -> None:
        """SIM_SPEEDUP: the firmware's clock rate (a warm-up runs faster than the patrol)."""
        self._conn.mav.param_set_send(self.config.system_id, link.COMP_AUTOPILOT, b"SIM_SPEEDUP", float(speedup),
                                      self._d.MAV_PARAM_TYPE_REAL32)
        with self._lock:
            self._clock.restart(speedup)

    # ---- the true state ----------------------------------------------------------------------

    def snapshot(self) -> VehicleState:
        """The latest true state, its time extrapolated to now on the firmware's clock."""
        with self._lock:
            s = self._snapshot
            now = self._clock.now(time.monotonic())
        if s is None:
            raise LinkError("companion: no SIM_STATE from the firmware yet")
        return replace(s, time_s=now, gimbal_pitch=self._gimbal.pitch)

    def _state(self) -> VehicleState | None:
        sim, est, att, hb = self._sim, self._est, self._att, self._hb
        if sim is None:
            return None
        o = self.config.origin
        n, e = self._sim_ne if sim.lat_int else o.north_east(sim.lat, sim.lon)
        p = np.array([n, e, o.alt_m - sim.alt])
        R = geometry.matrix_from_quaternion_xyzw(np.array([sim.q2, sim.q3, sim.q4, sim.q1]))
        roll, pitch, yaw = geometry.euler_from_ned_frd(R)
        est_p = np.array([est.x, est.y, est.z]) if est is not None else p
        est_v = np.array([est.vx, est.vy, est.vz]) if est is not None else np.zeros(3)
        armed = bool(hb.base_mode & self._d.MAV_MODE_FLAG_SAFETY_ARMED) if hb is not None else False
        mode = link.mode_string(hb) if hb is not None else ""
        return VehicleState(
            time_s=self._clock.latest_boot_s, position_ned=p, velocity_ned=np.array([sim.vn, sim.ve, sim.vd]),
            est_position_ned=est_p, est_velocity_ned=est_v, roll=roll, pitch=pitch, yaw=yaw,
            est_yaw=float(att.yaw) if att is not None else yaw, roll_rate=float(sim.xgyro),
            pitch_rate=float(sim.ygyro), yaw_rate=float(sim.zgyro), gimbal_pitch=self._gimbal.pitch, armed=armed,
            mode=mode, landed=-p[2] < 0.05, battery_voltage=math.nan, battery_current_a=math.nan,
            battery_remaining_pct=math.nan, failsafe="")

    # ---- the loop ----------------------------------------------------------------------------

    def _run(self) -> None:
        tasks = {self._heartbeats: 1.0, self._gimbal_status: 0.1, self._vision: 1.0 / self.config.vision_hz,
                 self._origin: 1.0, self._gnss_wander: 1.0 / self.config.gnss_wander_hz}
        # (what the components send, and how often: simulated seconds)
        due = dict.fromkeys(tasks, 0.0)
        last = time.monotonic()
        while not self._stop.is_set():
            try:
                self._receive()
                now = time.monotonic()
                self._gimbal.step((now - last) * self._clock.rate)
                last = now
                for task, when in due.items():
                    if now >= when:
                        due[task] = now + tasks[task] / max(self._clock.rate, 1e-3)
                        task()
                if self._snapshot is not None and self.camera_component is not None:
                    self.camera_component.service(self.snapshot())
            except (OSError, LinkError) as e:
                if not self._stop.is_set():
                    logger.warning("companion: %s", e)
                    time.sleep(0.05)

    def _receive(self) -> None:
        msg = self._conn.recv_match(blocking=True, timeout=0.002)
        while msg is not None:
            self._handle(msg)
            msg = self._conn.recv_match(blocking=False)

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        if t == "SIM_STATE":
            self._sim = msg
            if msg.lat_int:  # below SIM_STATE's 1e-7° integers (sim_state_position)
                self._sim_ne = self._true_ne.update(msg.lat_int, msg.lon_int, msg.vn, msg.ve,
                                                    self._clock.latest_boot_s)
            with self._lock:
                self._snapshot = self._state()
        elif t == "ATTITUDE":
            self._att = msg
            with self._lock:
                self._clock.note(msg.time_boot_ms / 1000.0, time.monotonic())
        elif t == "LOCAL_POSITION_NED":
            self._est = msg
        elif t == "HEARTBEAT" and msg.get_srcComponent() == link.COMP_AUTOPILOT:
            self._hb = msg
        elif t == "EKF_STATUS_REPORT":
            f = int(msg.flags)
            self._ekf_ok = bool(f & self._d.EKF_POS_HORIZ_ABS) and not (f & self._d.EKF_UNINITIALIZED)
        elif t == "STATUSTEXT" and msg.get_srcComponent() == link.COMP_AUTOPILOT:
            logger.info("firmware: %s", link.text_field(msg.text))
        elif t == "GPS_GLOBAL_ORIGIN":
            self._origin_set = True
        elif t == "GIMBAL_DEVICE_SET_ATTITUDE":
            self._gimbal_set(msg)
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)

    def _gimbal_set(self, msg: Any) -> None:
        w, x, y, z = msg.q
        if all(math.isfinite(v) for v in (w, x, y, z)):
            self._gimbal.set(math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))))

    def _command(self, msg: Any) -> None:
        if msg.target_system not in (self.config.system_id, 0):
            return
        if msg.target_component == link.COMP_GIMBAL:
            self._gimbal_command(msg)
            return
        if msg.target_component not in (link.COMP_CAMERA, 0):
            return
        d = self._d
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.param5), float(msg.param6), msg.param7]
        if msg.command == d.MAV_CMD_REQUEST_MESSAGE and self.camera_component is not None:
            result = self.camera_component.answer_request(params, self.host.request)
        else:
            handler = self.camera_component.commands().get(msg.command) if self.camera_component else None
            if handler is None:
                if msg.target_component == 0:
                    return  # a broadcast meant for someone else
                result = d.MAV_RESULT_UNSUPPORTED
            else:
                result = handler(params)
        self.encoder(link.COMP_CAMERA).command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent())

    def _gimbal_command(self, msg: Any) -> None:
        """The gimbal device answers what the firmware's gimbal driver asks: its GIMBAL_DEVICE_INFORMATION."""
        d = self._d
        result = d.MAV_RESULT_UNSUPPORTED
        if msg.command == d.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == d.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION:
            lo, hi = (math.radians(x) for x in self.config.gimbal_limits_deg)
            caps = (d.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_AXIS | d.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_LOCK
                    | d.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_LOCK)
            name = self.config.camera.camera_vendor.encode()[:32]
            self.encoder(link.COMP_GIMBAL).gimbal_device_information_send(
                int(self._clock.latest_boot_s * 1000), name, b"SimGimbal", b"", 1, 1, 1, caps, 0, 0.0, 0.0, lo, hi,
                0.0, 0.0)
            result = d.MAV_RESULT_ACCEPTED
        self.encoder(link.COMP_GIMBAL).command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent())

    # ---- what the components send ------------------------------------------------------------

    def _heartbeats(self) -> None:
        d = self._d
        self.encoder(link.COMP_GIMBAL).heartbeat_send(d.MAV_TYPE_GIMBAL, d.MAV_AUTOPILOT_INVALID, 0, 0,
                                                      d.MAV_STATE_ACTIVE)
        if self.config.vision:
            self.encoder(COMP_VIO).heartbeat_send(d.MAV_TYPE_ONBOARD_CONTROLLER, d.MAV_AUTOPILOT_INVALID, 0, 0,
                                                  d.MAV_STATE_ACTIVE)

    def _origin(self) -> None:
        """SET_GPS_GLOBAL_ORIGIN until the firmware reports it (its EKF takes it only once started): the
        EKF's local frame is then the site's NED frame."""
        if self._origin_set:
            return
        o, d = self.config.origin, self._d
        self.encoder(COMP_VIO).set_gps_global_origin_send(
            self.config.system_id, round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1000))
        self._conn.mav.command_long_send(self.config.system_id, link.COMP_AUTOPILOT, d.MAV_CMD_REQUEST_MESSAGE, 0,
                                         d.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0)

    def _gimbal_status(self) -> None:
        d = self._d
        q = geometry.quaternion_xyzw(geometry.rot_y(self._gimbal.pitch))
        flags = d.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | d.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
        boot_ms = int(self._clock.latest_boot_s * 1000)
        self.encoder(link.COMP_GIMBAL).gimbal_device_attitude_status_send(
            0, 0, boot_ms, flags, [float(q[3]), float(q[0]), float(q[1]), float(q[2])], math.nan, math.nan,
            math.nan, 0)

    def _vision(self) -> None:
        if not self.config.vision or self._snapshot is None:
            return
        s = self.snapshot()
        p = s.position_ned + self._step_wander(1.0 / self.config.vision_hz)
        self.encoder(COMP_VIO).vision_position_estimate_send(
            int(s.time_s * 1e6), float(p[0]), float(p[1]), float(p[2]), float(s.roll), float(s.pitch), float(s.yaw))

    def reseed(self, seed: int) -> None:
        """Benchmarks: the wander's noise from ``seed`` from now on, for the next trial (applied by the
        companion's own thread at its next wander step). Its state goes on where it is: a new stationary draw
        would move the GNSS fix or the odometry by up to a metre at once, which the firmware's EKF takes for
        a glitch, where our vehicle's estimate (and the teleport after it) has no filter to upset."""
        self._reseed = int(seed)

    def _step_wander(self, dt: float) -> np.ndarray:
        if self._reseed is not None:
            seed, self._reseed = self._reseed, None
            self._rng = np.random.default_rng([seed, 197])
        fast = self._rng.standard_normal(3) if self._wander.fast is not None else None
        return self._wander.step(dt, self._rng.standard_normal(3), fast)

    def _gnss_wander(self) -> None:
        """Outdoors: the wander as the simulated GNSS's offset (SIM_GPS1_GLTCH_X/Y: degrees of latitude and
        longitude, Z: metres up), set by PARAM_SET where it moved by a millimetre or more. The firmware's
        own white noise (SIM_GPS1_NOISE, 0 in copter.parm) and its 100 ms lag stay as they are."""
        if not self.config.gnss_wander or self.config.vision or self._snapshot is None:
            return
        err = self._step_wander(1.0 / self.config.gnss_wander_hz).copy()
        values = (*self.config.origin.offset_deg(err[0], err[1]), -err[2])
        for axis, k, value in zip("XYZ", range(3), values, strict=True):
            if abs(err[k] - self._glitch_sent[k]) >= 1e-3:
                self._conn.mav.param_set_send(self.config.system_id, link.COMP_AUTOPILOT,
                                              f"SIM_GPS1_GLTCH_{axis}".encode(), float(value),
                                              self._d.MAV_PARAM_TYPE_REAL32)
                self._glitch_sent[k] = err[k]


__all__ = ["Companion", "CompanionConfig"]
