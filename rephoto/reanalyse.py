"""Reanalysis of an archived patrol with new settings: alignment, E_kpa, change detection, report.

``plan(data, patrol_id, settings)`` checks everything before any work starts (the patrol, the settings,
each target's θ and change sensitivity) and returns a ``Plan``: one ``TargetJob`` per archived target.
``reanalyse_target(archive_root, patrol_id, job, settings)`` is the unit of work, pure and
deterministic: it reads the archived target and current photos, aligns them with ``settings.method``
(``rephotograph.make_aligner``), measures E_kpa, and runs the patrol's own analysis
(``change.align_and_compare``) with the chosen change model and sensitivity; status is ``ok`` when the
new E_kpa is below θ. Targets without photos (skipped, failed before a photo) come back as they were.
``finish(plan, records, reports)`` writes every record as one named reanalysis under the patrol
(``Archive.save_reanalysis``: whole or not at all; the patrol's entries as flown are never touched)
and its HTML/CSV report (``report.html.build_report``).

Three ways to run the jobs, with identical results: ``run(plan)`` serially, ``run(plan, scheduler=...)``
or ``run(plan, dask=True)`` on Dask through ``distributed`` (a ``LocalCluster`` of processes by
default, else the scheduler at an address, checked to answer first: ``check_scheduler``), and the
Prefect flow ``flows/reanalyse.py`` (one task per target on ``prefect_dask.DaskTaskRunner``).
"""

from __future__ import annotations

import functools
import logging
import math
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from rephoto.archive import Archive, TargetRecord
from rephoto.change import CHANGE_PRESETS, align_and_compare
from rephoto.errors import ConfigError, RephotoError, SchedulerUnreachable, check_fields
from rephoto.rephotograph import RephotoConfig, make_aligner

log = logging.getLogger(__name__)

SCHEDULER_TIMEOUT_S = 3.0  # a given scheduler must accept a connection within this
DEFAULT_SENSITIVITY = 0.5  # the mission schema's default, for a patrol whose mission file is gone


@dataclass(frozen=True, kw_only=True)
class ReanalyseSettings:
    """What a reanalysis changes. None: each target's own value from the patrol."""

    method: str = "dis"  # alignment, as RephotoConfig.method: kadfp | dis | sift
    checkpoint: str | None = None  # kadfp weights (None: the shipped ones)
    theta_px: float | None = None  # E_kpa threshold (None: the target's θ when it flew)
    change_sensitivity: float | None = None  # 0..1 (None: the target's mission setting)
    change_model: str = "default"  # a change.CHANGE_PRESETS name
    name: str | None = None  # of the reanalysis (None: from the settings)

    def __post_init__(self) -> None:
        RephotoConfig(method=self.method, checkpoint=self.checkpoint)  # names RephotoConfig.method when unknown
        check_fields(self, {
            "theta_px": self.theta_px is None or (math.isfinite(self.theta_px) and 0 < self.theta_px <= 100),
            "change_sensitivity": self.change_sensitivity is None or 0 <= self.change_sensitivity <= 1,
        })
        if self.change_model not in CHANGE_PRESETS:
            raise ConfigError(f"ReanalyseSettings.change_model: unknown {self.change_model!r} "
                              f"({'|'.join(CHANGE_PRESETS)})")

    @property
    def label(self) -> str:
        """The reanalysis's name: ``name``, else e.g. ``sift-theta4-spatrol-default``."""
        if self.name is not None:
            return self.name
        theta = "patrol" if self.theta_px is None else f"{self.theta_px:g}"
        sens = "mission" if self.change_sensitivity is None else f"{self.change_sensitivity:g}"
        return f"{self.method}-theta{theta}-s{sens}-{self.change_model}"

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "checkpoint": self.checkpoint, "theta_px": self.theta_px,
                "change_sensitivity": self.change_sensitivity, "change_model": self.change_model, "name": self.label}


@dataclass(frozen=True)
class TargetJob:
    """One target's reanalysis, its values resolved (plain data: it travels to Dask workers)."""

    target_id: str
    theta_px: float
    sensitivity: float


@dataclass(frozen=True)
class Plan:
    archive_root: Path
    patrol_id: str
    settings: ReanalyseSettings
    jobs: tuple[TargetJob, ...]

    @property
    def name(self) -> str:
        return self.settings.label


@dataclass(frozen=True)
class ReanalysisResult:
    patrol_id: str
    name: str
    folder: Path  # the reanalysis (an archive root)
    report: Path | None
    records: list[TargetRecord] = field(repr=False)
    wall_s: float = math.nan


# ---- before anything starts --------------------------------------------------------------------


def check_scheduler(address: str, timeout_s: float = SCHEDULER_TIMEOUT_S) -> str:
    """``address`` (``tcp://HOST:PORT`` or ``HOST:PORT``) must accept a TCP connection within
    ``timeout_s``; returns it as ``tcp://HOST:PORT``. SchedulerUnreachable otherwise."""
    url = address if "://" in address else f"tcp://{address}"
    host, port = _host_port(url)
    if host is None or port is None:
        raise ConfigError(f"reanalyse: scheduler {address!r} is not tcp://HOST:PORT")
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as e:
        raise SchedulerUnreachable(f"reanalyse: no Dask scheduler answers at {url} within {timeout_s:g} s "
                                   f"({e.strerror or e}); nothing started") from None
    return url


def _host_port(url: str) -> tuple[str | None, int | None]:
    try:
        parts = urlsplit(url)
        return (parts.hostname, parts.port) if parts.scheme == "tcp" else (None, None)
    except ValueError:  # a port that is no number
        return None, None


def plan(data: str | Path | None, patrol_id: str, settings: ReanalyseSettings) -> Plan:
    """The jobs of a reanalysis of patrol ``patrol_id`` (or ``latest``) of the archive under ``data``
    (the data folder, as ``rephoto patrol``'s). ConfigError for an unknown patrol or one with no
    archived target."""
    from rephoto.patrol import archive_root, resolve_patrol

    pid = resolve_patrol(data, patrol_id)
    archive = Archive(archive_root(data))
    info = archive.patrol_info(pid)
    order = [t for t in dict.fromkeys([*info.get("targets", []), *sorted(archive.archived_targets(pid))])
             if t in archive.archived_targets(pid)]
    if not order:
        raise ConfigError(f"reanalyse: patrol {pid!r} has no archived target")
    _aligner(settings.method, settings.checkpoint)  # a bad checkpoint fails here, before any work
    sens = _mission_sensitivities(info.get("mission_file"))
    jobs = tuple(TargetJob(t, _theta(settings, archive.load_meta(pid, t)), _sensitivity(settings, sens, t))
                 for t in order)
    return Plan(archive.root, pid, settings, jobs)


def _theta(settings: ReanalyseSettings, meta: dict[str, Any]) -> float:
    from rephoto.stage2.interleaved import InterleavedConfig

    flown = (meta.get("extra") or {}).get("theta_px")
    return float(settings.theta_px or flown or InterleavedConfig().theta)


def _sensitivity(settings: ReanalyseSettings, mission: dict[str, float], target_id: str) -> float:
    if settings.change_sensitivity is not None:
        return float(settings.change_sensitivity)
    return mission.get(target_id, DEFAULT_SENSITIVITY)


def _mission_sensitivities(path: str | None) -> dict[str, float]:
    """Each target's change sensitivity from the patrol's mission file; {} when it cannot be read."""
    if not path:
        return {}
    from rephoto.mission import load_mission

    try:
        return {t.id: float(t.change_sensitivity) for t in load_mission(path).targets}
    except (RephotoError, OSError) as e:
        log.warning("reanalyse: mission %s unreadable (%s): change sensitivity %g", path, e, DEFAULT_SENSITIVITY)
        return {}


# ---- one target: the unit of work ----------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _aligner(method: str, checkpoint: str | None) -> Any:
    """One aligner per method and process (its target-feature cache is keyed by the pixels)."""
    return make_aligner(RephotoConfig(method=method, checkpoint=checkpoint))


def reanalyse_target(archive_root: str | Path, patrol_id: str, job: TargetJob,
                     settings: ReanalyseSettings) -> TargetRecord:
    """The archived target ``job.target_id`` analysed anew; reads the archive, writes nothing."""
    rec = Archive(archive_root).load_target(patrol_id, job.target_id)
    return analyse_record(rec, job, settings, _aligner(settings.method, settings.checkpoint))


def analyse_record(rec: TargetRecord, job: TargetJob, settings: ReanalyseSettings, aligner: Any) -> TargetRecord:
    """``rec`` with its alignment, E_kpa, change and status redone; as it was when it has no photos."""
    note = {**settings.to_dict(), "theta_px": job.theta_px, "change_sensitivity": job.sensitivity,
            "e_kpa_flight": rec.e_kpa_final, "status_flight": rec.status, "message_flight": rec.message}
    if rec.target_rgb is None or rec.current_rgb is None:
        return replace(rec, extra={**rec.extra, "reanalysis": {**note, "analysed": False}})
    a = align_and_compare(rec.target_rgb, rec.current_rgb, aligner, CHANGE_PRESETS[settings.change_model],
                          job.sensitivity, rec.target_id)
    e, ch = a.get("e_kpa", math.nan), a.get("change")
    ok = math.isfinite(e) and e < job.theta_px
    how = f"{e:.2f} px {'<' if ok else '≥'} θ {job.theta_px:g} px" if math.isfinite(e) else "no key flow"
    history = [*rec.e_kpa_history, {"stage": "reanalysis", "iteration": len(rec.e_kpa_history),
                                    "e_kpa": e if math.isfinite(e) else None, "decision": settings.method}]
    return replace(
        rec, status="ok" if ok else "failed", message=f"reanalysed with {settings.method}: E_kpa {how}",
        aligned_rgb=a.get("aligned"), valid_mask=a.get("valid"), flow=a.get("flow"), keyflow=a.get("keyflow"),
        e_kpa_history=history, e_kpa_final=e,
        change_mask=None if ch is None else ch.mask, change_score_map=None if ch is None else ch.score_map,
        change_score=None if ch is None else ch.score, regions=[] if ch is None else [r.to_dict() for r in ch.regions],
        extra={**rec.extra, "theta_px": job.theta_px, "reanalysis": {**note, "analysed": True}},
    )


# ---- running the jobs --------------------------------------------------------------------------


def local_cluster_kwargs(n_workers: int = 2) -> dict[str, Any]:
    """The default cluster: worker processes (at most 2: a 2-core machine), one thread each, no dashboard."""
    if n_workers < 1:
        raise ConfigError(f"reanalyse: workers must be >= 1, got {n_workers}")
    return {"n_workers": n_workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None}


def run(plan: Plan, *, scheduler: str | None = None, dask: bool = False, n_workers: int = 2,
        on_done: Callable[[int, TargetRecord], None] | None = None) -> list[TargetRecord]:
    """Every job of ``plan``, in plan order: serially, or on Dask when ``dask`` or a ``scheduler``
    address is given. ``on_done(i, record)`` as each one finishes (progress)."""
    records = _serial(plan) if scheduler is None and not dask else _on_dask(plan, scheduler, n_workers)
    done = []
    for i, rec in enumerate(records):
        done.append(rec)
        if on_done is not None:
            on_done(i, rec)
    order = [j.target_id for j in plan.jobs]
    return sorted(done, key=lambda r: order.index(r.target_id))


def _serial(plan: Plan) -> Iterator[TargetRecord]:
    for job in plan.jobs:
        yield reanalyse_target(plan.archive_root, plan.patrol_id, job, plan.settings)


def _on_dask(plan: Plan, scheduler: str | None, n_workers: int) -> Iterator[TargetRecord]:
    """The jobs on a Dask cluster (``distributed``), yielded as they finish."""
    import contextlib

    from distributed import Client, LocalCluster, as_completed

    with contextlib.ExitStack() as stack:
        if scheduler is not None:
            client = stack.enter_context(Client(check_scheduler(scheduler), timeout="10s"))
        else:
            cluster = stack.enter_context(LocalCluster(**local_cluster_kwargs(min(n_workers, len(plan.jobs)))))
            client = stack.enter_context(Client(cluster))
        futures = [client.submit(reanalyse_target, str(plan.archive_root), plan.patrol_id, job, plan.settings,
                                 key=f"reanalyse-{plan.patrol_id}-{job.target_id}", pure=False) for job in plan.jobs]
        for fut in as_completed(futures):
            yield fut.result()


# ---- writing -----------------------------------------------------------------------------------


def finish(plan: Plan, records: Iterable[TargetRecord], reports: str | Path | None, *,
           wall_s: float = math.nan) -> ReanalysisResult:
    """Write the reanalysis whole (``Archive.save_reanalysis``) and its report under
    ``<reports>/reanalyses/<name>/<patrol_id>/`` (None: no report)."""
    from rephoto.report.html import build_report

    records = list(records)
    assert [r.target_id for r in records] == [j.target_id for j in plan.jobs], "records out of plan order"
    meta = {**plan.settings.to_dict(), "source": f"patrols/{plan.patrol_id}", "wall_s": wall_s,
            "reanalysed_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "jobs": [vars(j) for j in plan.jobs]}
    folder = Archive(plan.archive_root).save_reanalysis(plan.patrol_id, plan.name, records, meta)
    page = None
    if reports is not None:
        page = build_report(folder, plan.patrol_id, Path(reports) / "reanalyses" / plan.name)
    return ReanalysisResult(plan.patrol_id, plan.name, folder, page, records, wall_s)


def reanalyse(data: str | Path | None, patrol_id: str, settings: ReanalyseSettings, *,
              reports: str | Path | None = None, scheduler: str | None = None, dask: bool = False,
              n_workers: int = 2, on_done: Callable[[int, TargetRecord], None] | None = None) -> ReanalysisResult:
    """Plan, run and write a reanalysis (see the module doc); everything is checked before work starts."""
    if scheduler is not None:
        check_scheduler(scheduler)
    p = plan(data, patrol_id, settings)
    t0 = time.monotonic()
    records = run(p, scheduler=scheduler, dask=dask, n_workers=n_workers, on_done=on_done)
    return finish(p, records, reports, wall_s=time.monotonic() - t0)


__all__ = [
    "Plan", "ReanalyseSettings", "ReanalysisResult", "SchedulerUnreachable", "TargetJob", "analyse_record",
    "check_scheduler", "finish", "local_cluster_kwargs", "plan", "reanalyse", "reanalyse_target", "run",
]
