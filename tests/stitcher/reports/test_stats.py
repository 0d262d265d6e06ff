"""The class statistics' own laws: presence needs two pixels, counts stream over any chunking, every nonzero
cell is counted (``onebev-stats`` itself: tests/cli/test_stats.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from stitcher.classes import NUSCENES_CLASSES
from stitcher.reports.stats import PRESENCE_MIN_PIXELS, ClassCounts, class_pixels, shard_set_stats
from tests.support import HAND_MADE_STATS, write_shard_set


def test_presence_needs_two_pixels(tmp_path):
    stats = shard_set_stats(write_shard_set(tmp_path, HAND_MADE_STATS), "train")
    presence = dict(zip(stats.classes, stats.counts.presence_ratio))
    assert PRESENCE_MIN_PIXELS == 2
    assert presence["stop_line"] == pytest.approx(1 / 3)  # 1 pixel in frame 0 does not count, 2 in frame 1 do
    assert presence["ped_crossing"] == 0  # a single pixel: never present
    assert presence["divider"] == pytest.approx(1 / 3)
    assert stats.counts.pixels[NUSCENES_CLASSES.index("ped_crossing")] == 1
    assert stats.splits == {"train": stats.total()}


@settings(max_examples=40, deadline=None)
@given(counts=hnp.arrays(np.int64, st.tuples(st.integers(0, 12), st.just(4)), elements=st.integers(0, 5)),
       cut=st.integers(0, 12))
def test_counts_do_not_depend_on_chunking(counts, cut):
    """Streaming law: any split of the frames into chunks gives the sums of one pass over all of them."""
    whole, chunked = ClassCounts(("a", "b", "c", "d")), ClassCounts(("a", "b", "c", "d"))
    whole.add(counts)
    chunked.add(counts[:cut])
    chunked.add(counts[cut:])
    assert whole.frames == chunked.frames == len(counts)
    np.testing.assert_array_equal(whole.pixels, chunked.pixels)
    np.testing.assert_array_equal(whole.present, (counts >= 2).sum(axis=0))
    np.testing.assert_array_equal(whole.pixel_ratio, chunked.pixel_ratio)
    if counts.sum():
        assert whole.pixel_ratio.sum() == pytest.approx(1.0)
    assert np.all((whole.presence_ratio >= 0) & (whole.presence_ratio <= 1))


@settings(max_examples=30, deadline=None)
@given(masks=hnp.arrays(np.uint8, st.tuples(st.integers(1, 3), st.integers(1, 4), st.integers(1, 9),
                                            st.integers(1, 9))))
def test_class_pixels_counts_every_nonzero_cell(masks):
    expected = [[sum(1 for v in masks[n, c].ravel() if v) for c in range(masks.shape[1])]
                for n in range(masks.shape[0])]
    np.testing.assert_array_equal(class_pixels(masks), expected)
    np.testing.assert_array_equal(class_pixels(masks[0]), expected[0])
