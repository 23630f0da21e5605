"""A UDP proxy between a ground station and a vehicle on loopback that impairs the link on purpose.

``UdpProxy(vehicle=("127.0.0.1", 14550), impair=Impairment(drop=0.1), seed=0)`` listens on a free
port (``proxy.url``: the ``udpout:`` URL the ground station connects to), learns the ground station
from its first packet, and relays both ways through its own socket towards the vehicle, so that the
vehicle sees the proxy as its peer. Each direction ("up": ground station -> vehicle, "down": vehicle
-> ground station) has its own seeded RNG and counters, and applies, in this order:

- a **blackout** (``blackout(seconds)``, or ``Impairment.blackout_at_s``): every packet dropped;
- **drop** with probability ``drop``;
- **delay** by ``delay_s`` (+ uniform ``jitter_s``);
- **duplicate** with probability ``duplicate`` (a second copy ``dup_gap_s`` later);
- **reorder** with probability ``reorder``: the packet is held back and sent after the next one of
  its direction (or after ``hold_s`` when no other comes).

Impairments apply from ``start_s`` after the proxy starts, for ``duration_s`` (None: until stopped).
A ``rewrite(direction, datagram) -> datagram`` hook (``mavlink_rewrite.MavRewriter``) edits packets
before they are impaired. One thread; every wait is bounded by ``poll_s``. The impairments live in
``Relay``, which ``tcp_proxy.TcpProxy`` (the firmware's TCP telemetry port) shares.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import logging
import random
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Self

from rephoto.errors import ConfigError
from rephoto.netem.frames import msg_id

logger = logging.getLogger(__name__)

DIRECTIONS = ("up", "down")
_MAX_DATAGRAM = 65535
HEARTBEAT_ID = 0


@dataclass(frozen=True)
class Impairment:
    """What the proxy does to each packet (probabilities per packet, times in seconds)."""

    drop: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    dup_gap_s: float = 0.002
    reorder: float = 0.0
    hold_s: float = 0.05
    blackout_at_s: float | None = None  # a blackout this long after start (see blackout_s)
    blackout_s: float = 0.0
    start_s: float = 0.0
    duration_s: float | None = None
    directions: tuple[str, ...] = DIRECTIONS

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"Impairment.{name}: a probability in [0, 1], got {getattr(self, name)}")
        if min(self.delay_s, self.jitter_s, self.dup_gap_s, self.hold_s, self.blackout_s, self.start_s) < 0:
            raise ConfigError("Impairment: times must be ≥ 0")
        if not set(self.directions) <= set(DIRECTIONS):
            raise ConfigError(f"Impairment.directions: from {DIRECTIONS}, got {self.directions}")


@dataclass
class DirectionStats:
    """Counters of one direction."""

    received: int = 0
    sent: int = 0
    dropped: int = 0
    blacked_out: int = 0
    delayed: int = 0
    duplicated: int = 0
    reordered: int = 0
    rewritten: int = 0


@dataclass
class ProxyStats:
    up: DirectionStats = field(default_factory=DirectionStats)
    down: DirectionStats = field(default_factory=DirectionStats)
    blackouts: list[tuple[float, float]] = field(default_factory=list)  # (start, end) monotonic

    def to_dict(self) -> dict:
        return asdict(self)


class Relay:
    """The impairments between two peers, whatever carries the packets: a subclass receives them and calls
    ``_on_packet(direction, packet)``, runs ``_flush`` in its loop and delivers in ``_deliver``. It also
    notes when each ground-station HEARTBEAT went up (``heartbeats_up``): the last one the vehicle got."""

    def __init__(self, impair: Impairment | None, *, seed: int, rewrite: Callable[[str, bytes], bytes] | None,
                 poll_s: float) -> None:
        self.impair = impair or Impairment()
        self.rewrite = rewrite
        self.poll_s = poll_s
        self.stats = ProxyStats()
        self.heartbeats_up: list[float] = []  # monotonic send times of the HEARTBEATs passed to the vehicle
        self._rng = {d: random.Random(f"{seed}:{d}") for d in DIRECTIONS}
        self._queue: list[tuple[float, int, str, bytes]] = []  # (due, n, direction, data)
        self._n = itertools.count()
        self._held: dict[str, tuple[float, bytes] | None] = dict.fromkeys(DIRECTIONS)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()

    def _begin(self, name: str) -> None:
        self._t0 = time.monotonic()
        if self.impair.blackout_at_s is not None and self.impair.blackout_s > 0:
            self._schedule_blackout(self._t0 + self.impair.blackout_at_s, self.impair.blackout_s)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _end(self, timeout_s: float) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    thread_name = "relay"

    def start(self) -> Self:
        self._begin(self.thread_name)
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._end(timeout_s)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        raise NotImplementedError

    def _deliver(self, direction: str, data: bytes) -> bool:
        """Send one packet on; False when it could not go (no peer)."""
        raise NotImplementedError

    def _wait_s(self) -> float:
        """How long the loop may block: until the next queued packet is due, at most ``poll_s``."""
        if self._queue:
            return min(self.poll_s, max(0.0, self._queue[0][0] - time.monotonic()))
        return self.poll_s

    # ---- control -------------------------------------------------------------------------------

    def blackout(self, seconds: float) -> tuple[float, float]:
        """Drop everything, both ways, from now for ``seconds``; returns (start, end) in monotonic time."""
        return self._schedule_blackout(time.monotonic(), seconds)

    def _schedule_blackout(self, start: float, seconds: float) -> tuple[float, float]:
        with self._lock:
            window = (start, start + seconds)
            self.stats.blackouts.append(window)
        return window

    def elapsed_s(self) -> float:
        return time.monotonic() - self._t0

    def last_heartbeat_up(self, before: float) -> float | None:
        """When the last ground-station HEARTBEAT before ``before`` (monotonic) went to the vehicle."""
        with self._lock:
            sent = [t for t in self.heartbeats_up if t < before]
        return max(sent) if sent else None

    # ---- the impairments -----------------------------------------------------------------------

    def _active(self, now: float) -> bool:
        t = now - self._t0
        end = None if self.impair.duration_s is None else self.impair.start_s + self.impair.duration_s
        return t >= self.impair.start_s and (end is None or t < end)

    def _in_blackout(self, now: float) -> bool:
        with self._lock:
            return any(a <= now < b for a, b in self.stats.blackouts)

    def _on_packet(self, direction: str, data: bytes) -> None:
        st: DirectionStats = getattr(self.stats, direction)
        st.received += 1
        now = time.monotonic()
        if self.rewrite is not None:
            new = self.rewrite(direction, data)
            if new != data:
                st.rewritten += 1
                data = new
        if self._in_blackout(now):
            st.blacked_out += 1
            return
        imp, rng = self.impair, self._rng[direction]
        if not (self._active(now) and direction in imp.directions):
            self._enqueue(now, direction, data)
            return
        if rng.random() < imp.drop:
            st.dropped += 1
            return
        due = now
        if imp.delay_s > 0 or imp.jitter_s > 0:
            due += imp.delay_s + rng.uniform(0.0, imp.jitter_s)
            st.delayed += 1
        if rng.random() < imp.duplicate:
            st.duplicated += 1
            self._enqueue(due + imp.dup_gap_s, direction, data)
        if rng.random() < imp.reorder and self._held[direction] is None:
            st.reordered += 1
            self._held[direction] = (due + imp.hold_s, data)
            return
        self._enqueue(due, direction, data)
        held = self._held[direction]
        if held is not None:  # the held-back packet goes right after this one
            self._held[direction] = None
            self._enqueue(due, direction, held[1])

    def _enqueue(self, due: float, direction: str, data: bytes) -> None:
        heapq.heappush(self._queue, (due, next(self._n), direction, data))

    def _flush(self, now: float) -> None:
        for d in DIRECTIONS:
            held = self._held[d]
            if held is not None and held[0] <= now:
                self._held[d] = None
                self._enqueue(held[0], d, held[1])
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._queue)
            self._send(direction, data)

    def _send(self, direction: str, data: bytes) -> None:
        now = time.monotonic()
        if self._in_blackout(now):  # a delayed packet that falls into a blackout is lost too
            getattr(self.stats, direction).blacked_out += 1
            return
        if not self._deliver(direction, data):
            return
        getattr(self.stats, direction).sent += 1
        if direction == "up" and msg_id(data) == HEARTBEAT_ID:
            with self._lock:
                self.heartbeats_up.append(now)


class UdpProxy(Relay):
    """See the module doc. Use as a context manager, or ``start()`` / ``stop()``."""

    def __init__(self, vehicle: tuple[str, int], impair: Impairment | None = None, *, seed: int = 0,
                 listen: tuple[str, int] = ("127.0.0.1", 0),
                 rewrite: Callable[[str, bytes], bytes] | None = None, poll_s: float = 0.01) -> None:
        super().__init__(impair, seed=seed, rewrite=rewrite, poll_s=poll_s)
        self.vehicle = vehicle
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the ground station's side
        self._front.bind(listen)
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vehicle's side
        self._back.bind((listen[0], 0))
        for s in (self._front, self._back):
            s.setblocking(False)
        self._gcs: tuple[str, int] | None = None

    @property
    def port(self) -> int:
        return int(self._front.getsockname()[1])

    @property
    def url(self) -> str:
        """The URL a ground station connects to (``Drone.connect``)."""
        return f"udpout:{self._front.getsockname()[0]}:{self.port}"

    thread_name = "udp-proxy"

    def stop(self, timeout_s: float = 2.0) -> None:
        self._end(timeout_s)
        for s in (self._front, self._back):
            s.close()

    # ---- the relay -----------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._front, self._back], [], [], self._wait_s())
            except (OSError, ValueError):
                return
            for sock in ready:
                self._drain(sock)
            self._flush(time.monotonic())

    def _drain(self, sock: socket.socket) -> None:
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # ICMP unreachable from a peer that went away
                logger.debug("udp proxy recv: %s", e)
                continue
            if sock is self._front:
                self._gcs = addr  # the ground station's latest address
                self._on_packet("up", data)
            elif addr == self.vehicle or addr[1] == self.vehicle[1]:
                self._on_packet("down", data)

    def _deliver(self, direction: str, data: bytes) -> bool:
        with contextlib.suppress(OSError):  # a peer that went away: dropped, as UDP does
            if direction == "up":
                self._back.sendto(data, self.vehicle)
                return True
            if self._gcs is not None:
                self._front.sendto(data, self._gcs)
                return True
        return False


__all__ = ["DIRECTIONS", "DirectionStats", "Impairment", "ProxyStats", "Relay", "UdpProxy"]
