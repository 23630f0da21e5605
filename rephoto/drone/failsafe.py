"""The ground-station-loss failsafe on the vehicle: what it does on its own when this client's HEARTBEAT stops.

``configure_link_loss(drone, "RTL", loss_timeout_s=5.0)`` sets and reads back, on ArduPilot Copter:

- ``FS_GCS_ENABLE`` from the action (RTL 1, LAND 5, HOLD 7 "brake or land", see :mod:`rephoto.drone.link`);
- ``FS_GCS_TIMEOUT``, the seconds without a GCS HEARTBEAT before it acts (where given; 2–120 s);
- ``FS_OPTIONS`` (where the vehicle has it), read, changed and written back: the two bits that would let the
  GCS failsafe pass (GCS_CONTINUE_IF_AUTO 2, GCS_CONTINUE_IF_PILOT_CONTROL 16) cleared, so that it acts in every
  mode; CONTINUE_IF_LANDING 8 set, so that a landing already under way goes on instead of turning into an RTL;
  the radio-failsafe bits left as they were.

On PX4 it sets ``NAV_DLL_ACT`` and ``COM_DL_LOSS_T``. Every value is confirmed twice: by the PARAM_SET echo and
by a PARAM_REQUEST_READ afterwards. ConfigError for a bad action or timeout; UnknownParameter, CommandRejected,
LinkTimeout when the vehicle does not take or confirm a value.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from rephoto.drone import link
from rephoto.errors import CommandRejected, ConfigError, ModeChanged, RephotoError, UnknownParameter

logger = logging.getLogger(__name__)

# ArduCopter FS_OPTIONS bits (Copter::FailsafeOption)
FS_OPT_GCS_CONTINUE_IF_AUTO = 1 << 1
FS_OPT_CONTINUE_IF_LANDING = 1 << 3
FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL = 1 << 4
# (parameter of the loss timeout, its range in seconds, MAV_PARAM_TYPE name) per autopilot
_TIMEOUT_PARAM = {"ARDUPILOTMEGA": ("FS_GCS_TIMEOUT", (2.0, 120.0), "REAL32"),
                  "PX4": ("COM_DL_LOSS_T", (1.0, 300.0), "INT32")}


@dataclass(frozen=True, kw_only=True)
class LinkLossSettings:
    """The vehicle's GCS-loss failsafe as read back after :func:`configure_link_loss`."""

    action: str  # RTL | LAND | HOLD
    enable_param: str  # FS_GCS_ENABLE (ArduPilot) | NAV_DLL_ACT (PX4)
    enable_value: int
    timeout_param: str
    timeout_s: float  # the vehicle's loss timeout, in its own (simulated) seconds
    options: int | None  # FS_OPTIONS read back; None where the vehicle has none (PX4, rephoto's own simulator)


def _confirm(drone: Any, name: str, value: float, ptype: int, timeout_s: float) -> float:
    """Set ``name`` (echo-confirmed) and read it back; CommandRejected when the read-back differs."""
    drone.set_param(name, value, ptype, timeout_s)
    got = drone.get_param(name, timeout_s)
    if not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-6):
        raise CommandRejected(f"parameter {name}: set to {value:g} but reads back {got:g}")
    return float(got)


def fs_options_for_link_loss(current: int) -> int:
    """``FS_OPTIONS`` with the GCS failsafe acting in every mode and a landing left to go on (see above)."""
    return (int(current) & ~(FS_OPT_GCS_CONTINUE_IF_AUTO | FS_OPT_GCS_CONTINUE_IF_PILOT_CONTROL)
            ) | FS_OPT_CONTINUE_IF_LANDING


def configure_link_loss(drone: Any, action: str, loss_timeout_s: float | None = None,
                        timeout_s: float = 5.0) -> LinkLossSettings:
    """Set the GCS-loss failsafe of the vehicle ``drone`` (a :class:`~rephoto.drone.client.Drone`) to ``action``
    (RTL | LAND | HOLD, a mission's ``safety.link_loss_action``) after ``loss_timeout_s`` (None: keep the
    vehicle's) and confirm it by reading every parameter back. ``timeout_s`` bounds each parameter exchange."""
    d = link.mavlink_dialect()
    autopilot = int(drone.autopilot_id)
    name, value, ptype = link.link_loss_param(autopilot, action)
    kind = "PX4" if autopilot == d.MAV_AUTOPILOT_PX4 else "ARDUPILOTMEGA"
    t_name, (t_lo, t_hi), t_type = _TIMEOUT_PARAM[kind]
    if loss_timeout_s is not None and not (math.isfinite(loss_timeout_s) and t_lo <= loss_timeout_s <= t_hi):
        raise ConfigError(f"link-loss timeout: {t_name} must be {t_lo:g}–{t_hi:g} s, got {loss_timeout_s!r}")
    t_ptype = int(getattr(d, f"MAV_PARAM_TYPE_{t_type}"))
    if loss_timeout_s is not None:  # the timeout first: the failsafe is never on with a stale one
        loss = _confirm(drone, t_name, round(loss_timeout_s) if t_type == "INT32" else loss_timeout_s, t_ptype,
                        timeout_s)
    else:
        loss = float(drone.get_param(t_name, timeout_s))
    options = None
    if kind == "ARDUPILOTMEGA":
        try:
            current = int(drone.get_param("FS_OPTIONS", timeout_s))
        except UnknownParameter:
            logger.info("the vehicle has no FS_OPTIONS: its GCS failsafe acts as FS_GCS_ENABLE says")
        else:
            options = int(_confirm(drone, "FS_OPTIONS", fs_options_for_link_loss(current),
                                   int(d.MAV_PARAM_TYPE_INT32), timeout_s))
    enabled = int(_confirm(drone, name, value, ptype, timeout_s))
    settings = LinkLossSettings(action=str(action).upper(), enable_param=name, enable_value=enabled,
                                timeout_param=t_name, timeout_s=loss, options=options)
    logger.info("link-loss failsafe: %s", settings)
    return settings


def took_over(drone: Any, err: BaseException | None = None) -> str | None:
    """Why the vehicle is no longer flying this client's targets, when it changed mode on its own (a failsafe, the
    fence, a pilot): one line naming the mode, e.g. ``the vehicle switched to RTL on its own (GCS Failsafe)``,
    from ``err`` (a ModeChanged carries its ``event``) or the drone's standing :meth:`mode_event`; a ModeChanged
    without one says what it said. None when nothing took over (or the drone cannot tell, e.g. a test's fake)."""
    event = getattr(err, "event", None)
    if event is None:
        probe = getattr(drone, "mode_event", None)
        try:
            event = probe() if callable(probe) else None
        except RephotoError as e:  # a lost link: not a mode change
            logger.debug("took_over: %s", e)
            event = None
    reason = getattr(event, "reason", None)
    if callable(reason):
        text = reason()
        if isinstance(text, str):
            return text
    if isinstance(err, ModeChanged):
        return f"the vehicle left its flight mode: {err}"
    return None


def exit_note(drone: Any, timeout_s: float = 1.0) -> str | None:
    """For a short-lived command about to close its link: one line saying that the vehicle's GCS failsafe will
    act ``FS_GCS_TIMEOUT`` s after this ground station's HEARTBEAT stops, where FS_GCS_ENABLE is set and the
    vehicle is armed (disarmed, the firmware does nothing); None otherwise, or when the vehicle does not answer."""
    d = link.mavlink_dialect()
    try:
        tel = drone.telemetry()
        if int(drone.autopilot_id) != d.MAV_AUTOPILOT_ARDUPILOTMEGA or not tel.armed:
            return None
        enable = int(drone.get_param("FS_GCS_ENABLE", timeout_s))
        if not enable:
            return None
        after = float(drone.get_param("FS_GCS_TIMEOUT", timeout_s))
        try:
            options = int(drone.get_param("FS_OPTIONS", timeout_s))
        except UnknownParameter:
            options = 0
    except RephotoError as e:
        logger.debug("exit note: %s", e)
        return None
    action = {v: k for k, v in link.ARDUPILOT_FS_GCS_ENABLE.items()}.get(enable, f"action {enable}")
    landing = tel.mode == "LAND" and options & FS_OPT_CONTINUE_IF_LANDING
    then = "; the landing goes on (FS_OPTIONS)" if landing else ""
    return (f"note: the vehicle's link-loss failsafe (FS_GCS_ENABLE {enable}: {action}) will fire {after:g} s after "
            f"this command exits unless another ground station keeps the link{then}")


__all__ = ["LinkLossSettings", "configure_link_loss", "exit_note", "fs_options_for_link_loss", "took_over"]
