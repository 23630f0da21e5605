"""The autopilot's parameters: the ArduPilot names it answers, and PARAM_REQUEST_LIST / READ / SET.

A mixin of :class:`~rephoto.sim.autopilot.Autopilot`, like :mod:`rephoto.sim.telemetry_messages`: it uses the
autopilot's encoder ``_mav``, dialect ``_d``, vehicle and ``_for_us``. Integers are typed as ArduPilot types
them and travel cast to float.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from rephoto.drone import link
from rephoto.errors import ConfigError
from rephoto.sim.vehicle import SEVERITY_WARNING


@dataclass(frozen=True)
class Param:
    field: str | None  # VehicleConfig field it maps to (None: fixed value)
    scale: float = 1.0  # param = field × scale
    value: float = 0.0
    type: str = "REAL32"  # MAV_PARAM_TYPE_<type>, as ArduPilot declares it; integers travel cast to float


PARAMS: dict[str, Param] = {
    "SYSID_THISMAV": Param(None, value=1.0, type="INT16"),
    "FS_GCS_ENABLE": Param("gcs_failsafe", type="INT8"),
    "FS_GCS_TIMEOUT": Param("gcs_failsafe_timeout_s"),
    "WPNAV_SPEED": Param("speed_xy_mps", 100.0),
    "WPNAV_SPEED_UP": Param("speed_up_mps", 100.0),
    "WPNAV_SPEED_DN": Param("speed_down_mps", 100.0),
    "WPNAV_ACCEL": Param("accel_xy_mps2", 100.0),
    "LAND_SPEED": Param("land_speed_mps", 100.0, type="INT16"),
    "RTL_ALT": Param("rtl_alt_m", 100.0, type="INT32"),
    "RTL_LOIT_TIME": Param("rtl_loiter_s", 1000.0, type="INT32"),
    "ANGLE_MAX": Param("angle_max_deg", 100.0, type="INT16"),
    "DISARM_DELAY": Param("disarm_delay_s", type="INT8"),
    "FS_OPTIONS": Param("fs_options", type="INT32"),
    "GUID_TIMEOUT": Param("velocity_timeout_s"),
    "FENCE_ENABLE": Param("fence_enable", type="INT8"),
    "FENCE_TYPE": Param("fence_type", type="INT8"),
    "FENCE_ACTION": Param("fence_action", type="INT8"),
    "FENCE_ALT_MAX": Param("fence_alt_max_m"),
    "ARMING_CHECK": Param("arming_check", type="INT32"),
}


class ParameterProtocol:
    """PARAM_* handlers of the autopilot (a mixin: the state lives on the Autopilot)."""

    def _on_param_request_list(self, msg: Any) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            for i, name in enumerate(PARAMS):
                self._send_param(name, i)

    def _on_param_request_read(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        names = list(PARAMS)
        name = link.text_field(msg.param_id)
        if name in PARAMS:
            self._send_param(name, names.index(name))
        elif 0 <= msg.param_index < len(names):
            self._send_param(names[msg.param_index], msg.param_index)

    def _on_param_set(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = link.text_field(msg.param_id)
        par = PARAMS.get(name)
        if par is None:
            return  # as ArduPilot: unknown names are ignored
        if par.field is not None and math.isfinite(msg.param_value):
            current = getattr(self.vehicle.config, par.field)
            value: Any = msg.param_value / par.scale
            if isinstance(current, bool):
                value = bool(round(value))
            elif isinstance(current, int) and float(value).is_integer():
                value = int(value)
            try:
                if par.type != "REAL32" and not float(msg.param_value).is_integer():
                    raise ConfigError(f"{msg.param_value:g} is not an integer")
                self.vehicle.config = replace(self.vehicle.config, **{par.field: value})
            except ConfigError as e:
                self.statustext(SEVERITY_WARNING, f"{name}: {e}"[:50])
        self._send_param(name, list(PARAMS).index(name))

    def _send_param(self, name: str, index: int) -> None:
        par = PARAMS[name]
        value = par.value if par.field is None else float(getattr(self.vehicle.config, par.field)) * par.scale
        if par.type != "REAL32":
            value = float(round(value))
        ptype = getattr(self._d, "MAV_PARAM_TYPE_" + par.type)
        self._mav.param_value_send(name.encode(), value, ptype, len(PARAMS), index)
