"""Mission fuzzing: mutations of valid missions, guided by the mission JSON Schema, each knowing by
construction whether it must be refused, and which field and line the refusal must name.

``mutate(base, kind, rnd)`` returns a ``Case``: the file's bytes, whether it is valid, the field path
and (where the mutation pins it) the line an error must name. ``rnd`` is a ``random.Random``: the
benchmark seeds one, the tests let hypothesis drive one (``st.randoms()``). ``oracle(case)`` is the
independent cross-check: PyYAML plus ``jsonschema`` against missions/mission.schema.json, plus the
construction's word for what a JSON Schema cannot say (duplicate keys and ids, geofence order, names
the simulator does not know, numbers JSON cannot hold). ``check(case, path, status, stderr)`` is the
property on the CLI's answer; it returns the problems (empty: as it should be).
"""

from __future__ import annotations

import copy
import json
import math
import random
import re
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import yaml

REPO = Path(__file__).resolve().parents[2]
SCHEMA_PATH = REPO / "missions" / "mission.schema.json"
DEMOS = tuple(sorted((REPO / "missions").glob("demo-*.yaml")))

# a synthetic mission that uses every section (sim_pose targets, geofence, link, map policy)
SYNTHETIC: dict[str, Any] = {
    "schema_version": 1,
    "name": "fuzz-synthetic",
    "site": {"kind": "sim", "name": "indoor"},
    "link": {"mavlink": "udpout:127.0.0.1:14550", "camera": None, "timeout_s": 5.0},
    "map_policy": {"max_age_h": 48.0, "min_registered_ratio": 0.7, "min_localized_ratio": 0.9},
    "targets": [
        {"id": "gauge_1", "name": "Gauge", "viewpoint": "gauge_1", "theta_px": 4.0, "change_sensitivity": 0.5},
        {"id": "pose.2", "sim_pose": {"x": 1.0, "y": -0.5, "z": -1.5, "yaw_deg": 90.0, "pitch_deg": -5.0},
         "notes": "a pose target"},
    ],
    "sim": {"target_lighting": "noon", "lighting": "dusk", "changes": ["remove:workbench"], "speedup": 2.0},
    "safety": {"geofence": {"min_ned": [-6.0, -6.0, -4.0], "max_ned": [6.0, 6.0, 0.0]}, "max_speed_m_s": 1.5,
               "max_altitude_m": 4.0, "link_loss_action": "LAND", "battery_floor_pct": 30.0},
}

INVALID_KINDS = (
    "wrong_type", "out_of_range", "unknown_key", "non_string_key", "missing_required", "bad_enum", "nan_inf",
    "huge_number", "deep_nesting", "duplicate_id", "geofence_order", "unknown_name",
    "tab_indent", "unclosed_bracket", "duplicate_key", "binary_bytes", "empty_file",
)
VALID_KINDS = ("key_order", "in_range", "comments", "style")
KINDS = INVALID_KINDS + VALID_KINDS
YAML_KINDS = {"tab_indent", "unclosed_bracket", "binary_bytes", "empty_file"}  # no field to name
SEMANTIC_KINDS = {"duplicate_id", "geofence_order", "unknown_name", "duplicate_key"}
DEPTHS = (3, 20, 80, 400, 3000)  # rephoto refuses nesting past 64 levels by line alone
NAMED_DEPTH = 20  # up to this, the error must also name the field


@dataclass(frozen=True)
class Case:
    kind: str
    base: str
    data: bytes
    valid: bool
    field: tuple[Any, ...] | None = None  # the location an error must name (None: any, or none)
    line: int | None = None  # the line it must name, where the mutation pins it
    note: str = ""


@cache
def schema() -> dict[str, Any]:
    return json.loads(SCHEMA_PATH.read_text())


@cache
def bases() -> dict[str, dict[str, Any]]:
    """The valid missions mutations start from: the demo missions and SYNTHETIC."""
    out = {p.stem: yaml.safe_load(p.read_text()) for p in DEMOS}
    out["synthetic"] = SYNTHETIC
    return out


# ---- the schema, alongside the data ----------------------------------------------------------


def _resolve(sub: dict[str, Any], value: Any) -> dict[str, Any]:
    """Follow $ref, and pick the branch of anyOf/oneOf that ``value`` is meant for (not the null one)."""
    while True:
        if "$ref" in sub:
            sub = schema()["$defs"][sub["$ref"].rsplit("/", 1)[1]]
        elif "anyOf" in sub:
            sub = next(s for s in sub["anyOf"] if s.get("type") != "null")
        elif "oneOf" in sub and "properties" not in sub:  # the site: by its kind
            kind = value.get("kind") if isinstance(value, dict) else None
            sub = next((s for s in (_resolve(b, None) for b in sub["oneOf"])
                        if s["properties"]["kind"].get("const") == kind), _resolve(sub["oneOf"][0], None))
        else:
            return sub


def _nullable(sub: dict[str, Any]) -> bool:
    return any(s.get("type") == "null" for s in sub.get("anyOf", ()))


@dataclass(frozen=True)
class Slot:
    path: tuple[Any, ...]
    value: Any
    schema: dict[str, Any]  # resolved
    nullable: bool


def slots(data: Any) -> Iterator[Slot]:
    """Every value in ``data`` with its (resolved) schema."""
    stack: list[tuple[tuple[Any, ...], Any, dict[str, Any], bool]] = [((), data, schema(), False)]
    while stack:
        path, value, raw, nullable = stack.pop()
        sub = _resolve(raw, value)
        yield Slot(path, value, sub, nullable or _nullable(raw))
        if isinstance(value, dict):
            for k, v in value.items():
                if k in sub.get("properties", {}):
                    stack.append(((*path, k), v, sub["properties"][k], False))
        elif isinstance(value, list):
            items = sub.get("prefixItems") or []
            for i, v in enumerate(value):
                s = items[i] if i < len(items) else sub.get("items")
                if s is not None:
                    stack.append(((*path, i), v, s, False))


def _get(data: Any, path: tuple[Any, ...]) -> Any:
    for p in path:
        data = data[p]
    return data


def _set(data: Any, path: tuple[Any, ...], value: Any) -> None:
    _get(data, path[:-1])[path[-1]] = value


def _bounded(s: Slot) -> bool:
    return s.schema.get("type") == "number" and any(
        k in s.schema for k in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"))


def _pick(rnd: random.Random, items: list[Slot]) -> Slot:
    return items[rnd.randrange(len(items))]


def _marker(rnd: random.Random, prefix: str) -> str:
    return f"{prefix}_{rnd.randrange(10**6):06d}"


# ---- emitting YAML --------------------------------------------------------------------------


def dump(data: Any, rnd: random.Random | None = None) -> str:
    """YAML text, one scalar per line (no wrapping), in a style ``rnd`` picks (block when None)."""
    flow = False if rnd is None else rnd.choice([False, None, True])
    indent = 2 if rnd is None else rnd.choice([2, 4])
    start = bool(rnd and rnd.random() < 0.3)
    return yaml.safe_dump(data, sort_keys=False, allow_unicode=True, width=10**6, default_flow_style=flow,
                          indent=indent, explicit_start=start)


def _line_with(text: str, needle: str) -> int | None:
    return next((i + 1 for i, ln in enumerate(text.splitlines()) if needle in ln), None)


# ---- mutations that keep the mission valid -------------------------------------------------------


def _shuffle_keys(value: Any, rnd: random.Random) -> Any:
    if isinstance(value, dict):
        items = [(k, _shuffle_keys(v, rnd)) for k, v in value.items()]
        rnd.shuffle(items)
        return dict(items)
    if isinstance(value, list):
        return [_shuffle_keys(v, rnd) for v in value]
    return value


def _in_range(s: Slot, rnd: random.Random) -> float:
    lo = s.schema.get("minimum", s.schema.get("exclusiveMinimum", -1e3))
    hi = s.schema.get("maximum", s.schema.get("exclusiveMaximum", lo + 1e3))
    inside = (lambda v: lo < v < hi) if "exclusiveMinimum" in s.schema else (lambda v: lo <= v <= hi)
    v = rnd.uniform(lo, hi)
    v = v if inside(v) else (lo + hi) / 2
    short = round(v, rnd.randrange(0, 6))
    return short if rnd.random() < 0.5 and inside(short) else v


def _comment_lines(text: str, rnd: random.Random) -> str:
    lines = text.splitlines()
    for _ in range(rnd.randrange(1, 6)):
        i = rnd.randrange(len(lines) + 1)
        words = " ".join(rnd.choice(["note", "é", "{", "]", ":", "- x", "#", "'", "tab\tin comment"])
                         for _ in range(rnd.randrange(1, 5)))
        if i < len(lines) and rnd.random() < 0.5:
            lines[i] += f"  # {words}"  # no scalar spans lines (dump never wraps), so this is a comment
        else:
            lines.insert(i, " " * rnd.randrange(0, 6) + f"# {words}")
    return "\n".join(lines) + "\n"


def _valid(kind: str, name: str, data: dict[str, Any], rnd: random.Random) -> Case:
    if kind == "key_order":
        return Case(kind, name, dump(_shuffle_keys(data, rnd)).encode(), True)
    if kind == "in_range":
        numbers = [s for s in slots(data) if s.schema.get("type") == "number" and "geofence" not in s.path]
        for s in rnd.sample(numbers, min(len(numbers), rnd.randrange(1, 4))) if numbers else []:
            _set(data, s.path, _in_range(s, rnd))
        return Case(kind, name, dump(data).encode(), True)
    if kind == "comments":
        return Case(kind, name, _comment_lines(dump(data, rnd), rnd).encode(), True)
    return Case(kind, name, dump(data, rnd).encode(), True)  # style


# ---- mutations of the data that make it invalid ----------------------------------------------------


_WRONG: dict[str, Callable[[random.Random], Any]] = {
    "string": lambda rnd: _marker(rnd, "zzwrong"),
    "integer": lambda rnd: rnd.randrange(-1000, 1000),
    "boolean": lambda rnd: rnd.random() < 0.5,
    "array": lambda rnd: [rnd.randrange(10)],
    "object": lambda rnd: {"k": rnd.randrange(10)},
    "null": lambda rnd: None,
}
_ACCEPTS = {"number": {"integer"}, "string": set(), "integer": set(), "boolean": set(), "array": set(),
            "object": set()}


def _wrong_type(data: dict[str, Any], rnd: random.Random) -> tuple[tuple[Any, ...], Any]:
    typed = [s for s in slots(data) if s.path and "type" in s.schema]
    s = _pick(rnd, typed)
    want = s.schema["type"]
    choices = [t for t in _WRONG if t != want and t not in _ACCEPTS.get(want, set())
               and not (t == "null" and s.nullable)]
    if want in ("number", "integer") and rnd.random() < 0.3:
        return s.path, rnd.choice(["1", "2.5", "0", "-3", "1e3"])  # a quoted number is a string
    return s.path, _WRONG[rnd.choice(choices)](rnd)


def _out_of_range(s: Slot, rnd: random.Random) -> float:
    sch = s.schema
    step = rnd.choice([1e-6, 0.5, 1.0, 10.0, 1e6])
    lows = [("minimum", -step), ("exclusiveMinimum", 0.0 if rnd.random() < 0.5 else -step)]
    highs = [("maximum", step), ("exclusiveMaximum", 0.0 if rnd.random() < 0.5 else step)]
    options = [sch[k] + d for k, d in lows + highs if k in sch]
    return rnd.choice(options)


def _deep_text(depth: int, rnd: random.Random) -> str:
    """Flow-style nesting ``depth`` deep (as text: the YAML emitter itself would recurse too deep)."""
    local = random.Random(rnd.randrange(2**32))  # one draw, not thousands (hypothesis' budget per example)
    opens = [local.choice(["[", "{k: "]) for _ in range(depth)]
    return "".join(opens) + "1" + "".join("]" if o == "[" else "}" for o in reversed(opens))


def _data_mutation(kind: str, data: dict[str, Any], rnd: random.Random) -> tuple[tuple[Any, ...], bool] | None:
    """Apply ``kind`` to ``data`` in place: (path it names, whether the text pins the line), or None
    when this mission offers no place for it."""
    if kind in ("out_of_range", "huge_number", "nan_inf"):  # a mission with no number gets one
        data.setdefault("safety", {}).setdefault("max_speed_m_s", 2.0)
    all_slots = list(slots(data))
    if kind == "wrong_type":
        path, value = _wrong_type(data, rnd)
        _set(data, path, value)
        return path, isinstance(value, str) and value.startswith("zzwrong")
    if kind in ("out_of_range", "huge_number"):
        bounded = [s for s in all_slots if _bounded(s)]
        s = _pick(rnd, bounded)
        huge = rnd.choice([10**rnd.randrange(3, 60), float(10**rnd.randrange(200, 308)), -(10**rnd.randrange(3, 40))])
        _set(data, s.path, _out_of_range(s, rnd) if kind == "out_of_range" else huge)
        if kind == "huge_number" and not _bounds_refuse(s, _get(data, s.path)):
            _set(data, s.path, 10 ** 400)  # beyond any float
        return s.path, False
    if kind == "unknown_key":
        objects = [s for s in all_slots if isinstance(s.value, dict) and s.schema.get("additionalProperties") is False]
        s = _pick(rnd, objects)
        key = _marker(rnd, "zzkey")
        s.value[key] = rnd.choice([1, "x", None, [1], {"a": 1}])
        return (*s.path, key), True
    if kind == "non_string_key":  # YAML reads 12, null, true, 2.5 as keys that are no strings
        objects = [s for s in all_slots if isinstance(s.value, dict)]
        s = _pick(rnd, objects)
        key = rnd.choice([700000 + rnd.randrange(10**5), None, True, False, 2.5])
        s.value[key] = rnd.choice([1, "x"])
        spelled = {None: "null", True: "true", False: "false"}.get(key, str(key))  # type: ignore[call-overload]
        return (*s.path, spelled), isinstance(key, int) and not isinstance(key, bool)
    if kind == "missing_required":
        have = [(s, k) for s in all_slots if isinstance(s.value, dict) for k in s.schema.get("required", ())
                if k in s.value]
        s, k = have[rnd.randrange(len(have))]
        del s.value[k]
        return (*s.path, k), False
    if kind == "bad_enum":
        enums = [s for s in all_slots if s.path and ("enum" in s.schema or "const" in s.schema)]
        s = _pick(rnd, enums)
        allowed = s.schema.get("enum") or [s.schema["const"]]
        bad = rnd.choice([str(allowed[0]).lower() + "x", str(allowed[0]).swapcase(), _marker(rnd, "zzenum"), 2, ""])
        bad = bad if bad not in allowed and str(bad) not in map(str, allowed) else _marker(rnd, "zzenum")
        _set(data, s.path, bad)
        return s.path, isinstance(bad, str) and bad.startswith("zzenum")
    if kind == "nan_inf":
        numbers = [s for s in all_slots if s.schema.get("type") == "number"]
        s = _pick(rnd, numbers)
        _set(data, s.path, rnd.choice([math.nan, math.inf, -math.inf]))
        return s.path, False
    return _semantic(kind, data, rnd)


def _bounds_refuse(s: Slot, v: float) -> bool:
    sch = s.schema
    return (v > sch.get("maximum", math.inf) or v >= sch.get("exclusiveMaximum", math.inf)
            or v < sch.get("minimum", -math.inf) or v <= sch.get("exclusiveMinimum", -math.inf))


def _semantic(kind: str, data: dict[str, Any], rnd: random.Random) -> tuple[tuple[Any, ...], bool] | None:
    """What the JSON Schema cannot say, invalid by construction."""
    if kind == "duplicate_id":
        targets = data["targets"]
        if len(targets) < 2:
            targets.append({**copy.deepcopy(targets[0]), "id": "fuzz_extra"})
        i, j = rnd.sample(range(len(targets)), 2)
        targets[j]["id"] = targets[i]["id"]
        return ("targets",), False
    if kind == "geofence_order":
        fence = data.setdefault("safety", {}).setdefault("geofence", copy.deepcopy(SYNTHETIC["safety"]["geofence"]))
        axis = rnd.randrange(3)
        lo, hi = fence["min_ned"][axis], fence["max_ned"][axis]
        fence["min_ned"][axis], fence["max_ned"][axis] = (hi, lo) if rnd.random() < 0.7 else (lo, lo)
        return ("safety", "geofence"), False
    if kind == "unknown_name":
        spots = [("site", "name")] + [("targets", i, "viewpoint") for i, t in enumerate(data["targets"])
                                      if "viewpoint" in t]
        spots += [("sim", k) for k in ("lighting", "target_lighting") if "sim" in data]
        path = spots[rnd.randrange(len(spots))]
        _set(data, path, _marker(rnd, "zzname"))
        return path, True
    raise AssertionError(kind)


# ---- mutations of the text ----------------------------------------------------------------------


_BAD_BYTES = (0xFF, 0xFE, 0xC0, 0x00, 0x01, 0x08, 0x1B, 0x7F)  # never UTF-8, or characters YAML refuses
_LINE_BREAKS = {0x0A, 0x0D, 0x85, 0xA8, 0xA9}  # and bytes that could make a line break (NEL, U+2028/9)


def _text_mutation(kind: str, name: str, data: dict[str, Any], rnd: random.Random) -> Case:
    text = dump(data)
    lines = text.splitlines()
    if kind == "empty_file":
        body = rnd.choice(["", "\n", "   \n\n", "# only a comment\n", "---\n", "...\n"])
        return Case(kind, name, body.encode(), False)
    if kind == "binary_bytes":
        raw = text.encode()
        at = rnd.randrange(len(raw) + 1)
        while at < len(raw) and raw[at] & 0xC0 == 0x80:  # not inside a character
            at += 1
        junk = bytearray(b for b in rnd.randbytes(rnd.randrange(0, 12)) if b not in _LINE_BREAKS)
        junk.insert(rnd.randrange(len(junk) + 1), rnd.choice(_BAD_BYTES))
        return Case(kind, name, raw[:at] + bytes(junk) + raw[at:], False, line=raw.count(b"\n", 0, at) + 1)
    if kind == "tab_indent":
        indented = [i for i, ln in enumerate(lines) if ln.startswith("  ")]
        i = rnd.choice(indented)
        lines[i] = "\t" + lines[i].lstrip(" ")
        return Case(kind, name, ("\n".join(lines) + "\n").encode(), False, line=i + 1)
    if kind == "unclosed_bracket":  # after the last closing bracket, so none can close it
        values = [i for i, ln in enumerate(lines) if re.search(r": \S", ln)
                  and not re.search(r"[\]}]", "\n".join(lines[i:]))] or [len(lines) - 1]
        i = rnd.choice(values)
        lines[i] = re.sub(r": (\S)", lambda m: ": " + rnd.choice("[{") + m.group(1), lines[i], count=1)
        return Case(kind, name, ("\n".join(lines) + "\n").encode(), False)
    if kind == "duplicate_key":
        scalar = [i for i, ln in enumerate(lines) if re.match(r"^(\s*)(- )?[A-Za-z_]\w*: [^\[{]", ln)]
        i = rnd.choice(scalar)
        m = re.match(r"^(\s*)(- )?([A-Za-z_]\w*): (.*)$", lines[i])
        assert m is not None
        indent = m.group(1) + ("  " if m.group(2) else "")
        lines.insert(i + 1, f"{indent}{m.group(3)}: {m.group(4)}")
        return Case(kind, name, ("\n".join(lines) + "\n").encode(), False, field=(m.group(3),), line=i + 2)
    raise AssertionError(kind)


def mutate(name: str, kind: str, rnd: random.Random) -> Case:
    """One mutation ``kind`` of the base mission ``name`` (a key of ``bases()``)."""
    data = copy.deepcopy(bases()[name])
    if kind in VALID_KINDS:
        return _valid(kind, name, data, rnd)
    if kind in {"tab_indent", "unclosed_bracket", "duplicate_key", "binary_bytes", "empty_file"}:
        return _text_mutation(kind, name, data, rnd)
    if kind == "deep_nesting":
        s = _pick(rnd, [s for s in slots(data) if s.path])
        marker = _marker(rnd, "zzdeep")
        _set(data, s.path, marker)
        text = dump(data)
        depth = rnd.choice(DEPTHS)
        field = s.path if depth <= NAMED_DEPTH else None
        return Case(kind, name, text.replace(marker, _deep_text(depth, rnd)).encode(), False, field=field,
                    line=_line_with(text, marker), note=f"depth {depth}")
    path, pinned = _data_mutation(kind, data, rnd)
    text = dump(data, rnd)
    line = None
    if pinned:
        marker = f"{path[-1]}:" if kind in ("unknown_key", "non_string_key") else str(_get(data, path))
        line = _line_with(text, marker)
    return Case(kind, name, text.encode(), False, field=path, line=line)


# ---- the oracle and the property ----------------------------------------------------------------


def _finite(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, list):
        return all(_finite(v) for v in value)
    return not (isinstance(value, int) and abs(value) > sys.float_info.max)  # no float holds it


def oracle(case: Case) -> str | None:
    """Independent of rephoto: None when PyYAML + jsonschema + the construction agree on the case's
    validity, else what disagrees (a bug of the mutator, or of the published schema)."""
    try:
        data = yaml.safe_load(case.data.decode("utf-8"))
        broken = False
    except (yaml.YAMLError, UnicodeDecodeError, ValueError, RecursionError):
        data, broken = None, True
    if broken or not isinstance(data, dict):
        schema_ok = False
    else:
        try:
            schema_ok = _finite(data) and jsonschema.Draft202012Validator(schema()).is_valid(data)
        except RecursionError:  # nested too deep for any mission
            schema_ok = False
    if case.kind in SEMANTIC_KINDS:
        return None if not case.valid else ("jsonschema refuses a valid case" if not schema_ok else None)
    if schema_ok != case.valid:
        return f"jsonschema says {'valid' if schema_ok else 'invalid'}, the construction {case.valid}"
    return None


def _field_ok(named: str, want: tuple[Any, ...]) -> bool:
    """``named`` (dotted) is ``want`` or one of its ancestors or descendants (not the top level)."""
    full = ".".join(str(p) for p in want)
    return bool(named and full) and (named == full or full.startswith(named + ".") or named.startswith(full + "."))


def check(case: Case, path: str, status: int, stdout: str, stderr: str) -> list[str]:
    """The property on ``rephoto mission validate PATH``; the problems found (empty when it held)."""
    problems = []
    if "Traceback" in stderr or "Traceback" in stdout:
        problems.append("traceback")
    if case.valid:
        if status != 0:
            problems.append(f"a valid mission was refused (status {status}): {stderr.strip()[:300]}")
        return problems
    if status != 2:
        problems.append(f"status {status}, want 2")
    where = re.compile(re.escape(path) + r":(?:(?P<line>\d+):)? (?P<rest>.*)$")
    lines = [m for ln in stderr.splitlines() if (m := where.search(ln))]
    if not lines:
        return [*problems, f"no 'file:line:' error line naming {path}: {stderr.strip()[:300]}"]
    with_line = [m for m in lines if m["line"]]
    no_line_ok = case.kind == "empty_file"
    if not with_line and not no_line_ok:
        problems.append(f"no error names a line: {stderr.strip()[:300]}")
    if case.line is not None and not any(int(m["line"]) == case.line for m in with_line):
        problems.append(f"no error names line {case.line}: {stderr.strip()[:300]}")
    if case.field is not None:
        fields = [m["rest"].split(": ", 1)[0] for m in lines]
        named = (any(f.split(".")[-1] == case.field[-1] for f in fields) if case.kind == "duplicate_key"
                 else any(_field_ok(f, case.field) for f in fields))
        if not named:
            want = ".".join(map(str, case.field))
            problems.append(f"no error names the field {want}: {stderr.strip()[:300]}")
    return problems
