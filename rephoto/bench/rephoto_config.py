"""``rephoto bench rephoto``'s configuration: its sites, modes and presets, and each flying mode's
RephotoConfig (the patrol's, with the mode's controller, flow method and capture)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from rephoto.errors import ConfigError, check_fields

SITES = ("indoor", "yard", "campus")
MODES = ("stage1", "full", "cnn_encoder", "no_kp_loss", "no_interleave", "6dof", "capture")
FLYING = tuple(m for m in MODES if m != "stage1")
CHECKPOINT_MODES = {"cnn_encoder": "kadfp_cnn", "no_kp_loss": "kadfp_nokp"}  # mode -> checkpoint name
PAPER_TRIALS = {"indoor": 12, "yard": 7, "campus": 5}
TRIAL_FIELDS = ("site", "mode", "trial", "viewpoint", "lighting_target", "lighting_current", "e_kpa_stage1",
                "e_kpa_final", "e_kpa_ref", "e_kpa_true", "e_kpa_stage1_true", "success_true", "success", "reason",
                "pos_err_m", "rot_err_deg", "iterations", "flight_s", "compute_s_per_iter", "method", "controller",
                "target_image", "final_image", "conditions", "frames_evaluated", "time_to_capture_s")


@dataclass(frozen=True, kw_only=True)
class RephotoBenchConfig:
    """What ``rephoto bench rephoto`` flies: the trials per site, the modes, viewpoints, lightings, the
    start offsets, conditions and autopilot."""

    trials: dict[str, int] = field(default_factory=lambda: dict(PAPER_TRIALS))
    modes: tuple[str, ...] = ("stage1", "full", "no_interleave", "6dof", "capture", "cnn_encoder", "no_kp_loss")
    viewpoints: dict[str, tuple[str, ...]] = field(default_factory=lambda: {
        "indoor": ("gauge_1", "panel_1"), "yard": ("door_1", "meter_1"), "campus": ("door_main", "sign_1")})
    map_lighting: str = "noon"
    target_lightings: tuple[str, ...] = ("noon", "morning", "overcast")
    current_lightings: dict[str, tuple[str, ...]] = field(default_factory=lambda: {
        "indoor": ("dusk", "night"), "yard": ("dusk", "night"), "campus": ("dusk", "night")})
    method: str = "dis"  # the flow method of ``full`` / ``no_interleave`` / ``6dof`` without a KADFP checkpoint
    reference_method: str = "dis"  # scores every mode's final photo (``e_kpa_ref``)
    checkpoints: dict[str, str] = field(default_factory=dict)  # kadfp | kadfp_cnn | kadfp_nokp -> path
    # where a trial starts: "transit", where the drone's own estimate puts the viewpoint (as a patrol's
    # transit arrives, off by the position estimate's wander and the heading's error), or "near", a random
    # clear pose start_offset_m from the viewpoint, ±start_yaw_deg and ±start_pitch_deg (the tables before
    # issue 24)
    start: str = "transit"
    start_offset_m: tuple[float, float] = (0.3, 0.7)
    start_yaw_deg: float = 8.0
    start_pitch_deg: float = 4.0
    takeoff_m: float = 1.2
    # the flight-conditions preset of the vehicle (sim.conditions): calm (RTK-grade outdoors, an ideal
    # camera: the bench's world before issue 16), gnss, windy or paper
    conditions: str = "calm"
    # the preset the drone-frame calibration is flown under (None: ``conditions``); a user calibrates
    # in calm air once and reuses it, and in Beaufort 5 gusts its 1 m moves never settle within 5 cm
    calibration_conditions: str | None = None
    speedup: float = 1.0  # see localize_sim.SimBenchConfig.flight_speedup
    # who flies: "rephoto" (our vehicle emulation) or "ardupilot" (the real flight firmware, ArduCopter SITL,
    # with our world around it: rephoto.sim.firmware_vehicle); the firmware cannot be teleported, so each
    # start is flown to in GUIDED
    autopilot: str = "rephoto"
    # the live video that capture on alignment watches: "mjpeg" (HTTP, each part stamped by the camera) or
    # "rtp" (H.264 over RTP/UDP, frame times from RTP/RTCP and an estimated clock offset, as real drones send it)
    # or "unstamped" (MJPEG without capture times, as most cameras send it: the loop estimates the latency)
    video: str = "mjpeg"
    max_map_images: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        bad = [m for m in self.modes if m not in MODES]
        if bad:
            raise ConfigError(f"bench rephoto: unknown modes {bad} (known: {', '.join(MODES)})")
        if any(n < 1 for n in self.trials.values()):
            raise ConfigError(f"bench rephoto: trials per site must be ≥ 1, got {self.trials}")
        from rephoto.sim.conditions import conditions
        from rephoto.sim.lighting import lighting_names

        conditions(self.conditions, "--conditions")
        known = lighting_names()
        unknown = sorted({n for ns in (*self.current_lightings.values(), self.target_lightings, (self.map_lighting,))
                          for n in ns} - set(known))
        if unknown:
            raise ConfigError(f"bench rephoto: unknown lightings {unknown} (--lightings; known: {', '.join(known)})")
        if not all(self.current_lightings.values()) or not self.target_lightings:
            raise ConfigError("bench rephoto: every site needs at least one lighting (--lightings)")
        if self.calibration_conditions is not None:
            conditions(self.calibration_conditions, "--calibration-conditions")
        if self.start not in ("transit", "near"):
            raise ConfigError(f"bench rephoto: --start is transit or near, got {self.start!r}")
        if self.video not in ("mjpeg", "rtp", "unstamped"):
            raise ConfigError(f"bench rephoto: --video is mjpeg, rtp or unstamped, got {self.video!r}")
        if self.autopilot not in ("rephoto", "ardupilot"):
            raise ConfigError(f"bench rephoto: --autopilot is rephoto or ardupilot, got {self.autopilot!r}")
        lo, hi = self.start_offset_m
        check_fields(self, {"start_offset_m": 0.0 <= lo <= hi, "start_yaw_deg": self.start_yaw_deg >= 0.0,
                            "start_pitch_deg": self.start_pitch_deg >= 0.0, "takeoff_m": self.takeoff_m > 0.0,
                            "speedup": self.speedup > 0.0,
                            "max_map_images": self.max_map_images is None or self.max_map_images >= 1})


QUICK = RephotoBenchConfig(
    trials={"indoor": 3, "yard": 3, "campus": 3},
    modes=("stage1", "full"),
    viewpoints={"indoor": ("gauge_1",), "yard": ("door_1",), "campus": ("door_main",)},
    target_lightings=("noon", "overcast"),
    current_lightings={"indoor": ("night",), "yard": ("dusk",), "campus": ("dusk",)},
)


def patrol_rephoto_config(site: str) -> Any:
    """The RephotoConfig ``rephoto patrol`` flies on ``site`` with a mission's default rephotography and
    safety sections (``patrol.patrol_config``): every mode starts from it."""
    from rephoto.mission import Mission
    from rephoto.patrol import patrol_config

    mission = Mission.model_validate({"schema_version": 1, "name": "bench", "site": {"kind": "sim", "name": site},
                                      "targets": [{"id": "t", "sim_pose": {"x": 0, "y": 0, "z": -1}}]})
    return patrol_config(mission).rephoto


def mode_config(mode: str, site: str, config: RephotoBenchConfig) -> tuple[Any, str] | None:
    """(RephotoConfig, method) for a flying mode (the patrol's, with the mode's controller, flow method
    and capture), or None when it needs a checkpoint not given."""
    if mode in CHECKPOINT_MODES:
        ckpt = config.checkpoints.get(CHECKPOINT_MODES[mode])
        if ckpt is None:
            return None
        method, checkpoint = "kadfp", ckpt
    elif "kadfp" in config.checkpoints:
        method, checkpoint = "kadfp", config.checkpoints["kadfp"]
    else:
        method, checkpoint = config.method, None
    rc = patrol_rephoto_config(site)
    rc = replace(rc, method=method, checkpoint=checkpoint,
                 controller="6dof" if mode in ("6dof", "capture") else "interleaved",
                 interleaved=replace(rc.interleaved, interleave=mode != "no_interleave"),
                 capture=replace(rc.capture, enabled=mode == "capture"))
    return rc, method


__all__ = ["CHECKPOINT_MODES", "FLYING", "MODES", "PAPER_TRIALS", "QUICK", "SITES", "TRIAL_FIELDS",
           "RephotoBenchConfig", "mode_config", "patrol_rephoto_config"]
