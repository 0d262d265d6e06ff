"""Training and evaluation samples read from the HDF5 shards (docs/shards.md).

A :class:`ShardDataset` indexes frames from the manifest's per-shard frame counts, so building it
opens no HDF5 file: each DataLoader worker opens the shards it touches itself (h5py handles never
cross into a worker). :func:`shard_loader` starts the workers from a clean forkserver process. A sample
is the panorama decoded by ``stitcher.formats.codec``, resized to the network input with bilinear interpolation (as the reference pipeline does), converted to RGB, plus
its BEV masks; :func:`collate` turns a list of samples into float tensors. A frame that cannot be read (a
damaged or cut shard) is a one-line DataError naming the shard file, the frame, the split and ``onebev-verify``
(:meth:`ShardDataset.broken_frame`), from a DataLoader worker too (:func:`worker_error_message`).

BEV masks are ``bev[c, i, j]`` with i the lidar x index (left to right) and j the lidar y index
(back to front); panorama column azimuths follow :func:`stitcher.stitching.panorama.column_azimuth`.
"""

from __future__ import annotations

import bisect
import multiprocessing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from stitcher.errors import DataError
from stitcher.formats.codec import decode_panorama
from stitcher.formats.shards import ShardReader, manifest_shards, read_manifest


def to_network_input(pano_bgr: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """Resize a BGR panorama to ``input_size`` (H, W) with bilinear interpolation; (H, W, 3) uint8 RGB."""
    height, width = input_size
    if pano_bgr.shape[:2] != (height, width):
        pano_bgr = cv2.resize(pano_bgr, (width, height), interpolation=cv2.INTER_LINEAR)
    return cv2.cvtColor(pano_bgr, cv2.COLOR_BGR2RGB)


def circular_shift(image: np.ndarray, bev: np.ndarray, quarter_turns: int) -> tuple[np.ndarray, np.ndarray]:
    """Turn the scene by ``quarter_turns`` x 90 degrees clockwise seen from above.

    The panorama (H, W, 3) rolls by W/4 columns per quarter turn (content seen at azimuth theta
    moves to theta + 90 degrees); the BEV (C, X, Y) rotates to match: the point (x, y) moves to
    (y, -x), i.e. ``new[:, i, j] = old[:, X-1-j, i]``.
    """
    width = image.shape[1]
    shifted = np.roll(image, quarter_turns * width // 4, axis=1)
    rotated = np.rot90(bev, k=-quarter_turns, axes=(1, 2))
    return np.ascontiguousarray(shifted), np.ascontiguousarray(rotated)


def mirror(image: np.ndarray, bev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror the scene left-right: azimuth theta -> -theta in the panorama, x -> -x in the BEV.

    Azimuth 0 lies between columns W/2 and W/2 + 1 (``column_azimuth``), so column k takes
    column (W + 1 - k) mod W: a flip followed by a roll of 2 columns.
    """
    flipped = np.roll(image[:, ::-1], 2, axis=1)
    return np.ascontiguousarray(flipped), np.ascontiguousarray(bev[:, ::-1, :])


class ShardDataset(Dataset):
    """Frames of one split, as ``{"image": (3, H, W) uint8 RGB, "bev": (C, X, Y) uint8, "index": int}``.

    Augmentations (off by default) draw from a generator seeded by (seed, epoch, index), so a run
    is reproducible whatever the worker count and resumes exactly; call :meth:`set_epoch`.
    """

    def __init__(
        self,
        shards: Sequence[tuple[Path, int]],
        classes: Sequence[str],
        input_size: tuple[int, int],
        *,
        shift_augment: bool = False,
        mirror_augment: bool = False,
        seed: int = 0,
        bev_size: tuple[int, int] | None = None,
        range_m: Sequence[float] | None = None,
        split: str | None = None,
        root: str | Path | None = None,
    ):
        self.paths = [Path(path) for path, _ in shards]
        self.split = split
        self.root = None if root is None else Path(root)
        """The split's name and its shard folder, for errors naming a broken frame; None when unknown."""
        self.classes = tuple(classes)
        self.bev_size = None if bev_size is None else tuple(bev_size)
        self.range_m = None if range_m is None else tuple(range_m)
        """The grid's (X, Y) cells and [xmin, xmax, ymin, ymax] metres, from the manifest; None when unknown."""
        self.input_size = tuple(input_size)
        self.shift_augment = shift_augment
        self.mirror_augment = mirror_augment
        self.seed = seed
        self.epoch = 0
        self._starts = np.cumsum([0] + [frames for _, frames in shards]).tolist()
        self._readers: dict[int, ShardReader] = {}  # opened lazily, in the process that reads

    @classmethod
    def from_manifest(cls, data_dir: str | Path, split: str, input_size: tuple[int, int], **options) -> ShardDataset:
        """The split ``split`` of the shard folder ``data_dir``; DataError names a missing file or split."""
        manifest = read_manifest(data_dir)
        paths = manifest_shards(manifest, data_dir, split)
        frames = [entry["frames"] for entry in manifest["splits"][split]["shards"]]
        return cls(list(zip(paths, frames)), manifest["classes"], input_size, bev_size=manifest["bev"]["size"],
                   range_m=manifest["bev"]["range_m"], split=split, root=data_dir, **options)

    def __getstate__(self) -> dict[str, object]:
        """What a worker receives: everything but the open HDF5 readers, which each process opens itself."""
        return {**self.__dict__, "_readers": {}}

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's augmentation draws (before the epoch's DataLoader iterator is made)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return self._starts[-1]

    def locate(self, index: int) -> tuple[int, int]:
        """(shard number, frame within the shard) of a dataset index."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        shard = bisect.bisect_right(self._starts, index) - 1
        return shard, index - self._starts[shard]

    def __getitem__(self, index: int) -> dict[str, object]:
        pano_bgr, bev = self.frame(index)
        image = to_network_input(pano_bgr, self.input_size)
        image, bev = self._augment(image, bev, index)
        return {
            "image": torch.from_numpy(image).permute(2, 0, 1),
            "bev": torch.from_numpy(bev),
            "index": index,
        }

    def frame(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """The stored frame as it is: (H, W, 3) uint8 BGR panorama and (C, X, Y) uint8 masks.

        A frame that cannot be read or decoded raises the one-line :meth:`broken_frame` DataError.
        """
        shard, row = self.locate(index)
        encoded = self._read(shard, row, ShardReader.pano_bytes)
        try:
            pano = decode_panorama(encoded, "panorama")
        except DataError as error:
            raise self.broken_frame(index, str(error)) from None
        return pano, self.bev(index)

    def bev(self, index: int) -> np.ndarray:
        """Only the (C, X, Y) uint8 masks of a frame, without decoding its panorama."""
        shard, row = self.locate(index)
        bev = self._read(shard, row, ShardReader.bev)
        if bev.ndim != 3 or bev.shape[0] != len(self.classes):
            raise self.broken_frame(index, f"BEV label of shape {bev.shape}, expected ({len(self.classes)}, X, Y)")
        return bev

    def broken_frame(self, index: int, what: str) -> DataError:
        """The error for a frame that cannot be read: one line naming the shard file, the frame in it, the
        split and the frame's place there, what is wrong, and ``onebev-verify`` to check the rest of the data.

        A shard damaged in one frame is often damaged in others (a bad copy, a failing disk); the user
        learns of the first one met here, onebev-verify finds them all.
        """
        shard, row = self.locate(index)
        path = self.paths[shard]
        for prefix in (f"{path}: ", f"frame {row}: "):  # the reader's own naming, said once here
            what = what.removeprefix(prefix)
        where = "" if self.split is None else f" (split {self.split}, frame {index} of {len(self)})"
        folder = "its shard folder" if self.root is None else str(self.root)
        return DataError(f"{path}: frame {row}{where}: {' '.join(what.split())}; "
                         f"run onebev-verify {folder} to check the whole benchmark")

    def mean_mask(self) -> np.ndarray:
        """Per-pixel mean of every class's mask over the split, (C, X, Y) float32: the prior baseline."""
        total = None
        for index in range(len(self)):
            bev = self.bev(index)
            total = bev.astype(np.float64) if total is None else total + bev
        if total is None:
            raise DataError(f"no frames in {', '.join(map(str, self.paths)) or 'the split'}")
        return (total / len(self)).astype(np.float32)

    def _reader(self, shard: int) -> ShardReader:
        # ShardReader reopens its file in a forked worker by itself; it only has to exist.
        if shard not in self._readers:
            self._readers[shard] = ShardReader(self.paths[shard])
        return self._readers[shard]

    def _read(self, shard: int, row: int, method: Callable[[ShardReader, int], Any]) -> Any:
        """``method(reader, row)`` on the shard's reader; a damaged or short shard is a :meth:`broken_frame`."""
        reader, index = self._reader(shard), self._starts[shard] + row
        try:
            return method(reader, row)
        except DataError as error:
            raise self.broken_frame(index, str(error)) from None
        except IndexError:  # the shard holds fewer frames than the manifest lists
            listed = self._starts[shard + 1] - self._starts[shard]
            raise self.broken_frame(index, f"the shard holds {len(reader)} frames, the manifest lists {listed}") \
                from None

    def _augment(self, image: np.ndarray, bev: np.ndarray, index: int) -> tuple[np.ndarray, np.ndarray]:
        if not (self.shift_augment or self.mirror_augment):
            return image, bev
        rng = np.random.default_rng([self.seed, self.epoch, index])
        if self.shift_augment:
            image, bev = circular_shift(image, bev, int(rng.integers(4)))
        if self.mirror_augment and rng.random() < 0.5:
            image, bev = mirror(image, bev)
        return image, bev


def collate(samples: Sequence[dict[str, object]]) -> dict[str, torch.Tensor]:
    """Stack samples: images (B, 3, H, W) float32 on the 0..255 scale, bev (B, C, X, Y) float32 {0, 1}."""
    return {
        "image": torch.stack([s["image"] for s in samples]).float(),
        "bev": torch.stack([s["bev"] for s in samples]).float(),
        "index": torch.tensor([s["index"] for s in samples], dtype=torch.int64),
    }


def worker_init(_worker_id: int) -> None:
    """DataLoader worker set-up: one cv2 thread per worker, as workers already run in parallel."""
    cv2.setNumThreads(1)


def shard_loader(dataset: Dataset, *, batch_size: int, num_workers: int, sampler: Sampler | None = None,
                 pin_memory: bool = False) -> DataLoader:
    """A DataLoader of collated shard samples whose workers are forked from a clean forkserver process.

    A worker forked from the calling process inherits its thread pools (OpenCV's, OpenMP's) in whatever
    state they were: once cv2 has run threaded in the caller, ``cv2.setNumThreads`` in such a worker
    can wait forever on a condition variable no thread will signal. The forkserver, which preloads this
    module, never ran any of that work, so its children start clean and still start fast.
    """
    context = None
    if num_workers > 0:
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([__name__])
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers, collate_fn=collate,
                      worker_init_fn=worker_init, pin_memory=pin_memory, multiprocessing_context=context)


def worker_error_message(error: Exception) -> str:
    """The original one-line message of an error re-raised from a DataLoader worker.

    PyTorch re-raises a worker's exception with its whole traceback as the message; the user
    needs only its last line, e.g. ``DataError: OUT/train/shard-00000.h5 frame 3: ...``.
    """
    lines = [line for line in str(error).splitlines() if line.strip()]
    if len(lines) > 1 and "Traceback" in str(error):
        last = lines[-1]
        name, _, message = last.partition(": ")
        return message if message and " " not in name else last
    return str(error)
