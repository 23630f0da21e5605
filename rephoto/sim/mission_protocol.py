"""The vehicle's end of the MAVLink mission protocol, for the mission, fence and rally lists.

Upload: MISSION_COUNT → the vehicle asks for each item with MISSION_REQUEST_INT (or MISSION_REQUEST when the
ground station sent float MISSION_ITEMs, as ArduPilot answers in kind) → MISSION_ITEM_INT / MISSION_ITEM →
MISSION_ACK. Download: MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT / MISSION_REQUEST → the
item. MISSION_CLEAR_ALL empties a list. A stalled upload is asked again every ``retry_s`` and given up after
``timeout_s`` (wall time). An uploaded list replaces the stored one only when the vehicle accepts it (the
``on_upload`` callback: a fence the vehicle cannot enforce is refused with its MAV_MISSION_RESULT).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MissionItem:
    """One stored item. ``x``/``y``: degrees in global frames, metres in local ones (as MISSION_ITEM carries them)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: float
    y: float
    z: float


@dataclass
class _Upload:
    mission_type: int
    count: int
    peer: tuple[int, int]
    use_int: bool
    items: list[MissionItem] = field(default_factory=list)
    asked_at: float = 0.0
    started_at: float = 0.0


class MissionServer:
    """Stores the mission, fence and rally lists and serves their transfers over ``mav`` (an encoder)."""

    def __init__(
        self,
        mav: Any,
        dialect: Any,
        on_upload: Callable[[int, list[MissionItem]], int],
        retry_s: float = 0.5,
        timeout_s: float = 5.0,
    ) -> None:
        self._mav = mav
        self._d = dialect
        self._on_upload = on_upload
        self.retry_s = retry_s
        self.timeout_s = timeout_s
        d = dialect
        self.lists: dict[int, list[MissionItem]] = {
            d.MAV_MISSION_TYPE_MISSION: [], d.MAV_MISSION_TYPE_FENCE: [], d.MAV_MISSION_TYPE_RALLY: [],
        }
        self._upload: _Upload | None = None
        self.current_seq = 0

    def _global(self, frame: int) -> bool:
        d = self._d
        return frame in (
            d.MAV_FRAME_GLOBAL, d.MAV_FRAME_GLOBAL_INT, d.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, d.MAV_FRAME_GLOBAL_TERRAIN_ALT, d.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
        )

    # ---- receiving ----------------------------------------------------------------------------

    def handle(self, msg: Any) -> bool:
        """Serve ``msg`` if it belongs to the protocol (returns whether it did)."""
        handler = getattr(self, "_on_" + msg.get_type().lower(), None)
        if handler is None:
            return False
        handler(msg, (msg.get_srcSystem(), msg.get_srcComponent()))
        return True

    def _type(self, msg: Any) -> int | None:
        t = int(getattr(msg, "mission_type", 0))
        return t if t in self.lists else None

    def _on_mission_count(self, msg: Any, peer: tuple[int, int]) -> None:
        t = self._type(msg)
        if t is None:
            self._ack(peer, msg.mission_type, self._d.MAV_MISSION_UNSUPPORTED)
            return
        if msg.count == 0:
            self._commit(t, [], peer)
            return
        now = time.monotonic()
        self._upload = _Upload(t, int(msg.count), peer, use_int=True, asked_at=now, started_at=now)
        self._request(0)

    def _on_mission_item_int(self, msg: Any, peer: tuple[int, int]) -> None:
        scale = 1e-7 if self._global(msg.frame) else 1e-4
        self._take_item(msg, peer, msg.x * scale, msg.y * scale, use_int=True)

    def _on_mission_item(self, msg: Any, peer: tuple[int, int]) -> None:
        self._take_item(msg, peer, float(msg.x), float(msg.y), use_int=False)

    def _take_item(self, msg: Any, peer: tuple[int, int], x: float, y: float, use_int: bool) -> None:
        up = self._upload
        if up is None or self._type(msg) != up.mission_type or peer != up.peer:
            return
        if msg.seq != len(up.items):  # a duplicate or out of order: ask again for the one needed
            self._request(len(up.items))
            return
        up.use_int = use_int
        up.items.append(MissionItem(
            int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
            (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)), x, y, float(msg.z),
        ))
        if len(up.items) == up.count:
            self._upload = None
            self._commit(up.mission_type, up.items, peer)
        else:
            self._request(len(up.items))

    def _commit(self, mission_type: int, items: list[MissionItem], peer: tuple[int, int]) -> None:
        result = self._on_upload(mission_type, items)
        if result == self._d.MAV_MISSION_ACCEPTED:
            self.lists[mission_type] = list(items)
            if mission_type == self._d.MAV_MISSION_TYPE_MISSION:
                self.current_seq = 0
        self._ack(peer, mission_type, result)

    def _on_mission_request_list(self, msg: Any, peer: tuple[int, int]) -> None:
        t = self._type(msg)
        if t is None:
            self._ack(peer, msg.mission_type, self._d.MAV_MISSION_UNSUPPORTED)
            return
        self._mav.mission_count_send(peer[0], peer[1], len(self.lists[t]), t)

    def _on_mission_request_int(self, msg: Any, peer: tuple[int, int]) -> None:
        self._send_item(msg, peer, use_int=True)

    def _on_mission_request(self, msg: Any, peer: tuple[int, int]) -> None:
        self._send_item(msg, peer, use_int=False)

    def _send_item(self, msg: Any, peer: tuple[int, int], use_int: bool) -> None:
        t = self._type(msg)
        items = self.lists.get(t, []) if t is not None else []
        if not 0 <= msg.seq < len(items):
            self._ack(peer, msg.mission_type, self._d.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = items[msg.seq]
        current = 1 if t == self._d.MAV_MISSION_TYPE_MISSION and it.seq == self.current_seq else 0
        common = (peer[0], peer[1], it.seq, it.frame, it.command, current, it.autocontinue, *it.params)
        if use_int:
            scale = 1e7 if self._global(it.frame) else 1e4
            self._mav.mission_item_int_send(*common, round(it.x * scale), round(it.y * scale), it.z, t)
        else:
            self._mav.mission_item_send(*common, it.x, it.y, it.z, t)

    def _on_mission_clear_all(self, msg: Any, peer: tuple[int, int]) -> None:
        t = int(msg.mission_type)
        kinds = list(self.lists) if t == self._d.MAV_MISSION_TYPE_ALL else [t] if t in self.lists else []
        if not kinds:
            self._ack(peer, t, self._d.MAV_MISSION_UNSUPPORTED)
            return
        result = self._d.MAV_MISSION_ACCEPTED
        for k in kinds:
            r = self._on_upload(k, [])
            if r == self._d.MAV_MISSION_ACCEPTED:
                self.lists[k] = []
            else:
                result = r
        self._ack(peer, t, result)

    def _on_mission_set_current(self, msg: Any, peer: tuple[int, int]) -> None:
        items = self.lists[self._d.MAV_MISSION_TYPE_MISSION]
        if 0 <= msg.seq < max(1, len(items)):
            self.current_seq = int(msg.seq)
        self.send_current()

    def _on_mission_ack(self, msg: Any, peer: tuple[int, int]) -> None:
        """The end of a download (or a ground station cancelling an upload)."""
        up = self._upload
        if up is not None and peer == up.peer and msg.type != self._d.MAV_MISSION_ACCEPTED:
            self._upload = None

    # ---- sending ------------------------------------------------------------------------------

    def _request(self, seq: int) -> None:
        up = self._upload
        assert up is not None
        up.asked_at = time.monotonic()
        if up.use_int:
            self._mav.mission_request_int_send(up.peer[0], up.peer[1], seq, up.mission_type)
        else:
            self._mav.mission_request_send(up.peer[0], up.peer[1], seq, up.mission_type)

    def _ack(self, peer: tuple[int, int], mission_type: int, result: int) -> None:
        self._mav.mission_ack_send(peer[0], peer[1], result, mission_type)

    def send_current(self) -> None:
        n = len(self.lists[self._d.MAV_MISSION_TYPE_MISSION])
        self._mav.mission_current_send(self.current_seq, n)

    def tick(self) -> None:
        """Re-ask for a stalled upload's next item; give it up after ``timeout_s``."""
        up = self._upload
        if up is None:
            return
        now = time.monotonic()
        if now - up.started_at > self.timeout_s:
            logger.warning("mission upload (type %d) timed out at item %d of %d", up.mission_type, len(up.items),
                           up.count)
            self._upload = None
            self._ack(up.peer, up.mission_type, self._d.MAV_MISSION_OPERATION_CANCELLED)
        elif now - up.asked_at > self.retry_s:
            self._request(len(up.items))
