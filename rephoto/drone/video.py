"""H.264 video over RTP, as a drone's companion camera sends it: frames and when they were exposed.

A companion camera on an ArduPilot or PX4 drone pushes H.264 over RTP/UDP to where the ground station
listens (QGroundControl: UDP 5600) and announces it in VIDEO_STREAM_INFORMATION, with a URI such as
``udp://0.0.0.0:5600`` (or only the port). ``RtpStream(uri, clock=...)`` (``drone.rtp``) listens there (RTP on the
port, RTCP on the port + 1), reassembles the H.264 access units (RFC 6184 packetization mode 1:
single NAL units, STAP-A, FU-A), decodes them with PyAV (FFmpeg) on a background thread and keeps the
newest frame: the same ``read`` / ``read_stamped`` / ``StampedFrame`` as ``camera.MjpegStream``, so
capture on alignment runs on either. ``rtsp://`` cameras are read by ``drone.rtsp.RtspStream`` (the
same reader over RTSP with interleaved TCP); ``open_stream`` / ``stamped_stream`` pick by scheme.

**When a frame was exposed**, on the caller's ``clock`` (the vehicle's clock for the pipeline, see
:func:`vehicle_clock`), comes from the stream itself and from nothing the camera invents:

1. the frame's **RTP timestamp** is its exposure time on the camera's media clock (90 kHz);
2. each **RTCP sender report** (RFC 3550 6.4.1) pairs the camera's wall clock (NTP) with the RTP clock
   at the instant it was sent, so RTP time maps to the camera's wall clock (from the latest report);
3. the camera's wall clock relates to ``clock`` by an offset, estimated as the **minimum over recent
   sender reports of (``clock()`` when the report arrived − its NTP time)** (:class:`ClockSync`). A
   report is written when sent and is not held by the video's latency, so every delay it meets (the
   network, a queue, this reader's scheduling) only adds to that difference; the smallest of many is
   the least delayed one, and the estimate is biased late by the minimum one-way delay only (well
   under a millisecond on loopback or Ethernet, a few on Wi-Fi). The vehicle clock it is measured
   against (:class:`VehicleClock`) is filtered the other way round: the largest of its telemetry
   readings, since a late one only lowers it. It needs nothing from the camera beyond standard RTP/RTCP and nothing from
   the MAVLink link beyond telemetry, so it works with any RTP camera (GStreamer, mediamtx, a camera
   manager). MAVLink TIMESYNC with the camera component would give the same offset from a round
   trip (±RTT/2) where a camera answers it; the drone client does not send it to the camera today.

The latency the camera adds (exposure to delivery: encoding, radio, decoding) is then ``clock()`` at
receipt minus the capture time. Frames before the first sender report carry NaN.

After a lost or undecodable packet the reader waits for the next IDR rather than hand out frames
with smeared blocks. Garbage (not RTP, another SSRC, an unknown payload) is counted and dropped. Every
wait is bounded; a stream that stops makes reads time out with a ``CameraError``. Receiver reports go
back to the camera every ``report_interval_s`` (a camera that streams on demand stops without them).
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from rephoto.drone.rtp import ClockSync, RtpStream, is_rtp_uri
from rephoto.drone.rtsp import RtspStream

# ---- for the pipeline ---------------------------------------------------------------------------


class VehicleClock:
    """The vehicle's clock (vehicle seconds) as a ground station can know it, from its telemetry.

    Every message of the autopilot with a ``time_boot_ms`` (LOCAL_POSITION_NED, ATTITUDE, ... at the
    client's 20 Hz each) gives one reading, with the ``time.monotonic()`` it arrived at; the clock now
    is the **largest** over the readings of the last ``window_s`` of (vehicle time + ``time_scale`` ×
    the wall time since). A reading that came late (the link, a queue, the receiving thread waiting
    for the GIL) only lowers its term, so the largest is the least delayed one: the clock is late by
    the telemetry's minimum delay only, not by its latest message's (this is the reference the RTP
    clock offset is measured against, so a late reading would otherwise shift every frame time).
    ``window_s`` is short because the vehicle's rate is only known as ``time_scale`` (under a
    simulator's speed-up it wanders). Without ``add_listener`` (a fake drone) it reads ``telemetry()``.
    Call ``close()`` to stop listening.
    """

    def __init__(self, drone: Any, window_s: float = 0.5) -> None:
        self._drone = drone
        self.window_s = float(window_s)
        self._lock = threading.Lock()
        self._readings: collections.deque[tuple[float, float]] = collections.deque()  # (arrived, vehicle s)
        self._listening = callable(getattr(drone, "add_listener", None))
        if self._listening:
            drone.add_listener(self._on_message)

    def _on_message(self, direction: str, msg: Any) -> None:
        if direction != "rx":
            return
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is None or msg.get_srcComponent() != getattr(self._drone, "target_component", None):
            return
        if msg.get_srcSystem() != getattr(self._drone, "target_system", None):
            return
        now, t = time.monotonic(), float(boot_ms) / 1000.0
        with self._lock:
            if self._readings and t < self._readings[-1][1] - 1.0:  # the vehicle rebooted
                self._readings.clear()
            self._readings.append((now, t))
            while self._readings and self._readings[0][0] < now - self.window_s:
                self._readings.popleft()

    def __call__(self) -> float:
        now = time.monotonic()
        scale = float(getattr(self._drone, "time_scale", 1.0))
        with self._lock:
            readings = [r for r in self._readings if r[0] >= now - self.window_s]
        if readings:
            return max(t + scale * (now - arrived) for arrived, t in readings)
        tel = self._drone.telemetry()  # nothing heard lately (or a fake drone): the latest telemetry
        t = float(getattr(tel, "time_s", math.nan))
        received = float(getattr(tel, "received_at", math.nan))
        if not math.isfinite(t) or not math.isfinite(received):
            return t
        return t + scale * max(0.0, now - received)

    def close(self) -> None:
        if self._listening:
            self._drone.remove_listener(self._on_message)
            self._listening = False


def vehicle_clock(drone: Any) -> VehicleClock:
    """The vehicle's clock as this ground station knows it (:class:`VehicleClock`)."""
    return VehicleClock(drone)


def is_video_uri(uri: str) -> bool:
    """Whether this module (or ``drone.rtsp``) reads ``uri``: RTP/UDP or RTSP."""
    return is_rtp_uri(uri) or urlsplit(uri.strip()).scheme.lower() == "rtsp"


def open_stream(uri: str, **kwargs: Any) -> RtpStream:
    """The reader for ``uri`` (not started): an ``RtspStream`` for ``rtsp://``, else an ``RtpStream``."""
    if urlsplit(uri.strip()).scheme.lower() == "rtsp":
        return RtspStream(uri, **kwargs)
    return RtpStream(uri, **kwargs)


@contextlib.contextmanager
def stamped_stream(uri: str, *, clock: Callable[[], float] = time.monotonic, sync: ClockSync | None = None,
                   timeout_s: float = 10.0) -> Iterator[Callable[[], tuple[np.ndarray, float]]]:
    """The RTP/UDP or RTSP stream at ``uri`` opened for one watch: yields ``read() -> (rgb, capture time
    on clock)``, the first frame received after each call, as ``camera.stamped_stream`` does for MJPEG;
    closes the stream on exit (an on-demand camera stops once the receiver reports stop)."""
    with open_stream(uri, timeout_s=timeout_s, clock=clock, sync=sync) as stream:

        def read() -> tuple[np.ndarray, float]:
            f = stream.read_stamped(timeout_s=timeout_s, newer_than=time.monotonic())
            return f.rgb, f.capture_time_s

        yield read
