"""Parameters: PARAM_SET / PARAM_REQUEST_READ confirmed by the vehicle's PARAM_VALUE echo, and the link-loss
failsafe's parameter."""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from rephoto.drone import link
from rephoto.drone.core import DroneCore
from rephoto.drone.telemetry import TelemetryPlugin
from rephoto.errors import CommandRejected, ConfigError, UnknownParameter

logger = logging.getLogger(__name__)


def _same_value(a: float, b: float) -> bool:
    """Parameter values equal as a REAL32 carries them."""
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6)


class Params:
    """The vehicle's parameters over the link of ``core``."""

    def __init__(self, core: DroneCore, telemetry: TelemetryPlugin) -> None:
        self._core = core
        self._tel = telemetry

    def _param_echo(self, name: str, mark: int, until: float, want: float | None) -> tuple[Any, float] | None:
        """The first PARAM_VALUE of ``name`` after ``mark`` (the first equal to ``want`` when one comes before
        ``until``, else the last one seen), with its decoded value; None if none came."""
        seen = None
        with self._core.cond:
            while True:
                serial, msg = self._core.params.get(name, (0, None))
                if serial > mark:
                    mark = serial
                    value = link.param_decode(self._core.mav_autopilot, float(msg.param_value), int(msg.param_type))
                    seen = (msg, value)
                    if want is None or _same_value(seen[1], want):
                        return seen
                remaining = until - time.monotonic()
                if remaining <= 0:
                    return seen
                self._core.cond.wait(min(remaining, 0.1))

    def set_param(self, name: str, value: float, param_type: int | None = None, timeout_s: float = 5.0) -> float:
        """PARAM_SET ``name`` = ``value`` and wait for the vehicle's PARAM_VALUE echo (re-sent on each of
        ``command_attempts`` tries). Returns the echoed value. UnknownParameter when no echo comes while the
        vehicle is heard (ArduPilot ignores a PARAM_SET for a name it does not have); LinkError when the link is
        lost meanwhile; CommandRejected when the echo carries another value (the vehicle refused or clamped it)."""
        d = self._core.d
        if len(name.encode()) > 16 or not name:
            raise ConfigError(f"parameter name must be 1–16 characters, got {name!r}")
        if not math.isfinite(value):
            raise ConfigError(f"parameter {name}: value must be finite, got {value!r}")
        ptype = int(d.MAV_PARAM_TYPE_REAL32 if param_type is None else param_type)
        raw = link.param_encode(self._core.mav_autopilot, value, ptype)
        deadline = time.monotonic() + timeout_s
        per_try = timeout_s / self._core.config.command_attempts
        seen = None
        for _ in range(self._core.config.command_attempts):
            with self._core.cond:
                mark = self._core.params.get(name, (0, None))[0]
            self._core.send("param_set_send", self._core.target_system, self._core.target_component, name.encode(), raw,
                            ptype)
            seen = self._param_echo(name, mark, min(deadline, time.monotonic() + per_try), value) or seen
            if seen is not None and _same_value(seen[1], value):
                return seen[1]
        if seen is None:
            self._tel.check_heartbeat(self._tel.telemetry(), f"parameter {name}")
            raise UnknownParameter(f"parameter {name}: {self._core.url} has no such parameter (no PARAM_VALUE echo to "
                                   f"{self._core.config.command_attempts} PARAM_SETs in {timeout_s:g} s)")
        raise CommandRejected(f"parameter {name}: set to {value:g} but {self._core.url} reports {seen[1]:g}")

    def get_param(self, name: str, timeout_s: float = 3.0) -> float:
        """PARAM_REQUEST_READ ``name``: its value. UnknownParameter when the vehicle, still heard, does not
        answer any of ``command_attempts`` requests; LinkError when the link is lost meanwhile."""
        if len(name.encode()) > 16 or not name:
            raise ConfigError(f"parameter name must be 1–16 characters, got {name!r}")
        deadline = time.monotonic() + timeout_s
        per_try = timeout_s / self._core.config.command_attempts
        for _ in range(self._core.config.command_attempts):  # the request or its answer may be lost: ask again
            with self._core.cond:
                mark = self._core.params.get(name, (0, None))[0]
            self._core.send("param_request_read_send", self._core.target_system, self._core.target_component,
                            name.encode(), -1)
            seen = self._param_echo(name, mark, min(deadline, time.monotonic() + per_try), None)
            if seen is not None:
                return seen[1]
        self._tel.check_heartbeat(self._tel.telemetry(), f"parameter {name}")
        raise UnknownParameter(f"parameter {name}: {self._core.url} has no such parameter (no PARAM_VALUE for "
                               f"{self._core.config.command_attempts} requests in {timeout_s:g} s)")

    def set_link_loss_action(self, action: str, timeout_s: float = 5.0) -> None:
        """What the vehicle does on its own when this ground station's HEARTBEAT stops: ``RTL``, ``LAND`` or
        ``HOLD``. Sets the autopilot's standard parameter (its type from the HEARTBEAT) and confirms it by the
        echo: ArduPilot Copter ``FS_GCS_ENABLE`` (RTL 1, LAND 5, HOLD 7 "brake or land": BRAKE holds
        position); PX4 ``NAV_DLL_ACT`` (Hold 1, Return 2, Land 3). The loss timeout stays the vehicle's
        (FS_GCS_TIMEOUT, default 5 s; PX4 COM_DL_LOSS_T). ConfigError for another action, LinkError for
        another autopilot, LinkTimeout / CommandRejected when the vehicle does not confirm it."""
        name, value, ptype = link.link_loss_param(self._core.mav_autopilot, action)
        self.set_param(name, value, ptype, timeout_s)
        logger.info("link-loss action %s: %s = %d on %s", action.upper(), name, value, self._core.url)
