"""Calibrated stitching geometry: a virtual sphere around the rig centre seen by the real cameras.

Every panorama ray d (panorama frame, ``stitcher.stitching.panorama``) is turned to the ego frame with
``panorama_to_ego(front_yaw)``, meets a sphere of radius rho metres around the mean camera centre O
at X = O + rho d (rho = inf: the direction alone), and X is projected into each camera with its
camera->ego pose (R, t) and its lens (``stitcher.stitching.lens``): for a pinhole h = K R^T (X - t), divided by
rho to stay finite, h ~ K R^T d + K R^T (O - t) / rho; for a distorted lens the camera-frame point
R^T (X - t) / rho goes through the lens model. A camera contributes only where it sees the pixel
(honest coverage); overlaps are blended with feathered weights that fall smoothly to zero towards
each image border, so seams fade instead of showing as steps.
"""

from __future__ import annotations

import math

import numpy as np

from stitcher.stitching import lens
from stitcher.stitching.camera import Camera, Rig
from stitcher.stitching.panorama import (PANO_HEIGHT, PANO_WIDTH, CameraSampling, homogeneous_rays, panorama_to_ego,
                                         project_rays)

DEFAULT_SPHERE_RADIUS_M = 50.0  # best of 5, 10, 20, 50 m and inf on synthetic nuScenes frames (bench)
FEATHER_FRACTION = 0.1  # feather width as a fraction of the image width (height for rows)


def front_yaw(rig: Rig) -> float:
    """Yaw in radians (ego frame) of the front camera's optical axis: the panorama's forward."""
    axis = rig[rig.front].rotation[:, 2]
    return math.atan2(axis[1], axis[0])


def feather(distance: np.ndarray, width: float) -> np.ndarray:
    """Smooth ramp in (0, 1]: smoothstep of the distance (pixels) to the border over ``width`` pixels.

    Offset by one pixel so that a sample exactly on the border still counts (weight > 0): a pixel
    only one camera sees near its edge must not turn black. Negative distance gives 0.
    """
    t = np.clip((distance + 1.0) / (width + 1.0), 0.0, 1.0)
    return np.where(distance >= 0, t * t * (3.0 - 2.0 * t), 0.0).astype(np.float32)


def pixel_rays(camera: Camera) -> np.ndarray:
    """(H, W, 3) unit ego-frame directions through the camera's pixel centres: the inverse projection."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    return lens.unproject(camera.model, camera.distortion, camera.intrinsics, u, v) @ camera.rotation.T


def camera_frame(rig: Rig, index: int, sphere_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(matrix, offset) with p = matrix @ d + offset the sphere point of panorama ray d in camera ``index``'s
    frame, divided by rho: R^T (O + rho d_ego - t) / rho (rho = inf leaves the pure rotation).

    rho > 0 is checked where the choice is made (``stitcher.stitching.geometry.CalibratedGeometry``), so dividing
    keeps every direction, and so every lens's view of it.
    """
    cam = rig[index]
    matrix = cam.rotation.T @ panorama_to_ego(front_yaw(rig))
    offset = cam.rotation.T @ (rig.mean_translation - cam.translation) / sphere_radius_m
    return matrix, offset


def projection(rig: Rig, index: int, sphere_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(matrix, offset) with h = matrix @ d + offset ~ homogeneous pixel of pinhole camera ``index``:
    :func:`camera_frame` through K (the pixel and the in-front test h2 > 0 are those of K R^T (X - t))."""
    matrix, offset = camera_frame(rig, index, sphere_radius_m)
    intrinsics = rig[index].intrinsics
    return intrinsics @ matrix, intrinsics @ offset


def camera_sampling(
    rig: Rig, index: int, pano_size: tuple[int, int] = (PANO_HEIGHT, PANO_WIDTH),
    sphere_radius_m: float = DEFAULT_SPHERE_RADIUS_M, columns: np.ndarray | None = None,
) -> CameraSampling:
    """Sampling positions and feathered weights of camera ``index`` for a (H, W) panorama.

    ``columns`` selects the panorama columns computed (default all).
    Honest coverage: the weight is the feather only where the camera sees the pixel, that is where
    the sphere point is in front of the camera and the sample lies on the image, [0, W-1] x [0, H-1]
    (so all four bilinear taps do); 0 elsewhere, and a pixel no camera sees stays black. "In front"
    is the lens's own: z > 0 for pinhole and radtan, within the fold for a fisheye (which may see
    behind its image plane). The lens model only changes the sampling positions here; the table
    stitches as a pinhole one does.
    """
    cam = rig[index]
    if cam.model == "pinhole":
        x, y, z = project_rays(*projection(rig, index, sphere_radius_m), *pano_size, columns)
        seen = z > 0
    else:
        point = homogeneous_rays(*camera_frame(rig, index, sphere_radius_m), *pano_size, columns)
        u, v, seen = lens.project(cam.model, cam.distortion, cam.intrinsics, *point)
        x, y = u.astype(np.float32), v.astype(np.float32)
    right, bottom = cam.width - 1.0, cam.height - 1.0
    weight = (feather(np.minimum(x, right - x), FEATHER_FRACTION * cam.width)
              * feather(np.minimum(y, bottom - y), FEATHER_FRACTION * cam.height))
    weight[~seen] = 0.0
    return CameraSampling(x, y, weight, (0, 0, cam.width - 1, cam.height - 1))
