"""The procedural world: map features and 3-D boxes in global metres (x east, y north, z up).

One template town per location: a main road (two lanes each way) that runs east, turns back in a
U-shaped curve and runs west again, crossed by a north-south road at a four-way and a T
intersection; pedestrian crossings with stop lines at the intersection arms and mid-block;
walkways beside every road; two car parks with a hole (a kiosk) reached by driveways that are
drivable area but neither road segment nor lane. Off the road stand buildings, parked cars,
street lights, bushes, benches, a fence and pedestrians standing on the walkways. Traffic drives on
the right. The template is laid
out in local metres and then rotated and shifted per location (seeded jitter), so each location
is a different world; the same (location, seed) always gives the same world. The pedestrians are
drawn from a random stream of their own, so adding them left everything else of a world as it was.

The ego route is the right inner lane of the main road; it goes through the four-way
intersection, around the curve and through the T intersection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from shapely import affinity
from shapely.geometry import LineString, Polygon, box
from shapely.ops import unary_union

LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")
# Where each location's template sits in its global map frame: (x, y) metres, rotation degrees.
_PLACEMENT = {
    "singapore-onenorth": (420.0, 1150.0, 20.0),
    "boston-seaport": (900.0, 1500.0, -35.0),
    "singapore-queenstown": (700.0, 1300.0, 60.0),
    "singapore-hollandvillage": (500.0, 900.0, -80.0),
}

LANE_WIDTH = 3.5
ROAD_HALF_WIDTH = 2 * LANE_WIDTH
WALKWAY_OUTER = 10.5  # metres from the road centre line
INTERSECTION_HALF = 10.0
CROSSING_DEPTH = 4.0
STOP_LINE_GAP, STOP_LINE_DEPTH = 1.0, 1.2
ROUTE_OFFSET = -LANE_WIDTH / 2  # right inner lane
ROAD_REACH = 120.0  # how far the straight roads run from the intersection

POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
                  "stop_line", "carpark_area")
LINE_LAYERS = ("road_divider", "lane_divider")
BOX_KINDS = ("building", "vehicle", "vegetation", "pole", "fence", "static", "pedestrian")
WALKER_OFFSET_M = 8.2  # from the road centre line: on the walkway, clear of the benches and poles
WALKER_SPACING_M = 11.0
WALKER_SHARE = 0.4  # of the candidate spots that get a pedestrian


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
        rect = box(-self.length / 2, -self.width / 2, self.length / 2, self.width / 2)
        return affinity.translate(affinity.rotate(rect, self.yaw, origin=(0, 0), use_radians=True), self.x, self.y)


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
    """A location's map features, boxes and ego route, all in global metres."""

    location: str
    seed: int
    features: list[Feature]
    boxes: list[Box]
    route: LineString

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
        return unary_union(geoms).bounds

    def pose_at(self, distance: float) -> Pose:
        """The ego pose ``distance`` metres along the route, yaw along the lane."""
        ahead = self.route.interpolate(distance + 0.5)
        behind = self.route.interpolate(distance - 0.5)
        here = self.route.interpolate(distance)
        return Pose(here.x, here.y, math.atan2(ahead.y - behind.y, ahead.x - behind.x))


def _lines(geometry) -> list[LineString]:
    """The non-trivial LineStrings of a (multi)line geometry, longest first for a stable order."""
    if geometry.is_empty:
        return []
    parts = [p for p in getattr(geometry, "geoms", [geometry]) if isinstance(p, LineString) and p.length > 1.0]
    return sorted(parts, key=lambda p: (-round(p.length, 6), p.coords[0]))


def _polygons(geometry, min_area: float = 1.0) -> list[Polygon]:
    """The polygons of a (multi)polygon geometry with at least ``min_area`` m^2, in a stable order."""
    if geometry.is_empty:
        return []
    parts = [p for p in getattr(geometry, "geoms", [geometry]) if isinstance(p, Polygon) and p.area >= min_area]
    return sorted(parts, key=lambda p: (round(p.centroid.x, 6), round(p.centroid.y, 6)))


def _flat(line: LineString, half_width: float) -> Polygon:
    return line.buffer(half_width, cap_style="flat", join_style="round", quad_segs=16)


class _TemplateBuilder:
    """Lays out the template town in local metres; ``World`` placement happens afterwards."""

    def __init__(self, rng: np.random.Generator, walker_rng: np.random.Generator):
        self.rng = rng
        self.walker_rng = walker_rng
        self.features: list[Feature] = []
        self.boxes: list[Box] = []
        self.radius = float(rng.uniform(36.0, 44.0))
        two_r = 2 * self.radius
        east = 70.0
        arc = [(east + self.radius * math.cos(a), self.radius + self.radius * math.sin(a))
               for a in np.linspace(-math.pi / 2, math.pi / 2, 49)]
        self.main = LineString([(-ROAD_REACH, 0.0), *arc, (-ROAD_REACH, two_r)])
        self.cross = LineString([(0.0, -ROAD_REACH), (0.0, two_r)])
        self.roads = (self.main, self.cross)
        self.junctions = [box(-INTERSECTION_HALF, -INTERSECTION_HALF, INTERSECTION_HALF, INTERSECTION_HALF),
                          box(-INTERSECTION_HALF, two_r - INTERSECTION_HALF, INTERSECTION_HALF, two_r + INTERSECTION_HALF)]
        self.junction_area = unary_union(self.junctions)

    def add(self, layer: str, geometry, **kwargs) -> str:
        key = f"{layer}-{sum(f.layer == layer for f in self.features)}"
        self.features.append(Feature(layer, key, geometry, **kwargs))
        return key

    def build(self) -> tuple[list[Feature], list[Box], LineString]:
        crossings = self._crossings()
        driveways, carparks = self._carparks()
        self._road_surfaces(driveways)
        self._lanes()
        self._crossing_features(crossings)
        self._dividers(unary_union([c[0] for c in crossings]))
        self._walkways(driveways)
        for shape, hole in carparks:
            self.add("carpark_area", Polygon(shape.exterior.coords, [hole.exterior.coords]),
                     attributes={"orientation": 0.0})
        self._boxes(carparks)
        self._walkers()
        return self.features, self.boxes, self.main.offset_curve(ROUTE_OFFSET)

    def _crossings(self) -> list[tuple[Polygon, list[Polygon]]]:
        """(crossing polygon, stop-line polygons) at every junction arm plus two mid-block ones."""
        two_r = 2 * self.radius
        arms = [((0.0, 0.0), d) for d in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        arms += [((0.0, two_r), d) for d in ((1, 0), (-1, 0), (0, -1))]
        out = []
        for (cx, cy), (dx, dy) in arms:
            # Inbound traffic heads (-dx, -dy); on the right-hand side that is the half (dy, -dx) x (-1).
            centre = (cx + dx * (INTERSECTION_HALF + CROSSING_DEPTH / 2), cy + dy * (INTERSECTION_HALF + CROSSING_DEPTH / 2))
            out.append(self._crossing(centre, (dx, dy), inbound_sides=(1,)))
        out.append(self._crossing((-75.0, 0.0), (1, 0), inbound_sides=(1, -1)))
        out.append(self._crossing((35.0, two_r), (1, 0), inbound_sides=(1, -1)))
        return out

    @staticmethod
    def _crossing(centre, along, inbound_sides) -> tuple[Polygon, list[Polygon]]:
        """A crossing across the road at ``centre``; a stop line before it for each inbound side.

        ``along`` is the unit road direction pointing away from the junction; side +1 is the
        traffic arriving against ``along`` (it drives on the right, i.e. on the -normal side).
        """
        ax, ay = along
        nx, ny = -ay, ax  # left normal of ``along``
        crossing = _oriented_rect(centre, along, CROSSING_DEPTH, 2 * ROAD_HALF_WIDTH)
        stops = []
        for side in inbound_sides:
            # Traffic against ``along`` is on the +normal side and stops on the far (+along) edge.
            offset = CROSSING_DEPTH / 2 + STOP_LINE_GAP + STOP_LINE_DEPTH / 2
            sx = centre[0] + side * ax * offset + side * nx * ROAD_HALF_WIDTH / 2
            sy = centre[1] + side * ay * offset + side * ny * ROAD_HALF_WIDTH / 2
            stops.append(_oriented_rect((sx, sy), along, STOP_LINE_DEPTH, ROAD_HALF_WIDTH))
        return crossing, stops

    def _carparks(self) -> tuple[list[Polygon], list[tuple[Polygon, Polygon]]]:
        """Driveways and (car park, hole) pairs: one south of the east arm, one north of the west arm."""
        j = lambda: float(self.rng.uniform(-2.0, 2.0))  # noqa: E731 - seeded size jitter
        south = box(20.0 + j(), -44.0 + j(), 62.0 + j(), -15.0)
        north = box(-72.0 + j(), 15.0, -36.0 + j(), 40.0 + j())
        carparks, driveways = [], []
        for shape, (drive_x, sign) in ((south, (26.0, -1)), (north, (-62.0, 1))):
            c = shape.centroid
            hole = box(c.x - 6.0, c.y - 4.0, c.x + 6.0, c.y + 4.0)
            carparks.append((shape, hole))
            y0, y1 = sorted((sign * ROAD_HALF_WIDTH, sign * 15.0))
            driveways.append(box(drive_x, y0, drive_x + 7.0, y1))
        return driveways, carparks

    def _road_surfaces(self, driveways: list[Polygon]) -> None:
        roads = unary_union([_flat(r, ROAD_HALF_WIDTH) for r in self.roads])
        drivable = unary_union([roads, self.junction_area, *driveways])
        da = self.add("drivable_area", drivable)
        for junction in self.junctions:
            self.add("road_segment", junction, links={"drivable_area_token": da}, attributes={"is_intersection": True})
        for piece in _polygons(roads.difference(self.junction_area)):
            self.add("road_segment", piece, links={"drivable_area_token": da}, attributes={"is_intersection": False})
        for road in self.roads:
            for side in (-1, 1):
                half = _flat(road.offset_curve(side * ROAD_HALF_WIDTH / 2), ROAD_HALF_WIDTH / 2)
                for piece in _polygons(half.difference(self.junction_area)):
                    self.add("road_block", piece, links={"road_segment_token": self._segment_of(piece)})

    def _segment_of(self, geometry) -> str:
        """Key of the non-junction road segment that overlaps ``geometry`` most."""
        segments = [f for f in self.features if f.layer == "road_segment" and not f.attributes["is_intersection"]]
        return max(segments, key=lambda f: f.geometry.intersection(geometry).area).key

    def _lanes(self) -> None:
        for road in self.roads:
            for offset in (-1.5 * LANE_WIDTH, -0.5 * LANE_WIDTH, 0.5 * LANE_WIDTH, 1.5 * LANE_WIDTH):
                centre = road.offset_curve(offset)
                if offset > 0:  # left-hand lanes carry the opposite direction
                    centre = centre.reverse()
                lane = _flat(centre, LANE_WIDTH / 2)
                for piece in _polygons(lane.difference(self.junction_area)):
                    grown = piece.buffer(0.05)
                    left = _lines(centre.offset_curve(LANE_WIDTH / 2).intersection(grown))
                    right = _lines(centre.offset_curve(-LANE_WIDTH / 2).intersection(grown))
                    self.add("lane", piece, borders=(left[0], right[0]), attributes={"lane_type": "CAR"})

    def _crossing_features(self, crossings) -> None:
        for crossing, stops in crossings:
            key = self.add("ped_crossing", crossing, links={"road_segment_token": self._segment_of(crossing)})
            for stop in stops:
                self.add("stop_line", stop, links={"ped_crossing_tokens": [key]},
                         attributes={"stop_line_type": "PED_CROSSING"})

    def _dividers(self, crossing_area) -> None:
        cut = unary_union([self.junction_area, crossing_area])
        for road in self.roads:
            for line in _lines(road.difference(cut)):
                self.add("road_divider", line, links={"road_segment_token": self._segment_of(line.buffer(1.0))})
            for offset in (-LANE_WIDTH, LANE_WIDTH):
                for line in _lines(road.offset_curve(offset).difference(cut)):
                    self.add("lane_divider", line)

    def _walkways(self, driveways: list[Polygon]) -> None:
        outer = unary_union([_flat(r, WALKWAY_OUTER) for r in self.roads])
        inner = unary_union([_flat(r, ROAD_HALF_WIDTH) for r in self.roads])
        walk = outer.difference(inner).difference(self.junction_area).difference(unary_union(driveways))
        for piece in _polygons(walk, min_area=5.0):
            self.add("walkway", piece)

    def _boxes(self, carparks) -> None:
        rng = self.rng
        occupied = unary_union([f.geometry for f in self.features]).buffer(1.5)
        for shape, hole in carparks:
            self._box("building", hole.centroid.x, hole.centroid.y, 9.0, 5.0, 3.0, 0.0)  # the kiosk in the hole
            self._parked_cars(shape, hole)
            xmin, ymin, xmax, ymax = shape.bounds
            far_y = ymin - 1.0 if ymin < 0 else ymax + 1.0
            self._box("fence", (xmin + xmax) / 2, far_y, xmax - xmin, 0.2, 1.3, 0.0)
        for road in self.roads:
            for side in (-1, 1):
                self._along(road, side * 9.8, 28.0, "pole", (0.3, 0.3, 7.0), inside="walkway")
                self._along(road, side * 9.0, 47.0, "static", (1.8, 0.6, 0.9), inside="walkway", start=13.0)
                self._along(road, side * 13.5, 17.0, "vegetation", (1.6, 1.6, 1.4), avoid=occupied)
        taken = unary_union([occupied] + [b.footprint() for b in self.boxes]).buffer(2.0)
        placed = 0
        for _ in range(600):
            if placed == 45:
                break
            length, width = rng.uniform(8.0, 26.0, size=2)
            x, y = rng.uniform(-ROAD_REACH, 150.0), rng.uniform(-ROAD_REACH, 2 * self.radius + 60.0)
            yaw = float(rng.integers(0, 2)) * math.pi / 2
            candidate = Box("building", float(x), float(y), float(length), float(width), 0.0, yaw, (0, 0, 0))
            if candidate.footprint().intersects(taken):
                continue
            self._box("building", x, y, length, width, float(rng.uniform(5.0, 28.0)), yaw)
            taken = taken.union(candidate.footprint().buffer(2.0))
            placed += 1

    def _parked_cars(self, shape: Polygon, hole: Polygon) -> None:
        xmin, ymin, xmax, ymax = shape.bounds
        keep_out = hole.buffer(1.0)
        for x in np.arange(xmin + 2.0, xmax - 1.0, 2.8):
            for y in (ymin + 3.0, ymax - 3.0, (ymin + ymax) / 2):
                car = Box("vehicle", float(x), float(y), 4.5, 1.9, 1.5, math.pi / 2, (0, 0, 0))
                if self.rng.random() < 0.65 and shape.contains(car.footprint()) and not car.footprint().intersects(keep_out):
                    self._box("vehicle", x, y, 4.5, 1.9, float(self.rng.uniform(1.4, 1.7)), math.pi / 2)

    def _walkers(self) -> None:
        """Pedestrians (0.6 x 0.7 m, 1.6-1.85 m tall, facing anywhere) at random spots on the walkways."""
        rng = self.walker_rng
        walkway = self.union_of("walkway")
        taken = unary_union([b.footprint() for b in self.boxes]).buffer(0.5)
        for road in self.roads:
            for side in (-1, 1):
                line = road.offset_curve(side * WALKER_OFFSET_M)
                for s in np.arange(3.0, line.length, WALKER_SPACING_M):
                    keep, yaw, height = rng.random(), rng.uniform(-math.pi, math.pi), rng.uniform(1.6, 1.85)
                    here = line.interpolate(float(s))
                    spot = here.buffer(0.6)
                    if keep < WALKER_SHARE and walkway.contains(spot) and not taken.intersects(spot):
                        self._box("pedestrian", here.x, here.y, 0.7, 0.6, float(height), float(yaw))

    def _along(self, road: LineString, offset: float, spacing: float, kind: str, size, *,
               inside: str | None = None, avoid=None, start: float = 5.0) -> None:
        """Boxes every ``spacing`` m along ``road`` at a lateral ``offset``, where the ground allows."""
        line = road.offset_curve(offset)
        ground = self.union_of(inside) if inside else None
        for s in np.arange(start, line.length, spacing):
            p = line.interpolate(float(s))
            reach = p.buffer(max(size[:2]) / 2)
            if (ground is not None and not ground.contains(reach)) or (avoid is not None and avoid.intersects(reach)):
                continue
            ahead = line.interpolate(float(s) + 0.5)
            self._box(kind, p.x, p.y, *size, math.atan2(ahead.y - p.y, ahead.x - p.x))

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


def _oriented_rect(centre, along, depth: float, span: float) -> Polygon:
    """A rectangle ``depth`` m along the unit vector ``along`` and ``span`` m across it."""
    rect = box(-depth / 2, -span / 2, depth / 2, span / 2)
    angle = math.atan2(along[1], along[0])
    return affinity.translate(affinity.rotate(rect, angle, origin=(0, 0), use_radians=True), *centre)


def make_world(location: str, seed: int = 0) -> World:
    """The procedural world of ``location`` (one of ``LOCATIONS``) for ``seed``, in global metres."""
    if location not in _PLACEMENT:
        raise ValueError(f"unknown location {location!r}; choose one of {', '.join(LOCATIONS)}")
    rng = np.random.default_rng([seed, LOCATIONS.index(location)])
    features, boxes, route = _TemplateBuilder(rng, np.random.default_rng([seed, LOCATIONS.index(location), 1])).build()
    x0, y0, angle = _PLACEMENT[location]
    angle = math.radians(angle + float(rng.uniform(-5.0, 5.0)))
    x0, y0 = x0 + float(rng.uniform(-20, 20)), y0 + float(rng.uniform(-20, 20))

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
    return World(location, seed, placed, [place_box(b) for b in boxes], place(route))
