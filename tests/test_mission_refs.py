"""Every reference problem of a mission at once: unknown simulator names (site, viewpoints, lightings,
conditions, scene changes) and missing photos are listed with their file:line beside the schema errors,
and nothing flies on such a mission."""

import contextlib
import io
import textwrap
from pathlib import Path

import pytest

from rephoto import cli
from rephoto.mission import MissionError, load_mission, reference_names

BAD = textwrap.dedent(
    """\
    schema_version: 7
    name: refs
    site: {kind: sim, name: indoor}
    targets:
      - id: a
        viewpoint: gauge_1
        theta_px: -3
      - id: b
        viewpoint: nowhere
      - id: c
        viewpoint: elsewhere
      - id: d
        photo: photos/missing.jpg
    sim:
      target_lighting: noon
      lighting: eclipse
      conditions: stormy
      changes:
        - remove:workbench
        - remove:no_such_thing
        - melt:wall
    """
)

# (line, field, a piece of the message): the two schema errors and every unknown reference
EXPECTED = [
    (1, "schema_version", "Input should be 1"),
    (7, "targets.0.theta_px", "greater than 0"),
    (9, "targets.1.viewpoint", "unknown viewpoint 'nowhere'; known: "),
    (11, "targets.2.viewpoint", "unknown viewpoint 'elsewhere'"),
    (13, "targets.3.photo", "target photo not found: "),
    (16, "sim.lighting", "unknown lighting 'eclipse'"),
    (17, "sim.conditions", "unknown conditions preset 'stormy'"),
    (20, "sim.changes.1", "unknown object 'no_such_thing'"),
    (21, "sim.changes.2", "bad change spec 'melt:wall'"),
]


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "m.yaml"
    p.write_text(text)
    return p


def validate(*paths) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = cli.main(["mission", "validate", *map(str, paths)])
    return status, out.getvalue(), err.getvalue()


def assert_listed(lines: list[str], path: Path, expected) -> None:
    assert len(lines) == len(expected), "\n".join(lines)
    for line, (n, field, needle) in zip(lines, expected, strict=True):
        assert line.startswith(f"{path}:{n}: {field}: ") and needle in line, line


def test_validate_lists_every_unknown_reference_with_the_schema_errors(tmp_path):
    path = write(tmp_path, BAD)
    status, out, err = validate(path)
    assert status == 2 and out == "" and "Traceback" not in err
    assert_listed(err.splitlines(), path, EXPECTED)


def test_load_mission_raises_the_same_list_and_without_check_files_only_the_schema(tmp_path):
    path = write(tmp_path, BAD)
    with pytest.raises(MissionError) as e:
        load_mission(path)
    assert_listed(list(e.value.errors), path, EXPECTED)
    with pytest.raises(MissionError) as e:
        load_mission(path, check_files=False)
    assert_listed(list(e.value.errors), path, EXPECTED[:2])


def test_a_mission_that_meets_the_schema_lists_every_unknown_reference_too(tmp_path):
    text = BAD.replace("schema_version: 7", "schema_version: 1").replace("    theta_px: -3\n", "")
    text = text.replace("    photo: photos/missing.jpg", "    sim_pose: {x: 1, y: 2, z: -1.5}")
    path = write(tmp_path, text)
    with pytest.raises(MissionError) as e:
        load_mission(path)
    shift = [(n - 1, f, m) for n, f, m in EXPECTED if n > 7 and f != "targets.3.photo"]
    assert_listed(list(e.value.errors), path, shift)


def test_an_unknown_site_is_listed_with_the_names_that_do_not_need_it(tmp_path):
    path = write(tmp_path, BAD.replace("name: indoor", "name: moon"))
    status, _, err = validate(path)
    assert status == 2
    site = [(3, "site.name", "unknown site 'moon'; known: campus, indoor, yard")]
    # viewpoints and the objects of changes need a site to be checked against; a change's syntax does not
    expected = sorted(EXPECTED[:2] + site + [e for e in EXPECTED if e[1].startswith(("sim.", "targets.3"))
                                             and e[1] != "sim.changes.1"])
    assert_listed(err.splitlines(), path, expected)


def test_names_are_read_leniently_from_data_the_schema_refuses():
    data = {"site": {"kind": "sim", "name": 3}, "sim": {"lighting": "dusk", "changes": ["a", 2, "b"], "wind": None},
            "targets": [{"viewpoint": "v"}, "junk", {"viewpoint": ["x"]}, {"viewpoint": "w"}]}
    assert reference_names(data) == {"sim.lighting": "dusk", "sim.changes.0": "a", "sim.changes.2": "b",
                                     "targets.0.viewpoint": "v", "targets.3.viewpoint": "w"}
    assert reference_names(["not", "a", "mapping"]) == {}


def test_patrol_refuses_an_invalid_mission_with_the_same_listing_before_anything_flies(tmp_path, capsys):
    path = write(tmp_path, BAD)
    data = tmp_path / "data"
    status = cli.main(["patrol", "--mission", str(path), "--data", str(data), "--reports", str(tmp_path / "rep")])
    err = capsys.readouterr().err
    assert status == 2 and "Traceback" not in err
    lines = err.splitlines()
    assert lines[0].startswith(f"rephoto: error: {path}:1: schema_version: ")
    assert_listed([lines[0].removeprefix("rephoto: error: "), *lines[1:]], path, EXPECTED)
    assert not (data / "archive").exists()
