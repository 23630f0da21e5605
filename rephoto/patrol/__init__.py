"""One patrol of a mission: validate, map if stale, then per target rephotograph -> archive -> change; report.

``run_patrol(mission_path, root=..., resume=...) -> PatrolResult``:

1. **Validate** the mission (``mission.load_mission``: schema, names, files). Nothing flies on an
   invalid mission.
2. **Lock** the drone: one patrol per drone at a time (an ``fcntl`` lock under ``<root>/locks``; the
   kernel drops it when the process dies, so a crash never leaves a stale lock).
3. **Map**: ``sitemap.update_map`` (skipped when fresh).
4. **Vehicle and pre-flight**: the vehicle of the site's World (``rephoto.world``: the simulator
   starts one with the mission's ``sim`` conditions; a real site names ``link.mavlink`` and
   ``link.camera``), or a running one (``vehicle_url``). The camera URL, the HEARTBEAT,
   CAMERA_INFORMATION and one still must answer, and the vehicle must accept the link-loss action,
   else a clear error and nothing takes off. Every motion from here on goes through the mission's
   speed cap and geofence (``flightsafety.guard``).
5. **Targets**, in mission order: fly to the target's calibrated position (clear legs on simulator
   sites), ``rephotograph`` (Stage 1, Stage 2, capture; an MCAP flight log per target), dense flow of
   the final photo -> warped pair -> ``change.detect_changes`` with the target's sensitivity, then one
   atomic ``Archive.save_target``. A failed target is archived as failed and the patrol goes on; a
   battery below the floor, a lost link or a mode the vehicle switched to on its own (a failsafe's RTL, the
   fence, a pilot: the target's reason names it) skips the rest (archived as ``skipped``).
6. **Land**, finish the patrol record, write the HTML/CSV report and the index.

``PatrolSession`` holds these steps (open -> ``fly_one`` per target -> close -> result), so the CLI and
the Prefect flow (one task run per target) fly the same code.

Resume (``resume=PATROL_ID``) re-flies only the targets with no archived entry (or a ``skipped``
one); whatever was archived before the crash stays as it is.
"""

from rephoto.errors import PatrolBusy, PreflightError, TargetNotStarted
from rephoto.patrol.config import PatrolConfig, patrol_config, with_safety
from rephoto.patrol.session import (
    ENV_REPORTS,
    PatrolDeps,
    PatrolResult,
    PatrolSession,
    archive_root,
    reports_root,
    resolve_patrol,
    run_patrol,
    unfinished_patrol,
    write_report,
)
from rephoto.patrol.target import fly_target
from rephoto.patrol.vehicle import Vehicle, drone_key, drone_lock, open_vehicle, running_vehicle

__all__ = [
    "ENV_REPORTS",
    "PatrolBusy",
    "PatrolConfig",
    "PatrolDeps",
    "PatrolResult",
    "PatrolSession",
    "PreflightError",
    "TargetNotStarted",
    "Vehicle",
    "archive_root",
    "drone_key",
    "drone_lock",
    "fly_target",
    "open_vehicle",
    "patrol_config",
    "reports_root",
    "resolve_patrol",
    "run_patrol",
    "running_vehicle",
    "unfinished_patrol",
    "with_safety",
    "write_report",
]
