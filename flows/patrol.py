"""Flow ``patrol``: validate; update the map if stale; fly every target (archive + change); report."""

from __future__ import annotations

from prefect import flow

from flows.tasks import artifacts, fly, map_update, report, validate


@flow(name="patrol", log_prints=True)
def patrol(mission: str, data: str | None = None, reports: str | None = None, resume: str | None = None,
           vehicle: str | None = None) -> dict:
    from rephoto.patrol import reports_root

    m = validate(mission)
    map_update(mission, data)
    run = fly(mission, data, resume, vehicle)
    pages = report(run["archive"], run["patrol_id"], str(reports_root(data, reports)))
    rows = artifacts(run["archive"], run["patrol_id"], m["name"], pages["report"])
    print(f"patrol {run['patrol_id']} {run['status']}: report {pages['report']}")
    return {**run, **pages, "rows": rows}


if __name__ == "__main__":
    import sys

    patrol(sys.argv[1])
