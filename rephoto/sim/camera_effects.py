"""What a moving camera adds to a render: motion blur and rolling shutter, from the camera's motion.

``camera_motion(state)`` reads the camera's pose and its linear and angular velocity (camera frame,
OpenCV axes) from a vehicle snapshot. ``motion_blur`` and ``rolling_shutter`` are pure functions on
uint8 H×W×3 RGB images: each pixel moves with the image velocity of a static scene point seen by a
moving camera (the point-feature interaction matrix, Chaumette & Hutchinson 2006), at the pixel's depth
(an H×W depth map from the renderer, or one nominal depth).

For normalized coordinates (u, v) = ((x - cx)/fx, (y - cy)/fy), depth Z, camera velocity v and angular
velocity w (camera frame):

    u' = (-vx + u vz)/Z + u v wx - (1 + u²) wy + v wz
    v' = (-vy + v vz)/Z + (1 + v²) wx - u v wy - u wz

and the pixel velocity is (fx u', fy v'). A camera moving right (+x) sees the scene move left.
Vibration and gimbal lag are not modelled here: the vehicle puts them in the camera pose.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from rephoto.errors import ConfigError, RenderError
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.vehicle import VehicleState

FAR_M = 1e3  # depth given to sky and invalid depth-map pixels
MIN_SHIFT_PX = 1.0 / 32.0  # below this largest displacement (the remap's resolution) an effect does nothing
MAX_BLUR_SAMPLES = 27  # sub-exposures averaged for motion blur (a power of 3: 2 remaps per factor 3)
_MAX_STRIDE = 4


@dataclass(frozen=True)
class CameraMotion:
    """The camera at one instant: vehicle time, world-to-camera pose, camera-frame velocities.

    ``v_cam`` (3,) m/s and ``w_cam`` (3,) rad/s are the camera's linear and angular velocity in its
    own frame (x right, y down, z forward).
    """

    time_s: float
    pose: Pose
    v_cam: np.ndarray
    w_cam: np.ndarray

    def __post_init__(self) -> None:
        for name in ("v_cam", "w_cam"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ConfigError(f"CameraMotion.{name}: must be 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, a)
        object.__setattr__(self, "time_s", float(self.time_s))

    @classmethod
    def at_rest(cls, pose: Pose, time_s: float = math.nan) -> CameraMotion:
        return cls(time_s, pose, np.zeros(3), np.zeros(3))


def camera_motion(state: VehicleState) -> CameraMotion:
    """The camera's motion from a vehicle snapshot.

    ``v_cam = R v_ned`` with R the pose's world(NED)-to-camera rotation. The angular velocity is the
    vehicle's yaw rate about NED down, ``w_cam = R (0, 0, yaw_rate)``: the gimbal removes the body's
    roll and pitch rates (what it leaves is in ``state.camera_residual``, already in the pose).
    """
    pose = state.camera_pose()
    v_cam = pose.R @ np.asarray(state.velocity_ned, dtype=np.float64)
    w_cam = pose.R @ np.array([0.0, 0.0, float(state.yaw_rate)])
    return CameraMotion(float(state.time_s), pose, v_cam, w_cam)


# ---- image motion ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _grids(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> dict[str, np.ndarray]:
    """Read-only float32 H×W grids: pixel x, y; normalized u, v; u v, 1 + u², 1 + v²."""
    X, Y = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    u = (X - np.float32(cx)) / np.float32(fx)
    v = (Y - np.float32(cy)) / np.float32(fy)
    out = {"x": X, "y": Y, "u": u, "v": v, "uv": u * v, "u2": 1.0 + u * u, "v2": 1.0 + v * v}
    for a in out.values():
        a.setflags(write=False)
    return out


def _grids_for(K: Intrinsics) -> dict[str, np.ndarray]:
    return _grids(float(K.fx), float(K.fy), float(K.cx), float(K.cy), int(K.width), int(K.height))


def _check_image(rgb: np.ndarray, K: Intrinsics, depth_m: np.ndarray | float) -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise RenderError(
            f"camera effects: rgb must be uint8 H×W×3, got shape {getattr(rgb, 'shape', None)} "
            f"dtype {getattr(rgb, 'dtype', None)}"
        )
    if rgb.shape[:2] != (K.height, K.width):
        raise RenderError(f"camera effects: image {rgb.shape[:2]} does not match intrinsics {(K.height, K.width)}")
    _check_depth(K, depth_m)


def _check_depth(K: Intrinsics, depth_m: np.ndarray | float) -> None:
    if isinstance(depth_m, np.ndarray) and depth_m.ndim != 0:
        if depth_m.shape != (K.height, K.width) or not np.issubdtype(depth_m.dtype, np.floating):
            raise RenderError(
                f"camera effects: depth must be a float H×W {(K.height, K.width)} map, got {depth_m.shape} "
                f"{depth_m.dtype}"
            )
    elif not (math.isfinite(float(depth_m)) and float(depth_m) > 0):
        raise ConfigError(f"camera effects: nominal depth must be a finite number > 0, got {depth_m!r}")


def _check_duration(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"camera effects: {name} must be a number ≥ 0, got {value!r}")


def _inverse_depth(depth_m: np.ndarray | float) -> np.ndarray | float:
    """1/Z: a float for a scalar depth, float32 H×W for a map (non-finite or ≤ 0 read as FAR_M)."""
    if not isinstance(depth_m, np.ndarray) or depth_m.ndim == 0:
        return 1.0 / float(depth_m)
    z = depth_m.astype(np.float32, copy=False)
    out = np.full(z.shape, 1.0 / FAR_M, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z > 0)
    np.divide(np.float32(1.0), z, out=out, where=valid)
    return out


def image_velocity(K: Intrinsics, motion: CameraMotion, depth_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel velocity (px/s) of static scene points: two float32 H×W arrays (along x, along y).

    ``depth_m``: float H×W metres along the optical axis (non-finite or ≤ 0: far), or a scalar.
    """
    _check_depth(K, depth_m)
    g = _grids_for(K)
    vx, vy, vz = (np.float32(a) for a in motion.v_cam)
    wx, wy, wz = (np.float32(a) for a in motion.w_cam)
    inv_z = _inverse_depth(depth_m)
    du = (g["u"] * vz - vx) * inv_z
    du += g["uv"] * wx - g["u2"] * wy + g["v"] * wz
    dv = (g["v"] * vz - vy) * inv_z
    dv += g["v2"] * wx - g["uv"] * wy - g["u"] * wz
    du *= np.float32(K.fx)
    dv *= np.float32(K.fy)
    return du, dv


_SCRATCH = threading.local()  # per-thread work buffers: fresh megabyte arrays cost page faults each frame


def _scratch(height: int, width: int) -> dict[str, np.ndarray]:
    """This thread's work buffers for an H×W image (reused from frame to frame)."""
    cache = getattr(_SCRATCH, "buffers", None)
    if cache is None or cache["mx"].shape != (height, width):
        cache = {
            "mx": np.empty((height, width), np.float32),
            "my": np.empty((height, width), np.float32),
            "fixed": np.empty((height, width, 2), np.int16),
            "frac": np.empty((height, width), np.uint16),
            "acc": np.empty((height, width, 3), np.float32),
            "sub": np.empty((height, width, 3), np.uint8),
            "mid": np.empty((height, width, 3), np.uint8),
        }
        _SCRATCH.buffers = cache
    return cache


class _Flow:
    """Image velocity du, dv (float32 H×W px/s) on the pixel grid x, y, and its largest magnitude."""

    def __init__(self, K: Intrinsics, motion: CameraMotion, depth_m: np.ndarray | float) -> None:
        g = _grids_for(K)
        self.x, self.y = g["x"], g["y"]
        self.du, self.dv = image_velocity(K, motion, depth_m)
        s = _MAX_STRIDE  # the largest speed only picks the sample count: a subsample will do
        self.top = float(np.sqrt(np.max(self.du[::s, ::s] ** 2 + self.dv[::s, ::s] ** 2)))
        self.buf = _scratch(*self.x.shape)

    def shifted(self, rgb: np.ndarray, t: float | np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """rgb sampled at (x, y) - (du, dv) t: the image ``t`` s later. ``t``: a float, or H×1 per row."""
        b = self.buf
        if np.ndim(t) == 0:
            cv2.scaleAdd(self.du, -float(t), self.x, dst=b["mx"])
            cv2.scaleAdd(self.dv, -float(t), self.y, dst=b["my"])
        else:
            np.subtract(self.x, self.du * t, out=b["mx"])
            np.subtract(self.y, self.dv * t, out=b["my"])
        # Fixed-point maps (1/32 px) remap faster than float ones.
        cv2.convertMaps(b["mx"], b["my"], cv2.CV_16SC2, dstmap1=b["fixed"], dstmap2=b["frac"])
        return cv2.remap(rgb, b["fixed"], b["frac"], cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_REPLICATE)


def _blur_levels(length_px: float) -> int:
    """Levels of three taps: the fewest giving two sub-exposures a pixel, at most MAX_BLUR_SAMPLES."""
    levels = 1
    while 3 ** (levels + 1) <= MAX_BLUR_SAMPLES and 3**levels < 2.0 * length_px + 1.0:
        levels += 1
    return levels


def _blur(rgb: np.ndarray, flow: _Flow, exposure_s: float) -> np.ndarray:
    """The mean of n = 3^levels sub-exposures at the midpoints of n equal slices of the exposure.

    Those times are j T/n for j in -(n-1)/2..(n-1)/2, the sums of d 3^l T/n with d in {-1, 0, 1}
    (balanced ternary), so the mean is taken one level at a time: three taps (the image and two
    remaps) spaced 3^l T/n, coarsest first: 2·levels remaps for n sub-exposures. Composing the
    per-level shifts is exact for uniform image motion and first-order for varying motion.
    """
    length_px = flow.top * exposure_s
    if length_px < MIN_SHIFT_PX:
        return rgb
    levels = _blur_levels(length_px)
    n = 3**levels
    acc, sub = flow.buf["acc"], flow.buf["sub"]
    out = rgb
    for level in reversed(range(levels)):
        step = exposure_s * 3**level / n
        acc[...] = out
        cv2.accumulate(flow.shifted(out, -step, out=sub), acc)
        cv2.accumulate(flow.shifted(out, step, out=sub), acc)
        out = cv2.convertScaleAbs(acc, flow.buf["mid"] if level else None, alpha=1.0 / 3.0)
    return out


def _rolling(rgb: np.ndarray, flow: _Flow, readout_s: float) -> np.ndarray:
    if flow.top * 0.5 * readout_s < MIN_SHIFT_PX:
        return rgb
    h = rgb.shape[0]
    t_rows = (np.arange(h, dtype=np.float32) / np.float32(max(h - 1, 1)) - np.float32(0.5)) * np.float32(readout_s)
    return flow.shifted(rgb, t_rows[:, None])


def motion_blur(
    rgb: np.ndarray, K: Intrinsics, motion: CameraMotion, exposure_s: float, depth_m: np.ndarray | float
) -> np.ndarray:
    """uint8 H×W×3 -> uint8 H×W×3 integrated over an exposure of ``exposure_s`` centred on the render.

    The average of N sub-exposures (remaps) at the midpoints of N equal slices of [-T/2, T/2]; N a
    power of 3 from the largest displacement (two samples a pixel, at most MAX_BLUR_SAMPLES), taken
    as 2 log3(N) remaps. Returns ``rgb`` itself when nothing moves by MIN_SHIFT_PX.
    ``depth_m``: float H×W metres along the optical axis, or a scalar nominal depth.
    """
    _check_image(rgb, K, depth_m)
    _check_duration("exposure_s", exposure_s)
    if exposure_s == 0:
        return rgb
    return _blur(rgb, _Flow(K, motion, depth_m), exposure_s)


def rolling_shutter(
    rgb: np.ndarray, K: Intrinsics, motion: CameraMotion, readout_s: float, depth_m: np.ndarray | float
) -> np.ndarray:
    """uint8 H×W×3 -> uint8 H×W×3 read out top to bottom over ``readout_s``, centred on the render.

    Row r is exposed at t_r = (r/(H-1) - 0.5) readout_s; each pixel is moved by its image velocity
    times t_r (one remap). Returns ``rgb`` itself when nothing moves by MIN_SHIFT_PX.
    ``depth_m``: float H×W metres along the optical axis, or a scalar nominal depth.
    """
    _check_image(rgb, K, depth_m)
    _check_duration("readout_s", readout_s)
    if readout_s == 0:
        return rgb
    return _rolling(rgb, _Flow(K, motion, depth_m), readout_s)


def apply_motion_effects(
    rgb: np.ndarray,
    K: Intrinsics,
    motion: CameraMotion,
    exposure_s: float,
    readout_s: float,
    depth_m: np.ndarray | float,
) -> np.ndarray:
    """``motion_blur`` then ``rolling_shutter`` (one image-velocity field): what happens before the
    sensor's noise. uint8 H×W×3 -> uint8 H×W×3, ``rgb`` itself when nothing moves enough."""
    _check_image(rgb, K, depth_m)
    _check_duration("exposure_s", exposure_s)
    _check_duration("readout_s", readout_s)
    if exposure_s == 0 and readout_s == 0:
        return rgb
    flow = _Flow(K, motion, depth_m)
    return _rolling(_blur(rgb, flow, exposure_s), flow, readout_s)
