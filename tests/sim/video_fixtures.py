"""What the camera video tests share: a stepping vehicle clock, a render that shows the time, UDP ports."""

import math
import socket
import time

import numpy as np

from rephoto.geometry import Intrinsics, Pose, camera_pose_from_vehicle
from rephoto.sim.camera_effects import CameraMotion

W, H = 160, 120
FPS = 20.0
BAR_PX_PER_S = 100.0  # the bar's column moves with the vehicle clock: 1 px is 10 ms


class VehicleClock:
    """A vehicle clock that runs with the wall from ``start_s`` in 5 ms steps (the autopilot's turns);
    also the camera's motion: a pose that does not move (the render draws the time)."""

    def __init__(self, start_s: float = 100.0, step_s: float = 0.005) -> None:
        self.start_s, self.step_s = start_s, step_s
        self._t0 = time.monotonic()
        self.pose = camera_pose_from_vehicle(np.array([0.0, 0.0, -10.0]), yaw=0.0)

    def __call__(self) -> float:
        t = time.monotonic() - self._t0
        return self.start_s + math.floor(t / self.step_s) * self.step_s

    def motion(self) -> CameraMotion:
        return CameraMotion(self(), self.pose, np.zeros(3), np.zeros(3))


class TimeBar:
    """Grey texture with a white bar at a column set by the vehicle time it is rendered at."""

    def __init__(self, clock) -> None:
        self.clock = clock  # () -> vehicle seconds
        self.base = np.random.default_rng(0).integers(60, 110, size=(H, W, 3)).astype(np.uint8)

    @staticmethod
    def column(t: float) -> int:
        return 8 + round(t * BAR_PX_PER_S) % (W - 16)

    @staticmethod
    def distance(a: float, b: float) -> float:
        """Columns apart on the bar's wrapping track (column 8 follows column W - 9)."""
        d = abs(a - b) % (W - 16)
        return min(d, W - 16 - d)

    def __call__(self, pose: Pose, K: Intrinsics, index: int) -> np.ndarray:
        img = self.base.copy()
        x = self.column(self.clock())
        img[:, x - 3:x + 3] = 250
        return img


def port_pair() -> int:
    """A UDP port P with P + 1 free too (RTP and RTCP)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a:
            a.bind(("127.0.0.1", 0))
            p = a.getsockname()[1]
            if p >= 65534:
                continue
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
                try:
                    b.bind(("127.0.0.1", p + 1))
                except OSError:
                    continue
            return p
    raise RuntimeError("no free UDP port pair")



def bar_centre(rgb: np.ndarray) -> float:
    """The bar's centre column (it covers x - 3 .. x + 2: centre x - 0.5)."""
    cols = rgb.astype(float).mean(axis=(0, 2))
    bright = np.flatnonzero(cols > 180)
    return float(bright.mean()) + 0.5 if len(bright) else math.nan
