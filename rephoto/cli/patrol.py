"""``rephoto report``, ``patrol``, ``fly`` and ``demo``: the patrol pipeline end to end."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rephoto.cli._common import add, quiet_colmap


def cmd_report(args: argparse.Namespace) -> int:
    from rephoto.patrol import archive_root, reports_root
    from rephoto.report.html import build_for

    archive = Path(args.archive) if args.archive else archive_root(args.data)
    page = build_for(args.run, archive, reports_root(args.data, args.out))
    print(f"report: {page}")
    return 0


def _print_patrol(res) -> None:
    print(f"patrol {res.patrol_id}: {res.status}; archive {res.archive_root}/patrols/{res.patrol_id}")
    for r in res.rows:
        print(f"  {r['target_id']}: {r['status']} E_kpa stage1 {r.get('e_kpa_stage1')} final {r.get('e_kpa_final')} "
              f"change {r.get('change_score')}")
    if res.report is not None:
        print(f"report: {res.report}")


def _vehicle_url(args: argparse.Namespace, mission: Any = None) -> str | None:
    """The vehicle a patrol or one target flies, the same for both commands: ``--vehicle``; else, on a
    simulated site, a vehicle already answering at the mission's link (``rephoto sim serve``); else None
    (a real site flies its link, a simulated one starts its own vehicle)."""
    from rephoto.mission import RealSite, load_mission
    from rephoto.patrol import running_vehicle

    if args.vehicle is not None:
        return args.vehicle
    mission = mission or load_mission(args.mission)
    if not isinstance(mission.site, RealSite) and running_vehicle(mission.link.mavlink):
        return mission.link.mavlink
    return None


def cmd_patrol(args: argparse.Namespace) -> int:
    quiet_colmap(args)
    from rephoto.mission import load_mission
    from rephoto.patrol import resolve_patrol, run_patrol

    resume = resolve_patrol(args.data, args.resume) if args.resume else None
    mission = load_mission(args.mission)  # read once: what is checked is what flies
    url = _vehicle_url(args, mission)
    res = run_patrol(args.mission, root=args.data, reports=args.reports, resume=resume, vehicle_url=url,
                     mission=mission)
    _print_patrol(res)
    return 0 if res.status == "complete" else 1


def cmd_fly(args: argparse.Namespace) -> int:
    quiet_colmap(args)
    from rephoto.mission import load_mission
    from rephoto.patrol import run_patrol

    mission = load_mission(args.mission)
    mission.target(args.target)
    url = _vehicle_url(args, mission)
    print(f"flying {args.target} on " + (url or "the mission's own simulated vehicle (none answered at "
                                               f"{mission.link.mavlink})"))
    res = run_patrol(args.mission, root=args.data, reports=args.reports, vehicle_url=url, only=[args.target],
                     mission=mission)
    _print_patrol(res)
    return 0 if res.rows and res.rows[0]["status"] == "ok" else 1


def cmd_demo(args: argparse.Namespace) -> int:
    quiet_colmap(args)
    from rephoto import demo

    return demo.main(Path(args.out))


def register(sub: Any) -> None:
    """``report``, ``patrol``, ``fly`` and ``demo``."""
    rp = add(sub, "report", cmd_report, "HTML + CSV report of a patrol (RUN: patrol id, latest or all) and the index")
    rp.add_argument("run")
    rp.add_argument("--data", default=None, help="data folder (default $REPHOTO_DATA or data/), as for patrol")
    rp.add_argument("--archive", default=None, help="archive folder (default DATA/archive)")
    rp.add_argument("--out", default=None, help="report folder (default $REPHOTO_REPORTS or DATA/reports)")

    pt = add(sub, "patrol", cmd_patrol, "run a patrol of a mission: map if stale, every target, archive, report")
    pt.add_argument("--mission", required=True)
    pt.add_argument("--resume", default=None, metavar="PATROL_ID", help="resume a patrol (or 'latest')")
    pt.add_argument("--vehicle", default=None, help="MAVLink URL of a running vehicle (default: on a simulated "
                    "site, one answering at the mission's link, else the mission's own sim)")
    pt.add_argument("--data", default=None, help="data folder (default $REPHOTO_DATA or data/)")
    pt.add_argument("--reports", default=None, help="report folder (default $REPHOTO_REPORTS or DATA/reports)")
    fl = add(sub, "fly", cmd_fly, "rephotograph one target of a mission (a running vehicle at its link, else its sim)")
    fl.add_argument("--mission", required=True)
    fl.add_argument("--target", required=True)
    fl.add_argument("--vehicle", default=None, help="MAVLink URL of a running vehicle")
    fl.add_argument("--data", default=None)
    fl.add_argument("--reports", default=None)

    demo = add(sub, "demo", cmd_demo, "the demo on the simulator (what `make demo` runs)")
    demo.add_argument("--out", default="reports/demo")
