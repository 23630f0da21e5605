"""Poses, intrinsics, projection and frame conversions: the only place for them.

Conventions (see DESIGN.md):
- A ``Pose`` is world-to-camera, ``x_cam = R @ x_world + t``, OpenCV camera axes (x right, y down,
  z forward). This is COLMAP's ``cam_from_world``.
- The simulator world is local NED (x north, y east, z down, metres), origin at the site's home point
  on the ground. The vehicle body is FRD. Foxglove uses ENU.
- Angles are radians. Pixel centres sit at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from rephoto.errors import InputFileError

# Constant rotation between the body FRD axes (gimbal at zero) and the OpenCV optical axes:
# optical x = body right (y), optical y = body down (z), optical z = body forward (x).
R_OPTICAL_FROM_FRD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
# NED <-> ENU swaps x/y and flips z; the matrix is its own inverse.
R_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _as_points(x: np.ndarray, dim: int, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"{name} must be N×{dim}, got shape {x.shape}")
    return x


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an undistorted camera, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view in radians."""
        f = 0.5 * width / np.tan(0.5 * hfov)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov(self) -> float:
        return float(2.0 * np.arctan(0.5 * self.width / self.fx))

    def zoomed(self, factor: float) -> Intrinsics:
        """Same sensor, focal length multiplied by ``factor``."""
        return Intrinsics(self.fx * factor, self.fy * factor, self.cx, self.cy, self.width, self.height)

    def scaled(self, sx: float, sy: float | None = None) -> Intrinsics:
        """Intrinsics of the image resized by (sx, sy), with pixel centres at integers."""
        sy = sx if sy is None else sy
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            round(self.width * sx),
            round(self.height * sy),
        )


@dataclass(frozen=True)
class Pose:
    """World-to-camera rigid transform: x_cam = R x_world + t."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_center(cls, R: np.ndarray, center: np.ndarray) -> Pose:
        R = np.asarray(R, dtype=np.float64)
        return cls(R, -R @ np.asarray(center, dtype=np.float64))

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Pose:
        T = np.asarray(T, dtype=np.float64)
        return cls(T[:3, :3], T[:3, 3])

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)

    def compose(self, other: Pose) -> Pose:
        """``self ∘ other``: first apply ``other``, then ``self``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def transform(self, points_world: np.ndarray) -> np.ndarray:
        """N×3 world points to N×3 camera points."""
        X = _as_points(points_world, 3, "points_world")
        return X @ self.R.T + self.t


def project(points_world: np.ndarray, pose: Pose, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project N×3 world points. Returns (N×2 pixel coordinates, N depths along the optical axis)."""
    Xc = pose.transform(points_world)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K.fx * Xc[:, 0] / z + K.cx
        v = K.fy * Xc[:, 1] / z + K.cy
    return np.stack([u, v], axis=1), z


def backproject(uv: np.ndarray, depth: np.ndarray, pose: Pose, K: Intrinsics) -> np.ndarray:
    """N×2 pixels with N depths (along the optical axis) to N×3 world points."""
    uv = _as_points(uv, 2, "uv")
    depth = np.asarray(depth, dtype=np.float64).reshape(-1)
    x = (uv[:, 0] - K.cx) / K.fx * depth
    y = (uv[:, 1] - K.cy) / K.fy * depth
    Xc = np.stack([x, y, depth], axis=1)
    return (Xc - pose.t) @ pose.R


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def relative_pose(pose_a: Pose, pose_b: Pose) -> Pose:
    """Transform from camera a to camera b: x_b = R x_a + t."""
    return pose_b.compose(pose_a.inverse())


def fundamental_from_poses(K_a: Intrinsics, pose_a: Pose, K_b: Intrinsics, pose_b: Pose) -> np.ndarray:
    """F with x_b^T F x_a = 0 for homogeneous pixels x_a in image a and x_b in image b."""
    rel = relative_pose(pose_a, pose_b)
    E = skew(rel.t) @ rel.R
    F = np.linalg.inv(K_b.K).T @ E @ np.linalg.inv(K_a.K)
    return F / np.linalg.norm(F)


def sampson_error(F: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """First-order geometric error (pixels) of correspondences under F, one value per pair."""
    a = np.c_[_as_points(uv_a, 2, "uv_a"), np.ones(len(uv_a))]
    b = np.c_[_as_points(uv_b, 2, "uv_b"), np.ones(len(uv_b))]
    Fa = a @ F.T
    Ftb = b @ F
    num = np.sum(b * Fa, axis=1)
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def flow_from_depth(
    depth_a: np.ndarray, pose_a: Pose, K_a: Intrinsics, pose_b: Pose, K_b: Intrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Dense flow on image a's grid to image b: x_b = x_a + flow[y, x].

    ``depth_a`` is H×W metric depth along the optical axis (0 or inf where nothing was hit).
    Returns (H×W×2 float32 flow, H×W bool valid), valid where the point has depth and lands in
    front of camera b. Occlusion in b is not checked here.
    """
    if depth_a.shape != (K_a.height, K_a.width):
        raise ValueError(f"depth_a must be {K_a.height}×{K_a.width}, got {depth_a.shape}")
    h, w = depth_a.shape
    ys, xs = np.mgrid[0:h, 0:w]
    uv = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    d = depth_a.ravel().astype(np.float64)
    has_depth = np.isfinite(d) & (d > 0)
    X = backproject(uv, np.where(has_depth, d, 1.0), pose_a, K_a)
    uv_b, z_b = project(X, pose_b, K_b)
    valid = has_depth & (z_b > 1e-6)
    flow = np.where(valid[:, None], uv_b - uv, 0.0).reshape(h, w, 2).astype(np.float32)
    return flow, valid.reshape(h, w)


def ray_triangles(origin: np.ndarray, direction: np.ndarray, triangles: np.ndarray) -> tuple[float, int]:
    """First hit of a ray (origin (3,), direction (3,)) on T×3×3 triangles (Möller–Trumbore).

    Returns (distance along ``direction`` in its own units, triangle index), or (inf, -1) on a miss.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    tris = np.asarray(triangles, dtype=np.float64)
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - v0
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    if not hit.any():
        return float("inf"), -1
    i = int(np.argmin(np.where(hit, t, np.inf)))
    return float(t[i]), i


# ---- rotations and frames -------------------------------------------------------------------


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ned_from_frd(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body FRD to local NED rotation from aerospace ZYX Euler angles (as MAVLink ATTITUDE)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def euler_from_ned_frd(R_ned_from_frd: np.ndarray) -> tuple[float, float, float]:
    """Inverse of ``ned_from_frd``: (roll, pitch, yaw)."""
    yaw, pitch, roll = Rotation.from_matrix(R_ned_from_frd).as_euler("ZYX")
    return float(roll), float(pitch), float(yaw)


def camera_pose_from_vehicle(
    position_ned: np.ndarray,
    yaw: float,
    gimbal_pitch: float = 0.0,
    roll: float = 0.0,
    pitch: float = 0.0,
    camera_offset_frd: np.ndarray | None = None,
) -> Pose:
    """World-to-camera pose of a camera on a pitch gimbal under a vehicle.

    ``gimbal_pitch`` is positive up (MAVLink gimbal convention), relative to the body. The gimbal
    here stabilises roll and pitch, as on inspection drones: the body's roll and pitch are ignored
    unless passed, so by default the camera's horizon stays level.
    """
    R_ned_from_body = ned_from_frd(roll, pitch, yaw)
    R_ned_from_cam = R_ned_from_body @ rot_y(gimbal_pitch) @ R_OPTICAL_FROM_FRD.T
    center = np.asarray(position_ned, dtype=np.float64).reshape(3)
    if camera_offset_frd is not None:
        center = center + R_ned_from_body @ np.asarray(camera_offset_frd, dtype=np.float64)
    return Pose.from_center(R_ned_from_cam.T, center)


def vehicle_from_camera_pose(pose: Pose) -> tuple[np.ndarray, float, float]:
    """Inverse of ``camera_pose_from_vehicle`` for a level body: (position NED, yaw, gimbal pitch)."""
    R_ned_from_gimbal = pose.R.T @ R_OPTICAL_FROM_FRD
    # R_ned_from_gimbal = Rz(yaw) Ry(gimbal_pitch): read both from its first column (the optical axis).
    fwd = R_ned_from_gimbal[:, 0]
    yaw = float(np.arctan2(fwd[1], fwd[0]))
    gimbal_pitch = float(np.arctan2(-fwd[2], np.hypot(fwd[0], fwd[1])))
    return pose.center, yaw, gimbal_pitch


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """Points or vectors (…×3) from local NED to ENU."""
    return np.asarray(v, dtype=np.float64) @ R_ENU_FROM_NED.T


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=np.float64) @ R_ENU_FROM_NED.T


def frd_to_ned(v_frd: np.ndarray, yaw: float, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """Body-frame vectors to NED."""
    return np.asarray(v_frd, dtype=np.float64) @ ned_from_frd(roll, pitch, yaw).T


def ned_to_frd(v_ned: np.ndarray, yaw: float, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    return np.asarray(v_ned, dtype=np.float64) @ ned_from_frd(roll, pitch, yaw)


def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (x, y, z, w), Foxglove's order."""
    return Rotation.from_matrix(R).as_quat()


def matrix_from_quaternion_xyzw(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q).as_matrix()


def enu_pose_of_camera(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """A camera's pose for Foxglove: (position ENU, quaternion xyzw of R_enu_from_optical)."""
    R_enu_from_cam = R_ENU_FROM_NED @ pose.R.T
    return ned_to_enu(pose.center), quaternion_xyzw(R_enu_from_cam)


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi if np.ndim(a) else float((a + np.pi) % (2 * np.pi) - np.pi)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (radians) of the rotation between R_a and R_b."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_error(estimate: Pose, truth: Pose) -> tuple[float, float]:
    """(camera-centre distance, rotation angle in radians) between two poses."""
    return float(np.linalg.norm(estimate.center - truth.center)), rotation_angle(estimate.R, truth.R)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The orthonormal matrix (det +1) closest to M in Frobenius norm."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


@dataclass(frozen=True)
class Similarity:
    """x_dst = s R x_src + t."""

    s: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.s * _as_points(x, 3, "x") @ self.R.T + self.t

    def apply_pose(self, pose: Pose) -> Pose:
        """A world-to-camera pose in the source world, expressed in the destination world."""
        R = pose.R @ self.R.T
        return Pose.from_center(R, self.apply(pose.center)[0])


def umeyama(src: np.ndarray, dst: np.ndarray) -> Similarity:
    """Least-squares similarity mapping N×3 ``src`` onto ``dst`` (Umeyama 1991). Needs N ≥ 3."""
    src = _as_points(src, 3, "src")
    dst = _as_points(dst, 3, "dst")
    if len(src) != len(dst) or len(src) < 3:
        raise ValueError("umeyama needs at least 3 paired points")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s)
    return Similarity(s, R, mu_d - s * R @ mu_s)


def read_strecha_camera(path: str | Path) -> tuple[Intrinsics, Pose]:
    """A Strecha-format camera file (``gt_cameras/<image>.txt``: width height, K, R, t rows):
    (intrinsics, world→camera pose in metres). InputFileError naming the file when it is malformed."""
    try:
        rows = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        w, h = int(rows[0][0]), int(rows[0][1])
        K = np.array(rows[1], dtype=np.float64).reshape(3, 3)
        R = np.array(rows[2], dtype=np.float64).reshape(3, 3)
        t = np.array(rows[3], dtype=np.float64).reshape(3)
    except (OSError, IndexError, ValueError) as e:
        raise InputFileError(f"{path}: malformed camera file ({e})") from e
    return Intrinsics.from_matrix(K, w, h), Pose(R, t)
