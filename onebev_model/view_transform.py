"""Mamba View Transformation (MVT): BEV queries sample the panorama features, a VSSM mixes the samples.

Frames: the BEV grid is (rows, cols) row-major, query index q = row*cols + col; image sampling locations
are (x, y) in [0, 1] of the feature map's width and height (x along the panorama's azimuth).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from onebev_model.model_config import ModelConfig
from onebev_model.pillar_anchors import pillar_anchors
from onebev_model.position import sine_position_encoding
from onebev_model.precision import autocast_off
from onebev_model.vss import VSSStage, drop_path_schedule, init_vssm_weights


def _linear_fp32(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)`` computed in fp32 whatever the dtypes of x and the weights."""
    return F.linear(x.float(), layer.weight.float(), layer.bias.float())


class MVTSampling(nn.Module):
    """Where each BEV query samples the feature map (P*P locations), and the value map it samples.

    P reference points come from the query's positional encoding alone (a learned anchor set per cell, the
    authors' design), or, given ``anchors`` (Q, P, 2) in (0, 1), from those geometric positions corrected by
    the same learned function of the position encoding, which then starts at zero
    (:mod:`onebev_model.pillar_anchors`). The query content moves each reference point by P offsets, given in
    feature-map pixels. Sample (i, j) is reference point j displaced by offset group i, flat index i*P + j.
    The sampling itself happens in :class:`SampleEmbed`, fused with the embedding that consumes it.
    """

    def __init__(self, dim: int, points: int, anchors: torch.Tensor | None = None):
        super().__init__()
        self.points = points
        self.sampling_points = nn.Linear(dim, 2 * points)
        self.sampling_offsets = nn.Linear(dim, 2 * points * points)
        self.value_proj = nn.Linear(dim, dim)
        for linear in (self.sampling_points, self.sampling_offsets, self.value_proj):
            nn.init.xavier_uniform_(linear.weight)
            nn.init.zeros_(linear.bias)
        # Not part of the state dict: derived from the config, so checkpoints keep the authors' keys.
        self.register_buffer("anchor_logits", None if anchors is None else torch.logit(anchors.float()).unsqueeze(0),
                             persistent=False)
        if anchors is not None:
            nn.init.zeros_(self.sampling_points.weight)

    def forward(self, query: torch.Tensor, value: torch.Tensor, pos: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """query (B, Q, C), features (B, C, H_f, W_f), pos (Q, C) -> value map (B, C, H_f, W_f), grid.

        grid (B, Q, P*P, 2) fp32 holds grid_sample coordinates: (x, y) in [-1, 1] over the map's width
        and height (pixel centres, align_corners=False).
        """
        batch, queries, _ = query.shape
        p = self.points
        height, width = value.shape[-2:]
        value = self.value_proj(value.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        # Locations in fp32 even under autocast: a bf16 x coordinate is off by ~1 pixel at W_f = 400.
        with autocast_off(query.device):
            ref_logits = _linear_fp32(self.sampling_points, pos).view(1, queries, p, 2)
            if self.anchor_logits is not None:
                ref_logits = ref_logits + self.anchor_logits
            ref = torch.sigmoid(ref_logits).view(1, queries, 1, p, 2)
            offsets = _linear_fp32(self.sampling_offsets, query)
            # linspace(width, height, 2) is [width, height] made on the device: no blocking host-to-device copy.
            offsets = offsets.view(batch, queries, p, p, 2) / torch.linspace(width, height, 2, device=offsets.device)
            grid = (2 * (ref + offsets) - 1).view(batch, queries, p * p, 2)
        return value, grid


class SampleEmbed(nn.Module):
    """Bilinear samples of a value map, embedded per BEV query: -> (B, rows, cols, dim), LayerNorm-ed.

    The reference samples (B, C, Q, P*P) values, tiles them into a (rows*P, cols*P) image (row
    bev_row*P + i, col bev_col*P + j) and applies a PxP stride-P convolution, whose window is exactly
    one query's samples: token[q] = bias + sum_s W_s @ sample(value, loc[q, s]) with W_s the (dim, C)
    kernel tap of sample s. Sampling is linear in the map (zero padding included), so each tap is
    applied to the small map first and the P*P projected maps are sampled and summed: identical values,
    without the (B, C, Q, P*P) tensor (0.5 GB per image and layer at 200x200) or its big matrix product.
    Out-of-map samples read zeros and the 360-degree seam does not wrap, as in the reference.
    The weight keeps the convolution's (dim, C, P, P) layout.
    """

    def __init__(self, dim: int, points: int):
        super().__init__()
        self.proj = nn.Conv2d(dim, dim, kernel_size=points, stride=points)
        self.norm = nn.LayerNorm(dim)

    def forward(self, value: torch.Tensor, grid: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
        """value (B, C, H_f, W_f), grid (B, rows*cols, P*P, 2) as from :class:`MVTSampling`."""
        batch, channels, height, width = value.shape
        dim, count = self.proj.out_channels, grid.shape[2]
        taps = self.proj.weight.flatten(2).permute(2, 0, 1).reshape(count * dim, channels)
        with autocast_off(value.device):
            # unbind, not projected[:, s]: the backward of P*P selects would zero-fill and add P*P full-size
            # gradients; unbind's stacks them once.
            projected = torch.matmul(taps.float(), value.float().flatten(2)).view(batch, count, dim, height, width)
            tokens = self.proj.bias.float().view(1, dim, 1, 1)
            for s, plane in enumerate(projected.unbind(1)):
                # A (rows, cols) grid per tap keeps grid_sample's vectorised inner loop long.
                tokens = tokens + F.grid_sample(plane, grid[:, :, s].view(batch, rows, cols, 2),
                                                mode="bilinear", padding_mode="zeros", align_corners=False)
        return self.norm(tokens.permute(0, 2, 3, 1))


class MVTVSSM(nn.Module):
    """VSSM of one MVT layer: sample embedding then VSS blocks over the BEV grid; no final norm, no MLP."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        dim = config.embed_dims
        self.patch_embed = SampleEmbed(dim, config.sampling_locations)
        self.blocks = VSSStage(dim, drop_path_schedule(config.mvt_drop_path_rate, config.mvt_depth),
                               config.mvt_ssm_ratio, config.rank_for(dim), config.d_state, config.d_conv)
        init_vssm_weights(self)

    def forward(self, value: torch.Tensor, grid: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
        """Value map and sampling grid of :class:`MVTSampling` -> BEV tokens (B, rows*cols, C), row-major."""
        return self.blocks(self.patch_embed(value, grid, rows, cols)).flatten(1, 2)


class MVTLayer(nn.Module):
    """One view-transformation layer: ``VSSM(Sampling(query, features, pos))``, no residual around it."""

    def __init__(self, config: ModelConfig, anchors: torch.Tensor | None = None):
        super().__init__()
        self.sampling = MVTSampling(config.embed_dims, config.sampling_locations, anchors)
        self.vssm = MVTVSSM(config)

    def forward(self, query: torch.Tensor, value: torch.Tensor, pos: torch.Tensor, rows: int, cols: int
                ) -> torch.Tensor:
        return self.vssm(*self.sampling(query, value, pos), rows, cols)


class MambaViewTransform(nn.Module):
    """Panorama features (B, C, H_f, W_f) -> BEV features (B, C, rows, cols).

    Learned BEV queries (one embedding per cell, shared by all samples) pass through ``mvt_layers`` MVT
    layers; a layer's output is only the next layer's query (it predicts the next offsets). With
    ``config.reference_points == "pillars"`` every layer's reference points start at the cells' pillars.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.rows, self.cols = config.bev_size
        self.bev_embedding = nn.Embedding(self.rows * self.cols, config.embed_dims)
        anchors = None
        if config.reference_points == "pillars":
            anchors = pillar_anchors(self.rows, self.cols, config.sampling_locations, config.bev_range_m,
                                     config.camera_height_m)
        self.layers = nn.ModuleList(MVTLayer(config, anchors) for _ in range(config.mvt_layers))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        batch, channels = features.shape[:2]
        pos = sine_position_encoding(self.rows, self.cols, channels, device=features.device)
        query = self.bev_embedding.weight.unsqueeze(0).expand(batch, -1, -1)
        for layer in self.layers:
            query = layer(query, features, pos, self.rows, self.cols)
        return query.view(batch, self.rows, self.cols, channels).permute(0, 3, 1, 2)
