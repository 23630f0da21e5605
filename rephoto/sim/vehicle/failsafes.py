"""Failsafes and battery: GCS heartbeat loss (FS_GCS_ENABLE, FS_GCS_TIMEOUT, FS_OPTIONS), battery warning and
failsafe, current draw."""

from __future__ import annotations

import math

from rephoto.sim.vehicle.config import (
    FS_OPT_CONTINUE_IF_LANDING,
    FS_OPT_GCS_CONTINUE_IF_AUTO,
    FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL,
    GCS_FAILSAFE_MODES,
    HOLD_MODES,
    SEVERITY_CRITICAL,
    SEVERITY_WARNING,
    G,
)


class FailsafeMixin:
    """The failsafe and battery half of :class:`~rephoto.sim.vehicle.Vehicle` (its state lives on the vehicle)."""

    def _update_failsafes(self) -> None:
        c = self.config
        if (
            c.gcs_failsafe
            and self._gcs_seen
            and self._armed
            and self._failsafe != "gcs"
            and self._t - self._gcs_last > c.gcs_failsafe_timeout_s
        ):
            self._gcs_failsafe()
        pct = 100.0 * self._soc()
        if not self._battery_warned and pct < c.battery_low_pct:
            self._battery_warned = True
            self.say(SEVERITY_WARNING, f"Battery low: {pct:.0f}%")
        if (
            c.battery_failsafe_pct > 0
            and pct < c.battery_failsafe_pct
            and self._failsafe != "battery"
            and self._armed
            and not self._landed
        ):
            self._failsafe = "battery"
            self.say(SEVERITY_CRITICAL, "Battery Failsafe: RTL")
            if self._mode not in ("RTL", "LAND"):
                self._enter_mode("RTL")

    def _gcs_failsafe(self) -> None:
        """The GCS heartbeat is lost: as Copter's failsafe_gcs_on_event, disarm on the ground, else take the
        FS_GCS_ENABLE action unless FS_OPTIONS lets the flight go on (a landing with CONTINUE_IF_LANDING, AUTO with
        GCS_CONTINUE_IF_AUTO or FS_GCS_ENABLE 2, a pilot-controlled mode with GCS_CONTINUE_IF_PILOT_CONTROL)."""
        self._failsafe = "gcs"
        c = self.config
        mode = GCS_FAILSAFE_MODES[c.gcs_failsafe]
        opts = c.fs_options
        if self._landed:
            self.say(SEVERITY_CRITICAL, "GCS Failsafe - Disarming")
            self._armed = False
            return
        landing = self._mode == "LAND" or (self._mode == "RTL" and self._rtl_phase == "land")
        if landing and opts & FS_OPT_CONTINUE_IF_LANDING:
            self.say(SEVERITY_CRITICAL, "GCS Failsafe - Continuing Landing")
        elif self._mode == "AUTO" and (opts & FS_OPT_GCS_CONTINUE_IF_AUTO or c.gcs_failsafe == 2):
            self.say(SEVERITY_CRITICAL, "GCS Failsafe - Continuing Auto")
        elif self._mode in HOLD_MODES and opts & FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL:
            self.say(SEVERITY_CRITICAL, "GCS Failsafe - Continuing Pilot Control")
        else:
            self.say(SEVERITY_CRITICAL, "GCS Failsafe")  # the firmware's words: the mode change tells the action
            if self._mode != mode:
                self._enter_mode(mode)

    def _soc(self) -> float:
        return max(0.0, 1.0 - self._consumed_mah / self.config.battery_capacity_mah)

    def _update_battery(self, dt: float) -> None:
        c = self.config
        if not self._armed:
            self._current = 0.3
        elif self._landed:
            self._current = 1.5
        else:
            a, v = self._a_cmd, self._v
            load = 1.0 + 0.5 * math.hypot(a[0], a[1], a[2]) / G + 0.02 * float(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
            self._current = c.hover_current_a * load
        self._consumed_mah += self._current * dt / 3.6
