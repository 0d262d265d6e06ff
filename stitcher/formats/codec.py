"""Image decoding and panorama encoding (OpenCV codecs, BGR uint8 throughout).

Camera images are decoded as cv2 reads them (BGR), which is also what the authors' stitcher
feeds its geometry, so colours stay comparable with their panoramas.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from stitcher.errors import DataError
from stitcher.formats.inputs import read_bytes
from stitcher.formats.jpeg import SOI, require_end_marker

CODECS = ("jpeg", "png")
_EXTENSIONS = {"jpeg": ".jpg", "png": ".png"}
PNG_DEFAULT_LEVEL = 3
"""The zlib level of a png panorama whose ``quality`` is no level (0..9)."""


def decode_image_bytes(data: bytes, name: str) -> np.ndarray:
    """Decode an encoded image to (H, W, 3) uint8 BGR; ``name`` (a file name) goes into errors.

    Raises:
        DataError: the bytes are empty, not an image, or a truncated JPEG.
    """
    if not data:
        raise DataError(f"{name}: empty image file")
    if data[:2] == SOI:
        require_end_marker(data, name)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{name}: not a readable image")
    return image


def decode_image(path: str | os.PathLike) -> np.ndarray:
    """Read and decode an image file to (H, W, 3) uint8 BGR.

    Raises:
        DataError: naming the file when it is missing, unreadable or corrupt.
    """
    return decode_image_bytes(read_bytes(path, "image"), str(path))


def encode_panorama(image: np.ndarray, codec: str = "jpeg", quality: int = 95) -> bytes:
    """Encode a (H, W, 3) uint8 BGR panorama.

    ``quality`` is the JPEG quality (1..100) for ``jpeg``; for ``png`` it is the zlib level when in
    0..9, and any other value (such as the JPEG default 95) means level 3, fast and still lossless.
    """
    if codec not in CODECS:
        raise DataError(f"unknown panorama codec {codec!r} (choose from {', '.join(CODECS)})")
    if codec == "jpeg":
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    else:
        level = int(quality) if 0 <= quality <= 9 else PNG_DEFAULT_LEVEL
        params = [cv2.IMWRITE_PNG_COMPRESSION, level]
    ok, buffer = cv2.imencode(_EXTENSIONS[codec], image, params)
    if not ok:
        raise DataError(f"cannot encode a {image.shape} panorama as {codec}")
    return buffer.tobytes()


def decode_panorama(data: bytes, source: str = "panorama") -> np.ndarray:
    """Decode an encoded panorama (as stored in a shard) to (H, W, 3) uint8 BGR; ``source`` (e.g. the
    shard and frame) names it in errors, which include a truncated JPEG (DataError)."""
    return decode_image_bytes(data, source)

