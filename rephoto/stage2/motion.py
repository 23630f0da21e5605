"""How Stage 2 moves the drone: hold, wait, settle, a 6-DoF step and a rotate step.

Every wait is bounded twice: in vehicle seconds (what the step means) and in wall seconds
(``CoarseConfig.command_timeout_s``); a vehicle clock that stops raises LinkError.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.drone.limits import GuardedDrone
from rephoto.errors import LinkError
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1.calibration import DroneFrameCalibration
from rephoto.stage1.coarse import CameraSource, CoarseConfig, drone_state, hold_velocity
from rephoto.stage2.pose_control import PoseCommand, PoseControlConfig

logger = logging.getLogger(__name__)


def _inner(drone: Any) -> Any:
    return drone.inner if isinstance(drone, GuardedDrone) else drone


def reported_pose(drone: Any) -> tuple[np.ndarray, float] | None:
    """(position NED, yaw) as the drone reports them; None when either is missing."""
    tel = drone.telemetry()
    p = np.asarray(getattr(tel, "position_ned", np.full(3, math.nan)), np.float64)
    yaw = float(getattr(tel, "yaw", math.nan))
    if not (np.all(np.isfinite(p)) and math.isfinite(yaw)):
        return None
    return p, yaw


def takes_positions(drone: Any) -> bool:
    return hasattr(_inner(drone), "send_position_ned")


def compensated_goal(p_now: np.ndarray, v_now: np.ndarray, lag_s: float, d_body: np.ndarray, yaw: float) -> np.ndarray:
    """Where to go (NED, (3,)) for a step ``d_body`` (FRD, m) seen in a frame ``lag_s`` old: the step
    taken from where the drone was when the frame was captured (now minus velocity × lag), not from
    where it is now. A non-finite velocity counts as at rest."""
    v = np.asarray(v_now, np.float64)
    back = v * max(0.0, lag_s) if np.all(np.isfinite(v)) else np.zeros(3)
    return np.asarray(p_now, np.float64) - back + geometry.frd_to_ned(np.asarray(d_body, np.float64), yaw)


def position_then(drone: Any, t_frame: float, lag_s: float) -> np.ndarray | None:
    """Where the drone reported itself when a frame was taken (NED, (3,)): from its position history where
    it keeps one (``position_at``), else now minus velocity × lag; None without a reported position."""
    at = getattr(drone, "position_at", None)
    if at is not None and math.isfinite(t_frame):
        p = np.asarray(at(t_frame), np.float64)
        if np.all(np.isfinite(p)):
            return p
    here = reported_pose(drone)
    if here is None:
        return None
    v = np.asarray(getattr(drone.telemetry(), "velocity_ned", np.zeros(3)), np.float64)
    return compensated_goal(here[0], v, lag_s, np.zeros(3), here[1])


class ServoGoal:
    """The capture servo's position setpoint: where the target viewpoint is seen to be, tracked.

    Each fast look gives an estimate of the viewpoint in the drone's frame: where the drone reported itself
    when the frame was taken plus the whole error seen in it. The setpoint moves ``gain`` of the way to each
    estimate (at most ``max_step_m``), from the last setpoint, not from where the drone is now: a flight
    controller that answers small, frequent new targets slowly (ArduCopter's position loop, P = 1/s) then still
    gets there, where re-basing each step on the current position left it short.

    The viewpoint moves in the drone's frame as its position estimate wanders (a GNSS error is smooth, its
    rate bounded: ``sim.conditions``), so the estimates are tracked with a velocity (an alpha-beta filter,
    ``drift_gain``, after the first ``drift_after`` looks, at most ``max_drift_m_s``), and the setpoint leads by
    that velocity over the frame's age plus ``lead_s``, the controller's own lag.
    """

    def __init__(self, gain: float, max_step_m: float, deadband_m: float, *, drift_gain: float = 0.1,
                 drift_after: int = 3, lead_s: float = 1.0, max_drift_m_s: float = 0.05) -> None:
        self.gain, self.max_step_m, self.deadband_m = gain, max_step_m, deadband_m
        self.drift_gain, self.drift_after, self.lead_s, self.max_drift_m_s = (drift_gain, drift_after, lead_s,
                                                                              max_drift_m_s)
        self.goal: np.ndarray | None = None
        self.drift = np.zeros(3)  # the viewpoint's velocity in the drone's frame (m/s)
        self._seen: np.ndarray | None = None  # the tracked viewpoint at ``_t``
        self._t = math.nan
        self._looks = 0

    def update(self, p_then: np.ndarray, error_ned: np.ndarray, t_frame: float = math.nan,
               t_now: float = math.nan) -> np.ndarray | None:
        """The new setpoint for a look (NED, (3,)), or None when it would move less than the deadband.
        ``t_frame``, ``t_now``: the frame's capture time and now (vehicle s); without them, no drift."""
        seen = np.asarray(p_then, np.float64) + np.asarray(error_ned, np.float64)
        tracked = self._track(np.asarray(p_then, np.float64), seen, t_frame)
        ahead = (t_now - t_frame if math.isfinite(t_now - t_frame) else 0.0) + self.lead_s
        aim = tracked + self.drift * max(0.0, ahead)
        base = np.asarray(p_then, np.float64) if self.goal is None else self.goal
        step = aim - base
        n = float(np.linalg.norm(step))
        if n > self.max_step_m:
            step *= self.max_step_m / n
        if self.goal is not None and n < self.deadband_m:
            return None
        self.goal = base + step
        return self.goal

    def _track(self, p_then: np.ndarray, seen: np.ndarray, t: float) -> np.ndarray:
        """The viewpoint tracked to this look (NED, (3,)): predicted by the drift, moved ``gain`` to ``seen``."""
        dt = t - self._t
        if self._seen is None:
            predicted = p_then.copy()
        elif math.isfinite(dt) and 0.0 < dt < 2.0:
            predicted = self._seen + self.drift * dt
        else:
            predicted = self._seen
        residual = seen - predicted
        self._seen = predicted + self.gain * residual
        self._looks += 1
        if self._looks > self.drift_after and math.isfinite(dt) and 0.0 < dt < 2.0:
            self.drift = self.drift + self.drift_gain * residual / dt
            speed = float(np.linalg.norm(self.drift))
            if speed > self.max_drift_m_s:
                self.drift *= self.max_drift_m_s / speed
        if math.isfinite(t):
            self._t = t
        return self._seen


def safe_hover(drone: Any) -> bool:
    """Hover; False (logged) when even that fails, e.g. because the link is what failed."""
    try:
        drone.hover()
        return True
    except (LinkError, OSError) as e:
        logger.warning("stage 2: hover failed (%s)", e)
        return False


def hold_here(drone: Any) -> bool:
    """A position setpoint at the reported position and heading; False when the drone has none."""
    here = reported_pose(drone) if takes_positions(drone) else None
    if here is None:
        return False
    drone.send_position_ned(here[0], here[1])
    return True


def wait_vehicle(drone: Any, duration_s: float, cfg: CoarseConfig) -> None:
    """Wait ``duration_s`` vehicle seconds without sending; LinkError when the vehicle's clock stops."""
    t0 = drone.telemetry().time_s
    last_t, last_change = t0, time.monotonic()
    wall_end = last_change + cfg.command_timeout_s
    while True:
        now = drone.telemetry().time_s
        wall = time.monotonic()
        if not math.isfinite(now) or now - t0 >= duration_s or wall > wall_end:
            return
        if now != last_t:
            last_t, last_change = now, wall
        elif wall - last_change > cfg.link_timeout_s:
            raise LinkError(f"no telemetry for {wall - last_change:.1f} s while settling (link lost?)")
        if cfg.poll_wall_s > 0:
            time.sleep(cfg.poll_wall_s)


def wait_still(drone: Any, speed_m_s: float, timeout_s: float, cfg: CoarseConfig) -> bool:
    """Wait until the reported speed is below ``speed_m_s``, at most ``timeout_s`` vehicle seconds;
    True when it is (also when the drone reports no velocity: nothing to wait for)."""
    t0 = drone.telemetry().time_s
    while True:
        tel = drone.telemetry()
        v = np.asarray(getattr(tel, "velocity_ned", np.full(3, math.nan)), np.float64)
        if not np.all(np.isfinite(v)) or float(np.linalg.norm(v)) < speed_m_s:
            return True
        if not math.isfinite(tel.time_s) or tel.time_s - t0 >= timeout_s:
            return False
        wait_vehicle(drone, min(0.1, timeout_s), cfg)


def settle(drone: Any, config: Any) -> None:
    """After a step: brake and hold (a position setpoint where the drone is, else a zero velocity) for
    ``config.settle_s``, then wait until it is at rest. ``config``: a RephotoConfig."""
    if config.hold_position and hold_here(drone):
        wait_vehicle(drone, config.settle_s, config.coarse)
    else:
        drone.hover()
        hold_velocity(drone, np.zeros(3), 0.0, config.settle_s, config.coarse)
    wait_still(drone, config.still_speed_m_s, config.still_timeout_s, config.coarse)


def set_gimbal_by(drone: Any, d_pitch: float, min_rad: float) -> None:
    """Turn the gimbal by ``d_pitch`` from its reported pitch (nothing below ``min_rad``)."""
    if abs(d_pitch) <= min_rad:
        return
    tel_pitch = drone.telemetry().gimbal_pitch
    if math.isfinite(tel_pitch):
        drone.set_gimbal_pitch(tel_pitch + d_pitch, wait=False)


def move_6dof(drone: Any, cmd: PoseCommand, pcfg: PoseControlConfig, ccfg: CoarseConfig, log: Any | None,
              err: float) -> bool:
    """One all-axes step: gimbal pitch as an angle command, then the move, as a position setpoint held
    for the step (True) or a body velocity + yaw rate held (False)."""
    set_gimbal_by(drone, cmd.e_pitch, pcfg.min_pitch_rad)
    here = reported_pose(drone) if pcfg.position_steps and takes_positions(drone) else None
    if here is not None:
        p, yaw = here
        goal = p + geometry.frd_to_ned(np.asarray(cmd.d_body, np.float64), yaw)
        if log is not None:
            log.command("position_6dof", position_ned=goal.tolist(), yaw=yaw + cmd.d_yaw, hold_s=cmd.hold_s,
                        e_kpa=err, error_m=cmd.error_m, e_yaw=cmd.error_yaw, e_pitch=cmd.e_pitch)
        drone.send_position_ned(goal, float(geometry.wrap_angle(yaw + cmd.d_yaw)))
        wait_vehicle(drone, cmd.hold_s, ccfg)
        return True
    if log is not None:
        log.command("velocity_body_6dof", v_body=np.asarray(cmd.v_body).tolist(), yaw_rate=cmd.yaw_rate,
                    hold_s=cmd.hold_s, e_kpa=err, error_m=cmd.error_m, e_yaw=cmd.error_yaw, e_pitch=cmd.e_pitch)
    hold_velocity(drone, np.asarray(cmd.v_body, np.float64), cmd.yaw_rate, cmd.hold_s, ccfg)
    return False


def rotate_step(drone: Any, camera_source: CameraSource, localizer: Any, calibration: DroneFrameCalibration,
                target_state: dict[str, float], K: Intrinsics | None, config: Any) -> tuple[Pose, dict]:
    """Localize, then turn yaw (yaw-rate hold) and gimbal pitch towards the target; no translation.

    Raises LocalizationFailed when the frame does not localize. Returns (pose, command record).
    ``config``: a RephotoConfig (yaw_gain, rotate_s, max_yaw_rate, coarse).
    """
    loc = localizer.localize(camera_source(), K)
    state = drone_state(calibration, loc.pose)
    e_yaw = float(geometry.wrap_angle(target_state["yaw"] - state["yaw"]))
    e_pitch = float(geometry.wrap_angle(target_state["pitch"] - state["pitch"]))
    rate = float(np.clip(config.yaw_gain * e_yaw / config.rotate_s, -config.max_yaw_rate, config.max_yaw_rate))
    tel_pitch = drone.telemetry().gimbal_pitch
    base = tel_pitch if math.isfinite(tel_pitch) else state["pitch"]
    if abs(e_pitch) > 1e-4:
        drone.set_gimbal_pitch(base + e_pitch, wait=False)
    if abs(rate) > 1e-6:
        hold_velocity(drone, np.zeros(3), rate, config.rotate_s, config.coarse)
    drone.hover()
    return loc.pose, {"yaw_rate": rate, "hold_s": config.rotate_s, "e_yaw": e_yaw, "e_pitch": e_pitch,
                      "gimbal_pitch": base + e_pitch}
