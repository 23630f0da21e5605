"""The renderer's GL plumbing: shader sources, uniform upload, the vertex layout and the sun's light camera.

The GLSL lives in ``rephoto/sim/shaders/`` (package data): ``*.vert`` and ``*.frag`` programs, and
``camera.glsl``, the camera response pasted into a shader at its ``#CAMERA`` line.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from rephoto.geometry import Intrinsics
from rephoto.sim import scene_changes as changes_mod
from rephoto.sim import textures
from rephoto.sim.scene import Mesh, Site

FLOATS_PER_VERTEX = 14  # pos 3, normal 3, uv 2, tint 3, (emissive, specular) 2, object id 1
LAYOUT_MAIN = "3f 3f 2f 3f 2f 4x"  # the colour pass does not read the object id ...
ATTRS_MAIN = ("in_pos", "in_normal", "in_uv", "in_tint", "in_mat")  # ... but a texture layer (2nd buffer)
LAYOUT_GEOM = {  # the opaque depth/id pass reads no texture coordinates
    True: ("3f 12x 2f 20x 1f", "in_pos", "in_uv", "in_id"),
    False: ("3f 40x 1f", "in_pos", "in_id"),
}
LAYOUT_SHADOW = "3f 44x"


@functools.cache
def shader(name: str) -> str:
    """The GLSL source of ``rephoto/sim/shaders/<name>``."""
    return resources.files("rephoto.sim").joinpath("shaders", name).read_text(encoding="utf-8")


def variant(src: str, decal: bool) -> str:
    """``src`` with the camera response pasted in, and ``DECAL`` defined for the decal variant.

    Each program has an opaque and a decal variant: a shader that may discard loses early depth testing.
    """
    src = src.replace("#CAMERA", shader("camera.glsl"))
    return src.replace("#version 330", "#version 330\n#define DECAL", 1) if decal else src


def projection_matrix(K: Intrinsics, near: float, far: float) -> np.ndarray:
    """4×4 clip-from-camera matrix for OpenCV camera coordinates (x right, y down, z forward).

    Pixel centres sit at integer (u, v) and row v = 0 lands in framebuffer row 0, which
    ``Framebuffer.read`` returns first, so images come out top row first with no flip.
    """
    W, H = K.width, K.height
    return np.array(
        [
            [2 * K.fx / W, 0.0, 2 * (K.cx + 0.5) / W - 1.0, 0.0],
            [0.0, 2 * K.fy / H, 2 * (K.cy + 0.5) / H - 1.0, 0.0],
            [0.0, 0.0, (far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )


def gl_matrix(m: np.ndarray) -> bytes:
    """A numpy matrix as column-major float32 bytes for a GLSL mat uniform."""
    return np.ascontiguousarray(np.asarray(m, dtype=np.float32).T).tobytes()


def set_uniforms(prog, values: dict) -> None:
    """Set uniforms by name (bytes are written raw); names the compiler optimised away are skipped."""
    for name, value in values.items():
        member = prog.get(name, None)
        if member is None:
            continue
        if isinstance(value, bytes):
            # a uniform array shrinks to the elements the shader uses: write just those (float32)
            n = member.array_length * member.dimension * 4
            member.write(value[:n] if member.array_length > 1 or len(value) > n else value)
        else:
            member.value = value


def vertex_data(meshes: Sequence[tuple[int, Mesh]]) -> tuple[np.ndarray, np.ndarray]:
    """Interleaved vertices (N×14 float32) and faces (M×3 int32) of several meshes with their ids."""
    blocks, faces, offset = [], [], 0
    for obj_id, m in meshes:
        n = len(m.vertices)
        mat = m.material
        block = np.empty((n, FLOATS_PER_VERTEX), np.float32)
        block[:, 0:3] = m.vertices
        block[:, 3:6] = m.normals
        block[:, 6:8] = m.uvs
        block[:, 8:11] = mat.tint
        block[:, 11] = mat.emissive
        block[:, 12] = mat.specular
        block[:, 13] = obj_id
        blocks.append(block)
        faces.append(m.faces + offset)
        offset += n
    return np.concatenate(blocks), np.concatenate(faces).astype(np.int32)


@dataclass
class Part:
    """Meshes drawn together: a vertex buffer, its faces, and (once textures are loaded) colour draws."""

    members: list[tuple[int, Mesh]]
    vbo: object
    ibo: object
    vao_geom: object
    vao_shadow: object | None
    decal: bool
    colour: list[tuple[object, object]] | None = None  # (index buffer, texture array) per texture size
    layers: object = None  # per-vertex texture layer buffer
    vaos: dict = field(default_factory=dict)  # (program key, draw index) -> vertex array


def light_camera(
    sun_direction: Sequence[float], bounds: tuple[np.ndarray, np.ndarray], map_size: int
) -> tuple[np.ndarray, float]:
    """(world -> shadow-map clip matrix, normal offset in metres) of the sun's orthographic camera.

    The camera looks along the light (from the sun toward the scene) and frames the box ``bounds``;
    the offset is about 1.5 shadow-map texels.
    """
    f = -np.asarray(sun_direction, dtype=np.float64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(f[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, f)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(f, e1)
    Rl = np.stack([e1, e2, f])
    lo, hi = bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    q = corners @ Rl.T
    qlo, qhi = q.min(0), q.max(0)
    pad = 0.01 * max(float(np.max(qhi - qlo)), 1.0)
    qlo, qhi = qlo - pad, qhi + pad
    scale = 2.0 / (qhi - qlo)
    ortho = np.eye(4)
    ortho[:3, :3] = np.diag(scale) @ Rl
    ortho[:3, 3] = -1.0 - qlo * scale
    texel_m = float(max(qhi[0] - qlo[0], qhi[1] - qlo[1])) / map_size
    return ortho, 1.5 * texel_m


def caster_box(site: Site, extent_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Box of the shadow casters, clipped to the site's fly box grown by ``extent_m``."""
    casters = [m for m in site.meshes if m.cast_shadow and not changes_mod.is_decal(m) and len(m.vertices)]
    if not casters:
        return np.zeros(3), np.zeros(3)
    lo = np.min([m.vertices.min(0) for m in casters], axis=0).astype(np.float64)
    hi = np.max([m.vertices.max(0) for m in casters], axis=0).astype(np.float64)
    lo = np.maximum(lo, np.asarray(site.bounds_min) - extent_m)
    hi = np.minimum(hi, np.asarray(site.bounds_max) + extent_m)
    return lo, np.maximum(hi, lo)


def texture_array(ctx, images: list[np.ndarray], repeat: bool, anisotropy: float):
    """A mipmapped RGBA texture array of same-sized images, trilinear (and anisotropic) filtered."""
    import moderngl

    h, w = images[0].shape[:2]
    data = b"".join(np.ascontiguousarray(im).tobytes() for im in images)
    tex = ctx.texture_array((w, h, len(images)), 4, data, alignment=1)
    tex.repeat_x = tex.repeat_y = repeat
    tex.build_mipmaps()
    tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
    tex.anisotropy = anisotropy
    return tex


def load_colour_draws(ctx, part: Part, make_array: Callable[[list[np.ndarray], bool], object]) -> None:
    """Load a part's textures into arrays (one per image size, from ``make_array(images, repeat)``)
    and build its colour draws: one index buffer per array, and the per-vertex layer buffer."""
    keys = sorted({m.material.texture for _, m in part.members})
    if part.decal:
        imgs = {k: changes_mod.decal_texture(k) for k in keys}
    else:
        imgs = {}
        for k in keys:
            rgb = textures.get_texture(k)
            imgs[k] = np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)])
    by_size: dict[tuple[int, int], list[str]] = {}
    for k in keys:
        by_size.setdefault(imgs[k].shape[:2], []).append(k)
    layer_of: dict[str, tuple[tuple[int, int], int]] = {}
    arrays = {}
    for size, ks in by_size.items():
        arrays[size] = make_array([imgs[k] for k in ks], not part.decal)
        layer_of.update({k: (size, i) for i, k in enumerate(ks)})
    layers, faces_by_size, offset = [], {}, 0
    for _, m in part.members:
        size, layer = layer_of[m.material.texture]
        layers.append(np.full(len(m.vertices), layer, np.float32))
        faces_by_size.setdefault(size, []).append(m.faces + offset)
        offset += len(m.vertices)
    part.layers = ctx.buffer(np.concatenate(layers).tobytes())
    part.colour = [
        (ctx.buffer(np.concatenate(fs).astype(np.int32).tobytes()), arrays[size]) for size, fs in faces_by_size.items()
    ]
