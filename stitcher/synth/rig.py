"""The real nuScenes sensor rig (log n015-2018-07-24-11-22-45+0800, its calibrated_sensor records).

The only place these numbers live. Cameras are camera->ego (OpenCV optical axes: x right, y down,
z forward; ego axes: x forward, y left, z up; metres), quaternions are [w, x, y, z] and the
intrinsics refer to the native 1600x900 images. The synthetic dataset writes them, scaled to the
chosen image size and optionally perturbed per log, into its ``calibrated_sensor`` table.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pyquaternion import Quaternion

from stitcher.classes import NUSCENES_CAMERAS
from stitcher.stitching.camera import Rig

NATIVE_IMAGE_SIZE = (1600, 900)
LIDAR_CHANNEL = "LIDAR_TOP"

# channel: (translation m, rotation [w, x, y, z], focal px, cx px, cy px) at 1600x900.
_CAMERAS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float, float], float, float, float]] = {
    "CAM_FRONT": (
        (1.70079118954, 0.0159456324149, 1.51095763913),
        (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755),
        1266.417203046554, 816.2670197447984, 491.50706579294757),
    "CAM_FRONT_RIGHT": (
        (1.5508477543, -0.493404796419, 1.49574800619),
        (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485),
        1260.8474446004698, 807.968244525554, 495.3344268742088),
    "CAM_BACK_RIGHT": (
        (1.0148780988, -0.480568219723, 1.56239545128),
        (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798),
        1259.5137405846733, 807.2529053838625, 501.19579884916527),
    "CAM_BACK": (
        (0.0283260309358, 0.00345136761476, 1.57910346144),
        (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578),
        809.2209905677063, 829.2196003259838, 481.77842384512485),
    "CAM_BACK_LEFT": (
        (1.03569100218, 0.484795032713, 1.59097014818),
        (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753),
        1256.7414812095406, 792.1125740759628, 492.7757465151356),
    "CAM_FRONT_LEFT": (
        (1.52387798135, 0.494631336551, 1.50932822144),
        (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068),
        1272.5979470598488, 826.6154927353808, 479.75165386361925),
}
_LIDAR = ((0.943713, 0.0, 1.84023), (0.7077955119163518, -0.006492242056004365, 0.010646214713995808,
                                      -0.7063073142877817))


def calibrated_sensor_records(image_size: tuple[int, int] = NATIVE_IMAGE_SIZE) -> dict[str, dict[str, Any]]:
    """``calibrated_sensor``-style records keyed by channel (6 cameras + LIDAR_TOP), without tokens.

    Camera intrinsics are scaled to ``image_size`` (width, height) as ``Camera.scaled`` does.
    """
    rig = nuscenes_rig(image_size)
    records = {
        cam.name: {"translation": cam.translation.tolist(), "rotation": list(_CAMERAS[cam.name][1]),
                   "camera_intrinsic": cam.intrinsics.tolist()}
        for cam in rig
    }
    records[LIDAR_CHANNEL] = {"translation": list(_LIDAR[0]), "rotation": list(_LIDAR[1]), "camera_intrinsic": []}
    return records


def nuscenes_rig(image_size: tuple[int, int] = NATIVE_IMAGE_SIZE) -> Rig:
    """The real six-camera rig (C1..C6 order) with intrinsics scaled to ``image_size`` (width, height)."""
    native = {
        channel: {"translation": t, "rotation": q, "camera_intrinsic": [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]}
        for channel, (t, q, f, cx, cy) in _CAMERAS.items()
    }
    rig = Rig.from_nuscenes(native, NATIVE_IMAGE_SIZE, NUSCENES_CAMERAS)
    if tuple(image_size) == NATIVE_IMAGE_SIZE:
        return rig
    return Rig(tuple(cam.scaled(*image_size) for cam in rig))


def perturbed_records(records: dict[str, dict[str, Any]], rng: np.random.Generator,
                      max_angle_deg: float = 0.3, max_shift_m: float = 0.01) -> dict[str, dict[str, Any]]:
    """A copy of ``records`` with every sensor rotated and shifted by a small random amount.

    Used so that different synthetic logs carry different rigs, as real logs do.
    """
    out = {}
    for channel, record in records.items():
        axis = rng.normal(size=3)
        nudge = Quaternion(axis=axis / np.linalg.norm(axis), degrees=float(rng.uniform(0, max_angle_deg)))
        rotation = (nudge * Quaternion(record["rotation"])).normalised
        translation = np.asarray(record["translation"]) + rng.uniform(-max_shift_m, max_shift_m, size=3)
        out[channel] = {**record, "translation": translation.tolist(), "rotation": list(rotation.elements)}
    return out
