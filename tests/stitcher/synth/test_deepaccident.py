"""stitcher.synth.deepaccident (what ``onebev-synth deepaccident`` writes): documented layout, keys, shapes and
dtypes; calib agrees with images and BEV."""

from __future__ import annotations

import hashlib
import math
import pickle
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import Point

from stitcher.classes import CARLA_TAGS, DEEPACCIDENT_CAMERAS
from stitcher.reports.palette import palette
from stitcher.synth.contact_sheet import MARKER_RADIUS, SURROUND_ORDER, deepaccident_contact_sheet
from stitcher.synth.deepaccident import SPEED_MPS, WORLD_LOCATION, make_deepaccident
from stitcher.synth.raster import ASPHALT, GROUND_COLOURS, WALKWAY
from stitcher.synth.world import make_world

SIZE, BEV = (200, 112), 400
NAME = re.compile(r"^Town\d+\w*_type\d{3}_subtype\d{4}_scenario\d{5}$")


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth-deepaccident")
    make_deepaccident(out, seed=1, scenarios_per_split={"train": 1, "val": 1}, frames_per_scenario=2,
                      image_size=SIZE, bev_size=BEV)
    return out


def _frames(root: Path) -> list[tuple[str, str, str]]:
    """(scenario_type, scenario, frame) of every listed frame, found the way the readers find them."""
    out = []
    for split in ("train", "val"):
        for line in (root / f"{split}.txt").read_text().splitlines():
            scenario_type, scenario = line.split(" ")
            for label in sorted((root / scenario_type / "ego_vehicle" / "label" / scenario).glob("*.txt")):
                out.append((scenario_type, scenario, label.stem))
    return out


def test_layout_lists_scenarios_and_frames(root):
    frames = _frames(root)
    assert len(frames) == 4
    for scenario_type, scenario, frame in frames:
        assert NAME.match(scenario) and re.fullmatch(rf"{scenario}_\d{{3}}", frame)
        agent = root / scenario_type / "ego_vehicle"
        for camera in DEEPACCIDENT_CAMERAS:
            image = cv2.imread(str(agent / camera / scenario / f"{frame}.jpg"))
            assert image.shape == (SIZE[1], SIZE[0], 3)
        for folder in ("calib", "BEV_instance_camera", "lidar01"):
            assert any((agent / folder / scenario).glob(f"{frame}.*"))
        assert (root / scenario_type / "meta" / f"{scenario}.txt").is_file()


def test_calib_keys_shapes_and_intrinsics(root):
    scenario_type, scenario, frame = _frames(root)[0]
    with open(root / scenario_type / "ego_vehicle" / "calib" / scenario / f"{frame}.pkl", "rb") as f:
        calib = pickle.load(f)
    expected = {"ego_to_world", "lidar_to_ego"} | {f"{kind}_{c}" for c in DEEPACCIDENT_CAMERAS
                                                    for kind in ("lidar_to", "intrinsic")}
    assert set(calib) == expected
    for key, value in calib.items():
        assert value.dtype == np.float64 and value.shape == ((3, 3) if key.startswith("intrinsic") else (4, 4))
    for camera in DEEPACCIDENT_CAMERAS:
        fov = 110.0 if camera == "Camera_Back" else 70.0
        f = SIZE[0] / 2 / math.tan(math.radians(fov / 2))
        # K @ P: the UE x axis (optical axis) lands in column 0 as (cx, cy, 1).
        np.testing.assert_allclose(calib[f"intrinsic_{camera}"],
                                   [[SIZE[0] / 2, f, 0], [SIZE[1] / 2, 0, -f], [1, 0, 0]], atol=1e-9)


def _project(calib, camera: str, carla_point) -> tuple[int, int]:
    """Pixel of a CARLA world point through ego_to_world, lidar_to_ego, lidar_to_Camera and intrinsic."""
    world_to_lidar = np.linalg.inv(calib["ego_to_world"] @ calib["lidar_to_ego"])
    p = calib[f"intrinsic_{camera}"] @ (calib[f"lidar_to_{camera}"] @ world_to_lidar @ [*carla_point, 1.0])[:3]
    return int(round(p[0] / p[2])), int(round(p[1] / p[2]))


def test_calib_projects_the_world_where_the_images_show_it(root):
    world = make_world(WORLD_LOCATION, 1)
    walkway = world.union("walkway")
    checked = 0
    for scenario_type, scenario, frame in _frames(root):
        agent = root / scenario_type / "ego_vehicle"
        with open(agent / "calib" / scenario / f"{frame}.pkl", "rb") as f:
            calib = pickle.load(f)
        m = calib["ego_to_world"]
        x, y, yaw = m[0, 3], -m[1, 3], -math.atan2(m[1, 0], m[0, 0])  # back to the right-handed world
        image = cv2.imread(str(agent / "Camera_Front" / scenario / f"{frame}.jpg")).astype(int)
        ahead = 15.0  # metres: the walkway 6.8 m to the right is still inside the 70 degree view
        for lateral, cls in ((0.0, ASPHALT), (-6.8, WALKWAY)):  # the lane ahead; the walkway to its right
            gx = x + ahead * math.cos(yaw) - lateral * math.sin(yaw)
            gy = y + ahead * math.sin(yaw) + lateral * math.cos(yaw)
            if cls == WALKWAY and not walkway.buffer(-0.8).contains(Point(gx, gy)):
                continue  # a driveway or a junction interrupts the walkway here
            u, v = _project(calib, "Camera_Front", (gx, -gy, 0.0))
            assert 0 <= u < SIZE[0] and 0 <= v < SIZE[1]
            assert np.abs(image[v, u] - GROUND_COLOURS[cls]).mean() < 30
            checked += 1
    assert checked >= 4


def test_bev_image_documented_shape_tags_and_orientation(root):
    world = make_world(WORLD_LOCATION, 1)
    walkway = world.union("walkway").buffer(-0.5)
    roads = world.union("drivable_area").buffer(-0.5)
    valid = {i for i, name in enumerate(CARLA_TAGS) if name not in ("sky", "traffic_sign")}
    checked = 0
    for scenario_type, scenario, frame in _frames(root):
        agent = root / scenario_type / "ego_vehicle"
        data = np.load(agent / "BEV_instance_camera" / scenario / f"{frame}.npz")["data"]
        assert data.shape == (BEV, BEV, 4) and data.dtype == np.uint8
        tags = data[..., 2]
        assert set(np.unique(tags)) <= valid and 7 in tags and 8 in tags
        with open(agent / "calib" / scenario / f"{frame}.pkl", "rb") as f:
            m = pickle.load(f)["ego_to_world"]
        x, y, yaw = m[0, 3], -m[1, 3], -math.atan2(m[1, 0], m[0, 0])
        # Probe 6 m to each side and 15 m ahead: rows grow backwards, columns grow to the right.
        for forward, left in ((0.0, 6.0), (0.0, -6.0), (15.0, 0.0), (-15.0, 0.0)):
            gx = x + forward * math.cos(yaw) - left * math.sin(yaw)
            gy = y + forward * math.sin(yaw) + left * math.cos(yaw)
            row, col = int(BEV / 2 - forward / 0.1), int(BEV / 2 - left / 0.1)
            if walkway.contains(Point(gx, gy)):
                assert tags[row, col] == 8
                checked += 1
            elif roads.contains(Point(gx, gy)):
                assert tags[row, col] in (6, 7)
                checked += 1
    assert checked >= 8
    # Vehicles carry an instance id in channels 0-1, everything else none.
    ids = data[..., 0].astype(int) | data[..., 1].astype(int) << 8
    assert np.all((ids > 0) == (tags == 10))


def test_labels_have_ego_velocity_then_vehicle_rows(root):
    for scenario_type, scenario, frame in _frames(root):
        lines = (root / scenario_type / "ego_vehicle" / "label" / scenario / f"{frame}.txt").read_text().splitlines()
        vx, vy = map(float, lines[0].split())
        assert math.hypot(vx, vy) == pytest.approx(SPEED_MPS, rel=1e-3)
        for line in lines[1:]:
            fields = line.split()
            assert len(fields) == 13 and fields[0] == "car" and fields[12] in ("True", "False")
            assert all(math.isfinite(float(v)) for v in fields[1:10]) and int(fields[10]) > 0


def test_contact_sheet_shows_the_first_frames_cameras_and_bev_tags(root):
    sheet, layout = deepaccident_contact_sheet(root, tile_width=SIZE[0] // 2)
    scenario_type, scenario, frame = _frames(root)[0]
    agent = root / scenario_type / "ego_vehicle"
    assert [DEEPACCIDENT_CAMERAS[i] for i in SURROUND_ORDER] == [
        "Camera_FrontLeft", "Camera_Front", "Camera_FrontRight", "Camera_BackLeft", "Camera_Back", "Camera_BackRight"]
    for slot, index in enumerate(SURROUND_ORDER):
        jpeg = cv2.imread(str(agent / DEEPACCIDENT_CAMERAS[index] / scenario / f"{frame}.jpg"))
        top, left, h, w = layout.tile_box(slot)
        np.testing.assert_array_equal(sheet[top:top + h, left:left + w],
                                      cv2.resize(jpeg, (w, h), interpolation=cv2.INTER_AREA))
    tags = np.load(agent / "BEV_instance_camera" / scenario / f"{frame}.npz")["data"][..., 2]
    top, left, side, _ = layout.map_box
    expected = palette("deepaccident")[cv2.resize(tags, (side, side), interpolation=cv2.INTER_NEAREST)][..., ::-1]
    rows, cols = np.indices((side, side))
    off_marker = np.maximum(abs(rows - side // 2), abs(cols - side // 2)) > MARKER_RADIUS + 2
    np.testing.assert_array_equal(sheet[top:top + side, left:left + side][off_marker], expected[off_marker])
    assert sheet.shape[:2] == layout.size(len(np.unique(tags)))


def test_same_seed_gives_byte_identical_files(tmp_path):
    options = dict(scenarios_per_split={"train": 1}, frames_per_scenario=1, image_size=(64, 36), bev_size=100)
    for name in "ab":
        make_deepaccident(tmp_path / name, seed=5, **options)
    digests = [{str(p.relative_to(tmp_path / n)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted((tmp_path / n).rglob("*")) if p.is_file()} for n in "ab"]
    assert digests[0] == digests[1] and len(digests[0]) > 10
