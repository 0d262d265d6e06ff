"""Class colours of the two benchmarks, and BEV label maps turned into RGB pictures.

One palette per dataset, keyed by class name (a nuScenes-360 build may hold the 6 map classes or 8 with
the objects), shared by ``onebev-stats --plot``, ``onebev-show`` and ``onebev-predict``, so a
class has the same colour in every picture the toolkit draws.

Screen orientation of a BEV label array ``labels[c, i, j]`` (docs/bev.md): ``i`` is the lidar x
index (i = 0 is the far LEFT of the vehicle, x grows to its right) and ``j`` the forward index (j = 0 is
behind, j = size - 1 ahead). :func:`bev_to_screen` maps it to ``image[row, col]`` with forward UP and
left on the left: ``row = size - 1 - j``, ``col = i``. The ego vehicle sits at the centre. DeepAccident-360
labels are stored in the same layout, so one mapping serves both benchmarks.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from stitcher.classes import CARLA_TAGS, DEEPACCIDENT_CLASSES, DEEPACCIDENT_TAGS, NUSCENES_CLASSES
from stitcher.errors import OneBevError

# nuScenes-360 classes in painting order: large areas first, thin markings next, so that a one-cell-wide
# divider on a drivable area stays visible, and the objects (map+objects) on top. A neutral grey for the
# large drivable area so that every other class stands out on it; the rest from the Okabe-Ito
# colour-blind-safe set, the objects in its two remaining strong tones.
_NUSCENES_RGB = {
    "drivable_area": (178, 178, 178),
    "carpark_area": (230, 159, 0),  # orange
    "walkway": (0, 158, 115),  # bluish green
    "ped_crossing": (213, 94, 0),  # vermillion
    "stop_line": (204, 121, 167),  # reddish purple
    "divider": (0, 114, 178),  # blue
    "vehicle": (40, 40, 40),  # near black
    "pedestrian": (240, 228, 66),  # yellow
}

# CARLA 0.9.10-0.9.13 semantic-segmentation colours, index = tag (CARLA's CityScapes palette), so that
# pictures look like the simulator's own; the raw 23-tag statistics use all of them.
_CARLA_TAG_RGB = (
    (0, 0, 0), (70, 70, 70), (100, 40, 40), (55, 90, 80), (220, 20, 60), (153, 153, 153),
    (157, 234, 50), (128, 64, 128), (244, 35, 232), (107, 142, 35), (0, 0, 142), (102, 102, 156),
    (220, 220, 0), (70, 130, 180), (81, 0, 81), (150, 100, 100), (230, 150, 140), (180, 165, 180),
    (250, 170, 30), (110, 190, 160), (170, 120, 50), (45, 60, 150), (145, 170, 100),
)

# Per dataset: every class it may hold, name -> RGB, in painting order. DeepAccident-360 classes come from
# one tag image, so they never overlap: label order is fine.
_COLOURS = {
    "nuscenes-360": _NUSCENES_RGB,
    "deepaccident-360": {CARLA_TAGS[t]: _CARLA_TAG_RGB[t] for t in DEEPACCIDENT_TAGS},
    "deepaccident": dict(zip(CARLA_TAGS, _CARLA_TAG_RGB)),  # the raw dataset: all 23 CARLA tags
}
# The class list of a dataset when the caller names none (a nuScenes-360 map build).
_DEFAULT_CLASSES = {
    "nuscenes-360": NUSCENES_CLASSES,
    "deepaccident-360": DEEPACCIDENT_CLASSES,
    "deepaccident": CARLA_TAGS,
}


def _classes(dataset: str, classes: Sequence[str] | None) -> tuple[str, ...]:
    """The class list to colour: ``classes`` checked against the dataset's palette, or its default list."""
    if dataset not in _COLOURS:
        raise OneBevError(f"no colour palette for dataset {dataset!r} (known: {', '.join(_COLOURS)})")
    if classes is None:
        return _DEFAULT_CLASSES[dataset]
    unknown = [name for name in classes if name not in _COLOURS[dataset]]
    if unknown:
        raise OneBevError(f"no colour for class {unknown[0]!r} of {dataset} "
                          f"(known: {', '.join(_COLOURS[dataset])})")
    return tuple(classes)


def palette(dataset: str, classes: Sequence[str] | None = None) -> np.ndarray:
    """Class colours, (C, 3) uint8 RGB in the order of ``classes`` (a new array).

    ``dataset``: "nuscenes-360", "deepaccident-360" or "deepaccident" (the raw 23 CARLA tags, as
    ``onebev-stats --raw deepaccident`` reports them). ``classes``: the label order of the data at hand
    (a manifest's ``classes``, e.g. the 8 of a nuScenes-360 map+objects build); None means the dataset's
    standard list (6, 17 or 23 classes).
    """
    names = _classes(dataset, classes)
    return np.array([_COLOURS[dataset][name] for name in names], dtype=np.uint8).reshape(-1, 3)


def draw_order(dataset: str, classes: Sequence[str] | None = None) -> tuple[int, ...]:
    """Indices into ``classes`` in painting order: a later class is drawn on top of an earlier one."""
    names = _classes(dataset, classes)
    rank = {name: k for k, name in enumerate(_COLOURS[dataset])}
    return tuple(sorted(range(len(names)), key=lambda c: rank[names[c]]))


def colorize(masks: np.ndarray, dataset: str, classes: Sequence[str] | None = None,
             background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Paint class masks into one RGB picture, pixel for pixel (no reorientation).

    Args:
        masks: (C, H, W) bool, uint8 {0, 1} or class probabilities; a pixel belongs to class c where
            ``masks[c] >= 0.5``. C must be the number of classes.
        dataset, classes: as :func:`palette`.
        background: RGB of pixels of no class.

    Returns:
        (H, W, 3) uint8 RGB; where classes overlap, the last one in :func:`draw_order` wins.
    """
    colours = palette(dataset, classes)
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.shape[0] != len(colours):
        raise OneBevError(
            f"{dataset} masks must be ({len(colours)}, H, W), got shape {tuple(masks.shape)}")
    # Index of the top class per pixel (0 = background), then one table look-up for the colours.
    top = np.zeros(masks.shape[1:], dtype=np.uint8)
    for c in draw_order(dataset, classes):
        top[masks[c] >= 0.5] = c + 1
    table = np.vstack([np.array(background, dtype=np.uint8)[None], colours])
    return table[top]


def bev_to_screen(bev: np.ndarray) -> np.ndarray:
    """Reorient a BEV array ``[..., i, j]`` to screen ``[..., row, col]``: forward up, left on the left.

    Works on label masks (C, S, S) as on any per-cell array; returns a view (see the module docstring).
    """
    return np.swapaxes(bev, -1, -2)[..., ::-1, :]
