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
either winding renders. Output is deterministic for the same inputs (same driver). The GLSL lives in
``rephoto/sim/shaders/``; ``render_gl`` holds the GL plumbing (uniforms, vertex layout, textures).

A Renderer owns one GL context: create and use it from one thread. Never fork a process that holds
one (start workers with the ``spawn`` method).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rephoto.errors import ConfigError, RenderError, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim import scene_changes as changes_mod
from rephoto.sim.lighting import Lighting
from rephoto.sim.render_gl import (
    ATTRS_MAIN,
    LAYOUT_GEOM,
    LAYOUT_MAIN,
    LAYOUT_SHADOW,
    Part,
    caster_box,
    gl_matrix,
    light_camera,
    load_colour_draws,
    projection_matrix,
    set_uniforms,
    shader,
    texture_array,
    variant,
    vertex_data,
)
from rephoto.sim.scene import Site

log = logging.getLogger(__name__)

MAX_FIXTURES = 16  # the nearest this many lit fixtures light a frame


@dataclass(frozen=True, kw_only=True)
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
        check_fields(
            self,
            {
                "msaa": (self.msaa or 0) >= 0,
                "shadow_map_size": self.shadow_map_size >= 64,
                "pcf_taps": self.pcf_taps in (1, 4),
                "near": 0 < self.near < self.far,
            },
        )


@dataclass(frozen=True)
class Frame:
    """A rendered frame: rgb uint8 H×W×3; depth float32 H×W metres along the optical axis, inf on empty."""

    rgb: np.ndarray
    depth: np.ndarray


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
        self._build_programs()
        self._build_parts()
        ctx = self._ctx
        self._dummy_tex = ctx.texture((1, 1), 4, bytes([255, 255, 255, 255]))
        self._dummy_array = ctx.texture_array((1, 1, 1), 4, bytes([255, 255, 255, 255]))
        self._bounds = caster_box(self.site, self.config.shadow_extent_m)

    def _build_programs(self) -> None:
        """The depth/id, shadow and full-screen programs; the colour programs are built as needed."""
        ctx = self._ctx
        self._progs_main: dict[tuple[bool, int], object] = {}  # (decal, light count) -> program, lazily
        self._progs_geom = {
            d: ctx.program(vertex_shader=shader("geometry.vert"), fragment_shader=variant(shader("geometry.frag"), d))
            for d in (False, True)
        }
        self._prog_shadow = ctx.program(vertex_shader=shader("shadow.vert"), fragment_shader=shader("shadow.frag"))
        screen = shader("fullscreen.vert")
        self._prog_sky = ctx.program(vertex_shader=screen, fragment_shader=variant(shader("sky.frag"), False))
        set_uniforms(self._progs_geom[True], {"tex": 0})
        quad = np.array([-1, -1, 3, -1, -1, 3], np.float32)  # one triangle covering the screen
        self._quad_vbo = ctx.buffer(quad.tobytes())
        self._vao_sky = ctx.vertex_array(self._prog_sky, [(self._quad_vbo, "2f", "in_xy")])
        self._prog_fxaa = ctx.program(vertex_shader=screen, fragment_shader=shader("fxaa.frag"))
        self._prog_fxaa["img"] = 3
        self._prog_fxaa["geo"] = 4
        self._vao_fxaa = ctx.vertex_array(self._prog_fxaa, [(self._quad_vbo, "2f", "in_xy")])
        self._prog_noise = ctx.program(vertex_shader=screen, fragment_shader=shader("noise.frag"))
        self._prog_noise["img"] = 3
        self._vao_noise = ctx.vertex_array(self._prog_noise, [(self._quad_vbo, "2f", "in_xy")])
        self._prog_fetch = ctx.program(vertex_shader=screen, fragment_shader=shader("fetch.frag"))
        self._prog_fetch["geo"] = 2
        self._vao_fetch = ctx.vertex_array(self._prog_fetch, [(self._quad_vbo, "2f", "in_xy")])

    def _build_parts(self) -> None:
        ctx = self._ctx
        # All opaque meshes in one buffer: one draw for depth/ids and one for the shadow map. Colour
        # draws group by texture size (one texture array each) and are built on the first colour frame.
        # Decals each get their own part, drawn after the opaque geometry.
        opaque = [(i, m) for i, m in enumerate(self.site.meshes) if not changes_mod.is_decal(m) and len(m.faces)]
        decals = [(i, m) for i, m in enumerate(self.site.meshes) if changes_mod.is_decal(m)]
        self._parts: list[Part] = []
        self.triangles = 0
        for members, decal in [(opaque, False)] + [([d], True) for d in decals]:
            if not members:
                continue
            data, faces = vertex_data(members)
            self.triangles += len(faces)
            vbo, ibo = ctx.buffer(data.tobytes()), ctx.buffer(faces.tobytes())
            geom = ctx.vertex_array(self._progs_geom[decal], [(vbo, *LAYOUT_GEOM[decal])], ibo)
            shadow = None
            if not decal:
                cast = np.concatenate([np.full(len(m.faces), m.cast_shadow) for _, m in members])
                if cast.any():
                    sibo = ctx.buffer(np.ascontiguousarray(faces[cast]).tobytes())
                    shadow = ctx.vertex_array(self._prog_shadow, [(vbo, LAYOUT_SHADOW, "in_pos")], sibo)
            self._parts.append(Part(members, vbo, ibo, geom, shadow, decal))

    def _texture_array(self, images: list[np.ndarray], repeat: bool):
        tex = texture_array(self._ctx, images, repeat, self.anisotropy)
        self._arrays.append(tex)
        return tex

    def _ensure_colour_draws(self, part: Part) -> None:
        """Load a part's textures into arrays (one per image size) and build its colour draws."""
        if part.colour is None:
            load_colour_draws(self._ctx, part, self._texture_array)

    def _main_program(self, decal: bool, n_lights: int):
        key = (decal, n_lights)
        prog = self._progs_main.get(key)
        if prog is None:
            header = f"#version 330\n#define N_LIGHTS {n_lights}"
            src = variant(shader("main.frag"), decal).replace("#version 330", header, 1)
            prog = self._ctx.program(vertex_shader=shader("main.vert"), fragment_shader=src)
            set_uniforms(prog, {"tex": 0, "shadow_map": 1})
            self._progs_main[key] = prog
        return prog

    def _colour_draws(self, part: Part, n_lights: int) -> list[tuple[object, object]]:
        """(vertex array, texture array) pairs drawing ``part`` with the program for ``n_lights``."""
        self._ensure_colour_draws(part)
        prog = self._main_program(part.decal, n_lights)
        draws = []
        for i, (ibo, tex) in enumerate(part.colour):
            vao = part.vaos.get((n_lights, i))
            if vao is None:
                vao = self._ctx.vertex_array(
                    prog, [(part.vbo, LAYOUT_MAIN, *ATTRS_MAIN), (part.layers, "1f", "in_layer")], ibo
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
        ortho, self._shadow_offset = light_camera(self.lighting.sun_direction, self._bounds, S)
        self._light_mvp = ortho
        self._shadow_fbo.use()
        self._shadow_fbo.clear(depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        ctx.polygon_offset = (1.5, 4.0)
        self._prog_shadow["light_mvp"].write(gl_matrix(ortho))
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
        """The colour frame (with its depth): uniforms, surfaces, sky, then anti-aliasing and noise."""
        sun, sun_rad, n_lights = self._set_colour_uniforms(pose, K)
        depth = self._draw_surfaces(pose, K, n_lights)
        if not self.site.indoor:
            self._draw_sky(pose, K, sun, sun_rad)
        self._ctx.depth_func = "<"
        final = self._post_process(K, noise_seed)
        out = bytearray(K.width * K.height * 3)
        final.read_into(out, components=3, alignment=1)
        rgb = np.frombuffer(out, np.uint8).reshape(K.height, K.width, 3)
        if depth is None:
            depth = self._read_sample_depth(K)
        return rgb, depth

    def _set_colour_uniforms(self, pose: Pose, K: Intrinsics) -> tuple[np.ndarray, np.ndarray, int]:
        """Draw the shadow map if needed and set the colour programs' uniforms: (sun, sun radiance, lights)."""
        L = self.lighting
        mvp, _ = self._matrices(pose, K)
        shadows = self._shadows_active()
        if shadows:
            self._ensure_shadow_map()
        u: dict[str, object] = {
            "mvp": gl_matrix(mvp),
            "cam_z": (*pose.R[2], pose.t[2]),
            "use_shadow": int(shadows),
            "pcf4": int(self.config.pcf_taps == 4),
        }
        if shadows:
            u.update(
                light_mvp=gl_matrix(self._light_mvp),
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
            u.update(self._fixture_uniforms(fixtures))
        cam_u = {"gain": tuple(L.exposure * np.asarray(L.white_balance)), "inv_gamma": 1.0 / L.gamma}
        for decal in (False, True):
            set_uniforms(self._main_program(decal, len(fixtures)), {**u, **cam_u})
        set_uniforms(self._prog_sky, cam_u)
        return sun, sun_rad, len(fixtures)

    def _fixture_uniforms(self, fixtures: list) -> dict[str, bytes]:
        """The point lights' positions, radiances and squared radii, as float32 uniform arrays."""
        pos = np.zeros((MAX_FIXTURES, 3), np.float32)
        rad = np.zeros((MAX_FIXTURES, 3), np.float32)
        r2 = np.zeros(MAX_FIXTURES, np.float32)
        L = self.lighting
        gain = L.indoor_fixture_gain if self.site.indoor else L.fixture_gain
        for i, f in enumerate(fixtures):
            pos[i] = f.position_ned
            rad[i] = np.asarray(f.color) * f.intensity * gain
            r2[i] = f.radius_m**2
        return {"light_pos": pos.tobytes(), "light_rad": rad.tobytes(), "light_r2": r2.tobytes()}

    def _draw_surfaces(self, pose: Pose, K: Intrinsics, n_lights: int) -> np.ndarray | None:
        """Shade the meshes, opaque then decals; the depth pre-pass's depth without MSAA, else None."""
        ctx = self._ctx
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
            draws = self._colour_draws(p, n_lights)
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
        return depth

    def _draw_sky(self, pose: Pose, K: Intrinsics, sun: np.ndarray, sun_rad: np.ndarray) -> None:
        """The sky gradient and sun glow, wherever no surface was drawn (at the far plane)."""
        ps, L = self._prog_sky, self.lighting
        ps["ray_mat"].write(gl_matrix(pose.R.T @ np.linalg.inv(K.K)))
        ps["sky_zenith"] = tuple(L.sky_zenith)
        ps["sky_horizon"] = tuple(L.sky_horizon)
        ps["sun_dir"] = tuple(sun)
        ps["sun_rad"] = tuple(sun_rad)
        self._ctx.depth_func = "<="
        self._vao_sky.render()

    def _post_process(self, K: Intrinsics, noise_seed: int | None):
        """Resolve MSAA, then silhouette anti-aliasing and sensor noise as asked: the finished framebuffer."""
        ctx, L = self._ctx, self.lighting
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
            noise = {"gamma": L.gamma, "noise_read": L.noise_read, "noise_shot": L.noise_shot}
            set_uniforms(self._prog_noise, {**noise, "seed": int(noise_seed) % (2**32)})
            self._fbo_noisy.use()
            image.use(3)
            self._vao_noise.render()
            final = self._fbo_noisy
        return final

    def _read_sample_depth(self, K: Intrinsics) -> np.ndarray:
        """Depth along the optical axis from sample 0 of the multisampled second target (inf on empty)."""
        ctx = self._ctx
        geo = bytearray(K.width * K.height * 8)
        self._fbo_geo.use()
        ctx.disable(ctx.DEPTH_TEST)
        self._ms_geo.use(2)
        self._vao_fetch.render()
        self._fbo_geo.read_into(geo, components=2, dtype="f4", alignment=1)
        depth = np.frombuffer(geo, np.float32).reshape(K.height, K.width, 2)[..., 0].copy()
        depth[depth <= 0] = np.inf
        return depth

    def _draw_geometry(
        self, pose: Pose, K: Intrinsics, ids: bool = True, decals: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Depth (and ids) at pixel centres. As the colour pass's depth pre-pass it leaves decals out:
        they must blend over the surface beneath, which their nearer depth would otherwise hide."""
        ctx = self._ctx
        mvp, w2c = self._matrices(pose, K)
        for prog in self._progs_geom.values():
            set_uniforms(prog, {"mvp": gl_matrix(mvp), "world_to_cam": gl_matrix(w2c)})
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
