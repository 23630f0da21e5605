"""The command protocol: COMMAND_LONG and its COMMAND_ACK (retried with a bumped ``confirmation``, late and
duplicate answers told apart), message intervals and MAV_CMD_REQUEST_MESSAGE. Every wait is bounded."""

from __future__ import annotations

import time
from typing import Any

from rephoto.drone import link
from rephoto.drone.core import DroneCore
from rephoto.errors import CommandRejected, ConfigError, LinkTimeout


class Commands:
    """COMMAND_LONG with its ACK on the link of ``core``."""

    def __init__(self, core: DroneCore) -> None:
        self._core = core

    def command_long(
        self, command: int, params: tuple[float, ...] = (), timeout_s: float | None = None,
        target_component: int | None = None,
    ) -> None:
        """Send COMMAND_LONG and wait for an accepting COMMAND_ACK (IN_PROGRESS keeps waiting)."""
        c = self._core.config
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ConfigError(f"command_long: at most 7 parameters, got {len(params)}")
        name = link.enum_name("MAV_CMD", command)
        total = c.command_timeout_s * c.command_attempts if timeout_s is None else timeout_s
        per_try = total / c.command_attempts
        comp = self._core.target_component if target_component is None else target_component
        deadline = time.monotonic() + total
        attempt = 0
        in_progress = False
        with self._core.cond:
            texts_mark = len(self._core.statustext_log)
        while True:
            with self._core.cond:
                mark = self._core.ack_serial
            if not in_progress:
                self._core.send("command_long_send", self._core.target_system, comp, command, min(attempt, 255), *p)
                attempt += 1
            try_end = deadline if in_progress else min(deadline, time.monotonic() + per_try)
            answer = self._wait_ack(command, mark, try_end)
            if answer is not None:
                serial, result = answer
                if result != self._core.d.MAV_RESULT_IN_PROGRESS:
                    self._owe_acks(command, attempt - 1, per_try, answered=serial)
                if result == self._core.d.MAV_RESULT_ACCEPTED:
                    return
                if result == self._core.d.MAV_RESULT_IN_PROGRESS:
                    in_progress = True
                    continue
                with self._core.cond:
                    said = [t for _, _, t in list(self._core.statustext_log)[texts_mark:]]
                reason = f" ({'; '.join(said[-2:])})" if said else ""
                raise CommandRejected(
                    f"{name} rejected by {self._core.url}: {link.enum_name('MAV_RESULT', result)}{reason}"
                )
            if time.monotonic() >= deadline:
                self._owe_acks(command, attempt, per_try, answered=self._core.ack_serial)
                raise LinkTimeout(f"no COMMAND_ACK for {name} from {self._core.url} within {total:g} s")

    def _owe_acks(self, command: int, sends: int, per_try: float, answered: int) -> None:
        """``sends`` sends of ``command`` may still be answered, within a few seconds, less the answers to it
        already in after ack ``answered``."""
        with self._core.cond:
            sends -= sum(1 for serial, cmd, _ in self._core.acks if serial > answered and cmd == command)
            if sends <= 0:
                return
            owed, until = self._core.owed_acks.get(command, (0, 0.0))
            owed = owed if until > time.monotonic() else 0
            self._core.owed_acks[command] = (owed + sends, time.monotonic() + min(3.0, 2.0 * per_try + 0.5))

    def _wait_ack(self, command: int, mark: int, until: float) -> tuple[int, int] | None:
        """(serial, result) of the first answer to ``command`` after ack ``mark``, or None at ``until``."""
        with self._core.cond:
            while True:
                for serial, cmd, result in self._core.acks:
                    if serial > mark and cmd == command:
                        owed, owed_until = self._core.owed_acks.get(cmd, (0, 0.0))
                        if owed > 0 and owed_until > time.monotonic():  # an earlier send's answer: skip it
                            self._core.owed_acks[cmd] = (owed - 1, owed_until)
                            mark = serial
                            continue
                        return serial, int(result)
                remaining = until - time.monotonic()
                if remaining <= 0:
                    return None
                self._core.cond.wait(min(remaining, 0.1))

    def set_message_interval(self, msg_id: int | str, hz: float, timeout_s: float | None = None) -> None:
        """Ask for ``msg_id`` (number or name) at ``hz`` (≤ 0: stop it)."""
        if isinstance(msg_id, str):
            msg_id = int(getattr(self._core.d, f"MAVLINK_MSG_ID_{msg_id.upper()}"))
        interval = -1.0 if hz <= 0 else 1e6 / hz
        self.command_long(self._core.d.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval), timeout_s)

    def request_message(self, msg_id: int | str, timeout_s: float = 3.0, target_component: int | None = None) -> Any:
        """MAV_CMD_REQUEST_MESSAGE: the next such message after the request (pymavlink object)."""
        d = self._core.d
        if isinstance(msg_id, str):
            msg_id = int(getattr(d, f"MAVLINK_MSG_ID_{msg_id.upper()}"))
        name = d.mavlink_map[msg_id].msgname if msg_id in d.mavlink_map else str(msg_id)
        deadline = time.monotonic() + timeout_s
        with self._core.cond:
            mark = self._core.latest.get(name, (0, None))[0]
        self.command_long(d.MAV_CMD_REQUEST_MESSAGE, (msg_id,), timeout_s, target_component)
        comp = self._core.target_component if target_component is None else target_component
        while True:  # on a lossy link the message (not the ACK) may be what was lost: ask again
            wait = min(self._core.config.request_recheck_s, deadline - time.monotonic())
            with self._core.cond:
                if self._core.cond.wait_for(lambda: self._core.latest.get(name, (0, None))[0] > mark, max(0.0, wait)):
                    return self._core.latest[name][1]
            if time.monotonic() >= deadline:
                raise LinkTimeout(f"{name} requested but not received from {self._core.url} within {timeout_s:g} s")
            self._core.send("command_long_send", self._core.target_system, comp, d.MAV_CMD_REQUEST_MESSAGE, 0,
                            float(msg_id), 0, 0, 0, 0, 0, 0)
