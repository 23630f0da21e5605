"""Stage 2 of one target, as the paper's algorithm reads: look, align, decide, act, until done.

``FineTune(...).run()`` -> (success, reason, lost), filling a :class:`Record`. One iteration:

1. **look** (``_look``): a frame, its key flow against the target photo and E_kpa;
2. **decide** (``_decide``): the 6-DoF controller (PnP on the dense flow) or the paper's interleaved
   one (translate / rotate / done), then the stall rule (no new best in ``stall_iterations`` looks:
   a rotate step instead);
3. **act** (``_act``): a position or velocity step, or a localize-and-rotate step, then settle;
4. **done** (``_done``): the photo to archive: the best look seen (looks are stills), or a fresh
   still (``look_is_final`` False), or, with ``capture.enabled``, capture on alignment
   (``stage2.capture``): watch the live stream (opened for the watch only), steer, and fire the still
   at the best moment.

Every stop rule raises :class:`Stop` with its reason; ``rephotograph`` turns it into the result.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import CameraError, LinkError, LocalizationFailed, RephotoError
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1.calibration import DroneFrameCalibration
from rephoto.stage1.coarse import drone_state, hold_velocity
from rephoto.stage2 import motion
from rephoto.stage2.capture import LiveStream, Photo, ScaledLook, better, capture_on_alignment, fast_aligner
from rephoto.stage2.interleaved import Decision, decide
from rephoto.stage2.latency import horizontal_shift, with_capture_times
from rephoto.stage2.pose_control import TargetStructure, correspondences, estimate_pose, pose_command
from rephoto.targetconfig import RephotoConfig, TargetSpec

logger = logging.getLogger(__name__)


class Stop(Exception):
    """The loop ends: ``success`` and why; ``lost``: it lost the target (no view of it, stuck or pushed off),
    which the map can still find (Stage 1 again)."""

    def __init__(self, success: bool, reason: str, *, lost: bool = False) -> None:
        super().__init__(reason)
        self.success = success
        self.reason = reason
        self.lost = lost


@dataclass
class Record:
    """What Stage 2 did: E_kpa and decision of every look, poses, compute, and the photo kept."""

    history: list[float] = field(default_factory=list)
    decisions: list[str] = field(default_factory=list)
    poses: list[tuple[str, Pose]] = field(default_factory=list)
    compute: list[float] = field(default_factory=list)
    final: Photo | None = None
    best_look: Photo | None = None
    iterations: int = 0
    frames_evaluated: int = 0
    stage2_t0: float = math.nan  # vehicle seconds at the Stage 1 -> Stage 2 handover
    relocks: int = 0  # Stage 1 flown again after Stage 2 lost the target or kept a look-alike
    video_latency_s: float = math.nan  # the live video's latency taken for frames without capture times


@dataclass
class _Look:
    frame: np.ndarray
    result: Any
    keyflow: np.ndarray
    e_kpa: float
    taken_s: float


@dataclass
class _Counters:
    no_flow: int = 0
    loc_fail: int = 0
    rot_row: int = 0
    stalls: int = 0
    pnp_fail: int = 0
    recaptures: int = 0
    prev_kind: str | None = None
    best: float = math.inf
    best_at: int = 0  # the look that set the best E_kpa (or the last stall)


def vehicle_time(drone: Any) -> float:
    try:
        return float(drone.telemetry().time_s)
    except LinkError:
        return math.nan


def align_safely(align: Callable[[np.ndarray, np.ndarray], Any], target: np.ndarray, current: np.ndarray) -> Any:
    """The aligner's result, or None when it finds no usable correspondence at all."""
    try:
        return align(target, current)
    except (LinkError, CameraError):
        raise
    except RephotoError as e:  # AlignmentFailed (e.g. SIFT without enough matches)
        logger.info("stage 2: alignment failed: %s", e)
        return None


def keyflow_of(result: Any) -> tuple[np.ndarray, float]:
    kf = np.asarray(result.keyflow, np.float64).reshape(-1, 4) if result is not None else np.zeros((0, 4))
    return kf, (float(result.e_kpa) if result is not None and len(kf) else math.nan)


class FineTune:
    """Stage 2 for one target. Built by ``rephotograph`` after Stage 1 handed over."""

    def __init__(self, drone: Any, camera_source: Callable[[], np.ndarray], look_source: Callable[[], np.ndarray],
                 capture: Callable[[], np.ndarray], localizer: Any, calibration: DroneFrameCalibration,
                 target: TargetSpec, K: Intrinsics | None, K_eff: Intrinsics | None, config: RephotoConfig,
                 align: Callable[[np.ndarray, np.ndarray], Any],
                 structure: TargetStructure | None, record: Record, *, log: Any | None = None,
                 live: LiveStream | None = None, deadline: float = math.inf) -> None:
        # camera_source: frames as the camera gives them (localization); look_source: the same on the
        # target's grid (alignment); capture: a fresh still on the target's grid
        self.drone, self.camera_source, self.look_source, self.capture = drone, camera_source, look_source, capture
        self.localizer, self.calibration, self.target = localizer, calibration, target
        self.K, self.K_eff, self.config, self.align = K, K_eff, config, align
        self.structure, self.rec, self.log, self.live, self.deadline = structure, record, log, live, deadline
        self.icfg = (config.interleaved if target.theta_px is None
                     else replace(config.interleaved, theta_px=target.theta_px))
        self.pcfg = config.pose_control
        self.c = _Counters()
        self._t0 = 0.0  # when the current look's alignment started (perf_counter), for its compute time
        self._unlogged: tuple[int, int, float, int, int] | None = None  # a look whose decision the log awaits
        self.target_state = drone_state(calibration, target.pose)
        self.start_mode = getattr(drone.telemetry(), "mode", None)

    @property
    def theta(self) -> float:
        return self.icfg.theta

    def run(self) -> tuple[bool, str, bool]:
        """(success, why, lost: the target was lost, so the map may find it again)."""
        self.rec.stage2_t0 = vehicle_time(self.drone)
        try:
            while True:
                self._check_budgets()
                look = self._look()
                if look is None:
                    continue
                d, cmd = self._decide(look)
                self._log_look()
                self._act(d, cmd, look)
        except Stop as s:
            return s.success, s.reason, s.lost
        finally:
            self._log_look()

    # ---- 1. look ------------------------------------------------------------------------------

    def _check_budgets(self) -> None:
        cfg, last = self.config, (self.rec.history[-1] if self.rec.history else math.nan)
        where = f"(E_kpa {last:.2f} px, θ {self.theta:g})"
        if self.rec.iterations >= cfg.max_iterations:
            raise Stop(False, f"iteration budget of {cfg.max_iterations} spent {where}")
        if time.monotonic() > self.deadline:
            raise Stop(False, f"time budget of {cfg.budget_wall_s:g} s spent {where}")
        mode = getattr(self.drone.telemetry(), "mode", None)
        if mode != self.start_mode:
            raise Stop(False, f"vehicle left {self.start_mode} (now {mode})")

    def _look(self) -> _Look | None:
        """A frame aligned with the target; None (after settling) when it has too few key flows."""
        frame = self.look_source()
        seen_ns = time.time_ns()  # flight log time of the frame
        taken = vehicle_time(self.drone)
        self._t0 = time.perf_counter()
        res = align_safely(self.align, self.target.image, frame)
        kf, err = keyflow_of(res)
        self.rec.history.append(err)
        self.rec.frames_evaluated += 1
        if self.log is not None:
            self.log.image_rgb(frame, t_ns=seen_ns)
            if math.isfinite(err):
                self.log.e_kpa(err, self.rec.iterations, "stage2", t_ns=seen_ns)
            self._unlogged = (seen_ns, self.rec.iterations, err, len(kf), self.rec.frames_evaluated)
        if len(kf) >= self.icfg.min_points:
            self.c.no_flow = 0
            if self.config.look_is_final:
                self.rec.best_look = better(self.rec.best_look, Photo(frame, kf.astype(np.float32), err, taken))
            return _Look(frame, res, kf, err, taken)
        self.rec.compute.append(time.perf_counter() - self._t0)
        self.rec.decisions.append("no_flow")
        self._log_look()
        self.c.no_flow += 1
        self.rec.iterations += 1
        logger.info("stage 2 %s: look %d has %d key flows (%d in a row)", self.target.id, self.rec.iterations,
                    len(kf), self.c.no_flow)
        if self.c.no_flow >= self.config.max_no_flow:
            raise Stop(False, f"no key flow: {len(kf)} key flows in {self.c.no_flow} looks in a row "
                              "(occlusion or darkness?)", lost=True)
        motion.settle(self.drone, self.config)
        return None

    def _log_look(self) -> None:
        """The last look's /stage2/look record, with the decision taken on it (once it is taken)."""
        pending, self._unlogged = self._unlogged, None
        if pending is None or self.log is None:
            return
        t_ns, it, err, n, frame = pending
        decision = self.rec.decisions[it] if len(self.rec.decisions) > it else None
        self.log.look(iteration=it, stage="stage2", e_kpa=err, key_flows=n, decision=decision, frame=frame, t_ns=t_ns)

    # ---- 2. decide ----------------------------------------------------------------------------

    def _decide(self, look: _Look) -> tuple[Decision, Any]:
        c, err = self.c, look.e_kpa
        improved = err < c.best * (1.0 - self.config.stall_gain)
        d, cmd = self._decide_6dof(look, improved) if self.structure is not None else (None, None)
        if d is None:
            d = self._decide_interleaved(look)
        self.rec.compute.append(time.perf_counter() - self._t0)
        self.rec.decisions.append(d.kind)
        self.rec.iterations += 1
        if improved:
            c.best_at = self.rec.iterations
        c.best = min(c.best, err)
        logger.info("stage 2 %s: look %d E_kpa %.2f px -> %s (%s)", self.target.id, self.rec.iterations, err,
                    d.kind, d.reason)
        return self._check_stall(d, err), cmd

    def _decide_6dof(self, look: _Look, improved: bool) -> tuple[Decision | None, Any]:
        """PnP on the dense flow -> an all-axes step or done; (None, None) when PnP fails this look."""
        pcfg, it, err, theta = self.pcfg, self.rec.iterations, look.e_kpa, self.theta
        assert self.structure is not None and self.K_eff is not None
        try:
            cmd = self._pose_command(look.result, seed=it)
        except LocalizationFailed as e:
            self.c.pnp_fail += 1
            logger.info("stage 2 %s: %s (%d in a row); interleaved step instead", self.target.id, e, self.c.pnp_fail)
            if self.c.pnp_fail >= self.config.max_pnp_failures:
                self.rec.compute.append(time.perf_counter() - self._t0)
                self.rec.decisions.append("no_pose")
                self.rec.iterations += 1
                raise Stop(False, f"6-DoF pose lost: {self.c.pnp_fail} looks in a row without a PnP pose "
                                  f"({e})", lost=True) from None
            return None, None
        self.c.pnp_fail = 0
        stalled = not improved and it + 1 - self.c.best_at >= pcfg.patience
        if err < theta and (err < pcfg.fine_frac * theta or cmd.converged(pcfg) or stalled):
            return Decision("done", err, theta, reason=f"E_kpa {err:.2f} < θ {theta:g}, 6-DoF error "
                            f"{cmd.error_m * 100:.1f} cm {math.degrees(cmd.error_yaw):.2f}°"), cmd
        why = (f"6-DoF: {cmd.error_m * 100:.1f} cm, yaw {math.degrees(cmd.error_yaw):.2f}°, "
               f"pitch {math.degrees(cmd.e_pitch):.2f}°")
        return Decision("move", err, theta, velocity_frd=cmd.v_body, reason=why), cmd

    def _pose_command(self, result: Any, seed: int, keep_pose: bool = True) -> Any:
        """The PnP pose of a look and the step towards the target; LocalizationFailed when implausible.
        ``keep_pose``: record the pose in ``Record.poses`` (the control loop's looks, not every frame)."""
        assert self.structure is not None and self.K_eff is not None
        uv, X = correspondences(self.structure, result, self.pcfg)
        est = estimate_pose(uv, X, self.K_eff, self.target.pose, self.pcfg, seed=seed)
        cmd = pose_command(self.calibration, self.target.pose, est.pose, self.pcfg)
        if cmd.error_m > self.pcfg.max_step_m:
            raise LocalizationFailed(f"6-DoF: implausible step of {cmd.error_m:.2f} m")
        if keep_pose:
            self.rec.poses.append((f"pnp@{seed + 1}", est.pose))
        return cmd

    def _decide_interleaved(self, look: _Look) -> Decision:
        gp = getattr(self.drone.telemetry(), "gimbal_pitch", 0.0)
        gp = gp if math.isfinite(gp) else 0.0
        use_K = self.K_eff if self.config.rotation_check else None
        center = None if use_K is not None else _center(self.K_eff, look.frame)
        return decide(look.keyflow, self.icfg, K=use_K, center=center, gimbal_pitch=gp, prev_kind=self.c.prev_kind)

    def _check_stall(self, d: Decision, err: float) -> Decision:
        """No new best in ``stall_iterations`` moves: a rotate step instead; too many of those: stuck."""
        c, cfg, it = self.c, self.config, self.rec.iterations
        if d.kind not in ("translate", "move") or it - c.best_at < cfg.stall_iterations:
            return d
        c.stalls += 1
        c.best_at = it
        if c.stalls > cfg.max_stalls:
            raise Stop(False, f"stuck: E_kpa stays at {err:.2f} px (best {c.best:.2f}, θ {self.theta:g}) "
                              f"after {cfg.max_stalls} rotation corrections", lost=True)
        logger.info("stage 2 %s: no progress in %d looks: a rotation correction instead", self.target.id,
                    cfg.stall_iterations)
        self.rec.decisions[-1] = "rotate"
        return replace(d, kind="rotate", reason=f"no progress in {cfg.stall_iterations} looks")

    # ---- 3. act -------------------------------------------------------------------------------

    def _act(self, d: Decision, cmd: Any, look: _Look) -> None:
        cfg, err, c = self.config, look.e_kpa, self.c
        if d.kind == "done":
            self._done(look, d)
            return
        if err > cfg.drift_factor * c.best and err > cfg.drift_min_px:
            raise Stop(False, f"pushed off: E_kpa grew to {err:.1f} px from its best {c.best:.1f} px (wind?)",
                       lost=True)
        if d.kind == "stuck":
            raise Stop(False, f"stuck: {d.reason}", lost=True)
        c.prev_kind = d.kind
        if d.kind == "move":
            c.rot_row = 0
            if motion.move_6dof(self.drone, cmd, self.pcfg, cfg.coarse, self.log, err):
                # a position step: let it finish, no new hold
                motion.wait_vehicle(self.drone, cfg.settle_s, cfg.coarse)
                motion.wait_still(self.drone, cfg.still_speed_m_s, cfg.still_timeout_s, cfg.coarse)
                return
        elif d.kind == "translate":
            c.rot_row = 0
            self._translate(d, err)
        else:
            self._rotate(d)
        motion.settle(self.drone, cfg)

    def _translate(self, d: Decision, err: float) -> None:
        v = np.asarray(d.velocity_frd, np.float64)
        if self.log is not None:
            self.log.command("velocity_body", v_body=v.tolist(), hold_s=self.icfg.step_s, e_kpa=err,
                             direction=d.direction.value if d.direction else None)
        hold_velocity(self.drone, v, 0.0, self.icfg.step_s, self.config.coarse)

    def _rotate(self, d: Decision) -> None:
        c = self.c
        c.rot_row += 1
        if c.rot_row > self.config.max_rotations_in_row:
            raise Stop(False, f"stuck: {c.rot_row - 1} rotations in a row did not help ({d.reason})", lost=True)
        try:
            pose, rcmd = motion.rotate_step(self.drone, self.camera_source, self.localizer, self.calibration,
                                            self.target_state, self.K, self.config)
        except LocalizationFailed as e:
            c.loc_fail += 1
            logger.info("stage 2 %s: rotate step not localized (%d in a row): %s", self.target.id, c.loc_fail, e)
            if c.loc_fail >= self.config.max_loc_failures:
                raise Stop(False, f"localization lost: {c.loc_fail} failures in a row ({e})") from None
            return
        c.loc_fail = 0
        self.rec.poses.append((f"rotate@{self.rec.iterations}", pose))
        if self.log is not None:  # its localization (pose, inliers) is logged by the localizer (rephotograph)
            self.log.command("rotate", **rcmd)

    # ---- 4. done ------------------------------------------------------------------------------

    def _done(self, look: _Look, d: Decision) -> None:
        """Below θ: pick the photo to archive (raises Stop), or go on when a fresh still is not aligned."""
        cfg = self.config
        if cfg.capture.enabled:
            self._capture_on_alignment()
        if cfg.look_is_final:
            self._keep(self.rec.best_look, d.reason)
        motion.wait_still(self.drone, cfg.still_speed_m_s, cfg.still_timeout_s, cfg.coarse)
        photo = self._still()
        if photo is not None and photo.e_kpa < self.theta:
            self._keep(photo, d.reason)
        self.c.recaptures += 1
        e_final = photo.e_kpa if photo is not None else math.nan
        self.rec.final = photo
        if self.c.recaptures > cfg.max_recaptures:
            raise Stop(False, f"final photo not aligned: E_kpa {e_final:.2f} px ≥ θ {self.theta:g} "
                              f"in {self.c.recaptures} captures (last look {look.e_kpa:.2f} px)")
        logger.info("stage 2 %s: final photo at E_kpa %.2f px ≥ θ %g; going on (%d/%d)", self.target.id, e_final,
                    self.theta, self.c.recaptures, cfg.max_recaptures)
        self.rec.decisions[-1] = "recapture"
        self.c.prev_kind = d.kind

    def _keep(self, photo: Photo | None, reason: str) -> None:
        self.rec.final = photo
        if self.log is not None and photo is not None:
            self.log.e_kpa(photo.e_kpa, self.rec.iterations, "final")
        raise Stop(photo is not None and photo.e_kpa < self.theta, reason if photo is not None else "no photo")

    def _still(self) -> Photo | None:
        """A fresh still, judged at full resolution."""
        rgb = self.capture()
        taken = vehicle_time(self.drone)
        seen_ns = self.log.image_rgb(rgb) if self.log is not None else 0
        res = align_safely(self.align, self.target.image, rgb)
        kf, err = keyflow_of(res)
        self.rec.frames_evaluated += 1
        if self.log is not None:
            self.log.look(iteration=self.rec.iterations, stage="still", e_kpa=err, key_flows=len(kf),
                          decision="aligned" if err < self.theta else "not_aligned",
                          frame=self.rec.frames_evaluated, t_ns=seen_ns)
        return Photo(rgb, kf.astype(np.float32), err, taken)

    def _capture_on_alignment(self) -> None:
        ccfg = self.config.capture
        looks = contextlib.nullcontext(lambda: (self.look_source(), vehicle_time(self.drone)))
        best = self.rec.best_look if self.config.look_is_final else None
        fast = fast_aligner(self.align, self.target.image, ccfg.fast_scale)
        with (self.live() if self.live is not None else looks) as frames:  # the stream is open for the watch
            if self.live is not None:  # frames without capture times: their latency given or probed
                frames, self.rec.video_latency_s = with_capture_times(
                    frames, self.drone, horizontal_shift(fast, self.icfg.min_points),
                    _focal(self.K, self.target.image), ccfg.latency, lambda: vehicle_time(self.drone))
            out = capture_on_alignment(
                lambda: vehicle_time(self.drone), frames, self._still, fast, self.theta, ccfg, best=best,
                servo=self._capture_servo(), min_points=self.icfg.min_points, on_look=self._capture_logger())
        self.rec.frames_evaluated += out.frames_evaluated
        logger.info("stage 2 %s: capture on alignment: %s, %d frames, %d stills", self.target.id, out.reason,
                    out.frames_evaluated, out.stills)
        if out.best is None or not out.best.e_kpa < self.theta:
            self.rec.final = out.best
            raise Stop(False, f"capture on alignment: no photo under θ {self.theta:g} ({out.reason})")
        self._keep(out.best, f"captured on alignment at {out.best.e_kpa:.2f} px ({out.reason})")

    def _capture_logger(self) -> Callable[[np.ndarray, float, int], None]:
        """``on_look`` for one watch: each capture frame and its E_kpa into the flight log."""
        watched = [0]  # capture frames logged so far (Record counts them when the watch ends)

        def on_look(frame: np.ndarray, e: float, key_flows: int) -> None:
            if self.log is None:
                return
            watched[0] += 1
            t_ns = self.log.image_rgb(frame)
            if math.isfinite(e):
                self.log.e_kpa(e, self.rec.iterations, "capture", t_ns=t_ns)
            self.log.look(iteration=self.rec.iterations, stage="capture", e_kpa=e, key_flows=key_flows,
                          decision="watch" if math.isfinite(e) else "no_flow",
                          frame=self.rec.frames_evaluated + watched[0], t_ns=t_ns)

        return on_look

    def _capture_servo(self) -> Callable[[ScaledLook, float], None] | None:
        """``servo`` for one watch, with its own tracked viewpoint; None when it is off or there is no map."""
        ccfg = self.config.capture
        if not ccfg.servo or self.structure is None:
            return None
        tracker = motion.ServoGoal(ccfg.servo_gain, ccfg.max_step_m, ccfg.deadband_m,
                                   drift_gain=ccfg.servo_drift_gain, lead_s=ccfg.servo_lead_s)
        return lambda look, t_cap: self._servo(tracker, look, t_cap)

    def _servo(self, tracker: motion.ServoGoal, look: ScaledLook, t_cap: float) -> None:
        """A small correction from a fast look: the setpoint moves a fraction of the way to where the look
        sees the viewpoint (``motion.ServoGoal``: where the drone was at ``t_cap`` plus the seen error)."""
        ccfg = self.config.capture
        try:
            cmd = self._pose_command(look, seed=self.rec.frames_evaluated, keep_pose=False)
        except LocalizationFailed:
            return
        here = motion.reported_pose(self.drone) if motion.takes_positions(self.drone) else None
        if here is None:
            return
        tel = self.drone.telemetry()
        lag = float(np.clip(tel.time_s - t_cap, 0.0, 1.0)) if math.isfinite(t_cap) else 0.0
        p_then = motion.position_then(self.drone, t_cap, lag)
        if p_then is None:
            return
        p, yaw = here
        step = np.asarray(cmd.d_body, np.float64)  # the seen error's direction in the body frame (the step
        n = float(np.linalg.norm(step))              # is capped; the error's size is cmd.error_m)
        error_ned = geometry.frd_to_ned(step * (cmd.error_m / n), yaw) if n > 0 else np.zeros(3)
        d_yaw = ccfg.servo_gain * cmd.error_yaw
        motion.set_gimbal_by(self.drone, ccfg.servo_gain * cmd.e_pitch, self.pcfg.min_pitch_rad)
        goal = tracker.update(p_then, error_ned, t_cap, tel.time_s)
        if goal is None and abs(d_yaw) < self.pcfg.tol_angle:
            return
        goal = tracker.goal if goal is None else goal
        logger.debug("stage 2 servo: seen %.1f cm (frd %s), yaw %.2f°, lag %.2f s, goal %s cm from here",
                     cmd.error_m * 100, np.round(cmd.error_frd * 100, 1), math.degrees(cmd.error_yaw), lag,
                     np.round((goal - p) * 100, 1))
        if self.log is not None:
            self.log.command("position_capture", position_ned=goal.tolist(), yaw=yaw + d_yaw, lag_s=lag,
                             error_m=cmd.error_m, e_kpa=look.e_kpa)
        self.drone.send_position_ned(goal, float(geometry.wrap_angle(yaw + d_yaw)))


def _focal(K: Intrinsics | None, frame: np.ndarray) -> float:
    """The focal length (px): the intrinsics', else a 80° field of view's across the frame."""
    return K.fx if K is not None else 0.6 * frame.shape[1]


def _center(K: Intrinsics | None, frame: np.ndarray) -> tuple[float, float]:
    if K is not None:
        return (K.cx, K.cy)
    h, w = frame.shape[:2]
    return ((w - 1) / 2.0, (h - 1) / 2.0)
