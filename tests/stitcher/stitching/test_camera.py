"""Camera and rig model: validation, nuScenes construction, fingerprints, scaling."""

import json

import numpy as np
import pytest
from hypothesis import given, strategies as st

from stitcher.classes import NUSCENES_CAMERAS
from stitcher.errors import CalibrationError
from stitcher.stitching.camera import Camera, Rig, RigPool


def _records(root):
    tables = root / "v1.0-mini"
    sensors = {s["token"]: s["channel"] for s in json.loads((tables / "sensor.json").read_text())}
    return {
        sensors[r["sensor_token"]]: r
        for r in json.loads((tables / "calibrated_sensor.json").read_text())
        if sensors[r["sensor_token"]].startswith("CAM_")
    }


def _camera(**changes):
    fields = dict(name="CAM_X", width=160, height=90, intrinsics=np.array([[100, 0, 80], [0, 100, 45], [0, 0, 1.0]]),
                  rotation=np.eye(3), translation=np.zeros(3), nominal_fov_deg=70.0)
    fields.update(changes)
    return Camera(**fields)


def test_real_rig_from_nuscenes_records(scene_0061):
    rig = Rig.from_nuscenes(_records(scene_0061), (1600, 900))
    assert rig.names == NUSCENES_CAMERAS
    front = rig[3]
    # CAM_FRONT looks along ego +x: its optical axis (rotation column 2) points forward.
    assert front.rotation[:, 2] @ [1, 0, 0] > 0.99
    assert rig[0].rotation[:, 2] @ [-1, 0, 0] > 0.99  # CAM_BACK looks backwards
    assert [c.nominal_fov_deg for c in rig] == [110, 70, 70, 70, 70, 70]
    assert np.isclose(front.fx, 1266.417203046554)
    assert 0.5 < rig.mean_translation[0] < 1.5


def test_fingerprint_is_stable_and_sensitive(scene_0061):
    records = _records(scene_0061)
    a = Rig.from_nuscenes(records, (1600, 900))
    b = Rig.from_nuscenes(records, (1600, 900))
    assert a.fingerprint() == b.fingerprint()
    moved = dict(records, CAM_FRONT=dict(records["CAM_FRONT"], translation=[1.7008, 0.0159, 1.511]))
    assert Rig.from_nuscenes(moved, (1600, 900)).fingerprint() != a.fingerprint()
    assert Rig.from_nuscenes(records, (800, 450)).fingerprint() != a.fingerprint()


def test_missing_camera_is_named(scene_0061):
    records = _records(scene_0061)
    del records["CAM_BACK_LEFT"]
    with pytest.raises(CalibrationError, match="CAM_BACK_LEFT"):
        Rig.from_nuscenes(records, (1600, 900))


@pytest.mark.parametrize("changes, message", [
    (dict(intrinsics=np.array([[0, 0, 80], [0, 100, 45], [0, 0, 1.0]])), "focal length"),
    (dict(intrinsics=np.full((3, 3), np.nan)), "NaN"),
    (dict(rotation=np.diag([1.0, 2.0, 1.0])), "orthonormal"),
    (dict(width=0), "image size"),
    (dict(translation=[0.0, np.inf, 0.0]), "NaN or infinite"),
])


def test_degenerate_calibration_names_the_camera(changes, message):
    with pytest.raises(CalibrationError, match=f"camera CAM_X: .*{message}"):
        _camera(**changes)


def _named(count: int) -> tuple[Camera, ...]:
    return tuple(_camera(name=f"CAM_{i}") for i in range(count))


@pytest.mark.parametrize("count", [1, 13])
def test_a_rig_has_2_to_12_cameras(count):
    with pytest.raises(CalibrationError, match="2 to 12 cameras"):
        Rig(_named(count), front=0)


def test_a_rig_other_than_six_names_its_front_camera_and_six_default_to_c4():
    with pytest.raises(CalibrationError, match="5 cameras needs a front camera"):
        Rig(_named(5))
    with pytest.raises(CalibrationError, match="front camera index 5"):
        Rig(_named(5), front=5)
    assert Rig(_named(6)).front == 3 and Rig(_named(7), front=6).front == 6


@pytest.mark.parametrize("changes, message", [
    (dict(model="kannala"), "model 'kannala' is unknown"),
    (dict(model="radtan", distortion=(0.1, 0.2, 0.0)), "3 coefficients, the radtan model takes 4 or 5 or 8"),
    (dict(model="fisheye", distortion=(0.1,) * 5), "5 coefficients, the fisheye model takes 4"),
    (dict(distortion=(0.1,)), "the pinhole model takes 0"),
])
def test_a_bad_lens_names_the_camera(changes, message):
    with pytest.raises(CalibrationError, match=f"camera CAM_X: .*{message}"):
        _camera(**changes)


def test_the_lens_and_the_front_camera_enter_the_fingerprint_only_when_not_the_default():
    six = Rig(_named(6))
    assert Rig(_named(6), front=3).fingerprint() == six.fingerprint()
    assert Rig(_named(6), front=2).fingerprint() != six.fingerprint()
    fisheye = list(_named(6))
    fisheye[0] = _camera(name="CAM_0", model="fisheye", distortion=(0.0,) * 4)
    assert Rig(tuple(fisheye)).fingerprint() != six.fingerprint()
    assert not Rig(tuple(fisheye)).matches(six)


@given(st.integers(8, 4000), st.integers(8, 4000))
def test_scaling_keeps_the_viewing_ray_of_every_pixel_edge(width, height):
    cam = _camera()
    scaled = cam.scaled(width, height)
    # The image corners (pixel edges at -0.5 and size - 0.5) map to the same rays.
    for u, v in [(-0.5, -0.5), (cam.width - 0.5, cam.height - 0.5)]:
        ray = np.linalg.solve(cam.intrinsics, [u, v, 1.0])
        su = (u + 0.5) * width / cam.width - 0.5
        sv = (v + 0.5) * height / cam.height - 0.5
        np.testing.assert_allclose(np.linalg.solve(scaled.intrinsics, [su, sv, 1.0]), ray, rtol=1e-9, atol=1e-12)


# ---- one rig up to calibration noise -------------------------------------------------------------------


def _rotation(axis, angle: float) -> np.ndarray:
    """Rodrigues: the rotation by ``angle`` radians about ``axis``."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def _rig(shift=np.zeros(3), turn=np.eye(3), k_scale: float = 1.0, camera: int = 3) -> Rig:
    """Six cameras yawed 60 degrees apart, half a metre out; camera ``camera`` moved by ``shift``, ``turn``."""
    cameras = []
    for i in range(6):
        rotation = _rotation([0, 0, 1], np.pi / 3 * i) @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.0]])
        translation = 0.5 * np.array([np.cos(np.pi / 3 * i), np.sin(np.pi / 3 * i), 3.0])
        intrinsics = np.array([[1142.5, 0, 800], [0, 1142.5, 450], [0, 0, 1.0]])
        if i == camera:
            rotation, translation, intrinsics = turn @ rotation, translation + shift, intrinsics * [[k_scale], [k_scale], [1]]
        cameras.append(_camera(name=f"C{i}", width=1600, height=900, intrinsics=intrinsics, rotation=rotation,
                               translation=translation))
    return Rig(tuple(cameras))


_unit = st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@given(direction=_unit, axis=_unit, metres=st.floats(0, 0.9e-4), radians=st.floats(0, 0.9e-5),
       k_scale=st.floats(1 - 0.8e-5, 1 + 0.8e-5), camera=st.integers(0, 5))
def test_rigs_within_tolerance_are_one_rig(direction, axis, metres, radians, k_scale, camera):
    shift = metres * np.asarray(direction) / np.linalg.norm(direction)
    jittered = _rig(shift, _rotation(axis, radians), k_scale, camera)
    assert jittered.matches(_rig()) and _rig().matches(jittered)


@given(direction=_unit, axis=_unit, camera=st.integers(0, 5),
       change=st.sampled_from(["position", "rotation", "intrinsics"]))
def test_rigs_beyond_tolerance_are_different_rigs(direction, axis, camera, change):
    other = {"position": lambda: _rig(shift=1.5e-4 * np.asarray(direction) / np.linalg.norm(direction), camera=camera),
             "rotation": lambda: _rig(turn=_rotation(axis, 1.5e-5), camera=camera),
             "intrinsics": lambda: _rig(k_scale=1 + 3e-5, camera=camera)}[change]()
    assert not other.matches(_rig()) and not _rig().matches(other)


def test_negative_zero_and_values_straddling_a_grid_line_are_one_rig():
    signed = _camera(translation=np.array([-0.0, 0.0, 0.0])), _camera(translation=np.array([0.0, -0.0, 0.0]))
    assert Rig((signed[0],) * 6).fingerprint() != Rig((signed[1],) * 6).fingerprint()  # different bytes
    assert signed[0].matches(signed[1])
    # 0.00049999 and 0.00050001 m round to different 1e-3 m cells but are 2e-8 m apart.
    assert _camera(translation=np.array([4.9999e-4, 0, 0])).matches(_camera(translation=np.array([5.0001e-4, 0, 0])))
    assert not _camera(name="CAM_Y").matches(_camera()) and not _camera(width=161).matches(_camera())


def test_rig_pool_keeps_the_first_rig_of_each_group():
    pool = RigPool()
    first = _rig()
    assert pool.get(first) is first
    assert pool.get(_rig(shift=np.array([3e-5, 0, 0]))) is first
    moved = _rig(shift=np.array([0.01, 0, 0]))
    assert pool.get(moved) is moved and pool.get(_rig(shift=np.array([0.01, 2e-5, 0]))) is moved
    assert pool.get(_rig(shift=np.array([-2e-5, 0, 0]))) is first and len(pool) == 2
    assert not Rig(first.cameras, convention="paper").matches(Rig(first.cameras, convention="calibrated"))
