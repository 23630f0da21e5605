"""Flow ``patrol``: validate; update the map if stale; take off; one task run per target; land; report.

A vehicle that cannot fly (no link, pre-flight refused) pauses the run's work queue: on a fleet, the
dock's later runs wait there for a person instead of each failing."""

from __future__ import annotations

from prefect import flow

from flows.tasks import artifacts, fly, fly_target, land, map_update, pause_dock, report, validate


@flow(name="patrol", log_prints=True)
def patrol(mission: str, data: str | None = None, reports: str | None = None, resume: str | None = None,
           vehicle: str | None = None) -> dict:
    from rephoto.patrol import reports_root

    m = validate(mission)
    map_update(mission, data)
    session = _take_off(mission, data, resume, vehicle)
    with session:  # an error lands the drone and leaves the patrol resumable
        for t in session.todo:
            state = fly_target(session, t.id, return_state=True)
            if t.id not in session.archived:  # it raised, retries spent: archived as failed, the others go on
                session.fail(t, f"gave up: {state.message}")
        run = land(session)
    pages = report(run["archive"], run["patrol_id"], str(reports_root(data, reports)))
    rows = artifacts(run["archive"], run["patrol_id"], m["name"], pages["report"])
    print(f"patrol {run['patrol_id']} {run['status']}: report {pages['report']}")
    return {**run, **pages, "rows": rows}


def _take_off(mission: str, data: str | None, resume: str | None, vehicle: str | None):
    """The airborne session; a vehicle that cannot fly pauses its dock (and the run fails)."""
    from rephoto.errors import LinkError
    from rephoto.patrol import PreflightError

    try:
        return fly(mission, data, resume, vehicle)
    except (LinkError, PreflightError) as e:
        pause_dock(str(e).splitlines()[0])
        raise


if __name__ == "__main__":
    import sys

    patrol(sys.argv[1])
