"""Latency for the camera service: frames and still completions held until the vehicle clock is due."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

logger = logging.getLogger("rephoto.sim.camera_service")

_CLOCK_POLL_S = 0.002  # how often held frames check the vehicle clock
_LATENCY_SLACK_S = 2.0  # a held frame or still goes out at latency + this, wall time, whatever the clock


class Delivery:
    """Holds frames and still completions until the vehicle clock has passed their capture time plus
    the latency, then runs their actions in order, on its own thread.

    With ``jitter_s`` each item's latency is ``latency_s`` plus a uniform draw in [0, ``jitter_s``]
    (seeded), never due before the item queued ahead of it: a video link delivers in order.

    ``clock()`` gives vehicle seconds (polled every ``_CLOCK_POLL_S`` while anything is held; with a
    speed-up it runs faster than the wall clock). Whatever the clock does, an action runs at most
    ``latency_s + _LATENCY_SLACK_S`` wall seconds after it was queued, and after ``latency_s`` if the
    clock fails. ``stop()`` runs what is still held.
    """

    def __init__(self, clock: Callable[[], float], latency_s: float, jitter_s: float = 0.0, seed: int = 0) -> None:
        self._clock = clock
        self._latency = float(latency_s)
        self._jitter = float(jitter_s)
        self._rng = np.random.default_rng([seed, 31])
        self._last_due = -math.inf
        self._pending: deque[tuple[float, float, Callable[[], None]]] = deque()  # (due, queued, action)
        self._cond = threading.Condition()
        self._stopping = False
        self._clock_failed = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="camera-delivery", daemon=True)
        self._thread.start()

    def put(self, capture_s: float, action: Callable[[], None]) -> None:
        with self._cond:
            due = capture_s + self._latency + (self._jitter * float(self._rng.random()) if self._jitter else 0.0)
            self._last_due = due = max(due, self._last_due)
            self._pending.append((due, time.monotonic(), action))
            self._cond.notify_all()

    def stop(self, timeout_s: float) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("camera service: delivery thread did not stop within %.1f s", timeout_s)
        self._thread = None
        while True:
            with self._cond:
                if not self._pending:
                    return
                action = self._pending.popleft()[2]
            self._run_action(action)

    def _now(self) -> float | None:
        try:
            return float(self._clock())
        except Exception:  # a failing clock must not hold frames forever
            if not self._clock_failed:
                logger.exception("camera service: vehicle clock failed; delivering by wall time")
            self._clock_failed = True
            return None

    def _ready(self, due: float, queued: float) -> bool:
        waited = time.monotonic() - queued
        if waited >= self._latency + _LATENCY_SLACK_S:
            return True
        now = self._now()
        return waited >= self._latency if now is None else now >= due

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._stopping:
                    self._cond.wait(0.25)
                if self._stopping:
                    return
                due, queued, action = self._pending[0]
            if self._ready(due, queued):
                with self._cond:
                    self._pending.popleft()
                self._run_action(action)
                continue
            with self._cond:
                if not self._stopping:
                    self._cond.wait(_CLOCK_POLL_S)

    @staticmethod
    def _run_action(action: Callable[[], None]) -> None:
        try:
            action()
        except Exception:  # one bad publication must not stop the others
            logger.exception("camera service: delivering a frame failed")
