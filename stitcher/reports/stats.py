"""Class statistics of a benchmark: the paper's pixel ratio and presence ratio (section 3.2).

- pixel ratio of class c: pixels of c over all frames / pixels of all classes over all frames (a cell in
  two overlapping nuScenes classes counts once for each);
- presence ratio of class c: frames where c has at least :data:`PRESENCE_MIN_PIXELS` pixels / all frames.

Two inputs: built shard sets (only the ``bev`` datasets are read, chunk by chunk, so memory stays bounded
by one chunk), and the raw DeepAccident ``BEV_instance_camera`` images over all 23 CARLA tags, from which
the 17 DeepAccident-360 classes were chosen (paper Figure 5b).
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stitcher.classes import CARLA_TAGS
from stitcher.errors import DataError
from stitcher.formats.shards import ShardReader, manifest_shards, read_manifest
from stitcher.sources.deepaccident_layout import DeepAccidentLayout, read_bev_image

PRESENCE_MIN_PIXELS = 2  # the paper: "considered present if at least two pixels belong to that class"
ALL_SPLITS = "all"
RAW_DEEPACCIDENT_SPLITS = ("train", "val")  # the splits DeepAccident-360 is built from
_TAG_CHANNEL = 2


def class_pixels(bev: np.ndarray) -> np.ndarray:
    """Pixels of each class: masks (..., C, H, W), non-zero = in class -> (..., C) int64 counts."""
    rows = bev.reshape(-1, bev.shape[-2] * bev.shape[-1])
    # count_nonzero over a whole contiguous row takes numpy's SIMD path, ~10x faster than with axis=.
    counts = np.fromiter((np.count_nonzero(row) for row in rows), dtype=np.int64, count=len(rows))
    return counts.reshape(bev.shape[:-2])


@dataclass
class ClassCounts:
    """Running sums behind both ratios, one entry per class, updated one chunk of frames at a time."""

    classes: tuple[str, ...]
    pixels: np.ndarray = field(init=False)  # (C,) int64, class pixels over all frames seen
    present: np.ndarray = field(init=False)  # (C,) int64, frames where the class is present
    frames: int = 0

    def __post_init__(self) -> None:
        self.pixels = np.zeros(len(self.classes), dtype=np.int64)
        self.present = np.zeros(len(self.classes), dtype=np.int64)

    def add(self, per_frame: np.ndarray) -> None:
        """Add frames given as their per-class pixel counts, (N, C) integers."""
        if per_frame.ndim != 2 or per_frame.shape[1] != len(self.classes):
            raise ValueError(f"expected (N, {len(self.classes)}) counts, got {per_frame.shape}")
        self.pixels += per_frame.sum(axis=0, dtype=np.int64)
        self.present += np.count_nonzero(per_frame >= PRESENCE_MIN_PIXELS, axis=0)
        self.frames += per_frame.shape[0]

    @property
    def pixel_ratio(self) -> np.ndarray:
        """(C,) fractions summing to 1 (all 0 when no class has a pixel)."""
        total = self.pixels.sum()
        return self.pixels / total if total else np.zeros(len(self.classes))

    @property
    def presence_ratio(self) -> np.ndarray:
        """(C,) fractions of frames in which each class is present (all 0 without frames)."""
        return self.present / self.frames if self.frames else np.zeros(len(self.classes))


@dataclass(frozen=True)
class SplitSize:
    """One row of the paper's dataset table (Table 1)."""

    frames: int
    scenes: int


@dataclass
class DatasetStats:
    """Class ratios over the chosen splits, with the size of each split."""

    dataset: str
    counts: ClassCounts
    splits: dict[str, SplitSize]

    @property
    def classes(self) -> tuple[str, ...]:
        return self.counts.classes

    def total(self) -> SplitSize:
        """All chosen splits together (scenes of different splits are distinct in both datasets)."""
        return SplitSize(frames=sum(s.frames for s in self.splits.values()),
                         scenes=sum(s.scenes for s in self.splits.values()))

    def to_json(self) -> dict[str, Any]:
        """The ``onebev-stats --json`` document: ratios as fractions keyed by class name."""
        return {
            "dataset": self.dataset,
            "classes": list(self.classes),
            "pixel_ratio": dict(zip(self.classes, self.counts.pixel_ratio.tolist())),
            "presence_ratio": dict(zip(self.classes, self.counts.presence_ratio.tolist())),
            "splits": {name: {"frames": s.frames, "scenes": s.scenes} for name, s in self.splits.items()},
        }


def shard_set_stats(out_dir: str | Path, split: str = ALL_SPLITS) -> DatasetStats:
    """Class ratios of a built shard set (``OUT`` of ``onebev-build``), reading only its ``bev`` datasets.

    ``split`` is one split of the manifest or ``"all"`` (every split it lists).

    Raises:
        DataError: an unknown split; a missing, truncated or foreign manifest or shard, or a shard whose
            classes or frame count disagree with the manifest (the message names the file).
    """
    out_dir = Path(out_dir)
    manifest = read_manifest(out_dir)
    names = list(manifest["splits"]) if split == ALL_SPLITS else [split]
    counts = ClassCounts(tuple(manifest["classes"]))
    splits = {}
    for name in names:
        paths = manifest_shards(manifest, out_dir, name)  # first: it names an unknown split
        entry = manifest["splits"][name]
        for path, listed in zip(paths, entry["shards"]):
            _add_shard(counts, path, listed["frames"])
        splits[name] = SplitSize(frames=entry["frames"], scenes=entry["scenes"])
    return DatasetStats(dataset=manifest["dataset"], counts=counts, splits=splits)


def _add_shard(counts: ClassCounts, path: Path, listed_frames: int) -> None:
    """Add one shard's frames, after checking it against its manifest entry."""
    with ShardReader(path) as reader:
        if reader.classes != counts.classes:
            raise DataError(f"{path}: classes {list(reader.classes)} differ from the manifest's "
                            f"{list(counts.classes)}")
        if len(reader) != listed_frames:
            raise DataError(f"{path}: holds {len(reader)} frames, the manifest lists {listed_frames}")
        # One (C, H, W) frame per stored chunk; the counts (N x C integers) are stacked per shard so
        # the running sums are updated once per shard, not once per frame.
        per_frame = [class_pixels(frame) for frame in reader.iter_bev_chunks()]
    if per_frame:
        counts.add(np.stack(per_frame))


def raw_tag_pixels(tags: np.ndarray, path: Path) -> np.ndarray:
    """Pixels of each of the 23 CARLA tags in one tag image, (23,) int64; another tag raises DataError."""
    per_tag = np.bincount(tags.ravel(), minlength=len(CARLA_TAGS))
    if len(per_tag) > len(CARLA_TAGS):
        unknown = np.flatnonzero(per_tag[len(CARLA_TAGS):]) + len(CARLA_TAGS)
        raise DataError(f"{path}: CARLA tags {unknown.tolist()} are outside the 23 tags of CARLA "
                        "0.9.10-0.9.13 (a newer CARLA numbering?)")
    return per_tag.astype(np.int64, copy=False)


def _raw_frame_pixels(path: Path) -> np.ndarray:
    return raw_tag_pixels(read_bev_image(path)[:, :, _TAG_CHANNEL], path)


def _per_frame(paths: list[Path], workers: int) -> np.ndarray:
    """(N, 23) tag pixel counts of raw frames, in ``workers`` processes (decompressing a raw npz, not the
    counting, is what takes the time: tens of milliseconds per 1200x1200 image)."""
    if workers <= 1:
        return np.stack([_raw_frame_pixels(p) for p in paths])
    with ProcessPoolExecutor(workers) as pool:
        return np.stack(list(pool.map(_raw_frame_pixels, paths, chunksize=16)))


def raw_deepaccident_stats(root: str | Path, split: str = ALL_SPLITS, workers: int = 1) -> DatasetStats:
    """Ratios of all 23 CARLA tags over the raw ego-vehicle BEV images of DeepAccident split(s).

    ``split`` is a DeepAccident split (``train``, ``val``, ``test``, ``mini_train``, ``mini_val``) or
    ``"all"`` for the splits DeepAccident-360 is built from (train and val). The frames are those the
    builder uses (``stitcher.sources.deepaccident_layout``); the whole raw image is counted (not the
    builder's central 80% crop); an accident and a normal twin are two scenes. ``workers`` processes
    read the images.
    """
    layout = DeepAccidentLayout(root)
    names = list(RAW_DEEPACCIDENT_SPLITS) if split == ALL_SPLITS else [split]
    counts = ClassCounts(CARLA_TAGS)
    splits = {}
    for name in names:
        frames = layout.frames(name)
        if frames:
            counts.add(_per_frame([layout.bev_path(frame) for frame in frames], workers))
        splits[name] = SplitSize(frames=len(frames), scenes=len({frame.scene for frame in frames}))
    return DatasetStats(dataset="deepaccident", counts=counts, splits=splits)
