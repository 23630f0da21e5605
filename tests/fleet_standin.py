"""A stand-in patrol for the fleet tests, named by ``$REPHOTO_PATROL_DEPS=fleet_standin:deps``.

The flows, the workers, the archive, the drone lock and resume are real; the map, the localizer, the
aligner and the flight are test_patrol's fakes, each target taking ``$REPHOTO_STANDIN_TARGET_S``. The
vehicle is a fake drone, or, for a patrol given a vehicle URL, the real connection (so a dead vehicle is
really dead). A test can have patrols meet before their first target (``_meet``). Every target flown
is a JSON line in ``$REPHOTO_STANDIN_LOG``: mission, flow run, process, start and end, from which the
tests count double bookings.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import test_patrol as tp

from rephoto.patrol import PatrolDeps, open_vehicle


def _log(entry: dict) -> None:
    with open(os.environ["REPHOTO_STANDIN_LOG"], "a") as f:  # one short line per write: appends stay whole
        f.write(json.dumps(entry) + "\n")


def _meet(run_id: str, timeout_s: float = 90.0) -> None:
    """While ``<dir>/meet/expect`` holds N, wait (bounded) until N flow runs have checked in here: the test
    of docks flying at once then needs no luck with start times."""
    meet = Path(os.environ["REPHOTO_STANDIN_DIR"]) / "meet"
    expect = meet / "expect"
    if not expect.is_file():
        return
    (meet / run_id).touch()
    deadline = time.monotonic() + timeout_s
    while len(list(meet.glob("*-*"))) < int(expect.read_text()) and time.monotonic() < deadline:
        time.sleep(0.2)


def _timed(fly):
    def timed(drone, source, loc, cal, target, *a, **kw):
        from prefect.runtime import flow_run

        _meet(str(flow_run.id))
        t0 = time.time()
        time.sleep(float(os.environ.get("REPHOTO_STANDIN_TARGET_S", "1")))
        res = fly(drone, source, loc, cal, target, *a, **kw)
        _log({"mission": Path(flow_run.parameters["mission"]).stem, "flow_run": str(flow_run.id),
              "pid": os.getpid(), "target": target.id, "t0": t0, "t1": time.time()})
        return res

    return timed


def deps() -> PatrolDeps:
    tmp = Path(os.environ["REPHOTO_STANDIN_DIR"]) / str(os.getpid())  # this process's own photos
    tmp.mkdir(parents=True, exist_ok=True)
    fake = tp.deps_for(tmp, tp.FakeDrone(), [], [])
    fake_vehicle = fake.vehicle

    def vehicle(mission, url, config):
        return open_vehicle(mission, url, config) if url else fake_vehicle(mission, url, config)

    return PatrolDeps(site_map=fake.site_map, vehicle=vehicle, rephotograph=_timed(fake.rephotograph),
                      localizer=fake.localizer, aligner=fake.aligner)
