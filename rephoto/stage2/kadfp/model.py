"""The KADFP network: RAFT with an L-Twins-SVT feature encoder (or RAFT's CNN, for the ablation).

Defines the network only; sizes come from ``ModelConfig``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rephoto.stage2.kadfp.cnn import BasicEncoder
from rephoto.stage2.kadfp.config import EncoderKind, ModelConfig
from rephoto.stage2.kadfp.corr import CorrBlock, coords_grid
from rephoto.stage2.kadfp.twins import LTwinsSVT
from rephoto.stage2.kadfp.update import UpdateBlock, convex_upsample


class KADFP(nn.Module):
    """Dense flow from image1 to image2 (``forward``), or both ways at once (``forward_both``).

    ``forward(image1, image2)`` takes B×3×H×W float images in [0, 1], H and W multiples of 8, and
    returns a dict:
      - ``flow``: B×2×H×W final flow on image1's grid (x2 = x1 + flow), pixels;
      - ``flow_preds``: list of B×2×H×W, one per GRU iteration (for the sequence loss) when
        ``all_preds`` (default: in training mode), else just the final one;
      - ``flow_low``: B×2×H/8×W/8 final coarse flow (in 1/8-resolution pixels).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.encoder is EncoderKind.TWINS:
            self.fnet: nn.Module = LTwinsSVT(cfg.twins, cfg.feature_dim)
        else:
            self.fnet = BasicEncoder(cfg.cnn, cfg.feature_dim, norm="instance", dropout=cfg.dropout)
        self.cnet = BasicEncoder(cfg.context, cfg.hidden_dim + cfg.context_dim, norm="group", dropout=cfg.dropout)
        planes = cfg.corr_levels * (2 * cfg.corr_radius + 1) ** 2
        self.update = UpdateBlock(planes, cfg.hidden_dim, cfg.context_dim, cfg.motion_dim)

    @staticmethod
    def _check(image1: torch.Tensor, image2: torch.Tensor) -> None:
        if image1.ndim != 4 or image1.shape[1] != 3 or image1.shape != image2.shape:
            raise ValueError(f"KADFP expects two B×3×H×W images, got {tuple(image1.shape)}, {tuple(image2.shape)}")
        if image1.shape[-1] % 8 or image1.shape[-2] % 8:
            raise ValueError(f"KADFP needs H, W multiples of 8 (use InputPadder), got {tuple(image1.shape)}")

    def forward(
        self,
        image1: torch.Tensor,
        image2: torch.Tensor,
        iters: int | None = None,
        flow_init: torch.Tensor | None = None,
        all_preds: bool | None = None,
    ) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        self._check(image1, image2)
        B = image1.shape[0]
        x1, x2 = 2.0 * image1 - 1.0, 2.0 * image2 - 1.0
        fmaps = self.fnet(torch.cat([x1, x2], dim=0)).float()
        return self._refine(fmaps[:B], fmaps[B:], self.cnet(x1), iters, flow_init, all_preds)

    def forward_both(
        self, image1: torch.Tensor, image2: torch.Tensor, iters: int | None = None, all_preds: bool | None = None
    ) -> tuple[dict[str, torch.Tensor | list[torch.Tensor]], dict[str, torch.Tensor | list[torch.Tensor]]]:
        """Flows 1->2 and 2->1 (two dicts as ``forward``), encoding each image only once."""
        self._check(image1, image2)
        B = image1.shape[0]
        fmaps, ctx = self.encode(torch.cat([image1, image2], dim=0))
        return self.refine_both(fmaps[:B], fmaps[B:], ctx[:B], ctx[B:], iters, all_preds)

    def encode(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(feature map, context) of B×3×H×W images in [0, 1], each image on its own: what ``refine_both``
        takes, so that an image seen again (a target aligned against many views) need not be encoded again."""
        x = 2.0 * image - 1.0
        return self.fnet(x).float(), self.cnet(x)

    def refine_both(
        self, fmap1: torch.Tensor, fmap2: torch.Tensor, ctx1: torch.Tensor, ctx2: torch.Tensor,
        iters: int | None = None, all_preds: bool | None = None,
    ) -> tuple[dict[str, torch.Tensor | list[torch.Tensor]], dict[str, torch.Tensor | list[torch.Tensor]]]:
        """``forward_both`` from the two images' encodings (``encode``)."""
        B = fmap1.shape[0]
        fmaps = torch.cat([fmap1, fmap2], dim=0)
        f_swapped = torch.cat([fmap2, fmap1], dim=0)
        out = self._refine(fmaps, f_swapped, torch.cat([ctx1, ctx2], dim=0), iters, None, all_preds)

        def half(sl: slice) -> dict[str, torch.Tensor | list[torch.Tensor]]:
            return {
                "flow": out["flow"][sl],
                "flow_preds": [f[sl] for f in out["flow_preds"]],
                "flow_low": out["flow_low"][sl],
            }

        return half(slice(0, B)), half(slice(B, 2 * B))

    def _refine(
        self,
        fmap1: torch.Tensor,
        fmap2: torch.Tensor,
        ctx: torch.Tensor,
        iters: int | None,
        flow_init: torch.Tensor | None,
        all_preds: bool | None,
    ) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        """The RAFT loop: correlation lookups and GRU updates on 1/8-resolution coordinates."""
        iters = self.cfg.iters if iters is None else iters
        all_preds = self.training if all_preds is None else all_preds
        B = fmap1.shape[0]
        corr_fn = CorrBlock(fmap1, fmap2, self.cfg.corr_levels, self.cfg.corr_radius)
        net, inp = torch.split(ctx, [self.cfg.hidden_dim, self.cfg.context_dim], dim=1)
        net, inp = torch.tanh(net), F.relu(inp)

        h, w = fmap1.shape[-2:]
        coords0 = coords_grid(B, h, w, fmap1.device, fmap1.dtype)
        coords1 = coords0.clone()
        if flow_init is not None:
            coords1 = coords1 + flow_init
        preds: list[torch.Tensor] = []
        for i in range(iters):
            coords1 = coords1.detach()
            corr = corr_fn.lookup(coords1)
            flow = coords1 - coords0
            net, delta = self.update(net, inp, corr, flow)
            coords1 = coords1 + delta
            if all_preds or i == iters - 1:
                preds.append(convex_upsample(coords1 - coords0, self.update.upsample_mask(net)))
        return {"flow": preds[-1], "flow_preds": preds, "flow_low": coords1 - coords0}


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_report(cfg: ModelConfig) -> dict[str, int]:
    """Parameter counts by part: feature encoder, context encoder, update block, total."""
    m = KADFP(cfg)
    return {
        "feature_encoder": count_parameters(m.fnet),
        "context_encoder": count_parameters(m.cnet),
        "update_block": count_parameters(m.update),
        "total": count_parameters(m),
    }
