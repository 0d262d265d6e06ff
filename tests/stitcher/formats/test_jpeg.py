"""JPEG header reading against what OpenCV encodes and decodes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from stitcher.errors import DataError
from stitcher.formats.jpeg import read_jpeg_frame


def encode(height: int, width: int, channels: int, progressive: bool = False) -> bytes:
    image = np.random.default_rng(height * width).integers(0, 256, (height, width, channels), dtype=np.uint8)
    ok, data = cv2.imencode(".jpg", image.squeeze(), [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])
    assert ok
    return data.tobytes()


@settings(max_examples=40, deadline=None)
@given(height=st.integers(1, 300), width=st.integers(1, 300), channels=st.sampled_from([1, 3]),
       progressive=st.booleans())
def test_the_header_gives_the_decoded_size(height, width, channels, progressive):
    data = encode(height, width, channels, progressive)
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    frame = read_jpeg_frame(data, "x.jpg")
    assert (frame.height, frame.width) == decoded.shape[:2]
    assert frame.components == (decoded.shape[2] if decoded.ndim == 3 else 1)


@pytest.mark.parametrize("cut", [lambda d: d[:-2], lambda d: d[: len(d) // 2], lambda d: d[:40]])
def test_a_truncated_file_is_refused_naming_it(cut):
    with pytest.raises(DataError, match="x.jpg: truncated JPEG"):
        read_jpeg_frame(cut(encode(64, 64, 3)), "x.jpg")


def test_other_bytes_are_refused_naming_the_file():
    ok, png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DataError, match="x.jpg: not a JPEG"):
        read_jpeg_frame(png.tobytes(), "x.jpg")
    with pytest.raises(DataError, match="x.jpg: .*start-of-frame"):
        read_jpeg_frame(b"\xff\xd8\xff\xd9", "x.jpg")
