"""stitcher.synth.variety: pairwise label IoU within and across scenes; onebev-synth's scenes differ in layout."""

from __future__ import annotations

import numpy as np
import pytest

from stitcher.classes import NUSCENES_CLASSES
from stitcher.synth.nuscenes import make_nuscenes
from stitcher.synth.variety import label_variety, root_labels, shard_labels
from tests.support import write_shard_set


def test_label_variety_averages_the_iou_of_defined_pairs():
    labels = np.zeros((3, 2, 4, 4), np.uint8)
    labels[0, 0, :2] = 1  # 8 cells
    labels[1, 0, :3] = 1  # 12 cells: 8 shared with frame 0
    labels[2, 0, 2:] = 1  # 8 cells: none shared with frame 0, 4 with frame 1
    labels[2, 1, 0, 0] = 1  # class 1 only in frame 2: IoU 0 with either frame of scene a
    variety = label_variety(labels, ["a", "a", "b"], ("x", "y"))
    assert (variety.pairs_within, variety.pairs_across) == (1, 2)
    np.testing.assert_allclose(variety.within, [8 / 12, np.nan])
    np.testing.assert_allclose(variety.across, [(0 + 4 / 16) / 2, 0.0])
    assert variety.mean(variety.within) == pytest.approx(8 / 12)  # classes without a figure are left out
    with pytest.raises(ValueError, match="do not match"):
        label_variety(labels, ["a", "b"], ("x", "y"))


def test_shard_labels_reads_every_frame_with_its_split_and_scene(tmp_path):
    rng = np.random.default_rng(0)
    frames = {split: [rng.integers(0, 2, (len(NUSCENES_CLASSES), 8, 8), dtype=np.uint8) for _ in range(n)]
              for split, n in (("train", 3), ("val", 2))}
    labels, scenes, classes = shard_labels(write_shard_set(tmp_path, frames, shard_frames=2))
    np.testing.assert_array_equal(labels, np.stack(frames["train"] + frames["val"]))
    assert scenes == ["train/train-scene"] * 3 + ["val/val-scene"] * 2 and classes == NUSCENES_CLASSES


def test_synthetic_scenes_differ_far_more_across_than_within(tmp_path):
    """Eight scenes of a trainval root, each in its own district: frames of two scenes share much less of their
    labels than frames of one scene, for the drivable area and over all classes (0.55 and 0.29 of the within
    figures; the single town that every scene drove through before gave 0.60 and 0.48 on this root)."""
    make_nuscenes(tmp_path, version="v1.0-trainval", scenes=8, frames_per_scene=6, image_size=(32, 18))
    labels, scenes, classes = root_labels(tmp_path, "v1.0-trainval")
    assert labels.shape == (48, len(NUSCENES_CLASSES), 200, 200) and len(set(scenes)) == 8
    variety = label_variety(labels, scenes, classes)
    drivable = classes.index("drivable_area")
    assert variety.across[drivable] < 0.7 * variety.within[drivable]
    assert variety.mean(variety.across) < 0.4 * variety.mean(variety.within)
