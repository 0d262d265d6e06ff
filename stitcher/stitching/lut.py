"""Lookup tables: everything about stitching that depends only on the rig, built once and cached.

A :class:`LookupTable` holds, for every panorama pixel, which cameras contribute, where each is
sampled and with what weight, stored per camera segment (the panorama rectangle of the columns a
camera covers; the back camera, which straddles the +-180 degree seam, has two). Pixels whose
result depends on the image content (the paper geometry's border rule) are listed apart with their
float sampling positions and recomputed exactly after the fast pass.

Tables are cached in memory (a few, least recently used) and on disk as ``.npz`` files keyed by
the rig fingerprint, the geometry with its parameters, the panorama size and the cameras kept
(a ``CameraSubset``: a dropped camera is left out of the table, so a pixel only it saw stays black),
written to a temporary name and renamed so that processes racing on the same table never see a
partial file.
"""

from __future__ import annotations

import os
import threading
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path

import cv2
import numba
import numpy as np

from stitcher.errors import CalibrationError, DataError
from stitcher.formats.atomic import write_atomic
from stitcher.stitching.camera import Rig
from stitcher.stitching.camera_subset import CameraSubset
from stitcher.stitching.geometry import Geometry
from stitcher.stitching.panorama import PANO_HEIGHT, PANO_WIDTH, CameraSampling
from stitcher.stitching.remap import (BILINEAR, SEG_COL, SEG_HEIGHT, SEG_ROW, SEG_WIDTH, SUBPIXEL, WEIGHT_ONE,
                                      apply_border_rule, blend_cells, gather_blend_rows, remap_segments)

KERNELS = ("cv2", "numba")
BUFFERED, BASE, DIRECT = range(3)  # where a segment's samples go (LookupTable.placement)
TABLE_FORMAT = 4  # bump when the stored arrays or their meaning change: old cache files are ignored
COARSE_STEP = 8  # columns between the samples that locate each camera's footprint
MEMORY_CACHE_SIZE = 2  # tables kept per process (~60 MB each at 600 x 9600)
_NPZ_ARRAYS = ("names", "sizes", "segments", "map1", "map2", "weights", "placement", "blend_columns",
               "coverage", "boxes", "border_pixels", "border_starts", "border_cameras", "border_x", "border_y",
               "border_weights")


@dataclass(frozen=True, eq=False)
class LookupTable:
    """Per-rig stitching table for one geometry; :meth:`stitch` turns the rig's images into a panorama.

    Attributes:
        names: camera names in rig order (for error messages); sizes: (cameras, 2) image width, height.
        segments: (n, 6) int64 rows of camera, first row, first column, rows, columns, offset.
        map1, map2: flat cv2 fixed-point sampling maps of all segments' samples, what ``cv2.convertMaps``
            makes (CV_16SC2 (total, 2) int16 source x0, y0; CV_16UC1 (total,) uint16 1/32 pixel fraction
            index): the positions cv2.remap snaps float maps to, and the faster map type (no conversion).
        weights: (total,) uint16 normalised blend weights, WEIGHT_ONE = 1.
        placement: (n,) uint8 per segment, in this order in the flat arrays: BUFFERED (sampled into
            :meth:`sample_buffer`, then blended), BASE (sampled into the panorama, then blended there:
            full height, in columns no other BASE segment has) or DIRECT (sampled into the panorama and
            final: full height, every weight WEIGHT_ONE, no other segment's samples in its columns).
        blend_columns: (m, 2) int64 [start, stop) runs of the panorama columns no direct segment owns.
        coverage: (H, W) uint8 number of cameras that contribute to each panorama pixel.
        boxes: (6, 4) int32 source pixels taps may read (x_lo, y_lo, x_hi, y_hi), the border rule.
        border_*: pixels recomputed by the border rule (flat pixel index; entry ranges; camera, float
            source x, y and weight of each entry).
    """

    names: np.ndarray
    sizes: np.ndarray
    segments: np.ndarray
    map1: np.ndarray
    map2: np.ndarray
    weights: np.ndarray
    placement: np.ndarray
    blend_columns: np.ndarray
    coverage: np.ndarray
    boxes: np.ndarray
    border_pixels: np.ndarray
    border_starts: np.ndarray
    border_cameras: np.ndarray
    border_x: np.ndarray
    border_y: np.ndarray
    border_weights: np.ndarray

    @property
    def pano_size(self) -> tuple[int, int]:
        """(height, width) of the panorama in pixels."""
        return self.coverage.shape

    @property
    def seen_fraction(self) -> float:
        """Fraction of panorama pixels at least one camera of the table sees (the rest are black)."""
        return float(np.count_nonzero(self.coverage)) / self.coverage.size

    def seen_by(self) -> np.ndarray:
        """(cameras, H, W) bool: which camera sees (contributes to) each panorama pixel.

        What ``onebev-show --coverage`` draws; ``coverage`` is its sum over cameras.
        """
        seen = np.zeros((len(self.names), *self.pano_size), dtype=bool)
        for cam, row, col, height, width, offset in self.segments:
            weights = self.weights[offset:offset + height * width].reshape(height, width)
            seen[cam, row:row + height, col:col + width] |= weights > 0
        entries = np.repeat(self.border_pixels, np.diff(self.border_starts))  # one per border entry
        rows, cols = np.divmod(entries, self.pano_size[1])
        seen[self.border_cameras, rows, cols] = True
        return seen

    @property
    def samples(self) -> int:
        """Number of bilinear samples per frame in the fast pass (all segments)."""
        return len(self.map2)

    def __post_init__(self) -> None:
        # Per-thread sample buffer of the BUFFERED segments, allocated on the first stitch and reused.
        object.__setattr__(self, "_scratch", threading.local())

    @cached_property
    def panorama_segments(self) -> np.ndarray:
        """The rows of ``segments`` remapped straight into the panorama (BASE and DIRECT)."""
        return self.segments[self.placement != BUFFERED]

    @cached_property
    def buffered_segments(self) -> np.ndarray:
        """The rows of ``segments`` remapped into :meth:`sample_buffer`; their offsets start at 0."""
        return self.segments[self.placement == BUFFERED]

    @cached_property
    def blend_segments(self) -> tuple[np.ndarray, np.ndarray]:
        """The rows of ``segments`` the blend reads (BUFFERED and BASE), and for each whether from the panorama."""
        blended = self.placement != DIRECT
        return self.segments[blended], self.placement[blended] == BASE

    @cached_property
    def blend_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """The blended columns cut into cells, rectangles with the same blend segments throughout:
        (n, 6) int64 cells (stitcher.stitching.remap.CELL_*) and their members, indices into :attr:`blend_segments`."""
        segments, in_panorama = self.blend_segments
        return _cells(segments, in_panorama, self.blend_columns, self.pano_size[0])

    def sample_buffer(self) -> np.ndarray:
        """This thread's (samples, 3) uint8 buffer for the BUFFERED segments' samples, reused per stitch."""
        buffer = getattr(self._scratch, "samples", None)
        if buffer is None:
            buffered = self.buffered_segments
            total = int((buffered[:, SEG_HEIGHT] * buffered[:, SEG_WIDTH]).sum())
            buffer = self._scratch.samples = np.empty((total, 3), dtype=np.uint8)
        return buffer

    def stitch(self, images: Sequence[np.ndarray | None], kernel: str = "cv2", *,
               out: np.ndarray | None = None) -> np.ndarray:
        """The rig's (H_i, W_i, 3) uint8 BGR images in rig order (C1..C6) -> (H, W, 3) uint8 BGR panorama.

        ``kernel`` picks the implementation (identical output): ``cv2`` (remap straight into the
        panorama + numba blend of the shared columns, the faster on one thread) or ``numba`` (fused
        gather + blend). ``out``, a C-contiguous (H, W, 3) uint8 array, receives the panorama (every
        pixel is written), so a caller stitching many frames reuses one buffer; by default a new one.

        Raises:
            DataError: naming the camera, when an image is missing or its size or type is wrong.
        """
        frames = tuple(self._checked(images))
        if out is None:
            out = np.empty(self.pano_size + (3,), dtype=np.uint8)
        elif out.shape != self.pano_size + (3,) or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous {self.pano_size + (3,)} uint8 array, got "
                             f"{out.dtype} {out.shape}")
        if kernel == "cv2":
            remap_segments(frames, self.panorama_segments, self.map1, self.map2, out)
            samples = self.sample_buffer()
            remap_segments(frames, self.buffered_segments, self.map1, self.map2, samples)
            blend_cells(samples, self.weights, *self.blend_segments, *self.blend_cells, out)
        elif kernel == "numba":
            gather_blend_rows(frames, self.segments, self.map1, self.map2, self.weights, BILINEAR, out)
        else:
            raise ValueError(f"unknown stitch kernel {kernel!r} (choose from {', '.join(KERNELS)})")
        if len(self.border_pixels):
            apply_border_rule(frames, out, self.border_pixels, self.border_starts, self.border_cameras,
                              self.border_x, self.border_y, self.border_weights, self.boxes)
        return out

    @cached_property
    def used_cameras(self) -> frozenset[int]:
        """Indices of the cameras the table samples; the others' images may be None (once per table:
        the border cameras are thousands of entries, checked on every stitch)."""
        return frozenset(self.segments[:, 0].tolist()) | frozenset(self.border_cameras.tolist())

    def _checked(self, images: Sequence[np.ndarray | None]) -> list[np.ndarray]:
        """The images as C-contiguous uint8 arrays, after checking them against the cameras.

        A camera the table does not sample gets a 1-pixel stand-in (never read) where its image is None.
        """
        if len(images) != len(self.names):
            raise DataError(f"expected {len(self.names)} camera images (one per camera of the rig), got {len(images)}")
        checked = []
        used = self.used_cameras
        for index, (name, (width, height), image) in enumerate(zip(self.names, self.sizes, images)):
            if image is None and index not in used:
                checked.append(np.zeros((1, 1, 3), np.uint8))
                continue
            if image is None:
                raise DataError(f"camera {name}: image is missing")
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise DataError(f"camera {name}: expected an (H, W, 3) uint8 BGR image, got "
                                f"{image.dtype} {image.shape}")
            if image.shape[:2] != (height, width):
                raise DataError(f"camera {name}: image is {image.shape[1]}x{image.shape[0]} but the "
                                f"calibration is for {width}x{height}")
            checked.append(np.ascontiguousarray(image))
        return checked


def _cuts(lo: int, hi: int, edges: np.ndarray) -> np.ndarray:
    """``lo``, ``hi`` and the ``edges`` strictly between them, sorted and unique: where [lo, hi) is cut."""
    return np.unique(np.concatenate([[lo, hi], edges[(edges > lo) & (edges < hi)]]))


def _cells(segments: np.ndarray, in_panorama: np.ndarray, columns: np.ndarray,
           height: int) -> tuple[np.ndarray, np.ndarray]:
    """Cut the column runs ``columns`` at every segment edge into cells covered by the same segments
    throughout (the segment in the panorama listed first): see :func:`stitcher.stitching.remap.blend_cells`."""
    rows = segments[:, SEG_ROW], segments[:, SEG_ROW] + segments[:, SEG_HEIGHT]
    cols = segments[:, SEG_COL], segments[:, SEG_COL] + segments[:, SEG_WIDTH]
    cells, members = [], []
    for start, stop in columns:
        col_cuts = _cuts(start, stop, np.concatenate(cols))
        for col0, col1 in zip(col_cuts[:-1], col_cuts[1:]):
            across = (cols[0] <= col0) & (col1 <= cols[1])
            row_cuts = _cuts(0, height, np.concatenate([rows[0][across], rows[1][across]]))
            for row0, row1 in zip(row_cuts[:-1], row_cuts[1:]):
                here = np.flatnonzero(across & (rows[0] <= row0) & (row1 <= rows[1]))
                here = here[np.argsort(~in_panorama[here], kind="stable")]
                cells.append((row0, row1 - row0, col0, col1 - col0, len(members), len(here)))
                members += here.tolist()
    return np.array(cells, dtype=np.int64).reshape(-1, 6), np.array(members, dtype=np.int64)


# ---- building -------------------------------------------------------------------------------------

NO_SAMPLE, SURE, BORDER = 0, 1, 2


@numba.njit(parallel=True, cache=True)
def classify_samples(x: np.ndarray, y: np.ndarray, weight: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(H, W) uint8: SURE where every nonzero bilinear tap lies in ``box``, BORDER where some do
    (the result then depends on pixel values), NO_SAMPLE where none does or the weight is 0.

    Positions are snapped to cv2's 1/32 pixel grid first, as cv2.remap does, so a sample exactly on
    a pixel centre reads one tap only.
    """
    height, width = x.shape
    kind = np.zeros((height, width), dtype=np.uint8)
    for r in numba.prange(height):
        for c in range(width):
            if not weight[r, c] > 0:
                continue
            all_in, any_in = True, True
            for axis in range(2):
                q = np.floor((x[r, c] if axis == 0 else y[r, c]) * SUBPIXEL + 0.5)
                first = np.floor(q / SUBPIXEL)
                second = first + 1 if q > first * SUBPIXEL else first
                lo, hi = box[axis], box[axis + 2]
                all_in = all_in and first >= lo and second <= hi
                any_in = any_in and second >= lo and first <= hi
            kind[r, c] = SURE if all_in else (BORDER if any_in else NO_SAMPLE)
    return kind


@dataclass
class _Window:
    """One camera segment while building: panorama rectangle and its float samples."""

    camera: int
    rows: slice
    cols: slice
    x: np.ndarray
    y: np.ndarray
    sure: np.ndarray  # (h, w) float32 weight of samples that never touch the border rule, else 0
    weight: np.ndarray  # (h, w) float32 weight of every contributing sample (sure or border)


def _runs(mask: np.ndarray) -> list[slice]:
    """Maximal runs of True in a 1-D mask, as slices."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [slice(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _column_runs(rig: Rig, geometry: Geometry, index: int,
                 pano_size: tuple[int, int]) -> tuple[list[slice], tuple[int, int, int, int]]:
    """Runs of panorama columns camera ``index`` may cover, from every ``COARSE_STEP``-th column,
    and the camera's border-rule box.

    Widened by a coarse step on each side, which is safe because a camera's footprint changes
    smoothly from column to column; the exact coverage is found on these columns afterwards. Only
    a fraction of the panorama is computed at full resolution, which keeps the build fast and small.
    """
    width = pano_size[1]
    coarse = np.arange(0, width, COARSE_STEP)
    sampling = geometry.sampling(rig, index, pano_size, coarse)
    kind = classify_samples(sampling.x, sampling.y, sampling.weight, np.array(sampling.box, dtype=np.float64))
    hit = np.zeros(width, dtype=bool)
    hit[coarse[(kind != NO_SAMPLE).any(axis=0)]] = True
    near = np.convolve(hit, np.ones(2 * COARSE_STEP + 1), mode="same") > 0
    return _runs(near), sampling.box


def _blocks(mask: np.ndarray) -> list[tuple[slice, slice]]:
    """Bounding rectangles (rows, cols) of the maximal runs of columns where ``mask`` has a True."""
    blocks = []
    for cols in _runs(mask.any(axis=0)):
        rows_used = np.flatnonzero(mask[:, cols].any(axis=1))
        blocks.append((slice(int(rows_used[0]), int(rows_used[-1]) + 1), cols))
    return blocks


def _windows(index: int, sampling: CameraSampling, first_column: int) -> tuple[list[_Window], np.ndarray]:
    """Split one camera's sampling of columns from ``first_column`` on into segments; also return
    its border-rule mask over those columns."""
    kind = classify_samples(sampling.x, sampling.y, sampling.weight, np.array(sampling.box, dtype=np.float64))
    sure, border = kind == SURE, kind == BORDER
    contributes = kind != NO_SAMPLE
    windows = []
    for block in _blocks(contributes):
        rows, cols = block
        windows.append(_Window(
            camera=index, rows=rows, cols=slice(cols.start + first_column, cols.stop + first_column), x=sampling.x[block].copy(), y=sampling.y[block].copy(),
            sure=np.where(sure[block], sampling.weight[block], 0).astype(np.float32),
            weight=np.where(contributes[block], sampling.weight[block], 0).astype(np.float32),
        ))
    return windows, border


def _fixed_weights(windows: list[_Window], pano_size: tuple[int, int]) -> list[np.ndarray]:
    """Per window uint16 weights normalised per pixel to sum exactly WEIGHT_ONE where covered.

    Each window gets round(WEIGHT_ONE * cumulative share) minus the same for the windows before
    it, so the shares telescope to exactly WEIGHT_ONE (the last cumulative sum is bitwise the
    total): constant images stitch to constants, and plain averages of up to six are exact.
    """
    total = np.zeros(pano_size, dtype=np.float32)
    for win in windows:
        total[win.rows, win.cols] += win.sure
    total[total == 0] = 1.0
    running = np.zeros(pano_size, dtype=np.float32)
    rounded = np.zeros(pano_size, dtype=np.int32)
    fixed = []
    for win in windows:
        block = (win.rows, win.cols)
        running[block] += win.sure
        now = np.rint(running[block] / total[block] * np.float32(WEIGHT_ONE)).astype(np.int32)
        fixed.append((now - rounded[block]).astype(np.uint16))
        rounded[block] = now
    return fixed


def _border_entries(windows: list[_Window], border: np.ndarray) -> dict[str, np.ndarray]:
    """Every entry (sure or border) of every border-rule pixel, grouped by pixel."""
    width = border.shape[1]
    parts = []
    for win in windows:
        local = border[win.rows, win.cols] & (win.weight > 0)
        r, c = np.nonzero(local)
        flat = (r + win.rows.start) * width + (c + win.cols.start)
        parts.append((flat, np.full(len(flat), win.camera), win.x[local], win.y[local], win.weight[local]))
    flat, cams, xs, ys, ws = (np.concatenate(column) for column in zip(*parts))
    order = np.argsort(flat, kind="stable")
    pixels, starts = np.unique(flat[order], return_index=True)
    return {
        "border_pixels": pixels.astype(np.int64),
        "border_starts": np.append(starts, len(flat)).astype(np.int64),
        "border_cameras": cams[order].astype(np.int64),
        "border_x": xs[order].astype(np.float64),
        "border_y": ys[order].astype(np.float64),
        "border_weights": ws[order].astype(np.float64),
    }


def build_lookup_table(rig: Rig, geometry: Geometry, *, pano_size: tuple[int, int] = (PANO_HEIGHT, PANO_WIDTH),
                       cameras: CameraSubset | None = None) -> LookupTable:
    """Compute the table of ``rig`` for ``geometry`` (no caching; see :func:`get_lookup_table`).

    ``cameras`` (default: all) leaves the dropped cameras out: every other pixel keeps the weights the
    kept cameras have among themselves, so where only kept cameras contribute nothing changes.

    Raises:
        CalibrationError: when the rig was built for another geometry's convention, or no camera
            sees the panorama.
    """
    _check(rig, geometry)
    pano_size = (int(pano_size[0]), int(pano_size[1]))
    windows: list[_Window] = []
    border = np.zeros(pano_size, dtype=bool)
    boxes = []
    for index in range(len(rig)):
        runs, box = _column_runs(rig, geometry, index, pano_size)
        boxes.append(box)
        if cameras is not None and not cameras.keeps(index):
            continue
        for cols in runs:
            sampling = geometry.sampling(rig, index, pano_size, np.arange(cols.start, cols.stop))
            cam_windows, cam_border = _windows(index, sampling, cols.start)
            windows += cam_windows
            border[:, cols] |= cam_border
    if not windows:
        raise CalibrationError("no camera of the rig sees any panorama pixel")
    border_entries = _border_entries(windows, border)
    fixed = _fixed_weights(windows, pano_size)
    coverage = np.zeros(pano_size, dtype=np.uint8)
    for win, weights in zip(windows, fixed):
        coverage[win.rows, win.cols] += (weights > 0) | (border[win.rows, win.cols] & (win.weight > 0))
    return LookupTable(
        names=np.array(rig.names),
        sizes=np.array([(cam.width, cam.height) for cam in rig], dtype=np.int64),
        coverage=coverage,
        boxes=np.array(boxes, dtype=np.int64),
        **_segments(windows, fixed, pano_size),
        **border_entries,
    )


def _sole_columns(win: _Window, weights: np.ndarray, height: int) -> np.ndarray:
    """Mask of the window's columns where it alone covers the whole panorama height (weight WEIGHT_ONE)."""
    if win.rows != slice(0, height):
        return np.zeros(weights.shape[1], dtype=bool)
    return (weights == WEIGHT_ONE).all(axis=0)


def _segments(windows: list[_Window], fixed: list[np.ndarray], pano_size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Pack the fast-pass samples (normalised weight > 0) of all windows into flat segment arrays.

    The columns a window sees alone over the whole height become DIRECT segments, remapped straight
    into the panorama; its other samples, cut to the columns no window sees alone (the blended
    columns), become blend segments. Of those, full-height ones whose columns no other such segment
    claimed first (widest first) are BASE segments, also remapped into the panorama and blended there;
    the rest are BUFFERED, stored first so that their samples fill a buffer from offset 0.
    Consumes ``windows`` and ``fixed`` (emptied as it goes, to keep the peak memory low).
    """
    height, width = pano_size
    sole = np.zeros(width, dtype=bool)
    for win, weights in zip(windows, fixed):
        sole[win.cols] |= _sole_columns(win, weights, height)
    pieces: list[tuple[int, int, slice, slice]] = []  # placement, window, rows and columns inside it
    for index, (win, weights) in enumerate(zip(windows, fixed)):
        blended = (weights > 0) & ~sole[win.cols][None, :]
        pieces += [(BUFFERED, index, rows, cols) for rows, cols in _blocks(blended)]
        pieces += [(DIRECT, index, slice(0, height), cols) for cols in _runs(_sole_columns(win, weights, height))]
    claimed = sole.copy()
    by_width = sorted(range(len(pieces)), key=lambda n: pieces[n][3].start - pieces[n][3].stop)
    for n in by_width:
        placement, index, rows, cols = pieces[n]
        win = windows[index]
        span = slice(win.cols.start + cols.start, win.cols.start + cols.stop)
        full_height = win.rows.start + rows.start == 0 and rows.stop - rows.start == height
        if placement == BUFFERED and full_height and not claimed[span].any():
            claimed[span] = True
            pieces[n] = (BASE, index, rows, cols)
    pieces.sort(key=lambda piece: piece[0])  # buffered, base, direct (a stable sort keeps window order)
    total = sum((rows.stop - rows.start) * (cols.stop - cols.start) for _, _, rows, cols in pieces)
    map1 = np.empty((total, 2), dtype=np.int16)
    map2 = np.empty(total, dtype=np.uint16)
    packed = np.empty(total, dtype=np.uint16)
    segments, offset = [], 0
    last_use = {index: n for n, (_, index, _, _) in enumerate(pieces)}
    for n, (placement, index, rows, cols) in enumerate(pieces):
        win, weights = windows[index], fixed[index]
        local = weights[rows, cols]
        keep = np.ones(local.shape, dtype=bool) if placement == DIRECT else (local > 0) & ~sole[win.cols][cols][None, :]
        h, w = keep.shape
        span = slice(offset, offset + h * w)
        xy, fraction = cv2.convertMaps(np.where(keep, win.x[rows, cols], 0), np.where(keep, win.y[rows, cols], 0),
                                       cv2.CV_16SC2)  # as cv2.remap snaps float maps: rounding, int16 saturation
        map1[span], map2[span] = xy.reshape(-1, 2), fraction.reshape(-1)
        packed[span] = np.where(keep, local, 0).reshape(-1)
        segments.append((win.camera, win.rows.start + rows.start, win.cols.start + cols.start, h, w, offset))
        offset += h * w
        if last_use[index] == n:
            windows[index] = fixed[index] = None  # free the window's float samples early
    windows.clear()
    fixed.clear()
    return {"segments": np.array(segments, dtype=np.int64).reshape(-1, 6), "map1": map1, "map2": map2,
            "weights": packed, "placement": np.array([piece[0] for piece in pieces], dtype=np.uint8),
            "blend_columns": np.array([(run.start, run.stop) for run in _runs(~sole)], dtype=np.int64).reshape(-1, 2)}


# ---- caching --------------------------------------------------------------------------------------

_memory: OrderedDict[tuple, LookupTable] = OrderedDict()
_memory_lock = threading.Lock()


def clear_memory_cache() -> None:
    """Forget the tables this process holds in memory (the disk cache stays), e.g. to time a cold load."""
    with _memory_lock:
        _memory.clear()


def default_cache_dir() -> Path:
    """``$ONEBEV_CACHE_DIR`` if set, else ``~/.cache/onebev/tables``."""
    env = os.environ.get("ONEBEV_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "onebev" / "tables"


def _check(rig: Rig, geometry: Geometry) -> None:
    if not isinstance(geometry, Geometry):
        raise TypeError(f"expected a stitcher.stitching.geometry.Geometry, got {geometry!r} "
                        "(see stitcher.stitching.geometry.resolve)")
    geometry.check_rig(rig)


def _cache_name(key: tuple) -> str:
    fingerprint, geometry, (height, width), cameras = key
    camera_tag = "" if cameras is None else cameras.cache_tag
    return f"{geometry.name}-{fingerprint}-{height}x{width}{geometry.cache_tag}{camera_tag}-v{TABLE_FORMAT}.npz"


def save_table(table: LookupTable, path: Path) -> None:
    """Write ``table`` to ``path`` atomically (:func:`stitcher.formats.atomic.write_atomic`).

    Raises:
        DataError: naming the file when the cache folder cannot be written.
    """
    def write(temporary: Path) -> None:
        with open(temporary, "wb") as handle:  # a file object: np.savez would append .npz to a name
            np.savez(handle, **{f.name: getattr(table, f.name) for f in fields(table)})

    try:
        write_atomic(path, write)
    except OSError as error:
        raise DataError(f"{path}: cannot write the lookup table cache ({error.strerror or error})") from None


def load_table(path: Path) -> LookupTable | None:
    """Read a table written by :func:`save_table`; None if the file is absent or unreadable."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return LookupTable(**{name: data[name] for name in _NPZ_ARRAYS})
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def get_lookup_table(
    rig: Rig, geometry: Geometry, *, pano_size: tuple[int, int] = (PANO_HEIGHT, PANO_WIDTH),
    cache_dir: str | os.PathLike | None = None, cameras: CameraSubset | None = None,
    on_cache_error: Callable[[DataError], None] | None = None,
) -> LookupTable:
    """The table of ``rig`` for ``geometry`` (with its parameters) and ``cameras`` (default: all), from
    memory, disk or built.

    ``cache_dir`` defaults to :func:`default_cache_dir`. A cache file that cannot be read is rebuilt
    and replaced. A table that cannot be written to the cache raises the DataError of
    :func:`save_table`, or, given ``on_cache_error``, is passed to it and the table kept in memory only.
    Raises CalibrationError for a rig built for another geometry's convention.
    """
    _check(rig, geometry)
    pano_size = (int(pano_size[0]), int(pano_size[1]))
    if cameras is not None and cameras.is_full:
        cameras = None  # the same table as no subset
    key = (rig.fingerprint(), geometry, pano_size, cameras)
    with _memory_lock:
        if key in _memory:
            _memory.move_to_end(key)
            return _memory[key]
    path = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = path / _cache_name(key)
    table = load_table(path)
    if table is None:
        table = build_lookup_table(rig, geometry, pano_size=pano_size, cameras=cameras)
        try:
            save_table(table, path)
        except DataError as error:
            if on_cache_error is None:
                raise
            on_cache_error(error)
    with _memory_lock:
        _memory[key] = table
        while len(_memory) > MEMORY_CACHE_SIZE:
            _memory.popitem(last=False)
    return table
