"""Simulator training pairs for KADFP: posed image pairs near each site's inspection viewpoints.

``generate_sim_pairs(out_dir, SimPairConfig(...)) -> out_dir`` renders, per site and viewpoint, a
*target* view (the viewpoint jittered a little, under a target lighting, the unchanged scene) and a
*current* view (the target pose perturbed by up to ``max_offset_m`` / ``max_angle_deg``, under a
current lighting drawn from all presets incl. dusk and night, with random scene changes built from
the objects and surfaces visible at that viewpoint). The folder's layout is ``rephoto.pairformat``'s;
``stage2.kadfp.simpairs`` reads it back for training, and the benchmarks read the evaluation-only
ground-truth flow. The simulator writes the folder and imports nothing from stage2.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError, InputFileError, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.pairformat import EVAL_DIR, FORMAT, MANIFEST_NAME

log = logging.getLogger(__name__)

ALL_LIGHTINGS = ("noon", "morning", "overcast", "dusk", "night")


@dataclass(frozen=True, kw_only=True)
class SimPairConfig:
    sites: tuple[str, ...] = ("indoor", "yard", "campus")
    max_viewpoints: int | None = None  # first N viewpoints of each site (None: all)
    pairs_per_viewpoint: int = 4
    width: int = 640
    height: int = 480
    hfov_deg: float = 70.0
    target_jitter_m: float = 0.1  # the target view: viewpoint ± this per axis ...
    target_jitter_deg: float = 1.0  # ... and ± this in yaw and gimbal pitch
    max_offset_m: float = 0.5  # the current view: target ± this per axis (uniform) ...
    max_angle_deg: float = 5.0  # ... and ± this in yaw and gimbal pitch
    max_roll_deg: float = 0.0  # body roll of the current view (the gimbal usually removes it)
    target_lightings: tuple[str, ...] = ("noon", "morning", "overcast")
    current_lightings: tuple[str, ...] = ALL_LIGHTINGS
    # True: render each pose pair once per current lighting (the benchmark's controlled sweep);
    # False: one current lighting drawn per pair (training).
    each_lighting: bool = False
    p_change: float = 0.5  # chance that a viewpoint's current views show scene changes
    max_changes: int = 2
    move_m: float = 0.8  # moved objects shift by up to this north/east ...
    move_deg: float = 25.0  # ... and turn by up to this
    noise: bool = True  # sensor noise (seeded) in both views
    gt_flow: bool = True  # write eval_only/ ground-truth flow
    min_valid: float = 0.3  # redraw a pose pair whose GT-valid fraction is below this
    min_depth_m: float = 0.4  # ... or whose views have geometry closer than this (camera in a wall)
    seed: int = 0

    def __post_init__(self) -> None:
        from rephoto.sim.lighting import lighting_names
        from rephoto.sim.sites import site_names

        for s in self.sites:
            if s not in site_names():
                raise ConfigError(f"SimPairConfig.sites: unknown site {s!r}; known: {', '.join(site_names())}")
        for field_name in ("target_lightings", "current_lightings"):
            names = getattr(self, field_name)
            if not names:
                raise ConfigError(f"SimPairConfig.{field_name} is empty")
            for n in names:
                if n not in lighting_names():
                    raise ConfigError(
                        f"SimPairConfig.{field_name}: unknown lighting {n!r}; known: {', '.join(lighting_names())}"
                    )
        check_fields(self, {
            "width": self.width >= 16, "height": self.height >= 16, "hfov_deg": 1.0 < self.hfov_deg < 170.0,
            "pairs_per_viewpoint": self.pairs_per_viewpoint >= 1, "p_change": 0.0 <= self.p_change <= 1.0,
        })

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_hfov(self.width, self.height, math.radians(self.hfov_deg))

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))  # tuples -> lists, as stored in the manifest


# ---- geometry helpers -------------------------------------------------------------------------


def _K_json(K: Intrinsics) -> list[float]:
    return [K.fx, K.fy, K.cx, K.cy, K.width, K.height]


def write_rgb(path: str | Path, img: np.ndarray) -> None:
    """Write a uint8 RGB H×W×3 image (format from the suffix)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(np.asarray(img), cv2.COLOR_RGB2BGR)):
        raise InputFileError(f"could not write image {path}")


def _jittered(rng: np.random.Generator, position: np.ndarray, yaw: float, pitch: float, m: float, deg: float):
    pos = np.asarray(position, np.float64) + rng.uniform(-m, m, 3)
    a = math.radians(deg)
    return pos, yaw + rng.uniform(-a, a), pitch + rng.uniform(-a, a)


# ---- scene changes ----------------------------------------------------------------------------


def _visible_objects(renderer, pose: Pose, K: Intrinsics, movable: tuple[str, ...], min_fraction: float = 0.003):
    ids = renderer.render_ids(pose, K)
    counts = np.bincount(ids[ids >= 0].ravel(), minlength=len(renderer.object_names))
    seen = {renderer.object_names[i] for i in np.flatnonzero(counts >= min_fraction * ids.size)}
    return [m for m in movable if m in seen]


def _visible_surfaces(site, renderer, pose: Pose, K: Intrinsics) -> list[str]:
    depth, _ = renderer.render_geometry(pose, K)
    out = []
    for name, s in site.surfaces.items():
        c = np.asarray(s.origin) + 0.5 * s.size[0] * np.asarray(s.u_axis) + 0.5 * s.size[1] * np.asarray(s.v_axis)
        if float(np.dot(np.asarray(s.normal), pose.center - c)) <= 0:
            continue
        uv, z = geometry.project(c[None], pose, K)
        u, v = (round(float(x)) for x in uv[0])
        if z[0] <= 0 or not (0 <= u < K.width and 0 <= v < K.height):
            continue
        if abs(float(depth[v, u]) - float(z[0])) <= 0.05 * float(z[0]) + 0.05:
            out.append(name)
    return out


def _draw_changes(rng: np.random.Generator, objects: list[str], surfaces: list[str], cfg: SimPairConfig) -> list[str]:
    """Change specs (see ``rephoto.sim.scene_changes``) on visible movable objects and surfaces."""
    from rephoto.sim.scene_changes import DAMAGE_KINDS

    options = [("remove", o) for o in objects] + [("move", o) for o in objects] + [("damage", s) for s in surfaces]
    if not options:
        return []
    n = int(rng.integers(1, cfg.max_changes + 1))
    specs: list[str] = []
    used: set[str] = set()
    for k in rng.permutation(len(options)):
        kind, target = options[int(k)]
        if target in used:
            continue
        used.add(target)
        if kind == "remove":
            specs.append(f"remove:{target}")
        elif kind == "move":
            dn, de = rng.uniform(-cfg.move_m, cfg.move_m, 2)
            specs.append(f"move:{target}:{dn:.3f},{de:.3f},{rng.uniform(-cfg.move_deg, cfg.move_deg):.1f}")
        else:
            specs.append(f"damage:{target}:{DAMAGE_KINDS[int(rng.integers(len(DAMAGE_KINDS)))]}")
        if len(specs) >= n:
            break
    return specs


def pair_gt_flow(
    target_renderer, current_renderer, pose_t: Pose, K_t: Intrinsics, pose_c: Pose, K_c: Intrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth flow target->current (H×W×2 float32, valid H×W bool) between two scene states.

    The flow follows the target scene's geometry (``gt_flow``: occlusion-checked); where the
    current scene differs (changed pixels in either view, looked up at the flow's end in the
    current view) the flow is marked invalid. Evaluation only.
    """
    from rephoto.sim.groundtruth import changed_pixels, gt_flow

    flow, valid = gt_flow(target_renderer, pose_t, K_t, pose_c, K_c)
    if current_renderer is not target_renderer:
        valid &= ~changed_pixels(target_renderer, current_renderer, pose_t, K_t)
        ch_c = changed_pixels(target_renderer, current_renderer, pose_c, K_c)
        ys, xs = np.nonzero(valid)
        xb = np.clip(np.rint(xs + flow[ys, xs, 0]).astype(np.int64), 0, K_c.width - 1)
        yb = np.clip(np.rint(ys + flow[ys, xs, 1]).astype(np.int64), 0, K_c.height - 1)
        valid[ys[ch_c[yb, xb]], xs[ch_c[yb, xb]]] = False
    flow[~valid] = 0.0
    return flow, valid


# ---- generation -------------------------------------------------------------------------------


def _manifest_matches(path: Path, cfg: SimPairConfig) -> bool:
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return m.get("format") == FORMAT and m.get("config") == cfg.to_dict()


def _viewpoint_jobs(cfg: SimPairConfig) -> Iterator[tuple[str, Any, Any]]:
    """(site name, Site, Viewpoint) for every viewpoint the config covers, in order."""
    from rephoto.sim.sites import get_site

    for site_name in cfg.sites:
        site = get_site(site_name)
        vps = list(site.viewpoints.values())[: cfg.max_viewpoints]
        if not vps:
            log.warning("site %s has no viewpoints; no pairs from it", site_name)
        for vp in vps:
            yield site_name, site, vp


def generate_sim_pairs(
    out_dir: str | Path, config: SimPairConfig = SimPairConfig(), overwrite: bool = False, progress: bool = False
) -> Path:
    """Render posed simulator pairs into ``out_dir`` (layout in the module docstring); returns it.

    Skips the work when ``out_dir`` already holds a manifest of the same config (``overwrite``
    False). Deterministic for a config (same driver). Images are ``config.height×config.width×3``.
    ``progress`` shows a tqdm bar over the viewpoints.
    """
    from tqdm import tqdm

    from rephoto.sim.lighting import get_lighting
    from rephoto.sim.render import Renderer
    from rephoto.sim.scene_changes import parse_change

    cfg = config
    out = Path(out_dir)
    manifest = out / MANIFEST_NAME
    if not overwrite and manifest.is_file() and _manifest_matches(manifest, cfg):
        log.info("sim pairs in %s are up to date", out)
        return out
    (out / "images").mkdir(parents=True, exist_ok=True)
    if cfg.gt_flow:
        (out / EVAL_DIR).mkdir(exist_ok=True)
    K = cfg.intrinsics
    records: list[dict[str, Any]] = []
    base: Renderer | None = None
    base_site = None
    try:
        jobs = tqdm(list(_viewpoint_jobs(cfg)), desc="sim pairs", unit="viewpoint", disable=not progress)
        for job, (site_name, site, vp) in enumerate(jobs):
            rng = np.random.default_rng([cfg.seed, 7, job])
            if base_site != site_name:
                if base is not None:
                    base.close()
                base = Renderer(site, get_lighting(cfg.target_lightings[0]))
                base_site = site_name
            assert base is not None
            specs: list[str] = []
            if rng.random() < cfg.p_change:
                vp_pose = vp.camera_pose()
                objects = _visible_objects(base, vp_pose, K, site.movable)
                specs = _draw_changes(rng, objects, _visible_surfaces(site, base, vp_pose, K), cfg)
            current = Renderer(site, base.lighting, [parse_change(s) for s in specs]) if specs else base
            try:
                records += _render_viewpoint(out, cfg, K, rng, site_name, vp, specs, base, current, len(records))
            finally:
                if current is not base:
                    current.close()
    finally:
        if base is not None:
            base.close()
    if not records:
        raise ConfigError(f"SimPairConfig gave no pairs (sites {cfg.sites}, max_viewpoints {cfg.max_viewpoints})")
    tmp = manifest.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"format": FORMAT, "config": cfg.to_dict(), "pairs": records}, indent=1))
    os.replace(tmp, manifest)
    log.info("wrote %d simulator pairs to %s", len(records), out)
    return out


def _render_viewpoint(
    out: Path, cfg: SimPairConfig, K: Intrinsics, rng: np.random.Generator, site_name: str, vp, specs, base, current, n0
) -> list[dict[str, Any]]:
    from rephoto.sim.lighting import get_lighting

    records = []
    for _ in range(cfg.pairs_per_viewpoint):
        for _attempt in range(8):
            pos_t, yaw_t, pitch_t = _jittered(
                rng, vp.position_ned, vp.yaw, vp.gimbal_pitch, cfg.target_jitter_m, cfg.target_jitter_deg
            )
            pos_c, yaw_c, pitch_c = _jittered(rng, pos_t, yaw_t, pitch_t, cfg.max_offset_m, cfg.max_angle_deg)
            roll_c = math.radians(rng.uniform(-cfg.max_roll_deg, cfg.max_roll_deg))
            pose_t = geometry.camera_pose_from_vehicle(pos_t, yaw_t, pitch_t)
            pose_c = geometry.camera_pose_from_vehicle(pos_c, yaw_c, pitch_c, roll=roll_c)
            flow, valid = pair_gt_flow(base, current, pose_t, K, pose_c, K)
            near = min(float(np.min(base.render_geometry(p, K)[0])) for p in (pose_t, pose_c))
            if valid.mean() >= cfg.min_valid and near >= cfg.min_depth_m:
                break
        else:
            log.warning("%s/%s: no pose pair with %.0f %% valid flow after 8 tries; keeping the last",
                        site_name, vp.name, 100 * cfg.min_valid)
        lit_t = cfg.target_lightings[int(rng.integers(len(cfg.target_lightings)))]
        lits_c = (
            list(cfg.current_lightings)
            if cfg.each_lighting
            else [cfg.current_lightings[int(rng.integers(len(cfg.current_lightings)))]]
        )
        base.set_lighting(get_lighting(lit_t))
        seed_t = int(rng.integers(2**31)) if cfg.noise else None
        img_t = base.render(pose_t, K, noise_seed=seed_t).rgb
        for lit_c in lits_c:
            i = n0 + len(records)
            current.set_lighting(get_lighting(lit_c))
            seed_c = int(rng.integers(2**31)) if cfg.noise else None
            img_c = current.render(pose_c, K, noise_seed=seed_c).rgb
            name_t, name_c = f"images/{i:06d}_target.png", f"images/{i:06d}_current.png"
            write_rgb(out / name_t, img_t)
            write_rgb(out / name_c, img_c)
            gt_name = None
            if cfg.gt_flow:
                gt_name = f"{EVAL_DIR}/{i:06d}.npz"
                np.savez_compressed(out / gt_name, flow=flow.astype(np.float32), valid=valid)
            records.append(
                {
                    "id": i,
                    "site": site_name,
                    "viewpoint": vp.name,
                    "lighting_target": lit_t,
                    "lighting_current": lit_c,
                    "changes": list(specs),
                    "target": name_t,
                    "current": name_c,
                    "K_target": _K_json(K),
                    "K_current": _K_json(K),
                    "pose_target": pose_t.matrix.tolist(),
                    "pose_current": pose_c.matrix.tolist(),
                    "gt_flow_eval_only": gt_name,
                    "valid_fraction": float(valid.mean()),
                }
            )
        log.debug("%s/%s: %d pairs so far", site_name, vp.name, n0 + len(records))
    return records


def benchmark_config(quick: bool) -> SimPairConfig:
    """The controlled sweep ``rephoto bench align`` uses: noon targets, each lighting as current."""
    cfg = SimPairConfig(
        target_lightings=("noon",), current_lightings=ALL_LIGHTINGS, each_lighting=True, pairs_per_viewpoint=1, seed=1
    )
    if quick:
        return replace(cfg, max_viewpoints=2, width=320, height=240)
    return replace(cfg, max_viewpoints=4)
