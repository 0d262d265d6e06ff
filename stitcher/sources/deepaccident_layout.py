"""The DeepAccident raw layout, read in one place: split files, scenarios, frames and their files.

As downloaded (docs/bev.md, DeepAccident-360)::

    ROOT/split_txt_files/{train,val,test}.txt      (split_txt_files.zip unzipped in ROOT)
    ROOT/<scenario_type>/<agent>/<folder>/<scenario>/<scenario>_<NNN>.<ext>

A split file lists ``<scenario_type> <scenario>`` per line. The official code and OneBEV read the
split files from ``ROOT/`` (users move them there), so both places are searched, ``ROOT/`` first.
The mini splits ``mini_train``, ``mini_val`` are ``train_mini.txt``, ``val_mini.txt`` (written by the
authors' mini-data script, not shipped). A scenario name occurs under both an ``..._accident`` and
a ``..._normal`` type folder (the authors pair them), so a scene is ``<scenario_type>/<scenario>``.
The frames of a scenario are the files of the ego vehicle's ``label/<scenario>/`` folder, as in
OneBEV; each frame has six camera images, a calib pickle and a BEV_instance_camera npz.
"""

from __future__ import annotations

import os
import re
import zipfile
import zlib
from pathlib import Path
from typing import NamedTuple

import numpy as np

from stitcher.classes import DEEPACCIDENT_CAMERAS
from stitcher.errors import ConfigError, DataError

SPLIT_FILES = {"train": "train.txt", "val": "val.txt", "test": "test.txt",
               "mini_train": "train_mini.txt", "mini_val": "val_mini.txt"}
SPLIT_FOLDERS = (".", "split_txt_files")  # relative to ROOT, in search order
AGENT = "ego_vehicle"  # OneBEV uses the ego vehicle's frames only, not the other four agents
LABEL_FOLDER, CALIB_FOLDER, BEV_FOLDER = "label", "calib", "BEV_instance_camera"
IMAGE_SUFFIX = ".jpg"


class Frame(NamedTuple):
    """One frame of a scenario, as named on disk."""

    scenario_type: str
    scenario: str
    stem: str  # <scenario>_<NNN>
    number: int

    @property
    def scene(self) -> str:
        """``<scenario_type>/<scenario>``: accident and normal twins are two scenes."""
        return f"{self.scenario_type}/{self.scenario}"

    @property
    def frame_id(self) -> str:
        """``<scenario_type>-<scenario>_<NNN>``, OneBEV's output name."""
        return f"{self.scenario_type}-{self.stem}"


def read_split_file(path: Path) -> list[tuple[str, str]]:
    """(scenario_type, scenario) per non-blank line of a split file (``train.txt``, ...).

    Raises:
        DataError: naming the file when it is unreadable or has a malformed line.
    """
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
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


class DeepAccidentLayout:
    """A DeepAccident data root: where its split files, frames and per-frame files are.

    Raises:
        DataError: naming the root when it is not a directory.
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).absolute()
        if not self.root.is_dir():
            raise DataError(f"{self.root}: not a directory")

    def splits(self) -> list[str]:
        """The splits whose file this root has, in ``SPLIT_FILES`` order."""
        return [split for split, name in SPLIT_FILES.items()
                if any((self.root / folder / name).is_file() for folder in SPLIT_FOLDERS)]

    def split_file(self, split: str) -> Path:
        """The split file of ``split``, from ``ROOT/`` or ``ROOT/split_txt_files/``.

        Raises:
            ConfigError: an unknown split.
            DataError: naming every place looked in when none has the file.
        """
        if split not in SPLIT_FILES:
            raise ConfigError("splits", split, f"not a DeepAccident split (choose from {', '.join(SPLIT_FILES)})")
        places = [self.root / folder / SPLIT_FILES[split] for folder in SPLIT_FOLDERS]
        for path in places:
            if path.is_file():
                return path
        hint = " (mini splits come from the DeepAccident mini-data script)" if split.startswith("mini_") else ""
        raise DataError(f"{places[0]}: missing DeepAccident split file (also looked for {places[1]}){hint}")

    def scenarios(self, split: str) -> list[tuple[str, str]]:
        """(scenario_type, scenario) of each line of the split's file, in file order."""
        return read_split_file(self.split_file(split))

    def frames(self, split: str, limit: int | None = None) -> list[Frame]:
        """The split's frames (the first ``limit``): scenarios in split-file order, frames by number.

        Raises:
            DataError: for a missing split file, a listed scenario without a label folder or an
                unexpected file in a label folder.
        """
        frames: list[Frame] = []
        listing = self.split_file(split)
        for scenario_type, scenario in read_split_file(listing):
            frames += self.scenario_frames(scenario_type, scenario, listing)
            if limit is not None and len(frames) >= limit:
                return frames[:limit]
        return frames

    def scenario_frames(self, scenario_type: str, scenario: str, listing: Path) -> list[Frame]:
        """The frames of one scenario, from its label folder (``listing`` names it in errors)."""
        folder = self.folder(scenario_type, LABEL_FOLDER, scenario)
        if not folder.is_dir():
            raise DataError(f"{folder}: missing label folder of scenario {scenario} (listed in {listing})")
        pattern = re.compile(rf"({re.escape(scenario)}_(\d+))\.txt")
        frames = []
        for path in folder.iterdir():
            if path.name.startswith("."):
                continue
            match = pattern.fullmatch(path.name)
            if match is None:
                raise DataError(f"{path}: unexpected file in a label folder (expected {scenario}_<NNN>.txt)")
            frames.append(Frame(scenario_type, scenario, match[1], int(match[2])))
        return sorted(frames, key=lambda f: f.number)

    def folder(self, scenario_type: str, folder: str, scenario: str) -> Path:
        """``ROOT/<scenario_type>/ego_vehicle/<folder>/<scenario>``."""
        return self.root / scenario_type / AGENT / folder / scenario

    def file(self, frame: Frame, folder: str, suffix: str) -> Path:
        """The frame's file in one of the agent's per-scenario folders."""
        return self.folder(frame.scenario_type, folder, frame.scenario) / f"{frame.stem}{suffix}"

    def image_paths(self, frame: Frame) -> tuple[str, ...]:
        """The frame's six camera images, C1..C6."""
        return tuple(str(self.file(frame, camera, IMAGE_SUFFIX)) for camera in DEEPACCIDENT_CAMERAS)

    def calib_path(self, frame: Frame) -> Path:
        return self.file(frame, CALIB_FOLDER, ".pkl")

    def bev_path(self, frame: Frame) -> Path:
        return self.file(frame, BEV_FOLDER, ".npz")
