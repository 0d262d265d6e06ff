"""Sine positional encoding of the BEV grid (DETR style, normalised coordinates)."""

from __future__ import annotations

import math

import torch


def sine_position_encoding(rows: int, cols: int, channels: int, temperature: float = 10000.0,
                           device: torch.device | str | None = None) -> torch.Tensor:
    """(rows*cols, channels) encoding of the grid cell (r, c), row-major.

    Channels are [y half, x half]; each half is ``channels/2`` interleaved (sin, cos) pairs of
    ``coord * 2pi / temperature**(2k / (channels/2))``, coord = (index + 1) / (size + 1e-6), so the last cell
    sits at ~2pi. Same numbers as mmdet's SinePositionalEncoding(normalize=True) on an all-valid mask.
    No parameters: it only depends on the grid size.
    """
    half = channels // 2
    eps = 1e-6
    y = torch.arange(1, rows + 1, dtype=torch.float32, device=device) / (rows + eps) * (2 * math.pi)
    x = torch.arange(1, cols + 1, dtype=torch.float32, device=device) / (cols + eps) * (2 * math.pi)
    k = torch.arange(half, dtype=torch.float32, device=device)
    freq = temperature ** (2 * torch.div(k, 2, rounding_mode="floor") / half)

    def encode(coord: torch.Tensor) -> torch.Tensor:
        angle = coord[:, None] / freq
        return torch.stack([angle[:, 0::2].sin(), angle[:, 1::2].cos()], dim=-1).flatten(1)

    pos_y = encode(y)[:, None, :].expand(rows, cols, half)
    pos_x = encode(x)[None, :, :].expand(rows, cols, half)
    return torch.cat([pos_y, pos_x], dim=-1).reshape(rows * cols, channels)
