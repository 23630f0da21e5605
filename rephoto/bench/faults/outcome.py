"""What one fault trial reports: injected, what the system did, recovery, targets, archived data lost."""

from __future__ import annotations

from typing import Any

from rephoto.bench.faults.archive_check import ArchiveCheck, check_archive, lost
from rephoto.bench.faults.monitor import VehicleMonitor
from rephoto.bench.faults.rig import PatrolRun, Trial


def outcome(trial: Trial, fault: str, injected: dict[str, Any], runs: list[PatrolRun],
            monitor: VehicleMonitor | None = None, *, before: list[ArchiveCheck] = (), **extra: Any) -> dict[str, Any]:
    """The trial's result dict. ``before``: archive checks taken before faults, compared with the final one."""
    chk = check_archive(trial.archive)
    lost_entries = sorted({x for b in before for x in lost(b, chk)})
    statuses = {k.split("/", 1)[1]: e["status"] for k, e in chk.entries.items()}
    ok = sum(1 for s in statuses.values() if s == "ok")
    return {
        "fault": fault, "autopilot": trial.config.autopilot, "firmware": trial.firmware,
        "speedup": trial.config.speedup, "injected": injected,
        "patrols": [r.summary() for r in runs],
        "vehicle": monitor.summary() if monitor is not None else None,
        "targets": len(trial.config.targets), "targets_ok": ok, "statuses": statuses,
        "archive": {"entries": len(chk.entries), "problems": chk.problems, "leftovers": chk.leftovers,
                    "index_rows": chk.index_rows, "index_repaired": chk.index_repaired},
        "archived_lost": len(lost_entries) + len(chk.problems), "lost_entries": lost_entries,
        **extra,
    }


def did(run: PatrolRun) -> str:
    """One line: how the patrol process ended."""
    s = run.summary()
    if run.killed_at_s is not None:
        return f"killed at {run.killed_at_s:.1f} s"
    if s["rc"] is None or s["rc"] == -9:
        return "hung: killed at the timeout"
    how = f"exit {s['rc']}, patrol {s['status'] or 'no summary'}"
    if s["traceback"]:
        how += f", crashed ({s['error']})"
    elif s["error"]:
        how += f", error: {s['error']}"
    said = [f"{t['target']} {t['status']}" + (f" ({t['message'][:90]})" if t["status"] != "ok" else "")
            for t in s["target_lines"]]
    return how + (f" [{'; '.join(said)}]" if said else "")


__all__ = ["did", "outcome"]
