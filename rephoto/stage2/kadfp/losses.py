"""KADFP training losses: SED (Eq. 5-6), BiT (Eq. 7), keypoints (Eq. 8), total (Eq. 4).

Shapes: flows B×2×H×W on the source image's grid (x_dst = x_src + flow), masks B×H×W (bool or
float), fundamental matrices B×3×3 with x_b^T F x_a = 0, keypoints B×N×2 with a B×N mask.
Each loss is a mean over valid pixels / keypoints (the paper writes sums; a mean keeps the scale
independent of the crop size), so a perfect prediction gives exactly 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rephoto import geometry
from rephoto.errors import check_fields
from rephoto.stage2.kadfp.corr import bilinear_sampler, coords_grid


@dataclass(frozen=True, kw_only=True)
class LossConfig:
    alpha_kp: float = 2.0  # Eq. 4's α (not Eq. 10's shift factor)
    gamma: float = 0.8  # RAFT sequence weighting: iteration i of N weighs gamma**(N-1-i)
    # SED robust scale (px): per-pixel s·log(1 + SED/s), ~SED when small, logarithmic when large
    # (keeps early, wild predictions from dominating without zeroing their gradient).
    sed_scale: float = 20.0
    w_sed: float = 1.0
    w_bit: float = 1.0

    def __post_init__(self) -> None:
        check_fields(self, {"alpha_kp": self.alpha_kp >= 0, "gamma": 0 < self.gamma <= 1,
                            "sed_scale": self.sed_scale > 0, "w_sed": self.w_sed >= 0, "w_bit": self.w_bit >= 0})


def fundamental_torch(
    K_a: geometry.Intrinsics, pose_a: geometry.Pose, K_b: geometry.Intrinsics, pose_b: geometry.Pose
) -> torch.Tensor:
    """``geometry.fundamental_from_poses`` as a float32 3×3 tensor."""
    return torch.from_numpy(geometry.fundamental_from_poses(K_a, pose_a, K_b, pose_b).astype(np.float32))


def _masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean()
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def symmetric_epipolar_distance(flow: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """SED(x, x + flow(x), F) per pixel (Eq. 5): B×2×H×W, B×3×3 -> B×H×W pixels."""
    if flow.ndim != 4 or flow.shape[1] != 2 or F.shape != (flow.shape[0], 3, 3):
        raise ValueError(f"SED needs flow B×2×H×W and F B×3×3, got {tuple(flow.shape)}, {tuple(F.shape)}")
    B, _, H, W = flow.shape
    x = coords_grid(B, H, W, flow.device, flow.dtype)
    xa = torch.cat([x, torch.ones_like(x[:, :1])], dim=1).reshape(B, 3, -1)  # B×3×HW
    xb = torch.cat([x + flow, torch.ones_like(x[:, :1])], dim=1).reshape(B, 3, -1)
    F = F.to(flow.dtype)
    l_b = F @ xa  # epipolar lines in b
    l_a = F.transpose(1, 2) @ xb  # epipolar lines in a
    num = (xb * l_b).sum(1).abs()
    d_b = num / (l_b[:, 0] ** 2 + l_b[:, 1] ** 2).clamp_min(1e-12).sqrt()
    d_a = num / (l_a[:, 0] ** 2 + l_a[:, 1] ** 2).clamp_min(1e-12).sqrt()
    return (d_a + d_b).reshape(B, H, W)


def sed_loss(
    flow: torch.Tensor, F: torch.Tensor, valid: torch.Tensor | None = None, scale: float | None = None
) -> torch.Tensor:
    """L_SED (Eq. 6): mean SED over the valid pixels of image a (``valid`` B×H×W, or B to mask pairs).

    With ``scale`` s, each pixel contributes s·log(1 + SED/s) instead of SED (a robust penalty).
    """
    sed = symmetric_epipolar_distance(flow, F)
    if scale is not None:
        sed = scale * torch.log1p(sed / scale)
    if valid is not None and valid.ndim == 1:
        valid = valid[:, None, None].expand_as(sed)
    return _masked_mean(sed, valid)


def bit_loss(
    flow_fw: torch.Tensor,
    gt_fw: torch.Tensor,
    valid_fw: torch.Tensor,
    flow_bw: torch.Tensor,
    gt_bw: torch.Tensor,
    valid_bw: torch.Tensor,
) -> torch.Tensor:
    """L_BiT (Eq. 7): L1 endpoint error B->B' on S_B plus B'->B on S_B'. Flows B×2×H×W, masks B×H×W."""
    for name, t in (("flow_fw", flow_fw), ("gt_fw", gt_fw), ("flow_bw", flow_bw), ("gt_bw", gt_bw)):
        if t.ndim != 4 or t.shape[1] != 2:
            raise ValueError(f"bit_loss: {name} must be B×2×H×W, got {tuple(t.shape)}")
    fw = _masked_mean((flow_fw - gt_fw).abs().sum(1), valid_fw)
    bw = _masked_mean((flow_bw - gt_bw).abs().sum(1), valid_bw)
    return fw + bw


def sample_flow(flow: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Bilinear flow at sub-pixel points: B×2×H×W, B×N×2 -> B×N×2."""
    s = bilinear_sampler(flow, pts[:, :, None, :])  # B×2×N×1
    return s[..., 0].transpose(1, 2)


def keypoint_loss(
    flow: torch.Tensor, kp_src: torch.Tensor, kp_dst: torch.Tensor, kp_valid: torch.Tensor
) -> torch.Tensor:
    """L_KP (Eq. 8): mean L1 of (x + f(x)) - T(x) at SIFT keypoints x of B. B×N×2 points, B×N mask."""
    if kp_src.shape != kp_dst.shape or kp_src.ndim != 3 or kp_src.shape[-1] != 2:
        raise ValueError(f"keypoint_loss: keypoints must be B×N×2, got {tuple(kp_src.shape)}")
    pred = kp_src + sample_flow(flow, kp_src)
    return _masked_mean((pred - kp_dst).abs().sum(-1), kp_valid)


def sequence_weights(n: int, gamma: float) -> list[float]:
    return [gamma ** (n - 1 - i) for i in range(n)]


def total_loss(
    preds_warp_fw: list[torch.Tensor],
    preds_warp_bw: list[torch.Tensor],
    warp: dict[str, torch.Tensor],
    preds_pose_ab: list[torch.Tensor] | None,
    preds_pose_ba: list[torch.Tensor] | None,
    pose: dict[str, torch.Tensor] | None,
    cfg: LossConfig = LossConfig(),
) -> tuple[torch.Tensor, dict[str, float]]:
    """L = L_SED + L_BiT + α·L_KP (Eq. 4), each summed over GRU iterations with RAFT's γ weights.

    ``warp`` holds ``flow_fw, valid_fw, flow_bw, valid_bw`` (ground truth on B and B') and
    ``kp_src, kp_dst, kp_valid``; ``pose`` holds ``F`` (B×3×3, a->b) and ``valid`` (B) or is None.
    Returns (loss, {"sed", "bit", "kp", "total"} as floats of the final iteration's terms).
    """
    n = len(preds_warp_fw)
    zero = preds_warp_fw[-1].new_zeros(())
    loss = zero
    parts = {"sed": 0.0, "bit": 0.0, "kp": 0.0}
    for i, wgt in enumerate(sequence_weights(n, cfg.gamma)):
        bit = bit_loss(
            preds_warp_fw[i], warp["flow_fw"], warp["valid_fw"], preds_warp_bw[i], warp["flow_bw"], warp["valid_bw"]
        )
        kp = keypoint_loss(preds_warp_fw[i], warp["kp_src"], warp["kp_dst"], warp["kp_valid"])
        sed = zero
        if pose is not None and preds_pose_ab is not None and preds_pose_ba is not None:
            F = pose["F"]
            sed = sed_loss(preds_pose_ab[i], F, pose["valid"], cfg.sed_scale) + sed_loss(
                preds_pose_ba[i], F.transpose(1, 2), pose["valid"], cfg.sed_scale
            )
        loss = loss + wgt * (cfg.w_sed * sed + cfg.w_bit * bit + cfg.alpha_kp * kp)
        if i == n - 1:
            parts = {"sed": float(sed.detach()), "bit": float(bit.detach()), "kp": float(kp.detach())}
    parts["total"] = float(loss.detach())
    return loss, parts
