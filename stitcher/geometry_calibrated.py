"""Calibrated stitching geometry: a virtual sphere around the rig centre seen by the real cameras.

Every panorama ray d (panorama frame, ``stitcher.panorama``) is turned to the ego frame with
``panorama_to_ego(front_yaw)``, meets a sphere of radius rho metres around the mean camera centre O
at X = O + rho d (rho = inf: the direction alone), and X is projected into each camera with its full
intrinsics K and camera->ego pose (R, t): h = K R^T (X - t). Dividing by rho keeps it finite:
h ~ K R^T d + K R^T (O - t) / rho. Overlaps are blended with feathered weights that fall smoothly
to zero towards each image border, so seams fade instead of showing as steps.
"""

from __future__ import annotations

import math

import numpy as np

from stitcher.camera import Camera, Rig
from stitcher.classes import REFERENCE_CAMERA_INDEX
from stitcher.panorama import PANO_HEIGHT, PANO_WIDTH, CameraSampling, panorama_to_ego, project_rays

DEFAULT_SPHERE_RADIUS_M = 50.0  # best of 5, 10, 20, 50 m and inf on synthetic nuScenes frames (bench)
FEATHER_FRACTION = 0.1  # feather width as a fraction of the image width (height for rows)
# The real cameras leave thin gaps (the nuScenes rig: the bottom rows between cameras, and between
# BACK and its neighbours at finite radii). Rays up to this fraction of the image size beyond the
# border sample the border pixel with a weight so small that it only counts where no camera sees.
EXTEND_FRACTION = 0.1
FILL_WEIGHT = 1e-7


def front_yaw(rig: Rig) -> float:
    """Yaw in radians (ego frame) of the reference camera's optical axis: the panorama's forward."""
    axis = rig[REFERENCE_CAMERA_INDEX].rotation[:, 2]
    return math.atan2(axis[1], axis[0])


def feather(distance: np.ndarray, width: float) -> np.ndarray:
    """Smooth ramp in (0, 1]: smoothstep of the distance (pixels) to the border over ``width`` pixels.

    Offset by one pixel so that a sample exactly on the border still counts (weight > 0): a pixel
    only one camera sees near its edge must not turn black. Negative distance gives 0.
    """
    t = np.clip((distance + 1.0) / (width + 1.0), 0.0, 1.0)
    return np.where(distance >= 0, t * t * (3.0 - 2.0 * t), 0.0).astype(np.float32)


def pixel_rays(camera: Camera) -> np.ndarray:
    """(H, W, 3) unit ego-frame rays through the camera's pixel centres: the inverse projection."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    pixels = np.stack([u, v, np.ones_like(u)], axis=-1)
    rays = pixels @ (camera.rotation @ np.linalg.inv(camera.intrinsics)).T
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def projection(rig: Rig, index: int, sphere_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(matrix, offset) with h = matrix @ d + offset ~ homogeneous pixel of camera ``index``.

    d is a unit panorama-frame ray; h is K R^T (O + rho d_ego - t) divided by rho (positive, so the
    pixel and the in-front test h2 > 0 are unchanged); rho = inf leaves the pure rotation. rho > 0 is
    checked where the choice is made (``stitcher.geometry.CalibratedGeometry``).
    """
    cam = rig[index]
    to_camera = cam.intrinsics @ cam.rotation.T
    matrix = to_camera @ panorama_to_ego(front_yaw(rig))
    offset = to_camera @ (rig.mean_translation - cam.translation) / sphere_radius_m
    return matrix, offset


def camera_sampling(
    rig: Rig, index: int, pano_size: tuple[int, int] = (PANO_HEIGHT, PANO_WIDTH),
    sphere_radius_m: float = DEFAULT_SPHERE_RADIUS_M, columns: np.ndarray | None = None,
) -> CameraSampling:
    """Sampling positions and feathered weights of camera ``index`` for a (H, W) panorama.

    ``columns`` selects the panorama columns computed (default all).
    The weight is the feather where all four bilinear taps lie on the image ([0, W-1] x [0, H-1])
    and the sphere point is in front of the camera; ``FILL_WEIGHT`` on the border pixel for rays up
    to ``EXTEND_FRACTION`` of the image beyond it (gap filling); 0 elsewhere.
    """
    cam = rig[index]
    x, y, z = project_rays(*projection(rig, index, sphere_radius_m), *pano_size, columns)
    right, bottom = cam.width - 1.0, cam.height - 1.0
    weight = (feather(np.minimum(x, right - x), FEATHER_FRACTION * cam.width)
              * feather(np.minimum(y, bottom - y), FEATHER_FRACTION * cam.height))
    reach_x, reach_y = EXTEND_FRACTION * cam.width, EXTEND_FRACTION * cam.height
    near = ((weight == 0) & (x >= -reach_x) & (x <= right + reach_x)
            & (y >= -reach_y) & (y <= bottom + reach_y))
    weight[near] = FILL_WEIGHT
    np.clip(x, 0.0, right, out=x)
    np.clip(y, 0.0, bottom, out=y)
    weight[z <= 0] = 0.0
    return CameraSampling(x, y, weight, (0, 0, cam.width - 1, cam.height - 1))
