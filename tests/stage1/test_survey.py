"""Survey planning (fence, clearance, aiming) and one tiny survey flight -> map -> localization."""

import json
import math

import numpy as np
import pytest

from rephoto import geometry as g
from rephoto.errors import ConfigError
from rephoto.sim.scene import Material, Site, Viewpoint, box
from rephoto.sim.sites import get_site
from rephoto.stage1.survey import (
    SURVEY_PRESETS,
    SurveyConfig,
    leg_clear,
    plan_waypoints,
    point_clearance,
    ray_distance,
    site_triangles,
)

MAT = Material("concrete:1")


def _toy_site() -> Site:
    """A 20 m box of airspace with a wall at x = 6 facing -x, a pillar in the way, one viewpoint."""
    meshes = (
        box("wall", (6.5, 0.0, -2.0), (1.0, 10.0, 4.0), MAT),
        box("pillar", (2.0, 0.0, -1.5), (0.6, 0.6, 3.0), MAT),  # between home and the viewpoint
    )
    vp = Viewpoint("wall_1", "the wall", (3.5, 0.0, -1.5), 0.0, 0.0)
    return Site("toy", "", meshes, {"wall_1": vp}, {}, (), (-10.0, -10.0, -8.0), (10.0, 10.0, 0.0), False)


def test_geometry_helpers_measure_distances():
    site = _toy_site()
    tris = site_triangles(site)
    assert tris.shape[1:] == (3, 3)
    assert ray_distance(np.array([3.5, 0.0, -1.5]), np.array([1.0, 0.0, 0.0]), tris) == pytest.approx(2.5)
    assert math.isinf(ray_distance(np.array([3.5, 0.0, -1.5]), np.array([-1.0, 0.0, 0.0]), tris[:12]))
    assert point_clearance(np.array([5.0, 0.0, -1.0]), tris) == pytest.approx(1.0)
    assert point_clearance(np.array([2.0, 0.0, -5.0]), tris) == pytest.approx(2.0)  # above the pillar top


def test_plan_stays_inside_the_fence_clear_of_meshes_and_aims_at_the_subject():
    site = _toy_site()
    cfg = SurveyConfig(clearance_m=0.5, link_spacing_m=None)
    plan = plan_waypoints(site, cfg)
    tris = site_triangles(site)
    shots = [w for w in plan if w.capture]
    # 4 × 2 × 2 candidates; the 4 at the inner lateral offsets of the back row are too close to the pillar
    assert len(shots) == len(cfg.lateral_frac) * len(cfg.height_frac) * len(cfg.standoff_frac) - 4
    assert all(point_clearance(np.array(w.position_ned), tris[12:]) >= 0.5 for w in shots)  # tris[12:]: pillar
    lo = np.array(site.bounds_min) + cfg.fence_margin_m
    hi = np.array(site.bounds_max) - cfg.fence_margin_m
    subject = np.array([6.0, 0.0, -1.5])
    for w in plan:
        p = np.array(w.position_ned)
        assert np.all(p >= lo) and np.all(p <= hi) and p[2] <= -cfg.min_altitude_m
        assert point_clearance(p, tris) >= cfg.clearance_m - 1e-9
    for w in shots:
        axis = w.camera_pose().R.T @ np.array([0.0, 0.0, 1.0])
        to_subject = subject - np.array(w.position_ned)
        cosang = axis @ to_subject / np.linalg.norm(to_subject)
        assert cosang > math.cos(math.radians(1.0))
    yaws = {round(w.yaw, 3) for w in shots}
    pitches = {round(w.gimbal_pitch, 3) for w in shots}
    assert len(yaws) >= 4 and len(pitches) >= 2  # several headings and gimbal pitches
    # the legs, from above home, are clear: the pillar forces a detour (transit points)
    here = np.array([0.0, 0.0, -cfg.takeoff_alt_m])
    assert not leg_clear(here, np.array(shots[0].position_ned), site, tris, cfg) or plan[0].capture
    for w in plan:
        p = np.array(w.position_ned)
        assert leg_clear(here, p, site, tris, cfg)
        here = p
    assert any(not w.capture for w in plan)


def test_plan_rejects_unknown_viewpoints_and_too_much_clearance():
    site = _toy_site()
    with pytest.raises(ConfigError, match="no viewpoint"):
        plan_waypoints(site, SurveyConfig(viewpoints=("nope",)))
    with pytest.raises(ConfigError, match="no reachable shot"):
        plan_waypoints(site, SurveyConfig(clearance_m=9.0))


def test_cli_refuses_an_unknown_survey_preset_in_one_line(tmp_path, capsys):
    from rephoto.cli import main

    assert main(["map", "survey", "--site", "indoor", "--out", str(tmp_path), "--preset", "huge"]) == 2
    err = capsys.readouterr().err
    assert "unknown survey preset 'huge'" in err and "dense" in err and err.count("\n") == 1
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("name", ["indoor", "yard"])
def test_default_plan_of_a_real_site_is_large_and_clear(name):
    site = get_site(name)
    cfg = SURVEY_PRESETS["default"]
    plan = plan_waypoints(site, cfg)
    shots = [w for w in plan if w.capture]
    assert 150 <= len(shots) <= 300
    assert {w.viewpoint for w in shots if not w.viewpoint.startswith("link:")} == set(site.viewpoints)
    links = [w for w in shots if w.viewpoint.startswith("link:")]
    assert len(links) >= 5  # overlapping shots between the viewpoints' groups
    tris = site_triangles(site)
    sample = shots[:: max(1, len(shots) // 25)]
    assert min(point_clearance(np.array(w.position_ned), tris) for w in sample) >= cfg.clearance_m


@pytest.mark.slow
def test_tiny_survey_flight_builds_a_map_that_localizes_a_query(tmp_path):
    from rephoto.sim.lighting import get_lighting
    from rephoto.sim.render import Renderer
    from rephoto.sim.simworld import SimWorld, truth_recorder
    from rephoto.sim.truth import pose_from_json
    from rephoto.stage1.features import FeatureConfig
    from rephoto.stage1.localize import LocalizeConfig, Localizer
    from rephoto.stage1.mapping import MapConfig, QualityGate, build_map
    from rephoto.stage1.survey import read_camera_json, survey

    cfg = SurveyConfig(viewpoints=("gauge_1",), lateral_frac=(-0.4, 0.0, 0.4), speedup=8.0)
    poses: dict = {}
    out = survey(SimWorld.for_site("indoor"), tmp_path / "survey", cfg, on_vehicle=truth_recorder(poses))
    (tmp_path / "truth.json").write_text(json.dumps(poses))
    images = sorted((out / "images").glob("*.jpg"))
    assert len(images) == 12
    meta = json.loads((out / "survey.json").read_text())
    assert meta["site"] == "indoor" and len(meta["images"]) == 12
    K = read_camera_json(out / "camera.json")
    assert (K.width, K.height) == (640, 480)
    # flown where planned (telemetry: the vehicle's own estimate)
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert sorted(truth) == [p.name for p in images]
    for r in meta["images"]:
        assert np.linalg.norm(np.subtract(r["telemetry_ned"], r["planned_ned"])) < 0.2
        true_centre = pose_from_json(truth[r["image"]]).center
        assert np.linalg.norm(true_centre - np.array(r["planned_ned"])) < 0.4  # the estimate drifts a little

    feats = FeatureConfig(max_num_features=1500, first_octave=0)
    version = build_map(out / "images", tmp_path / "map", MapConfig(intrinsics=K, features=feats,
                                                                    gate=QualityGate(min_points=200)))
    loc = Localizer(version, LocalizeConfig())
    # align the SfM map to NED with the telemetry poses of the survey shots (scoring only)
    names = loc.names
    by_name = {r["image"]: r for r in meta["images"]}
    sfm = np.array([-P[:3, :3].T @ P[:3, 3] for P in loc.poses])
    flown = [g.camera_pose_from_vehicle(np.array(by_name[n]["telemetry_ned"]), by_name[n]["telemetry_yaw"],
                                        by_name[n]["telemetry_gimbal_pitch"]) for n in names]
    ned = np.array([p.center for p in flown])
    sim = g.umeyama(sfm, ned)
    # rotation from the camera orientations (12 centres within ~1.5 m with 5 cm of drift fix it to ~2° only)
    R_al = g.nearest_rotation(sum(f.R.T @ P[:3, :3] for f, P in zip(flown, loc.poses, strict=True)))
    assert np.median(np.linalg.norm(sim.apply(sfm) - ned, axis=1)) < 0.1

    vp = get_site("indoor").viewpoints["gauge_1"]
    q_pose = g.camera_pose_from_vehicle(np.array(vp.position_ned) + [0.0, 0.2, -0.1], vp.yaw + 0.05, vp.gimbal_pitch)
    with Renderer(get_site("indoor"), get_lighting("overcast")) as r:
        rgb = r.render(q_pose, K, noise_seed=3).rgb
    res = loc.localize(rgb, K)
    dist = float(np.linalg.norm(sim.apply(res.pose.center)[0] - q_pose.center))
    ang = g.rotation_angle(res.pose.R @ R_al.T, q_pose.R)
    assert dist < 0.1 and np.degrees(ang) < 1.0, (dist, np.degrees(ang))
