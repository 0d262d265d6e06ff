"""Lens models against OpenCV's own projections (the independent oracle), on random rays."""

from __future__ import annotations

import math

import cv2
import numpy as np
from hypothesis import given, settings, strategies as st

from stitcher.stitching import lens

INTRINSICS = np.array([[420.0, 0.0, 330.0], [0.0, 410.0, 250.0], [0.0, 0.0, 1.0]])
small = st.floats(-0.05, 0.05)


def rays(seed: int, count: int = 400, max_angle_deg: float = 75.0) -> np.ndarray:
    """(count, 3) random camera-frame points within ``max_angle_deg`` of the optical axis, at random depths."""
    rng = np.random.default_rng(seed)
    theta = np.radians(max_angle_deg) * np.sqrt(rng.uniform(0, 1, count))
    phi = rng.uniform(-np.pi, np.pi, count)
    directions = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
    return directions * rng.uniform(0.5, 40.0, (count, 1))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), k1=st.floats(-0.3, 0.3), k2=small, p1=st.floats(-0.005, 0.005),
       p2=st.floats(-0.005, 0.005), k3=small, rational=st.one_of(st.none(), st.tuples(small, small, small)),
       count=st.sampled_from([4, 5, 8]))
def test_radtan_equals_cv2_project_points(seed, k1, k2, p1, p2, k3, rational, count):
    coefficients = (k1, k2, p1, p2, k3, *(rational or (0.0, 0.0, 0.0)))[:count]
    points = rays(seed, max_angle_deg=50.0)
    u, v, seen = lens.project("radtan", coefficients, INTRINSICS, *points.T)
    expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), INTRINSICS, np.array(coefficients))
    limit = lens.fold_limit("radtan", coefficients)
    within = np.hypot(points[:, 0], points[:, 1]) / points[:, 2] < limit
    assert np.array_equal(seen, within)
    np.testing.assert_allclose(np.column_stack([u, v])[seen], expected.reshape(-1, 2)[seen], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), k=st.tuples(small, st.floats(-0.01, 0.01), st.floats(-0.002, 0.002),
                                                 st.floats(-0.0005, 0.0005)))
def test_fisheye_equals_cv2_fisheye_project_points_in_front(seed, k):
    points = rays(seed, max_angle_deg=89.0)
    u, v, seen = lens.project("fisheye", k, INTRINSICS, *points.T)
    expected, _ = cv2.fisheye.projectPoints(points[:, None, :], np.zeros(3), np.zeros(3), INTRINSICS, np.array(k))
    theta = np.arctan2(np.hypot(points[:, 0], points[:, 1]), points[:, 2])
    assert np.array_equal(seen, theta < lens.fold_limit("fisheye", k))
    np.testing.assert_allclose(np.column_stack([u, v])[seen], expected.reshape(-1, 2)[seen], atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_fisheye_sees_behind_its_image_plane_on_the_same_curve(seed):
    """Beyond 90 degrees (a 190-degree lens) the radius keeps following theta (1 + k1 theta^2 + ...)."""
    k = (0.02, -0.004, 0.0005, -0.0001)
    points = rays(seed, max_angle_deg=97.0)
    u, v, seen = lens.project("fisheye", k, INTRINSICS, *points.T)
    theta = np.arctan2(np.hypot(points[:, 0], points[:, 1]), points[:, 2])
    assert seen.all() and (theta > math.pi / 2).any()
    t2 = theta**2
    radius = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    np.testing.assert_allclose(np.hypot((u - 330.0) / 420.0, (v - 250.0) / 410.0), radius, atol=1e-9)


def test_a_lens_is_blind_past_its_fold():
    """Strong barrel distortion folds back: rays beyond the fold must not land on the image again."""
    coefficients = (-0.45, 0.05, 0.0, 0.0, 0.0)
    limit = lens.fold_limit("radtan", coefficients)
    # d/dr r (1 - 0.45 r^2 + 0.05 r^4) = 1 - 1.35 r^2 + 0.25 r^4 first vanishes at r^2 = (1.35 - sqrt(0.8225)) / 0.5
    assert abs(limit - math.sqrt((1.35 - math.sqrt(0.8225)) / 0.5)) < 1e-7
    radius = np.linspace(0, 4, 4001)
    _, _, seen = lens.project("radtan", coefficients, INTRINSICS, radius, np.zeros_like(radius), np.ones_like(radius))
    assert np.array_equal(seen, radius < limit)
    _, _, behind = lens.project("pinhole", (), INTRINSICS, np.zeros(2), np.zeros(2), np.array([1.0, -1.0]))
    assert behind.tolist() == [True, False]


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), model=st.sampled_from(["pinhole", "radtan", "fisheye"]))
def test_unproject_inverts_project(seed, model):
    coefficients = {"pinhole": (), "radtan": (-0.2, 0.05, 0.001, -0.002, -0.01), "fisheye": (0.02, -0.004, 0.0, 0.0)}
    points = rays(seed, max_angle_deg=45.0 if model != "fisheye" else 95.0)
    u, v, seen = lens.project(model, coefficients[model], INTRINSICS, *points.T)
    back = lens.unproject(model, coefficients[model], INTRINSICS, u, v)
    unit = points / np.linalg.norm(points, axis=1, keepdims=True)
    np.testing.assert_allclose(back[seen], unit[seen], atol=1e-9)
