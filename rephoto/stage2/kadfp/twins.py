"""L-Twins-SVT: a light Twins-SVT feature encoder giving 1/8-resolution features.

Twins-SVT (Chu et al. 2021) interleaves *locally-grouped self-attention* (LSA, attention inside
non-overlapping windows) with *global sub-sampled attention* (GSA, every token attends to a
strided summary of the map), and encodes position with a PEG (a depthwise 3×3 convolution on the
token map, added back). Here: two stages, patch embeddings of stride 4 and 2, so the output is at
1/8 of the input, as RAFT's correlation volume needs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rephoto.stage2.kadfp.config import TwinsConfig


class Mlp(nn.Module):
    def __init__(self, dim: int, ratio: float) -> None:
        super().__init__()
        hidden = max(1, int(dim * ratio))
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class LocallyGroupedAttention(nn.Module):
    """Self-attention inside ``window``×``window`` groups. Input B×H×W×C, output the same."""

    def __init__(self, dim: int, heads: int, window: int) -> None:
        super().__init__()
        self.heads, self.window = heads, window
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, H, W, C = x.shape
        ws = self.window
        ph, pw = (-H) % ws, (-W) % ws
        if ph or pw:
            x = F.pad(x, (0, 0, 0, pw, 0, ph))
        Hp, Wp = H + ph, W + pw
        gh, gw = Hp // ws, Wp // ws
        x = x.reshape(B, gh, ws, gw, ws, C).transpose(2, 3).reshape(B * gh * gw, ws * ws, C)
        qkv = self.qkv(x).reshape(x.shape[0], ws * ws, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        if ph or pw:
            # Keep padded tokens from being attended to.
            valid = torch.zeros(Hp, Wp, dtype=torch.bool, device=x.device)
            valid[:H, :W] = True
            valid = valid.reshape(gh, ws, gw, ws).transpose(1, 2).reshape(gh * gw, 1, 1, ws * ws)
            mask = valid.repeat(B, 1, 1, 1)
        else:
            mask = None
        y = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask)
        y = y.transpose(1, 2).reshape(B * gh * gw, ws * ws, C)
        y = self.proj(y)
        y = y.reshape(B, gh, gw, ws, ws, C).transpose(2, 3).reshape(B, Hp, Wp, C)
        return y[:, :H, :W].contiguous()


class GlobalSubsampledAttention(nn.Module):
    """Every token attends to keys/values pooled by a strided conv of ``sr_ratio``. B×H×W×C in/out."""

    def __init__(self, dim: int, heads: int, sr_ratio: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.sr = nn.Conv2d(dim, dim, sr_ratio, stride=sr_ratio) if sr_ratio > 1 else None
        self.norm = nn.LayerNorm(dim) if sr_ratio > 1 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, H, W, C = x.shape
        h = self.heads
        q = self.q(x).reshape(B, H * W, h, C // h).transpose(1, 2)
        if self.sr is not None:
            s = self.sr.stride[0]
            xs = x.permute(0, 3, 1, 2)
            ph, pw = (-H) % s, (-W) % s
            if ph or pw:
                xs = F.pad(xs, (0, pw, 0, ph), mode="replicate")
            xs = self.sr(xs).flatten(2).transpose(1, 2)
            xs = self.norm(xs)
        else:
            xs = x.reshape(B, H * W, C)
        kv = self.kv(xs).reshape(B, -1, 2, h, C // h).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, kv[0], kv[1])
        y = y.transpose(1, 2).reshape(B, H, W, C)
        return self.proj(y)


class Block(nn.Module):
    """Pre-norm transformer block around one attention kind. B×H×W×C in/out."""

    def __init__(self, dim: int, attn: nn.Module, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = attn
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, mlp_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class PositionEncodingGenerator(nn.Module):
    """PEG: conditional position encoding, a depthwise 3×3 conv added to the tokens. B×H×W×C."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(dim, dim, 3, padding=1, groups=dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)


class PatchEmbed(nn.Module):
    """Overlapping strided conv + LayerNorm: B×Cin×H×W -> B×(H/s)×(W/s)×C."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        k = stride + 1 if stride > 1 else 3
        self.proj = nn.Conv2d(cin, cout, 2 * (k // 2) + 1, stride=stride, padding=k // 2)
        self.norm = nn.LayerNorm(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.proj(x).permute(0, 2, 3, 1))


class LTwinsSVT(nn.Module):
    """Feature encoder: B×3×H×W (normalised to [-1, 1]) -> B×out_dim×H/8×W/8.

    H and W must be multiples of 8 (use ``InputPadder``).
    """

    def __init__(self, cfg: TwinsConfig, out_dim: int) -> None:
        super().__init__()
        strides = (4, 2)
        self.embeds = nn.ModuleList()
        self.stages = nn.ModuleList()
        self.pegs = nn.ModuleList()
        cin = 3
        for i, (dim, depth) in enumerate(zip(cfg.dims, cfg.depths, strict=True)):
            self.embeds.append(PatchEmbed(cin, dim, strides[i]))
            blocks = []
            for j in range(depth):
                if j % 2 == 0:
                    attn: nn.Module = LocallyGroupedAttention(dim, cfg.heads[i], cfg.window)
                else:
                    attn = GlobalSubsampledAttention(dim, cfg.heads[i], cfg.sr_ratios[i])
                blocks.append(Block(dim, attn, cfg.mlp_ratio))
            self.stages.append(nn.ModuleList(blocks))
            self.pegs.append(PositionEncodingGenerator(dim))
            cin = dim
        self.out = nn.Conv2d(cin, out_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[2] % 8 or x.shape[3] % 8:
            raise ValueError(f"LTwinsSVT expects B×3×H×W with H, W multiples of 8, got {tuple(x.shape)}")
        for embed, blocks, peg in zip(self.embeds, self.stages, self.pegs, strict=True):
            t = embed(x)
            for j, blk in enumerate(blocks):
                t = blk(t)
                if j == 0:
                    t = peg(t)
            x = t.permute(0, 3, 1, 2).contiguous()
        return self.out(x)
