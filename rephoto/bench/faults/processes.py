"""Process faults: the vehicle process SIGKILLed in mid-flight (with the firmware it runs), the patrol's
localizer worker killed, and the patrol itself SIGKILLed at random points and resumed (``--resume latest``),
ten times."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import threading
import time
from typing import Any

from rephoto.archive import Archive
from rephoto.bench.faults.archive_check import check_archive
from rephoto.bench.faults.outcome import did, outcome
from rephoto.bench.faults.rig import Trial, alive, localizer_workers, wait_landed


def _resumable(trial: Trial) -> bool:
    """Whether the latest patrol is there to resume (else a new patrol starts: one killed before it
    created its record, or one that completed)."""
    ar = Archive(trial.archive)
    pids = ar.patrols()
    return bool(pids) and ar.patrol_info(pids[-1]).get("status") != "complete"


def run_vehicle_kill(trial: Trial, fault: str = "vehicle_kill", after_s: float = 4.0) -> dict[str, Any]:
    """SIGKILL the vehicle ``after_s`` after take-off; then a new vehicle and ``--resume latest``."""
    opened = trial.open()
    vp, mon, proxy = opened.vehicle, opened.monitor, opened.proxy
    killed: dict[str, float] = {}

    def kill(_proc: Any, done: threading.Event) -> None:
        if not trial.until_airborne(mon, done) or done.wait(after_s):
            return
        killed.update(trial.kill_vehicle(vp))
        killed["t"] = killed["killed_at"]

    first = trial.patrol(proxy.url, name="patrol-1", on_start=kill)
    detect = round(time.monotonic() - killed["t"], 1) if "t" in killed else None
    before = check_archive(trial.archive)
    runs, recover = [first], None
    if "t" in killed:
        _, info2 = trial.vehicle(seed_offset=1)
        proxy2, _, _ = trial.proxies(info2)
        second = trial.patrol(proxy2.url, name="patrol-2", resume=True)
        runs.append(second)
        recover = round(time.monotonic() - killed["t"], 1)
    gone = {k: killed.get(k) for k in ("killed_pids", "orphans_alive", "firmware_pids_left")}
    return outcome(trial, fault, {"killed": "vehicle process and its children (the firmware), SIGKILL",
                                  "after_takeoff_s": after_s, "injected": "t" in killed, **gone},
                   runs, mon, before=[before], no_orphans=not killed.get("orphans_alive"),
                   system=f"first patrol: {did(first)}; it noticed in {detect} s" +
                          ("" if len(runs) < 2 else f"; resumed on a new vehicle: {did(runs[1])}"),
                   detect_s=detect, recover_s=recover,
                   first_statuses=first.summary()["rows"])


def run_localizer_kill(trial: Trial, fault: str = "localizer_kill", after_s: float = 2.0) -> dict[str, Any]:
    """SIGKILL the patrol's localizer worker ``after_s`` after take-off."""
    opened = trial.open()
    mon, proxy = opened.monitor, opened.proxy
    seen: dict[str, Any] = {}

    def kill(proc: Any, done: threading.Event) -> None:
        if not trial.until_airborne(mon, done) or done.wait(after_s):
            return
        workers = localizer_workers(proc.pid)
        if not workers:
            seen["error"] = "no localizer worker found"
            return
        os.kill(workers[0], signal.SIGKILL)
        seen.update(pid=workers[0], t=time.monotonic())
        while not done.wait(0.5):  # does a new worker take its place?
            new = [w for w in localizer_workers(proc.pid) if w != workers[0]]
            if new:
                seen.update(new_pid=new[0], restart_s=round(time.monotonic() - seen["t"], 1))
                return

    run = trial.patrol(proxy.url, on_start=kill)
    recover = seen.get("restart_s")
    return outcome(trial, fault, {"killed": "localizer worker (rephoto.stage1.localize_worker), SIGKILL",
                                  "after_takeoff_s": after_s, "worker_pid": seen.get("pid"),
                                  "injected": "pid" in seen, "note": seen.get("error")},
                   [run], mon, system=did(run) + (f"; a new worker (pid {seen['new_pid']}) took over"
                                                  if "new_pid" in seen else "; no new worker started"),
                   recover_s=recover, worker_restarted="new_pid" in seen)


def run_patrol_kill(trial: Trial, fault: str = "patrol_kill") -> dict[str, Any]:
    """``config.kills`` times: SIGKILL the patrol at a seeded random time, then resume; lastly one run to the end.

    Before every kill the archive is checked; every entry archived before a kill must be whole and
    unchanged at the end. The orphaned localizer worker of a killed patrol must exit by itself.
    """
    opened = trial.open()
    mon, proxy = opened.monitor, opened.proxy
    rng = random.Random(trial.seed)
    lo, hi = trial.config.kill_window_s
    runs, befores, kills, orphans, waits = [], [], [], [], []
    for i in range(trial.config.kills):
        if i:  # a resume is refused while the vehicle's failsafe still flies ("Takeoff: already flying")
            waits.append(wait_landed(mon))
        at = round(rng.uniform(lo, hi), 2)
        workers: list[int] = []

        def spy(proc: Any, done: threading.Event, out: list[int] = workers) -> None:
            while not done.wait(0.5):
                out[:] = sorted(set(out) | set(localizer_workers(proc.pid)))

        run = trial.patrol(proxy.url, name=f"patrol-{i + 1}", resume=_resumable(trial), kill_at_s=at, on_start=spy)
        runs.append(run)
        kills.append({"at_s": at, "killed": run.killed_at_s is not None, "rc": run.rc})
        time.sleep(3.0)  # the orphaned worker reads EOF on its pipe and exits
        orphans += [w for w in workers if alive(w)]
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(run.pid, signal.SIGKILL)  # whatever of that patrol is left
        befores.append(check_archive(trial.archive))
    waits.append(wait_landed(mon))
    last = trial.patrol(proxy.url, name="patrol-final", resume=_resumable(trial))
    runs.append(last)
    n_killed = sum(k["killed"] for k in kills)
    return outcome(trial, fault, {"kills": kills, "signal": "SIGKILL to the patrol process only",
                                  "kill_window_s": [lo, hi]},
                   runs, mon, before=befores,
                   system=f"{n_killed} kills landed; final resume: {did(last)}",
                   orphaned_workers_alive=orphans, recover_s=round(last.wall_s, 1),
                   entries_before_each_kill=[len(b.entries) for b in befores], waited_for_landing_s=waits)


__all__ = ["run_localizer_kill", "run_patrol_kill", "run_vehicle_kill"]
