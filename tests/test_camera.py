"""Camera and rig model: validation, nuScenes construction, fingerprints, scaling."""

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from stitcher.camera import Camera, Rig
from stitcher.classes import NUSCENES_CAMERAS
from stitcher.errors import CalibrationError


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


def test_rig_needs_six_cameras():
    with pytest.raises(CalibrationError, match="6 cameras"):
        Rig((_camera(),) * 5)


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
