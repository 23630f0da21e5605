"""Telemetry: the vehicle's state as its messages report it (:class:`Telemetry`), the bounded waits on it
(which end at once when the link is lost or the vehicle changes mode on its own: :class:`ModeEvent`), and
whether it is ready to arm."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rephoto.drone import link
from rephoto.drone.command_long import Commands
from rephoto.drone.core import DroneCore
from rephoto.drone.ekf import ekf_flag_names
from rephoto.errors import LinkError, LinkTimeout, ModeChanged, VehicleNotReady

NAN = float("nan")


# Pre-arm failures that clear by themselves once the sensors settle: ArduPilot passes its gyro and accel
# consistency checks only after its IMUs have agreed for 10 s since boot, so a SITL started on a loaded machine
# can report "PreArm: Gyros inconsistent" for longer than the patience (seen once in five fresh-clone suites).
SETTLING_PREARM = ("gyros inconsistent", "accels inconsistent")


def settling_prearm(texts: list[str]) -> bool:
    """Whether the vehicle's current pre-arm reasons (``PreArm: ...`` texts) are all ones that clear by themselves."""
    return bool(texts) and all(any(k in t.lower() for k in SETTLING_PREARM) for t in texts)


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



class TelemetryPlugin:
    """Reads and waits on what ``core`` received; ``commands`` asks for the pre-arm checks."""

    def __init__(self, core: DroneCore, commands: Commands) -> None:
        self._core = core
        self._cmd = commands

    def telemetry(self) -> Telemetry:
        """The latest telemetry (never blocks)."""
        d = self._core.d
        core = self._core
        with core.cond:
            pos, att, hb, sys = core.pos, core.att, core.hb_msg, core.sys
            landed_state, gimbal, pos_time, hb_time = core.landed_state, core.gimbal, core.pos_time, core.hb_time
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

    def position_at(self, time_s: Any) -> np.ndarray:
        """Where the vehicle reported itself (local NED) at vehicle time ``time_s``: (3,) for a float, S×3 for
        S of them, interpolated between the LOCAL_POSITION_NEDs around it; NaN where ``time_s`` is not within
        the recent history."""
        with self._core.cond:
            hist = list(self._core.pos_history)
        return _interpolated(hist, np.asarray(time_s, np.float64), 3)

    def yaw_at(self, time_s: Any) -> Any:
        """The heading the vehicle reported (rad) at vehicle time ``time_s`` (a float or an array of them),
        interpolated between the ATTITUDEs around it (unwrapped across ±π); NaN where ``time_s`` is not within
        the recent history."""
        with self._core.cond:
            hist = list(self._core.yaw_history)
        out = _interpolated(hist, np.asarray(time_s, np.float64), 1, unwrap=True)[..., 0]
        return float(out) if out.ndim == 0 else out

    def statustexts(self) -> list[str]:
        """Every STATUSTEXT received so far (oldest first, the last ``statustext_keep``)."""
        with self._core.cond:
            return [text for _, _, text in self._core.statustext_log]

    def check_heartbeat(self, tel: Telemetry, what: str) -> None:
        """LinkError when the vehicle, once heard, has sent no HEARTBEAT for ``link_lost_s`` or has closed the
        connection: a dead vehicle ends a wait at once instead of at its timeout."""
        if link.peer_closed(self._core.conn):
            raise LinkError(f"{what}: {self._core.url} closed the connection (link lost)")
        if math.isfinite(tel.heartbeat_age_s) and tel.heartbeat_age_s > self._core.config.link_lost_s:
            raise LinkError(f"{what}: no HEARTBEAT from {self._core.url} for {tel.heartbeat_age_s:.0f} s (link lost)")

    def check_mode(self, what: str) -> None:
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
        with self._core.cond:
            event, wanted = self._core.mode_switch, self._core.wanted_mode
            if event is None:
                return None

            # what it said about the switch: from a HEARTBEAT period before the HEARTBEAT that showed it (the text
            # may come first) to just after
            period = 1.0 / self._core.time_scale
            first, last = event[2] - max(0.2, 1.2 * period), event[2] + max(0.5, period)

            def said() -> list[str]:
                return [text for t, _, text in self._core.statustext_log if first <= t <= last]

            self._core.cond.wait_for(lambda: bool(said()), max(0.0, event[2] + wait_reason_s - time.monotonic()))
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
            self.check_heartbeat(tel, what)
            self.check_mode(what)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LinkTimeout(f"{what}: not reached within {timeout_s:g} s ({self._core.url})")
            with self._core.cond:
                self._core.cond.wait(min(remaining, 0.1))

    def wait_mode(self, mode: str, timeout_s: float = 10.0) -> Telemetry:
        """Wait until the vehicle is in ``mode``, and expect it from then on: a mode it switched to on its own
        (a failsafe's RTL) no longer ends the waits that follow."""
        mode = mode.upper()
        tel = self.wait_for(lambda t: t.mode == mode, timeout_s, f"mode {mode}")
        with self._core.cond:
            if self._core.mode_now == mode:
                self._core.wanted_mode, self._core.mode_switch = mode, None
        return tel

    def readiness(self) -> tuple[bool, str]:
        """(ready to arm, what is missing): a position estimate (LOCAL_POSITION_NED), a healthy EKF (where the
        vehicle streams EKF_STATUS_REPORT) and the pre-arm checks passing (SYS_STATUS's PREARM_CHECK bit, where
        it reports one, in a report sent after the EKF turned healthy: the bit reads healthy before the first
        check has run)."""
        d = self._core.d
        core = self._core
        with core.cond:
            pos, sys_entry, ekf_entry = core.pos, core.latest.get("SYS_STATUS"), core.latest.get("EKF_STATUS_REPORT")
            ekf_good = 0 if not core.ekf_stream else core.ekf_good_serial
        if core.ekf_stream:
            if ekf_entry is None:
                return False, "no EKF_STATUS_REPORT yet"
            if ekf_good is None:
                return False, f"EKF not healthy (flags {ekf_flag_names(d, int(ekf_entry[1].flags))})"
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
        with self._core.cond:
            texts = [text for _, _, text in self._core.statustext_log if text.lower().startswith("prearm")]
        return list(dict.fromkeys(reversed(texts)))[:keep][::-1]

    def wait_ready(self, timeout_s: float = 90.0, prearm_patience_s: float = 15.0) -> Telemetry:
        """Wait (``timeout_s`` wall seconds) until the vehicle could arm (see :meth:`readiness`): ArduPilot
        SITL needs about 37 s of simulated time from a cold start. VehicleNotReady on timeout, or once the
        pre-arm checks have kept failing with a healthy EKF for ``prearm_patience_s`` of vehicle time (a low
        battery, a spot outside the fence: waiting will not help), with what was missing and the vehicle's own
        latest pre-arm STATUSTEXTs (asked for with MAV_CMD_RUN_PREARM_CHECKS when none came); LinkError when
        the link is lost. A check that passes by itself once the sensors settle (``settling_prearm``) starts
        the patience again, within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        failing_since = math.nan  # vehicle time the pre-arm checks were first seen failing with a healthy EKF
        waited = f"within {timeout_s:g} s"
        while True:
            ok, missing = self.readiness()
            if ok:
                return self.telemetry()
            tel = self.telemetry()
            self.check_heartbeat(tel, "wait_ready")
            if missing != "pre-arm checks failing":
                failing_since = math.nan
            elif math.isnan(failing_since):
                failing_since = tel.time_s
            elif tel.time_s - failing_since > prearm_patience_s:
                if not settling_prearm(self._prearm_reasons(fresh=True)):
                    waited = f"(its pre-arm checks kept failing for {prearm_patience_s:g} s with a healthy EKF)"
                    break
                failing_since = tel.time_s
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            with self._core.cond:
                self._core.cond.wait(min(remaining, 0.1))
        said = self._prearm_reasons(fresh=False)
        says = f"; it says: {'; '.join(said)}" if said else "; it sent no PreArm message"
        raise VehicleNotReady(f"the vehicle at {self._core.url} was not ready to arm {waited}: {missing}{says}")

    def _prearm_reasons(self, fresh: bool) -> list[str]:
        """The vehicle's latest pre-arm STATUSTEXTs. The firmware repeats them only every 30 s, so they are asked
        for (MAV_CMD_RUN_PREARM_CHECKS, bounded by a second) when none came or, with ``fresh``, to hear the
        checks failing now rather than those of earlier."""
        if fresh or not self.prearm_texts():
            mark = time.monotonic()
            with contextlib.suppress(LinkError):
                self._cmd.command_long(self._core.d.MAV_CMD_RUN_PREARM_CHECKS, (), 1.0)
                with self._core.cond:
                    self._core.cond.wait_for(lambda: bool(self._prearm_since(mark)), 1.0)
            if fresh and self._prearm_since(mark):
                return self._prearm_since(mark)
        return self.prearm_texts()

    def _prearm_since(self, mark: float) -> list[str]:
        """The distinct pre-arm STATUSTEXTs received since ``mark`` (``time.monotonic()``)."""
        with self._core.cond:
            texts = [text for t, _, text in self._core.statustext_log if t >= mark]
        return list(dict.fromkeys(t for t in texts if t.lower().startswith("prearm")))


def _interpolated(hist: list[tuple[float, ...]], t: np.ndarray, k: int, unwrap: bool = False) -> np.ndarray:
    """The ``k`` values of a time-ordered history [(t, v1, ..., vk)] at times ``t`` (shape S), linearly
    interpolated (angles unwrapped first with ``unwrap``): shape S + (k,); NaN outside the history or with
    fewer than two reports."""
    if len(hist) < 2:
        return np.full((*t.shape, k), NAN)
    a = np.asarray(hist, np.float64)
    values = np.unwrap(a[:, 1:], axis=0) if unwrap else a[:, 1:]
    inside = ((t >= a[0, 0]) & (t <= a[-1, 0]))[..., None]  # NaN times are outside
    out = np.stack([np.interp(t, a[:, 0], values[:, j]) for j in range(k)], axis=-1)
    return np.where(inside, out, NAN)
