"""The patrol map on disk: where a site's data lies, the map's settings (``SiteMapConfig``), a usable map
(``SiteMap``) and its status, loading it, registering the target photos into it, and its localizers."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import math
import os
import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError, InputFileError, LocalizationFailed, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.locks import exclusive_lock
from rephoto.mission import Mission, RealSite
from rephoto.stage1 import mapstore
from rephoto.stage1.calibrate_flight import CalibrationFlightConfig
from rephoto.stage1.calibration import CALIBRATION_FILE, DroneFrameCalibration, load_calibration
from rephoto.stage1.calibration_plan import CalibrationPlanConfig, MapFrame
from rephoto.stage1.features import FeatureConfig
from rephoto.stage1.survey import SURVEY_PRESETS, SurveyConfig
from rephoto.world import world_for

logger = logging.getLogger(__name__)

ENV_DATA = "REPHOTO_DATA"
SITEMAP_FILE = "sitemap.json"
TARGETS_FILE = "targets.json"
HEALTH_FILE = "health.json"
_SLUG = re.compile(r"[^A-Za-z0-9_.-]+")


def data_root(root: str | Path | None = None) -> Path:
    """The runtime data folder: ``root``, else ``$REPHOTO_DATA``, else ``data/``."""
    return Path(root if root is not None else os.environ.get(ENV_DATA) or "data")


def site_dir(mission: Mission, root: str | Path | None = None) -> Path:
    return data_root(root) / "sites" / _SLUG.sub("-", f"{mission.site.kind}-{mission.site.name}")


def map_root(mission: Mission, root: str | Path | None = None) -> Path:
    if isinstance(mission.site, RealSite):
        return mission.site.map_dir
    return site_dir(mission, root) / "map"


@dataclass(frozen=True, kw_only=True)
class SiteMapConfig:
    """How a simulator site's patrol map is built (small and quick by default: a few minutes)."""

    # 4 lateral × 2 heights × 2 stand-offs around each target's viewpoint
    survey: SurveyConfig = field(default_factory=lambda: replace(SURVEY_PRESETS["tiny"], max_viewpoints=None))
    features: FeatureConfig = field(default_factory=lambda: FeatureConfig(max_num_features=2048, first_octave=0))
    min_points: int = 200
    localize_preset: str = "fast"
    calibration: CalibrationFlightConfig = field(default_factory=CalibrationFlightConfig)
    calibration_plan: CalibrationPlanConfig = field(default_factory=CalibrationPlanConfig)  # real sites
    takeoff_alt_m: float = 1.5
    vehicle_timeout_s: float = 180.0
    connect_timeout_s: float = 30.0
    goto_timeout_s: float = 60.0
    lock_timeout_s: float = 1800.0  # wait this long for another build of the same site
    sim_gcs_failsafe_s: float = 20.0  # the calibration vehicle's GCS failsafe (see PatrolConfig)
    transit_fence_margin_m: float = 0.45  # the vehicle itself stops 0.5 m inside the fence
    transit_clearance_m: float = 0.35
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"min_points": self.min_points >= 10, "takeoff_alt_m": self.takeoff_alt_m > 0,
                            "lock_timeout_s": self.lock_timeout_s > 0})


@dataclass(frozen=True)
class TargetEntry:
    """A target as a map knows it: its photo and its registered pose (world→camera, map frame)."""

    id: str
    photo: Path
    pose: Pose
    photo_sha: str
    K: Intrinsics | None = None  # the photo's own camera where it is not the map's (another size or focal)


@dataclass(frozen=True)
class SiteMap:
    """A usable patrol map: version folder, camera, calibration, where the calibration was flown
    (``anchor``: vehicle NED position, yaw, gimbal pitch; None when unknown) and the targets."""

    version: Path
    K: Intrinsics
    calibration: DroneFrameCalibration
    anchor: dict[str, Any] | None
    targets: dict[str, TargetEntry]
    info: dict[str, Any]

    def calibration_summary(self) -> dict[str, Any] | None:
        """Where the calibration was flown, its moves and residual, for the patrol record and report;
        None when unknown (a map calibrated before this was recorded)."""
        a = self.anchor
        if not a or "moves" not in a:
            return None
        return {"planned": "plan" in a, "position_ned": [float(x) for x in a["position_ned"]],
                "yaw_deg": math.degrees(float(a["yaw"])), "residual_m": float(a.get("residual_m", math.nan)),
                "max_residual_m": float(a.get("max_residual_m", a.get("residual_m", math.nan))),
                "moves": [{"name": m["name"], "length_m": float(np.linalg.norm(m["frd_m"]))} for m in a["moves"]],
                **({"photo": a["plan"]["photo"]} if "plan" in a else {})}

    def localizer(self, preset: str = "fast") -> Any:
        """A Localizer on this version (the worker-process variant where one exists)."""
        return make_localizer(self.version, preset)

    @functools.cached_property
    def map_frame(self) -> MapFrame | None:
        """The SfM → local NED similarity fitted to the map photos' recorded positions (the survey's
        telemetry, or ``rephoto map capture``'s); None without them, or when they fit the map badly."""
        from rephoto.stage1.calibration_plan import map_frame

        if self.version is None or not (Path(self.version) / mapstore.POSITIONS_FILE).is_file():
            return None
        try:
            mapped = map_frame(self.version)
        except ConfigError as e:
            logger.warning("map %s: its photos' positions are not used to fly to the targets (%s)", self.version, e)
            return None
        return None if mapped is None else mapped[1]

    def target_ned(self, target_id: str) -> tuple[np.ndarray, float, float] | None:
        """The target's vehicle position (local NED), yaw and gimbal pitch; None without an anchor (a real
        site calibrated where the drone hovers: Stage 1 flies from there). Used to fly to a target before
        Stage 1 takes over. Through the map frame when the map's photos carry positions: fitted over the
        whole survey, its rotation holds across the site, where the four-shot calibration's 1 m moves
        turn a few centimetres of position wander into metres at a far target. Else through the
        calibration and its anchor."""
        if self.anchor is None:
            return None
        frame = self.map_frame
        if frame is not None:
            return frame.vehicle_at(self.targets[target_id].pose)
        from rephoto.stage1.coarse import drone_state

        st = drone_state(self.calibration, self.targets[target_id].pose)
        yaw0 = float(self.anchor["yaw"])
        p = np.asarray(self.anchor["position_ned"], float) + geometry.frd_to_ned(
            np.array([st["x"], st["y"], st["z"]]), yaw0)
        return p, float(geometry.wrap_angle(yaw0 + st["yaw"])), float(st["pitch"])


@dataclass(frozen=True)
class MapStatus:
    fresh: bool
    reason: str
    version: Path | None


# ---- small helpers -------------------------------------------------------------------------------


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _json_hash(obj: Any) -> str:
    return _sha(json.dumps(obj, sort_keys=True, default=str).encode())[:16]


def _file_lock(path: Path, timeout_s: float, what: str) -> contextlib.AbstractContextManager:
    def busy(_f: object) -> ConfigError:
        return ConfigError(f"{what}: still locked by another process after {timeout_s:g} s ({path})")

    return exclusive_lock(path, timeout_s, busy, poll_s=0.2)


def survey_viewpoints(mission: Mission) -> tuple[str, ...]:
    """The site-plan viewpoints of the mission's simulator targets, in mission order."""
    return tuple(dict.fromkeys(t.viewpoint_name for t in mission.targets if t.viewpoint_name is not None))


# ---- status --------------------------------------------------------------------------------------


def map_inputs(mission: Mission, config: SiteMapConfig) -> dict[str, Any]:
    """What a map is built from (a simulator map's cache key hashes this)."""
    inputs = world_for(mission).map_inputs()
    if isinstance(mission.site, RealSite):
        return inputs
    survey = {k: v for k, v in asdict(config.survey).items() if k not in ("speedup", "vehicle_timeout_s")}
    return {**inputs, "survey": survey, "features": asdict(config.features), "min_points": config.min_points,
            "min_registered_ratio": mission.map_policy.min_registered_ratio, "seed": config.seed}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputFileError(f"{path}: unreadable JSON ({e})") from None


def map_status(mission: Mission, root: str | Path | None = None, config: SiteMapConfig | None = None) -> MapStatus:
    """Whether the mission's current map can be used as it is, and why not.

    Simulator maps are rebuilt when stale; on a real site the map is the user's, and what goes stale
    (``map_policy``) is its drone-frame calibration, which is then flown again.
    """
    config = config or SiteMapConfig()
    mroot = map_root(mission, root)
    try:
        version = mapstore.resolve(mroot)
    except InputFileError:
        return MapStatus(False, f"no map in {mroot}", None)
    sm = version / SITEMAP_FILE
    if not sm.is_file() or not (version / CALIBRATION_FILE).is_file():
        what = "no drone-frame calibration" if isinstance(mission.site, RealSite) else "not built for a patrol"
        return MapStatus(False, f"map {version.name}: {what} (no {SITEMAP_FILE} or {CALIBRATION_FILE})", version)
    info = _read_json(sm)
    if not isinstance(mission.site, RealSite) and info.get("key") != _json_hash(map_inputs(mission, config)):
        return MapStatus(False, "the map's inputs changed (site, lighting, viewpoints or settings)", version)
    return _policy_status(mission, root, version, info)


def _policy_status(mission: Mission, root: str | Path | None, version: Path, info: dict[str, Any]) -> MapStatus:
    """``map_policy``: the map (its calibration, on a real site) is stale when older than ``max_age_h``
    or when the last patrol localized fewer than ``min_localized_ratio`` of the targets."""
    policy = mission.map_policy
    age_h = (time.time() - float(info.get("built_unix", 0))) / 3600.0
    if age_h > policy.max_age_h:
        return MapStatus(False, f"map is {age_h:.1f} h old (max_age_h {policy.max_age_h:g})", version)
    health = site_dir(mission, root) / HEALTH_FILE
    if health.is_file():
        h = _read_json(health)
        if h.get("version") == version.name and h.get("localized_ratio", 1.0) < policy.min_localized_ratio:
            return MapStatus(False, f"the last patrol localized {h['localized_ratio']:.0%} of the targets "
                                    f"(min_localized_ratio {policy.min_localized_ratio:.0%})", version)
    return MapStatus(True, f"map {version.name} is fresh ({age_h:.1f} h old)", version)


def record_health(mission: Mission, version: Path, localized_ratio: float, root: str | Path | None = None) -> None:
    """A patrol reports how many targets Stage 1 localized; a low ratio makes the map stale."""
    path = site_dir(mission, root) / HEALTH_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    mapstore.write_json(path, {"version": Path(version).name, "localized_ratio": float(localized_ratio),
                               "recorded_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})


# ---- loading -------------------------------------------------------------------------------------


def load_site_map(mission: Mission, root: str | Path | None = None) -> SiteMap:
    """The current map of the mission, with every target registered (InputFileError otherwise)."""
    version = mapstore.resolve(map_root(mission, root))
    K = _intrinsics_of(version)
    calib = load_calibration(version)
    tpath = version / TARGETS_FILE
    known = _read_json(tpath) if tpath.is_file() else {}
    targets = {}
    missing = []
    for t in mission.targets:
        e = known.get(t.id)
        if e is None or "R" not in e:
            missing.append(t.id)
            continue
        targets[t.id] = TargetEntry(t.id, Path(e["image"]), Pose(np.array(e["R"]), np.array(e["t"])),
                                    e.get("photo_sha", ""), _photo_camera(e))
    if missing:
        raise InputFileError(f"{version}: targets not registered in the map: {', '.join(missing)} "
                             "(run: rephoto map update --mission M)")
    info = _read_json(version / SITEMAP_FILE) if (version / SITEMAP_FILE).is_file() else {}
    return SiteMap(version, K, calib, info.get("anchor"), targets, info)


def _photo_camera(entry: dict[str, Any]) -> Intrinsics | None:
    """A target photo's own pinhole camera when it was not taken with the map's: its size and the focal
    length its registration estimated (principal point at the centre). None: the map camera's."""
    w, h = entry.get("width"), entry.get("height")
    if entry.get("camera_source") != "estimated" or w is None or not math.isfinite(entry.get("focal_px", math.nan)):
        return None
    f = float(entry["focal_px"])
    return Intrinsics(f, f, (int(w) - 1) / 2.0, (int(h) - 1) / 2.0, int(w), int(h))


def _register_targets(version: Path, photos: dict[str, Path], localizer: Any,
                      min_ratio: float) -> tuple[int, list[str]]:
    """Localize the target photos whose entry is missing or whose photo changed; write targets.json.

    ``localizer``: a Localizer, or a () -> Localizer made only when a photo needs registering.
    Returns (how many are registered now, the ids that did not localize). Raises LocalizationFailed
    when fewer than ``min_ratio`` of all targets are registered.
    """
    from rephoto.stage1.features import read_image_rgb

    path = version / TARGETS_FILE
    known = _read_json(path) if path.is_file() else {}
    failed = []
    changed = False
    for tid, photo in photos.items():
        sha = _sha(Path(photo).read_bytes())
        if known.get(tid, {}).get("photo_sha") == sha:
            continue
        rgb = read_image_rgb(Path(photo))
        if not hasattr(localizer, "localize"):
            localizer = localizer()
        try:
            res = localizer.localize(rgb, None)  # the map's camera (with its distortion), else an estimated one
        except LocalizationFailed as e:
            logger.warning("target %s: photo %s does not localize in %s: %s", tid, photo, version.name, e)
            failed.append(tid)
            known.pop(tid, None)
            changed = True
            continue
        known[tid] = {**res.to_json(), "image": str(photo), "photo_sha": sha, "width": int(rgb.shape[1]),
                      "height": int(rgb.shape[0])}
        changed = True
    if changed:
        mapstore.write_json(path, known)
    n_ok = sum(1 for tid in photos if tid in known)
    if n_ok < min_ratio * len(photos) or n_ok == 0:
        which = ", ".join(f"{tid} ({photos[tid]})" for tid in failed)
        raise LocalizationFailed(f"map {version}: only {n_ok} of {len(photos)} target photos localize "
                                 f"(failed: {which}); min_localized_ratio {min_ratio:.0%}")
    return n_ok, failed


def _write_sitemap(version: Path, mission: Mission, anchor: dict[str, Any], **info: Any) -> None:
    mapstore.write_json(version / SITEMAP_FILE, {
        **info, "mission": mission.name, "anchor": anchor,
        "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "built_unix": time.time()})


def _intrinsics_of(version: Path) -> Intrinsics:
    """The map camera's pinhole intrinsics (known at build time, or self-calibrated)."""
    from rephoto.stage1.mapping import map_camera

    return map_camera(version).intrinsics


def _localizer_for(version: Path, config: SiteMapConfig) -> Any:
    """The localizer that registers target photos: a photo from another camera gets its focal estimated."""
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer

    return Localizer(version, replace(LOCALIZE_PRESETS[config.localize_preset], other_camera="estimate"))


def make_localizer(version: Path, preset: str = "fast") -> Any:
    """A localizer for flying: in a worker process where ``stage1.localize_worker`` exists (pycolmap then
    cannot starve the drone client's heartbeat thread), else in-process. Close it with ``.close()``."""
    from rephoto.stage1.localize import LOCALIZE_PRESETS, Localizer

    if preset not in LOCALIZE_PRESETS:
        raise ConfigError(f"unknown localize preset {preset!r}; known: {sorted(LOCALIZE_PRESETS)}")
    try:
        from rephoto.stage1.localize_worker import LocalizerProcess
    except ImportError:
        return Localizer(version, LOCALIZE_PRESETS[preset])
    return LocalizerProcess(version, LOCALIZE_PRESETS[preset], call_timeout_s=120.0)
