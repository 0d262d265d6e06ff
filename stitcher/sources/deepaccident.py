"""DeepAccident as a data source of the build pipeline: every ego_vehicle frame -> DeepAccident-360.

Raw layout (spec/datasets.md section 3): ``<root>/<split>.txt`` lists ``<scenario_type> <scenario>``
per line; the frames of a scenario are the files of ``<type>/ego_vehicle/label/<scenario>/``, named
``<scenario>_<NNN>.txt``; each frame has six ``Camera_*/<scenario>/<frame>.jpg`` images, a calib
``calib/<scenario>/<frame>.pkl`` and a top-down CARLA instance image
``BEV_instance_camera/<scenario>/<frame>.npz`` (key ``data``) whose channel 2 is the semantic tag.

The plan reads every calib file (with the restricted unpickler) and shares one :class:`Rig` object
among frames with equal calibration, so the pipeline builds one lookup table per distinct rig.
"""

from __future__ import annotations

import os
import re
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from stitcher.camera import Rig
from stitcher.classes import DEEPACCIDENT_CAMERAS, DEEPACCIDENT_CLASSES, DEEPACCIDENT_TAGS
from stitcher.codec import decode_image
from stitcher.errors import BadFrameError, CalibrationError, DataError
from stitcher.sources.base import DataSource, FrameRef
from stitcher.sources.grids import DEEPACCIDENT_BEV
from stitcher.sources.deepaccident_rig import RIG_CONVENTIONS, read_calib

SPLIT_FILES = {"train": "train.txt", "val": "val.txt", "test": "test.txt",
               "mini_train": "train_mini.txt", "mini_val": "val_mini.txt"}
DEFAULT_SPLITS = ("train", "val")
AGENT = "ego_vehicle"  # OneBEV uses the ego vehicle's frames only, not the other four agents
IMAGE_SUFFIX = ".jpg"
BEV_SIZE = 200
# Class index of every uint8 tag value, or len(classes) for the tags that are not kept.
_TAG_TO_CLASS = np.full(256, len(DEEPACCIDENT_TAGS), dtype=np.uint8)
_TAG_TO_CLASS[list(DEEPACCIDENT_TAGS)] = np.arange(len(DEEPACCIDENT_TAGS))


class BevKey(NamedTuple):
    """What :meth:`DeepAccidentSource.labels` needs of a frame (``FrameRef.label_key``).

    ``calib_problem`` is set when the frame's calib could not be read at planning time: the frame
    keeps its place in the plan (so ``--skip-bad`` can record it) with a stand-in rig, and its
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


def read_split_file(path: Path) -> list[tuple[str, str]]:
    """(scenario_type, scenario) per non-blank line of a split file (``train.txt``, ...).

    Raises:
        DataError: naming the file when it is missing, unreadable or has a malformed line.
    """
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise DataError(f"{path}: missing DeepAccident split file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"{path}: cannot read split file ({error})") from None
    scenarios = []
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 2:
            raise DataError(f"{path}: line {number} is {line.strip()!r}, expected '<scenario_type> <scenario>'")
        scenarios.append((fields[0], fields[1]))
    return scenarios


def read_bev_image(path: str | os.PathLike) -> np.ndarray:
    """The ``data`` array of a BEV_instance_camera ``.npz``: (W, W, 3 or 4) uint8.

    Raises:
        DataError: naming the file when it is missing, corrupt, lacks ``data`` or has another shape.
    """
    try:
        with np.load(path, allow_pickle=False) as archive:
            if "data" not in archive.files:
                raise DataError(f"{path}: BEV npz has no 'data' array (found: {', '.join(archive.files) or 'none'})")
            data = archive["data"]
    except FileNotFoundError:
        raise DataError(f"{path}: missing BEV image") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        raise DataError(f"{path}: not a readable npz ({type(error).__name__}: {error})") from None
    if data.dtype != np.uint8 or data.ndim != 3 or data.shape[0] != data.shape[1] or data.shape[2] not in (3, 4) \
            or data.shape[0] < 2:
        raise DataError(f"{path}: BEV image is {data.dtype} {data.shape}, expected a square (W, W, 3 or 4) uint8 array")
    return data


class _Frame(NamedTuple):
    """One listed frame before its rig is known."""

    scenario_type: str
    scenario: str
    stem: str  # <scenario>_<NNN>
    number: int


class DeepAccidentSource(DataSource):
    """The DeepAccident-360 benchmark: the ego vehicle's six cameras and BEV semantic labels.

    Args:
        root: DeepAccident data root (split files and ``<scenario_type>/`` folders).
        rig: ``paper`` (the authors' stitcher inputs) or ``calibrated`` (true camera->ego poses), see
            ``stitcher.sources.deepaccident_rig``. Pick the one matching ``--geometry``.

    Raises:
        DataError: naming the option or the missing root.
    """

    dataset = "deepaccident-360"
    classes = DEEPACCIDENT_CLASSES
    bev_grid = DEEPACCIDENT_BEV

    def __init__(self, root: str | os.PathLike, *, rig: str = "paper"):
        if rig not in RIG_CONVENTIONS:
            raise DataError(f"rig {rig!r}: choose from {', '.join(RIG_CONVENTIONS)} (the build passes --geometry)")
        self.root = Path(root).absolute()
        self.rig = rig
        if not self.root.is_dir():
            raise DataError(f"--root {self.root}: not a directory")

    def default_splits(self) -> tuple[str, ...]:
        return DEFAULT_SPLITS

    def plan(self, splits: Sequence[str], limit: int | None = None) -> dict[str, list[FrameRef]]:
        """Every ego_vehicle frame of each split: scenarios in split-file order, frames by number.

        Raises DataError for an unknown split, a missing or malformed split file, a listed scenario
        without a label folder, an unexpected file in a label folder, unreadable images in every
        frame (the image size comes from the first readable frame) or a scenario none of whose
        calib files can be read.
        """
        listed = {split: self._list_frames(split, limit) for split in splits}
        sizes = self._image_sizes([frame for frames in listed.values() for frame in frames])
        rigs: dict[bytes, Rig] = {}
        return {split: self._frame_refs(split, frames, sizes, rigs) for split, frames in listed.items()}

    # ---- layout --------------------------------------------------------------------------------

    def _split_file(self, split: str) -> Path:
        if split not in SPLIT_FILES:
            raise DataError(f"--splits {split}: not a DeepAccident split (choose from {', '.join(SPLIT_FILES)})")
        return self.root / SPLIT_FILES[split]

    def _scenarios(self, split: str) -> list[tuple[str, str]]:
        return read_split_file(self._split_file(split))

    def _agent_dir(self, scenario_type: str, folder: str, scenario: str) -> Path:
        return self.root / scenario_type / AGENT / folder / scenario

    def _list_frames(self, split: str, limit: int | None) -> list[_Frame]:
        """The split's frames in order (the first ``limit``), from the label folders."""
        frames: list[_Frame] = []
        for scenario_type, scenario in self._scenarios(split):
            frames += self._scenario_frames(scenario_type, scenario, split)
            if limit is not None and len(frames) >= limit:
                return frames[:limit]
        return frames

    def _scenario_frames(self, scenario_type: str, scenario: str, split: str) -> list[_Frame]:
        folder = self._agent_dir(scenario_type, "label", scenario)
        if not folder.is_dir():
            raise DataError(f"{folder}: missing label folder of scenario {scenario} "
                            f"(listed in {SPLIT_FILES[split]})")
        pattern = re.compile(rf"({re.escape(scenario)}_(\d+))\.txt")
        frames = []
        for path in folder.iterdir():
            if path.name.startswith("."):
                continue
            match = pattern.fullmatch(path.name)
            if match is None:
                raise DataError(f"{path}: unexpected file in a label folder (expected {scenario}_<NNN>.txt)")
            frames.append(_Frame(scenario_type, scenario, match[1], int(match[2])))
        return sorted(frames, key=lambda f: f.number)

    def _file(self, frame: _Frame, folder: str, suffix: str) -> Path:
        """The frame's file in one of the agent's per-scenario folders."""
        return self._agent_dir(frame.scenario_type, folder, frame.scenario) / f"{frame.stem}{suffix}"

    def _image_paths(self, frame: _Frame) -> tuple[str, ...]:
        return tuple(str(self._file(frame, camera, IMAGE_SUFFIX)) for camera in DEEPACCIDENT_CAMERAS)

    def _image_sizes(self, frames: Sequence[_Frame]) -> list[tuple[int, int]]:
        """(width, height) of each camera, C1..C6, from the first frame whose six images decode.

        Later frames are held to these sizes when stitched; a frame with a broken image is left
        for the build to report (or skip), so it does not stop the plan.
        """
        first_error = None
        for frame in frames:
            try:
                return [(image.shape[1], image.shape[0]) for image in map(decode_image, self._image_paths(frame))]
            except DataError as error:
                first_error = first_error or error
        raise first_error or DataError(f"{self.root}: no frames listed")

    # ---- planning ------------------------------------------------------------------------------

    def _rig(self, calib_path: Path, sizes: Sequence[tuple[int, int]], rigs: dict[bytes, Rig]) -> Rig:
        """The rig of one calib file; equal calibrations share one Rig object (and lookup table)."""
        calib = read_calib(calib_path)
        key = b"".join(calib[name].tobytes() for name in sorted(calib))
        if key not in rigs:
            try:
                rigs[key] = RIG_CONVENTIONS[self.rig](calib, sizes)
            except CalibrationError as error:
                raise DataError(f"{calib_path}: {error}") from None
        return rigs[key]

    def _frame_refs(self, split: str, frames: Sequence[_Frame], sizes: Sequence[tuple[int, int]],
                    rigs: dict[bytes, Rig]) -> list[FrameRef]:
        """FrameRefs of a split's frames; a frame with a bad calib gets its scenario's rig as a stand-in."""
        calibs: list[tuple[Rig | None, str | None]] = []
        stand_ins: dict[tuple[str, str], Rig] = {}
        for frame in frames:
            try:
                rig = self._rig(self._file(frame, "calib", ".pkl"), sizes, rigs)
            except DataError as error:
                calibs.append((None, str(error)))
                continue
            calibs.append((rig, None))
            stand_ins.setdefault((frame.scenario_type, frame.scenario), rig)
        refs = []
        for frame, (rig, problem) in zip(frames, calibs):
            if rig is None:
                rig = stand_ins.get((frame.scenario_type, frame.scenario))
                if rig is None:  # no calib of the scenario reads: not a one-frame fault
                    raise DataError(problem)
            refs.append(FrameRef(
                split=split, frame_id=f"{frame.scenario_type}-{frame.stem}", scene=frame.scenario,
                timestamp=frame.number, image_paths=self._image_paths(frame), rig=rig,
                label_key=BevKey(str(self._file(frame, "BEV_instance_camera", ".npz")), problem),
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

