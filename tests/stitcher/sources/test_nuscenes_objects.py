"""Object channels of nuScenes-360 (the ``map+objects`` class set) against an independent rasterisation.

The reference here never uses the module's own geometry: the devkit's ``Box`` is moved into the lidar
frame and rasterised by Lift-Splat-Shoot's rule as LSS writes it (``tests.support.independent_mask``):
its bottom corners rounded to grid cells with LSS's ``bx``/``dx``, then ``cv2.fillPoly``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pyquaternion import Quaternion

from stitcher.classes import CLASS_SETS, NUSCENES_CLASSES, NUSCENES_OBJECT_CLASSES
from stitcher.errors import ConfigError, DataError
from stitcher.sources.nuscenes_objects import ObjectLabels, frame_boxes, object_class, object_labels, rasterize_boxes
from tests.support import LIDAR_XYZ, LIDAR_YAW_DEG, independent_mask, lidar_pose


def annotation(category: str, pose: np.ndarray, lidar_xy, width: float, length: float, yaw_deg: float,
               visibility: str = "4") -> dict:
    """A sample_annotation record (devkit-loaded: with category_name) of a box placed in lidar metres.

    ``yaw_deg`` is the box's heading relative to the lidar x-axis.
    """
    centre = pose @ np.array([lidar_xy[0], lidar_xy[1], -1.0, 1.0])
    heading = math.degrees(math.atan2(pose[1, 0], pose[0, 0])) + yaw_deg
    return {"token": f"ann-{category}-{lidar_xy}", "category_name": category, "visibility_token": visibility,
            "translation": centre[:3].tolist(), "size": [width, length, 1.7],
            "rotation": list(Quaternion(axis=[0, 0, 1], degrees=heading).elements)}


def assert_matches_independent(records: list[dict], pose: np.ndarray, min_visibility: int = 1) -> np.ndarray:
    labels = rasterize_boxes(frame_boxes(records, ObjectLabels(min_visibility)), pose)
    assert labels.shape == (2, 200, 200) and labels.dtype == np.uint8
    kept = [r for r in records if int(r["visibility_token"]) >= min_visibility]
    for c, prefix in enumerate(("vehicle.", "human.pedestrian.")):
        expected, ambiguous = independent_mask(kept, pose, prefix)
        differ = (labels[c] == 1) != expected
        assert not (differ & ~ambiguous).any(), f"{NUSCENES_OBJECT_CLASSES[c]}: {np.argwhere(differ & ~ambiguous)[:5]}"
    return labels


def test_categories_follow_the_prefixes() -> None:
    assert NUSCENES_OBJECT_CLASSES == ("vehicle", "pedestrian")
    for category in ("vehicle.car", "vehicle.truck", "vehicle.bicycle", "vehicle.emergency.police"):
        assert object_class(category) == 0
    for category in ("human.pedestrian.adult", "human.pedestrian.police_officer"):
        assert object_class(category) == 1
    for category in ("animal", "movable_object.barrier", "static_object.bicycle_rack", "human"):
        assert object_class(category) is None


def test_truck_bicycle_pedestrian_and_animal_at_known_places() -> None:
    pose = lidar_pose(LIDAR_XYZ[0], LIDAR_XYZ[1], LIDAR_YAW_DEG)
    records = [
        annotation("vehicle.truck", pose, (12.3, -7.1), 2.6, 10.2, 33.0),  # rotated truck, right and behind
        annotation("vehicle.bicycle", pose, (-20.2, 15.4), 0.6, 1.7, 100.0),  # left and ahead
        annotation("human.pedestrian.adult", pose, (3.1, 30.7), 0.7, 0.8, -60.0),
        annotation("animal", pose, (-8.3, -25.6), 1.0, 1.6, 10.0),
    ]
    labels = assert_matches_independent(records, pose)
    vehicle, pedestrian = labels
    truck = vehicle[:, :100].nonzero()  # j < 100: behind
    assert truck[0].min() > 100  # i > 100: to the right
    # About its area grown by half a cell each side (fillPoly sets the cells its edges cross), in 0.25 m^2 cells.
    assert abs(vehicle[:, :100].sum() * 0.25 - (2.6 + 0.5) * (10.2 + 0.5)) < 4
    assert vehicle[:100, 100:].sum() > 0  # the bicycle, left and ahead
    assert pedestrian.sum() > 0 and pedestrian[:, :100].sum() == 0
    # Nothing around the animal at (-8.3, -25.6) m: i ~ 83, j ~ 49
    assert labels[:, 80:90, 40:60].sum() == 0


def test_a_box_at_the_ego_position_lands_at_the_grid_centre() -> None:
    pose = lidar_pose(-3.0, 7.0, -35.0)
    car = annotation("vehicle.car", pose, (0.0, 0.0), 2.2, 4.2, 90.0)  # heading along lidar y: forward
    vehicle = rasterize_boxes(frame_boxes([car], ObjectLabels()), pose)[0]
    cells = np.argwhere(vehicle)
    assert cells.mean(axis=0).tolist() == [100.0, 100.0]
    # 2.2 m across (lidar x, axis i): corners at cells 100 -+ 2.2, rounded to 98 and 102; 4.2 m along (lidar y,
    # axis j): 100 -+ 4.2 -> 96 and 104; fillPoly sets the corner cells too.
    assert np.ptp(cells[:, 0]) == 4 and np.ptp(cells[:, 1]) == 8


def test_lss_rule_sets_more_cells_than_centres_inside() -> None:
    """A car-sized box: rounding its corners outward-or-inward and filling edges included covers more cells
    than the old "centre inside the footprint" rule, about what LSS-style labels hold."""
    pose = lidar_pose(0.0, 0.0, 0.0)
    car = annotation("vehicle.car", pose, (10.1, 20.3), 1.9, 4.6, 17.0)
    vehicle = rasterize_boxes(frame_boxes([car], ObjectLabels()), pose)[0]
    i, j = np.meshgrid(np.arange(200), np.arange(200), indexing="ij")
    x, y = -50 + 0.5 * i - 10.1, -50 + 0.5 * j - 20.3
    turn = math.radians(17.0)
    centre_inside = ((np.abs(x * math.cos(turn) + y * math.sin(turn)) <= 2.3)
                     & (np.abs(-x * math.sin(turn) + y * math.cos(turn)) <= 0.95))
    assert (vehicle.astype(bool) >= centre_inside).all() and vehicle.sum() > 1.1 * centre_inside.sum()


def test_min_visibility_drops_less_visible_boxes() -> None:
    pose = lidar_pose(*LIDAR_XYZ[:2], LIDAR_YAW_DEG)
    records = [annotation("vehicle.car", pose, (5.3, 5.2), 1.9, 4.5, 0.0, visibility="1"),
               annotation("vehicle.car", pose, (-10.3, 5.2), 1.9, 4.5, 0.0, visibility="2"),
               annotation("human.pedestrian.child", pose, (0.3, -5.2), 0.5, 0.5, 0.0, visibility="3")]
    assert len(frame_boxes(records, ObjectLabels(1))) == 3
    assert len(frame_boxes(records, ObjectLabels(2))) == 2
    assert len(frame_boxes(records, ObjectLabels(4))) == 0
    assert_matches_independent(records, pose, min_visibility=2)
    with pytest.raises(ConfigError, match="^min_visibility 5: choose from 1, 2, 3, 4$"):
        ObjectLabels(5)
    with pytest.raises(DataError, match="visibility_token"):
        frame_boxes([{**records[0], "visibility_token": ""}], ObjectLabels())


def test_the_class_set_decides_the_object_options_once() -> None:
    assert CLASS_SETS["map"].classes == NUSCENES_CLASSES and not CLASS_SETS["map"].objects
    assert CLASS_SETS["map+objects"].classes == NUSCENES_CLASSES + NUSCENES_OBJECT_CLASSES
    assert object_labels("map") is None
    assert object_labels("map+objects") == ObjectLabels() and ObjectLabels().min_visibility == 1
    assert object_labels("map+objects", 3) == ObjectLabels(3)
    with pytest.raises(ConfigError, match=r"^min_visibility 2: needs a class set with objects \(map\+objects\)$"):
        object_labels("map", 2)
    with pytest.raises(ConfigError, match="^min_visibility 0: "):
        object_labels("map+objects", 0)
    with pytest.raises(ConfigError, match=r"^class_set objects: choose from map, map\+objects$") as error:
        object_labels("objects")
    assert error.value.field == "class_set"


@settings(max_examples=30, deadline=None)
@given(lidar=st.tuples(st.floats(-2e3, 2e3), st.floats(-2e3, 2e3), st.floats(-180, 180)),
       boxes=st.lists(st.tuples(st.sampled_from(["vehicle.car", "vehicle.trailer", "human.pedestrian.adult",
                                                 "animal"]),
                                st.floats(-60, 60), st.floats(-60, 60), st.floats(0.2, 12), st.floats(0.2, 20),
                                st.floats(-180, 180)), max_size=6))
def test_footprints_equal_lift_splat_shoot_rasterisation(lidar, boxes) -> None:
    pose = lidar_pose(*lidar)
    records = [annotation(cat, pose, (x, y), w, length, yaw) for cat, x, y, w, length, yaw in boxes]
    assert_matches_independent(records, pose)
