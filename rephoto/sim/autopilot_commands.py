"""The autopilot's commands: SET_MODE, COMMAND_LONG and COMMAND_INT, each answered with a COMMAND_ACK.

A mixin of :class:`~rephoto.sim.autopilot.Autopilot`, like :mod:`rephoto.sim.telemetry_messages`: it uses the
autopilot's encoder ``_mav``, dialect ``_d``, vehicle, streams, senders, camera component, mission runner and
``_for_us``; DO_REPOSITION goes to ``_reposition`` (:mod:`rephoto.sim.autopilot_setpoints`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rephoto.drone import link
from rephoto.sim.vehicle import SEVERITY_WARNING, Ack


@dataclass
class Stream:
    period_s: float
    next_s: float = 0.0


class CommandHandlers:
    """Command handlers of the autopilot (a mixin: the state lives on the Autopilot)."""

    def _on_set_mode(self, msg: Any) -> None:
        if not self._for_us(msg.target_system):
            return
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if not msg.base_mode & self._d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._ack(self._d.MAVLINK_MSG_ID_SET_MODE, self._d.MAV_RESULT_DENIED, sender)
            return
        ack = self._set_mode_number(int(msg.custom_mode))
        self._ack(self._d.MAVLINK_MSG_ID_SET_MODE, self._result(ack), sender)

    def _set_mode_number(self, number: int) -> Ack:
        name = link.COPTER_MODE_NAMES.get(number)
        if name is None:
            self.statustext(SEVERITY_WARNING, f"Unknown mode {number}")
            return Ack("denied", f"unknown mode {number}")
        if name == "AUTO" and self.vehicle.mode != "AUTO":
            ack = self.mission_runner.start(self.missions.current_seq)
        else:
            ack = self.vehicle.set_mode(name)
        if not ack.ok:
            self.statustext(SEVERITY_WARNING, f"Mode change to {name} failed: {ack.reason}"[:50])
        return ack

    def _on_command_long(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        key = (sender, int(msg.command), tuple(None if math.isnan(x) else x for x in p))
        if msg.confirmation > 0 and key in self._recent_acks:  # a retry whose ACK was lost: don't redo it
            self._ack(int(msg.command), self._recent_acks[key], sender, msg.target_component)
            return
        if int(msg.command) == self._d.MAV_CMD_DO_REPOSITION:  # COMMAND_LONG carries degrees, AMSL altitude
            result = self._reposition(self._d.MAV_FRAME_GLOBAL, p, p[4], p[5], sender)
        else:
            result = self._command(int(msg.command), p, sender, msg.target_component)
        self._recent_acks[key] = result
        if len(self._recent_acks) > 32:
            self._recent_acks.pop(next(iter(self._recent_acks)))

    def _on_command_int(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if int(msg.command) == self._d.MAV_CMD_DO_REPOSITION:
            self._reposition(int(msg.frame), p, msg.x * 1e-7, msg.y * 1e-7, sender)
            return
        self._command(int(msg.command), p, sender, msg.target_component)

    def _command(self, cmd: int, p: list[float], sender: tuple[int, int], target_component: int = 1) -> int:
        self._last_sender = sender
        d = self._d
        handlers: dict[int, Callable[[list[float]], int]] = {
            d.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            d.MAV_CMD_NAV_TAKEOFF: lambda p: self._result(self.vehicle.takeoff(float(p[6]))),
            d.MAV_CMD_NAV_LAND: lambda p: self._result(self.vehicle.land()),
            d.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p: self._result(self.vehicle.rtl()),
            d.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            d.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            d.MAV_CMD_CONDITION_YAW: self._cmd_condition_yaw,
            d.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_message_interval,
            d.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            d.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p: self._request(d.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
            d.MAV_CMD_GET_HOME_POSITION: lambda p: self._request(d.MAVLINK_MSG_ID_HOME_POSITION),
            d.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: self._cmd_gimbal_pitchyaw,
            d.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: lambda p: d.MAV_RESULT_ACCEPTED,
            d.MAV_CMD_DO_MOUNT_CONTROL: self._cmd_mount_control,
            d.MAV_CMD_MISSION_START: lambda p: self._result(
                self.mission_runner.start(int(p[0]) if math.isfinite(p[0]) else 0)
            ),
            **self.camera_component.commands(),
        }
        fn = handlers.get(cmd)
        if fn is None:
            result = d.MAV_RESULT_UNSUPPORTED
        elif not all(math.isfinite(x) or math.isnan(x) for x in p):
            self.statustext(SEVERITY_WARNING, f"Command {cmd}: parameter out of range")
            result = d.MAV_RESULT_DENIED
        else:
            result = fn(p)
        for severity, text in self.vehicle.pop_messages():  # the reason goes out before the ACK
            self.statustext(severity, text)
        self._ack(cmd, result, sender, target_component)
        return result

    def _ack(self, command: int, result: int, sender: tuple[int, int], target_component: int = 1) -> None:
        """COMMAND_ACK from the component the command was addressed to (the camera answers its own)."""
        mav = self.camera_component.mav if target_component == link.COMP_CAMERA and self.camera else self._mav
        mav.command_ack_send(command, result, 0, 0, sender[0], sender[1])

    def _result(self, ack: Ack) -> int:
        d = self._d
        return {
            "accepted": d.MAV_RESULT_ACCEPTED,
            "denied": d.MAV_RESULT_DENIED,
            "failed": d.MAV_RESULT_FAILED,
            "temporarily_rejected": d.MAV_RESULT_TEMPORARILY_REJECTED,
            "unsupported": d.MAV_RESULT_UNSUPPORTED,
        }[ack.result]

    def _cmd_arm(self, p: list[float]) -> int:
        if p[0] == 1:
            return self._result(self.vehicle.arm(force=p[1] == 2989))
        if p[0] == 0:
            return self._result(self.vehicle.disarm(force=p[1] == 21196))
        return self._d.MAV_RESULT_DENIED

    def _cmd_set_mode(self, p: list[float]) -> int:
        if not int(p[0]) & self._d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._d.MAV_RESULT_DENIED
        return self._result(self._set_mode_number(int(p[1])))

    def _cmd_change_speed(self, p: list[float]) -> int:
        """param1 speed type (0 air, 1 ground: horizontal; 2 climb; 3 descent), param2 m/s (-2: the default;
        otherwise ≤ 0: no change), as Copter handles it in GUIDED."""
        axis = {0.0: "xy", 1.0: "xy", 2.0: "up", 3.0: "down"}.get(p[0])
        if axis is None:
            return self._d.MAV_RESULT_DENIED
        if p[1] == -2:
            return self._result(self.vehicle.set_speed(None, axis))
        if p[1] > 0:
            return self._result(self.vehicle.set_speed(float(p[1]), axis))
        return self._d.MAV_RESULT_ACCEPTED  # -1: no change

    def _cmd_condition_yaw(self, p: list[float]) -> int:
        direction = 0 if p[2] == 0 else (1 if p[2] > 0 else -1)
        return self._result(self.vehicle.set_yaw(math.radians(p[0]), relative=p[3] != 0, direction=direction))

    def _cmd_message_interval(self, p: list[float]) -> int:
        d = self._d
        msg_id, interval_us = int(p[0]), p[1]
        if msg_id not in self._senders:
            return d.MAV_RESULT_DENIED
        if interval_us < 0:
            self._streams.pop(msg_id, None)
            return d.MAV_RESULT_ACCEPTED
        if interval_us == 0:
            default = self._default_streams.get(msg_id)
            if msg_id == d.MAVLINK_MSG_ID_HEARTBEAT:
                default = self.config.heartbeat_hz
            if default is None:
                self._streams.pop(msg_id, None)
            else:
                self._streams[msg_id] = Stream(1.0 / default)
            return d.MAV_RESULT_ACCEPTED
        period = interval_us / 1e6
        if period < 1.0 / self.config.max_stream_hz:
            self.statustext(SEVERITY_WARNING, f"Msg {msg_id} rate clamped to {self.config.max_stream_hz:.0f} Hz")
            period = 1.0 / self.config.max_stream_hz
        self._streams[msg_id] = Stream(period)
        return d.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float]) -> int:
        return self.camera_component.answer_request(p, self._request)

    def _request(self, msg_id: int) -> int:
        d = self._d
        camera_msgs = (
            d.MAVLINK_MSG_ID_CAMERA_INFORMATION,
            d.MAVLINK_MSG_ID_CAMERA_SETTINGS,
            d.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS,
            d.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
        )
        if msg_id in camera_msgs and self.camera is None:
            return d.MAV_RESULT_UNSUPPORTED
        if not self._send_message(msg_id, self._snapshot):
            return d.MAV_RESULT_DENIED
        return d.MAV_RESULT_ACCEPTED

    def _cmd_gimbal_pitchyaw(self, p: list[float]) -> int:
        return self._gimbal_pitch_deg(p[0], p[1], p[2], int(p[4]) if math.isfinite(p[4]) else 0)

    def _gimbal_pitch_deg(self, pitch_deg: float, yaw_deg: float, pitch_rate_dps: float, flags: int) -> int:
        d = self._d
        if math.isnan(pitch_deg):
            if not math.isnan(pitch_rate_dps):
                return d.MAV_RESULT_UNSUPPORTED  # rate control: not simulated
            return d.MAV_RESULT_ACCEPTED
        if not math.isnan(yaw_deg) and abs(yaw_deg) > 0.5:
            self.vehicle.say(SEVERITY_WARNING, "Gimbal: no yaw axis, yaw ignored", key="gimbal-yaw")
        self._gimbal_flags = flags
        return self._result(self.vehicle.set_gimbal_pitch(math.radians(pitch_deg)))

    def _on_gimbal_manager_set_pitchyaw(self, msg: Any) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._gimbal_pitch_deg(math.degrees(msg.pitch), math.degrees(msg.yaw), msg.pitch_rate, msg.flags)

    def _cmd_mount_control(self, p: list[float]) -> int:
        return self._gimbal_pitch_deg(p[0], p[2], math.nan, 0)
