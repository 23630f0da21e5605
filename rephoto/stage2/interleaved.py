"""The interleaved drone controller of Stage 2 (paper §III-B.2, Eq. 9–11), pure maths, no I/O.

One control step, ``decide(key_flow, cfg, center)``:

1. ``E_kpa^cur`` (Eq. 3) below the threshold θ (5 px indoors, 10 px outdoors, or the target's own)
   → ``"done"``.
2. Otherwise simulate the six translations in keypoint space: each current keypoint moves by
   ``ΔX^direction`` with ``Shift = α'·E_kpa^cur`` (Eq. 10–11, α' = 0.1), and ``E_kpa^direction``
   (Eq. 9) is the mean distance to the target keypoints after that move.
3. If the smallest ``E_kpa^direction`` is below ``E_kpa^cur`` (by the relative margin
   ``min_gain``), → ``"translate"``: fly that way at ``β·E_kpa^cur`` m/s (β = 0.01), capped at
   ``max_speed_m_s``, for one step of ``step_s``.
4. If no direction lowers it → ``"rotate"``: the caller runs Stage 1 localization and the yaw /
   gimbal-pitch PID only (the rotation-only correction), then calls ``decide`` again.
   With ``interleave=False`` (the translation-only ablation of Table II) step 4 returns
   ``"stuck"`` instead and nothing rotates.

**The forward/backward sign (Eq. 11 against the text).** Flying the camera forward (towards the
scene) moves every keypoint *away from* the principal point: a point at camera coordinates
(X, Y, Z) projects to f·X/Z, and Z shrinks. ``tests/stage2/test_interleaved.py`` checks this on the
real renderer (indoor site, 160×120): after a 0.3 m forward move, depth-backprojected points and
SIFT matches both lie farther from the centre. So the simulated forward flight is
``ΔX^forward = +Shift·(X − X_c)/‖X − X_c‖`` (the text's "moved away from the image centre"), and
backward is the opposite. Eq. 11 as printed has the two swapped; with it, a current view that is
*behind* the target would be told to fly backward. ``InterleavedConfig.forward_sign = +1`` is the
physical choice; ``-1`` reproduces Eq. 11 as printed, for comparison only. Left/right and up/down
follow Eq. 11: flying right shifts keypoints left (−x), flying up shifts them down (+y).

**Directions and frames.** A ``Direction`` is a move of the *camera* along its own axes (forward =
optical axis, right = image x, up = −image y). ``Decision.velocity_frd`` is that move in the
vehicle body frame FRD for the given gimbal pitch (positive up); at gimbal pitch 0 forward is body
+x, right body +y and up body −z.

**Rotation check (an extension, off unless intrinsics are passed).** In the paper's keypoint
model a sideways move shifts every keypoint by the same amount, which is also what a yaw offset
does; so a pure yaw offset first reads as "translate sideways" and the drone slides until parallax
stops the gain (the paper's Fig. 11), and only then rotates. When ``decide`` is given the camera
intrinsics, it also fits the best pure camera rotation to the key flow (Kabsch on bearing vectors)
and answers ``"rotate"`` straight away when that rotation leaves at most
``rotation_explains`` of the error and turns by at least ``min_rotation_rad``. After a rotate step
pass ``prev_kind="rotate"`` so that the check is skipped once, which keeps an ambiguous key flow
(flat wall, sideways offset) from asking for rotations forever.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from rephoto.errors import check_fields
from rephoto.geometry import R_OPTICAL_FROM_FRD, Intrinsics, rot_y
from rephoto.stage2.keyflow import e_kpa

log = logging.getLogger(__name__)

THETA_INDOOR_PX = 5.0
THETA_OUTDOOR_PX = 10.0
_EPS = 1e-9


class Direction(enum.Enum):
    """A simulated translation; the value is the unit move in camera-aligned FRD (gimbal level)."""

    FORWARD = "forward"
    BACKWARD = "backward"
    LEFT = "left"
    RIGHT = "right"
    UP = "up"
    DOWN = "down"

    @property
    def frd(self) -> np.ndarray:
        """Unit vector (3,) in body FRD with the gimbal level: forward +x, right +y, down +z."""
        return np.array(_FRD[self], dtype=np.float64)

    def frd_with_gimbal(self, gimbal_pitch: float = 0.0) -> np.ndarray:
        """Unit vector (3,) in body FRD of this move along the camera's own axes.

        ``gimbal_pitch`` in radians, positive up, as ``geometry.camera_pose_from_vehicle``.
        """
        v_opt = R_OPTICAL_FROM_FRD @ self.frd  # camera-aligned FRD -> optical (x right, y down, z fwd)
        R_body_from_optical = rot_y(gimbal_pitch) @ R_OPTICAL_FROM_FRD.T
        return R_body_from_optical @ v_opt


_FRD = {
    Direction.FORWARD: (1.0, 0.0, 0.0),
    Direction.BACKWARD: (-1.0, 0.0, 0.0),
    Direction.RIGHT: (0.0, 1.0, 0.0),
    Direction.LEFT: (0.0, -1.0, 0.0),
    Direction.UP: (0.0, 0.0, -1.0),
    Direction.DOWN: (0.0, 0.0, 1.0),
}


@dataclass(frozen=True, kw_only=True)
class InterleavedConfig:
    """Constants of the interleaved controller (paper defaults)."""

    theta_px: float | None = None  # E_kpa threshold; None: 5 px indoors, 10 px outdoors
    indoor: bool = True  # site kind, used when theta_px is None
    alpha_shift: float = 0.1  # α' of Eq. 10: Shift = α'·E_kpa^cur
    beta: float = 0.01  # speed = β·E_kpa^cur (m/s per px)
    max_speed_m_s: float = 0.5  # cap on the commanded speed
    step_s: float = 0.5  # how long the caller flies one translate step
    interleave: bool = True  # False: the translation-only ablation (never "rotate", "stuck" instead)
    # +1: forward flight moves keypoints away from the image centre (physics, the paper's text;
    # checked against the renderer). -1: Eq. 11 as printed. See the module docstring.
    forward_sign: float = 1.0
    min_gain: float = 0.0  # a direction must lower E_kpa by more than this fraction of E_kpa^cur
    min_points: int = 3  # fewer key flows than this cannot be trusted
    # rotation check (used only when decide() gets intrinsics)
    rotation_explains: float = 0.15  # rotate when the best pure rotation leaves ≤ this of E_kpa^cur
    min_rotation_rad: float = math.radians(0.3)

    def __post_init__(self) -> None:
        checks = {
            "theta_px": self.theta_px is None or self.theta_px > 0,
            "alpha_shift": self.alpha_shift > 0,
            "beta": self.beta > 0,
            "max_speed_m_s": self.max_speed_m_s > 0,
            "step_s": self.step_s > 0,
            "forward_sign": self.forward_sign in (1.0, -1.0),
            "min_gain": 0.0 <= self.min_gain < 1.0,
            "min_points": self.min_points >= 1,
            "rotation_explains": 0.0 <= self.rotation_explains <= 1.0,
            "min_rotation_rad": self.min_rotation_rad >= 0,
        }
        check_fields(self, checks)

    @property
    def theta(self) -> float:
        """The stopping threshold in pixels."""
        if self.theta_px is not None:
            return float(self.theta_px)
        return THETA_INDOOR_PX if self.indoor else THETA_OUTDOOR_PX


@dataclass(frozen=True)
class Decision:
    """One control step's outcome.

    ``kind``: "done" | "translate" | "rotate" | "stuck". ``velocity_frd`` (3,) m/s in body FRD,
    zero unless translating. ``errors``: E_kpa^direction per direction (px), empty when done.
    """

    kind: str
    e_kpa: float
    theta: float
    direction: Direction | None = None
    velocity_frd: np.ndarray = field(default_factory=lambda: np.zeros(3))
    errors: dict[Direction, float] = field(default_factory=dict)
    e_rotation: float | None = None  # residual after the best pure rotation (px), when checked
    rotation_rad: float | None = None  # angle of that rotation
    reason: str = ""

    @property
    def best_error(self) -> float:
        return min(self.errors.values()) if self.errors else math.nan


def _check_key_flow(key_flow: np.ndarray) -> np.ndarray:
    kf = np.asarray(key_flow, dtype=np.float64)
    if kf.ndim != 2 or kf.shape[1] != 4:
        raise ValueError(f"key_flow must be N×4 (x_target, y_target, x_current, y_current), got {kf.shape}")
    return kf


def simulate_shift(
    key_flow: np.ndarray,
    direction: Direction,
    shift_px: float,
    center: tuple[float, float] | np.ndarray,
    forward_sign: float = 1.0,
) -> np.ndarray:
    """Eq. 11: the current keypoints N×2 after simulating a move of ``shift_px`` px in ``direction``.

    ``key_flow`` N×4 (x_target, y_target, x_current, y_current); ``center`` (x_c, y_c) pixels, the
    principal point. Forward moves points radially away from the centre (``forward_sign=+1``); a
    point exactly at the centre does not move radially.
    """
    kf = _check_key_flow(key_flow)
    cur = kf[:, 2:4].copy()
    c = np.asarray(center, dtype=np.float64).reshape(2)
    if direction in (Direction.FORWARD, Direction.BACKWARD):
        r = cur - c
        n = np.linalg.norm(r, axis=1, keepdims=True)
        unit = np.where(n > _EPS, r / np.maximum(n, _EPS), 0.0)
        sign = forward_sign if direction is Direction.FORWARD else -forward_sign
        return cur + sign * shift_px * unit
    dx, dy = {
        Direction.RIGHT: (-1.0, 0.0),
        Direction.LEFT: (1.0, 0.0),
        Direction.UP: (0.0, 1.0),
        Direction.DOWN: (0.0, -1.0),
    }[direction]
    return cur + shift_px * np.array([dx, dy])


def direction_errors(
    key_flow: np.ndarray,
    e_kpa_cur: float,
    cfg: InterleavedConfig,
    center: tuple[float, float] | np.ndarray,
) -> dict[Direction, float]:
    """Eq. 9 for all six directions with Shift = α'·E_kpa^cur (Eq. 10). Key flow N×4; values px."""
    kf = _check_key_flow(key_flow)
    shift = cfg.alpha_shift * float(e_kpa_cur)
    out = {}
    for d in Direction:
        moved = simulate_shift(kf, d, shift, center, cfg.forward_sign)
        out[d] = float(np.linalg.norm(moved - kf[:, 0:2], axis=1).mean())
    return out


def fit_rotation(key_flow: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, float, float]:
    """Best pure camera rotation R (3×3) with bearing_current ≈ R·bearing_target (Kabsch).

    Returns (R, residual E_kpa in px after rotating the target bearings into the current image,
    rotation angle in radians). ``key_flow`` N×4, N ≥ 3.
    """
    kf = _check_key_flow(key_flow)
    Kinv = np.linalg.inv(K.K)

    def bearings(uv: np.ndarray) -> np.ndarray:
        b = np.c_[uv, np.ones(len(uv))] @ Kinv.T
        return b / np.linalg.norm(b, axis=1, keepdims=True)

    bt, bc = bearings(kf[:, 0:2]), bearings(kf[:, 2:4])
    U, _, Vt = np.linalg.svd(bc.T @ bt)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    p = (bt @ R.T) @ K.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[:, :2] / p[:, 2:3]
    resid = float(np.linalg.norm(uv - kf[:, 2:4], axis=1).mean())
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return R, resid if math.isfinite(resid) else math.inf, angle


def decide(
    key_flow: np.ndarray,
    cfg: InterleavedConfig = InterleavedConfig(),
    center: tuple[float, float] | np.ndarray | None = None,
    *,
    K: Intrinsics | None = None,
    gimbal_pitch: float = 0.0,
    prev_kind: str | None = None,
) -> Decision:
    """One interleaved-controller step from the key flow N×4 (target -> current, pixels).

    ``center``: the principal point (x_c, y_c); defaults to K's when ``K`` is given. ``K`` turns
    on the rotation check (see the module docstring). ``gimbal_pitch`` (rad, positive up) maps the
    camera-axis move into body FRD. ``prev_kind``: the previous step's kind ("rotate" skips the
    rotation check once). Fewer than ``cfg.min_points`` key flows give "rotate" (re-localize with
    Stage 1) or, with ``interleave=False``, "stuck"; ``e_kpa`` is then NaN when there are none.
    """
    kf = _check_key_flow(key_flow)
    if center is None:
        if K is None:
            raise ValueError("decide needs the image centre: pass center or K")
        center = (K.cx, K.cy)
    theta = cfg.theta
    if len(kf) < cfg.min_points:  # the flow cannot be trusted: fall back on Stage 1 (or give up)
        return Decision(
            "rotate" if cfg.interleave else "stuck",
            e_kpa(kf),
            theta,
            reason=f"only {len(kf)} key flows (need {cfg.min_points})",
        )
    e_cur = e_kpa(kf)
    if e_cur < theta:
        return Decision("done", e_cur, theta, reason=f"E_kpa {e_cur:.2f} < θ {theta:g}")

    e_rot = rot_angle = None
    if cfg.interleave and K is not None and prev_kind != "rotate":
        _, e_rot, rot_angle = fit_rotation(kf, K)
        if rot_angle >= cfg.min_rotation_rad and e_rot <= cfg.rotation_explains * e_cur:
            errs = direction_errors(kf, e_cur, cfg, center)
            return Decision(
                "rotate",
                e_cur,
                theta,
                errors=errs,
                e_rotation=e_rot,
                rotation_rad=rot_angle,
                reason=f"a {math.degrees(rot_angle):.2f}° rotation leaves {e_rot:.2f} of {e_cur:.2f} px",
            )

    errs = direction_errors(kf, e_cur, cfg, center)
    best = min(errs, key=errs.get)
    if errs[best] < e_cur * (1.0 - cfg.min_gain):
        speed = min(cfg.beta * e_cur, cfg.max_speed_m_s)
        v = speed * best.frd_with_gimbal(gimbal_pitch)
        return Decision(
            "translate",
            e_cur,
            theta,
            direction=best,
            velocity_frd=v,
            errors=errs,
            e_rotation=e_rot,
            rotation_rad=rot_angle,
            reason=f"{best.value} lowers E_kpa {e_cur:.2f} -> {errs[best]:.2f}",
        )
    kind = "rotate" if cfg.interleave else "stuck"
    return Decision(
        kind,
        e_cur,
        theta,
        errors=errs,
        e_rotation=e_rot,
        rotation_rad=rot_angle,
        reason=f"no direction lowers E_kpa {e_cur:.2f} (best {best.value} {errs[best]:.2f})",
    )
