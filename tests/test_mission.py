import json
import textwrap
from pathlib import Path

import pytest

from rephoto.mission import MissionError, load_mission, mission_json_schema

GOOD = textwrap.dedent(
    """\
    schema_version: 1
    name: demo-indoor
    site: {kind: sim, name: indoor}
    targets:
      - id: gauge_1
        viewpoint: gauge_1
        theta_px: 3
      - id: t2
        sim_pose: {x: 1, y: 2, z: -1.5, yaw_deg: 90}
    sim:
      target_lighting: noon
      lighting: dusk
    safety:
      max_speed_m_s: 1.5
    """
)


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "m.yaml"
    p.write_text(text)
    return p


def test_good_mission_loads(tmp_path):
    m = load_mission(write(tmp_path, GOOD), check_files=False)
    assert [t.id for t in m.targets] == ["gauge_1", "t2"]
    assert m.site.kind == "sim" and m.sim.lighting == "dusk" and m.safety.max_speed_m_s == 1.5
    assert m.targets[1].sim_pose.yaw_deg == 90


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (lambda s: s.replace("  max_speed_m_s: 1.5", "  max_sped: 1.5"), r"m.yaml:14: safety.max_sped: unknown key"),
        (lambda s: s.replace("theta_px: 3", "theta_px: -3"), r"m.yaml:7: targets.0.theta_px"),
        (lambda s: s.replace("    viewpoint: gauge_1\n", ""), r"targets.0: give exactly one of"),
        (lambda s: s.replace("id: t2", "id: gauge_1"), r"duplicate target ids: gauge_1"),
        (lambda s: s.replace("schema_version: 1", "schema_version: 7"), r"m.yaml:1: schema_version"),
        (lambda s: s.replace("targets:", "targets: [\n"), r"m.yaml:\d+: malformed YAML"),
    ],
)
def test_bad_missions_name_file_line_and_field(tmp_path, edit, expect):
    with pytest.raises(MissionError, match=expect):
        load_mission(write(tmp_path, edit(GOOD)), check_files=False)


def test_missing_target_photo_is_named(tmp_path):
    text = GOOD.replace("viewpoint: gauge_1", "photo: photos/nope.jpg")
    with pytest.raises(MissionError, match=r"targets.0.photo: target photo not found: .*photos/nope.jpg"):
        load_mission(write(tmp_path, text))


def test_json_schema_is_valid_json_and_forbids_unknown_keys():
    schema = mission_json_schema()
    text = json.dumps(schema)
    assert "targets" in schema["properties"] and schema["additionalProperties"] is False
    assert json.loads(text)["title"] == "rephoto mission"


REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted(p for p in (REPO / "missions").glob("*.yaml") if p.name != "fleet.yaml"),
                         ids=lambda p: p.name)
def test_every_example_mission_validates_with_its_references(path):
    m = load_mission(path)
    assert m.targets


def test_published_schema_is_current():
    published = json.loads((REPO / "missions" / "mission.schema.json").read_text())
    fix = "run: rephoto mission schema --out missions/mission.schema.json"
    assert published == json.loads(json.dumps(mission_json_schema())), fix


def test_changes_with_unknown_names_are_refused_before_flight(tmp_path):
    text = GOOD.replace("  lighting: dusk\n", "  lighting: dusk\n  changes: [remove:no_such_thing]\n")
    with pytest.raises(MissionError, match=r"m.yaml:13: sim.changes.0: .*no_such_thing"):
        load_mission(write(tmp_path, text))


def test_nan_and_inf_are_refused(tmp_path):
    text = GOOD.replace("sim_pose: {x: 1, y: 2", "sim_pose: {x: .nan, y: .inf")
    with pytest.raises(MissionError, match=r"targets.1.sim_pose.x"):
        load_mission(write(tmp_path, text), check_files=False)


def test_wind_spec_is_checked_before_flight(tmp_path):
    ok = load_mission(write(tmp_path, GOOD.replace("lighting: dusk", "lighting: dusk\n  wind: '2@270~0.5'")))
    assert ok.sim.wind == "2@270~0.5"
    with pytest.raises(MissionError, match=r"sim.wind: .*SPEED\[@FROM_DEG\]"):
        load_mission(write(tmp_path, GOOD.replace("lighting: dusk", "lighting: dusk\n  wind: 'strong'")))


def test_conditions_preset_is_checked_before_flight(tmp_path):
    ok = load_mission(write(tmp_path, GOOD.replace("lighting: dusk", "lighting: dusk\n  conditions: paper")))
    assert ok.sim.conditions == "paper"
    with pytest.raises(MissionError, match=r"sim.conditions: unknown conditions preset 'stormy' \(known: calm"):
        load_mission(write(tmp_path, GOOD.replace("lighting: dusk", "lighting: dusk\n  conditions: stormy")))


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (lambda s: s.replace("max_speed_m_s: 1.5", "max_speed_m_s: '1.5'"), r"m.yaml:14: safety.max_speed_m_s: "),
        (lambda s: s.replace("max_speed_m_s: 1.5", "max_speed_m_s: true"), r"m.yaml:14: safety.max_speed_m_s: "),
        (lambda s: s.replace("schema_version: 1", "schema_version: true"), r"m.yaml:1: schema_version: "),
        (lambda s: s.replace("{kind: sim, name: indoor}", "{name: indoor}"), r"m.yaml:3: site.kind: missing"),
        (lambda s: s.replace("  - id: t2\n", "  - id: t2\n    id: t3\n"), r"m.yaml:9: targets.1.id: duplicate key"),
    ],
    ids=["quoted-number", "bool-number", "bool-version", "no-site-kind", "duplicate-key"],
)
def test_what_the_json_schema_refuses_the_validator_refuses_too(tmp_path, edit, expect):
    import jsonschema
    import yaml

    text = edit(GOOD)
    schema = json.loads((REPO / "missions" / "mission.schema.json").read_text())
    data = yaml.safe_load(text)
    if "duplicate key" not in expect:  # a duplicate key is gone once loaded: no schema can see it
        assert not jsonschema.Draft202012Validator(schema).is_valid(data)
    with pytest.raises(MissionError, match=expect):
        load_mission(write(tmp_path, text), check_files=False)


def test_every_schema_error_is_listed_in_line_order(tmp_path):
    text = GOOD.replace("theta_px: 3", "theta_px: -3").replace("schema_version: 1", "schema_version: 7")
    text = text.replace("max_speed_m_s: 1.5", "max_sped: 1.5")
    with pytest.raises(MissionError) as e:
        load_mission(write(tmp_path, text), check_files=False)
    assert [err.split(": ")[1] for err in e.value.errors] == ["schema_version", "targets.0.theta_px", "safety.max_sped"]
    assert [int(err.split(":")[1]) for err in e.value.errors] == [1, 7, 14]
