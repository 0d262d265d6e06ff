"""The calibrated geometry: exact projection of a virtual sphere, feathered blending, honest coverage."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from stitcher.stitching import geometry_calibrated
from stitcher.stitching.camera import Camera, Rig
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import CalibratedGeometry, PaperGeometry
from stitcher.stitching.geometry_calibrated import front_yaw, pixel_rays, projection
from stitcher.stitching.lut import build_lookup_table
from stitcher.stitching.panorama import panorama_to_ego, ray_directions
from stitcher.synth.rig import nuscenes_rig

SMALL_IMAGE = (400, 225)
SMALL_PANO = (150, 2400)  # a quarter of the real size in both directions


def psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray | None = None) -> float:
    """PSNR in dB of two images, over the pixels ``where`` is True (default all)."""
    error = (a.astype(np.float64) - b.astype(np.float64)) ** 2
    mse = np.mean(error if where is None else error[where])
    return float(10 * np.log10(255.0**2 / mse))


def sky(directions: np.ndarray) -> np.ndarray:
    """A smooth BGR texture on the sphere at infinity: (..., 3) unit ego directions -> uint8 colours.

    Sums of plane waves with periods of 25-60 degrees, so resampling blur stays far below 1 grey level.
    """
    waves = np.array([[3.0, 5.0, 1.0], [-6.0, 2.0, 4.0], [2.0, -7.0, 3.0], [5.0, 4.0, -6.0]])
    phase = directions @ waves.T
    colours = 128 + 40 * np.sin(phase[..., :3]) + 30 * np.cos(phase[..., 1:] + 1.0)
    return np.clip(np.rint(colours), 0, 255).astype(np.uint8)


def sky_frame(rig: Rig, pano_size: tuple[int, int]) -> tuple[list[np.ndarray], np.ndarray]:
    """Six camera images of the sky (pure rotation: no parallax) and the ideal panorama of it."""
    images = [sky(pixel_rays(cam)) for cam in rig]
    ideal = sky(ray_directions(*pano_size) @ panorama_to_ego(front_yaw(rig)).T)
    return images, ideal


def test_sky_at_infinity_is_stitched_to_resampling_accuracy():
    rig = nuscenes_rig(SMALL_IMAGE)
    images, ideal = sky_frame(rig, SMALL_PANO)
    calibrated = build_lookup_table(rig, CalibratedGeometry(math.inf), pano_size=SMALL_PANO)
    paper = build_lookup_table(rig, PaperGeometry(), pano_size=SMALL_PANO)
    seen = calibrated.coverage > 0  # the rig's thin gaps are black, not invented
    got = psnr(calibrated.stitch(images), ideal, seen)
    baseline = psnr(paper.stitch(images), ideal, seen)
    assert got >= 35.0
    assert got >= baseline + 10.0


@settings(max_examples=40, deadline=None)
@given(index=st.integers(0, 5), u=st.floats(0, 399), v=st.floats(0, 224),
       radius=st.one_of(st.just(math.inf), st.floats(2.0, 200.0)))
def test_camera_pixel_to_sphere_point_and_back(index, u, v, radius):
    """Pixel -> ray -> point on the sphere -> panorama ray -> the geometry's projection -> same pixel."""
    rig = nuscenes_rig(SMALL_IMAGE)
    cam = rig[index]
    ray = cam.rotation @ np.linalg.solve(cam.intrinsics, [u, v, 1.0])
    ray /= np.linalg.norm(ray)
    centre = rig.mean_translation
    if math.isinf(radius):
        direction = ray
    else:  # where the camera ray leaves the sphere |X - O| = radius (the camera is inside it)
        offset = cam.translation - centre
        b = offset @ ray
        t = -b + math.sqrt(b * b - (offset @ offset - radius**2))
        direction = (cam.translation + t * ray - centre) / radius
    pano_ray = panorama_to_ego(front_yaw(rig)).T @ direction
    matrix, shift = projection(rig, index, radius)
    h = matrix @ pano_ray + shift
    assert h[2] > 0
    np.testing.assert_allclose(h[:2] / h[2], [u, v], atol=1e-6)


def independent_view(rig: Rig, index: int, radius: float, pano_size: tuple[int, int],
                     margin: float) -> np.ndarray:
    """(H, W) bool: where camera ``index`` sees each panorama ray's sphere point with ``margin`` px to spare.

    Computed apart from the geometry: the sphere points in the ego frame projected by cv2.projectPoints,
    in front of the camera and at least ``margin`` inside [0, W-1] x [0, H-1] (negative: that far outside).
    """
    cam = rig[index]
    rays = ray_directions(*pano_size).reshape(-1, 3) @ panorama_to_ego(front_yaw(rig)).T
    points = rays if math.isinf(radius) else rig.mean_translation + radius * rays
    origin = np.zeros(3) if math.isinf(radius) else cam.translation
    rvec, _ = cv2.Rodrigues(cam.rotation.T)
    tvec = -cam.rotation.T @ origin
    pixels, _ = cv2.projectPoints(points, rvec, tvec, cam.intrinsics, None)
    u, v = pixels.reshape(-1, 2).T
    ahead = (points - origin) @ cam.rotation[:, 2] > 0
    inside = ((u >= margin) & (u <= cam.width - 1 - margin) & (v >= margin) & (v <= cam.height - 1 - margin))
    return (ahead & inside).reshape(pano_size)


@pytest.mark.parametrize("radius", [math.inf, 50.0, 5.0])
def test_a_single_camera_paints_exactly_what_it_sees(radius):
    """No pixel outside the kept camera's view is painted, none inside is black (no border smear)."""
    rig = nuscenes_rig(SMALL_IMAGE)
    for index, name in enumerate(rig.names):
        table = build_lookup_table(rig, CalibratedGeometry(radius), pano_size=SMALL_PANO,
                                   cameras=CameraSubset.parse(name, rig.names))
        images = [np.full((cam.height, cam.width, 3), 200, np.uint8) for cam in rig]
        painted = table.stitch(images).any(axis=-1)
        assert np.array_equal(painted, table.coverage > 0)
        assert painted[independent_view(rig, index, radius, SMALL_PANO, 1e-2)].all(), name
        assert not painted[~independent_view(rig, index, radius, SMALL_PANO, -1e-2)].any(), name


@pytest.mark.parametrize("radius", [math.inf, geometry_calibrated.DEFAULT_SPHERE_RADIUS_M, 5.0])
def test_the_real_rigs_gaps_are_black_and_its_coverage_is_counted(radius):
    rig = nuscenes_rig(SMALL_IMAGE)
    table = build_lookup_table(rig, CalibratedGeometry(radius), pano_size=SMALL_PANO)
    seen = np.zeros(SMALL_PANO, dtype=bool)
    for index in range(len(rig)):
        seen |= independent_view(rig, index, radius, SMALL_PANO, 1e-2)
    assert (table.coverage > 0)[seen].all()
    assert np.array_equal(table.seen_by().sum(axis=0), table.coverage)
    assert table.seen_fraction == pytest.approx(seen.mean(), abs=1e-3)
    assert table.seen_fraction > (0.999 if radius > 10 else 0.9)
    images = [np.full((cam.height, cam.width, 3), 255, np.uint8) for cam in rig]
    assert not table.stitch(images)[table.coverage == 0].any()


@pytest.mark.parametrize("colour", [(0, 0, 0), (255, 255, 255), (37, 141, 230)])
def test_constant_world_gives_a_constant_panorama_where_seen(colour):
    rig = nuscenes_rig(SMALL_IMAGE)
    table = build_lookup_table(rig, CalibratedGeometry(), pano_size=SMALL_PANO)
    images = [np.full((cam.height, cam.width, 3), colour, dtype=np.uint8) for cam in rig]
    pano = table.stitch(images)
    assert np.all(pano[table.coverage > 0] == np.array(colour, dtype=np.uint8))


def test_feather_is_smooth_positive_inside_and_zero_outside():
    distance = np.linspace(-5, 60, 651)
    ramp = geometry_calibrated.feather(distance, 40.0)
    assert np.all(ramp[distance < 0] == 0)
    assert np.all(ramp[distance >= 0] > 0) and np.all(ramp[distance >= 40] == 1)
    assert np.all(np.diff(ramp[distance >= 0]) >= 0)
    assert np.max(np.abs(np.diff(ramp))) < 0.01  # no step anywhere


def test_roll_and_principal_point_are_honoured():
    """A camera rolled and shifted by the calibration still lands the sky where the ideal panorama has it."""
    base = nuscenes_rig(SMALL_IMAGE)
    roll = np.deg2rad(8.0)
    about_axis = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
    cams = list(base)
    front = cams[3]
    K = front.intrinsics.copy()
    K[0, 2] += 25.0
    cams[3] = Camera(front.name, front.width, front.height, K, front.rotation @ about_axis, front.translation,
                     front.nominal_fov_deg)
    rig = Rig(tuple(cams))
    images, ideal = sky_frame(rig, SMALL_PANO)
    table = build_lookup_table(rig, CalibratedGeometry(math.inf), pano_size=SMALL_PANO)
    assert psnr(table.stitch(images), ideal, table.coverage > 0) >= 35.0
