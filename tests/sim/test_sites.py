"""The three simulated sites: structure (fast, numpy ray casts) and renders (SIFT-rich, not repetitive)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from rephoto import geometry
from rephoto.errors import ConfigError
from rephoto.sim import sites
from rephoto.sim.scene import Site

SITES = ["campus", "indoor", "yard"]
# approximate footprint (sorted horizontal extents of the flyable box, metres) from the issue
FOOTPRINT = {"indoor": (8.0, 16.0), "yard": (10.0, 45.0), "campus": (40.0, 50.0)}


def _triangles(site: Site) -> tuple[np.ndarray, np.ndarray]:
    """All triangles (T×3×3) and their outward normals (T×3) from the vertex normals."""
    tris, norms = [], []
    for m in site.meshes:
        tris.append(m.vertices[m.faces].astype(np.float64))
        n = m.normals[m.faces].astype(np.float64).mean(1)
        norms.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12))
    return np.concatenate(tris), np.concatenate(norms)


def _cast(tris: np.ndarray, origin: np.ndarray, d: np.ndarray) -> tuple[float, int]:
    """Distance to the first triangle hit along the ray (inf if none) and its index."""
    return geometry.ray_triangles(origin, d, tris)


_DIRS = np.array(
    [[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)], dtype=np.float64
)
_DIRS /= np.linalg.norm(_DIRS, axis=1, keepdims=True)


@pytest.fixture(scope="module", params=SITES)
def site(request) -> Site:
    return sites.get_site(request.param)


@pytest.fixture(scope="module")
def tri_cache():
    return {}


def _tris(site: Site, cache: dict):
    if site.name not in cache:
        cache[site.name] = _triangles(site)
    return cache[site.name]


# ---- registry -----------------------------------------------------------------------------


def test_site_names_and_cache():
    assert sites.site_names() == ["campus", "indoor", "yard"]
    assert sites.get_site("yard") is sites.get_site("yard")
    with pytest.raises(ConfigError, match=r"unknown site 'x'; known: campus, indoor, yard"):
        sites.get_site("x")


@pytest.mark.parametrize("name", SITES)
def test_build_is_fast_and_deterministic(name):
    import importlib

    module = importlib.import_module(f"rephoto.sim.sites.{name}")
    t0 = time.perf_counter()
    a = module.build()
    dt = time.perf_counter() - t0
    assert dt < 2.0, f"{name} took {dt:.2f} s to build"
    b = module.build()
    assert a.mesh_names() == b.mesh_names()
    assert all(
        np.array_equal(m.vertices, n.vertices) and m.material == n.material
        for m, n in zip(a.meshes, b.meshes, strict=True)
    )


# ---- structure ----------------------------------------------------------------------------


def test_dimensions_and_budget(site):
    lo, hi = np.asarray(site.bounds_min), np.asarray(site.bounds_max)
    assert np.all(hi > lo)
    ext = sorted((hi - lo)[:2])
    want = FOOTPRINT[site.name]
    assert abs(ext[0] - want[0]) <= 0.15 * want[0] and abs(ext[1] - want[1]) <= 0.15 * want[1], ext
    assert hi[2] == pytest.approx(0.0), "the flyable box reaches the ground (take-off and landing)"
    n_tri = sum(len(m.faces) for m in site.meshes)
    assert 1000 < n_tri <= 60_000
    assert site.indoor == (site.name == "indoor")


def test_names_movables_surfaces_fixtures(site, tri_cache):
    names = site.mesh_names()
    assert len(names) == len(set(names)), "mesh names must be unique"
    assert len(site.movable) >= 4 and set(site.movable) <= set(names)
    assert len(site.fixtures) >= 3
    assert len({f.name for f in site.fixtures}) == len(site.fixtures)
    assert len(site.surfaces) >= 4
    tris, _ = _tris(site, tri_cache)
    for name, s in site.surfaces.items():
        assert s.name == name
        u, v, n = (np.asarray(x) for x in (s.u_axis, s.v_axis, s.normal))
        assert np.linalg.norm(u) == pytest.approx(1) and np.linalg.norm(v) == pytest.approx(1)
        assert abs(u @ v) < 1e-6 and np.allclose(np.cross(u, v), n, atol=1e-6)
        # the surface lies on geometry: looking back along -normal from 0.3 m in front of a 5×5 grid of
        # its points, most rays stop within 5 cm of its plane (a window or pipe may cover some)
        on = 0
        for a in np.linspace(0.1, 0.9, 5):
            for c in np.linspace(0.1, 0.9, 5):
                p = np.asarray(s.origin) + u * s.size[0] * a + v * s.size[1] * c
                d, _ = _cast(tris, p + 0.3 * n, -n)
                on += abs(d - 0.3) < 0.05
        assert on >= 13, f"surface {name}: only {on}/25 of its points lie on a mesh"


def test_indoor_shell():
    s = sites.get_site("indoor")
    ceiling = s.mesh("ceiling")
    assert not ceiling.cast_shadow  # lets the sun preset light the hall as through skylights
    assert ceiling.vertices[:, 2].max() < s.bounds_min[2]
    assert len([f for f in s.fixtures if f.name.startswith("lamp")]) >= 4


def test_viewpoints_inside_bounds_clear_and_aimed(site, tri_cache):
    vps = site.viewpoints
    assert 5 <= len(vps) <= 8
    assert all(k == v.name for k, v in vps.items())
    lo, hi = np.asarray(site.bounds_min), np.asarray(site.bounds_max)
    tris, normals = _tris(site, tri_cache)
    for vp in vps.values():
        p = np.asarray(vp.position_ned, dtype=np.float64)
        assert np.all(p > lo) and np.all(p < hi), f"{vp.name} outside the flyable box"
        if site.indoor:
            assert -5.0 < p[2] < -0.5
        else:
            assert -10.0 <= p[2] <= -1.5, f"{vp.name} altitude {-p[2]:.1f} m"
        back, nearest = 0, np.inf
        for d in _DIRS:
            t, i = _cast(tris, p, d)
            nearest = min(nearest, t)
            back += i >= 0 and float(normals[i] @ d) > 0
        assert nearest > 0.4, f"{vp.name} is {nearest:.2f} m from geometry"
        assert back <= len(_DIRS) // 2, f"{vp.name} seems to be inside a mesh"
        pose = vp.camera_pose()
        axis = pose.R.T @ np.array([0.0, 0.0, 1.0])
        t, _ = _cast(tris, p, axis)
        assert 1.5 <= t <= 6.0, f"{vp.name}: subject {t:.2f} m along the optical axis"


# ---- renders: SIFT-rich and not fooled by repetition ---------------------------------------

K = geometry.Intrinsics.from_hfov(640, 480, np.deg2rad(70.0))


@pytest.fixture(scope="module")
def noon_views(site):
    """Noon renders of every viewpoint and of a view 0.3 m to its right (and 5 cm up)."""
    render = pytest.importorskip("rephoto.sim.render")
    from rephoto.sim.lighting import get_lighting

    try:
        r = render.Renderer(site, get_lighting("noon"))
    except render.RenderError as e:  # no EGL here
        pytest.skip(str(e))
    out = {}
    with r:
        for vp in site.viewpoints.values():
            pose = vp.camera_pose()
            right = pose.R.T @ np.array([1.0, 0.0, 0.0])
            moved = geometry.Pose.from_center(pose.R, pose.center + 0.3 * right + np.array([0.0, 0.0, -0.05]))
            out[vp.name] = (pose, r.render(pose, K).rgb, moved, r.render(moved, K).rgb)
    return out


def _gray(rgb):
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


@pytest.mark.slow
def test_viewpoints_are_sift_rich(site, noon_views):
    sift = cv2.SIFT_create()
    counts = {k: len(sift.detect(_gray(v[1]), None)) for k, v in noon_views.items()}
    assert min(counts.values()) >= 500, counts


@pytest.mark.slow
def test_sift_matches_are_geometrically_right(site, noon_views):
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    for name, (pose_a, a, pose_b, b) in noon_views.items():
        ka, da = sift.detectAndCompute(_gray(a), None)
        kb, db = sift.detectAndCompute(_gray(b), None)
        good = [m for m, n in matcher.knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
        assert len(good) >= 100, f"{name}: {len(good)} matches"
        ua = np.array([ka[m.queryIdx].pt for m in good])
        ub = np.array([kb[m.trainIdx].pt for m in good])
        F = geometry.fundamental_from_poses(K, pose_a, K, pose_b)
        err = geometry.sampson_error(F, ua, ub)
        assert np.mean(err < 1.0) >= 0.9, f"{name}: only {np.mean(err < 1.0):.0%} of matches under 1 px"
        assert np.median(err) < 0.5, f"{name}: median Sampson error {np.median(err):.2f} px"


@pytest.mark.slow
def test_texture_memory_budget(site, noon_views):
    from rephoto.sim import textures

    keys = {m.material.texture for m in site.meshes}
    total = sum(textures.get_texture(k).nbytes for k in keys)
    assert total <= 85e6, f"{site.name}: {total / 1e6:.0f} MB of textures"
    assert max(textures.get_texture(k).shape[0] for k in keys) <= 1024
