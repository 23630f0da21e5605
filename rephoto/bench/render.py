"""`rephoto bench render`: renderer milliseconds per frame on each site, and a README gallery.

Per site the benchmark renders ``frames`` poses (the site's viewpoints in turn, each jittered by a
seeded offset as a hovering drone would be) at noon with and without sun shadows, at noon with
shadows but no anti-aliasing, and at night with lit fixtures and sensor noise. It reports the median
and 90th percentile wall-clock time of a full ``Renderer.render`` call (RGB + depth read back), after
one warm-up frame that loads the textures, plus the process CPU time per frame (llvmpipe renders
on every core, so CPU time divided by the core count is what an idle machine would take).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rephoto import geometry
from rephoto.bench.common import write_results
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.lighting import get_lighting
from rephoto.sim.render import RenderConfig, Renderer
from rephoto.sim.scene import Site

log = logging.getLogger(__name__)

COMMAND = "rephoto bench render"
TARGET_MEDIAN_MS = 30.0
HFOV_DEG = 70.0
# lighting, shadows, sensor noise, anti-aliasing (None: the renderer's default)
_CASES = (
    ("noon", True, False, None),
    ("noon", False, False, None),
    ("noon", True, False, False),
    ("night", True, True, None),
)
COLUMNS = (
    "site",
    "lighting",
    "shadows",
    "noise",
    "msaa",
    "aa",
    "triangles",
    "width",
    "height",
    "frames",
    "median_ms",
    "p90_ms",
    "cpu_ms",
    "warmup_ms",
    "within_target",
)


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def bench_poses(site: Site, n: int, seed: int = 0) -> list[Pose]:
    """``n`` camera poses: the site's viewpoints in turn, each jittered (±0.3 m, ±3°) by a seeded rng."""
    rng = np.random.default_rng(seed)
    vps = list(site.viewpoints.values())
    if not vps:
        return [geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -2.0]), 0.0, 0.0)] * n
    poses = []
    for i in range(n):
        vp = vps[i % len(vps)]
        pos = np.asarray(vp.position_ned, dtype=np.float64) + rng.uniform(-0.3, 0.3, 3)
        yaw = vp.yaw + math.radians(rng.uniform(-3, 3))
        pitch = vp.gimbal_pitch + math.radians(rng.uniform(-3, 3))
        poses.append(geometry.camera_pose_from_vehicle(pos, yaw, pitch))
    return poses


def _time_site(site: Site, K: Intrinsics, frames: int) -> list[dict]:
    rows = []
    poses = bench_poses(site, frames)
    for lighting, shadows, noise, aa in _CASES:
        cfg = RenderConfig(shadows=shadows, fxaa=aa)
        with Renderer(site, get_lighting(lighting), (), cfg) as r:
            t0 = time.perf_counter()
            r.render(poses[0], K, noise_seed=0 if noise else None)
            warm = 1000 * (time.perf_counter() - t0)
            ms = []
            cpu0 = _cpu_s()
            for i, pose in enumerate(poses):
                t0 = time.perf_counter()
                r.render(pose, K, noise_seed=i if noise else None)
                ms.append(1000 * (time.perf_counter() - t0))
            cpu_ms = 1000 * (_cpu_s() - cpu0) / len(poses)
            gl = r.gl_renderer
            tris = r.triangles
            r_msaa = r.msaa
            r_aa = f"msaa{r.msaa}" if r.msaa else ("silhouette" if r.fxaa else "none")
        med = float(np.median(ms))
        rows.append(
            {
                "site": site.name,
                "lighting": lighting,
                "shadows": shadows,
                "noise": noise,
                "msaa": r_msaa,
                "aa": r_aa,
                "triangles": tris,
                "width": K.width,
                "height": K.height,
                "frames": frames,
                "median_ms": med,
                "p90_ms": float(np.percentile(ms, 90)),
                "cpu_ms": cpu_ms,
                "warmup_ms": warm,
                "within_target": bool(med <= TARGET_MEDIAN_MS),
                "gl_renderer": gl,
            }
        )
        log.info("render %s %s shadows=%s: median %.1f ms", site.name, lighting, shadows, med)
    return rows


def run(
    out_dir: Path, *, sites: Sequence[str] | None = None, frames: int = 30, width: int = 640, height: int = 480
) -> list[dict]:
    """Time the renderer on each site (all when ``sites`` is None); write render.json/.md under ``out_dir``."""
    from rephoto.sim.sites import get_site, site_names

    names = list(sites) if sites else site_names()
    K = Intrinsics.from_hfov(width, height, math.radians(HFOV_DEG))
    rows: list[dict] = []
    for name in names:
        rows += _time_site(get_site(name), K, max(1, int(frames)))

    extra = {
        "target_median_ms": TARGET_MEDIAN_MS,
        "cpu_count": os.cpu_count(),
        "gl_renderer": rows[0]["gl_renderer"] if rows else "",
        "load_average": os.getloadavg()[0],
        "note": "wall-clock per Renderer.render call (RGB + depth read back); cpu_ms is process CPU time "
        "per frame over all llvmpipe threads; the warm-up frame (texture upload) is excluded",
    }
    write_results("render", COMMAND, rows, out_dir, columns=COLUMNS, extra=extra)
    return rows
