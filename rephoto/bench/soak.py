"""``rephoto bench soak``: many patrols in a row in one process, to show what leaks.

After each patrol (``rephoto.patrol.run_patrol``, in this process) it counts this process's threads
(OS threads, so native pools count too), open file descriptors, child processes (zombies included),
open TCP/UDP ports and resident memory, and re-reads the whole archive
(``bench.faults.archive_check.check_archive``: every entry decodes, index rows == entry folders).
The first patrol is the baseline (it loads what stays loaded); the drift is last minus first, and any
growth in threads, descriptors, children or ports is a leak. A count still above the baseline is
polled for up to ``settle_s`` first (a stream reader may be finishing its last read).

The quick patrol (the default) is the cheapest one that flies: the mission's own simulated vehicle
process at ``speedup``, the real link, pre-flight, take-off, transit on the site plan, gimbal, landing,
archive, change detection and the report; the map is the site plan itself (the viewpoints' poses, an
exact drone-frame calibration) instead of an SfM build, and each target's flight is one look: the
video stream opened once, one still, its dense flow and E_kpa (``hover_look``) in place of the Stage 1
and Stage 2 loops. ``SoakConfig.mission`` soaks a mission's full pipeline instead (map built once).

``main(config, out_dir) -> dict`` writes ``soak.json`` and ``soak.md``.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rephoto.bench.common import markdown_table, write_results
from rephoto.errors import ConfigError, RephotoError, check_fields

logger = logging.getLogger(__name__)

COLUMNS = ("patrol", "wall_s", "status", "threads", "fds", "children", "ports", "rss_mb", "index_rows",
           "entries", "archive_problems", "e_kpa_mean")
LEAKS = ("threads", "fds", "children", "ports")  # any growth over the first patrol is a leak


@dataclass(frozen=True, kw_only=True)
class SoakConfig:
    """``bench soak``: how many patrols in a row, where, and how fast."""

    patrols: int = 20
    site: str = "indoor"
    targets: tuple[str, ...] = ("gauge_1", "valve_1")  # viewpoint names of the site
    speedup: float = 8.0  # simulator time per wall second
    mission: Path | None = None  # a mission's full pipeline instead of the quick patrol
    settle_s: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"patrols": self.patrols >= 2, "targets": bool(self.targets),
                            "speedup": 0 < self.speedup <= 100, "settle_s": self.settle_s >= 0},
                     "is out of range (patrols ≥ 2, one target at least, 0 < speedup ≤ 100, settle_s ≥ 0)")


QUICK = SoakConfig(patrols=3, targets=("gauge_1",), speedup=20.0)


# ---- what this process holds (Linux /proc) -----------------------------------------------------------


def _proc_table() -> dict[int, int]:
    """pid -> ppid of every process."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                out[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    return out


def child_processes(pid: int | None = None) -> list[int]:
    """Every descendant of ``pid`` (default: this process), zombies included."""
    table, found = _proc_table(), {pid or os.getpid()}
    while more := {p for p, pp in table.items() if pp in found} - found:
        found |= more
    return sorted(found - {pid or os.getpid()})


def _socket_inodes() -> set[str]:
    out = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            out.add(link[8:-1])
    return out


def open_ports() -> list[str]:
    """``proto:port`` of this process's TCP/UDP sockets (listening, connected or bound)."""
    inodes, out = _socket_inodes(), []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) > 9 and cols[9] in inodes:
                out.append(f"{proto}:{int(cols[1].rsplit(':', 1)[1], 16)}")
    return sorted(out)


def holdings() -> dict[str, Any]:
    """Threads, descriptors, children, ports and resident memory of this process now."""
    rss_kb = next((int(line.split()[1]) for line in Path("/proc/self/status").read_text().splitlines()
                   if line.startswith("VmRSS:")), 0)
    ports = open_ports()
    return {"threads": len(os.listdir("/proc/self/task")), "python_threads": threading.active_count(),
            "fds": len(os.listdir("/proc/self/fd")), "children": len(child_processes()), "ports": len(ports),
            "port_list": ports, "rss_mb": round(rss_kb / 1024, 1)}


def settled(baseline: dict[str, Any] | None, settle_s: float) -> dict[str, Any]:
    """``holdings()``, polled up to ``settle_s`` while a leak count is above ``baseline``."""
    deadline = time.monotonic() + settle_s
    while True:
        now = holdings()
        if baseline is None or all(now[k] <= baseline[k] for k in LEAKS) or time.monotonic() > deadline:
            return now
        time.sleep(0.2)


# ---- the quick patrol ----------------------------------------------------------------------------------


def quick_mission(config: SoakConfig, folder: Path) -> Path:
    spec = {"schema_version": 1, "name": f"soak-{config.site}", "site": {"kind": "sim", "name": config.site},
            "link": {"mavlink": "udpout:127.0.0.1:9", "timeout_s": 30.0},
            "targets": [{"id": t, "name": t, "viewpoint": t} for t in config.targets],
            "sim": {"target_lighting": "noon", "lighting": "noon", "changes": [], "speedup": config.speedup},
            "safety": {"max_speed_m_s": 1.0, "max_altitude_m": 4.5, "link_loss_action": "RTL",
                       "battery_floor_pct": 20}}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "mission.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def plan_site_map(mission: Any, root: Path) -> Any:
    """A SiteMap from the site plan: each target at its viewpoint's pose, the map frame the vehicle's
    local NED (an exact calibration from four shots, anchored at home), the World's target photos."""
    from rephoto import geometry as g
    from rephoto.sitemap import SiteMap, TargetEntry
    from rephoto.stage1.calibration import calibrate_from_poses
    from rephoto.world import world_for

    world = world_for(mission)
    plan = world.plan()
    photos = world.target_photos(root / "targets")
    version = root / "soak-map"
    version.mkdir(parents=True, exist_ok=True)
    targets = {t.id: TargetEntry(t.id, photos[t.id], plan.viewpoints[t.viewpoint_name].camera_pose(), "")
               for t in mission.targets}
    shots = [g.camera_pose_from_vehicle(np.array(p, float), 0.0) for p in ([0, 0, 0], [0, 1, 0], [0, 0, -1],
                                                                           [1, 0, 0])]
    K = g.Intrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)  # nominal: the one-look flight needs none
    return SiteMap(version, K, calibrate_from_poses(*shots), {"position_ned": list(plan.home_ned), "yaw": 0.0},
                   targets, {"soak": True})


def hover_look(drone: Any, camera_source: Any, localizer: Any, calibration: Any, target: Any, K: Any, config: Any,
               log: Any, *, capture: Callable[[], np.ndarray], aligner: Callable[..., Any],
               live: Callable[[], Any] | None = None, **_: Any) -> Any:
    """One look where the transit left the drone (``rephotograph``'s signature): a frame of the video
    stream when it is on, one still, its dense flow from the target photo and E_kpa."""
    from rephoto.rephotograph import RephotoResult

    t0, flight0 = time.monotonic(), float(drone.telemetry().time_s)
    if live is not None:
        with live() as read:
            read()
    still = capture()
    ar = aligner(target.image, still)
    e = float(ar.e_kpa)
    theta = target.theta_px or config.interleaved.theta
    ok = math.isfinite(e) and e < theta
    reason = f"one look: E_kpa {e:.2f} px {'<' if ok else '≥'} θ {theta:g} px"
    return RephotoResult(
        target_id=target.id, success=ok, reason=reason, target_image=target.image, final_image=still,
        final_key_flow=np.asarray(ar.keyflow, np.float32).reshape(-1, 4), e_kpa_stage1=e, e_kpa_final=e,
        e_kpa_history=[e], decisions=[], poses=[], iterations=0,
        flight_s=float(drone.telemetry().time_s) - flight0, compute_s_per_iter=[float(ar.seconds)],
        timings={"total_s": time.monotonic() - t0}, method="one look")


class _NoLocalizer:
    def close(self) -> None:
        pass


def quick_deps(mission_path: Path, root: Path) -> Any:
    from rephoto.mission import load_mission
    from rephoto.patrol import PatrolDeps

    site_map = plan_site_map(load_mission(mission_path), root)
    return PatrolDeps(site_map=lambda m, r, c: site_map, localizer=lambda sm, preset: _NoLocalizer(),
                      rephotograph=hover_look)


# ---- the soak --------------------------------------------------------------------------------------------


@dataclass
class Soak:
    config: SoakConfig
    work: Path
    rows: list[dict[str, Any]] = field(default_factory=list)
    baseline: dict[str, Any] | None = None

    def patrol(self, i: int, mission: Path, deps: Any) -> dict[str, Any]:
        from rephoto.bench.faults.archive_check import check_archive
        from rephoto.patrol import PatrolConfig, run_patrol

        t0 = time.monotonic()
        try:
            res = run_patrol(mission, root=self.work / "data", reports=self.work / "reports", deps=deps,
                             config=PatrolConfig(seed=self.config.seed + i))
            status, rows = res.status, res.rows
        except RephotoError as e:
            status, rows = f"error: {e}", []
        wall = time.monotonic() - t0
        held = settled(self.baseline, self.config.settle_s)
        check = check_archive(self.work / "data" / "archive")
        e = [float(r["e_kpa_final"]) for r in rows if _finite(r.get("e_kpa_final"))]
        row = {"patrol": i + 1, "wall_s": round(wall, 1), "status": status, **held, "index_rows": check.index_rows,
               "entries": len(check.entries), "archive_problems": len(check.problems),
               "problems": check.problems[:10], "e_kpa_mean": round(float(np.mean(e)), 2) if e else None,
               "targets_ok": sum(r.get("status") == "ok" for r in rows)}
        if self.baseline is None:
            self.baseline = held
        self.rows.append(row)
        return row


def _finite(v: Any) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def drift(rows: list[dict[str, Any]], targets: int) -> dict[str, Any]:
    """Last minus first of each count; ``leaks``: the counts that grew; ``archive_ok``: every check whole
    and one index row per entry folder, ``targets`` entries per patrol."""
    first, last = rows[0], rows[-1]
    d = {k: last[k] - first[k] for k in (*LEAKS, "python_threads", "rss_mb")}
    d["rss_mb"] = round(d["rss_mb"], 1)
    d["leaks"] = [k for k in LEAKS if max(r[k] for r in rows[1:]) > first[k]] if len(rows) > 1 else []
    d["archive_ok"] = all(r["archive_problems"] == 0 and r["index_rows"] == r["entries"] == r["patrol"] * targets
                          for r in rows)
    d["all_patrols_ran"] = all(not str(r["status"]).startswith("error") for r in rows)
    return d


def main(config: SoakConfig, out_dir: Path, work: Path | None = None) -> dict[str, Any]:
    """Run ``config.patrols`` patrols in this process; write ``soak.json`` and ``soak.md``; the summary."""
    out_dir = Path(out_dir)
    work = Path(work) if work is not None else out_dir / "work"
    if (work / "data" / "archive").exists():
        raise ConfigError(f"bench soak: {work / 'data' / 'archive'} exists: give an empty --work (the archive "
                          "check counts every patrol in it)")
    if config.mission is not None:
        from rephoto.mission import load_mission

        mission, deps = Path(config.mission), None
        n_targets = len(load_mission(mission).targets)
    else:
        mission = quick_mission(config, work)
        deps, n_targets = quick_deps(mission, work / "data"), len(config.targets)
    soak = Soak(config, work)
    for i in range(config.patrols):
        row = soak.patrol(i, mission, deps)
        print(f"[soak] patrol {row['patrol']}/{config.patrols}: {row['status']} in {row['wall_s']} s; threads "
              f"{row['threads']}, fds {row['fds']}, children {row['children']}, ports {row['ports']}, "
              f"index rows {row['index_rows']}", file=sys.stderr, flush=True)
    summary = drift(soak.rows, n_targets)
    command = f"rephoto bench soak --patrols {config.patrols} --out {out_dir}"
    md = (f"Soak: {config.patrols} patrols in one process ({'mission ' + str(mission) if config.mission else 'quick'}"
          f" patrol, site {config.site}, targets {', '.join(config.targets)}, speedup {config.speedup:g}).\n\n"
          + markdown_table(soak.rows, COLUMNS)
          + f"\nDrift first -> last: {', '.join(f'{k} {summary[k]:+g}' for k in (*LEAKS, 'rss_mb'))}; "
          f"leaks: {', '.join(summary['leaks']) or 'none'}; archive consistent: {summary['archive_ok']}.\n")
    json_path, md_path = write_results("soak", command, soak.rows, out_dir, columns=COLUMNS,
                                       extra={"config": {**asdict(config), "mission": str(config.mission or "")},
                                              "drift": summary})
    md_path.write_text(md)
    return {"rows": soak.rows, "drift": summary, "json": str(json_path), "md": str(md_path)}


# ---- command line --------------------------------------------------------------------------------------


def cmd_bench_soak(args: argparse.Namespace) -> int:
    base = QUICK if args.quick else SoakConfig()
    config = SoakConfig(patrols=args.patrols or base.patrols,
                        targets=tuple(args.targets) if args.targets else base.targets,
                        speedup=args.speedup or base.speedup, site=args.site,
                        mission=Path(args.mission) if args.mission else None, seed=args.seed)
    out = main(config, Path(args.out), Path(args.work) if args.work else None)
    print(Path(out["md"]).read_text())
    return 0 if not out["drift"]["leaks"] and out["drift"]["archive_ok"] else 1


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--patrols", type=int, default=None, help="patrols in a row (default 20; --quick 3)")
    p.add_argument("--quick", action="store_true", help="3 patrols of one target")
    p.add_argument("--out", default="reports/bench/soak")
    p.add_argument("--work", default=None, help="an empty work folder (default OUT/work)")
    p.add_argument("--site", default="indoor")
    p.add_argument("--targets", nargs="*", default=None, help="viewpoint names of the site")
    p.add_argument("--speedup", type=float, default=None, help="simulator speedup (default 8)")
    p.add_argument("--mission", default=None, help="soak this mission's full pipeline instead of the quick patrol")
    p.add_argument("--seed", type=int, default=0)
    return p


def add_parser(bench_subparsers: Any, add: Callable[..., Any]) -> Any:
    """``rephoto bench soak``: in cli.py, ``soak.add_parser(bench, add)`` with cli's ``add`` helper."""
    return add_arguments(add(bench_subparsers, "soak", cmd_bench_soak,
                             "patrols in a row in one process: leaked threads, fds, children, ports; archive"))


__all__ = ["QUICK", "SoakConfig", "add_parser", "child_processes", "drift", "holdings", "hover_look", "main",
           "open_ports"]
