"""The paper geometry: the authors' model, quirks included (docs/panorama.md), on the real rig."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from stitcher.classes import NUSCENES_CAMERAS
from stitcher.formats.codec import decode_image
from stitcher.stitching import geometry_paper
from stitcher.stitching.camera import Rig
from stitcher.stitching.geometry import PaperGeometry
from stitcher.stitching.lut import build_lookup_table, get_lookup_table
from stitcher.stitching.panorama import ray_directions
from stitcher.synth.rig import nuscenes_rig
from tests.support import assert_reproduces_reference, reference_stitch


@pytest.fixture(scope="module")
def frame_0061(scene_0061):
    """(rig, six images C1..C6) of the genuine frame, calibration read from its tables."""
    tables = scene_0061 / "v1.0-mini"
    channel = {s["token"]: s["channel"] for s in json.loads((tables / "sensor.json").read_text())}
    records = {channel[r["sensor_token"]]: r for r in json.loads((tables / "calibrated_sensor.json").read_text())}
    paths = [next((scene_0061 / "samples" / ch).glob("*.jpg")) for ch in NUSCENES_CAMERAS]
    images = [decode_image(p) for p in paths]
    sizes = {ch: (img.shape[1], img.shape[0]) for ch, img in zip(NUSCENES_CAMERAS, images)}
    return Rig.from_nuscenes(records, sizes), images


def test_reproduces_the_authors_panorama(frame_0061, scene_0061, tmp_path):
    rig, images = frame_0061
    reference = decode_image(scene_0061 / "reference_pano.webp")
    table = get_lookup_table(rig, PaperGeometry(), cache_dir=tmp_path)
    assert table.coverage.min() >= 1  # every pixel of the real rig seen
    assert_reproduces_reference(table.stitch(images), reference, "png")  # lossless: as --codec png


def test_the_genuine_frame_equals_the_reference_stitch_bit_for_bit(frame_0061):
    rig, images = frame_0061
    table = get_lookup_table(rig, PaperGeometry())
    assert len(set(table.placement)) == 3 and len(table.border_pixels) > 0  # every path and the border rule run
    assert np.array_equal(table.stitch(images), reference_stitch(table, images))


def test_offsets_and_radii_of_the_real_rig():
    rig = nuscenes_rig()
    yaw, pitch, roll = geometry_paper.euler_offsets(rig)
    np.testing.assert_allclose(np.rad2deg(yaw), [-179.5, -108.3, -54.8, 0.0, 56.7, 111.1], atol=0.06)
    assert np.all(np.abs(np.rad2deg(pitch)) < 1.0) and np.all(np.abs(np.rad2deg(roll)) < 2.0)
    radii = geometry_paper.sphere_radii(rig)
    assert radii[0] == pytest.approx(724, abs=1.0)  # 560 from the nominal 110 deg FOV + 164
    assert np.all((radii[1:] > 1255) & (radii[1:] < 1291))


def _literal_offsets(rig: Rig, index: int, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The spec's items 4-5 written out: tangent point M, plane hit N, T = N - M, projections on u, v."""
    yaw, pitch, _ = (a[index] for a in geometry_paper.euler_offsets(rig))
    radius = geometry_paper.sphere_radii(rig)[index]
    m = radius * np.array([np.cos(pitch) * np.sin(yaw), np.cos(pitch) * np.cos(yaw), np.sin(pitch)])
    s = rays @ m
    n = (radius**2 / s)[:, None] * rays
    t = n - m
    u = np.array([np.cos(yaw), -np.sin(yaw), 0.0])
    v = np.cross(m, u)
    cam = rig[index]
    px = t @ u / np.linalg.norm(u) + cam.width / 2 + 1.5
    py = t @ v / np.linalg.norm(v) + cam.height / 2 + 1.5
    return px, py, s


@settings(max_examples=25, deadline=None)
@given(index=st.integers(0, 5), seed=st.integers(0, 2**31))
def test_pinhole_form_equals_the_literal_tangent_plane_model(index, seed):
    rig = nuscenes_rig((400, 225))
    rng = np.random.default_rng(seed)
    rays = ray_directions(30, 480).reshape(-1, 3)[rng.choice(30 * 480, 200, replace=False)]
    px, py, s = _literal_offsets(rig, index, rays)
    h = rays @ geometry_paper.projection(rig, index).T
    ahead = s > 1e-3
    # The roll pass is a rotation by ~0.02 degrees about the image centre: within 0.3 px of the plain model.
    x, y = h[ahead, 0] / h[ahead, 2], h[ahead, 1] / h[ahead, 2]
    near = (np.abs(px[ahead] - 200) < 300) & (np.abs(py[ahead] - 112) < 300)
    np.testing.assert_allclose(x[near], px[ahead][near], atol=0.3)
    np.testing.assert_allclose(y[near], py[ahead][near], atol=0.3)
    assert np.array_equal(h[:, 2] > 0, s > 0)


def test_column_and_row_zero_are_never_sampled():
    rig = nuscenes_rig((160, 90))
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (90, 160, 3), dtype=np.uint8) for _ in rig]
    table = build_lookup_table(rig, PaperGeometry(), pano_size=(60, 960))
    before = table.stitch(images)
    for image in images:
        image[0, :] = 255 - image[0, :]
        image[:, 0] = 255 - image[:, 0]
    assert np.array_equal(table.stitch(images), before)


def test_blue_channel_decides_validity_at_the_image_border():
    """A sample reaching past the crop mixes in -1 per channel; it counts only if blue stays >= 0."""
    rig = nuscenes_rig((160, 90))
    table = build_lookup_table(rig, PaperGeometry(), pano_size=(60, 960))
    assert len(table.border_pixels) > 0
    panos = []
    for blue in (0, 255):
        images = [np.full((90, 160, 3), (blue, 100, 100), dtype=np.uint8) for _ in rig]
        panos.append(table.stitch(images).astype(np.int16))
    border = np.unravel_index(table.border_pixels, table.pano_size)
    # Blue 0: every partial sample interpolates blue below 0 and is dropped, leaving the camera
    # that sees the pixel fully, or nothing (black).
    assert {tuple(p) for p in panos[0][border]} <= {(0, 100, 100), (0, 0, 0)}
    # Blue 255: partial samples are kept, darkened by the -1 they mix in.
    assert np.any(panos[1][border][:, 1] < 100)
    assert np.all(panos[1][border][:, 1] <= 100)


def test_overlaps_are_plain_averages():
    rig = nuscenes_rig((160, 90))
    table = build_lookup_table(rig, PaperGeometry(), pano_size=(60, 960))
    images = [np.full((90, 160, 3), 10 * (i + 1), dtype=np.uint8) for i in range(6)]
    pano = table.stitch(images).reshape(-1, 3)
    assert table.coverage.min() >= 1  # the real rig sees every pixel, even with the paper's nominal FOVs
    inner = np.ones(pano.shape[0], dtype=bool)
    inner[table.border_pixels] = False  # these mix in the -1 border
    single = inner & (table.coverage.ravel() == 1)
    assert set(np.unique(pano[single, 0])) == {10 * (i + 1) for i in range(6)}
    two = inner & (table.coverage.ravel() == 2)
    neighbours = {(10 * (i + 1) + 10 * ((i + 1) % 6 + 1)) // 2 for i in range(6)}  # C6 wraps to C1
    assert set(np.unique(pano[two, 0])) == neighbours
