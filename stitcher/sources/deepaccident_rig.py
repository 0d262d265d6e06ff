"""DeepAccident calib dicts -> six-camera rigs, in the two conventions the build offers.

A calib ``.pkl`` holds ``lidar_to_ego`` (4x4) and, per camera ``Camera_<X>``, ``lidar_to_Camera_<X>``
(4x4) and ``intrinsic_Camera_<X>`` (3x3). CARLA/Unreal axes are x forward, y RIGHT, z up (a
left-handed frame), for the lidar, the vehicle and (in the synthetic data and third-party writers)
the cameras, whose UE -> optical axis swap is then folded into the intrinsic; real data may instead
hold a plain upper-triangular K and an optical-frame extrinsic. Both give the same 3x4 projection
``intrinsic @ lidar_to_Camera[:3]``, which is what :func:`calibrated_rig` decomposes.

- :func:`paper_rig`: what the authors feed their stitcher (docs/panorama.md, geometry paper): the lidar->camera
  rotation and translation used directly, nominal 70/110 degree FOVs.
- :func:`calibrated_rig`: true camera->ego poses in this project's ego frame (x forward, y LEFT,
  z up, metres) with OpenCV optical camera axes, as :class:`stitcher.stitching.camera.Camera` documents.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from stitcher.classes import DEEPACCIDENT_CAMERAS, NOMINAL_FOV_DEG
from stitcher.errors import CalibrationError, DataError
from stitcher.formats import safe_pickle
from stitcher.stitching.camera import Camera, Rig

UE_TO_EGO = np.diag([1.0, -1.0, 1.0])  # CARLA/UE vehicle axes (y right) -> our ego axes (y left)
_REVERSE = np.eye(3)[::-1]


def calib_keys(camera: str) -> tuple[str, str]:
    """(extrinsic key, intrinsic key) of camera ``camera`` (e.g. ``Camera_Front``) in a calib dict."""
    return f"lidar_to_{camera}", f"intrinsic_{camera}"


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays of a calib ``.pkl`` that the rigs need, float64, checked for shape and finiteness.

    Raises:
        DataError: naming the file (and the key) when it is unreadable, not a dict of arrays, or
            lacks a key.
    """
    raw = safe_pickle.load(path)
    if not isinstance(raw, Mapping):
        raise DataError(f"{path}: calib pickle holds a {type(raw).__name__}, expected a dict of arrays")
    shapes = {"lidar_to_ego": (4, 4)}
    for camera in DEEPACCIDENT_CAMERAS:
        extrinsic, intrinsic = calib_keys(camera)
        shapes[extrinsic], shapes[intrinsic] = (4, 4), (3, 3)
    calib = {}
    for key, shape in shapes.items():
        if key not in raw:
            raise DataError(f"{path}: calib has no key {key}")
        try:
            value = np.asarray(raw[key], dtype=np.float64)
        except (TypeError, ValueError):
            value = None
        if value is None or value.shape != shape or not np.isfinite(value).all():
            raise DataError(f"{path}: calib key {key} is not a finite {shape[0]}x{shape[1]} matrix")
        calib[key] = value
    return calib


def rq(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition ``matrix = upper @ orthogonal`` with a positive diagonal of ``upper``.

    ``orthogonal`` keeps the handedness of ``matrix`` (det -1 when det(matrix) < 0).
    Raises ValueError for a singular matrix.
    """
    q, r = np.linalg.qr((_REVERSE @ matrix).T)
    upper, orthogonal = _REVERSE @ r.T @ _REVERSE, _REVERSE @ q.T
    diagonal = np.diag(upper)
    if np.any(np.abs(diagonal) <= 1e-12 * np.abs(diagonal).max(initial=0.0)):
        raise ValueError("matrix is singular")
    signs = np.diag(np.sign(diagonal))
    return upper @ signs, signs @ orthogonal


def decompose_projection(projection: np.ndarray, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a 3x4 projection P ~ K [R | -R c] into (K with K[2,2] = 1, R, camera centre c).

    R maps the source frame to the optical frame (rows: image right, image down, viewing
    direction); c is in source-frame units. The sign of P is taken as is: points with a positive
    third coordinate are in front of the camera.

    Raises:
        CalibrationError: naming ``camera`` when P's left 3x3 block is singular.
    """
    left = projection[:, :3]
    try:
        K, rotation = rq(left)
    except ValueError:
        raise CalibrationError(f"camera {camera}: intrinsic @ extrinsic is singular, not a camera") from None
    centre = -np.linalg.solve(left, projection[:, 3])
    return K / K[2, 2], rotation, centre


def paper_rig(calib: Mapping[str, np.ndarray], image_sizes: Sequence[tuple[int, int]]) -> Rig:
    """The authors' stitcher inputs: rotation and translation of ``lidar_to_Camera_*`` as they are.

    The paper geometry reads the intrinsics only for Delta_i, as K[0,0], K[1,1] of the stored matrix;
    when the UE -> optical swap is folded into it (the real files) those entries are cx and 0, and
    that is what the authors' stitcher uses, so they are kept raw (``Camera.raw_focal``). The
    camera's K is the K factor of the stored matrix (its RQ decomposition; the stored matrix itself
    when it is a plain pinhole K). ``image_sizes``: (width, height) per camera, C1..C6.
    """
    cameras = []
    for index, (name, (width, height)) in enumerate(zip(DEEPACCIDENT_CAMERAS, image_sizes)):
        extrinsic_key, intrinsic_key = calib_keys(name)
        extrinsic, stored = calib[extrinsic_key], calib[intrinsic_key]
        try:
            K, _ = rq(stored)
        except ValueError:
            raise CalibrationError(f"camera {name}: {intrinsic_key} is singular") from None
        cameras.append(Camera(name, width, height, K / K[2, 2], extrinsic[:3, :3], extrinsic[:3, 3],
                              NOMINAL_FOV_DEG[index], raw_focal=(stored[0, 0], stored[1, 1])))
    return Rig(tuple(cameras))


def calibrated_rig(calib: Mapping[str, np.ndarray], image_sizes: Sequence[tuple[int, int]]) -> Rig:
    """True camera->ego poses (our ego axes, optical camera axes) from each camera's projection.

    camera->lidar is the inverse of the decomposed lidar->optical pose; composing with
    ``lidar_to_ego`` gives camera->vehicle in UE axes, and ``UE_TO_EGO`` flips y into ours. The UE
    frames are left-handed and the optical frame right-handed, so the decomposed rotation must be
    improper and the result proper; anything else is refused rather than mirrored.
    """
    lidar_to_ego = calib["lidar_to_ego"]
    if not np.allclose(lidar_to_ego[:3, :3] @ lidar_to_ego[:3, :3].T, np.eye(3), atol=1e-5) \
            or np.linalg.det(lidar_to_ego[:3, :3]) < 0:
        raise CalibrationError("lidar_to_ego: rotation is not a proper rotation")
    cameras = []
    for index, (name, (width, height)) in enumerate(zip(DEEPACCIDENT_CAMERAS, image_sizes)):
        extrinsic_key, intrinsic_key = calib_keys(name)
        K, lidar_to_optical, centre = decompose_projection(calib[intrinsic_key] @ calib[extrinsic_key][:3], name)
        rotation = UE_TO_EGO @ lidar_to_ego[:3, :3] @ lidar_to_optical.T
        if np.linalg.det(rotation) < 0:
            raise CalibrationError(f"camera {name}: {intrinsic_key} @ {extrinsic_key} projects a right-handed "
                                   "lidar frame; expected CARLA/UE axes (x forward, y right, z up)")
        translation = UE_TO_EGO @ (lidar_to_ego[:3, :3] @ centre + lidar_to_ego[:3, 3])
        cameras.append(Camera(name, width, height, K, rotation, translation, NOMINAL_FOV_DEG[index]))
    return Rig(tuple(cameras))


RIG_CONVENTIONS: dict[str, Callable[[Mapping[str, np.ndarray], Sequence[tuple[int, int]]], Rig]] = {
    "paper": paper_rig,
    "calibrated": calibrated_rig,
}
