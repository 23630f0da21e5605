"""`make serve`: a local Prefect server (127.0.0.1, SQLite under PREFECT_HOME), the deployments of
prefect.yaml on the process work pool ``rephoto-local``, and one worker polling it.

Ctrl-C, SIGTERM and SIGHUP stop it all: the worker, then the server, each with SIGTERM to its process
group and to every process under it (the worker starts each flow run in a session of its own), a
bounded wait, then SIGKILL; last, whatever is left under this process. This process is the Linux
child subreaper of its tree (``PR_SET_CHILD_SUBREAPER``), so a flow run or vehicle orphaned by the
worker's exit is still found and stopped. Each child runs in a process group of its own and gets
SIGTERM from the kernel should this process die first, even by SIGKILL (``PR_SET_PDEATHSIG``).

Environment (the Makefile sets it): PREFECT_HOME, PREFECT_API_URL, REPHOTO_REPO (this repository).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

POOL = "rephoto-local"
WORKER_STOP_S = 30.0  # from SIGTERM to SIGKILL: a flow run lands its drone on SIGTERM (simulated: seconds)
SERVER_STOP_S = 10.0
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
_PR_SET_PDEATHSIG = 1
_PR_SET_CHILD_SUBREAPER = 36


class StopSignal(Exception):
    """A stop signal arrived."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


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


def _prctl(option: int, value: int) -> None:
    """Linux prctl(2); elsewhere (or refused) a no-op."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(option, value, 0, 0, 0)


def die_with_parent(parent_pid: int) -> Callable[[], None]:
    """A ``preexec_fn``: the child gets SIGTERM when ``parent_pid`` dies (Linux; elsewhere a no-op)."""

    def preexec() -> None:
        _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os.kill(os.getpid(), signal.SIGTERM)

    return preexec


def descendants(pid: int) -> set[int]:
    """Every process under ``pid``, whatever its session (Linux /proc; elsewhere empty)."""
    parent: dict[int, int] = {}
    with contextlib.suppress(OSError):
        for d in os.listdir("/proc"):
            if d.isdigit():
                with contextlib.suppress(OSError, IndexError, ValueError):
                    parent[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
    found = {pid}
    while more := {p for p, pp in parent.items() if pp in found} - found:
        found |= more
    return found - {pid}


def _signal_pids(pids: set[int], sig: int) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, sig)


def _reap() -> None:
    """Collect exited orphans that were handed to this process (subreaper)."""
    with contextlib.suppress(ChildProcessError):
        while os.waitpid(-1, os.WNOHANG)[0] > 0:
            pass


def spawn(cmd: list[str], env: dict[str, str], **popen: Any) -> subprocess.Popen:
    """``cmd`` in a process group of its own (stopped by ``stop``), dying with this process. ``popen``:
    more ``subprocess.Popen`` arguments (``user``, ``stdout``; the death signal is set after the user)."""
    return subprocess.Popen(cmd, env=env, start_new_session=True, preexec_fn=die_with_parent(os.getpid()), **popen)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)  # the child leads its group: its own children go too


def stop(proc: subprocess.Popen, wait_s: float) -> None:
    """SIGTERM to ``proc``'s group and everything under it, up to ``wait_s`` for ``proc`` to exit, then
    SIGKILL to what is left of them."""
    under = descendants(proc.pid)
    _signal_group(proc, signal.SIGTERM)
    _signal_pids(under, signal.SIGTERM)
    try:
        proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        print(f"serve: pid {proc.pid} still running {wait_s:g} s after SIGTERM: SIGKILL", file=sys.stderr)
    _signal_group(proc, signal.SIGKILL)  # stragglers of its group, and proc itself if it hung
    # still under proc, or orphaned to this subreaper (not a pid the system has handed out again)
    _signal_pids(descendants(proc.pid) | (under & descendants(os.getpid())), signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=wait_s)


def stop_orphans(wait_s: float = 5.0) -> None:
    """Whatever is still under this process (orphans handed to the subreaper): SIGTERM, wait, SIGKILL."""
    left = descendants(os.getpid())
    _signal_pids(left, signal.SIGTERM)
    deadline = time.monotonic() + wait_s
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        _reap()
        left = descendants(os.getpid())
    _signal_pids(left, signal.SIGKILL)
    time.sleep(0.1)
    _reap()


def _raise_stop(signum: int, _frame: object) -> None:
    raise StopSignal(signum)


def supervise() -> None:
    """Make this process the child subreaper of its tree, and turn each of STOP_SIGNALS into ``StopSignal``."""
    _prctl(_PR_SET_CHILD_SUBREAPER, 1)
    for sig in STOP_SIGNALS:
        signal.signal(sig, _raise_stop)


def _run_cli(cmd: list[str], env: dict[str, str], timeout_s: float) -> None:
    """A one-off prefect command (bounded); killed with its group when a stop signal interrupts it."""
    proc = spawn(cmd, env)
    try:
        if proc.wait(timeout=timeout_s) != 0:
            raise SystemExit(f"serve: {' '.join(cmd[1:3])} failed ({proc.returncode})")
    except (StopSignal, subprocess.TimeoutExpired):
        stop(proc, 5.0)
        raise


def serve(api: str, env: dict[str, str], procs: list[subprocess.Popen]) -> int:
    host_port = api.split("//", 1)[1].split("/", 1)[0]
    host, port = host_port.rsplit(":", 1)
    prefect = str(Path(sys.executable).with_name("prefect"))
    server = spawn([prefect, "server", "start", "--host", host, "--port", port], env)
    procs.append(server)
    wait_healthy(api, 180, server)
    print(f"serve: Prefect server at {api} (UI http://{host_port}), home {env.get('PREFECT_HOME')}", flush=True)
    _run_cli([prefect, "work-pool", "create", POOL, "--type", "process", "--overwrite"], env, 120)
    _run_cli([prefect, "--no-prompt", "deploy", "--all"], env, 300)
    procs.append(spawn([prefect, "worker", "start", "--pool", POOL, "--type", "process"], env))
    print("serve: deployments served by a process worker on pool 'rephoto-local'. In another shell:\n"
          f"  export PREFECT_API_URL={api}\n"
          "  .venv/bin/prefect deployment run 'patrol/demo-indoor' --watch", flush=True)
    while all(p.poll() is None for p in procs):
        time.sleep(1.0)
    dead = next(p for p in procs if p.poll() is not None)
    print(f"serve: pid {dead.pid} exited ({dead.returncode}); stopping the rest", file=sys.stderr)
    return 1


def main() -> int:
    api = os.environ.get("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1",
           "PREFECT_CLI_PROMPT": "false", "REPHOTO_REPO": os.environ.get("REPHOTO_REPO", os.getcwd())}
    procs: list[subprocess.Popen] = []
    supervise()
    try:
        return serve(api, env, procs)
    except (StopSignal, KeyboardInterrupt) as e:
        print(f"serve: {e or 'SIGINT'}: stopping the worker and the server", file=sys.stderr, flush=True)
        return 0
    finally:
        for sig in STOP_SIGNALS:  # a second signal must not cut the shutdown short
            signal.signal(sig, signal.SIG_IGN)
        for p in reversed(procs):  # the worker (and its flow runs) first, then the server
            stop(p, WORKER_STOP_S if p is not procs[0] else SERVER_STOP_S)
        stop_orphans()


if __name__ == "__main__":
    sys.exit(main())
