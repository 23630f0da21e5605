"""Drone-frame calibration of an SfM map (paper Eq. 1–2).

Four shots are localized in the map: the original view and views after moving +1 m right, +1 m up and
+1 m forward along the drone's own axes. Their camera centres in SfM coordinates give (Eq. 1)

    M [e_right e_up e_forward] + X_o = [X_right X_up X_forward],   i.e. M = [X_r − X_o, X_u − X_o, X_f − X_o] / d

with ``d`` the step length in metres (1 by default). SfM has no metric scale, so M is a scaled
orthonormal matrix, M = s·R: ``s`` is SfM units per metre. Then (Eq. 2) a centre X_old found in the map
is, in metres in the drone frame anchored at the original shot,

    X_new = inv(M) (X_old − X_o) = Rᵀ (X_old − X_o) / s.

**Axis order.** The drone frame here is the paper's: columns (right, up, forward), metres. This frame is
*left-handed* (right × up = backward), so in a right-handed SfM world R has det −1; that is expected
and checked, not "fixed". ``ruf_to_frd`` / ``frd_to_ruf`` convert to the right-handed body FRD axes
(forward, right, down) that the vehicle and ``rephoto.geometry`` use.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rephoto.errors import ConfigError, InputFileError
from rephoto.geometry import Pose

logger = logging.getLogger(__name__)

CALIBRATION_FILE = "calibration.json"
# FRD components of a RUF vector: forward = f, right = r, down = −u.
_FRD_FROM_RUF = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def ruf_to_frd(v_ruf: np.ndarray) -> np.ndarray:
    """Vectors (…×3) from drone (right, up, forward) to body FRD (forward, right, down)."""
    return np.asarray(v_ruf, dtype=np.float64) @ _FRD_FROM_RUF.T


def frd_to_ruf(v_frd: np.ndarray) -> np.ndarray:
    """Vectors (…×3) from body FRD to drone (right, up, forward)."""
    return np.asarray(v_frd, dtype=np.float64) @ _FRD_FROM_RUF


@dataclass(frozen=True)
class DroneFrameCalibration:
    """M = s·R and X_o from Eq. 1, with the fit residual.

    ``R`` (3×3) maps drone RUF axes to SfM axes (its columns are the SfM directions of right, up,
    forward); ``s`` is SfM units per metre; ``X_o`` (3,) the original camera centre in SfM coordinates.
    ``residual_m`` is the RMS distance, in metres, between the measured shot centres and those the
    fitted s·R predicts; ``max_residual_m`` the largest of the three.
    """

    s: float
    R: np.ndarray
    X_o: np.ndarray
    residual_m: float
    max_residual_m: float
    step_m: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "X_o", np.asarray(self.X_o, dtype=np.float64).reshape(3))

    @property
    def M(self) -> np.ndarray:
        return self.s * self.R

    def to_drone(self, X_old: np.ndarray) -> np.ndarray:
        """Eq. 2: N×3 (or 3,) SfM points to metres in the drone RUF frame."""
        X = np.asarray(X_old, dtype=np.float64)
        return (X - self.X_o) @ self.R / self.s

    def from_drone(self, X_new: np.ndarray) -> np.ndarray:
        """Inverse of ``to_drone``: N×3 (or 3,) drone RUF metres to SfM coordinates."""
        return np.asarray(X_new, dtype=np.float64) @ (self.s * self.R).T + self.X_o

    def vector_to_drone(self, v_sfm: np.ndarray) -> np.ndarray:
        """Directions or displacements (…×3) in SfM units to drone RUF metres (no offset)."""
        return np.asarray(v_sfm, dtype=np.float64) @ self.R / self.s

    def camera_in_drone_frame(self, pose: Pose) -> tuple[np.ndarray, float, float]:
        """A map pose (world→camera in SfM) as (centre RUF metres, yaw, pitch) in the drone frame.

        ``yaw`` is the optical axis' heading from forward toward right (the NED yaw sense), ``pitch``
        its elevation, positive up (the gimbal convention). Radians.
        """
        centre = self.to_drone(pose.center)
        axis_sfm = pose.R.T @ np.array([0.0, 0.0, 1.0])
        d = axis_sfm @ self.R  # unit direction in RUF (R orthonormal)
        yaw = float(np.arctan2(d[0], d[2]))
        pitch = float(np.arctan2(d[1], np.hypot(d[0], d[2])))
        return centre, yaw, pitch

    def to_json(self) -> dict:
        return {
            "axes": "right,up,forward",
            "s": self.s,
            "R": self.R.tolist(),
            "X_o": self.X_o.tolist(),
            "residual_m": self.residual_m,
            "max_residual_m": self.max_residual_m,
            "step_m": self.step_m,
        }

    @classmethod
    def from_json(cls, d: dict) -> DroneFrameCalibration:
        return cls(
            float(d["s"]), np.array(d["R"]), np.array(d["X_o"]), float(d["residual_m"]),
            float(d["max_residual_m"]), float(d.get("step_m", 1.0)),
        )


def solve_calibration(
    X_o: np.ndarray, X_right: np.ndarray, X_up: np.ndarray, X_forward: np.ndarray, step_m: float = 1.0
) -> DroneFrameCalibration:
    """Solve Eq. 1 for M = s·R from four camera centres (each (3,), SfM coordinates), after moves of
    ``step_m`` right, up and forward. See ``solve_calibration_moves`` for any three moves."""
    if step_m <= 0:
        raise ConfigError(f"calibration step_m must be positive, got {step_m}")
    return solve_calibration_moves(X_o, [X_right, X_up, X_forward], step_m * np.eye(3), step_m)


def solve_calibration_moves(
    X_o: np.ndarray, X_ends: list[np.ndarray], moves_ruf: np.ndarray, step_m: float | None = None
) -> DroneFrameCalibration:
    """Eq. 1 for any three independent known moves: ``M D = [X_1 − X_o, X_2 − X_o, X_3 − X_o]``.

    ``moves_ruf``: 3×3, row i the i-th move in drone RUF metres (±right, ±up, ±forward, any length);
    ``X_ends``: the three camera centres after them (SfM). R is the orthonormal matrix closest to
    M = ΔX D⁻¹ (orthogonal Procrustes, det kept as measured: −1 for the left-handed RUF frame in a
    right-handed world); s = tr(Rᵀ M)/3 is the least-squares scale. The residual is each move's miss
    ‖ΔX_i − s R d_i‖ / s in metres. Raises ConfigError for degenerate moves or shots.
    """
    X_o = np.asarray(X_o, dtype=np.float64).reshape(3)
    D = np.asarray(moves_ruf, dtype=np.float64).reshape(3, 3).T  # columns: the moves
    d_sv = np.linalg.svd(D, compute_uv=False)
    if d_sv[0] <= 0 or d_sv[2] / d_sv[0] < 0.2:
        raise ConfigError(f"calibration moves are not independent: {D.T.round(3).tolist()} (RUF metres)")
    dX = np.stack([np.asarray(x, dtype=np.float64).reshape(3) - X_o for x in X_ends], axis=1)
    M = dX @ np.linalg.inv(D)
    U, S, Vt = np.linalg.svd(M)
    if S[0] <= 0 or S[2] / S[0] < 0.2:
        raise ConfigError(
            f"calibration shots are degenerate: singular values of M are {S.round(4).tolist()} "
            "(a shot was not localized correctly, or a move was not flown)"
        )
    R = U @ Vt
    s = float(np.trace(R.T @ M) / 3.0)
    miss = np.linalg.norm(dX - s * R @ D, axis=0) / s  # metres, per move
    residual = float(np.sqrt(np.mean(miss**2)))
    if np.linalg.det(R) > 0:
        logger.warning("calibration: R has det +1; the RUF drone frame is left-handed, expected det -1")
    logger.info("drone-frame calibration: s=%.4f SfM units/m, residual %.3f m", s, residual)
    step = float(np.linalg.norm(D, axis=0).max()) if step_m is None else float(step_m)
    return DroneFrameCalibration(s, R, X_o, residual, float(miss.max()), step)


def calibrate_from_poses(
    original: Pose, right: Pose, up: Pose, forward: Pose, step_m: float = 1.0
) -> DroneFrameCalibration:
    """``solve_calibration`` on the centres of four localized world→camera poses."""
    return solve_calibration(original.center, right.center, up.center, forward.center, step_m)


def save_calibration(calib: DroneFrameCalibration, map_version_dir: Path) -> Path:
    """Write ``calibration.json`` into a map version folder; return its path."""
    path = Path(map_version_dir) / CALIBRATION_FILE
    tmp = path.with_suffix(".json.part")
    tmp.write_text(json.dumps(calib.to_json(), indent=2))
    tmp.replace(path)
    return path


def load_calibration(map_version_dir: Path) -> DroneFrameCalibration:
    path = Path(map_version_dir) / CALIBRATION_FILE
    if not path.is_file():
        raise InputFileError(f"{path}: no drone-frame calibration stored with this map")
    try:
        return DroneFrameCalibration.from_json(json.loads(path.read_text()))
    except (ValueError, KeyError, TypeError) as e:
        raise InputFileError(f"{path}: malformed calibration ({e})") from e
