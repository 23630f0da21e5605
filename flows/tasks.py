"""The library stages as Prefect tasks. Retries only where a step is idempotent.

- ``validate``: pure, retried.
- ``map_update``: cached by its inputs (a fresh map is kept; a failed build never replaces the good one),
  but it flies (the survey, the calibration flight on a real drone): never retried. Nothing that flies is
  retried blindly; run the flow again once the cause is known.
- ``fly``: opens the patrol (drone lock, map, vehicle, pre-flight) and takes off; never retried (it flies).
  A crashed run is resumed with the ``resume`` parameter, which re-flies only the targets not yet archived.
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
TARGET_RETRY_DELAY_S = 2.0
patrol_deps: Any = None  # a rephoto.patrol.PatrolDeps for the patrol's parts (tests put fakes here); None: real


@task(retries=2, retry_delay_seconds=2)
def validate(mission: str) -> dict[str, Any]:
    from rephoto.mission import load_mission

    m = load_mission(mission)
    return {"name": m.name, "site": m.site.name, "targets": [t.id for t in m.targets]}


@task
def map_update(mission: str, data: str | None = None, force: bool = False) -> str:
    from rephoto.mission import load_mission
    from rephoto.sitemap import update_map

    return str(update_map(load_mission(mission), data, force=force).version)


@task(cache_policy=NO_CACHE, persist_result=False)
def fly(mission: str, data: str | None = None, resume: str | None = None, vehicle: str | None = None) -> Any:
    """The open PatrolSession, airborne (close it with ``land``)."""
    from rephoto.patrol import PatrolSession, resolve_patrol

    resume_id = resolve_patrol(data, resume) if resume else None
    return PatrolSession.open(mission, root=data, resume=resume_id, vehicle_url=vehicle, deps=patrol_deps)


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
