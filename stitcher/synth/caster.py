"""The numba ray caster behind ``render``: one ray -> the BGR colour and distance of what it hits.

A ray (global metres, x east, y north, z up) meets the ground plane z = 0 and the world's boxes
(each axis-aligned in its own yaw). Boxes are found through a uniform 2-D grid (``BoxGrid``),
walked cell by cell along the ray's ground track, and, for rays from one shared origin, a
per-azimuth horizon of the boxes (``box_horizon``) that lets rays passing above every box, or
stopping short of the nearest, skip the walk; both only skip boxes a ray cannot hit, so the
nearest hit is that of testing every box. Ground colour = the class of ``raster.ground_raster``
at the hit plus world-anchored value noise (texture stays on the ground as the camera moves);
boxes get flat face shading, building windows and car glass; rays that hit nothing show a sky
gradient, and distant hits fade into the horizon haze.

Every jitted function lives in this one file: numba's cache notices edits to the file of a
cached function only, not to the files of the functions it inlines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from stitcher.synth.raster import GRASS

SKY_ZENITH = np.array((205.0, 150.0, 95.0))  # BGR
SKY_HORIZON = np.array((225.0, 215.0, 205.0))
HAZE_DISTANCE_M = 700.0
MAX_DISTANCE_M = 5000.0
GRID_CELL_M = 8.0  # side of a box-grid cell: a few cars, part of a building
_GRID_PAD_M = 0.01  # boxes are binned with this margin, far above the traversal's rounding
_NOISE_SEED = 0x5EED


@dataclass(frozen=True)
class BoxGrid:
    """The boxes binned by a uniform 2-D grid over their footprints' bounding boxes (global metres).

    Cell (r, c) covers x in [x0 + c*cell, x0 + (c+1)*cell) and y in [y0 + r*cell, y0 + (r+1)*cell);
    its boxes are ``boxes[start[k]:start[k + 1]]`` with k = r * cols + c, in ``World.boxes`` order, and
    ``top[k]`` is their greatest height (metres). A ray then tests only the boxes of the cells its ground
    track crosses, nearest cell first, and skips a cell it passes over.
    """

    x0: float
    y0: float
    cell: float
    rows: int
    cols: int
    start: np.ndarray
    boxes: np.ndarray
    top: np.ndarray

    @classmethod
    def build(cls, box_params: np.ndarray, cell: float = GRID_CELL_M) -> "BoxGrid":
        """Bin boxes given as (cx, cy, half length, half width, height, cos, sin) rows."""
        if len(box_params) == 0:
            return cls(0.0, 0.0, cell, 1, 1, np.zeros(2, np.int64), np.zeros(0, np.int64), np.zeros(1))
        cx, cy, hl, hw, height, c, s = box_params.T
        reach_x = np.abs(c) * hl + np.abs(s) * hw + _GRID_PAD_M
        reach_y = np.abs(s) * hl + np.abs(c) * hw + _GRID_PAD_M
        x0, y0 = float(np.min(cx - reach_x)), float(np.min(cy - reach_y))
        cols = int(np.floor((np.max(cx + reach_x) - x0) / cell)) + 1
        rows = int(np.floor((np.max(cy + reach_y) - y0) / cell)) + 1
        c0, c1 = np.floor((cx - reach_x - x0) / cell).astype(int), np.floor((cx + reach_x - x0) / cell).astype(int)
        r0, r1 = np.floor((cy - reach_y - y0) / cell).astype(int), np.floor((cy + reach_y - y0) / cell).astype(int)
        cells, members = [], []
        for j in range(len(box_params)):
            rr, cc = np.meshgrid(np.arange(r0[j], r1[j] + 1), np.arange(c0[j], c1[j] + 1), indexing="ij")
            cells.append((rr * cols + cc).ravel())
            members.append(np.full(rr.size, j))
        cells, members = np.concatenate(cells), np.concatenate(members)
        order = np.argsort(cells, kind="stable")  # stable: each cell lists its boxes in world order
        start = np.zeros(rows * cols + 1, np.int64)
        start[1:] = np.cumsum(np.bincount(cells, minlength=rows * cols))
        top = np.zeros(rows * cols)
        np.maximum.at(top, cells, height[members])
        return cls(x0, y0, float(cell), rows, cols, start, members[order].astype(np.int64), top)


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


@njit(cache=True)
def box_horizon(ox, oy, oz, boxes, bins):
    """Per azimuth bin around an origin: (tan of the highest box top, nearest box distance in metres).

    Bin b covers azimuths [-pi + b * 2pi/bins, -pi + (b+1) * 2pi/bins) of the horizontal ray
    direction. A ray steeper than the bin's top can hit no box there, nor can any ray nearer than
    its nearest box; both bounds are conservative (footprint circles, one spare bin each side).
    """
    tan_top, near = np.full(bins, -np.inf), np.full(bins, np.inf)
    width = 2 * np.pi / bins
    for j in range(boxes.shape[0]):
        p = boxes[j]
        radius = np.sqrt(p[2] * p[2] + p[3] * p[3]) + _GRID_PAD_M
        distance = np.sqrt((p[0] - ox) ** 2 + (p[1] - oy) ** 2)
        if distance <= radius:  # the origin stands over the box's circle: every direction, from 0 m
            tan_top[:], near[:] = np.inf, 0.0
            return tan_top, near
        rise = p[4] - oz
        steepest = rise / (distance - radius) if rise > 0 else rise / (distance + radius)
        centre = np.arctan2(p[1] - oy, p[0] - ox)
        half = np.arcsin(radius / distance)
        first = np.int64(np.floor((centre - half + np.pi) / width)) - 1
        last = np.int64(np.floor((centre + half + np.pi) / width)) + 1
        for k in range(first, last + 1):
            b = k % bins
            tan_top[b] = max(tan_top[b], steepest)
            near[b] = min(near[b], distance - radius)
    return tan_top, near


@njit(cache=True, inline="always")
def _axis_steps(o, d, lo, cell, n):
    """DDA set-up along one grid axis: (first cell index, step, t of the next boundary, t per cell)."""
    index = min(max(np.int64(np.floor((o - lo) / cell)), 0), n - 1)
    if abs(d) < 1e-12:
        return index, 0, np.inf, np.inf
    step = 1 if d > 0 else -1
    boundary = lo + (index + (1 if d > 0 else 0)) * cell
    return index, step, (boundary - o) / d, cell / abs(d)


@njit(cache=True, inline="always")
def _clip_axis(o, d, lo, hi, t_in, t_out):
    """The ray interval (t_in, t_out) narrowed to the slab lo <= o + t d <= hi of one axis."""
    if abs(d) < 1e-12:
        return (t_in, t_out) if lo <= o <= hi else (np.inf, -np.inf)
    ta, tb = (lo - o) / d, (hi - o) / d
    return max(t_in, min(ta, tb)), min(t_out, max(ta, tb))


@njit(cache=True, inline="always")
def _nearest_box(ox, oy, oz, dx, dy, dz, t_in, t_out, boxes, grid):
    """(t, box, face axis) of the nearest box hit with ``t_in`` <= t <= ``t_out`` (inf, -1, -1 if none).

    Walks the grid cells under the ray's ground track in order (2-D DDA), skips a cell the ray
    passes above, and stops once the nearest hit so far lies within the cells already visited.
    """
    gx0, gy0, cell, rows, cols, start, members, cell_top = grid
    best, best_box, best_axis = np.inf, -1, -1
    t_in, t_out = _clip_axis(ox, dx, gx0, gx0 + cols * cell, t_in, t_out)
    t_in, t_out = _clip_axis(oy, dy, gy0, gy0 + rows * cell, t_in, t_out)
    if t_in > t_out:
        return best, best_box, best_axis
    c, step_c, next_c, delta_c = _axis_steps(ox + t_in * dx, dx, gx0, cell, cols)
    r, step_r, next_r, delta_r = _axis_steps(oy + t_in * dy, dy, gy0, cell, rows)
    next_c, next_r = next_c + t_in, next_r + t_in  # the set-up measured t from the entry point
    t_enter = t_in
    while True:
        k = r * cols + c
        t_exit = min(next_c, next_r)
        # The ray is lowest at one end of its stretch over the cell: above every box there, it hits none.
        if oz + min(t_enter * dz, min(t_exit, t_out) * dz) <= cell_top[k]:
            for m in range(start[k], start[k + 1]):
                j = members[m]
                t, axis = _box_hit(ox, oy, oz, dx, dy, dz, boxes[j])
                if t < best:
                    best, best_box, best_axis = t, j, axis
        if best <= t_exit or t_exit > t_out:
            return best, best_box, best_axis
        t_enter = t_exit
        if next_c < next_r:
            c += step_c
            next_c += delta_c
            if c < 0 or c >= cols:
                return best, best_box, best_axis
        else:
            r += step_r
            next_r += delta_r
            if r < 0 or r >= rows:
                return best, best_box, best_axis


@njit(cache=True, inline="always")
def _ground_colour(gx, gy, ground):
    """BGR of the ground at global (gx, gy): its class colour plus world-anchored noise."""
    data, x0, y0, inv_res, palette = ground
    h, w = data.shape
    col, row = np.int64(np.floor((gx - x0) * inv_res)), np.int64(np.floor((gy - y0) * inv_res))
    cls = data[row, col] if 0 <= row < h and 0 <= col < w else GRASS
    noise = (14.0 * (_hash(np.int64(np.floor(gx * 10)), np.int64(np.floor(gy * 10)), _NOISE_SEED) - 0.5)
             + 22.0 * (_value_noise(gx, gy, 2.5, _NOISE_SEED + cls) - 0.5))
    return palette[cls, 0] + noise, palette[cls, 1] + noise, palette[cls, 2] + noise


@njit(cache=True, inline="always")
def _shade(ox, oy, oz, dx, dy, dz, ground, solids, grid, horizon, sky_zenith, sky_horizon):
    """(B, G, R, hit distance) of one ray (module docstring); the direction need not be unit length."""
    boxes, box_colours, box_kinds, top = solids
    tan_top, near = horizon
    bins = tan_top.shape[0]
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / norm, dy / norm, dz / norm
    t_ground = -oz / dz if dz < -1e-9 else np.inf
    # No box can be hit past the ground, or (looking up) above the tallest roof.
    t_limit = t_ground if dz < 0 else ((top - oz) / dz if dz > 1e-9 else np.inf)
    flat = np.sqrt(dx * dx + dy * dy)
    sector = min(np.int64(np.floor((np.arctan2(dy, dx) + np.pi) / (2 * np.pi) * bins)), bins - 1)
    best, best_box, best_axis = np.inf, -1, -1
    if not dz > tan_top[sector] * flat:  # a ray above the bin's highest box top hits none
        t_near = near[sector] / flat if flat > 0 else (0.0 if near[sector] <= 0 else np.inf)
        best, best_box, best_axis = _nearest_box(ox, oy, oz, dx, dy, dz, t_near, t_limit, boxes, grid)
    if best_box >= 0 and best <= t_ground:
        b, g, r = _box_colour(boxes[best_box], box_colours[best_box], box_kinds[best_box], best_axis,
                              ox + best * dx, oy + best * dy, oz + best * dz)
    elif t_ground < MAX_DISTANCE_M:
        best = t_ground
        b, g, r = _ground_colour(ox + best * dx, oy + best * dy, ground)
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
    return b, g, r, best


@njit(cache=True, inline="always")
def _store(i, b, g, r, depth, out_colour, out_depth):
    out_colour[i, 0] = np.uint8(min(max(b + 0.5, 0.0), 255.0))
    out_colour[i, 1] = np.uint8(min(max(g + 0.5, 0.0), 255.0))
    out_colour[i, 2] = np.uint8(min(max(r + 0.5, 0.0), 255.0))
    out_depth[i] = depth


@njit(parallel=True, cache=True)
def cast_kernel(origins, directions, ground, solids, grid, horizon, sky_zenith, sky_horizon, out_colour, out_depth):
    """Shade every ray into ``out_*``; ``horizon`` is ``box_horizon`` of the shared origin, else one open bin.

    ``ground`` = (class raster, x0, y0, 1 / resolution, palette), ``solids`` = (box params, box colours,
    box kinds, tallest box height), ``grid`` = the ``BoxGrid`` fields, ``horizon`` = (tan_top, near).
    """
    stride = 0 if origins.shape[0] == 1 else 1  # one shared origin or one per ray
    for i in prange(directions.shape[0]):
        k = i * stride
        b, g, r, depth = _shade(origins[k, 0], origins[k, 1], origins[k, 2], directions[i, 0], directions[i, 1],
                                directions[i, 2], ground, solids, grid, horizon, sky_zenith, sky_horizon)
        _store(i, b, g, r, depth, out_colour, out_depth)


@njit(parallel=True, cache=True)
def cast_camera_kernel(origin, frame, width, height, ground, solids, grid, horizon, sky_zenith, sky_horizon,
                       out_colour, out_depth):
    """Shade every pixel of a camera (row-major), making its ray as ``camera_rays`` does."""
    cx, cy, fx, fy, m = frame
    for v in prange(height):
        y = (v - cy) / fy
        for u in range(width):
            x = (u - cx) / fx
            b, g, r, depth = _shade(origin[0], origin[1], origin[2], x * m[0, 0] + y * m[0, 1] + m[0, 2],
                                    x * m[1, 0] + y * m[1, 1] + m[1, 2], x * m[2, 0] + y * m[2, 1] + m[2, 2],
                                    ground, solids, grid, horizon, sky_zenith, sky_horizon)
            _store(v * width + u, b, g, r, depth, out_colour, out_depth)
