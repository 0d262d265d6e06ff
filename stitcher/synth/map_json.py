"""A location's map features as a nuScenes map expansion v1.3 JSON (the devkit's map format).

The map of a location holds the features of all its worlds (one per district). Every node is global
metres in the ego_pose frame. Each polygon or line gets its own nodes (real
maps share some; the devkit does not care). Keys the devkit requires but the synthetic world does
not model (traffic lights, lane connectors, arcline paths, connectivity) are present and empty.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from shapely.geometry import LineString, Polygon

from stitcher.synth.tokens import Tokens
from stitcher.synth.world import LINE_LAYERS, POLYGON_LAYERS, World

MAP_VERSION = "1.3"
LANE_DIVIDER_SEGMENT_TYPE = "DOUBLE_DASHED_WHITE"
_LANE_SEGMENT_NODES = 6  # nodes sampled along each lane border


class _MapTables:
    """Accumulates node, line and polygon records with deterministic tokens."""

    def __init__(self, tokens: Tokens):
        self.tokens = tokens
        self.tables: dict[str, Any] = {"node": [], "line": [], "polygon": []}

    def _node(self, x: float, y: float) -> str:
        token = self.tokens("node", len(self.tables["node"]))
        self.tables["node"].append({"token": token, "x": float(x), "y": float(y)})
        return token

    def _ring(self, coords) -> list[str]:
        return [self._node(x, y) for x, y in list(coords)[:-1]]  # shapely repeats the first vertex

    def polygon(self, polygon: Polygon) -> str:
        token = self.tokens("polygon", len(self.tables["polygon"]))
        self.tables["polygon"].append({
            "token": token,
            "exterior_node_tokens": self._ring(polygon.exterior.coords),
            "holes": [{"node_tokens": self._ring(ring.coords)} for ring in polygon.interiors],
        })
        return token

    def line(self, line: LineString) -> str:
        token = self.tokens("line", len(self.tables["line"]))
        self.tables["line"].append({"token": token, "node_tokens": [self._node(x, y) for x, y in line.coords]})
        return token

    def segment_nodes(self, line: LineString) -> list[dict[str, str]]:
        """Lane divider segments: nodes sampled evenly along a lane border."""
        steps = [line.interpolate(i / (_LANE_SEGMENT_NODES - 1), normalized=True) for i in range(_LANE_SEGMENT_NODES)]
        return [{"node_token": self._node(p.x, p.y), "segment_type": LANE_DIVIDER_SEGMENT_TYPE} for p in steps]


def map_expansion(location: str, worlds: Sequence[World], seed: int) -> dict[str, Any]:
    """The map expansion JSON object of ``location`` holding ``worlds`` (a dict ready for ``json.dump``).

    Feature keys must be unique across the worlds (districts prefix theirs).
    """
    tokens = Tokens(seed, f"map/{location}")
    features = [f for world in worlds for f in world.features]
    key_token = {f.key: tokens("record", f.key) for f in features}
    if len(key_token) != len(features):
        raise ValueError(f"map {location}: two worlds share a feature key")
    geo = _MapTables(tokens)
    layers: dict[str, list[dict[str, Any]]] = {name: [] for name in (*POLYGON_LAYERS, *LINE_LAYERS)}
    for feature in features:
        record: dict[str, Any] = {"token": key_token[feature.key]}
        geometry = feature.geometry
        if feature.layer == "drivable_area":
            record["polygon_tokens"] = [geo.polygon(p) for p in getattr(geometry, "geoms", [geometry])]
        elif feature.layer in POLYGON_LAYERS:
            record["polygon_token"] = geo.polygon(geometry)
        else:
            record["line_token"] = geo.line(geometry)
        for name, target in feature.links.items():
            record[name] = [key_token[k] for k in target] if isinstance(target, list) else key_token[target]
        record.update(feature.attributes)
        _complete(record, feature.layer, feature.borders, geo)
        layers[feature.layer].append(record)
    bounds = [world.bounds for world in worlds]
    xmax, ymax = max(b[2] for b in bounds), max(b[3] for b in bounds)
    return {
        "version": MAP_VERSION,
        "canvas_edge": [float(round(xmax + 100.0)), float(round(ymax + 100.0))],
        **geo.tables,
        **layers,
        "traffic_light": [],
        "lane_connector": [],
        "arcline_path_3": {},
        "connectivity": {},
    }


def _complete(record: dict[str, Any], layer: str, borders, geo: _MapTables) -> None:
    """Add the fields real records of ``layer`` carry beyond the world's links and attributes."""
    if layer == "lane":
        left, right = borders
        record["left_lane_divider_segments"] = geo.segment_nodes(left)
        record["right_lane_divider_segments"] = geo.segment_nodes(right)
        # The edge lines close the lane across its start and its end.
        record["from_edge_line_token"] = geo.line(LineString([right.coords[0], left.coords[0]]))
        record["to_edge_line_token"] = geo.line(LineString([left.coords[-1], right.coords[-1]]))
    elif layer == "stop_line":
        record.setdefault("traffic_light_tokens", [])
        record.setdefault("road_block_token", "")
    elif layer == "carpark_area":
        record.setdefault("road_block_token", "")
    elif layer == "lane_divider":
        record["lane_divider_segments"] = []
    elif layer == "road_block":
        record.setdefault("from_edge_line_token", "")
        record.setdefault("to_edge_line_token", "")
