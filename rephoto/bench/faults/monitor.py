"""The vehicle seen from its own side: a second, unproxied MAVLink connection that only listens.

``VehicleMonitor(("127.0.0.1", port))`` registers with the vehicle by sending one HEARTBEAT of type
ONBOARD_CONTROLLER every second (not a GCS heartbeat, so it never feeds the vehicle's link-loss
failsafe) and records every HEARTBEAT (mode, armed), LOCAL_POSITION_NED (altitude) and STATUSTEXT
with its ``time.monotonic()`` arrival. It is how a fault run reads what the vehicle did while the
ground station's link was impaired.

``VehicleMonitor(("127.0.0.1", 5763), tcp=True)`` watches the real firmware on a TCP port of its own
(SITL's SERIAL2, beside the ground station's SERIAL1). There it also asks, for its own port only, for
HEARTBEAT and SYSTEM_TIME at 10 Hz (the mode with 0.1 s resolution, and the firmware's clock to time
it by) and LOCAL_POSITION_NED at 5 Hz, and it sees the ground station's heartbeats that the firmware
routes on: each one the firmware received (``gcs_beats``). ``request_message`` / ``param`` read the
firmware's AUTOPILOT_VERSION and parameters on that port.
"""

from __future__ import annotations

import contextlib
import itertools
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rephoto.drone import link
from rephoto.errors import LinkError, LinkTimeout

FAILSAFE_MODES = ("RTL", "LAND", "BRAKE", "SMART_RTL")
# What the firmware's own port is asked for (message id -> Hz): the mode, its clock, the altitude.
FIRMWARE_STREAMS_HZ = {0: 10.0, 2: 10.0, 32: 5.0}  # HEARTBEAT, SYSTEM_TIME, LOCAL_POSITION_NED
_TARGET = (1, 1)  # the autopilot: system 1, component 1
_CLOCK_REACH_S = 1.0  # a vehicle-clock reading is extrapolated at most this far from a SYSTEM_TIME


@dataclass(frozen=True)
class Sample:
    t: float
    mode: str
    armed: bool
    alt_m: float


class VehicleMonitor:
    """See the module doc. ``start()`` / ``stop()`` or a context manager."""

    def __init__(self, vehicle: tuple[str, int], *, tcp: bool = False, connect_timeout_s: float = 10.0) -> None:
        self.vehicle = vehicle
        self.tcp = tcp
        self._d = link.mavlink_dialect()
        if tcp:
            try:
                self._sock = socket.create_connection(vehicle, timeout=connect_timeout_s)
            except OSError as e:
                raise LinkError(f"vehicle monitor: cannot connect to tcp:{vehicle[0]}:{vehicle[1]}: {e}") from e
        else:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.bind(("127.0.0.1", 0))
        self._sock.setblocking(False)
        self._parser = self._d.MAVLink(None, srcSystem=0, srcComponent=0)
        self._parser.robust_parsing = True
        self._enc = self._d.MAVLink(None, srcSystem=250, srcComponent=191)
        self._lock = threading.Lock()
        self.samples: list[Sample] = []
        self.texts: list[tuple[float, str]] = []
        self.gcs_beats: list[float] = []  # ground-station HEARTBEATs the vehicle routed on (firmware)
        self.clock: list[tuple[float, float]] = []  # (arrival, SYSTEM_TIME.time_boot_ms / 1000)
        self.closed_at: float | None = None  # when the vehicle closed a TCP monitor connection
        self._latest: dict[str, tuple[float, Any]] = {}  # AUTOPILOT_VERSION and PARAM_VALUE:<name>
        self._alt = float("nan")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vehicle-monitor", daemon=True)

    def start(self) -> VehicleMonitor:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sock.close()

    def __enter__(self) -> VehicleMonitor:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _hello(self) -> None:
        d = self._d
        msg = d.MAVLink_heartbeat_message(d.MAV_TYPE_ONBOARD_CONTROLLER, d.MAV_AUTOPILOT_INVALID, 0, 0,
                                          d.MAV_STATE_ACTIVE, 3)
        self._send(msg)

    def _send(self, msg: Any) -> None:
        with contextlib.suppress(OSError):
            if self.tcp:
                self._sock.sendall(msg.pack(self._enc))
            else:
                self._sock.sendto(msg.pack(self._enc), self.vehicle)

    def _ask_streams(self) -> None:
        d = self._d
        for msg_id, hz in FIRMWARE_STREAMS_HZ.items():
            self._send(d.MAVLink_command_long_message(*_TARGET, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                                      1e6 / hz, 0, 0, 0, 0, 0))

    def _run(self) -> None:
        next_hello = 0.0
        if self.tcp:
            self._ask_streams()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hello:
                self._hello()
                next_hello = now + 1.0
            try:
                ready, _, _ = select.select([self._sock], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            for _ in range(256):
                try:
                    data = self._sock.recv(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # the vehicle went away (ICMP unreachable)
                    break
                if self.tcp and not data:  # the vehicle closed its port: it is gone
                    self.closed_at = time.monotonic()
                    return
                self._on_data(data, time.monotonic())

    def _on_data(self, data: bytes, t: float) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # garbage from a dying vehicle: ignore the datagram
            return
        for m in msgs:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.type == self._d.MAV_TYPE_GCS:
                with self._lock:
                    self.gcs_beats.append(t)
            elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                armed = bool(m.base_mode & self._d.MAV_MODE_FLAG_SAFETY_ARMED)
                with self._lock:
                    self.samples.append(Sample(t, link.mode_string(m), armed, self._alt))
            elif kind == "LOCAL_POSITION_NED":
                self._alt = -float(m.z)
            elif kind == "STATUSTEXT":
                with self._lock:
                    self.texts.append((t, link.text_field(m.text)))
            elif kind == "SYSTEM_TIME" and m.get_srcComponent() == 1:
                with self._lock:
                    self.clock.append((t, m.time_boot_ms / 1000.0))
            elif kind in ("AUTOPILOT_VERSION", "PARAM_VALUE"):
                key = kind if kind == "AUTOPILOT_VERSION" else f"PARAM_VALUE:{link.text_field(m.param_id)}"
                with self._lock:
                    self._latest[key] = (t, m)

    # ---- asking the vehicle ----------------------------------------------------------------------

    def _wait_latest(self, key: str, since: float, timeout_s: float) -> Any | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                got = self._latest.get(key)
            if got is not None and got[0] >= since:
                return got[1]
            time.sleep(0.02)
        return None

    def request_message(self, name: str, timeout_s: float = 3.0) -> Any:
        """The vehicle's answer to MAV_CMD_REQUEST_MESSAGE (``bench.flight.firmware_version`` takes it);
        LinkTimeout when none comes within ``timeout_s``. Only AUTOPILOT_VERSION is recorded."""
        d = self._d
        since = time.monotonic()
        msg_id = getattr(d, f"MAVLINK_MSG_ID_{name}")
        self._send(d.MAVLink_command_long_message(*_TARGET, d.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0))
        got = self._wait_latest(name, since, timeout_s)
        if got is None:
            raise LinkTimeout(f"vehicle monitor: no {name} within {timeout_s:g} s")
        return got

    def param(self, name: str, timeout_s: float = 3.0) -> float | None:
        """The vehicle's parameter ``name`` as it reports it now (None when it does not answer)."""
        since = time.monotonic()
        self._send(self._d.MAVLink_param_request_read_message(*_TARGET, name.encode(), -1))
        got = self._wait_latest(f"PARAM_VALUE:{name}", since, timeout_s)
        return None if got is None else float(got.param_value)

    # ---- queries ---------------------------------------------------------------------------------

    def latest(self) -> Sample | None:
        with self._lock:
            return self.samples[-1] if self.samples else None

    def wait_for(self, pred: Callable[[Sample], bool], timeout_s: float, stop: threading.Event | None = None
                 ) -> Sample | None:
        """The first new sample that satisfies ``pred`` within ``timeout_s`` (None if none)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            s = self.latest()
            if s is not None and pred(s):
                return s
            time.sleep(0.05)
        return None

    def modes(self) -> list[str]:
        """Distinct modes in the order first seen."""
        with self._lock:
            return list(dict.fromkeys(s.mode for s in self.samples))

    def first_after(self, t0: float, modes: tuple[str, ...] = FAILSAFE_MODES) -> float | None:
        """Seconds from ``t0`` to the first HEARTBEAT in one of ``modes`` or a failsafe STATUSTEXT."""
        with self._lock:
            times = [s.t for s in self.samples if s.t >= t0 and s.mode in modes]
            times += [t for t, text in self.texts if t >= t0 and "failsafe" in text.lower()]
        return min(times) - t0 if times else None

    def first_mode_at(self, t0: float, modes: tuple[str, ...]) -> float | None:
        """Arrival (monotonic) of the first HEARTBEAT from ``t0`` on in one of ``modes``."""
        with self._lock:
            times = [s.t for s in self.samples if s.t >= t0 and s.mode in modes]
        return min(times) if times else None

    def vehicle_s(self, t: float) -> float | None:
        """The vehicle's own clock (SYSTEM_TIME, seconds since boot) at monotonic ``t``: linear between the
        two readings around it, or from the nearest within ``_CLOCK_REACH_S``; None without readings there."""
        with self._lock:
            clock = list(self.clock)
        before = [c for c in clock if c[0] <= t]
        after = [c for c in clock if c[0] > t]
        if before and after:
            (t0, v0), (t1, v1) = before[-1], after[0]
            return v0 + (v1 - v0) * (t - t0) / (t1 - t0)
        if len(before) >= 2 and t - before[-1][0] <= _CLOCK_REACH_S:
            (t0, v0), (t1, v1) = before[-2], before[-1]
            return v1 + (v1 - v0) / (t1 - t0) * (t - t1) if t1 > t0 else None
        return None

    def heartbeat_gap_s(self) -> float | None:
        """The median gap between the vehicle's HEARTBEATs: how finely a mode change is timed."""
        with self._lock:
            ts = [s.t for s in self.samples]
        gaps = sorted(b - a for a, b in itertools.pairwise(ts))
        return round(gaps[len(gaps) // 2], 3) if gaps else None

    def summary(self) -> dict[str, Any]:
        last = self.latest()
        with self._lock:
            texts = [text for _, text in self.texts]
        return {"modes_seen": self.modes(), "final_mode": last.mode if last else None,
                "final_armed": last.armed if last else None,
                "failsafe_texts": [t for t in texts if "failsafe" in t.lower()][:10], "heartbeats": len(self.samples)}


def airborne(s: Sample, alt_m: float = 1.0) -> bool:
    return s.armed and s.mode == "GUIDED" and s.alt_m > alt_m


__all__ = ["FAILSAFE_MODES", "Sample", "VehicleMonitor", "airborne"]
