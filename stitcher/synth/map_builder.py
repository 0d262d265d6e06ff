"""Hand-made nuScenes map expansions, and the devkit's own labels of them: the reference for the rasteriser.

:class:`MapJson` writes a minimal map expansion v1.3 (the devkit's map format) from polygons and lines
in global metres; :func:`devkit_labels` runs the reference recipe (docs/bev.md) on the plain
nuscenes-devkit, with only the smallest fix of its multi-part line bug, independently of
``stitcher.sources.nuscenes_map``. Used by the tests and the label benchmark.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer

from stitcher.classes import NUSCENES_CLASS_LAYERS, NUSCENES_CLASSES

LOCATION = "singapore-onenorth"

POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
                  "stop_line", "carpark_area", "lane_connector")
LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")


class MapJson:
    """A minimal nuScenes map expansion v1.3: nodes, lines, polygons, layers."""

    def __init__(self) -> None:
        self.tables: dict[str, list[dict]] = {name: [] for name in ("node", "line", "polygon", *POLYGON_LAYERS,
                                                                     *LINE_LAYERS)}
        self._serial = 0

    def _token(self) -> str:
        self._serial += 1
        return f"{self._serial:032x}"

    def _nodes(self, coords) -> list[str]:
        tokens = []
        for x, y in coords:
            tokens.append(self._token())
            self.tables["node"].append({"token": tokens[-1], "x": float(x), "y": float(y)})
        return tokens

    def polygon(self, exterior, holes=()) -> str:
        """A polygon record from (x, y) global metres; returns its token."""
        token = self._token()
        self.tables["polygon"].append({"token": token, "exterior_node_tokens": self._nodes(exterior),
                                       "holes": [{"node_tokens": self._nodes(h)} for h in holes]})
        return token

    def area(self, layer: str, *polygons, **extra) -> str:
        """A record of a polygon layer; ``drivable_area`` takes several (exterior, holes) polygons."""
        token = self._token()
        tokens = [self.polygon(*p) for p in polygons]
        geometry = {"polygon_tokens": tokens} if layer == "drivable_area" else {"polygon_token": tokens[0]}
        self.tables[layer].append({"token": token, **geometry, **extra})
        return token

    def line(self, layer: str, coords) -> str:
        """A record of a line layer from (x, y) global metres."""
        line_token = self._token()
        self.tables["line"].append({"token": line_token, "node_tokens": self._nodes(coords)})
        token = self._token()
        self.tables[layer].append({"token": token, "line_token": line_token})
        return token

    def write(self, dataroot: Path, location: str = LOCATION) -> Path:
        path = dataroot / "maps" / "expansion" / f"{location}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        body = {"version": "1.3", "canvas_edge": [3000.0, 3000.0], "arcline_path_3": {}, "connectivity": {},
                **self.tables}
        path.write_text(json.dumps(body))
        return path


def rect(x0: float, y0: float, x1: float, y1: float, origin=(0.0, 0.0)) -> list[tuple[float, float]]:
    """Corners of an axis-aligned rectangle given in metres relative to ``origin``."""
    ox, oy = origin
    return [(ox + x0, oy + y0), (ox + x1, oy + y0), (ox + x1, oy + y1), (ox + x0, oy + y1)]


def pose(x: float, y: float, yaw_deg: float, tilt_deg: float = 0.0, z: float = 1.8) -> np.ndarray:
    """A lidar2global matrix: yaw of the lidar x-axis, plus a small roll that the label must ignore."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    ct, st_ = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    yaw = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    roll = np.array([[1, 0, 0], [0, ct, -st_], [0, st_, ct]])
    out = np.eye(4)
    out[:3, :3] = yaw @ roll
    out[:3, 3] = (x, y, z)
    return out


@contextmanager
def devkit_line_fix() -> Iterator[None]:
    """The devkit with the smallest fix of its multi-part line bug, for the duration of the block only.

    Shapely 2 no longer iterates a ``MultiLineString``, so nuscenes-devkit 1.2.0's ``mask_for_lines`` raises
    ``TypeError`` on a line that leaves and re-enters a patch. Inside the block the devkit draws each part with
    its own ``mask_for_lines``; the original is back afterwards, whatever happens.
    """
    original = NuScenesMapExplorer.__dict__["mask_for_lines"]

    def each_part(lines, mask: np.ndarray) -> np.ndarray:
        for part in getattr(lines, "geoms", (lines,)):
            original.__func__(part, mask)
        return mask

    NuScenesMapExplorer.mask_for_lines = staticmethod(each_part)
    try:
        yield
    finally:
        NuScenesMapExplorer.mask_for_lines = original


def devkit_labels(nusc_map: NuScenesMap, lidar2global: np.ndarray, drivable_area: str) -> np.ndarray:
    """The reference recipe (docs/bev.md) on the plain devkit with the smallest line fix.

    Independent of ``stitcher.sources.nuscenes_map``; the devkit is fixed only during the call
    (:func:`devkit_line_fix`).
    """
    v = lidar2global[:3, :3] @ np.array([1.0, 0.0, 0.0])
    patch_box = (lidar2global[0, 3], lidar2global[1, 3], 100.0, 100.0)
    angle = math.degrees(math.atan2(v[1], v[0]))
    layers = NUSCENES_CLASS_LAYERS[drivable_area]
    names = sorted({layer for cls in NUSCENES_CLASSES for layer in layers[cls]})
    with devkit_line_fix():
        masks = nusc_map.get_map_mask(patch_box, angle, names, canvas_size=(200, 200)).transpose(0, 2, 1)
    return np.stack([np.any(masks[[names.index(n) for n in layers[cls]]], axis=0) for cls in NUSCENES_CLASSES]
                    ).astype(np.uint8)
