"""The firmware's boot clock on this process's monotonic clock, from the boot times its messages carry.

A message is read some time after the firmware stamped it, never before. A loop that was busy (rendering a
frame, say) reads a backlog at once, and the oldest message of it is late by the whole stall: a clock
anchored to whichever message came first after a stall lags by the stall (measured on the campus at night:
0.8–2 s, and every still then looked stamped before its request). So :class:`FirmwareClock` takes the
*least-late* reading: now is the latest of the last ``recent_s`` of readings, each extrapolated at the
firmware's rate. The rate (SIM_SPEEDUP, or a loaded machine running the firmware behind real time) is the
slope between the least-late readings of the two halves of the last ``rate_window_s``.
"""

from __future__ import annotations

import collections
import itertools

MIN_BASELINE_S = 0.5  # two readings closer than this give no rate
RATE_EVERY_S = 0.25  # the rate is measured again this often, not on every message (250 a second at 10×)


class FirmwareClock:
    """``note(boot_s, mono_s)`` for each message's boot time as it is read; ``now(mono_s)`` the boot time then.

    ``now`` never goes back (a reboot of the firmware aside). Until a rate has been measured (at the start, or
    after ``restart``) it extrapolates the newest reading only, at the rate it was given."""

    def __init__(self, rate: float = 1.0, *, recent_s: float = 0.5, rate_window_s: float = 4.0) -> None:
        self.rate = float(rate)  # firmware seconds per monotonic second
        self.recent_s = float(recent_s)
        self.rate_window_s = float(rate_window_s)
        self._readings: collections.deque[tuple[float, float]] = collections.deque()  # (mono, boot)
        self._measured = False  # the rate comes from readings, not from what it was told
        self._latest = 0.0
        self._last_now = 0.0
        self._rate_at = -float("inf")  # when the rate was last measured (monotonic s)

    @property
    def latest_boot_s(self) -> float:
        """The boot time of the newest reading (0 before one): the time of a message read with it."""
        return self._latest

    def restart(self, rate: float) -> None:
        """The rate was changed on purpose (SIM_SPEEDUP): readings at the old rate no longer tell the new one."""
        self.rate = float(rate)
        while len(self._readings) > 1:
            self._readings.popleft()
        self._measured = False
        self._rate_at = -float("inf")

    def note(self, boot_s: float, mono_s: float) -> None:
        if self._readings and boot_s < self._readings[-1][1]:  # the firmware restarted (its boot clock went back)
            self._readings.clear()
            self._measured = False
            self._last_now = 0.0
            self._rate_at = -float("inf")
        self._readings.append((mono_s, boot_s))
        self._latest = boot_s
        while self._readings[0][0] < mono_s - self.rate_window_s:
            self._readings.popleft()
        if mono_s - self._rate_at >= RATE_EVERY_S:
            self._rate_at = mono_s
            self._update_rate()

    def now(self, mono_s: float) -> float:
        if not self._readings:
            return self._last_now
        recent = list(itertools.takewhile(lambda r: r[0] >= mono_s - self.recent_s, reversed(self._readings)))
        recent = recent if self._measured and recent else [self._readings[-1]]
        self._last_now = max(self._last_now, max(boot + (mono_s - mono) * self.rate for mono, boot in recent))
        return self._last_now

    def _least_late(self, readings: list[tuple[float, float]]) -> tuple[float, float]:
        return max(readings, key=lambda r: r[1] - self.rate * r[0])

    def _update_rate(self) -> None:
        first, last = self._readings[0][0], self._readings[-1][0]
        if last - first < 2 * MIN_BASELINE_S:
            return
        mid = 0.5 * (first + last)
        m0, b0 = self._least_late([r for r in self._readings if r[0] < mid])
        m1, b1 = self._least_late([r for r in self._readings if r[0] >= mid])
        if m1 - m0 >= MIN_BASELINE_S and b1 > b0:
            self.rate = (b1 - b0) / (m1 - m0)
            self._measured = True
