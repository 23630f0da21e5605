"""The position estimate's wander from the truth: one model for our vehicle and the firmware's companion.

A Gauss–Markov process per axis with std ``horizontal_m`` (``vertical_m`` vertically) and correlation time
``tau_s``. With ``order`` 2 a first stage drives a second, scaled so that the output keeps the std: smooth at
short lags, as a GNSS or visual-odometry error is (``PositionEstimate.smooth`` in ``rephoto.sim.conditions``).

A **fast part** (``fast_m``, ``fast_tau_s``; second order, smooth) adds what the slow wander lacks at lags of a
second: a GNSS fix's multipath and receiver noise as the EKF passes it on, at a rate bounded by the receiver's
Doppler velocity accuracy (``PositionEstimate.fast_m``). It is stepped exactly (``exp(-dt/τ)``), so that a
5 Hz GNSS step does not overshoot its 1 s time constant.

A receiver's error does not start at zero when the drone takes off: :meth:`settle` runs the process to its
stationary state first. Started from zero, a second-order wander moves at a fraction of its rate for the first
τ (measured under ``paper``: 0.9 cm in 1 s on our vehicle, against the 1.45 cm of its stationary state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class _FastWander:
    """A smooth (two-stage) Gauss–Markov wander with std ``std`` (3,) per axis, stepped exactly."""

    def __init__(self, std: np.ndarray, tau_s: float) -> None:
        self.std, self.tau_s = [float(x) for x in std], tau_s
        self.raw = np.zeros(3)
        self.err = np.zeros(3)

    def step(self, dt: float, n: Sequence[float]) -> np.ndarray:
        """Advance ``dt`` s on three normals, in place (per axis, in scalars: this runs every physics step)."""
        a = math.exp(-dt / self.tau_s)
        # the raw stage's std is sqrt(2)·std: two cascaded first-order stages of one τ halve the variance
        q = math.sqrt(2.0 * (1.0 - a * a))
        raw, err, std = self.raw, self.err, self.std
        for k in range(3):
            raw[k] = raw[k] * a + std[k] * q * n[k]
            err[k] += (raw[k] - err[k]) * (1.0 - a)
        return err


class EstimateWander:
    """``err`` (3,) metres NED, advanced by :meth:`step` with three standard normals (three more for the
    fast part). ``err`` is one array, updated in place: a holder may keep a reference to it."""

    def __init__(self, horizontal_m: float, vertical_m: float, tau_s: float, order: int = 1,
                 fast_m: float = 0.0, fast_vertical_m: float = 0.0, fast_tau_s: float = 1.0) -> None:
        self.horizontal_m, self.vertical_m, self.tau_s, self.order = horizontal_m, vertical_m, tau_s, order
        self.err = np.zeros(3)
        self._slow = np.zeros(3)
        self._raw = np.zeros(3)  # order 2: the stage that drives the smooth wander
        self.fast = (_FastWander(np.array([fast_m, fast_m, fast_vertical_m]), fast_tau_s)
                     if fast_m > 0 or fast_vertical_m > 0 else None)

    def settle(self, rng: np.random.Generator, taus: float = 5.0, steps_per_tau: int = 50) -> np.ndarray:
        """Run the wander for ``taus`` correlation times from zero on ``rng``'s normals: a draw from its
        stationary state that owes nothing to where it was."""
        self._slow[:] = 0.0
        self._raw[:] = 0.0
        if self.fast is not None:
            self.fast.raw[:] = 0.0
            self.fast.err[:] = 0.0
        dt = self.tau_s / steps_per_tau
        for n in rng.standard_normal((int(taus * steps_per_tau), 3)):
            self._step_slow(dt, n)
        if self.fast is not None:
            dt_fast = self.fast.tau_s / steps_per_tau
            for n in rng.standard_normal((int(taus * steps_per_tau), 3)):
                self.fast.step(dt_fast, n)
        return self._total()

    def step(self, dt: float, n: Sequence[float], n_fast: Sequence[float] | None = None) -> np.ndarray:
        """Advance ``dt`` seconds; ``n_fast``: three more normals, needed when there is a fast part."""
        self._step_slow(dt, n)
        if self.fast is not None:
            if n_fast is None:
                raise ValueError("EstimateWander.step: a wander with a fast part needs n_fast")
            self.fast.step(dt, n_fast)
        return self._total()

    def _total(self) -> np.ndarray:
        if self.fast is None:
            self.err[:] = self._slow
        else:
            np.add(self._slow, self.fast.err, out=self.err)
        return self.err

    def _step_slow(self, dt: float, n: Sequence[float]) -> None:
        k = dt / self.tau_s
        q = self.horizontal_m * math.sqrt(2 * k)
        qz = self.vertical_m * math.sqrt(2 * k)
        e = self._slow
        if self.order == 2:
            r = self._raw
            q2, qz2 = q * math.sqrt(2.0), qz * math.sqrt(2.0)
            r[0], r[1], r[2] = r[0] * (1 - k) + q2 * n[0], r[1] * (1 - k) + q2 * n[1], r[2] * (1 - k) + qz2 * n[2]
            e += (r - e) * k
        else:
            e[0], e[1], e[2] = e[0] * (1 - k) + q * n[0], e[1] * (1 - k) + q * n[1], e[2] * (1 - k) + qz * n[2]
