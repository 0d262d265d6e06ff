"""Image decoding and panorama encoding."""

from __future__ import annotations

import numpy as np
import pytest

from stitcher.errors import DataError
from stitcher.formats.codec import decode_image, decode_image_bytes, decode_panorama, encode_panorama


@pytest.fixture(scope="module")
def picture() -> np.ndarray:
    """A smooth BGR image with some detail (JPEG-friendly, not constant)."""
    y, x = np.mgrid[0:120, 0:640]
    return np.stack([x * 255 // 639, y * 2, (x + y) % 256], axis=-1).astype(np.uint8)


def test_png_round_trip_is_lossless(picture):
    for level in (0, 3, 95):  # 95, the JPEG default, falls back to a fast level
        assert np.array_equal(decode_panorama(encode_panorama(picture, "png", level)), picture)


def test_jpeg_quality_95_is_close_and_smaller_at_lower_quality(picture):
    data = encode_panorama(picture)
    assert data[:2] == b"\xff\xd8"
    back = decode_panorama(data)
    assert back.shape == picture.shape and np.mean(np.abs(back.astype(int) - picture)) < 2.0
    assert len(encode_panorama(picture, "jpeg", 50)) < len(data)


def test_decode_image_reads_files(picture, tmp_path):
    path = tmp_path / "cam.png"
    path.write_bytes(encode_panorama(picture, "png"))
    assert np.array_equal(decode_image(path), picture)


def test_missing_corrupt_and_truncated_files_name_the_file(picture, tmp_path):
    with pytest.raises(DataError, match="nowhere.jpg: cannot read"):
        decode_image(tmp_path / "nowhere.jpg")
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(DataError, match="junk.jpg: not a readable image"):
        decode_image(junk)
    truncated = tmp_path / "cut.jpg"
    truncated.write_bytes(encode_panorama(picture)[:-5000])
    with pytest.raises(DataError, match="cut.jpg: truncated JPEG"):
        decode_image(truncated)
    with pytest.raises(DataError, match="empty.jpg: empty"):
        decode_image_bytes(b"", "empty.jpg")


def test_unknown_codec():
    with pytest.raises(DataError, match="codec 'webp'"):
        encode_panorama(np.zeros((4, 4, 3), np.uint8), "webp")
