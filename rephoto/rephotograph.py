"""One target end to end: Stage 1 coarse flight, Stage 2 fine alignment, capture -> RephotoResult.

``rephotograph(drone, camera_source, localizer, calibration, target, K, config)``:

1. **Stage 1** (``stage1.coarse.fly_coarse``): localize + PID towards ``target.pose`` (map frame).
   It gives up (and so does this) only when it never localized or the vehicle left its mode; an
   unfinished coarse flight that did localize still hands over to Stage 2.
2. **Stage 2** loop, at most ``max_iterations`` and ``budget_wall_s``: take a frame, align it with the
   target photo (``stage2.align.align_images``: dense flow -> key flow N×4 -> E_kpa), and ask the
   controller, ``config.controller`` ("auto", the default: 6dof when ``K`` and the map points are
   there, else interleaved):

   **"interleaved"** (the paper's, ``stage2.interleaved.decide``):
   - ``translate``: hold ``velocity_frd`` in the body frame for ``interleaved.step_s`` vehicle seconds,
     then settle ``settle_s`` (a position hold at the reported position when ``hold_position`` and
     the drone takes position setpoints, else a zero-velocity hover), then wait until the drone is at
     rest (``still_speed_m_s``, at most ``still_timeout_s``) so that looks and the still see it still;
   - ``rotate``: localize, and correct yaw (a yaw-rate hold) and gimbal pitch only (no translation);
   - ``done``: that look is the final image (``look_is_final``), or a fresh still is captured;

   **"6dof"** (``stage2.pose_control``): the dense flow carries the map points seen in the target
   view into the current frame, PnP gives the current camera's map pose, and x, y, z, yaw and gimbal
   pitch are commanded at once (metres from the drone-frame calibration): one position setpoint
   (reported position + the step, heading + the yaw step) held ``pose_control.step_s``, or a body
   velocity + yaw rate when the drone takes no position setpoints. Done below θ once the estimated
   error is within tolerance, E_kpa is below ``fine_frac``·θ, or E_kpa stops improving for
   ``patience`` looks.
   A look whose PnP fails falls back on the interleaved decision for that look.

   Both:
   - no new best E_kpa in ``stall_iterations`` translate looks (the sideways slide a yaw offset causes,
     paper Fig. 11): a rotate step instead; after ``max_stalls`` of those, "stuck";
   - ``stuck``, too many looks without key flow, localization lost, E_kpa growing far past its best
     (wind pushing the drone off), a LinkError / CameraError, the vehicle leaving its flight mode, or
     a spent budget: hover and return ``success=False`` with the reason.
3. The final image: the look that stopped the loop (``look_is_final``, looks being stills), or a fresh
   still aligned once more: ``final_key_flow`` and ``e_kpa_final``.

**Zoom (paper Fig. 8).** When the target photo was taken with other intrinsics (``TargetSpec.K``)
than the drone camera's ``K``, every frame is resampled onto the target's intrinsics (a pure-intrinsics
homography ``K_target·K⁻¹``; the pose is unchanged) before it is aligned, and the controller works
with ``TargetSpec.K``; the final image is that resampled still. Localization keeps the raw frame.

**Safety.** Unless ``config.safety`` is None, the drone is wrapped in ``drone.safety.GuardedDrone``
for both stages: speeds above the cap are scaled down, and with a fence box every velocity that
would leave it is stopped and every position target clipped. ``RephotoResult.safety_clamps`` counts
what was limited.

Nothing here reads the simulator's truth channel: only telemetry, camera frames and the map.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.drone.safety import GuardedDrone, SafetyLimits
from rephoto.errors import CameraError, ConfigError, LinkError, LocalizationFailed, RephotoError
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1.calibration import DroneFrameCalibration
from rephoto.stage1.coarse import CameraSource, CoarseConfig, CoarseResult, drone_state, fly_coarse, hold_velocity
from rephoto.stage2.interleaved import Decision, InterleavedConfig, decide
from rephoto.stage2.pose_control import (
    PoseControlConfig,
    TargetStructure,
    correspondences,
    estimate_pose,
    pose_command,
    target_structure,
)

logger = logging.getLogger(__name__)

# (target_rgb, current_rgb) -> anything with ``keyflow`` (N×4) and ``e_kpa`` (px, NaN when none);
# the 6-DoF controller also reads ``flow`` / ``flow_bw`` (H×W×2) when present
Aligner = Callable[[np.ndarray, np.ndarray], Any]
# "auto" (the default): 6dof when the intrinsics and map points are there, else interleaved. 6dof won
# ``rephoto bench rephoto`` (indoor: 2.7 cm / 0.01° against 5.6 cm / 0.39° for the interleaved).
CONTROLLERS = ("auto", "interleaved", "6dof")


@dataclass(frozen=True)
class RephotoConfig:
    """Budgets and parts of one rephotograph. Times in vehicle seconds unless ``_wall``."""

    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    interleaved: InterleavedConfig = field(default_factory=InterleavedConfig)
    controller: str = "auto"  # interleaved (the paper's) | 6dof (PnP on the key flow, all axes) | auto
    pose_control: PoseControlConfig = field(default_factory=PoseControlConfig)
    safety: SafetyLimits | None = field(default_factory=SafetyLimits)  # None: no client-side limits
    method: str = "dis"  # alignment: kadfp | dis | sift ("kadfp" needs ``checkpoint``)
    checkpoint: str | Path | None = None
    max_iterations: int = 60  # Stage 2 control steps
    budget_wall_s: float = 600.0  # both stages together
    settle_s: float = 0.5  # hover after each step before the next look
    # then wait (at most still_timeout_s more) until the reported speed is below still_speed_m_s, so a
    # look, its PnP pose and the final still all see a drone at rest rather than one still braking
    still_speed_m_s: float = 0.02
    still_timeout_s: float = 2.0
    rotation_check: bool = True  # pass K to decide(): rotate at once when a pure rotation explains the flow
    yaw_gain: float = 0.8  # fraction of the measured yaw error turned per rotate step
    max_yaw_rate: float = 0.3  # rad/s
    rotate_s: float = 1.0  # how long a yaw-rate correction is held
    max_no_flow: int = 3  # looks in a row with too few key flows before giving up
    max_loc_failures: int = 3  # rotate-step localization failures in a row before giving up
    max_rotations_in_row: int = 6  # rotate steps in a row without a translate before "stuck"
    drift_factor: float = 3.0  # E_kpa above this × its best so far (and drift_min_px) -> pushed off
    drift_min_px: float = 40.0
    # no new best E_kpa (by stall_gain) in this many looks: run a rotate step (localize + yaw/pitch);
    # after max_stalls of those, "stuck"
    stall_iterations: int = 8
    stall_gain: float = 0.05
    max_stalls: int = 3
    capture_timeout_s: float = 30.0
    # looks are stills (the default camera source): the look that meets the stop rule is the final photo,
    # so no drift comes between the judged view and the archived one. False: capture a fresh still
    # (``capture``) when the loop stops, e.g. when looks come from a video stream; that photo is judged
    # too, and when its own E_kpa is not below θ the loop goes on, at most ``max_recaptures`` times
    look_is_final: bool = True
    max_recaptures: int = 2
    max_pnp_failures: int = 5  # 6dof: looks in a row without a PnP pose before giving up
    # Stage 2 settles with a position setpoint at the reported position (brake and hold there) instead of
    # a zero velocity, which lets turbulence and the velocity loop's integrator walk the vehicle off by
    # centimetres during the look, the alignment and the capture
    hold_position: bool = True

    def __post_init__(self) -> None:
        checks = {
            "max_iterations": self.max_iterations >= 1,
            "budget_wall_s": self.budget_wall_s > 0,
            "settle_s": self.settle_s >= 0,
            "still_speed_m_s": self.still_speed_m_s > 0,
            "still_timeout_s": self.still_timeout_s >= 0,
            "yaw_gain": 0 < self.yaw_gain <= 1.5,
            "max_yaw_rate": self.max_yaw_rate > 0,
            "rotate_s": self.rotate_s > 0,
            "max_no_flow": self.max_no_flow >= 1,
            "max_loc_failures": self.max_loc_failures >= 1,
            "max_rotations_in_row": self.max_rotations_in_row >= 1,
            "drift_factor": self.drift_factor > 1,
            "drift_min_px": self.drift_min_px >= 0,
            "stall_iterations": self.stall_iterations >= 2,
            "stall_gain": 0 <= self.stall_gain < 1,
            "max_stalls": self.max_stalls >= 1,
            "max_recaptures": self.max_recaptures >= 0,
            "max_pnp_failures": self.max_pnp_failures >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"RephotoConfig.{name} is out of range: {getattr(self, name)!r}")
        if self.method not in ("kadfp", "dis", "sift"):
            raise ConfigError(f"RephotoConfig.method: unknown alignment method {self.method!r} (kadfp|dis|sift)")
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"RephotoConfig.controller: unknown controller {self.controller!r} "
                              f"({'|'.join(CONTROLLERS)})")


@dataclass(frozen=True)
class TargetSpec:
    """One target: its photo (uint8 RGB H×W×3), its registered map pose (world→camera) and its θ (px).

    ``K``: the intrinsics the photo was taken with, when they may differ from the drone camera's
    (another focal length: frames are resampled onto these); None: the drone camera's.
    """

    id: str
    image: np.ndarray
    pose: Pose
    theta_px: float | None = None  # None: the interleaved config's θ
    K: Intrinsics | None = None


@dataclass(frozen=True)
class RephotoResult:
    """How one target went.

    ``final_key_flow`` N×4 (target -> final image); ``e_kpa_history[i]`` the E_kpa of Stage 2 look i
    (look 0 right after Stage 1, NaN where there was no key flow); ``decisions[i]`` its kind (or
    "no_flow"); ``poses``: (label, map pose) of every localization (Stage 1's last, rotate steps);
    ``flight_s``: vehicle seconds (telemetry) from start to end; ``compute_s_per_iter``: alignment +
    decision seconds per look; ``timings``: wall seconds of stage1, stage2, total; ``controller`` and
    ``method``: what ran; ``safety_clamps``: setpoints the safety limits changed, by kind.
    """

    target_id: str
    success: bool
    reason: str
    target_image: np.ndarray
    final_image: np.ndarray | None
    final_key_flow: np.ndarray
    e_kpa_stage1: float
    e_kpa_final: float
    e_kpa_history: list[float]
    decisions: list[str]
    poses: list[tuple[str, Pose]]
    iterations: int
    flight_s: float
    compute_s_per_iter: list[float]
    timings: dict[str, float]
    coarse: CoarseResult | None = None
    controller: str = "interleaved"
    method: str = ""
    safety_clamps: dict[str, int] = field(default_factory=dict)


def make_aligner(config: RephotoConfig) -> Aligner:
    """``align_images`` with the configured flow method (built once; fails fast on a bad checkpoint)
    and the target's features cached across looks."""
    from rephoto.stage2.align import TargetFeatureCache, align_images
    from rephoto.stage2.methods import make_method

    method = make_method(config.method, config.checkpoint)
    target_features = TargetFeatureCache(method.keyflow)  # the target's SIFT, once per target

    def align(target_rgb: np.ndarray, current_rgb: np.ndarray) -> Any:
        return align_images(target_rgb, current_rgb, method, target_features=target_features(target_rgb))

    return align


def _vehicle_time(drone: Any) -> float:
    try:
        t = float(drone.telemetry().time_s)
    except LinkError:
        return math.nan
    return t


def _safe_hover(drone: Any) -> bool:
    try:
        drone.hover()
        return True
    except (LinkError, OSError) as e:  # the link may be the thing that failed
        logger.warning("rephotograph: hover failed (%s)", e)
        return False


def _rotate_step(drone: Any, camera_source: CameraSource, localizer: Any, calibration: DroneFrameCalibration,
                 target_state: dict[str, float], K: Intrinsics | None, config: RephotoConfig) -> tuple[Pose, dict]:
    """Localize, then turn yaw (yaw-rate hold) and gimbal pitch towards the target; no translation.

    Raises LocalizationFailed when the frame does not localize. Returns (pose, command record).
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


def rephotograph(
    drone: Any,
    camera_source: CameraSource,
    localizer: Any,
    calibration: DroneFrameCalibration,
    target: TargetSpec,
    K: Intrinsics | None,
    config: RephotoConfig | None = None,
    log: Any | None = None,
    *,
    capture: CameraSource | None = None,
    aligner: Aligner | None = None,
    map_points: np.ndarray | None = None,
    on_stage1: Callable[[CoarseResult], None] | None = None,
) -> RephotoResult:
    """Rephotograph one target: Stage 1, Stage 2, capture. Never raises for flight failures.

    ``drone``: a connected, airborne ``drone.client.Drone`` in GUIDED (or a fake with the same
    methods); ``camera_source()`` -> uint8 RGB H×W×3 (``coarse.still_source`` / ``stream_source``);
    ``localizer.localize(rgb, K)`` -> LocalizationResult or LocalizationFailed; ``K``: the camera
    intrinsics (also turns on the controller's rotation check); ``log``: a FlightLog or None;
    ``capture``: takes the final photo (default: a still over MAVLink); ``aligner``: (target, current)
    -> KeyFlowResult (default: ``align_images`` with ``config.method``); ``map_points`` N×3: the map's
    3D points for the 6-DoF controller (default: ``localizer.points``); ``on_stage1``: called with the
    coarse result at the Stage 1 -> Stage 2 handover (benchmarks score that point).
    Bad configuration (unknown method, missing checkpoint, 6dof without K or map points) raises
    before anything flies.
    """
    config = config or RephotoConfig()
    icfg = config.interleaved if target.theta_px is None else replace(config.interleaved, theta_px=target.theta_px)
    pcfg = config.pose_control
    K_eff = target.K if (target.K is not None and K is not None) else K  # the grid the key flow lives on
    points = map_points if map_points is not None else getattr(localizer, "points", None)
    controller = config.controller
    if controller == "auto":
        controller = "6dof" if K_eff is not None and points is not None else "interleaved"
    six = controller == "6dof"
    structure: TargetStructure | None = None
    if six:
        if K_eff is None or points is None:
            raise ConfigError("controller 6dof needs the camera intrinsics and the map points (map_points= or "
                              "localizer.points)")
        structure = target_structure(points, target.pose, K_eff, pcfg)
        logger.info("rephotograph %s: %d map points behind the target view", target.id, len(structure))
    resample = _resampler(K, target.K)
    align = aligner or make_aligner(config)
    if config.safety is not None and not isinstance(drone, GuardedDrone):
        drone = GuardedDrone(drone, config.safety)
    raw_capture = capture or _still(drone, config.capture_timeout_s)

    def look() -> np.ndarray:
        return resample(camera_source())

    t_wall0 = time.monotonic()
    deadline = t_wall0 + config.budget_wall_s
    t_veh0 = _vehicle_time(drone)
    history: list[float] = []
    decisions: list[str] = []
    poses: list[tuple[str, Pose]] = []
    compute: list[float] = []
    timings: dict[str, float] = {}
    final_image: np.ndarray | None = None
    final_kf = np.zeros((0, 4), np.float32)
    e_final = math.nan
    coarse_res: CoarseResult | None = None
    it = 0

    def _log_msg(msg: str, level: str = "info") -> None:
        if log is not None:
            log.log(msg, level=level, name="rephotograph")

    def finish(success: bool, reason: str) -> RephotoResult:
        if not success:
            _safe_hover(drone)
        timings.setdefault("stage1_s", time.monotonic() - t_wall0)
        timings["total_s"] = time.monotonic() - t_wall0
        timings["stage2_s"] = timings["total_s"] - timings["stage1_s"]
        t1 = _vehicle_time(drone)
        flight = t1 - t_veh0 if math.isfinite(t1) and math.isfinite(t_veh0) else math.nan
        level = "info" if success else "warning"
        logger.log(logging.INFO if success else logging.WARNING, "rephotograph %s: %s after %d iterations (%s)",
                   target.id, "done" if success else "failed", it, reason)
        _log_msg(f"{target.id}: {'success' if success else 'failed'}: {reason}", level)
        clamps = dict(drone.clamps) if isinstance(drone, GuardedDrone) else {}
        return RephotoResult(
            target_id=target.id, success=success, reason=reason, target_image=target.image,
            final_image=final_image, final_key_flow=final_kf, e_kpa_stage1=history[0] if history else math.nan,
            e_kpa_final=e_final, e_kpa_history=list(history), decisions=list(decisions), poses=list(poses),
            iterations=it, flight_s=flight, compute_s_per_iter=list(compute), timings=dict(timings),
            coarse=coarse_res, controller=controller, method=config.method, safety_clamps=clamps,
        )

    def settle() -> None:
        if config.hold_position and _hold_here(drone):
            _wait_vehicle(drone, config.settle_s, config.coarse)
        else:
            drone.hover()
            hold_velocity(drone, np.zeros(3), 0.0, config.settle_s, config.coarse)
        _wait_still(drone, config)

    try:
        # ---- Stage 1 ----
        ccfg = replace(config.coarse, budget_wall_s=min(config.coarse.budget_wall_s, config.budget_wall_s))
        coarse_res = fly_coarse(drone, camera_source, localizer, calibration, target.pose, K, ccfg)
        timings["stage1_s"] = time.monotonic() - t_wall0
        if on_stage1 is not None:
            on_stage1(coarse_res)
        if coarse_res.final_pose is not None:
            poses.append(("stage1", coarse_res.final_pose))
            if log is not None:
                log.pose(coarse_res.final_pose)
        _log_msg(f"{target.id}: Stage 1 {coarse_res.reason}")
        if time.monotonic() > deadline:
            return finish(False, f"time budget of {config.budget_wall_s:g} s spent in Stage 1 ({coarse_res.reason})")
        if coarse_res.final_pose is None:
            return finish(False, f"localization lost in Stage 1: {coarse_res.reason}")
        if "left" in coarse_res.reason and not coarse_res.success:
            return finish(False, f"Stage 1: {coarse_res.reason}")
        target_state = drone_state(calibration, target.pose)
        start_mode = getattr(drone.telemetry(), "mode", None)

        # ---- Stage 2 ----
        no_flow = loc_fail = rot_row = stalls = pnp_fail = recaptures = 0
        prev_kind: str | None = None
        best = math.inf
        best_at = 0  # the look that set the best E_kpa (or the last stall)
        while True:
            if it >= config.max_iterations:
                return finish(False, f"iteration budget of {config.max_iterations} spent "
                                     f"(E_kpa {_last(history):.2f} px, θ {icfg.theta:g})")
            if time.monotonic() > deadline:
                return finish(False, f"time budget of {config.budget_wall_s:g} s spent "
                                     f"(E_kpa {_last(history):.2f} px, θ {icfg.theta:g})")
            mode = getattr(drone.telemetry(), "mode", None)
            if mode != start_mode:
                return finish(False, f"vehicle left {start_mode} (now {mode})")
            frame = look()
            t0 = time.perf_counter()
            res = _align_safely(align, target.image, frame)
            kf = np.asarray(res.keyflow, np.float64).reshape(-1, 4) if res is not None else np.zeros((0, 4))
            err = float(res.e_kpa) if res is not None and len(kf) else math.nan
            history.append(err)
            if log is not None:
                log.image_rgb(frame)
                if math.isfinite(err):
                    log.e_kpa(err, it, "stage2")
            if len(kf) < icfg.min_points:
                compute.append(time.perf_counter() - t0)
                decisions.append("no_flow")
                no_flow += 1
                it += 1
                logger.info("rephotograph %s: look %d has %d key flows (%d in a row)", target.id, it, len(kf), no_flow)
                if no_flow >= config.max_no_flow:
                    return finish(False, f"no key flow: {len(kf)} key flows in {no_flow} looks in a row "
                                         "(occlusion or darkness?)")
                settle()
                continue
            no_flow = 0
            improved = err < best * (1.0 - config.stall_gain)
            d: Decision | None = None
            cmd = None
            if six:
                assert structure is not None and K_eff is not None
                try:
                    uv, X = correspondences(structure, res, pcfg)
                    est = estimate_pose(uv, X, K_eff, target.pose, pcfg, seed=it)
                    cmd = pose_command(calibration, target.pose, est.pose, pcfg)
                    if cmd.error_m > pcfg.max_step_m:
                        raise LocalizationFailed(f"6-DoF: implausible step of {cmd.error_m:.2f} m")
                    pnp_fail = 0
                    poses.append((f"pnp@{it + 1}", est.pose))
                    stalled = not improved and it + 1 - best_at >= pcfg.patience  # no longer improving
                    if err < icfg.theta and (err < pcfg.fine_frac * icfg.theta or cmd.converged(pcfg) or stalled):
                        d = Decision("done", err, icfg.theta, reason=f"E_kpa {err:.2f} < θ {icfg.theta:g}, "
                                     f"6-DoF error {cmd.error_m * 100:.1f} cm {math.degrees(cmd.error_yaw):.2f}°")
                    else:
                        why = (f"6-DoF: {cmd.error_m * 100:.1f} cm, yaw {math.degrees(cmd.error_yaw):.2f}°, "
                               f"pitch {math.degrees(cmd.e_pitch):.2f}° ({est.n_inliers}/{est.n_correspondences} in)")
                        d = Decision("move", err, icfg.theta, velocity_frd=cmd.v_body, reason=why)
                except LocalizationFailed as e:
                    pnp_fail += 1
                    cmd = None
                    logger.info("rephotograph %s: %s (%d in a row); interleaved step instead", target.id, e, pnp_fail)
                    if pnp_fail >= config.max_pnp_failures:
                        compute.append(time.perf_counter() - t0)
                        decisions.append("no_pose")
                        it += 1
                        return finish(False, f"6-DoF pose lost: {pnp_fail} looks in a row without a PnP pose ({e})")
            if d is None:
                gp = getattr(drone.telemetry(), "gimbal_pitch", 0.0)
                gp = gp if math.isfinite(gp) else 0.0
                use_K = K_eff if config.rotation_check else None
                d = decide(kf, icfg, K=use_K, center=None if use_K is not None else _center(K_eff, frame),
                           gimbal_pitch=gp, prev_kind=prev_kind)
            compute.append(time.perf_counter() - t0)
            decisions.append(d.kind)
            it += 1
            if improved:
                best_at = it
            best = min(best, err)
            logger.info("rephotograph %s: look %d E_kpa %.2f px -> %s (%s)", target.id, it, err, d.kind, d.reason)
            if d.kind in ("translate", "move") and it - best_at >= config.stall_iterations:
                stalls += 1
                best_at = it
                if stalls > config.max_stalls:
                    return finish(False, f"stuck: E_kpa stays at {err:.2f} px (best {best:.2f}, θ {icfg.theta:g}) "
                                         f"after {config.max_stalls} rotation corrections")
                logger.info("rephotograph %s: no progress in %d looks: a rotation correction instead", target.id,
                            config.stall_iterations)
                d = replace(d, kind="rotate", reason=f"no progress in {config.stall_iterations} looks")
                decisions[-1] = "rotate"
            if d.kind == "done" and config.look_is_final:
                final_image, final_kf, e_final = frame, kf.astype(np.float32), err
                if log is not None:
                    log.e_kpa(e_final, it, "final")
                return finish(True, d.reason)
            if d.kind == "done":
                _wait_still(drone, config)
                final_image = resample(raw_capture())
                if log is not None:
                    log.image_rgb(final_image)
                fres = _align_safely(align, target.image, final_image)
                if fres is not None:
                    final_kf = np.asarray(fres.keyflow, np.float32).reshape(-1, 4)
                    e_final = float(fres.e_kpa) if len(final_kf) else math.nan
                if log is not None and math.isfinite(e_final):
                    log.e_kpa(e_final, it, "final")
                if math.isfinite(e_final) and e_final < icfg.theta:
                    return finish(True, d.reason)
                recaptures += 1
                if recaptures > config.max_recaptures:
                    return finish(False, f"final photo not aligned: E_kpa {e_final:.2f} px ≥ θ {icfg.theta:g} "
                                         f"in {recaptures} captures (last look {err:.2f} px)")
                logger.info("rephotograph %s: final photo at E_kpa %.2f px ≥ θ %g; going on (%d/%d)", target.id,
                            e_final, icfg.theta, recaptures, config.max_recaptures)
                decisions[-1] = "recapture"
                prev_kind = d.kind
                continue
            if err > config.drift_factor * best and err > config.drift_min_px:
                return finish(False, f"pushed off: E_kpa grew to {err:.1f} px from its best {best:.1f} px (wind?)")
            if d.kind == "stuck":
                return finish(False, f"stuck: {d.reason}")
            if d.kind == "move":
                assert cmd is not None
                rot_row = 0
                if _move_6dof(drone, cmd, pcfg, config, log, err):  # a position step: let it finish, no new hold
                    prev_kind = d.kind
                    _wait_vehicle(drone, config.settle_s, config.coarse)
                    _wait_still(drone, config)
                    continue
            elif d.kind == "translate":
                rot_row = 0
                v = np.asarray(d.velocity_frd, np.float64)
                if log is not None:
                    log.command("velocity_body", v_body=v.tolist(), hold_s=icfg.step_s, e_kpa=err,
                                direction=d.direction.value if d.direction else None)
                hold_velocity(drone, v, 0.0, icfg.step_s, config.coarse)
            else:  # rotate
                rot_row += 1
                if rot_row > config.max_rotations_in_row:
                    return finish(False, f"stuck: {rot_row - 1} rotations in a row did not help ({d.reason})")
                try:
                    pose, rcmd = _rotate_step(drone, camera_source, localizer, calibration, target_state, K, config)
                except LocalizationFailed as e:
                    loc_fail += 1
                    logger.info("rephotograph %s: rotate step not localized (%d in a row): %s", target.id,
                                loc_fail, e)
                    if loc_fail >= config.max_loc_failures:
                        return finish(False, f"localization lost: {loc_fail} failures in a row ({e})")
                else:
                    loc_fail = 0
                    poses.append((f"rotate@{it}", pose))
                    if log is not None:
                        log.pose(pose)
                        log.command("rotate", **rcmd)
            prev_kind = d.kind
            settle()
    except LinkError as e:
        return finish(False, f"link lost: {type(e).__name__}: {e}")
    except CameraError as e:
        return finish(False, f"camera failed: {e}")


def _move_6dof(drone: Any, cmd: Any, pcfg: PoseControlConfig, config: RephotoConfig, log: Any | None,
               err: float) -> bool:
    """One all-axes step: gimbal pitch as an angle command, then the move, as a position setpoint held
    for the step (True) or a body velocity + yaw rate held (False)."""
    if abs(cmd.e_pitch) > pcfg.min_pitch_rad:
        tel_pitch = drone.telemetry().gimbal_pitch
        if math.isfinite(tel_pitch):
            drone.set_gimbal_pitch(tel_pitch + cmd.e_pitch, wait=False)
    inner = drone.inner if isinstance(drone, GuardedDrone) else drone
    tel = drone.telemetry()
    p = np.asarray(getattr(tel, "position_ned", np.full(3, math.nan)), np.float64)
    yaw = float(getattr(tel, "yaw", math.nan))
    if pcfg.position_steps and hasattr(inner, "send_position_ned") and np.all(np.isfinite(p)) and math.isfinite(yaw):
        goal = p + geometry.frd_to_ned(np.asarray(cmd.d_body, np.float64), yaw)
        if log is not None:
            log.command("position_6dof", position_ned=goal.tolist(), yaw=yaw + cmd.d_yaw, hold_s=cmd.hold_s,
                        e_kpa=err, error_m=cmd.error_m, e_yaw=cmd.error_yaw, e_pitch=cmd.e_pitch)
        drone.send_position_ned(goal, float(geometry.wrap_angle(yaw + cmd.d_yaw)))
        _wait_vehicle(drone, cmd.hold_s, config.coarse)
        return True
    if log is not None:
        log.command("velocity_body_6dof", v_body=np.asarray(cmd.v_body).tolist(), yaw_rate=cmd.yaw_rate,
                    hold_s=cmd.hold_s, e_kpa=err, error_m=cmd.error_m, e_yaw=cmd.error_yaw, e_pitch=cmd.e_pitch)
    hold_velocity(drone, np.asarray(cmd.v_body, np.float64), cmd.yaw_rate, cmd.hold_s, config.coarse)
    return False


def _hold_here(drone: Any) -> bool:
    """A position setpoint at the reported position and heading; False when the drone has none."""
    inner = drone.inner if isinstance(drone, GuardedDrone) else drone
    if not hasattr(inner, "send_position_ned"):
        return False
    tel = drone.telemetry()
    p = np.asarray(getattr(tel, "position_ned", np.full(3, math.nan)), np.float64)
    yaw = float(getattr(tel, "yaw", math.nan))
    if not (np.all(np.isfinite(p)) and math.isfinite(yaw)):
        return False
    drone.send_position_ned(p, yaw)
    return True


def _wait_vehicle(drone: Any, duration_s: float, cfg: CoarseConfig) -> None:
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


def _wait_still(drone: Any, config: RephotoConfig) -> bool:
    """Wait until the reported speed is below ``still_speed_m_s``, at most ``still_timeout_s`` vehicle
    seconds; True when it is (also when the drone reports no velocity: nothing to wait for)."""
    t0 = drone.telemetry().time_s
    while True:
        tel = drone.telemetry()
        v = np.asarray(getattr(tel, "velocity_ned", np.full(3, math.nan)), np.float64)
        if not np.all(np.isfinite(v)) or float(np.linalg.norm(v)) < config.still_speed_m_s:
            return True
        if not math.isfinite(tel.time_s) or tel.time_s - t0 >= config.still_timeout_s:
            return False
        _wait_vehicle(drone, min(0.1, config.still_timeout_s), config.coarse)


def _resampler(K: Intrinsics | None, K_target: Intrinsics | None) -> Callable[[np.ndarray], np.ndarray]:
    """Frames from the camera ``K`` onto ``K_target``'s grid (same pose): identity when they agree."""
    if K is None or K_target is None or _same_intrinsics(K, K_target):
        return lambda rgb: rgb
    import cv2

    H = K_target.K @ np.linalg.inv(K.K)
    size = (K_target.width, K_target.height)
    logger.info("rephotograph: frames resampled from f=%.1f to the target's f=%.1f px", K.fx, K_target.fx)

    def warp(rgb: np.ndarray) -> np.ndarray:
        return cv2.warpPerspective(rgb, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    return warp


def _same_intrinsics(a: Intrinsics, b: Intrinsics, tol: float = 1e-3) -> bool:
    va = np.array([a.fx, a.fy, a.cx, a.cy, a.width, a.height], float)
    vb = np.array([b.fx, b.fy, b.cx, b.cy, b.width, b.height], float)
    return bool(np.all(np.abs(va - vb) <= tol * np.maximum(1.0, np.abs(vb))))


def _last(history: list[float]) -> float:
    return history[-1] if history else math.nan


def _center(K: Intrinsics | None, frame: np.ndarray) -> tuple[float, float]:
    if K is not None:
        return (K.cx, K.cy)
    h, w = frame.shape[:2]
    return ((w - 1) / 2.0, (h - 1) / 2.0)


def _align_safely(align: Aligner, target_rgb: np.ndarray, current_rgb: np.ndarray) -> Any | None:
    """The aligner's result, or None when it finds no usable correspondence at all."""
    try:
        return align(target_rgb, current_rgb)
    except (LinkError, CameraError):
        raise
    except RephotoError as e:  # AlignmentFailed (e.g. SIFT without enough matches)
        logger.info("rephotograph: alignment failed: %s", e)
        return None


def _still(drone: Any, timeout_s: float) -> CameraSource:
    from rephoto.stage1.coarse import still_source

    return still_source(drone, timeout_s)
