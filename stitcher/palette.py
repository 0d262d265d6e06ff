"""Class colours of the two benchmarks, and BEV label maps turned into RGB pictures.

One palette per dataset, shared by ``onebev-stats --plot``, ``onebev-show`` and ``onebev-predict``, so a
class has the same colour in every picture the toolkit draws.

Screen orientation of a BEV label array ``labels[c, i, j]`` (DESIGN.md section 3): ``i`` is the lidar x
index (i = 0 is the far LEFT of the vehicle, x grows to its right) and ``j`` the forward index (j = 0 is
behind, j = size - 1 ahead). :func:`bev_to_screen` maps it to ``image[row, col]`` with forward UP and
left on the left: ``row = size - 1 - j``, ``col = i``. The ego vehicle sits at the centre. DeepAccident-360
labels are stored in the same layout, so one mapping serves both benchmarks.
"""

from __future__ import annotations

import numpy as np

from stitcher.classes import DEEPACCIDENT_TAGS, NUSCENES_CLASSES
from stitcher.errors import OneBevError

# nuScenes-360, in NUSCENES_CLASSES order: a neutral grey for the large drivable area so that every other
# class stands out on it; the rest from the Okabe-Ito colour-blind-safe set.
_NUSCENES_RGB = (
    (178, 178, 178),  # drivable_area
    (213, 94, 0),  # ped_crossing (vermillion)
    (0, 158, 115),  # walkway (bluish green)
    (204, 121, 167),  # stop_line (reddish purple)
    (230, 159, 0),  # carpark_area (orange)
    (0, 114, 178),  # divider (blue)
)
# Large areas first, thin markings last, so a one-cell-wide divider on a drivable area stays visible.
_NUSCENES_ORDER = tuple(NUSCENES_CLASSES.index(name) for name in (
    "drivable_area", "carpark_area", "walkway", "ped_crossing", "stop_line", "divider",
))

# CARLA 0.9.10-0.9.13 semantic-segmentation colours, index = tag (CARLA's CityScapes palette), so that
# pictures look like the simulator's own; the raw 23-tag statistics use all of them.
_CARLA_TAG_RGB = np.array([
    (0, 0, 0), (70, 70, 70), (100, 40, 40), (55, 90, 80), (220, 20, 60), (153, 153, 153),
    (157, 234, 50), (128, 64, 128), (244, 35, 232), (107, 142, 35), (0, 0, 142), (102, 102, 156),
    (220, 220, 0), (70, 130, 180), (81, 0, 81), (150, 100, 100), (230, 150, 140), (180, 165, 180),
    (250, 170, 30), (110, 190, 160), (170, 120, 50), (45, 60, 150), (145, 170, 100),
], dtype=np.uint8)

_PALETTES = {
    "nuscenes-360": np.array(_NUSCENES_RGB, dtype=np.uint8),
    "deepaccident-360": _CARLA_TAG_RGB[list(DEEPACCIDENT_TAGS)],
    "deepaccident": _CARLA_TAG_RGB,  # the raw dataset: all 23 CARLA tags (CARLA_TAGS order)
}
# DeepAccident-360 classes come from one tag image, so they never overlap: label order is fine.
_DRAW_ORDER = {
    "nuscenes-360": _NUSCENES_ORDER,
    "deepaccident-360": tuple(range(len(DEEPACCIDENT_TAGS))),
    "deepaccident": tuple(range(len(_CARLA_TAG_RGB))),
}


def _known(dataset: str) -> str:
    if dataset not in _PALETTES:
        raise OneBevError(f"no colour palette for dataset {dataset!r} (known: {', '.join(_PALETTES)})")
    return dataset


def palette(dataset: str) -> np.ndarray:
    """The dataset's class colours, (C, 3) uint8 RGB in label order (a copy).

    ``dataset``: "nuscenes-360" (6 classes), "deepaccident-360" (17) or "deepaccident" (the raw 23 CARLA
    tags, as ``onebev-stats --raw deepaccident`` reports them).
    """
    return _PALETTES[_known(dataset)].copy()


def draw_order(dataset: str) -> tuple[int, ...]:
    """Class indices in painting order: a later class is drawn on top of an earlier one."""
    return _DRAW_ORDER[_known(dataset)]


def colorize(masks: np.ndarray, dataset: str,
             background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Paint class masks into one RGB picture, pixel for pixel (no reorientation).

    Args:
        masks: (C, H, W) bool, uint8 {0, 1} or class probabilities; a pixel belongs to class c where
            ``masks[c] >= 0.5``. C must be the dataset's class count.
        dataset: a name :func:`palette` knows.
        background: RGB of pixels of no class.

    Returns:
        (H, W, 3) uint8 RGB; where classes overlap, the last one in :func:`draw_order` wins.
    """
    colours = palette(dataset)
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.shape[0] != len(colours):
        raise OneBevError(
            f"{dataset} masks must be ({len(colours)}, H, W), got shape {tuple(masks.shape)}")
    # Index of the top class per pixel (0 = background), then one table look-up for the colours.
    top = np.zeros(masks.shape[1:], dtype=np.uint8)
    for c in draw_order(dataset):
        top[masks[c] >= 0.5] = c + 1
    table = np.vstack([np.array(background, dtype=np.uint8)[None], colours])
    return table[top]


def bev_to_screen(bev: np.ndarray) -> np.ndarray:
    """Reorient a BEV array ``[..., i, j]`` to screen ``[..., row, col]``: forward up, left on the left.

    Works on label masks (C, S, S) as on any per-cell array; returns a view (see the module docstring).
    """
    return np.swapaxes(bev, -1, -2)[..., ::-1, :]
