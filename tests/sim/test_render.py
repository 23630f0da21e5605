"""Renderer: projection and depth agree with geometry.py, zoom, determinism, shadows, night, noise."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from rephoto import geometry
from rephoto.errors import ConfigError
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim import scene
from rephoto.sim.lighting import Lighting, get_lighting, sun_direction
from rephoto.sim.render import RenderConfig, Renderer
from rephoto.sim.scene import LightFixture, Material, Site, Surface, Viewpoint

W, H = 160, 120


def make_site(extra: tuple = (), fixtures: tuple = ()) -> Site:
    ground = scene.quad(
        "ground", [[-40, -40, 0], [-40, 40, 0], [40, 40, 0], [40, -40, 0]], Material("grass", 2.0), cast_shadow=False
    )
    wall = scene.box("wall", (12, 0, -2), (0.4, 10, 4), Material("brick", 2.0))
    crate = scene.box("crate", (6, -2, -0.5), (1, 1, 1), Material("gravel", 1.0, (0.8, 0.6, 0.4)))
    surf = Surface("wall_face", (11.8, -5.0, 0.0), (0, 1, 0), (0, 0, -1), (10.0, 4.0), (-1, 0, 0))
    vp = Viewpoint("front", "wall from the south", (0.0, 0.0, -1.5), 0.0, 0.0)
    return Site(
        "t",
        "test",
        (ground, wall, crate, *extra),
        {"front": vp},
        {"wall_face": surf},
        tuple(fixtures),
        (-40, -40, -20),
        (40, 40, 0),
        False,
        movable=("crate",),
    )


def front_pose() -> Pose:
    return geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -1.5]), 0.0, 0.0)


K = Intrinsics.from_hfov(W, H, np.radians(70))
FAST = RenderConfig(shadow_map_size=1024)


def test_vertex_lands_on_projected_pixel_subpixel():
    # A fronto-parallel square whose edges project to fractional pixel positions: a pixel centre is
    # covered iff it lies inside, so the first covered column/row must be ceil(edge).
    sq = scene.quad(
        "sq", [[10, -1.13, -2.71], [10, 1.37, -2.71], [10, 1.37, -0.42], [10, -1.13, -0.42]], Material("gravel")
    )
    site = make_site((sq,))
    pose = front_pose()
    K2 = Intrinsics(131.7, 131.7, 80.23, 60.61, W, H)
    with Renderer(site, get_lighting("noon"), (), FAST) as r:
        ids = r.render_ids(pose, K2)
        idx = r.object_names.index("sq")
    uv, _ = geometry.project(sq.vertices, pose, K2)
    cols = np.nonzero((ids == idx).any(axis=0))[0]
    rows = np.nonzero((ids == idx).any(axis=1))[0]
    u_lo, u_hi = uv[:, 0].min(), uv[:, 0].max()
    v_lo, v_hi = uv[:, 1].min(), uv[:, 1].max()
    # the edges sit at least 0.1 px away from a pixel centre, so an offset of 0.1 px or more would fail
    for e in (u_lo, u_hi, v_lo, v_hi):
        assert 0.1 < e % 1.0 < 0.9
    assert cols[0] == np.ceil(u_lo) and cols[-1] == np.floor(u_hi)
    assert rows[0] == np.ceil(v_lo) and rows[-1] == np.floor(v_hi)


@pytest.mark.parametrize("msaa", [None, 4])
def test_depth_is_metric_along_optical_axis(msaa):
    site = make_site()
    # look down at the ground at 40 degrees, rolled a bit: every ground pixel backprojects to z = 0
    pose = geometry.camera_pose_from_vehicle(np.array([-3.0, 1.0, -6.0]), 0.3, -0.7, roll=0.1)
    with Renderer(site, get_lighting("noon"), (), replace(FAST, msaa=msaa)) as r:
        frame = r.render(pose, K)
        depth, ids = r.render_geometry(pose, K)
        g = r.object_names.index("ground")
    assert frame.depth.dtype == np.float32 and frame.depth.shape == (H, W)
    ys, xs = np.nonzero(ids == g)
    assert len(ys) > 2000
    X = geometry.backproject(np.stack([xs, ys], 1).astype(float), depth[ys, xs], pose, K)
    assert np.max(np.abs(X[:, 2])) < 1e-4 * np.max(depth[ys, xs])
    # the frame's depth (from the multisampled pass) matches except on silhouettes and creases, where
    # it takes a neighbouring surface's depth (within the range of the 3×3 neighbourhood)
    same = np.isclose(frame.depth, depth, rtol=1e-4) | (np.isinf(frame.depth) & np.isinf(depth))
    assert same.mean() > 0.98
    p = np.pad(np.where(np.isfinite(depth), depth, 1e9), 1, mode="edge")
    win = np.stack([p[dy : dy + H, dx : dx + W] for dy in (0, 1, 2) for dx in (0, 1, 2)])
    fd = np.where(np.isfinite(frame.depth), frame.depth, 1e9)
    assert np.all(same | ((fd >= 0.99 * win.min(0)) & (fd <= 1.01 * win.max(0))))
    # and a wall face straight ahead at a known distance (wall south face at x = 11.8)
    with Renderer(site, get_lighting("noon"), (), FAST) as r:
        d = r.render(front_pose(), K).depth
    assert abs(d[H // 2 - 10, W // 2] - 11.8) < 1e-3


def test_depth_inf_and_ids_minus_one_on_sky():
    site = make_site()
    pose = geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -1.5]), np.pi, 0.5)  # look up, away from wall
    with Renderer(site, get_lighting("noon"), (), FAST) as r:
        f = r.render(pose, K)
        ids = r.render_ids(pose, K)
    sky = ~np.isfinite(f.depth)
    assert sky[0].all() and (ids[sky] == -1).all() and (ids[~sky] >= 0).all()
    assert sky.mean() > 0.3
    assert f.rgb[0, :, 2].mean() > f.rgb[0, :, 0].mean()  # noon sky is blue


def test_zoom_scales_about_principal_point():
    sq = scene.quad("sq", [[10, 0.3, -2.2], [10, 1.5, -2.2], [10, 1.5, -1.1], [10, 0.3, -1.1]], Material("gravel"))
    site = make_site((sq,))
    pose = front_pose()
    Kz = K.zoomed(2.0)
    with Renderer(site, get_lighting("noon"), (), FAST) as r:
        i1 = r.render_ids(pose, K)
        i2 = r.render_ids(pose, Kz)
        c = r.object_names.index("sq")
    for ids, KK in ((i1, K), (i2, Kz)):
        ys, xs = np.nonzero(ids == c)
        uv, _ = geometry.project(sq.vertices, pose, KK)
        # the silhouette spans exactly what the projected corners predict
        assert xs.min() == np.ceil(uv[:, 0].min()) and xs.max() == np.floor(uv[:, 0].max())
        assert ys.min() == np.ceil(uv[:, 1].min()) and ys.max() == np.floor(uv[:, 1].max())
    # and about the principal point: offsets from (cx, cy) double
    c1 = np.argwhere(i1 == c).mean(0) - [K.cy, K.cx]
    c2 = np.argwhere(i2 == c).mean(0) - [K.cy, K.cx]
    assert np.allclose(c2, 2 * c1, atol=0.6)


@pytest.mark.parametrize("msaa", [None, 4])
def test_deterministic_bytes_and_rgb_layout(msaa):
    site = make_site()
    pose = front_pose()
    cfg = replace(FAST, msaa=msaa)
    with Renderer(site, get_lighting("noon"), (), cfg) as r:
        a = r.render(pose, K, noise_seed=3)
        b = r.render(pose, K, noise_seed=3)
        c = r.render(pose, K, noise_seed=4)
        d = r.render(pose, K)
    with Renderer(site, get_lighting("noon"), (), cfg) as r2:
        e = r2.render(pose, K, noise_seed=3)
    assert a.rgb.dtype == np.uint8 and a.rgb.shape == (H, W, 3)
    assert a.rgb.tobytes() == b.rgb.tobytes() == e.rgb.tobytes()
    assert a.depth.tobytes() == e.depth.tobytes()
    assert a.rgb.tobytes() != c.rgb.tobytes()
    noise = a.rgb.astype(int) - d.rgb.astype(int)
    assert 0.3 < noise.std() < 5  # visible but mild sensor noise at noon
    # row 0 is the top: sky (blue) above, grass (green) below
    assert d.rgb[0, :, 2].mean() > d.rgb[0, :, 1].mean() * 0.9
    assert d.rgb[-1, :, 1].mean() > d.rgb[-1, :, 2].mean()


def test_sun_shadows_fall_away_from_sun():
    site = make_site()
    # look straight down on the crate; sun from the south, 35 degrees up -> shadow to the north
    pose = geometry.camera_pose_from_vehicle(np.array([6.0, -2.0, -9.0]), 0.0, -np.pi / 2)
    light = Lighting(name="t", sun_direction=sun_direction(180.0, 35.0))
    Kd = Intrinsics.from_hfov(W, H, np.radians(60))
    with Renderer(site, light, (), FAST) as r:
        f_on = r.render(pose, Kd)
        ids = r.render_ids(pose, Kd)
        g = r.object_names.index("ground")
    with Renderer(site, light, (), RenderConfig(shadows=False)) as r:
        f_off = r.render(pose, Kd)
    lum_on, lum_off = f_on.rgb.mean(2), f_off.rgb.mean(2)
    dark = (ids == g) & (lum_on < 0.7 * lum_off)
    ys, xs = np.nonzero(dark)
    assert len(ys) > 100
    X = geometry.backproject(np.stack([xs, ys], 1).astype(float), f_on.depth[ys, xs], pose, Kd)
    assert np.mean(X[:, 0] > 6.4) > 0.95  # north of the crate's north face (x = 6.5) up to AA
    # expected length: 1 m high box, sun 35 deg up -> 1/tan(35) = 1.43 m
    assert 6.5 + 1.2 < X[:, 0].max() < 6.5 + 1.7


def test_the_shadow_and_white_balance_lightings_change_what_a_noon_photo_shows():
    """``shadow``: the late-afternoon sun from the west-south-west casts the crate's shadow east-north-east,
    1/tan(25°) = 2.1 m long, where noon's fell north; ``white_balance``: noon's frame, redder and less blue."""
    site = make_site()
    pose = geometry.camera_pose_from_vehicle(np.array([6.0, -2.0, -9.0]), 0.0, -np.pi / 2)
    Kd = Intrinsics.from_hfov(W, H, np.radians(60))
    with Renderer(site, get_lighting("shadow"), (), FAST) as r:
        f_on = r.render(pose, Kd)
        ground = r.render_ids(pose, Kd) == r.object_names.index("ground")
        r.set_lighting(get_lighting("noon"))
        noon = r.render(pose, Kd).rgb.astype(float)
        r.set_lighting(get_lighting("white_balance"))
        wb = r.render(pose, Kd).rgb.astype(float)
    with Renderer(site, get_lighting("shadow"), (), RenderConfig(shadows=False)) as r:
        f_off = r.render(pose, Kd)
    dark = ground & (f_on.rgb.mean(2) < 0.7 * f_off.rgb.mean(2))
    ys, xs = np.nonzero(dark)
    assert len(ys) > 100
    X = geometry.backproject(np.stack([xs, ys], 1).astype(float), f_on.depth[ys, xs], pose, Kd)
    assert np.mean(X[:, 1] > -1.6) > 0.95  # east of the crate's east face (y = -1.5), up to AA
    reach = np.hypot(X[:, 0] - 6.0, X[:, 1] + 2.0).max()  # from the crate's centre
    assert 0.5 + 1.6 < reach < 0.71 + 2.5
    ratio = lambda img: img[..., 0].mean() / img[..., 2].mean()  # noqa: E731
    assert ratio(wb) > 1.25 * ratio(noon)  # (1.19 / 0.65) ** (1 / 2.2) = 1.32 after the gamma


def test_non_casting_mesh_casts_no_shadow():
    canopy = scene.quad(
        "canopy", [[2, -3, -3], [2, 3, -3], [4, 3, -3], [4, -3, -3]], Material("gravel"), cast_shadow=False
    )
    pose = geometry.camera_pose_from_vehicle(np.array([3.0, 0.0, -2.0]), 0.0, -np.pi / 2)
    light = Lighting(name="t", sun_direction=sun_direction(180.0, 80.0))
    outs = []
    for cast in (False, True):
        site = make_site((replace(canopy, cast_shadow=cast),))
        with Renderer(site, light, (), FAST) as r:
            # look at the ground under the canopy from below it (canopy at z=-3, camera at z=-2)
            outs.append(r.render(pose, K).rgb.mean())
    assert outs[0] > 1.5 * outs[1]


def test_night_is_dark_noisy_but_has_structure():
    lamp = LightFixture("lamp", (9.0, 0.0, -3.5), intensity=3.0, radius_m=7.0)
    site = make_site(fixtures=(lamp,))
    pose = front_pose()
    K3 = Intrinsics.from_hfov(480, 360, np.radians(70))
    with Renderer(site, get_lighting("noon"), (), FAST) as r:
        noon = r.render(pose, K3, noise_seed=1).rgb
        r.set_lighting(get_lighting("night"))
        night = r.render(pose, K3, noise_seed=1).rgb
        night2 = r.render(pose, K3, noise_seed=2).rgb
    assert night.mean() < 0.45 * noon.mean()
    assert np.abs(night.astype(int) - night2.astype(int)).mean() > 1.0  # visible noise
    # structure survives: after CLAHE, SIFT keypoints of two frames with different noise match at
    # the same place (noise-born keypoints would not)
    sift = cv2.SIFT_create()
    clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(4, 4))
    feats = [sift.detectAndCompute(clahe.apply(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)), None) for im in (night, night2)]
    (k1, d1), (k2, d2) = feats
    pairs = cv2.BFMatcher().knnMatch(d1, d2, k=2)
    good = [m for m, n in pairs if m.distance < 0.8 * n.distance]
    same = [m for m in good if np.hypot(*np.subtract(k1[m.queryIdx].pt, k2[m.trainIdx].pt)) < 1.5]
    assert len(same) >= 25


def test_silhouette_antialiasing_smooths_edges_not_textures():
    # a tilted dark square against the bright sky: its edges are stair-stepped without anti-aliasing
    c = np.array([10.0, 0.0, -3.0])
    R = geometry.rot_x(0.35)
    corners = c + np.array([[0, -1.5, -1.5], [0, 1.5, -1.5], [0, 1.5, 1.5], [0, -1.5, 1.5]]) @ R.T
    sq = scene.quad("sq", corners, Material("gravel", 0.5, (0.2, 0.2, 0.2)))
    site = Site("aa", "aa", (sq,), {}, {}, (), (-20, -20, -20), (20, 20, 0), False)
    pose = geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -3.0]), 0.0, 0.0)
    out = {}
    for name, cfg in (("off", RenderConfig(msaa=0, fxaa=False)), ("aa", RenderConfig(msaa=0))):
        with Renderer(site, get_lighting("overcast"), (), cfg) as r:
            out[name] = r.render(pose, K).rgb.astype(float)
            ids = r.render_ids(pose, K)
    inside = ids == 0
    core = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert np.array_equal(out["aa"][core], out["off"][core])  # texture untouched
    changed = np.abs(out["aa"] - out["off"]).sum(2) > 6
    assert changed.sum() > 50 and not changed[core].any()
    # the edge pixels changed are the object's own (near side), blended toward the sky
    assert np.all(inside[changed])
    lum = {k: v.mean(2) for k, v in out.items()}
    assert np.mean(lum["aa"][changed] > lum["off"][changed]) > 0.9  # the dark square's rim lightens toward sky


def test_bad_inputs():
    site = make_site()
    with Renderer(site, get_lighting("noon"), (), FAST) as r, pytest.raises(ConfigError):
        r.render(front_pose(), Intrinsics(0.0, 0.0, 1, 1, 4, 4))
    with pytest.raises(ConfigError):
        RenderConfig(pcf_taps=3)
