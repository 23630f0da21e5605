"""A patrol's settings: its budgets and parts (``PatrolConfig``), and what a patrol of a mission flies
(``patrol_config``: the mission's rephotography settings capped by its safety limits)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from rephoto.change import ChangeConfig
from rephoto.errors import ConfigError, check_fields
from rephoto.mission import Mission
from rephoto.rephotograph import RephotoConfig
from rephoto.sitemap import SiteMapConfig


@dataclass(frozen=True, kw_only=True)
class PatrolConfig:
    """Budgets and parts of a patrol. ``rephoto``, the per-target flight settings: None, the mission's
    ``rephotography:`` section (``patrol_config``); a RephotoConfig given here is flown as it is."""

    rephoto: RephotoConfig | None = None
    sitemap: SiteMapConfig = field(default_factory=SiteMapConfig)
    change: ChangeConfig = field(default_factory=ChangeConfig)
    localize_preset: str = "fast"
    takeoff_alt_m: float = 1.5
    connect_timeout_s: float = 30.0
    vehicle_timeout_s: float = 180.0
    camera_timeout_s: float = 60.0  # a still on a loaded machine's software renderer can take long
    transit_timeout_s: float = 90.0
    land_timeout_s: float = 90.0
    lock_timeout_s: float = 2.0
    # the simulated vehicle's GCS failsafe (RTL when no heartbeat): longer than its 5 s default, since
    # a loaded 2-core machine can starve the heartbeat thread for seconds
    sim_gcs_failsafe_s: float = 20.0
    flight_logs: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {**{name: getattr(self, name) > 0 for name in (
            "connect_timeout_s", "vehicle_timeout_s", "camera_timeout_s", "transit_timeout_s", "land_timeout_s",
            "takeoff_alt_m")}, "lock_timeout_s": self.lock_timeout_s >= 0})


def patrol_config(mission: Mission, config: PatrolConfig | None = None) -> PatrolConfig:
    """What a patrol of ``mission`` flies: ``config`` (default PatrolConfig()) with the mission's
    rephotography settings where it gives none, its still timeout, and the mission's safety caps."""
    from rephoto.settings import rephoto_config, site_indoor

    config = config or PatrolConfig()
    if config.rephoto is None:
        rc = rephoto_config(mission.rephotography, indoor=site_indoor(mission))
        config = replace(config, rephoto=replace(rc, capture_timeout_s=config.camera_timeout_s))
    return with_safety(config, mission)


def with_safety(config: PatrolConfig, mission: Mission) -> PatrolConfig:
    """The flight settings capped by the mission's ``safety.max_speed_m_s`` (Stage 1 PID and Stage 2 steps)."""
    v = mission.safety.max_speed_m_s
    rc = config.rephoto
    if rc is None:
        raise ConfigError("with_safety: the config has no rephoto settings yet (patrol_config gives them)")
    ctrl = rc.coarse.controller
    xyz = replace(ctrl.xyz, output_limit=min(ctrl.xyz.output_limit, v))
    coarse = replace(rc.coarse, controller=replace(ctrl, xyz=xyz))
    inter = replace(rc.interleaved, max_speed_m_s=min(rc.interleaved.max_speed_m_s, v))
    changes: dict[str, Any] = {"coarse": coarse, "interleaved": inter}
    limits = getattr(rc, "safety", None)  # client-side limits (drone.limits.SafetyLimits) where they exist
    if limits is not None:
        fence = mission.safety.geofence
        box = {} if fence is None else {"fence_min_ned": tuple(fence.min_ned), "fence_max_ned": tuple(fence.max_ned)}
        changes["safety"] = replace(limits, max_speed_m_s=min(limits.max_speed_m_s, v), **box)
    return replace(config, rephoto=replace(rc, **changes))
