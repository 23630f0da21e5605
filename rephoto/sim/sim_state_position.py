"""The firmware airframe's true position finer than SIM_STATE's 1e-7° integers.

ArduPilot SITL reports its simulated airframe's latitude and longitude in SIM_STATE as int32 degrees × 1e7,
cast from a double in C, so truncated towards zero: a quantum of 1.1 cm of latitude and 1.1 cm × cos(latitude)
of longitude. Read as they are, the camera renders in jumps of that size and the ground truth carries them
(measured on the yard at 50°N: steps of 1.1 cm north and 0.7 cm east). SIM_STATE's true velocity is a float:
:class:`DequantizedPosition` integrates it between messages and keeps the result inside the cell of the latest
integers, so it is never further from the truth than the quantum and follows it smoothly within it.
"""

from __future__ import annotations

import math

import numpy as np

from rephoto.sim.local_origin import LocalOrigin

MAX_GAP_S = 0.5  # a longer gap between messages (or a clock that went back): start again from the cell's centre


def _cell(q: int) -> tuple[float, float]:
    """The degE7 interval a C cast towards zero maps to ``q``."""
    if q > 0:
        return float(q), q + 1.0
    if q < 0:
        return q - 1.0, float(q)
    return -1.0, 1.0


class DequantizedPosition:
    """North and east (m) about ``origin`` of the airframe, from SIM_STATE's integers and true velocity."""

    def __init__(self, origin: LocalOrigin) -> None:
        self.origin = origin
        self._ne: np.ndarray | None = None
        self._t = math.nan

    def update(self, lat_e7: int, lon_e7: int, vn: float, ve: float, t_s: float) -> tuple[float, float]:
        """The position at ``t_s`` (vehicle seconds) for one SIM_STATE's ``lat_int``, ``lon_int``, ``vn``, ``ve``."""
        (lat_lo, lat_hi), (lon_lo, lon_hi) = _cell(int(lat_e7)), _cell(int(lon_e7))
        n_lo, e_lo = self.origin.north_east(lat_lo / 1e7, lon_lo / 1e7)
        n_hi, e_hi = self.origin.north_east(lat_hi / 1e7, lon_hi / 1e7)
        lo, hi = np.minimum([n_lo, e_lo], [n_hi, e_hi]), np.maximum([n_lo, e_lo], [n_hi, e_hi])
        dt = t_s - self._t
        v = np.array([vn, ve], np.float64)
        if self._ne is None or not (0.0 <= dt <= MAX_GAP_S) or not np.all(np.isfinite(v)):
            guess = 0.5 * (lo + hi)
        else:
            guess = self._ne + v * dt
        self._ne, self._t = np.clip(guess, lo, hi), t_s
        return float(self._ne[0]), float(self._ne[1])


__all__ = ["DequantizedPosition"]
