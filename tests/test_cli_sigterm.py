"""SIGTERM to a running `rephoto patrol` (a scheduler cancelling it) unwinds as Ctrl-C does: the simulated
vehicle process it started stops too, and nothing is left running. Reads /proc."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _descendants(pid: int) -> set[int]:
    todo, seen = [pid], set()
    while todo:
        for child in _children(todo.pop()) - seen:
            seen.add(child)
            todo.append(child)
    return seen


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _alive(pids: set[int]) -> set[int]:
    return {p for p in pids if Path(f"/proc/{p}").exists() and "(Z)" not in _stat(p)}


def _stat(pid: int) -> str:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "(Z)"
    return f"({state})"


def test_sigterm_to_a_patrol_stops_the_vehicle_it_started_and_exits_143(tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "rephoto.cli", "patrol", "--mission",
                             str(REPO / "missions" / "demo-indoor.yaml"), "--data", str(tmp_path / "data")],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            seen |= _descendants(proc.pid)
            if any("rephoto.sim.serve" in _cmdline(p) for p in _alive(seen)):
                break
            time.sleep(0.2)
        vehicles = {p for p in _alive(seen) if "rephoto.sim.serve" in _cmdline(p)}
        assert vehicles, "the patrol started a vehicle process (its survey or its patrol)"
        os.kill(proc.pid, signal.SIGTERM)  # the patrol alone, as a scheduler's cancel does
        _out, err = proc.communicate(timeout=60)
        assert proc.returncode == 143 and "terminated (SIGTERM)" in err, err[-2000:]
        assert "Traceback" not in err
        t0 = time.monotonic()
        while _alive(seen) and time.monotonic() - t0 < 15:
            time.sleep(0.2)
        assert not _alive(seen), f"still running after the patrol exited: {[_cmdline(p) for p in _alive(seen)]}"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        for p in _alive(seen):
            os.kill(p, signal.SIGKILL)
