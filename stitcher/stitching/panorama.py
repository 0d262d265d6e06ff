"""The panorama coordinate frame shared by every geometry (docs/panorama.md).

The panorama frame is right-handed with x to the right, y forward and z up; its forward axis is
the yaw of CAM_FRONT's optical axis, projected on the ego frame's horizontal plane. Column k of a
``PANO_WIDTH``-wide panorama looks at azimuth theta(k) (0 = forward, increasing to the right) and
row r at elevation phi(r) (0 = horizontal, positive up). The authors build a 900-row canvas over
+-25 degrees and keep rows 150..749, so the 600 rows span about 33.3 degrees.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

PANO_HEIGHT = 600
PANO_WIDTH = 9600
CANVAS_HEIGHT = 900
CANVAS_ROW_OFFSET = 150
CANVAS_VERTICAL_FOV_DEG = 50.0


def column_azimuth(columns: np.ndarray | float, width: int = PANO_WIDTH) -> np.ndarray:
    """Azimuth in radians of 0-based panorama columns (0 = forward, positive to the right)."""
    return (np.asarray(columns, dtype=np.float64) - width / 2 - 0.5) / width * 2.0 * np.pi


def row_elevation(rows: np.ndarray | float, height: int = PANO_HEIGHT) -> np.ndarray:
    """Elevation in radians of 0-based panorama rows (0 = horizontal, positive up).

    ``height`` other than 600 scales the same 33.3 degree band (used for small test panoramas).
    """
    scale = PANO_HEIGHT / height
    canvas_row = (np.asarray(rows, dtype=np.float64) + 0.5) * scale - 0.5 + CANVAS_ROW_OFFSET
    return -np.deg2rad((canvas_row - CANVAS_HEIGHT / 2 - 0.5) / CANVAS_HEIGHT * CANVAS_VERTICAL_FOV_DEG)


def ray_directions(height: int = PANO_HEIGHT, width: int = PANO_WIDTH) -> np.ndarray:
    """Unit viewing rays of every panorama pixel, (height, width, 3) float64, panorama frame."""
    theta = column_azimuth(np.arange(width), width)[None, :]
    phi = row_elevation(np.arange(height), height)[:, None]
    cos_phi = np.cos(phi)
    return np.stack(
        np.broadcast_arrays(cos_phi * np.sin(theta), cos_phi * np.cos(theta), np.sin(phi)), axis=-1
    )


def panorama_to_ego(front_yaw: float) -> np.ndarray:
    """3x3 rotation taking panorama-frame vectors to the ego frame (x forward, y left, z up).

    ``front_yaw`` is the yaw in radians of CAM_FRONT's optical axis in the ego frame.
    """
    c, s = np.cos(front_yaw), np.sin(front_yaw)
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    # panorama (right, forward, up) -> ego (forward, left, up) before the yaw.
    axes = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return yaw @ axes


class CameraSampling(NamedTuple):
    """Where one camera is sampled for every pixel of a panorama: a geometry's answer for one camera.

    ``x``, ``y``: (H, W) float32 source pixel coordinates in the camera image (0-based, integers at
    pixel centres, OpenCV convention); ``weight``: (H, W) float32 blend weight, 0 where the camera
    does not contribute. ``box`` = (x_lo, y_lo, x_hi, y_hi): the source pixels a bilinear tap may
    read; a tap outside it reads -1, and a sample whose blue channel then interpolates below 0 is
    dropped (the authors' border rule, docs/panorama.md; a geometry whose weights vanish
    before the box edge never triggers it).
    """

    x: np.ndarray
    y: np.ndarray
    weight: np.ndarray
    box: tuple[int, int, int, int]


def homogeneous_rays(
    matrix: np.ndarray, offset: np.ndarray, height: int = PANO_HEIGHT, width: int = PANO_WIDTH,
    columns: np.ndarray | None = None,
) -> list[np.ndarray]:
    """``h = matrix @ d + offset`` for the rays d of a panorama's pixels: three (height, len(columns)) float32.

    ``columns`` (0-based indices, default all) selects the panorama columns evaluated. Computed from the
    separable form d = (cos phi sin theta, cos phi cos theta, sin phi), so no (height, width, 3) ray array
    is ever materialised.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    offset = np.asarray(offset, dtype=np.float64)
    theta = column_azimuth(np.arange(width) if columns is None else columns, width)
    phi = row_elevation(np.arange(height), height)
    cos_phi = np.cos(phi).astype(np.float32)[:, None]
    sin_theta, cos_theta = np.sin(theta), np.cos(theta)
    h = []
    for row, shift in zip(matrix, offset):
        along = (row[0] * sin_theta + row[1] * cos_theta).astype(np.float32)[None, :]
        vertical = (row[2] * np.sin(phi) + shift).astype(np.float32)[:, None]
        h.append(cos_phi * along + vertical)
    return h


def project_rays(
    matrix: np.ndarray, offset: np.ndarray, height: int = PANO_HEIGHT, width: int = PANO_WIDTH,
    columns: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply ``h = matrix @ d + offset`` to the rays d of a panorama's pixels and dehomogenise.

    Every pinhole geometry here maps a ray to a camera pixel this way (possibly of a point on a sphere
    around the rig centre); see :func:`homogeneous_rays`. Returns (x, y, z) as (height, len(columns))
    float32 with x = h0 / h2, y = h1 / h2 and z = h2; where z <= 0 the ray points behind the image
    plane and x, y are 0.
    """
    h = homogeneous_rays(matrix, offset, height, width, columns)
    z = h[2]
    ahead = z > 0
    safe_z = np.where(ahead, z, np.float32(1))
    x = np.where(ahead, h[0] / safe_z, np.float32(0))
    y = np.where(ahead, h[1] / safe_z, np.float32(0))
    return x, y, z
