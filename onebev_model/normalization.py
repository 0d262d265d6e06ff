"""Input normalisation of 0..255 RGB panoramas, applied inside the model so every caller gets the same."""

from __future__ import annotations

import torch
from torch import nn


class InputNormalization(nn.Module):
    """Per-channel affine map ``x * scale + shift`` on (B, 3, H, W) RGB images in 0..255.

    ``imagenet``: (x/255 - mean)/std, the statistics the ImageNet-pretrained backbone saw.
    ``reference``: (x - mean)/std with mean/std still in 0..1 units, as the authors' mmengine preprocessor
    does (it never divides by 255); inputs then span about [-2.1, 1136]. Kept only to reproduce their numbers.
    """

    def __init__(self, mode: str, mean: tuple[float, float, float], std: tuple[float, float, float]):
        super().__init__()
        self.mode = mode
        mean_t = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
        std_t = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
        pixel_unit = 255.0 if mode == "imagenet" else 1.0
        # Constants, not weights: non-persistent so checkpoints hold only learned tensors.
        self.register_buffer("scale", 1.0 / (pixel_unit * std_t), persistent=False)
        self.register_buffer("shift", -mean_t / std_t, persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(self.shift, images, self.scale)

    def extra_repr(self) -> str:
        return f"mode={self.mode}"
