"""DeepAccident-360 BEV labels: the fast path equals the reference processing; orientation; bad npz files."""

from __future__ import annotations

import io
import re

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from stitcher.classes import CARLA_TAGS, DEEPACCIDENT_CLASSES, DEEPACCIDENT_TAGS
from stitcher.errors import DataError
from stitcher.sources.deepaccident import bev_labels
from stitcher.sources.deepaccident_layout import read_bev_image


def reference_labels(data: np.ndarray) -> np.ndarray:
    """The processing as docs/bev.md states it: one-hot of all 17 tags first, then the resize."""
    w = data.shape[0]
    s, e = np.int32(np.linspace(w * 0.1, w * 0.9, 2))
    data = cv2.rotate(data[s:e, s:e], cv2.ROTATE_90_CLOCKWISE)
    onehot = (data[:, :, 2][:, :, None] == np.array(DEEPACCIDENT_TAGS)).astype(int)
    onehot = cv2.resize(onehot, (200, 200), interpolation=cv2.INTER_NEAREST)
    return onehot.transpose(2, 0, 1)


@settings(max_examples=40, deadline=None)
@given(width=st.integers(10, 700), channels=st.sampled_from([3, 4]), seed=st.integers(0, 2**32 - 1),
       blocky=st.booleans())
def test_fast_labels_equal_the_reference(width: int, channels: int, seed: int, blocky: bool) -> None:
    rng = np.random.default_rng(seed)
    if blocky:  # regions, as real tag images have, so the resize cannot hide an offset in noise
        tags = cv2.resize(rng.integers(0, 256, (7, 7), dtype=np.uint8), (width, width), interpolation=cv2.INTER_NEAREST)
    else:  # every value 0..255: kept tags, dropped tags and values past the 23 CARLA tags
        tags = rng.integers(0, 256, (width, width), dtype=np.uint8)
    data = rng.integers(0, 256, (width, width, channels), dtype=np.uint8)
    data[..., 2] = tags
    ours = bev_labels(data)
    assert ours.shape == (len(DEEPACCIDENT_CLASSES), 200, 200) and ours.dtype == np.uint8
    np.testing.assert_array_equal(ours, reference_labels(data))
    assert ours.sum(axis=0).max() <= 1  # one-hot: at most one class per cell


def test_orientation_forward_is_plus_column_left_is_row_zero() -> None:
    """The raw image has forward up and the vehicle's left on the left; the label has forward = +column."""
    road, vehicles = (DEEPACCIDENT_TAGS.index(CARLA_TAGS.index(n)) for n in ("road", "vehicles"))
    data = np.zeros((1200, 1200, 3), dtype=np.uint8)
    data[120:200, 560:640, 2] = CARLA_TAGS.index("road")  # just inside the crop, ahead of the ego
    data[560:640, 120:200, 2] = CARLA_TAGS.index("vehicles")  # to the ego's left
    labels = bev_labels(data)
    rows, cols = np.nonzero(labels[road])
    assert cols.min() > 180 and 90 < rows.mean() < 110
    rows, cols = np.nonzero(labels[vehicles])
    assert rows.max() < 20 and 90 < cols.mean() < 110
    assert labels.sum() == labels[road].sum() + labels[vehicles].sum()  # tag 0 (unlabeled) is no class


def _npz(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


_NOISE = _npz(data=np.random.default_rng(0).integers(0, 8, (300, 300, 3), dtype=np.uint8))


def _damaged(content: bytes, offset: int) -> bytes:
    """``content`` with 50 bytes zeroed at ``offset`` (inside the deflate stream: a zlib or CRC error)."""
    return content[:offset] + bytes(50) + content[offset + 50:]


@pytest.mark.parametrize("content, message", [
    (_npz(data=np.zeros((10, 12, 3), np.uint8)), "expected a square"),
    (_npz(data=np.zeros((10, 10), np.uint8)), "expected a square"),
    (_npz(data=np.zeros((10, 10, 2), np.uint8)), "expected a square"),
    (_npz(data=np.zeros((10, 10, 3), np.float32)), "expected a square"),
    (_npz(image=np.zeros((10, 10, 3), np.uint8)), "no 'data' array (found: image)"),
    (_npz(data=np.zeros((10, 10, 3), np.uint8))[:100], "not a readable npz"),
    (_damaged(_NOISE, 150), "not a readable npz"),
    (_damaged(_NOISE, len(_NOISE) // 2), "not a readable npz"),
    (b"", "not a readable npz"),
])


def test_bad_bev_files_are_named(tmp_path, content: bytes, message: str) -> None:
    path = tmp_path / "frame_001.npz"
    path.write_bytes(content)
    with pytest.raises(DataError, match=re.escape(message)) as error:
        read_bev_image(path)
    assert str(path) in str(error.value)


def test_object_arrays_are_not_unpickled(tmp_path) -> None:
    path = tmp_path / "frame_001.npz"
    np.savez(path, data=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DataError, match="not a readable npz"):
        read_bev_image(path)


def test_missing_bev_file(tmp_path) -> None:
    with pytest.raises(DataError, match="missing BEV image"):
        read_bev_image(tmp_path / "nope.npz")
