"""The library stages as Prefect tasks. Retries only where a step is idempotent.

- ``validate``: pure, retried.
- ``map_update``: cached by its inputs (a fresh map is kept; a failed build never replaces the good one),
  but it flies (the survey, the calibration flight on a real drone): never retried. Nothing that flies is
  retried blindly; run the flow again once the cause is known.
- ``fly``: takes off and flies; never retried (a retry could double-fly). A crashed run is resumed with
  the ``resume`` parameter, which re-flies only the targets not yet archived.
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


@task
def fly(mission: str, data: str | None = None, resume: str | None = None, vehicle: str | None = None) -> dict:
    from rephoto.patrol import resolve_patrol, run_patrol

    resume_id = resolve_patrol(data, resume) if resume else None
    res = run_patrol(mission, root=data, resume=resume_id, vehicle_url=vehicle, report=False)
    return {"patrol_id": res.patrol_id, "status": res.status, "archive": str(res.archive_root), "flown": res.flown}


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
