"""The simulator's scene description: textured triangle meshes in the site's local NED frame.

A ``Site`` is pure data. Sites are built from the primitive builders here (``box``, ``quad``,
``cylinder``); the renderer turns the meshes into GPU buffers, and scene changes edit the tuple of
meshes. Texture coordinates are in texture repeats (a value of 1 spans one texture image), derived
from each material's ``tile_m`` so textures keep a metric scale across objects.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import numpy as np

from rephoto import geometry


@dataclass(frozen=True)
class Material:
    """How a surface looks. ``texture`` is a key of ``rephoto.sim.textures``."""

    texture: str
    tile_m: float = 1.0  # metres covered by one repeat of the texture
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    emissive: float = 0.0  # self-lit fraction (lamps, screens, signs): still visible at night
    specular: float = 0.05


@dataclass(frozen=True)
class Mesh:
    """One object: vertices N×3 (NED, metres), normals N×3, uvs N×2, faces M×3."""

    name: str
    vertices: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    faces: np.ndarray
    material: Material
    cast_shadow: bool = True

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float32)
        n = np.asarray(self.normals, dtype=np.float32)
        uv = np.asarray(self.uvs, dtype=np.float32)
        f = np.asarray(self.faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or n.shape != v.shape or uv.shape != (len(v), 2):
            raise ValueError(f"mesh {self.name}: vertices, normals and uvs disagree in shape")
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
            raise ValueError(f"mesh {self.name}: bad face indices")
        for key, val in (("vertices", v), ("normals", n), ("uvs", uv), ("faces", f)):
            object.__setattr__(self, key, val)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(0), self.vertices.max(0)

    def transformed(self, R: np.ndarray, t: np.ndarray, name: str | None = None) -> Mesh:
        """The same mesh moved rigidly: x' = R x + t."""
        R = np.asarray(R, dtype=np.float64)
        return replace(
            self,
            name=name or self.name,
            vertices=self.vertices @ R.T + np.asarray(t, dtype=np.float64),
            normals=self.normals @ R.T,
        )


@dataclass(frozen=True)
class Viewpoint:
    """An inspection viewpoint: where a target photo is taken from (vehicle position, yaw, gimbal)."""

    name: str
    description: str
    position_ned: tuple[float, float, float]
    yaw: float
    gimbal_pitch: float = 0.0

    def camera_pose(self) -> geometry.Pose:
        return geometry.camera_pose_from_vehicle(np.array(self.position_ned), self.yaw, self.gimbal_pitch)


@dataclass(frozen=True)
class Surface:
    """A named planar region where damage can be painted: origin + s·u_axis + r·v_axis, s∈[0,w], r∈[0,h].

    ``normal`` points away from the surface, toward where a viewer stands.
    """

    name: str
    origin: tuple[float, float, float]
    u_axis: tuple[float, float, float]
    v_axis: tuple[float, float, float]
    size: tuple[float, float]
    normal: tuple[float, float, float]


@dataclass(frozen=True)
class LightFixture:
    """An artificial light (lamp, floodlight): lit in the ``dusk`` and ``night`` presets."""

    name: str
    position_ned: tuple[float, float, float]
    color: tuple[float, float, float] = (1.0, 0.9, 0.75)
    intensity: float = 1.0  # relative; attenuation is by distance squared beyond ``radius_m``
    radius_m: float = 3.0


@dataclass(frozen=True)
class Site:
    """A whole simulated inspection site."""

    name: str
    description: str
    meshes: tuple[Mesh, ...]
    viewpoints: dict[str, Viewpoint]
    surfaces: dict[str, Surface]
    fixtures: tuple[LightFixture, ...]
    bounds_min: tuple[float, float, float]  # NED box the vehicle may fly in (the default geofence)
    bounds_max: tuple[float, float, float]
    indoor: bool
    home_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Where the site is: latitude and longitude (degrees) and altitude (m AMSL) of its NED origin, the home
    # and EKF origin both vehicles report (the firmware's --home, our autopilot's GLOBAL_POSITION_INT)
    geo_origin: tuple[float, float, float] = (-35.363261, 149.165230, 584.0)
    movable: tuple[str, ...] = field(default=())  # mesh names a scene change may move or remove

    @functools.cached_property
    def triangles(self) -> np.ndarray:
        """Every triangle of the site: T×3×3 float64 (corner, xyz) in NED (a ``world.SitePlan``'s obstacles)."""
        tris = [m.vertices[m.faces].astype(np.float64) for m in self.meshes if len(m.faces)]
        return np.concatenate(tris) if tris else np.zeros((0, 3, 3))

    def mesh(self, name: str) -> Mesh:
        for m in self.meshes:
            if m.name == name:
                return m
        raise KeyError(name)

    def mesh_names(self) -> list[str]:
        return [m.name for m in self.meshes]


# ---- primitive builders ---------------------------------------------------------------------


def quad(name: str, corners: np.ndarray, material: Material, *, cast_shadow: bool = True) -> Mesh:
    """A planar quad from 4 corners in order (c0, c1, c2, c3) around its edge.

    The front face (normal) is (c1 - c0) × (c3 - c0). The texture's u runs c0→c1 and v runs c0→c3,
    in metres divided by ``material.tile_m``.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(4, 3)
    e_u, e_v = c[1] - c[0], c[3] - c[0]
    n = np.cross(e_u, e_v)
    n /= np.linalg.norm(n)
    w, h = np.linalg.norm(e_u), np.linalg.norm(e_v)
    uvs = np.array([[0, 0], [w, 0], [w, h], [0, h]]) / material.tile_m
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return Mesh(name, c, np.tile(n, (4, 1)), uvs, faces, material, cast_shadow)


def merge(name: str, parts: list[Mesh], material: Material | None = None) -> Mesh:
    """Several meshes as one object (one material: the first part's unless given)."""
    verts, norms, uvs, faces, offset = [], [], [], [], 0
    for p in parts:
        verts.append(p.vertices)
        norms.append(p.normals)
        uvs.append(p.uvs)
        faces.append(p.faces + offset)
        offset += len(p.vertices)
    return Mesh(
        name,
        np.concatenate(verts),
        np.concatenate(norms),
        np.concatenate(uvs),
        np.concatenate(faces),
        material or parts[0].material,
        parts[0].cast_shadow,
    )


def box(
    name: str,
    center: tuple[float, float, float],
    size: tuple[float, float, float],
    material: Material,
    *,
    yaw: float = 0.0,
    cast_shadow: bool = True,
    inward: bool = False,
) -> Mesh:
    """An axis-aligned box (then yawed about the down axis). ``size`` is (north, east, down) extents.

    ``inward`` flips the faces to point inside, for a room seen from within.
    """
    hx, hy, hz = (s / 2.0 for s in size)
    # 8 corners; each face listed so that its normal points outward.
    p = np.array(
        [[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)], dtype=np.float64
    )  # index = 4*ix + 2*iy + iz
    faces_idx = [
        (4, 6, 7, 5),  # +x (north)
        (0, 1, 3, 2),  # -x
        (2, 3, 7, 6),  # +y (east)
        (0, 4, 5, 1),  # -y
        (1, 5, 7, 3),  # +z (down, bottom)
        (0, 2, 6, 4),  # -z (up, top)
    ]
    R = geometry.rot_z(yaw)
    parts = []
    for i, (a, b, c_, d) in enumerate(faces_idx):
        corners = p[[a, b, c_, d]]
        if inward:
            corners = corners[[0, 3, 2, 1]]
        parts.append(quad(f"{name}:{i}", corners @ R.T + np.asarray(center), material, cast_shadow=cast_shadow))
    return merge(name, parts)


def cylinder(
    name: str,
    p0: tuple[float, float, float],
    p1: tuple[float, float, float],
    radius: float,
    material: Material,
    *,
    segments: int = 24,
    caps: bool = True,
    cast_shadow: bool = True,
) -> Mesh:
    """A cylinder between two points (pipes, tanks, posts), smooth normals on the side."""
    a, b = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = b - a
    length = np.linalg.norm(axis)
    axis /= length
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = np.linspace(0.0, 2 * np.pi, segments + 1)
    radial = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
    verts = np.concatenate([a + radius * radial, b + radius * radial])
    norms = np.concatenate([radial, radial])
    circ = 2 * np.pi * radius
    u = ang / (2 * np.pi) * circ / material.tile_m
    uvs = np.concatenate([np.c_[u, np.zeros_like(u)], np.c_[u, np.full_like(u, length / material.tile_m)]])
    n = segments + 1
    faces = []
    for i in range(segments):
        faces += [[i, i + 1, n + i + 1], [i, n + i + 1, n + i]]
    # Orientation: make the side's winding agree with the outward normals.
    f = np.array(faces)
    tri = verts[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if np.mean(np.sum(fn * norms[f[:, 0]], axis=1)) < 0:
        f = f[:, [0, 2, 1]]
    parts = [Mesh(name, verts, norms, uvs, f, material, cast_shadow)]
    if caps:
        for centre, sign in ((a, -1.0), (b, 1.0)):
            ring = centre + radius * radial[:-1]
            cv = np.concatenate([centre[None], ring])
            cuv = np.concatenate([[[0.0, 0.0]], radius * np.c_[np.cos(ang[:-1]), np.sin(ang[:-1])]]) / material.tile_m
            cf = np.array([[0, 1 + i, 1 + (i + 1) % segments] for i in range(segments)])
            tri = cv[cf]
            fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            if np.mean(fn @ (sign * axis)) < 0:
                cf = cf[:, [0, 2, 1]]
            parts.append(Mesh(name, cv, np.tile(sign * axis, (len(cv), 1)), cuv, cf, material, cast_shadow))
    return merge(name, parts)
