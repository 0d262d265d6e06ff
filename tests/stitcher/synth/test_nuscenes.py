"""stitcher.synth.nuscenes (what ``onebev-synth nuscenes`` writes): the real devkit reads it, masks sit where
each scene's district put them, images match the map."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from nuscenes.utils import splits
from pyquaternion import Quaternion
from shapely import affinity
from shapely.geometry import LineString, MultiLineString, Point, Polygon, box
from shapely.ops import unary_union

from stitcher.classes import NUSCENES_CAMERAS, NUSCENES_CLASSES
from stitcher.errors import DataError
from stitcher.reports.palette import palette
from stitcher.stitching.camera import Camera
from stitcher.synth.caster import MAX_DISTANCE_M
from stitcher.synth.contact_sheet import (MARKER_RADIUS, SURROUND_ORDER, compose, nuscenes_contact_sheet,
                                          write_contact_sheet)
from stitcher.synth.nuscenes import make_nuscenes, scene_names, scene_worlds
from stitcher.synth.raster import ASPHALT, GRASS, GROUND_COLOURS
from stitcher.synth.render import Scene, camera_rays, cast_rays, render_camera, render_rays
from stitcher.synth.rig import nuscenes_rig
from stitcher.synth.world import Box, Pose, World, make_world

# A seed whose two districts hold every map layer near the route, a car park with a hole and a crossing ahead.
SEED = 9
SIZE = (160, 90)
ROOT = dict(seed=SEED, scenes=2, frames_per_scene=5)  # scene-0061 (singapore-onenorth), scene-0103 (boston-seaport)
ALL_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line",
              "carpark_area", "road_divider", "lane_divider")
POLYGON_LAYERS = ALL_LAYERS[:8]
PATCH_M, CANVAS = 100.0, 200


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth-nuscenes")
    make_nuscenes(out, image_size=SIZE, **ROOT)
    return out


@pytest.fixture(scope="module")
def nusc(root) -> NuScenes:
    return NuScenes("v1.0-mini", str(root), verbose=False)


@pytest.fixture(scope="module")
def worlds() -> dict[str, World]:
    """The root's districts by scene name, as make_nuscenes drives them."""
    return scene_worlds("v1.0-mini", ROOT["scenes"], ROOT["frames_per_scene"], SEED)


def _scene_name(nusc: NuScenes, sample: dict) -> str:
    return nusc.get("scene", sample["scene_token"])["name"]


def _location(nusc: NuScenes, sample: dict) -> str:
    return nusc.get("log", nusc.get("scene", sample["scene_token"])["log_token"])["location"]


def _lidar_global(nusc: NuScenes, sample: dict) -> np.ndarray:
    """lidar2global of a sample (ego2global @ lidar2ego), as the builder computes it."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs, ep = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), nusc.get("ego_pose", sd["ego_pose_token"])
    matrices = []
    for record in (ep, cs):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = Quaternion(record["rotation"]).rotation_matrix, record["translation"]
        matrices.append(m)
    return matrices[0] @ matrices[1]


def _mask_value(mask: np.ndarray, centre: np.ndarray, point) -> int:
    """The axis-aligned (patch_angle 0) mask at a global point: row ~ global y, column ~ global x."""
    col = int((point[0] - centre[0] + PATCH_M / 2) / (PATCH_M / CANVAS))
    row = int((point[1] - centre[1] + PATCH_M / 2) / (PATCH_M / CANVAS))
    return int(mask[row, col])


def _inside_probe(polygon: Polygon) -> Point | None:
    """A point at least 1 m inside ``polygon`` (away from rasterisation edges), if there is one."""
    core = polygon.buffer(-1.0)
    return None if core.is_empty else core.representative_point()


def test_devkit_loads_every_table_with_linked_records(root, nusc):
    assert {s["name"] for s in nusc.scene} == {splits.mini_train[0], splits.mini_val[0]}
    assert len({log["location"] for log in nusc.log}) == 2
    for scene in nusc.scene:
        tokens, token = [], scene["first_sample_token"]
        while token:
            tokens.append(token)
            token = nusc.get("sample", token)["next"]
        assert len(tokens) == scene["nbr_samples"] == 5 and tokens[-1] == scene["last_sample_token"]
        stamps = [nusc.get("sample", t)["timestamp"] for t in tokens]
        assert np.all(np.diff(stamps) == 500_000)
    for sample in nusc.sample:
        assert len(sample["data"]) == 7
        path, boxes, K = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
        image = cv2.imread(path)
        assert image.shape == (SIZE[1], SIZE[0], 3) and K.shape == (3, 3)
        lidar = np.fromfile(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]), dtype=np.float32)
        assert lidar.size > 0 and lidar.size % 5 == 0
    assert all(a["num_lidar_pts"] >= 0 for a in nusc.sample_annotation) and nusc.instance
    # Every log but the first carries its own (perturbed) rig.
    rigs = {tuple(np.round(cs["translation"], 6)) for cs in nusc.calibrated_sensor}
    assert len(rigs) > 7


def test_parked_cars_and_walkers_are_annotated_boxes_of_their_scenes_district(nusc, worlds):
    """Each annotation is a box of its kind in its scene's district (real schema); a pedestrian stands on a
    walkway."""
    walkways = {name: world.union("walkway") for name, world in worlds.items()}
    seen = set()
    for record in nusc.sample_annotation:
        scene = _scene_name(nusc, nusc.get("sample", record["sample_token"]))
        kind = {"vehicle.car": "vehicle", "human.pedestrian.adult": "pedestrian"}[record["category_name"]]
        matches = [b for b in worlds[scene].boxes if b.kind == kind
                   and math.hypot(b.x - record["translation"][0], b.y - record["translation"][1]) < 1e-6]
        assert len(matches) == 1
        thing = matches[0]
        assert record["size"] == pytest.approx([thing.width, thing.length, thing.height])
        assert Quaternion(record["rotation"]).yaw_pitch_roll[0] == pytest.approx(math.remainder(thing.yaw, math.tau))
        assert record["visibility_token"] in {"1", "2", "3", "4"}
        attribute = nusc.get("attribute", record["attribute_tokens"][0])["name"]
        assert attribute == {"vehicle": "vehicle.parked", "pedestrian": "pedestrian.standing"}[kind]
        if kind == "pedestrian":
            assert walkways[scene].contains(Point(thing.x, thing.y))
        seen.add(kind)
    assert seen == {"vehicle", "pedestrian"}
    # Walkers are drawn last, from a random stream of their own (test_world.py).
    for world in worlds.values():
        walkers = sum(b.kind == "pedestrian" for b in world.boxes)
        assert walkers >= 1 and all(b.kind == "pedestrian" for b in world.boxes[-walkers:])


def test_map_masks_show_each_layer_where_the_scenes_district_has_it(root, nusc, worlds):
    """A layer's mask of a frame's patch is set where the district holds 1 m^2 (lines: 2 m) of it well inside the
    patch and empty where it holds none of it (so no other district reaches the patch); every layer shows up."""
    maps = {loc: NuScenesMap(str(root), loc) for loc in {log["location"] for log in nusc.log}}
    shown = dict.fromkeys(ALL_LAYERS, 0)
    for sample in nusc.sample:
        world = worlds[_scene_name(nusc, sample)]
        centre = _lidar_global(nusc, sample)[:2, 3]
        patch_box = (centre[0], centre[1], PATCH_M, PATCH_M)
        polygons = maps[_location(nusc, sample)].get_map_mask(patch_box, 0.0, list(POLYGON_LAYERS), (CANVAS, CANVAS))
        assert polygons.shape == (8, CANVAS, CANVAS) and polygons.dtype == np.uint8
        masks = dict(zip(POLYGON_LAYERS, polygons))
        try:  # devkit 1.2.0 crashes on a divider that leaves and re-enters the patch (docs/bev.md)
            masks.update(zip(ALL_LAYERS[8:], maps[_location(nusc, sample)].get_map_mask(
                patch_box, 0.0, list(ALL_LAYERS[8:]), (CANVAS, CANVAS))))
        except TypeError as error:
            assert "MultiLineString" in str(error)
        patch = box(*(centre - PATCH_M / 2), *(centre + PATCH_M / 2))
        for layer, mask in masks.items():
            geometry = world.union(layer)
            inside = geometry.intersection(patch.buffer(-1.0))
            if (inside.area >= 1.0) if layer in POLYGON_LAYERS else (inside.length >= 2.0):
                assert mask.sum() >= 2, layer
                shown[layer] += 1
            elif geometry.intersection(patch.buffer(1.0)).is_empty:
                assert mask.sum() == 0, layer
    assert all(shown.values()), shown


def test_masks_are_where_the_world_put_them(root, nusc, worlds):
    checked = {"walkway": 0, "ped_crossing": 0, "carpark_hole": 0, "driveway": 0, "crossing_ahead": 0}
    maps = {loc: NuScenesMap(str(root), loc) for loc in {log["location"] for log in nusc.log}}
    for sample in nusc.sample:
        location, world = _location(nusc, sample), worlds[_scene_name(nusc, sample)]
        lidar = _lidar_global(nusc, sample)
        centre, heading = lidar[:2, 3], lidar[:2, 1]  # nuScenes lidar y points forward
        layers = ["drivable_area", "road_segment", "lane", "ped_crossing", "walkway", "carpark_area"]
        mask = dict(zip(layers, maps[location].get_map_mask(
            (centre[0], centre[1], PATCH_M, PATCH_M), 0.0, layers, (CANVAS, CANVAS))))
        near = box(*(centre - 45.0), *(centre + 45.0))
        for layer in ("walkway", "ped_crossing"):
            for feature in world.layer(layer):
                probe = _inside_probe(feature.geometry.intersection(near))
                if probe is not None:
                    assert _mask_value(mask[layer], centre, probe.coords[0]) == 1
                    checked[layer] += 1
                    ahead = np.dot(np.array(probe.coords[0]) - centre, heading)
                    lateral = abs(np.cross(heading, np.array(probe.coords[0]) - centre))
                    checked["crossing_ahead"] += layer == "ped_crossing" and 5.0 < ahead < 40.0 and lateral < 6.0
        for feature in world.layer("carpark_area"):
            hole = Polygon(feature.geometry.interiors[0]).representative_point()
            if near.contains(hole):
                assert _mask_value(mask["carpark_area"], centre, hole.coords[0]) == 0
                probe = _inside_probe(feature.geometry.intersection(near))
                assert _mask_value(mask["carpark_area"], centre, probe.coords[0]) == 1
                checked["carpark_hole"] += 1
        driveways = world.union("drivable_area").difference(world.union("road_segment")).buffer(-0.5)
        for piece in getattr(driveways, "geoms", [driveways]):
            probe = piece.representative_point()
            if piece.area > 20 and near.contains(probe):
                values = [_mask_value(mask[layer], centre, probe.coords[0]) for layer in ("drivable_area",
                                                                                            "road_segment", "lane")]
                assert values == [1, 0, 0]
                checked["driveway"] += 1
    assert all(count > 0 for count in checked.values()), checked


def test_a_camera_pixel_whose_ray_hits_the_road_shows_road_colour(root, nusc, worlds):
    sample = nusc.sample[2]
    world = worlds[_scene_name(nusc, sample)]
    scene = Scene(world)
    # A ray that meets the ground at a box's foot hits the box's wall at the ground's distance: leave those out.
    feet = unary_union([b.footprint() for b in world.boxes]).buffer(0.5)
    checked = {ASPHALT: 0, GRASS: 0}
    for channel in ("CAM_FRONT", "CAM_BACK_LEFT", "CAM_FRONT_RIGHT"):
        sd = nusc.get("sample_data", sample["data"][channel])
        cs, ep = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]), nusc.get("ego_pose", sd["ego_pose_token"])
        camera = Camera(channel, *SIZE, cs["camera_intrinsic"], Quaternion(cs["rotation"]).rotation_matrix,
                        cs["translation"], 70.0)
        yaw = Quaternion(ep["rotation"]).yaw_pitch_roll[0]
        origin, rays = camera_rays(camera, Pose(ep["translation"][0], ep["translation"][1], yaw))
        image = cv2.imread(str(root / sd["filename"])).reshape(-1, 3).astype(int)
        t = -origin[0, 2] / np.minimum(rays[:, 2], -1e-9)
        ground = origin[0, :2] + t[:, None] * rays[:, :2]
        distance = t * np.linalg.norm(rays, axis=1)  # metres to the ground along the ray
        unoccluded = (rays[:, 2] < 0) & np.isclose(cast_rays(scene, origin, rays).depth, distance, rtol=1e-4)
        unoccluded &= (distance < 25.0) & ~shapely.contains_xy(feet, ground[:, 0], ground[:, 1])
        raster = scene.ground
        for cls in checked:
            # The 3 x 3 neighbourhood on the ground must be the class too (JPEG blurs edges).
            same = np.ones(len(rays), bool)
            for dx in (-0.4, 0.0, 0.4):
                for dy in (-0.4, 0.0, 0.4):
                    same &= raster.sample(ground + (dx, dy), outside=GRASS) == cls
            pick = np.flatnonzero(same & unoccluded)
            assert np.all(np.abs(image[pick] - GROUND_COLOURS[cls]).mean(axis=1) < 30)
            checked[cls] += len(pick)
    assert min(checked.values()) > 20, checked


def test_contact_sheet_tiles_are_the_first_frames_jpegs_in_surround_order(root, nusc, tmp_path):
    assert [NUSCENES_CAMERAS[i] for i in SURROUND_ORDER] == [
        "CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]
    sheet, layout = nuscenes_contact_sheet(root, "v1.0-mini", tile_width=SIZE[0] // 2)
    write_contact_sheet(tmp_path / "sheet.png", sheet)
    image = cv2.imread(str(tmp_path / "sheet.png"))
    assert (layout.tile_width, layout.tile_height) == (SIZE[0] // 2, SIZE[1] // 2)
    assert image.shape == (*layout.size(len(NUSCENES_CLASSES)), 3)
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    for slot, index in enumerate(SURROUND_ORDER):
        jpeg = cv2.imread(nusc.get_sample_data_path(sample["data"][NUSCENES_CAMERAS[index]]))
        small = cv2.resize(jpeg, (layout.tile_width, layout.tile_height), interpolation=cv2.INTER_AREA)
        top, left, h, w = layout.tile_box(slot)
        np.testing.assert_array_equal(image[top:top + h, left:left + w], small)


def test_contact_sheet_refuses_cameras_of_different_sizes():
    images = [np.zeros((9, 16, 3), np.uint8)] * 5 + [np.zeros((18, 32, 3), np.uint8)]
    with pytest.raises(DataError, match="camera CAM_BACK_RIGHT: image is 32x18"):
        compose(images, NUSCENES_CAMERAS, np.zeros((4, 4, 3), np.uint8), [], "title", "map")


def test_contact_sheet_map_shows_the_world_around_the_lidar_forward_up(root, nusc, worlds):
    sheet, layout = nuscenes_contact_sheet(root, "v1.0-mini", tile_width=SIZE[0])
    top, left, side, _ = layout.map_box
    panel = sheet[top:top + side, left:left + side].astype(int)
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    world = worlds[nusc.scene[0]["name"]]
    lidar = _lidar_global(nusc, sample)
    # Panel pixel centres in global metres: rows run backwards, columns to the right. The patch turns
    # with the yaw of the lidar x axis (the vehicle's right); forward is that axis turned left by 90 degrees.
    rows, cols = np.mgrid[0:side:2, 0:side:2]
    forward, right = PATCH_M / 2 - (rows + 0.5) * PATCH_M / side, (cols + 0.5) * PATCH_M / side - PATCH_M / 2
    right_axis = lidar[:2, 0] / np.linalg.norm(lidar[:2, 0])
    forward_axis = np.array([-right_axis[1], right_axis[0]])
    xy = lidar[:2, 3] + forward[..., None] * forward_axis + right[..., None] * right_axis
    areas = unary_union([world.union(layer) for layer in ("ped_crossing", "stop_line", "carpark_area", "walkway")])
    # Lines are drawn 1 m thick from vertices truncated to the 0.5 m cells: keep 2 m clear of them.
    lines = unary_union([world.union("road_divider"), world.union("lane_divider")]).buffer(2.0)
    markings = unary_union([areas, lines])
    expected = {  # only cells 1 m clear of any class edge (the mask has 0.5 m cells)
        "walkway": world.union("walkway").buffer(-1.0),
        "drivable_area": world.union("drivable_area").buffer(-1.0).difference(areas.buffer(1.0)).difference(lines),
        "carpark_area": world.union("carpark_area").buffer(-1.0),
    }
    off_marker = np.maximum(abs(rows - side // 2), abs(cols - side // 2)) > MARKER_RADIUS + 2
    bgr = palette("nuscenes-360")[:, ::-1]
    for name, region in expected.items():
        inside = shapely.contains_xy(region, xy[..., 0], xy[..., 1]) & off_marker
        assert inside.sum() > 50, name
        assert np.all(panel[rows[inside], cols[inside]] == bgr[NUSCENES_CLASSES.index(name)]), name
    nothing = ~shapely.contains_xy(unary_union([markings, world.union("drivable_area")]).buffer(1.0), xy[..., 0],
                                   xy[..., 1])
    assert nothing.sum() > 50 and np.all(panel[rows[nothing], cols[nothing]] == 255)


def _tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tmp_path):
    options = dict(scenes=2, frames_per_scene=2, image_size=(96, 54))
    make_nuscenes(tmp_path / "a", seed=7, **options)
    make_nuscenes(tmp_path / "b", seed=7, **options)
    make_nuscenes(tmp_path / "c", seed=8, **options)
    a, b, c = (_tree_digest(tmp_path / name) for name in "abc")
    assert a == b and len(a) > 30
    assert len(a) == len(c) and a != c  # another seed: another world and other tokens


def test_template_town_holds_a_divider_that_leaves_and_reenters_a_patch():
    """Its U-shaped main road: a lane divider clipped by a 100 m patch turned with the ego is two lines."""
    world = make_world("singapore-onenorth", 0)
    found = False
    for distance in np.arange(0.0, world.route.length, 10.0):
        pose = world.pose_at(float(distance))
        patch = affinity.rotate(box(pose.x - 50, pose.y - 50, pose.x + 50, pose.y + 50), pose.yaw,
                                origin=(pose.x, pose.y), use_radians=True)
        found |= any(isinstance(f.geometry.intersection(patch), MultiLineString) for f in world.layer("lane_divider"))
    assert found


@settings(max_examples=30, deadline=None)
@given(x=st.floats(-30, 30), y=st.floats(-30, 30), z=st.floats(0.5, 20), yaw=st.floats(-3.2, 3.2),
       length=st.floats(1, 10), width=st.floats(1, 10), height=st.floats(1, 10), aim=st.floats(0.05, 0.95))
def test_ray_aimed_at_a_box_hits_its_surface_first(x, y, z, yaw, length, width, height, aim):
    target = Box("vehicle", 0.0, 0.0, length, width, height, yaw, (0, 0, 0))
    if target.footprint().buffer(0.5).contains(Point(x, y)):
        return  # the origin must be outside the box
    world = World("singapore-onenorth", 0, [], [target], LineString([(0, 0), (1, 0)]))
    origin = np.array([[x, y, z]])
    aim_point = np.array([0.0, 0.0, aim * height])
    direction = aim_point - origin
    hit_distance = cast_rays(world, origin, direction).depth[0]
    assert hit_distance <= np.linalg.norm(direction) + 1e-6
    hit = origin[0] + direction[0] / np.linalg.norm(direction) * hit_distance
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([c * hit[0] + s * hit[1], -s * hit[0] + c * hit[1], hit[2]])
    excess = np.abs(local - [0, 0, height / 2]) - [length / 2, width / 2, height / 2]
    # On the surface, not inside or beyond, up to the float32 rounding of the returned distance.
    assert np.max(excess) == pytest.approx(0.0, abs=1e-6 + np.finfo(np.float32).eps * hit_distance)


def _brute_force_depth(origin: np.ndarray, directions: np.ndarray, boxes: list[Box]) -> np.ndarray:
    """Hit distances by testing every ray against every box and the ground (no grid, no culling)."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        best = np.full(len(d), np.inf)
        for b in boxes:
            c, s = math.cos(b.yaw), math.sin(b.yaw)
            rx, ry = origin[0] - b.x, origin[1] - b.y
            lo = np.array([c * rx + s * ry, -s * rx + c * ry, origin[2] - b.height / 2])
            ld = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
            half = np.array([b.length, b.width, b.height]) / 2
            t0, t1 = (-half - lo) / ld, (half - lo) / ld
            t_in, t_out = np.minimum(t0, t1).max(axis=1), np.maximum(t0, t1).min(axis=1)
            best = np.minimum(best, np.where((t_in <= t_out) & (t_in > 1e-6), t_in, np.inf))
        ground = np.where(d[:, 2] < -1e-9, -origin[2] / d[:, 2], np.inf)
    depth = np.where(best <= ground, best, ground)
    return np.where(depth < MAX_DISTANCE_M, depth, np.inf)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_grid_and_horizon_culling_find_the_same_nearest_hit_as_testing_every_box(seed):
    rng = np.random.default_rng(seed)
    boxes = [Box("building" if h > 3 else "vehicle", *rng.uniform(-80, 80, 2), *rng.uniform(0.3, 25, 2), h,
                 rng.uniform(-math.pi, math.pi), (90, 90, 90)) for h in rng.uniform(0.5, 30, 40)]
    world = World("singapore-onenorth", 0, [], boxes, LineString([(0, 0), (1, 0)]))
    origin = np.array([*rng.uniform(-60, 60, 2), rng.uniform(0.3, 35)])
    directions = rng.normal(size=(3000, 3)) * (1, 1, 0.3)  # many rays near the horizon
    expected = _brute_force_depth(origin, directions, boxes)
    scene = Scene(world)
    shared = cast_rays(scene, origin[None], directions).depth  # one origin: grid + horizon culling
    per_ray = cast_rays(scene, np.repeat(origin[None], len(directions), axis=0), directions).depth  # grid only
    np.testing.assert_allclose(shared, expected, rtol=1e-5)
    np.testing.assert_array_equal(shared, per_ray)


@pytest.mark.parametrize("size, distance", [((96, 54), 90.0), ((33, 17), 230.0)])
def test_render_camera_makes_the_same_rays_as_camera_rays(size, distance):
    world = make_world("boston-seaport", 1)
    scene, pose = Scene(world), world.pose_at(distance)
    for camera in nuscenes_rig(size):
        origin, rays = camera_rays(camera, pose)
        np.testing.assert_array_equal(render_camera(scene, camera, pose),
                                      render_rays(scene, origin, rays).reshape(size[1], size[0], 3))


def test_scene_names_are_the_devkits_without_importing_it():
    assert scene_names("v1.0-mini") == splits.mini_train + splits.mini_val
    assert scene_names("v1.0-trainval", 30) == splits.train[:20] + splits.val[:10]
    assert scene_names("v1.0-test", 3) == splits.test[:3]
    probe = "import sys; from stitcher.synth.nuscenes import scene_names; scene_names('v1.0-trainval'); " \
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'nuscenes'))"
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout == "[]\n"
