"""World -> ground-class raster (what the renderer shows) and top-view CARLA tag raster.

The ground raster is drawn from the very polygons the map JSON stores, so what an image shows
is what the map says. Row r, column c covers global x in [x0 + c*res, x0 + (c+1)*res) and y in
[y0 + r*res, y0 + (r+1)*res) (rows grow with global y, i.e. northwards).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.ops import substring

from stitcher.synth.world import Box, World

RESOLUTION_M = 0.1
MARGIN_M = 60.0  # ground beyond the mapped features, so cameras near the edge still see grass
_SHIFT = 4  # sub-pixel bits for cv2 drawing

# Ground classes of the render raster, in drawing order (a later class paints over an earlier one).
GRASS, CARPARK, DIRT, WALKWAY, ASPHALT, CROSSING, STRIPE, STOP_LINE, LANE_PAINT, ROAD_PAINT = range(10)
GROUND_NAMES = ("grass", "carpark", "dirt", "walkway", "asphalt", "crossing", "stripe", "stop_line",
                "lane_paint", "road_paint")
# BGR base colour of each ground class.
GROUND_COLOURS = np.array([
    (60, 125, 70), (95, 110, 125), (70, 105, 135), (165, 180, 195), (82, 82, 82),
    (82, 82, 82), (235, 235, 235), (240, 240, 240), (225, 225, 225), (40, 190, 225),
], dtype=np.float32)
# CARLA semantic tag (old numbering) of each ground class, for the DeepAccident BEV image.
GROUND_TAGS = np.array([22, 7, 14, 8, 7, 7, 6, 6, 6, 6], dtype=np.uint8)
BOX_TAGS = {"building": 1, "vehicle": 10, "vegetation": 9, "pole": 5, "fence": 2, "static": 19, "pedestrian": 4}

STRIPE_WIDTH, STRIPE_GAP = 0.5, 0.5
DASH, DASH_GAP = 3.0, 5.0
LANE_PAINT_WIDTH, ROAD_PAINT_WIDTH = 0.15, 0.3


@dataclass(frozen=True)
class Raster:
    """A uint8 (or uint16) grid over the world's ground plane, global metres (module docstring)."""

    data: np.ndarray
    x0: float
    y0: float
    resolution: float

    def pixel(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of global points (..., 2), not clipped."""
        xy = np.asarray(xy, dtype=np.float64)
        cols = np.floor((xy[..., 0] - self.x0) / self.resolution).astype(np.int64)
        rows = np.floor((xy[..., 1] - self.y0) / self.resolution).astype(np.int64)
        return rows, cols

    def sample(self, xy: np.ndarray, outside: int = 0) -> np.ndarray:
        """Nearest values at global points (..., 2); ``outside`` beyond the grid."""
        rows, cols = self.pixel(xy)
        h, w = self.data.shape
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        out = np.full(rows.shape, outside, dtype=self.data.dtype)
        out[inside] = self.data[rows[inside], cols[inside]]
        return out


class _Canvas:
    """Draws shapely geometry in global metres onto a raster with cv2 (sub-pixel vertices)."""

    def __init__(self, bounds: tuple[float, float, float, float], dtype=np.uint8, fill: int = 0):
        xmin, ymin, xmax, ymax = bounds
        self.x0, self.y0 = xmin - MARGIN_M, ymin - MARGIN_M
        w = int(np.ceil((xmax - xmin + 2 * MARGIN_M) / RESOLUTION_M))
        h = int(np.ceil((ymax - ymin + 2 * MARGIN_M) / RESOLUTION_M))
        self.data = np.full((h, w), fill, dtype=dtype)

    def _points(self, coords) -> np.ndarray:
        xy = np.asarray(coords, dtype=np.float64)[:, :2]
        # Pixel (c, r) has its centre at integer coordinates in cv2, hence the -0.5.
        px = (xy - (self.x0, self.y0)) / RESOLUTION_M - 0.5
        return np.round(px * (1 << _SHIFT)).astype(np.int32)

    def polygon(self, polygon: Polygon, value: int) -> None:
        # One call with every ring: cv2 fills by parity, so the holes keep what lies below.
        rings = [polygon.exterior, *polygon.interiors]
        cv2.fillPoly(self.data, [self._points(r.coords) for r in rings], int(value), cv2.LINE_8, _SHIFT)

    def line(self, line: LineString, value: int, width_m: float) -> None:
        thickness = max(1, int(round(width_m / RESOLUTION_M)))
        cv2.polylines(self.data, [self._points(line.coords)], False, int(value), thickness, cv2.LINE_8, _SHIFT)

    def raster(self) -> Raster:
        return Raster(self.data, self.x0, self.y0, RESOLUTION_M)


def _crossing_stripes(crossing: Polygon) -> list[Polygon]:
    """Zebra stripes of a rectangular crossing, parallel to its short side (the road direction)."""
    corners = np.asarray(crossing.minimum_rotated_rectangle.exterior.coords)[:4]
    edges = [corners[(i + 1) % 4] - corners[i] for i in range(4)]
    long_index = int(np.argmax([np.linalg.norm(e) for e in edges[:2]]))
    origin, across, along = corners[long_index], edges[long_index], edges[long_index + 1]
    span = np.linalg.norm(across)
    unit = across / span
    stripes = []
    for start in np.arange(STRIPE_GAP / 2, span - STRIPE_WIDTH / 2, STRIPE_WIDTH + STRIPE_GAP):
        a = origin + unit * start
        b = origin + unit * min(start + STRIPE_WIDTH, span)
        stripes.append(Polygon([a, b, b + along, a + along]))
    return stripes


def _dashes(line: LineString) -> list[LineString]:
    return [substring(line, s, min(s + DASH, line.length)) for s in np.arange(0.0, line.length, DASH + DASH_GAP)]


def ground_raster(world: World) -> Raster:
    """The world's ground classes at ``RESOLUTION_M`` (GRASS outside every feature)."""
    canvas = _Canvas(world.bounds, fill=GRASS)
    for feature in world.layer("carpark_area"):
        canvas.polygon(feature.geometry, CARPARK)
        for hole in feature.geometry.interiors:
            canvas.polygon(Polygon(hole), DIRT)
    for feature in world.layer("walkway"):
        canvas.polygon(feature.geometry, WALKWAY)
    for feature in world.layer("drivable_area"):
        for part in getattr(feature.geometry, "geoms", [feature.geometry]):
            canvas.polygon(part, ASPHALT)
    for feature in world.layer("ped_crossing"):
        canvas.polygon(feature.geometry, CROSSING)
        for stripe in _crossing_stripes(feature.geometry):
            canvas.polygon(stripe, STRIPE)
    for feature in world.layer("stop_line"):
        canvas.polygon(feature.geometry, STOP_LINE)
    for feature in world.layer("lane_divider"):
        for dash in _dashes(feature.geometry):
            canvas.line(dash, LANE_PAINT, LANE_PAINT_WIDTH)
    for feature in world.layer("road_divider"):
        canvas.line(feature.geometry, ROAD_PAINT, ROAD_PAINT_WIDTH)
    return canvas.raster()


def top_view_rasters(world: World, ground: Raster) -> tuple[Raster, Raster]:
    """(CARLA tag raster, instance-id raster) of the world seen from above, boxes over the ground.

    Boxes are drawn lowest first so a taller box hides a lower one. Instance ids (uint16, 0 =
    none) number the vehicles from 1 in ``world.boxes`` order.
    """
    tags = _Canvas(world.bounds)
    tags.data[:] = GROUND_TAGS[ground.data]
    ids = _Canvas(world.bounds, dtype=np.uint16)
    order = sorted(range(len(world.boxes)), key=lambda i: (world.boxes[i].height, i))
    vehicle_id = {i: n + 1 for n, i in enumerate(i for i, b in enumerate(world.boxes) if b.kind == "vehicle")}
    for i in order:
        box: Box = world.boxes[i]
        footprint = box.footprint()
        tags.polygon(footprint, BOX_TAGS[box.kind])
        ids.polygon(footprint, vehicle_id.get(i, 0))
    return tags.raster(), ids.raster()
