"""``rephoto bench fleet``: short patrols over M docks at once on the fleet set-up (`make serve-fleet`).

For each M (default 1, 2, 3), a fleet of M docks, one per simulator site, each with its own simulated
vehicle (rephoto's emulation: a process per patrol on its own ports), is started with
``python -m flows.fleet`` on PostgreSQL (or SQLite). Each dock gets ``patrols_per_vehicle`` patrol runs at
once, queued in its work pool; every run is a real flow run of ``flows/patrol.py`` on the dock's worker.
The patrols are short: the soak benchmark's quick patrol (``soak.quick_deps``: the site plan stands in
for the SfM map; take off, fly to each target, one look, archive, land, report).

Measured per M: patrols per hour (completed ÷ first submit to last end), queue wait (created to
started), CPU per patrol (every process of the fleet, server and database included, from submit to the
last run's end, ÷ patrols),
the most patrols in flight at once, double bookings (runs of one dock in flight together, or refused a
busy drone) and archive problems (``check_archive``: every entry re-read, the index against the folders).
With ``--kill``, at the largest M the first dock's computer dies mid-patrol (its worker and flow run
SIGKILLed); ``recovered`` is whether the automation's resumed run completed the patrol by itself,
``recovery_s`` the time from the kill to the resumed run, ``lost`` archived entries lost.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import yaml

SITES = {"indoor": ("gauge_1", "gauge_2"), "yard": ("door_1", "facade_1"), "campus": ("door_main", "statue")}
DEPS = "rephoto.bench.fleet:quick_patrol_deps"
TERMINAL = {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}
RETRIES_503 = 6
DB_SCHEMES = {"postgresql": "postgresql+asyncpg", "sqlite": "sqlite+aiosqlite"}  # the server's database URL
REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True, kw_only=True)
class FleetBenchConfig:
    """``bench fleet``: the fleet sizes, patrols per vehicle, the database, the kill, who flies."""

    vehicles: tuple[int, ...] = (1, 2, 3)
    patrols_per_vehicle: int = 2
    database: str = "postgresql"  # or sqlite
    kill: bool = True
    speedup: float = 4.0
    autopilot: str = "rephoto"  # who flies each simulated vehicle: rephoto's emulation or the ArduPilot firmware
    timeout_s: float = 1500.0  # per M, every run to its end

    def __post_init__(self) -> None:
        from rephoto.errors import ConfigError, check_fields

        if not self.vehicles or any(not 1 <= m <= len(SITES) for m in self.vehicles):
            raise ConfigError(f"--vehicles: each between 1 and {len(SITES)} (one dock per simulator site)")
        if self.patrols_per_vehicle < 1 or self.database not in ("postgresql", "sqlite") or \
                self.autopilot not in ("rephoto", "ardupilot"):
            raise ConfigError("--patrols-per-vehicle ≥ 1, --database postgresql or sqlite, --autopilot rephoto or "
                              "ardupilot")
        check_fields(self, {"speedup": self.speedup > 0.0, "timeout_s": self.timeout_s > 0.0})


def quick_patrol_deps() -> Any:
    """The quick patrol's parts for the flow run this is called in (named by ``$REPHOTO_PATROL_DEPS``)."""
    from prefect.runtime import flow_run

    from rephoto.bench.soak import quick_deps

    mission = Path(flow_run.parameters["mission"])
    return quick_deps(mission, Path(os.environ["REPHOTO_DATA"]) / "quick" / mission.stem)


# ---- a running fleet ---------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RunningFleet:
    """``python -m flows.fleet FLEET`` in its own process group, and the REST calls to its server."""

    def __init__(self, fleet_file: Path, work: Path, env: dict[str, str], database: str = "postgresql") -> None:
        self.work, self.api = work, f"http://127.0.0.1:{free_port()}/api"
        self.env = {**os.environ, "PREFECT_HOME": str(work / "home"), "PREFECT_API_URL": self.api,
                    "PREFECT_SERVER_UI_ENABLED": "false", "PREFECT_LOGGING_LEVEL": "WARNING",
                    "REPHOTO_REPO": str(REPO), **env}
        db = [] if database == "postgresql" else ["--database", f"sqlite+aiosqlite:///{work / 'prefect.db'}"]
        self.log_path = work / "fleet.log"
        self.out = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "flows.fleet", str(fleet_file), "--db-port",
                                      str(free_port()), *db], cwd=REPO, env=self.env, stdout=self.out,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def wait_ready(self, timeout_s: float = 240.0) -> None:
        deadline = time.monotonic() + timeout_s
        while "serve-fleet: ready" not in self.text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the fleet did not start ({self.proc.poll()}):\n{self.text()[-3000:]}")
            time.sleep(0.5)

    def text(self) -> str:
        self.out.flush()
        return self.log_path.read_text(errors="replace")

    def worker_pid(self, dock: str) -> int:
        return int(re.findall(rf"worker of dock {dock} started \(pid (\d+)\)", self.text())[-1])

    def call(self, method: str, path: str, body: dict | None = None) -> Any:
        """One REST call. One the server answers 503 (its database busy: SQLite under load; the request
        was rolled back, so Prefect's own client asks again too) is asked again, up to RETRIES_503 times."""
        for attempt in range(RETRIES_503 + 1):
            req = urllib.request.Request(f"{self.api}{path}", method=method,
                                         headers={"Content-Type": "application/json"},
                                         data=None if body is None else json.dumps(body).encode())
            try:
                with urllib.request.urlopen(req, timeout=30) as r:
                    raw = r.read()
                return json.loads(raw) if raw else None
            except urllib.error.HTTPError as e:
                if e.code != 503 or attempt == RETRIES_503:
                    raise
                time.sleep(1.0 + attempt)
        return None

    def deployment(self, name: str, flow: str = "patrol") -> dict:
        return self.call("GET", f"/deployments/name/{flow}/{name}")

    def run(self, name: str, **params: Any) -> str:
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
        while (run := self.flow_run(run_id))["state"]["type"] not in types:
            if time.monotonic() > deadline:
                raise TimeoutError(f"flow run {run_id} still {run['state']['type']} after {timeout_s:g} s")
            time.sleep(1.0)
        return run

    def kill_dock_computer(self, dock: str, flow_pids: set[int]) -> None:
        """SIGKILL the dock's worker and its flow runs, with everything under them (a dock computer died)."""
        from rephoto.bench.soak import child_processes

        pids = {self.worker_pid(dock), *flow_pids}
        for p in list(pids):
            pids |= set(child_processes(p))
        for p in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)

    def cpu_s(self, central: bool = False) -> float:
        """CPU seconds the fleet's process tree has used so far: every live process's own, and that of the
        children they reaped (Linux /proc). ``central``: only the Prefect server's and the database's."""
        from rephoto.bench.soak import child_processes

        total = 0
        for pid in [self.proc.pid, *child_processes(self.proc.pid)]:
            with contextlib.suppress(OSError, IndexError, ValueError):
                if central and not _is_central(pid):
                    continue
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                total += sum(int(x) for x in fields[11:15])  # utime stime cutime cstime
        return total / os.sysconf("SC_CLK_TCK")

    def stop(self, timeout_s: float = 90.0) -> int:
        """SIGTERM to the fleet's group; its exit status."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        self.out.close()
        return self.proc.returncode


def _is_central(pid: int) -> bool:
    """The Prefect server or a PostgreSQL process (what a fleet shares, against what each dock runs)."""
    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    return b" server start" in cmd or b"postgres" in Path(f"/proc/{pid}/comm").read_bytes() or b"postgres:" in cmd


def folder_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6 if path.exists() else 0.0


# ---- what one batch measured ---------------------------------------------------------------------------------


def epoch(iso: str | None) -> float | None:
    return None if iso is None else datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def max_in_flight(spans: list[tuple[float, float]]) -> int:
    """The most intervals open at one moment."""
    edges = sorted([(a, 1) for a, _ in spans] + [(b, -1) for _, b in spans], key=lambda e: (e[0], e[1]))
    now = best = 0
    for _, step in edges:
        now += step
        best = max(best, now)
    return best


def double_bookings(runs: list[dict]) -> int:
    """Runs of one dock in flight at once, plus runs refused because their drone was busy."""
    by_dock: dict[str, list[tuple[float, float]]] = {}
    busy = 0
    for r in runs:
        if r["start"] is not None and r["end"] is not None:
            by_dock.setdefault(r["dock"], []).append((r["start"], r["end"]))
        busy += "flying another patrol" in (r.get("message") or "")
    return sum(max(0, max_in_flight(s) - 1) for s in by_dock.values()) + busy


def _run_row(run: dict, dock: str) -> dict[str, Any]:
    state = run["state"]
    return {"dock": dock, "state": state["type"], "message": state.get("message"), "created": epoch(run["created"]),
            "start": epoch(run["start_time"]), "end": epoch(run["end_time"])}


def summarize(runs: list[dict], cpu_s: float | None, archive: Any, database: str, m: int) -> dict[str, Any]:
    done = [r for r in runs if r["state"] == "COMPLETED"]
    waits = sorted(r["start"] - r["created"] for r in runs if r["start"] is not None)
    spans = [(r["start"], r["end"]) for r in runs if r["start"] is not None and r["end"] is not None]
    window = max(r["end"] for r in done) - min(r["created"] for r in runs) if done else float("nan")
    return {"vehicles": m, "database": database, "patrols": len(runs), "completed": len(done),
            "patrols_per_hour": round(3600 * len(done) / window, 1) if done else 0.0,
            "queue_wait_median_s": round(statistics.median(waits), 1) if waits else None,
            "queue_wait_max_s": round(waits[-1], 1) if waits else None,
            "cpu_s_per_patrol": round(cpu_s / len(runs), 1) if cpu_s is not None else None,
            "max_concurrent_patrols": max_in_flight(spans), "double_bookings": double_bookings(runs),
            "archive_problems": len(archive.problems), "archive_entries": len(archive.entries)}


# ---- one batch -----------------------------------------------------------------------------------------------


def dock_of(site: str) -> str:
    return f"dock-{site}"


def deployment_of(site: str) -> str:
    """The patrol deployment of the site's quick mission on its dock (``flows.deploy.patrol_name``)."""
    return f"{dock_of(site)}-quick-{site}"


def write_fleet(work: Path, m: int, config: FleetBenchConfig) -> tuple[Path, list[str]]:
    """M one-site missions and the fleet file of their docks; returns (fleet file, the sites)."""
    docks, sites = [], list(SITES)[:m]
    for site in sites:
        spec = {"schema_version": 1, "name": f"quick-{site}", "site": {"kind": "sim", "name": site},
                "link": {"mavlink": "udpout:127.0.0.1:9", "timeout_s": 30.0},
                "targets": [{"id": t, "viewpoint": t} for t in SITES[site]],
                "sim": {"target_lighting": "noon", "lighting": "noon", "speedup": config.speedup,
                        "autopilot": config.autopilot},
                "safety": {"max_speed_m_s": 1.0, "max_altitude_m": 4.5, "battery_floor_pct": 20}}
        (work / f"quick-{site}.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
        docks.append({"id": dock_of(site), "vehicle": "sim", "patrols": [{"mission": f"quick-{site}.yaml"}]})
    path = work / "fleet.yaml"
    path.write_text(yaml.safe_dump({"schema_version": 1, "name": f"bench-{m}", "docks": docks}, sort_keys=False))
    return path, sites


def _kill_and_recover(fleet: RunningFleet, site: str, timeout_s: float) -> dict[str, Any]:
    """One more patrol of ``site``'s dock; once its first target is archived, its dock computer dies."""
    from rephoto.archive import Archive
    from rephoto.bench.faults.archive_check import check_archive, lost
    from rephoto.bench.soak import child_processes

    dock, name = dock_of(site), deployment_of(site)
    ar = Archive(Path(fleet.env["REPHOTO_DATA"]) / "archive")
    before = set(ar.patrols())
    first = fleet.run(name)
    deadline = time.monotonic() + timeout_s
    while not (new := sorted(set(ar.patrols()) - before)) or not ar.archived_targets(new[0]):
        if time.monotonic() > deadline or fleet.flow_run(first)["state"]["type"] in TERMINAL:
            return {"recovered": False, "note": "the patrol ended before its first target was archived"}
        time.sleep(0.2)
    archived = check_archive(ar.root)
    flows = set(child_processes(fleet.worker_pid(dock)))
    killed_at = time.time()
    fleet.kill_dock_computer(dock, flows)
    crashed = fleet.wait_state(first, TERMINAL, 180)["state"]["type"]
    resumed = _resumed_run(fleet, name, first, 120)
    if resumed is None:
        return {"recovered": False, "crashed_state": crashed, "note": "no resumed run within 120 s"}
    end = fleet.wait_state(resumed["id"], TERMINAL, timeout_s)
    after = check_archive(ar.root)
    info = ar.patrol_info(new[0])
    return {"crashed_state": crashed, "recovery_s": round(epoch(resumed["created"]) - killed_at, 1),
            "recovered": end["state"]["type"] == "COMPLETED" and info.get("status") == "complete",
            "lost": len(lost(archived, after)), "archive_problems_after_kill": len(after.problems),
            "resumed_patrol": info.get("resumed_utc") is not None and ar.archived_targets(new[0]) == set(SITES[site])}


def _resumed_run(fleet: RunningFleet, name: str, first: str, timeout_s: float) -> dict | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        later = [r for r in fleet.runs_of(name) if r["id"] != first and (r["parameters"] or {}).get("resume")]
        if later:
            return later[-1]
        time.sleep(1.0)
    return None


def batch(m: int, config: FleetBenchConfig, work: Path, kill: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    from rephoto.bench.faults.archive_check import check_archive

    work.mkdir(parents=True, exist_ok=True)
    fleet_file, sites = write_fleet(work, m, config)
    fleet = RunningFleet(fleet_file, work, {"REPHOTO_DATA": str(work / "data"), "REPHOTO_PATROL_DEPS": DEPS},
                         config.database)
    runs: list[dict] = []
    recovery: dict[str, Any] = {}
    try:
        fleet.wait_ready()
        cpu0, central0, db0 = fleet.cpu_s(), fleet.cpu_s(central=True), folder_mb(work / "data" / "postgres")
        ids = [(site, fleet.run(deployment_of(site))) for _ in range(config.patrols_per_vehicle) for site in sites]
        for site, rid in ids:
            runs.append(_run_row(fleet.wait_state(rid, TERMINAL, config.timeout_s), dock_of(site)))
        cpu, central = fleet.cpu_s() - cpu0, fleet.cpu_s(central=True) - central0
        db_mb = folder_mb(work / "data" / "postgres") - db0
        archive = check_archive(work / "data" / "archive")
        archive_mb = folder_mb(work / "data" / "archive")
        if kill:
            recovery = _kill_and_recover(fleet, sites[0], config.timeout_s)
    finally:
        code = fleet.stop()
    row = summarize(runs, cpu, archive, config.database, m)
    n = max(1, len(runs))
    row |= {"central_cpu_s_per_patrol": round(central / n, 1), "db_mb_per_patrol": round(db_mb / n, 2),
            "archive_mb_per_target": round(archive_mb / max(1, len(archive.entries)), 2), "fleet_exit": code}
    return row, recovery


def main(config: FleetBenchConfig, out_dir: Path, work: Path | None = None) -> dict[str, Any]:
    from rephoto.bench.common import git_commit, write_results

    commit, work = git_commit(), work or out_dir / "work"
    rows, recovery = [], {}
    for m in config.vehicles:
        kill = config.kill and m == max(config.vehicles)
        row, rec = batch(m, config, work / f"m{m}", kill)
        rows.append(row)
        recovery = rec or recovery
        print(json.dumps(row), flush=True)
    extra = {"config": asdict(config), "database": DB_SCHEMES[config.database],
             "max_concurrent_patrols": max(r["max_concurrent_patrols"] for r in rows),
             "double_bookings": sum(r["double_bookings"] for r in rows),
             "archive_problems": sum(r["archive_problems"] for r in rows)
             + recovery.get("archive_problems_after_kill", 0),
             "lost": recovery.get("lost", 0), "recovered": recovery.get("recovered"), "recovery": recovery}
    command = " ".join(["rephoto", "bench", "fleet", *sys.argv[3:]]) if sys.argv[1:3] == ["bench", "fleet"] else \
        "rephoto bench fleet"
    jp, mp = write_results("fleet", command, rows, out_dir, extra=extra, commit=commit)
    if recovery:
        mp.write_text(mp.read_text() + "\n\nKilled dock: " + ", ".join(f"{k} {v}" for k, v in recovery.items()) + "\n")
    return {"rows": rows, **extra, "json": str(jp), "md": str(mp)}


# ---- command line --------------------------------------------------------------------------------------------


def cmd_bench_fleet(args: argparse.Namespace) -> int:
    config = FleetBenchConfig(vehicles=tuple(args.vehicles), patrols_per_vehicle=args.patrols_per_vehicle,
                              database=args.database, kill=not args.no_kill, speedup=args.speedup,
                              autopilot=args.autopilot)
    out = main(config, Path(args.out), Path(args.work) if args.work else None)
    print(Path(out["md"]).read_text())
    ok = out["double_bookings"] == 0 and out["archive_problems"] == 0 and out["lost"] == 0
    return 0 if ok and out["recovered"] is not False else 1


def add_parser(bench_subparsers: Any, add: Callable[..., Any]) -> Any:
    p = add(bench_subparsers, "fleet", cmd_bench_fleet,
            "short patrols over 1-3 docks at once on the PostgreSQL fleet: throughput, queue wait, recovery")
    p.add_argument("--vehicles", type=int, nargs="+", default=[1, 2, 3], help="docks (= vehicles) per batch")
    p.add_argument("--patrols-per-vehicle", type=int, default=2)
    p.add_argument("--database", choices=("postgresql", "sqlite"), default="postgresql")
    p.add_argument("--no-kill", action="store_true", help="skip the killed-dock recovery at the largest M")
    p.add_argument("--speedup", type=float, default=4.0, help="simulator speedup (the firmware: its own clock)")
    p.add_argument("--autopilot", choices=("rephoto", "ardupilot"), default="rephoto",
                   help="who flies each dock's simulated vehicle: rephoto's emulation or ArduPilot Copter SITL")
    p.add_argument("--out", default="reports/bench/fleet")
    p.add_argument("--work", default=None, help="an empty work folder (default OUT/work)")
    return p


__all__ = ["FleetBenchConfig", "RunningFleet", "add_parser", "double_bookings", "main", "max_in_flight",
           "quick_patrol_deps", "summarize"]
