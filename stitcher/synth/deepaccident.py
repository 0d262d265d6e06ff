"""Write the procedural world in the DeepAccident raw layout (docs/bev.md, DeepAccident-360).

``<out>/<scenario_type>/ego_vehicle/{Camera_*,calib,label,lidar01,BEV_instance_camera}/<scenario>/
<scenario>_<NNN>.*``, ``<out>/<scenario_type>/meta/<scenario>.txt`` and ``<out>/<split>.txt``.

Frames. The world is right-handed (x east, y north, z up). CARLA's world is left-handed: a CARLA
point is (x, -y, z) of ours, so a yaw of ours is the negated CARLA yaw. Vehicle, lidar and
camera frames use UE axes (x forward, y right, z up). ``ego_to_world`` maps ego UE coordinates
to CARLA world coordinates; ``lidar_to_Camera_<X>`` maps lidar UE coordinates into the camera's
UE frame (x along the optical axis); ``intrinsic_Camera_<X>`` is K @ P with the UE -> optical
axis swap P folded in, so pixel ~ intrinsic @ lidar_to_Camera[:3] @ [p, 1].

BEV_instance_camera ``data``: (bev_size, bev_size, 4) uint8 BGRA seen from above at 0.1 m/px,
centred on the ego, forward up (row 0 = bev_size/20 m ahead), the ego's left on the left;
channel 2 = CARLA semantic tag (old numbering), channels 0-1 = vehicle instance id (low, high byte).

``as_shipped`` writes the root as the DeepAccident download is laid out instead (docs/bev.md): split
files in ``split_txt_files/``, BEV images with 3 channels (BGR), calibration
recomputed for every frame in float32 from world transforms (so it jitters from frame to frame, as
the real files do; taken about the town's centre, since CARLA towns lie within a few hundred metres
of their origin), and every scenario written twice, as an ``..._accident`` and a ``..._normal`` twin
of the same name (the twin drives a little further along the route).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from stitcher.classes import DEEPACCIDENT_CAMERAS
from stitcher.errors import ConfigError
from stitcher.stitching.camera import Camera
from stitcher.synth.files import write_bytes, write_image, write_npz, write_pickle
from stitcher.synth.raster import top_view_rasters
from stitcher.synth.render import Scene, render_camera, render_lidar
from stitcher.synth.world import Pose, World, make_world

Progress = Callable[[int, int], None]

SCENARIO_TYPES = ("type1_subtype1_accident", "type1_subtype1_normal", "type1_subtype2_accident",
                  "type1_subtype2_normal")
TOWNS = ("Town03", "Town04", "Town05", "Town10HD")
WORLD_LOCATION = "singapore-onenorth"  # the template town the scenarios drive in
FRAME_RATE_HZ = 10.0
SPEED_MPS = 8.0
BEV_RESOLUTION_M = 0.1
LABEL_RANGE_M = 60.0
# Camera yaw in UE's convention (degrees, positive = to the right) and horizontal FOV.
CAMERA_YAW_DEG = {"Camera_Back": 180.0, "Camera_BackLeft": -110.0, "Camera_FrontLeft": -55.0,
                  "Camera_Front": 0.0, "Camera_FrontRight": 55.0, "Camera_BackRight": 110.0}
CAMERA_FOV_DEG = {name: (110.0 if name == "Camera_Back" else 70.0) for name in DEEPACCIDENT_CAMERAS}
CAMERA_MOUNT_M = (1.2, 0.6, 1.7)  # half length and half width of the mounting ellipse, height
LIDAR_HEIGHT_M = 1.9
SPLIT_FOLDER_AS_SHIPPED = "split_txt_files"
TWIN_OFFSET_M = 15.0  # how much further along the route a normal twin starts than its accident twin
FLIP_Y = np.diag([1.0, -1.0, 1.0])  # right-handed <-> left-handed (UE / CARLA) coordinates
UE_TO_OPTICAL = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _rigid(rotation: np.ndarray, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix


def _yaw_ue(degrees: float) -> np.ndarray:
    """Rotation of a UE frame turned ``degrees`` to the right (about z, in UE coordinates)."""
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_calibration(name: str, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, Camera]:
    """(camera_to_ego 4x4 in UE axes, intrinsic K @ P, the renderer's ``Camera``) of one camera.

    The renderer's camera is camera->ego in the right-handed ego frame with OpenCV optical axes.
    """
    width, height = image_size
    yaw = CAMERA_YAW_DEG[name]
    a, b, z = CAMERA_MOUNT_M
    position = np.array([a * math.cos(math.radians(yaw)), b * math.sin(math.radians(yaw)), z])
    camera_to_ego = _rigid(_yaw_ue(yaw), position)
    f = (width / 2) / math.tan(math.radians(CAMERA_FOV_DEG[name]) / 2)
    K = np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    camera = Camera(name, width, height, K, FLIP_Y @ _yaw_ue(yaw) @ UE_TO_OPTICAL.T, FLIP_Y @ position,
                    CAMERA_FOV_DEG[name])
    return camera_to_ego, K @ UE_TO_OPTICAL, camera


def ego_to_world(pose: Pose) -> np.ndarray:
    """4x4 ego (UE axes) -> CARLA world of a right-handed ego pose."""
    return _rigid(FLIP_Y @ pose.rotation @ FLIP_Y, FLIP_Y @ pose.translation)


def bev_image(pose: Pose, tags, ids, size: int) -> np.ndarray:
    """The (size, size, 4) uint8 BEV_instance_camera image at ``pose`` (module docstring)."""
    half = size * BEV_RESOLUTION_M / 2
    centres = (np.arange(size) + 0.5) * BEV_RESOLUTION_M
    forward, left = np.meshgrid(half - centres, half - centres, indexing="ij")  # row -> forward, col -> left
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    xy = np.stack([pose.x + c * forward - s * left, pose.y + s * forward + c * left], axis=-1)
    instance = ids.sample(xy)
    image = np.empty((size, size, 4), dtype=np.uint8)
    image[..., 0], image[..., 1] = instance & 0xFF, instance >> 8
    image[..., 2], image[..., 3] = tags.sample(xy), 255
    return image


def jittered(matrix: np.ndarray) -> np.ndarray:
    """A matrix as a float32 file stores it."""
    return matrix.astype(np.float32)


def shipped_lidar_to_camera(ego_to_town: np.ndarray, camera_to_ego: np.ndarray, lidar_to_ego: np.ndarray
                            ) -> np.ndarray:
    """``inv(T_town_camera) @ T_town_lidar`` computed in float32, as the real files are recomputed per frame."""
    town_camera = jittered(ego_to_town) @ jittered(camera_to_ego)
    town_lidar = jittered(ego_to_town) @ jittered(lidar_to_ego)
    return np.linalg.inv(town_camera) @ town_lidar


class _ScenarioWriter:
    def __init__(self, out: Path, world: World, image_size: tuple[int, int], bev_size: int, as_shipped: bool):
        self.out, self.world, self.image_size, self.bev_size = out, world, image_size, bev_size
        self.as_shipped = as_shipped
        xmin, ymin, xmax, ymax = world.bounds
        self.town_centre = FLIP_Y @ np.array([(xmin + xmax) / 2, (ymin + ymax) / 2, 0.0])  # CARLA axes
        self.caster = Scene(world)
        self.tags, self.ids = top_view_rasters(world, self.caster.ground)
        self.cameras = {name: camera_calibration(name, image_size) for name in DEEPACCIDENT_CAMERAS}
        self.lidar_to_ego = _rigid(np.eye(3), (0.0, 0.0, LIDAR_HEIGHT_M))
        self.vehicles = [(n + 1, b) for n, b in enumerate(b for b in world.boxes if b.kind == "vehicle")]

    def scenario(self, scenario_type: str, name: str, start_m: float, frames: int, on_frame) -> None:
        base = self.out / scenario_type / "ego_vehicle"
        for k in range(frames):
            pose = self.world.pose_at(start_m + SPEED_MPS * k / FRAME_RATE_HZ)
            frame = f"{name}_{k + 1:03d}"
            calib = self._calib(pose)
            for camera_name, (_, _, camera) in self.cameras.items():
                write_image(base / camera_name / name / f"{frame}.jpg", render_camera(self.caster, camera, pose))
            write_pickle(base / "calib" / name / f"{frame}.pkl", calib)
            lidar_rh = _rigid(pose.rotation, pose.to_global([0.0, 0.0, LIDAR_HEIGHT_M]))
            points = render_lidar(self.caster, lidar_rh)[:, :4] * np.array([1.0, -1.0, 1.0, 1.0], np.float32)
            write_npz(base / "lidar01" / name / f"{frame}.npz", data=points)
            write_bytes(base / "label" / name / f"{frame}.txt", self._label(pose, calib, points).encode())
            bev = bev_image(pose, self.tags, self.ids, self.bev_size)
            write_npz(base / "BEV_instance_camera" / name / f"{frame}.npz",
                      data=np.ascontiguousarray(bev[..., :3]) if self.as_shipped else bev)
            on_frame()
        meta = (f"ClearNoon 0 car 1 car 0.0 same front_side {frames}\n colliding agents: none\n"
                f" road_type: four-way junction\n ego_vehicle_direction: straight\n")
        write_bytes(self.out / scenario_type / "meta" / f"{name}.txt", meta.encode())

    def _calib(self, pose: Pose) -> dict[str, np.ndarray]:
        """The calib dict of a frame: exact float64, or as shipped (float32, recomputed from the town frame)."""
        calib: dict[str, np.ndarray] = {"ego_to_world": ego_to_world(pose), "lidar_to_ego": self.lidar_to_ego.copy()}
        ego_to_town = calib["ego_to_world"].copy()
        ego_to_town[:3, 3] -= self.town_centre
        for camera_name, (camera_to_ego, intrinsic, _) in self.cameras.items():
            if self.as_shipped:
                extrinsic = shipped_lidar_to_camera(ego_to_town, camera_to_ego, self.lidar_to_ego)
            else:
                extrinsic = np.linalg.inv(camera_to_ego) @ self.lidar_to_ego
            calib[f"lidar_to_Camera_{camera_name[7:]}"] = extrinsic
            calib[f"intrinsic_Camera_{camera_name[7:]}"] = intrinsic.copy()
        return {key: jittered(value) for key, value in calib.items()} if self.as_shipped else calib

    def _label(self, pose: Pose, calib: Mapping[str, np.ndarray], points: np.ndarray) -> str:
        """Line 0: ego velocity (CARLA world m/s); then the parked cars within range, in the lidar frame."""
        velocity = FLIP_Y[:2, :2] @ (SPEED_MPS * np.array([math.cos(pose.yaw), math.sin(pose.yaw)]))
        lines = [f"{velocity[0]:.4f} {velocity[1]:.4f}"]
        world_to_lidar = np.linalg.inv(calib["ego_to_world"] @ self.lidar_to_ego)
        for instance_id, car in self.vehicles:
            if math.hypot(car.x - pose.x, car.y - pose.y) > LABEL_RANGE_M:
                continue
            centre = world_to_lidar @ np.array([car.x, -car.y, car.height / 2, 1.0])
            yaw = -(car.yaw - pose.yaw)  # left-handed lidar frame
            local = points[:, :2] - centre[:2]
            c, s = math.cos(yaw), math.sin(yaw)
            inside = ((np.abs(c * local[:, 0] + s * local[:, 1]) <= car.length / 2)
                      & (np.abs(-s * local[:, 0] + c * local[:, 1]) <= car.width / 2))
            count = int(inside.sum())
            lines.append(f"car {centre[0]:.4f} {centre[1]:.4f} {centre[2]:.4f} {car.length:.4f} {car.width:.4f} "
                         f"{car.height:.4f} {yaw:.4f} 0.0000 0.0000 {instance_id} {count} {count > 0}")
        return "\n".join(lines) + "\n"


def make_deepaccident(out_dir: str | Path, *, seed: int = 0,
                      scenarios_per_split: Mapping[str, int] | None = None, frames_per_scenario: int = 6,
                      image_size: tuple[int, int] = (1600, 900), bev_size: int = 1200,
                      as_shipped: bool = False, progress: Progress | None = None) -> dict[str, Any]:
    """Synthesise a DeepAccident-format root in ``out_dir`` (ego_vehicle agent only).

    Args:
        scenarios_per_split: scenarios per split file, default ``{"train": 2, "val": 1}``.
        frames_per_scenario: frames per scenario, numbered ``_001`` on, 10 Hz.
        image_size: camera (width, height), pixels.
        bev_size: side of the square BEV image in pixels (0.1 m each).
        as_shipped: lay the root out as the download is (module docstring): split files in
            ``split_txt_files/``, 3-channel BEV, float32 per-frame calibration, accident/normal twins.
        progress: called as ``progress(frames_done, frames_total)`` after every frame.

    Returns:
        ``{"root", "scenarios", "frames", "splits": {split: [scenario, ...]}}`` (twins are two
        scenarios of one name).

    Raises:
        ConfigError: naming the first refused argument (a count, size or frame number out of range).
    """
    splits = dict(scenarios_per_split or {"train": 2, "val": 1})
    if any(n < 0 for n in splits.values()) or not sum(splits.values()):
        raise ConfigError("scenarios_per_split", splits,
                          "need a non-negative count per split and at least one scenario")
    if frames_per_scenario < 1 or frames_per_scenario > 999:
        raise ConfigError("frames_per_scenario", frames_per_scenario, "must be in 1..999")
    if min(image_size) < 8:
        raise ConfigError("image_size", f"{image_size[0]}x{image_size[1]}", "both sides must be at least 8 pixels")
    if bev_size < 10:
        raise ConfigError("bev_size", bev_size, "must be at least 10 pixels")
    out = Path(out_dir)
    world = make_world(WORLD_LOCATION, seed)
    writer = _ScenarioWriter(out, world, tuple(image_size), bev_size, as_shipped)
    twins = 2 if as_shipped else 1
    total = sum(splits.values()) * frames_per_scenario * twins
    done, listing, index = 0, {}, 0
    span = (frames_per_scenario - 1) * SPEED_MPS / FRAME_RATE_HZ + (TWIN_OFFSET_M if as_shipped else 0.0)
    usable = world.route.length - 120.0 - span
    for split, count in splits.items():
        listing[split] = []
        for _ in range(count):
            scenario_type = SCENARIO_TYPES[index % len(SCENARIO_TYPES)]
            subtype = int(scenario_type.split("_")[1][len("subtype"):])
            name = f"{TOWNS[index % len(TOWNS)]}_type001_subtype{subtype:04d}_scenario{index + 1:05d}"
            start = 60.0 + (index * 0.37 % 1.0) * max(usable, 0.0)  # spread scenarios over the route

            def on_frame() -> None:
                nonlocal done
                done += 1
                if progress is not None:
                    progress(done, total)

            written = [(scenario_type, start)]
            if as_shipped:  # the same scenario name under the accident and the normal type folder
                kind = scenario_type.rsplit("_", 1)[0]
                written = [(f"{kind}_accident", start), (f"{kind}_normal", start + TWIN_OFFSET_M)]
            for twin_type, twin_start in written:
                writer.scenario(twin_type, name, twin_start, frames_per_scenario, on_frame)
                listing[split].append((twin_type, name))
            index += 1
        split_file = (out / SPLIT_FOLDER_AS_SHIPPED if as_shipped else out) / f"{split}.txt"
        write_bytes(split_file, "".join(f"{t} {n}\n" for t, n in listing[split]).encode())
    return {"root": str(out), "scenarios": index * twins, "frames": done,
            "splits": {split: [n for _, n in entries] for split, entries in listing.items()}}
