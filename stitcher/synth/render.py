"""Numba ray caster: camera images, ideal panoramas and lidar scans of a procedural world.

Every ray (global metres) is intersected with the ground plane z = 0 and with the world's boxes
(each axis-aligned in its own yaw); the nearest hit is shaded. Ground colour = the ground class
of ``raster.ground_raster`` at the hit plus world-anchored value noise (so texture stays on the
ground as the camera moves); boxes get flat face shading, building windows and car glass; rays
that hit nothing show a sky gradient, and distant hits fade into the horizon haze.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit, prange

from stitcher.camera import Camera
from stitcher.panorama import PANO_HEIGHT, PANO_WIDTH, panorama_to_ego, ray_directions
from stitcher.synth.raster import GRASS, GROUND_COLOURS, Raster, ground_raster
from stitcher.synth.world import BOX_KINDS, Pose, World

SKY_ZENITH = np.array((205.0, 150.0, 95.0))  # BGR
SKY_HORIZON = np.array((225.0, 215.0, 205.0))
HAZE_DISTANCE_M = 700.0
MAX_DISTANCE_M = 5000.0
BOX_CULL_M = 400.0  # boxes further than this from every origin are not tested
_NOISE_SEED = 0x5EED
PANORAMA_SECTOR_COLUMNS = 200  # 7.5 degrees of azimuth per cast


@dataclass(frozen=True)
class RayHits:
    """Per-ray results: BGR colours (N, 3) uint8 and hit distance (N,) float32 metres (inf = sky)."""

    colours: np.ndarray
    depth: np.ndarray


class Scene:
    """A world prepared for ray casting: its ground raster and packed box arrays (built once)."""

    def __init__(self, world: World, ground: Raster | None = None):
        self.world = world
        self.ground = ground if ground is not None else ground_raster(world)
        boxes = world.boxes
        self.box_params = np.array(
            [(b.x, b.y, b.length / 2, b.width / 2, b.height, np.cos(b.yaw), np.sin(b.yaw)) for b in boxes],
            dtype=np.float64).reshape(-1, 7)
        self.box_colours = np.array([b.colour for b in boxes], dtype=np.float64).reshape(-1, 3)
        self.box_kinds = np.array([BOX_KINDS.index(b.kind) for b in boxes], dtype=np.int64)

    @cached_property
    def box_radius(self) -> np.ndarray:
        """Bounding-sphere radius of every box (footprint half diagonal and half height), metres."""
        return np.sqrt(self.box_params[:, 2] ** 2 + self.box_params[:, 3] ** 2 + (self.box_params[:, 4] / 2) ** 2)

    def candidates(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes a bundle of rays can hit, nearest first, with a lower bound of their horizontal distance.

        Keeps boxes within ``BOX_CULL_M`` whose bounding sphere meets the bundle's cone of
        directions; the caster stops testing boxes once the bound passes the ray's reach.
        """
        centre = origins.mean(axis=0)
        spread = float(np.max(np.linalg.norm(origins - centre, axis=1)))
        offset = np.column_stack([self.box_params[:, :2], self.box_params[:, 4] / 2]) - centre
        distance = np.linalg.norm(offset, axis=1)
        radius = self.box_radius + spread
        keep = distance - radius < BOX_CULL_M
        axis = directions.mean(axis=0)
        if np.linalg.norm(axis) > 1e-6:
            axis /= np.linalg.norm(axis)
            unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
            half_angle = np.arccos(np.clip(np.min(unit @ axis), -1.0, 1.0))
            box_angle = np.arccos(np.clip(offset @ axis / np.maximum(distance, 1e-9), -1.0, 1.0))
            reach = np.arcsin(np.clip(radius / np.maximum(distance, 1e-9), 0.0, 1.0))
            keep &= (distance <= radius) | (box_angle <= half_angle + reach)
        index = np.flatnonzero(keep)
        lower = np.maximum(np.linalg.norm(offset[index, :2], axis=1) - radius[index], 0.0)
        order = np.argsort(lower, kind="stable")
        return index[order].astype(np.int64), lower[order]

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """Cast rays from ``origins`` ((N, 3) or (1, 3)) along ``directions`` (N, 3), global metres."""
        origins = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
        directions = np.ascontiguousarray(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
        if len(origins) not in (1, len(directions)):
            raise ValueError(f"origins must be (1, 3) or ({len(directions)}, 3), got {origins.shape}")
        colours = np.empty((len(directions), 3), dtype=np.uint8)
        depth = np.empty(len(directions), dtype=np.float32)
        g = self.ground
        candidates, lower = self.candidates(origins, directions)
        top = float(self.box_params[:, 4].max(initial=0.0))
        _cast(origins, directions, g.data, g.x0, g.y0, 1.0 / g.resolution, GROUND_COLOURS.astype(np.float64),
              self.box_params, self.box_colours, self.box_kinds, candidates, lower, top,
              SKY_ZENITH, SKY_HORIZON, colours, depth)
        return RayHits(colours, depth)


def _prepared(scene: Scene | World) -> Scene:
    """A ``Scene`` for a world (building one costs a raster; pass a ``Scene`` to reuse it)."""
    return scene if isinstance(scene, Scene) else Scene(scene)


def cast_rays(scene: Scene | World, origins: np.ndarray, directions: np.ndarray) -> RayHits:
    """Colours and hit distances of rays (global metres); see ``Scene.cast``."""
    return _prepared(scene).cast(origins, directions)


def render_rays(scene: Scene | World, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """BGR colours (N, 3) uint8 of rays from ``origins`` along ``directions`` (global metres)."""
    return cast_rays(scene, origins, directions).colours


def camera_rays(camera: Camera, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """(origin (1, 3), directions (H*W, 3)) in global metres of every pixel centre of ``camera``.

    Pixel (u, v) has its centre at integer coordinates (OpenCV convention).
    """
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    optical = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
    to_global = pose.rotation @ camera.rotation
    directions = optical.reshape(-1, 3) @ to_global.T
    return pose.to_global(camera.translation)[None, :], directions


def render_camera(scene: Scene | World, camera: Camera, pose: Pose) -> np.ndarray:
    """The (H, W, 3) BGR image ``camera`` (camera->ego calibration) takes with the ego at ``pose``."""
    origin, directions = camera_rays(camera, pose)
    return render_rays(scene, origin, directions).reshape(camera.height, camera.width, 3)


def render_panorama(scene: Scene | World, viewpoint: np.ndarray, front_yaw: float, pose: Pose,
                    height: int = PANO_HEIGHT, width: int = PANO_WIDTH) -> np.ndarray:
    """The ideal (height, width, 3) BGR panorama seen from ``viewpoint`` (ego metres).

    Panorama frame of DESIGN.md section 2, its forward axis at ``front_yaw`` (radians, ego frame).
    """
    scene = _prepared(scene)
    rays = ray_directions(height, width) @ (pose.rotation @ panorama_to_ego(front_yaw)).T
    origin = pose.to_global(viewpoint)[None, :]
    image = np.empty((height, width, 3), dtype=np.uint8)
    # Narrow azimuth sectors let each cast cull the boxes outside its cone of directions.
    for columns in np.array_split(np.arange(width), max(1, width // PANORAMA_SECTOR_COLUMNS)):
        sector = rays[:, columns[0]:columns[-1] + 1]
        image[:, columns[0]:columns[-1] + 1] = render_rays(scene, origin, sector.reshape(-1, 3)).reshape(
            height, len(columns), 3)
    return image


@njit(cache=True, inline="always")
def _hash(ix: np.int64, iy: np.int64, salt: np.int64) -> float:
    """A deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = (ix * 73856093) ^ (iy * 19349663) ^ (salt * 83492791)
    h &= 0xFFFFFFFF
    h = ((h ^ (h >> 16)) * 0x45D9F3B) & 0xFFFFFFFF
    h = ((h ^ (h >> 16)) * 0x45D9F3B) & 0xFFFFFFFF
    h ^= h >> 16
    return (h & 0xFFFFFF) / 16777216.0


@njit(cache=True, inline="always")
def _value_noise(x: float, y: float, cell: float, salt: np.int64) -> float:
    """Bilinear value noise in [0, 1) with lattice spacing ``cell`` metres."""
    fx, fy = x / cell, y / cell
    ix, iy = np.int64(np.floor(fx)), np.int64(np.floor(fy))
    tx, ty = fx - ix, fy - iy
    a = _hash(ix, iy, salt) * (1 - tx) + _hash(ix + 1, iy, salt) * tx
    b = _hash(ix, iy + 1, salt) * (1 - tx) + _hash(ix + 1, iy + 1, salt) * tx
    return a * (1 - ty) + b * ty


@njit(cache=True, inline="always")
def _slab(lo, ld, half, t_in, t_out, axis, k):
    """One slab of the ray/box test: the updated (t_in, t_out, axis) after axis ``k``."""
    if abs(ld) < 1e-12:
        return (t_in, t_out, axis) if abs(lo) <= half else (np.inf, -np.inf, axis)
    t0, t1 = (-half - lo) / ld, (half - lo) / ld
    if t0 > t1:
        t0, t1 = t1, t0
    if t0 > t_in:
        t_in, axis = t0, k
    return t_in, min(t_out, t1), axis


@njit(cache=True, inline="always")
def _box_hit(ox, oy, oz, dx, dy, dz, p):
    """Entry distance of a ray into box ``p`` (cx, cy, half length, half width, height, cos, sin)
    and the hit face axis (0 = length face, 1 = width face, 2 = top); inf when missed."""
    rx, ry = ox - p[0], oy - p[1]
    t_in, t_out, axis = _slab(p[5] * rx + p[6] * ry, p[5] * dx + p[6] * dy, p[2], -np.inf, np.inf, -1, 0)
    t_in, t_out, axis = _slab(-p[6] * rx + p[5] * ry, -p[6] * dx + p[5] * dy, p[3], t_in, t_out, axis, 1)
    t_in, t_out, axis = _slab(oz - p[4] / 2, dz, p[4] / 2, t_in, t_out, axis, 2)
    if t_in > t_out or t_in <= 1e-6:
        return np.inf, -1
    return t_in, axis


@njit(cache=True)
def _box_colour(p, base, kind, axis, hx, hy, hz):
    """BGR shade of a box hit at global (hx, hy, hz) on face ``axis``."""
    shade = 1.0 if axis == 2 else (0.78 if axis == 0 else 0.62)
    rx, ry = hx - p[0], hy - p[1]
    along = -p[6] * rx + p[5] * ry if axis == 0 else p[5] * rx + p[6] * ry
    glass = False
    if kind == 0 and axis < 2:  # building windows: 3.2 m floors, 2.6 m bays
        fz, fa = (hz / 3.2) % 1.0, (along / 2.6) % 1.0
        glass = 0.35 < fz < 0.8 and 0.25 < fa < 0.75 and hz > 1.0
    elif kind == 1 and axis < 2:  # car windows in the upper part of the body
        glass = 0.62 * p[4] < hz < 0.95 * p[4]
    if glass:
        return 70.0, 55.0, 45.0
    grain = shade * (0.92 + 0.16 * _hash(np.int64(np.floor(hx * 4)), np.int64(np.floor(hy * 4 + hz * 4)), 7))
    return base[0] * grain, base[1] * grain, base[2] * grain


@njit(parallel=True, cache=True)
def _cast(origins, directions, ground, x0, y0, inv_res, palette, boxes, box_colours, box_kinds, candidates,
          lower, top, sky_zenith, sky_horizon, out_colour, out_depth):
    n = directions.shape[0]
    h, w = ground.shape
    stride = 0 if origins.shape[0] == 1 else 1  # one shared origin or one per ray
    for i in prange(n):
        k = i * stride
        ox, oy, oz = origins[k, 0], origins[k, 1], origins[k, 2]
        dx, dy, dz = directions[i, 0], directions[i, 1], directions[i, 2]
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx / norm, dy / norm, dz / norm
        t_ground = -oz / dz if dz < -1e-9 else np.inf
        # Horizontal distance past which no box can be hit: the ground, or the tallest roof.
        flat = np.sqrt(dx * dx + dy * dy)
        reach = t_ground * flat if dz < 0 else ((top - oz) / dz * flat if dz > 1e-9 else np.inf)
        best, best_box, best_axis = np.inf, -1, -1
        for n_tested in range(candidates.shape[0]):
            if lower[n_tested] > min(reach, best * flat):
                break
            j = candidates[n_tested]
            t, axis = _box_hit(ox, oy, oz, dx, dy, dz, boxes[j])
            if t < best:
                best, best_box, best_axis = t, j, axis
        if best_box >= 0 and best <= t_ground:
            b, g, r = _box_colour(boxes[best_box], box_colours[best_box], box_kinds[best_box], best_axis,
                                  ox + best * dx, oy + best * dy, oz + best * dz)
        elif t_ground < MAX_DISTANCE_M:
            best = t_ground
            gx, gy = ox + best * dx, oy + best * dy
            col, row = np.int64(np.floor((gx - x0) * inv_res)), np.int64(np.floor((gy - y0) * inv_res))
            cls = ground[row, col] if 0 <= row < h and 0 <= col < w else GRASS
            noise = (14.0 * (_hash(np.int64(np.floor(gx * 10)), np.int64(np.floor(gy * 10)), _NOISE_SEED) - 0.5)
                     + 22.0 * (_value_noise(gx, gy, 2.5, _NOISE_SEED + cls) - 0.5))
            b, g, r = palette[cls, 0] + noise, palette[cls, 1] + noise, palette[cls, 2] + noise
        else:
            best = np.inf
            up = min(max(dz * 2.5, 0.0), 1.0)
            b = sky_horizon[0] * (1 - up) + sky_zenith[0] * up
            g = sky_horizon[1] * (1 - up) + sky_zenith[1] * up
            r = sky_horizon[2] * (1 - up) + sky_zenith[2] * up
        if best < np.inf:  # distant hits fade into the horizon haze
            haze = 1.0 - np.exp(-best / HAZE_DISTANCE_M)
            b = b * (1 - haze) + sky_horizon[0] * haze
            g = g * (1 - haze) + sky_horizon[1] * haze
            r = r * (1 - haze) + sky_horizon[2] * haze
        out_colour[i, 0] = np.uint8(min(max(b + 0.5, 0.0), 255.0))
        out_colour[i, 1] = np.uint8(min(max(g + 0.5, 0.0), 255.0))
        out_colour[i, 2] = np.uint8(min(max(r + 0.5, 0.0), 255.0))
        out_depth[i] = best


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
