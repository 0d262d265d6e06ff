"""The procedural world: map features and 3-D boxes in global metres (x east, y north, z up).

A world is laid out in local metres as a ``Layout`` -- its roads (centre line, lanes, lane, walkway and
median widths, one-way or not), junction areas, pedestrian crossings and stop lines, car parks (with or
without a hole) reached by driveways, roadside parking bays and the ego route -- and then turned and
shifted into its location's global frame. ``_Builder`` turns any layout into the map layers the devkit
and the builder read (drivable_area, road_segment, road_block, lane with its borders, ped_crossing,
walkway, stop_line, carpark_area, road_divider, lane_divider, and the links between them) and into the
boxes that stand off the road: buildings, parked cars, street lights, bushes, benches, fences and
pedestrians on the walkways. Traffic drives on the right.

Two kinds of layout:

* ``make_district(location, seed, index, span_m)``, what ``onebev-synth nuscenes`` drives in: one
  district per scene, ``district_spacing(span_m)`` (800 m or more) apart on a grid in the location's
  map, so that no 100 m label patch and no rendered view reaches another district. Each is drawn from
  a random stream of its own: a main road with 1-3 lanes of 3-3.75 m each way (a third of the wider
  ones with a 1.5-6 m median; a fifth of the others one-way), straight or bending (the curvature, a
  radius of 35-200 m either way or none, changes every 25-60 m); its junction: none, T, cross (four-way)
  or offset (two staggered T's), the side roads 1 lane up to the main road's lanes wide; zebra crossings
  and stop lines, each with the district's odds, at the junction arms, 0-2 zebras mid-block, stop lines
  also alone (a stop sign's); 0-2 car parks with or without a hole; 0-2 roadside parking bays; walkway
  widths of 1.8-5 m; how many buildings and how tall, how full the car parks and bays are, and how
  densely pedestrians stand. The ego drives along the main road or across on the cross road, in any lane
  and either way a road allows, or turns onto the main road from a side road; where a junction exists
  the scene starts between 30 m before its first junction and 12 m into it.
* ``make_world(location, seed)``, the template town that DeepAccident's scenarios drive in: a main road
  (two lanes each way) that runs east, turns back in a U-shaped curve and runs west again, crossed by
  a north-south road at a four-way and a T junction; crossings with stop lines at every junction arm
  and two mid-block; two car parks with a kiosk in a hole.

The same arguments always give the same world. Pedestrians come from a random stream of their own,
so adding them left everything else of a world as it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, MultiPoint, Point, Polygon, box
from shapely.ops import substring, unary_union

LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")
# Where each location's town sits in its global map frame, (x, y) metres and rotation degrees; (x, y) is
# also the corner of the location's grid of districts.
_PLACEMENT = {
    "singapore-onenorth": (420.0, 1150.0, 20.0),
    "boston-seaport": (900.0, 1500.0, -35.0),
    "singapore-queenstown": (700.0, 1300.0, 60.0),
    "singapore-hollandvillage": (500.0, 900.0, -80.0),
}

LANE_WIDTH = 3.5
CORNER_M = 3.0  # how far a junction area reaches past the kerb of the road it crosses, into each arm
CROSSING_DEPTH = 4.0
STOP_LINE_GAP, STOP_LINE_DEPTH = 1.0, 1.2
BAY_WIDTH = 2.5
CAR_SIZE = (4.5, 1.9)  # parked car length and width, metres

POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
                  "stop_line", "carpark_area")
LINE_LAYERS = ("road_divider", "lane_divider")
BOX_KINDS = ("building", "vehicle", "vegetation", "pole", "fence", "static", "pedestrian")

JUNCTION_KINDS = ("none", "T", "cross", "offset")
_JUNCTION_ODDS = (0.1, 0.35, 0.3, 0.25)
DISTRICT_COLUMNS = 6  # districts per row of a location's grid
_STEP_M = 4.0  # centre-line vertex spacing on bends
_MAX_TURN = math.radians(75.0)  # how far a main-road arm may turn away from its first heading
_ZONE_M = 25.0  # straight main road beyond the junction areas, room for their crossings and stop lines
# The farthest a district reaches from its origin beyond the ego's span: its longest arm beyond the straight
# zone around the junctions (span + 90 m, the zone up to 71 m) and buildings up to 86 m from a road's centre line.
_REACH_BEYOND_SPAN_M = 260.0
_GRID_M = 1e-6  # precision of the map polygons (``_snapped``)


@dataclass(frozen=True)
class Feature:
    """One map record: its layer, geometry (global metres) and links to other features by key.

    ``links`` maps a map-expansion field (e.g. ``road_segment_token``) to a feature key, or a list
    of keys for list fields (``ped_crossing_tokens``). ``borders`` are a lane's left and right
    boundary lines in its driving direction.
    """

    layer: str
    key: str
    geometry: Polygon | LineString
    links: dict[str, str | list[str]] = field(default_factory=dict)
    borders: tuple[LineString, LineString] | None = None
    attributes: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True)
class Box:
    """A 3-D box standing on the ground: footprint centre (global m), size (m), yaw (rad from +x)."""

    kind: str
    x: float
    y: float
    length: float
    width: float
    height: float
    yaw: float
    colour: tuple[int, int, int]  # BGR

    def footprint(self) -> Polygon:
        """The box's ground footprint as a polygon in global metres."""
        return _rectangles(self.x, self.y, self.length, self.width, self.yaw)


@dataclass(frozen=True)
class Pose:
    """Ego -> global transform on the ground plane: position (global m, z = 0) and yaw (rad from +x)."""

    x: float
    y: float
    yaw: float

    @property
    def rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def translation(self) -> np.ndarray:
        return np.array([self.x, self.y, 0.0])

    @property
    def quaternion(self) -> list[float]:
        """[w, x, y, z] of the yaw rotation, as nuScenes stores it."""
        return [math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2)]

    def to_global(self, points: np.ndarray) -> np.ndarray:
        """Ego-frame points (..., 3) to global metres."""
        return np.asarray(points) @ self.rotation.T + self.translation


@dataclass
class World:
    """A town's or a district's map features, boxes and ego route, all in global metres.

    ``start_m`` is where along the route a scene's first key frame is; ``description`` says in words
    what the layout holds.
    """

    location: str
    seed: int
    features: list[Feature]
    boxes: list[Box]
    route: LineString
    start_m: float = 0.0
    description: str = ""

    def layer(self, name: str) -> list[Feature]:
        """Features of one map layer, in a stable order."""
        return [f for f in self.features if f.layer == name]

    def union(self, name: str):
        """The union of one layer's geometries."""
        return unary_union([f.geometry for f in self.layer(name)])

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of everything in the world, global metres."""
        geoms = [f.geometry for f in self.features] + [b.footprint() for b in self.boxes]
        return tuple(float(v) for v in shapely.total_bounds(geoms))

    def pose_at(self, distance: float) -> Pose:
        """The ego pose ``distance`` metres along the route, yaw along the lane (at its ends: the end's)."""
        tangent_at = min(max(distance, 0.5), self.route.length - 0.5)
        ahead = self.route.interpolate(tangent_at + 0.5)
        behind = self.route.interpolate(tangent_at - 0.5)
        here = self.route.interpolate(max(distance, 0.0))
        return Pose(here.x, here.y, math.atan2(ahead.y - behind.y, ahead.x - behind.x))


@dataclass(frozen=True)
class Road:
    """A road of a layout: centre line (local metres), lanes per direction, walkway, lane and median widths (m).

    A median (a dual carriageway's unpaved central strip, ``median`` wide) separates the two ways instead of
    a painted road divider. A ``oneway`` road carries its ``lanes`` along its line only, and no divider.
    Offsets across the road are metres from the centre line, to its left positive.
    """

    line: LineString
    lanes: int = 2
    walkway: float = 3.5
    lane_width: float = LANE_WIDTH
    median: float = 0.0
    oneway: bool = False

    @property
    def half_width(self) -> float:
        """From the centre line to the kerb."""
        return self.lanes * self.lane_width / (2 if self.oneway else 1) + self.median / 2

    def outer(self) -> Polygon:
        """The road and its walkways."""
        return _flat(self.line, self.half_width + self.walkway)

    @property
    def divided(self) -> bool:
        """Whether a painted road divider separates the two ways."""
        return not (self.oneway or self.median)

    def _lane_edge(self, k: float, way: int) -> float:
        """Offset of the line ``k`` lanes out from the divider (a one-way road's left kerb) on ``way``'s side
        (+1: the way along the line; fractional k: inside a lane)."""
        if self.oneway:
            return self.half_width - k * self.lane_width
        return -way * (self.median / 2 + k * self.lane_width)

    def lane_centres(self) -> list[tuple[float, bool]]:
        """(offset, whether it runs along the line) of every lane's centre line."""
        ways = (1,) if self.oneway else (1, -1)
        return [(self._lane_edge(k + 0.5, way), way > 0) for k in range(self.lanes) for way in ways]

    def lane_dividers(self) -> list[float]:
        """Offsets of the lines between neighbouring lanes of one way."""
        ways = (1,) if self.oneway else (1, -1)
        return [self._lane_edge(k, way) for k in range(1, self.lanes) for way in ways]

    def blocks(self) -> list[tuple[float, float]]:
        """(offset, half width) of each way's road block."""
        if self.oneway:
            return [(0.0, self.half_width)]
        half = self.lanes * self.lane_width / 2
        return [(self._lane_edge(self.lanes / 2, way), half) for way in (1, -1)]

    def lane(self, k: int, forward: bool) -> LineString:
        """The centre line of lane ``k`` (0: next to the divider; a one-way road's leftmost) driving along the
        road's line (``forward``) or against it."""
        if self.oneway and not forward:
            raise ValueError("a one-way road is driven along its line only")
        return (self.line if forward else self.line.reverse()).offset_curve(self._lane_edge(k + 0.5, 1))


@dataclass(frozen=True)
class Crossing:
    """A zebra crossing across a road at ``centre`` (local m) and/or stop lines before it.

    ``along`` is the unit road direction and ``half_width`` the road's, kerb to centre line (a median
    ``median`` wide included); ``stops`` are the inbound sides that get a stop line across their
    carriageway: +1 the traffic arriving against ``along`` (it drives on the right, on the +normal side),
    -1 the traffic arriving with it; on a ``oneway`` road the stop line spans the whole road. Without a
    zebra the stop lines stand alone (a stop sign's).
    """

    centre: tuple[float, float]
    along: tuple[float, float]
    half_width: float
    stops: tuple[int, ...]
    zebra: bool = True
    median: float = 0.0
    oneway: bool = False

    def polygons(self) -> tuple[Polygon, list[Polygon]]:
        """(the crossing's rectangle, its stop lines' rectangles); the rectangle is there without a zebra too."""
        ax, ay = self.along
        nx, ny = -ay, ax  # left normal of ``along``
        crossing = _oriented_rect(self.centre, self.along, CROSSING_DEPTH, 2 * self.half_width)
        stops = []
        offset = CROSSING_DEPTH / 2 + STOP_LINE_GAP + STOP_LINE_DEPTH / 2
        lateral, span = (self.half_width + self.median / 2) / 2, self.half_width - self.median / 2
        if self.oneway:
            lateral, span = 0.0, 2 * self.half_width
        for side in self.stops:
            # Traffic against ``along`` is on the +normal side and stops on the far (+along) edge.
            sx = self.centre[0] + side * (ax * offset + nx * lateral)
            sy = self.centre[1] + side * (ay * offset + ny * lateral)
            stops.append(_oriented_rect((sx, sy), self.along, STOP_LINE_DEPTH, span))
        return crossing, stops


@dataclass(frozen=True)
class Carpark:
    """A rectangular car park (local m): centre, angle of its length axis, size, hole, driveway.

    In its own frame u runs along its length and v across, +v pointing away from its road; ``hole``
    is the (length, depth) of an unpaved hole in the middle with a kiosk, or None.
    """

    centre: tuple[float, float]
    angle: float
    length: float
    depth: float
    hole: tuple[float, float] | None
    driveway: Polygon

    def point(self, u: float, v: float) -> tuple[float, float]:
        """Local metres of the car park's frame point (u, v)."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        return self.centre[0] + c * u - s * v, self.centre[1] + s * u + c * v

    def rect(self, length: float, depth: float) -> Polygon:
        """A centred rectangle of the car park's frame."""
        return _oriented_rect(self.centre, (math.cos(self.angle), math.sin(self.angle)), length, depth)

    @property
    def outline(self) -> Polygon:
        return self.rect(self.length, self.depth)

    @property
    def shape(self) -> Polygon:
        """The carpark_area polygon: the outline less the hole."""
        if self.hole is None:
            return self.outline
        return Polygon(self.outline.exterior.coords, [self.rect(*self.hole).exterior.coords])


@dataclass(frozen=True)
class Bay:
    """Roadside parking beside ``roads[road]`` on ``side`` (+1: left of its line) from ``start`` to ``end`` m."""

    road: int
    side: int
    start: float
    end: float

    def strip(self, road: Road, inner: float, width: float) -> Polygon:
        """The strip from ``inner`` to ``inner + width`` metres off the road's kerb along the bay."""
        centre = substring(road.line, self.start, self.end).offset_curve(
            self.side * (road.half_width + inner + width / 2))
        return _flat(centre, width / 2)

    def polygon(self, road: Road) -> Polygon:
        return self.strip(road, 0.0, BAY_WIDTH)


@dataclass(frozen=True)
class Layout:
    """Everything a ``_Builder`` lays out, in local metres, and how densely it fills it."""

    roads: tuple[Road, ...]
    junctions: tuple[Polygon, ...]
    crossings: tuple[Crossing, ...]
    carparks: tuple[Carpark, ...]
    route: LineString
    bays: tuple[Bay, ...] = ()
    start_m: float = 0.0
    buildings: int = 45
    tallest: float = 28.0  # metres
    car_share: float = 0.65  # of the parking spots that hold a car
    walker_spacing: float = 11.0  # metres between pedestrian spots along each walkway
    walker_share: float = 0.4  # of those spots that hold a pedestrian
    description: str = ""


def _lines(geometry) -> list[LineString]:
    """The non-trivial LineStrings of a (multi)line geometry, longest first for a stable order."""
    if geometry.is_empty:
        return []
    parts = [p for p in getattr(geometry, "geoms", [geometry]) if isinstance(p, LineString) and p.length > 1.0]
    return sorted(parts, key=lambda p: (-round(p.length, 6), p.coords[0]))


def _snapped(geometry):
    """``geometry`` snap-rounded to a ``_GRID_M`` grid: overlays leave zero-width slivers where edges coincide (a
    junction flush with a kerb), and these, once turned into the global frame, make polygons self-intersect."""
    return shapely.set_precision(geometry, _GRID_M)


def _polygons(geometry, min_area: float = 1.0) -> list[Polygon]:
    """The polygons of a (multi)polygon geometry with at least ``min_area`` m^2, snapped, in a stable order."""
    geometry = _snapped(geometry)
    if geometry.is_empty:
        return []
    parts = [p for p in getattr(geometry, "geoms", [geometry]) if isinstance(p, Polygon) and p.area >= min_area]
    return sorted(parts, key=lambda p: (round(p.centroid.x, 6), round(p.centroid.y, 6)))


def _flat(line: LineString, half_width: float) -> Polygon:
    return line.buffer(half_width, cap_style="flat", join_style="round", quad_segs=16)


def _rectangles(x, y, length, width, yaw):
    """Rectangles centred on (x, y), ``length`` along the direction ``yaw`` (radians) and ``width`` across it:
    one Polygon for scalars, an array of them for (n,) arrays."""
    x, y, length, width, yaw = (np.asarray(v, dtype=np.float64)[..., None] for v in (x, y, length, width, yaw))
    du, dv = length * np.array([-0.5, 0.5, 0.5, -0.5]), width * np.array([-0.5, -0.5, 0.5, 0.5])
    c, s = np.cos(yaw), np.sin(yaw)
    return shapely.polygons(np.stack(np.broadcast_arrays(x + c * du - s * dv, y + s * du + c * dv), axis=-1))


def _oriented_rect(centre, along, depth: float, span: float) -> Polygon:
    """A rectangle ``depth`` m along the unit vector ``along`` and ``span`` m across it."""
    return _rectangles(centre[0], centre[1], depth, span, math.atan2(along[1], along[0]))


def _frames(line: LineString, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 2), unit tangents (n, 2)) of ``line`` at the distances ``s`` (n,) along it."""
    s = np.asarray(s, dtype=np.float64)
    here, ahead, behind = (shapely.get_coordinates(shapely.line_interpolate_point(line, d))
                           for d in (s, np.minimum(s + 0.5, line.length), np.maximum(s - 0.5, 0.0)))
    tangent = ahead - behind
    return here, tangent / np.linalg.norm(tangent, axis=1, keepdims=True)


def _frame_at(line: LineString, s: float) -> tuple[np.ndarray, np.ndarray]:
    """(point, unit tangent) of ``line`` at ``s`` metres along it."""
    points, tangents = _frames(line, np.array([s]))
    return points[0], tangents[0]


def _left(tangents: np.ndarray) -> np.ndarray:
    """The left normals of unit tangents (..., 2)."""
    return np.stack([-tangents[..., 1], tangents[..., 0]], axis=-1)


class _Builder:
    """Lays out the map features and boxes of a ``Layout`` in its local metres; keys start with ``prefix``."""

    def __init__(self, layout: Layout, rng: np.random.Generator, walker_rng: np.random.Generator, prefix: str = ""):
        self.layout = layout
        self.rng = rng
        self.walker_rng = walker_rng
        self.prefix = prefix
        self.roads = layout.roads
        self.junction_area = unary_union(layout.junctions)
        self.features: list[Feature] = []
        self.boxes: list[Box] = []

    def add(self, layer: str, geometry, **kwargs) -> str:
        key = f"{self.prefix}{layer}-{sum(f.layer == layer for f in self.features)}"
        self.features.append(Feature(layer, key, geometry, **kwargs))
        return key

    def build(self) -> tuple[list[Feature], list[Box]]:
        crossings = [c.polygons() for c in self.layout.crossings]
        zebras = [polygon for c, (polygon, _) in zip(self.layout.crossings, crossings) if c.zebra]
        driveways = [c.driveway for c in self.layout.carparks]
        bays = [b.polygon(self.roads[b.road]) for b in self.layout.bays]
        self._road_surfaces(driveways + bays)
        self._lanes()
        self._crossing_features(crossings)
        self._dividers(unary_union(zebras))
        self._walkways(driveways, bays)
        for carpark in self.layout.carparks:
            self.add("carpark_area", carpark.shape, attributes={"orientation": carpark.angle})
        self._boxes(bays)
        return self.features, self.boxes

    def _road_surfaces(self, extra_drivable: list[Polygon]) -> None:
        """drivable_area (roads, junctions, driveways, bays), road_segment pieces and road_block halves."""
        medians = [_flat(r.line, r.median / 2) for r in self.roads if r.median]
        roads = unary_union([_flat(r.line, r.half_width) for r in self.roads]).difference(unary_union(medians))
        drivable = unary_union([roads, self.junction_area, *extra_drivable])
        da = self.add("drivable_area", _snapped(drivable))
        for junction in self.layout.junctions:
            self.add("road_segment", junction, links={"drivable_area_token": da}, attributes={"is_intersection": True})
        for piece in _polygons(roads.difference(self.junction_area)):
            self.add("road_segment", piece, links={"drivable_area_token": da}, attributes={"is_intersection": False})
        for road in self.roads:
            for offset, half in road.blocks():
                strip = _flat(road.line.offset_curve(offset), half)
                for piece in _polygons(strip.difference(self.junction_area)):
                    self.add("road_block", piece, links={"road_segment_token": self._segment_of(piece)})

    def _segment_of(self, geometry) -> str:
        """Key of the non-junction road segment that overlaps ``geometry`` most."""
        segments = [f for f in self.features if f.layer == "road_segment" and not f.attributes["is_intersection"]]
        return max(segments, key=lambda f: f.geometry.intersection(geometry).area).key

    def _lanes(self) -> None:
        for road in self.roads:
            half = road.lane_width / 2
            for offset, along in road.lane_centres():
                centre = road.line.offset_curve(offset)
                if not along:  # a lane of the opposite way, in its own driving direction
                    centre = centre.reverse()
                lane = _flat(centre, half)
                for piece in _polygons(lane.difference(self.junction_area)):
                    grown = piece.buffer(0.05)
                    left = _lines(centre.offset_curve(half).intersection(grown))
                    right = _lines(centre.offset_curve(-half).intersection(grown))
                    self.add("lane", piece, borders=(left[0], right[0]), attributes={"lane_type": "CAR"})

    def _crossing_features(self, crossings: list[tuple[Polygon, list[Polygon]]]) -> None:
        for spec, (crossing, stops) in zip(self.layout.crossings, crossings):
            linked = []
            if spec.zebra:
                linked = [self.add("ped_crossing", crossing, links={"road_segment_token": self._segment_of(crossing)})]
            for stop in stops:
                self.add("stop_line", stop, links={"ped_crossing_tokens": linked},
                         attributes={"stop_line_type": "PED_CROSSING" if linked else "STOP_SIGN"})

    def _dividers(self, crossing_area) -> None:
        cut = unary_union([self.junction_area, crossing_area])
        for road in self.roads:
            for line in _lines(road.line.difference(cut)) if road.divided else []:
                self.add("road_divider", line, links={"road_segment_token": self._segment_of(line.buffer(1.0))})
            for offset in road.lane_dividers():
                for line in _lines(road.line.offset_curve(offset).difference(cut)):
                    self.add("lane_divider", line)

    def _walkways(self, driveways: list[Polygon], bays: list[Polygon]) -> None:
        """Walkways along every kerb; behind a parking bay the walkway steps back by the bay's width."""
        behind_bays = [b.strip(self.roads[b.road], BAY_WIDTH, self.roads[b.road].walkway) for b in self.layout.bays]
        outer = unary_union([r.outer() for r in self.roads] + behind_bays)
        inner = unary_union([_flat(r.line, r.half_width) for r in self.roads])
        walk = outer.difference(inner).difference(self.junction_area).difference(unary_union(driveways + bays))
        for piece in _polygons(walk, min_area=5.0):
            self.add("walkway", piece)

    def _boxes(self, bays: list[Polygon]) -> None:
        occupied = unary_union([f.geometry for f in self.features]).buffer(1.5)
        shapely.prepare(occupied)
        walkway = self.union_of("walkway")
        shapely.prepare(walkway)
        for carpark in self.layout.carparks:
            if carpark.hole is not None:  # the kiosk in the hole
                x, y = carpark.centre
                self._box("building", x, y, carpark.hole[0] - 3.0, carpark.hole[1] - 3.0, 3.0, carpark.angle)
            self._carpark_cars(carpark)
            self._box("fence", *carpark.point(0.0, carpark.depth / 2 + 1.0), carpark.length, 0.2, 1.3, carpark.angle)
        for spec, bay in zip(self.layout.bays, bays):
            self._bay_cars(spec, bay)
        paved = unary_union([f.geometry for f in self.features if f.layer in ("drivable_area", "ped_crossing")])
        for road in self.roads:
            if road.median:  # bushes on the median, clear of the junctions and crossings
                self._along(road.line, 0.0, 9.0, "vegetation", (1.2, 1.2, 1.2), avoid=paved.buffer(0.3))
            hw, ww = road.half_width, road.walkway
            for side in (-1, 1):
                self._along(road.line, side * (hw + 0.8 * ww), 28.0, "pole", (0.3, 0.3, 7.0), inside=walkway)
                self._along(road.line, side * (hw + 0.57 * ww), 47.0, "static", (1.8, 0.6, 0.9), inside=walkway,
                            start=13.0)
                self._along(road.line, side * (hw + ww + 3.0), 17.0, "vegetation", (1.6, 1.6, 1.4), avoid=occupied)
        self._buildings(occupied)
        self._walkers(walkway)

    def _buildings(self, occupied) -> None:
        """Up to ``layout.buildings`` blocks 3-40 m behind the walkways, facing their road, clear of everything."""
        rng, count = self.rng, 20 * self.layout.buildings
        static = unary_union([occupied] + [b.footprint() for b in self.boxes]).buffer(2.0)
        shapely.prepare(static)
        lengths = np.array([r.line.length for r in self.roads])
        which = rng.choice(len(self.roads), size=count, p=lengths / lengths.sum())
        along, side = rng.random(count), np.where(rng.random(count) < 0.5, 1.0, -1.0)
        size = rng.uniform(8.0, 26.0, (count, 2))
        setback = rng.uniform(3.0, 40.0, count) + size[:, 1] / 2
        heights = rng.uniform(5.0, self.layout.tallest, count)
        centres, tangents = np.zeros((count, 2)), np.zeros((count, 2))
        for k, road in enumerate(self.roads):
            mine = which == k
            centres[mine], tangents[mine] = _frames(road.line, along[mine] * road.line.length)
            setback[mine] += road.half_width + road.walkway
        centres += (side * setback)[:, None] * _left(tangents)
        yaws = np.arctan2(tangents[:, 1], tangents[:, 0])
        footprints = _rectangles(centres[:, 0], centres[:, 1], size[:, 0], size[:, 1], yaws)
        placed: list[Polygon] = []
        for i in np.flatnonzero(~shapely.intersects(static, footprints)):
            if len(placed) == self.layout.buildings:
                break
            if placed and shapely.intersects(placed, footprints[i]).any():
                continue
            self._box("building", *centres[i], *size[i], heights[i], yaws[i])
            placed.append(footprints[i].buffer(2.0))

    def _carpark_cars(self, carpark: Carpark) -> None:
        """Cars nose-in along the car park's rows, where a spot is taken and clear of the hole."""
        half_l, half_d = carpark.length / 2, carpark.depth / 2
        keep_out = carpark.rect(*carpark.hole).buffer(1.0) if carpark.hole is not None else Polygon()
        outline = carpark.outline
        rows = (-half_d + 3.0, half_d - 3.0) + ((0.0,) if carpark.depth >= 22.0 else ())
        for u in np.arange(-half_l + 2.0, half_l - 1.0, 2.8):
            for v in rows:
                x, y = carpark.point(float(u), v)
                car = Box("vehicle", x, y, *CAR_SIZE, 1.5, carpark.angle + math.pi / 2, (0, 0, 0))
                taken = self.rng.random() < self.layout.car_share
                if taken and outline.contains(car.footprint()) and not car.footprint().intersects(keep_out):
                    self._box("vehicle", x, y, *CAR_SIZE, float(self.rng.uniform(1.4, 1.7)), car.yaw)

    def _bay_cars(self, spec: Bay, bay: Polygon) -> None:
        """Cars parked along a bay, facing the way the traffic beside them drives."""
        road = self.roads[spec.road]
        line = substring(road.line, spec.start, spec.end).offset_curve(spec.side * (road.half_width + BAY_WIDTH / 2))
        points, tangents = _frames(line, np.arange(3.0, line.length - 2.0, 6.5))
        for point, tangent in zip(points, tangents):
            yaw = math.atan2(tangent[1], tangent[0]) + (math.pi if spec.side > 0 and not road.oneway else 0.0)
            car = Box("vehicle", *point, *CAR_SIZE, 1.5, yaw, (0, 0, 0))
            if self.rng.random() < self.layout.car_share and bay.contains(car.footprint()):
                self._box("vehicle", *point, *CAR_SIZE, float(self.rng.uniform(1.4, 1.7)), yaw)

    def _walkers(self, walkway) -> None:
        """Pedestrians (0.6 x 0.7 m, 1.6-1.85 m tall, facing anywhere) at random spots on the walkways."""
        rng, layout = self.walker_rng, self.layout
        taken = unary_union([b.footprint() for b in self.boxes]).buffer(0.5)
        shapely.prepare(taken)
        for road in self.roads:
            for side in (-1, 1):
                s = np.arange(3.0, road.line.length, layout.walker_spacing)
                keep, turn, tall, across = rng.random((4, len(s)))
                lateral = road.half_width + 0.7 + max(0.0, road.walkway - 1.4) * across
                points, tangents = _frames(road.line, s)
                spots = points + (side * lateral)[:, None] * _left(tangents)
                areas = shapely.buffer(shapely.points(spots), 0.6)
                ok = (keep < layout.walker_share) & shapely.contains(walkway, areas) & ~shapely.intersects(taken, areas)
                for (x, y), yaw, height in zip(spots[ok], (turn[ok] - 0.5) * 2 * math.pi, 1.6 + 0.25 * tall[ok]):
                    self._box("pedestrian", x, y, 0.7, 0.6, float(height), float(yaw))

    def _along(self, line: LineString, offset: float, spacing: float, kind: str, size, *,
               inside=None, avoid=None, start: float = 5.0) -> None:
        """Boxes every ``spacing`` m along ``line`` at a lateral ``offset``, wholly ``inside``, clear of ``avoid``."""
        line = line.offset_curve(offset)
        points, tangents = _frames(line, np.arange(start, line.length, spacing))
        reach = shapely.buffer(shapely.points(points), max(size[:2]) / 2)
        ok = np.ones(len(points), bool)
        if inside is not None:
            ok &= shapely.contains(inside, reach)
        if avoid is not None:
            ok &= ~shapely.intersects(avoid, reach)
        for (x, y), (tx, ty) in zip(points[ok], tangents[ok]):
            self._box(kind, x, y, *size, math.atan2(ty, tx))

    def union_of(self, layer: str):
        return unary_union([f.geometry for f in self.features if f.layer == layer])

    def _box(self, kind: str, x, y, length, width, height, yaw) -> None:
        base = {"building": (150, 160, 175), "vehicle": (60, 60, 170), "vegetation": (40, 110, 35),
                "pole": (120, 120, 120), "fence": (90, 100, 110), "static": (40, 90, 150),
                "pedestrian": (70, 30, 150)}[kind]
        if kind == "vehicle":  # car paint from a small palette
            palette = ((40, 40, 180), (200, 200, 200), (30, 30, 30), (160, 90, 30), (60, 160, 200), (120, 120, 125))
            base = palette[int(self.rng.integers(len(palette)))]
        jitter = self.rng.integers(-25, 26, size=3) if kind == "building" else np.zeros(3, int)
        colour = tuple(int(np.clip(c + d, 0, 255)) for c, d in zip(base, jitter))
        self.boxes.append(Box(kind, float(x), float(y), float(length), float(width), float(height), float(yaw), colour))


def _town_layout(rng: np.random.Generator) -> Layout:
    """The template town (module docstring): a U-shaped main road and a cross road, two lanes each way."""
    radius = float(rng.uniform(36.0, 44.0))
    two_r, east, reach, half = 2 * radius, 70.0, 120.0, 10.0
    arc = [(east + radius * math.cos(a), radius + radius * math.sin(a))
           for a in np.linspace(-math.pi / 2, math.pi / 2, 49)]
    main = Road(LineString([(-reach, 0.0), *arc, (-reach, two_r)]))
    cross = Road(LineString([(0.0, -reach), (0.0, two_r)]))
    arms = [((0.0, 0.0), d) for d in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    arms += [((0.0, two_r), d) for d in ((1, 0), (-1, 0), (0, -1))]
    hw = main.half_width
    crossings = [Crossing((cx + dx * (half + CROSSING_DEPTH / 2), cy + dy * (half + CROSSING_DEPTH / 2)), (dx, dy),
                          hw, (1,)) for (cx, cy), (dx, dy) in arms]
    crossings += [Crossing((-75.0, 0.0), (1, 0), hw, (1, -1)), Crossing((35.0, two_r), (1, 0), hw, (1, -1))]
    j = lambda: float(rng.uniform(-2.0, 2.0))  # noqa: E731 - seeded size jitter
    south = (20.0 + j(), -44.0 + j(), 62.0 + j(), -15.0)
    north = (-72.0 + j(), 15.0, -36.0 + j(), 40.0 + j())
    carparks = []
    # South of the east arm (its +v, away from the road, is south) and north of the west arm.
    for (x0, y0, x1, y1), angle, drive_x, drive_y in ((south, math.pi, 26.0, (-15.0, 0.5 - hw)),
                                                      (north, 0.0, -62.0, (hw - 0.5, 15.0))):
        carparks.append(Carpark(((x0 + x1) / 2, (y0 + y1) / 2), angle, x1 - x0, y1 - y0, (12.0, 8.0),
                                box(drive_x, drive_y[0], drive_x + 7.0, drive_y[1])))
    junctions = (box(-half, -half, half, half), box(-half, two_r - half, half, two_r + half))
    return Layout((main, cross), junctions, tuple(crossings), tuple(carparks), main.line.offset_curve(-LANE_WIDTH / 2),
                  description="template town: U-shaped main road, a four-way and a T junction")


def _arm(rng: np.random.Generator, start: tuple[float, float], heading: float, length: float,
         bends: bool) -> list[tuple[float, float]]:
    """Centre-line points of a road arm from ``start``: bends of constant curvature 25-60 m long each
    (straight, or a radius of 60-250 m either way), never turning more than ``_MAX_TURN`` from ``heading``."""
    x, y, h = start[0], start[1], heading
    points = [(x, y)]
    done = 0.0
    while done < length - 1e-9:
        piece = min(float(rng.uniform(25.0, 60.0)), length - done)
        curvature = 0.0
        if bends and rng.random() < 0.65:
            curvature = float(rng.choice((-1.0, 1.0))) / float(rng.uniform(35.0, 200.0))
        steps = max(1, math.ceil(piece / _STEP_M))
        ds = piece / steps
        for _ in range(steps):
            if abs(h + curvature * ds - heading) > _MAX_TURN:
                curvature = 0.0
            x += ds * math.cos(h + curvature * ds / 2)
            y += ds * math.sin(h + curvature * ds / 2)
            h += curvature * ds
            points.append((x, y))
        done += piece
    return points


def _arriving(road: Road, centre: tuple[float, float], along: tuple[float, float]) -> tuple[int, ...]:
    """The sides (``Crossing.stops``) from which traffic arrives at a crossing of ``road`` at ``centre``: both,
    or on a one-way road the one its line comes from."""
    if not road.oneway:
        return (1, -1)
    _, tangent = _frame_at(road.line, road.line.project(Point(centre)))
    return (-1,) if np.dot(tangent, along) > 0 else (1,)


def _markings(crossings: list[Crossing]) -> list[Polygon]:
    """The rectangles of crossings and their stop lines."""
    return [p for c in crossings for crossing, stops in [c.polygons()] for p in (crossing, *stops)]


def _inside(line: LineString, area: Polygon) -> tuple[float, float]:
    """(first, last) distance along ``line`` at which it is inside ``area``."""
    along = [line.project(Point(c)) for c in shapely.get_coordinates(line.intersection(area))]
    return min(along), max(along)


def _turn(approach: LineString, into: LineString, junction: Polygon) -> tuple[LineString, float]:
    """The route from ``approach`` through ``junction`` onto ``into`` (a cubic Bezier across the junction),
    and the distance along it at which it enters the junction."""
    entry, _ = _inside(approach, junction)
    _, leave = _inside(into, junction)
    head = substring(approach, 0.0, entry)
    tail = substring(into, leave, into.length)
    p1, t1 = _frame_at(approach, entry)
    p2, t2 = _frame_at(into, leave)
    handle = 0.5 * float(np.linalg.norm(p2 - p1))
    u = np.linspace(0.0, 1.0, 12)[1:-1, None]
    curve = ((1 - u) ** 3 * p1 + 3 * (1 - u) ** 2 * u * (p1 + handle * t1) + 3 * (1 - u) * u ** 2 * (p2 - handle * t2)
             + u ** 3 * p2)
    return LineString([*head.coords, *map(tuple, curve), *tail.coords]), entry


class _DistrictPlanner:
    """Draws one district's layout (module docstring) from ``rng``; the ego's scene covers ``span_m`` metres."""

    def __init__(self, rng: np.random.Generator, span_m: float):
        self.rng = rng
        self.span_m = span_m

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def sign(self) -> int:
        return 1 if self.rng.random() < 0.5 else -1

    def layout(self) -> Layout:
        rng = self.rng
        kind = JUNCTION_KINDS[int(rng.choice(len(JUNCTION_KINDS), p=_JUNCTION_ODDS))]
        lanes, lane_width = int(rng.integers(1, 4)), self.uniform(3.0, 3.75)
        median = self.uniform(1.5, 6.0) if lanes > 1 and rng.random() < 0.35 else 0.0  # a dual carriageway
        oneway = not median and rng.random() < 0.2  # its line then runs the ego's way (``eastward``)
        main = Road(LineString(), lanes, self.uniform(1.8, 5.0), lane_width, median, oneway)  # its line comes below
        hw = main.half_width
        # Per junction: its side arms (+1 north, -1 south of the main road), side road lanes and walkway.
        first = self.sign()
        arm_sides = {"none": [], "T": [(first,)], "cross": [(1, -1)], "offset": [(first,), (-first,)]}[kind]
        side_lanes = [int(rng.integers(1, (lanes + 1) // 2 + 1 if oneway else lanes + 1)) for _ in arm_sides]
        side_walkways = [self.uniform(1.8, 5.0) for _ in arm_sides]
        side_hw = [n * lane_width for n in side_lanes]
        xs = [0.0] * len(arm_sides)
        if kind == "offset":
            gap = side_hw[0] + side_hw[1] + 2 * CORNER_M + self.uniform(16.0, 34.0)
            xs = [-gap / 2, gap / 2]
        zone = max((x + w + CORNER_M + _ZONE_M for x, w in zip(xs, side_hw)), default=0.0)

        # The ego's way: along the main road, across on the cross road, or turning in from a side arm.
        routes = ["main"] + (["across"] if kind == "cross" else []) + (["turn"] if arm_sides else [])
        odds = np.array([{"main": 0.5, "across": 0.2, "turn": 0.3}[r] for r in routes])
        route_kind = routes[int(rng.choice(len(routes), p=odds / odds.sum()))]
        eastward = rng.random() < 0.5  # the ego's way on the main road (for a turn: after it)
        via = int(rng.integers(len(arm_sides))) if arm_sides else 0  # the junction a turn or a crossing uses
        entry_arm = arm_sides[via][int(rng.integers(len(arm_sides[via])))] if arm_sides else 0
        pre = self.uniform(-12.0, 30.0)  # metres from the scene's start to its first junction (< 0: past its entry)

        # Arm lengths: the arm the ego leaves on carries its whole span; 50-80 m of road lie behind its start.
        exit_arm = self.span_m + 60.0 + self.uniform(0.0, 30.0)
        behind = self.uniform(50.0, 80.0)
        west, east = self.uniform(50.0, 110.0), self.uniform(50.0, 110.0)
        side_arms = [{d: self.uniform(50.0, 110.0) for d in sides} for sides in arm_sides]
        if route_kind == "main":
            west, east = (behind, exit_arm) if eastward else (exit_arm, behind)
        elif route_kind == "turn":
            west, east = (west, exit_arm) if eastward else (exit_arm, east)
            side_arms[via][entry_arm] = hw + CORNER_M + pre + behind
        elif route_kind == "across":
            side_arms[via][entry_arm] = hw + CORNER_M + pre + behind
            side_arms[via][-entry_arm] = exit_arm
        bends = rng.random() < 0.7
        main_line = LineString(_arm(rng, (-zone, 0.0), math.pi, west, bends)[::-1]
                               + _arm(rng, (zone, 0.0), 0.0, east, bends)).simplify(0.005)
        main = replace(main, line=main_line.reverse() if oneway and not eastward else main_line)
        along_main = eastward or oneway  # whether the ego drives along the main road's line
        side_roads, junctions = [], []
        for x, arms, w, n, walk in zip(xs, side_arms, side_hw, side_lanes, side_walkways):
            # The cross road is drawn south to north, a T's side road from the main road's centre line outwards.
            ends = sorted(d * arms[d] for d in arms) if len(arms) == 2 else [0.0, *(d * arms[d] for d in arms)]
            line = LineString([(x, ends[0]), (x, ends[1])])
            side_roads.append(Road(line, n, walk, lane_width))
            junctions.append(box(x - w - CORNER_M, -hw - CORNER_M if -1 in arms else -hw,
                                 x + w + CORNER_M, hw + CORNER_M if 1 in arms else hw))
        roads = (main, *side_roads)

        # The route, and where along it the scene starts: ``pre`` before its first junction.
        if route_kind == "turn":
            road = side_roads[via]
            # The cross road's line runs south to north, a T's side road's away from the junction.
            toward = len(arm_sides[via]) == 2 and entry_arm == -1
            lane_in, lane_out = int(rng.integers(road.lanes)), int(rng.integers(lanes))
            route, entry = _turn(road.lane(lane_in, toward), main.lane(lane_out, along_main), junctions[via])
            start = entry - pre
        else:
            road, forward = (side_roads[via], entry_arm == -1) if route_kind == "across" else (main, along_main)
            route = road.lane(int(rng.integers(road.lanes)), forward)
            if junctions:
                start = min(_inside(route, j)[0] for j in junctions) - pre
            else:
                start = behind - self.uniform(0.0, 30.0)
        crossings = self._crossings(main, side_roads, junctions, xs, arm_sides)
        carparks = self._carparks(roads, junctions, crossings)
        bays = self._bays(roads, junctions, crossings, carparks)
        layout = Layout(
            roads, tuple(junctions), tuple(crossings), tuple(carparks), route, tuple(bays), start_m=float(start),
            buildings=int(rng.integers(15, 51)), tallest=self.uniform(8.0, 35.0), car_share=self.uniform(0.25, 0.9),
            walker_spacing=self.uniform(6.0, 18.0), walker_share=self.uniform(0.15, 0.6))
        return replace(layout, description=_describe(layout, kind, bends, route_kind))

    def _crossings(self, main: Road, side_roads: list[Road], junctions: list[Polygon], xs: list[float],
                   arm_sides: list[tuple[int, ...]]) -> list[Crossing]:
        """Zebras and stop lines at the junction arms (each drawn with the district's odds), 0-2 mid-block zebras."""
        rng = self.rng
        zebra_odds, stop_odds = float(rng.choice((0.0, 0.6, 1.0))), float(rng.choice((0.0, 0.6, 1.0)))
        out = []
        hw = main.half_width
        for x, sides, side in zip(xs, arm_sides, side_roads):
            reach_x = x + side.half_width + CORNER_M + CROSSING_DEPTH / 2
            arms = [((1.0, 0.0), (reach_x, 0.0), main), ((-1.0, 0.0), (2 * x - reach_x, 0.0), main)]
            arms += [((0.0, float(d)), (x, d * (hw + CORNER_M + CROSSING_DEPTH / 2)), side) for d in sides]
            for along, centre, road in arms:  # ``along`` points away from the junction: inbound is side +1
                zebra, stop = rng.random() < zebra_odds, rng.random() < stop_odds
                stops = (1,) if stop and 1 in _arriving(road, centre, along) else ()
                if zebra or stops:
                    out.append(Crossing(centre, along, road.half_width, stops, zebra, road.median, road.oneway))
        for _ in range(int(rng.choice(3, p=(0.4, 0.4, 0.2)))):
            for _try in range(10):
                point, tangent = _frame_at(main.line, self.uniform(12.0, main.line.length - 12.0))
                centre, along = (float(point[0]), float(point[1])), (float(tangent[0]), float(tangent[1]))
                stops = _arriving(main, centre, along) if rng.random() < stop_odds else ()
                if (all(j.distance(Point(point)) > 14.0 for j in junctions)
                        and all(math.dist(point, c.centre) > 14.0 for c in out)):
                    out.append(Crossing(centre, along, hw, stops, median=main.median, oneway=main.oneway))
                    break
        return out

    def _pick_road(self, roads: tuple[Road, ...]) -> int:
        """A road index, the longer roads likelier."""
        lengths = np.array([r.line.length for r in roads])
        return int(self.rng.choice(len(roads), p=lengths / lengths.sum()))

    def _carparks(self, roads: tuple[Road, ...], junctions: list[Polygon],
                  crossings: list[Crossing]) -> list[Carpark]:
        """0-2 car parks behind the walkways of any road, each with a 7 m driveway from its road."""
        rng = self.rng
        outers = [r.outer() for r in roads]
        keep_clear = unary_union([*junctions, *_markings(crossings)])
        out: list[Carpark] = []
        for _ in range(int(rng.choice(3, p=(0.25, 0.45, 0.3)))):
            for _try in range(12):
                index = self._pick_road(roads)
                road = roads[index]
                point, tangent = _frame_at(road.line, self.uniform(10.0, road.line.length - 10.0))
                away = self.sign() * np.array([-tangent[1], tangent[0]])
                length, depth = self.uniform(24.0, 44.0), self.uniform(18.0, 30.0)
                centre = point + away * (road.half_width + road.walkway + self.uniform(1.0, 3.0) + depth / 2)
                hole = (self.uniform(8.0, 14.0), self.uniform(6.0, 9.0)) if rng.random() < 0.5 else None
                draft = Carpark((float(centre[0]), float(centre[1])), math.atan2(-away[0], away[1]), length, depth,
                                hole, Polygon())
                # The driveway: from 0.5 m inside the road's kerb to the car park's near edge, 7 m wide.
                u0 = self.uniform(-length / 2 + 2.0, length / 2 - 9.0)
                edge = [np.array(draft.point(u, -depth / 2)) for u in (u0, u0 + 7.0)]
                kerb = []
                for e in edge:
                    p, t = _frame_at(road.line, road.line.project(Point(e)))
                    kerb.append(p + (road.half_width - 0.5) * np.sign(np.dot(e - p, _left(t))) * _left(t))
                driveway = MultiPoint([*map(tuple, edge), *map(tuple, kerb)]).convex_hull
                others = unary_union(outers[:index] + outers[index + 1:])
                if (draft.outline.buffer(0.5).intersects(unary_union(outers))
                        or any(draft.outline.buffer(4.0).intersects(c.outline) for c in out)
                        or driveway.buffer(2.0).intersects(keep_clear) or driveway.intersects(others)
                        or any(driveway.buffer(2.0).intersects(c.driveway) for c in out)):
                    continue
                out.append(replace(draft, driveway=driveway))
                break
        return out

    def _bays(self, roads: tuple[Road, ...], junctions: list[Polygon], crossings: list[Crossing],
              carparks: list[Carpark]) -> list[Bay]:
        """0-2 roadside parking bays of 20-50 m, clear of junctions, crossings, driveways and car parks."""
        rng = self.rng
        outers = [r.outer() for r in roads]
        keep_clear = unary_union([*junctions, *_markings(crossings), *(c.driveway for c in carparks)]).buffer(3.0)
        carpark_area = unary_union([c.outline for c in carparks]).buffer(1.0)
        out: list[Bay] = []
        taken: list[Polygon] = []
        for _ in range(int(rng.choice(3, p=(0.35, 0.4, 0.25)))):
            for _try in range(12):
                index = self._pick_road(roads)
                road = roads[index]
                length = self.uniform(20.0, 50.0)
                if road.line.length < length + 20.0:
                    continue
                start = self.uniform(10.0, road.line.length - length - 10.0)
                bay = Bay(index, self.sign(), start, start + length)
                polygon = bay.polygon(road)
                reach = polygon.union(bay.strip(road, BAY_WIDTH, road.walkway))
                others = unary_union(outers[:index] + outers[index + 1:])
                if (polygon.intersects(keep_clear) or reach.intersects(carpark_area) or reach.intersects(others)
                        or any(polygon.buffer(2.0).intersects(t) for t in taken)):
                    continue
                out.append(bay)
                taken.append(polygon)
                break
        return out


def _describe(layout: Layout, kind: str, bends: bool, route_kind: str) -> str:
    """A district's layout in words (the scene's description)."""
    main, sides = layout.roads[0], layout.roads[1:]
    junction = "no junction" if kind == "none" else f"{kind} junction"
    ways = "one-way" if main.oneway else "each way" + (f" and a {main.median:.1f} m median" if main.median else "")
    side_text = f", side roads {'/'.join(str(r.lanes) for r in sides)} lanes" if sides else ""
    ego = {"main": "along the main road", "across": "across on the cross road", "turn": "turning in from a side road"}
    holes = sum(c.hole is not None for c in layout.carparks)
    return (f"{junction}; main road {'bending' if bends else 'straight'}, {main.lanes} lanes {ways}{side_text}, "
            f"walkway {main.walkway:.1f} m; {sum(c.zebra for c in layout.crossings)} crossings, "
            f"{sum(len(c.stops) for c in layout.crossings)} stop lines; {len(layout.carparks)} car parks "
            f"({holes} with a hole), {len(layout.bays)} parking bays; ego {ego[route_kind]}")


def _placed(location: str, seed: int, layout: Layout, features: list[Feature], boxes: list[Box], angle: float,
            x0: float, y0: float) -> World:
    """The world of a layout's features and boxes, turned by ``angle`` (radians) and shifted to (x0, y0)."""

    def place(geometry):
        return affinity.translate(affinity.rotate(geometry, angle, origin=(0, 0), use_radians=True), x0, y0)

    def place_box(b: Box) -> Box:
        c, s = math.cos(angle), math.sin(angle)
        return Box(b.kind, c * b.x - s * b.y + x0, s * b.x + c * b.y + y0, b.length, b.width, b.height,
                   b.yaw + angle, b.colour)

    placed = [Feature(f.layer, f.key, place(f.geometry), f.links,
                      None if f.borders is None else (place(f.borders[0]), place(f.borders[1])),
                      {**f.attributes, **({"orientation": f.attributes["orientation"] + angle}
                                          if "orientation" in f.attributes else {})})
              for f in features]
    return World(location, seed, placed, [place_box(b) for b in boxes], place(layout.route), layout.start_m,
                 layout.description)


def _location_index(location: str) -> int:
    if location not in _PLACEMENT:
        raise ValueError(f"unknown location {location!r}; choose one of {', '.join(LOCATIONS)}")
    return LOCATIONS.index(location)


def make_world(location: str, seed: int = 0) -> World:
    """The template town of ``location`` (one of ``LOCATIONS``) for ``seed``, in global metres."""
    index = _location_index(location)
    rng = np.random.default_rng([seed, index])
    layout = _town_layout(rng)
    features, boxes = _Builder(layout, rng, np.random.default_rng([seed, index, 1])).build()
    x0, y0, angle = _PLACEMENT[location]
    angle = math.radians(angle + float(rng.uniform(-5.0, 5.0)))
    return _placed(location, seed, layout, features, boxes, angle, x0 + float(rng.uniform(-20, 20)),
                   y0 + float(rng.uniform(-20, 20)))


def district_spacing(span_m: float) -> float:
    """Metres between neighbouring district origins for scenes spanning ``span_m``: twice the farthest a
    district reaches from its origin, plus 200 m, in whole 100 m (800 m for a single key frame, 1 km for 24)."""
    return 100.0 * math.ceil((2 * (span_m + _REACH_BEYOND_SPAN_M) + 200.0) / 100.0)


def district_origin(location: str, index: int, span_m: float) -> tuple[float, float]:
    """Global (x, y) of district ``index`` of ``location``: ``DISTRICT_COLUMNS`` per row from the location's corner."""
    spacing = district_spacing(span_m)
    x0, y0, _ = _PLACEMENT[location]
    row, col = divmod(index, DISTRICT_COLUMNS)
    return x0 + (col + 0.5) * spacing, y0 + (row + 0.5) * spacing


def make_district(location: str, seed: int, index: int, span_m: float) -> World:
    """District ``index`` of ``location`` for ``seed`` (module docstring), in global metres.

    Its route runs at least ``span_m`` + 60 m from ``World.start_m``; the district does not depend on how
    many others there are, only on (location, seed, index, span_m).
    """
    location_index = _location_index(location)
    rng = np.random.default_rng([seed, location_index, index, 2])
    layout = _DistrictPlanner(rng, span_m).layout()
    walker_rng = np.random.default_rng([seed, location_index, index, 3])
    features, boxes = _Builder(layout, rng, walker_rng, prefix=f"district-{index}/").build()
    return _placed(location, seed, layout, features, boxes, float(rng.uniform(0.0, 2 * math.pi)),
                   *district_origin(location, index, span_m))
