"""MAVLink traffic in the flight log: what was commanded and what the vehicle answered.

``record_mavlink(log, direction, msg)`` is the drone client's listener (``Drone.add_listener``):
- setpoints, commands, mode and parameter sets, gimbal commands (``"tx"``) on ``/mavlink/tx``;
- ACKs, parameter echoes, captured images (``"rx"``) on ``/mavlink/rx`` (JSON, ``MAVLINK_MESSAGE``);
- STATUSTEXT (failsafes and the autopilot's own warnings) as Logs at their severity, a refused
  COMMAND_ACK as a warning too;
- GLOBAL_POSITION_INT as a foxglove.LocationFix on ``/vehicle/fix`` (the Map panel).

Everything else (the telemetry streams, heartbeats) is left to the telemetry recorder.
"""

from __future__ import annotations

import logging
from typing import Any

from rephoto.flightlog.schema import JsonKind, json_object, timestamp

logger = logging.getLogger(__name__)

# message-name prefixes worth replaying (not the streams: MISSION_CURRENT, GIMBAL_DEVICE_ATTITUDE_STATUS, ...)
RECORDED = ("SET_POSITION_TARGET_", "SET_ATTITUDE_TARGET", "COMMAND_LONG", "COMMAND_INT", "COMMAND_ACK", "SET_MODE",
            "MISSION_ACK", "MISSION_ITEM", "MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "PARAM_SET",
            "PARAM_VALUE", "GIMBAL_MANAGER_SET_", "GIMBAL_DEVICE_SET_", "CAMERA_IMAGE_CAPTURED")
# MAV_SEVERITY (0 emergency .. 7 debug) -> foxglove.Log level
SEVERITY_LEVEL = {0: "fatal", 1: "fatal", 2: "error", 3: "error", 4: "warning", 5: "info", 6: "info", 7: "debug"}
_ACK_FINE = (0, 5)  # MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS

_FIELD = {"type": ["number", "string", "boolean", "array", "null"], "items": {"type": ["number", "string", "null"]}}
MAVLINK_MESSAGE = JsonKind("rephoto.MavlinkMessage", json_object("MAVLink message", {
    "type": {"type": "string"},
    "system": {"type": ["integer", "null"]}, "component": {"type": ["integer", "null"]},
    "command": {"type": ["string", "null"]}, "result": {"type": ["string", "null"]},
    "fields": {"type": "object", "additionalProperties": _FIELD},
}, description="A MAVLink message as pymavlink decodes it (fields in MAVLink units); command and result "
               "named for COMMAND_LONG / COMMAND_INT / COMMAND_ACK"))


def recorded(msg_type: str) -> bool:
    return msg_type.startswith(RECORDED)


def _src(msg: Any, name: str) -> int | None:
    try:
        return int(getattr(msg, name)())
    except (AttributeError, TypeError, ValueError):
        return None


def message_record(msg: Any) -> dict[str, Any]:
    """A pymavlink message as a ``MAVLINK_MESSAGE`` payload."""
    from rephoto.drone import link

    t = msg.get_type()
    fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
    for k in ("param_id", "text"):
        if k in fields:
            fields[k] = link.text_field(fields[k])
    cmd = fields.get("command") if t in ("COMMAND_LONG", "COMMAND_INT", "COMMAND_ACK") else None
    res = fields.get("result") if t == "COMMAND_ACK" else None
    return {"type": t, "system": _src(msg, "get_srcSystem"), "component": _src(msg, "get_srcComponent"),
            "command": None if cmd is None else link.enum_name("MAV_CMD", cmd),
            "result": None if res is None else link.enum_name("MAV_RESULT", res), "fields": fields}


def record_mavlink(log: Any, direction: str, msg: Any) -> None:
    """Write ``msg`` into ``log`` if it is worth replaying (see the module doc). Never raises."""
    try:
        t = msg.get_type()
        if t == "STATUSTEXT":
            _statustext(log, msg)
        elif t == "GLOBAL_POSITION_INT":
            _fix(log, msg)
        elif recorded(t):
            rec = message_record(msg)
            ts = log.json(f"/mavlink/{'tx' if direction == 'tx' else 'rx'}", MAVLINK_MESSAGE, rec)
            if t == "COMMAND_ACK" and rec["fields"].get("result") not in _ACK_FINE:
                log.log(f"{rec['command']} refused: {rec['result']}", "warning", "vehicle", ts)
    except Exception as e:  # runs on the link's threads: a bad message must never break it
        logger.debug("flight log: MAVLink %s not recorded: %s", direction, e)


def _statustext(log: Any, msg: Any) -> None:
    from rephoto.drone import link

    level = SEVERITY_LEVEL.get(int(getattr(msg, "severity", 6)), "info")
    log.log(link.text_field(msg.text), level, "vehicle")


def _fix(log: Any, msg: Any) -> None:
    import time

    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    t = time.time_ns()
    fix = LocationFix(timestamp=timestamp(t), frame_id="base_link", latitude=msg.lat / 1e7, longitude=msg.lon / 1e7,
                      altitude=msg.alt / 1000.0, position_covariance_type=0)
    log.proto("/vehicle/fix", fix, t)
