"""Rigs other than the datasets' six cameras: N cameras, portrait cameras, lens models, real gaps, rig files."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from stitcher.errors import CalibrationError, DataError
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import CalibratedGeometry, PaperGeometry
from stitcher.stitching.geometry_calibrated import front_yaw
from stitcher.stitching.lut import build_lookup_table
from stitcher.stitching.panorama import panorama_to_ego, ray_directions
from stitcher.stitching.rig_file import parse_rig, read_rig, rig_document
from stitcher.synth.far_scene import far_scene
from stitcher.synth.rigs import EXAMPLE_RIGS, distorted_ring, fisheye_pair, gap5, ring7

PANO = (150, 2400)
AT_INFINITY = CalibratedGeometry(math.inf)


def seen_psnr(pano: np.ndarray, ideal: np.ndarray, seen: np.ndarray) -> float:
    mse = np.mean((pano.astype(np.float64) - ideal.astype(np.float64))[seen] ** 2)
    return float(10 * np.log10(255.0**2 / mse))


def fold_radius(model: str, coefficients: tuple[float, ...]) -> float:
    """First radius (radtan: r; fisheye: theta) where the lens's distorted radius stops growing, from the roots
    of its derivative: r (1 + k1 r^2 + k2 r^4 + k3 r^6), theta (1 + k1 theta^2 + ... + k4 theta^8)."""
    k = (coefficients[0], coefficients[1], coefficients[4]) if model == "radtan" else coefficients
    derivative = np.polynomial.Polynomial([1] + [c for n, kn in enumerate(k) for c in (0, (2 * n + 3) * kn)])
    real = [r.real for r in derivative.roots() if abs(r.imag) < 1e-12 and r.real > 0]
    return min(real, default=math.inf)


def independent_view(rig, index: int, margin: float) -> np.ndarray:
    """(H, W) bool: where camera ``index`` sees the panorama's rays at infinity, ``margin`` pixels inside its image
    (negative: outside), computed apart from the stitcher: cv2.projectPoints for pinhole and radtan lenses (within
    their fold, from the roots of the radial curve's derivative), the equidistant formula for the fisheyes."""
    cam = rig[index]
    directions = ray_directions(*PANO).reshape(-1, 3) @ panorama_to_ego(front_yaw(rig)).T
    local = directions @ cam.rotation
    if cam.model == "fisheye":  # cv2.fisheye stops at 90 degrees: the equidistant formula written out
        theta = np.arccos(np.clip(local[:, 2], -1, 1))
        k1, k2, k3, k4 = cam.distortion
        radius = theta + k1 * theta**3 + k2 * theta**5 + k3 * theta**7 + k4 * theta**9
        scale = radius / np.maximum(np.hypot(local[:, 0], local[:, 1]), 1e-300)
        u, v = cam.fx * scale * local[:, 0] + cam.cx, cam.fy * scale * local[:, 1] + cam.cy
        ahead = theta < min(math.pi, fold_radius("fisheye", cam.distortion))
    else:
        rvec, _ = cv2.Rodrigues(cam.rotation.T)
        pixels, _ = cv2.projectPoints(directions, rvec, np.zeros(3), cam.intrinsics, np.array(cam.distortion))
        u, v = pixels.reshape(-1, 2).T
        ahead = local[:, 2] > 0
    if cam.model == "radtan":
        off_axis = np.hypot(local[:, 0], local[:, 1]) / np.where(ahead, local[:, 2], 1)
        ahead &= off_axis < fold_radius("radtan", cam.distortion)
    inside = (u >= margin) & (u <= cam.width - 1 - margin) & (v >= margin) & (v <= cam.height - 1 - margin)
    return (ahead & inside).reshape(PANO)


@pytest.mark.parametrize("name", sorted(EXAMPLE_RIGS))
def test_each_example_rig_stitches_a_far_scene_to_the_ideal_panorama(name):
    rig = EXAMPLE_RIGS[name]()
    table = build_lookup_table(rig, AT_INFINITY, pano_size=PANO)
    images, ideal = far_scene(rig, PANO)
    pano = table.stitch(images)
    seen = table.coverage > 0
    assert seen_psnr(pano, ideal, seen) >= 35.0
    assert not pano[~seen].any()


@pytest.mark.parametrize("make", [ring7, gap5, distorted_ring, fisheye_pair], ids=lambda make: make.__name__)
def test_a_single_camera_paints_exactly_what_it_sees(make):
    rig = make()
    images = [np.full((cam.height, cam.width, 3), 200, np.uint8) for cam in rig]
    for index, name in enumerate(rig.names):
        table = build_lookup_table(rig, AT_INFINITY, pano_size=PANO, cameras=CameraSubset.parse(name, rig.names))
        painted = table.stitch(images).any(axis=-1)
        assert painted[independent_view(rig, index, 1e-2)].all(), name
        assert not painted[~independent_view(rig, index, -1e-2)].any(), name


def test_the_five_camera_gap_is_black_and_its_coverage_is_the_independent_one():
    rig = gap5()
    table = build_lookup_table(rig, AT_INFINITY, pano_size=PANO)
    union = np.zeros(PANO, dtype=bool)
    for index in range(len(rig)):
        union |= independent_view(rig, index, 0.0)
    assert table.seen_fraction == pytest.approx(union.mean(), abs=2 / PANO[1])  # a column of rounding at most
    assert table.seen_fraction == pytest.approx(5 * 60 / 360, abs=2 / PANO[1])  # five 60-degree views
    gap = (np.arange(PANO[1]) + 0.5) / PANO[1] * 360 - 180  # column azimuths, right positive
    between = np.abs(np.abs(gap) - 36.0) < 5.0  # the 12-degree gaps centred 36 degrees right and left
    images = [np.full((cam.height, cam.width, 3), 255, np.uint8) for cam in rig]
    assert not table.stitch(images)[:, between].any()


def test_the_portrait_front_camera_defines_azimuth_zero():
    rig = ring7()
    assert rig[rig.front].height > rig[rig.front].width
    table = build_lookup_table(rig, AT_INFINITY, pano_size=PANO, cameras=CameraSubset.parse("front", rig.names))
    columns = np.flatnonzero(table.coverage.any(axis=0))
    assert columns.min() + columns.max() == pytest.approx(PANO[1] - 1, abs=2)  # centred on azimuth 0
    assert table.coverage[:, PANO[1] // 2].all()  # the tall camera sees the whole band straight ahead


def test_the_paper_geometry_refuses_other_rigs_in_one_line():
    for rig in (ring7(), gap5(), fisheye_pair()):
        with pytest.raises(CalibrationError, match=r"^[^\n]*'paper' geometry is defined for the six-camera"):
            PaperGeometry().check_rig(rig.__class__(rig.cameras, None, rig.front))


def rig_json(**changes) -> dict:
    document = rig_document(ring7(0.25))
    document["cameras"][1].update(changes)
    return document


def test_a_rig_file_reads_back_the_rig_and_takes_quaternions():
    rig = ring7(0.25)
    again = parse_rig(json.loads(json.dumps(rig_document(rig))))
    assert again.fingerprint() == rig.fingerprint() and again.front == rig.front
    w, x, y, z = 0.5, -0.5, 0.5, -0.5  # a camera looking forward, level
    quaternion = parse_rig(rig_json(rotation=[w, x, y, z]))
    np.testing.assert_allclose(quaternion[1].rotation[:, 2], [1, 0, 0], atol=1e-12)


@pytest.mark.parametrize("changes, message", [
    (dict(model="kannala"), "camera left1: model: model 'kannala' is unknown"),
    (dict(model="radtan", distortion=[0.1, 0.2]), "camera left1: distortion: distortion has 2 coefficients, the "
                                                  "radtan model takes 4 or 5 or 8"),
    (dict(model="fisheye", distortion=[]), "camera left1: distortion: .*fisheye model takes 4"),
    (dict(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "camera left1: rotation: not a rotation matrix"),
    (dict(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "camera left1: rotation: not a rotation matrix"),
    (dict(rotation=[1, 1, 0, 0]), "camera left1: rotation: quaternion .* not 1"),
    (dict(K=[[100, 0, 50], [0, -100, 50], [0, 0, 1]]), "camera left1: K: "),
    (dict(width=0), "camera left1: width: must be a positive"),
    (dict(lens="wide"), "camera left1: lens: unknown field"),
    (dict(name="front"), "camera front: name: used by two cameras"),
])
def test_a_bad_rig_file_names_the_camera_and_field(tmp_path, changes, message):
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(rig_json(**changes)))
    with pytest.raises(DataError, match=f"^{path}: {message}") as error:
        read_rig(path)
    assert "\n" not in str(error.value)


def test_a_rig_file_without_its_front_camera_or_translation_is_refused(tmp_path):
    document = rig_json()
    document["front"] = "nose"
    with pytest.raises(CalibrationError, match="front: 'nose' is not the name of a camera"):
        parse_rig(document)
    del document["cameras"][2]["translation"]
    with pytest.raises(CalibrationError, match="camera left2: translation: missing"):
        parse_rig(document)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DataError, match="bad.json: not a JSON rig file"):
        read_rig(tmp_path / "bad.json")
