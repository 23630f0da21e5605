"""The camera's clock on the receiver's: :class:`ClockSync` turns RTP timestamps into receiver-clock capture
times from RTCP sender reports (see ``drone.rtp``'s module doc). Used by ``drone.rtp``."""

from __future__ import annotations

import collections
import logging
import math
import threading

from rephoto.drone.rtp_packets import RTP_CLOCK_HZ, signed32

logger = logging.getLogger(__name__)


class ClockSync:
    """RTP timestamps -> a receiver clock, from RTCP sender reports (see the module doc).

    ``add_report(ssrc, ntp_s, rtp_ts, local_s)`` with ``local_s`` the receiver clock when the report
    arrived; ``capture_time(ssrc, rtp_ts)`` the receiver-clock time of an RTP timestamp (NaN before
    the first report). The offset is the minimum of (local − NTP) over reports of the last
    ``window_s`` (receiver clock): clocks drift (50 ppm is 3 ms a minute), so old reports age out. A
    new SSRC, or ``jump_reports`` reports in a row more than ``max_jump_s`` off the minimum (the
    camera's clock was stepped), starts afresh. Thread-safe; one may outlive a stream (pass it to
    the next ``RtpStream``) so that a later watch starts with a settled offset.
    """

    def __init__(self, *, window_s: float = 60.0, max_jump_s: float = 1.0, jump_reports: int = 3) -> None:
        self.window_s = float(window_s)
        self.max_jump_s = float(max_jump_s)
        self.jump_reports = int(jump_reports)
        self._lock = threading.Lock()
        self._ssrc: int | None = None
        self._samples: collections.deque[tuple[float, float]] = collections.deque()  # (local, local − ntp)
        self._latest: tuple[float, int] | None = None  # (ntp, rtp) of the newest report
        self._outliers = 0
        self.reports = 0

    def add_report(self, ssrc: int, ntp_s: float, rtp_ts: int, local_s: float) -> None:
        if not (math.isfinite(ntp_s) and math.isfinite(local_s)):
            return
        offset = local_s - ntp_s
        with self._lock:
            if ssrc != self._ssrc:
                self._reset(ssrc)
            best = min((o for _, o in self._samples), default=offset)
            if offset - best > self.max_jump_s or offset < best - self.max_jump_s:
                self._outliers += 1
                if offset > best and self._outliers < self.jump_reports:
                    return  # one report held up for a second is not a clock step
                logger.info("video clock: the camera's clock stepped by %.3f s; offset estimate restarted",
                            best - offset)
                self._reset(ssrc)
            else:
                self._outliers = 0
            self._samples.append((local_s, offset))
            while self._samples and self._samples[0][0] < local_s - self.window_s:
                self._samples.popleft()
            self._latest = (ntp_s, rtp_ts)
            self.reports += 1

    def _reset(self, ssrc: int) -> None:
        self._ssrc = ssrc
        self._samples.clear()
        self._latest = None
        self._outliers = 0

    @property
    def offset_s(self) -> float:
        """Receiver clock minus the camera's NTP clock (NaN before the first report)."""
        with self._lock:
            return min((o for _, o in self._samples), default=math.nan)

    def camera_time(self, ssrc: int, rtp_ts: int) -> float:
        """The camera's NTP time of an RTP timestamp (from the latest report; NaN before one)."""
        with self._lock:
            if ssrc != self._ssrc or self._latest is None:
                return math.nan
            ntp, rtp = self._latest
        return ntp + signed32(rtp_ts - rtp) / RTP_CLOCK_HZ

    def capture_time(self, ssrc: int, rtp_ts: int) -> float:
        return self.camera_time(ssrc, rtp_ts) + self.offset_s

