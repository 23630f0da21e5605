"""``rephoto bench change``: change detection against the simulator's ground-truth change masks.

For each site viewpoint a target photo is rendered under ``noon``. The same view is rendered with
scene changes (a damage decal on a visible surface, a visible movable object removed, a crate added
on visible ground) under each test lighting, plus once with no changes (false alarms from lighting
alone). Two ways of getting the new photo onto the target's grid:

- ``same_pose``: the new photo is taken from exactly the target pose (valid everywhere);
- ``dis``: the new photo's pose is perturbed (about 10 cm, 0.5°) and warped back with the flow of
  ``stage2.align.align_images(..., method=dis)``, with the warp's invalid areas masked.

Ground truth is ``sim.groundtruth.change_mask`` in the target view. Metrics are pixel-level precision,
recall, IoU and F1 (summed over the views), for ``rephoto.change.detect_changes`` and for plain
absolute differencing with an Otsu threshold; ``false_alarm`` is the fraction of pixels flagged on
the unchanged views.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rephoto import change as change_mod
from rephoto import geometry
from rephoto.bench.common import write_results
from rephoto.errors import check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.groundtruth import change_mask
from rephoto.sim.lighting import get_lighting
from rephoto.sim.render import Renderer
from rephoto.sim.scene import Site
from rephoto.sim.scene_changes import Change, parse_change
from rephoto.sim.sites import get_site

log = logging.getLogger(__name__)

DAMAGE_CYCLE = ("graffiti", "stain", "crack")


@dataclass(frozen=True, kw_only=True)
class BenchChangeConfig:
    """``bench change``: the sites, views per site, lightings, alignments and the image size."""

    sites: tuple[str, ...] = ("yard", "campus", "indoor")
    viewpoints_per_site: int = 8
    lightings: tuple[str, ...] = ("noon", "morning", "overcast", "dusk", "night")
    alignments: tuple[str, ...] = ("same_pose", "dis")
    width: int = 480
    height: int = 360
    hfov_deg: float = 70.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"sites": bool(self.sites), "viewpoints_per_site": self.viewpoints_per_site >= 1,
                            "lightings": bool(self.lightings), "alignments": bool(self.alignments),
                            "width": self.width >= 1, "height": self.height >= 1,
                            "hfov_deg": 0.0 < self.hfov_deg < 180.0})


QUICK = BenchChangeConfig(sites=("yard", "indoor"), viewpoints_per_site=3, lightings=("noon", "morning", "dusk"))


def _visible_fraction(ids: np.ndarray, names: list[str], mesh: str) -> float:
    idx = [i for i, n in enumerate(names) if n == mesh]
    return float(np.isin(ids, idx).mean()) if idx else 0.0


def scene_changes(site: Site, pose: Pose, K: Intrinsics, index: int, renderer: Renderer | None = None) -> list[Change]:
    """Up to three changes visible from this view: damage, a removal, an added crate.

    ``renderer``: one of this site without changes, to reuse (else one is made).
    """
    out: list[Change] = []
    if renderer is None:
        with Renderer(site, get_lighting("noon")) as r:
            return scene_changes(site, pose, K, index, r)
    depth, ids = renderer.render_geometry(pose, K)
    names = renderer.object_names
    W, H = K.width, K.height
    # damage: the surface whose centre is nearest the image centre and unoccluded
    best = None
    for name, s in site.surfaces.items():
        w, h = s.size
        c = np.asarray(s.origin) + w / 2 * np.asarray(s.u_axis) + h / 2 * np.asarray(s.v_axis)
        uv, z = geometry.project(c[None], pose, K)
        u, v, z = float(uv[0, 0]), float(uv[0, 1]), float(z[0])
        if not (z > 0.5 and 0.15 * W < u < 0.85 * W and 0.15 * H < v < 0.85 * H):
            continue
        if abs(float(depth[round(v), round(u)]) - z) > 0.05 * z:
            continue
        d = (u - W / 2) ** 2 + (v - H / 2) ** 2
        if best is None or d < best[0]:
            best = (d, name, min(w, h), z)
    if best is not None:
        size = min(1.2, 0.6 * best[2], 0.25 * best[3])
        out.append(parse_change(f"damage:{best[1]}:{DAMAGE_CYCLE[index % 3]}"))
        if size < 0.3:
            out.pop()
    # remove: the most visible movable object (0.3 %..25 % of the frame)
    fracs = sorted(((_visible_fraction(ids, names, m), m) for m in site.movable), reverse=True)
    for f, m in fracs:
        if 0.003 < f < 0.25:
            out.append(parse_change(f"remove:{m}"))
            break
    # add: a crate on the ground 3..15 m ahead, low in the frame
    for v in (0.85 * H, 0.75 * H, 0.65 * H):
        for u in (0.3 * W, 0.7 * W, 0.5 * W):
            z = float(depth[int(v), int(u)])
            if not np.isfinite(z):
                continue
            p = geometry.backproject(np.array([[u, v]]), np.array([z]), pose, K)[0]
            dist = float(np.linalg.norm(p - pose.center))
            if abs(p[2]) < 0.02 and 3.0 < dist < 15.0:
                out.append(parse_change(f"add:crate:{p[0]:.2f},{p[1]:.2f}"))
                return out
    return out


def _perturbed(pose: Pose, rng: np.random.Generator) -> Pose:
    """The pose moved about 6 cm per axis and turned about 0.3° per axis (fixed by the generator)."""
    a = rng.normal(0, 0.005, 3)
    dR = geometry.rot_x(a[0]) @ geometry.rot_y(a[1]) @ geometry.rot_z(a[2])
    return Pose.from_center(dR @ pose.R, pose.center + rng.normal(0, 0.06, 3))


class _Acc:
    def __init__(self) -> None:
        self.tp = self.fp = self.fn = 0.0
        self.fa_px = 0.0
        self.fa_n = 0.0
        self.seconds = 0.0
        self.calls = 0
        self.n = 0

    def add(self, pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, changed: bool) -> None:
        p, g = pred & valid, gt & valid
        if changed:
            self.tp += float((p & g).sum())
            self.fp += float((p & ~g).sum())
            self.fn += float((~p & g).sum())
            self.n += 1
        else:
            self.fa_px += float(p.sum())
            self.fa_n += float(valid.sum())

    def row(self) -> dict:
        prec = self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0
        rec = self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0
        iou = self.tp / (self.tp + self.fp + self.fn) if self.tp + self.fp + self.fn else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        fa = self.fa_px / self.fa_n if self.fa_n else 0.0
        return {
            "precision": prec,
            "recall": rec,
            "iou": iou,
            "f1": f1,
            "false_alarm": fa,
            "views": self.n,
            "ms": 1000 * self.seconds / self.calls if self.calls else None,
        }


def run(out_dir: Path, *, quick: bool = False, config: BenchChangeConfig | None = None) -> list[dict]:
    """Run the benchmark, write ``change.json``/``change.md`` into out_dir, return the rows."""
    cfg = config or (QUICK if quick else BenchChangeConfig())
    K = Intrinsics.from_hfov(cfg.width, cfg.height, np.radians(cfg.hfov_deg))
    rng = np.random.default_rng(cfg.seed)
    acc: dict[tuple[str, str, str, str], _Acc] = {}
    dis = None
    if "dis" in cfg.alignments:
        from rephoto.stage2.methods import make_method

        dis = make_method("dis")
    t_start = time.perf_counter()
    from rephoto.stage2.align import align_images

    views = 0
    for site_name in cfg.sites:
        site = get_site(site_name)
        vps = list(site.viewpoints.values())[: cfg.viewpoints_per_site]
        with Renderer(site, get_lighting("noon")) as plain:
            for i, vp in enumerate(tqdm(vps, desc=f"bench change {site_name}", unit="view")):
                pose = vp.camera_pose()
                chs = scene_changes(site, pose, K, i, plain)
                if not chs:
                    log.info("%s/%s: no visible change candidates, skipped", site_name, vp.name)
                    continue
                views += 1
                gt = change_mask(site, chs, pose, K)
                plain.set_lighting(get_lighting("noon"))
                target = plain.render(pose, K, noise_seed=cfg.seed + 1).rgb
                with Renderer(site, get_lighting("noon"), chs) as changed_r:
                    for light in cfg.lightings:
                        plain.set_lighting(get_lighting(light))
                        changed_r.set_lighting(get_lighting(light))
                        for align in cfg.alignments:
                            cur_pose = pose if align == "same_pose" else _perturbed(pose, rng)
                            for changed in (True, False):
                                r = changed_r if changed else plain
                                cur = r.render(cur_pose, K, noise_seed=cfg.seed + 2).rgb
                                if align == "same_pose":
                                    aligned, valid = cur, np.ones(gt.shape, bool)
                                else:
                                    res = align_images(target, cur, dis)
                                    aligned, valid = change_mod.warp_to_target(cur, res.flow)
                                t0 = time.perf_counter()
                                ours = change_mod.detect_changes(target, aligned, valid)
                                dt = time.perf_counter() - t0
                                base = change_mod.difference_baseline(target, aligned, valid)
                                g = gt if changed else np.zeros_like(gt)
                                for method, pred in (("ours", ours.mask), ("absdiff_otsu", base)):
                                    a = acc.setdefault((site_name, light, align, method), _Acc())
                                    a.add(pred, g, valid, changed)
                                    if method == "ours":
                                        a.seconds += dt
                                        a.calls += 1
    rows = []
    for (site_name, light, align, method), a in acc.items():
        rows.append({"site": site_name, "lighting": light, "alignment": align, "method": method, **a.row()})
    for align in cfg.alignments:
        for method in ("ours", "absdiff_otsu"):
            total = _Acc()
            for (_, _, al, m), a in acc.items():
                if al == align and m == method:
                    for k in ("tp", "fp", "fn", "fa_px", "fa_n", "n", "seconds", "calls"):
                        setattr(total, k, getattr(total, k) + getattr(a, k))
            if total.n:
                rows.append({"site": "all", "lighting": "all", "alignment": align, "method": method, **total.row()})
    cmd = "rephoto bench change" + (" --quick" if quick else "")
    extra = {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
        "seconds": time.perf_counter() - t_start,
        "target_lighting": "noon",
        "views": views,
    }
    cols = ["site", "lighting", "alignment", "method", "precision", "recall", "iou", "f1", "false_alarm", "views", "ms"]
    write_results("change", cmd, rows, Path(out_dir), columns=cols, extra=extra)
    return rows
