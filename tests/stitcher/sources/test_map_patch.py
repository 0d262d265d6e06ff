"""The batched devkit map geometry: the same affine bits as shapely, a safe inside/outside split, and the
masks of the devkit on a dense random map whose records lie inside, across and outside the patch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings, strategies as st
from nuscenes.map_expansion.map_api import NuScenesMap
from shapely import affinity

from stitcher.classes import NUSCENES_CLASS_LAYERS
from stitcher.sources.map_patch import (MARGIN_M, PatchFrame, apply_affine, rotation, scaling, translation,
                                        unchanged_by_clipping)
from stitcher.sources.nuscenes_map import MapRasterizer
from stitcher.synth.map_builder import LOCATION, MapJson, devkit_labels, pose

coordinate = st.floats(-5000.0, 5000.0, allow_nan=False)
angle = st.floats(-360.0, 360.0, allow_nan=False)


@settings(max_examples=100, deadline=None)
@given(points=st.lists(st.tuples(coordinate, coordinate), min_size=2, max_size=20), degrees=angle,
       origin=st.tuples(coordinate, coordinate), shift=st.tuples(coordinate, coordinate),
       factors=st.tuples(st.floats(0.01, 10.0), st.floats(0.01, 10.0)))
def test_affine_steps_give_shapely_affinity_bits(points, degrees, origin, shift, factors):
    line = shapely.LineString(points)
    coords = shapely.get_coordinates(line)
    cases = [(affinity.rotate(line, degrees, origin=origin, use_radians=False), rotation(degrees, origin)),
             (affinity.affine_transform(line, [1.0, 0.0, 0.0, 1.0, *shift]), translation(*shift)),
             (affinity.scale(line, xfact=factors[0], yfact=factors[1], origin=(0, 0)), scaling(*factors))]
    for expected, step in cases:
        assert apply_affine(coords, step).tobytes() == shapely.get_coordinates(expected).tobytes()
    chained = affinity.affine_transform(affinity.rotate(line, degrees, origin=origin), [1.0, 0.0, 0.0, 1.0, *shift])
    assert (apply_affine(coords, rotation(degrees, origin), translation(*shift)).tobytes()
            == shapely.get_coordinates(chained).tobytes())


@settings(max_examples=200, deadline=None)
@given(centre=st.tuples(coordinate, coordinate), degrees=st.floats(-180, 180),
       corner=st.tuples(st.floats(-80, 80), st.floats(-80, 80)), size=st.tuples(st.floats(0.01, 60), st.floats(0.01, 60)))
def test_split_calls_inside_only_what_the_patch_contains_and_outside_only_what_it_misses(centre, degrees, corner,
                                                                                         size):
    frame = PatchFrame.of((*centre, 100.0, 100.0), degrees, (200, 200))
    x0, y0 = centre[0] + corner[0], centre[1] + corner[1]
    box = np.array([[x0, y0, x0 + size[0], y0 + size[1]]])
    inside, crossing = frame.split(box)
    geometry = shapely.box(*box[0])
    if inside[0]:
        assert shapely.contains_properly(frame.patch, geometry)
        assert shapely.contains_properly(shapely.buffer(frame.patch, -MARGIN_M / 2, join_style="mitre"), geometry)
    elif not crossing[0]:
        assert shapely.distance(frame.patch, geometry) > MARGIN_M / 2


def test_split_leaves_an_empty_geometry_to_the_clip():
    frame = PatchFrame.of((0.0, 0.0, 100.0, 100.0), 30.0, (200, 200))
    inside, crossing = frame.split(shapely.bounds(np.array([shapely.Polygon()])))
    assert not inside[0] and crossing[0]


def star(rng: np.random.Generator, centre: np.ndarray, radius: float, vertices: int) -> np.ndarray:
    """A simple ring star-shaped about ``centre``, in either orientation, starting anywhere, with a repeated and
    a collinear vertex now and then, as real map rings have. One vertex in each of ``vertices`` equal sectors,
    at 0.5 to 1 ``radius``: with 6 or more the ring holds the disc of radius ``radius / 4``."""
    angles = (np.arange(vertices) + rng.uniform(0.1, 0.9, vertices)) * 2 * math.pi / vertices
    radii = radius * rng.uniform(0.5, 1.0, vertices)
    ring = centre + np.c_[radii * np.cos(angles), radii * np.sin(angles)]
    if rng.random() < 0.3:
        k = rng.integers(vertices)
        ring = np.insert(ring, k, ring[k], axis=0)  # a repeated vertex
    if rng.random() < 0.3:
        k = rng.integers(len(ring) - 1)
        ring = np.insert(ring, k + 1, (ring[k] + ring[k + 1]) / 2, axis=0)  # a collinear one
    ring = ring[::-1] if rng.random() < 0.5 else ring
    return np.roll(ring, rng.integers(len(ring)), axis=0)


LAYER_FIELDS = {"road_segment": {"is_intersection": False},
                "lane": {"left_lane_divider_segments": [], "right_lane_divider_segments": []},
                "stop_line": {"stop_line_type": "PED_CROSSING", "ped_crossing_tokens": [], "traffic_light_tokens": []}}


def random_city(seed: int, origin: np.ndarray, extent: float = 160.0) -> MapJson:
    """Records of every layer scattered over a square of ``2 * extent`` metres: small and large, with holes,
    overlapping (a later hole erases an earlier record), and lines that wander, cross themselves and close."""
    rng = np.random.default_rng(seed)
    m = MapJson()
    layers = ("drivable_area", "road_segment", "lane", "ped_crossing", "walkway", "stop_line", "carpark_area")
    for _ in range(220):
        layer = layers[rng.integers(len(layers))]
        centre = origin + rng.uniform(-extent, extent, 2)
        radius = float(rng.choice([3.0, 10.0, 25.0, 70.0]))
        exterior = star(rng, centre, radius, int(rng.integers(6, 30)))
        holes = [star(rng, centre, radius * 0.2, int(rng.integers(6, 10)))] if rng.random() < 0.3 else []
        polygons = [(exterior, holes)]
        if layer == "drivable_area" and rng.random() < 0.5:
            polygons.append((star(rng, centre + radius * 2.5, radius, 8), []))
        m.area(layer, *polygons, **LAYER_FIELDS.get(layer, {}))
    for _ in range(120):
        start = origin + rng.uniform(-extent, extent, 2)
        steps = rng.normal(0, float(rng.choice([2.0, 15.0])), (int(rng.integers(2, 25)), 2))
        points = np.vstack([start, start + np.cumsum(steps, axis=0)])
        if rng.random() < 0.2:
            points = np.vstack([points, points[:1]])  # a closed loop
        m.line(("road_divider", "lane_divider")[int(rng.integers(2))], points)
    return m


ORIGIN = np.array([1200.0, 900.0])


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("random-city")
    random_city(7, ORIGIN).write(root)
    rasterizers = {mode: MapRasterizer(root, LOCATION, drivable_area=mode) for mode in NUSCENES_CLASS_LAYERS}
    return {"devkit": NuScenesMap(str(root), LOCATION), **rasterizers}


def test_random_city_has_records_inside_across_and_outside_a_patch(city):
    counts = np.zeros(3, int)
    for dx, dy, yaw in ((0, 0, 20), (-60, 50, -70), (70, -40, 135)):
        frame = PatchFrame.of((ORIGIN[0] + dx, ORIGIN[1] + dy, 100.0, 100.0), yaw, (200, 200))
        for layer in city["layer"]._layers.values():
            inside, crossing = frame.split(shapely.bounds(layer.geoms[layer.candidates(frame.patch)]))
            counts += (inside.sum(), crossing.sum(), (~inside & ~crossing).sum())
    assert (counts >= 20).all(), counts
    lines = np.concatenate([city["layer"]._layers[name].unclipped for name in ("road_divider", "lane_divider")])
    assert 10 <= (~lines).sum() < len(lines) - 10  # some wander across themselves: those are always clipped


def test_unchanged_by_clipping_holds_for_simple_geometries_only():
    geoms = np.array([shapely.LineString([(0, 0), (10, 10), (10, 0)]),
                      shapely.LineString([(0, 0), (10, 10), (10, 0), (0, 10)]),  # crosses itself: cut there
                      shapely.LineString([(0, 0), (5, 0), (5, 5), (0, 5), (0, 0)]),  # a closed loop
                      shapely.Polygon([(0, 0), (4, 0), (4, 4), (0, 4)], [[(1, 1), (1, 2), (2, 2), (2, 1)]]),
                      shapely.Polygon([(0, 0), (4, 4), (4, 0), (0, 4)])])  # a bowtie: shapely fails on it
    np.testing.assert_array_equal(unchanged_by_clipping(geoms), [True, False, True, True, False])


@settings(max_examples=80, deadline=None)
@given(dx=st.floats(-120, 120), dy=st.floats(-120, 120), yaw=st.floats(-180, 180),
       mode=st.sampled_from(sorted(NUSCENES_CLASS_LAYERS)))
def test_labels_equal_devkit_on_a_dense_random_city(city, dx, dy, yaw, mode):
    lidar2global = pose(ORIGIN[0] + dx, ORIGIN[1] + dy, yaw)
    try:
        expected = devkit_labels(city["devkit"], lidar2global, mode)
    except AttributeError:  # a polygon edge exactly on the patch edge: the devkit cannot draw it
        assume(False)
    np.testing.assert_array_equal(city[mode].labels(lidar2global), expected)


def test_clipping_to_a_box_around_a_record_tells_what_any_patch_around_it_does(city):
    """The law the inside shortcut rests on: a record's clip to the patch (rotated, anywhere around it) is the
    record itself, up to ring starts and directions, exactly when its clip to a box around it is."""
    rng = np.random.default_rng(3)
    checked = np.zeros(2, int)
    for _ in range(20):
        frame = PatchFrame.of((*(ORIGIN + rng.uniform(-100, 100, 2)), 100.0, 100.0), float(rng.uniform(-180, 180)),
                              (200, 200))
        for layer in city["layer"]._layers.values():
            indices = layer.candidates(frame.patch)
            inside, _ = frame.split(shapely.bounds(layer.geoms[indices]))
            geoms = layer.geoms[indices[inside]]
            same = shapely.equals_exact(shapely.normalize(geoms),
                                        shapely.normalize(shapely.intersection(geoms, frame.patch)), tolerance=0.0)
            np.testing.assert_array_equal(same, layer.unclipped[indices[inside]])
            checked += (same.sum(), (~same).sum())
    assert (checked >= 10).all(), checked
