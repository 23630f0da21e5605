"""A kinematic fake of the drone client, shared by the Stage 1 and rephotograph tests."""

import math
from types import SimpleNamespace

import numpy as np

from rephoto import geometry as g
from rephoto.errors import LinkError

DT = 0.05  # vehicle seconds per telemetry read


class KinematicDrone:
    """Level quadrotor: body velocity follows the setpoint with a first-order lag; pitch gimbal.

    ``wind`` (NED m/s) pushes it; ``rtl_at`` (vehicle s) switches the mode to RTL; ``fail_link``
    makes every command raise LinkError.
    """

    def __init__(self, p, yaw, gimbal=0.0, lag_s=0.3, wind_ned=(0.0, 0.0, 0.0)):
        self.p = np.array(p, float)
        self.yaw, self.gimbal, self.t = float(yaw), float(gimbal), 0.0
        self.v_ned = np.zeros(3)
        self.cmd_body, self.cmd_rate = np.zeros(3), 0.0
        self.lag, self.wind = lag_s, np.array(wind_ned, float)
        self.moves: list[tuple[float, float, float]] = []
        self.hovers = self.setpoints = self.hover_attempts = 0
        self.mode, self.rtl_at, self.fail_link = "GUIDED", math.inf, False

    def _advance(self):
        want = g.frd_to_ned(self.cmd_body, self.yaw)
        self.v_ned += (want - self.v_ned) * min(1.0, DT / self.lag)
        self.p += (self.v_ned + self.wind) * DT
        self.yaw = float(g.wrap_angle(self.yaw + self.cmd_rate * DT))
        self.t += DT

    def telemetry(self):
        self._advance()
        if self.t >= self.rtl_at:
            self.mode = "RTL"
        return SimpleNamespace(time_s=self.t, position_ned=self.p.copy(), yaw=self.yaw, gimbal_pitch=self.gimbal,
                               mode=self.mode)

    def send_velocity_body(self, vx, vy, vz, yaw_rate=0.0):
        if self.fail_link:
            raise LinkError("no heartbeat from udp:127.0.0.1:14550 for 3 s (fake)")
        self.cmd_body, self.cmd_rate = np.array([vx, vy, vz]), yaw_rate
        self.setpoints += 1

    def hover(self):
        self.hover_attempts += 1
        if self.fail_link:
            raise LinkError("link down (fake)")
        self.cmd_body, self.cmd_rate = np.zeros(3), 0.0
        self.hovers += 1

    def move_body(self, dx, dy, dz, dyaw=0.0, timeout_s=30.0, tolerance_m=None):
        self.moves.append((dx, dy, dz))
        self.p += g.frd_to_ned(np.array([dx, dy, dz], float), self.yaw)
        self.v_ned[:] = 0.0

    def set_gimbal_pitch(self, pitch, wait=True, timeout_s=5.0):
        self.gimbal = float(np.clip(pitch, -math.pi / 2, math.radians(30)))

    def camera_pose(self):
        return g.camera_pose_from_vehicle(self.p, self.yaw, self.gimbal)
