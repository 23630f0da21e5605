"""Clock jumps, two of them, each honest about what it jumps:

1. **the vehicle's clock as the patrol sees it**: the UDP proxy rewrites every ``time_boot_ms`` and
   ``SYSTEM_TIME.time_unix_usec`` the vehicle sends, jumping +30 s, back to true, −20 s and back to
   true, 8 s apart from 2 s after take-off (the vehicle's own clock, its physics and its failsafe
   timers run on undisturbed);
2. **the patrol process's wall clock** (``wallclock.py``: ``time.time``/``gmtime``/``strftime`` as
   its Python code reads them): a second patrol runs with its clock a day behind, is SIGKILLed once
   its first target is archived, and ``--resume latest`` (true clock) must resume that patrol.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from typing import Any

from rephoto.archive import Archive
from rephoto.bench.faults.archive_check import check_archive
from rephoto.bench.faults.outcome import did, outcome
from rephoto.bench.faults.rig import Trial, patrol_id, resumed_id, wait_landed
from rephoto.netem.udp_proxy import Impairment

VEHICLE_JUMPS = ((2.0, 30.0), (10.0, 0.0), (18.0, -20.0), (26.0, 0.0))  # (s after take-off, offset s)
WALL_OFFSET_S = -86400.0


class _Jumps:
    """A clock offset (s) by time since ``begin()`` (no offset before it)."""

    def __init__(self, schedule: tuple[tuple[float, float], ...]) -> None:
        self.schedule = sorted(schedule)
        self.t0: float | None = None

    def begin(self) -> None:
        self.t0 = time.monotonic()

    def __call__(self, _t: float) -> float:
        if self.t0 is None:
            return 0.0
        t = time.monotonic() - self.t0
        out = 0.0
        for at, off in self.schedule:
            if t >= at:
                out = off
        return out


def run_clock(trial: Trial, fault: str = "clock_jump") -> dict[str, Any]:
    jumps = _Jumps(VEHICLE_JUMPS)
    opened = trial.open(Impairment(), clock=jumps)
    mon, proxy, rewriter = opened.monitor, opened.proxy, opened.rewriter

    def start_jumps(_proc: Any, done: threading.Event) -> None:
        if trial.until_airborne(mon, done):
            jumps.begin()

    first = trial.patrol(proxy.url, name="patrol-vehicle-clock", on_start=start_jumps)
    ar = Archive(trial.archive)
    first_id = ar.patrols()[-1] if ar.patrols() else None
    before = check_archive(trial.archive)

    # 2. the patrol's wall clock a day behind; killed once its first target is archived
    known = set(ar.patrols())
    state: dict[str, Any] = {}

    def kill_after_first(proc: Any, done: threading.Event) -> None:
        while not done.wait(0.2):
            new = [p for p in ar.patrols() if p not in known]
            if new and ar.archived_targets(new[0]):
                state["patrol"] = new[0]
                if len(ar.archived_targets(new[0])) < len(trial.config.targets):
                    proc.send_signal(signal.SIGKILL)
                    state["killed"] = True
                return

    prefix = [sys.executable, "-m", "rephoto.bench.faults.wallclock", "--at-s", "2", "--offset-s",
              str(WALL_OFFSET_S), "--"]
    second = trial.patrol(proxy.url, name="patrol-wall-clock", prefix=prefix, on_start=kill_after_first)
    mid = check_archive(trial.archive)
    third = trial.patrol(proxy.url, name="patrol-resume-latest", resume=True)
    runs = [first, second, third]
    resumed = patrol_id(third.stdout) or resumed_id(third.stderr)
    landed_s = None
    if third.rc != 0 and "already flying" in third.stderr:  # resumed while the failsafe still flies it home
        landed_s = wait_landed(mon)
        runs.append(trial.patrol(proxy.url, name="patrol-resume-latest-2", resume=True))
        resumed = resumed or patrol_id(runs[-1].stdout) or resumed_id(runs[-1].stderr)
    b = state.get("patrol")
    b_done = sorted(ar.archived_targets(b)) if b else []
    return outcome(
        trial, fault,
        {"vehicle_clock": {"jumps": [{"after_takeoff_s": a, "offset_s": o} for a, o in VEHICLE_JUMPS],
                           "packets_rewritten": rewriter.edited, "offsets_applied_s": sorted(rewriter.offsets_seen)},
         "patrol_wall_clock": {"offset_s": WALL_OFFSET_S, "from_s": 2.0, "killed_after_first_target":
                               bool(state.get("killed")), "patrol_id": b}},
        runs, mon, before=[before, mid],
        system=(f"vehicle clock jumps: {did(first)}; wall clock a day behind: patrol {b} {did(second)}; "
                f"--resume latest resumed {resumed!r}: {did(third)}"
                + ("" if len(runs) < 4 else f"; after the vehicle landed ({landed_s} s), again: {did(runs[-1])}")),
        vehicle_clock_patrol=first_id, wall_clock_patrol=b, resume_latest_resumed=resumed,
        resume_latest_right=bool(b) and resumed == b, wall_clock_patrol_targets=b_done,
        resume_waited_for_landing_s=landed_s, recover_s=round(runs[-1].wall_s, 1))


__all__ = ["VEHICLE_JUMPS", "run_clock"]
