"""Scene changes: spec parsing, application, decals and ground-truth change masks."""

from __future__ import annotations

import numpy as np
import pytest

from rephoto import geometry
from rephoto.errors import ConfigError
from rephoto.geometry import Intrinsics
from rephoto.sim import scene
from rephoto.sim.groundtruth import change_mask
from rephoto.sim.lighting import get_lighting
from rephoto.sim.render import RenderConfig, Renderer
from rephoto.sim.scene import Material, Site, Surface
from rephoto.sim.scene_changes import Change, apply_changes, decal_texture, parse_change, prop_names

K = Intrinsics.from_hfov(160, 120, np.radians(70))


def make_site() -> Site:
    ground = scene.quad(
        "ground", [[-40, -40, 0], [-40, 40, 0], [40, 40, 0], [40, -40, 0]], Material("grass", 2.0), cast_shadow=False
    )
    wall = scene.box("wall", (12, 0, -2), (0.4, 10, 4), Material("brick", 2.0))
    crate = scene.box("crate", (6, -2, -0.5), (1, 1, 1), Material("gravel", 1.0, (0.8, 0.6, 0.4)))
    surf = Surface("wall_face", (11.8, -5.0, 0.0), (0, 1, 0), (0, 0, -1), (10.0, 4.0), (-1, 0, 0))
    return Site(
        "t",
        "test",
        (ground, wall, crate),
        {},
        {"wall_face": surf},
        (),
        (-40, -40, -20),
        (40, 40, 0),
        False,
        movable=("crate",),
    )


def front():
    return geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -1.5]), 0.0, 0.0)


def test_parse_grammar():
    assert parse_change("remove:crate") == Change("remove", "crate")
    m = parse_change("move:crate:1.5,-2,90")
    assert (m.kind, m.target, m.north, m.east) == ("move", "crate", 1.5, -2.0) and m.yaw == pytest.approx(np.pi / 2)
    a = parse_change("add:barrel:3,4")
    assert (a.kind, a.target, a.north, a.east, a.yaw) == ("add", "barrel", 3.0, 4.0, 0.0)
    d = parse_change("damage:wall_face:crack:2,1.5,0.8")
    assert (d.damage, d.s, d.r, d.size_m) == ("crack", 2.0, 1.5, 0.8)
    assert parse_change("damage:wall_face:graffiti").s is None
    for spec in ("damage:wall_face:crack:2,1.5,0.8", "move:crate:1.5,-2,90", "remove:crate"):
        assert parse_change(parse_change(spec).spec()) == parse_change(spec)
    for bad in (
        "explode:crate",
        "remove:",
        "move:crate",
        "move:crate:1",
        "move:crate:a,b",
        "add:crate:1,2,3,4",
        "damage:wall_face:rust",
        "damage:wall_face:crack:1,2",
        "remove:crate:extra",
    ):
        with pytest.raises(ConfigError, match="spec"):
            parse_change(bad)


def test_apply_changes_and_errors():
    site = make_site()
    out = apply_changes(site, [parse_change(s) for s in ("remove:crate", "add:cone:3,4,30", "damage:wall_face:stain")])
    names = out.mesh_names()
    assert "crate" not in names and "added_cone_1" in names and "damage:wall_face:stain:2" in names
    assert "crate" in site.mesh_names()  # input untouched
    lo, hi = out.mesh("added_cone_1").bounds
    assert abs(hi[2]) < 1e-6 and lo[2] < -0.3  # stands on the ground
    assert np.allclose([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2], [3, 4], atol=0.05)
    moved = apply_changes(site, [parse_change("move:crate:2,1,0")]).mesh("crate")
    assert np.allclose(moved.vertices - site.mesh("crate").vertices, [2, 1, 0], atol=1e-5)
    with pytest.raises(ConfigError, match=r"unknown object 'wall'.*known: crate"):
        apply_changes(site, [parse_change("remove:wall")])  # not movable
    with pytest.raises(ConfigError, match=r"unknown surface 'roof'.*known: wall_face"):
        apply_changes(site, [parse_change("damage:roof:crack")])
    with pytest.raises(ConfigError, match="unknown prop 'piano'"):
        apply_changes(site, [parse_change("add:piano:1,1")])
    with pytest.raises(ConfigError, match="outside surface"):
        apply_changes(site, [parse_change("damage:wall_face:crack:30,1,0.5")])
    for p in prop_names():
        assert apply_changes(site, [Change("add", p, 1.0, 1.0)]).meshes[-1].faces.size > 0


def test_decals_deterministic_and_distinct():
    a = decal_texture("decal:graffiti:7")
    assert a.shape == (256, 256, 4) and a.dtype == np.uint8
    assert np.array_equal(a, decal_texture.__wrapped__("decal:graffiti:7"))
    assert not np.array_equal(a, decal_texture("decal:graffiti:8"))
    for kind in ("crack", "stain", "graffiti"):
        alpha = decal_texture(f"decal:{kind}:1")[..., 3]
        assert 0.005 < (alpha > 64).mean() < 0.7
    with pytest.raises(ConfigError):
        decal_texture("decal:mold:1")


def test_removed_box_mask_covers_where_it_was():
    site = make_site()
    pose = front()
    with Renderer(site, get_lighting("noon"), (), RenderConfig(msaa=0)) as r:
        ids = r.render_ids(pose, K)
        was = ids == r.object_names.index("crate")
    assert was.sum() > 100
    mask = change_mask(site, [parse_change("remove:crate")], pose, K)
    assert mask.dtype == bool and mask.shape == (120, 160)
    assert np.array_equal(mask, was)


def test_moved_and_added_masks():
    site = make_site()
    pose = front()
    mask = change_mask(site, [parse_change("move:crate:0,3")], pose, K)
    # covers the old place and the new one (1 m box at east -2 -> east +1)
    uv_old, _ = geometry.project(np.array([[5.5, -2, -0.5]]), pose, K)
    uv_new, _ = geometry.project(np.array([[5.5, 1, -0.5]]), pose, K)
    for uv in (uv_old[0], uv_new[0]):
        assert mask[round(uv[1]), round(uv[0])]
    added = change_mask(site, [parse_change("add:barrel:5,0")], pose, K)
    uv, _ = geometry.project(np.array([[4.7, 0, -0.45]]), pose, K)
    assert added[round(uv[0, 1]), round(uv[0, 0])] and added.sum() > 50


def test_damage_mask_inside_surface_and_empty_when_unseen():
    site = make_site()
    pose = front()
    ch = [parse_change("damage:wall_face:graffiti:5,2,1.5")]
    mask = change_mask(site, ch, pose, K)
    assert mask.sum() > 30
    surf = site.surfaces["wall_face"]
    o, u, v = (np.asarray(x, float) for x in (surf.origin, surf.u_axis, surf.v_axis))
    corners = np.array([o, o + 10 * u, o + 10 * u + 4 * v, o + 4 * v])
    uv, _ = geometry.project(corners, pose, K)
    ys, xs = np.nonzero(mask)
    assert xs.min() >= uv[:, 0].min() - 1 and xs.max() <= uv[:, 0].max() + 1
    assert ys.min() >= uv[:, 1].min() - 1 and ys.max() <= uv[:, 1].max() + 1
    # the decal square itself (s 4.25..5.75, r 1.25..2.75) bounds the mask
    sq = np.array([o + s * u + r * v for s, r in ((4.25, 1.25), (5.75, 1.25), (5.75, 2.75), (4.25, 2.75))])
    uvd, _ = geometry.project(sq, pose, K)
    assert xs.min() >= uvd[:, 0].min() - 1 and xs.max() <= uvd[:, 0].max() + 1
    # the decal shows in the rendered image where the mask says
    with (
        Renderer(site, get_lighting("noon"), (), RenderConfig(msaa=0)) as r0,
        Renderer(site, get_lighting("noon"), ch, RenderConfig(msaa=0)) as r1,
    ):
        a = r0.render(pose, K).rgb.astype(int)
        b = r1.render(pose, K).rgb.astype(int)
    diff = np.abs(a - b).sum(2) > 30
    assert diff[mask].mean() > 0.5 and diff[~mask].mean() < 0.01
    # looking away (south), the change is not seen
    away = geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -1.5]), np.pi, 0.0)
    assert not change_mask(site, ch, away, K).any()
    assert not change_mask(site, [parse_change("remove:crate")], away, K).any()


def test_soft_decal_blends_over_its_surface_in_both_render_paths():
    # regression: the depth pre-pass must not let a decal hide the wall it blends over (dark rims)
    site = make_site()
    pose = front()
    Kn = Intrinsics.from_hfov(160, 120, np.radians(40))
    ch = [parse_change("damage:wall_face:stain:5,2,2.0")]
    mask = change_mask(site, ch, pose, Kn)
    imgs = []
    for cfg in (RenderConfig(msaa=0, fxaa=False), RenderConfig(msaa=4)):
        with Renderer(site, get_lighting("overcast"), ch, cfg) as r:
            imgs.append(r.render(pose, Kn).rgb.astype(float))
    ys, xs = np.nonzero(mask)
    box = (slice(ys.min() - 3, ys.max() + 4), slice(xs.min() - 3, xs.max() + 4))
    assert np.abs(imgs[0][box] - imgs[1][box]).mean() < 3.0
    assert imgs[0][box].mean(2).min() > 0.5 * imgs[1][box].mean(2).min()
