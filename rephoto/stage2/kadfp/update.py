"""RAFT's update operator: motion encoder, separable ConvGRU, flow head and convex-upsampling mask."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class MotionEncoder(nn.Module):
    """Correlation features (B×corr_planes×h×w) and flow (B×2×h×w) -> B×motion_dim×h×w (flow kept)."""

    def __init__(self, corr_planes: int, motion_dim: int) -> None:
        super().__init__()
        c = motion_dim
        self.convc1 = nn.Conv2d(corr_planes, 2 * c, 1)
        self.convc2 = nn.Conv2d(2 * c, c + c // 2, 3, padding=1)
        self.convf1 = nn.Conv2d(2, c, 7, padding=3)
        self.convf2 = nn.Conv2d(c, c // 2, 3, padding=1)
        self.conv = nn.Conv2d(c + c // 2 + c // 2, c - 2, 3, padding=1)

    def forward(self, flow: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        cor = F.relu(self.convc2(F.relu(self.convc1(corr))))
        flo = F.relu(self.convf2(F.relu(self.convf1(flow))))
        out = F.relu(self.conv(torch.cat([cor, flo], dim=1)))
        return torch.cat([out, flow], dim=1)


class SepConvGRU(nn.Module):
    """ConvGRU with a horizontal (1×5) then a vertical (5×1) pass. h: B×hidden×h×w."""

    def __init__(self, hidden: int, inp: int) -> None:
        super().__init__()
        self.convz1 = nn.Conv2d(hidden + inp, hidden, (1, 5), padding=(0, 2))
        self.convr1 = nn.Conv2d(hidden + inp, hidden, (1, 5), padding=(0, 2))
        self.convq1 = nn.Conv2d(hidden + inp, hidden, (1, 5), padding=(0, 2))
        self.convz2 = nn.Conv2d(hidden + inp, hidden, (5, 1), padding=(2, 0))
        self.convr2 = nn.Conv2d(hidden + inp, hidden, (5, 1), padding=(2, 0))
        self.convq2 = nn.Conv2d(hidden + inp, hidden, (5, 1), padding=(2, 0))

    @staticmethod
    def _step(h: torch.Tensor, x: torch.Tensor, cz: nn.Module, cr: nn.Module, cq: nn.Module) -> torch.Tensor:
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(cz(hx))
        r = torch.sigmoid(cr(hx))
        q = torch.tanh(cq(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        h = self._step(h, x, self.convz1, self.convr1, self.convq1)
        return self._step(h, x, self.convz2, self.convr2, self.convq2)


class FlowHead(nn.Module):
    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(hidden, 2 * hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(2 * hidden, 2, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(x)))


class UpdateBlock(nn.Module):
    """One refinement: ``forward`` returns (new hidden state, Δflow B×2×h×w).

    ``upsample_mask(net)`` gives the convex-upsampling mask B×(64·9)×h×w; it is computed only where
    a full-resolution flow is needed (every iteration in training, the last one at inference).
    """

    def __init__(self, corr_planes: int, hidden_dim: int, context_dim: int, motion_dim: int) -> None:
        super().__init__()
        self.encoder = MotionEncoder(corr_planes, motion_dim)
        self.gru = SepConvGRU(hidden_dim, context_dim + motion_dim)
        self.flow_head = FlowHead(hidden_dim)
        self.mask = nn.Sequential(
            nn.Conv2d(hidden_dim, 2 * hidden_dim, 3, padding=1), nn.ReLU(), nn.Conv2d(2 * hidden_dim, 64 * 9, 1)
        )

    def forward(
        self, net: torch.Tensor, inp: torch.Tensor, corr: torch.Tensor, flow: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        motion = self.encoder(flow, corr)
        net = self.gru(net, torch.cat([inp, motion], dim=1))
        return net, self.flow_head(net)

    def upsample_mask(self, net: torch.Tensor) -> torch.Tensor:
        return 0.25 * self.mask(net)  # scaled to balance gradients, as in RAFT


def convex_upsample(flow: torch.Tensor, mask: torch.Tensor, factor: int = 8) -> torch.Tensor:
    """Upsample B×2×h×w flow to B×2×(8h)×(8w) as a convex combination of 3×3 coarse neighbours."""
    B, _, h, w = flow.shape
    mask = _softmax_over_neighbours(mask.view(B, 1, 9, factor, factor, h, w))
    up = F.unfold(factor * flow, [3, 3], padding=1).view(B, 2, 9, 1, 1, h, w)
    up = torch.sum(mask * up, dim=2)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(B, 2, factor * h, factor * w)


def _softmax_over_neighbours(mask: torch.Tensor) -> torch.Tensor:
    """Softmax over dim 2 (the 9 coarse neighbours). Exported as exp / sum: ONNX Runtime runs a Softmax
    on a middle axis through two transposes (9.5 of the refinement graph's 64 ms at 224 px). The
    explicit form is the same function (flows equal to 1e-6 px), and the graph takes 57 ms."""
    if not torch.onnx.is_in_onnx_export():
        return torch.softmax(mask, dim=2)
    e = torch.exp(mask - mask.amax(dim=2, keepdim=True))
    return e / e.sum(dim=2, keepdim=True)
