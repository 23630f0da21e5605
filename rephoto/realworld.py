"""``RealWorld``: a real site behind the World boundary (``rephoto.world``).

A real site is what its user brings: a map folder built from their photos (``rephoto map build``),
the earlier target photos as files, a vehicle on ``link.mavlink`` and, optionally, a camera on
``link.camera``. There is no site model, so nothing is planned from meshes: transit flies straight
legs inside the mission's geofence, which a real mission must give.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rephoto.errors import InputFileError
from rephoto.mission import Mission, MissionError, RealSite
from rephoto.stage1 import mapstore
from rephoto.stage1.features import read_image_rgb
from rephoto.world import VehicleEndpoint, VehicleRequest

# what a published map version holds; a folder without them is half-built
MAP_PARTS = ("manifest.json", "index.npz", "sparse")


@dataclass(frozen=True)
class RealWorld:
    mission: Mission
    kind: str = "real"

    @classmethod
    def from_mission(cls, mission: Mission) -> RealWorld:
        return cls(mission)

    @property
    def site(self) -> RealSite:
        assert isinstance(self.mission.site, RealSite)
        return self.mission.site

    @property
    def name(self) -> str:
        return self.site.name

    def check(self, mission_path: Path) -> None:
        """A whole map folder and readable target photos (MissionError naming the field); the geofence a
        real site needs is the schema's rule (``mission.Mission``)."""
        check_map_folder(self.site.map_dir, f"{mission_path}: site.map_dir")
        for i, t in enumerate(self.mission.targets):
            try:
                read_image_rgb(t.photo)
            except InputFileError as e:
                raise MissionError(f"{mission_path}: targets.{i}.photo: {e}") from None

    def target_photos(self, folder: Path) -> dict[str, Path]:
        out = {}
        for t in self.mission.targets:
            if t.photo is None or not t.photo.is_file():
                raise InputFileError(f"target {t.id!r}: target photo not found: {t.photo}")
            out[t.id] = t.photo
        return out

    def plan(self) -> None:
        return None

    def vehicle(self, request: VehicleRequest) -> AbstractContextManager[VehicleEndpoint]:
        return nullcontext(VehicleEndpoint(self.mission.link.mavlink, self.mission.link.camera))  # not ours to start

    def map_inputs(self) -> dict[str, Any]:
        return {"site": "real", "map_dir": str(self.site.map_dir)}

    def conditions(self) -> dict[str, Any]:
        return {"lighting": None, "changes": [], "conditions": "real"}


def check_map_folder(map_dir: Path, where: str) -> Path:
    """The map's current version folder; MissionError when the folder is missing, empty or half-built."""
    if not Path(map_dir).is_dir():
        raise MissionError(f"{where}: map folder not found: {map_dir}")
    try:
        version = mapstore.resolve(Path(map_dir))
    except InputFileError as e:
        raise MissionError(f"{where}: not a map ({e}); build one with: rephoto map build --images DIR --out MAP") \
            from None
    missing = [p for p in MAP_PARTS if not (version / p).exists()]
    if missing:
        raise MissionError(f"{where}: map {version} is half-built (no {', '.join(missing)}); rebuild it with "
                           "rephoto map build")
    return version


__all__ = ["RealWorld", "check_map_folder"]
