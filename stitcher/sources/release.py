"""The authors' released benchmarks (NuScenes-360, DeepAccident-360) as a data source: import, not rebuild.

Release layout (OneBEV README and ``tools/create_pkl/create_data.py``)::

    <root>/<split>/<stem>.jpg                      600x9600 panoramas, stitched by the authors
    <root>/bev/<stem>.h5                           dataset ``labels``: (C, 200, 200) integers 0/1
    <root>/<prefix>_infos_<split>_mmengine.pkl     {"metainfo": {"map_classes": [...]}, "data_list": [...]}

with prefix ``nusc`` or ``deep``, and stem = the sample timestamp (NuScenes-360) or
``<scenario_type>-<scenario>_<NNN>`` (DeepAccident-360). The labels are already in our ``bev`` axis
order (the authors transpose ``get_map_mask`` as we do) and class order.

The panorama bytes go into the shards unchanged: only the JPEG header (600x9600, 3 channels) and the
end-of-image marker are checked, nothing is decoded, so an import runs at disk speed. The authors'
stitcher is the ``paper`` geometry written as JPEG quality 95: since the bytes are copied, these are facts
of the release (:class:`ReleaseSource`'s ``geometry``, ``codec`` and ``quality``), which the manifest records.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import h5py
import numpy as np

from stitcher.classes import DEEPACCIDENT_CLASSES, NUSCENES_CLASSES
from stitcher.errors import BadFrameError, ConfigError, DataError
from stitcher.formats import safe_pickle
from stitcher.formats.h5deflate import deflate_layout, inflate
from stitcher.formats.inputs import read_bytes
from stitcher.formats.jpeg import read_jpeg_frame
from stitcher.sources.base import DEEPACCIDENT_BEV, NUSCENES_BEV, BevGrid, DataSource, FrameRef
from stitcher.stitching.geometry import Geometry, PaperGeometry
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH

SPLITS = ("train", "val", "test")
PANORAMA_SUFFIX = ".jpg"
LABEL_FOLDER, LABEL_SUFFIX, LABEL_DATASET = "bev", ".h5", "labels"
# The release does not say which nuScenes scene a timestamp belongs to.
UNKNOWN_SCENE = "unknown"
_DEEPACCIDENT_STEM = re.compile(r"^(?P<type>[^-/]+)-(?P<scenario>[^/]+)_(?P<number>\d+)$")


@dataclass(frozen=True)
class ReleaseLayout:
    """What differs between the two releases: the file prefix, the classes and the label grid."""

    dataset: str
    prefix: str
    classes: tuple[str, ...]
    bev_grid: BevGrid

    def info_name(self, split: str) -> str:
        """File name of a split's info pickle, e.g. ``nusc_infos_val_mmengine.pkl``."""
        return f"{self.prefix}_infos_{split}_mmengine.pkl"


LAYOUTS = {
    "nuscenes-360": ReleaseLayout("nuscenes-360", "nusc", NUSCENES_CLASSES, NUSCENES_BEV),
    "deepaccident-360": ReleaseLayout("deepaccident-360", "deep", DEEPACCIDENT_CLASSES, DEEPACCIDENT_BEV),
}


class ReleaseKey(NamedTuple):
    """A release frame's two files (``FrameRef.label_key``)."""

    panorama: str
    labels: str


def frame_identity(dataset: str, stem: str) -> tuple[str, int] | None:
    """(scene, timestamp) a release file stem stands for, or None if the stem is not of that release's form.

    NuScenes-360: the stem is the sample timestamp in microseconds, the scene is unknown.
    DeepAccident-360: ``<scenario_type>-<scenario>_<NNN>`` -> scene ``<scenario_type>/<scenario>``, frame NNN.
    """
    if dataset == "nuscenes-360":
        return (UNKNOWN_SCENE, int(stem)) if stem.isascii() and stem.isdigit() else None
    match = _DEEPACCIDENT_STEM.match(stem)
    if match is None:
        return None
    return f"{match['type']}/{match['scenario']}", int(match["number"])


def _detect_layout(root: Path) -> ReleaseLayout:
    """The release whose info pickles ``root`` holds; DataError when none or both are there."""
    found = [layout for layout in LAYOUTS.values()
             if any((root / layout.info_name(split)).is_file() for split in SPLITS)]
    if len(found) != 1:
        what = "info pickles of both releases" if found else "no *_infos_<split>_mmengine.pkl"
        raise DataError(f"{root}: {what}; name its dataset ({' or '.join(LAYOUTS)})")
    return found[0]


class ReleaseSource(DataSource):
    """A downloaded NuScenes-360 or DeepAccident-360 folder, read as planned frames of the build pipeline.

    Args:
        root: the release folder (``train/``, ``val/``, ``bev/`` and the info pickles).
        dataset: ``nuscenes-360`` or ``deepaccident-360``; None picks the one whose info pickles exist.

    Raises:
        ConfigError: an unknown ``dataset``.
        DataError: naming the folder.
    """

    # The build options the release fixes: the authors' stitcher is the paper geometry, written by
    # cv2.imwrite at its default JPEG quality, and an import copies those bytes.
    geometry: ClassVar[Geometry] = PaperGeometry()
    codec: ClassVar[str] = "jpeg"
    quality: ClassVar[int] = 95

    def __init__(self, root: str | os.PathLike, dataset: str | None = None):
        self.root = Path(root).absolute()
        if not self.root.is_dir():
            raise DataError(f"{self.root}: not a directory")
        if dataset is not None and dataset not in LAYOUTS:
            raise ConfigError("dataset", dataset, f"choose from {', '.join(LAYOUTS)}")
        self.layout = LAYOUTS[dataset] if dataset else _detect_layout(self.root)
        self.dataset = self.layout.dataset
        self.classes = self.layout.classes
        self.bev_grid = self.layout.bev_grid

    def default_splits(self) -> tuple[str, ...]:
        splits = tuple(split for split in SPLITS if (self.root / split).is_dir())
        if not splits:
            raise DataError(f"{self.root}: no {', '.join(s + '/' for s in SPLITS)} folder of panoramas")
        return splits

    def plan(self, splits: Sequence[str], limit: int | None = None) -> dict[str, list[FrameRef]]:
        """Every panorama of each split folder, in scene then time order (first ``limit`` per split).

        Raises ConfigError for an unknown split; DataError for a missing folder or info pickle, a class
        list other than ours, or a file name that is not of the release's form.
        """
        plan = {}
        for split in splits:
            if split not in SPLITS:
                raise ConfigError("splits", split, f"a release has the splits {', '.join(SPLITS)}")
            folder = self.root / split
            if not folder.is_dir():
                raise DataError(f"{folder}: missing split folder of the release")
            self._check_classes(split)
            frames = sorted((self._frame(split, path) for path in folder.iterdir()
                             if path.suffix == PANORAMA_SUFFIX), key=lambda f: (f.scene, f.timestamp, f.frame_id))
            plan[split] = frames[:limit]
        return plan

    def _check_classes(self, split: str) -> None:
        """The split's info pickle must name our classes in our order (``metainfo.map_classes``)."""
        path = self.root / self.layout.info_name(split)
        info = safe_pickle.load(path)
        metainfo = info.get("metainfo") if isinstance(info, dict) else None
        classes = metainfo.get("map_classes") if isinstance(metainfo, dict) else None
        if not isinstance(classes, (list, tuple)) or list(classes) != list(self.classes):
            raise DataError(f"{path}: metainfo.map_classes is {classes!r}, expected the {self.dataset} classes "
                            f"{list(self.classes)} in this order")

    def _frame(self, split: str, path: Path) -> FrameRef:
        identity = frame_identity(self.dataset, path.stem)
        if identity is None:
            form = "<timestamp>" if self.dataset == "nuscenes-360" else "<scenario_type>-<scenario>_<NNN>"
            raise DataError(f"{path}: file name is not {form}{PANORAMA_SUFFIX} as in a {self.dataset} release")
        scene, timestamp = identity
        labels = self.root / LABEL_FOLDER / f"{path.stem}{LABEL_SUFFIX}"
        return FrameRef(split=split, frame_id=path.stem, scene=scene, timestamp=timestamp,
                        image_paths=(str(path),), rig=None, label_key=ReleaseKey(str(path), str(labels)))

    def panorama(self, frame: FrameRef) -> bytes:
        """The release's JPEG bytes, unchanged, after checking its header says 600x9600 colour and it is complete."""
        path = frame.label_key.panorama
        try:
            data = read_bytes(path, "panorama")
            header = read_jpeg_frame(data, path)
        except DataError as error:
            raise BadFrameError(frame.frame_id, str(error)) from None
        if (header.height, header.width, header.components) != (PANO_HEIGHT, PANO_WIDTH, 3):
            raise BadFrameError(frame.frame_id, f"{path}: panorama is {header.width}x{header.height} with "
                                                f"{header.components} channels, expected {PANO_WIDTH}x{PANO_HEIGHT} colour")
        return data

    def labels(self, frame: FrameRef) -> np.ndarray:
        """The h5 ``labels`` (C, 200, 200) of integers 0/1, checked and cast to uint8."""
        path = frame.label_key.labels
        expected = (len(self.classes), *self.bev_grid.size)
        try:
            with h5py.File(path, "r", locking=False) as file:
                if LABEL_DATASET not in file:
                    raise BadFrameError(frame.frame_id, f"{path}: no {LABEL_DATASET!r} dataset "
                                                        f"(has: {', '.join(file) or 'nothing'})")
                stored = file[LABEL_DATASET]
                if stored.shape != expected or stored.dtype.kind not in "biu":
                    raise BadFrameError(frame.frame_id, f"{path}: labels are {stored.dtype} {stored.shape}, "
                                                        f"expected integers of shape {expected}")
                layout = deflate_layout(stored)
                labels = stored[()] if layout is None else None
            if layout is not None:  # the file is closed: zlib reads it, faster than HDF5's own filter
                labels = inflate(path, layout)
        except FileNotFoundError:
            raise BadFrameError(frame.frame_id, f"{path}: missing label file") from None
        except (OSError, ValueError) as error:
            raise BadFrameError(frame.frame_id, f"{path}: not a readable HDF5 file ({error})") from None
        return binary_labels(labels, frame.frame_id, path)

    def describe(self) -> dict[str, Any]:
        return {"name": "release", "dataset": self.dataset, "root": str(self.root)}


def binary_labels(labels: np.ndarray, frame_id: str, path: str) -> np.ndarray:
    """Integer or bool ``labels`` as uint8 after checking every value is 0 or 1.

    Raises:
        BadFrameError: naming the frame and the file, with the range of values found.
    """
    # Seen as unsigned, a negative value is huge, so the maximum alone tells 0/1 labels.
    if labels.dtype != np.bool_ and labels.view(f"u{labels.dtype.itemsize}").max(initial=0) > 1:
        raise BadFrameError(frame_id, f"{path}: label values must be 0 or 1, found {labels.min()}..{labels.max()}")
    return labels.astype(np.uint8)
