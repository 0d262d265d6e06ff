"""DeepAccident as a data source of the build pipeline: every ego_vehicle frame -> DeepAccident-360.

The raw layout is read by ``stitcher.sources.deepaccident_layout``: split files, the frames of each
scenario, and per frame six camera images, a calib pickle and a top-down CARLA instance image
(``BEV_instance_camera``, key ``data``) whose channel 2 is the semantic tag.

The plan reads every calib file (with the restricted unpickler) and shares one :class:`Rig` object
among frames whose calibrations are one rig up to noise (:class:`stitcher.stitching.camera.RigPool`: the real
files are recomputed per frame in float32), so the pipeline builds one lookup table per distinct rig.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from stitcher.classes import DEEPACCIDENT_CLASSES, DEEPACCIDENT_TAGS
from stitcher.errors import BadFrameError, CalibrationError, DataError
from stitcher.formats.codec import decode_image
from stitcher.sources.base import DEEPACCIDENT_BEV, DataSource, FrameRef
from stitcher.sources.deepaccident_layout import AGENT, DeepAccidentLayout, Frame, read_bev_image
from stitcher.sources.deepaccident_rig import RIG_CONVENTIONS, read_calib
from stitcher.stitching.camera import Rig, RigPool
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import Geometry, PaperGeometry

DEFAULT_SPLITS = ("train", "val")
BEV_SIZE = 200
# Class index of every uint8 tag value, or len(classes) for the tags that are not kept.
_TAG_TO_CLASS = np.full(256, len(DEEPACCIDENT_TAGS), dtype=np.uint8)
_TAG_TO_CLASS[list(DEEPACCIDENT_TAGS)] = np.arange(len(DEEPACCIDENT_TAGS))


class BevKey(NamedTuple):
    """What :meth:`DeepAccidentSource.labels` needs of a frame (``FrameRef.label_key``).

    ``calib_problem`` is set when the frame's calib could not be read at planning time: the frame
    keeps its place in the plan (so ``skip_bad`` can record it) with a stand-in rig, and its
    label raises this problem, so no panorama of it is written.
    """

    bev_path: str
    calib_problem: str | None = None


def bev_labels(image: np.ndarray) -> np.ndarray:
    """(17, 200, 200) uint8 one-hot label of a square (W, W, 3 or 4) BEV_instance_camera image.

    The reference processing (crop ``np.int32(np.linspace(W*0.1, W*0.9, 2))`` on both axes, rotate
    90 degrees clockwise, one-hot the 17 kept tags of channel 2, nearest resize to 200x200) with
    the resize done once on the tag channel: nearest-neighbour picks the same source pixel for
    every channel, so this equals one-hot-then-resize. Result: row 0 = the vehicle's left edge,
    column 199 = the far forward edge (forward up in the raw image, as the synthetic data writes it).
    """
    start, end = np.int32(np.linspace(image.shape[0] * 0.1, image.shape[0] * 0.9, 2))
    tags = cv2.rotate(np.ascontiguousarray(image[start:end, start:end, 2]), cv2.ROTATE_90_CLOCKWISE)
    tags = cv2.resize(tags, (BEV_SIZE, BEV_SIZE), interpolation=cv2.INTER_NEAREST)
    classes = _TAG_TO_CLASS[tags]
    return (classes[None] == np.arange(len(DEEPACCIDENT_TAGS), dtype=np.uint8)[:, None, None]).view(np.uint8)


class DeepAccidentSource(DataSource):
    """The DeepAccident-360 benchmark: the ego vehicle's six cameras and BEV semantic labels.

    Args:
        root: DeepAccident data root (``<scenario_type>/`` folders; split files in it or in its
            ``split_txt_files/``).
        geometry: the stitching geometry; its ``rig_convention`` picks the rig built from the calib
            files (``paper``: the authors' stitcher inputs, ``calibrated``: true camera->ego poses, see
            ``stitcher.sources.deepaccident_rig``), tagged so that no other geometry stitches it.
        cameras: the cameras the build stitches (None: all of them); a dropped camera's images
            are never opened, not even for its size.

    Raises:
        DataError: naming the missing root.
    """

    dataset = "deepaccident-360"
    classes = DEEPACCIDENT_CLASSES
    bev_grid = DEEPACCIDENT_BEV

    def __init__(self, root: str | os.PathLike, *, geometry: Geometry = PaperGeometry(),
                 cameras: CameraSubset | None = None):
        self.layout = DeepAccidentLayout(root)
        self.root = self.layout.root
        self.cameras = cameras
        self.rig = geometry.rig_convention
        self._make_rig = RIG_CONVENTIONS[self.rig]

    def default_splits(self) -> tuple[str, ...]:
        return DEFAULT_SPLITS

    def plan(self, splits: Sequence[str], limit: int | None = None) -> dict[str, list[FrameRef]]:
        """Every ego_vehicle frame of each split: scenarios in split-file order, frames by number.

        Raises ConfigError for an unknown split; DataError for a missing or malformed split file, a
        listed scenario without a label folder, an unexpected file in a label folder, unreadable images
        in every frame (the image size comes from the first readable frame) or a scenario none of whose
        calib files can be read.
        """
        listed = {split: self.layout.frames(split, limit) for split in splits}
        sizes = self._image_sizes([frame for frames in listed.values() for frame in frames])
        rigs = RigPool()
        return {split: self._frame_refs(split, frames, sizes, rigs) for split, frames in listed.items()}

    def _image_sizes(self, frames: Sequence[Frame]) -> list[tuple[int, int]]:
        """(width, height) of each camera, C1..C6, from the first frame whose (kept) images decode.

        Later frames are held to these sizes when stitched; a frame with a broken image is left
        for the build to report (or skip), so it does not stop the plan. A dropped camera, never
        stitched, is given the first kept camera's size.
        """
        first_error = None
        for frame in frames:
            paths = self.layout.image_paths(frame)
            kept = self.cameras.kept if self.cameras is not None else range(len(paths))
            try:
                sizes = {index: decode_image(paths[index]).shape[1::-1] for index in kept}
                return [tuple(sizes.get(index, sizes[kept[0]])) for index in range(len(paths))]
            except DataError as error:
                first_error = first_error or error
        raise first_error or DataError(f"{self.root}: no frames listed")

    # ---- planning ------------------------------------------------------------------------------

    def _rig(self, calib_path: Path, sizes: Sequence[tuple[int, int]], rigs: RigPool) -> Rig:
        """The rig of one calib file, from ``rigs`` (one Rig object, so one table, per distinct rig)."""
        try:
            return rigs.get(replace(self._make_rig(read_calib(calib_path), sizes), convention=self.rig))
        except CalibrationError as error:
            raise DataError(f"{calib_path}: {error}") from None

    def _frame_refs(self, split: str, frames: Sequence[Frame], sizes: Sequence[tuple[int, int]],
                    rigs: RigPool) -> list[FrameRef]:
        """FrameRefs of a split's frames; a frame with a bad calib gets its scenario's rig as a stand-in."""
        calibs: list[tuple[Rig | None, str | None]] = []
        stand_ins: dict[str, Rig] = {}
        for frame in frames:
            try:
                rig = self._rig(self.layout.calib_path(frame), sizes, rigs)
            except DataError as error:
                calibs.append((None, str(error)))
                continue
            calibs.append((rig, None))
            stand_ins.setdefault(frame.scene, rig)
        refs = []
        for frame, (rig, problem) in zip(frames, calibs):
            if rig is None:
                rig = stand_ins.get(frame.scene)
                if rig is None:  # no calib of the scenario reads: not a one-frame fault
                    raise DataError(problem)
            refs.append(FrameRef(
                split=split, frame_id=frame.frame_id, scene=frame.scene, timestamp=frame.number,
                image_paths=self.layout.image_paths(frame), rig=rig,
                label_key=BevKey(str(self.layout.bev_path(frame)), problem),
            ))
        return refs

    # ---- per frame -----------------------------------------------------------------------------

    def labels(self, frame: FrameRef) -> np.ndarray:
        """(17, 200, 200) uint8 label of the frame (:func:`bev_labels`); BadFrameError naming the file."""
        key: BevKey = frame.label_key
        if key.calib_problem is not None:
            raise BadFrameError(frame.frame_id, key.calib_problem)
        try:
            return bev_labels(read_bev_image(key.bev_path))
        except DataError as error:
            raise BadFrameError(frame.frame_id, str(error)) from None

    def describe(self) -> dict[str, Any]:
        return {"name": "deepaccident", "root": str(self.root), "agent": AGENT, "rig": self.rig}

