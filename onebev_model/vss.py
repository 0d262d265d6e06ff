"""VSS block (pre-norm SS2D with a residual), stochastic depth, and the block stack of one VSSM stage."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from onebev_model.ss2d import SS2D


class DropPath(nn.Module):
    """Stochastic depth: in training, zero a sample's residual branch with probability ``p``, rescale the rest."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask.div_(keep)

    def extra_repr(self) -> str:
        return f"p={self.p}"


class VSSBlock(nn.Module):
    """``x + DropPath(SS2D(LayerNorm(x)))`` on a channel-last (B, H, W, dim) map (no MLP: mlp_ratio 0)."""

    def __init__(self, dim: int, ssm_ratio: float, rank: int, d_state: int, d_conv: int, drop_path: float):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.ss2d = SS2D(dim, int(ssm_ratio * dim), rank, d_state, d_conv)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.drop_path(self.ss2d(self.norm(x)))


class VSSStage(nn.Sequential):
    """``len(drop_paths)`` VSS blocks of the same width, block i with stochastic depth ``drop_paths[i]``."""

    def __init__(self, dim: int, drop_paths: Sequence[float], ssm_ratio: float, rank: int, d_state: int, d_conv: int):
        super().__init__(*(VSSBlock(dim, ssm_ratio, rank, d_state, d_conv, p) for p in drop_paths))


def drop_path_schedule(rate: float, depth: int) -> list[float]:
    """Per-block stochastic depth rising linearly from 0 to ``rate`` over ``depth`` blocks."""
    return torch.linspace(0.0, rate, depth, device="cpu").tolist()  # cpu: also under a meta-device build


def init_vssm_weights(module: nn.Module) -> None:
    """VMamba's init pass over a whole VSSM: Linear ~ trunc_normal(std 0.02), bias 0; LayerNorm (1, 0).

    SS2D's stacked projections are plain parameters, so this leaves their own initialisation alone.
    """
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
