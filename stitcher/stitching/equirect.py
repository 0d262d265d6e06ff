"""A user's 360-degree photo as a panorama of our frame: the equirectangular band our panoramas span.

A consumer 360-degree camera writes an equirectangular image: W = 2 H pixels, column c at longitude
``(c + 0.5) / W * 360 - 180`` degrees (0 = the image centre, increasing to the right) and row y at
latitude ``90 - (y + 0.5) / H * 180`` degrees. Our panoramas (docs/panorama.md, ``stitcher.stitching.panorama``)
cover every azimuth but only the elevations of the authors' canvas rows 150..749, about +16.7 to -16.7
degrees. :func:`equirect_to_panorama` samples the photo at exactly the rays of our panorama's pixels:
column k at longitude ``column_azimuth(k) + yaw``, row r at latitude ``row_elevation(r)``, bilinear,
wrapping around at +-180 degrees. Pure OpenCV remap; no camera model is involved, so the photo's own
horizon must be level (as a 360-degree camera's gravity-aligned export is).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from stitcher.errors import OneBevError
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH, column_azimuth, row_elevation

ASPECT_TOLERANCE = 0.01  # relative deviation from 2:1 accepted


def check_equirect_shape(height: int, width: int) -> None:
    """Raise OneBevError unless ``width / height`` is 2 within ``ASPECT_TOLERANCE``."""
    ratio = width / height if height else math.inf
    if not abs(ratio / 2 - 1) <= ASPECT_TOLERANCE:
        raise OneBevError(f"{width}x{height} is not a 2:1 equirectangular image "
                          f"(width/height {ratio:.3f}, need 2 within {ASPECT_TOLERANCE:.0%})")


def equirect_maps(source_size: tuple[int, int], yaw_deg: float = 0.0, height: int = PANO_HEIGHT,
                  width: int = PANO_WIDTH) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps from a panorama of (height, width) pixels into an equirectangular image.

    Args:
        source_size: the equirectangular image's (height, width) in pixels.
        yaw_deg: the photo longitude that becomes the panorama's forward direction (positive = right).
        height, width: the panorama's size; other than 600 x 9600 it spans the same band (as
            ``row_elevation`` and ``column_azimuth`` scale).

    Returns:
        (map_x, map_y): float32 source coordinates (0-based, pixel centres at integers) of every
        panorama pixel, (height, width) and (height, 1) broadcast to (height, width).
    """
    src_h, src_w = source_size
    longitude = column_azimuth(np.arange(width), width) + math.radians(yaw_deg)
    latitude = row_elevation(np.arange(height), height)
    x = np.mod(longitude / (2 * math.pi) + 0.5, 1.0) * src_w - 0.5
    y = (0.5 - latitude / math.pi) * src_h - 0.5
    map_x = np.broadcast_to(x.astype(np.float32)[None, :], (height, width))
    map_y = np.broadcast_to(y.astype(np.float32)[:, None], (height, width))
    return np.ascontiguousarray(map_x), np.ascontiguousarray(map_y)


def equirect_to_panorama(image: np.ndarray, yaw_deg: float = 0.0, height: int = PANO_HEIGHT,
                         width: int = PANO_WIDTH) -> np.ndarray:
    """The band of a 2:1 equirectangular image that our panoramas span, in our panorama frame.

    Args:
        image: (H, W) or (H, W, C) equirectangular image, W / H = 2 within 1 %, any dtype cv2 remaps.
        yaw_deg, height, width: as :func:`equirect_maps`.

    Returns:
        The (height, width[, C]) panorama, same dtype; feed it to the model as a stitched panorama.

    Raises:
        OneBevError: the image is not 2:1.
    """
    check_equirect_shape(*image.shape[:2])
    map_x, map_y = equirect_maps(image.shape[:2], yaw_deg, height, width)
    # Columns wrap around the seam at +-180 degrees; the band never reaches the top or bottom row.
    return cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
