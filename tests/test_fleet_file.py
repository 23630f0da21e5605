"""The fleet file and `python -m flows.fleet`'s refusals: one line per problem, exit 2, nothing started."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from rephoto.bench.fleet import free_port
from rephoto.fleet import FleetError, load_fleet

REPO = Path(__file__).resolve().parents[1]
INDOOR = REPO / "missions" / "demo-indoor.yaml"
YARD = REPO / "missions" / "demo-yard.yaml"


def _fleet(tmp: Path, docks: str) -> Path:
    p = tmp / "fleet.yaml"
    p.write_text(f"schema_version: 1\nname: f\ndocks:\n{docks}")
    return p


def _dock(name: str, mission: Path, vehicle: str = "sim") -> str:
    return f"  - id: {name}\n    vehicle: {vehicle}\n    patrols:\n      - {{mission: {mission}}}\n"


def test_the_demo_fleet_gives_each_dock_its_own_drone():
    fleet = load_fleet(REPO / "missions" / "fleet.yaml")
    assert fleet.keys == {"dock-indoor": "sim-indoor", "dock-yard": "sim-yard", "dock-campus": "sim-campus"}
    dock = fleet.fleet.docks[0]
    assert fleet.mission_path(dock, 0) == INDOOR.resolve() and dock.patrols[0].cron == "0 6 * * *"


@pytest.mark.parametrize(("docks", "needles"), [
    (_dock("a", INDOOR) + _dock("a", YARD), ["fleet.yaml:3: docks: duplicate dock ids: a"]),
    (_dock("a", REPO / "missions" / "nope.yaml"), ["fleet.yaml:7: docks.0.patrols.0.mission: unknown mission"]),
    (_dock("a", INDOOR) + _dock("b", INDOOR), ["fleet.yaml:9: docks.1.vehicle: docks 'a' and 'b' fly one drone"]),
    (_dock("a", INDOOR, "udpout:10.0.0.9:14550") + _dock("b", YARD, "udpout:10.0.0.9:14550"),
     ["docks.1.vehicle: docks 'a' and 'b' fly one drone (udpout-10.0.0.9-14550)"]),
    ("  - id: a\n    patrols:\n      - {mission: " + str(INDOOR) + "}\n      - {mission: " + str(YARD) + "}\n",
     ["docks.0.vehicle: dock 'a' would fly 2 drones (sim-indoor, sim-yard)"]),
    ("  - id: a\n    patrols:\n      - {mission: " + str(INDOOR) + ", cron: '0 6 *'}\n",
     ["fleet.yaml:6: docks.0.patrols.0.cron: a cron schedule has 5 fields"]),
    ("  - id: a\n    patrols: []\n", ["docks.0.patrols: give at least one patrol"]),
    ("  - {id: 'a b', patrols: [{mission: " + str(INDOOR) + "}]}\n", ["docks.0.id: must be 1-64 letters"]),
])
def test_a_bad_fleet_file_names_the_line_and_field(tmp_path, docks, needles):
    with pytest.raises(FleetError) as e:
        load_fleet(_fleet(tmp_path, docks))
    for needle in needles:
        assert any(needle in line for line in e.value.errors), e.value.errors


def test_a_mission_that_does_not_validate_is_named_with_its_own_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(INDOOR.read_text().replace("max_speed_m_s: 1.0", "max_speed_m_s: -1"))
    with pytest.raises(FleetError) as e:
        load_fleet(_fleet(tmp_path, _dock("a", bad)))
    (line,) = e.value.errors
    assert "docks.0.patrols.0.mission: invalid mission:" in line and "bad.yaml:" in line and "max_speed_m_s" in line


def _serve_fleet(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin", "PREFECT_API_URL": f"http://127.0.0.1:{free_port()}/api",
           "REPHOTO_DATA": str(cwd / "data")}
    return subprocess.run([sys.executable, "-m", "flows.fleet", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=60)


def test_serve_fleet_refuses_a_bad_fleet_file_with_one_line_per_problem_and_exit_2(tmp_path):
    run = _serve_fleet(str(_fleet(tmp_path, _dock("a", INDOOR) + _dock("b", INDOOR))), cwd=tmp_path)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines() == [
        f"serve-fleet: {tmp_path / 'fleet.yaml'}:9: docks.1.vehicle: docks 'a' and 'b' fly one drone (sim-indoor); "
        "give each dock its own"]
    assert not (tmp_path / "data").exists()  # no database was made


def test_serve_fleet_refuses_a_database_that_does_not_answer(tmp_path):
    t0 = time.monotonic()
    url = f"postgresql+asyncpg://prefect@127.0.0.1:{free_port()}/prefect"
    run = _serve_fleet(str(REPO / "missions" / "fleet.yaml"), "--database", url, cwd=tmp_path)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    (line,) = run.stderr.strip().splitlines()
    assert line.startswith("serve-fleet: database 127.0.0.1:") and "does not answer" in line
    assert time.monotonic() - t0 < 30 and "Prefect server" not in run.stdout
