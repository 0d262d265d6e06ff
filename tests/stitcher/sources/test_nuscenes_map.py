"""nuScenes-360 map labels: equal to the (fixed) devkit's masks, axes as docs/bev.md, clear errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings, strategies as st
from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer

from stitcher.classes import NUSCENES_CLASS_LAYERS, NUSCENES_CLASSES
from stitcher.errors import ConfigError, DataError
from stitcher.sources import nuscenes_map
from stitcher.sources.nuscenes_map import MapRasterizer, lidar_patch, rasterizer_for
from stitcher.synth import map_builder
from stitcher.synth.map_builder import LOCATION, MapJson, devkit_labels, devkit_line_fix, pose

ORIGIN = np.array([400.0, 700.0])  # where the fixture world sits in global metres


def rect(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    """Corners of an axis-aligned rectangle given in metres relative to ORIGIN."""
    return map_builder.rect(x0, y0, x1, y1, ORIGIN)


def shifted(points, origin=ORIGIN) -> list[tuple[float, float]]:
    return [(origin[0] + x, origin[1] + y) for x, y in points]


def street_map() -> MapJson:
    """A straight road along global x with every class, a driveway and a U-shaped lane divider."""
    m = MapJson()
    driveway = rect(20, 6, 26, 30)
    m.area("drivable_area", (rect(-150, -6, 150, 6),), (driveway,))
    m.area("road_segment", (rect(-150, -6, 150, 6),), is_intersection=False)
    for y0, y1 in ((-6, 0), (0, 6)):
        m.area("lane", (rect(-150, y0, 150, y1),), left_lane_divider_segments=[], right_lane_divider_segments=[])
    m.area("walkway", (rect(-150, -10, 150, -6),))
    crossing = m.area("ped_crossing", (rect(40, -6, 44, 6),))
    m.area("stop_line", (rect(37, -6, 38.5, 0),), stop_line_type="PED_CROSSING", ped_crossing_tokens=[crossing],
           traffic_light_tokens=[])
    m.area("carpark_area", (rect(-40, 12, -10, 40), [rect(-30, 20, -20, 30)]))
    # The devkit draws records in order, holes with 0: this later walkway's hole erases the earlier one.
    m.area("walkway", (rect(60, 15, 75, 30),))
    m.area("walkway", (rect(65, 20, 85, 40), [rect(68, 23, 72, 27)]))
    m.line("road_divider", shifted([(-150, 0), (150, 0)]))
    m.line("lane_divider", shifted([(-150, -3), (150, -3)]))
    # Leaves a patch centred on ORIGIN through its far edge and comes back: a MultiLineString once clipped.
    m.line("lane_divider", shifted([(-20, 3), (-20, 70), (20, 70), (20, 3)]))
    return m


@pytest.fixture(scope="module")
def street_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("street")
    street_map().write(root)
    return root


@pytest.fixture(scope="module")
def street(street_root) -> dict:
    """Rasterisers for both drivable-area choices and a devkit map of the same file."""
    rasterizers = {mode: MapRasterizer(street_root, LOCATION, drivable_area=mode) for mode in NUSCENES_CLASS_LAYERS}
    return {"devkit": NuScenesMap(str(street_root), LOCATION), **rasterizers}


def test_the_devkit_crashes_on_a_u_shaped_divider_and_draws_both_pieces_only_inside_the_fix(street):
    box = (*ORIGIN, 100.0, 100.0)
    original = NuScenesMapExplorer.__dict__["mask_for_lines"]
    with pytest.raises(TypeError):  # the rasterisers of the fixture left the devkit as it is
        street["devkit"].get_map_mask(box, 0.0, ["lane_divider"], canvas_size=(200, 200))
    with devkit_line_fix():
        mask = street["devkit"].get_map_mask(box, 0.0, ["lane_divider"], canvas_size=(200, 200))[0]
    assert NuScenesMapExplorer.__dict__["mask_for_lines"] is original  # nothing process-wide is left behind
    # Rows are global y (row = 2 * (y + 50)), columns global x; the U's legs run at x = -20 and x = +20.
    legs = mask[120:199]
    assert legs[:, 58:63].any(axis=1).all() and legs[:, 138:143].any(axis=1).all()
    assert not legs[:, 70:130].any()  # the U's bottom lies outside the patch


@settings(max_examples=60, deadline=None)
@given(dx=st.floats(-120, 120), dy=st.floats(-60, 60),
       yaw=st.one_of(st.sampled_from([0.0, 90.0, -90.0, 180.0, 45.0]), st.floats(-180, 180)),
       tilt=st.floats(-3, 3), mode=st.sampled_from(sorted(NUSCENES_CLASS_LAYERS)))
def test_labels_equal_devkit_get_map_mask(street, dx, dy, yaw, tilt, mode):
    lidar2global = pose(ORIGIN[0] + dx, ORIGIN[1] + dy, yaw, tilt)
    ours = street[mode].labels(lidar2global)
    assert ours.shape == (6, 200, 200) and ours.dtype == np.uint8
    try:
        expected = devkit_labels(street["devkit"], lidar2global, mode)
    except AttributeError:  # a polygon edge exactly on the patch edge: see the test below
        assume(False)
    np.testing.assert_array_equal(ours, expected)


def test_polygon_touching_the_patch_edge_is_no_crash(street):
    # The walkway's edge y = -10 is the far edge of this patch: the clip is a bare line.
    lidar2global = pose(ORIGIN[0], ORIGIN[1] - 60.0, 0.0)
    with pytest.raises(AttributeError):
        devkit_labels(street["devkit"], lidar2global, "layer")
    assert not street["layer"].labels(lidar2global).any()


def test_axes_ahead_is_high_j_and_left_is_low_i(tmp_path):
    # nuScenes LIDAR_TOP: lidar x = ego right, lidar y = ego forward (lidar2ego is a -90 degree yaw).
    ego_yaw = 30.0
    ahead = np.array([math.cos(math.radians(ego_yaw)), math.sin(math.radians(ego_yaw))])
    left = np.array([-ahead[1], ahead[0]])
    centre = ORIGIN
    m = MapJson()
    m.area("walkway", (shifted(map_builder.rect(-1, -1, 1, 1), origin=centre + 20 * ahead),))
    m.area("carpark_area", (shifted(map_builder.rect(-1, -1, 1, 1), origin=centre + 20 * left),))
    m.write(tmp_path)
    labels = MapRasterizer(tmp_path, LOCATION).labels(pose(*centre, ego_yaw - 90.0))
    walk_i, walk_j = np.nonzero(labels[NUSCENES_CLASSES.index("walkway")])
    park_i, park_j = np.nonzero(labels[NUSCENES_CLASSES.index("carpark_area")])
    assert walk_j.min() > 100 and abs(walk_j.mean() - 140) <= 1.5 and abs(walk_i.mean() - 100) <= 1.5
    assert park_i.max() < 100 and abs(park_i.mean() - 60) <= 1.5 and abs(park_j.mean() - 100) <= 1.5


def test_segments_drop_the_driveway_that_the_layer_keeps(street):
    lidar2global = pose(*ORIGIN, 0.0)  # lidar x = global x: cell (i, j) = (2 (x + 50), 2 (y + 50))
    by_layer, by_segments = street["layer"].labels(lidar2global), street["segments"].labels(lidar2global)
    driveway, road = (2 * (23 + 50), 2 * (18 + 50)), (2 * (0 + 50), 2 * (-3 + 50))
    assert by_layer[0][driveway] == 1 and by_segments[0][driveway] == 0
    assert by_layer[0][road] == 1 and by_segments[0][road] == 1
    np.testing.assert_array_equal(by_layer[1:], by_segments[1:])


def test_holes_and_divider_union(street):
    labels = street["layer"].labels(pose(*ORIGIN, 0.0))
    carpark, divider = labels[NUSCENES_CLASSES.index("carpark_area")], labels[NUSCENES_CLASSES.index("divider")]
    assert carpark[2 * (-35 + 50), 2 * (15 + 50)] == 1 and carpark[2 * (-25 + 50), 2 * (25 + 50)] == 0
    walkway = street["layer"].labels(pose(ORIGIN[0] + 40, ORIGIN[1], 0.0))[NUSCENES_CLASSES.index("walkway")]
    assert walkway[2 * (62 - 40 + 50), 2 * (25 + 50)] == 1 and walkway[2 * (70 - 40 + 50), 2 * (25 + 50)] == 0
    # road_divider at y = 0 and lane_dividers at y = -3 both land in the one divider channel.
    assert divider[100, 100] == 1 and divider[100, 2 * (-3 + 50)] == 1 and divider[100, 97] == 0


def test_lidar_patch_is_the_lidar_origin_and_x_axis_yaw():
    box, angle = lidar_patch(pose(12.5, -3.0, 135.0, tilt_deg=2.0))
    assert box == (12.5, -3.0, 100.0, 100.0) and angle == pytest.approx(135.0)
    with pytest.raises(ValueError, match="4, 4"):
        lidar_patch(np.eye(3))


def test_missing_and_unreadable_map_files_name_the_file(tmp_path):
    path = tmp_path / "maps" / "expansion" / f"{LOCATION}.json"
    with pytest.raises(DataError, match=str(path)):
        MapRasterizer(tmp_path, LOCATION)
    path.parent.mkdir(parents=True)
    path.write_text('{"version": "1.3", "canvas_edge"')
    with pytest.raises(DataError, match=str(path)):
        MapRasterizer(tmp_path, LOCATION)
    MapJson().write(tmp_path)
    body = json.loads(path.read_text())
    del body["walkway"]
    path.write_text(json.dumps(body))
    with pytest.raises(DataError, match="walkway"):
        MapRasterizer(tmp_path, LOCATION)
    broken = MapJson()
    broken.area("drivable_area", (rect(0, 0, 1, 1),))
    broken.tables["polygon"].clear()
    broken.write(tmp_path)
    with pytest.raises(DataError, match=rf"{path}: broken map geometry"):
        MapRasterizer(tmp_path, LOCATION)
    with pytest.raises(DataError, match="unknown nuScenes map location"):
        MapRasterizer(tmp_path, "atlantis")
    with pytest.raises(ConfigError, match="drivable_area roads: choose from layer, segments"):
        MapRasterizer(tmp_path, LOCATION, drivable_area="roads")


def test_rasterizer_for_loads_each_location_once_per_process(street_root):
    first = rasterizer_for(street_root, LOCATION, "layer")
    assert rasterizer_for(str(street_root), LOCATION, "layer") is first
    assert rasterizer_for(street_root, LOCATION, "segments") is not first


def test_real_scene_0061_frame_equals_devkit(scene_0061):
    from nuscenes.nuscenes import NuScenes
    from pyquaternion import Quaternion

    nusc = NuScenes("v1.0-mini", str(scene_0061), verbose=False)
    lidar = nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])

    def matrix(record: dict) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = Quaternion(record["rotation"]).rotation_matrix
        out[:3, 3] = record["translation"]
        return out

    lidar2global = matrix(nusc.get("ego_pose", lidar["ego_pose_token"])) @ matrix(
        nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]))
    location = nusc.get("log", nusc.get("scene", nusc.sample[0]["scene_token"])["log_token"])["location"]
    rasterizer = MapRasterizer(scene_0061, location)
    ours = rasterizer.labels(lidar2global)
    np.testing.assert_array_equal(ours, devkit_labels(rasterizer.map, lidar2global, "layer"))
    assert ours.reshape(6, -1).sum(axis=1).min() >= 2, "every class of the fixture map is in view"


# ---- invalid geometry of real maps --------------------------------------------------------------

BOWTIE = [(0.0, 0.0), (20.0, 20.0), (20.0, 0.0), (0.0, 20.0)]  # self-intersecting at (10, 10)
HALVES = ([(0.0, 0.0), (10.0, 10.0), (0.0, 20.0)], [(20.0, 0.0), (20.0, 20.0), (10.0, 10.0)])


def bowtie_maps(tmp_path: Path) -> tuple[Path, Path, dict[str, str]]:
    """A map whose drivable_area and walkway hold a self-intersecting polygon, and the same map with each
    drawn as its two valid triangles (what repairing it must give); also the bowtie records' tokens."""
    roots, tokens = (tmp_path / "bowtie", tmp_path / "halves"), {}
    for root in roots:
        m = street_map()
        if root.name == "bowtie":
            tokens["drivable_area"] = m.area("drivable_area", (shifted(BOWTIE),))
            tokens["walkway"] = m.area("walkway", (shifted([(x - 30, y) for x, y in BOWTIE]),))
        else:
            m.area("drivable_area", *[(shifted(half),) for half in HALVES])
            for half in HALVES:
                m.area("walkway", (shifted([(x - 30, y) for x, y in half]),))
        m.write(root)
    return *roots, tokens


def test_invalid_polygons_are_repaired_at_load_and_drawn(tmp_path):
    bowtie, halves, _ = bowtie_maps(tmp_path)
    centre = (-11.0, 10.0)  # lidar x = global x: cell (i, j) = (2 (x - cx + 50), 2 (y - cy + 50))
    lidar2global = pose(ORIGIN[0] + centre[0], ORIGIN[1] + centre[1], 0.0)
    with pytest.raises(shapely.errors.GEOSException):  # what the devkit does with the drivable_area bowtie
        devkit_labels(NuScenesMap(str(bowtie), LOCATION), lidar2global, "layer")
    rasterizer = MapRasterizer(bowtie, LOCATION)
    assert rasterizer.repairs.repaired == {"drivable_area": 1, "walkway": 1} and rasterizer.repairs.dropped == {}
    labels = rasterizer.labels(lidar2global)
    expected = devkit_labels(NuScenesMap(str(halves), LOCATION), lidar2global, "layer")
    np.testing.assert_array_equal(labels, expected)
    walkway = labels[NUSCENES_CLASSES.index("walkway")]
    inside = (-25.0, 10.0)  # in the walkway bowtie's left triangle
    assert walkway[int(2 * (inside[0] - centre[0] + 50)), int(2 * (inside[1] - centre[1] + 50))] == 1
    assert MapRasterizer(halves, LOCATION).repairs.count() == 0


def test_unrepairable_polygon_is_left_out_and_reported(tmp_path):
    m = street_map()
    m.write(tmp_path / "valid")
    token = m.area("carpark_area", (shifted([(0.0, 30.0), (math.inf, 35.0), (5.0, 40.0)]),))
    m.write(tmp_path / "infinite")
    rasterizer = MapRasterizer(tmp_path / "infinite", LOCATION)
    assert rasterizer.repairs.dropped == {"carpark_area": [token]} and rasterizer.repairs.repaired == {}
    lidar2global = pose(*ORIGIN, 0.0)
    np.testing.assert_array_equal(rasterizer.labels(lidar2global),
                                  MapRasterizer(tmp_path / "valid", LOCATION).labels(lidar2global))


def break_layer(rasterizer: MapRasterizer, layer: str) -> str:
    """Put an invalid polygon behind the load-time repair into a layer (as a geometry shapely still failed on
    would be), crossing the edge of a patch centred on ORIGIN (a record inside it is not clipped, so cannot
    fail); returns the token it is listed under."""
    index = rasterizer._layers[layer]
    index.geoms[0] = shapely.Polygon(shifted([(4 * x, 4 * y) for x, y in BOWTIE]))
    index.tree = shapely.STRtree(index.geoms)
    return index.tokens[0]


def test_remaining_label_failure_names_layer_and_record(street_root, tmp_path):
    rasterizer = MapRasterizer(street_root, LOCATION)
    token = break_layer(rasterizer, "drivable_area")
    with pytest.raises(nuscenes_map.MapGeometryError, match=rf"{LOCATION}.json: layer drivable_area record {token}"):
        rasterizer.labels(pose(*ORIGIN, 0.0))
