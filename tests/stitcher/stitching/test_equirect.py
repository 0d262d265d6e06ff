"""A 360-degree photo -> our panorama frame: exact band, exact columns, yaw, and the 2:1 check."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from stitcher.errors import OneBevError
from stitcher.stitching.equirect import check_equirect_shape, equirect_to_panorama
from stitcher.stitching.panorama import column_azimuth, row_elevation


def embed(pano: np.ndarray, quarter_turns: int) -> np.ndarray:
    """An equirectangular image holding a 600-row ``pano`` pixel for pixel, its front turned right by quarter turns.

    The image is as wide as the panorama and has as many rows per degree (18; 3240 rows). With the
    longitudes and latitudes of an equirectangular image's pixel centres, panorama column k is image
    column k - 1 (``column_azimuth`` puts azimuth 0 between columns W/2 and W/2 + 1) and panorama row r is
    image row r + 1319. The rows next to the band are noise, the rest black.
    """
    height, width = pano.shape[:2]
    step = abs(row_elevation(1) - row_elevation(0))  # radians per row
    rows = round(math.pi / step)
    assert rows * step == pytest.approx(math.pi) and width == 2 * rows and height == 600
    first = (math.pi / 2 - row_elevation(0)) / step - 0.5
    assert first == pytest.approx(1319, abs=1e-9)
    image = np.zeros((rows, width, 3), np.uint8)
    image[1317:1319 + height + 2] = np.random.default_rng(1).integers(0, 256, (height + 4, width, 3))
    image[1319:1319 + height] = np.roll(pano, -1 + quarter_turns * width // 4, axis=1)
    return image


@pytest.mark.parametrize("quarter_turns", [0, 1, -1, 2])
def test_an_equirect_made_from_a_panorama_maps_back_to_it(quarter_turns: int) -> None:
    pano = np.random.default_rng(0).integers(0, 256, (600, 6480, 3), dtype=np.uint8)  # our band, 18 px/degree
    back = equirect_to_panorama(embed(pano, quarter_turns), yaw_deg=90.0 * quarter_turns, width=6480)
    np.testing.assert_array_equal(back, pano)


@settings(max_examples=25, deadline=None)
@given(rows=st.integers(40, 400), stretch=st.floats(-0.0099, 0.0099), yaw=st.floats(-400, 400),
       size=st.tuples(st.integers(4, 40), st.integers(8, 120)))
def test_band_rows_and_columns_follow_the_panorama_frame(rows, stretch, yaw, size) -> None:
    """Any 2:1 photo (within 1 %): every output pixel sees the longitude/latitude our frame gives it."""
    cols = round(2 * rows * (1 + stretch))
    if abs(cols / rows / 2 - 1) > 0.01:
        return
    lon = ((np.arange(cols) + 0.5) / cols * 2 - 1) * math.pi
    lat = (0.5 - (np.arange(rows) + 0.5) / rows) * math.pi
    # Smooth channels that bilinear sampling reproduces closely: cos and sin of longitude, latitude.
    image = np.stack(np.broadcast_arrays(np.cos(lon)[None, :], np.sin(lon)[None, :], lat[:, None]), -1)
    height, width = size
    out = equirect_to_panorama(image.astype(np.float32), yaw_deg=yaw, height=height, width=width)
    assert out.shape == (height, width, 3) and out.dtype == np.float32
    expected_lon = column_azimuth(np.arange(width), width) + math.radians(yaw)
    seen_lon = np.arctan2(out[..., 1], out[..., 0])
    lon_error = np.abs(np.angle(np.exp(1j * (seen_lon - expected_lon[None, :]))))
    # cv2.remap places its bilinear taps to 1/32 pixel: allow that, and the curvature of cos and sin.
    assert lon_error.max() < 0.05 * 2 * math.pi / cols
    np.testing.assert_allclose(out[..., 2], np.broadcast_to(row_elevation(np.arange(height), height)[:, None],
                                                            (height, width)), atol=math.pi / rows / 32 + 1e-6)
    # The band is the authors' canvas rows 150..749 of +-25 degrees: about +-16.7 degrees.
    assert math.degrees(out[0, 0, 2]) == pytest.approx(16.7, abs=0.2 + 16.7 / height)
    assert math.degrees(out[-1, 0, 2]) == pytest.approx(-16.7, abs=0.2 + 16.7 / height)


@pytest.mark.parametrize("height, width", [(1000, 1000), (100, 203), (100, 197), (0, 10)])
def test_a_photo_that_is_not_two_to_one_is_refused(height: int, width: int) -> None:
    with pytest.raises(OneBevError, match=f"{width}x{height} is not a 2:1"):
        check_equirect_shape(height, width)
    check_equirect_shape(100, 201)
    check_equirect_shape(100, 199)
