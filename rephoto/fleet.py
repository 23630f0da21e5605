"""The fleet file: docks, the drone each one holds, and the missions each dock flies on a schedule.

A dock is a Prefect work pool with one worker (``--limit 1``), so a dock flies one run at a time; its
patrols and map updates queue there. The drone lock (``rephoto.patrol.drone_lock``) holds on top of that
across docks and hand-started patrols. ``vehicle: sim`` docks fly each mission's own simulated vehicle
(one per simulator site); otherwise ``vehicle`` is the pymavlink URL of the dock's drone.

Errors name the file, the line and the field (as a mission's do), and nothing is deployed on one::

    schema_version: 1
    name: demo-fleet
    docks:
      - id: dock-indoor
        vehicle: sim
        patrols:
          - {mission: demo-indoor.yaml, cron: "0 6 * * *", map_cron: "0 2 * * 0"}
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError, field_validator

from rephoto.errors import FleetError, RephotoError
from rephoto.mission import (
    _ID,
    Mission,
    _format_error,
    _line_of,
    _located,
    _read_text,
    _read_yaml,
    _Strict,
    check_id,
    check_some_unique,
    load_mission,
)

_CRON_FIELDS = 5
SIM_VEHICLE = "sim"


def _check_cron(v: str | None) -> str | None:
    if v is not None and len(v.split()) != _CRON_FIELDS:
        raise ValueError(f"a cron schedule has {_CRON_FIELDS} fields (minute hour day month weekday), got {v!r}")
    return v


class FleetPatrol(_Strict):
    mission: Path = Field(strict=False, description="the mission file, relative to the fleet file")
    cron: str | None = Field(None, description="when the patrol flies (UTC cron); none: on demand")
    map_cron: str | None = Field(None, description="when its map is updated (UTC cron); none: on demand")

    @field_validator("cron", "map_cron")
    @classmethod
    def _cron_ok(cls, v: str | None) -> str | None:
        return _check_cron(v)


class Dock(_Strict):
    id: str = Field(description="the dock's name, also its work pool's: letters, digits, _ . -",
                    json_schema_extra={"pattern": _ID.pattern})
    vehicle: str = Field(SIM_VEHICLE, description="'sim': each mission's own simulated vehicle; else the "
                                                  "pymavlink URL of the dock's drone")
    # at least one, checked below (a min_length would also fire, wrongly, when a patrol is invalid)
    patrols: tuple[FleetPatrol, ...] = Field(strict=False, json_schema_extra={"minItems": 1})

    @field_validator("id")
    @classmethod
    def _id_ok(cls, v: str) -> str:
        return check_id(v)

    @field_validator("patrols")
    @classmethod
    def _some(cls, v: tuple[FleetPatrol, ...]) -> tuple[FleetPatrol, ...]:
        if not v:
            raise ValueError("give at least one patrol")
        return v

    @property
    def vehicle_url(self) -> str | None:
        return None if self.vehicle == SIM_VEHICLE else self.vehicle


class Fleet(_Strict):
    schema_version: Literal[1]
    name: str
    docks: tuple[Dock, ...] = Field(strict=False, json_schema_extra={"minItems": 1})

    @field_validator("docks")
    @classmethod
    def _unique(cls, docks: tuple[Dock, ...]) -> tuple[Dock, ...]:
        check_some_unique([d.id for d in docks], "dock")
        return docks


class LoadedFleet:
    """A valid fleet: its file, the docks, and every dock's missions loaded (absolute paths)."""

    def __init__(self, path: Path, fleet: Fleet, missions: dict[tuple[str, int], Mission], keys: dict[str, str]):
        self.path, self.fleet, self.missions, self.keys = path, fleet, missions, keys

    @property
    def name(self) -> str:
        return self.fleet.name

    def mission_path(self, dock: Dock, i: int) -> Path:
        return (self.path.parent / dock.patrols[i].mission).resolve()


def load_fleet(path: str | Path) -> LoadedFleet:
    """Read and check a fleet file: every mission loads, each dock flies one drone, no drone has two docks."""
    from rephoto.patrol import drone_key

    path = Path(path)
    text = _read_text(path).replace("cannot read the mission", "cannot read the fleet file")
    root, data, errors = _read_yaml(text, path)
    if root is None or not isinstance(data, dict):
        raise FleetError(f"{path}: a fleet file is a YAML mapping with schema_version, name and docks")
    try:
        fleet = Fleet.model_validate(data)
    except ValidationError as e:
        raise FleetError([m for _, m in sorted(errors + [_format_error(path, root, err) for err in e.errors()])]) \
            from None
    missions: dict[tuple[str, int], Mission] = {}
    keys: dict[str, set[str]] = defaultdict(set)
    for dock in fleet.docks:
        for i, p in enumerate(dock.patrols):
            field = f"docks.{fleet.docks.index(dock)}.patrols.{i}.mission"
            mpath = (path.parent / p.mission).resolve()
            line = _line_of(root, tuple(_loc(field)))
            if not mpath.is_file():
                errors.append(_located(path, line, field, f"unknown mission: no file {mpath}"))
                continue
            try:
                m = load_mission(mpath)
            except RephotoError as e:  # the mission's own first problem, with its file and line
                errors.append(_located(path, line, field, f"invalid mission: {str(e).splitlines()[0]}"))
                continue
            missions[(dock.id, i)] = m
            keys[dock.id].add(drone_key(m, dock.vehicle_url))
    errors += _vehicle_errors(path, root, fleet, keys)
    if errors:
        raise FleetError([m for _, m in sorted(errors)])
    return LoadedFleet(path, fleet, missions, {d: next(iter(k)) for d, k in keys.items()})


def _loc(field: str) -> list[str | int]:
    return [int(p) if p.isdigit() else p for p in field.split(".")]


def _vehicle_errors(path: Path, root: object, fleet: Fleet, keys: dict[str, set[str]]) -> list[tuple[int, str]]:
    """A dock flies one drone, and a drone belongs to one dock."""
    out = []
    owner: dict[str, str] = {}
    for n, dock in enumerate(fleet.docks):
        field = f"docks.{n}.vehicle"
        line = _line_of(root, ("docks", n, "vehicle")) or _line_of(root, ("docks", n))
        if len(keys[dock.id]) > 1:
            out.append(_located(path, line, field, f"dock {dock.id!r} would fly {len(keys[dock.id])} drones "
                                                   f"({', '.join(sorted(keys[dock.id]))}); a dock holds one"))
        for key in sorted(keys[dock.id]):
            if key in owner:
                out.append(_located(path, line, field, f"docks {owner[key]!r} and {dock.id!r} fly one drone "
                                                       f"({key}); give each dock its own"))
            owner.setdefault(key, dock.id)
    return out


__all__ = ["Dock", "Fleet", "FleetError", "FleetPatrol", "LoadedFleet", "load_fleet"]
