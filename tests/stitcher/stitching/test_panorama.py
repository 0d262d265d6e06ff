"""The panorama frame of docs/panorama.md."""

import numpy as np
from hypothesis import given, strategies as st

from stitcher.stitching.panorama import (PANO_HEIGHT, PANO_WIDTH, column_azimuth, panorama_to_ego, ray_directions,
                                         row_elevation)


def test_column_azimuth_matches_design_formula():
    k = np.array([0, 4799, 4800, 9599])
    expected = (k - 4800 - 0.5) / 9600 * 2 * np.pi
    np.testing.assert_allclose(column_azimuth(k), expected)
    # Forward (azimuth 0) falls at k = 4800.5, the authors' convention; the seam at the edges.
    assert column_azimuth(4800) < 0 < column_azimuth(4801)
    step = 2 * np.pi / 9600
    assert np.isclose(column_azimuth(9599) - column_azimuth(0), 2 * np.pi - step)  # full circle


def test_rows_are_the_kept_band_of_the_900_row_canvas():
    phi = np.rad2deg(row_elevation(np.arange(PANO_HEIGHT)))
    canvas = -((np.arange(900) - 450 - 0.5) / 900 * 50)
    np.testing.assert_allclose(phi, canvas[150:750])
    assert phi[0] > 0 > phi[-1]  # row 0 looks up
    assert np.all(np.diff(phi) < 0)


def test_smaller_panorama_spans_the_same_band():
    # Pixel edges (row -0.5 and row height - 0.5) coincide whatever the height.
    for height in (60, 150):
        np.testing.assert_allclose(row_elevation([-0.5, height - 0.5], height),
                                   row_elevation([-0.5, PANO_HEIGHT - 0.5]))


def test_rays_are_unit_and_forward_at_the_centre():
    rays = ray_directions(30, 480)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0)
    centre = rays[15, 240]
    assert centre[1] > 0.99  # y forward
    assert rays[15, 360][0] > 0.99  # 90 degrees to the right is +x
    assert PANO_WIDTH == 9600


@given(st.floats(-np.pi, np.pi))
def test_panorama_to_ego_is_a_rotation_taking_forward_to_the_front_yaw(yaw):
    R = panorama_to_ego(yaw)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R @ [0, 1, 0], [np.cos(yaw), np.sin(yaw), 0], atol=1e-12)
    # The vehicle's right (panorama +x) is 90 degrees clockwise of forward seen from above.
    np.testing.assert_allclose(R @ [1, 0, 0], [np.sin(yaw), -np.cos(yaw), 0], atol=1e-12)
