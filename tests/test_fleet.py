"""A fleet on a real Prefect server (`python -m flows.fleet`): docks as work pools, patrols of two docks at
once, a dock computer that dies mid-patrol and recovers by itself, and a dead vehicle that pauses its dock.

The patrols are stand-ins (tests/fleet_standin.py): real flows, workers, archive, drone lock and resume,
fake map and flight. The same concurrency test runs on SQLite and on PostgreSQL (Debian's, started by the
fleet); the PostgreSQL tests skip with one line when it is not installed.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("prefect")

from rephoto.archive import Archive
from rephoto.bench.fleet import RunningFleet, double_bookings, epoch, free_port, max_in_flight
from rephoto.bench.soak import _proc_table, child_processes

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
TARGETS = ("gauge_1", "gauge_2")


def _postgres_missing() -> str | None:
    from flows.postgres import DatabaseError, _pg_bin

    try:
        _pg_bin("postgres")
        _pg_bin("initdb")
    except DatabaseError as e:
        return str(e)
    return None


def _mission(tmp: Path, name: str, site: str, url: str | None) -> Path:
    link = f'link: {{mavlink: "{url}", timeout_s: 1}}\n' if url else ""
    text = (f"schema_version: 1\nname: {name}\nsite: {{kind: sim, name: {site}}}\n{link}targets:\n"
            + "".join(f"  - {{id: {t}, sim_pose: {{x: {i}, y: 0, z: -1.5}}}}\n" for i, t in enumerate(TARGETS))
            + "sim: {target_lighting: noon, lighting: noon}\n")
    p = tmp / f"{name}.yaml"
    p.write_text(text)
    return p


def _fleet_file(tmp: Path) -> Path:
    dead = f"udpout:127.0.0.1:{free_port()}"  # nothing listens there: a vehicle that died
    missions = {"north": _mission(tmp, "north", "indoor", None), "south": _mission(tmp, "south", "yard", None),
                "east": _mission(tmp, "east", "campus", dead)}
    docks = "".join(f"  - id: dock-{k}\n    vehicle: {'sim' if k != 'east' else dead}\n"
                    f"    patrols: [{{mission: {p.name}}}]\n" for k, p in missions.items())
    f = tmp / "fleet.yaml"
    f.write_text(f"schema_version: 1\nname: test-fleet\ndocks:\n{docks}")
    return f


def _start(tmp: Path, database: str) -> RunningFleet:
    env = {"REPHOTO_DATA": str(tmp / "data"), "REPHOTO_PATROL_DEPS": "fleet_standin:deps",
           "REPHOTO_STANDIN_DIR": str(tmp / "standin"), "REPHOTO_STANDIN_LOG": str(tmp / "flown.jsonl"),
           "REPHOTO_STANDIN_TARGET_S": "2.5", "PREFECT_WORKER_QUERY_SECONDS": "1",
           "PYTHONPATH": os.pathsep.join([str(TESTS), str(REPO)])}
    fleet = RunningFleet(_fleet_file(tmp), tmp, env, database)
    fleet.data, fleet.database = tmp / "data", database
    try:
        fleet.wait_ready()
    except RuntimeError:
        fleet.stop()
        raise
    return fleet


def _flown(fleet: RunningFleet) -> list[dict]:
    log = fleet.work / "flown.jsonl"
    return [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []


# The fleet's production database where this machine has one (CI has); SQLite, Prefect's default, elsewhere.
# Both run the same flows on the same server; only the recovery test needs PostgreSQL.
DATABASE = "sqlite" if _postgres_missing() else "postgresql"


@pytest.fixture(scope="module", params=[DATABASE])
def fleet(request):
    # not under pytest's own temporary folder: it is closed to others, and PostgreSQL runs as 'postgres' for root
    tmp = Path(tempfile.mkdtemp(prefix=f"rephoto-fleet-{request.param}-"))
    tmp.chmod(0o755)
    f = _start(tmp, request.param)
    yield f
    tree = set(child_processes(f.proc.pid))  # database, server, workers, flow runs
    assert tree and f.stop() == 0, f.text()[-3000:]
    time.sleep(1.0)
    assert not tree & set(_proc_table()), "the fleet left processes running after SIGTERM"
    shutil.rmtree(tmp, ignore_errors=True)


def test_two_docks_patrol_at_once_no_drone_is_booked_twice_and_a_dead_vehicle_pauses_only_its_dock(fleet):
    meet = fleet.work / "standin" / "meet"
    meet.mkdir(parents=True, exist_ok=True)
    (meet / "expect").write_text("2")  # north and south wait for each other before their first target
    runs = {m: fleet.run(f"dock-{m}-{m}") for m in ("north", "south", "east")}
    try:
        ends = {m: fleet.wait_state(r, {"COMPLETED", "FAILED", "CRASHED"}, 180) for m, r in runs.items()}
    finally:
        (meet / "expect").unlink()
    assert {m: e["state"]["type"] for m, e in ends.items()} == {"north": "COMPLETED", "south": "COMPLETED",
                                                                 "east": "FAILED"}
    ar = Archive(fleet.data / "archive")
    by_mission = {ar.patrol_info(p)["mission"]: p for p in ar.patrols()}
    for m in ("north", "south"):
        assert ar.archived_targets(by_mission[m]) == set(TARGETS)
    flown = _flown(fleet)
    spans = {m: [(e["t0"], e["t1"]) for e in flown if e["mission"] == m] for m in ("north", "south")}
    assert all(len(s) == len(TARGETS) for s in spans.values())
    assert all(max_in_flight(s) == 1 for s in spans.values())  # one drone flies one target at a time
    in_flight = [(epoch(ends[m]["start_time"]), epoch(ends[m]["end_time"])) for m in ("north", "south")]
    assert max_in_flight(in_flight) == 2  # the two docks' patrols flew at the same time
    pools = {p["name"]: p for p in fleet.call("POST", "/work_pools/filter", {})}
    assert all(pools[f"dock-{k}"]["concurrency_limit"] == 1 for k in ("north", "south", "east"))
    _dead_vehicle_paused_its_dock(fleet)


def _dead_vehicle_paused_its_dock(fleet: RunningFleet) -> None:
    queues = {k: fleet.call("GET", f"/work_queues/{fleet.deployment(f'dock-{k}-{k}')['work_queue_id']}")
              for k in ("north", "south", "east")}
    assert {k: q["is_paused"] for k, q in queues.items()} == {"north": False, "south": False, "east": True}
    later = fleet.run("dock-east-east")
    time.sleep(5)  # five polls of its worker: a paused queue hands nothing out
    assert fleet.flow_run(later)["state"]["name"] in ("Scheduled", "Late")
    arts = {a["key"]: a for a in fleet.call("POST", "/artifacts/filter", {}) if a.get("key")}
    note = arts["dock-dock-east-paused"]["data"]
    assert "cannot fly" in note and "work-queue resume" in note


def test_a_dock_that_dies_mid_patrol_resumes_by_itself_and_loses_nothing(fleet):
    if fleet.database != "postgresql":
        pytest.skip("the recovery runs on the fleet's production database (PostgreSQL)")
    ar = Archive(fleet.data / "archive")
    before = set(ar.patrols())
    first = fleet.run("dock-north-north")
    deadline = time.monotonic() + 120
    while not (new := sorted(set(ar.patrols()) - before)) or not ar.archived_targets(new[0]):
        assert time.monotonic() < deadline, fleet.text()[-3000:]
        time.sleep(0.2)
    killed_at = time.time()
    fleet.kill_dock_computer("dock-north", set(child_processes(fleet.worker_pid("dock-north"))))  # it died
    kept = ar.archived_targets(new[0])  # what the dock had archived when it died
    assert kept != set(TARGETS), "the patrol ended before the kill"
    crashed = fleet.wait_state(first, {"CRASHED", "COMPLETED", "FAILED"}, 120)
    assert crashed["state"]["type"] == "CRASHED", crashed["state"]
    deadline = time.monotonic() + 60
    while len(runs := fleet.runs_of("dock-north-north")) < 2 or runs[-1]["id"] == first:
        assert time.monotonic() < deadline, "no resumed run"
        time.sleep(1.0)
    resumed = fleet.wait_state(runs[-1]["id"], {"COMPLETED", "FAILED", "CRASHED"}, 180)
    assert resumed["state"]["type"] == "COMPLETED" and resumed["parameters"]["resume"] == "latest"
    recovery_s = epoch(resumed["created"]) - killed_at
    assert recovery_s < 60, f"the resumed run was created {recovery_s:.0f} s after the crash"
    pid = new[0]
    info = ar.patrol_info(pid)
    assert ar.archived_targets(pid) == set(TARGETS) and info["status"] == "complete"
    assert len(info["resumed_utc"]) == 1
    again = {e["target"] for e in _flown(fleet) if e["flow_run"] == resumed["id"]}
    assert not kept & again and again | kept == set(TARGETS)  # archived before the kill: not flown again
    rows = ar.index().query("patrol_id == @pid")
    assert sorted(rows.target_id) == sorted(TARGETS)  # nothing lost, nothing twice
    print(f"recovery: the resumed run was created {recovery_s:.0f} s after the dock died")


def test_double_bookings_count_overlapping_runs_of_one_dock_and_busy_refusals():
    run = {"dock": "a", "start": 0.0, "end": 10.0, "message": None}
    assert double_bookings([run, {**run, "start": 10.0, "end": 20.0}, {**run, "dock": "b"}]) == 0
    assert double_bookings([run, {**run, "start": 5.0, "end": 15.0}]) == 1
    busy = {**run, "start": 30.0, "end": 31.0, "message": "drone 'sim-indoor' is flying another patrol (pid 7)"}
    assert double_bookings([run, busy]) == 1
    assert max_in_flight([(0, 10), (5, 15), (14, 20), (20, 30)]) == 2
