"""``InputPadder``: pad images to a multiple of 8 (replicate) and crop results back."""

from __future__ import annotations

import torch
import torch.nn.functional as F


class InputPadder:
    """Pads tensors of spatial size ``shape[-2:]`` so both sides are multiples of ``divisor``.

    ``mode="centre"`` splits the padding evenly; ``"corner"`` pads only right/bottom, so pixel
    coordinates are unchanged (the default: flow values need no offset).
    """

    def __init__(self, shape: tuple[int, ...] | torch.Size, divisor: int = 8, mode: str = "corner") -> None:
        h, w = int(shape[-2]), int(shape[-1])
        ph, pw = (-h) % divisor, (-w) % divisor
        if mode == "centre":
            self.pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)
        elif mode == "corner":
            self.pad = (0, pw, 0, ph)
        else:
            raise ValueError(f"unknown padding mode {mode!r}")
        self.size = (h, w)

    def pad_tensors(self, *xs: torch.Tensor) -> list[torch.Tensor]:
        """Each x: …×C×H×W with (H, W) = the padder's size."""
        out = []
        for x in xs:
            if tuple(x.shape[-2:]) != self.size:
                raise ValueError(f"InputPadder built for {self.size}, got {tuple(x.shape[-2:])}")
            out.append(F.pad(x, self.pad, mode="replicate") if any(self.pad) else x)
        return out

    def unpad(self, x: torch.Tensor) -> torch.Tensor:
        """…×C×Hp×Wp -> …×C×H×W."""
        l, r, t, b = self.pad
        return x[..., t : x.shape[-2] - b, l : x.shape[-1] - r]

    def offset(self) -> tuple[int, int]:
        """(dx, dy) a padded pixel coordinate has over the unpadded one."""
        return self.pad[0], self.pad[2]
