"""A tiny ray-cast scene for Stage 1 tests: textured planes seen from known poses (NED world)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import skimage.data as skd

from rephoto import geometry as g

K_TEST = g.Intrinsics.from_hfov(320, 240, np.radians(70.0))


@dataclass(frozen=True)
class Plane:
    origin: np.ndarray  # a corner, world NED
    u: np.ndarray  # unit axis along texture columns
    v: np.ndarray  # unit axis along texture rows
    size: tuple[float, float]  # metres along u, v
    texture: np.ndarray  # H×W×3 uint8


def _rgb(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 2:
        a = np.stack([a] * 3, axis=-1)
    return np.ascontiguousarray(a[..., :3]).astype(np.uint8)


def _tile(*imgs: np.ndarray) -> np.ndarray:
    ims = [cv2.resize(_rgb(i), (256, 256), interpolation=cv2.INTER_AREA) for i in imgs]
    ims = [np.ascontiguousarray(i) for i in ims]
    rows = [np.concatenate(ims[i : i + 2], axis=1) for i in range(0, len(ims), 2)]
    return np.concatenate(rows, axis=0)


def site_a() -> list[Plane]:
    """Ground plus a north wall and an east wall, each with distinct photo textures."""
    e = np.eye(3)
    ground = Plane(np.array([-2.0, -2.0, 0.0]), e[0], e[1], (12.0, 12.0),
                   _tile(skd.gravel(), skd.coffee(), skd.chelsea(), skd.grass()))
    north = Plane(np.array([8.0, -2.0, -5.0]), e[1], e[2], (10.0, 5.0),
                  np.concatenate([_rgb(skd.astronaut()), _rgb(cv2.resize(skd.rocket(), (512, 512)))], axis=1))
    east = Plane(np.array([-2.0, 8.0, -5.0]), e[0], e[2], (10.0, 5.0),
                 np.concatenate([_rgb(skd.immunohistochemistry()), _rgb(cv2.resize(skd.cat(), (512, 512)))], axis=1))
    return [ground, north, east]


def site_b() -> list[Plane]:
    """A different (or completely changed) site: other, mirrored textures on a similar layout."""
    e = np.eye(3)
    ground = Plane(np.array([-2.0, -2.0, 0.0]), e[0], e[1], (12.0, 12.0),
                   np.ascontiguousarray(
                       _tile(skd.rocket(), skd.astronaut(), skd.retina(), skd.hubble_deep_field())[:, ::-1]))
    north = Plane(np.array([8.0, -2.0, -5.0]), e[1], e[2], (10.0, 5.0),
                  np.concatenate([_rgb(cv2.resize(skd.coffee(), (512, 512))), _rgb(skd.camera())], axis=1)[:, ::-1])
    east = Plane(np.array([-2.0, 8.0, -5.0]), e[0], e[2], (10.0, 5.0),
                 np.concatenate([_rgb(skd.brick()), _rgb(cv2.resize(skd.chelsea(), (512, 512)))], axis=1)[::-1])
    return [ground, north, east]


def render(planes: list[Plane], pose: g.Pose, K: g.Intrinsics = K_TEST) -> np.ndarray:
    """Ray-cast the planes: H×W×3 uint8 (sky grey where nothing is hit)."""
    h, w = K.height, K.width
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rays_c = np.stack([(xs - K.cx) / K.fx, (ys - K.cy) / K.fy, np.ones_like(xs)], axis=-1)
    rays = rays_c @ pose.R  # world directions (R^T d)
    C = pose.center
    out = np.full((h, w, 3), 170, dtype=np.uint8)
    depth = np.full((h, w), np.inf)
    for p in planes:
        n = np.cross(p.u, p.v)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((p.origin - C) @ n) / denom
        X = C + lam[..., None] * rays
        a = (X - p.origin) @ p.u / p.size[0]
        b = (X - p.origin) @ p.v / p.size[1]
        hit = (lam > 0) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (lam < depth)
        th, tw = p.texture.shape[:2]
        mx = (a * (tw - 1)).astype(np.float32)
        my = (b * (th - 1)).astype(np.float32)
        sampled = cv2.remap(p.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out[hit] = sampled[hit]
        depth[hit] = lam[hit]
    return out


def survey_poses(n: int = 12, offset: float = 0.0) -> list[g.Pose]:
    """Cameras on an arc south-west of the walls, looking at the corner; ``offset`` shifts along the arc."""
    poses = []
    target = np.array([6.0, 6.0, -1.0])
    for i in range(n):
        a = np.radians(-10.0 + (110.0 * (i + offset)) / max(n - 1, 1))
        c = np.array([6.0 - 7.5 * np.cos(a), 6.0 - 7.5 * np.sin(a), -2.0 - 0.3 * np.sin(3 * a)])
        d = target - c
        yaw = float(np.arctan2(d[1], d[0]))
        pitch = float(np.arctan2(-d[2], np.hypot(d[0], d[1])))
        poses.append(g.camera_pose_from_vehicle(c, yaw, pitch))
    return poses


def write_images(planes: list[Plane], poses: list[g.Pose], folder: Path, prefix: str = "img") -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, pose in enumerate(poses):
        p = folder / f"{prefix}{i:03d}.jpg"
        cv2.imwrite(str(p), cv2.cvtColor(render(planes, pose), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        paths.append(p)
    return paths
