"""Where each BEV cell's vertical pillar appears in the panorama: geometric anchors for the view transformation.

The authors' MVT learns every query's reference points from its position encoding alone, starting near the
middle of the feature map: a network must discover from scratch which panorama column looks at which BEV
cell, which takes long training on much data. With ``reference_points = "pillars"`` the reference points
instead start where the panorama frame puts the cell (BEVFormer's pillar idea, applied to one panorama):
P points on a vertical pillar over the cell's centre, from the ground up to ``PILLAR_TOP_M``, projected into
the panorama frame of the shard format, and the network learns a correction to them.

Frames: BEV cell (row a, col b) of an (rows, cols) grid is centred at lidar x = -R + (a + 0.5) 2R/rows
(x to the right) and y = -R + (b + 0.5) 2R/cols (y forward), R = ``range_m``, as the labels' ``[i, j]``.
The panorama (docs/panorama.md): azimuth theta = atan2(x, y) (0 ahead, positive to the right) lies at the
normalised column u = theta / 2pi + 1/2 + 1/W; elevation phi (degrees, 0 = the horizontal plane through the
cameras) at the normalised row v = (H/2 + 1 - phi * 900 / 50) / H of the 600-row band over +-16.7 degrees.
"""

from __future__ import annotations

import math

import torch

PILLAR_TOP_M = 2.0
"""Height above the ground of a pillar's highest point: cars, walkers and kerbs stand below it."""
PANORAMA_ROWS, PANORAMA_COLS = 600, 9600
"""The stored panorama's size; its normalised coordinates are the network input's too (it is only resized)."""
ROWS_PER_DEGREE = 900 / 50
EDGE = 1e-3
"""Normalised coordinates are kept this far inside (0, 1) so that their logits stay finite."""


def pillar_anchors(rows: int, cols: int, points: int, range_m: float, camera_height_m: float) -> torch.Tensor:
    """(rows * cols, points, 2) normalised (u, v) panorama positions of each cell's pillar points, in [0, 1].

    Args:
        rows, cols: the BEV query grid; query q = row * cols + col.
        points: P points per pillar, evenly from the ground to ``PILLAR_TOP_M``.
        range_m: half the grid's side in metres (50 for nuScenes-360).
        camera_height_m: height of the panorama's centre above the ground in metres.
    """
    x = -range_m + (torch.arange(rows, dtype=torch.float64) + 0.5) * 2 * range_m / rows
    y = -range_m + (torch.arange(cols, dtype=torch.float64) + 0.5) * 2 * range_m / cols
    x, y = torch.meshgrid(x, y, indexing="ij")
    azimuth = torch.atan2(x, y).reshape(-1, 1)
    distance = torch.hypot(x, y).reshape(-1, 1)
    heights = torch.linspace(0.0, PILLAR_TOP_M, points, dtype=torch.float64).view(1, -1)
    elevation_deg = torch.rad2deg(torch.atan2(heights - camera_height_m, distance))
    u = (azimuth / (2 * math.pi) + 0.5 + 1 / PANORAMA_COLS).expand(-1, points)
    v = (PANORAMA_ROWS / 2 + 1 - elevation_deg * ROWS_PER_DEGREE) / PANORAMA_ROWS
    return torch.stack([u, v], dim=-1).clamp(EDGE, 1 - EDGE).float()
