from __future__ import annotations

import numpy as np
import pytest
import torch

from rephoto import geometry
from rephoto.stage2.kadfp.losses import (
    LossConfig,
    bit_loss,
    fundamental_torch,
    keypoint_loss,
    sed_loss,
    symmetric_epipolar_distance,
    total_loss,
)

H, W = 24, 32


def _posed_plane() -> tuple[torch.Tensor, torch.Tensor]:
    """Exact flow a->b of a slanted plane seen by two cameras, and F."""
    K = geometry.Intrinsics.from_hfov(W, H, np.deg2rad(60))
    pose_a = geometry.Pose.identity()
    pose_b = geometry.Pose(geometry.rot_y(0.05) @ geometry.rot_x(-0.03), np.array([-0.3, 0.1, 0.05]))
    ys, xs = np.mgrid[0:H, 0:W]
    depth = (4.0 + 0.05 * xs + 0.02 * ys).astype(np.float32)
    flow, valid = geometry.flow_from_depth(depth, pose_a, K, pose_b, K)
    assert valid.all()
    F = fundamental_torch(K, pose_a, K, pose_b)[None]
    return torch.from_numpy(flow).permute(2, 0, 1)[None], F


def test_sed_zero_on_exact_flow_positive_otherwise() -> None:
    flow, F = _posed_plane()
    assert sed_loss(flow, F).item() < 1e-3
    bad = flow + torch.tensor([0.0, 1.5]).view(1, 2, 1, 1)
    assert sed_loss(bad, F).item() > 0.5


def test_sed_known_value_rectified_stereo() -> None:
    """Pure x-translation: epipolar lines are rows; a 1 px vertical error gives ED 1 + 1 = 2."""
    K = geometry.Intrinsics.from_hfov(W, H, np.deg2rad(60))
    F = fundamental_torch(K, geometry.Pose.identity(), K, geometry.Pose(np.eye(3), np.array([-1.0, 0, 0])))[None]
    flow = torch.zeros(1, 2, H, W)
    flow[:, 0] = -3.0  # any disparity is on the epipolar line
    assert sed_loss(flow, F).item() == pytest.approx(0.0, abs=1e-4)
    flow[:, 1] = 1.0
    sed = symmetric_epipolar_distance(flow, F)
    assert torch.allclose(sed, torch.tensor(2.0), atol=1e-4)
    assert sed_loss(flow, F, scale=5.0).item() == pytest.approx(5.0 * np.log1p(2.0 / 5.0), abs=1e-4)


def test_sed_pair_mask() -> None:
    flow, F = _posed_plane()
    bad = (flow + 2.0).repeat(2, 1, 1, 1)
    FF = F.repeat(2, 1, 1)
    both = sed_loss(bad, FF).item()
    masked = sed_loss(torch.cat([flow, bad[:1]]), FF, valid=torch.tensor([1.0, 0.0])).item()
    assert both > 1.0 and masked < 1e-3


def test_bit_zero_on_truth_known_value_otherwise() -> None:
    g = torch.randn(2, 2, H, W)
    gb = torch.randn(2, 2, H, W)
    v = torch.ones(2, H, W)
    vb = torch.ones(2, H, W)
    vb[:, :5] = 0
    assert bit_loss(g, g, v, gb, gb, vb).item() == 0.0
    off = torch.tensor([1.0, -0.5]).view(1, 2, 1, 1)
    # |1| + |-0.5| per pixel, in each direction
    assert bit_loss(g + off, g, v, gb + off, gb, vb).item() == pytest.approx(3.0, abs=1e-5)
    # errors only where the mask is 0 do not count
    e = gb.clone()
    e[:, :, :5] += 10
    assert bit_loss(g, g, v, e, gb, vb).item() == pytest.approx(0.0, abs=1e-6)


def test_keypoint_loss() -> None:
    flow = torch.zeros(1, 2, H, W)
    flow[:, 0] = 2.0
    flow[:, 1] = -1.0
    src = torch.tensor([[[3.5, 4.25], [10.0, 7.0], [0.0, 0.0]]])
    dst = src + torch.tensor([2.0, -1.0])
    valid = torch.tensor([[1.0, 1.0, 0.0]])
    assert keypoint_loss(flow, src, dst, valid).item() == pytest.approx(0.0, abs=1e-5)
    dst2 = dst.clone()
    dst2[0, 0] += torch.tensor([1.0, 1.0])
    assert keypoint_loss(flow, src, dst2, valid).item() == pytest.approx(1.0, abs=1e-5)  # (2 + 0) / 2


def test_total_loss_is_weighted_sum() -> None:
    torch.manual_seed(0)
    flow, F = _posed_plane()
    g = torch.randn(1, 2, H, W)
    warp = {
        "flow_fw": g,
        "valid_fw": torch.ones(1, H, W),
        "flow_bw": -g,
        "valid_bw": torch.ones(1, H, W),
        "kp_src": torch.tensor([[[5.0, 5.0]]]),
        "kp_dst": torch.tensor([[[5.0, 5.0]]]) + g[0, :, 5, 5],
        "kp_valid": torch.ones(1, 1),
    }
    pose = {"F": F, "valid": torch.ones(1)}
    cfg = LossConfig()
    _, parts = total_loss([g], [-g], warp, [flow], [flow], pose, cfg)
    assert parts["bit"] == pytest.approx(0.0) and parts["kp"] == pytest.approx(0.0, abs=1e-5)
    assert parts["sed"] > 0  # the b->a direction given a->b's flow is wrong
    p = g + 0.5
    loss2, parts2 = total_loss([p], [-g], warp, None, None, None, cfg)
    assert parts2["sed"] == 0.0
    assert loss2.item() == pytest.approx(parts2["bit"] + 2.0 * parts2["kp"], rel=1e-5)
    assert parts2["kp"] == pytest.approx(1.0, abs=1e-5)
    # sequence weighting: the earlier prediction weighs gamma
    loss3, _ = total_loss([p, g], [-g, -g], warp, None, None, None, cfg)
    assert loss3.item() == pytest.approx(cfg.gamma * loss2.item(), rel=1e-5)
