"""What one rephotograph flies with: the target (``TargetSpec``) and its settings (``RephotoConfig``).

Both stages read them, and ``finetune`` (Stage 2) and ``rephotograph`` (the two stages end to end)
import them from here; ``rephoto.rephotograph`` re-exports them. A patrol's come from its mission
(``rephoto.settings``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.drone.limits import SafetyLimits
from rephoto.errors import ConfigError, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1.coarse import CoarseConfig
from rephoto.stage2.capture import CaptureConfig
from rephoto.stage2.interleaved import InterleavedConfig
from rephoto.stage2.pose_control import PoseControlConfig

# (target_rgb, current_rgb) -> anything with ``keyflow`` (N×4) and ``e_kpa`` (px, NaN when none);
# the 6-DoF controller also reads ``flow`` / ``flow_bw`` (H×W×2) when present
Aligner = Callable[[np.ndarray, np.ndarray], Any]
# "auto" (the default): 6dof when the intrinsics and map points are there, else interleaved. 6dof won
# ``rephoto bench rephoto`` (indoor: 2.7 cm / 0.01° against 5.6 cm / 0.39° for the interleaved).
CONTROLLERS = ("auto", "interleaved", "6dof")


@dataclass(frozen=True, kw_only=True)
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
    # look, its PnP pose and the final still all see a drone at rest rather than one still braking. Above
    # the noise of a GNSS velocity estimate: ArduCopter's EKF reports 1.8 / 2.9 / 4.0 cm/s (p10 / median /
    # p90) hovering under `paper` outdoors, so 2 cm/s made nearly every step wait the whole timeout while
    # the position wandered (a firmware patrol's flight log, yard meter_1, 2026-12-24)
    still_speed_m_s: float = 0.05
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
    capture_timeout_s: float = 30.0  # wall-clock seconds: a still is waited for on the link, not the vehicle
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
    # capture on alignment (stage2.capture): below θ, watch the stream, steer, and fire the still at the
    # best moment; off: the photo kept is the best look (looks are stills) or a fresh still
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    # False: Stage 2 starts where the drone is (``rephoto bench basin`` measures Stage 2's basin so)
    stage1: bool = True
    # the kept photo is localized in the map once the stop rule fires: more than lookalike_m (metres, by the
    # calibration's scale) or lookalike_deg from the target's viewpoint, it is a look-alike view (repeated
    # structure the flow locked onto), not the target, and is not kept. Then, as when Stage 2 loses the
    # target (no key flow, no PnP pose, stuck, pushed off), Stage 1 flies back by the map and Stage 2
    # starts again, at most max_relocks times. lookalike_m None: no look-alike check
    lookalike_m: float | None = 0.5
    lookalike_deg: float = 5.0
    max_relocks: int = 1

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
            "lookalike_m": self.lookalike_m is None or self.lookalike_m > 0,
            "lookalike_deg": self.lookalike_deg > 0,
            "max_relocks": self.max_relocks >= 0,
        }
        check_fields(self, checks)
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


__all__ = ["CONTROLLERS", "Aligner", "RephotoConfig", "TargetSpec"]
