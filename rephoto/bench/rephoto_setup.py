"""``rephoto bench rephoto``'s site set-up: the map (shot in-process under the map lighting, built by SfM,
reused from the work folder when its settings match), the target photos registered in it, and the
clear starts near a viewpoint that its trials fly from."""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.bench.rephoto_config import RephotoBenchConfig
from rephoto.errors import LocalizationFailed, RephotoError
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.posed_camera import PosedCamera

logger = logging.getLogger(__name__)


@dataclass
class Target:
    """One target photo: its trial, viewpoint and lighting, the image, its true pose and its pose in the map."""

    trial: int
    viewpoint: str
    lighting: str
    rgb: np.ndarray
    true_pose: Pose
    map_pose: Pose
    image_path: str


def save_image(rgb: np.ndarray, path: Path) -> str:
    """Write ``rgb`` as a JPEG at ``path`` (its folder made); the path as a string."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path, quality=92)
    return str(path)


def survey_config(viewpoints: Sequence[str]) -> Any:
    """The default survey plan around these viewpoints only."""
    from rephoto.stage1.survey import SURVEY_PRESETS

    return replace(SURVEY_PRESETS["default"], viewpoints=tuple(viewpoints), max_viewpoints=len(viewpoints))


def start_pose(site: Any, viewpoint: str, rng: np.random.Generator, config: RephotoBenchConfig, survey_cfg: Any,
                tris: np.ndarray, room_for_calibration: bool = False) -> tuple[np.ndarray, float, float]:
    """A clear (position NED, yaw, gimbal pitch) near the viewpoint; with ``config.start`` "transit" (and not
    for the calibration's room), the viewpoint itself: the drone is sent there by its own estimate
    (``rephoto_flight.place``)."""
    from rephoto.stage1.survey import positions_ok

    vp = site.viewpoints[viewpoint]
    c = np.asarray(vp.position_ned, float)
    if config.start == "transit" and not room_for_calibration:
        return c, float(vp.yaw), float(vp.gimbal_pitch)
    lo, hi = config.start_offset_m
    for _ in range(300):
        off = rng.normal(size=3) * np.array([1.0, 1.0, 0.5])
        p = c + off / np.linalg.norm(off) * rng.uniform(lo, hi)
        yaw = vp.yaw + math.radians(rng.uniform(-1, 1) * config.start_yaw_deg)
        pitch = vp.gimbal_pitch + math.radians(rng.uniform(-1, 1) * config.start_pitch_deg)
        pts = [p]
        if room_for_calibration:
            pts += [p + geometry.frd_to_ned(np.array(m, float), yaw) for m in ([0, 1, 0], [0, 0, -1], [1, 0, 0])]
        if np.all(positions_ok(np.array(pts), site, tris, survey_cfg)):
            return p, yaw, pitch
    raise RephotoError(f"bench rephoto: no clear start near {site.name}/{viewpoint}")


def clear_of(site: Any, tris: np.ndarray, survey_cfg: Any) -> Any:
    """(position NED) -> whether the drone fits there, clear of the site's geometry."""
    from rephoto.stage1.survey import positions_ok

    return lambda p: bool(np.all(positions_ok(np.asarray(p, float)[None], site, tris, survey_cfg)))


def _cached_map(site_work: Path, key: str) -> tuple[Path, dict[str, Pose]] | None:
    from rephoto.sim.truth import pose_from_json
    from rephoto.stage1 import mapstore

    record = site_work / "map_shots.json"
    try:
        d = json.loads(record.read_text())
        if d.get("key") != key:
            return None
        version = mapstore.resolve(site_work / "map")
    except (OSError, ValueError, RephotoError):
        return None
    logger.info("bench rephoto: reusing the map in %s", version)
    return version, {n: pose_from_json(v) for n, v in d["truth"].items()}


def _store_map(site_work: Path, key: str, truth: dict[str, Pose]) -> None:
    from rephoto.sim.truth import pose_to_json

    (site_work / "map_shots.json").write_text(json.dumps({"key": key, "truth": {n: pose_to_json(p)
                                                                              for n, p in truth.items()}}))


def _shooter(site: str, lighting: str, seed: int) -> PosedCamera:
    """The posed camera with a start-up timeout that survives a loaded machine, and one retry."""
    return PosedCamera(site, lighting, seed, start_timeout_s=400.0, start_attempts=2, capture_timeout_s=300.0)


def _shoot_targets(shooter: PosedCamera, site: Any, idx: list[int], viewpoints: Sequence[str], lighting: str,
                   loc: Any, K: Intrinsics, out_dir: Path) -> list[Target]:
    out = []
    for i in idx:
        vp_name = viewpoints[i % len(viewpoints)]
        rgb, true_pose = shooter.shoot(site.viewpoints[vp_name].camera_pose())
        try:
            map_pose = loc.localize(rgb, K).pose
        except LocalizationFailed as e:
            logger.warning("bench rephoto %s: target %d did not register: %s", site.name, i, e)
            continue
        path = save_image(rgb, out_dir / "images" / site.name / f"{i:02d}_target.jpg")
        out.append(Target(i, vp_name, lighting, rgb, true_pose, map_pose, path))
    return out


@dataclass
class SiteSetup:
    """One site made ready to fly: its map, the localizer, the target photos registered in it."""

    site: Any
    version: Path
    preset: Any
    loc: Any
    K: Intrinsics
    targets: list[Target]
    tris: np.ndarray
    survey_cfg: Any
    rng: np.random.Generator


def prepare_site(site_name: str, work: Path, out_dir: Path, config: RephotoBenchConfig) -> SiteSetup:
    """The map (reused from ``work`` when an earlier run built it with the same settings) and the target
    photos, one per trial, under the target lightings."""
    from rephoto.bench.localize_sim import align_to_truth
    from rephoto.sim.sites import get_site
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer
    from rephoto.stage1.survey import site_triangles

    site = get_site(site_name)
    rng = np.random.default_rng(config.seed + sum(map(ord, site_name)))
    viewpoints = config.viewpoints.get(site_name) or tuple(sorted(site.viewpoints))[:1]
    survey_cfg = survey_config(viewpoints)
    by_lighting: dict[str, list[int]] = {}
    for i in range(config.trials.get(site_name, 1)):
        by_lighting.setdefault(config.target_lightings[i % len(config.target_lightings)], []).append(i)
    t0 = time.monotonic()
    # the map stills (and the target photos under the map's lighting) from one camera
    shooter = _shooter(site_name, config.map_lighting, config.seed)
    try:
        K = shooter.K
        version, truth = _site_map(shooter, site, survey_cfg, work / site_name, config)
        preset = LOCALIZE_PRESETS.get("fast", next(iter(LOCALIZE_PRESETS.values())))
        loc = Localizer(version, preset)
        _sim, align_rms = align_to_truth(loc, truth)  # (logged: a bad map explains bad trials)
        logger.info("bench rephoto %s: map of %d images in %.0f s, alignment %.1f cm", site_name, len(truth),
                    time.monotonic() - t0, align_rms * 100)
        targets = _shoot_targets(shooter, site, by_lighting.pop(config.map_lighting, []), viewpoints,
                                 config.map_lighting, loc, K, out_dir)
    finally:
        shooter.close()
    for lighting, idx in by_lighting.items():  # target photos under the other lightings
        shooter = _shooter(site_name, lighting, config.seed + 11)
        try:
            targets += _shoot_targets(shooter, site, idx, viewpoints, lighting, loc, K, out_dir)
        finally:
            shooter.close()
    targets.sort(key=lambda t: t.trial)
    return SiteSetup(site, version, preset, loc, K, targets, site_triangles(site), survey_cfg, rng)


def _site_map(shooter: PosedCamera, site: Any, survey_cfg: Any, site_work: Path,
              config: RephotoBenchConfig) -> tuple[Path, dict[str, Pose]]:
    """(map version, true pose of each map image): built, or reused when its key matches."""
    from rephoto.bench.localize_sim import thin_shots
    from rephoto.stage1.features import FeatureConfig
    from rephoto.stage1.mapping import MapConfig, QualityGate, build_map
    from rephoto.stage1.survey import plan_waypoints

    key = repr((survey_cfg.viewpoints, config.map_lighting, config.max_map_images, config.seed, shooter.K))
    cached = _cached_map(site_work, key)
    if cached is not None:
        return cached
    plan = thin_shots(plan_waypoints(site, survey_cfg), config.max_map_images)
    images = site_work / "images"
    images.mkdir(parents=True, exist_ok=True)
    truth = {}
    for k, wp in enumerate(plan):
        rgb, pose = shooter.shoot(wp.camera_pose())
        save_image(rgb, images / f"{k:04d}.jpg")
        truth[f"{k:04d}.jpg"] = pose
    version = build_map(images, site_work / "map",
                        MapConfig(intrinsics=shooter.K, features=FeatureConfig(max_num_features=2048, first_octave=0),
                                  gate=replace(QualityGate(), min_registered_ratio=0.5)))
    _store_map(site_work, key, truth)
    return version, truth


__all__ = ["SiteSetup", "Target", "clear_of", "prepare_site", "save_image", "start_pose", "survey_config"]
