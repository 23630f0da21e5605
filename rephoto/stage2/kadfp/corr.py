"""RAFT's all-pairs correlation pyramid and its windowed lookup."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bilinear_sampler(img: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Sample img (N×C×H×W) at pixel coords (N×h×w×2, x then y; pixel centres at integers).

    Zero outside the image. Returns N×C×h×w.
    """
    H, W = img.shape[-2:]
    x = 2.0 * coords[..., 0] / max(W - 1, 1) - 1.0
    y = 2.0 * coords[..., 1] / max(H - 1, 1) - 1.0
    grid = torch.stack([x, y], dim=-1)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def coords_grid(batch: int, h: int, w: int, device: torch.device, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Pixel coordinates B×2×h×w (channel 0 = x, 1 = y)."""
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=dtype), torch.arange(w, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([xs, ys], dim=0)[None].expand(batch, -1, -1, -1)


class CorrBlock:
    """All-pairs correlation of fmap1 and fmap2 (B×C×H×W each), pooled into ``levels`` levels.

    ``lookup(coords)`` with coords B×2×H×W (positions in fmap2 of each fmap1 pixel) returns
    B×(levels·(2r+1)²)×H×W correlation features.
    """

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, levels: int, radius: int) -> None:
        if fmap1.shape[:2] != fmap2.shape[:2]:
            raise ValueError(f"feature maps differ: {tuple(fmap1.shape)} vs {tuple(fmap2.shape)}")
        self.levels, self.radius = levels, radius
        B, C, H, W = fmap1.shape
        H2, W2 = fmap2.shape[-2:]
        corr = torch.einsum("bchw,bcuv->bhwuv", fmap1, fmap2) / C**0.5
        corr = corr.reshape(B * H * W, 1, H2, W2)
        self.pyramid = [corr]
        self.scales = [1.0]
        for _ in range(levels - 1):
            if min(corr.shape[-2:]) >= 2:  # too small to pool further: repeat the coarsest level
                corr = F.avg_pool2d(corr, 2, stride=2)
                self.scales.append(self.scales[-1] * 0.5)
            else:
                self.scales.append(self.scales[-1])
            self.pyramid.append(corr)
        r = radius
        d = torch.linspace(-r, r, 2 * r + 1, device=fmap1.device, dtype=fmap1.dtype)
        dy, dx = torch.meshgrid(d, d, indexing="ij")
        self.delta = torch.stack([dx, dy], dim=-1).reshape(1, 2 * r + 1, 2 * r + 1, 2)
        self.shape = (B, H, W)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        B, H, W = self.shape
        centre = coords.permute(0, 2, 3, 1).reshape(B * H * W, 1, 1, 2)
        out = []
        for corr, scale in zip(self.pyramid, self.scales, strict=True):
            sampled = bilinear_sampler(corr, centre * scale + self.delta)  # (BHW)×1×(2r+1)×(2r+1)
            out.append(sampled.reshape(B, H, W, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous()

    @property
    def planes(self) -> int:
        return self.levels * (2 * self.radius + 1) ** 2
