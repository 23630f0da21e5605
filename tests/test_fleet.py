"""A fleet on a real Prefect server (`python -m flows.fleet`): docks as work pools, patrols of two docks at
once, a dock computer that dies mid-patrol and recovers by itself, and a dead vehicle that pauses its dock.

The patrols are stand-ins (tests/fleet_standin.py): real flows, workers, archive, drone lock and resume,
fake map and flight. The same concurrency test runs on SQLite and on PostgreSQL (Debian's, started by the
fleet); the PostgreSQL tests skip with one line when it is not installed.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("prefect")

import itertools

from rephoto.archive import Archive

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
TARGETS = ("gauge_1", "gauge_2", "valve_1")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    dead = f"udpout:127.0.0.1:{_free_port()}"  # nothing listens there: a vehicle that died
    missions = {"north": _mission(tmp, "north", "indoor", None), "south": _mission(tmp, "south", "yard", None),
                "east": _mission(tmp, "east", "campus", dead)}
    docks = "".join(f"  - id: dock-{k}\n    vehicle: {'sim' if k != 'east' else dead}\n"
                    f"    patrols: [{{mission: {p.name}}}]\n" for k, p in missions.items())
    f = tmp / "fleet.yaml"
    f.write_text(f"schema_version: 1\nname: test-fleet\ndocks:\n{docks}")
    return f


class Fleet:
    """A running ``python -m flows.fleet`` and its REST API."""

    def __init__(self, tmp: Path, database: str) -> None:
        self.tmp, self.api = tmp, f"http://127.0.0.1:{_free_port()}/api"
        self.data, self.log = tmp / "data", tmp / "flown.jsonl"
        self.env = {**os.environ, "PREFECT_HOME": str(tmp / "home"), "PREFECT_API_URL": self.api,
                    "PREFECT_SERVER_UI_ENABLED": "false", "PREFECT_LOGGING_LEVEL": "WARNING",
                    "REPHOTO_DATA": str(self.data), "REPHOTO_REPO": str(REPO),
                    "REPHOTO_PATROL_DEPS": "fleet_standin:deps", "REPHOTO_STANDIN_DIR": str(tmp / "standin"),
                    "REPHOTO_STANDIN_LOG": str(self.log), "REPHOTO_STANDIN_TARGET_S": "4",
                    "PYTHONPATH": os.pathsep.join([str(TESTS), str(REPO)])}
        args = [] if database == "postgresql" else ["--database", f"sqlite+aiosqlite:///{tmp / 'prefect.db'}"]
        self.out = open(tmp / "fleet.log", "w+")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "flows.fleet", str(_fleet_file(tmp)), "--db-port",
                                      str(_free_port()), *args], cwd=REPO, env=self.env, stdout=self.out,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self._wait_ready(240)

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while "serve-fleet: ready" not in self.text():
            assert self.proc.poll() is None, f"the fleet exited ({self.proc.returncode}):\n{self.text()[-3000:]}"
            assert time.monotonic() < deadline, f"the fleet did not start:\n{self.text()[-3000:]}"
            time.sleep(0.5)

    def text(self) -> str:
        self.out.flush()
        return (self.tmp / "fleet.log").read_text(errors="replace")

    def worker_pid(self, dock: str) -> int:
        return int(re.findall(rf"worker of dock {dock} started \(pid (\d+)\)", self.text())[-1])

    def call(self, method: str, path: str, body: dict | None = None):
        import urllib.request

        req = urllib.request.Request(f"{self.api}{path}", method=method, headers={"Content-Type": "application/json"},
                                     data=None if body is None else json.dumps(body).encode())
        with urllib.request.urlopen(req, timeout=30) as r:
            raw = r.read()
        return json.loads(raw) if raw else None

    def deployment(self, name: str) -> dict:
        return self.call("GET", f"/deployments/name/patrol/{name}")

    def run(self, name: str, **params) -> str:
        dep = self.deployment(name)
        return self.call("POST", f"/deployments/{dep['id']}/create_flow_run", {"parameters": params})["id"]

    def flow_run(self, run_id: str) -> dict:
        return self.call("GET", f"/flow_runs/{run_id}")

    def runs_of(self, name: str) -> list[dict]:
        dep = self.deployment(name)
        return self.call("POST", "/flow_runs/filter", {"deployments": {"id": {"any_": [dep["id"]]}},
                                                       "sort": "EXPECTED_START_TIME_ASC"})

    def wait_state(self, run_id: str, types: set[str], timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            run = self.flow_run(run_id)
            if run["state"]["type"] in types:
                return run
            assert time.monotonic() < deadline, f"run {run_id} still {run['state']['type']}:\n{self.text()[-3000:]}"
            time.sleep(1.0)

    def flown(self) -> list[dict]:
        return [json.loads(line) for line in self.log.read_text().splitlines()] if self.log.is_file() else []

    def stop(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        self.out.close()


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def fleet(request):
    if request.param == "postgresql" and (why := _postgres_missing()):
        pytest.skip(f"PostgreSQL: {why}")
    # not under pytest's own temporary folder: it is closed to others, and PostgreSQL runs as 'postgres' for root
    tmp = Path(tempfile.mkdtemp(prefix=f"rephoto-fleet-{request.param}-"))
    tmp.chmod(0o755)
    f = Fleet(tmp, request.param)
    f.database = request.param
    yield f
    f.stop()
    assert f.proc.returncode == 0, f.text()[-3000:]
    shutil.rmtree(tmp, ignore_errors=True)


def _overlaps(spans: list[tuple[float, float]]) -> int:
    spans = sorted(spans)
    return sum(1 for a, b in itertools.pairwise(spans) if b[0] < a[1])


def test_two_docks_patrol_at_once_and_no_drone_is_booked_twice(fleet):
    runs = {m: fleet.run(f"dock-{m}-{m}") for m in ("north", "south")}
    ends = {m: fleet.wait_state(r, {"COMPLETED", "FAILED", "CRASHED"}, 180) for m, r in runs.items()}
    assert {m: e["state"]["type"] for m, e in ends.items()} == {"north": "COMPLETED", "south": "COMPLETED"}
    ar = Archive(fleet.data / "archive")
    by_mission = {ar.patrol_info(p)["mission"]: p for p in ar.patrols()}
    for m in ("north", "south"):
        assert ar.archived_targets(by_mission[m]) == set(TARGETS)
    flown = fleet.flown()
    spans = {m: [(e["t0"], e["t1"]) for e in flown if e["mission"] == m] for m in ("north", "south")}
    assert all(len(s) == len(TARGETS) for s in spans.values())
    assert all(_overlaps(s) == 0 for s in spans.values())  # one drone flies one target at a time
    north, south = spans["north"], spans["south"]
    assert min(b for _, b in north) > min(a for a, _ in south) and min(b for _, b in south) > min(a for a, _ in north)
    pools = {p["name"]: p for p in fleet.call("POST", "/work_pools/filter", {})}
    assert all(pools[f"dock-{k}"]["concurrency_limit"] == 1 for k in ("north", "south", "east"))


def _kill_dock_computer(fleet: Fleet, dock: str, flow_pid: int) -> None:
    """SIGKILL the dock's worker and the flow run it started, with all under them: the dock computer died."""
    from flows.serve import descendants

    pids = {fleet.worker_pid(dock), flow_pid}
    for p in list(pids):
        pids |= descendants(p)
    for p in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)


def test_a_dock_that_dies_mid_patrol_resumes_by_itself_and_loses_nothing(fleet):
    if fleet.database != "postgresql":
        pytest.skip("the recovery runs on the fleet's production database (PostgreSQL)")
    first = fleet.run("dock-north-north")
    deadline = time.monotonic() + 120
    while not (mine := [e for e in fleet.flown() if e["flow_run"] == first]):
        assert time.monotonic() < deadline, fleet.text()[-3000:]
        time.sleep(0.3)
    killed_at = time.time()
    _kill_dock_computer(fleet, "dock-north", mine[0]["pid"])
    crashed = fleet.wait_state(first, {"CRASHED", "COMPLETED", "FAILED"}, 120)
    assert crashed["state"]["type"] == "CRASHED", crashed["state"]
    deadline = time.monotonic() + 60
    while len(runs := fleet.runs_of("dock-north-north")) < 2 or runs[-1]["id"] == first:
        assert time.monotonic() < deadline, "no resumed run"
        time.sleep(1.0)
    resumed = fleet.wait_state(runs[-1]["id"], {"COMPLETED", "FAILED", "CRASHED"}, 180)
    assert resumed["state"]["type"] == "COMPLETED" and resumed["parameters"]["resume"] == "latest"
    recovery_s = _epoch(resumed["created"]) - killed_at
    assert recovery_s < 60, f"the resumed run was created {recovery_s:.0f} s after the crash"
    ar = Archive(fleet.data / "archive")
    pid = [p for p in ar.patrols() if ar.patrol_info(p)["mission"] == "north"][-1]
    info = ar.patrol_info(pid)
    assert ar.archived_targets(pid) == set(TARGETS) and info["status"] == "complete"
    assert len(info["resumed_utc"]) == 1
    again = [e["target"] for e in fleet.flown() if e["flow_run"] == resumed["id"]]
    assert mine[0]["target"] not in again and set(again) | {mine[0]["target"]} == set(TARGETS)
    rows = ar.index().query("patrol_id == @pid")
    assert sorted(rows.target_id) == sorted(TARGETS)  # nothing lost, nothing twice
    print(f"recovery: the resumed run was created {recovery_s:.0f} s after the dock died")


def _epoch(iso: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def test_a_dead_vehicle_pauses_its_dock_and_later_runs_wait(fleet):
    if fleet.database != "postgresql":
        pytest.skip("runs once, on PostgreSQL")
    run = fleet.wait_state(fleet.run("dock-east-east"), {"COMPLETED", "FAILED", "CRASHED"}, 120)
    assert run["state"]["type"] == "FAILED"
    dep = fleet.deployment("dock-east-east")
    queue = fleet.call("GET", f"/work_queues/{dep['work_queue_id']}")
    assert queue["is_paused"] is True
    later = fleet.run("dock-east-east")
    time.sleep(12)  # over two worker polls: a paused queue hands nothing out
    assert fleet.flow_run(later)["state"]["type"] in ("SCHEDULED", "PENDING") and \
        fleet.flow_run(later)["state"]["name"] in ("Scheduled", "Late")
    arts = {a["key"]: a for a in fleet.call("POST", "/artifacts/filter", {}) if a.get("key")}
    assert "dock-east" in arts["dock-dock-east-paused"]["data"] and "work-queue resume" in \
        arts["dock-dock-east-paused"]["data"]
    others = [fleet.call("GET", f"/work_queues/{fleet.deployment(f'dock-{k}-{k}')['work_queue_id']}")
              for k in ("north", "south")]
    assert not any(q["is_paused"] for q in others)  # only the dead vehicle's dock stops
