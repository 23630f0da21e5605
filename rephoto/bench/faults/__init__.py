"""``rephoto bench faults``: inject faults on loopback into real patrols and prove no archived data is lost.

Every fault runs a real ``rephoto patrol --vehicle URL`` process against a separate simulated vehicle
process (``rephoto.sim.serve``), as a user runs them; the faults sit between or around them.
``--autopilot ardupilot`` makes that vehicle the real flight firmware (ArduCopter SITL, the mission's
``sim.autopilot``): every fault applies there too, the link ones to whole MAVLink frames on its TCP port,
``vehicle_kill`` to the firmware and its companion together; each trial records the firmware's version.

=============== ====================================================================================
fault           injected
=============== ====================================================================================
loss10, loss30  UDP proxy drops 10 % / 30 % of the packets, both ways (per-direction seeded RNG)
delay200        every packet 200 ms late
dup_reorder     10 % duplicated, 10 % held back behind the next packet
blackout        nothing passes for 5 s, 3 s after take-off (the vehicle's FS_GCS_TIMEOUT is 4 s)
camera_stall    camera proxy: stream and stills stall 8 s, twice, 20 s apart
camera_corrupt  camera proxy: 30 % of JPEGs with flipped bytes or truncated
vehicle_kill    the vehicle process SIGKILLed 4 s after take-off; a new vehicle, ``--resume latest``
localizer_kill  the patrol's localizer worker (Stage 1) SIGKILLed 2 s after take-off
patrol_kill     the patrol SIGKILLed at seeded random times, resumed, ten times; then to the end
disk_full       the archive's disk full after the first entry (tmpfs, else RLIMIT_FSIZE); then resume
clock_jump      the vehicle's clock (rewritten in flight) jumps ±; the patrol's wall clock a day back
=============== ====================================================================================

Every trial reports what was injected, what the system did (how the patrol ended, the vehicle's
modes read on an unproxied connection, failsafe texts, retries/aborts from the patrol's log), the
time to recover, the targets completed, and the archived data lost: every entry re-read
(``archive_check``) and compared with the checks taken before each fault; it must be 0.

``main(config, out_dir, work=None)`` writes ``faults.json`` and ``faults.md``; finished trials
(``<work>/<fault>/trial-<i>/result.json``, on the firmware ``<work>/ardupilot/<fault>/...``; the map is
shared) are kept, so a re-run only runs what is missing.
"""

from __future__ import annotations

import json
import logging
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from rephoto.bench.faults.config import AUTOPILOTS, QUICK, FaultsConfig
from rephoto.errors import ConfigError

logger = logging.getLogger(__name__)


def _registry() -> dict[str, Callable[..., dict[str, Any]]]:
    from rephoto.bench.faults import camera, clock, disk, link, processes

    return {
        "loss10": link.run_impaired, "loss30": link.run_impaired, "delay200": link.run_impaired,
        "dup_reorder": link.run_impaired, "blackout": link.run_blackout,
        "camera_stall": camera.run_camera, "camera_corrupt": camera.run_camera,
        "vehicle_kill": processes.run_vehicle_kill, "localizer_kill": processes.run_localizer_kill,
        "patrol_kill": processes.run_patrol_kill, "disk_full": disk.run_disk_full, "clock_jump": clock.run_clock,
    }


FAULT_NAMES = ("loss10", "loss30", "delay200", "dup_reorder", "blackout", "camera_stall", "camera_corrupt",
               "vehicle_kill", "localizer_kill", "patrol_kill", "disk_full", "clock_jump")


def trials_of(config: FaultsConfig, fault: str) -> int:
    return config.loss10_trials if fault == "loss10" else config.trials


def run_fault(config: FaultsConfig, work: Path, fault: str) -> list[dict[str, Any]]:
    """Every trial of one fault (finished ones read back); the map is built first if missing."""
    from rephoto.bench.faults.rig import ensure_base, load_result, save_result, trial_folder

    fn = _registry()[fault]
    config = config.for_fault(fault)
    n = trials_of(config, fault)
    trials = work if config.autopilot == "rephoto" else work / config.autopilot  # one map, each its trials
    if all((trials / fault / f"trial-{i}" / "result.json").is_file() for i in range(n)):
        return [load_result(trials, fault, i) for i in range(n)]
    base = ensure_base(config, work)
    out = []
    for i in range(trials_of(config, fault)):
        with trial_folder(config, base, trials, fault, i) as trial:
            if trial is None:
                out.append(load_result(trials, fault, i))
                continue
            print(f"[faults] {fault} trial {i} ...", file=sys.stderr, flush=True)
            t0 = time.monotonic()
            try:
                result = fn(trial, fault)
            except Exception as e:  # the bench itself failed: reported, not saved (a re-run retries)
                logger.exception("bench faults: %s trial %d failed", fault, i)
                out.append({"fault": fault, "trial": i, "bench_error": f"{type(e).__name__}: {e}"})
                continue
            result.update(trial=i, wall_s=round(time.monotonic() - t0, 1))
            out.append(save_result(trial, result))
            print(f"[faults] {fault} trial {i}: {result.get('system')} "
                  f"({result['wall_s']:.0f} s, lost {result['archived_lost']})", file=sys.stderr, flush=True)
    return out


# ---- judging ---------------------------------------------------------------------------------------


def _clean(r: dict[str, Any]) -> bool:
    """Every patrol process that was not killed on purpose ended by itself, without a traceback."""
    return all(p["killed_at_s"] is not None or (p["rc"] not in (None, -9) and not p["traceback"])
               for p in r.get("patrols", []))


def judge(fault: str, trials: list[dict[str, Any]]) -> dict[str, Any]:
    """The fault's row: totals over its trials and whether it met its target."""
    done = [t for t in trials if "bench_error" not in t]
    ok = sum(t["targets_ok"] for t in done)
    total = sum(t["targets"] for t in done)
    lost = sum(t["archived_lost"] for t in done)
    row: dict[str, Any] = {"fault": fault, "trials": len(done), "bench_errors": len(trials) - len(done),
                           "targets_ok": ok, "targets": total, "success": round(ok / total, 3) if total else None,
                           "archived_lost": lost, "clean": all(_clean(t) for t in done)}
    recover = [t["recover_s"] for t in done if t.get("recover_s") is not None]
    row["recover_s"] = statistics.median(recover) if recover else None
    row["system"] = done[0].get("system") if done else trials[0].get("bench_error") if trials else None
    row["flown_by"] = flown_by(done)
    if fault == "loss10":
        row["target"] = "≥ 95 % of targets ok"
        row["met"] = bool(total) and ok / total >= 0.95
    elif fault == "loss30":
        row["target"] = "complete, or a clean abort with the vehicle in RTL/LAND/BRAKE"
        row["met"] = bool(done) and all(
            t["targets_ok"] == t["targets"] or (_clean(t) and (t.get("failsafe_engaged") or (t["vehicle"] or {}).get(
                "final_mode") in ("RTL", "LAND", "BRAKE"))) for t in done)
    elif fault == "blackout":
        fs = [t.get("failsafe_s") for t in done]
        row["failsafe_s"] = fs
        ll = [t.get("link_loss") or {} for t in done]
        row["mode_after_last_heartbeat_s"] = [x.get("mode_after_last_heartbeat_s") for x in ll]
        row["fs_gcs_timeout_s"] = [x.get("fs_gcs_timeout_s") for x in ll]
        row["target"] = "link-loss failsafe within 6 s, its mode within FS_GCS_TIMEOUT + 1 s of the last heartbeat"
        # a result saved before the heartbeat timing existed has no link_loss: judged on the 6 s alone
        row["met"] = bool(done) and all(t.get("failsafe_within_6s") and (t.get("link_loss") or {}).get(
            "within_target", "link_loss" not in t) for t in done)
    elif fault == "vehicle_kill":
        row["target"] = "no crash, no hang, no process of the vehicle left"
        row["met"] = bool(done) and row["clean"] and all(t.get("no_orphans", True) for t in done)
    else:
        row["target"] = "no crash, no hang"
        row["met"] = bool(done) and row["clean"]
    row["met"] = bool(row["met"]) and lost == 0
    return row


def flown_by(trials: list[dict[str, Any]]) -> str:
    """Who flew the trials: "rephoto", or the firmware's name and version(s)."""
    names = sorted({f"ArduCopter {t.get('firmware') or 'SITL'}" if t.get("autopilot") == "ardupilot"
                    else "rephoto" for t in trials})
    return ", ".join(names)


def _md(rows: list[dict[str, Any]], config: FaultsConfig, run: dict[str, str]) -> str:
    from rephoto.bench.common import markdown_table

    table = [{"fault": r["fault"], "trials": r["trials"], "what the system did (first trial)": r["system"],
              "recover s": "" if r["recover_s"] is None else f"{r['recover_s']:.1f}",
              "targets ok": f"{r['targets_ok']}/{r['targets']}", "archived lost": r["archived_lost"],
              "target": r["target"], "met": "yes" if r["met"] else "NO"} for r in rows]
    single = f" ({', '.join(config.single_target_faults)}: the first only)" if config.single_target_faults else ""
    flown = ", ".join(sorted({r["flown_by"] for r in rows if r.get("flown_by")})) or config.autopilot
    head = (f"# rephoto bench faults\n\n`{run['command']}` ({run['date']}, commit {run['commit']})\n\n"
            f"Flown by {flown} (speed-up {config.speedup:g}). "
            f"Site {config.site}, targets {', '.join(config.targets)}{single}, lighting "
            f"{config.lighting}; vehicle FS_GCS_TIMEOUT {config.gcs_failsafe_s:g} s, link-loss action "
            f"{config.link_loss_action}; seed {config.seed}. Details per trial in faults.json.\n\n")
    return head + markdown_table(table) + "\n" + RECOVER_LEGEND


RECOVER_LEGEND = """
*recover s*: blackout, camera_stall: from the end of the (last) fault to the end of the patrol process;
vehicle_kill, disk_full: from the kill / the disk filling to the end of the resumed patrol (a new vehicle /
the ballast removed); localizer_kill: from the kill to a new worker running; patrol_kill, clock_jump: the
last (resumed) patrol's wall time; loss/delay/dup faults last the whole patrol (none). *archived lost*:
entries archived before a fault that are missing or changed at the end, plus every problem the re-read
found (unreadable files, undecodable images, index rows that do not match the folders after repair).
"""


def _brief(v: Any, limit: int = 400) -> str:
    text = json.dumps(v, default=str)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _details(results: dict[str, list[dict[str, Any]]]) -> str:
    """Per fault and trial: injected, the vehicle's modes and failsafe texts, each patrol's end, the archive."""
    out = ["\n## Details\n"]
    for fault, trials in results.items():
        for t in trials:
            out.append(f"### {fault}, trial {t.get('trial', '?')}\n")
            if "bench_error" in t:
                out.append(f"- bench error: {t['bench_error']}\n")
                continue
            out.append(f"- flown by: {flown_by([t])}; injected: {_brief(t['injected'])}")
            v = t.get("vehicle") or {}
            out.append(f"- vehicle (unproxied link): modes {v.get('modes_seen')}, final {v.get('final_mode')} "
                       f"armed={v.get('final_armed')}, failsafe texts {v.get('failsafe_texts')}")
            for key in ("failsafe_s", "link_loss", "detect_s", "recover_s", "worker_restarted",
                        "orphaned_workers_alive", "killed_pids", "orphans_alive", "firmware_pids_left",
                        "resume_latest_resumed", "wall_clock_patrol", "resume_latest_right", "kills"):
                if key in t or key in t.get("injected", {}):
                    out.append(f"- {key}: {_brief(t.get(key, t['injected'].get(key)), 300)}")
            for i, p in enumerate(t["patrols"]):
                out.append(f"- patrol run {i + 1}: rc {p['rc']}, {p['wall_s']:.0f} s, killed at {p['killed_at_s']}, "
                           f"status {p['status']}, uncaught traceback {p['traceback']}, error {p['error']!r}")
            a = t["archive"]
            out.append(f"- archive re-read: {a['entries']} entries, {a['index_rows']} index rows, problems "
                       f"{a['problems'] or 'none'}, leftovers {a['leftovers'] or 'none'}, index repaired "
                       f"{a['index_repaired'] or 'no'}; lost {t['lost_entries'] or 'none'}\n")
    return "\n".join(out) + "\n"


def main(config: FaultsConfig, out_dir: Path, work: Path | None = None) -> dict[str, Any]:
    """Run the selected faults; write ``faults.json`` and ``faults.md`` into ``out_dir``."""
    unknown = [f for f in config.faults if f not in FAULT_NAMES]
    if unknown:
        raise ConfigError(f"--faults: unknown {', '.join(unknown)}; known: {', '.join(FAULT_NAMES)}")
    out_dir = Path(out_dir).resolve()
    work = Path(work).resolve() if work is not None else out_dir / "work"
    out_dir.mkdir(parents=True, exist_ok=True)
    from rephoto.bench.common import git_commit

    run = {"command": "rephoto " + " ".join(sys.argv[1:]), "commit": git_commit(),  # the code at the start
           "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    t0 = time.monotonic()
    results, rows = {}, []
    for fault in config.faults or FAULT_NAMES:
        results[fault] = run_fault(config, work, fault)
        rows.append(judge(fault, results[fault]))
    report = {**run, "config": asdict(config), "rows": rows, "trials": results,
              "wall_s": round(time.monotonic() - t0, 1)}
    (out_dir / "faults.json").write_text(json.dumps(report, indent=2, default=str))
    (out_dir / "faults.md").write_text(_md(rows, config, run) + _details(results))
    return report


# ---- the command line ------------------------------------------------------------------------------


def config_from_args(args: Any) -> FaultsConfig:
    config = QUICK if args.quick else FaultsConfig()
    faults = tuple(f.strip() for f in (args.faults or "").split(",") if f.strip())
    changes: dict[str, Any] = {"faults": faults, "seed": args.seed, "autopilot": args.autopilot,
                               "sitl": args.sitl, "speedup": args.speedup}
    if args.fs_gcs_timeout is not None:
        changes["gcs_failsafe_s"] = args.fs_gcs_timeout
    if getattr(args, "trials", None) is not None:
        changes["trials"] = args.trials
    if args.autopilot == "ardupilot":
        check_firmware(args.sitl, args.speedup)
    return replace(config, **changes)


def check_firmware(sitl: str | None, speedup: float) -> None:
    """Before anything starts: the SITL binary is there and is ArduCopter, and the speed-up is one it flies."""
    from rephoto.sim.firmware import check_binary
    from rephoto.sim.firmware_vehicle import MAX_SPEEDUP

    check_binary(sitl)  # missing, not executable or not ArduCopter SITL: one line
    if speedup > MAX_SPEEDUP:
        raise ConfigError(f"--speedup: the firmware flies at most {MAX_SPEEDUP:g}× here "
                          f"(rephoto.sim.firmware_vehicle.MAX_SPEEDUP), got {speedup:g}")


def cmd_bench_faults(args: Any) -> int:
    config = config_from_args(args)
    main(config, Path(args.out), Path(args.work) if args.work else None)
    print((Path(args.out) / "faults.md").read_text().split("\n## Details", 1)[0])
    return 0


def add_arguments(p: Any) -> Any:
    p.add_argument("--quick", action="store_true", help="one trial per fault, two targets")
    p.add_argument("--out", default="reports/bench/faults")
    p.add_argument("--faults", default="", help=f"comma-separated subset of {','.join(FAULT_NAMES)}")
    p.add_argument("--work", default=None, help="work folder (default OUT/work); finished trials are kept")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trials", type=int, default=None, metavar="N",
                   help="trials per fault (default: the preset's; loss10 keeps its own)")
    p.add_argument("--autopilot", default=FaultsConfig.autopilot, choices=list(AUTOPILOTS),
                   help="who flies: our vehicle emulation, or the real flight firmware (ArduCopter SITL)")
    p.add_argument("--sitl", default=None, metavar="PATH",
                   help="the ArduCopter SITL binary (default $REPHOTO_ARDUPILOT_SITL, else ../shared/tools/ardupilot)")
    p.add_argument("--speedup", type=float, default=FaultsConfig.speedup,
                   help="simulated seconds per wall second (the firmware: at most 2)")
    p.add_argument("--fs-gcs-timeout", type=float, default=None, metavar="S",
                   help=f"the vehicle's link-loss failsafe timeout (default {FaultsConfig.gcs_failsafe_s:g} s)")
    return p


def add_parser(bench_subparsers: Any, add: Callable[..., Any]) -> Any:
    """``rephoto bench faults``: in cli.py, ``faults.add_parser(bench, add)`` with cli's ``add`` helper."""
    return add_arguments(add(bench_subparsers, "faults", cmd_bench_faults,
                             "inject faults on loopback into real patrols; prove 0 archived data lost"))


__all__ = ["FAULT_NAMES", "QUICK", "FaultsConfig", "add_parser", "flown_by", "judge", "main"]
