"""Flow ``reanalyse``: an archived patrol analysed anew with other settings, one task per target on Dask.

Checks (the scheduler answers, the patrol, the settings) -> ``analyse_target`` per target on
``prefect_dask.DaskTaskRunner`` (a ``LocalCluster`` of processes, or the scheduler at ``scheduler``)
-> the reanalysis written whole, and its report. The work is ``rephoto.reanalyse``'s.
"""

from __future__ import annotations

from typing import Any

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed
from prefect_dask import DaskTaskRunner


def dask_runner(scheduler: str | None, n_workers: int = 2) -> DaskTaskRunner:
    """The scheduler at ``scheduler`` (checked to answer; its workers need PREFECT_API_URL), else a local
    cluster whose workers report to this flow's Prefect API (an ephemeral one too: else each would start
    its own)."""
    from prefect.context import get_run_context

    from rephoto.reanalyse import check_scheduler, local_cluster_kwargs

    if scheduler is not None:
        return DaskTaskRunner(address=check_scheduler(scheduler), client_kwargs={"timeout": "10s"})
    env = {"PREFECT_API_URL": str(get_run_context().client.api_url).rstrip("/")}
    return DaskTaskRunner(cluster_kwargs={**local_cluster_kwargs(n_workers), "env": env})


@task(task_run_name="{target_id}", cache_policy=NO_CACHE, persist_result=False)
def analyse_target(archive: str, patrol_id: str, target_id: str, job: Any, settings: Any) -> Any:
    from rephoto.reanalyse import reanalyse_target

    return reanalyse_target(archive, patrol_id, job, settings)


@flow(name="reanalyse", log_prints=True)
def reanalyse(patrol_id: str = "latest", method: str = "dis", theta_px: float | None = None,
              change_sensitivity: float | None = None, change_model: str = "default", name: str | None = None,
              data: str | None = None, reports: str | None = None, scheduler: str | None = None,
              n_workers: int = 2) -> dict:
    import time

    from rephoto import reanalyse as ra
    from rephoto.patrol import reports_root

    settings = ra.ReanalyseSettings(method=method, theta_px=theta_px, change_sensitivity=change_sensitivity,
                                    change_model=change_model, name=name)
    runner = dask_runner(scheduler, min(n_workers, 2))
    plan = ra.plan(data, patrol_id, settings)
    t0 = time.monotonic()
    with runner:
        futures = [runner.submit(analyse_target, {"archive": str(plan.archive_root), "patrol_id": plan.patrol_id,
                                                  "target_id": j.target_id, "job": j, "settings": settings})
                   for j in plan.jobs]
        done = {}
        for i, fut in enumerate(as_completed(futures)):
            rec = fut.result()
            done[rec.target_id] = rec
            print(f"reanalyse {plan.patrol_id}: {i + 1}/{len(futures)} {rec.target_id} {rec.status} ({rec.message})")
    res = ra.finish(plan, [done[j.target_id] for j in plan.jobs], reports_root(data, reports),
                    wall_s=time.monotonic() - t0)
    print(f"reanalysis {res.name} of {res.patrol_id}: {res.folder}; report {res.report}")
    return {"patrol_id": res.patrol_id, "name": res.name, "folder": str(res.folder), "report": str(res.report),
            "rows": [{"target": r.target_id, "status": r.status, "e_kpa": r.e_kpa_final,
                      "change_score": r.change_score} for r in res.records]}


if __name__ == "__main__":
    reanalyse()
