"""Segmentation head: BEV features -> per-class logits on the same grid."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn


def _conv_bn_relu(in_ch: int, out_ch: int, kernel: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, kernel, padding=kernel // 2, bias=False),
                         nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True))


class BevHead(nn.Sequential):
    """(B, in_dim, rows, cols) -> (B, num_classes, rows, cols) logits (one independent sigmoid per class).

    conv-BN-ReLU layers of ``channels`` widths (the first 7x7 for a wider BEV context, the rest 3x3),
    then a 1x1 classifier with bias.
    """

    def __init__(self, in_dim: int, channels: Sequence[int], num_classes: int):
        widths = [in_dim, *channels]
        layers = [_conv_bn_relu(a, b, 7 if i == 0 else 3) for i, (a, b) in enumerate(zip(widths, widths[1:]))]
        super().__init__(*layers, nn.Conv2d(widths[-1], num_classes, kernel_size=1))
