"""Write a synthetic dataset in the real nuScenes on-disk format (v1.0 tables + map expansion).

Layout (what the devkit and the builder read):
``<out>/<version>/*.json`` (all 13 tables), ``<out>/maps/expansion/<location>.json``,
``<out>/maps/<token>.png`` (a placeholder the ``map`` table names), ``<out>/samples/CAM_*/*.jpg``,
``<out>/samples/LIDAR_TOP/*.pcd.bin`` and optionally ``<gt_pano_dir>/<sample_token>.png``.

Scenes take their names from ``nuscenes.utils.splits`` so the version's splits select them; they
alternate between locations, three scenes per log, and every log but the first carries a
slightly perturbed rig. Every scene drives in a district of its own (``world.make_district``: its
own road layout, far from the others in its location's map, which holds all of them), rendered
from that district alone. The ego drives the district's route at a constant speed from the
district's start; key frames are 2 Hz; each camera fires at its real delay before the lidar and is
rendered from the ego pose at its own timestamp (``synchronous=True`` renders every sensor from
the lidar's pose instead).
"""

from __future__ import annotations

import ast
import functools
import importlib.util
import math
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from pyquaternion import Quaternion

from stitcher.classes import NUSCENES_CAMERAS, REFERENCE_CAMERA_INDEX
from stitcher.errors import ConfigError, OneBevError
from stitcher.stitching.camera import Rig
from stitcher.synth.files import write_bytes, write_image, write_json
from stitcher.synth.map_json import map_expansion
from stitcher.synth.render import Scene, render_camera, render_lidar, render_panorama
from stitcher.synth.rig import LIDAR_CHANNEL, calibrated_sensor_records, perturbed_records
from stitcher.synth.tokens import Tokens
from stitcher.synth.world import LOCATIONS, Box, Pose, World, make_district

Progress = Callable[[int, int], None]

DEFAULT_LOCATIONS = LOCATIONS[:2]
SPEED_MPS = 8.0
KEYFRAME_INTERVAL_US = 500_000
SCENES_PER_LOG = 3
ANNOTATION_RANGE_M = 50.0
FIRST_TIMESTAMP_US = 1532402927647951
# Each camera's capture time relative to LIDAR_TOP in a real key frame, microseconds.
CAMERA_DELAY_US = {"CAM_FRONT": -35491, "CAM_FRONT_RIGHT": -27612, "CAM_BACK_RIGHT": -20058,
                   "CAM_BACK": -10426, "CAM_BACK_LEFT": -528, "CAM_FRONT_LEFT": -43107}
_VEHICLE = {"singapore": ("n015", 8), "boston": ("n008", -4)}  # vehicle name, UTC offset hours
CHANNELS = (*NUSCENES_CAMERAS, LIDAR_CHANNEL)
VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")


@dataclass(frozen=True)
class _ScenePlan:
    name: str
    location: str
    log: int
    slot: int  # the scene's place within its log
    district: int  # the scene's district among its location's


@functools.lru_cache(maxsize=1)
def _devkit_splits() -> SimpleNamespace:
    """The scene lists of ``nuscenes.utils.splits`` (``train``, ``val``, ``test``, ``mini_train``, ...).

    Importing anything under ``nuscenes`` imports the whole devkit (about 1.5 s), so this runs only
    the module's top-level assignments -- the devkit's own list expressions -- from its source file.
    """
    spec = importlib.util.find_spec("nuscenes")  # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        raise OneBevError("nuscenes-devkit is not installed: it names the scenes (pip install nuscenes-devkit)")
    path = Path(spec.submodule_search_locations[0]) / "utils" / "splits.py"
    module = ast.parse(path.read_text(), str(path))
    module.body = [node for node in module.body if isinstance(node, ast.Assign)]
    namespace: dict[str, Any] = {}
    exec(compile(module, str(path), "exec"), namespace)
    return SimpleNamespace(**{k: v for k, v in namespace.items() if isinstance(v, list)})


def scene_names(version: str, scenes: int | None = None) -> list[str]:
    """Scene names of ``version`` from ``nuscenes.utils.splits`` (train first, then val).

    mini: all 10 by default; trainval: 4 train + 2 val by default, about a third val for N;
    test: 2 test scenes by default. Raises ConfigError for an unknown version or scene count out of range.
    """
    splits = _devkit_splits()
    if version not in VERSIONS:
        raise ConfigError("version", version, f"choose one of {', '.join(VERSIONS)}")
    if scenes is not None and scenes < 1:
        raise ConfigError("scenes", scenes, "need at least one scene")
    if version == "v1.0-test":
        return list(splits.test[: scenes or 2])
    train, val = (splits.mini_train, splits.mini_val) if version == "v1.0-mini" else (splits.train, splits.val)
    if scenes is None:
        scenes = len(train) + len(val) if version == "v1.0-mini" else 6
    if scenes > len(train) + len(val):
        raise ConfigError("scenes", scenes, f"{version} has only {len(train) + len(val)} scene names")
    n_val = min(len(val), max(1 if scenes > 1 else 0, round(scenes / 3)))
    if version == "v1.0-mini" and scenes == len(train) + len(val):
        n_val = len(val)
    return list(train[: scenes - n_val]) + list(val[:n_val])


def _plan(names: list[str]) -> list[_ScenePlan]:
    """Alternate the scenes between locations, one district each, ``SCENES_PER_LOG`` consecutive scenes per log."""
    locations = [DEFAULT_LOCATIONS[i % len(DEFAULT_LOCATIONS)] for i in range(len(names))]
    plans, logs = [], {}
    for i, (name, location) in enumerate(zip(names, locations)):
        rank = locations[:i].count(location)
        log_key = (location, rank // SCENES_PER_LOG)
        logs.setdefault(log_key, len(logs))
        plans.append(_ScenePlan(name, location, logs[log_key], rank % SCENES_PER_LOG, rank))
    return plans


def _span_m(frames_per_scene: int) -> float:
    """Metres the ego drives from a scene's first key frame to its last."""
    return (frames_per_scene - 1) * KEYFRAME_INTERVAL_US / 1e6 * SPEED_MPS


def scene_worlds(version: str = "v1.0-mini", scenes: int | None = None, frames_per_scene: int = 8,
                 seed: int = 0) -> dict[str, World]:
    """Each scene's district, by scene name, as ``make_nuscenes`` with the same arguments drives them."""
    return {plan.name: make_district(plan.location, seed, plan.district, _span_m(frames_per_scene))
            for plan in _plan(scene_names(version, scenes))}


def _log_record(tokens: Tokens, index: int, location: str) -> tuple[dict[str, Any], int]:
    """A log record and its first timestamp (microseconds): one log per hour of synthetic driving."""
    vehicle, utc_hours = _VEHICLE[location.split("-")[0]]
    start_us = FIRST_TIMESTAMP_US + index * 3_600_000_000
    local = datetime.fromtimestamp(start_us / 1e6, timezone(timedelta(hours=utc_hours)))
    logfile = f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{local:%z}"
    record = {"token": tokens("log", index), "logfile": logfile, "vehicle": vehicle,
              "date_captured": f"{local:%Y-%m-%d}", "location": location}
    return record, start_us


def _static_tables(tokens: Tokens) -> dict[str, list[dict[str, Any]]]:
    """sensor, category, attribute and visibility: a few records shaped like the real ones."""
    sensor = [{"token": tokens("sensor", ch), "channel": ch, "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"}
              for ch in CHANNELS]
    category = [{"token": tokens("category", name), "name": name, "description": text} for name, text in (
        ("vehicle.car", "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans."),
        ("human.pedestrian.adult", "Adult subcategory."),
        ("movable_object.barrier", "Temporary road barrier placed in the scene in order to redirect traffic."),
    )]
    attribute = [{"token": tokens("attribute", name), "name": name, "description": text} for name, text in (
        ("vehicle.moving", "Vehicle is moving."),
        ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
        ("pedestrian.standing", "The human is standing."),
    )]
    visibility = [{"description": f"visibility of whole object is between {lo} and {hi}%", "token": str(i + 1),
                   "level": f"v{lo}-{hi}"} for i, (lo, hi) in enumerate(((0, 40), (40, 60), (60, 80), (80, 100)))]
    return {"sensor": sensor, "category": category, "attribute": attribute, "visibility": visibility}


def _transform(translation, rotation) -> np.ndarray:
    """4x4 from a translation (3,) and a [w, x, y, z] quaternion."""
    matrix = np.eye(4)
    matrix[:3, :3] = Quaternion(rotation).rotation_matrix
    matrix[:3, 3] = translation
    return matrix


class _Writer:
    """Accumulates the tables while rendering scene by scene."""

    def __init__(self, out: Path, seed: int, image_size: tuple[int, int], gt_pano_dir: Path | None,
                 synchronous: bool):
        self.out, self.seed, self.image_size = out, seed, image_size
        self.gt_pano_dir, self.synchronous = gt_pano_dir, synchronous
        self.tokens = Tokens(seed, "nuscenes")
        self.tables: dict[str, list[dict[str, Any]]] = {
            name: [] for name in ("instance", "calibrated_sensor", "ego_pose", "log", "scene", "sample",
                                  "sample_data", "sample_annotation", "map")}
        self.tables.update(_static_tables(self.tokens))
        self.sensor_token = {r["channel"]: r["token"] for r in self.tables["sensor"]}
        # The (category, attribute) of each annotated box kind.
        self.annotated = {"vehicle": (self.tokens("category", "vehicle.car"), self.tokens("attribute", "vehicle.parked")),
                          "pedestrian": (self.tokens("category", "human.pedestrian.adult"),
                                         self.tokens("attribute", "pedestrian.standing"))}
        self.logs: dict[int, tuple[dict[str, Any], int, dict[str, str], Rig, dict[str, dict]]] = {}

    def log(self, index: int, location: str):
        """The log's record, start time, calibrated_sensor tokens, rig and raw records (made once)."""
        if index not in self.logs:
            record, start_us = _log_record(self.tokens, index, location)
            calib = calibrated_sensor_records(self.image_size)
            if index > 0:
                calib = perturbed_records(calib, np.random.default_rng([self.seed, index]))
            cs_tokens = {}
            for channel in CHANNELS:
                cs_tokens[channel] = self.tokens("calibrated_sensor", index, channel)
                self.tables["calibrated_sensor"].append({
                    "token": cs_tokens[channel], "sensor_token": self.sensor_token[channel], **calib[channel]})
            rig = Rig.from_nuscenes(calib, self.image_size, NUSCENES_CAMERAS)
            self.tables["log"].append(record)
            self.logs[index] = (record, start_us, cs_tokens, rig, calib)
        return self.logs[index]

    def scene(self, plan: _ScenePlan, frames: int, world: World, caster: Scene,
              on_frame: Callable[[], None]) -> None:
        log, log_start, cs_tokens, rig, calib = self.log(plan.log, plan.location)
        first_us = log_start + (plan.slot + 1) * 60_000_000
        scene_token = self.tokens("scene", plan.name)
        sample_tokens = [self.tokens("sample", plan.name, k) for k in range(frames)]
        lidar_to_ego = _transform(calib[LIDAR_CHANNEL]["translation"], calib[LIDAR_CHANNEL]["rotation"])
        previous_data = {channel: "" for channel in CHANNELS}
        annotations: dict[int, list[dict[str, Any]]] = {}

        def pose_at(timestamp: int) -> Pose:
            return world.pose_at(world.start_m + SPEED_MPS * (timestamp - first_us) / 1e6)

        for k, sample_token in enumerate(sample_tokens):
            lidar_us = first_us + k * KEYFRAME_INTERVAL_US
            lidar_pose = pose_at(lidar_us)
            self.tables["sample"].append({
                "token": sample_token, "timestamp": lidar_us, "scene_token": scene_token,
                "prev": sample_tokens[k - 1] if k else "", "next": sample_tokens[k + 1] if k + 1 < frames else ""})
            for index, channel in enumerate(CHANNELS):
                stamp = lidar_us + CAMERA_DELAY_US.get(channel, 0)
                pose = lidar_pose if self.synchronous else pose_at(stamp)
                filename = f"samples/{channel}/{log['logfile']}__{channel}__{stamp}"
                if channel == LIDAR_CHANNEL:
                    filename += ".pcd.bin"
                    points = render_lidar(caster, self._pose_matrix(pose) @ lidar_to_ego)
                    write_bytes(self.out / filename, points.tobytes())
                    self._annotate(world, pose, lidar_to_ego, points, sample_token, annotations)
                else:
                    filename += ".jpg"
                    write_image(self.out / filename, render_camera(caster, rig[index], pose))
                self._sample_data(sample_token, channel, cs_tokens[channel], stamp, pose, filename, previous_data)
            if self.gt_pano_dir is not None:
                front = rig[REFERENCE_CAMERA_INDEX].rotation[:, 2]
                pano = render_panorama(caster, rig.mean_translation, math.atan2(front[1], front[0]), lidar_pose)
                write_image(self.gt_pano_dir / f"{sample_token}.png", pano)
            on_frame()
        self._instances(plan.name, world, annotations)
        self.tables["scene"].append({
            "token": scene_token, "log_token": log["token"], "nbr_samples": frames, "name": plan.name,
            "description": f"Synthetic drive in {plan.location}, district {plan.district}: {world.description}",
            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1]})

    @staticmethod
    def _pose_matrix(pose: Pose) -> np.ndarray:
        matrix = np.eye(4)
        matrix[:3, :3], matrix[:3, 3] = pose.rotation, pose.translation
        return matrix

    def _sample_data(self, sample_token, channel, cs_token, stamp, pose, filename, previous) -> None:
        token = self.tokens("sample_data", sample_token, channel)
        self.tables["ego_pose"].append({"token": token, "timestamp": stamp, "rotation": pose.quaternion,
                                        "translation": pose.translation.tolist()})
        camera = channel != LIDAR_CHANNEL
        record = {"token": token, "sample_token": sample_token, "ego_pose_token": token,
                  "calibrated_sensor_token": cs_token, "timestamp": stamp, "fileformat": "jpg" if camera else "pcd",
                  "is_key_frame": True, "height": self.image_size[1] if camera else 0,
                  "width": self.image_size[0] if camera else 0, "filename": filename,
                  "prev": previous[channel], "next": ""}
        if previous[channel]:
            self._by_token("sample_data", previous[channel])["next"] = token
        previous[channel] = token
        self.tables["sample_data"].append(record)

    def _by_token(self, table: str, token: str) -> dict[str, Any]:
        # The record to patch is always among the last few appended.
        return next(r for r in reversed(self.tables[table]) if r["token"] == token)

    def _annotate(self, world: World, pose: Pose, lidar_to_ego: np.ndarray, points: np.ndarray,
                  sample_token: str, annotations: dict[int, list[dict[str, Any]]]) -> None:
        """Boxes of the parked cars and pedestrians within ``ANNOTATION_RANGE_M`` of the ego, lidar points counted.

        The visibility token stands in for the real (camera-based) one by the lidar points on the box:
        none -> 1 (0-40 %), under 5 -> 2, under 20 -> 3, else 4 (80-100 %).
        """
        global_points = points[:, :3] @ (self._pose_matrix(pose) @ lidar_to_ego)[:3, :3].T
        global_points += (self._pose_matrix(pose) @ lidar_to_ego)[:3, 3]
        for index, thing in enumerate(world.boxes):
            if thing.kind not in self.annotated or math.hypot(thing.x - pose.x, thing.y - pose.y) > ANNOTATION_RANGE_M:
                continue
            local = _in_box(global_points, thing)
            visibility = 1 + int(np.searchsorted([1, 5, 20], local, side="right"))
            annotations.setdefault(index, []).append({
                "token": self.tokens("sample_annotation", sample_token, index), "sample_token": sample_token,
                "instance_token": "", "visibility_token": str(visibility),
                "attribute_tokens": [self.annotated[thing.kind][1]],
                "translation": [thing.x, thing.y, thing.height / 2], "size": [thing.width, thing.length, thing.height],
                "rotation": list(Quaternion(axis=[0, 0, 1], angle=thing.yaw).elements), "prev": "", "next": "",
                "num_lidar_pts": int(local), "num_radar_pts": 0})

    def _instances(self, scene_name: str, world: World, annotations: dict[int, list[dict[str, Any]]]) -> None:
        for index, records in sorted(annotations.items()):
            token = self.tokens("instance", scene_name, index)
            for k, record in enumerate(records):
                record["instance_token"] = token
                record["prev"] = records[k - 1]["token"] if k else ""
                record["next"] = records[k + 1]["token"] if k + 1 < len(records) else ""
            self.tables["sample_annotation"].extend(records)
            self.tables["instance"].append({
                "token": token, "category_token": self.annotated[world.boxes[index].kind][0],
                "nbr_annotations": len(records),
                "first_annotation_token": records[0]["token"], "last_annotation_token": records[-1]["token"]})


def _in_box(points: np.ndarray, car: Box) -> int:
    """How many global points lie inside the box."""
    c, s = math.cos(car.yaw), math.sin(car.yaw)
    dx, dy = points[:, 0] - car.x, points[:, 1] - car.y
    inside = ((np.abs(c * dx + s * dy) <= car.length / 2) & (np.abs(-s * dx + c * dy) <= car.width / 2)
              & (points[:, 2] >= 0) & (points[:, 2] <= car.height))
    return int(inside.sum())


def make_nuscenes(out_dir: str | Path, *, seed: int = 0, version: str = "v1.0-mini", scenes: int | None = None,
                  frames_per_scene: int = 8, image_size: tuple[int, int] = (400, 225),
                  gt_pano_dir: str | Path | None = None, progress: Progress | None = None,
                  synchronous: bool = False) -> dict[str, Any]:
    """Synthesise a nuScenes-format data root in ``out_dir``; see the module docstring.

    Args:
        seed: world and token seed; the same arguments give byte-identical files.
        version: ``v1.0-mini``, ``v1.0-trainval`` or ``v1.0-test`` (the table folder and split names).
        scenes: number of scenes (default: every mini scene; 4 train + 2 val for trainval).
        frames_per_scene: key frames per scene (2 Hz).
        image_size: camera (width, height) in pixels; intrinsics scaled from 1600x900.
        gt_pano_dir: if given, the ideal 600x9600 panorama of each key frame, ``<sample_token>.png``.
        progress: called as ``progress(frames_done, frames_total)`` after every key frame.
        synchronous: render every sensor of a key frame from the lidar's ego pose.

    Returns:
        ``{"root", "version", "scenes", "samples", "locations"}`` (counts and the sorted locations).

    Raises:
        ConfigError: naming the first refused argument (version, scene or frame count, image size).
    """
    if frames_per_scene < 1:
        raise ConfigError("frames_per_scene", frames_per_scene, "need at least one frame")
    if min(image_size) < 8:
        raise ConfigError("image_size", f"{image_size[0]}x{image_size[1]}", "both sides must be at least 8 pixels")
    plans = _plan(scene_names(version, scenes))
    out = Path(out_dir)
    used = sorted({plan.location for plan in plans})
    worlds = scene_worlds(version, scenes, frames_per_scene, seed)
    writer = _Writer(out, seed, tuple(image_size), None if gt_pano_dir is None else Path(gt_pano_dir), synchronous)
    total, done = len(plans) * frames_per_scene, 0

    def on_frame() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    for location in used:
        mine = [plan for plan in plans if plan.location == location]
        for plan in mine:
            writer.scene(plan, frames_per_scene, worlds[plan.name], Scene(worlds[plan.name]), on_frame)
        write_json(out / "maps" / "expansion" / f"{location}.json",
                   map_expansion(location, [worlds[plan.name] for plan in mine], seed))
        map_token = writer.tokens("map", location)
        writer.tables["map"].append({
            "token": map_token, "log_tokens": [r["token"] for r in writer.tables["log"] if r["location"] == location],
            "category": "semantic_prior", "filename": f"maps/{map_token}.png"})
        write_image(out / "maps" / f"{map_token}.png", np.zeros((8, 8), np.uint8))
    for table, records in writer.tables.items():
        write_json(out / version / f"{table}.json", records)
    return {"root": str(out), "version": version, "scenes": len(plans), "samples": len(writer.tables["sample"]),
            "locations": used}
