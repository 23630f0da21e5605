"""A map's camera, known or self-calibrated (``MapCamera``), as the manifest records it and as any map
(known intrinsics, self-calibrated, or built before the manifest held its camera) gives it back."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rephoto.geometry import Intrinsics
from rephoto.stage1 import mapstore
from rephoto.stage1.colmap import pycolmap
from rephoto.stage1.colmap_options import MapConfig
from rephoto.stage1.features import intrinsics_from_colmap


def load_config_intrinsics(manifest: dict) -> Intrinsics | None:
    """The known intrinsics a map was built with, or None (self-calibrated: see ``map_camera``)."""
    k = manifest.get("config", {}).get("intrinsics")
    return Intrinsics(**k) if k else None


@dataclass(frozen=True)
class MapCamera:
    """A map's camera, known or self-calibrated.

    ``intrinsics``: the pinhole part (OpenCV convention, pixel centres at integers); ``model`` and
    ``params``: the COLMAP camera (COLMAP convention, the top-left pixel's centre at (0.5, 0.5)), with
    ``distortion`` its distortion parameters (k1[, k2]; () for PINHOLE)."""

    intrinsics: Intrinsics
    model: str
    params: tuple[float, ...]
    distortion: tuple[float, ...] = ()
    self_calibrated: bool = False

    @classmethod
    def known(cls, K: Intrinsics) -> MapCamera:
        return cls(K, "PINHOLE", (K.fx, K.fy, K.cx + 0.5, K.cy + 0.5))

    @classmethod
    def from_colmap(cls, cam: pycolmap.Camera, self_calibrated: bool = True) -> MapCamera:
        params = tuple(float(v) for v in np.asarray(cam.params))
        distortion = tuple(params[i] for i in cam.extra_params_idxs())
        return cls(intrinsics_from_colmap(cam), cam.model.name, params, distortion, self_calibrated)

    @classmethod
    def from_json(cls, d: dict) -> MapCamera:
        return cls(Intrinsics(**d["intrinsics"]), d["model"], tuple(d["params"]), tuple(d.get("distortion", ())),
                   bool(d.get("self_calibrated", False)))

    def to_json(self) -> dict:
        return {**asdict(self), "params": list(self.params), "distortion": list(self.distortion)}

    @property
    def size(self) -> tuple[int, int]:
        return self.intrinsics.width, self.intrinsics.height

    def colmap(self, camera_id: int = 1) -> pycolmap.Camera:
        w, h = self.size
        return pycolmap.Camera(model=self.model, width=w, height=h, params=list(self.params), camera_id=camera_id)


def _main_camera_id(rec: pycolmap.Reconstruction) -> int:
    """The camera of most registered images."""
    counts: dict[int, int] = {}
    for iid in rec.reg_image_ids():
        cid = rec.image(iid).camera_id
        counts[cid] = counts.get(cid, 0) + 1
    return max(counts, key=lambda c: (counts[c], -c))


def cameras_json(rec: pycolmap.Reconstruction, config: MapConfig) -> dict:
    """Manifest entries: "camera" (the map camera: most registered images) and "cameras" (one per size)."""
    if config.intrinsics is not None:
        cam = MapCamera.known(config.intrinsics)
        return {"camera": cam.to_json(), "cameras": {f"{cam.size[0]}x{cam.size[1]}": cam.to_json()}}
    cams = {cid: MapCamera.from_colmap(c) for cid, c in rec.cameras.items()}
    return {"camera": cams[_main_camera_id(rec)].to_json(),
            "cameras": {f"{c.size[0]}x{c.size[1]}": c.to_json() for c in cams.values()}}


def map_cameras(version_dir: Path) -> dict[tuple[int, int], MapCamera]:
    """Every camera of a map (a map root or a version folder), by image size (width, height)."""
    version = mapstore.resolve(Path(version_dir))
    manifest = mapstore.read_manifest(version)
    if "cameras" in manifest:
        cams = [MapCamera.from_json(d) for d in manifest["cameras"].values()]
    elif (K := load_config_intrinsics(manifest)) is not None:  # maps built before the camera entry
        cams = [MapCamera.known(K)]
    else:
        rec = pycolmap.Reconstruction(str(version / "sparse"))
        main = _main_camera_id(rec)
        cams = [MapCamera.from_colmap(c) for cid, c in sorted(rec.cameras.items(), key=lambda kv: kv[0] != main)]
    return {c.size: c for c in cams}


def map_camera(version_dir: Path) -> MapCamera:
    """The camera of a map (a map root or a version folder): the known one it was built with, or the
    self-calibrated one (of most of its photos, where they came in several sizes)."""
    version = mapstore.resolve(Path(version_dir))
    manifest = mapstore.read_manifest(version)
    if "camera" in manifest:
        return MapCamera.from_json(manifest["camera"])
    return next(iter(map_cameras(version).values()))
