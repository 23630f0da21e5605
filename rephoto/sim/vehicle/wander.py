"""The position estimate's wander from the truth: one model for our vehicle and the firmware's companion.

A Gauss–Markov process per axis with std ``horizontal_m`` (``vertical_m`` vertically) and correlation time
``tau_s``. With ``order`` 2 a first stage drives a second, scaled so that the output keeps the std: smooth at
short lags, as a GNSS or visual-odometry error is (``PositionEstimate.smooth`` in ``rephoto.sim.conditions``).

A receiver's error does not start at zero when the drone takes off: :meth:`settle` runs the process to its
stationary state first. Started from zero, a second-order wander moves at a fraction of its rate for the first
τ (measured under ``paper``: 0.9 cm in 1 s on our vehicle, against the 1.45 cm of its stationary state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class EstimateWander:
    """``err`` (3,) metres NED, advanced by :meth:`step` with three standard normals."""

    def __init__(self, horizontal_m: float, vertical_m: float, tau_s: float, order: int = 1) -> None:
        self.horizontal_m, self.vertical_m, self.tau_s, self.order = horizontal_m, vertical_m, tau_s, order
        self.err = np.zeros(3)
        self._raw = np.zeros(3)  # order 2: the stage that drives the smooth wander

    def settle(self, rng: np.random.Generator, taus: float = 5.0, steps_per_tau: int = 50) -> np.ndarray:
        """Run the wander for ``taus`` correlation times from ``rng``'s normals: a draw from its stationary state."""
        dt = self.tau_s / steps_per_tau
        for n in rng.standard_normal((int(taus * steps_per_tau), 3)):
            self.step(dt, n)
        return self.err

    def step(self, dt: float, n: Sequence[float]) -> np.ndarray:
        k = dt / self.tau_s
        q = self.horizontal_m * math.sqrt(2 * k)
        qz = self.vertical_m * math.sqrt(2 * k)
        e = self.err
        if self.order == 2:
            r = self._raw
            q2, qz2 = q * math.sqrt(2.0), qz * math.sqrt(2.0)
            r[0], r[1], r[2] = r[0] * (1 - k) + q2 * n[0], r[1] * (1 - k) + q2 * n[1], r[2] * (1 - k) + qz2 * n[2]
            e += (r - e) * k
        else:
            e[0], e[1], e[2] = e[0] * (1 - k) + q * n[0], e[1] * (1 - k) + q * n[1], e[2] * (1 - k) + qz * n[2]
        return e
