"""The settings a patrol flies, in one place.

A mission's ``rephotography:`` section (``mission.Rephotography``; its defaults are the defaults) holds
what a user sets per patrol: the flow method, θ, the controller, capture on alignment and the budgets.
``rephoto_config`` turns it into the ``RephotoConfig`` that flies. ``rephoto patrol`` and
``rephoto bench rephoto`` both call it, so the benchmarks fly what patrols fly.

``effective`` lists every setting of a patrol with its value and where it came from (default, mission,
environment, flag): ``rephoto config show``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rephoto.mission import Mission, RealSite, Rephotography, field_lines, load_mission
from rephoto.sitl import DEFAULT_SITL, ENV_SITL


def site_indoor(mission: Mission) -> bool:
    """Whether the mission's site is indoors: a real site says so, a simulator site's plan knows."""
    if isinstance(mission.site, RealSite):
        return mission.site.indoor
    from rephoto.world import world_for

    plan = world_for(mission).plan()
    return bool(plan is not None and plan.indoor)


def theta_px(section: Rephotography, indoor: bool) -> float:
    """θ of a target without its own: the section's, else the paper's for the site kind."""
    from rephoto.stage2.interleaved import THETA_INDOOR_PX, THETA_OUTDOOR_PX

    if section.theta_px is not None:
        return float(section.theta_px)
    return THETA_INDOOR_PX if indoor else THETA_OUTDOOR_PX


def rephoto_config(section: Rephotography, *, indoor: bool) -> Any:
    """The ``RephotoConfig`` a patrol flies under ``section`` on an indoor or outdoor site."""
    from rephoto.stage1.coarse import CoarseConfig
    from rephoto.stage2.capture import CaptureConfig
    from rephoto.stage2.interleaved import InterleavedConfig
    from rephoto.stage2.latency import LatencyConfig
    from rephoto.targetconfig import RephotoConfig

    return RephotoConfig(
        coarse=CoarseConfig(max_iterations=section.stage1_iterations, budget_wall_s=section.stage1_budget_s),
        interleaved=InterleavedConfig(theta_px=theta_px(section, indoor), indoor=indoor),
        controller=section.controller, method=section.method,
        checkpoint=None if section.checkpoint is None else str(section.checkpoint),
        max_iterations=section.max_iterations, budget_wall_s=section.budget_s, settle_s=section.settle_s,
        capture=CaptureConfig(enabled=section.capture_on_alignment,
                              latency=LatencyConfig(latency_s=section.video_latency_s)),
    )


# ---- rephoto config show ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Setting:
    name: str
    value: Any
    source: str  # default | mission FILE:LINE | environment $VAR | flag --x




def effective(mission_path: str | Path, *, data: str | None = None, reports: str | None = None,
              vehicle: str | None = None, env: Mapping[str, str] | None = None,
              patrol: Any = None) -> list[Setting]:
    """Every setting ``rephoto patrol --mission M`` (with these flags) flies with, and its source;
    ``patrol``: the PatrolConfig whose code defaults are listed too."""
    env = os.environ if env is None else env
    path = Path(mission_path)
    mission = load_mission(path)
    lines = field_lines(path)

    def src(*loc: Any) -> str:
        line = lines.get(tuple(str(p) for p in loc))
        return "default" if line is None else f"mission {path}:{line}"

    indoor = site_indoor(mission)
    rows = _rephotography_rows(mission, indoor, src)
    rows += _safety_rows(mission, src)
    rows += _place_rows(mission, data, reports, vehicle, env, src)
    if patrol is not None:
        rows += [Setting(name=f"patrol.{f.name}", value=getattr(patrol, f.name), source="default")
                 for f in dataclasses.fields(patrol) if f.name not in ("rephoto", "sitemap", "change")]
    return rows


def _rephotography_rows(mission: Mission, indoor: bool, src: Any) -> list[Setting]:
    section = mission.rephotography
    rows = []
    for name in Rephotography.model_fields:
        value = getattr(section, name)
        source = src("rephotography", name)
        if name == "theta_px" and value is None:
            value, source = theta_px(section, indoor), f"default ({'indoor' if indoor else 'outdoor'} site)"
        rows.append(Setting(name=f"rephotography.{name}", value=value, source=source))
    for i, t in enumerate(mission.targets):
        if t.theta_px is not None:
            rows.append(Setting(name=f"targets.{t.id}.theta_px", value=t.theta_px,
                                source=src("targets", i, "theta_px")))
    return rows


def _safety_rows(mission: Mission, src: Any) -> list[Setting]:
    s = mission.safety
    rows = [Setting(name=f"safety.{k}", value=getattr(s, k), source=src("safety", k))
            for k in ("max_speed_m_s", "max_altitude_m", "link_loss_action", "battery_floor_pct")]
    fence = None if s.geofence is None else (tuple(s.geofence.min_ned), tuple(s.geofence.max_ned))
    rows.append(Setting(name="safety.geofence", value=fence or "the site's flyable box",
                        source=src("safety", "geofence")))
    return rows


def _place_rows(mission: Mission, data: str | None, reports: str | None, vehicle: str | None,
                env: Mapping[str, str], src: Any) -> list[Setting]:
    rows = [_chosen("data", data, "--data", env, "REPHOTO_DATA", "data"),
            _chosen("reports", reports, "--reports", env, "REPHOTO_REPORTS", "DATA/reports")]
    if vehicle is not None:
        rows.append(Setting(name="vehicle", value=vehicle, source="flag --vehicle"))
    elif isinstance(mission.site, RealSite):
        rows.append(Setting(name="vehicle", value=mission.link.mavlink, source=src("link", "mavlink")))
    else:
        autopilot = mission.sim.autopilot if mission.sim is not None else "rephoto"
        rows.append(Setting(name="vehicle", value=f"the mission's own simulator ({autopilot})",
                            source=src("sim", "autopilot")))
        if autopilot == "ardupilot":
            rows.append(_chosen("sim.sitl", None, "", env, ENV_SITL, str(DEFAULT_SITL)))
    rows.append(Setting(name="link.camera", value=mission.link.camera, source=src("link", "camera")))
    return rows


def _chosen(name: str, flag_value: str | None, flag: str, env: Mapping[str, str], var: str,
            default: str) -> Setting:
    if flag_value is not None:
        return Setting(name=name, value=flag_value, source=f"flag {flag}")
    if env.get(var):
        return Setting(name=name, value=env[var], source=f"environment ${var}")
    return Setting(name=name, value=default, source="default")


def format_settings(rows: list[Setting]) -> str:
    width = max(len(r.name) for r in rows)
    vwidth = min(48, max(len(str(r.value)) for r in rows))
    return "\n".join(f"{r.name:<{width}}  {r.value!s:<{vwidth}}  {r.source}" for r in rows)


__all__ = ["Setting", "effective", "format_settings", "rephoto_config",
           "site_indoor", "theta_px"]
