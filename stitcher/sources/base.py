"""The interface between a dataset's raw layout and the one build pipeline (``stitcher.build``).

The main process asks a source for the plan (every frame of every split, with all it needs, fixed
before any pixel is touched); worker processes then call :meth:`DataSource.labels` per frame. A
:class:`FrameRef` is small and picklable, so workers never reload the dataset's tables.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from stitcher.stitching.camera import Rig


@dataclass(frozen=True, eq=False)
class FrameRef:
    """One frame to build.

    Attributes:
        split: split name (train, val, test, mini_train, mini_val).
        frame_id: nuScenes sample token or DeepAccident ``<scenario_type>-<scenario>_<NNN>``.
        scene: scene name or scenario.
        timestamp: microseconds (nuScenes) or frame number (DeepAccident).
        image_paths: six absolute image paths in C1..C6 order (or the one stitched panorama of a
            source whose :meth:`DataSource.panorama` returns it encoded).
        rig: the calibrated rig these images were taken with; None when there is nothing to stitch.
        label_key: what the source needs to make this frame's BEV label (source-specific, picklable).
    """

    split: str
    frame_id: str
    scene: str
    timestamp: int
    image_paths: tuple[str, ...]
    rig: Rig | None
    label_key: Any


@dataclass(frozen=True)
class BevGrid:
    """The label grid written to the manifest's ``bev`` entry."""

    size: tuple[int, int]
    resolution_m: float
    range_m: tuple[float, float, float, float]


# The BEV label grids of the two benchmarks (docs/shards.md), shared by the raw and the release sources.
NUSCENES_BEV = BevGrid(size=(200, 200), resolution_m=0.5, range_m=(-50.0, 50.0, -50.0, 50.0))
# The raw 1200 px BEV image spans 120 m; the 10%..90% crop keeps 96 m, 0.48 m per output pixel.
DEEPACCIDENT_BEV = BevGrid(size=(200, 200), resolution_m=0.48, range_m=(-48.0, 48.0, -48.0, 48.0))


class DataSource(ABC):
    """A public dataset's raw layout, seen as planned frames plus a label function."""

    dataset: str
    classes: tuple[str, ...]
    bev_grid: BevGrid

    @abstractmethod
    def default_splits(self) -> tuple[str, ...]:
        """Splits built when the user names none."""

    @abstractmethod
    def plan(self, splits: Sequence[str], limit: int | None = None) -> dict[str, list[FrameRef]]:
        """Every frame of each split in scene and time order (first ``limit`` per split)."""

    def panorama(self, frame: FrameRef) -> bytes | None:
        """The frame's panorama already encoded (a release of stitched panoramas), or None: stitch its images.

        Bytes returned here go into the shard unchanged. Raises ``BadFrameError`` for a corrupt panorama.
        """
        return None

    @abstractmethod
    def labels(self, frame: FrameRef) -> np.ndarray:
        """The frame's BEV label, (len(classes), 200, 200) uint8 in {0, 1}.

        Raises ``BadFrameError`` for a missing or corrupt label input of this frame.
        """

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """What was read, with which options: the manifest's ``source`` entry (JSON-serialisable)."""

    def notes(self) -> list[str]:
        """One-line facts about the planned input worth telling the user (repaired map polygons, ...)."""
        return []
