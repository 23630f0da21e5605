"""Where to fly the drone-frame calibration, planned from the map itself (a real site has no site plan).

A user photographs what matters (the targets and the walls around them) and takes off wherever the
dock stands, which no photo saw. The four calibration shots (Eq. 1–2) must localize, so they must look
at what the map covers, and the three moves need room. This module plans them from the map alone:

1. **Map frame.** ``rephoto map capture`` records the vehicle's local-NED position at every still;
   ``rephoto map build`` keeps them beside the model (``positions.json``). A similarity fitted to the
   registered photos' SfM centres (``geometry.umeyama``, outliers dropped) puts the map roughly into the vehicle's
   NED frame: good to a few decimetres, enough to fly to a spot. The calibration itself stays the
   paper's four-shot one, flown there.
2. **Spot.** Every map photo's pose is a candidate: a view the map certainly covers. Each of the
   three body axes needs one move (+ or −, the longest of ``steps_m`` that fits) whose end lies inside
   the geofence and height limits, whose swept tube is clear of map points, and whose predicted view
   sees enough map points from angles they were photographed from.
3. **Refusal.** Without such a spot nothing takes off: the error names the region and heights to
   photograph.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError, InputFileError, NoCalibrationSpot, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1.mapstore import POSITIONS_FILE

logger = logging.getLogger(__name__)

# (name, body FRD unit vector) of the six candidate moves, paired by axis
_AXES = ((("forward", (1.0, 0.0, 0.0)), ("back", (-1.0, 0.0, 0.0))),
         (("right", (0.0, 1.0, 0.0)), ("left", (0.0, -1.0, 0.0))),
         (("up", (0.0, 0.0, -1.0)), ("down", (0.0, 0.0, 1.0))))


@dataclass(frozen=True, kw_only=True)
class CalibrationPlanConfig:
    steps_m: tuple[float, ...] = (1.0, 0.75, 0.5)  # longest first
    clearance_m: float = 0.5  # a move's tube (25 % longer than the move) this wide must be clear
    max_points_in_way: int = 3  # a stray point or two is noise
    fence_margin_m: float = 0.6  # the map frame's error plus the vehicle's own fence margin
    min_height_m: float = 0.6
    min_visible_points: int = 150  # map points a predicted view sees, from angles they were photographed at
    max_view_angle_deg: float = 30.0
    max_frame_rms_m: float = 0.8  # refuse a map frame fitted worse than this
    min_frame_images: int = 4

    def __post_init__(self) -> None:
        check_fields(self, {"steps_m": bool(self.steps_m) and min(self.steps_m) > 0,
                            "min_visible_points": self.min_visible_points >= 1, "clearance_m": self.clearance_m > 0})


@dataclass(frozen=True)
class MapFrame:
    """SfM → local NED similarity ``ned = s R x + t``, fitted to the photos' recorded positions."""

    s: float
    R: np.ndarray
    t: np.ndarray
    rms_m: float
    n_images: int

    def to_ned(self, x: np.ndarray) -> np.ndarray:
        return self.s * np.asarray(x, dtype=np.float64) @ self.R.T + self.t

    def to_sfm(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.float64) - self.t) @ self.R / self.s

    def vehicle_at(self, pose: Pose) -> tuple[np.ndarray, float, float]:
        """A map pose (world→camera, SfM) as the vehicle's local-NED position, yaw and gimbal pitch (rad,
        positive up) that take it: the camera on a level pitch gimbal at the vehicle's position."""
        axis = self.R @ (pose.R.T @ np.array([0.0, 0.0, 1.0]))  # optical axis in NED
        yaw = float(np.arctan2(axis[1], axis[0]))
        pitch = float(np.arctan2(-axis[2], np.hypot(axis[0], axis[1])))
        return self.to_ned(pose.center), yaw, pitch


@dataclass(frozen=True)
class MapView:
    """What planning reads from a map: photo poses (SfM), points, and from where each point was seen."""

    names: tuple[str, ...]
    poses: tuple[Pose, ...]
    points: np.ndarray  # P×3, SfM
    seen_from: np.ndarray  # P×3 unit vectors, point → the mean of its observing cameras
    K: Intrinsics
    positions: dict[str, np.ndarray] = field(default_factory=dict)  # photo name → recorded NED (3,)


@dataclass(frozen=True)
class CalibrationPlan:
    """The spot (vehicle NED, yaw, gimbal pitch; at map photo ``photo``) and the three body FRD moves."""

    photo: str
    spot_ned: tuple[float, float, float]
    yaw: float
    gimbal_pitch: float
    moves: tuple[tuple[str, tuple[float, float, float]], ...]
    visible_points: int
    frame_rms_m: float

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["moves"] = [{"name": n, "frd_m": list(v)} for n, v in self.moves]
        return d


# ---- reading the map -----------------------------------------------------------------------------


def load_map_view(version: Path) -> MapView:
    """The map version's photos, points and recorded positions (InputFileError when there is no model)."""
    from rephoto.stage1.colmap import pycolmap
    from rephoto.stage1.mapping import map_camera

    sparse = Path(version) / "sparse"
    if not sparse.is_dir():
        raise InputFileError(f"{version}: no sparse model to plan the calibration on")
    rec = pycolmap.Reconstruction(str(sparse))
    ids = sorted(rec.reg_image_ids())
    poses = tuple(_pose(rec.image(i).cam_from_world()) for i in ids)
    centres = {i: p.center for i, p in zip(ids, poses, strict=True)}
    pts, seen = [], []
    for p in rec.points3D.values():
        obs = [centres[e.image_id] for e in p.track.elements if e.image_id in centres]
        if obs:
            d = np.mean([_unit(c - p.xyz) for c in obs], axis=0)
            pts.append(p.xyz)
            seen.append(_unit(d))
    pos_file = Path(version) / POSITIONS_FILE
    positions = {}
    if pos_file.is_file():
        positions = {k: np.asarray(v, float) for k, v in json.loads(pos_file.read_text()).items()}
    return MapView(tuple(rec.image(i).name for i in ids), poses, np.asarray(pts, float).reshape(-1, 3),
                   np.asarray(seen, float).reshape(-1, 3), map_camera(version).intrinsics, positions)


def _pose(rigid: Any) -> Pose:
    m = np.asarray(rigid.matrix())
    return Pose(m[:, :3], m[:, 3])


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


# ---- the map frame -------------------------------------------------------------------------------


def fit_map_frame(view: MapView, config: CalibrationPlanConfig | None = None) -> MapFrame | None:
    """The SfM → NED similarity from the photos with a recorded position; None when too few have one.
    Drops photos more than max(3× the median, 0.3 m) off and fits again. ConfigError when the fit is
    worse than ``max_frame_rms_m`` (positions from another site, or a broken map)."""
    config = config or CalibrationPlanConfig()
    pairs = [(p.center, view.positions[n]) for n, p in zip(view.names, view.poses, strict=True)
             if n in view.positions]
    if len(pairs) < config.min_frame_images:
        return None
    src, dst = (np.array(x, float) for x in zip(*pairs, strict=True))
    if np.linalg.svd(dst - dst.mean(0), compute_uv=False)[1] < 0.1:
        return None  # photos taken along a line: no rotation about it
    keep = np.ones(len(src), bool)
    for _ in range(2):
        err = np.linalg.norm(geometry.umeyama(src[keep], dst[keep]).apply(src) - dst, axis=1)
        keep = err <= max(3.0 * float(np.median(err)), 0.3)
    sim = geometry.umeyama(src[keep], dst[keep])
    rms = float(np.sqrt(np.mean(np.linalg.norm(sim.apply(src[keep]) - dst[keep], axis=1) ** 2)))
    if rms > config.max_frame_rms_m:
        raise ConfigError(f"the map photos' recorded positions fit the map to {rms:.2f} m only (max "
                          f"{config.max_frame_rms_m:g} m): positions of another site or a broken map")
    return MapFrame(sim.s, sim.R, sim.t, rms, int(keep.sum()))


# ---- the spot and the moves ----------------------------------------------------------------------


@dataclass(frozen=True)
class _Limits:
    lo: np.ndarray  # fence corners, margin taken off
    hi: np.ndarray
    min_height_m: float


def _limits(mission: Any, config: CalibrationPlanConfig) -> _Limits:
    fence = mission.safety.geofence
    inf = np.full(3, np.inf)
    lo = np.asarray(fence.min_ned, float) + config.fence_margin_m if fence is not None else -inf
    hi = np.asarray(fence.max_ned, float) - config.fence_margin_m if fence is not None else inf
    lo[2] = max(lo[2], -mission.safety.max_altitude_m + config.fence_margin_m)
    return _Limits(lo, hi, config.min_height_m)


def _inside(p: np.ndarray, lim: _Limits) -> bool:
    return bool(np.all(p >= lim.lo) and np.all(p <= lim.hi) and -p[2] >= lim.min_height_m)


def points_near_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> int:
    """How many of ``points`` (N×3) lie within ``radius`` of the segment a–b."""
    seg = b - a
    t = np.clip((points - a) @ seg / max(float(seg @ seg), 1e-12), 0.0, 1.0)
    return int(np.count_nonzero(np.linalg.norm(points - (a + t[:, None] * seg), axis=1) < radius))


def visible_points(view: MapView, R_cam: np.ndarray, centre_sfm: np.ndarray, config: CalibrationPlanConfig) -> int:
    """Map points a camera (orientation ``R_cam``, SfM centre) would see inside its image, each from
    within ``max_view_angle_deg`` of the direction its photos saw it from: what localization matches."""
    rel = view.points - centre_sfm
    cam = rel @ R_cam.T
    z = cam[:, 2]
    front = z > 1e-6
    u = view.K.fx * cam[front, 0] / z[front] + view.K.cx
    v = view.K.fy * cam[front, 1] / z[front] + view.K.cy
    inside = (u >= 0) & (u < view.K.width) & (v >= 0) & (v < view.K.height)
    to_cam = -rel[front][inside]
    to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
    cos = np.sum(to_cam * view.seen_from[front][inside], axis=1)
    return int(np.count_nonzero(cos >= math.cos(math.radians(config.max_view_angle_deg))))


@dataclass(frozen=True)
class _Candidate:
    index: int
    spot: np.ndarray  # NED
    yaw: float
    pitch: float
    moves: tuple[tuple[str, tuple[float, float, float]], ...]
    visible: int
    missing: tuple[str, ...]  # axes without a move that fits

    @property
    def score(self) -> tuple[int, float, int]:
        return (-len(self.missing), min((float(np.linalg.norm(m)) for _, m in self.moves), default=0.0), self.visible)


def _heading(frame: MapFrame, pose: Pose) -> tuple[float, float]:
    """The camera's optical axis in NED as (yaw, gimbal pitch positive up)."""
    axis = frame.R @ (pose.R.T @ np.array([0.0, 0.0, 1.0]))
    return float(math.atan2(axis[1], axis[0])), float(math.atan2(-axis[2], math.hypot(axis[0], axis[1])))


def _best_move(view: MapView, frame: MapFrame, pose: Pose, spot: np.ndarray, yaw: float, axis: tuple,
               pts_ned: np.ndarray, lim: _Limits, config: CalibrationPlanConfig) -> tuple[tuple, int] | None:
    """The longest move along one body axis (either sign) that fits, with its predicted visible points."""
    best = None
    for step in config.steps_m:
        for name, unit in axis:
            frd = np.asarray(unit) * step
            end = spot + geometry.frd_to_ned(frd, yaw)
            tube_end = spot + geometry.frd_to_ned(frd * 1.25, yaw)
            if not _inside(end, lim) or points_near_segment(pts_ned, spot, tube_end, config.clearance_m) \
                    >= config.max_points_in_way:
                continue
            n = visible_points(view, pose.R, frame.to_sfm(end), config)
            if n >= config.min_visible_points and (best is None or n > best[1]):
                best = ((name, tuple(float(x) for x in frd)), n)
        if best is not None:
            return best
    return None


def _candidate(view: MapView, frame: MapFrame, i: int, pts_ned: np.ndarray, lim: _Limits,
               config: CalibrationPlanConfig) -> _Candidate | None:
    pose = view.poses[i]
    spot = frame.to_ned(pose.center)
    if not _inside(spot, lim):
        return None
    visible = visible_points(view, pose.R, pose.center, config)
    if visible < config.min_visible_points:
        return None
    yaw, pitch = _heading(frame, pose)
    moves, missing, least = [], [], visible
    for axis in _AXES:
        found = _best_move(view, frame, pose, spot, yaw, axis, pts_ned, lim, config)
        if found is None:
            missing.append(f"{axis[0][0]}/{axis[1][0]}")
        else:
            moves.append(found[0])
            least = min(least, found[1])
    return _Candidate(i, spot, yaw, pitch, tuple(moves), least, tuple(missing))


def plan_calibration(view: MapView, frame: MapFrame, mission: Any, start_ned: np.ndarray | None = None,
                     config: CalibrationPlanConfig | None = None) -> CalibrationPlan:
    """The best spot and moves (see the module doc). ``start_ned``: where the drone hovers after take-off;
    a spot whose straight leg from there passes through map points is not used. Raises NoCalibrationSpot
    naming the region and heights to photograph."""
    config = config or CalibrationPlanConfig()
    lim = _limits(mission, config)
    pts_ned = frame.to_ned(view.points)
    cands = [c for i in range(len(view.poses)) if (c := _candidate(view, frame, i, pts_ned, lim, config)) is not None]
    if start_ned is not None:
        start = np.asarray(start_ned, float)
        clear = [c for c in cands if points_near_segment(pts_ned, start, c.spot, config.clearance_m)
                 < config.max_points_in_way]
        if cands and not clear:
            raise NoCalibrationSpot(f"no calibration spot can be reached in a straight line from the take-off "
                                    f"point {np.round(start, 1).tolist()} without passing through mapped "
                                    "surfaces; take off where the map's photographed area is in open view")
        cands = clear
    full = [c for c in cands if not c.missing]
    if not full:
        raise NoCalibrationSpot(_refusal(view, frame, cands, lim, config))
    best = max(full, key=lambda c: c.score)
    plan = CalibrationPlan(view.names[best.index], tuple(float(x) for x in best.spot), best.yaw, best.pitch,
                           best.moves, best.visible, frame.rms_m)
    logger.info("calibration plan: at photo %s, NED %s, moves %s", plan.photo, np.round(best.spot, 2).tolist(),
                ", ".join(f"{n} {np.linalg.norm(v):.2g} m" for n, v in plan.moves))
    return plan


def _refusal(view: MapView, frame: MapFrame, cands: list[_Candidate], lim: _Limits,
             config: CalibrationPlanConfig) -> str:
    """One line: why no spot fits, and which region and heights to photograph."""
    ned = frame.to_ned(np.array([p.center for p in view.poses]))
    lo, hi = ned.min(0), ned.max(0)
    where = (f"the map's photos span NED x {lo[0]:.1f}…{hi[0]:.1f}, y {lo[1]:.1f}…{hi[1]:.1f} m at heights "
             f"{-hi[2]:.1f}–{-lo[2]:.1f} m")
    step = min(config.steps_m)
    if cands:
        near = max(cands, key=lambda c: c.score)
        p = near.spot
        why = f"the best spot (NED {p[0]:.1f}, {p[1]:.1f}, height {-p[2]:.1f} m) lacks a move {', '.join(near.missing)}"
        todo = (f"photograph the view from there from positions {step:g}–1 m to either side and "
                f"{-p[2] - 1:.1f}–{-p[2] + 1:.1f} m high, a few headings each")
    else:
        why = f"no map photo pose lies inside the geofence with {config.min_visible_points} map points in view"
        low, high = max(lim.min_height_m, -lim.hi[2]), -lim.lo[2]
        if high - low < 2 * step:
            todo = (f"the geofence leaves {max(high - low, 0.0):.1f} m of height for it ({low:.1f}–{high:.1f} m, "
                    f"{config.fence_margin_m:g} m inside the fence): widen the fence to {2 * step:g} m or more")
        else:
            todo = (f"photograph the targets' walls from several positions inside the geofence at heights "
                    f"{low + step:.1f}–{high - step:.1f} m")
    return f"no spot for the drone-frame calibration in the map: {why} ({where}); {todo}, and rebuild the map"


def map_frame(version: Path, config: CalibrationPlanConfig | None = None) -> tuple[MapView, MapFrame] | None:
    """A map version's view and its NED frame, to plan on; None when its photos carry no recorded
    positions (photos taken by hand: the calibration is then flown where the drone hovers, as before)."""
    view = load_map_view(version)
    frame = fit_map_frame(view, config)
    if frame is None:
        logger.info("map %s: no recorded photo positions; calibration is flown where the drone hovers", version)
        return None
    return view, frame


__all__ = ["POSITIONS_FILE", "CalibrationPlan", "CalibrationPlanConfig", "MapFrame", "MapView",
           "NoCalibrationSpot", "fit_map_frame", "load_map_view", "map_frame", "plan_calibration",
           "points_near_segment", "visible_points"]
