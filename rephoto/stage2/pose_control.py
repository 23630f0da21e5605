"""Metric 6-DoF fine controller of Stage 2 (beyond the paper): key flow + the target's 3D structure -> PnP.

The paper's interleaved controller searches six directions in keypoint space and flies one at a
time. Here the same dense flow is turned into a metric pose and all axes are commanded at once:

1. **Target structure** (``target_structure``, once per target): the map points projected into the
   target view (its registered map pose and intrinsics), keeping in each ``cell_px`` cell only the
   points near the nearest depth (a coarse z-buffer against points seen through a wall): pixels
   ``uv`` M×2 on the target grid and their 3D points ``X`` M×3 (map frame).
2. **Correspondences** (``correspondences``): the dense flow carries each ``uv`` into the current
   image (``x_current = x_target + flow``); the backward flow must bring it back within ``max_fb_px``
   (a forward–backward check). Without a dense flow (an aligner that only gives key flow), each key
   flow's target end takes the 3D point of the nearest ``uv`` within ``match_px``.
3. **Pose** (``estimate_pose``): RANSAC PnP (OpenCV, SQPnP) then Levenberg–Marquardt on the inliers:
   the current camera's map pose. Zero flow gives back the target pose, so biases of the map pose
   of the target cancel: the loop drives the *image* to the target image.
4. **Command** (``pose_command``): both poses in the calibrated drone frame (metres, ``drone_state``);
   fly ``gain`` of the position error in one step of ``step_s`` (capped at ``max_speed_m_s``), turn
   ``yaw_gain`` of the yaw error at the same time, and set the gimbal pitch to the reported pitch plus
   the pitch error.

Pure maths, no I/O; ``rephotograph`` runs the loop.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from rephoto import geometry
from rephoto.errors import LocalizationFailed, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1.calibration import DroneFrameCalibration
from rephoto.stage1.coarse import body_velocity, drone_state

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class PoseControlConfig:
    """Constants of the 6-DoF fine controller."""

    gain: float = 0.8  # fraction of the position error flown per step
    yaw_gain: float = 0.8  # fraction of the yaw error turned per step
    step_s: float = 1.0  # how long one velocity / yaw-rate setpoint is held (vehicle s)
    max_speed_m_s: float = 0.3
    max_yaw_rate: float = 0.3  # rad/s
    min_pitch_rad: float = math.radians(0.05)  # smaller gimbal corrections are not sent
    # done below θ once the estimated error is this small, at once below fine_frac·θ, or after
    # ``patience`` looks below θ without a new best E_kpa
    tol_m: float = 0.01
    tol_angle: float = math.radians(0.1)
    fine_frac: float = 0.3
    patience: int = 5
    # fly each step as a position setpoint (reported position + the body-frame step, heading + the yaw
    # step) held for ``step_s``, when the drone takes position setpoints: exact for small steps, where a
    # velocity held for one second covers only part of the way (acceleration limits, braking)
    position_steps: bool = True
    # structure and PnP
    cell_px: int = 8
    depth_slack: float = 0.1  # keep points within this fraction of the cell's nearest depth
    max_fb_px: float = 1.5
    match_px: float = 3.0
    ransac_px: float = 2.0
    min_correspondences: int = 12
    min_inliers: int = 10
    min_inlier_ratio: float = 0.3
    max_step_m: float = 1.5  # a larger estimated error is not trusted (bad PnP)

    def __post_init__(self) -> None:
        checks = {
            "gain": 0 < self.gain <= 1.2,
            "yaw_gain": 0 < self.yaw_gain <= 1.2,
            "step_s": self.step_s > 0,
            "max_speed_m_s": self.max_speed_m_s > 0,
            "max_yaw_rate": self.max_yaw_rate > 0,
            "min_pitch_rad": self.min_pitch_rad >= 0,
            "tol_m": self.tol_m > 0,
            "tol_angle": self.tol_angle > 0,
            "fine_frac": 0 < self.fine_frac <= 1,
            "patience": self.patience >= 1,
            "cell_px": self.cell_px >= 1,
            "depth_slack": self.depth_slack >= 0,
            "max_fb_px": self.max_fb_px > 0,
            "match_px": self.match_px > 0,
            "ransac_px": self.ransac_px > 0,
            "min_correspondences": self.min_correspondences >= 6,
            "min_inliers": self.min_inliers >= 4,
            "min_inlier_ratio": 0 <= self.min_inlier_ratio <= 1,
            "max_step_m": self.max_step_m > 0,
        }
        check_fields(self, checks)


@dataclass(frozen=True)
class TargetStructure:
    """Map points visible in the target view: ``uv`` M×2 target pixels, ``X`` M×3 map points."""

    uv: np.ndarray
    X: np.ndarray
    pose: Pose
    K: Intrinsics

    def __len__(self) -> int:
        return len(self.uv)


@dataclass(frozen=True)
class PoseEstimate:
    """The current camera's map pose from PnP; counts of correspondences and RANSAC inliers."""

    pose: Pose
    n_correspondences: int
    n_inliers: int
    reprojection_px: float


@dataclass(frozen=True)
class PoseCommand:
    """One step: ``v_body`` (3,) m/s FRD, ``yaw_rate`` rad/s, held ``hold_s``; gimbal pitch error
    ``e_pitch`` (rad, positive up); the errors it was made from (drone frame, metres / radians)."""

    v_body: np.ndarray
    yaw_rate: float
    hold_s: float
    e_pitch: float
    error_m: float
    error_yaw: float
    error_frd: np.ndarray
    d_body: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the same step as a move (m, FRD)
    d_yaw: float = 0.0  # and as a turn (rad)

    def converged(self, cfg: PoseControlConfig) -> bool:
        return (self.error_m <= cfg.tol_m and abs(self.error_yaw) <= cfg.tol_angle
                and abs(self.e_pitch) <= cfg.tol_angle)


def target_structure(points: np.ndarray, target_pose: Pose, K: Intrinsics,
                     cfg: PoseControlConfig | None = None) -> TargetStructure:
    """The map points (N×3) seen in the target view, with a coarse z-buffer against hidden ones."""
    cfg = cfg or PoseControlConfig()
    X = np.asarray(points, np.float64).reshape(-1, 3)
    uv, z = geometry.project(X, target_pose, K)
    ok = (z > 1e-6) & np.all(np.isfinite(uv), axis=1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= K.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= K.height - 1)
    uv, z, X = uv[ok], z[ok], X[ok]
    if len(uv):
        cols = math.ceil(K.width / cfg.cell_px)
        cell = (uv[:, 1] // cfg.cell_px).astype(np.int64) * cols + (uv[:, 0] // cfg.cell_px).astype(np.int64)
        nearest = np.full(cell.max() + 1, np.inf)
        np.minimum.at(nearest, cell, z)
        keep = z <= nearest[cell] * (1.0 + cfg.depth_slack)
        uv, X = uv[keep], X[keep]
    log.debug("target structure: %d of %d map points", len(uv), len(points))
    return TargetStructure(uv, X, target_pose, K)


def _sample(field: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (N×2) of an H×W×2 field at N×2 pixel positions (border clamped)."""
    m = uv.astype(np.float32).reshape(-1, 1, 2)
    out = cv2.remap(np.ascontiguousarray(field, np.float32), m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 2).astype(np.float64)


def correspondences(structure: TargetStructure, result: object,
                    cfg: PoseControlConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(current pixels N×2, map points N×3) from an aligner result (``flow``/``flow_bw`` or ``keyflow``)."""
    cfg = cfg or PoseControlConfig()
    if len(structure) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3))
    flow = getattr(result, "flow", None)
    K = structure.K
    if isinstance(flow, np.ndarray) and flow.shape[:2] == (K.height, K.width) and flow.ndim == 3:
        uv_c = structure.uv + _sample(flow, structure.uv)
        ok = np.all(np.isfinite(uv_c), axis=1)
        bw = getattr(result, "flow_bw", None)
        if isinstance(bw, np.ndarray) and bw.ndim == 3:
            h, w = bw.shape[:2]
            inside = (uv_c[:, 0] >= 0) & (uv_c[:, 0] <= w - 1) & (uv_c[:, 1] >= 0) & (uv_c[:, 1] <= h - 1)
            back = uv_c + _sample(bw, np.clip(uv_c, 0, [w - 1, h - 1]))
            ok &= inside & (np.linalg.norm(back - structure.uv, axis=1) <= cfg.max_fb_px)
        return uv_c[ok], structure.X[ok]
    kf = np.asarray(getattr(result, "keyflow", np.zeros((0, 4))), np.float64).reshape(-1, 4)
    if not len(kf):
        return np.zeros((0, 2)), np.zeros((0, 3))
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(structure.uv).query(kf[:, :2], k=1, distance_upper_bound=cfg.match_px)
    ok = np.isfinite(dist)
    return kf[ok, 2:4], structure.X[idx[ok]]


def estimate_pose(uv_current: np.ndarray, X: np.ndarray, K: Intrinsics, guess: Pose | None = None,
                  cfg: PoseControlConfig | None = None, seed: int = 0) -> PoseEstimate:
    """RANSAC PnP + LM refinement: the current camera's pose. Raises LocalizationFailed when unsure."""
    cfg = cfg or PoseControlConfig()
    uv = np.ascontiguousarray(uv_current, np.float64).reshape(-1, 2)
    Xw = np.ascontiguousarray(X, np.float64).reshape(-1, 3)
    n = len(uv)
    if n < cfg.min_correspondences:
        raise LocalizationFailed(f"6-DoF: only {n} 2D–3D correspondences (< {cfg.min_correspondences})")
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(Xw, uv, K.K, None, iterationsCount=300,
                                             reprojectionError=cfg.ransac_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None:
        raise LocalizationFailed(f"6-DoF: PnP RANSAC found no pose from {n} correspondences")
    inl = inl.reshape(-1)
    if len(inl) < cfg.min_inliers or len(inl) < cfg.min_inlier_ratio * n:
        raise LocalizationFailed(f"6-DoF: {len(inl)} PnP inliers of {n} (need {cfg.min_inliers}, "
                                 f"ratio {cfg.min_inlier_ratio:g})")
    rvec, tvec = cv2.solvePnPRefineLM(Xw[inl], uv[inl], K.K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    pose = Pose(R, tvec.reshape(3))
    proj, _ = geometry.project(Xw[inl], pose, K)
    err = float(np.linalg.norm(proj - uv[inl], axis=1).mean())
    return PoseEstimate(pose, n, len(inl), err)


def pose_command(calibration: DroneFrameCalibration, target_pose: Pose, current_pose: Pose,
                 cfg: PoseControlConfig | None = None) -> PoseCommand:
    """The all-axes setpoint that moves ``current_pose`` towards ``target_pose`` (map poses)."""
    cfg = cfg or PoseControlConfig()
    tgt = drone_state(calibration, target_pose)
    cur = drone_state(calibration, current_pose)
    e = np.array([tgt["x"] - cur["x"], tgt["y"] - cur["y"], tgt["z"] - cur["z"]])
    e_yaw = float(geometry.wrap_angle(tgt["yaw"] - cur["yaw"]))
    e_pitch = float(geometry.wrap_angle(tgt["pitch"] - cur["pitch"]))
    dist = float(np.linalg.norm(e))
    v = cfg.gain * e / cfg.step_s
    speed = float(np.linalg.norm(v))
    if speed > cfg.max_speed_m_s:
        v *= cfg.max_speed_m_s / speed
    rate = float(np.clip(cfg.yaw_gain * e_yaw / cfg.step_s, -cfg.max_yaw_rate, cfg.max_yaw_rate))
    # yaw turns during the step: the velocity is given in the body frame at the step's mid-heading
    v_body = body_velocity(v, cur["yaw"] + 0.5 * rate * cfg.step_s)
    d_body = body_velocity(v * cfg.step_s, cur["yaw"])  # (v already capped: at most max_speed·step_s)
    return PoseCommand(v_body, rate, cfg.step_s, e_pitch, dist, e_yaw, e, d_body, rate * cfg.step_s)
