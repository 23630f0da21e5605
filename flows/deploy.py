"""A fleet's pools, deployments and automations on a running Prefect server (`make serve-fleet`).

Per dock: a **process work pool** named after the dock, concurrency 1 (its worker runs with ``--limit 1``
too), so a dock flies one run at a time; its patrols (``patrol/<dock>-<mission>``) and map updates
(``update_map/<dock>-<mission>-map``) queue there on their cron schedules, with the dock's vehicle URL.

Automations (re-created on every deploy, named ``rephoto <fleet> …``):
- **zombie**: a flow run of the fleet that sends no heartbeat for ZOMBIE_AFTER_S (its process died with
  its dock computer, or was SIGKILLed) is marked Crashed (Prefect's documented zombie detection);
- **resume**, one per patrol deployment: a Crashed run of that patrol runs the deployment again with
  ``resume=latest``, so only the targets without an archive entry fly (``flows.tasks.resume_id_of``
  bounds how often one patrol is resumed).
"""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path
from typing import Any
from uuid import UUID

ZOMBIE_AFTER_S = 50  # > the 30 s heartbeat with margin for a loaded machine
PATROL_ENTRY = "flows/patrol.py:patrol"
MAP_ENTRY = "flows/update_map.py:update_map"


def patrol_name(dock: str, mission: str) -> str:
    return f"{dock}-{mission}"


def _ensure_pool(client: Any, name: str) -> None:
    """A process work pool ``name`` with concurrency 1 (created, or reset when it exists)."""
    from prefect.client.schemas.actions import WorkPoolCreate, WorkPoolUpdate
    from prefect.exceptions import ObjectAlreadyExists
    from prefect.workers.process import ProcessWorker

    template = ProcessWorker.get_default_base_job_template()
    try:
        client.create_work_pool(WorkPoolCreate(name=name, type="process", base_job_template=template,
                                               concurrency_limit=1))
    except ObjectAlreadyExists:
        client.update_work_pool(name, WorkPoolUpdate(concurrency_limit=1, is_paused=False))


def _deploy(repo: Path, entry: str, name: str, pool: str, params: dict[str, Any], cron: str | None,
            tags: list[str]) -> UUID:
    from prefect import flow

    f = flow.from_source(source=str(repo), entrypoint=entry)
    dep = f.to_deployment(name=name, parameters=params, cron=cron, tags=tags, work_pool_name=pool,
                          concurrency_limit=1, description=f"{entry.rsplit(':', 1)[1]} on dock {pool}")
    return dep.apply(work_pool_name=pool)


def _replace_automation(client: Any, automation: Any) -> UUID:
    for old in client.read_automations_by_name(automation.name):
        client.delete_automation(old.id)
    return client.create_automation(automation)


def _zombie_automation(fleet: str, deployment_ids: list[UUID]) -> Any:
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import AutomationCore, EventTrigger, Posture

    return AutomationCore(
        name=f"rephoto {fleet} zombie", description="a fleet flow run that stopped sending heartbeats is Crashed",
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={"prefect.flow-run.heartbeat", "prefect.flow-run.Completed", "prefect.flow-run.Failed",
                    "prefect.flow-run.Cancelled", "prefect.flow-run.Crashed"},
            match={"prefect.resource.id": ["prefect.flow-run.*"]},
            match_related={"prefect.resource.id": [f"prefect.deployment.{i}" for i in deployment_ids]},
            for_each={"prefect.resource.id"}, posture=Posture.Proactive, threshold=1,
            within=timedelta(seconds=ZOMBIE_AFTER_S)),
        actions=[ChangeFlowRunState(state=StateType.CRASHED,
                                    message=f"no heartbeat for {ZOMBIE_AFTER_S} s: the run's process is gone")])


def _resume_automation(fleet: str, name: str, deployment_id: UUID, params: dict[str, Any]) -> Any:
    from prefect.events.actions import RunDeployment
    from prefect.events.schemas.automations import AutomationCore, EventTrigger, Posture

    return AutomationCore(
        name=f"rephoto {fleet} resume {name}", description="a crashed patrol resumes: only unarchived targets fly",
        trigger=EventTrigger(
            expect={"prefect.flow-run.Crashed"}, match={"prefect.resource.id": "prefect.flow-run.*"},
            match_related={"prefect.resource.id": f"prefect.deployment.{deployment_id}"},
            posture=Posture.Reactive, threshold=1, within=timedelta(0)),
        actions=[RunDeployment(source="selected", deployment_id=deployment_id,
                               parameters={**params, "resume": "latest"})])


def deploy_fleet(fleet: Any, repo: Path) -> list[str]:
    """Pools, deployments and automations of ``fleet`` (a ``rephoto.fleet.LoadedFleet``); returns the names
    of the patrol deployments."""
    from prefect import get_client

    patrols: dict[str, tuple[UUID, dict[str, Any]]] = {}
    every: list[UUID] = []
    with get_client(sync_client=True) as client:
        for dock in fleet.fleet.docks:
            _ensure_pool(client, dock.id)
            tags = [f"fleet:{fleet.name}", f"dock:{dock.id}"]
            for i, p in enumerate(dock.patrols):
                mission = fleet.missions[(dock.id, i)]
                params = {"mission": str(fleet.mission_path(dock, i)), "vehicle": dock.vehicle_url}
                name = patrol_name(dock.id, mission.name)
                pid = _deploy(repo, PATROL_ENTRY, name, dock.id, params, p.cron, [*tags, "patrol"])
                mid = _deploy(repo, MAP_ENTRY, f"{name}-map", dock.id, {"mission": params["mission"]}, p.map_cron,
                              [*tags, "map"])
                patrols[name] = (pid, params)
                every += [pid, mid]
        _replace_automation(client, _zombie_automation(fleet.name, every))
        for name, (dep_id, params) in patrols.items():
            _replace_automation(client, _resume_automation(fleet.name, name, dep_id, params))
    return list(patrols)
