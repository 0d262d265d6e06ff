"""Class lists and camera orders of the two benchmarks (docs/panorama.md and docs/bev.md)."""

from __future__ import annotations

from dataclasses import dataclass

NUSCENES_CAMERAS = (
    "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT",
)
DEEPACCIDENT_CAMERAS = (
    "Camera_Back", "Camera_BackLeft", "Camera_FrontLeft", "Camera_Front", "Camera_FrontRight",
    "Camera_BackRight",
)
REFERENCE_CAMERA_INDEX = 3  # C4 = front camera, the panorama's forward direction
NOMINAL_FOV_DEG = (110.0, 70.0, 70.0, 70.0, 70.0, 70.0)  # the paper's per-camera FOVs, C1..C6

NUSCENES_CLASSES = (
    "drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider",
)
# Object channels, appended after the map classes by a class set with objects, each holding the boxes whose
# category name starts with its prefix (vehicle.* as Lift-Splat-Shoot, so bicycles count and animals do not).
NUSCENES_OBJECT_PREFIXES = {"vehicle": "vehicle.", "pedestrian": "human.pedestrian."}
NUSCENES_OBJECT_CLASSES = tuple(NUSCENES_OBJECT_PREFIXES)


@dataclass(frozen=True)
class ClassSet:
    """What a nuScenes-360 class set labels: its channels in order, and whether annotated boxes are rasterised
    into the object channels (``stitcher.sources.nuscenes_objects``)."""

    classes: tuple[str, ...]
    objects: bool


CLASS_SETS = {
    "map": ClassSet(NUSCENES_CLASSES, objects=False),
    "map+objects": ClassSet(NUSCENES_CLASSES + NUSCENES_OBJECT_CLASSES, objects=True),
}
"""The nuScenes-360 class sets by name (the ``class_set`` of a build)."""

# nuScenes map expansion layers rasterised into each class, per ``drivable_area`` choice.
NUSCENES_CLASS_LAYERS = {
    "layer": {
        "drivable_area": ("drivable_area",),
        "ped_crossing": ("ped_crossing",),
        "walkway": ("walkway",),
        "stop_line": ("stop_line",),
        "carpark_area": ("carpark_area",),
        "divider": ("road_divider", "lane_divider"),
    },
}
NUSCENES_CLASS_LAYERS["segments"] = {
    **NUSCENES_CLASS_LAYERS["layer"], "drivable_area": ("road_segment", "lane"),
}

# CARLA 0.9.10-0.9.13 semantic tags (old numbering), index = tag.
CARLA_TAGS = (
    "unlabeled", "building", "fence", "other", "pedestrian", "pole", "road_line", "road",
    "side_walk", "vegetation", "vehicles", "wall", "traffic_sign", "sky", "ground", "bridge",
    "rail_track", "guard_rail", "traffic_light", "static", "dynamic", "water", "terrain",
)
DEEPACCIDENT_TAGS = (1, 2, 4, 5, 6, 7, 8, 9, 10, 11, 14, 15, 17, 19, 20, 21, 22)
DEEPACCIDENT_CLASSES = tuple(CARLA_TAGS[t] for t in DEEPACCIDENT_TAGS)
