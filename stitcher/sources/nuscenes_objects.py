"""nuScenes-360 object channels: a key frame's annotated 3-D boxes as filled footprints on the BEV grid.

A class set with objects (``map+objects``, see ``CLASS_SETS``) appends ``NUSCENES_OBJECT_CLASSES`` (vehicle,
pedestrian) after the six map classes. A box belongs to the class whose prefix starts its category name
(``vehicle.`` as in Lift-Splat-Shoot, so ``vehicle.bicycle`` counts and ``animal`` does not); boxes whose nuScenes
visibility token (1: 0-40 %, 2: 40-60 %, 3: 60-80 %, 4: 80-100 % visible) is below the chosen minimum
are dropped (Cross-View Transformers' vehicle benchmark uses 2).

The footprints use the map labels' grid exactly (``stitcher.sources.nuscenes_map``, docs/bev.md):
the patch is centred on LIDAR_TOP and turned with the yaw of the lidar x-axis, cell
``[i, j]`` has its centre at lidar ``(x, y) = (-50 + 0.5 i, -50 + 0.5 j)`` m (where the devkit's
``get_map_mask`` puts pixel centres). A footprint is drawn as Lift-Splat-Shoot draws it: its four corners
rounded to the nearest cell, then ``cv2.fillPoly`` (:func:`rasterize_boxes`). Box height, roll and pitch are
ignored, as the map patch ignores the lidar's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from pyquaternion import Quaternion

from stitcher.classes import CLASS_SETS, NUSCENES_OBJECT_CLASSES, NUSCENES_OBJECT_PREFIXES
from stitcher.errors import ConfigError, DataError
from stitcher.sources.nuscenes_map import CANVAS, PATCH_SIZE_M, lidar_patch

VISIBILITY_LEVELS = (1, 2, 3, 4)
# Columns of a frame's box array.
CLASS, X, Y, WIDTH, LENGTH, YAW = range(6)


@dataclass(frozen=True)
class ObjectLabels:
    """The object options of a class set with objects: which annotated boxes the object channels hold.

    Attributes:
        min_visibility: the lowest nuScenes visibility token kept (1 keeps every box).

    Raises:
        ConfigError: ``min_visibility`` is not a visibility level.
    """

    min_visibility: int = 1

    def __post_init__(self) -> None:
        if self.min_visibility not in VISIBILITY_LEVELS:
            raise ConfigError("min_visibility", self.min_visibility,
                              f"choose from {', '.join(map(str, VISIBILITY_LEVELS))}")

    def describe(self) -> dict[str, Any]:
        """The manifest's record of this choice."""
        return {"classes": list(NUSCENES_OBJECT_CLASSES), "min_visibility": self.min_visibility}


def object_labels(class_set: str, min_visibility: int | None = None) -> ObjectLabels | None:
    """The object options the class set ``class_set`` (a name of ``CLASS_SETS``) implies, checked once here.

    Args:
        class_set: ``map`` (None: no object channels) or ``map+objects``.
        min_visibility: the lowest visibility token kept; None keeps :class:`ObjectLabels`' default.

    Raises:
        ConfigError: an unknown class set, a ``min_visibility`` that is no visibility level, or one given
            for a class set without objects (where it would be silently ignored).
    """
    if class_set not in CLASS_SETS:
        raise ConfigError("class_set", class_set, f"choose from {', '.join(CLASS_SETS)}")
    if not CLASS_SETS[class_set].objects:
        if min_visibility is not None:
            with_objects = [name for name, chosen in CLASS_SETS.items() if chosen.objects]
            raise ConfigError("min_visibility", min_visibility,
                              f"needs a class set with objects ({', '.join(with_objects)})")
        return None
    return ObjectLabels() if min_visibility is None else ObjectLabels(min_visibility)


def object_class(category: str) -> int | None:
    """Index in ``NUSCENES_OBJECT_CLASSES`` of a nuScenes category name, or None for other categories."""
    for index, prefix in enumerate(NUSCENES_OBJECT_PREFIXES.values()):
        if category.startswith(prefix):
            return index
    return None


def frame_boxes(annotations: list[Mapping[str, Any]], choice: ObjectLabels) -> np.ndarray:
    """The kept boxes of one key frame as an (n, 6) float64 array.

    Args:
        annotations: the sample's ``sample_annotation`` records as the devkit holds them (with the
            ``category_name`` it adds at load time).
        choice: the visibility threshold.

    Returns:
        Rows (class index, centre x, centre y, width, length, yaw): global metres and the yaw in radians
        of the box's length axis, counter-clockwise from global x.

    Raises:
        DataError: an annotation with an unknown visibility token.
    """
    rows = []
    for record in annotations:
        cls = object_class(record["category_name"])
        if cls is None:
            continue
        try:
            visibility = int(record["visibility_token"])
        except (TypeError, ValueError):
            visibility = 0
        if visibility not in VISIBILITY_LEVELS:
            raise DataError(f"sample_annotation {record['token']}: visibility_token "
                            f"{record['visibility_token']!r} is not one of 1..4")
        if visibility < choice.min_visibility:
            continue
        width, length, _ = record["size"]
        yaw = Quaternion(record["rotation"]).yaw_pitch_roll[0]
        rows.append((cls, record["translation"][0], record["translation"][1], width, length, yaw))
    return np.array(rows, dtype=np.float64).reshape(-1, 6)


def rasterize_boxes(boxes: np.ndarray, lidar2global: np.ndarray, *, canvas: tuple[int, int] = CANVAS,
                    patch_size_m: tuple[float, float] = PATCH_SIZE_M) -> np.ndarray:
    """Filled box footprints in the map labels' layout, one channel per object class, by Lift-Splat-Shoot's rule.

    Each box's four bottom corners are put in grid coordinates (cell ``i`` has its centre at ``i``), rounded
    to the nearest cell and filled with ``cv2.fillPoly``, one box at a time, as Lift-Splat-Shoot's
    ``get_binimg`` does (and as the devkit draws map polygons), so vehicle and pedestrian IoUs compare with
    the tables of LSS, CVT and BEVFusion.

    Args:
        boxes: (n, 6) rows of :func:`frame_boxes`.
        lidar2global: (4, 4) LIDAR_TOP -> global transform of the frame.
        canvas: (height, width) of the devkit mask the map labels transpose, in cells.
        patch_size_m: (height, width) of the patch in metres.

    Returns:
        ``labels[c, i, j]`` (len(NUSCENES_OBJECT_CLASSES), width, height) uint8 in {0, 1}: i = lidar x index
        (0 = the far left), j = lidar y index (0 = behind), as ``MapRasterizer.labels``.
    """
    (cx, cy, patch_h, patch_w), angle_deg = lidar_patch(lidar2global, patch_size_m=patch_size_m)
    size_i, size_j = canvas[1], canvas[0]
    out = np.zeros((len(NUSCENES_OBJECT_CLASSES), size_i, size_j), np.uint8)
    if not len(boxes):
        return out
    for cls, cells in zip(boxes[:, CLASS].astype(np.intp), box_corner_cells(boxes, cx, cy, math.radians(angle_deg),
                                                                           patch_w / size_i, patch_h / size_j,
                                                                           (patch_w / 2, patch_h / 2))):
        # fillPoly takes (x, y) = (column, row) points: (j, i) draws straight into the [i, j] layout.
        cv2.fillPoly(out[cls], [cells[:, ::-1]], 1)
    return out


def box_corner_cells(boxes: np.ndarray, cx: float, cy: float, angle: float, step_i: float, step_j: float,
                     half_extent: tuple[float, float]) -> np.ndarray:
    """(n, 4, 2) int32 (i, j) grid cells of each box's four footprint corners, rounded to the nearest cell.

    The patch frame is centred on (cx, cy) global metres and turned by ``angle`` (radians, the lidar x-axis
    counter-clockwise from global x); cell ``(i, j)`` has its centre at patch ``(i * step_i, j * step_j) -
    half_extent``.
    """
    _, gx, gy, width, length, yaw = boxes.T
    along = np.array([1, 1, -1, -1])[None, :] * (length / 2)[:, None]
    across = np.array([1, -1, -1, 1])[None, :] * (width / 2)[:, None]
    cos_y, sin_y = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    corner_x = gx[:, None] + along * cos_y - across * sin_y - cx
    corner_y = gy[:, None] + along * sin_y + across * cos_y - cy
    cos_a, sin_a = math.cos(angle), math.sin(angle)
    u = (cos_a * corner_x + sin_a * corner_y + half_extent[0]) / step_i
    v = (-sin_a * corner_x + cos_a * corner_y + half_extent[1]) / step_j
    return np.stack([u, v], axis=-1).round().astype(np.int32)
