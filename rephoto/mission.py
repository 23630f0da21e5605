"""The patrol mission: a YAML file listing the targets to re-photograph, validated with pydantic.

Errors name the file, the line and the field. Paths in a mission are relative to the mission file.
``mission_json_schema()`` is what editors use (published as missions/mission.schema.json).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from rephoto.errors import ConfigError, InputFileError

SCHEMA_VERSION = 1
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class MissionError(ConfigError):
    """A mission file that does not validate. The message names file, line and field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SimSite(_Strict):
    kind: Literal["sim"] = "sim"
    name: str = Field(description="simulator site: indoor, yard or campus")


class RealSite(_Strict):
    kind: Literal["real"]
    name: str
    map_dir: Path = Field(description="folder of the site's map (rephoto map build)")


class Link(_Strict):
    mavlink: str = Field("udpout:127.0.0.1:14550", description="pymavlink URL of the vehicle")
    camera: str | None = Field(None, description="camera base URL (MJPEG stream at /stream.mjpg)")
    timeout_s: float = Field(10.0, gt=0, le=120)


class MapPolicy(_Strict):
    max_age_h: float = Field(24.0 * 7, gt=0, description="rebuild the map when older than this")
    min_registered_ratio: float = Field(0.8, ge=0, le=1, description="rebuild when fewer new images register")
    min_localized_ratio: float = Field(0.9, ge=0, le=1, description="rebuild when fewer targets localize")


class SimPose(_Strict):
    x: float
    y: float
    z: float
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0


class Target(_Strict):
    id: str = Field(description="unique id: letters, digits, _ . -")
    name: str = ""
    photo: Path | None = Field(None, description="the earlier target photo to re-capture")
    viewpoint: str | None = Field(None, description="simulator only: a named viewpoint of the site")
    sim_pose: SimPose | None = Field(None, description="simulator only: take the target photo from this pose")
    theta_px: float | None = Field(None, gt=0, le=100, description="E_kpa threshold (default by site kind)")
    change_sensitivity: float = Field(0.5, ge=0, le=1)
    notes: str = ""

    @property
    def viewpoint_name(self) -> str | None:
        """The site-plan viewpoint a simulator target is photographed from (``target:<id>`` for a
        ``sim_pose``); None for a target given by its photo."""
        if self.viewpoint is not None:
            return self.viewpoint
        return f"target:{self.id}" if self.sim_pose is not None else None

    @field_validator("id")
    @classmethod
    def _id_ok(cls, v: str) -> str:
        if not _ID.match(v):
            raise ValueError("must be 1-64 letters, digits, '_', '.' or '-', starting with a letter or digit")
        return v

    @model_validator(mode="after")
    def _one_source(self) -> Target:
        given = [k for k in ("photo", "viewpoint", "sim_pose") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of photo, viewpoint, sim_pose (got {', '.join(given) or 'none'})")
        return self


class SimConditions(_Strict):
    target_lighting: str = Field("noon", description="lighting when the target photos were taken")
    lighting: str = Field("overcast", description="lighting during this patrol")
    changes: tuple[str, ...] = Field((), description="scene changes, e.g. remove:crate_1, damage:wall_east:crack")
    wind: str | None = Field(None, description="SPEED[@FROM_DEG][~GUST], e.g. '2@270~0.5' = 2 m/s from the west, "
                                               "0.5 m/s gusts")
    conditions: str | None = Field(None, description="flight conditions preset: calm | gnss | windy | paper "
                                                     "(GNSS wander, wind, camera latency and blur); "
                                                     "default: the site's defaults and an ideal camera")
    speedup: float = Field(1.0, gt=0, le=100)


class Geofence(_Strict):
    min_ned: tuple[float, float, float]
    max_ned: tuple[float, float, float]

    @model_validator(mode="after")
    def _ordered(self) -> Geofence:
        if any(lo >= hi for lo, hi in zip(self.min_ned, self.max_ned, strict=True)):
            raise ValueError("min_ned must be below max_ned on every axis")
        return self


class Safety(_Strict):
    geofence: Geofence | None = Field(None, description="simulator: default the site's flyable box; "
                                                        "real sites: required")
    max_speed_m_s: float = Field(2.0, gt=0, le=15)
    max_altitude_m: float = Field(30.0, gt=0, le=120)
    link_loss_action: Literal["RTL", "LAND", "HOLD"] = "RTL"
    battery_floor_pct: float = Field(25.0, ge=0, le=90)


class Mission(_Strict):
    schema_version: Literal[1] = Field(description="mission file format version")
    name: str
    site: Annotated[SimSite | RealSite, Field(discriminator="kind")]
    link: Link = Link()
    map_policy: MapPolicy = MapPolicy()
    targets: tuple[Target, ...] = Field(min_length=1)
    sim: SimConditions | None = None
    safety: Safety = Safety()

    @model_validator(mode="after")
    def _consistent(self) -> Mission:
        ids = [t.id for t in self.targets]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"duplicate target ids: {', '.join(dup)}")
        if self.site.kind == "real":
            bad = [t.id for t in self.targets if t.photo is None]
            if bad:
                raise ValueError(f"targets of a real site need a photo: {', '.join(bad)}")
            if self.sim is not None:
                raise ValueError("a real site takes no 'sim' section")
            if self.safety.geofence is None:
                raise ValueError("a real site needs safety.geofence (min_ned, max_ned): nothing flies without one")
        return self

    def target(self, target_id: str) -> Target:
        for t in self.targets:
            if t.id == target_id:
                return t
        raise ConfigError(f"mission {self.name!r} has no target {target_id!r}; targets: {[t.id for t in self.targets]}")


def mission_json_schema() -> dict[str, Any]:
    schema = Mission.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "rephoto mission"
    return schema


# ---- loading --------------------------------------------------------------------------------


def _line_of(node: yaml.Node | None, loc: tuple[Any, ...]) -> int | None:
    """1-based line of the YAML node at pydantic location ``loc`` (the deepest node that exists)."""
    line = node.start_mark.line + 1 if node is not None else None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            nxt = next((v for k, v in node.value if k.value == key), None)
            if nxt is None:
                key_node = next((k for k, _ in node.value if k.value == key), None)
                return key_node.start_mark.line + 1 if key_node is not None else line
            node = nxt
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
        else:
            continue  # pydantic adds union tags such as 'sim' to loc; they are not YAML keys
        line = node.start_mark.line + 1
    return line


def _format_error(path: Path, root: yaml.Node | None, err: dict[str, Any]) -> str:
    loc = tuple(err["loc"])
    shown = [p for p in loc if not (isinstance(p, str) and p in {"sim", "real"} and loc[0] == "site")]
    field = ".".join(str(p) for p in shown) or "(top level)"
    line = _line_of(root, loc)
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    where = f"{path}:{line}" if line else str(path)
    return f"{where}: {field}: {msg}"


def parse_mission(text: str, path: Path) -> Mission:
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        raise MissionError(f"{where}: malformed YAML: {getattr(e, 'problem', None) or e}") from None
    if not isinstance(data, dict):
        raise MissionError(f"{path}: a mission is a YAML mapping with schema_version, name, site and targets")
    try:
        return Mission.model_validate(data)
    except ValidationError as e:
        errors = e.errors()
        first = _format_error(path, root, errors[0])
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise MissionError(first + more) from None


def load_mission(path: str | Path, *, check_files: bool = True) -> Mission:
    """Read and validate a mission; with ``check_files`` also check names and files it refers to.

    Relative paths (target photos, map folder) are resolved against the mission file's folder.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputFileError(f"cannot read mission {path}: {e}") from None
    mission = parse_mission(text, path)
    mission = _resolve_paths(mission, path.parent)
    if check_files:
        check_references(mission, path)
    return mission


def _resolve_paths(m: Mission, base: Path) -> Mission:
    targets = tuple(
        t.model_copy(update={"photo": (base / t.photo)}) if t.photo is not None and not t.photo.is_absolute() else t
        for t in m.targets
    )
    site = m.site
    if isinstance(site, RealSite) and not site.map_dir.is_absolute():
        site = site.model_copy(update={"map_dir": base / site.map_dir})
    return m.model_copy(update={"targets": targets, "site": site})


def check_references(m: Mission, path: Path) -> None:
    """Names and files a mission refers to exist: target photos here, the rest by the site's World
    (simulator names, or a real site's map folder and geofence)."""
    from rephoto.world import world_for

    for i, t in enumerate(m.targets):
        if t.photo is not None and not t.photo.is_file():
            raise MissionError(f"{path}: targets.{i}.photo: target photo not found: {t.photo}")
    world_for(m).check(path)
