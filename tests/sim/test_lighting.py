"""Lighting presets and global photometric shifts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rephoto import geometry
from rephoto.errors import ConfigError
from rephoto.geometry import Intrinsics
from rephoto.sim import scene
from rephoto.sim.lighting import PRESETS, Lighting, get_lighting, lighting_names, shifted, sun_direction
from rephoto.sim.render import RenderConfig, Renderer
from rephoto.sim.scene import Material, Site


def test_presets_and_lookup():
    names = lighting_names()
    for n in ("noon", "morning", "overcast", "dusk", "night"):
        assert n in names and get_lighting(n).name == n
    with pytest.raises(ConfigError, match="unknown lighting 'x'; known: noon"):
        get_lighting("x")
    # the sun is above the horizon in the day presets, lower in the morning and at dusk than at noon
    el = {n: -PRESETS[n].sun_direction[2] for n in names}
    assert el["noon"] > el["morning"] > el["dusk"] > 0
    assert PRESETS["night"].fixtures_on and PRESETS["dusk"].fixtures_on and not PRESETS["noon"].fixtures_on
    assert PRESETS["night"].noise_read > PRESETS["noon"].noise_read
    assert not PRESETS["overcast"].shadows


def test_sun_direction_is_unit_ned():
    d = np.array(sun_direction(90.0, 30.0))  # east, 30 degrees up
    assert np.allclose(d, [0.0, np.cos(np.radians(30)), -0.5])
    assert np.isclose(np.linalg.norm(Lighting(sun_direction=(3.0, 0.0, -4.0)).sun_direction), 1.0)


def test_shifted_multiplies_and_validates():
    base = get_lighting("noon")
    s = shifted(base, exposure=2.0, white_balance=(1.2, 1.0, 0.8), gamma=1.1)
    assert s.exposure == pytest.approx(2.0 * base.exposure)
    assert s.white_balance == pytest.approx(tuple(np.multiply(base.white_balance, (1.2, 1.0, 0.8))))
    assert s.gamma == pytest.approx(1.1 * base.gamma)
    assert shifted(base) == base
    with pytest.raises(ConfigError):
        shifted(base, exposure=0.0)
    with pytest.raises(ConfigError):
        shifted(base, white_balance=(1.0, -1.0, 1.0))


def _site() -> Site:
    ground = scene.quad("ground", [[-20, -20, 0], [-20, 20, 0], [20, 20, 0], [20, -20, 0]], Material("gravel", 2.0))
    wall = scene.box("wall", (8, 0, -2), (0.4, 20, 4), Material("gravel", 2.0))
    return Site("l", "lighting test", (ground, wall), {}, {}, (), (-20, -20, -10), (20, 20, 0), False)


def test_photometric_shifts_change_the_image():
    K = Intrinsics.from_hfov(96, 72, np.radians(60))
    pose = geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -1.5]), 0.0, -0.2)
    base = get_lighting("overcast")
    with Renderer(_site(), base, (), RenderConfig(msaa=0)) as r:
        img0 = r.render(pose, K).rgb.astype(float)
        r.set_lighting(shifted(base, exposure=0.5))
        dark = r.render(pose, K).rgb.astype(float)
        r.set_lighting(shifted(base, white_balance=(1.0, 1.0, 0.6)))
        warm = r.render(pose, K).rgb.astype(float)
        r.set_lighting(shifted(base, gamma=0.5))
        contrasty = r.render(pose, K).rgb.astype(float)
    # exposure halves linear light: with gamma 2.2 the encoded mean drops by about 2 ** (1 / 2.2)
    ratio = img0.mean() / dark.mean()
    assert 1.25 < ratio < 1.5
    assert warm[..., 2].mean() < 0.85 * img0[..., 2].mean() and abs(warm[..., 0].mean() - img0[..., 0].mean()) < 1
    assert contrasty.mean() < 0.8 * img0.mean()


def test_presets_render_differently():
    K = Intrinsics.from_hfov(64, 48, np.radians(60))
    pose = geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -1.5]), 0.0, 0.0)
    means = {}
    with Renderer(_site(), get_lighting("noon"), (), RenderConfig(msaa=0, shadow_map_size=512)) as r:
        for n in lighting_names():
            r.set_lighting(get_lighting(n))
            means[n] = r.render(pose, K).rgb.reshape(-1, 3).mean(0)
    assert means["night"].mean() < 0.4 * means["noon"].mean()
    assert means["dusk"][0] > means["dusk"][2]  # warm low sun
    assert len({tuple(np.round(m, 1)) for m in means.values()}) == len(means)


def test_indoor_night_dims_the_hall_lights():
    """Indoors the lamps are on in every preset; at night the hall runs on dimmed night lighting."""
    import numpy as np

    from rephoto.geometry import Intrinsics
    from rephoto.sim.lighting import get_lighting
    from rephoto.sim.render import Renderer
    from rephoto.sim.sites import get_site

    site = get_site("indoor")
    K = Intrinsics.from_hfov(96, 72, np.deg2rad(70))
    pose = site.viewpoints["gauge_1"].camera_pose()
    with Renderer(site, get_lighting("night")) as r:
        dim = r.render(pose, K).rgb.mean()
        r.set_lighting(dataclasses.replace(get_lighting("night"), indoor_fixture_gain=1.0))
        full = r.render(pose, K).rgb.mean()
    assert dim < 0.8 * full
