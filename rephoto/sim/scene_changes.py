"""Scene changes injected per run: objects added, removed or moved, and damage decals on named surfaces.

Spec grammar (degrees in specs, radians in ``Change``):

- ``remove:<mesh>``
- ``move:<mesh>:<dn>,<de>[,<dyaw_deg>]``  (shift north/east in metres, turn about the vertical axis)
- ``add:<prop>:<n>,<e>[,<yaw_deg>]``     (a catalogue prop standing on the ground plane z = 0)
- ``damage:<surface>:<crack|stain|graffiti>[:<s>,<r>,<size_m>]``  (a decal centred at (s, r) metres
  on a ``Site.surfaces`` entry; defaults: the surface centre, size min(1 m, half the shorter side))

Decals are meshes whose material texture key starts with ``decal:``; the renderer draws them
alpha-blended and ``decal_texture`` makes their RGBA image (procedural, seeded by the spec, so the
same change always looks the same).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cache

import cv2
import numpy as np

from rephoto import geometry
from rephoto.errors import ConfigError
from rephoto.sim import scene
from rephoto.sim.scene import Material, Mesh, Site

KINDS = ("add", "remove", "move", "damage")
DAMAGE_KINDS = ("crack", "stain", "graffiti")
DECAL_PREFIX = "decal:"
_DECAL_PX = 256
_DECAL_OFFSET_M = 0.003  # decals float this far off their surface, toward the viewer


@dataclass(frozen=True)
class Change:
    """One scene change. ``target`` is a mesh (remove/move), a prop (add) or a surface (damage)."""

    kind: str
    target: str
    north: float = 0.0  # move: shift north; add: position north (metres)
    east: float = 0.0
    yaw: float = 0.0  # radians: move: turn; add: heading
    damage: str = ""  # crack | stain | graffiti
    s: float | None = None  # damage centre along the surface's u axis (metres)
    r: float | None = None  # ... and along its v axis
    size_m: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"change kind {self.kind!r} unknown; known: {', '.join(KINDS)}")
        if self.kind == "damage" and self.damage not in DAMAGE_KINDS:
            raise ConfigError(f"damage kind {self.damage!r} unknown; known: {', '.join(DAMAGE_KINDS)}")
        if self.size_m is not None and not self.size_m > 0:
            raise ConfigError(f"damage size must be > 0 m, got {self.size_m}")

    def spec(self) -> str:
        """The change as a spec string (``parse_change(c.spec()) == c`` up to float formatting)."""
        if self.kind == "remove":
            return f"remove:{self.target}"
        if self.kind in ("move", "add"):
            return f"{self.kind}:{self.target}:{self.north:g},{self.east:g},{np.degrees(self.yaw):g}"
        tail = "" if self.s is None else f":{self.s:g},{self.r:g},{self.size_m:g}"
        return f"damage:{self.target}:{self.damage}{tail}"


def _floats(spec: str, text: str, n_min: int, n_max: int) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise ConfigError(f"bad numbers {text!r} in change spec {spec!r}") from None
    if not n_min <= len(vals) <= n_max or not all(np.isfinite(vals)):
        raise ConfigError(f"change spec {spec!r}: expected {n_min}..{n_max} comma-separated numbers, got {text!r}")
    return vals


def parse_change(spec: str) -> Change:
    """Parse one change spec (grammar in the module docstring). Bad syntax -> ConfigError quoting it."""
    parts = spec.strip().split(":")
    kind = parts[0]
    if kind not in KINDS or len(parts) < 2 or not parts[1]:
        raise ConfigError(
            f"bad change spec {spec!r}; expected remove:<mesh> | move:<mesh>:<dn>,<de>[,<dyaw_deg>] | "
            "add:<prop>:<n>,<e>[,<yaw_deg>] | damage:<surface>:<crack|stain|graffiti>[:<s>,<r>,<size_m>]"
        )
    target = parts[1]
    if kind == "remove":
        if len(parts) != 2:
            raise ConfigError(f"bad change spec {spec!r}; expected remove:<mesh>")
        return Change("remove", target)
    if kind in ("move", "add"):
        if len(parts) != 3:
            raise ConfigError(f"bad change spec {spec!r}; expected {kind}:<name>:<n>,<e>[,<yaw_deg>]")
        v = _floats(spec, parts[2], 2, 3)
        return Change(kind, target, north=v[0], east=v[1], yaw=float(np.radians(v[2] if len(v) > 2 else 0.0)))
    if len(parts) not in (3, 4):
        raise ConfigError(f"bad change spec {spec!r}; expected damage:<surface>:<kind>[:<s>,<r>,<size_m>]")
    if parts[2] not in DAMAGE_KINDS:
        raise ConfigError(f"change spec {spec!r}: damage kind must be one of {', '.join(DAMAGE_KINDS)}")
    if len(parts) == 4:
        s, r, size = _floats(spec, parts[3], 3, 3)
        return Change("damage", target, damage=parts[2], s=s, r=r, size_m=size)
    return Change("damage", target, damage=parts[2])


# ---- prop catalogue -------------------------------------------------------------------------


def _cone(name: str, r0: float, r1: float, height: float, material: Material, segments: int = 20) -> Mesh:
    """A truncated cone standing on z = 0 (radius r0 at the base, r1 at the top, z = -height)."""
    ang = np.linspace(0.0, 2 * np.pi, segments + 1)
    c, s = np.cos(ang), np.sin(ang)
    base = np.c_[r0 * c, r0 * s, np.zeros_like(c)]
    top = np.c_[r1 * c, r1 * s, np.full_like(c, -height)]
    slope = (r0 - r1) / height
    nrm = np.c_[c, s, np.full_like(c, -slope)]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    u = ang * r0 / material.tile_m
    uvs = np.concatenate([np.c_[u, np.zeros_like(u)], np.c_[u, np.full_like(u, height / material.tile_m)]])
    n = segments + 1
    faces = np.array([f for i in range(segments) for f in ([i, n + i, i + 1], [i + 1, n + i, n + i + 1])])
    side = Mesh(name, np.concatenate([base, top]), np.concatenate([nrm, nrm]), uvs, faces, material)
    cap_v = np.concatenate([[[0.0, 0.0, -height]], top[:-1]])
    cap_f = np.array([[0, 1 + i, 1 + (i + 1) % segments] for i in range(segments)])
    cap = Mesh(name, cap_v, np.tile([0.0, 0.0, -1.0], (len(cap_v), 1)), cap_v[:, :2] / material.tile_m, cap_f, material)
    return scene.merge(name, [side, cap])


def _prop_crate(name: str) -> Mesh:
    return scene.box(name, (0, 0, -0.35), (0.8, 0.8, 0.7), Material("gravel", 0.6, (0.78, 0.56, 0.34)))


def _prop_barrel(name: str) -> Mesh:
    return scene.cylinder(name, (0, 0, 0), (0, 0, -0.9), 0.3, Material("gravel", 0.5, (0.25, 0.4, 0.85), specular=0.3))


def _prop_cone(name: str) -> Mesh:
    orange = Material("gravel", 0.3, (1.0, 0.42, 0.08), specular=0.2)
    foot = scene.box(name, (0, 0, -0.015), (0.4, 0.4, 0.03), orange)
    return scene.merge(name, [foot, _cone(name, 0.17, 0.03, 0.55, orange)])


def _prop_toolbox(name: str) -> Mesh:
    return scene.box(name, (0, 0, -0.14), (0.55, 0.28, 0.28), Material("gravel", 0.4, (0.9, 0.12, 0.08), specular=0.4))


def _prop_van(name: str) -> Mesh:
    white = Material("gravel", 1.0, (0.92, 0.92, 0.95), specular=0.4)
    body = scene.box(name, (0, 0, -1.25), (4.6, 1.9, 1.9), white)
    return body


PROPS = {
    "crate": _prop_crate,
    "barrel": _prop_barrel,
    "cone": _prop_cone,
    "toolbox": _prop_toolbox,
    "van": _prop_van,
}


def prop_names() -> list[str]:
    return list(PROPS)


def make_prop(prop: str, name: str, north: float, east: float, yaw: float = 0.0) -> Mesh:
    """A catalogue prop standing on the ground plane at (north, east), turned by ``yaw`` radians."""
    try:
        build = PROPS[prop]
    except KeyError:
        raise ConfigError(f"unknown prop {prop!r}; known: {', '.join(PROPS)}") from None
    return build(name).transformed(geometry.rot_z(yaw), np.array([north, east, 0.0]))


# ---- damage decals --------------------------------------------------------------------------


def _smooth_path(rng: np.random.Generator, n_ctrl: int, spread: float) -> np.ndarray:
    """A smooth random curve (K×2, pixel units) through ``n_ctrl`` points, Catmull-Rom sampled."""
    c = _DECAL_PX / 2
    pts = c + rng.uniform(-spread, spread, size=(n_ctrl, 2))
    pts = np.concatenate([pts[:1], pts, pts[-1:]])
    out = []
    for i in range(1, len(pts) - 2):
        p0, p1, p2, p3 = pts[i - 1 : i + 3]
        for t in np.linspace(0, 1, 12, endpoint=False):
            t2, t3 = t * t, t * t * t
            a, b = (2 * p0 - 5 * p1 + 4 * p2 - p3) * t2, (3 * p1 - p0 - 3 * p2 + p3) * t3
            out.append(0.5 * (2 * p1 + (p2 - p0) * t + a + b))
    out.append(pts[-2])
    return np.asarray(out)


def _crack(rng: np.random.Generator) -> np.ndarray:
    img = np.zeros((_DECAL_PX, _DECAL_PX, 4), np.uint8)
    img[..., :3] = (28, 24, 22)
    alpha = np.zeros((_DECAL_PX, _DECAL_PX), np.uint8)
    c = _DECAL_PX / 2

    def branch(p: np.ndarray, heading: float, length: int, width: float) -> None:
        pts = [p.copy()]
        for _ in range(length):
            heading += rng.normal(0, 0.35)
            p = p + 6.0 * np.array([np.cos(heading), np.sin(heading)])
            pts.append(p.copy())
            if width > 2 and rng.random() < 0.08:
                branch(p, heading + rng.choice([-1, 1]) * rng.uniform(0.5, 1.1), length // 2, width * 0.6)
        cv2.polylines(
            alpha,
            [np.round(np.array(pts) * 4).astype(np.int32)],
            False,
            255,
            max(1, round(width)),
            cv2.LINE_AA,
            shift=2,
        )

    h0 = rng.uniform(0, 2 * np.pi)
    for h in (h0, h0 + np.pi + rng.normal(0, 0.3)):
        branch(np.array([c, c]) + rng.normal(0, 4, 2), h, 16, rng.uniform(5, 8))
    img[..., 3] = alpha
    return img


def _stain(rng: np.random.Generator) -> np.ndarray:
    n = _DECAL_PX
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    field = np.zeros((n, n), np.float32)
    for _ in range(9):
        cx, cy = rng.normal(n / 2, n / 9, 2)
        s = rng.uniform(n / 14, n / 6)
        field += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    field += 0.15 * cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 3)
    alpha = np.clip((field - 0.55) * 3.0, 0, 0.9)
    base = np.array(rng.choice([(95, 60, 30), (70, 62, 50), (120, 80, 35)]), np.float32)
    shade = 0.75 + 0.25 * np.clip(field / field.max(), 0, 1)[..., None]
    rgb = np.clip(base * shade, 0, 255)
    return np.dstack([rgb, alpha * 255]).astype(np.uint8)


def _graffiti(rng: np.random.Generator) -> np.ndarray:
    palette = [(220, 30, 40), (30, 70, 220), (30, 180, 60), (245, 210, 20), (200, 40, 200), (15, 15, 15)]
    rgb = np.zeros((_DECAL_PX, _DECAL_PX, 3), np.uint8)
    alpha = np.zeros((_DECAL_PX, _DECAL_PX), np.uint8)
    for k in range(int(rng.integers(2, 5))):
        colour = palette[int(rng.integers(len(palette)))]
        path = _smooth_path(rng, int(rng.integers(4, 7)), _DECAL_PX * 0.38)
        pts = [np.round(path * 4).astype(np.int32)]
        width = int(rng.integers(9, 18)) if k == 0 else int(rng.integers(5, 12))
        cv2.polylines(rgb, pts, False, colour, width, cv2.LINE_AA, shift=2)
        cv2.polylines(alpha, pts, False, 255, width, cv2.LINE_AA, shift=2)
    return np.dstack([rgb, alpha])


_DECAL_MAKERS = {"crack": _crack, "stain": _stain, "graffiti": _graffiti}


@cache
def decal_texture(key: str) -> np.ndarray:
    """RGBA uint8 256×256×4 image of the decal texture ``decal:<kind>:<seed>``."""
    try:
        _, kind, seed = key.split(":")
        maker = _DECAL_MAKERS[kind]
        rng = np.random.default_rng(int(seed))
    except (ValueError, KeyError):
        raise ConfigError(f"bad decal texture key {key!r}; expected decal:<crack|stain|graffiti>:<seed>") from None
    img = maker(rng)
    img.setflags(write=False)
    return img


def _decal_mesh(name: str, surface: scene.Surface, change: Change) -> Mesh:
    u = np.asarray(surface.u_axis, dtype=np.float64)
    v = np.asarray(surface.v_axis, dtype=np.float64)
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    w, h = surface.size
    size = change.size_m if change.size_m is not None else min(1.0, 0.5 * min(w, h))
    s0 = change.s if change.s is not None else w / 2
    r0 = change.r if change.r is not None else h / 2
    # The decal square clipped to the surface, with uvs of the unclipped square.
    lo_s, hi_s = max(0.0, s0 - size / 2), min(w, s0 + size / 2)
    lo_r, hi_r = max(0.0, r0 - size / 2), min(h, r0 + size / 2)
    if hi_s <= lo_s or hi_r <= lo_r:
        raise ConfigError(f"damage {change.spec()!r} lies outside surface {surface.name!r} of size {w}×{h} m")
    sr = np.array([[lo_s, lo_r], [hi_s, lo_r], [hi_s, hi_r], [lo_s, hi_r]])
    n = np.asarray(surface.normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    verts = np.asarray(surface.origin) + sr[:, :1] * u + sr[:, 1:] * v + _DECAL_OFFSET_M * n
    uvs = (sr - [s0 - size / 2, r0 - size / 2]) / size
    seed = zlib.crc32(change.spec().encode())
    material = Material(f"{DECAL_PREFIX}{change.damage}:{seed}", 1.0, specular=0.0)
    return Mesh(name, verts, np.tile(n, (4, 1)), uvs, np.array([[0, 1, 2], [0, 2, 3]]), material, cast_shadow=False)


def is_decal(mesh: Mesh) -> bool:
    return mesh.material.texture.startswith(DECAL_PREFIX)


# ---- applying changes -----------------------------------------------------------------------


def _check_mesh(site: Site, name: str, change: Change, meshes: list[Mesh]) -> int:
    names = [m.name for m in meshes]
    allowed = list(site.movable) if site.movable else names
    if name not in names or name not in allowed:
        raise ConfigError(
            f"change {change.spec()!r}: unknown object {name!r} in site {site.name!r}; known: {', '.join(allowed)}"
        )
    return names.index(name)


def apply_changes(site: Site, changes: Sequence[Change]) -> Site:
    """The site with ``changes`` applied in order (a new Site; the input is not modified).

    Added props are named ``added_<prop>_<i>`` (i: the change's index) and become movable; decals
    are named ``damage:<surface>:<kind>:<i>``.
    """
    meshes = list(site.meshes)
    movable = list(site.movable)
    for i, ch in enumerate(changes):
        if ch.kind == "remove":
            meshes.pop(_check_mesh(site, ch.target, ch, meshes))
        elif ch.kind == "move":
            k = _check_mesh(site, ch.target, ch, meshes)
            lo, hi = meshes[k].bounds
            c = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
            R = geometry.rot_z(ch.yaw)
            meshes[k] = meshes[k].transformed(R, c + [ch.north, ch.east, 0.0] - R @ c)
        elif ch.kind == "add":
            name = f"added_{ch.target}_{i}"
            meshes.append(make_prop(ch.target, name, ch.north, ch.east, ch.yaw))
            movable.append(name)
        else:
            if ch.target not in site.surfaces:
                raise ConfigError(
                    f"change {ch.spec()!r}: unknown surface {ch.target!r} in site {site.name!r}; "
                    f"known: {', '.join(site.surfaces) or '(none)'}"
                )
            meshes.append(_decal_mesh(f"damage:{ch.target}:{ch.damage}:{i}", site.surfaces[ch.target], ch))
    return replace(site, meshes=tuple(meshes), movable=tuple(movable))
