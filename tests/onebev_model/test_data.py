"""ShardDataset, augmentations and collate on small synthetic shards written with the real ShardWriter.

``write_toy_shards`` (also used by the training tests) makes a learnable world: each class occupies
one azimuth quadrant of the BEV, and the panorama paints that quadrant's columns in a row band of
the class, so the picture determines the label through the real panorama geometry.
"""

from __future__ import annotations

import pickle
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from onebev_model.data import ShardDataset, circular_shift, collate, mirror, shard_loader, worker_error_message
from onebev_model.training import batches
from stitcher.classes import NUSCENES_CLASSES
from stitcher.errors import DataError
from stitcher.formats.shards import ShardWriter
from stitcher.stitching.panorama import column_azimuth
from tests.support import BEV, bev_azimuth, edit_manifest, toy_frame, write_toy_shards


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_shards(tmp_path_factory.mktemp("toy"), {"train": 6, "val": 3})


def test_samples_are_resized_rgb_with_their_stored_labels(toy):
    dataset = ShardDataset.from_manifest(toy, "train", (24, 384))
    assert len(dataset) == 6 and dataset.locate(5) == (1, 1)
    sample = dataset[5]
    pano_bgr, bev = dataset.frame(5)
    assert sample["image"].shape == (3, 24, 384) and sample["image"].dtype == torch.uint8
    expected = cv2.resize(pano_bgr, (384, 24), interpolation=cv2.INTER_LINEAR)[..., ::-1]
    np.testing.assert_array_equal(sample["image"].permute(1, 2, 0).numpy(), expected)
    np.testing.assert_array_equal(sample["bev"].numpy(), bev)
    assert bev.shape == (6, BEV, BEV) and bev.max() == 1


def test_collate_makes_float_batches(toy):
    dataset = ShardDataset.from_manifest(toy, "val", (24, 384))
    batch = collate([dataset[0], dataset[2]])
    assert batch["image"].dtype == torch.float32 and batch["image"].shape == (2, 3, 24, 384)
    assert batch["bev"].dtype == torch.float32 and set(batch["bev"].unique().tolist()) <= {0.0, 1.0}
    assert batch["index"].tolist() == [0, 2]


def test_mean_mask_is_the_mean_of_every_label(toy):
    dataset = ShardDataset.from_manifest(toy, "train", (24, 384))
    stacked = np.stack([dataset.bev(i) for i in range(len(dataset))]).astype(np.float64)
    np.testing.assert_allclose(dataset.mean_mask(), stacked.mean(0), atol=1e-6)


def test_corrupt_shard_names_file_and_frame(tmp_path):
    out = write_toy_shards(tmp_path, {"train": 3}, shard_size=2)
    shard = out / "train" / "shard-00001.h5"
    shard.write_bytes(shard.read_bytes()[:500])  # truncated, as by a killed copy
    dataset = ShardDataset.from_manifest(out, "train", (24, 384))
    dataset[0]  # the intact shard still reads
    named = (rf"^{re.escape(str(shard))}: frame 0 \(split train, frame 2 of 3\): not a readable HDF5 file .*; "
             rf"run onebev-verify {re.escape(str(out))} ")
    with pytest.raises(DataError, match=named):
        dataset[2]
    with pytest.raises(DataError, match=named):
        dataset.mean_mask()  # the labels alone meet it too
    loader = shard_loader(dataset, batch_size=1, num_workers=1)
    with pytest.raises(DataError, match=named) as caught:
        list(batches(loader))
    assert "\n" not in str(caught.value)


def test_a_shard_shorter_than_its_manifest_entry_names_the_missing_frame(tmp_path):
    out = write_toy_shards(tmp_path, {"train": 3}, shard_size=2)

    def one_frame_more(manifest: dict) -> None:
        manifest["splits"]["train"]["frames"] = 4
        manifest["splits"]["train"]["shards"][1]["frames"] = 2

    edit_manifest(out, one_frame_more)
    dataset = ShardDataset.from_manifest(out, "train", (24, 384))
    with pytest.raises(DataError, match=rf"shard-00001\.h5: frame 1 \(split train, frame 3 of 4\): the shard holds "
                                        rf"1 frames, the manifest lists 2; run onebev-verify {re.escape(str(out))} "):
        dataset[3]


def test_dataset_reaches_a_worker_without_its_open_readers(toy):
    dataset = ShardDataset.from_manifest(toy, "train", (24, 384))
    expected = dataset.bev(1)  # opens a reader in this process
    copy = pickle.loads(pickle.dumps(dataset))
    assert copy._readers == {} and dataset._readers
    np.testing.assert_array_equal(copy.bev(1), expected)


# Forking a process whose OpenCV pool has run leaves workers waiting forever (seen in about two of three
# runs with a plain fork DataLoader); the script fails by timing out.
THREADED_OPENCV_THEN_LOAD = """
import sys
import cv2, numpy as np
from onebev_model.data import ShardDataset, shard_loader
cv2.setNumThreads(2)
image = np.zeros((2000, 4000, 3), np.uint8)
for _ in range(20):
    cv2.resize(image, (1000, 500))
dataset = ShardDataset.from_manifest(sys.argv[1], "train", (24, 384))
loader = shard_loader(dataset, batch_size=1, num_workers=2)
print(loader.multiprocessing_context.get_start_method(), sum(len(b["index"]) for _ in range(3) for b in loader))
"""


def test_loader_workers_start_clean_after_opencv_ran_threaded(toy):
    done = subprocess.run([sys.executable, "-c", THREADED_OPENCV_THEN_LOAD, str(toy)], capture_output=True,
                          text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    dataset = ShardDataset.from_manifest(toy, "train", (24, 384))
    assert done.stdout.split() == ["forkserver", str(3 * len(dataset))]


def test_truncated_jpeg_panorama_is_refused_naming_shard_and_frame(tmp_path):
    """A cut JPEG (which some libjpeg builds pad with grey) is refused by the one panorama decoder."""
    out = write_toy_shards(tmp_path, {"train": 1})
    pano, bev = toy_frame(np.random.default_rng(1), (48, 768))
    cut = cv2.imencode(".jpg", pano)[1].tobytes()[:-40]
    with ShardWriter(out / "train" / "shard-00000.h5", dataset="nuscenes-360", split="train",
                     classes=NUSCENES_CLASSES) as writer:
        writer.append(pano=cut, bev=bev, frame_id="train-0", scene="scene-0", timestamp=0)
        writer.commit()
    dataset = ShardDataset([(out / "train" / "shard-00000.h5", 1)], NUSCENES_CLASSES, (24, 384))
    with pytest.raises(DataError, match=r"shard-00000\.h5: frame 0: panorama: truncated JPEG .*; run onebev-verify "
                                        r"its shard folder to check the whole benchmark$"):
        dataset[0]


def test_worker_error_message_keeps_a_plain_message():
    assert worker_error_message(DataError("x.h5 frame 2: bad")) == "x.h5 frame 2: bad"


def test_missing_split_and_manifest_are_named(toy, tmp_path):
    with pytest.raises(DataError, match="no split 'test'"):
        ShardDataset.from_manifest(toy, "test", (24, 384))
    with pytest.raises(DataError, match="manifest.json"):
        ShardDataset.from_manifest(tmp_path, "train", (24, 384))


def _azimuth_of_cell(i: int, j: int) -> float:
    return float(bev_azimuth()[i, j])


def _angle_gap(a: float, b: float) -> float:
    """Smallest absolute difference of two angles, radians."""
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)


@settings(max_examples=40, deadline=None)
@given(i=st.integers(0, BEV - 1), j=st.integers(0, BEV - 1), column=st.integers(0, 63), turns=st.integers(0, 3))
def test_circular_shift_turns_panorama_and_bev_alike(i, j, column, turns):
    width = 64
    image = np.zeros((2, width, 3), dtype=np.uint8)
    image[:, column] = 255
    bev = np.zeros((1, BEV, BEV), dtype=np.uint8)
    bev[0, i, j] = 1
    shifted, turned = circular_shift(image, bev, turns)
    new_column = int(np.flatnonzero(shifted[0, :, 0])[0])
    (new_i,), (new_j,) = np.nonzero(turned[0])
    turn = turns * np.pi / 2
    assert _angle_gap(column_azimuth(new_column, width), column_azimuth(column, width) + turn) < 1e-9
    # The grid has an even size, so no cell sits on the centre and every cell has an azimuth.
    assert _angle_gap(_azimuth_of_cell(new_i, new_j), _azimuth_of_cell(i, j) + turn) < 1e-9
    assert np.hypot(new_i - 99.5, new_j - 99.5) == pytest.approx(np.hypot(i - 99.5, j - 99.5))


@settings(max_examples=40, deadline=None)
@given(i=st.integers(0, BEV - 1), j=st.integers(0, BEV - 1), column=st.integers(0, 63))
def test_mirror_negates_azimuth_in_panorama_and_bev(i, j, column):
    width = 64
    image = np.zeros((2, width, 3), dtype=np.uint8)
    image[:, column] = 255
    bev = np.zeros((1, BEV, BEV), dtype=np.uint8)
    bev[0, i, j] = 1
    flipped, mirrored = mirror(image, bev)
    new_column = int(np.flatnonzero(flipped[0, :, 0])[0])
    (new_i,), (new_j,) = np.nonzero(mirrored[0])
    assert _angle_gap(column_azimuth(new_column, width), -column_azimuth(column, width)) < 1e-9
    assert _angle_gap(_azimuth_of_cell(new_i, new_j), -_azimuth_of_cell(i, j)) < 1e-9
    assert new_j == j


def test_augmented_toy_frames_stay_consistent(toy):
    """After any augmentation the label still matches the picture: each present class's BEV
    quadrant is where its row band is painted in the (augmented) panorama."""
    dataset = ShardDataset.from_manifest(toy, "train", (48, 768), shift_augment=True, mirror_augment=True, seed=3)
    quadrant_of_column = (np.mod(column_azimuth(np.arange(768), 768), 2 * np.pi) // (np.pi / 2)).astype(int)
    cell_quadrant = (bev_azimuth() // (np.pi / 2)).astype(int)
    changed = 0
    for epoch in range(3):
        dataset.set_epoch(epoch)
        for index in range(len(dataset)):
            sample = dataset[index]
            image, bev = sample["image"].numpy(), sample["bev"].numpy()
            plain = ShardDataset.from_manifest(toy, "train", (48, 768))[index]["bev"].numpy()
            changed += int(not np.array_equal(bev, plain))
            for c in np.flatnonzero(bev.reshape(6, -1).max(1)):
                quadrant = np.bincount(cell_quadrant[bev[c] == 1], minlength=4).argmax()
                band = image[1, c * 8:(c + 1) * 8].mean(0)  # green channel, bright where painted
                assert band[quadrant_of_column == quadrant].mean() > 150
    assert changed > 0


def test_augmentation_is_a_function_of_seed_epoch_and_index(toy):
    def draw(seed: int, epoch: int) -> list[np.ndarray]:
        dataset = ShardDataset.from_manifest(toy, "train", (24, 384), shift_augment=True, seed=seed)
        dataset.set_epoch(epoch)
        return [dataset[i]["bev"].numpy() for i in range(len(dataset))]

    first, again, other_epoch = draw(0, 1), draw(0, 1), draw(0, 2)
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert not all(np.array_equal(a, b) for a, b in zip(first, other_epoch))

