"""Ground-truth flow: agrees with geometry.flow_from_depth, invalid where occluded or out of view."""

from __future__ import annotations

import numpy as np

from rephoto import geometry
from rephoto.geometry import Intrinsics
from rephoto.sim import scene
from rephoto.sim.groundtruth import gt_flow
from rephoto.sim.lighting import get_lighting
from rephoto.sim.render import RenderConfig, Renderer
from rephoto.sim.scene import Material, Site

W, H = 160, 120


def make_site() -> Site:
    ground = scene.quad("ground", [[-40, -40, 0], [-40, 40, 0], [40, 40, 0], [40, -40, 0]], Material("grass", 2.0))
    wall = scene.box("wall", (12, 0, -3), (0.4, 16, 6), Material("brick", 2.0))
    pillar = scene.box("pillar", (6, 1.0, -2), (0.6, 0.6, 4), Material("gravel"))
    return Site("g", "flow test", (ground, wall, pillar), {}, {}, (), (-40, -40, -20), (40, 40, 0), False)


def test_gt_flow_matches_geometry_and_marks_occlusion():
    site = make_site()
    K_a = Intrinsics.from_hfov(W, H, np.radians(70))
    K_b = K_a.zoomed(1.2)
    pose_a = geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -2.0]), 0.0, 0.0)
    pose_b = geometry.camera_pose_from_vehicle(np.array([0.5, -2.5, -2.2]), 0.15, 0.05)
    with Renderer(site, get_lighting("noon"), (), RenderConfig(msaa=0)) as r:
        flow, valid = gt_flow(r, pose_a, K_a, pose_b, K_b)
        depth_a, ids_a = r.render_geometry(pose_a, K_a)
        _, ids_b = r.render_geometry(pose_b, K_b)
        wall, pillar = r.object_names.index("wall"), r.object_names.index("pillar")
    assert flow.shape == (H, W, 2) and flow.dtype == np.float32 and valid.dtype == bool
    ref, ref_valid = geometry.flow_from_depth(depth_a, pose_a, K_a, pose_b, K_b)
    assert not np.any(valid & ~ref_valid)
    assert np.array_equal(flow[valid], ref[valid])
    assert np.all(flow[~valid] == 0)

    # independent occlusion reference: where a sees the wall, look up what b sees at the landing pixel
    ys, xs = np.nonzero(ids_a == wall)
    land = np.stack([xs, ys], 1) + ref[ys, xs]
    xb, yb = np.rint(land[:, 0]).astype(int), np.rint(land[:, 1]).astype(int)
    inside = (xb >= 0) & (xb < W) & (yb >= 0) & (yb < H)
    seen_b = np.full(len(xs), -1)
    seen_b[inside] = ids_b[yb[inside], xb[inside]]
    hidden = seen_b == pillar
    visible = seen_b == wall
    assert hidden.sum() > 100  # the pillar does hide part of the wall in b
    assert np.mean(~valid[ys[hidden], xs[hidden]]) > 0.97
    assert np.mean(valid[ys[visible], xs[visible]]) > 0.97
    assert not valid[ys[~inside], xs[~inside]].any()  # landing outside image b
    assert not valid[~np.isfinite(depth_a)].any()  # sky


def test_true_keypoint_alignment_error_is_zero_at_the_target_and_the_sideways_shift_at_a_wall():
    """A camera facing the wall (12 m ahead, its face at 11.8 m) moved 0.1 m sideways: every keypoint on the
    wall truly moves f·0.1 / 11.8 px; at the target pose, 0 px; keypoints on the sky are not counted."""
    from rephoto.sim.groundtruth import keypoint_alignment_error

    site = make_site()
    K = Intrinsics.from_hfov(W, H, np.radians(40))
    target = geometry.camera_pose_from_vehicle(np.array([0.0, 0.0, -3.0]), 0.0, 0.0)
    moved = geometry.camera_pose_from_vehicle(np.array([0.0, 0.1, -3.0]), 0.0, 0.0)
    rng = np.random.default_rng(3)
    on_wall = np.stack([rng.uniform(30, 95, 50), rng.uniform(30, 55, 50)], axis=1)  # left of the pillar
    with Renderer(site, get_lighting("noon"), (), RenderConfig(msaa=0)) as r:
        zero, n0 = keypoint_alignment_error(r, target, K, target, K, on_wall)
        shifted, n1 = keypoint_alignment_error(r, target, K, moved, K, on_wall)
        sky = np.array([[80.0, 2.0]])  # the wall is 6 m tall, 12 m away: the top rows see the sky
        none, n_sky = keypoint_alignment_error(r, target, K, moved, K, sky)
    assert n0 == n1 == 50 and zero < 1e-9
    assert abs(shifted - K.fx * 0.1 / 11.8) < 0.02
    assert n_sky == 0 and np.isnan(none)
