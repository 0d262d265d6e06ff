"""A small folder in the layout of the authors' NuScenes-360 / DeepAccident-360 releases.

Written as the authors' tools write it (``stitcher.sources.release`` documents the layout): JPEG
panoramas, per-frame HDF5 ``labels`` of plain integers with gzip 9, and protocol-2 info pickles of
plain dicts (what ``mmengine.dump`` produces). Panoramas are smooth random colour fields, so that every
frame's bytes differ, and at q95 they are about as large as a real one (1.2 MB).
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterator, Mapping, Sequence
from itertools import cycle
from pathlib import Path

import cv2
import h5py
import numpy as np

from stitcher.formats.atomic import write_atomic
from stitcher.sources.release import LABEL_DATASET, LABEL_FOLDER, LABEL_SUFFIX, LAYOUTS, PANORAMA_SUFFIX
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH
from stitcher.synth.files import write_bytes

# nuScenes samples are 0.5 s apart; the first timestamp is the one of scene-0061's first sample.
_FIRST_TIMESTAMP_US, _SAMPLE_STEP_US = 1532402927647951, 500_000
_SCENARIO_TYPE, _FRAMES_PER_SCENARIO = "type1_subtype1_accident", 4
# cv2.resize, which the DeepAccident label tool calls, returns int32; the nuScenes tool writes int64.
_LABEL_DTYPES = {"nuscenes-360": np.int64, "deepaccident-360": np.int32}


def release_panorama(rng: np.random.Generator, quality: int = 95) -> bytes:
    """One 600x9600 colour JPEG of a smooth random field (cubic upscale of 20x320 random colours)."""
    coarse = rng.integers(0, 256, size=(PANO_HEIGHT // 30, PANO_WIDTH // 30, 3), dtype=np.uint8)
    image = cv2.resize(coarse, (PANO_WIDTH, PANO_HEIGHT), interpolation=cv2.INTER_CUBIC)
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OSError("cannot encode a synthetic panorama")
    return encoded.tobytes()


def release_labels(rng: np.random.Generator, classes: int, dtype: type = np.int64) -> np.ndarray:
    """(classes, 200, 200) 0/1 masks of 8x8 random blocks (25 cells each)."""
    blocks = (rng.random((classes, 8, 8)) < 0.3).astype(dtype)
    return np.repeat(np.repeat(blocks, 25, axis=1), 25, axis=2)


def release_stems(dataset: str, count: int, first: int = 0) -> list[str]:
    """File stems of frames ``first .. first+count-1`` of a release: timestamps, or scenario frames."""
    if dataset == "nuscenes-360":
        return [str(_FIRST_TIMESTAMP_US + i * _SAMPLE_STEP_US) for i in range(first, first + count)]
    return [f"{_SCENARIO_TYPE}-Town03_type001_subtype0001_scenario{i // _FRAMES_PER_SCENARIO:05d}"
            f"_{i % _FRAMES_PER_SCENARIO + 1:03d}" for i in range(first, first + count)]


def write_release_labels(path: Path, labels: np.ndarray) -> None:
    """An authors' label file: dataset ``labels``, gzip 9, written atomically (``stitcher.formats.atomic``)."""
    def write(temporary: Path) -> None:
        with h5py.File(temporary, "w") as file:
            file.create_dataset(LABEL_DATASET, data=labels, compression="gzip", compression_opts=9)

    write_atomic(path, write)


def make_release(root: str | os.PathLike, dataset: str, frames: Mapping[str, int], *, seed: int = 0,
                 panoramas: Sequence[bytes] | None = None) -> dict[str, list[str]]:
    """Write a release folder with ``frames[split]`` frames per split; returns each split's stems.

    Args:
        root: folder to write (created).
        dataset: ``nuscenes-360`` or ``deepaccident-360``.
        frames: frames per split (train, val or test).
        seed: seeds panoramas and labels.
        panoramas: JPEG bytes used in turn instead of a new panorama per frame (fast, for benchmarks).
    """
    layout = LAYOUTS[dataset]
    root = Path(root)
    rng = np.random.default_rng(seed)
    encoded: Iterator[bytes] = cycle(panoramas) if panoramas else iter(lambda: release_panorama(rng), None)
    stems, first = {}, 0
    for split, count in frames.items():
        stems[split] = release_stems(dataset, count, first)
        first += count
        infos = []
        for stem in stems[split]:
            pano_path = root / split / f"{stem}{PANORAMA_SUFFIX}"
            label_path = root / LABEL_FOLDER / f"{stem}{LABEL_SUFFIX}"
            write_bytes(pano_path, next(encoded))
            write_release_labels(label_path, release_labels(rng, len(layout.classes), _LABEL_DTYPES[dataset]))
            infos.append({"img_path": str(pano_path), "frame_name": stem, "bev_path": str(label_path)})
        info = {"data_list": infos, "metainfo": {"map_classes": list(layout.classes)}}
        write_bytes(root / layout.info_name(split), pickle.dumps(info, protocol=2))
    return stems
