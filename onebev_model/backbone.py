"""VMamba backbone: patch embedding, VSS stages with patch merging, and a LayerNorm per output level."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from onebev_model.model_config import ModelConfig
from onebev_model.patch import PatchEmbed, PatchMerging
from onebev_model.vss import VSSStage, drop_path_schedule, init_vssm_weights


class BackboneStage(nn.Module):
    """VSS blocks at one resolution, then (except in the last stage) a 2x patch merging."""

    def __init__(self, blocks: VSSStage, downsample: PatchMerging | None):
        super().__init__()
        self.blocks = blocks
        self.downsample = downsample


class VMambaBackbone(nn.Module):
    """(B, 3, H, W) normalised image -> one (B, d_i, H_i, W_i) map per requested stage i (channel-first).

    Stage i works at stride ``patch * 2**i`` with ``d_i = backbone_dim * 2**i`` channels. Output i is
    ``out_norms[i]`` applied to the stage's block output before its downsampling. Module names follow
    VMamba's checkpoint (``layers.i.blocks.j``, ``layers.i.downsample``) up to the renames in pretrained.py.
    """

    def __init__(self, config: ModelConfig, out_indices: Sequence[int]):
        super().__init__()
        dims, depths = config.stage_dims, config.depths
        self.out_indices = tuple(sorted(out_indices))
        self.patch_embed = PatchEmbed(3, dims[0], config.patch_size)
        rates = drop_path_schedule(config.drop_path_rate, sum(depths))
        self.layers = nn.ModuleList()
        for i, (dim, depth) in enumerate(zip(dims, depths)):
            start = sum(depths[:i])
            blocks = VSSStage(dim, rates[start:start + depth], config.ssm_ratio, config.rank_for(dim),
                              config.d_state, config.d_conv)
            self.layers.append(BackboneStage(blocks, PatchMerging(dim) if i < len(dims) - 1 else None))
        self.out_norms = nn.ModuleList(nn.LayerNorm(dim) for dim in dims)
        init_vssm_weights(self)
        for i, norm in enumerate(self.out_norms):
            # The reference builds every level's norm; an unused one gets no gradient, which would force
            # DDP's find_unused_parameters. Frozen, it changes nothing and DDP needs no flag.
            norm.requires_grad_(i in self.out_indices)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.patch_embed(x)
        outputs = []
        for i in range(self.out_indices[-1] + 1):
            if i > 0:
                x = self.layers[i - 1].downsample(x)
            x = self.layers[i].blocks(x)
            if i in self.out_indices:
                outputs.append(self.out_norms[i](x).permute(0, 3, 1, 2))
        return outputs
