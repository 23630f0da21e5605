"""RAFT's residual CNN encoder (BasicEncoder), widths from ``CnnConfig``: the Table II ablation.

Also used, with group norm, as the context encoder of every variant.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rephoto.stage2.kadfp.config import CnnConfig


def _norm(kind: str, ch: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(ch)
    if kind == "group":
        return nn.GroupNorm(max(1, ch // 8), ch)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}")


class ResidualBlock(nn.Module):
    def __init__(self, cin: int, cout: int, norm: str, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.norm1, self.norm2 = _norm(norm, cout), _norm(norm, cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride), _norm(norm, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.down is not None:
            x = self.down(x)
        return F.relu(x + y)


class BasicEncoder(nn.Module):
    """B×3×H×W (normalised to [-1, 1]) -> B×out_dim×H/8×W/8."""

    def __init__(self, cfg: CnnConfig, out_dim: int, norm: str = "instance", dropout: float = 0.0) -> None:
        super().__init__()
        c1, c2, c3 = cfg.dims
        self.stem = nn.Sequential(nn.Conv2d(3, c1, 7, stride=2, padding=3), _norm(norm, c1), nn.ReLU())
        self.layer1 = nn.Sequential(ResidualBlock(c1, c1, norm, 1), ResidualBlock(c1, c1, norm, 1))
        self.layer2 = nn.Sequential(ResidualBlock(c1, c2, norm, 2), ResidualBlock(c2, c2, norm, 1))
        self.layer3 = nn.Sequential(ResidualBlock(c2, c3, norm, 2), ResidualBlock(c3, c3, norm, 1))
        self.out = nn.Conv2d(c3, out_dim, 1)
        self.dropout = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"BasicEncoder expects B×3×H×W, got {tuple(x.shape)}")
        x = self.layer3(self.layer2(self.layer1(self.stem(x))))
        return self.dropout(self.out(x))
