"""COMMAND_ACK names only the command: an answer owed to an earlier, retried send must not answer the next
send of the same command. A minimal vehicle over real UDP loopback (pymavlink), fixed timings."""

import contextlib
import threading
import time

import pytest

from rephoto.drone import link
from rephoto.drone.client import ClientConfig, Drone
from rephoto.errors import CommandRejected

SLOW_S = 0.45  # the slowed ask is answered this late: after the client's retry (0.3 s)
SPACING_S = 0.1


class SlowVehicle(threading.Thread):
    """Heartbeat, a position, and SET_MESSAGE_INTERVAL answered in order, one every SPACING_S at most (a busy
    autopilot): the first ask for ATTITUDE takes SLOW_S, so the client's retry is answered too, twice in all;
    EKF_STATUS_REPORT is denied, the rest accepted."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.port = link.free_udp_port()
        self.conn = link.mavutil().mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=1)
        self.d = link.mavlink_dialect()
        self.stop = threading.Event()
        self.replies: list[tuple[float, int, int]] = []  # (send at, command, result), in order
        self.slow_next = False

    def run(self) -> None:
        d, mav = self.d, self.conn.mav
        next_beat = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_beat:
                next_beat = now + 0.2
                mav.heartbeat_send(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, d.MAV_STATE_STANDBY)
                mav.local_position_ned_send(int(now * 1000) & 0xFFFFFFFF, 0, 0, 0, 0, 0, 0)
            while self.replies and self.replies[0][0] <= now:
                _, command, result = self.replies.pop(0)
                mav.command_ack_send(command, result)
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            if msg is not None and msg.get_type() == "COMMAND_LONG":
                self._queue(msg.command, self._result(msg), now)

    def _result(self, msg) -> int:
        d = self.d
        if msg.command != d.MAV_CMD_SET_MESSAGE_INTERVAL:
            return d.MAV_RESULT_UNSUPPORTED
        return d.MAV_RESULT_DENIED if int(msg.param1) == d.MAVLINK_MSG_ID_EKF_STATUS_REPORT else d.MAV_RESULT_ACCEPTED

    def _queue(self, command: int, result: int, now: float) -> None:
        delay = SLOW_S if self.slow_next else 0.0
        self.slow_next = False
        last = self.replies[-1][0] if self.replies else 0.0
        self.replies.append((max(now + delay, last + SPACING_S), command, result))


@contextlib.contextmanager
def slow_vehicle():
    v = SlowVehicle()
    v.start()
    try:
        yield v
    finally:
        v.stop.set()
        v.join(2.0)
        v.conn.close()


def test_a_late_answer_to_a_retried_command_does_not_answer_the_next_one():
    with slow_vehicle() as v:
        cfg = ClientConfig(command_timeout_s=0.3, command_attempts=3)
        with Drone.connect(f"udpout:127.0.0.1:{v.port}", timeout_s=5.0, config=cfg) as drone:
            time.sleep(0.3)  # connecting's answers are all out
            v.slow_next = True
            drone.set_message_interval("ATTITUDE", 10.0)  # answered; the retry's answer still comes, 0.1 s later
            # the late ACCEPTED arrives while this one waits: it is owed to ATTITUDE's first send, not this one
            with pytest.raises(CommandRejected, match="DENIED"):
                drone.set_message_interval("EKF_STATUS_REPORT", 2.0, timeout_s=1.2)
