"""The paper's stitching geometry exactly as the authors' code computes it (docs/panorama.md).

Each camera's image plane is tangent to a sphere of radius R_i = r_i + Delta_i (pixels) at the
tangent point M_i given by the camera's yaw/pitch offset to the reference camera C4. A panorama ray
d meets that plane at N = (R_i^2 / (M_i . d)) d, and its offset from M_i along u_i and v_i is the
source pixel offset. That is a pinhole projection with focal length R_i along M_i, which is how it
is evaluated here. The authors' quirks are kept on purpose: nominal 70/110 degree FOVs instead of
the intrinsics, the 5.5 mm focal length in Delta_i, a principal point at W/2 + 1.5 (their crop
offset), column 0 and row 0 never sampled, and a roll of roll_i *degrees* where roll_i is in radians
(their ``cv2.getRotationMatrix2D`` call), folded into the sampling positions instead of a second
resampling pass.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from stitcher.classes import REFERENCE_CAMERA_INDEX
from stitcher.stitching.camera import Rig
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH, CameraSampling, project_rays

FOCAL_LENGTH_MM = 5.5  # the paper's eq. 2 converts Delta_i with this assumed focal length


def is_dataset_rig(rig: Rig) -> bool:
    """Whether the model is defined for ``rig``: six pinhole cameras with nominal FOVs, C4 in front."""
    return (len(rig) == 6 and rig.front == REFERENCE_CAMERA_INDEX
            and all(cam.model == "pinhole" and cam.nominal_fov_deg is not None for cam in rig))


def euler_offsets(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(yaw, pitch, roll) offsets of each camera to the reference camera, radians, shape (6,) each.

    scipy's extrinsic 'xyz' Euler angles (a, b, c) of each camera->ego rotation give
    yaw = wrap(c_ref - c), pitch = -(b_ref - b), roll = -(a_ref - a); yaw is wrapped to (-pi, pi],
    positive to the right (the panorama's azimuth direction).
    """
    angles = Rotation.from_matrix(np.stack([cam.rotation for cam in rig])).as_euler("xyz")
    a, b, c = angles.T
    ref = REFERENCE_CAMERA_INDEX
    yaw = np.pi - np.mod(np.pi - (c[ref] - c), 2.0 * np.pi)
    return yaw, -(b[ref] - b), -(a[ref] - a)


def sphere_radii(rig: Rig) -> np.ndarray:
    """R_i = r_i + Delta_i in pixels, shape (6,) (paper eqs. 2-3).

    r_i = (W/2) / tan(nominal FOV / 2); Delta_i converts the camera's horizontal offset from the mean
    camera centre (metres, ego x and y) to pixels with K[0,0], K[1,1] of the intrinsic matrix as
    stored (``Camera.stored_focal``: fx, fy for a plain K; cx and 0 for DeepAccident's folded one)
    and the 5.5 "mm" focal length.
    """
    centre = rig.mean_translation
    radii = []
    for cam in rig:
        r = (cam.width / 2.0) / np.tan(np.deg2rad(cam.nominal_fov_deg) / 2.0)
        dx, dy = cam.translation[:2] - centre[:2]
        k00, k11 = cam.stored_focal
        radii.append(r + np.hypot(k00 * dx / FOCAL_LENGTH_MM, k11 * dy / FOCAL_LENGTH_MM))
    return np.asarray(radii)


def projection(rig: Rig, index: int) -> np.ndarray:
    """3x3 matrix taking a panorama ray to homogeneous source pixel coordinates of camera ``index``.

    Rows of the plane basis: u = (cos y, -sin y, 0), v = M x u / |M x u| (image down) and the unit
    tangent direction m; the principal point is where the authors' crop makes them sample,
    (W/2 + 1.5, H/2 + 1.5) in 0-based source pixels; then their accidental roll rotation.
    """
    yaw, pitch, roll = (angle[index] for angle in euler_offsets(rig))
    radius = sphere_radii(rig)[index]
    cam = rig[index]
    cy_, sy_, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    basis = np.array([
        [cy_, -sy_, 0.0],
        [sp * sy_, sp * cy_, -cp],
        [cp * sy_, cp * cy_, sp],
    ])
    intrinsics = np.array([
        [radius, 0.0, cam.width / 2.0 + 1.5],
        [0.0, radius, cam.height / 2.0 + 1.5],
        [0.0, 0.0, 1.0],
    ])
    return _roll_pass(cam.width, cam.height, roll) @ intrinsics @ basis


def _roll_pass(width: int, height: int, roll_rad: float) -> np.ndarray:
    """Source-pixel map of the authors' roll pass, 3x3 homogeneous.

    They rotate the image cropped at (1, 1) about the crop centre with
    ``cv2.getRotationMatrix2D(centre, roll, 1)``, whose angle is in degrees although roll is in
    radians; remapping the rotated crop at q samples the crop at the inverse rotation of q.
    """
    angle = np.deg2rad(roll_rad)  # the radian value read as degrees, as their call does
    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])  # crop is (W-1) x (H-1)
    c, s = np.cos(angle), np.sin(angle)
    forward = np.array([[c, s], [-s, c]])  # cv2.getRotationMatrix2D's linear part
    inverse = forward.T
    to_source = np.eye(3)
    to_source[:2, :2] = inverse
    # crop coords of the source pixel = inverse @ (q - centre) + centre; source = crop + 1.
    to_source[:2, 2] = centre - inverse @ centre + 1.0
    from_source = np.eye(3)
    from_source[:2, 2] = -1.0  # q was expressed in source pixels (+1 crop offset)
    return to_source @ from_source


def camera_sampling(rig: Rig, index: int, pano_size: tuple[int, int] = (PANO_HEIGHT, PANO_WIDTH),
                    columns: np.ndarray | None = None) -> CameraSampling:
    """Sampling positions and weights of camera ``index`` for a ``pano_size`` = (H, W) panorama.

    ``columns`` selects the panorama columns computed (default all).
    Weight 1 wherever the ray hits the front of the tangent plane (the authors' s > 0); whether the
    sample lies on the image is decided by the border rule against ``box`` = [1, W-1] x [1, H-1]
    (their crop starts at column and row 1 and is the full image otherwise, since the projected
    hemisphere always overfills it).
    """
    cam = rig[index]
    x, y, z = project_rays(projection(rig, index), np.zeros(3), *pano_size, columns)
    weight = (z > 0).astype(np.float32)
    return CameraSampling(x, y, weight, (1, 1, cam.width - 1, cam.height - 1))
