"""Pillar anchors against the panorama frame as the stitcher defines it (stitcher.stitching.panorama), and in the
model."""

from __future__ import annotations

import math

import numpy as np
import torch

from onebev_model.model import build_model
from onebev_model.pillar_anchors import EDGE, PILLAR_TOP_M, pillar_anchors
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH, column_azimuth, row_elevation

ROWS, COLS, POINTS, RANGE_M, HEIGHT_M = 20, 16, 5, 50.0, 1.55


def cell_centre(row: int, col: int) -> tuple[float, float]:
    """Lidar (x right, y forward) metres of a cell, as the labels' [i, j] grid puts it."""
    return -RANGE_M + (row + 0.5) * 2 * RANGE_M / ROWS, -RANGE_M + (col + 0.5) * 2 * RANGE_M / COLS


def test_anchors_look_where_the_stitched_panorama_shows_the_pillar() -> None:
    anchors = pillar_anchors(ROWS, COLS, POINTS, RANGE_M, HEIGHT_M).double().numpy()
    assert anchors.shape == (ROWS * COLS, POINTS, 2)
    columns = anchors[..., 0] * PANO_WIDTH - 0.5  # normalised (pixel-centre) coordinates -> 0-based pixels
    rows = anchors[..., 1] * PANO_HEIGHT - 0.5
    heights = np.linspace(0.0, PILLAR_TOP_M, POINTS)
    for q in range(ROWS * COLS):
        x, y = cell_centre(q // COLS, q % COLS)
        azimuth = column_azimuth(columns[q])
        assert np.allclose(np.angle(np.exp(1j * (azimuth - math.atan2(x, y)))), 0.0, atol=1e-6)
        inside = (anchors[q, :, 1] > EDGE) & (anchors[q, :, 1] < 1 - EDGE)
        expected = np.arctan2(heights - HEIGHT_M, math.hypot(x, y))
        assert np.allclose(row_elevation(rows[q][inside]), expected[inside], atol=1e-6)


def test_anchors_ahead_right_left_and_below_the_band() -> None:
    anchors = pillar_anchors(ROWS, COLS, POINTS, RANGE_M, HEIGHT_M).view(ROWS, COLS, POINTS, 2)
    ahead, right, left = anchors[ROWS // 2, -1], anchors[-1, COLS // 2], anchors[0, COLS // 2]
    assert abs(ahead[0, 0] - 0.5) < 0.02 and abs(right[0, 0] - 0.75) < 0.02 and abs(left[0, 0] - 0.25) < 0.02
    # Far away the ground lies just below the horizon (the middle row); the pillar's top, above the cameras,
    # lies above it.
    assert 0.5 < ahead[0, 1] < 0.6 and ahead[-1, 1] < 0.5
    # The ground 3.1 m from the cameras is below the band the panorama keeps (-16.7 degrees): clamped.
    near = pillar_anchors(2, 2, POINTS, 3.1 * math.sqrt(2), HEIGHT_M)
    assert torch.all(near[:, 0, 1] == 1 - EDGE)


def test_pillars_start_the_model_at_the_anchors_and_keep_the_state_dict() -> None:
    learned = build_model("onebev-tiny", reference_points="learned")
    pillars = build_model("onebev-tiny")
    assert pillars.config.reference_points == "pillars"
    assert set(learned.state_dict()) == set(pillars.state_dict())  # anchors are derived, never stored
    sampling = pillars.view_transform.layers[0].sampling
    rows, cols = pillars.config.bev_size
    expected = pillar_anchors(rows, cols, pillars.config.sampling_locations, 50.0, 1.55)
    pos = torch.randn(rows * cols, pillars.config.embed_dims)
    query = torch.randn(1, rows * cols, pillars.config.embed_dims)
    with torch.no_grad():
        sampling.sampling_offsets.weight.zero_()  # no content offsets: the grid shows the reference points
        _, grid = sampling(query, torch.zeros(1, pillars.config.embed_dims, 8, 128), pos)
    p = pillars.config.sampling_locations
    refs = (grid.view(1, rows * cols, p, p, 2)[0, :, 0] + 1) / 2  # offset group 0: the P reference points
    torch.testing.assert_close(refs, expected, atol=1e-5, rtol=0)
