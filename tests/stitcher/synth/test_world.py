"""The procedural districts: consistent map layers, real variety between them, far apart, a junction in view."""

from __future__ import annotations

import math
import re
from collections import Counter

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, box
from shapely.ops import unary_union

from stitcher.synth.nuscenes import scene_worlds
from stitcher.synth.world import (JUNCTION_KINDS, LOCATIONS, World, _Builder, _DistrictPlanner, district_spacing,
                                  make_district)

SPAN_M = 92.0  # 24 key frames at 2 Hz and 8 m/s, as the demo drives
LINKED_LAYER = {"drivable_area_token": "drivable_area", "road_segment_token": "road_segment",
                "ped_crossing_tokens": "ped_crossing"}
PATCH_REACH_M = 50.0 * math.sqrt(2)  # farthest a 100 m label patch reaches from the ego
CELL_M2 = 0.25  # a label cell


@pytest.fixture(scope="module")
def districts() -> list[World]:
    return [make_district(LOCATIONS[i % 2], 0, i // 2, SPAN_M) for i in range(30)]


def _ego_frame(world: World, distance: float) -> tuple[np.ndarray, np.ndarray]:
    pose = world.pose_at(distance)
    return np.array([pose.x, pose.y]), np.array([math.cos(pose.yaw), math.sin(pose.yaw)])


def test_map_layers_are_consistent(districts):
    """Twelve districts keep the layers the devkit and the builder read consistent with each other."""
    for world in districts[:12]:
        keys = {f.key: f for f in world.features}
        for feature in world.features:  # turned into the global frame, polygons stay valid (``world._snapped``)
            assert feature.geometry.is_valid, feature.key
            for field, target in feature.links.items():
                for key in target if isinstance(target, list) else [target]:
                    assert keys[key].layer == LINKED_LAYER[field], (feature.key, field)
        drivable, segments = world.union("drivable_area"), world.union("road_segment")
        walkway, carparks = world.union("walkway"), world.union("carpark_area")
        within = {"road_segment": drivable, "lane": segments, "road_block": segments, "stop_line": drivable}
        # Up to a label cell (0.25 m^2): curves buffered whole and as offset strips round their joins apart.
        for layer, outer in within.items():
            assert world.union(layer).difference(outer).area < CELL_M2, (world.description, layer)
        assert drivable.intersection(walkway).area < CELL_M2
        assert carparks.intersection(unary_union([drivable, walkway])).area < CELL_M2
        # Zebras cross the road: only a median, unpaved, lies under one off the drivable area.
        medians = drivable.convex_hull.difference(drivable)
        assert world.union("ped_crossing").difference(drivable).difference(medians).area < CELL_M2
        for lane in world.layer("lane"):  # the borders run along the lane's edges, left and right of its way
            left, right = lane.borders
            assert lane.geometry.exterior.buffer(0.1).contains(unary_union([left, right]))
            middle = right.interpolate(0.5, normalized=True)
            heading = np.subtract(right.interpolate(right.project(middle) + 0.5).coords[0], middle.coords[0])
            across = np.subtract(left.interpolate(left.project(middle)).coords[0], middle.coords[0])
            assert heading[0] * across[1] - heading[1] * across[0] > 0
        # The ego drives on the road, in a lane of its own direction wherever it is not in a junction.
        for distance in np.arange(world.start_m, world.start_m + SPAN_M, 4.0):
            here, heading = _ego_frame(world, float(distance))
            assert drivable.buffer(0.01).contains(Point(here))
            lanes = [f for f in world.layer("lane") if f.geometry.contains(Point(here))]
            for lane in lanes:
                right = lane.borders[1]
                at = right.project(Point(here))
                ahead, behind = right.interpolate(at + 0.5), right.interpolate(max(at - 0.5, 0.0))
                way = np.subtract(ahead.coords[0], behind.coords[0])
                assert np.dot(way, heading) > 0, world.description


def test_parked_cars_stand_in_car_parks_or_parking_bays(districts):
    for world in districts:
        carparks = world.union("carpark_area").buffer(0.01)
        lanes, drivable = world.union("lane"), world.union("drivable_area").buffer(0.01)
        for car in (b for b in world.boxes if b.kind == "vehicle"):
            footprint = car.footprint()
            assert carparks.contains(footprint) or (drivable.contains(footprint)
                                                    and footprint.intersection(lanes).area < 0.01)
        # Nothing but the parked cars stands on the drivable area.
        others = [b.footprint() for b in world.boxes if b.kind != "vehicle"]
        assert not shapely.intersects(world.union("drivable_area").buffer(-0.05), others).any()


def test_districts_vary_in_every_drawn_feature(districts):
    """Over 30 districts every junction kind, 1-3 lanes, bending and straight roads, medians, one-way roads, 0-2
    car parks with and without a hole, parking bays, stop lines, crossings and each way of the ego occur."""
    seen: Counter = Counter()
    for world in districts:
        text = world.description
        kind = re.match(r"(T|cross|offset) junction;", text)
        kind = kind.group(1) if kind else "none"
        junctions = [f for f in world.layer("road_segment") if f.attributes["is_intersection"]]
        assert len(junctions) == {"none": 0, "T": 1, "cross": 1, "offset": 2}[kind]
        carparks = world.layer("carpark_area")
        seen.update([kind, f"{len(carparks)} car parks", re.search(r"\d lanes", text).group(0),
                     "bending" if "bending" in text else "straight", "median" if "median" in text else "no median",
                     "one-way" if "one-way" in text else "two-way",
                     "no bays" if "0 parking bays" in text else "bays",
                     "stop lines" if world.layer("stop_line") else "no stop lines",
                     "crossings" if world.layer("ped_crossing") else "no crossings", text.split("ego ")[1]])
        seen.update("hole" if f.geometry.interiors else "no hole" for f in carparks)
    expected = [*JUNCTION_KINDS, "0 car parks", "1 car parks", "2 car parks", "1 lanes", "2 lanes", "3 lanes",
                "bending", "straight", "median", "no median", "one-way", "two-way", "bays", "no bays", "hole",
                "no hole", "stop lines", "no stop lines", "crossings", "no crossings", "along the main road",
                "turning in from a side road", "across on the cross road"]
    assert all(seen[name] for name in expected), [name for name in expected if not seen[name]]
    # Walkway widths, pedestrians and parked cars differ too.
    walkways = [float(re.search(r"walkway (\d\.\d) m", w.description).group(1)) for w in districts]
    walkers = [sum(b.kind == "pedestrian" for b in w.boxes) for w in districts]
    cars = [sum(b.kind == "vehicle" for b in w.boxes) for w in districts]
    assert max(walkways) - min(walkways) > 2.0 and max(walkers) > 2 * min(walkers)
    assert max(cars) > 20 and min(cars) < 10


def test_districts_lie_apart_so_no_patch_reaches_another():
    worlds = scene_worlds("v1.0-trainval", 24, 24)
    by_location: dict[str, list[World]] = {}
    for world in worlds.values():
        by_location.setdefault(world.location, []).append(world)
    for mine in by_location.values():
        bounds = [box(*w.bounds) for w in mine]
        for i, world in enumerate(mine):
            reach = unary_union([Point(_ego_frame(world, float(d))[0]).buffer(PATCH_REACH_M)
                                 for d in np.arange(world.start_m, world.start_m + SPAN_M + 1, 4.0)])
            others = [b for j, b in enumerate(bounds) if j != i]
            assert not any(reach.intersects(b) for b in others)
            assert min(bounds[i].distance(b) for b in others) > 300.0  # nor, meaningfully, does a camera
    assert district_spacing(0.0) >= 800.0 and district_spacing(SPAN_M) == 1000.0


def test_scenes_start_with_their_junction_in_view():
    """The demo's scenes: where a district has a junction its first frame sees it within 30 m; the first
    mini_val scene (the demo's prediction picture) has one."""
    worlds = scene_worlds("v1.0-mini", None, 24)
    with_junction = set()
    for name, world in worlds.items():
        junctions = unary_union([f.geometry for f in world.layer("road_segment") if f.attributes["is_intersection"]])
        if not junctions.is_empty:
            assert junctions.distance(Point(_ego_frame(world, world.start_m)[0])) < 30.0, name
            with_junction.add(name)
    assert "scene-0103" in with_junction and len(with_junction) >= 7


def test_a_scenes_district_does_not_depend_on_the_scenes_after_it():
    """A district is its (location, seed, index, span) alone: more scenes leave the first ones' as they were."""
    few, many = scene_worlds("v1.0-trainval", 6, 8), scene_worlds("v1.0-trainval", 9, 8)
    assert list(few)[:4] == list(many)[:4]  # the train scenes; the val ones come after them
    for name, world in list(few.items())[:4]:
        assert [f.geometry.wkb for f in world.features] == [f.geometry.wkb for f in many[name].features]
        assert world.boxes == many[name].boxes
    seeds = [make_district(LOCATIONS[0], seed, 1, SPAN_M).description for seed in (0, 1)]
    assert seeds[0] != seeds[1]


def test_pedestrians_come_from_a_stream_of_their_own():
    """Another pedestrian stream changes the pedestrians only: the rest of a district stays as it was."""
    layout = _DistrictPlanner(np.random.default_rng(7), SPAN_M).layout()
    worlds = [_Builder(layout, np.random.default_rng(8), np.random.default_rng(seed)).build() for seed in (1, 2)]
    (features_a, boxes_a), (features_b, boxes_b) = worlds
    assert [f.geometry.wkb for f in features_a] == [f.geometry.wkb for f in features_b]
    others_a = [b for b in boxes_a if b.kind != "pedestrian"]
    assert others_a == [b for b in boxes_b if b.kind != "pedestrian"] and boxes_a[:len(others_a)] == others_a
    assert [b for b in boxes_a if b.kind == "pedestrian"] != [b for b in boxes_b if b.kind == "pedestrian"]
