"""`make serve-fleet`: a fleet of docks on one Prefect server backed by PostgreSQL.

    python -m flows.fleet [missions/fleet.yaml] [--database URL] [--db-port N]

1. The fleet file is checked (``rephoto.fleet``): a bad one is one line and exit 2, and nothing starts.
2. The database: Debian's PostgreSQL under ``data/postgres`` (``flows.postgres``), or ``--database``
   (checked first: one that does not answer is one line and exit 2).
3. ``prefect server start`` on it, then ``flows.deploy.deploy_fleet``: one process work pool per dock
   (concurrency 1), each mission's patrol and map update deployed to its dock, and the automations that
   mark a silent flow run Crashed and resume a crashed patrol (``resume=latest``).
4. One worker per dock (``--limit 1``). A worker that dies is started again (at most
   ``RESTARTS`` times in ``RESTART_WINDOW_S``); the server or database dying stops everything.

SIGTERM, SIGINT and SIGHUP stop the workers (a flow run in flight lands its drone), the server, then the
database, as `make serve` does (``flows.serve``).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from flows import serve
from flows.postgres import DatabaseError, check_database, local_postgres

HEARTBEAT_S = 30  # flow-run heartbeats (Prefect's minimum): a silent run is a zombie after ZOMBIE_AFTER_S
WORKER_POLL_S = 5
RESTARTS = 5
RESTART_WINDOW_S = 600.0


def fleet_env(api: str, db_url: str, repo: Path) -> dict[str, str]:
    """The environment of the server, the workers and (through them) every flow run."""
    poll = os.environ.get("PREFECT_WORKER_QUERY_SECONDS", str(WORKER_POLL_S))
    return {**os.environ, "PREFECT_API_URL": api, "PREFECT_SERVER_DATABASE_CONNECTION_URL": db_url,
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1", "PREFECT_CLI_PROMPT": "false",
            "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": str(HEARTBEAT_S), "PREFECT_WORKER_QUERY_SECONDS": poll,
            "REPHOTO_REPO": str(repo)}


class Workers:
    """One worker per dock, started again when one dies (bounded)."""

    def __init__(self, docks: list[str], env: dict[str, str], procs: list[subprocess.Popen]) -> None:
        self.env, self.procs = env, procs
        self.prefect = str(Path(sys.executable).with_name("prefect"))
        self.by_dock: dict[str, subprocess.Popen] = {}
        self.restarts: list[float] = []
        for dock in docks:
            self._start(dock)

    def _start(self, dock: str) -> None:
        proc = serve.spawn([self.prefect, "worker", "start", "--pool", dock, "--type", "process", "--limit", "1",
                            "--name", f"{dock}-worker"], self.env)
        self.by_dock[dock] = proc
        self.procs.append(proc)
        print(f"serve-fleet: worker of dock {dock} started (pid {proc.pid})", flush=True)

    def check(self) -> None:
        """Start again every worker that died; SystemExit once they died too often."""
        for dock, proc in list(self.by_dock.items()):
            if proc.poll() is None:
                continue
            now = time.monotonic()
            self.restarts = [t for t in self.restarts if now - t < RESTART_WINDOW_S] + [now]
            if len(self.restarts) > RESTARTS:
                raise SystemExit(f"serve-fleet: workers died {len(self.restarts)} times in "
                                 f"{RESTART_WINDOW_S:g} s; stopping")
            print(f"serve-fleet: worker of dock {dock} exited ({proc.returncode}); starting it again",
                  file=sys.stderr, flush=True)
            self.procs.remove(proc)
            serve.stop(proc, 5.0)  # its group and anything it left behind
            self._start(dock)


def _database(args: argparse.Namespace, repo: Path, stack: ExitStack) -> str:
    if args.database:
        if args.database.startswith("postgresql"):
            check_database(args.database)
        return args.database
    data = Path(os.environ.get("REPHOTO_DATA", repo / "data"))
    return stack.enter_context(local_postgres(data / "postgres", args.db_port, data / "postgres.log"))


def run(args: argparse.Namespace, procs: list[subprocess.Popen], stack: ExitStack) -> int:
    from rephoto.fleet import load_fleet

    repo = Path(os.environ.get("REPHOTO_REPO", os.getcwd())).resolve()
    fleet = load_fleet(args.fleet)
    api = os.environ.get("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    db_url = _database(args, repo, stack)
    env = fleet_env(api, db_url, repo)
    os.environ.update({k: env[k] for k in ("PREFECT_API_URL", "PREFECT_FLOWS_HEARTBEAT_FREQUENCY")})
    host_port = api.split("//", 1)[1].split("/", 1)[0]
    host, port = host_port.rsplit(":", 1)
    prefect = str(Path(sys.executable).with_name("prefect"))
    server = serve.spawn([prefect, "server", "start", "--host", host, "--port", port], env)
    procs.append(server)
    serve.wait_healthy(api, 180, server)
    print(f"serve-fleet: Prefect server at {api} on {db_url.split('@', 1)[-1]} (PostgreSQL)"
          if db_url.startswith("postgresql") else f"serve-fleet: Prefect server at {api}", flush=True)
    from flows.deploy import deploy_fleet

    deployed = deploy_fleet(fleet, repo)
    print(f"serve-fleet: fleet {fleet.name!r}: {len(fleet.fleet.docks)} docks, {len(deployed)} deployments",
          flush=True)
    workers = Workers([d.id for d in fleet.fleet.docks], env, procs)
    print("serve-fleet: ready. In another shell:\n"
          f"  export PREFECT_API_URL={api}\n"
          f"  .venv/bin/prefect deployment run 'patrol/{deployed[0]}' --watch", flush=True)
    while server.poll() is None:
        time.sleep(1.0)
        workers.check()
    print(f"serve-fleet: the Prefect server exited ({server.returncode}); stopping the rest", file=sys.stderr)
    return 1


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="serve-fleet", description=__doc__.splitlines()[0])
    p.add_argument("fleet", nargs="?", default="missions/fleet.yaml", help="the fleet file")
    p.add_argument("--database", default=os.environ.get("REPHOTO_FLEET_DATABASE"), metavar="URL",
                   help="a running PostgreSQL (postgresql+asyncpg://USER:PASS@HOST:PORT/DB); default: start "
                        "Debian's PostgreSQL with its data under data/postgres")
    p.add_argument("--db-port", type=int, default=int(os.environ.get("REPHOTO_FLEET_DB_PORT", "54329")),
                   help="port of the local PostgreSQL (default 54329)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from rephoto.errors import RephotoError

    args = parse_args(argv)
    procs: list[subprocess.Popen] = []
    serve.supervise()
    with ExitStack() as stack:
        try:
            return run(args, procs, stack)
        except (RephotoError, DatabaseError) as e:  # bad input: one line, exit 2, nothing flies
            print(f"serve-fleet: {e}", file=sys.stderr)
            return 2
        except (serve.StopSignal, KeyboardInterrupt) as e:
            print(f"serve-fleet: {e or 'SIGINT'}: stopping the workers, the server and the database",
                  file=sys.stderr, flush=True)
            return 0
        finally:
            for sig in serve.STOP_SIGNALS:  # a second signal must not cut the shutdown short
                signal.signal(sig, signal.SIG_IGN)
            for p in reversed(procs):  # the workers (and their flow runs) first, then the server
                serve.stop(p, serve.WORKER_STOP_S if p is not procs[0] else serve.SERVER_STOP_S)
            stack.close()  # the database, once nothing uses it
            serve.stop_orphans()


if __name__ == "__main__":
    sys.exit(main())
