"""``SimWorld``: the embedded simulator behind the World boundary (``rephoto.world``).

It is the only way the pipeline reaches the simulator. It renders the target photos of ``viewpoint``
and ``sim_pose`` targets, gives the site plan built from the site's meshes, starts a vehicle process
for a survey, a calibration or a patrol, and checks a mission's simulator names. It imports nothing
from stage1 or stage2: the map, the flight and the alignment stay on the pipeline's side.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2

from rephoto import geometry
from rephoto.errors import CameraError, ConfigError, InputFileError
from rephoto.mission import Mission, MissionError, SimConditions, Target, reference_names
from rephoto.world import PlanViewpoint, SitePlan, VehicleEndpoint, VehicleRequest

logger = logging.getLogger(__name__)


def site_plan(site: Any) -> SitePlan:
    """The plan of a simulator ``Site``: its fence box, mesh triangles, viewpoints and home."""
    vps = {n: PlanViewpoint(n, tuple(v.position_ned), float(v.yaw), float(v.gimbal_pitch), v.description)
           for n, v in site.viewpoints.items()}
    return SitePlan(site.name, tuple(site.bounds_min), tuple(site.bounds_max),
                    site.triangles, vps, tuple(site.home_ned), site.indoor)


@dataclass(frozen=True)
class SimWorld:
    """A simulator site with the mission's conditions (``sim``: lighting of the target photos and of the
    patrol, scene changes, wind, speed-up), its targets and the mission's geofence (None: the vehicle
    keeps the site's own box)."""

    site_name: str
    sim: SimConditions = field(default_factory=SimConditions)
    targets: tuple[Target, ...] = ()
    fence: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    kind: str = "sim"

    @classmethod
    def from_mission(cls, mission: Mission) -> SimWorld:
        fence = mission.safety.geofence
        box = None if fence is None else (tuple(fence.min_ned), tuple(fence.max_ned))
        return cls(mission.site.name, mission.sim or SimConditions(), mission.targets, box)

    @classmethod
    def for_site(cls, site_name: str, lighting: str = "noon") -> SimWorld:
        """A simulator site with no mission: its map-time and patrol lighting both ``lighting``."""
        return cls(site_name, SimConditions(target_lighting=lighting, lighting=lighting))

    @property
    def name(self) -> str:
        return self.site_name

    def site(self) -> Any:
        from rephoto.sim.sites import get_site

        return get_site(self.site_name)

    # ---- checks ------------------------------------------------------------------------------

    def check(self, mission_path: Path) -> None:
        """Site, lightings, wind, conditions, scene changes and viewpoints exist (MissionError listing every
        unknown one, each naming its field)."""
        names = reference_names({"site": {"name": self.site_name}, "sim": self.sim.model_dump(),
                                 "targets": [t.model_dump() for t in self.targets]})
        errors = self.check_names(names)
        if errors:
            raise MissionError([f"{mission_path}: {field}: {msg}" for field, msg in errors])

    @staticmethod
    def check_names(names: Mapping[str, str]) -> list[tuple[str, str]]:
        """(field, message) for every name of ``names`` (field -> name, as ``mission.reference_names`` gives
        them) the simulator does not know: the site, both lightings, the wind, the conditions preset, each
        scene change and each viewpoint (the last two only on a known site)."""
        from rephoto.sim.conditions import conditions
        from rephoto.sim.lighting import get_lighting
        from rephoto.sim.scene_changes import apply_changes, parse_change
        from rephoto.sim.sites import get_site
        from rephoto.sim.vehicle import WindConfig

        errors: list[tuple[str, str]] = []

        def check(key: str, fn: Callable[[str], Any]) -> Any:
            """fn(the name at ``key``), or None with the error listed."""
            try:
                return fn(names[key])
            except ConfigError as e:
                errors.append((key, str(e).removeprefix(f"{key}: ")))
                return None

        site = check("site.name", get_site) if "site.name" in names else None
        for key in ("sim.target_lighting", "sim.lighting"):
            if key in names:
                check(key, get_lighting)
        if "sim.wind" in names:
            check("sim.wind", WindConfig.parse)
        if "sim.conditions" in names:
            check("sim.conditions", lambda name: conditions(name, "sim.conditions"))
        applied: list[Any] = []  # the changes so far that apply, in order
        for key in sorted((k for k in names if k.startswith("sim.changes.")), key=lambda k: int(k.split(".")[2])):
            change = check(key, parse_change)
            if change is None or site is None:
                continue
            try:
                apply_changes(site, [*applied, change])
            except ConfigError as e:
                errors.append((key, str(e)))
            else:
                applied.append(change)
        for key, name in names.items():
            if site is not None and key.startswith("targets.") and name not in site.viewpoints:
                errors.append((key, f"unknown viewpoint {name!r}; known: {', '.join(sorted(site.viewpoints))}"))
        return errors

    # ---- the site plan -------------------------------------------------------------------------

    def plan(self) -> SitePlan:
        """The site's plan with every ``sim_pose`` target added as a viewpoint ``target:<id>``."""
        plan = site_plan(self.site())
        extra = {}
        for t in self.targets:
            if t.sim_pose is not None:
                p = t.sim_pose
                name = t.viewpoint_name
                extra[name] = PlanViewpoint(name, (p.x, p.y, p.z), math.radians(p.yaw_deg),
                                            math.radians(p.pitch_deg), t.name)
        return plan.with_viewpoints(extra)

    def map_inputs(self) -> dict[str, Any]:
        plan = self.plan()
        names = dict.fromkeys(t.viewpoint_name for t in self.targets if t.viewpoint_name is not None)
        vps = {n: [list(plan.viewpoints[n].position_ned), plan.viewpoints[n].yaw, plan.viewpoints[n].gimbal_pitch]
               for n in names}
        return {"site": self.site_name, "lighting": self.sim.target_lighting, "viewpoints": vps}

    def conditions(self) -> dict[str, Any]:
        return {"lighting": self.sim.lighting, "changes": list(self.sim.changes),
                "conditions": self.sim.conditions or "site defaults"}

    # ---- target photos -------------------------------------------------------------------------

    def target_photos(self, folder: Path, seed: int = 11) -> dict[str, Path]:
        """Each target's photo: the mission's file, or a still rendered at its viewpoint under
        ``sim.target_lighting`` with no scene changes, cached in ``folder`` by what it shows."""
        out: dict[str, Path] = {}
        todo: list[tuple[Target, geometry.Pose, Path]] = []
        plan = self.plan()
        for t in self.targets:
            if t.photo is not None:
                if not t.photo.is_file():
                    raise InputFileError(f"target {t.id!r}: target photo not found: {t.photo}")
                out[t.id] = t.photo
                continue
            pose = plan.viewpoints[t.viewpoint_name].camera_pose()
            key = _json_hash({"site": self.site_name, "lighting": self.sim.target_lighting,
                              "R": pose.R.round(9).tolist(), "t": pose.t.round(9).tolist(), "seed": seed})
            out[t.id] = path = Path(folder) / f"{t.id}-{key[:10]}.png"
            if not path.is_file():
                todo.append((t, pose, path))
        if todo:
            self._render_stills(todo, seed)
        return out

    def _render_stills(self, todo: list[tuple[Target, geometry.Pose, Path]], seed: int) -> None:
        """Shoot stills with the simulator's camera (renderer, exposure, noise, JPEG) posed by hand."""
        from rephoto.sim.posed_camera import PosedCamera

        camera = PosedCamera(self.site_name, self.sim.target_lighting, seed)
        try:
            for t, pose, path in todo:
                try:
                    rgb, _ = camera.shoot(pose)
                except CameraError as e:
                    raise InputFileError(f"target {t.id!r}: {e}") from e
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.name}.tmp.png")
                cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                tmp.replace(path)
                logger.info("target photo %s: rendered under %s", t.id, self.sim.target_lighting)
        finally:
            camera.close()

    # ---- the vehicle ---------------------------------------------------------------------------

    @contextlib.contextmanager
    def vehicle(self, request: VehicleRequest) -> Iterator[VehicleEndpoint]:
        """Start a simulated vehicle for ``request`` (stopped on exit) and yield where it answers."""
        from rephoto.sim.serve import vehicle_process

        with vehicle_process(self.serve_config(request), timeout_s=request.timeout_s) as (_proc, info):
            yield VehicleEndpoint(info.connect, info.camera or None, info.truth or None, own_process=True)

    def serve_config(self, request: VehicleRequest) -> Any:
        from rephoto.sim.autopilot import AutopilotConfig
        from rephoto.sim.serve import ServeConfig
        from rephoto.sim.vehicle import Fence, VehicleConfig, WindConfig

        sim = self.sim
        now = request.purpose == "patrol"
        speedup = request.speedup if request.speedup is not None else sim.speedup
        return ServeConfig(
            site=self.site_name, lighting=sim.lighting if now else sim.target_lighting,
            changes=tuple(sim.changes) if now else (), wind=WindConfig.parse(sim.wind) if now else WindConfig(),
            conditions=sim.conditions if now else None,
            speedup=speedup, fence=None if self.fence is None else Fence(*self.fence),
            mavlink="udpin:127.0.0.1:0", truth=request.truth, seed=request.seed,
            autopilot=AutopilotConfig(capture_timeout_s=request.capture_timeout_s),
            vehicle=VehicleConfig(gcs_failsafe_timeout_s=request.gcs_failsafe_s), flight_stack=sim.autopilot,
            instance=None)


def truth_recorder(poses: dict[str, Any]) -> Callable[[VehicleEndpoint], Callable[[str, str], None]]:
    """For ``stage1.survey.survey(on_vehicle=...)`` in benchmarks: record each still's true camera pose
    (JSON {"R", "t"}) into ``poses`` by image name, through the vehicle's truth channel."""
    from rephoto.sim.truth import TruthClient, pose_to_json

    def on_vehicle(endpoint: VehicleEndpoint) -> Callable[[str, str], None]:
        truth = TruthClient(endpoint.truth_url)

        def on_still(url: str, name: str) -> None:
            index = int(url.rstrip("/").rsplit("/", 1)[-1].split(".")[0])
            poses[name] = pose_to_json(truth.still_truth(index)[0])

        return on_still

    return on_vehicle


def _json_hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


__all__ = ["SimWorld", "site_plan", "truth_recorder"]
