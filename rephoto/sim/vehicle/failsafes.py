"""Failsafes and battery: GCS heartbeat loss (FS_GCS_ENABLE), battery warning and failsafe, current draw."""

from __future__ import annotations

import math

from rephoto.sim.vehicle.config import (
    GCS_FAILSAFE_MODES,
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
        """The GCS heartbeat is lost: disarm on the ground, else take the FS_GCS_ENABLE action (a landing goes on)."""
        self._failsafe = "gcs"
        mode = GCS_FAILSAFE_MODES[self.config.gcs_failsafe]
        if self._landed:
            self.say(SEVERITY_CRITICAL, "GCS Failsafe: disarming")
            self._armed = False
        elif self._mode not in (mode, "LAND"):
            self.say(SEVERITY_CRITICAL, f"GCS Failsafe: {mode}")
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
