"""``rephoto reanalyse``: an archived patrol's alignment, E_kpa, change detection and report, redone with other
settings, one job per target on Dask (a local cluster, or ``--scheduler``) or ``--serial``.

It drives Dask through ``distributed`` itself rather than the Prefect flow of the same name
(``flows/reanalyse.py``, on ``prefect-dask``): the library never imports the flows, and a flow run
without a server starts one first. Both run the same per-target function, with the same results.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from rephoto.cli._common import add, positive
from rephoto.errors import ConfigError


def cmd_reanalyse(args: argparse.Namespace) -> int:
    from rephoto import reanalyse as ra
    from rephoto.patrol import reports_root

    settings = ra.ReanalyseSettings(method=args.method, checkpoint=args.checkpoint, theta_px=args.theta,
                                    change_sensitivity=args.change_sensitivity, change_model=args.change_model,
                                    name=args.name)
    if args.serial and args.scheduler:
        raise ConfigError("reanalyse: --serial and --scheduler exclude each other")
    scheduler = ra.check_scheduler(args.scheduler) if args.scheduler else None
    plan = ra.plan(args.data, args.patrol, settings)
    where = "serially" if args.serial else scheduler or f"a local Dask cluster of {min(args.workers, 2)} processes"
    print(f"reanalyse {plan.patrol_id} as {plan.name!r}: {len(plan.jobs)} targets, {where}", flush=True)

    def done(i: int, rec: Any) -> None:
        print(f"  {i + 1}/{len(plan.jobs)} {rec.target_id}: {rec.status} E_kpa {_num(rec.e_kpa_final)} px "
              f"change {_num(rec.change_score, 3)}", flush=True)

    t0 = time.monotonic()
    records = ra.run(plan, scheduler=scheduler, dask=not args.serial, n_workers=min(args.workers, 2), on_done=done)
    res = ra.finish(plan, records, reports_root(args.data, args.reports), wall_s=time.monotonic() - t0)
    print(f"reanalysis {res.folder} in {res.wall_s:.1f} s")
    print(f"report: {res.report}")
    return 0


def _num(v: float | None, digits: int = 2) -> str:
    return "n/a" if v is None or v != v else f"{v:.{digits}f}"


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return n


def register(sub: Any) -> None:
    """``reanalyse``."""
    ra = add(sub, "reanalyse", cmd_reanalyse, "redo an archived patrol's alignment, E_kpa, change detection and "
             "report with other settings, one job per target on Dask; the patrol as flown stays")
    ra.add_argument("--patrol", required=True, metavar="ID", help="patrol id, or 'latest'")
    ra.add_argument("--method", default="dis", help="alignment flow method: kadfp | dis | sift (default dis)")
    ra.add_argument("--checkpoint", default=None, help="KADFP weights for --method kadfp (default: the shipped ones)")
    ra.add_argument("--theta", type=positive, default=None, metavar="PX",
                    help="E_kpa threshold θ in px (default: each target's θ when it flew)")
    ra.add_argument("--change-sensitivity", type=float, default=None, metavar="X",
                    help="change sensitivity 0..1 (default: each target's mission setting)")
    ra.add_argument("--change-model", default="default", help="change detector preset: default | strict")
    ra.add_argument("--name", default=None, help="name of the reanalysis (default: from the settings)")
    ra.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                    help="a running Dask scheduler (default: a local cluster); it must answer within 3 s")
    ra.add_argument("--workers", type=_workers, default=2, help="local cluster processes (at most 2)")
    ra.add_argument("--serial", action="store_true", help="no Dask: one target after the other in this process")
    ra.add_argument("--data", default=None, help="data folder (default $REPHOTO_DATA or data/), as for patrol")
    ra.add_argument("--reports", default=None, help="report folder (default $REPHOTO_REPORTS or DATA/reports)")
