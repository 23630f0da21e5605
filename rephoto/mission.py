"""The patrol mission: a YAML file listing the targets to re-photograph, validated with pydantic.

Errors name the file, the line and the field. Paths in a mission are relative to the mission file.
A mission's ``rephotography:`` section is read through ``rephoto.settings``.
``mission_json_schema()`` is what editors use (published as missions/mission.schema.json).
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from rephoto.errors import ConfigError, InputFileError, MissionError

SCHEMA_VERSION = 1
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_id(v: str) -> str:
    """``v`` when it is an id (a target's, a dock's): 1-64 letters, digits, _ . -; else ValueError."""
    if not _ID.match(v):
        raise ValueError("must be 1-64 letters, digits, '_', '.' or '-', starting with a letter or digit")
    return v


def check_some_unique(ids: Sequence[str], what: str) -> None:
    """ValueError unless ``ids`` (of targets, of docks) has at least one id and no id twice."""
    if not ids:
        raise ValueError(f"give at least one {what}")
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"duplicate {what} ids: {', '.join(dup)}")


class _Strict(BaseModel):
    # strict: a number is a number, never a quoted string or a boolean (as the JSON Schema says)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class SimSite(_Strict):
    kind: Literal["sim"]
    name: str = Field(description="simulator site: indoor, yard or campus")


class RealSite(_Strict):
    kind: Literal["real"]
    name: str
    map_dir: Path = Field(strict=False, description="folder of the site's map (rephoto map build)")
    indoor: bool = Field(True, description="an indoor site: θ defaults to 5 px, else 10 px (the paper's); "
                         "taken as indoor, the stricter, unless told")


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
    # exactly one source, in the JSON Schema too (a null counts as not given, as in the validator)
    model_config = ConfigDict(json_schema_extra={"oneOf": [
        {"required": ["photo"], "properties": {"photo": {"type": "string"}}},
        {"required": ["viewpoint"], "properties": {"viewpoint": {"type": "string"}}},
        {"required": ["sim_pose"], "properties": {"sim_pose": {"type": "object"}}},
    ]})

    id: str = Field(description="unique id: letters, digits, _ . -", json_schema_extra={"pattern": _ID.pattern})
    name: str = ""
    photo: Path | None = Field(None, strict=False, description="the earlier target photo to re-capture")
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
        return check_id(v)

    @model_validator(mode="after")
    def _one_source(self) -> Target:
        given = [k for k in ("photo", "viewpoint", "sim_pose") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of photo, viewpoint, sim_pose (got {', '.join(given) or 'none'})")
        return self


class SimConditions(_Strict):
    target_lighting: str = Field("noon", description="lighting when the target photos were taken")
    lighting: str = Field("overcast", description="lighting during this patrol")
    changes: tuple[str, ...] = Field((), strict=False,
                                     description="scene changes, e.g. remove:crate_1, damage:wall_east:crack")
    wind: str | None = Field(None, description="SPEED[@FROM_DEG][~GUST], e.g. '2@270~0.5' = 2 m/s from the west, "
                                               "0.5 m/s gusts")
    conditions: str | None = Field(None, description="flight conditions preset: calm | gnss | windy | paper "
                                                     "(GNSS wander, wind, camera latency and blur); "
                                                     "default: the site's defaults and an ideal camera")
    speedup: float = Field(1.0, gt=0, le=100)
    autopilot: Literal["rephoto", "ardupilot"] = Field(
        "rephoto", description="who flies the simulated drone: rephoto's vehicle emulation, or the real flight "
                               "firmware (ArduCopter SITL: $REPHOTO_ARDUPILOT_SITL, else ../shared/tools/ardupilot)")


class Geofence(_Strict):
    min_ned: tuple[float, float, float] = Field(strict=False)
    max_ned: tuple[float, float, float] = Field(strict=False)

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


class Rephotography(_Strict):
    """How every target is rephotographed: the one home of these settings. ``rephoto patrol`` and
    ``rephoto bench rephoto`` both read them from here (``rephoto.settings``)."""

    method: Literal["dis", "kadfp", "sift"] = Field(
        "dis", description="Stage 2 flow: dis (OpenCV DIS), kadfp (the learned model, needs checkpoint) or sift")
    checkpoint: Path | None = Field(None, strict=False, description="KADFP weights (method kadfp)")
    theta_px: float | None = Field(None, gt=0, le=100, description="E_kpa threshold θ of a target without its own "
                                   "(default 5 px on an indoor site, 10 px outdoors)")
    controller: Literal["auto", "interleaved", "6dof"] = Field(
        "auto", description="Stage 2: interleaved (the paper's), 6dof (PnP on the key flow) or auto (6dof where "
        "the map has points)")
    capture_on_alignment: bool = Field(True, description="below θ, watch the video and fire the still at the best "
                                       "moment; false: keep the best look")
    video_latency_s: float | None = Field(
        None, ge=0, le=2, description="the live video's latency (s, exposure to arrival) where its frames carry no "
        "capture time; default: estimated in flight by turning 1.5° either way")
    max_iterations: int = Field(25, ge=1, le=1000, description="Stage 2 control steps per target")
    budget_s: float = Field(150.0, gt=0, le=3600, description="wall seconds for both stages of one target")
    stage1_iterations: int = Field(15, ge=1, le=1000, description="Stage 1 localize-and-fly steps per target")
    stage1_budget_s: float = Field(60.0, gt=0, le=3600, description="wall seconds for Stage 1")
    settle_s: float = Field(0.3, ge=0, le=10, description="hover after each step before the next look (vehicle s)")

    @model_validator(mode="after")
    def _consistent(self) -> Rephotography:
        if self.method == "kadfp" and self.checkpoint is None:
            raise ValueError("method kadfp needs checkpoint (the weights: rephoto kadfp train)")
        if self.method != "kadfp" and self.checkpoint is not None:
            raise ValueError(f"checkpoint is for method kadfp, not {self.method}")
        if self.stage1_budget_s > self.budget_s:
            raise ValueError(f"stage1_budget_s ({self.stage1_budget_s:g}) is over budget_s ({self.budget_s:g}), "
                             "which holds both stages")
        return self


class Mission(_Strict):
    schema_version: Literal[1] = Field(description="mission file format version")
    name: str
    site: Annotated[SimSite | RealSite, Field(discriminator="kind")]
    link: Link = Link()
    map_policy: MapPolicy = MapPolicy()
    # at least one (checked below: a min_length would also fire, wrongly, when a target is invalid)
    targets: tuple[Target, ...] = Field(strict=False, json_schema_extra={"minItems": 1})
    sim: SimConditions | None = None
    safety: Safety = Field(Safety(), validate_default=True)
    rephotography: Rephotography = Rephotography()

    # Cross-field checks are field validators, so that errors name the field; ``info.data`` holds the
    # fields declared above (``site`` only when it validated).

    @field_validator("schema_version", mode="before")
    @classmethod
    def _not_a_bool(cls, v: object) -> object:
        if isinstance(v, bool):  # YAML 'true' would otherwise pass as 1
            raise ValueError(f"Input should be 1, got {v!r}")
        return v

    @field_validator("targets")
    @classmethod
    def _targets_consistent(cls, targets: tuple[Target, ...], info: ValidationInfo) -> tuple[Target, ...]:
        check_some_unique([t.id for t in targets], "target")
        bad = [t.id for t in targets if t.photo is None]
        if isinstance(info.data.get("site"), RealSite) and bad:
            raise ValueError(f"targets of a real site need a photo: {', '.join(bad)}")
        return targets

    @field_validator("sim")
    @classmethod
    def _sim_only_on_sim_sites(cls, sim: SimConditions | None, info: ValidationInfo) -> SimConditions | None:
        if sim is not None and isinstance(info.data.get("site"), RealSite):
            raise ValueError("a real site takes no 'sim' section")
        return sim

    @field_validator("safety")
    @classmethod
    def _real_sites_fenced(cls, safety: Safety, info: ValidationInfo) -> Safety:
        if safety.geofence is None and isinstance(info.data.get("site"), RealSite):
            raise ValueError("a real site needs safety.geofence (min_ned, max_ned): nothing flies without one")
        return safety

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

MAX_DEPTH = 64  # nesting levels; a mission needs about six
MAX_NODES = 100_000  # YAML nodes once aliases are expanded (an alias bomb stops here)
MAX_NUMBER_CHARS = 100  # a longer number is a typo, and Python will not even read one over 4300 digits
_UNION_TAGS = {"sim", "real"}  # pydantic puts the site kind into an error's location


def _line_of(node: yaml.Node | None, loc: tuple[Any, ...]) -> int | None:
    """1-based line of the YAML node at pydantic location ``loc`` (the deepest node that exists)."""
    line = node.start_mark.line + 1 if node is not None else None
    for i, key in enumerate(loc):
        if isinstance(node, yaml.MappingNode):
            pair = next(((k, v) for k, v in node.value if k.value == str(key)), None)
            if pair is None:
                if i + 1 < len(loc):
                    continue  # a union tag such as 'sim', not a YAML key
                return line
            node = pair[1] if i + 1 < len(loc) else pair[0]  # a key's own line for its last step
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
        else:
            continue
        line = node.start_mark.line + 1
    return line


def _field_of(loc: tuple[Any, ...]) -> tuple[Any, ...]:
    """``loc`` without the site-kind tag pydantic inserts after 'site'."""
    if len(loc) > 1 and loc[0] == "site" and loc[1] in _UNION_TAGS:
        return (loc[0], *loc[2:])
    return loc


def _format_error(path: Path, root: yaml.Node | None, err: dict[str, Any]) -> tuple[int, str]:
    loc = tuple(err["loc"])
    field = ".".join(str(p) for p in _field_of(loc)) or "(top level)"
    tag_error = err["type"] in ("union_tag_not_found", "union_tag_invalid")
    line = _line_of(root, (*loc, "kind") if tag_error else loc)
    msg = err["msg"].removeprefix("Value error, ").replace("a valid tuple", "a list")
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] == "path_type":
        msg = "Input should be a valid path (a string)"
    elif tag_error:
        field += ".kind"
        msg = "missing: give kind: sim or kind: real" if err["type"] == "union_tag_not_found" else msg
    return _located(path, line, field, msg)


def _located(path: Path, line: int | None, field: str, msg: str) -> tuple[int, str]:
    """(line, 'file:line: field: message'); line 0 and 'file: ...' where there is no line."""
    where = f"{path}:{line}" if line else str(path)
    return (line or 0, f"{where}: {field}: {msg}" if field else f"{where}: {msg}")


def _depth_error(text: str, path: Path) -> tuple[int, str] | None:
    """Nesting deeper than MAX_DEPTH, found by the (iterative) scanner before the recursive composer."""
    depth = 0
    for tok in yaml.scan(text, Loader=yaml.SafeLoader):
        if isinstance(tok, _OPENERS):
            depth += 1
            if depth > MAX_DEPTH:
                msg = f"malformed YAML: nested deeper than {MAX_DEPTH} levels"
                return _located(path, tok.start_mark.line + 1, "", msg)
        elif isinstance(tok, _CLOSERS):
            depth -= 1
    return None


_OPENERS = (yaml.BlockMappingStartToken, yaml.BlockSequenceStartToken, yaml.FlowMappingStartToken,
            yaml.FlowSequenceStartToken)
_CLOSERS = (yaml.BlockEndToken, yaml.FlowMappingEndToken, yaml.FlowSequenceEndToken)


def _yaml_error(text: str, path: Path, e: yaml.YAMLError) -> tuple[int, str]:
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    if mark is not None:
        line = mark.line + 1
    elif isinstance(e, yaml.reader.ReaderError):  # a control character: only its position is known
        line = text.count("\n", 0, e.position) + 1
    else:
        line = None
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    return _located(path, line, "", f"malformed YAML: {problem}")


def _walk(root: yaml.Node) -> Iterator[tuple[yaml.Node, tuple[Any, ...]]]:
    """Every node with its location, aliases expanded, depth first; stops after MAX_NODES + 1."""
    stack: list[tuple[yaml.Node, tuple[Any, ...]]] = [(root, ())]
    seen = 0
    while stack and seen <= MAX_NODES:
        node, loc = stack.pop()
        seen += 1
        yield node, loc
        if isinstance(node, yaml.MappingNode):
            stack += [(v, (*loc, k.value if isinstance(k, yaml.ScalarNode) else "?")) for k, v in node.value]
        elif isinstance(node, yaml.SequenceNode):
            stack += [(v, (*loc, i)) for i, v in enumerate(node.value)]


def _node_errors(root: yaml.Node, path: Path) -> tuple[list[tuple[int, str]], bool]:
    """Problems the YAML loader lets through: duplicate keys (the last would silently win), numbers too
    long to read, alias bombs. Returns (errors, fatal): fatal ones stop before the document is built."""
    errors: set[tuple[int, str]] = set()
    fatal = False
    count = 0
    for node, loc in _walk(root):
        count += 1
        field = ".".join(str(p) for p in loc[:MAX_DEPTH]) or "(top level)"
        if len(loc) > MAX_DEPTH:  # only an alias can nest this deep: the scanner saw to the rest
            errors.add(_located(path, node.start_mark.line + 1, field, f"nested deeper than {MAX_DEPTH} levels "
                                "through aliases (a recursive alias?)"))
            return sorted(errors), True
        if isinstance(node, yaml.MappingNode):
            errors.update(_key_errors(node, loc, path))
        elif isinstance(node, yaml.ScalarNode) and len(node.value) > MAX_NUMBER_CHARS and node.tag in _NUMBER_TAGS:
            errors.add(_located(path, node.start_mark.line + 1, field,
                                f"number too long ({len(node.value)} characters)"))
            fatal = True
    if count > MAX_NODES:
        errors.add(_located(path, root.start_mark.line + 1, "(top level)",
                            f"more than {MAX_NODES} values once aliases are expanded (an alias bomb?)"))
        fatal = True
    return sorted(errors), fatal


def _key_errors(node: yaml.MappingNode, loc: tuple[Any, ...], path: Path) -> Iterator[tuple[int, str]]:
    """Keys of one mapping that are no strings (``1:``, ``null:``) or come twice."""
    first: dict[str, int] = {}
    for k, _ in node.value:
        if not isinstance(k, yaml.ScalarNode):
            continue  # a collection as key: the constructor refuses it ("unhashable key")
        line, key = k.start_mark.line + 1, ".".join(str(p) for p in (*loc, k.value))
        if k.tag not in (_STR_TAG, _MERGE_TAG):
            yield _located(path, line, key, f"a key must be a string, not {k.value!r} (quote it)")
        if k.value in first and k.tag != _MERGE_TAG:
            yield _located(path, line, key, f"duplicate key (first at line {first[k.value]})")
        first.setdefault(k.value, line)


_NUMBER_TAGS = {"tag:yaml.org,2002:int", "tag:yaml.org,2002:float"}
_STR_TAG, _MERGE_TAG = "tag:yaml.org,2002:str", "tag:yaml.org,2002:merge"


def _read_yaml(text: str, path: Path) -> tuple[yaml.Node | None, Any, list[tuple[int, str]]]:
    """(root node, data, problems): MissionError at once for YAML that cannot be read at all."""
    loader = None
    try:
        loader = yaml.SafeLoader(text)  # checks the characters already
        depth = _depth_error(text, path)
        if depth:
            raise MissionError(depth[1])
        root = loader.get_single_node()
        errors, fatal = _node_errors(root, path) if root is not None else ([], False)
        if fatal:
            raise MissionError([e for _, e in errors])
        return root, (loader.construct_document(root) if root is not None else None), errors
    except yaml.YAMLError as e:
        raise MissionError(_yaml_error(text, path, e)[1]) from None
    except (ValueError, RecursionError) as e:  # what the constructor may still raise on odd input
        raise MissionError(f"{path}: malformed YAML: {e}") from None
    finally:
        if loader is not None:
            loader.dispose()


def _parse(text: str, path: Path) -> tuple[Mission | None, yaml.Node, dict[Any, Any], list[tuple[int, str]]]:
    """(mission, YAML tree, data, every schema problem as (line, error)); the mission is None when there
    is a problem. MissionError at once when there is no mapping to validate."""
    root, data, errors = _read_yaml(text, path)
    if root is None:
        raise MissionError(f"{path}: the file is empty: a mission is a YAML mapping with schema_version, name, "
                           "site and targets")
    if not isinstance(data, dict):
        errors.append(_located(path, root.start_mark.line + 1, "(top level)",
                               "a mission is a YAML mapping with schema_version, name, site and targets"))
        raise MissionError([e for _, e in sorted(errors)])
    mission = None
    try:
        mission = Mission.model_validate(data)
    except ValidationError as e:  # (a key that is no string was reported above, at its line)
        errors += [_format_error(path, root, err) for err in e.errors() if err["type"] != "invalid_key"]
    return (None if errors else mission), root, data, errors


def parse_mission(text: str, path: Path) -> Mission:
    """The validated mission in ``text`` (read from ``path``); MissionError listing every problem."""
    mission, _, _, errors = _parse(text, path)
    if mission is None:
        raise MissionError([e for _, e in sorted(errors)])
    return mission


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputFileError(f"{path}: cannot read the mission: {e.strerror or e}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise MissionError(f"{path}:{line}: not UTF-8 text (byte 0x{raw[e.start]:02x})") from None


def load_mission(path: str | Path, *, check_files: bool = True) -> Mission:
    """Read and validate a mission; with ``check_files`` also check names and files it refers to.

    Relative paths (target photos, map folder) are resolved against the mission file's folder. The
    MissionError lists every problem of the file (``.errors``), sorted by line: with ``check_files``,
    the unknown names and missing files too, even when the schema is not met.
    """
    path = Path(path)
    mission, root, data, errors = _parse(_read_text(path), path)
    if mission is None:
        if check_files:
            errors += _reference_errors(data, root, path)
        raise MissionError([e for _, e in sorted(errors)])
    mission = _resolve_paths(mission, path.parent)
    if check_files:
        try:
            check_references(mission, path)
        except MissionError as e:
            raise MissionError(_with_lines(e.errors, path, root)) from None
    return mission


def field_lines(path: str | Path) -> dict[tuple[str, ...], int]:
    """The 1-based line of every key a (readable) mission file sets, by location: ``("safety",
    "max_speed_m_s") -> 27``; list items by their index as a string."""
    path = Path(path)
    root, _, _ = _read_yaml(_read_text(path), path)
    if root is None:
        return {}
    return {tuple(str(p) for p in loc): node.start_mark.line + 1 for node, loc in _walk(root) if loc}


def _with_lines(errors: Sequence[str], path: Path, root: yaml.Node) -> list[str]:
    """'file: field: message' errors of the reference checks, given the line of their field."""
    out = []
    for err in errors:
        field, sep, msg = err.removeprefix(f"{path}: ").partition(": ")
        if not (err.startswith(f"{path}: ") and sep and re.fullmatch(r"[\w.]+", field)):
            out.append((0, err))
            continue
        loc = tuple(int(p) if p.isdigit() else p for p in field.split("."))
        out.append(_located(path, _line_of(root, loc), field, msg))
    return [e for _, e in sorted(out)]


def _resolve_paths(m: Mission, base: Path) -> Mission:
    targets = tuple(
        t.model_copy(update={"photo": (base / t.photo)}) if t.photo is not None and not t.photo.is_absolute() else t
        for t in m.targets
    )
    site = m.site
    if isinstance(site, RealSite) and not site.map_dir.is_absolute():
        site = site.model_copy(update={"map_dir": base / site.map_dir})
    rp = m.rephotography
    if rp.checkpoint is not None and not rp.checkpoint.is_absolute():
        rp = rp.model_copy(update={"checkpoint": base / rp.checkpoint})
    return m.model_copy(update={"targets": targets, "site": site, "rephotography": rp})


def check_references(m: Mission, path: Path) -> None:
    """Names and files a mission refers to exist: target photos here, the rest by the site's World
    (simulator names, or a real site's map folder and geofence). MissionError listing every problem."""
    from rephoto.world import world_for

    errors = [f"{path}: targets.{i}.photo: target photo not found: {t.photo}"
              for i, t in enumerate(m.targets) if t.photo is not None and not t.photo.is_file()]
    ckpt = m.rephotography.checkpoint
    if ckpt is not None and not ckpt.is_file():
        errors.append(f"{path}: rephotography.checkpoint: KADFP weights not found: {ckpt}")
    try:
        world_for(m).check(path)
    except MissionError as e:
        errors += e.errors
    if errors:
        raise MissionError(errors)


def reference_names(data: Any) -> dict[str, str]:
    """The names a mission's data refers to in its site's world, by field: ``site.name``,
    ``sim.target_lighting``, ``sim.lighting``, ``sim.wind``, ``sim.conditions``, ``sim.changes.<i>`` and
    ``targets.<i>.viewpoint``. Read leniently (every string where a name belongs), so that the names of a
    mission that does not meet the schema are checked too."""
    names: dict[str, str] = {}
    if not isinstance(data, dict):
        return names
    site, sim, targets = data.get("site"), data.get("sim"), data.get("targets")
    if isinstance(site, dict) and isinstance(site.get("name"), str):
        names["site.name"] = site["name"]
    if isinstance(sim, dict):
        names.update({f"sim.{k}": sim[k] for k in ("target_lighting", "lighting", "wind", "conditions")
                      if isinstance(sim.get(k), str)})
        changes = sim.get("changes")
        if isinstance(changes, list | tuple):
            names.update({f"sim.changes.{i}": c for i, c in enumerate(changes) if isinstance(c, str)})
    for i, t in enumerate(targets if isinstance(targets, list | tuple) else ()):
        if isinstance(t, dict) and isinstance(t.get("viewpoint"), str):
            names[f"targets.{i}.viewpoint"] = t["viewpoint"]
    return names


def _reference_errors(data: dict[Any, Any], root: yaml.Node, path: Path) -> list[tuple[int, str]]:
    """(line, error) for the missing target photos and unknown names of a mission that does not meet the
    schema, as far as they can be read from its data; the names are checked by the World of its site kind."""
    from rephoto.world import check_names

    errors = []
    targets = data.get("targets")
    for i, t in enumerate(targets if isinstance(targets, list) else ()):
        photo = t.get("photo") if isinstance(t, dict) else None
        if isinstance(photo, str) and photo and not (path.parent / photo).is_file():
            field = f"targets.{i}.photo"
            errors.append(_located(path, _line_of(root, ("targets", i, "photo")), field,
                                   f"target photo not found: {path.parent / photo}"))
    site = data.get("site")
    for field, msg in check_names(site.get("kind") if isinstance(site, dict) else None, reference_names(data)):
        loc = tuple(int(p) if p.isdigit() else p for p in field.split("."))
        errors.append(_located(path, _line_of(root, loc), field, msg))
    return errors
