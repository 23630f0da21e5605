"""The vehicle in the flight log, at its own rate: a background thread samples ``drone.telemetry()``.

Each fresh sample (a new vehicle time) writes
- ``/vehicle/pose``  foxglove.PoseInFrame of ``base_link`` (FLU) in ``world`` (the local NED origin, ENU)
- ``/tf``  ``world`` → ``base_link``
- ``/vehicle/state``  JSON (``VEHICLE_STATE``): attitude, velocity, gimbal, mode, armed, battery, link age

and each change worth a look (mode, armed, heartbeat lost, battery low) a Log. While recording, the
drone's MAVLink listener (``add_listener``, when it has one) feeds ``FlightLog.mavlink``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import check_fields
from rephoto.flightlog.schema import NUMBER, JsonKind, frame_transform, json_object, pose_in_frame

logger = logging.getLogger(__name__)

_NED3 = {"type": "object", "properties": {k: NUMBER for k in ("north", "east", "down")},
         "required": ["north", "east", "down"], "additionalProperties": False}
VEHICLE_STATE = JsonKind("rephoto.VehicleState", json_object("Vehicle state", {
    "vehicle_time_s": NUMBER,
    "position_ned": _NED3, "velocity_ned": _NED3, "speed_m_s": NUMBER,
    "roll": NUMBER, "pitch": NUMBER, "yaw": NUMBER, "gimbal_pitch": NUMBER,
    "mode": {"type": ["string", "null"]}, "armed": {"type": ["boolean", "null"]},
    "landed": {"type": ["boolean", "null"]},
    "battery_voltage": NUMBER, "battery_remaining_pct": NUMBER, "heartbeat_age_s": NUMBER,
}, description="Telemetry as the client reports it: metres, m/s, radians (gimbal pitch positive up), "
               "vehicle seconds; null where unknown"))

R_FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])


def vehicle_pose_enu(position_ned: np.ndarray, roll: float, pitch: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """The body (FLU, as ``base_link``) in local ENU: (position, quaternion xyzw of R_enu_from_flu)."""
    R = geometry.R_ENU_FROM_NED @ geometry.ned_from_frd(roll, pitch, yaw) @ R_FRD_FROM_FLU
    return geometry.ned_to_enu(position_ned), geometry.quaternion_xyzw(R)


def _angle(tel: Any, name: str) -> float:
    v = getattr(tel, name, math.nan)
    return float(v) if v is not None else math.nan


def _ned(v: Any) -> dict[str, float]:
    a = np.asarray(v if v is not None else np.full(3, np.nan), np.float64).reshape(3)
    return {"north": float(a[0]), "east": float(a[1]), "down": float(a[2])}


def state_record(tel: Any) -> dict[str, Any]:
    """A ``Telemetry`` (or a fake with some of its fields) as a ``VEHICLE_STATE`` payload."""
    v = getattr(tel, "velocity_ned", None)
    armed, landed = getattr(tel, "armed", None), getattr(tel, "landed", None)
    return {
        "vehicle_time_s": float(getattr(tel, "time_s", math.nan)),
        "position_ned": _ned(getattr(tel, "position_ned", None)), "velocity_ned": _ned(v),
        "speed_m_s": float(np.linalg.norm(v)) if v is not None else math.nan,
        "roll": _angle(tel, "roll"), "pitch": _angle(tel, "pitch"), "yaw": _angle(tel, "yaw"),
        "gimbal_pitch": _angle(tel, "gimbal_pitch"),
        "mode": getattr(tel, "mode", None), "armed": None if armed is None else bool(armed),
        "landed": None if landed is None else bool(landed),
        "battery_voltage": float(getattr(tel, "battery_voltage", math.nan)),
        "battery_remaining_pct": float(getattr(tel, "battery_remaining_pct", math.nan)),
        "heartbeat_age_s": float(getattr(tel, "heartbeat_age_s", math.nan)),
    }


@dataclass(frozen=True, kw_only=True)
class RecorderConfig:
    """``hz``: telemetry samples per wall second; ``join_timeout_s``: the most ``stop`` waits for the thread;
    a Log when the heartbeat is older than ``heartbeat_lost_s`` or the battery under ``battery_low_pct``."""

    hz: float = 5.0
    join_timeout_s: float = 2.0
    heartbeat_lost_s: float = 3.0
    battery_low_pct: float = 20.0

    def __post_init__(self) -> None:
        check_fields(self, {"hz": 0 < self.hz <= 100, "join_timeout_s": self.join_timeout_s > 0,
                            "heartbeat_lost_s": self.heartbeat_lost_s > 0})


class TelemetryRecorder:
    """Samples a drone's telemetry into a FlightLog from a daemon thread; ``start`` / ``stop``.

    Nothing it does raises into the caller: a failed sample is counted (``errors``) and skipped.
    """

    def __init__(self, log: Any, drone: Any, config: RecorderConfig | None = None) -> None:
        self.log, self.drone, self.config = log, drone, config or RecorderConfig()
        self.samples = self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="flightlog-telemetry", daemon=True)
        self._listening = False
        self._last_time = math.nan
        self._last: dict[str, Any] = {}  # mode, armed, link_lost, battery_low as last logged

    # -- lifetime --

    def start(self) -> None:
        if hasattr(self.drone, "add_listener"):
            try:
                self.drone.add_listener(self.log.mavlink)
                self._listening = True
            except Exception as e:  # a recorder never stops a flight
                logger.warning("flight log: cannot listen to the MAVLink link: %s", e)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(self.config.join_timeout_s)
            if self._thread.is_alive():
                logger.warning("flight log: telemetry thread still busy after %.1f s", self.config.join_timeout_s)
        if self._listening and hasattr(self.drone, "remove_listener"):
            try:
                self.drone.remove_listener(self.log.mavlink)
            except Exception as e:
                logger.warning("flight log: cannot detach the MAVLink listener: %s", e)
        self._listening = False

    def _run(self) -> None:
        period = 1.0 / self.config.hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.sample()
            next_t += period
            now = time.monotonic()
            if next_t < now:  # a slow sample: skip the ticks it missed rather than burst
                next_t = now
            self._stop.wait(next_t - now)

    # -- one sample --

    def sample(self) -> bool:
        """Read the telemetry once and log it (when fresh) and its changes; False when nothing was written."""
        try:
            tel = self.drone.telemetry()
            t = time.time_ns()
            self._events(tel, t)
            vt = float(getattr(tel, "time_s", math.nan))
            if vt == self._last_time:  # the same position report as last time: nothing new to plot
                return False
            self._last_time = vt
            self._write(tel, t)
            self.samples += 1
            return True
        except Exception as e:  # a recorder never stops a flight
            self.errors += 1
            logger.debug("flight log: telemetry sample failed: %s", e)
            return False

    def _write(self, tel: Any, t: int) -> None:
        p = np.asarray(getattr(tel, "position_ned", np.full(3, np.nan)), np.float64)
        if np.all(np.isfinite(p)):
            att = [_angle(tel, k) for k in ("roll", "pitch", "yaw")]
            att = [a if math.isfinite(a) else 0.0 for a in att]
            pos, q = vehicle_pose_enu(p, *att)
            self.log.proto("/vehicle/pose", pose_in_frame(pos, q, "world", t), t)
            self.log.proto("/tf", frame_transform(pos, q, "world", "base_link", t), t)
        self.log.json("/vehicle/state", VEHICLE_STATE, state_record(tel), t)

    def _events(self, tel: Any, t: int) -> None:
        """Logs for what changed: mode, armed, heartbeat lost / back, battery low."""
        cfg, last = self.config, self._last
        mode, armed = getattr(tel, "mode", None), getattr(tel, "armed", None)
        hb = float(getattr(tel, "heartbeat_age_s", math.nan))
        battery = float(getattr(tel, "battery_remaining_pct", math.nan))
        first = not last
        if first:
            self.log.log(f"vehicle in {mode}, {'armed' if armed else 'disarmed'}", "info", "vehicle", t)
        else:
            if mode != last["mode"]:
                self.log.log(f"vehicle mode {last['mode']} -> {mode}", "warning", "vehicle", t)
            if armed != last["armed"]:
                self.log.log(f"vehicle {'armed' if armed else 'disarmed'}", "warning", "vehicle", t)
        lost = hb > cfg.heartbeat_lost_s
        if lost != last.get("link_lost", False):
            self.log.log(f"no heartbeat for {hb:.1f} s" if lost else "heartbeat back", "error" if lost else "info",
                         "vehicle", t)
        low = 0 <= battery < cfg.battery_low_pct
        if low and not last.get("battery_low", False):
            self.log.log(f"battery low: {battery:.0f} %", "warning", "vehicle", t)
        self._last = {"mode": mode, "armed": armed, "link_lost": lost, "battery_low": low}
