"""Neck: fuse several backbone levels into one feature map at the finest level's resolution."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class FusionNeck(nn.Module):
    """Levels (B, C_i, H_i, W_i), finest first -> (B, out_dim, H_0, W_0).

    Each level is projected token-wise to ``hidden`` channels and bilinearly resized to the finest level
    (not an exact 2x/4x: odd sizes were padded by the patch merging); the levels are concatenated coarsest
    first, the order the reference's fusing 1x1 convolution expects, and fused.
    """

    def __init__(self, in_dims: Sequence[int], hidden: int, out_dim: int):
        super().__init__()
        self.proj = nn.ModuleList(nn.Linear(c, hidden) for c in in_dims)
        self.fuse = nn.Conv2d(hidden * len(in_dims), out_dim, kernel_size=1)

    def forward(self, levels: Sequence[torch.Tensor]) -> torch.Tensor:
        size = levels[0].shape[-2:]
        resized = []
        for proj, x in zip(self.proj, levels):
            x = proj(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
            if x.shape[-2:] != size:
                x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
            resized.append(x)
        return self.fuse(torch.cat(resized[::-1], dim=1))
