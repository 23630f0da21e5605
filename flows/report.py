"""Flow ``report``: rebuild a patrol's HTML/CSV report and the index from the archive; artifacts."""

from __future__ import annotations

from prefect import flow

from flows.tasks import artifacts
from flows.tasks import report as report_task


@flow(name="report", log_prints=True)
def report(patrol_id: str = "latest", data: str | None = None, reports: str | None = None) -> dict:
    from rephoto.archive import Archive
    from rephoto.patrol import archive_root, reports_root, resolve_patrol

    pid = resolve_patrol(data, patrol_id)
    archive = str(archive_root(data))
    pages = report_task(archive, pid, str(reports_root(data, reports)))
    mission = Archive(archive).patrol_info(pid).get("mission", "patrol")
    rows = artifacts(archive, pid, mission, pages["report"])
    print(f"report of {pid}: {pages['report']}")
    return {"patrol_id": pid, **pages, "rows": rows}


if __name__ == "__main__":
    report()
