"""nuScenes as a data source of the build pipeline: the key frames of the chosen splits -> nuScenes-360.

The devkit tables are loaded once, in the main process, by :class:`NuScenesSource`; the plan it
returns carries everything a worker needs (absolute image paths, the calibrated rig, the LIDAR_TOP
pose), so a pickled source that reaches a worker drops the tables and keeps only the root and
options. Labels come from the map expansion rasterizer (``stitcher.sources.nuscenes_map``).
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from importlib import metadata
from itertools import islice
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.splits import create_splits_scenes
from pyquaternion import Quaternion

from stitcher.classes import NUSCENES_CAMERAS, NUSCENES_CLASS_LAYERS, NUSCENES_CLASSES, NUSCENES_OBJECT_CLASSES
from stitcher.errors import BadFrameError, ConfigError, DataError
from stitcher.sources.base import NUSCENES_BEV, DataSource, FrameRef
from stitcher.sources.nuscenes_map import MapGeometryError, MapRepairs, rasterizer_for
from stitcher.sources.nuscenes_objects import ObjectLabels, frame_boxes, rasterize_boxes
from stitcher.stitching.camera import Rig, RigPool

# Splits each release holds (docs/shards.md names only these five).
VERSION_SPLITS = {
    "v1.0-trainval": ("train", "val"),
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-test": ("test",),
}
TABLES = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
LIDAR_CHANNEL = "LIDAR_TOP"


class _LabelKey(NamedTuple):
    """What a worker needs for one frame's label: the map, the lidar pose and (map+objects) the boxes."""

    location: str
    lidar2global: tuple[tuple[float, ...], ...]
    boxes: np.ndarray | None  # frame_boxes rows, None for map-only labels


def _pose_matrix(record: Mapping[str, Any]) -> np.ndarray:
    """4x4 homogeneous transform of a nuScenes ``translation`` + ``rotation`` (w, x, y, z) record."""
    matrix = np.eye(4)
    matrix[:3, :3] = Quaternion(record["rotation"]).rotation_matrix
    matrix[:3, 3] = record["translation"]
    return matrix


def _check_layout(root: Path, version: str) -> None:
    """Raise ConfigError for an unknown version, else DataError naming the first missing piece of
    ``<root>/<version>/<table>.json``."""
    if version not in VERSION_SPLITS:
        raise ConfigError("version", version, f"unknown nuScenes version (choose from {', '.join(VERSION_SPLITS)})")
    if not root.is_dir():
        raise DataError(f"{root}: not a directory")
    table_root = root / version
    if not table_root.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "scene.json").is_file())
        raise DataError(f"{table_root}: no such version folder (found: {', '.join(found) or 'none'})")
    for table in TABLES:
        if not (table_root / f"{table}.json").is_file():
            raise DataError(f"{table_root / f'{table}.json'}: missing nuScenes table")


def _unreadable_table(table_root: Path) -> Path | None:
    """The first table JSON that does not parse (only called after the devkit failed to load)."""
    for table in TABLES:
        path = table_root / f"{table}.json"
        try:
            with open(path, encoding="utf-8") as handle:
                json.load(handle)
        except (OSError, ValueError):
            return path
    return None


def _load_devkit(root: Path, version: str) -> NuScenes:
    """``NuScenes(version, root)`` with its failures turned into one-line DataErrors."""
    try:
        return NuScenes(version=version, dataroot=str(root), verbose=False)
    except (OSError, ValueError, KeyError, IndexError, TypeError, AssertionError) as error:
        culprit = _unreadable_table(root / version) or root / version
        detail = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise DataError(f"{culprit}: nuScenes tables do not load ({detail})") from None


class _RigPool:
    """One :class:`Rig` object per distinct calibration, so lookup tables are keyed once per rig."""

    def __init__(self) -> None:
        self._by_tokens: dict[tuple, Rig] = {}
        self._distinct = RigPool()

    def get(self, nusc, cameras: Sequence[Mapping[str, Any]]) -> Rig:
        """The rig of six camera ``sample_data`` records (C1..C6), from their calibrated_sensor rows."""
        key = tuple((sd["calibrated_sensor_token"], sd["width"], sd["height"]) for sd in cameras)
        if key not in self._by_tokens:
            records = {c: nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                       for c, sd in zip(NUSCENES_CAMERAS, cameras)}
            sizes = {c: (sd["width"], sd["height"]) for c, sd in zip(NUSCENES_CAMERAS, cameras)}
            rig = Rig.from_nuscenes(records, sizes)
            # Scenes of one log repeat the same calibration under new tokens: share one object.
            self._by_tokens[key] = self._distinct.get(rig)
        return self._by_tokens[key]


class NuScenesSource(DataSource):
    """The nuScenes-360 benchmark: six-camera key frames of a nuScenes root plus map labels.

    Args:
        root: nuScenes data root (holds ``<version>/``, ``samples/``, ``maps/expansion/``).
        version: ``v1.0-trainval``, ``v1.0-mini`` or ``v1.0-test``.
        drivable_area: ``layer`` (the devkit's drivable_area layer, as the released dataset) or
            ``segments`` (road_segment + lane, as the paper's text).
        objects: the object options of a class set with objects (``object_labels``): then
            ``NUSCENES_OBJECT_CLASSES`` are appended, made from the key frame's annotated boxes as
            ``objects`` selects (``stitcher.sources.nuscenes_objects``); None for the six map classes.

    Raises:
        ConfigError: naming the refused ``version`` or ``drivable_area``.
        DataError: naming the missing or unreadable folder/table.
    """

    dataset = "nuscenes-360"
    classes = NUSCENES_CLASSES
    bev_grid = NUSCENES_BEV

    def __init__(self, root: str | os.PathLike, version: str, *, drivable_area: str = "layer",
                 objects: ObjectLabels | None = None):
        if drivable_area not in NUSCENES_CLASS_LAYERS:
            raise ConfigError("drivable_area", drivable_area, f"choose from {', '.join(NUSCENES_CLASS_LAYERS)}")
        self.root = Path(root).absolute()
        self.version = version
        self.drivable_area = drivable_area
        self.objects = objects
        if objects is not None:
            self.classes = NUSCENES_CLASSES + NUSCENES_OBJECT_CLASSES
        self.map_repairs: dict[str, MapRepairs] = {}  # per location in use, known once planned
        _check_layout(self.root, version)
        self._nusc = _load_devkit(self.root, version)

    def __getstate__(self) -> dict[str, Any]:
        # Workers only rasterise labels: never ship the (GB-sized on trainval) tables to them.
        return {**self.__dict__, "_nusc": None}

    def default_splits(self) -> tuple[str, ...]:
        return VERSION_SPLITS[self.version]

    def plan(self, splits: Sequence[str], limit: int | None = None) -> dict[str, list[FrameRef]]:
        """Key frames of each split, scenes in the split's order and samples in time order.

        Raises ConfigError for a split the version lacks, DataError for a key frame without all six
        cameras and LIDAR_TOP, or a map expansion file missing or unreadable for a location in use. Each
        map in use is loaded here once, so a broken map stops the build before any frame and the polygons
        repaired at load (``map_repairs``) are known to the manifest and the summary.
        """
        if self._nusc is None:
            raise DataError("NuScenesSource.plan() needs the tables, which are not shipped to workers")
        scene_names = create_splits_scenes()
        for split in splits:
            if split not in self.default_splits():
                raise ConfigError("splits", split, f"not a split of {self.version} "
                                                   f"(choose from {', '.join(self.default_splits())})")
        samples_by_scene: dict[str, list[dict]] = defaultdict(list)
        for sample in self._nusc.sample:
            samples_by_scene[sample["scene_token"]].append(sample)
        rigs = _RigPool()
        plan = {}
        for split in splits:
            key_frames = islice(self._key_frames(scene_names[split], samples_by_scene), limit)
            plan[split] = [self._frame(split, scene, location, sample, rigs) for scene, location, sample in key_frames]
        locations = sorted({frame.label_key.location for frames in plan.values() for frame in frames})
        self.map_repairs = {location: rasterizer_for(self.root, location, self.drivable_area).repairs
                            for location in locations}
        return plan

    def _key_frames(self, names: Sequence[str], samples_by_scene: Mapping[str, list[dict]]
                    ) -> Iterator[tuple[str, str, dict]]:
        """(scene name, map location, sample) of the named scenes present here, samples in time order."""
        scenes_by_name = {scene["name"]: scene for scene in self._nusc.scene}
        for name in names:
            scene = scenes_by_name.get(name)
            if scene is None:
                continue  # a root may hold part of a split (mini, a partial download)
            location = self._nusc.get("log", scene["log_token"])["location"]
            for sample in sorted(samples_by_scene[scene["token"]], key=lambda s: s["timestamp"]):
                yield name, location, sample

    def _frame(self, split: str, scene: str, location: str, sample: dict, rigs: _RigPool) -> FrameRef:
        """One key frame's FrameRef, its rig taken from ``rigs``."""
        missing = [c for c in (*NUSCENES_CAMERAS, LIDAR_CHANNEL) if c not in sample["data"]]
        if missing:
            raise DataError(f"{self.root / self.version / 'sample_data.json'}: sample {sample['token']} "
                            f"has no key frame for {', '.join(missing)}")
        cams = [self._nusc.get("sample_data", sample["data"][c]) for c in NUSCENES_CAMERAS]
        rig = rigs.get(self._nusc, cams)
        lidar = self._nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
        lidar2global = (_pose_matrix(self._nusc.get("ego_pose", lidar["ego_pose_token"]))
                        @ _pose_matrix(self._nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])))
        boxes = None
        if self.objects is not None:
            boxes = frame_boxes([self._nusc.get("sample_annotation", t) for t in sample["anns"]], self.objects)
        return FrameRef(
            split=split, frame_id=sample["token"], scene=scene, timestamp=int(sample["timestamp"]),
            image_paths=tuple(str(self.root / sd["filename"]) for sd in cams), rig=rig,
            label_key=_LabelKey(location, tuple(map(tuple, lidar2global.tolist())), boxes),
        )

    def labels(self, frame: FrameRef) -> np.ndarray:
        """(C, 200, 200) uint8 label of the frame's 100 m patch around LIDAR_TOP (docs/bev.md).

        The six map classes, then (map+objects) the object classes in the same grid. A map record
        shapely fails on near the patch is this frame's BadFrameError (``skip_bad`` skips it).
        """
        location, lidar2global, boxes = frame.label_key
        pose = np.asarray(lidar2global)
        try:
            labels = rasterizer_for(str(self.root), location, self.drivable_area).labels(pose)
        except MapGeometryError as error:
            raise BadFrameError(frame.frame_id, str(error)) from None
        if boxes is None:
            return labels
        return np.concatenate([labels, rasterize_boxes(boxes, pose)])

    def describe(self) -> dict[str, Any]:
        described = {"name": "nuscenes", "root": str(self.root), "version": self.version,
                     "drivable_area": self.drivable_area,
                     "devkit": f"nuscenes-devkit {metadata.version('nuscenes-devkit')}"}
        if self.objects is not None:  # absent for map-only builds, whose manifest stays as it was
            described["objects"] = self.objects.describe()
        repaired = {location: repairs.to_json() for location, repairs in self.map_repairs.items()
                    if repairs.count() or repairs.dropped}
        if repaired:  # absent where every map in use is valid, so those manifests stay as they were
            described["map_repairs"] = repaired
        return described

    def notes(self) -> list[str]:
        """One line per map location in use that held invalid polygons."""
        lines = []
        for location, repairs in self.map_repairs.items():
            if repairs.count():
                per_layer = ", ".join(f"{layer} {n}" for layer, n in sorted(repairs.repaired.items()))
                lines.append(f"map {location}: repaired {repairs.count()} invalid polygons ({per_layer})")
            for layer, tokens in sorted(repairs.dropped.items()):
                lines.append(f"map {location}: left out {len(tokens)} {layer} polygons that cannot be repaired "
                             f"(record {', '.join(tokens)})")
        return lines
