"""Camera images, ideal panoramas and lidar scans of a procedural world, ray cast (``caster``).

A ``Scene`` holds what the caster needs of a world, built once: the ground-class raster, the
packed boxes and their grid. Large casts run on numba's threads, small ones on the calling thread.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numba
import numpy as np
from numba import parallel_chunksize

from stitcher.stitching.camera import Camera
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH, panorama_to_ego, ray_directions
from stitcher.synth.caster import SKY_HORIZON, SKY_ZENITH, BoxGrid, box_horizon, cast_camera_kernel, cast_kernel
from stitcher.synth.raster import GROUND_COLOURS, Raster, ground_raster
from stitcher.synth.world import BOX_KINDS, Pose, World

HORIZON_BINS = 2048  # azimuth bins of the per-origin box horizon (0.18 degrees each)
_CHUNK_RAYS = 4096  # rays per parallel work item: sky rows and box rows cost differently
# Below this many rays a cast runs on one thread: waking the pool (and its spin-wait on a busy
# machine) costs more than the split saves.
PARALLEL_MIN_RAYS = 150_000


@dataclass(frozen=True)
class RayHits:
    """Per-ray results: BGR colours (N, 3) uint8 and hit distance (N,) float32 metres (inf = sky)."""

    colours: np.ndarray
    depth: np.ndarray


class Scene:
    """A world prepared for ray casting: its ground raster, packed box arrays and box grid (built once)."""

    def __init__(self, world: World, ground: Raster | None = None):
        self.world = world
        self.ground = ground if ground is not None else ground_raster(world)
        boxes = world.boxes
        self.box_params = np.array(
            [(b.x, b.y, b.length / 2, b.width / 2, b.height, np.cos(b.yaw), np.sin(b.yaw)) for b in boxes],
            dtype=np.float64).reshape(-1, 7)
        self.box_colours = np.array([b.colour for b in boxes], dtype=np.float64).reshape(-1, 3)
        self.box_kinds = np.array([BOX_KINDS.index(b.kind) for b in boxes], dtype=np.int64)
        self.grid = BoxGrid.build(self.box_params)
        g, grid = self.ground, self.grid
        # The caster's ground, solids and grid arguments (``caster.cast_kernel``), the same for every cast.
        self._world_args = (
            (g.data, g.x0, g.y0, 1.0 / g.resolution, GROUND_COLOURS.astype(np.float64)),
            (self.box_params, self.box_colours, self.box_kinds, float(self.box_params[:, 4].max(initial=0.0))),
            (grid.x0, grid.y0, grid.cell, grid.rows, grid.cols, grid.start, grid.boxes, grid.top))

    def _kernel_args(self, origin: np.ndarray | None) -> tuple:
        """All caster arguments but the rays and outputs; the box horizon needs a shared ``origin``."""
        if origin is not None:
            horizon = box_horizon(*origin, self.box_params, HORIZON_BINS)
        else:  # no shared origin: one bin that culls nothing
            horizon = (np.full(1, np.inf), np.zeros(1))
        return (*self._world_args, horizon, SKY_ZENITH, SKY_HORIZON)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """Cast rays from ``origins`` ((N, 3) or (1, 3)) along ``directions`` (N, 3), global metres."""
        origins = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
        directions = np.ascontiguousarray(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
        if len(origins) not in (1, len(directions)):
            raise ValueError(f"origins must be (1, 3) or ({len(directions)}, 3), got {origins.shape}")
        hits = RayHits(np.empty((len(directions), 3), dtype=np.uint8), np.empty(len(directions), dtype=np.float32))
        with _threads(len(directions), _CHUNK_RAYS):
            cast_kernel(origins, directions, *self._kernel_args(origins[0] if len(origins) == 1 else None),
                        hits.colours, hits.depth)
        return hits

    def cast_camera(self, camera: Camera, pose: Pose) -> RayHits:
        """The rays of every pixel of ``camera`` at ``pose``, as ``cast(*camera_rays(camera, pose))``.

        The caster makes each pixel's ray itself, so no (H*W, 3) ray array is built.
        """
        origin = pose.to_global(camera.translation)
        n = camera.width * camera.height
        hits = RayHits(np.empty((n, 3), dtype=np.uint8), np.empty(n, dtype=np.float32))
        with _threads(n, max(1, _CHUNK_RAYS // camera.width)):
            cast_camera_kernel(origin, _pixel_frame(camera, pose), camera.width, camera.height,
                               *self._kernel_args(origin), hits.colours, hits.depth)
        return hits


@contextmanager
def _threads(rays: int, chunk: int) -> Iterator[None]:
    """Run the enclosed cast of ``rays`` rays in parallel chunks of ``chunk`` loop iterations, or on one
    thread below ``PARALLEL_MIN_RAYS`` (the numba thread count is per calling thread and restored)."""
    before = numba.get_num_threads()
    numba.set_num_threads(before if rays >= PARALLEL_MIN_RAYS else 1)
    try:
        with parallel_chunksize(chunk):
            yield
    finally:
        numba.set_num_threads(before)


def _prepared(scene: Scene | World) -> Scene:
    """A ``Scene`` for a world (building one costs a raster; pass a ``Scene`` to reuse it)."""
    return scene if isinstance(scene, Scene) else Scene(scene)


def cast_rays(scene: Scene | World, origins: np.ndarray, directions: np.ndarray) -> RayHits:
    """Colours and hit distances of rays (global metres); see ``Scene.cast``."""
    return _prepared(scene).cast(origins, directions)


def render_rays(scene: Scene | World, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """BGR colours (N, 3) uint8 of rays from ``origins`` along ``directions`` (global metres)."""
    return cast_rays(scene, origins, directions).colours


def _pixel_frame(camera: Camera, pose: Pose) -> tuple[float, float, float, float, np.ndarray]:
    """(cx, cy, fx, fy, camera -> global rotation 3x3): pixel (u, v) looks along R @ ((u-cx)/fx, (v-cy)/fy, 1)."""
    return camera.cx, camera.cy, camera.fx, camera.fy, np.ascontiguousarray(pose.rotation @ camera.rotation)


def camera_rays(camera: Camera, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """(origin (1, 3), directions (H*W, 3)) in global metres of every pixel centre of ``camera``.

    Pixel (u, v) has its centre at integer coordinates (OpenCV convention). The arithmetic is the
    caster's own (``Scene.cast_camera``), so these rays render to the same bytes.
    """
    cx, cy, fx, fy, to_global = _pixel_frame(camera, pose)
    x = ((np.arange(camera.width, dtype=np.float64) - cx) / fx)[None, :, None]
    y = ((np.arange(camera.height, dtype=np.float64) - cy) / fy)[:, None, None]
    directions = x * to_global[:, 0] + y * to_global[:, 1] + to_global[:, 2]
    return pose.to_global(camera.translation)[None, :], directions.reshape(-1, 3)


def render_camera(scene: Scene | World, camera: Camera, pose: Pose) -> np.ndarray:
    """The (H, W, 3) BGR image ``camera`` (camera->ego calibration) takes with the ego at ``pose``."""
    return _prepared(scene).cast_camera(camera, pose).colours.reshape(camera.height, camera.width, 3)


def render_panorama(scene: Scene | World, viewpoint: np.ndarray, front_yaw: float, pose: Pose,
                    height: int = PANO_HEIGHT, width: int = PANO_WIDTH) -> np.ndarray:
    """The ideal (height, width, 3) BGR panorama seen from ``viewpoint`` (ego metres).

    Panorama frame of docs/panorama.md, its forward axis at ``front_yaw`` (radians, ego frame).
    """
    rays = ray_directions(height, width).reshape(-1, 3) @ (pose.rotation @ panorama_to_ego(front_yaw)).T
    return render_rays(scene, pose.to_global(viewpoint)[None, :], rays).reshape(height, width, 3)


def render_lidar(scene: Scene | World, sensor_to_global: np.ndarray, rings: int = 16, azimuths: int = 180,
                 max_range_m: float = 70.0) -> np.ndarray:
    """A sparse spinning-lidar scan: (N, 5) float32 points (x, y, z, intensity, ring) in the sensor frame.

    ``sensor_to_global`` is the 4x4 lidar->global transform; rings span -30..+10 degrees of
    elevation like nuScenes' LIDAR_TOP. Rays that hit nothing within ``max_range_m`` give no point.
    """
    elevation = np.deg2rad(np.linspace(-30.0, 10.0, rings))[:, None]
    azimuth = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)[None, :]
    local = np.stack(np.broadcast_arrays(np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                         np.sin(elevation)), axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(rings, dtype=np.float32), azimuths)
    hits = cast_rays(scene, sensor_to_global[None, :3, 3], local @ sensor_to_global[:3, :3].T)
    keep = hits.depth < max_range_m
    points = local[keep] * hits.depth[keep, None]
    intensity = hits.colours[keep].mean(axis=1) / 2.55  # brighter surfaces reflect more, 0..100
    return np.column_stack([points, intensity, ring[keep]]).astype(np.float32)
