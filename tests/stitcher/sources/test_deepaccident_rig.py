"""DeepAccident calib -> rigs: CARLA/UE axes made explicit, both calib conventions, the paper's inputs.

Calib dicts are generated here from camera poses in UE axes (x forward, y right, z up), either with
the UE -> optical swap folded into the intrinsic (the synthetic data's convention) or as a plain K
with an optical-frame extrinsic (what real data may hold).
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st
from scipy.spatial.transform import Rotation

from stitcher.classes import DEEPACCIDENT_CAMERAS
from stitcher.errors import CalibrationError, DataError
from stitcher.sources.deepaccident_rig import calibrated_rig, decompose_projection, paper_rig, read_calib, rq
from stitcher.stitching.camera import Camera
from stitcher.stitching.geometry_paper import euler_offsets
from stitcher.synth.deepaccident import camera_calibration

SIZE = (1600, 900)
SIZES = [SIZE] * 6
UE_TO_OPTICAL = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
YAWS_RIGHT_DEG = {"Camera_Back": 180.0, "Camera_BackLeft": -110.0, "Camera_FrontLeft": -55.0, "Camera_Front": 0.0,
                  "Camera_FrontRight": 55.0, "Camera_BackRight": 110.0}


def rigid(rotation: np.ndarray, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix


def ue_rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """A camera's UE axes in vehicle UE axes: yaw to the right, pitch up, roll about the optical axis.

    UE is left-handed; these rotations are the right-handed ones of the mirrored frame (y -> -y)
    conjugated back, so "to the right" is what a CARLA transform's yaw means.
    """
    flip = np.diag([1.0, -1.0, 1.0])
    mirrored = Rotation.from_euler("ZYX", [-yaw_deg, -pitch_deg, roll_deg], degrees=True).as_matrix()
    return flip @ mirrored @ flip


def make_calib(poses: dict[str, tuple[np.ndarray, np.ndarray]], Ks: dict[str, np.ndarray], lidar_to_ego: np.ndarray,
               folded: bool) -> dict[str, np.ndarray]:
    """A calib dict of camera->vehicle UE poses, in the folded or the plain-K convention."""
    calib = {"lidar_to_ego": lidar_to_ego, "ego_to_world": np.eye(4)}
    for name, (rotation, position) in poses.items():
        lidar_to_camera_ue = np.linalg.inv(rigid(rotation, position)) @ lidar_to_ego
        if folded:
            extrinsic, intrinsic = lidar_to_camera_ue, Ks[name] @ UE_TO_OPTICAL
        else:
            extrinsic, intrinsic = rigid(UE_TO_OPTICAL, [0, 0, 0]) @ lidar_to_camera_ue, Ks[name]
        calib[f"lidar_to_{name}"], calib[f"intrinsic_{name}"] = extrinsic, intrinsic
    return calib


def pinhole(fov_deg: float, size=SIZE, principal=None) -> np.ndarray:
    f = (size[0] / 2) / math.tan(math.radians(fov_deg) / 2)
    cx, cy = principal or (size[0] / 2, size[1] / 2)
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def nominal_calib(folded: bool = True) -> dict[str, np.ndarray]:
    """Six cameras 1.7 m up on a 1.2 x 0.6 m ellipse, yawed like DeepAccident's, lidar 1.9 m up."""
    poses, Ks = {}, {}
    for name, yaw in YAWS_RIGHT_DEG.items():
        position = (1.2 * math.cos(math.radians(yaw)), 0.6 * math.sin(math.radians(yaw)), 1.7)
        poses[name] = (ue_rotation(yaw), position)
        Ks[name] = pinhole(110.0 if name == "Camera_Back" else 70.0)
    return make_calib(poses, Ks, rigid(np.eye(3), (0.0, 0.0, 1.9)), folded)


def project(camera: Camera, point_ego: np.ndarray) -> tuple[float, float, float]:
    """(u, v, depth) of a point in our ego frame (x forward, y left, z up) in ``camera``."""
    p = camera.intrinsics @ camera.rotation.T @ (np.asarray(point_ego, float) - camera.translation)
    return p[0] / p[2], p[1] / p[2], p[2]


def sees(camera: Camera, point_ego) -> bool:
    u, v, depth = project(camera, point_ego)
    return depth > 0 and 0 <= u < camera.width and 0 <= v < camera.height


@pytest.mark.parametrize("folded", [True, False])
def test_points_around_the_car_land_in_the_right_cameras(folded: bool) -> None:
    rig = calibrated_rig(nominal_calib(folded), SIZES)
    cams = dict(zip(DEEPACCIDENT_CAMERAS, rig))
    u, v, depth = project(cams["Camera_Front"], (10.0, 0.0, 1.7))
    assert depth > 0 and abs(u - 800) < 1 and abs(v - 450) < 1
    u, v, depth = project(cams["Camera_Back"], (-10.0, 0.0, 1.7))
    assert depth > 0 and abs(u - 800) < 1 and abs(v - 450) < 1
    assert project(cams["Camera_Front"], (-10.0, 0.0, 1.7))[2] < 0
    # Our +y is the vehicle's LEFT: 45 degrees to the front-left only Camera_FrontLeft sees (its
    # 70 degree field spans 20..90 degrees left), straight left only Camera_BackLeft (75..145); mirrored
    # on the right. A point above the horizon projects above the image centre (v grows downwards).
    def seen_by(point) -> set[str]:
        return {n for n, c in cams.items() if sees(c, point)}

    assert seen_by((10.0, 10.0, 1.7)) == {"Camera_FrontLeft"} and seen_by((0.0, 10.0, 1.7)) == {"Camera_BackLeft"}
    assert seen_by((10.0, -10.0, 1.7)) == {"Camera_FrontRight"} and seen_by((0.0, -10.0, 1.7)) == {"Camera_BackRight"}
    assert project(cams["Camera_Front"], (10.0, 0.0, 3.7))[1] < 450
    # A point ahead and a little to the left appears left of the front image's centre.
    assert project(cams["Camera_Front"], (10.0, 1.0, 1.7))[0] < 800


def test_calibrated_rig_is_the_renderers_camera_on_synthetic_calib() -> None:
    """The synthetic writer renders with a camera->ego pose of its own; decomposing its calib gives it back."""
    poses, Ks, truth = {}, {}, []
    for name in DEEPACCIDENT_CAMERAS:
        camera_to_ego, intrinsic, camera = camera_calibration(name, SIZE)
        poses[name] = (camera_to_ego[:3, :3], camera_to_ego[:3, 3])
        Ks[name] = intrinsic @ UE_TO_OPTICAL.T
        truth.append(camera)
    rig = calibrated_rig(make_calib(poses, Ks, rigid(np.eye(3), (0.0, 0.0, 1.9)), folded=True), SIZES)
    for ours, theirs in zip(rig, truth):
        np.testing.assert_allclose(ours.rotation, theirs.rotation, atol=1e-12)
        np.testing.assert_allclose(ours.translation, theirs.translation, atol=1e-12)
        np.testing.assert_allclose(ours.intrinsics, theirs.intrinsics, rtol=1e-12, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(yaw=st.floats(-180, 180), pitch=st.floats(-30, 30), roll=st.floats(-20, 20),
       position=st.tuples(*[st.floats(-3, 3)] * 3), lidar_yaw=st.floats(-180, 180),
       lidar_position=st.tuples(*[st.floats(-2, 2)] * 3), fov=st.floats(40, 120),
       principal=st.tuples(st.floats(700, 900), st.floats(400, 500)), seed=st.integers(0, 2**16))
def test_decomposed_rig_reproduces_the_calib_projection(yaw, pitch, roll, position, lidar_yaw, lidar_position,
                                                        fov, principal, seed) -> None:
    """Law: for both conventions, the rig projects any point exactly as intrinsic @ lidar_to_Camera does."""
    poses = {name: (ue_rotation(yaw + 55 * i, pitch, roll), position) for i, name in enumerate(DEEPACCIDENT_CAMERAS)}
    Ks = {name: pinhole(fov, principal=principal) for name in DEEPACCIDENT_CAMERAS}
    lidar_to_ego = rigid(ue_rotation(lidar_yaw), lidar_position)
    points_lidar = np.random.default_rng(seed).uniform(-30, 30, (20, 3))
    points_ego = (lidar_to_ego[:3, :3] @ points_lidar.T).T + lidar_to_ego[:3, 3]
    points_ours = points_ego * [1.0, -1.0, 1.0]
    rigs = [calibrated_rig(make_calib(poses, Ks, lidar_to_ego, folded), SIZES) for folded in (True, False)]
    calib = make_calib(poses, Ks, lidar_to_ego, folded=True)
    for index, name in enumerate(DEEPACCIDENT_CAMERAS):
        expected = (calib[f"intrinsic_{name}"] @ calib[f"lidar_to_{name}"][:3] @ np.c_[points_lidar, np.ones(20)].T).T
        for rig in rigs:
            camera = rig[index]
            assert np.linalg.det(camera.rotation) == pytest.approx(1.0)
            np.testing.assert_allclose(camera.intrinsics, Ks[name], rtol=1e-9, atol=1e-6)
            got = (camera.intrinsics @ camera.rotation.T @ (points_ours - camera.translation).T).T
            np.testing.assert_allclose(got, expected, rtol=1e-8, atol=1e-6)


def test_a_right_handed_calib_is_refused_not_mirrored() -> None:
    calib = nominal_calib()
    calib["lidar_to_Camera_FrontLeft"] = np.diag([1.0, -1.0, 1.0, 1.0]) @ calib["lidar_to_Camera_FrontLeft"]
    with pytest.raises(CalibrationError, match="camera Camera_FrontLeft: .*right-handed"):
        calibrated_rig(calib, SIZES)


def test_singular_projection_names_the_camera() -> None:
    calib = nominal_calib()
    calib["intrinsic_Camera_Back"][1] = 0.0
    with pytest.raises(CalibrationError, match="camera Camera_Back"):
        calibrated_rig(calib, SIZES)


@pytest.mark.parametrize("folded", [True, False])
def test_paper_rig_is_the_authors_input(folded: bool) -> None:
    calib = nominal_calib(folded)
    rig = paper_rig(calib, SIZES)
    for index, camera in enumerate(rig):
        name = DEEPACCIDENT_CAMERAS[index]
        np.testing.assert_array_equal(camera.rotation, calib[f"lidar_to_{name}"][:3, :3])
        np.testing.assert_array_equal(camera.translation, calib[f"lidar_to_{name}"][:3, 3])
        assert camera.nominal_fov_deg == (110.0 if name == "Camera_Back" else 70.0)
        # K: the stored K itself when plain, its K factor when the axis swap is folded in; the radius
        # offset reads the stored K[0,0], K[1,1] as they are (cx and 0 when folded), as the authors do.
        expected = pinhole(camera.nominal_fov_deg)
        np.testing.assert_allclose(camera.intrinsics, expected, rtol=1e-12, atol=1e-12 * abs(expected).max())
        stored = calib[f"intrinsic_{name}"]
        assert camera.stored_focal == (stored[0, 0], stored[1, 1])
        if folded:
            assert camera.stored_focal == (camera.cx, 0.0)
    if folded:  # lidar->camera rotations in UE axes: the paper's yaw offsets are the mounting yaws, + = right
        yaw, pitch, roll = (np.degrees(a) for a in euler_offsets(rig))
        np.testing.assert_allclose(yaw, [YAWS_RIGHT_DEG[n] for n in DEEPACCIDENT_CAMERAS], atol=1e-9)
        np.testing.assert_allclose(np.r_[pitch, roll], 0.0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=9, max_size=9))
def test_rq_factors(values) -> None:
    matrix = np.reshape(values, (3, 3))
    assume(abs(np.linalg.det(matrix)) > 1e-3)
    upper, orthogonal = rq(matrix)
    np.testing.assert_allclose(upper @ orthogonal, matrix, atol=1e-9)
    np.testing.assert_allclose(orthogonal @ orthogonal.T, np.eye(3), atol=1e-12)
    assert np.allclose(np.tril(upper, -1), 0.0) and (np.diag(upper) > 0).all()
    assert np.sign(np.linalg.det(orthogonal)) == np.sign(np.linalg.det(matrix))


def test_rq_refuses_a_singular_matrix() -> None:
    with pytest.raises(ValueError, match="singular"):
        rq(np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]]))


def test_decomposed_centre_is_the_camera_position() -> None:
    K, position = pinhole(70.0), np.array([1.0, -2.0, 3.0])
    rotation = UE_TO_OPTICAL @ ue_rotation(30.0, 5.0).T
    projection = 2.5 * K @ np.c_[rotation, -rotation @ position]  # any positive scale
    K_out, rotation_out, centre = decompose_projection(projection, "Camera_Front")
    # K's zero entries come out of the RQ factorisation as a few 1e-13 of K's scale, in either sign by CPU.
    np.testing.assert_allclose(K_out, K, rtol=1e-12, atol=1e-12 * abs(K).max())
    np.testing.assert_allclose(rotation_out, rotation, atol=1e-12)
    np.testing.assert_allclose(centre, position, atol=1e-12)


def test_read_calib_checks_keys_and_shapes(tmp_path) -> None:
    path = tmp_path / "scenario_001.pkl"
    calib = nominal_calib()
    path.write_bytes(pickle.dumps(calib))
    read = read_calib(path)
    assert set(read) == set(calib) - {"ego_to_world"}
    for broken, message in [
        ({k: v for k, v in calib.items() if k != "intrinsic_Camera_BackLeft"}, "no key intrinsic_Camera_BackLeft"),
        ({**calib, "lidar_to_Camera_Back": np.eye(3)}, "lidar_to_Camera_Back is not a finite 4x4"),
        ({**calib, "lidar_to_ego": np.full((4, 4), np.nan)}, "lidar_to_ego is not a finite 4x4"),
        ({**calib, "lidar_to_ego": "identity"}, "lidar_to_ego is not a finite 4x4"),
        ([calib], "holds a list, expected a dict"),
    ]:
        path.write_bytes(pickle.dumps(broken))
        with pytest.raises(DataError, match=message) as error:
            read_calib(path)
        assert str(error.value).startswith(f"{path}: ")
