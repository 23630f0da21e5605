"""The World boundary: everything the pipeline needs from a site, and nothing more.

A patrol, a map update and a survey see a site only through a ``World``:

- ``check(mission_path)``: the names and files the mission refers to (MissionError naming the field);
- ``target_photos(root)``: each target's earlier photo, as a file;
- ``plan()``: what is known of the site's geometry (a ``SitePlan`` in local NED), or None;
- ``vehicle(request)``: a context that yields where the vehicle and its camera answer (a
  ``VehicleEndpoint``); the simulator starts its vehicle process there, a real site just names it;
- ``map_inputs()``: what a map of this site is built from (a changed value makes the map stale);
- ``conditions()``: what the archive records about this patrol's conditions.

A World class may also offer ``check_names(names)``: the names a mission refers to (``mission.reference_names``,
read leniently from the YAML) that its world does not know, so that they are listed beside the schema
errors of a mission that cannot be built yet (``check_names(kind, names)`` here).

``world_for(mission)`` picks the World by ``mission.site.kind``. The worlds are looked up by module
name, so nothing in the pipeline imports ``rephoto.sim``: a ``kind: real`` mission runs with the
simulator unimportable, and the import contracts (``.importlinter``) hold the rest.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError

WORLDS = {"sim": "rephoto.sim.simworld:SimWorld", "real": "rephoto.realworld:RealWorld"}


@dataclass(frozen=True)
class PlanViewpoint:
    """A named spot to photograph from: vehicle position (NED, m), heading and gimbal pitch (rad, up +)."""

    name: str
    position_ned: tuple[float, float, float]
    yaw: float
    gimbal_pitch: float = 0.0
    description: str = ""

    def camera_pose(self) -> geometry.Pose:
        return geometry.camera_pose_from_vehicle(np.array(self.position_ned), self.yaw, self.gimbal_pitch)


@dataclass(frozen=True)
class SitePlan:
    """A site plan in local NED: the flyable box, the obstacles as T×3×3 triangles, named viewpoints
    and home. Surveys, transit legs and the calibration spot are planned from it."""

    name: str
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    triangles: np.ndarray
    viewpoints: dict[str, PlanViewpoint]
    home_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    indoor: bool = False

    def with_viewpoints(self, extra: dict[str, PlanViewpoint]) -> SitePlan:
        return replace(self, viewpoints={**self.viewpoints, **extra})


@dataclass(frozen=True)
class VehicleRequest:
    """What a vehicle is wanted for. ``survey`` and ``calibration`` fly at map time (the simulator
    lights them like the target photos); ``patrol`` flies now, with the patrol's conditions."""

    purpose: Literal["survey", "calibration", "patrol"]
    timeout_s: float = 180.0
    gcs_failsafe_s: float = 20.0
    capture_timeout_s: float = 60.0
    speedup: float | None = None  # None: the world's own (the mission's sim.speedup)
    truth: bool = False  # simulator only, for benchmarks: also serve the truth channel
    seed: int = 0


@dataclass(frozen=True)
class VehicleEndpoint:
    """Where the vehicle answers: a pymavlink URL, the camera's base URL (None: stills over MAVLink),
    the truth channel (simulator benchmarks only) and whether this world started the vehicle."""

    url: str
    camera_url: str | None = None
    truth_url: str | None = None
    own_process: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


class World(Protocol):
    """See the module doc."""

    kind: str
    name: str

    def check(self, mission_path: Path) -> None: ...

    def target_photos(self, root: Path) -> dict[str, Path]: ...

    def plan(self) -> SitePlan | None: ...

    def vehicle(self, request: VehicleRequest) -> AbstractContextManager[VehicleEndpoint]: ...

    def map_inputs(self) -> dict[str, Any]: ...

    def conditions(self) -> dict[str, Any]: ...


def _load(spec: str) -> Any:
    module, _, name = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except ImportError as e:
        raise ConfigError(f"the {module} world is not available here ({e})") from None


class AnyMission(Protocol):
    """What ``world_for`` reads of a ``mission.Mission`` (the mission module imports this one to check its
    references through the World, so nothing here imports it back)."""

    site: Any


def world_for(mission: AnyMission) -> World:
    """The World of ``mission.site.kind`` (``sim``: the embedded simulator; ``real``: a real site)."""
    kind = mission.site.kind
    if kind not in WORLDS:
        raise ConfigError(f"unknown site kind {kind!r}; known: {', '.join(sorted(WORLDS))}")
    return _load(WORLDS[kind]).from_mission(mission)


def check_names(kind: object, names: Mapping[str, str]) -> list[tuple[str, str]]:
    """(field, message) for every name of ``names`` (field -> name, from ``mission.reference_names``) that
    the World of site kind ``kind`` does not know, all of them; [] for an unknown kind or a World that
    has no names to check."""
    if not isinstance(kind, str) or kind not in WORLDS:
        return []  # the schema names the kind
    try:
        world = _load(WORLDS[kind])
    except ConfigError as e:
        return [("site.kind", str(e))]
    check = getattr(world, "check_names", None)
    return [] if check is None else list(check(names))


__all__ = ["WORLDS", "PlanViewpoint", "SitePlan", "VehicleEndpoint", "VehicleRequest", "World", "check_names",
           "world_for"]
