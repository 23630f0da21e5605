"""Stage 1 coarse flight: localize, PID in the drone frame, MAVLink velocity setpoints, repeat.

Each iteration: take a frame (``camera_source()``), localize it in the map, express the current and
the target camera in the calibrated drone frame (paper Eq. 2; ``DroneFrameCalibration``), run the
x/y/z/yaw PIDs (``pid.PoseController``) and hold the resulting body-velocity / yaw-rate setpoint for
``step_s`` of vehicle time, then hover for the next look. The gimbal pitch is an angle command: it is
set to the reported pitch plus the measured pitch error. The loop ends when every axis is within its
tolerance, or when the iteration / time budget runs out, or after ``max_failures`` localization
failures in a row, or when the vehicle leaves its flight mode (a failsafe, the pilot). On a failure
it hovers and nudges to a slightly different view (back, up, left, right, down in turn) before looking
again.

The drone frame is the calibration's: metres along the original shot's (forward, right, down) after
``ruf_to_frd``; the PID works there and its velocity is turned into the current body frame by the
yaw measured from the image. Nothing here reads the simulator's ground truth.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import LinkError, LocalizationFailed, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1.calibration import DroneFrameCalibration, ruf_to_frd
from rephoto.stage1.pid import PIDConfig, PoseController, PoseControllerConfig

logger = logging.getLogger(__name__)

CameraSource = Callable[[], np.ndarray]  # () -> uint8 RGB H×W×3


def _default_controller() -> PoseControllerConfig:
    return PoseControllerConfig(
        xyz=PIDConfig(kp=0.6, ki=0.05, kd=0.05, output_limit=1.0, derivative_tau=0.0),
        yaw=PIDConfig(kp=0.6, ki=0.0, kd=0.0, output_limit=0.5, derivative_tau=0.0, angular=True),
        tol_xyz_m=0.10,
        tol_angle=math.radians(1.5),
        control_pitch=False,
    )


@dataclass(frozen=True, kw_only=True)
class CoarseConfig:
    """Gains, tolerances and budgets of the coarse flight. Times in vehicle seconds unless ``_wall``."""

    controller: PoseControllerConfig = field(default_factory=_default_controller)
    step_s: float = 1.0  # how long each velocity setpoint acts before the next look
    resend_s: float = 0.2  # setpoints re-sent this often while held (vehicle time)
    settle_s: float = 0.3  # hover this long before taking the frame
    max_iterations: int = 40
    budget_wall_s: float = 300.0
    max_failures: int = 5  # localization failures in a row before giving up
    nudge_m: float = 0.3
    control_gimbal: bool = True
    min_confidence: float = 0.0
    command_timeout_s: float = 30.0  # wall-clock bound on one hold / nudge
    poll_wall_s: float = 0.01  # wall-clock sleep between telemetry reads while holding a setpoint
    link_timeout_s: float = 3.0  # wall seconds without new telemetry while holding a setpoint: link lost

    def __post_init__(self) -> None:
        check_fields(self, {"step_s": self.step_s > 0, "resend_s": self.resend_s > 0, "settle_s": self.settle_s >= 0,
                            "link_timeout_s": self.link_timeout_s > 0, "max_iterations": self.max_iterations >= 1,
                            "max_failures": self.max_failures >= 1})


@dataclass(frozen=True)
class CoarseResult:
    """How the coarse flight ended.

    ``final_pose``: the last localized pose (map frame) or None; ``error_m`` / ``error_yaw`` /
    ``error_pitch``: the last measured errors to the target in the drone frame (NaN if never localized);
    ``history``: one dict per iteration.
    """

    success: bool
    reason: str
    iterations: int
    final_pose: Pose | None
    error_m: float
    error_yaw: float
    error_pitch: float
    history: list[dict[str, Any]]
    elapsed_s: float


_NUDGES_FRD = ((-1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, -1.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def drone_state(calibration: DroneFrameCalibration, pose: Pose) -> dict[str, float]:
    """A map pose as controller state: x forward, y right, z down (m, drone frame), yaw, pitch (rad)."""
    centre_ruf, yaw, pitch = calibration.camera_in_drone_frame(pose)
    x, y, z = ruf_to_frd(centre_ruf)
    return {"x": float(x), "y": float(y), "z": float(z), "yaw": float(yaw), "pitch": float(pitch)}


def body_velocity(v_frame: np.ndarray, yaw: float) -> np.ndarray:
    """A velocity (3,) in the drone frame (forward, right, down) into the current body FRD, given the
    body's yaw in that frame."""
    return geometry.rot_z(yaw).T @ np.asarray(v_frame, dtype=np.float64)


def still_source(drone: Any, timeout_s: float = 30.0, attempts: int = 2) -> CameraSource:
    """A camera source that captures a still (MAVLink) and downloads it. A still that arrives corrupt or
    fails to download is taken again, ``attempts`` times in all (a photo, not a motion: safe to repeat)."""
    from rephoto.drone.camera import fetch_still
    from rephoto.errors import CameraError

    def once() -> np.ndarray:
        return fetch_still(drone.capture_still(timeout_s=timeout_s), timeout_s=timeout_s)

    def take() -> np.ndarray:
        for _ in range(attempts - 1):
            try:
                return once()
            except CameraError as e:
                logger.warning("still failed (%s); taking another", e)
        return once()

    return take


def stream_source(stream: Any, timeout_s: float = 10.0) -> CameraSource:
    """A camera source reading the next MJPEG frame newer than the request (``drone.camera.MjpegStream``)."""

    def take() -> np.ndarray:
        frame, _ = stream.read(timeout_s=timeout_s, newer_than=time.monotonic())
        return frame

    return take


def hold_velocity(drone: Any, v_body: np.ndarray, yaw_rate: float, duration_s: float, config: CoarseConfig) -> None:
    """Send a body velocity / yaw rate for ``duration_s`` vehicle seconds (bounded in wall time).

    Raises LinkError when the vehicle's clock stops advancing for ``link_timeout_s`` wall seconds
    (the link dropped or the vehicle stopped sending): the caller hovers and gives up.
    """
    t0 = drone.telemetry().time_s
    wall_end = time.monotonic() + config.command_timeout_s
    next_send = -math.inf
    last_t, last_change = t0, time.monotonic()
    while True:
        now = drone.telemetry().time_s
        if not math.isfinite(now) or now - t0 >= duration_s:
            return
        wall = time.monotonic()
        if now != last_t:
            last_t, last_change = now, wall
        elif wall - last_change > config.link_timeout_s:
            raise LinkError(f"no telemetry for {wall - last_change:.1f} s while holding a setpoint (link lost?)")
        if now >= next_send:
            drone.send_velocity_body(float(v_body[0]), float(v_body[1]), float(v_body[2]), float(yaw_rate))
            next_send = now + config.resend_s
        if time.monotonic() > wall_end:
            logger.warning("coarse: setpoint hold ran past %.0f s wall clock", config.command_timeout_s)
            return
        if config.poll_wall_s > 0:
            time.sleep(config.poll_wall_s)


def _nudge(drone: Any, k: int, config: CoarseConfig) -> None:
    """After a failed look: move to the ``k``-th slightly different view (back, up, left, right, down)."""
    d = np.array(_NUDGES_FRD[k % len(_NUDGES_FRD)]) * config.nudge_m
    try:
        drone.move_body(float(d[0]), float(d[1]), float(d[2]), timeout_s=config.command_timeout_s)
    except LinkError as le:
        logger.warning("coarse: nudge failed (%s)", le)


def _step_toward(drone: Any, ctrl: PoseController, target: dict[str, float], state: dict[str, float],
                 e_pitch: float, err: tuple[float, float, float], rec: dict[str, Any], prev_time: float | None,
                 config: CoarseConfig) -> float:
    """One PID step: the gimbal pitch where it is off, the velocity setpoint held for ``step_s``, then
    hover and settle. Records the command in ``rec``; returns the vehicle time the step was taken at."""
    now = drone.telemetry().time_s
    dt = config.step_s if prev_time is None or not now > prev_time else now - prev_time
    cmd = ctrl.step(target, state, dt)
    v_body = body_velocity(np.array([cmd["x"], cmd["y"], cmd["z"]]), state["yaw"])
    rec["command"] = {"v_body": v_body.tolist(), "yaw_rate": cmd["yaw"]}
    if config.control_gimbal and err[2] > config.controller.tol_angle / 2:
        tel_pitch = drone.telemetry().gimbal_pitch
        base = tel_pitch if math.isfinite(tel_pitch) else state["pitch"]
        drone.set_gimbal_pitch(base + e_pitch, wait=False)
    hold_velocity(drone, v_body, cmd["yaw"], config.step_s, config)
    drone.hover()
    hold_velocity(drone, np.zeros(3), 0.0, config.settle_s, config)
    return now


def fly_coarse(
    drone: Any,
    camera_source: CameraSource,
    localizer: Any,
    calibration: DroneFrameCalibration,
    target_pose: Pose,
    K: Intrinsics | None,
    config: CoarseConfig | None = None,
) -> CoarseResult:
    """Fly from wherever the drone is to ``target_pose`` (world→camera in the map frame).

    ``drone``: a connected ``drone.client.Drone`` in GUIDED, airborne (or anything with its
    ``telemetry``, ``send_velocity_body``, ``hover``, ``move_body``, ``set_gimbal_pitch``);
    ``localizer``: has ``localize(rgb, K) -> LocalizationResult`` raising LocalizationFailed.
    """
    config = config or CoarseConfig()
    ctrl = PoseController(replace(config.controller, control_pitch=False))
    target = drone_state(calibration, target_pose)
    tol_m, tol_a = config.controller.tol_xyz_m, config.controller.tol_angle
    t_wall = time.monotonic()
    history: list[dict[str, Any]] = []
    failures, nudge_k = 0, 0
    last_pose: Pose | None = None
    err = (math.nan, math.nan, math.nan)
    prev_time: float | None = None
    start_mode = getattr(drone.telemetry(), "mode", None)

    def result(success: bool, reason: str, iterations: int) -> CoarseResult:
        try:
            drone.hover()
        except LinkError as e:
            logger.warning("coarse: hover at the end failed (%s)", e)
        logger.info("coarse flight: %s after %d iterations (%s)", "done" if success else "gave up", iterations, reason)
        return CoarseResult(success, reason, iterations, last_pose, *err, history, time.monotonic() - t_wall)

    for it in range(1, config.max_iterations + 1):
        if time.monotonic() - t_wall > config.budget_wall_s:
            return result(False, f"time budget of {config.budget_wall_s:g} s spent", it - 1)
        mode = getattr(drone.telemetry(), "mode", None)
        if mode != start_mode:  # a failsafe or the pilot took over: never fight it
            return result(False, f"vehicle left {start_mode} (now {mode})", it - 1)
        rgb = camera_source()
        try:
            loc = localizer.localize(rgb, K)
            if loc.confidence < config.min_confidence:
                raise LocalizationFailed(f"confidence {loc.confidence:.2f} < {config.min_confidence}")
        except LocalizationFailed as e:
            failures += 1
            history.append({"iteration": it, "localized": False, "error": str(e)})
            logger.info("coarse: localization failed (%d in a row): %s", failures, e)
            drone.hover()
            if failures >= config.max_failures:
                return result(False, f"localization failed {failures} times in a row: {e}", it)
            _nudge(drone, nudge_k, config)
            nudge_k += 1
            prev_time = None
            ctrl.reset()
            continue
        failures = 0
        last_pose = loc.pose
        state = drone_state(calibration, loc.pose)
        e = ctrl.errors(target, state)
        e_pitch = float(geometry.wrap_angle(target["pitch"] - state["pitch"]))
        err = (math.sqrt(e["x"] ** 2 + e["y"] ** 2 + e["z"] ** 2), abs(e["yaw"]), abs(e_pitch))
        rec = {"iteration": it, "localized": True, "state": state, "error_m": err[0], "error_yaw": err[1],
               "error_pitch": err[2], "inliers": loc.num_inliers}
        history.append(rec)
        pitch_ok = (not config.control_gimbal) or err[2] <= tol_a
        if err[0] <= tol_m and err[1] <= tol_a and pitch_ok:
            return result(True, f"within tolerance ({err[0] * 100:.1f} cm, {math.degrees(err[1]):.2f}°)", it)
        prev_time = _step_toward(drone, ctrl, target, state, e_pitch, err, rec, prev_time, config)
    return result(False, f"iteration budget of {config.max_iterations} spent (last error {err[0] * 100:.1f} cm, "
                         f"{math.degrees(err[1]):.2f}°)", config.max_iterations)
