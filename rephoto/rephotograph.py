"""One target end to end: Stage 1 coarse flight, Stage 2 fine alignment, capture -> RephotoResult.

``rephotograph(drone, camera_source, localizer, calibration, target, K, config)``:

1. **Stage 1** (``stage1.coarse.fly_coarse``): localize + PID towards ``target.pose`` (map frame).
   It gives up (and so does this) only when it never localized or the vehicle left its mode; an
   unfinished coarse flight that did localize still hands over to Stage 2.
2. **Stage 2** (``finetune.FineTune``), at most ``max_iterations`` and ``budget_wall_s``, one look at a
   time: **look** (a frame aligned with the target photo by ``stage2.align.align_images``: dense flow
   -> key flow N×4 -> E_kpa), **decide** (``config.controller``; "auto", the default: 6dof when ``K``
   and the map points are there, else interleaved), **act**, and settle:

   **"interleaved"** (the paper's, ``stage2.interleaved.decide``):
   - ``translate``: hold ``velocity_frd`` in the body frame for ``interleaved.step_s`` vehicle seconds,
     then settle ``settle_s`` (a position hold at the reported position when ``hold_position`` and
     the drone takes position setpoints, else a zero-velocity hover), then wait until the drone is at
     rest (``still_speed_m_s``, at most ``still_timeout_s``) so that looks and the still see it still;
   - ``rotate``: localize, and correct yaw (a yaw-rate hold) and gimbal pitch only (no translation);

   **"6dof"** (``stage2.pose_control``): the dense flow carries the map points seen in the target
   view into the current frame, PnP gives the current camera's map pose, and x, y, z, yaw and gimbal
   pitch are commanded at once (metres from the drone-frame calibration): one position setpoint
   (reported position + the step, heading + the yaw step) held ``pose_control.step_s``, or a body
   velocity + yaw rate when the drone takes no position setpoints. Done below θ once the estimated
   error is within tolerance, E_kpa is below ``fine_frac``·θ, or E_kpa stops improving for
   ``patience`` looks. A look whose PnP fails falls back on the interleaved decision for that look.

   Both:
   - no new best E_kpa in ``stall_iterations`` translate looks (the sideways slide a yaw offset causes,
     paper Fig. 11): a rotate step instead; after ``max_stalls`` of those, "stuck";
   - ``stuck``, too many looks without key flow, localization lost, E_kpa growing far past its best
     (wind pushing the drone off), a LinkError / CameraError, the vehicle leaving its flight mode, or
     a spent budget: hover and return ``success=False`` with the reason. A mode the vehicle switched to on its
     own (ModeChanged, or a Stage seeing the mode change) is named as such: "the vehicle switched to RTL on
     its own (GCS Failsafe)", never "link lost".
3. **Done**, below θ: the photo kept is the best look seen (``look_is_final``: looks are stills), or a
   fresh still judged once more; with ``capture.enabled``, capture on alignment (``stage2.capture``)
   watches the live stream (``live``) at reduced resolution, steers by small latency-compensated
   position setpoints, fires stills at the best moments and keeps the best of them and of the looks.
   A photo is kept as a success only when its own E_kpa is below θ.

**Zoom (paper Fig. 8).** When the target photo was taken with other intrinsics (``TargetSpec.K``)
than the drone camera's ``K``, every frame is resampled onto the target's intrinsics (a pure-intrinsics
homography ``K_target·K⁻¹``; the pose is unchanged) before it is aligned, and the controller works
with ``TargetSpec.K``; the final image is that resampled still. Localization keeps the raw frame.

**Safety.** Unless ``config.safety`` is None, the drone is wrapped in ``drone.limits.GuardedDrone``
for both stages: speeds above the cap are scaled down, and with a fence box every velocity that
would leave it is stopped and every position target clipped. ``RephotoResult.safety_clamps`` counts
what was limited.

Nothing here reads the simulator's truth channel: only telemetry, camera frames and the map.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from rephoto.drone.failsafe import took_over
from rephoto.drone.limits import GuardedDrone
from rephoto.errors import CameraError, ConfigError, LinkError, LocalizationFailed, ModeChanged
from rephoto.finetune import FineTune, Record, vehicle_time
from rephoto.geometry import Intrinsics, Pose, pose_error
from rephoto.stage1.calibration import DroneFrameCalibration
from rephoto.stage1.coarse import CameraSource, CoarseResult, fly_coarse
from rephoto.stage2.capture import FrameSource, LiveStream
from rephoto.stage2.motion import safe_hover
from rephoto.stage2.pose_control import TargetStructure, target_structure
from rephoto.targetconfig import Aligner, RephotoConfig, TargetSpec

logger = logging.getLogger(__name__)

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
    time_to_capture_s: float = math.nan  # vehicle seconds from the Stage 2 handover to the kept photo
    frames_evaluated: int = 0  # looks, capture frames and stills aligned in Stage 2
    relocks: int = 0  # times the map found the target again (Stage 1 anew) after Stage 2 lost it
    video_latency_s: float = math.nan  # the live video's latency taken for frames without capture times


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
    live: LiveStream | None = None,
) -> RephotoResult:
    """Rephotograph one target: Stage 1, Stage 2, capture. Never raises for flight failures.

    ``drone``: a connected, airborne ``drone.client.Drone`` in GUIDED (or a fake with the same
    methods); ``camera_source()`` -> uint8 RGB H×W×3 (``coarse.still_source`` / ``stream_source``);
    ``localizer.localize(rgb, K)`` -> LocalizationResult or LocalizationFailed; ``K``: the camera
    intrinsics (also turns on the controller's rotation check); ``log``: a FlightLog or None;
    ``capture``: takes the final photo (default: a still over MAVLink); ``aligner``: (target, current)
    -> KeyFlowResult (default: ``align_images`` with ``config.method``); ``map_points`` N×3: the map's
    3D points for the 6-DoF controller (default: ``localizer.points``); ``on_stage1``: called with the
    coarse result at the Stage 1 -> Stage 2 handover (benchmarks score that point); ``live``: opens the
    live stream for capture on alignment, a context manager yielding () -> (rgb, capture time in
    vehicle seconds) (``drone.camera.stamped_stream``; default: looks from ``camera_source``).
    Bad configuration (unknown method, missing checkpoint, 6dof without K or map points) raises
    ConfigError before anything flies.
    """
    config = config or RephotoConfig()
    if config.safety is not None and not isinstance(drone, GuardedDrone):
        drone = GuardedDrone(drone, config.safety)
    flight = _TargetFlight(drone, camera_source, localizer, calibration, target, K, config, log,
                           capture=capture, aligner=aligner, map_points=map_points, live=live)
    return flight.run(on_stage1)


class _TargetFlight:
    """One target's flight: Stage 1, then Stage 2, and again (``max_relocks``) when Stage 2 loses the target
    or keeps a look-alike view. Set up (controller, aligner, grids) before anything flies."""

    def __init__(self, drone: Any, camera_source: CameraSource, localizer: Any, calibration: DroneFrameCalibration,
                 target: TargetSpec, K: Intrinsics | None, config: RephotoConfig, log: Any | None, *,
                 capture: CameraSource | None, aligner: Aligner | None, map_points: np.ndarray | None,
                 live: LiveStream | None) -> None:
        self.drone, self.camera_source, self.localizer, self.calibration = drone, camera_source, localizer, calibration
        self.target, self.K, self.config, self.log = target, K, config, log
        self.K_eff = target.K if (target.K is not None and K is not None) else K  # the grid the key flow lives on
        self.controller, self.structure = _controller(config, target, self.K_eff, map_points, localizer)
        self.resample = _resampler(K, target.K)
        self.align = aligner or make_aligner(config)
        self.raw_capture = capture or _still(drone, config.capture_timeout_s)
        self.live = live
        self.t_wall0 = time.monotonic()
        self.deadline = self.t_wall0 + config.budget_wall_s
        self.t_veh0 = vehicle_time(drone)
        self.rec = Record()
        self.timings: dict[str, float] = {}
        self.coarse_res: CoarseResult | None = None

    def run(self, on_stage1: Callable[[CoarseResult], None] | None) -> RephotoResult:
        """Fly it; flight failures (a mode change, the link, the camera) end in a failed result."""
        try:
            return self._fly(on_stage1)
        except ModeChanged as e:  # a failsafe, the fence or a pilot took the vehicle: not a lost link
            return self._finish(False, took_over(self.drone, e) or str(e))
        except LinkError as e:
            return self._finish(False, f"link lost: {type(e).__name__}: {e}")
        except CameraError as e:
            return self._finish(False, f"camera failed: {e}")

    def _finish(self, success: bool, reason: str) -> RephotoResult:
        if not success and not reason.startswith("the vehicle "):  # Stage 1 / 2 saw the mode change on their own
            reason = took_over(self.drone) or reason
        return _result(self.drone, self.target, self.config, self.controller, self.rec, self.coarse_res,
                       self.timings, self.t_wall0, self.t_veh0, success, reason, self.log)

    def _stage1(self, on_stage1: Callable[[CoarseResult], None] | None) -> str:
        """Stage 1 by the map; why it failed, or ""."""
        self.coarse_res = _stage1(self.drone, self.camera_source, self.localizer, self.calibration, self.target,
                                  self.K, self.config, self.log, self.rec, on_stage1)
        return _stage1_failure(self.coarse_res, self.deadline, self.config)

    def _stage2(self) -> tuple[bool, str, bool]:
        """Stage 2 from where the drone is: (success, reason, lost)."""
        log, resample = self.log, self.resample
        logged = log.logged_localizer(self.localizer, "stage2") if log is not None else self.localizer  # rotate steps
        return FineTune(self.drone, self.camera_source, lambda: resample(self.camera_source()),
                        lambda: resample(self.raw_capture()), logged, self.calibration, self.target, self.K,
                        self.K_eff, self.config, self.align, self.structure, self.rec, log=log,
                        live=_resampled(self.live, resample), deadline=self.deadline).run()

    def _fly(self, on_stage1: Callable[[CoarseResult], None] | None) -> RephotoResult:
        config, rec, log = self.config, self.rec, self.log
        self.timings["stage1_s"] = 0.0
        if config.stage1:
            why = self._stage1(on_stage1)
            self.timings["stage1_s"] = time.monotonic() - self.t_wall0
            if why:
                return self._finish(False, why)
        checker = log.logged_localizer(self.localizer, "lookalike") if log is not None else self.localizer
        success, reason, lost = self._stage2()
        for relock in range(config.max_relocks + 1):
            why = (lookalike_view(checker, self.calibration, self.target, self.K_eff, rec.final, config)
                   if success else "")
            if not (why or lost):
                break
            if why:
                logger.warning("rephotograph %s: %s", self.target.id, why)
                rec.final = rec.best_look = None  # never the look-alike photo
            why = why or reason
            if log is not None:
                log.log(f"{self.target.id}: {why}", level="warning", name="rephotograph")
            if relock == config.max_relocks:
                return self._finish(False, why)
            rec.relocks += 1  # the map finds the target again: Stage 1, then Stage 2 anew
            failed = self._stage1(None)
            if failed:
                return self._finish(False, f"{why}; then {failed}")
            success, reason, lost = self._stage2()
        return self._finish(success, reason)


def lookalike_view(localizer: Any, calibration: DroneFrameCalibration, target: TargetSpec, K: Intrinsics | None,
                   photo: Any, config: RephotoConfig) -> str:
    """Why the kept ``photo`` (on the target's grid ``K``) is a look-alike view, not the target: localized in
    the map, it lies more than ``config.lookalike_m`` or ``lookalike_deg`` from the target's pose; "" when it
    is near, does not localize (nothing to tell), or the check is off."""
    if config.lookalike_m is None or photo is None or K is None:
        return ""
    try:
        pose = localizer.localize(photo.image, K).pose
    except LocalizationFailed:
        return ""
    d_map, angle = pose_error(pose, target.pose)
    d_m, deg = d_map / calibration.s, math.degrees(angle)
    if d_m <= config.lookalike_m and deg <= config.lookalike_deg:
        return ""
    return (f"look-alike view: the photo at E_kpa {photo.e_kpa:.2f} px localizes {d_m:.2f} m and {deg:.1f}° from "
            f"the target's viewpoint (over {config.lookalike_m:g} m or {config.lookalike_deg:g}°: repeated structure)")


def _controller(config: RephotoConfig, target: TargetSpec, K_eff: Intrinsics | None, map_points: np.ndarray | None,
                localizer: Any) -> tuple[str, TargetStructure | None]:
    """The controller that flies (auto: 6dof with intrinsics and map points) and, for 6dof, the target's
    3D structure. ConfigError when 6dof lacks either."""
    points = map_points if map_points is not None else getattr(localizer, "points", None)
    controller = config.controller
    if controller == "auto":
        controller = "6dof" if K_eff is not None and points is not None else "interleaved"
    if controller != "6dof":
        return controller, None
    if K_eff is None or points is None:
        raise ConfigError("controller 6dof needs the camera intrinsics and the map points (map_points= or "
                          "localizer.points)")
    structure = target_structure(points, target.pose, K_eff, config.pose_control)
    logger.info("rephotograph %s: %d map points behind the target view", target.id, len(structure))
    return controller, structure


def _stage1(drone: Any, camera_source: CameraSource, localizer: Any, calibration: DroneFrameCalibration,
            target: TargetSpec, K: Intrinsics | None, config: RephotoConfig, log: Any | None, rec: Record,
            on_stage1: Callable[[CoarseResult], None] | None) -> CoarseResult:
    """Stage 1: localize and fly near the target (paper Sec. III-A)."""
    ccfg = replace(config.coarse, budget_wall_s=min(config.coarse.budget_wall_s, config.budget_wall_s))
    # the flight log records every localization (frame, pose, inliers) as it happens
    logged = log.logged_localizer(localizer, "stage1") if log is not None else localizer
    coarse = fly_coarse(drone, camera_source, logged, calibration, target.pose, K, ccfg)
    if on_stage1 is not None:
        on_stage1(coarse)
    if coarse.final_pose is not None:
        rec.poses.append(("stage1", coarse.final_pose))
    if log is not None:
        log.log(f"{target.id}: Stage 1 {coarse.reason}", level="info" if coarse.success else "warning",
                name="rephotograph")
    return coarse


def _stage1_failure(coarse: CoarseResult, deadline: float, config: RephotoConfig) -> str:
    """Why Stage 2 cannot start ("" when it can): it never localized, left its mode, or the time is spent."""
    if time.monotonic() > deadline:
        return f"time budget of {config.budget_wall_s:g} s spent in Stage 1 ({coarse.reason})"
    if coarse.final_pose is None:
        return f"localization lost in Stage 1: {coarse.reason}"
    if "left" in coarse.reason and not coarse.success:
        return f"Stage 1: {coarse.reason}"
    return ""


def _result(drone: Any, target: TargetSpec, config: RephotoConfig, controller: str, rec: Record,
            coarse: CoarseResult | None, timings: dict[str, float], t_wall0: float, t_veh0: float, success: bool,
            reason: str, log: Any | None) -> RephotoResult:
    """The RephotoResult; a failure hovers first."""
    if not success:
        safe_hover(drone)
    timings.setdefault("stage1_s", time.monotonic() - t_wall0)
    timings["total_s"] = time.monotonic() - t_wall0
    timings["stage2_s"] = timings["total_s"] - timings["stage1_s"]
    t1 = vehicle_time(drone)
    flight = t1 - t_veh0 if math.isfinite(t1) and math.isfinite(t_veh0) else math.nan
    logger.log(logging.INFO if success else logging.WARNING, "rephotograph %s: %s after %d iterations (%s)",
               target.id, "done" if success else "failed", rec.iterations, reason)
    final = rec.final
    if log is not None:
        aborted = reason.startswith(("link lost", "camera failed"))
        log.outcome({
            "target_id": target.id, "success": success, "reason": reason, "iterations": rec.iterations,
            "frames_evaluated": rec.frames_evaluated, "e_kpa_stage1": rec.history[0] if rec.history else math.nan,
            "e_kpa_final": final.e_kpa if final is not None else math.nan, "controller": controller,
            "safety_clamps": dict(drone.clamps) if isinstance(drone, GuardedDrone) else {},
        }, level="info" if success else "error" if aborted else "warning")
    to_capture = final.taken_s - rec.stage2_t0 if final is not None else math.nan
    return RephotoResult(
        target_id=target.id, success=success, reason=reason, target_image=target.image,
        final_image=final.image if final is not None else None,
        final_key_flow=final.keyflow if final is not None else np.zeros((0, 4), np.float32),
        e_kpa_stage1=rec.history[0] if rec.history else math.nan,
        e_kpa_final=final.e_kpa if final is not None else math.nan, e_kpa_history=list(rec.history),
        decisions=list(rec.decisions), poses=list(rec.poses), iterations=rec.iterations, flight_s=flight,
        compute_s_per_iter=list(rec.compute), timings=dict(timings), coarse=coarse, controller=controller,
        method=config.method, safety_clamps=dict(drone.clamps) if isinstance(drone, GuardedDrone) else {},
        time_to_capture_s=to_capture, frames_evaluated=rec.frames_evaluated, relocks=rec.relocks,
        video_latency_s=rec.video_latency_s,
    )


def _resampled(live: LiveStream | None, resample: Callable[[np.ndarray], np.ndarray]) -> LiveStream | None:
    """The live stream with every frame resampled onto the target's grid."""
    if live is None:
        return None

    @contextlib.contextmanager
    def opened() -> Iterator[FrameSource]:
        with live() as read:

            def frame() -> tuple[np.ndarray, float]:
                rgb, t = read()
                return resample(rgb), t

            yield frame

    return opened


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


def _still(drone: Any, timeout_s: float) -> CameraSource:
    from rephoto.stage1.coarse import still_source

    return still_source(drone, timeout_s)


# RephotoConfig and TargetSpec live in ``rephoto.targetconfig``; their import path here stays
__all__ = ["RephotoConfig", "RephotoResult", "TargetSpec", "make_aligner", "rephotograph"]
