"""Building blocks shared by the sites: a site builder, textured faces, and furniture/props.

All positions are local NED (x north, y east, z down, metres; ground at z = 0). A "face" is a
single-sided textured rectangle whose normal ``right × up`` points toward the viewer; its texture
is upright (image row 0 along the face's top edge).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np

from rephoto import geometry
from rephoto.sim import textures
from rephoto.sim.scene import LightFixture, Material, Mesh, Site, Surface, Viewpoint, box, cylinder, merge

N = np.array([1.0, 0.0, 0.0])
E = np.array([0.0, 1.0, 0.0])
UP = np.array([0.0, 0.0, -1.0])
DECAL_OFFSET_M = 0.01  # decals sit this far in front of the surface they are stuck on


def _v(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).reshape(3)


# ---- geometry ----------------------------------------------------------------------------------


def face(
    name: str,
    center,
    right,
    up,
    size: tuple[float, float],
    material: Material,
    *,
    fit: bool = False,
    cast_shadow: bool = True,
) -> Mesh:
    """A w×h rectangle centred at ``center`` spanned by unit vectors ``right`` and ``up``.

    The texture is upright: u runs left→right, v runs top→bottom, in metres / ``material.tile_m``,
    or over exactly one texture image when ``fit`` (posters, signs, gauges).
    """
    c, r, u = _v(center), _v(right), _v(up)
    w, h = size
    bl = c - r * w / 2 - u * h / 2
    corners = np.array([bl, bl + r * w, bl + r * w + u * h, bl + u * h])
    n = np.cross(r, u)
    n /= np.linalg.norm(n)
    if fit:
        uvs = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    else:
        uvs = np.array([[0.0, h], [w, h], [w, 0.0], [0.0, 0.0]]) / material.tile_m
    return Mesh(name, corners, np.tile(n, (4, 1)), uvs, np.array([[0, 1, 2], [0, 2, 3]]), material, cast_shadow)


def disk(name: str, center, right, up, radius: float, material: Material, *, segments: int = 32) -> Mesh:
    """A flat disc facing ``right × up`` with one texture image mapped onto its inscribed circle."""
    c, r, u = _v(center), _v(right), _v(up)
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = c + radius * (np.cos(a)[:, None] * r + np.sin(a)[:, None] * u)
    verts = np.concatenate([c[None], ring])
    uvs = np.concatenate([[[0.5, 0.5]], np.c_[0.5 + 0.5 * np.cos(a), 0.5 - 0.5 * np.sin(a)]])
    n = np.cross(r, u)
    faces = np.array([[0, 1 + i, 1 + (i + 1) % segments] for i in range(segments)])
    return Mesh(name, verts, np.tile(n / np.linalg.norm(n), (len(verts), 1)), uvs, faces, material)


def block(
    name: str,
    x: float,
    y: float,
    size: tuple[float, float, float],
    material: Material,
    *,
    z0: float = 0.0,
    yaw: float = 0.0,
) -> Mesh:
    """A box of (north, east, height) extents standing on the level z = z0 (its bottom)."""
    return box(name, (x, y, z0 - size[2] / 2), size, material, yaw=yaw)


def post(
    name: str,
    x: float,
    y: float,
    height: float,
    radius: float,
    material: Material,
    *,
    z0: float = 0.0,
    segments: int = 16,
) -> Mesh:
    """A vertical cylinder standing on z = z0."""
    return cylinder(name, (x, y, z0), (x, y, z0 - height), radius, material, segments=segments)


def aim(name: str, description: str, eye, target) -> Viewpoint:
    """A viewpoint at ``eye`` whose optical axis points at ``target`` (yaw and gimbal pitch from the ray)."""
    e, t = _v(eye), _v(target)
    d = t - e
    yaw = float(np.arctan2(d[1], d[0]))
    pitch = float(np.arctan2(-d[2], np.hypot(d[0], d[1])))
    return Viewpoint(name, description, (float(e[0]), float(e[1]), float(e[2])), yaw, pitch)


def surface_of(name: str, center, right, up, size: tuple[float, float]) -> Surface:
    """The paintable surface matching ``face(...)`` with the same arguments (origin at its bottom-left)."""
    c, r, u = _v(center), _v(right), _v(up)
    o = c - r * size[0] / 2 - u * size[1] / 2
    n = np.cross(r, u)
    n /= np.linalg.norm(n)
    t3 = lambda v: tuple(float(x) for x in v)  # noqa: E731
    return Surface(name, t3(o), t3(r), t3(u), (float(size[0]), float(size[1])), t3(n))


# ---- the site builder --------------------------------------------------------------------------


@dataclass
class SiteBuilder:
    """Accumulates a site's meshes, surfaces, fixtures and viewpoints; hands out unique texture seeds."""

    name: str
    seed: int
    meshes: list[Mesh] = field(default_factory=list)
    surfaces: dict[str, Surface] = field(default_factory=dict)
    fixtures: list[LightFixture] = field(default_factory=list)
    viewpoints: dict[str, Viewpoint] = field(default_factory=dict)
    movable: list[str] = field(default_factory=list)
    _n: int = 0

    def tex(self, family: str, size: int | None = None) -> str:
        """A fresh procedural texture key: every call gives a different image."""
        self._n += 1
        return textures.key(family, self.seed * 1000 + self._n, size)

    def mat(self, family: str, tile_m: float = 1.0, *, size: int | None = None, **kw) -> Material:
        return Material(self.tex(family, size), tile_m=tile_m, **kw)

    def add(self, *meshes: Mesh, movable: bool = False) -> None:
        for m in meshes:
            if any(o.name == m.name for o in self.meshes):
                raise ValueError(f"site {self.name}: duplicate mesh name {m.name!r}")
            self.meshes.append(m)
            if movable:
                self.movable.append(m.name)

    def add_face(
        self,
        name: str,
        center,
        right,
        up,
        size,
        material: Material,
        *,
        fit: bool = False,
        surface: bool = False,
        movable: bool = False,
        offset: float = 0.0,
        cast_shadow: bool = True,
    ) -> Mesh:
        """Add a face (optionally pushed ``offset`` m toward the viewer) and, if asked, its Surface."""
        n = np.cross(_v(right), _v(up))
        c = _v(center) + offset * n / np.linalg.norm(n)
        m = face(name, c, right, up, size, material, fit=fit, cast_shadow=cast_shadow)
        self.add(m, movable=movable)
        if surface:
            self.surfaces[name] = surface_of(name, c, right, up, size)
        return m

    def decal(
        self,
        name: str,
        center,
        normal,
        size,
        material: Material,
        *,
        fit: bool = True,
        surface: bool = False,
        movable: bool = False,
        cast_shadow: bool = True,
    ) -> Mesh:
        """An upright face (poster, sign, door leaf) facing horizontal ``normal``, texture upright."""
        n = _v(normal) / np.linalg.norm(_v(normal))
        return self.add_face(
            name,
            center,
            np.cross(UP, n),
            UP,
            size,
            material,
            fit=fit,
            surface=surface,
            movable=movable,
            cast_shadow=cast_shadow,
        )

    def wall(
        self,
        prefix: str,
        start,
        along,
        up,
        length: float,
        height: float,
        family: str,
        *,
        panel_m: float = 4.0,
        size: int | None = None,
        z_offset: float = 0.0,
        surfaces: bool = True,
        tint=(1.0, 1.0, 1.0),
    ) -> list[str]:
        """A wall from ``start`` (its bottom end) along ``along``, cut into panels each with its own texture.

        The visible side is ``along × up``. Returns the panel names (each also a Surface).
        """
        s, a, u = _v(start), _v(along), _v(up)
        k = max(1, round(length / panel_m))
        pw = length / k
        names = []
        for i in range(k):
            name = f"{prefix}_{i + 1}"
            c = s + a * (pw * (i + 0.5)) + u * (height / 2 + z_offset)
            mat = Material(self.tex(family, size), tile_m=max(pw, height), tint=tint)
            self.add_face(name, c, a, u, (pw, height), mat, surface=surfaces)
            names.append(name)
        return names

    def ground(
        self,
        prefix: str,
        x0: float,
        x1: float,
        y0: float,
        y1: float,
        family: str,
        *,
        tile: float,
        size: int | None = None,
        z: float = 0.0,
        surfaces: bool = False,
    ) -> list[str]:
        """Horizontal ground tiles (seen from above) over [x0, x1]×[y0, y1], each its own texture."""
        nx, ny = max(1, round((x1 - x0) / tile)), max(1, round((y1 - y0) / tile))
        dx, dy = (x1 - x0) / nx, (y1 - y0) / ny
        names = []
        for i in range(nx):
            for j in range(ny):
                name = f"{prefix}_{i}_{j}"
                c = (x0 + dx * (i + 0.5), y0 + dy * (j + 0.5), z)
                # seen from above, right = east and up = north gives a normal of E × N = -z (up).
                mat = Material(self.tex(family, size), tile_m=max(dx, dy))
                self.add_face(name, c, E, N, (dy, dx), mat, surface=surfaces, cast_shadow=False)
                names.append(name)
        return names

    def lamp(
        self,
        name: str,
        position,
        *,
        size=(0.3, 1.2, 0.08),
        intensity: float = 0.3,
        radius_m: float = 3.5,
        color=(1.0, 0.92, 0.8),
    ) -> None:
        """A glowing luminaire box with its LightFixture just below it."""
        p = _v(position)
        self.add(
            box(
                name,
                tuple(p),
                size,
                Material("plaster:1@64", tile_m=1.0, tint=(1.25, 1.25, 1.2), emissive=0.9),
                cast_shadow=False,
            )
        )
        q = p + np.array([0.0, 0.0, size[2] / 2 + 0.05])
        self.fixtures.append(LightFixture(name, tuple(float(v) for v in q), color, intensity, radius_m))

    def manholes(self, positions: list[tuple[float, float]]) -> None:
        """Manhole covers flush with the ground, each a named surface (``manhole_1``, ...)."""
        for k, (x, y) in enumerate(positions):
            self.add_face(
                f"manhole_{k + 1}", (x, y, -0.005), E, N, (0.9, 0.9), self.mat("manhole"),
                fit=True, cast_shadow=False, surface=True,
            )

    def view(self, name: str, description: str, eye, target) -> None:
        self.viewpoints[name] = aim(name, description, eye, target)

    def build(self, description: str, bounds_min, bounds_max, *, indoor: bool, geo_origin: tuple[float, float, float],
              yaw: float = 0.0) -> Site:
        """The finished site at ``geo_origin`` (latitude, longitude, altitude AMSL of its NED origin), optionally
        turned by ``yaw`` (radians, about the down axis through home)."""
        site = Site(
            name=self.name,
            description=description,
            meshes=tuple(self.meshes),
            viewpoints=dict(self.viewpoints),
            surfaces=dict(self.surfaces),
            fixtures=tuple(self.fixtures),
            bounds_min=tuple(float(v) for v in bounds_min),
            bounds_max=tuple(float(v) for v in bounds_max),
            indoor=indoor,
            geo_origin=geo_origin,
            movable=tuple(self.movable),
        )
        return rotated(site, yaw) if yaw else site


def rotated(site: Site, yaw: float) -> Site:
    """``site`` turned by ``yaw`` about the down axis through home (multiples of 90° keep the bounds tight)."""
    R = geometry.rot_z(yaw)
    t3 = lambda v: tuple(float(x) for x in v)  # noqa: E731
    meshes = tuple(m.transformed(R, np.zeros(3)) for m in site.meshes)
    vps = {
        k: replace(v, position_ned=t3(R @ v.position_ned), yaw=float(geometry.wrap_angle(v.yaw + yaw)))
        for k, v in site.viewpoints.items()
    }
    surfs = {
        k: replace(
            s, origin=t3(R @ s.origin), u_axis=t3(R @ s.u_axis), v_axis=t3(R @ s.v_axis), normal=t3(R @ s.normal)
        )
        for k, s in site.surfaces.items()
    }
    fixtures = tuple(replace(f, position_ned=t3(R @ f.position_ned)) for f in site.fixtures)
    lo, hi = np.asarray(site.bounds_min), np.asarray(site.bounds_max)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]) @ R.T
    return replace(
        site,
        meshes=meshes,
        viewpoints=vps,
        surfaces=surfs,
        fixtures=fixtures,
        bounds_min=t3(np.round(corners.min(0), 9)),
        bounds_max=t3(np.round(corners.max(0), 9)),
    )


# ---- props -------------------------------------------------------------------------------------


def gauge(b: SiteBuilder, name: str, center, normal, *, radius: float = 0.15, stem_to=None) -> None:
    """A dial gauge: a steel case with the printed dial on its front, optionally on a stem pipe."""
    c, n = _v(center), _v(normal) / np.linalg.norm(_v(normal))
    right = np.cross(UP, n) if abs(n[2]) < 0.9 else E
    right /= np.linalg.norm(right)
    up = np.cross(n, right)
    case = cylinder(
        f"{name}_case",
        tuple(c - n * 0.06),
        tuple(c),
        radius * 1.08,
        Material("metal:7", tile_m=0.3, tint=(0.8, 0.8, 0.8)),
        segments=24,
    )
    dial = disk(f"{name}_dial", c + n * 0.003, right, up, radius, Material(b.tex("gauge"), tile_m=1.0, specular=0.3))
    b.add(case, dial)
    if stem_to is not None:
        b.add(
            cylinder(
                f"{name}_stem",
                tuple(c - n * 0.06),
                tuple(_v(stem_to)),
                0.02,
                Material("metal:8", tile_m=0.3),
                segments=8,
            )
        )


def crate(
    b: SiteBuilder, name: str, x: float, y: float, size, *, z0: float = 0.0, yaw: float = 0.0, movable: bool = True
) -> None:
    b.add(block(name, x, y, size, b.mat("cardboard", tile_m=max(size) * 1.1), z0=z0, yaw=yaw), movable=movable)


def barrel(b: SiteBuilder, name: str, x: float, y: float, *, color=None, movable: bool = True) -> None:
    mat = Material(b.tex("steel"), tile_m=0.9, tint=color or (1.0, 1.0, 1.0))
    b.add(post(name, x, y, 0.9, 0.29, mat, segments=20), movable=movable)


def pallet(
    b: SiteBuilder, name: str, x: float, y: float, *, z0: float = 0.0, yaw: float = 0.0, movable: bool = True
) -> None:
    b.add(block(name, x, y, (1.2, 0.8, 0.14), b.mat("wood", tile_m=1.2), z0=z0, yaw=yaw), movable=movable)


def rack(
    b: SiteBuilder,
    prefix: str,
    x0: float,
    x1: float,
    y: float,
    depth: float,
    levels=(0.15, 1.5, 2.85),
    height: float = 4.0,
) -> list[tuple[float, float, float]]:
    """Pallet racking from x0 to x1 centred on east coordinate ``y``; returns shelf-top centres per bay."""
    upright = Material("metal:21", tile_m=1.0, tint=(0.35, 0.45, 0.9))
    beam = Material("metal:22", tile_m=1.0, tint=(1.2, 0.6, 0.2))
    bays = max(1, round((x1 - x0) / 2.7))
    bw = (x1 - x0) / bays
    parts, tops = [], []
    for i in range(bays + 1):
        for dy in (-depth / 2, depth / 2):
            parts.append(block(f"{prefix}_u{i}{dy > 0}", x0 + i * bw, y + dy, (0.08, 0.08, height), upright))
    b.add(merge(f"{prefix}_uprights", parts))
    beams, decks = [], []
    for i in range(bays):
        xc = x0 + bw * (i + 0.5)
        for lv in levels:
            for dy in (-depth / 2, depth / 2):
                beams.append(block(f"{prefix}_b{i}{lv}{dy}", xc, y + dy, (bw - 0.08, 0.06, 0.12), beam, z0=-lv))
            decks.append(
                block(
                    f"{prefix}_d{i}{lv}",
                    xc,
                    y,
                    (bw - 0.1, depth - 0.08, 0.03),
                    Material(b.tex("wood", 256), tile_m=1.5),
                    z0=-lv - 0.12,
                )
            )
            tops.append((xc, y, -lv - 0.15))
    b.add(merge(f"{prefix}_beams", beams))
    for k, d in enumerate(decks):
        b.add(Mesh(f"{prefix}_deck_{k + 1}", d.vertices, d.normals, d.uvs, d.faces, d.material))
    return tops


def cabinet(b: SiteBuilder, name: str, center_floor, facing, size=(1.0, 0.5, 2.0)) -> str:
    """An electrical cabinet (width, depth, height) on the floor, its panel front facing ``facing``."""
    f = _v(facing) / np.linalg.norm(_v(facing))
    w, d, h = size
    c = _v(center_floor) + np.array([0.0, 0.0, -h / 2])
    yaw = float(np.arctan2(f[1], f[0]))
    b.add(box(f"{name}_body", tuple(c), (d, w, h), Material("metal:31", tile_m=1.0, tint=(0.85, 0.85, 0.82)), yaw=yaw))
    front = f"{name}_front"
    b.decal(front, c + f * (d / 2 + 0.005), f, (w * 0.94, h * 0.94), b.mat("panel"), surface=True)
    return front


def pipe(b: SiteBuilder, name: str, p0, p1, radius: float, material: Material, *, flanges: bool = True) -> None:
    b.add(cylinder(name, tuple(_v(p0)), tuple(_v(p1)), radius, material, segments=16))
    if flanges:
        a, c = _v(p0), _v(p1)
        ax = (c - a) / np.linalg.norm(c - a)
        parts = []
        for t in np.arange(1.5, np.linalg.norm(c - a) - 0.5, 3.0):
            q = a + ax * t
            parts.append(
                cylinder(
                    f"{name}_f{t:.0f}", tuple(q - ax * 0.03), tuple(q + ax * 0.03), radius * 1.5, material, segments=16
                )
            )
        if parts:
            b.add(merge(f"{name}_flanges", parts))


def valve(b: SiteBuilder, name: str, center, axis, *, radius: float = 0.09, wheel_r: float = 0.2) -> None:
    """A gate valve: body on a pipe, a stem along ``axis`` and a red spoked handwheel."""
    c, a = _v(center), _v(axis) / np.linalg.norm(_v(axis))
    body = Material("metal:41", tile_m=0.5, tint=(0.6, 0.6, 0.65))
    b.add(cylinder(f"{name}_body", tuple(c - a * 0.05), tuple(c + a * 0.25), radius * 1.4, body, segments=16))
    b.add(cylinder(f"{name}_stem", tuple(c + a * 0.25), tuple(c + a * 0.45), 0.015, body, segments=8))
    e1 = np.cross(a, UP if abs(a[2]) < 0.9 else N)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    hub = c + a * 0.44
    ring = [hub + wheel_r * (np.cos(t) * e1 + np.sin(t) * e2) for t in np.linspace(0, 2 * np.pi, 13)]
    red = Material(b.tex("steel"), tile_m=0.5, tint=(1.3, 0.35, 0.3))
    parts = [
        cylinder(f"r{k}", tuple(p), tuple(q), 0.018, red, segments=6, caps=False)
        for k, (p, q) in enumerate(itertools.pairwise(ring))
    ]
    parts += [cylinder(f"s{k}", tuple(hub), tuple(ring[k * 4]), 0.012, red, segments=6, caps=False) for k in range(3)]
    b.add(merge(f"{name}_wheel", parts))


def junction_box(b: SiteBuilder, name: str, center, normal, size=(0.3, 0.3, 0.12)) -> None:
    """A small wall-mounted box (junction box, call point) with a printed label."""
    n = _v(normal) / np.linalg.norm(_v(normal))
    w, h, d = size
    yaw = float(np.arctan2(n[1], n[0]))
    b.add(
        box(
            name,
            tuple(_v(center) + n * d / 2),
            (d, w, h),
            Material("metal:42", tile_m=0.5, tint=(0.9, 0.9, 0.85)),
            yaw=yaw,
        )
    )
    b.decal(f"{name}_label", _v(center) + n * (d + 0.003), n, (w * 0.8, h * 0.5), b.mat("sign", 128))


def street_lamp(b: SiteBuilder, name: str, x: float, y: float, *, height: float = 5.0, arm_dir=(0.0, 1.0)) -> None:
    """A lamp post with an arm and a glowing head (a LightFixture)."""
    pole = Material("metal:51", tile_m=1.0, tint=(0.5, 0.5, 0.52))
    b.add(post(f"{name}_pole", x, y, height, 0.07, pole, segments=12))
    ax, ay = arm_dir
    hx, hy = x + 0.8 * ax, y + 0.8 * ay
    b.add(cylinder(f"{name}_arm", (x, y, -height + 0.1), (hx, hy, -height + 0.1), 0.04, pole, segments=8))
    b.lamp(f"{name}_head", (hx, hy, -height + 0.05), size=(0.5, 0.3, 0.12), intensity=1.0, radius_m=2.5)


def tree(
    b: SiteBuilder, name: str, x: float, y: float, *, height: float = 6.0, crown_r: float = 1.8, movable: bool = False
) -> None:
    """A tree: bark trunk with a crown of three stacked foliage cylinders."""
    b.add(post(f"{name}_trunk", x, y, height * 0.55, 0.15, b.mat("bark", tile_m=1.0), segments=10))
    leaves = b.mat("foliage", tile_m=2.0)
    parts = []
    for k, (h0, h1, r) in enumerate(((0.45, 0.75, 1.0), (0.7, 0.9, 0.8), (0.88, 1.0, 0.5))):
        parts.append(
            cylinder(f"{name}_c{k}", (x, y, -height * h0), (x, y, -height * h1), crown_r * r, leaves, segments=12)
        )
    b.add(merge(f"{name}_crown", parts), movable=movable)


def bench(b: SiteBuilder, name: str, x: float, y: float, *, yaw: float = 0.0, movable: bool = True) -> None:
    wood = b.mat("wood", tile_m=1.5)
    frame = Material("metal:61", tile_m=1.0, tint=(0.3, 0.3, 0.3))
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    parts = [
        box(f"{name}_seat", (x, y, -0.45), (0.45, 1.8, 0.05), wood, yaw=yaw),
        box(f"{name}_back", tuple(np.r_[np.array([x, y]) + R @ [-0.22, 0.0], -0.75]), (0.05, 1.8, 0.4), wood, yaw=yaw),
    ]
    legs = [
        box(
            f"{name}_l{s}",
            tuple(np.r_[np.array([x, y]) + R @ [0.0, s * 0.8], -0.22]),
            (0.45, 0.05, 0.44),
            frame,
            yaw=yaw,
        )
        for s in (-1, 1)
    ]
    b.add(merge(name, parts + [merge(f"{name}_legs", legs, wood)]), movable=movable)


def car(
    b: SiteBuilder, name: str, x: float, y: float, *, yaw: float = 0.0, color=(0.7, 0.1, 0.1), movable: bool = True
) -> None:
    """A parked car: painted body, glazed cabin and four wheels."""
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    paint = Material(b.tex("steel"), tile_m=2.0, tint=tuple(1.6 * c + 0.2 for c in color), specular=0.4)
    glass = Material(b.tex("window"), tile_m=1.5, specular=0.6)
    tyre = Material("asphalt:99@256", tile_m=0.5, tint=(0.4, 0.4, 0.4))
    parts = [box("b", (x, y, -0.6), (4.2, 1.8, 0.7), paint, yaw=yaw)]
    cabin = box(f"{name}_cabin", (0, 0, -1.2), (2.2, 1.6, 0.55), glass)
    wheels = [
        cylinder(
            f"w{i}{s}",
            tuple(R @ [i * 1.35, s * 0.95, -0.33] + [x, y, 0]),
            tuple(R @ [i * 1.35, s * 0.75, -0.33] + [x, y, 0]),
            0.33,
            tyre,
            segments=14,
        )
        for i in (-1, 1)
        for s in (-1, 1)
    ]
    b.add(merge(name, [*parts, cabin.transformed(R, [x, y, 0], name="c"), *wheels]), movable=movable)


def cone(b: SiteBuilder, name: str, x: float, y: float, *, movable: bool = True) -> None:
    orange = Material("hazard:71", tile_m=0.3, tint=(1.1, 0.6, 0.4))
    parts = [
        post("c0", x, y, 0.03, 0.2, orange, segments=12),
        post("c1", x, y, 0.25, 0.12, orange, z0=-0.03, segments=12),
        post("c2", x, y, 0.25, 0.07, orange, z0=-0.28, segments=12),
    ]
    b.add(merge(name, parts), movable=movable)


def building(
    b: SiteBuilder,
    name: str,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    height: float,
    *,
    body: Material | None = None,
    parapet: float = 0.5,
    roof_tile: float = 4.0,
) -> None:
    """A flat-roofed block over [x0, x1]×[y0, y1]: a body box, a roof face of its own and a parapet coping."""
    body = body or Material("concrete:901@256", tile_m=6.0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    b.add(block(f"{name}_body", cx, cy, (x1 - x0, y1 - y0, height), body))
    b.ground(f"{name}_roof", x0, x1, y0, y1, "roof", tile=roof_tile, size=256, z=-height - 0.01)
    b.surfaces[f"{name}_roof"] = surface_of(f"{name}_roof", (cx, cy, -height - 0.01), E, N, (y1 - y0, x1 - x0))
    coping = Material("metal:902", tile_m=2.0, tint=(0.75, 0.75, 0.78))
    t = 0.25
    parts = [
        block("pn", x1 - t / 2, cy, (t, y1 - y0, parapet), coping, z0=-height),
        block("ps", x0 + t / 2, cy, (t, y1 - y0, parapet), coping, z0=-height),
        block("pe", cx, y1 - t / 2, (x1 - x0 - 2 * t, t, parapet), coping, z0=-height),
        block("pw", cx, y0 + t / 2, (x1 - x0 - 2 * t, t, parapet), coping, z0=-height),
    ]
    b.add(merge(f"{name}_parapet", parts))


def windows(
    b: SiteBuilder,
    prefix: str,
    start,
    along,
    normal,
    length: float,
    z_center: float,
    size: tuple[float, float],
    spacing: float,
    *,
    skip: tuple[int, ...] = (),
    first: float | None = None,
    movable_every: int = 0,
) -> list[str]:
    """A row of windows on a wall plane (each its own texture) with sills; returns the window names."""
    s, a, n = _v(start), _v(along), _v(normal) / np.linalg.norm(_v(normal))
    w, h = size
    k = int((length - (first if first is not None else spacing / 2)) // spacing) + 1
    off = first if first is not None else spacing / 2
    names = []
    sill = Material("concrete:903", tile_m=1.0, tint=(1.2, 1.2, 1.2))
    sills = []
    for i in range(k):
        t = off + i * spacing
        if i in skip or t > length - w / 2:
            continue
        c = s + a * t + np.array([0.0, 0.0, z_center])
        name = f"{prefix}_{i + 1}"
        b.decal(
            name,
            c + n * 0.03,
            n,
            (w, h),
            b.mat("window", size=128, specular=0.5),
            movable=bool(movable_every) and i % movable_every == 1,
        )
        yaw = float(np.arctan2(a[1], a[0]))
        sills.append(
            box(
                f"{name}_sill",
                tuple(c + n * 0.06 + np.array([0.0, 0.0, h / 2 + 0.04])),
                (w + 0.1, 0.12, 0.06),
                sill,
                yaw=yaw,
            )
        )
        names.append(name)
    if sills:
        b.add(merge(f"{prefix}_sills", sills))
    return names


def drainpipe(b: SiteBuilder, name: str, x: float, y: float, height: float) -> None:
    b.add(post(name, x, y, height, 0.05, Material("metal:904", tile_m=1.0, tint=(0.45, 0.45, 0.48)), segments=10))


def floodlight(b: SiteBuilder, name: str, position, normal, *, intensity: float = 1.0, radius_m: float = 2.5) -> None:
    """A wall-mounted floodlight head (glowing face toward ``normal``) with its LightFixture."""
    p, n = _v(position), _v(normal) / np.linalg.norm(_v(normal))
    yaw = float(np.arctan2(n[1], n[0]))
    b.add(
        box(
            f"{name}_housing",
            tuple(p + n * 0.12),
            (0.2, 0.4, 0.3),
            Material("metal:905", tile_m=0.5, tint=(0.3, 0.3, 0.3)),
            yaw=yaw,
        )
    )
    b.decal(
        f"{name}_lens",
        p + n * 0.225,
        n,
        (0.34, 0.24),
        Material("plaster:906@64", tint=(1.25, 1.25, 1.2), emissive=0.9),
        fit=True,
        cast_shadow=False,
    )
    q = p + n * 0.6 + np.array([0.0, 0.0, 0.2])
    b.fixtures.append(LightFixture(name, tuple(float(v) for v in q), (1.0, 0.95, 0.85), intensity, radius_m))


def hedge(
    b: SiteBuilder,
    name: str,
    x0: float,
    x1: float,
    y: float,
    *,
    height: float = 2.0,
    depth: float = 0.9,
    seg_m: float = 6.0,
) -> None:
    """A hedge along x at east coordinate ``y``, cut into segments each with its own foliage texture."""
    k = max(1, round((x1 - x0) / seg_m))
    d = (x1 - x0) / k
    for i in range(k):
        hh = height * (0.9 + 0.2 * ((i * 37) % 7) / 7)
        b.add(block(f"{name}_{i + 1}", x0 + d * (i + 0.5), y, (d - 0.05, depth, hh), b.mat("foliage", tile_m=2.5)))


def dumpster(b: SiteBuilder, name: str, x: float, y: float, *, yaw: float = 0.0, movable: bool = True) -> None:
    mat = Material(b.tex("steel"), tile_m=2.0, tint=(0.4, 1.2, 0.5))
    parts = [
        box("d", (x, y, -0.7), (2.0, 1.2, 1.2), mat, yaw=yaw),
        box("l", (x, y, -1.35), (2.1, 1.3, 0.1), mat, yaw=yaw),
    ]
    b.add(merge(name, parts), movable=movable)
