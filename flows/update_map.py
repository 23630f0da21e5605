"""Flow ``update_map``: make a mission's patrol map current (survey, SfM, calibration, targets)."""

from __future__ import annotations

from prefect import flow

from flows.tasks import map_update, validate


@flow(name="update_map", log_prints=True)
def update_map(mission: str, data: str | None = None, force: bool = False) -> str:
    validate(mission)
    version = map_update(mission, data, force)
    print(f"map: {version}")
    return version


if __name__ == "__main__":
    import sys

    update_map(sys.argv[1])
