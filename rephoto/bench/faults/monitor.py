"""The vehicle seen from its own side: a second, unproxied MAVLink connection that only listens.

``VehicleMonitor(("127.0.0.1", port))`` registers with the vehicle by sending one HEARTBEAT of type
ONBOARD_CONTROLLER every second (not a GCS heartbeat, so it never feeds the vehicle's link-loss
failsafe) and records every HEARTBEAT (mode, armed), LOCAL_POSITION_NED (altitude) and STATUSTEXT
with its ``time.monotonic()`` arrival. It is how a fault run reads what the vehicle did while the
ground station's link was impaired.
"""

from __future__ import annotations

import contextlib
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rephoto.drone import link

FAILSAFE_MODES = ("RTL", "LAND", "BRAKE", "SMART_RTL")


@dataclass(frozen=True)
class Sample:
    t: float
    mode: str
    armed: bool
    alt_m: float


class VehicleMonitor:
    """See the module doc. ``start()`` / ``stop()`` or a context manager."""

    def __init__(self, vehicle: tuple[str, int]) -> None:
        self.vehicle = vehicle
        self._d = link.mavlink_dialect()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.setblocking(False)
        self._parser = self._d.MAVLink(None, srcSystem=0, srcComponent=0)
        self._parser.robust_parsing = True
        self._enc = self._d.MAVLink(None, srcSystem=250, srcComponent=191)
        self._lock = threading.Lock()
        self.samples: list[Sample] = []
        self.texts: list[tuple[float, str]] = []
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
        with contextlib.suppress(OSError):
            self._sock.sendto(msg.pack(self._enc), self.vehicle)

    def _run(self) -> None:
        next_hello = 0.0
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
                self._on_data(data, time.monotonic())

    def _on_data(self, data: bytes, t: float) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # garbage from a dying vehicle: ignore the datagram
            return
        for m in msgs:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.type != self._d.MAV_TYPE_GCS and m.get_srcComponent() == 1:
                armed = bool(m.base_mode & self._d.MAV_MODE_FLAG_SAFETY_ARMED)
                with self._lock:
                    self.samples.append(Sample(t, link.mode_string(m), armed, self._alt))
            elif kind == "LOCAL_POSITION_NED":
                self._alt = -float(m.z)
            elif kind == "STATUSTEXT":
                with self._lock:
                    self.texts.append((t, link.text_field(m.text)))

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
