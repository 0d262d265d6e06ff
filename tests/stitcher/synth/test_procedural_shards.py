"""Procedural shard sets: a complete folder in the real shard format, read back by the real readers."""

from __future__ import annotations

import cv2
import numpy as np

from onebev_model.data import ShardDataset
from stitcher.classes import NUSCENES_CLASSES
from stitcher.formats.shards import ShardReader, manifest_shards, read_manifest
from stitcher.synth.procedural_shards import write_procedural_shards


def test_shard_set_reads_back_with_its_sizes_and_splits(tmp_path):
    out = write_procedural_shards(tmp_path / "set", {"train": 5, "val": 2}, dataset="nuscenes-360",
                                  classes=NUSCENES_CLASSES, pano_size=(30, 480), bev_size=(20, 20), shard_frames=2)
    manifest = read_manifest(out)
    assert {name: split["frames"] for name, split in manifest["splits"].items()} == {"train": 5, "val": 2}
    shards = manifest_shards(manifest, out, "train")
    assert len(shards) == 3
    with ShardReader(shards[-1]) as reader:
        pano = cv2.imdecode(np.frombuffer(reader.pano_bytes(0), np.uint8), cv2.IMREAD_COLOR)
        bev = reader.bev(0)
        assert pano.shape == (30, 480, 3) and pano.std() > 5  # structure and noise, not a flat image
        assert bev.shape == (len(NUSCENES_CLASSES), 20, 20) and 0 < bev.mean() < 0.5
        assert reader.frame_id(0) == "train-4"
    sample = ShardDataset.from_manifest(out, "val", (16, 256))[1]
    assert tuple(sample["image"].shape) == (3, 16, 256)
