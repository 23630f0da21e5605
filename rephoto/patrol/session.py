"""The whole patrol: its archive and report paths, the targets still to fly (resume), ``PatrolSession``
(open -> ``fly_one`` per target -> close -> result), ``run_patrol`` and the patrol look-ups."""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.archive import Archive, TargetRecord
from rephoto.drone.failsafe import took_over
from rephoto.errors import ConfigError, LinkError, TargetNotStarted
from rephoto.flightsafety import land, take_off
from rephoto.mission import Mission, RealSite, Target, load_mission
from rephoto.patrol.config import PatrolConfig, patrol_config
from rephoto.patrol.target import fly_target
from rephoto.patrol.vehicle import _check_camera_url, _link_alive, _not_ready, drone_key, drone_lock, open_vehicle
from rephoto.rephotograph import RephotoResult
from rephoto.sitemap import SiteMap, SiteMapConfig, data_root
from rephoto.world import world_for

logger = logging.getLogger(__name__)

ENV_REPORTS = "REPHOTO_REPORTS"


@dataclass(frozen=True)
class PatrolResult:
    patrol_id: str
    status: str  # complete | partial
    archive_root: Path
    report: Path | None
    index: Path | None
    rows: list[dict[str, Any]]
    flown: list[str]  # target ids flown in this run (resume: only the missing ones)


@dataclass(frozen=True)
class PatrolDeps:
    """The parts a patrol calls (tests put fakes here): the map, the vehicle, one target's flight."""

    site_map: Callable[[Mission, Path, SiteMapConfig], SiteMap] | None = None
    vehicle: Callable[[Mission, str | None, PatrolConfig], Any] | None = None  # -> context manager of Vehicle
    rephotograph: Callable[..., RephotoResult] | None = None
    localizer: Callable[[SiteMap, str], Any] | None = None
    aligner: Callable[[np.ndarray, np.ndarray], Any] | None = None


def archive_root(root: str | Path | None = None) -> Path:
    return data_root(root) / "archive"


def reports_root(root: str | Path | None = None, reports: str | Path | None = None) -> Path:
    """``reports``, else ``$REPHOTO_REPORTS``, else ``<data root>/reports``."""
    if reports is not None:
        return Path(reports)
    env = os.environ.get(ENV_REPORTS)
    return Path(env) if env else data_root(root) / "reports"


def _todo(archive: Archive, patrol_id: str, mission: Mission) -> list[Target]:
    done = archive.archived_targets(patrol_id)
    keep = []
    for t in mission.targets:
        if t.id in done and archive.load_meta(patrol_id, t.id).get("status") != "skipped":
            continue
        keep.append(t)
    return keep


class PatrolSession:
    """One patrol, step by step, for the CLI (``run_patrol``) and the Prefect flow alike:

    ``PatrolSession.open(...)`` validates, takes the drone's lock, makes the map current, opens the vehicle
    (pre-flight) and takes off; ``fly_one(t)`` flies (or skips) each target of ``todo`` in order and
    archives it at once; ``close()`` lands, stops the vehicle, records the patrol's status and releases the
    lock; ``result()`` writes the report. As a context manager it closes on a clean exit; on an exception
    it lands and lets go, but leaves the patrol ``running`` for a resume.
    """

    def __init__(self, mission: Mission, mission_path: Path, config: PatrolConfig, root: Path, key: str,
                 on_target: Callable[[str, TargetRecord], None] | None = None) -> None:
        self.mission, self.mission_path, self.config, self.root, self.key = mission, mission_path, config, root, key
        self.archive = Archive(archive_root(root))
        self.on_target = on_target
        self.patrol_id: str | None = None
        self.todo: list[Target] = []
        self.flown: list[str] = []  # target ids flown in this run
        self.archived: list[str] = []  # target ids archived in this run (flown, failed or skipped)
        self.status: str | None = None  # complete | partial, once closed
        # why the rest is skipped: battery, link lost, or the vehicle's own mode change (a failsafe, the fence, a
        # pilot: "skipped: the vehicle switched to RTL on its own (GCS Failsafe) at t1")
        self.stop_reason: str | None = None
        self._localized: list[bool] = []  # per target where Stage 1 ran: did it localize?
        self._outer = contextlib.ExitStack()  # the lock and the localizer
        self._inner = contextlib.ExitStack()  # the vehicle, and landing it
        self._closed = False

    # ---- start -----------------------------------------------------------------------------------

    @classmethod
    def open(cls, mission_path: str | Path, *, root: str | Path | None = None, resume: str | None = None,
             vehicle_url: str | None = None, config: PatrolConfig | None = None, deps: PatrolDeps | None = None,
             on_target: Callable[[str, TargetRecord], None] | None = None,
             only: list[str] | None = None, mission: Mission | None = None) -> PatrolSession:
        """Everything up to the take-off; see ``run_patrol`` for the arguments. Raises MissionError,
        PatrolBusy or PreflightError before anything flies (and then holds nothing)."""
        mission = mission or load_mission(mission_path)
        if only:
            mission = mission.model_copy(update={"targets": tuple(mission.target(i) for i in only)})
        config = patrol_config(mission, config)
        if isinstance(mission.site, RealSite) and mission.link.camera and vehicle_url is None:
            _check_camera_url(mission.link.camera, mission.link.timeout_s)  # before the calibration flight too
        session = cls(mission, Path(mission_path), config, data_root(root), drone_key(mission, vehicle_url), on_target)
        try:
            session._start(resume, vehicle_url, deps or PatrolDeps())
        except BaseException:
            session._abort()
            raise
        return session

    def _start(self, resume: str | None, vehicle_url: str | None, deps: PatrolDeps) -> None:
        from rephoto import sitemap
        from rephoto.rephotograph import make_aligner, rephotograph

        mission, config = self.mission, self.config
        self._outer.enter_context(drone_lock(self.root, self.key, config.lock_timeout_s,
                                             note=f"mission {mission.name}"))
        if resume is not None:
            info = self.archive.patrol_info(resume)
            if info.get("mission") != mission.name:
                raise ConfigError(f"patrol {resume!r} belongs to mission {info.get('mission')!r}, not {mission.name!r}")
            self.archive.cleanup()
        self.site_map = (deps.site_map or sitemap.update_map)(mission, self.root, config.sitemap)
        self.localizer = (deps.localizer or (lambda sm, preset: sm.localizer(preset)))(self.site_map,
                                                                                       config.localize_preset)
        self._outer.callback(getattr(self.localizer, "close", lambda: None))
        self.aligner = deps.aligner or make_aligner(config.rephoto)
        self._rephotograph = deps.rephotograph or rephotograph
        self.vehicle = self._inner.enter_context((deps.vehicle or open_vehicle)(mission, vehicle_url, config))
        self.patrol_id = self._begin_record(resume)
        self.todo = _todo(self.archive, self.patrol_id, mission)
        logger.info("patrol %s: %d targets to fly (%s)", self.patrol_id, len(self.todo),
                    ", ".join(t.id for t in self.todo))
        self._inner.callback(land, self.vehicle.drone, config.land_timeout_s)
        if self.todo:
            take_off(self.vehicle.drone, mission, config.takeoff_alt_m, config.transit_timeout_s)

    def _begin_record(self, resume: str | None) -> str:
        """A new patrol in the archive, or the resumed one marked running again."""
        if resume is None:
            meta = {"map_version": self.site_map.version.name, "mission_file": str(self.mission_path.resolve()),
                    "drone": self.key, **world_for(self.mission).conditions()}
            summary = self.site_map.calibration_summary()
            if summary is not None:
                meta["calibration"] = summary
            return self.archive.new_patrol(self.mission.name, site=self.mission.site.name,
                                           targets=[t.id for t in self.mission.targets], meta=meta)
        info = self.archive.patrol_info(resume)
        now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        self.archive.finish_patrol(resume, "running", resumed_utc=[*info.get("resumed_utc", []), now])
        return resume

    # ---- one target ------------------------------------------------------------------------------

    def target(self, target_id: str) -> Target:
        return self.mission.target(target_id)

    def fly_one(self, t: Target, *, retry_ok: bool = False) -> TargetRecord:
        """Fly (or skip) target ``t`` and archive it; never raises for a flight failure (a failed record).

        A transient link error before anything of this target moved raises TargetNotStarted when
        ``retry_ok`` (nothing archived: the caller may try again, e.g. Prefect's bounded retries);
        otherwise it is archived as failed. A target that started is never handed back for a retry."""
        try:
            rec = self._fly_or_skip(t)
        except TargetNotStarted as e:
            if retry_ok:
                raise
            rec = TargetRecord(t.id, name=t.name, status="failed", message=str(e))
            if not _link_alive(self.vehicle.drone):
                self.stop_reason = f"skipped after the link was lost at {t.id}"
        self.record(rec)
        return rec

    def fail(self, t: Target, why: str) -> TargetRecord:
        """Archive ``t`` as failed (a caller gave up on it, e.g. after its retries)."""
        rec = TargetRecord(t.id, name=t.name, status="failed", message=why)
        self.record(rec)
        return rec

    def record(self, rec: TargetRecord) -> None:
        assert self.patrol_id is not None, "record() before open()"
        self.archive.save_target(self.patrol_id, rec)
        self.archived.append(rec.target_id)
        logger.info("patrol %s: %s %s (%s)", self.patrol_id, rec.target_id, rec.status, rec.message)
        if self.on_target is not None:
            self.on_target(self.patrol_id, rec)

    def _fly_or_skip(self, t: Target) -> TargetRecord:
        drone = self.vehicle.drone
        if self.stop_reason is None:
            try:
                self.stop_reason = _not_ready(drone, self.mission.safety.battery_floor_pct)
            except LinkError as e:
                raise TargetNotStarted(f"not started: no telemetry before {t.id} ({e})") from None
        if self.stop_reason is not None:
            return TargetRecord(t.id, name=t.name, status="skipped", message=self.stop_reason)
        assert self.patrol_id is not None
        log_path = (self.archive.patrol_dir(self.patrol_id) / "logs" / f"{t.id}.mcap"
                    if self.config.flight_logs else None)
        try:
            rec = fly_target(self.vehicle, self.site_map, self.localizer, t, self.mission, self.config,
                             self._rephotograph, self.aligner, log_path)
        except TargetNotStarted:
            raise
        except Exception as e:  # one target's failure must not end the patrol
            logger.exception("patrol %s: target %s raised", self.patrol_id, t.id)
            rec = TargetRecord(t.id, name=t.name, status="failed", message=f"{type(e).__name__}: {e}")
        self.flown.append(t.id)
        if rec.extra.get("localized") is not None:
            self._localized.append(bool(rec.extra["localized"]))
        if rec.status == "failed" and not _link_alive(drone):  # whatever its failure said: the rest waits for a resume
            self.stop_reason = f"skipped after the link was lost at {t.id}"
        elif rec.status == "failed" and (mode := took_over(drone)) is not None:  # a failsafe, the fence, a pilot
            self.stop_reason = f"skipped: {mode} at {t.id}"
        return rec

    # ---- finish ----------------------------------------------------------------------------------

    def close(self) -> str:
        """Land, stop the vehicle, record the patrol as complete or partial, release the drone; the status."""
        if self._closed:
            return self.status or "running"
        self._closed = True
        try:
            self._inner.close()  # land, then the vehicle
            self.status = self._finish_record()
        finally:
            self._outer.close()
        return self.status

    def _abort(self) -> None:
        """Land and let go after an error; the patrol stays ``running`` (resume re-flies what is missing)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._inner.close()
        finally:
            self._outer.close()

    def _finish_record(self) -> str:
        assert self.patrol_id is not None
        if self._localized:
            from rephoto import sitemap

            sitemap.record_health(self.mission, self.site_map.version, sum(self._localized) / len(self._localized),
                                  self.root)
        pid, archive = self.patrol_id, self.archive
        done = archive.archived_targets(pid)
        statuses = [archive.load_meta(pid, t.id).get("status") for t in self.mission.targets if t.id in done]
        complete = len(done) >= len(self.mission.targets) and all(s != "skipped" for s in statuses)
        return archive.finish_patrol(pid, "complete" if complete else "partial")["status"]

    def result(self, *, report: bool = True, reports: str | Path | None = None) -> PatrolResult:
        """The patrol's result (after ``close``), with its HTML/CSV report when ``report``."""
        from rephoto.report.csv import summary_rows

        assert self.patrol_id is not None and self._closed, "result() before close()"
        report_path = index_path = None
        if report:
            report_path, index_path = write_report(self.archive.root, self.patrol_id, reports_root(self.root, reports))
        status = self.status or self.archive.patrol_info(self.patrol_id).get("status", "running")
        return PatrolResult(self.patrol_id, status, self.archive.root, report_path, index_path,
                            summary_rows(self.archive, self.patrol_id), list(self.flown))

    def __enter__(self) -> PatrolSession:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abort()


def run_patrol(
    mission_path: str | Path,
    *,
    root: str | Path | None = None,
    reports: str | Path | None = None,
    resume: str | None = None,
    vehicle_url: str | None = None,
    config: PatrolConfig | None = None,
    deps: PatrolDeps | None = None,
    report: bool = True,
    on_target: Callable[[str, TargetRecord], None] | None = None,
    only: list[str] | None = None,
    mission: Mission | None = None,
) -> PatrolResult:
    """Run (or resume) a patrol of the mission at ``mission_path``; see the module doc.

    ``root``: data folder (maps, archive, locks; default ``$REPHOTO_DATA`` or ``data/``);
    ``reports``: where the HTML/CSV go; ``vehicle_url``: fly a running vehicle instead of starting the
    mission's own simulator; ``only``: fly just these target ids (``rephoto fly``); ``mission``: the
    mission at ``mission_path`` already loaded (``load_mission``), so that it is read once. Raises
    MissionError, PatrolBusy or PreflightError before anything flies.
    """
    with PatrolSession.open(mission_path, root=root, resume=resume, vehicle_url=vehicle_url, config=config,
                            deps=deps, on_target=on_target, only=only, mission=mission) as session:
        for t in session.todo:
            session.fly_one(t)
    return session.result(report=report, reports=reports)


def write_report(archive_dir: str | Path, patrol_id: str, out_dir: str | Path) -> tuple[Path, Path]:
    """The patrol's HTML + CSV report and the index across patrols: (report.html, index.html)."""
    from rephoto.report.html import build_index, build_report

    page = build_report(archive_dir, patrol_id, out_dir)
    return page, build_index(archive_dir, out_dir)


def resolve_patrol(root: str | Path | None, patrol_id: str) -> str:
    """``latest`` -> the newest patrol id of the archive; other ids are checked."""
    archive = Archive(archive_root(root))
    pids = archive.patrols()
    if patrol_id == "latest":
        if not pids:
            raise ConfigError(f"no patrols in {archive.root}")
        return pids[-1]
    if patrol_id not in pids:
        raise ConfigError(f"no patrol {patrol_id!r} in {archive.root}; latest: {', '.join(pids[-3:]) or '(none)'}")
    return patrol_id


def unfinished_patrol(root: str | Path | None, mission_name: str) -> str | None:
    """The newest patrol of ``mission_name`` that never finished (a crash left it ``running``), or None.

    What an automatic resume picks up: in an archive that several docks share, the newest patrol of the
    archive may be another mission's, and a patrol that ended (complete, partial) has nothing to resume."""
    archive = Archive(archive_root(root))
    for pid in reversed(archive.patrols()):
        info = archive.patrol_info(pid)
        if info.get("mission") == mission_name:
            return pid if info.get("status") == "running" else None
    return None
