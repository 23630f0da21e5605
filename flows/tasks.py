"""The library stages as Prefect tasks. Retries only where a step is idempotent.

- ``validate``: pure, retried.
- ``map_update``: cached by its inputs (a fresh map is kept; a failed build never replaces the good one),
  but it flies (the survey, the calibration flight on a real drone): never retried. Nothing that flies is
  retried blindly; run the flow again once the cause is known.
- ``fly``: opens the patrol (drone lock, map, vehicle, pre-flight) and takes off; never retried (it flies).
  A crashed run is resumed with the ``resume`` parameter, which re-flies only the targets not yet archived
  (``latest``: the mission's newest unfinished patrol; a fleet's automation passes it after a crash).
- ``pause_dock``: the vehicle cannot fly (no link, pre-flight refused): pause the dock's work queue.
- ``fly_target``: one task run per target, named by its id, on the vehicle ``fly`` opened (in the flow's
  process, one after the other). Its state message and a table artifact hold the status and E_kpa; a
  target that flew and failed ends Failed without failing the others. Retried (``TARGET_RETRIES``) only
  when ``PatrolSession.fly_one`` raised TargetNotStarted: a link error before anything of that target
  moved. Any target that moved is archived as it ended and never retried.
- ``land``: lands, stops the vehicle and records the patrol's status.
- ``report``: rebuilds pages from the archive, idempotent: retried.
- ``artifacts``: the table (target, Stage 1 and final E_kpa, success, change score) and the report link.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

from prefect import task
from prefect.artifacts import create_link_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE
from prefect.states import Completed, Failed, State

TARGET_RETRIES = 2
MAX_RESUMES = 3  # resumes of one patrol before a person has to look
TARGET_RETRY_DELAY_S = 2.0
patrol_deps: Any = None  # a rephoto.patrol.PatrolDeps for the patrol's parts (tests put fakes here); None: real
DEPS_ENV = "REPHOTO_PATROL_DEPS"  # 'module:callable' returning a PatrolDeps: the same, for flows a worker runs


@task(retries=2, retry_delay_seconds=2)
def validate(mission: str) -> dict[str, Any]:
    from rephoto.mission import load_mission

    m = load_mission(mission)
    return {"name": m.name, "site": m.site.name, "targets": [t.id for t in m.targets]}


@task
def map_update(mission: str, data: str | None = None, force: bool = False) -> str:
    from rephoto.mission import load_mission
    from rephoto.sitemap import update_map

    deps = _deps()
    if deps is not None and deps.site_map is not None:  # a stand-in's own map
        return str(deps.site_map(load_mission(mission), data, None).version)
    return str(update_map(load_mission(mission), data, force=force).version)


@task(cache_policy=NO_CACHE, persist_result=False)
def fly(mission: str, data: str | None = None, resume: str | None = None, vehicle: str | None = None) -> Any:
    """The open PatrolSession, airborne (close it with ``land``)."""
    from rephoto.patrol import PatrolSession

    resume_id = resume_id_of(mission, data, resume)
    return PatrolSession.open(mission, root=data, resume=resume_id, vehicle_url=vehicle, deps=_deps())


def _deps() -> Any:
    """``patrol_deps``, else the stand-in ``$REPHOTO_PATROL_DEPS`` names, else None (the real parts)."""
    import importlib
    import os

    spec = os.environ.get(DEPS_ENV)
    if patrol_deps is not None or not spec:
        return patrol_deps
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)()


def resume_id_of(mission: str, data: str | None, resume: str | None) -> str | None:
    """The patrol to resume. ``latest``: the mission's newest unfinished patrol (what a crash leaves), or a
    new patrol when there is none; another id: that patrol. Refused once resumed MAX_RESUMES times, so a
    crash that comes back every time stops at a person instead of looping."""
    from rephoto.archive import Archive
    from rephoto.errors import ConfigError
    from rephoto.mission import load_mission
    from rephoto.patrol import archive_root, resolve_patrol, unfinished_patrol

    if not resume:
        return None
    if resume == "latest":
        pid = unfinished_patrol(data, load_mission(mission).name)
        if pid is None:
            print("resume=latest: no unfinished patrol of this mission: a new patrol flies")
            return None
    else:
        pid = resolve_patrol(data, resume)
    resumed = len(Archive(archive_root(data)).patrol_info(pid).get("resumed_utc", []))
    if resumed >= MAX_RESUMES:
        raise ConfigError(f"patrol {pid} was resumed {resumed} times already; look at why it keeps stopping, "
                          "then resume it by hand (resume=<id>) or start a new one")
    return pid


@task(cache_policy=NO_CACHE, persist_result=False)
def pause_dock(why: str) -> str | None:
    """The vehicle cannot fly: pause this run's work queue (the dock's), so later runs wait there instead
    of each failing, and say so (a markdown artifact, a ``rephoto.dock.paused`` event). Returns the queue
    name; None outside a deployment (nothing to pause)."""
    from prefect import get_client
    from prefect.artifacts import create_markdown_artifact
    from prefect.events import emit_event
    from prefect.runtime import deployment

    if deployment.id is None:
        return None
    with get_client(sync_client=True) as client:
        dep = client.read_deployment(deployment.id)
        client.update_work_queue(dep.work_queue_id, is_paused=True)
    pool, queue = dep.work_pool_name, dep.work_queue_name
    create_markdown_artifact(
        key=artifact_key(f"dock-{pool}-paused"), description=f"dock {pool} paused",
        markdown=f"**Dock {pool} paused**: its vehicle cannot fly ({why}). Later runs wait in queue "
                 f"`{queue}`. Once the vehicle is fixed: `prefect work-queue resume {queue} --pool {pool}`.")
    emit_event("rephoto.dock.paused", resource={"prefect.resource.id": f"rephoto.dock.{pool}"},
               payload={"why": why, "work_pool": pool, "work_queue": queue})
    print(f"dock {pool}: vehicle cannot fly ({why}); queue {queue} paused")
    return queue


def not_started(task: Any, task_run: Any, state: State) -> bool:
    """Retry a target only when nothing of it flew (``TargetNotStarted``)."""
    from rephoto.patrol import TargetNotStarted

    return isinstance(state.data, TargetNotStarted)


def target_row(rec: Any) -> dict[str, Any]:
    extra = rec.extra or {}
    return {"target": rec.target_id, "status": rec.status, "e_kpa_stage1": _num(rec.e_kpa_stage1),
            "e_kpa_final": _num(rec.e_kpa_final), "change_score": _num(rec.change_score),
            "wall_s": _num(extra.get("wall_s")), "message": rec.message}


def _summary(row: dict[str, Any]) -> str:
    e = row["e_kpa_final"]
    return f"{row['status']}: E_kpa {'n/a' if e is None else f'{e:.2f} px'} ({row['message'] or 'no message'})"


@task(task_run_name="{target_id}", retries=TARGET_RETRIES, retry_delay_seconds=TARGET_RETRY_DELAY_S,
      retry_condition_fn=not_started, cache_policy=NO_CACHE, persist_result=False)
def fly_target(session: Any, target_id: str) -> State:
    rec = session.fly_one(session.target(target_id), retry_ok=True)
    row = target_row(rec)
    create_table_artifact([row], key=f"{artifact_key(session.mission.name)}-{artifact_key(target_id)}",
                          description=f"patrol {session.patrol_id}: target {target_id}")
    if rec.status == "failed":
        return Failed(message=_summary(row), data=row)
    return Completed(name="Skipped" if rec.status == "skipped" else "Completed", message=_summary(row), data=row)


@task(cache_policy=NO_CACHE, persist_result=False)
def land(session: Any) -> dict[str, Any]:
    status = session.close()
    return {"patrol_id": session.patrol_id, "status": status, "archive": str(session.archive.root),
            "flown": list(session.flown)}


@task(retries=2, retry_delay_seconds=2)
def report(archive: str, patrol_id: str, reports: str) -> dict[str, str]:
    from rephoto.patrol import write_report

    page, index = write_report(archive, patrol_id, reports)
    return {"report": str(page), "index": str(index)}


def _num(v: Any) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def table_rows(archive: str, patrol_id: str) -> list[dict[str, Any]]:
    """One row per planned target: target, Stage 1 and final E_kpa, success, change score, status."""
    from rephoto.archive import Archive
    from rephoto.report.csv import summary_rows

    rows = []
    for r in summary_rows(Archive(archive), patrol_id):
        rows.append({"target": r["target_id"], "e_kpa_stage1": _num(r.get("e_kpa_stage1")),
                     "e_kpa_final": _num(r.get("e_kpa_final")), "success": r["status"] == "ok",
                     "change_score": _num(r.get("change_score")), "status": r["status"]})
    return rows


def artifact_key(text: str) -> str:
    return re.sub(r"[^a-z0-9-]+", "-", text.lower()).strip("-")[:60] or "patrol"


@task
def artifacts(archive: str, patrol_id: str, mission: str, report_page: str) -> list[dict[str, Any]]:
    rows = table_rows(archive, patrol_id)
    key = artifact_key(mission)
    create_table_artifact(rows, key=f"{key}-targets", description=f"patrol {patrol_id}: one row per target")
    create_link_artifact(Path(report_page).resolve().as_uri(), link_text=f"report of patrol {patrol_id}",
                         key=f"{key}-report", description=f"HTML report of patrol {patrol_id} (self-contained)")
    return rows
