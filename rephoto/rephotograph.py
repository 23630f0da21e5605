"""One target end to end: Stage 1 coarse flight, Stage 2 fine alignment, capture -> RephotoResult.

``rephotograph(drone, camera_source, localizer, calibration, target, K, config)``:

1. **Stage 1** (``stage1.coarse.fly_coarse``): localize + PID towards ``target.pose`` (map frame).
   It gives up (and so does this) only when it never localized or the vehicle left its mode; an
   unfinished coarse flight that did localize still hands over to Stage 2.
2. **Stage 2** loop, at most ``max_iterations`` and ``budget_wall_s``: take a frame, align it with the
   target photo (``stage2.align.align_images``: dense flow -> key flow N×4 -> E_kpa), and ask the
   interleaved controller (``stage2.interleaved.decide``):
   - ``translate``: hold ``velocity_frd`` in the body frame for ``interleaved.step_s`` vehicle seconds,
     then hover ``settle_s``;
   - ``rotate``: localize, and correct yaw (a yaw-rate hold) and gimbal pitch only (no translation);
   - ``done``: capture a still as the final image;
   - no new best E_kpa in ``stall_iterations`` translate looks (the sideways slide a yaw offset causes,
     paper Fig. 11): a rotate step instead; after ``max_stalls`` of those, "stuck";
   - ``stuck``, too many looks without key flow, localization lost, E_kpa growing far past its best
     (wind pushing the drone off), a LinkError / CameraError, the vehicle leaving its flight mode, or
     a spent budget: hover and return ``success=False`` with the reason.
3. The final image (a fresh still) is aligned once more: ``final_key_flow`` and ``e_kpa_final``.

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
from rephoto.errors import CameraError, ConfigError, LinkError, LocalizationFailed, RephotoError
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1.calibration import DroneFrameCalibration
from rephoto.stage1.coarse import CameraSource, CoarseConfig, CoarseResult, drone_state, fly_coarse, hold_velocity
from rephoto.stage2.interleaved import Decision, InterleavedConfig, decide

logger = logging.getLogger(__name__)

# (target_rgb, current_rgb) -> anything with ``keyflow`` (N×4) and ``e_kpa`` (px, NaN when none)
Aligner = Callable[[np.ndarray, np.ndarray], Any]


@dataclass(frozen=True)
class RephotoConfig:
    """Budgets and parts of one rephotograph. Times in vehicle seconds unless ``_wall``."""

    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    interleaved: InterleavedConfig = field(default_factory=InterleavedConfig)
    method: str = "dis"  # alignment: kadfp | dis | sift ("kadfp" needs ``checkpoint``)
    checkpoint: str | Path | None = None
    max_iterations: int = 60  # Stage 2 control steps
    budget_wall_s: float = 600.0  # both stages together
    settle_s: float = 0.5  # hover after each step before the next look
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

    def __post_init__(self) -> None:
        checks = {
            "max_iterations": self.max_iterations >= 1,
            "budget_wall_s": self.budget_wall_s > 0,
            "settle_s": self.settle_s >= 0,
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
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"RephotoConfig.{name} is out of range: {getattr(self, name)!r}")
        if self.method not in ("kadfp", "dis", "sift"):
            raise ConfigError(f"RephotoConfig.method: unknown alignment method {self.method!r} (kadfp|dis|sift)")


@dataclass(frozen=True)
class TargetSpec:
    """One target: its photo (uint8 RGB H×W×3), its registered map pose (world→camera) and its θ (px)."""

    id: str
    image: np.ndarray
    pose: Pose
    theta_px: float | None = None  # None: the interleaved config's θ


@dataclass(frozen=True)
class RephotoResult:
    """How one target went.

    ``final_key_flow`` N×4 (target -> final image); ``e_kpa_history[i]`` the E_kpa of Stage 2 look i
    (look 0 right after Stage 1, NaN where there was no key flow); ``decisions[i]`` its kind (or
    "no_flow"); ``poses``: (label, map pose) of every localization (Stage 1's last, rotate steps);
    ``flight_s``: vehicle seconds (telemetry) from start to end; ``compute_s_per_iter``: alignment +
    decision seconds per look; ``timings``: wall seconds of stage1, stage2, total.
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


def make_aligner(config: RephotoConfig) -> Aligner:
    """``align_images`` with the configured flow method (built once; fails fast on a bad checkpoint)."""
    from rephoto.stage2.align import align_images
    from rephoto.stage2.methods import make_method

    method = make_method(config.method, config.checkpoint)

    def align(target_rgb: np.ndarray, current_rgb: np.ndarray) -> Any:
        return align_images(target_rgb, current_rgb, method)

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
) -> RephotoResult:
    """Rephotograph one target: Stage 1, Stage 2, capture. Never raises for flight failures.

    ``drone``: a connected, airborne ``drone.client.Drone`` in GUIDED (or a fake with the same
    methods); ``camera_source()`` -> uint8 RGB H×W×3 (``coarse.still_source`` / ``stream_source``);
    ``localizer.localize(rgb, K)`` -> LocalizationResult or LocalizationFailed; ``K``: the camera
    intrinsics (also turns on the controller's rotation check); ``log``: a FlightLog or None;
    ``capture``: takes the final photo (default: a still over MAVLink); ``aligner``: (target, current)
    -> KeyFlowResult (default: ``align_images`` with ``config.method``).
    Bad configuration (unknown method, missing checkpoint) raises before anything flies.
    """
    config = config or RephotoConfig()
    icfg = config.interleaved if target.theta_px is None else replace(config.interleaved, theta_px=target.theta_px)
    align = aligner or make_aligner(config)
    capture = capture or _still(drone, config.capture_timeout_s)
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
        return RephotoResult(
            target_id=target.id, success=success, reason=reason, target_image=target.image,
            final_image=final_image, final_key_flow=final_kf, e_kpa_stage1=history[0] if history else math.nan,
            e_kpa_final=e_final, e_kpa_history=list(history), decisions=list(decisions), poses=list(poses),
            iterations=it, flight_s=flight, compute_s_per_iter=list(compute), timings=dict(timings),
            coarse=coarse_res,
        )

    try:
        # ---- Stage 1 ----
        ccfg = replace(config.coarse, budget_wall_s=min(config.coarse.budget_wall_s, config.budget_wall_s))
        coarse_res = fly_coarse(drone, camera_source, localizer, calibration, target.pose, K, ccfg)
        timings["stage1_s"] = time.monotonic() - t_wall0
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
        no_flow = loc_fail = rot_row = stalls = 0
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
            frame = camera_source()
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
                drone.hover()
                hold_velocity(drone, np.zeros(3), 0.0, config.settle_s, config.coarse)
                continue
            no_flow = 0
            gp = getattr(drone.telemetry(), "gimbal_pitch", 0.0)
            gp = gp if math.isfinite(gp) else 0.0
            d: Decision = decide(kf, icfg, K=K if config.rotation_check else None,
                                 center=None if (K is not None and config.rotation_check) else _center(K, frame),
                                 gimbal_pitch=gp, prev_kind=prev_kind)
            compute.append(time.perf_counter() - t0)
            decisions.append(d.kind)
            it += 1
            if err < best * (1.0 - config.stall_gain):
                best_at = it
            best = min(best, err)
            logger.info("rephotograph %s: look %d E_kpa %.2f px -> %s (%s)", target.id, it, err, d.kind, d.reason)
            if d.kind == "translate" and it - best_at >= config.stall_iterations:
                stalls += 1
                best_at = it
                if stalls > config.max_stalls:
                    return finish(False, f"stuck: E_kpa stays at {err:.2f} px (best {best:.2f}, θ {icfg.theta:g}) "
                                         f"after {config.max_stalls} rotation corrections")
                logger.info("rephotograph %s: no progress in %d looks: a rotation correction instead", target.id,
                            config.stall_iterations)
                d = replace(d, kind="rotate", reason=f"no progress in {config.stall_iterations} looks")
                decisions[-1] = "rotate"
            if d.kind == "done":
                final_image = capture()
                if log is not None:
                    log.image_rgb(final_image)
                fres = _align_safely(align, target.image, final_image)
                if fres is not None:
                    final_kf = np.asarray(fres.keyflow, np.float32).reshape(-1, 4)
                    e_final = float(fres.e_kpa) if len(final_kf) else math.nan
                if log is not None and math.isfinite(e_final):
                    log.e_kpa(e_final, it, "final")
                return finish(True, d.reason)
            if err > config.drift_factor * best and err > config.drift_min_px:
                return finish(False, f"pushed off: E_kpa grew to {err:.1f} px from its best {best:.1f} px (wind?)")
            if d.kind == "stuck":
                return finish(False, f"stuck: {d.reason}")
            if d.kind == "translate":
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
                    pose, cmd = _rotate_step(drone, camera_source, localizer, calibration, target_state, K, config)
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
                        log.command("rotate", **cmd)
            prev_kind = d.kind
            drone.hover()
            hold_velocity(drone, np.zeros(3), 0.0, config.settle_s, config.coarse)
    except LinkError as e:
        return finish(False, f"link lost: {type(e).__name__}: {e}")
    except CameraError as e:
        return finish(False, f"camera failed: {e}")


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
