"""Pieces of the simulator localization benchmark: query poses, thinning, alignment, summaries."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rephoto import geometry as g
from rephoto.bench.localize_sim import QUICK, SimBenchConfig, _errors, _summary, align_to_truth, query_poses, thin_shots
from rephoto.sim.sites import get_site
from rephoto.stage1.survey import Waypoint, point_clearance, site_triangles


def test_query_poses_are_near_viewpoints_clear_and_reproducible():
    cfg = SimBenchConfig()
    site = get_site("indoor")
    tris = site_triangles(site)
    a = query_poses("indoor", 12, cfg, np.random.default_rng(3), ["gauge_1", "pipes_1"])
    b = query_poses("indoor", 12, cfg, np.random.default_rng(3), ["gauge_1", "pipes_1"])
    assert len(a) == 12
    assert all(np.allclose(p.t, q.t) and np.allclose(p.R, q.R) for (_, p), (_, q) in zip(a, b, strict=True))
    assert {n for n, _ in a} <= {"gauge_1", "pipes_1"}
    for name, pose in a:
        vp = site.viewpoints[name]
        assert np.linalg.norm(pose.center - np.array(vp.position_ned)) < 2.5
        assert point_clearance(pose.center, tris) >= cfg.survey.clearance_m
        # looking roughly the viewpoint's way
        assert g.rotation_angle(pose.R, vp.camera_pose().R) < math.radians(45)


def test_thin_keeps_shots_only_and_respects_the_limit():
    wps = [Waypoint((float(i), 0.0, -1.0), 0.0, 0.0, "v", capture=i % 5 != 0) for i in range(100)]
    shots = thin_shots(wps, None)
    assert len(shots) == 80 and all(w.capture for w in shots)
    few = thin_shots(wps, 30)
    assert len(few) == 30 and few[0] == shots[0] and few[-1] == shots[-1]


def test_alignment_recovers_a_similarity_and_scores_poses_in_the_world():
    rng = np.random.default_rng(0)
    s, Q, T = 0.37, Rotation.random(random_state=1).as_matrix(), np.array([3.0, -1.0, 2.0])
    truth, poses = {}, []
    for k in range(10):
        p = g.camera_pose_from_vehicle(rng.normal(size=3) * 3, rng.uniform(-3, 3), rng.uniform(-0.5, 0.3))
        truth[f"{k}.jpg"] = p
        sfm = g.Pose.from_center(p.R @ Q.T, s * Q @ p.center + T)
        poses.append(sfm.matrix)
    loc = SimpleNamespace(names=list(truth), poses=np.stack(poses))
    sim, rms = align_to_truth(loc, truth)
    assert rms < 1e-9 and sim.s == pytest.approx(1 / s)
    p = truth["3.jpg"]
    est = g.Pose.from_center(p.R @ Q.T, s * Q @ (p.center + [0.05, 0, 0]) + T)
    d, a = _errors(est, p, sim)
    assert d == pytest.approx(0.05, abs=1e-9) and a < 1e-9


def test_summary_counts_failures_and_takes_medians():
    errs = [(0.01, math.radians(0.1)), None, (0.03, math.radians(0.3)), (0.02, math.radians(0.2))]
    row = _summary("indoor", "dusk", errs, [0.5, 0.7, 0.6, 0.8], {"map_images": 60})
    assert row["localized_pct"] == pytest.approx(75.0)
    assert row["median_cm"] == pytest.approx(2.0) and row["median_deg"] == pytest.approx(0.2)
    assert row["s_per_query"] == pytest.approx(0.65) and row["map_images"] == 60
    empty = _summary("indoor", "night", [None, None], [1.0, 1.0], {})
    assert empty["localized_pct"] == 0.0 and math.isnan(empty["median_cm"])


def test_quick_preset_plans_about_sixty_map_images():
    from rephoto.stage1.survey import plan_waypoints

    shots = thin_shots(plan_waypoints(get_site("indoor"), QUICK.survey), QUICK.max_map_images)
    assert 45 <= len(shots) <= QUICK.max_map_images
    assert len({w.viewpoint for w in shots if not w.viewpoint.startswith("link:")}) == 4
