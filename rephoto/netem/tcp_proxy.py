"""The fault proxy for a TCP telemetry port (ArduPilot SITL's SERIAL1): whole MAVLink frames impaired.

``TcpProxy(("127.0.0.1", 5762), Impairment(drop=0.1), seed=0)`` listens on a free port (``proxy.url``:
the ``tcp:`` URL the ground station connects to). For each ground-station connection it opens one to
the vehicle, cuts both byte streams into frames (``frames.Framer``) and passes each frame through the
same impairments as ``UdpProxy`` (``udp_proxy.Relay``): a dropped frame is gone, as a radio loses a
packet, and the receiver's parser resynchronises on the next one.

As a radio link, not as a cable: when the vehicle's side closes (the vehicle died) the ground station's
connection stays open and silent; when the ground station closes, the vehicle's side is closed too and
the next ground station gets a fresh one. One thread; every wait is bounded by ``poll_s``.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import time
from collections.abc import Callable

from rephoto.netem.frames import Framer
from rephoto.netem.udp_proxy import Impairment, Relay

logger = logging.getLogger(__name__)

_CHUNK = 65536
_CONNECT_TIMEOUT_S = 5.0
_SEND_TIMEOUT_S = 2.0


class TcpProxy(Relay):
    """See the module doc. Use as a context manager, or ``start()`` / ``stop()``."""

    def __init__(self, vehicle: tuple[str, int], impair: Impairment | None = None, *, seed: int = 0,
                 listen: tuple[str, int] = ("127.0.0.1", 0),
                 rewrite: Callable[[str, bytes], bytes] | None = None, poll_s: float = 0.01) -> None:
        super().__init__(impair, seed=seed, rewrite=rewrite, poll_s=poll_s)
        self.vehicle = vehicle
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listen.bind(listen)
        self._listen.listen(4)
        self._listen.setblocking(False)
        self._gcs: socket.socket | None = None
        self._veh: socket.socket | None = None
        self._framers = {"up": Framer(), "down": Framer()}
        self.connections = 0  # ground-station connections accepted
        self.vehicle_closed = 0  # times the vehicle's side ended

    @property
    def port(self) -> int:
        return int(self._listen.getsockname()[1])

    @property
    def url(self) -> str:
        return f"tcp:{self._listen.getsockname()[0]}:{self.port}"

    thread_name = "tcp-proxy"

    def stop(self, timeout_s: float = 2.0) -> None:
        self._end(timeout_s)
        self._close_pair()
        self._listen.close()

    # ---- the relay -----------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            socks = [s for s in (self._listen, self._gcs, self._veh) if s is not None]
            try:
                ready, _, _ = select.select(socks, [], [], self._wait_s())
            except (OSError, ValueError):
                return
            for sock in ready:
                if sock is self._listen:
                    self._accept()
                elif sock is self._gcs:
                    self._read("up")
                elif sock is self._veh:
                    self._read("down")
            self._flush(time.monotonic())

    def _accept(self) -> None:
        try:
            conn, _ = self._listen.accept()
        except (BlockingIOError, InterruptedError):
            return
        self._close_pair()  # one ground station at a time: the newest
        try:
            veh = socket.create_connection(self.vehicle, timeout=_CONNECT_TIMEOUT_S)
        except OSError as e:
            logger.debug("tcp proxy: the vehicle does not answer (%s)", e)
            veh = None  # a dead vehicle: the ground station gets a silent link
        for s in (conn, veh):
            if s is not None:
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.settimeout(_SEND_TIMEOUT_S)
        self._gcs, self._veh = conn, veh
        self._framers = {"up": Framer(), "down": Framer()}
        self._queue.clear()
        self._held = dict.fromkeys(self._held)
        self.connections += 1

    def _read(self, direction: str) -> None:
        sock = self._gcs if direction == "up" else self._veh
        assert sock is not None
        try:
            data = sock.recv(_CHUNK)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return
        except OSError:
            data = b""
        if not data:
            self._closed(direction)
            return
        for frame in self._framers[direction].feed(data):
            self._on_packet(direction, frame)

    def _closed(self, direction: str) -> None:
        if direction == "up":  # the ground station left: so does its connection to the vehicle
            self._close_pair()
            return
        self.vehicle_closed += 1
        with contextlib.suppress(OSError):
            assert self._veh is not None
            self._veh.close()
        self._veh = None  # the ground station's side stays open, silent

    def _close_pair(self) -> None:
        for s in (self._gcs, self._veh):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self._gcs = self._veh = None

    def _deliver(self, direction: str, data: bytes) -> bool:
        sock = self._veh if direction == "up" else self._gcs
        if sock is None:
            return False
        try:
            sock.sendall(data)
        except OSError as e:  # the peer went away; its read side notices and closes
            logger.debug("tcp proxy send %s: %s", direction, e)
            return False
        return True


__all__ = ["TcpProxy"]
