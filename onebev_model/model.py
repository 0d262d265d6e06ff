"""OneBEV: one 360-degree panorama -> multi-label BEV semantic map logits."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from onebev_model.backbone import VMambaBackbone
from onebev_model.head import BevHead
from onebev_model.loss import focal_loss
from onebev_model.model_config import ModelConfig, preset_config
from onebev_model.neck import FusionNeck
from onebev_model.normalization import InputNormalization
from onebev_model.view_transform import MambaViewTransform


class OneBEV(nn.Module):
    """Normalisation -> VMamba backbone -> fusion neck -> Mamba View Transformation -> head.

    ``model(images)``: images (B, 3, H, W) float RGB on the 0..255 scale (the configured normalisation is
    applied here) -> logits (B, num_classes, *config.logits_size) over the BEV grid.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.normalize = InputNormalization(config.normalization, config.pixel_mean, config.pixel_std)
        self.backbone = VMambaBackbone(config, out_indices=config.neck_levels)
        self.neck = FusionNeck([config.stage_dims[i] for i in sorted(config.neck_levels)], config.neck_hidden,
                               config.embed_dims)
        self.view_transform = MambaViewTransform(config)
        self.head = BevHead(config.embed_dims, config.head_channels, config.num_classes)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3 or not images.is_floating_point():
            raise ValueError(f"OneBEV expects float images (B, 3, H, W), got {images.dtype} {tuple(images.shape)}")
        features = self.neck(self.backbone(self.normalize(images)))
        logits = self.head(self.view_transform(features))
        if self.config.output_size is not None and tuple(logits.shape[-2:]) != self.config.output_size:
            logits = F.interpolate(logits, size=self.config.output_size, mode="bilinear", align_corners=False)
        return logits

    def loss(self, logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """Training objective: the focal loss summed over classes (fp32 scalar); targets float in {0, 1}."""
        return focal_loss(logits, targets)


def build_model(name: str, **overrides: Any) -> OneBEV:
    """The preset ``name`` (see ``list_presets()``) with config fields replaced by ``overrides``."""
    return OneBEV(preset_config(name, **overrides))
