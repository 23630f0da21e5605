"""Headless OpenGL renderer of a Site: RGB and metric depth at any 6-DoF pose, plus object ids.

moderngl on a standalone EGL context (Mesa llvmpipe on CPU, a GPU where present). Shading: textured
Lambert + a little Blinn specular from the sun, a cached sun shadow map (4-tap PCF; meshes with
``cast_shadow=False`` cast none), hemispherical sky ambient, point lights with distance falloff for
lit LightFixtures, emissive materials, alpha-blended damage decals and a sky gradient with a sun
glow, then the camera response (exposure, white balance, clipping, gamma). Textures are uploaded as
mipmapped texture arrays, one per image size, so a site is a handful of draw calls.

A frame, on a software rasterizer (the default there, ``msaa`` 0):

1. depth/id pass: depth along the optical axis and object index at pixel centres (exact);
2. colour pass over that depth buffer (a depth pre-pass, so each pixel is shaded once), then sky;
3. silhouette anti-aliasing guided by the depth/id pass (``fxaa``), and seeded sensor noise when
   ``noise_seed`` is given.

On a GPU (``msaa`` 4 by default) colour is multisampled and its depth comes from sample 0 of a
second target; ``render_geometry`` always runs the exact pass 1. Anisotropic filtering is on (8×) on
a GPU, off on llvmpipe, where it costs about ten times the frame.

Projection follows OpenCV: pixel (u, v) has its centre at integer coordinates, row 0 at the top, so a
world point drawn by the renderer lands where ``geometry.project`` puts it. Face culling is off, so
either winding renders. Output is deterministic for the same inputs (same driver).

A Renderer owns one GL context: create and use it from one thread. Never fork a process that holds
one (start workers with the ``spawn`` method).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from rephoto.errors import ConfigError, RenderError
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim import changes as changes_mod
from rephoto.sim import textures
from rephoto.sim.lighting import Lighting
from rephoto.sim.scene import Mesh, Site

log = logging.getLogger(__name__)

MAX_FIXTURES = 16  # the nearest this many lit fixtures light a frame
_FLOATS_PER_VERTEX = 14  # pos 3, normal 3, uv 2, tint 3, (emissive, specular) 2, object id 1
_LAYOUT_MAIN = "3f 3f 2f 3f 2f 4x"  # the colour pass does not read the object id ...
_ATTRS_MAIN = ("in_pos", "in_normal", "in_uv", "in_tint", "in_mat")  # ... but a texture layer (2nd buffer)
_GEOM = {  # the opaque depth/id pass reads no texture coordinates
    True: ("3f 12x 2f 20x 1f", "in_pos", "in_uv", "in_id"),
    False: ("3f 40x 1f", "in_pos", "in_id"),
}
_LAYOUT_SHADOW = "3f 44x"


@dataclass(frozen=True)
class RenderConfig:
    """Renderer quality and range settings."""

    # Samples per pixel for colour (0 or 1: none); None: 4 on a hardware GPU, none on a software
    # rasterizer (llvmpipe's multisampling costs ~3x the frame), which gets a depth pre-pass instead.
    msaa: int | None = None
    fxaa: bool | None = None  # silhouette anti-aliasing when there is no MSAA (None: on)
    shadows: bool = True  # sun shadow map (when the lighting also asks for shadows)
    shadow_map_size: int = 2048
    pcf_taps: int = 4  # shadow-map lookups per pixel (1 or 4), each bilinear-compared
    # Anisotropic texture filtering; None: 8 on a hardware GPU, 1 (trilinear only) on a software
    # rasterizer such as llvmpipe, where anisotropic sampling costs ~10x the whole frame.
    anisotropy: float | None = None
    near: float = 0.05  # metres
    far: float = 5000.0
    shadow_extent_m: float = 400.0  # shadow map covers casters within this distance of the site box

    def __post_init__(self) -> None:
        if (self.msaa or 0) < 0 or self.shadow_map_size < 64 or self.pcf_taps not in (1, 4):
            raise ConfigError(
                f"RenderConfig: msaa >= 0, shadow_map_size >= 64, pcf_taps in (1, 4); got "
                f"{self.msaa}, {self.shadow_map_size}, {self.pcf_taps}"
            )
        if not 0 < self.near < self.far:
            raise ConfigError(f"RenderConfig: need 0 < near < far, got {self.near}, {self.far}")


@dataclass(frozen=True)
class Frame:
    """A rendered frame: rgb uint8 H×W×3; depth float32 H×W metres along the optical axis, inf on empty."""

    rgb: np.ndarray
    depth: np.ndarray


_GLSL_CAMERA = """
uniform vec3 gain;              // exposure * white balance
uniform float inv_gamma;
// Linear scene radiance to the encoded pixel value: exposure, white balance, clipping, gamma.
vec3 camera_response(vec3 lin) {
    return pow(clamp(lin * gain, 0.0, 1.0), vec3(inv_gamma));
}
"""

# Silhouette anti-aliasing for frames rendered without MSAA. The depth/id pre-pass marks the pixels
# on the near side of a geometric edge (another object or a depth jump behind a neighbour); only
# those are blended (up to half) with their neighbours across the edge, in proportion to the colour
# contrast, approximating their partial coverage. Textures and flat interiors stay sharp.
_FS_FXAA = """
#version 330
uniform sampler2D img;
uniform sampler2D geo;          // (depth along the optical axis, object id + 1)
uniform ivec2 size;
out vec4 f_color;
float luma(vec3 c) { return dot(c, vec3(0.299, 0.587, 0.114)); }
// an edge pixel here: a neighbour shows another object or lies clearly behind (depth 0 = sky)
bool edge(vec2 a, vec2 b) {
    return (a.y != b.y || abs(a.x - b.x) > 0.03 * min(a.x, b.x)) && (b.x == 0.0 || (a.x > 0.0 && a.x < b.x));
}
void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 hi = size - 1;
    ivec2 pn = min(p + ivec2(0, 1), hi), ps = max(p - ivec2(0, 1), ivec2(0));
    ivec2 pe = min(p + ivec2(1, 0), hi), pw = max(p - ivec2(1, 0), ivec2(0));
    vec2 g = texelFetch(geo, p, 0).xy;
    bool ev = edge(g, texelFetch(geo, pn, 0).xy) || edge(g, texelFetch(geo, ps, 0).xy);
    bool eh = edge(g, texelFetch(geo, pe, 0).xy) || edge(g, texelFetch(geo, pw, 0).xy);
    vec3 c = texelFetch(img, p, 0).rgb;
    if (!(ev || eh)) { f_color = vec4(c, 1.0); return; }
    vec3 n = texelFetch(img, pn, 0).rgb, s = texelFetch(img, ps, 0).rgb;
    vec3 e = texelFetch(img, pe, 0).rgb, w = texelFetch(img, pw, 0).rgb;
    vec3 across = ev && eh ? 0.25 * (n + s + e + w) : (ev ? 0.5 * (n + s) : 0.5 * (e + w));
    float k = clamp(abs(luma(across) - luma(c)) * 6.0, 0.0, 0.5);
    f_color = vec4(mix(c, across, k), 1.0);
}
"""

# Sensor noise, as its own pass over the finished image (llvmpipe pays for code behind a false branch,
# so noise-free frames must not carry it): decode, add read + shot noise, re-encode.
_FS_NOISE = """
#version 330
uniform sampler2D img;
uniform float gamma;
uniform uint seed; uniform float noise_read; uniform float noise_shot;
out vec4 f_color;
uvec3 pcg3d(uvec3 v) {
    v = v * 1664525u + 1013904223u;
    v.x += v.y * v.z; v.y += v.z * v.x; v.z += v.x * v.y;
    v ^= v >> 16u;
    v.x += v.y * v.z; v.y += v.z * v.x; v.z += v.x * v.y;
    return v;
}
vec3 gauss3(uvec2 px) {
    uvec3 a = pcg3d(uvec3(px, seed));
    uvec3 b = pcg3d(a ^ uvec3(0x9E3779B9u, 0x85EBCA6Bu, 0xC2B2AE35u));
    vec3 u1 = (vec3(a >> 8u) + 0.5) / 16777216.0;
    vec3 u2 = vec3(b >> 8u) / 16777216.0;
    return sqrt(-2.0 * log(u1)) * cos(6.28318530718 * u2);
}
void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec3 lin = pow(texelFetch(img, px, 0).rgb, vec3(gamma));
    vec3 sigma = sqrt(noise_read * noise_read + noise_shot * noise_shot * lin);
    lin += sigma * gauss3(uvec2(px));
    f_color = vec4(pow(clamp(lin, 0.0, 1.0), vec3(1.0 / gamma)), 1.0);
}
"""

_VS_MAIN = """
#version 330
uniform mat4 mvp;
uniform vec4 cam_z;             // third row of world_to_cam: depth along the optical axis
uniform mat4 light_mvp;         // world -> shadow map clip space (orthographic, so affine)
uniform float shadow_offset;    // normal offset in metres (about 1.5 shadow texels)
uniform vec3 sun_dir;
in vec3 in_pos; in vec3 in_normal; in vec2 in_uv; in vec3 in_tint; in vec2 in_mat; in float in_layer;
out vec3 v_world; out vec3 v_normal; out vec2 v_uv; out vec3 v_tint; out vec2 v_mat; out float v_z;
out vec3 v_light;
flat out float v_layer;
invariant gl_Position;          // bit-identical to the depth pre-pass
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_z = dot(cam_z, vec4(in_pos, 1.0));
    v_layer = in_layer;
    // shadow-map coordinates, offset along the normal on the sun's side (affine: exact per pixel)
    vec3 ns = dot(in_normal, sun_dir) >= 0.0 ? in_normal : -in_normal;
    v_light = (light_mvp * vec4(in_pos + ns * shadow_offset, 1.0)).xyz * 0.5 + 0.5;
    v_world = in_pos; v_normal = in_normal; v_uv = in_uv; v_tint = in_tint; v_mat = in_mat;
}
"""

_FS_MAIN = """
#version 330
uniform sampler2DArray tex;
uniform sampler2DShadow shadow_map;
uniform int use_shadow;
uniform int pcf4;
uniform float shadow_texel;    // one texel in shadow-map uv units
uniform vec3 sun_dir;          // toward the sun, NED
uniform vec3 sun_rad;
uniform vec3 amb_rad;
uniform vec3 cam_center;
uniform vec3 light_pos[16];
uniform vec3 light_rad[16];
uniform float light_r2[16];
in vec3 v_world; in vec3 v_normal; in vec2 v_uv; in vec3 v_tint; in vec2 v_mat; in float v_z;
in vec3 v_light;
flat in float v_layer;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_geo;  // (depth, unused): evaluated at the pixel centre
#CAMERA

float lit_fraction() {
    vec3 s = v_light;
    if (s.x < 0.0 || s.y < 0.0 || s.x > 1.0 || s.y > 1.0) return 1.0;
    s.z = min(s.z, 1.0);
    if (pcf4 == 0) return texture(shadow_map, s);
    float o = 0.75 * shadow_texel;
    return 0.25 * (texture(shadow_map, s + vec3(-o, -o, 0.0)) + texture(shadow_map, s + vec3(o, -o, 0.0))
                 + texture(shadow_map, s + vec3(-o, o, 0.0)) + texture(shadow_map, s + vec3(o, o, 0.0)));
}

void main() {
    vec4 texel = texture(tex, vec3(v_uv, v_layer));
#ifdef DECAL
    if (texel.a < 0.004) discard;             // only decals discard: opaque draws keep early-z
    float alpha = texel.a;
#else
    float alpha = 1.0;
#endif
    vec3 albedo = texel.rgb * texel.rgb * v_tint;  // sRGB-ish decode (gamma 2)
    vec3 n = normalize(v_normal);
    vec3 V = normalize(cam_center - v_world);
    if (dot(n, V) < 0.0) n = -n;                 // double-sided
    float ndl = max(dot(n, sun_dir), 0.0);
    float sh = (use_shadow == 1 && ndl > 0.0) ? lit_fraction() : 1.0;
    float hemi = 0.6 - 0.4 * n.z;                // more sky from above (NED: up is -z)
    float shin = 48.0;
    vec3 H = normalize(sun_dir + V);
    vec3 col = albedo * (sun_rad * (ndl * sh) + amb_rad * hemi);
    if (v_mat.y > 0.0) col += sun_rad * (v_mat.y * pow(max(dot(n, H), 0.0), shin) * ndl * sh);
    // N_LIGHTS is a compile-time constant (one program per count in use): llvmpipe runs a loop with
    // a uniform bound, or code behind a false branch, at full cost even when it does nothing.
#if N_LIGHTS > 0
    {
        for (int i = 0; i < N_LIGHTS; ++i) {
            vec3 L = light_pos[i] - v_world;
            float d2 = max(dot(L, L), 1e-4);
            vec3 Ln = L * inversesqrt(d2);
            float nl = max(dot(n, Ln), 0.0);
            col += light_rad[i] * (albedo * (nl * min(1.0, light_r2[i] / d2)));  // diffuse only
        }
    }
#endif
    col += albedo * v_mat.x;                     // emissive
    f_color = vec4(camera_response(col), alpha);
    f_geo = vec2(v_z, alpha);
}
"""

_VS_GEOM = """
#version 330
uniform mat4 mvp;
uniform mat4 world_to_cam;
in vec3 in_pos; in vec2 in_uv; in float in_id;
out float v_z; out vec2 v_uv; flat out float v_id;
invariant gl_Position;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_z = (world_to_cam * vec4(in_pos, 1.0)).z;
    v_uv = in_uv; v_id = in_id;
}
"""

_FS_GEOM = """
#version 330
uniform sampler2DArray tex;
in float v_z; in vec2 v_uv; flat in float v_id;
out vec2 f_out;
void main() {
#ifdef DECAL
    if (texture(tex, vec3(v_uv, 0.0)).a < 0.25) discard;
#endif
    f_out = vec2(v_z, v_id + 1.0);
}
"""

_VS_SHADOW = """
#version 330
uniform mat4 light_mvp;
in vec3 in_pos;
void main() { gl_Position = light_mvp * vec4(in_pos, 1.0); }
"""

_FS_SHADOW = """
#version 330
void main() {}
"""

_VS_SKY = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 1.0, 1.0); }   // at the far plane: drawn only where empty
"""

_FS_SKY = """
#version 330
uniform mat3 ray_mat;           // pixel (u, v, 1) -> world ray direction
uniform vec3 sky_zenith; uniform vec3 sky_horizon; uniform vec3 sun_dir; uniform vec3 sun_rad;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_geo;
#CAMERA
void main() {
    vec3 d = normalize(ray_mat * vec3(gl_FragCoord.xy - 0.5, 1.0));
    float up = -d.z;
    vec3 sky = up >= 0.0 ? mix(sky_horizon, sky_zenith, sqrt(up)) : sky_horizon * (1.0 + 0.5 * up);
    float c = max(dot(d, sun_dir), 0.0);
    sky += sun_rad * (3.0 * pow(c, 600.0) + 0.15 * pow(c, 8.0));
    f_color = vec4(camera_response(sky), 1.0);
    f_geo = vec2(0.0);
}
"""


_FS_FETCH = """
#version 330
uniform sampler2DMS geo;
out vec2 f_out;
void main() { f_out = texelFetch(geo, ivec2(gl_FragCoord.xy), 0).xy; }  // sample 0, no blending
"""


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


def _gl(m: np.ndarray) -> bytes:
    """A numpy matrix as column-major float32 bytes for a GLSL mat uniform."""
    return np.ascontiguousarray(np.asarray(m, dtype=np.float32).T).tobytes()


def _set_uniforms(prog, values: dict) -> None:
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


def _vertex_data(meshes: Sequence[tuple[int, Mesh]]) -> tuple[np.ndarray, np.ndarray]:
    """Interleaved vertices (N×14 float32) and faces (M×3 int32) of several meshes with their ids."""
    blocks, faces, offset = [], [], 0
    for obj_id, m in meshes:
        n = len(m.vertices)
        mat = m.material
        block = np.empty((n, _FLOATS_PER_VERTEX), np.float32)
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
class _Part:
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


class Renderer:
    """Renders one site (with scene changes applied) under a lighting; owns one EGL context.

    Use from one thread only; a context manager (``with Renderer(...) as r:``).
    """

    def __init__(
        self,
        site: Site,
        lighting: Lighting,
        changes: Sequence[changes_mod.Change] = (),
        config: RenderConfig = RenderConfig(),
    ) -> None:
        import moderngl

        self.config = config
        self.site = changes_mod.apply_changes(site, changes)
        self.lighting = lighting
        self.object_names: list[str] = [m.name for m in self.site.meshes]
        if not self.site.meshes:
            raise RenderError(f"site {site.name!r} has no meshes to render")
        try:
            self._ctx = moderngl.create_context(standalone=True, backend="egl", require=330)
        except Exception as e:  # moderngl raises plain Exception for a missing EGL/driver
            raise RenderError(f"cannot create a headless EGL OpenGL 3.3 context: {e}") from e
        self._released = False
        self._size: tuple[int, int] | None = None
        self._samples = 0
        self._arrays: list = []
        self._shadow_key: tuple | None = None
        self._shadow_tex = None
        self._light_mvp = np.eye(4)
        self._shadow_offset = 0.0
        self.gl_renderer = renderer = str(self._ctx.info.get("GL_RENDERER", ""))
        self.software = any(w in renderer.lower() for w in ("llvmpipe", "softpipe", "swrast", "lavapipe"))
        want = self.config.anisotropy if self.config.anisotropy is not None else (1.0 if self.software else 8.0)
        self.anisotropy = float(max(1.0, min(want, self._ctx.max_anisotropy)))
        msaa = self.config.msaa if self.config.msaa is not None else (0 if self.software else 4)
        self.msaa = int(msaa) if msaa > 1 else 0
        # the silhouette filter reads the depth/id pre-pass, which exists only without MSAA
        self.fxaa = self.msaa == 0 and bool(self.config.fxaa if self.config.fxaa is not None else True)
        with self._ctx:
            self._build()
        log.debug(
            "renderer for %s: %d meshes, %d triangles, %d parts on %s",
            self.site.name,
            len(self.object_names),
            self.triangles,
            len(self._parts),
            self.gl_renderer,
        )

    # ---- setup --------------------------------------------------------------------------------

    def _build(self) -> None:
        ctx = self._ctx
        cam = _GLSL_CAMERA

        def variant(src: str, decal: bool) -> str:
            src = src.replace("#CAMERA", cam)
            return src.replace("#version 330", "#version 330\n#define DECAL", 1) if decal else src

        # an opaque and a decal variant of each: a shader that may discard loses early depth testing
        self._variant = variant
        self._progs_main: dict[tuple[bool, int], object] = {}  # (decal, light count) -> program, lazily
        self._progs_geom = {
            d: ctx.program(vertex_shader=_VS_GEOM, fragment_shader=variant(_FS_GEOM, d)) for d in (False, True)
        }
        self._prog_shadow = ctx.program(vertex_shader=_VS_SHADOW, fragment_shader=_FS_SHADOW)
        self._prog_sky = ctx.program(vertex_shader=_VS_SKY, fragment_shader=_FS_SKY.replace("#CAMERA", cam))
        _set_uniforms(self._progs_geom[True], {"tex": 0})
        quad = np.array([-1, -1, 3, -1, -1, 3], np.float32)  # one triangle covering the screen
        self._quad_vbo = ctx.buffer(quad.tobytes())
        self._vao_sky = ctx.vertex_array(self._prog_sky, [(self._quad_vbo, "2f", "in_xy")])
        self._prog_fxaa = ctx.program(vertex_shader=_VS_SKY, fragment_shader=_FS_FXAA)
        self._prog_fxaa["img"] = 3
        self._prog_fxaa["geo"] = 4
        self._vao_fxaa = ctx.vertex_array(self._prog_fxaa, [(self._quad_vbo, "2f", "in_xy")])
        self._prog_noise = ctx.program(vertex_shader=_VS_SKY, fragment_shader=_FS_NOISE)
        self._prog_noise["img"] = 3
        self._vao_noise = ctx.vertex_array(self._prog_noise, [(self._quad_vbo, "2f", "in_xy")])
        self._prog_fetch = ctx.program(vertex_shader=_VS_SKY, fragment_shader=_FS_FETCH)
        self._prog_fetch["geo"] = 2
        self._vao_fetch = ctx.vertex_array(self._prog_fetch, [(self._quad_vbo, "2f", "in_xy")])

        # All opaque meshes in one buffer: one draw for depth/ids and one for the shadow map. Colour
        # draws group by texture size (one texture array each) and are built on the first colour frame.
        # Decals each get their own part, drawn after the opaque geometry.
        opaque = [(i, m) for i, m in enumerate(self.site.meshes) if not changes_mod.is_decal(m) and len(m.faces)]
        decals = [(i, m) for i, m in enumerate(self.site.meshes) if changes_mod.is_decal(m)]
        self._parts: list[_Part] = []
        self.triangles = 0
        for members, decal in [(opaque, False)] + [([d], True) for d in decals]:
            if not members:
                continue
            data, faces = _vertex_data(members)
            self.triangles += len(faces)
            vbo, ibo = ctx.buffer(data.tobytes()), ctx.buffer(faces.tobytes())
            geom = ctx.vertex_array(self._progs_geom[decal], [(vbo, *_GEOM[decal])], ibo)
            shadow = None
            if not decal:
                cast = np.concatenate([np.full(len(m.faces), m.cast_shadow) for _, m in members])
                if cast.any():
                    sibo = ctx.buffer(np.ascontiguousarray(faces[cast]).tobytes())
                    shadow = ctx.vertex_array(self._prog_shadow, [(vbo, _LAYOUT_SHADOW, "in_pos")], sibo)
            self._parts.append(_Part(members, vbo, ibo, geom, shadow, decal))
        self._dummy_tex = ctx.texture((1, 1), 4, bytes([255, 255, 255, 255]))
        self._dummy_array = ctx.texture_array((1, 1, 1), 4, bytes([255, 255, 255, 255]))
        self._bounds = self._scene_box()

    def _scene_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Box of the shadow casters, clipped to the site's fly box grown by ``shadow_extent_m``."""
        casters = [m for m in self.site.meshes if m.cast_shadow and not changes_mod.is_decal(m) and len(m.vertices)]
        if not casters:
            return np.zeros(3), np.zeros(3)
        lo = np.min([m.vertices.min(0) for m in casters], axis=0).astype(np.float64)
        hi = np.max([m.vertices.max(0) for m in casters], axis=0).astype(np.float64)
        e = self.config.shadow_extent_m
        lo = np.maximum(lo, np.asarray(self.site.bounds_min) - e)
        hi = np.minimum(hi, np.asarray(self.site.bounds_max) + e)
        return lo, np.maximum(hi, lo)

    def _texture_array(self, images: list[np.ndarray], repeat: bool):
        import moderngl

        h, w = images[0].shape[:2]
        data = b"".join(np.ascontiguousarray(im).tobytes() for im in images)
        tex = self._ctx.texture_array((w, h, len(images)), 4, data, alignment=1)
        tex.repeat_x = tex.repeat_y = repeat
        tex.build_mipmaps()
        tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        tex.anisotropy = self.anisotropy
        self._arrays.append(tex)
        return tex

    def _ensure_colour_draws(self, part: _Part) -> None:
        """Load a part's textures into arrays (one per image size) and build its colour draws."""
        ctx = self._ctx
        if part.colour is None:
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
                arrays[size] = self._texture_array([imgs[k] for k in ks], repeat=not part.decal)
                layer_of.update({k: (size, i) for i, k in enumerate(ks)})
            layers, faces_by_size, offset = [], {}, 0
            for _, m in part.members:
                size, layer = layer_of[m.material.texture]
                layers.append(np.full(len(m.vertices), layer, np.float32))
                faces_by_size.setdefault(size, []).append(m.faces + offset)
                offset += len(m.vertices)
            part.layers = ctx.buffer(np.concatenate(layers).tobytes())
            part.colour = [
                (ctx.buffer(np.concatenate(fs).astype(np.int32).tobytes()), arrays[size])
                for size, fs in faces_by_size.items()
            ]

    def _main_program(self, decal: bool, n_lights: int):
        key = (decal, n_lights)
        prog = self._progs_main.get(key)
        if prog is None:
            header = f"#version 330\n#define N_LIGHTS {n_lights}"
            src = self._variant(_FS_MAIN, decal).replace("#version 330", header, 1)
            prog = self._ctx.program(vertex_shader=_VS_MAIN, fragment_shader=src)
            _set_uniforms(prog, {"tex": 0, "shadow_map": 1})
            self._progs_main[key] = prog
        return prog

    def _colour_draws(self, part: _Part, n_lights: int) -> list[tuple[object, object]]:
        """(vertex array, texture array) pairs drawing ``part`` with the program for ``n_lights``."""
        self._ensure_colour_draws(part)
        prog = self._main_program(part.decal, n_lights)
        draws = []
        for i, (ibo, tex) in enumerate(part.colour):
            vao = part.vaos.get((n_lights, i))
            if vao is None:
                vao = self._ctx.vertex_array(
                    prog, [(part.vbo, _LAYOUT_MAIN, *_ATTRS_MAIN), (part.layers, "1f", "in_layer")], ibo
                )
                part.vaos[(n_lights, i)] = vao
            draws.append((vao, tex))
        return draws

    def _ensure_targets(self, K: Intrinsics) -> None:
        import moderngl

        size = (int(K.width), int(K.height))
        if size == self._size:
            return
        if size[0] < 1 or size[1] < 1:
            raise ConfigError(f"image size must be positive, got {size[0]}×{size[1]}")
        self._release_targets()
        ctx = self._ctx
        samples = min(self.msaa, ctx.max_samples)
        # the depth/id pass: exact depth and object index at pixel centres
        self._geo = ctx.texture(size, 2, dtype="f4")
        self._geo.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._geo_depth = ctx.depth_renderbuffer(size)
        self._fbo_geo = ctx.framebuffer([self._geo], self._geo_depth)
        self._samples = samples
        if samples:
            # multisampled colour; depth along the optical axis rides along as a second target and
            # is read from sample 0 (the value at the pixel centre of the surface covering it)
            self._ms_color = ctx.renderbuffer(size, 4, samples=samples)
            self._ms_depth = ctx.depth_renderbuffer(size, samples=samples)
            self._ms_geo = ctx.texture(size, 2, samples=samples, dtype="f4")
            self._fbo_ms = ctx.framebuffer([self._ms_color, self._ms_geo], self._ms_depth)
            self._fbo_ms_rgb = ctx.framebuffer([self._ms_color])  # the colour buffer alone, to resolve
            self._ldr = ctx.texture(size, 4)
            self._fbo_ldr = ctx.framebuffer([self._ldr])
        else:
            # no MSAA: the depth/id pass doubles as a depth pre-pass, so each pixel is shaded once
            self._ldr = ctx.texture(size, 4)
            self._fbo_ldr = ctx.framebuffer([self._ldr], self._geo_depth)
            self._fbo_ldr.depth_mask = False
        self._ldr.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._aa = ctx.texture(size, 4)
        self._fbo_aa = ctx.framebuffer([self._aa])
        self._noisy = ctx.renderbuffer(size, 4)
        self._fbo_noisy = ctx.framebuffer([self._noisy])
        self._size = size

    def _release_targets(self) -> None:
        if self._size is None:
            return
        names = ["_fbo_ldr", "_ldr", "_fbo_aa", "_aa", "_fbo_noisy", "_noisy", "_fbo_geo", "_geo", "_geo_depth"]
        if self._samples:
            names += ["_fbo_ms", "_fbo_ms_rgb", "_ms_color", "_ms_geo", "_ms_depth"]
        for name in names:
            getattr(self, name).release()
        self._size = None

    # ---- shadows ------------------------------------------------------------------------------

    def _shadows_active(self) -> bool:
        return (
            self.config.shadows
            and self.lighting.shadows
            and self.lighting.sun_intensity > 0
            and self.lighting.sun_direction[2] < -0.01
            and any(p.vao_shadow is not None for p in self._parts)
        )

    def _ensure_shadow_map(self) -> None:
        key = (self.lighting.sun_direction, self.config.shadow_map_size)
        if key == self._shadow_key:
            return
        ctx = self._ctx
        S = self.config.shadow_map_size
        if self._shadow_tex is None or self._shadow_tex.size != (S, S):
            if self._shadow_tex is not None:
                self._shadow_fbo.release()
                self._shadow_tex.release()
            self._shadow_tex = ctx.depth_texture((S, S))
            self._shadow_tex.compare_func = "<="
            self._shadow_tex.repeat_x = self._shadow_tex.repeat_y = False
            self._shadow_fbo = ctx.framebuffer(depth_attachment=self._shadow_tex)
        # Orthographic light camera looking along the light (from the sun toward the scene).
        f = -np.asarray(self.lighting.sun_direction, dtype=np.float64)
        helper = np.array([1.0, 0.0, 0.0]) if abs(f[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(helper, f)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(f, e1)
        Rl = np.stack([e1, e2, f])
        lo, hi = self._bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        q = corners @ Rl.T
        qlo, qhi = q.min(0), q.max(0)
        pad = 0.01 * max(float(np.max(qhi - qlo)), 1.0)
        qlo, qhi = qlo - pad, qhi + pad
        scale = 2.0 / (qhi - qlo)
        ortho = np.eye(4)
        ortho[:3, :3] = np.diag(scale) @ Rl
        ortho[:3, 3] = -1.0 - qlo * scale
        self._light_mvp = ortho
        texel_m = float(max(qhi[0] - qlo[0], qhi[1] - qlo[1])) / S
        self._shadow_offset = 1.5 * texel_m
        self._shadow_fbo.use()
        self._shadow_fbo.clear(depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        ctx.polygon_offset = (1.5, 4.0)
        self._prog_shadow["light_mvp"].write(_gl(ortho))
        for p in self._parts:
            if p.vao_shadow is not None:
                p.vao_shadow.render()
        ctx.polygon_offset = (0.0, 0.0)
        self._shadow_key = key

    # ---- public API ---------------------------------------------------------------------------

    def set_lighting(self, lighting: Lighting) -> None:
        """Switch lighting; the shadow map is redrawn on the next frame if the sun moved."""
        self.lighting = lighting

    def _fixtures(self, center: np.ndarray) -> list:
        if not (self.lighting.fixtures_on or self.site.indoor) or not self.site.fixtures:
            return []
        fx = sorted(self.site.fixtures, key=lambda f: float(np.sum((np.asarray(f.position_ned) - center) ** 2)))
        return fx[:MAX_FIXTURES]

    def _matrices(self, pose: Pose, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        if K.fx <= 0 or K.fy <= 0:
            raise ConfigError(f"focal lengths must be > 0, got fx={K.fx}, fy={K.fy}")
        w2c = pose.matrix
        return projection_matrix(K, self.config.near, self.config.far) @ w2c, w2c

    def _draw_colour(self, pose: Pose, K: Intrinsics, noise_seed: int | None) -> tuple[np.ndarray, np.ndarray]:
        ctx, L = self._ctx, self.lighting
        mvp, _ = self._matrices(pose, K)
        shadows = self._shadows_active()
        if shadows:
            self._ensure_shadow_map()
        u: dict[str, object] = {
            "mvp": _gl(mvp),
            "cam_z": (*pose.R[2], pose.t[2]),
            "use_shadow": int(shadows),
            "pcf4": int(self.config.pcf_taps == 4),
        }
        if shadows:
            u.update(
                light_mvp=_gl(self._light_mvp),
                shadow_offset=self._shadow_offset,
                shadow_texel=1.0 / self.config.shadow_map_size,
            )
            self._shadow_tex.use(1)
        else:
            self._dummy_tex.use(1)  # never sampled, but the unit must hold something
        sun = np.asarray(L.sun_direction)
        sun_rad = np.asarray(L.sun_color) * L.sun_intensity * (sun[2] < 0.0)
        center = pose.center
        u.update(
            sun_dir=tuple(sun),
            sun_rad=tuple(sun_rad),
            cam_center=tuple(center),
            amb_rad=tuple(np.asarray(L.ambient_color) * L.ambient_intensity),
        )
        fixtures = self._fixtures(center)
        if fixtures:
            pos = np.zeros((MAX_FIXTURES, 3), np.float32)
            rad = np.zeros((MAX_FIXTURES, 3), np.float32)
            r2 = np.zeros(MAX_FIXTURES, np.float32)
            gain = L.indoor_fixture_gain if self.site.indoor else L.fixture_gain
            for i, f in enumerate(fixtures):
                pos[i] = f.position_ned
                rad[i] = np.asarray(f.color) * f.intensity * gain
                r2[i] = f.radius_m**2
            u.update(light_pos=pos.tobytes(), light_rad=rad.tobytes(), light_r2=r2.tobytes())
        cam_u = {"gain": tuple(L.exposure * np.asarray(L.white_balance)), "inv_gamma": 1.0 / L.gamma}
        for decal in (False, True):
            _set_uniforms(self._main_program(decal, len(fixtures)), {**u, **cam_u})
        ps = self._prog_sky
        _set_uniforms(ps, cam_u)

        if self._samples:
            self._fbo_ms.use()
            self._fbo_ms.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
            depth = None
        else:
            depth, _ = self._draw_geometry(pose, K, ids=False, decals=False)
            self._fbo_ldr.use()
            self._fbo_ldr.clear(0.0, 0.0, 0.0, 1.0)  # colour only: depth_mask is off
            ctx.depth_func = "<="
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        ctx.disable(ctx.BLEND)
        for p in self._parts:
            draws = self._colour_draws(p, len(fixtures))
            if p.decal:
                ctx.enable(ctx.BLEND)
                ctx.blend_func = (ctx.SRC_ALPHA, ctx.ONE_MINUS_SRC_ALPHA, ctx.ZERO, ctx.ONE)
                ctx.polygon_offset = (-1.0, -2.0)
                ctx.depth_func = "<="
            for vao, tex in draws:
                tex.use(0)
                vao.render()
        ctx.disable(ctx.BLEND)
        ctx.polygon_offset = (0.0, 0.0)
        if not self.site.indoor:
            ps["ray_mat"].write(_gl(pose.R.T @ np.linalg.inv(K.K)))
            ps["sky_zenith"] = tuple(L.sky_zenith)
            ps["sky_horizon"] = tuple(L.sky_horizon)
            ps["sun_dir"] = tuple(sun)
            ps["sun_rad"] = tuple(sun_rad)
            ctx.depth_func = "<="
            self._vao_sky.render()
        ctx.depth_func = "<"
        if self._samples:
            ctx.copy_framebuffer(self._fbo_ldr, self._fbo_ms_rgb)
        final, image = self._fbo_ldr, self._ldr
        ctx.disable(ctx.DEPTH_TEST)
        if self.fxaa:
            self._prog_fxaa["size"] = (K.width, K.height)
            self._fbo_aa.use()
            image.use(3)
            self._geo.use(4)
            self._vao_fxaa.render()
            final, image = self._fbo_aa, self._aa
        if noise_seed is not None:
            _set_uniforms(
                self._prog_noise,
                {
                    "gamma": L.gamma,
                    "noise_read": L.noise_read,
                    "noise_shot": L.noise_shot,
                    "seed": int(noise_seed) % (2**32),
                },
            )
            self._fbo_noisy.use()
            image.use(3)
            self._vao_noise.render()
            final = self._fbo_noisy
        out = bytearray(K.width * K.height * 3)
        final.read_into(out, components=3, alignment=1)
        rgb = np.frombuffer(out, np.uint8).reshape(K.height, K.width, 3)
        if depth is None:
            geo = bytearray(K.width * K.height * 8)
            self._fbo_geo.use()
            ctx.disable(ctx.DEPTH_TEST)
            self._ms_geo.use(2)
            self._vao_fetch.render()
            self._fbo_geo.read_into(geo, components=2, dtype="f4", alignment=1)
            depth = np.frombuffer(geo, np.float32).reshape(K.height, K.width, 2)[..., 0].copy()
            depth[depth <= 0] = np.inf
        return rgb, depth

    def _draw_geometry(
        self, pose: Pose, K: Intrinsics, ids: bool = True, decals: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Depth (and ids) at pixel centres. As the colour pass's depth pre-pass it leaves decals out:
        they must blend over the surface beneath, which their nearer depth would otherwise hide."""
        ctx = self._ctx
        mvp, w2c = self._matrices(pose, K)
        for prog in self._progs_geom.values():
            _set_uniforms(prog, {"mvp": _gl(mvp), "world_to_cam": _gl(w2c)})
        self._fbo_geo.use()
        self._fbo_geo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        ctx.disable(ctx.BLEND)
        self._dummy_array.use(0)  # llvmpipe samples even behind a false branch: keep that sampling cheap
        for p in self._parts:
            if p.decal and not decals:
                continue
            if p.decal:
                ctx.polygon_offset = (-1.0, -2.0)
                ctx.depth_func = "<="
                self._ensure_colour_draws(p)
                p.colour[0][1].use(0)
            p.vao_geom.render()
        ctx.polygon_offset = (0.0, 0.0)
        ctx.depth_func = "<"
        n = 2 if ids else 1
        out = bytearray(K.width * K.height * 4 * n)
        self._fbo_geo.read_into(out, components=n, dtype="f4", alignment=1)
        g = np.frombuffer(out, np.float32).reshape(K.height, K.width, n)
        depth = g[..., 0].copy()
        depth[depth <= 0] = np.inf
        if not ids:
            return depth, None
        return depth, np.rint(g[..., 1]).astype(np.int32) - 1

    def _check(self, pose: Pose, K: Intrinsics) -> None:
        if self._released:
            raise RenderError("renderer is closed")
        if not isinstance(pose, Pose) or not isinstance(K, Intrinsics):
            raise ConfigError(f"render needs a geometry.Pose and geometry.Intrinsics, got {type(pose)}, {type(K)}")
        if not (np.all(np.isfinite(pose.R)) and np.all(np.isfinite(pose.t))):
            raise ConfigError("render pose has non-finite values")

    def render(self, pose: Pose, K: Intrinsics, *, noise_seed: int | None = None) -> Frame:
        """RGB (uint8 H×W×3) and depth (float32 H×W, metres along the optical axis, inf on empty).

        ``noise_seed`` None renders without sensor noise; an int adds the lighting's noise, the same
        noise for the same seed.
        """
        self._check(pose, K)
        try:
            with self._ctx:
                self._ensure_targets(K)
                rgb, depth = self._draw_colour(pose, K, noise_seed)
        except (ConfigError, RenderError):
            raise
        except Exception as e:  # moderngl reports GL failures as plain Exception
            raise RenderError(f"rendering {self.site.name!r} failed: {e}") from e
        return Frame(rgb, depth)

    def render_geometry(self, pose: Pose, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """(depth float32 H×W metres along the optical axis, inf on empty; ids int32 H×W, -1 empty)."""
        self._check(pose, K)
        try:
            with self._ctx:
                self._ensure_targets(K)
                return self._draw_geometry(pose, K)
        except (ConfigError, RenderError):
            raise
        except Exception as e:  # moderngl reports GL failures as plain Exception
            raise RenderError(f"rendering {self.site.name!r} failed: {e}") from e

    def render_ids(self, pose: Pose, K: Intrinsics) -> np.ndarray:
        """H×W int32 index into ``object_names`` of the object seen at each pixel centre, -1 on empty."""
        return self.render_geometry(pose, K)[1]

    def close(self) -> None:
        if self._released:
            return
        self._released = True
        with self._ctx:
            self._release_targets()
        self._ctx.release()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
