"""`make serve`: a local Prefect server (127.0.0.1, SQLite under PREFECT_HOME), the deployments of
prefect.yaml on the process work pool ``rephoto-local``, and one worker polling it. Ctrl-C stops all.

Environment (the Makefile sets it): PREFECT_HOME, PREFECT_API_URL, REPHOTO_REPO (this repository).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

POOL = "rephoto-local"


def wait_healthy(api_url: str, timeout_s: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise SystemExit(f"serve: the Prefect server exited ({proc.returncode})")
        with contextlib.suppress(OSError), urllib.request.urlopen(api_url.rstrip("/") + "/health", timeout=2) as r:
            if r.status == 200:
                return
        time.sleep(0.5)
    raise SystemExit(f"serve: no healthy Prefect server at {api_url} after {timeout_s:g} s")


def main() -> int:
    api = os.environ.get("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    host_port = api.split("//", 1)[1].split("/", 1)[0]
    host, port = host_port.split(":")
    prefect = str(Path(sys.executable).with_name("prefect"))
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1",
           "PREFECT_CLI_PROMPT": "false", "REPHOTO_REPO": os.environ.get("REPHOTO_REPO", os.getcwd())}
    procs: list[subprocess.Popen] = []
    try:
        server = subprocess.Popen([prefect, "server", "start", "--host", host, "--port", port], env=env)
        procs.append(server)
        wait_healthy(api, 180, server)
        print(f"serve: Prefect server at {api} (UI http://{host_port}), home {env.get('PREFECT_HOME')}")
        subprocess.run([prefect, "work-pool", "create", POOL, "--type", "process", "--overwrite"], env=env,
                       check=True, timeout=120)
        subprocess.run([prefect, "--no-prompt", "deploy", "--all"], env=env, check=True, timeout=300)
        worker = subprocess.Popen([prefect, "worker", "start", "--pool", POOL, "--type", "process"], env=env)
        procs.append(worker)
        print("serve: deployments served by a process worker on pool 'rephoto-local'. In another shell:\n"
              f"  export PREFECT_API_URL={api}\n"
              "  .venv/bin/prefect deployment run 'patrol/demo-indoor' --watch")
        while all(p.poll() is None for p in procs):
            time.sleep(1.0)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


if __name__ == "__main__":
    sys.exit(main())
